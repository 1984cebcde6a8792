"""gaprt: learned whole-body flight through narrow gaps, from pixels to MAVLink.

This package is the deployment runtime and the contract (:mod:`gaprt.contract`). It
depends only on numpy, onnxruntime, pymavlink, opencv-python-headless and filterpy.
"""
__version__ = "0.1.0"
