"""`gaprt`: the deployment runtime.

Subcommands:
  inspect  print an ONNX policy's gaprt metadata and check it against this runtime's contract
"""
from __future__ import annotations

import argparse
import json
import sys

from . import contract


def load_metadata(path: str) -> dict:
    """Read the ``gaprt`` JSON metadata entry of an ONNX model (onnxruntime only)."""
    import onnxruntime as ort

    try:
        sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types
        raise ValueError(f"{path}: cannot load as an ONNX model: {e}") from None
    meta = sess.get_modelmeta().custom_metadata_map
    if contract.ONNX_METADATA_KEY not in meta:
        raise ValueError(f"{path}: no '{contract.ONNX_METADATA_KEY}' metadata entry; not a gaprt policy")
    try:
        return json.loads(meta[contract.ONNX_METADATA_KEY])
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: metadata is not valid JSON: {e}") from None


def cmd_inspect(args) -> int:
    meta = load_metadata(args.model)
    problems = contract.validate_metadata(meta)
    if args.json:
        print(json.dumps({"metadata": meta, "problems": problems}, indent=2))
    else:
        print(json.dumps(meta, indent=2))
        print("contract check:", "ok" if not problems else "MISMATCH")
        for p in problems:
            print("  -", p)
    return 0 if not problems else 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gaprt", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser("inspect", help="print and check a model's metadata",
                       description="Print the gaprt metadata of an ONNX policy and check it against the "
                                   f"runtime's contract (version {contract.CONTRACT_VERSION}). Exit 1 on mismatch.")
    p.add_argument("model", help="path to an ONNX policy")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_inspect)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as e:
        print(f"gaprt: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
