"""gaprt.camera_stream: the UDP depth+mask frame format, sender and receiver (127.0.0.1)."""
from __future__ import annotations

import socket
import struct
import time
import zlib

import numpy as np
import pytest

from gaprt.camera_stream import (
    HEADER,
    HEADER_SIZE,
    MAGIC,
    CameraReceiver,
    CameraSender,
    FrameError,
    check_contract,
    decode_frame,
    encode_frame,
    frame_size,
)
from gaprt.contract import CAMERA, IMAGE_SHAPE


def _frame(seed=0, h=CAMERA.height, w=CAMERA.width):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.0, CAMERA.max_depth_m, (h, w)).astype(np.float32)
    mask = (rng.random((h, w)) > 0.5).astype(np.float32)
    pts = rng.normal(size=(32, 3)).astype(np.float32)
    return depth, mask, pts


def test_roundtrip_with_gap_points():
    depth, mask, pts = _frame()
    buf = encode_frame(7, 123_456_789, depth, mask, pts)
    assert len(buf) == frame_size(128, 128, 32) == 49_576
    f = decode_frame(buf, recv_ns=5)
    assert (f.seq, f.time_usec, f.recv_ns) == (7, 123_456_789, 5)
    assert f.depth_m.dtype == np.float32 and f.depth_m.shape == (128, 128)
    assert np.max(np.abs(f.depth_m - depth)) <= 0.0005 + 1e-6  # 1 mm units, rounded
    np.testing.assert_array_equal(f.mask, mask.astype(np.uint8))
    np.testing.assert_array_equal(f.gap_points, pts)
    assert f.image().shape == IMAGE_SHAPE
    check_contract(f)
    assert f.depth_range_m == pytest.approx((float(f.depth_m.min()), float(f.depth_m.max())))


def test_roundtrip_without_gap_points():
    depth, mask, _ = _frame(1)
    buf = encode_frame(0, 0, depth, mask)
    assert len(buf) == 49_192
    f = decode_frame(buf)
    assert f.gap_points is None and f.recv_ns == 0


def test_encoder_sanitises_depth():
    depth = np.full((4, 4), 3.0, np.float32)
    depth[0, 0], depth[0, 1], depth[0, 2], depth[0, 3] = np.nan, np.inf, -1.0, 25.0
    f = decode_frame(encode_frame(1, 2, depth, np.zeros((4, 4))))
    assert f.depth_m[0, 0] == pytest.approx(CAMERA.max_depth_m)  # no reading = max range
    assert f.depth_m[0, 1] == pytest.approx(CAMERA.max_depth_m)
    assert f.depth_m[0, 2] == 0.0
    assert f.depth_m[0, 3] == pytest.approx(CAMERA.max_depth_m)
    assert f.depth_m[1, 1] == pytest.approx(3.0)
    assert f.depth_range_m == pytest.approx((0.0, CAMERA.max_depth_m))
    with pytest.raises(FrameError, match="the camera model is 128x128"):
        check_contract(f)


def test_encoder_rejects_bad_inputs():
    with pytest.raises(ValueError, match="must be the same"):
        encode_frame(0, 0, np.zeros((4, 4)), np.zeros((4, 5)))
    with pytest.raises(ValueError, match="gap points must be"):
        encode_frame(0, 0, np.zeros((4, 4)), np.zeros((4, 4)), np.zeros((31, 3)))
    with pytest.raises(ValueError, match="over the 65507-byte UDP limit"):
        encode_frame(0, 0, np.zeros((200, 200)), np.zeros((200, 200)))


def _repack(buf: bytes, **changes) -> bytes:
    names = ("magic", "version", "flags", "header_size", "seq", "time_usec", "width", "height",
             "depth_scale_m", "max_depth_m", "n_points", "reserved", "crc32")
    vals = dict(zip(names, HEADER.unpack_from(buf, 0)))
    vals.update(changes)
    return HEADER.pack(*(vals[n] for n in names)) + buf[HEADER_SIZE:]


