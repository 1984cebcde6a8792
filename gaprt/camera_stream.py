"""The UDP camera stream: depth + mask frames, one frame per datagram.

Shared by the simulated autopilot (encoder and sender) and the runtime (receiver and
decoder). A frame is one UDP datagram, little-endian throughout::

    offset size  field
    0      4     magic          b"GPCF"
    4      1     version        1
    5      1     flags          bit 0: gap points present (privileged policies only)
    6      2     header_size    40 (bytes before the payload)
    8      4     seq            uint32, +1 per frame exposed (dropped frames leave a gap)
    12     8     time_usec      uint64, exposure time, simulation time in µs
    20     2     width          pixels (u, grows to body +y)
    22     2     height         pixels (v, grows to body +z)
    24     4     depth_scale_m  float32, metres per depth unit (contract: 0.001, i.e. mm)
    28     4     max_depth_m    float32, the camera's maximum range (no hit reads this)
    32     2     n_points       0 or 32 (gap points)
    34     2     reserved       0
    36     4     crc32          zlib.crc32 of the payload
    40     ...   payload: gap points float32 [n_points, 3] (body FRD, m), then
                 depth uint16 [height, width] (row-major), then mask uint8 [height, width]

128 x 128 with gap points is 49,576 bytes: one datagram on loopback and on networks
that fragment (the UDP limit is 65,507 bytes). The decoder checks magic, version,
sizes, the datagram length, finite scales, the CRC and that the mask is 0/1, and raises
:class:`FrameError` naming the problem; it returns depth in metres (float32).

Connection strings: ``udpout:HOST:PORT`` for the sender, ``udpin:HOST:PORT`` for the
receiver (:func:`gaprt.link.parse_link`).
"""
from __future__ import annotations

import errno
import select
import socket
import struct
import time
import zlib
from dataclasses import dataclass

import numpy as np

from .contract import CAMERA, N_GAP_POINTS, CameraModel
from .link import LinkSpec, parse_link

MAGIC = b"GPCF"
VERSION = 1
FLAG_GAP_POINTS = 0x01
HEADER = struct.Struct("<4sBBHIQHHffHHI")
HEADER_SIZE = HEADER.size  # 40
MAX_DATAGRAM = 65507  # largest UDP payload over IPv4
_MAX_SIDE = 1024


class FrameError(ValueError):
    """A datagram is not a valid camera frame; the message says why."""


@dataclass
class CameraFrame:
    """One decoded frame. ``recv_ns``: receiver's ``time.monotonic_ns()`` (0 if not received)."""

    seq: int
    time_usec: int  # exposure, simulation time
    depth_m: np.ndarray  # [H, W] float32, metres
    mask: np.ndarray  # [H, W] uint8, 1 = obstacle
    gap_points: np.ndarray | None = None  # [32, 3] float32 body FRD, m
    recv_ns: int = 0
    # (min, max) of depth_m, set by decode_frame so that checks need not scan the image again;
    # None (scan it) for frames built any other way or changed after decoding
    depth_range_m: tuple[float, float] | None = None

    def image(self) -> np.ndarray:
        """The contract's image input [2, H, W] float32 (depth m, mask 0/1)."""
        return np.stack([self.depth_m, self.mask.astype(np.float32)])


def frame_size(width: int, height: int, n_points: int = 0) -> int:
    """Bytes of an encoded frame."""
    return HEADER_SIZE + 12 * n_points + 3 * width * height


