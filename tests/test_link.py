"""gaprt.link: connection strings, signing keys, opening MAVLink 2 links (127.0.0.1 only)."""
from __future__ import annotations

import time

import pytest

from gaprt.link import (
    DEFAULT_SERIAL_BAUD,
    LinkError,
    LinkSpec,
    load_signing_key,
    local_port,
    mavlink_dialect,
    open_mavlink,
    parse_link,
)

mavlink = mavlink_dialect()
KEY = bytes(range(32))


# --- parsing -----------------------------------------------------------------------------------
@pytest.mark.parametrize("text, scheme, host, port, listens", [
    ("udpin:127.0.0.1:14540", "udpin", "127.0.0.1", 14540, True),
    ("udp:127.0.0.1:14550", "udp", "127.0.0.1", 14550, True),
    ("udpout:127.0.0.1:14540", "udpout", "127.0.0.1", 14540, False),
    ("tcp:127.0.0.1:5760", "tcp", "127.0.0.1", 5760, False),
    ("tcpin:0.0.0.0:5760", "tcpin", "0.0.0.0", 5760, True),
    ("udpin::14540", "udpin", "0.0.0.0", 14540, True),
    ("udpin://127.0.0.1:14540", "udpin", "127.0.0.1", 14540, True),  # MAVSDK's spelling
    ("UDPOUT:localhost:5600", "udpout", "127.0.0.1", 5600, False),
    ("udpin:127.0.0.1:0", "udpin", "127.0.0.1", 0, True),
])
def test_network_forms(text, scheme, host, port, listens):
    spec = parse_link(text)
    assert (spec.scheme, spec.host, spec.port, spec.listens) == (scheme, host, port, listens)
    assert spec.text == text
    assert spec.address == (host, port)


def test_direction_texts_say_which_way():
    assert parse_link("udpin:127.0.0.1:14540").direction.startswith("listen on UDP 127.0.0.1:14540")
    assert "whoever talks" in parse_link("udp:127.0.0.1:14540").direction
    assert parse_link("udpout:127.0.0.1:14540").direction.startswith("send to UDP 127.0.0.1:14540")
    assert parse_link("tcp:127.0.0.1:5760").direction == "connect to TCP 127.0.0.1:5760"
    assert parse_link("tcpin:127.0.0.1:5760").direction == "listen on TCP 127.0.0.1:5760"
    assert parse_link("/dev/ttyUSB0:921600").direction == "serial /dev/ttyUSB0 at 921600 baud"


def test_udp_reads_as_listen_like_pymavlink():
    assert parse_link("udp:127.0.0.1:14550").pymavlink_url == "udpin:127.0.0.1:14550"


@pytest.mark.parametrize("text, device, baud", [
    ("/dev/ttyUSB0", "/dev/ttyUSB0", DEFAULT_SERIAL_BAUD),
    ("/dev/ttyACM0:921600", "/dev/ttyACM0", 921600),
    ("/dev/ttyS1,115200", "/dev/ttyS1", 115200),
    ("COM3:57600", "COM3", 57600),
    ("serial:/dev/ttyUSB1:230400", "/dev/ttyUSB1", 230400),
])
def test_serial_forms(text, device, baud):
    spec = parse_link(text)
    assert spec.scheme == "serial" and spec.device == device and spec.baud == baud
    assert not spec.listens and spec.transport == "serial"
    with pytest.raises(LinkError, match="serial link"):
        spec.address


@pytest.mark.parametrize("text, message", [
    ("udpin:127.0.0.1:abc", "port 'abc' is not a number"),
    ("udpout:127.0.0.1:70000", "port 70000 is out of range 1..65535"),
    ("udpin:127.0.0.1:70000", r"port 70000 is out of range 0..65535 \(0: ephemeral\)"),
    ("udpout:127.0.0.1:0", "port 0 is out of range 1..65535"),
    ("tcp:127.0.0.1:-1", "port '-1' is not a number"),
    ("foo:127.0.0.1:14540", "unknown scheme 'foo'; known: udpin, udp, udpout, tcp, tcpin"),
    ("udpin:14540", "missing port|is not a number|cannot resolve"),
    ("udpout::14540", "missing host"),
    ("udpin:127.0.0.1", "missing port|is not a number|cannot resolve"),
    ("udpin:[::1]:14540", "IPv6 addresses are not supported"),
    ("udpin:a:b:14540", "too many ':'"),
    ("", "empty connection string"),
    ("14540", "expected SCHEME:HOST:PORT"),
    ("/dev/ttyUSB0:fast", "baud rate 'fast' is not a positive integer"),
    ("udpout:no-such-host.invalid:14540", "cannot resolve host 'no-such-host.invalid'"),
])
def test_bad_strings_raise_clear_errors(text, message):
    with pytest.raises(LinkError, match=message):
        parse_link(text)