def _with_crc(buf: bytes) -> bytes:
    return _repack(buf, crc32=zlib.crc32(buf[HEADER_SIZE:]))


@pytest.fixture(scope="module")
def good() -> bytes:
    depth, mask, pts = _frame(2)
    return encode_frame(3, 1000, depth, mask, pts)


def test_decoder_errors(good):
    cases = [
        (b"", "datagram of 0 bytes is shorter than the 40-byte frame header"),
        (good[:20], "datagram of 20 bytes is shorter"),
        (b"XXXX" + good[4:], r"bad magic b'XXXX' \(expected b'GPCF'\)"),
        (_repack(good, version=2), "unsupported frame version 2"),
        (_repack(good, header_size=44), "header_size 44 != 40"),
        (_repack(good, width=0), "frame size 0x128 outside"),
        (_repack(good, flags=0x80), "unknown flags 0x80"),
        (_repack(good, n_points=5), "n_points 5 does not match flags"),
        (_repack(good, depth_scale_m=float("nan")), "must be finite and > 0"),
        (_repack(good, depth_scale_m=0.0), "must be finite and > 0"),
        (good[:-1], "datagram is 49575 bytes; a 128x128 frame with 32 gap points is 49576"),
        (good + b"\x00", "datagram is 49577 bytes"),
        (good[:1000] + bytes([good[1000] ^ 0xFF]) + good[1001:], "CRC mismatch in frame seq 3"),
    ]
    for buf, message in cases:
        with pytest.raises(FrameError, match=message):
            decode_frame(buf)


def test_decoder_checks_payload_values(good):
    b = bytearray(good)
    b[-1] = 2  # a mask value that is neither 0 nor 1, with a valid CRC
    with pytest.raises(FrameError, match="mask values must be 0 or 1, found 2"):
        decode_frame(_with_crc(bytes(b)))
    b = bytearray(good)
    b[HEADER_SIZE:HEADER_SIZE + 4] = struct.pack("<f", float("nan"))
    with pytest.raises(FrameError, match="non-finite gap points"):
        decode_frame(_with_crc(bytes(b)))


def test_random_garbage_never_decodes():
    rng = np.random.default_rng(0)
    for n in (0, 1, 39, 40, 41, 1000, 49_576):
        with pytest.raises(FrameError):
            decode_frame(rng.integers(0, 256, n, dtype=np.uint8).tobytes())
    with pytest.raises(FrameError):
        decode_frame(MAGIC + bytes(100))


def test_sender_and_receiver_link_forms():
    with pytest.raises(Exception, match="not usable here"):
        CameraSender("udpin:127.0.0.1:5600")
    with pytest.raises(Exception, match="not usable here"):
        CameraReceiver("udpout:127.0.0.1:5600")


def test_receiver_keeps_newest_and_counts():
    depth, mask, pts = _frame(3)
    with CameraReceiver("udpin:127.0.0.1:0") as rx, CameraSender(f"udpout:127.0.0.1:{rx_port(rx)}") as tx:
        assert rx.poll() is None
        assert rx.wait(0.05) is None  # bounded wait, nothing sent
        for seq in (0, 1, 3):  # seq 2 "dropped"
            assert tx.send_frame(seq, 20_000 * seq, depth, mask, pts)
        junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        junk.sendto(b"not a frame at all", ("127.0.0.1", rx.port))
        junk.close()
        deadline = time.monotonic() + 3
        while (rx.frames < 3 or rx.errors < 1) and time.monotonic() < deadline:
            rx.wait(0.1)
        assert rx.frames == 3 and rx.errors == 1
        assert "shorter than the 40-byte frame header" in rx.last_error
        assert rx.missed == 1
        assert rx.latest.seq == 3 and rx.latest.time_usec == 60_000
        assert rx.latest.recv_ns > 0 and rx.latest.gap_points.shape == (32, 3)
        assert tx.sent == 3 and tx.send_errors == 0


def rx_port(rx: CameraReceiver) -> int:
    return rx.port