def encode_frame(seq: int, time_usec: int, depth_m: np.ndarray, mask: np.ndarray,
                 gap_points: np.ndarray | None = None, camera: CameraModel = CAMERA) -> bytes:
    """Encode one frame. Depth (m) is rounded to ``camera.depth_scale_m`` units and
    clipped to [0, max_depth]; non-finite depth reads max depth; mask is 0/1 (> 0.5)."""
    depth_m = np.asarray(depth_m)
    mask = np.asarray(mask)
    if depth_m.ndim != 2 or mask.shape != depth_m.shape:
        raise ValueError(f"depth {depth_m.shape} and mask {mask.shape} must be the same [H, W]")
    h, w = depth_m.shape
    n_pts = 0
    flags = 0
    if gap_points is not None:
        gap_points = np.ascontiguousarray(gap_points, dtype="<f4")
        if gap_points.shape != (N_GAP_POINTS, 3):
            raise ValueError(f"gap points must be [{N_GAP_POINTS}, 3], got {gap_points.shape}")
        n_pts, flags = N_GAP_POINTS, FLAG_GAP_POINTS
    size = frame_size(w, h, n_pts)
    if size > MAX_DATAGRAM:
        raise ValueError(f"a {w}x{h} frame is {size} bytes, over the {MAX_DATAGRAM}-byte UDP limit")
    scale, max_depth = float(camera.depth_scale_m), float(camera.max_depth_m)
    d = np.where(np.isfinite(depth_m), depth_m, max_depth)
    d = np.clip(d, 0.0, max_depth)
    units = np.rint(d / scale)
    np.clip(units, 0, 65535, out=units)
    parts = []
    if n_pts:
        parts.append(gap_points.tobytes())
    parts.append(units.astype("<u2").tobytes())
    parts.append((mask > 0.5).astype(np.uint8).tobytes())
    payload = b"".join(parts)
    header = HEADER.pack(MAGIC, VERSION, flags, HEADER_SIZE, int(seq) & 0xFFFFFFFF, int(time_usec),
                         w, h, scale, max_depth, n_pts, 0, zlib.crc32(payload))
    return header + payload


def decode_frame(buf: bytes | bytearray | memoryview, recv_ns: int = 0) -> CameraFrame:
    """Decode and validate one datagram; raises :class:`FrameError` on anything wrong."""
    n = len(buf)
    if n < HEADER_SIZE:
        raise FrameError(f"datagram of {n} bytes is shorter than the {HEADER_SIZE}-byte frame header")
    (magic, version, flags, header_size, seq, time_usec, w, h, scale, max_depth, n_pts, _reserved,
     crc) = HEADER.unpack_from(buf, 0)
    if magic != MAGIC:
        raise FrameError(f"bad magic {magic!r} (expected {MAGIC!r}): not a gaprt camera frame")
    if version != VERSION:
        raise FrameError(f"unsupported frame version {version} (this decoder reads version {VERSION})")
    if header_size != HEADER_SIZE:
        raise FrameError(f"header_size {header_size} != {HEADER_SIZE} for version {VERSION}")
    if not (0 < w <= _MAX_SIDE and 0 < h <= _MAX_SIDE):
        raise FrameError(f"frame size {w}x{h} outside 1..{_MAX_SIDE}")
    has_pts = bool(flags & FLAG_GAP_POINTS)
    if flags & ~FLAG_GAP_POINTS:
        raise FrameError(f"unknown flags 0x{flags:02x}")
    if n_pts != (N_GAP_POINTS if has_pts else 0):
        raise FrameError(f"n_points {n_pts} does not match flags 0x{flags:02x} "
                         f"(expected {N_GAP_POINTS if has_pts else 0})")
    if not (np.isfinite(scale) and scale > 0 and np.isfinite(max_depth) and max_depth > 0):
        raise FrameError(f"depth scale {scale} / max depth {max_depth} must be finite and > 0")
    want = frame_size(w, h, n_pts)
    if n != want:
        raise FrameError(f"datagram is {n} bytes; a {w}x{h} frame with {n_pts} gap points is {want}")
    payload = memoryview(buf)[HEADER_SIZE:]
    if zlib.crc32(payload) != crc:
        raise FrameError(f"CRC mismatch in frame seq {seq}: corrupted payload")
    off = HEADER_SIZE
    pts = None
    if n_pts:
        pts = np.frombuffer(buf, dtype="<f4", count=3 * n_pts, offset=off).reshape(n_pts, 3).astype(np.float32)
        off += 12 * n_pts
        if not np.all(np.isfinite(pts)):
            raise FrameError(f"non-finite gap points in frame seq {seq}")
    units = np.frombuffer(buf, dtype="<u2", count=w * h, offset=off).reshape(h, w)
    off += 2 * w * h
    mask = np.frombuffer(buf, dtype=np.uint8, count=w * h, offset=off).reshape(h, w).copy()
    if mask.max(initial=0) > 1:
        raise FrameError(f"mask values must be 0 or 1, found {int(mask.max())} in frame seq {seq}")
    depth = np.multiply(units, np.float32(scale), dtype=np.float32)  # copies: ``buf`` may be reused
    rng = (float(units.min()) * scale, float(units.max()) * scale)  # on the integers: cheaper than on floats
    return CameraFrame(seq=seq, time_usec=time_usec, depth_m=depth, mask=mask, gap_points=pts, recv_ns=recv_ns,
                       depth_range_m=rng)