def test_allowed_restricts_schemes():
    with pytest.raises(LinkError, match="scheme 'udpin' is not usable here; use one of udpout"):
        parse_link("udpin:127.0.0.1:5600", allowed=("udpout",))
    assert parse_link("udpout:127.0.0.1:5600", allowed=("udpout",)).scheme == "udpout"


def test_linkspec_is_a_small_frozen_dataclass():
    spec = parse_link("udpout:127.0.0.1:14540")
    assert isinstance(spec, LinkSpec)
    with pytest.raises(AttributeError):
        spec.port = 1


# --- signing keys ----------------------------------------------------------------------------
def test_signing_key_raw_and_hex(tmp_path):
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    assert load_signing_key(raw) == KEY
    hx = tmp_path / "hex.key"
    hx.write_text(KEY.hex() + "\n")
    assert load_signing_key(hx) == KEY
    hx2 = tmp_path / "hex2.key"
    hx2.write_text("  0x" + KEY.hex().upper() + "  \n")
    assert load_signing_key(hx2) == KEY


@pytest.mark.parametrize("content, message", [
    (b"\x00" * 31, "found 31 bytes"),
    (b"\xff" * 40, "40 bytes of binary data"),
    (b"zz" * 32, "found 64 bytes of text"),
    (b"ab" * 31, "found 62 bytes of text"),
])
def test_signing_key_errors(tmp_path, content, message):
    p = tmp_path / "bad.key"
    p.write_bytes(content)
    with pytest.raises(LinkError, match=message):
        load_signing_key(p)


def test_signing_key_missing_file(tmp_path):
    with pytest.raises(LinkError, match="cannot read"):
        load_signing_key(tmp_path / "nope.key")


# --- opening links --------------------------------------------------------------------------
def _recv(conn, kind, timeout_s=3.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = conn.recv_match(blocking=True, timeout=0.1)
        if m is not None and m.get_type() == kind:
            return m
    return None


def test_udp_pair_speaks_mavlink2():
    rx = open_mavlink("udpin:127.0.0.1:0", 1, 1)
    port = local_port(rx)
    assert port and port > 0
    tx = open_mavlink(f"udpout:127.0.0.1:{port}", 255, 190)
    try:
        assert tx.WIRE_PROTOCOL_VERSION == "2.0"
        for _ in range(3):
            tx.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        m = _recv(rx, "HEARTBEAT")
        assert m is not None
        assert m.get_msgbuf()[0] == 0xFD  # MAVLink 2 frame
        assert (m.get_srcSystem(), m.get_srcComponent()) == (255, 190)
    finally:
        tx.close()
        rx.close()


def test_signing_accepts_signed_and_refuses_unsigned():
    rx = open_mavlink("udpin:127.0.0.1:0", 1, 1, signing_key=KEY)
    port = local_port(rx)
    signed = open_mavlink(f"udpout:127.0.0.1:{port}", 255, 190, signing_key=KEY, link_id=3)
    plain = open_mavlink(f"udpout:127.0.0.1:{port}", 254, 190)
    try:
        plain.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        bad = None
        deadline = time.monotonic() + 3
        while bad is None and time.monotonic() < deadline:
            m = rx.recv_match(blocking=True, timeout=0.1)
            if m is not None and m.get_type() == "BAD_DATA":
                bad = m
        assert bad is not None and "Invalid signature" in bad.reason
        signed.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        m = _recv(rx, "COMMAND_LONG")
        assert m is not None and m._signed and m._link_id == 3
    finally:
        for c in (signed, plain, rx):
            c.close()


def test_open_refuses_wrong_key_length():
    with pytest.raises(LinkError, match="32 bytes"):
        open_mavlink("udpin:127.0.0.1:0", 1, 1, signing_key=b"short")


def test_tcp_pair():
    server = open_mavlink("tcpin:127.0.0.1:0", 1, 1)
    port = local_port(server)
    client = open_mavlink(f"tcp:127.0.0.1:{port}", 255, 190)
    try:
        deadline = time.monotonic() + 3
        got = None
        while got is None and time.monotonic() < deadline:
            client.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            got = server.recv_match(type="HEARTBEAT", blocking=True, timeout=0.1)
        assert got is not None and got.get_srcSystem() == 255
    finally:
        client.close()
        server.close()