def check_contract(frame: CameraFrame, camera: CameraModel = CAMERA) -> None:
    """Raise :class:`FrameError` if a decoded frame's size differs from the camera model."""
    if frame.depth_m.shape != (camera.height, camera.width):
        raise FrameError(f"frame is {frame.depth_m.shape[1]}x{frame.depth_m.shape[0]}, the camera model "
                         f"is {camera.width}x{camera.height}")


class CameraSender:
    """Sends encoded frames to ``udpout:HOST:PORT``. Send failures are counted, not raised:
    a missing receiver must not stop the simulator."""

    def __init__(self, link: str | LinkSpec, camera: CameraModel = CAMERA):
        self.spec = parse_link(link, allowed=("udpout",)) if isinstance(link, str) else link
        if self.spec.scheme != "udpout":
            raise ValueError(f"camera sender needs udpout:HOST:PORT, got {self.spec.text!r}")
        self.camera = camera
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        self.sock.setblocking(False)
        self.sent = 0
        self.send_errors = 0
        self.last_error = ""

    def send(self, datagram: bytes) -> bool:
        try:
            self.sock.sendto(datagram, self.spec.address)
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED, errno.ENOBUFS,
                                 errno.EHOSTUNREACH, errno.ENETUNREACH):
                raise
            self.send_errors += 1
            self.last_error = f"{errno.errorcode.get(exc.errno, exc.errno)}: {exc.strerror}"
            return False
        self.sent += 1
        return True

    def send_frame(self, seq: int, time_usec: int, depth_m, mask, gap_points=None) -> bool:
        return self.send(encode_frame(seq, time_usec, depth_m, mask, gap_points, self.camera))

    def close(self) -> None:
        self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class CameraReceiver:
    """Non-blocking receiver on ``udpin:HOST:PORT`` (port 0: ephemeral, see :attr:`port`).

    :meth:`poll` drains the socket, decodes every datagram (bad ones are counted in
    ``errors`` with the last reason in ``last_error``) and keeps the newest frame by
    arrival, stamped with its ``time.monotonic_ns()`` receive time. ``missed`` counts
    sequence gaps (frames the sender dropped or the network lost).
    """

    def __init__(self, link: str | LinkSpec, rcvbuf_bytes: int = 4 << 20, camera: CameraModel = CAMERA):
        self.spec = parse_link(link, allowed=("udpin", "udp")) if isinstance(link, str) else link
        if not self.spec.listens or self.spec.transport != "udp":
            raise ValueError(f"camera receiver needs udpin:HOST:PORT, got {self.spec.text!r}")
        self.camera = camera
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, int(rcvbuf_bytes))
        self.sock.bind(self.spec.address)
        self.sock.setblocking(False)
        self._buf = bytearray(MAX_DATAGRAM + 1)  # one receive buffer: no 64 KB allocation per frame
        self._view = memoryview(self._buf)
        self.latest: CameraFrame | None = None
        self.frames = 0
        self.errors = 0
        self.missed = 0
        self.last_error = ""

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def fileno(self) -> int:
        return self.sock.fileno()

    def poll(self) -> CameraFrame | None:
        """Drain the socket; return the newest frame received by this call, or None."""
        newest = None
        while True:
            try:
                n = self.sock.recv_into(self._buf)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:  # an ICMP error queued on the socket
                continue
            now = time.monotonic_ns()
            try:
                frame = decode_frame(self._view[:n], recv_ns=now)
            except FrameError as exc:
                self.errors += 1
                self.last_error = str(exc)
                continue
            if self.latest is not None and frame.seq > self.latest.seq + 1:
                self.missed += frame.seq - self.latest.seq - 1
            self.frames += 1
            self.latest = newest = frame
        return newest

    def wait(self, timeout_s: float) -> CameraFrame | None:
        """Wait up to ``timeout_s`` for a new frame (then drain); None on timeout."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            got = self.poll()
            if got is not None:
                return got
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            select.select([self.sock], [], [], left)

    def close(self) -> None:
        self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


__all__ = ["MAGIC", "VERSION", "HEADER_SIZE", "FLAG_GAP_POINTS", "FrameError", "CameraFrame",
           "encode_frame", "decode_frame", "frame_size", "check_contract", "CameraSender",
           "CameraReceiver"]
