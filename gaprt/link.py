"""Connection strings (pymavlink's forms) and opening a MAVLink 2 link, optionally signed.

One parser, :func:`parse_link`, for every link the project opens: the runtime's
MAVLink link, the simulated autopilot's link and the camera stream. It accepts
pymavlink's forms and says which way each one goes:

=========================  =================================================================
``udpin:HOST:PORT``        listen on UDP HOST:PORT; replies go to whoever talks
``udp:HOST:PORT``          the same (pymavlink reads ``udp:`` as listen)
``udpout:HOST:PORT``       send to UDP HOST:PORT (from an ephemeral local port; the peer
                           replies to that port)
``tcp:HOST:PORT``          connect to a TCP server
``tcpin:HOST:PORT``        listen for one TCP client
``/dev/ttyX[:BAUD]``       serial device (also ``/dev/ttyX,BAUD`` as pymavlink writes it,
                           and ``COMn`` on Windows); BAUD defaults to 57600
=========================  =================================================================

MAVSDK's URL spelling (``udpin://HOST:PORT``) is accepted as well and means the same.
Host names are resolved once, here (IPv4). Port 0 is only valid for the listening forms
and binds an ephemeral port (:func:`local_port` tells which).

Signing keys (:func:`load_signing_key`): a file holding the 32-byte MAVLink 2 secret key,
either as the 32 raw bytes (file size exactly 32 bytes) or as 64 hexadecimal digits
(text, surrounding whitespace and an optional ``0x`` prefix allowed). Anything else is
refused with a message saying what was found.

This module imports pymavlink with MAVLink 2 selected (``MAVLINK20=1``) before anything
else in the process has chosen; :func:`mavlink_dialect` returns the (MAVLink 2) dialect
module every gaprt component builds its messages with.
"""
from __future__ import annotations

import os
import re
import socket
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

os.environ.setdefault("MAVLINK20", "1")  # must precede the first import of mavutil

from pymavlink import mavutil  # noqa: E402

DEFAULT_SERIAL_BAUD = 57600
SIGNING_KEY_BYTES = 32

_NETWORK_SCHEMES = {
    # scheme: (transport, listens, what it does)
    "udpin": ("udp", True, "listen on UDP"),
    "udp": ("udp", True, "listen on UDP"),
    "udpout": ("udp", False, "send to UDP"),
    "tcp": ("tcp", False, "connect to TCP"),
    "tcpin": ("tcp", True, "listen on TCP"),
}
SCHEMES = tuple(_NETWORK_SCHEMES) + ("serial",)


class LinkError(ValueError):
    """A connection string or signing key is malformed; the message says what and where."""


@dataclass(frozen=True)
class LinkSpec:
    """A parsed connection string. ``host`` is the resolved IPv4 address."""

    scheme: str  # one of SCHEMES
    host: str | None = None  # network forms
    port: int | None = None  # network forms
    device: str | None = None  # serial
    baud: int | None = None  # serial, bit/s
    text: str = ""  # the string as given

    @property
    def transport(self) -> str:
        return "serial" if self.scheme == "serial" else _NETWORK_SCHEMES[self.scheme][0]

    @property
    def listens(self) -> bool:
        """True for the forms that bind a local port and answer whoever talks."""
        return self.scheme != "serial" and _NETWORK_SCHEMES[self.scheme][1]

    @property
    def direction(self) -> str:
        """Which way the link goes, for logs."""
        if self.scheme == "serial":
            return f"serial {self.device} at {self.baud} baud"
        what = _NETWORK_SCHEMES[self.scheme][2]
        tail = " (replies go to whoever talks)" if self.scheme in ("udpin", "udp") else ""
        if self.scheme == "udpout":
            tail = " (from an ephemeral local port; replies come back to it)"
        return f"{what} {self.host}:{self.port}{tail}"

    @property
    def pymavlink_url(self) -> str:
        """The string to give ``mavutil.mavlink_connection`` (serial: the device path)."""
        if self.scheme == "serial":
            return str(self.device)
        scheme = "udpin" if self.scheme == "udp" else self.scheme
        return f"{scheme}:{self.host}:{self.port}"

    @property
    def address(self) -> tuple[str, int]:
        if self.scheme == "serial":
            raise LinkError(f"{self.text!r} is a serial link and has no network address")
        return str(self.host), int(self.port)


def _resolve(host: str, text: str) -> str:
    try:
        infos = socket.getaddrinfo(host, None, socket.AF_INET, socket.SOCK_DGRAM)
    except socket.gaierror as exc:
        raise LinkError(f"{text!r}: cannot resolve host {host!r} ({exc.strerror})") from None
    return infos[0][4][0]


def _port(value: str, text: str, allow_zero: bool) -> int:
    if not re.fullmatch(r"[0-9]+", value):
        raise LinkError(f"{text!r}: port {value!r} is not a number")
    port = int(value)
    low = 0 if allow_zero else 1
    if not low <= port <= 65535:
        rng = "0..65535 (0: ephemeral)" if allow_zero else "1..65535"
        raise LinkError(f"{text!r}: port {port} is out of range {rng}")
    return port


def parse_link(text: str, allowed: Iterable[str] | None = None,
               default_baud: int = DEFAULT_SERIAL_BAUD) -> LinkSpec:
    """Parse a connection string (forms in the module docstring) into a :class:`LinkSpec`.

    ``allowed`` restricts the schemes (e.g. ``("udpin", "udpout")`` for the camera
    stream). Raises :class:`LinkError` with the reason on anything malformed.
    """
    if not isinstance(text, str) or not text.strip():
        raise LinkError(f"empty connection string {text!r}; expected e.g. 'udpin:0.0.0.0:14540'")
    s = text.strip()
    allowed = tuple(allowed) if allowed is not None else SCHEMES
    bad = [a for a in allowed if a not in SCHEMES]
    if bad:
        raise ValueError(f"unknown schemes in allowed: {bad}")

    if s.startswith("/") or re.fullmatch(r"(?i)com[0-9]+([:,].*)?", s) or s.startswith("serial:"):
        if s.startswith("serial:"):
            s = s[len("serial:"):].lstrip("/") if s.startswith("serial://") else s[len("serial:"):]
            if s.startswith("dev/"):
                s = "/" + s
        m = re.fullmatch(r"([^:,]+)(?:[:,](.*))?", s)
        device, baud_text = m.group(1), m.group(2)
        if baud_text is None or baud_text == "":
            baud = int(default_baud)
        elif re.fullmatch(r"[0-9]+", baud_text) and 0 < int(baud_text) <= 20_000_000:
            baud = int(baud_text)
        else:
            raise LinkError(f"{text!r}: baud rate {baud_text!r} is not a positive integer")
        spec = LinkSpec("serial", device=device, baud=baud, text=text)
    else:
        m = re.fullmatch(r"([A-Za-z]+):(?://)?(.*)", s)
        if m is None:
            raise LinkError(f"{text!r}: expected SCHEME:HOST:PORT with SCHEME one of "
                            f"{', '.join(_NETWORK_SCHEMES)}, or a serial device path")
        scheme, rest = m.group(1).lower(), m.group(2)
        if scheme not in _NETWORK_SCHEMES:
            raise LinkError(f"{text!r}: unknown scheme {scheme!r}; known: "
                            f"{', '.join(_NETWORK_SCHEMES)} and serial device paths")
        if rest.startswith("["):
            raise LinkError(f"{text!r}: IPv6 addresses are not supported")
        host, sep, port_text = rest.rpartition(":")
        if not sep:
            raise LinkError(f"{text!r}: missing port; expected {scheme}:HOST:PORT")
        listens = _NETWORK_SCHEMES[scheme][1]
        if host == "":
            if not listens:
                raise LinkError(f"{text!r}: missing host; expected {scheme}:HOST:PORT")
            host = "0.0.0.0"
        if ":" in host:
            raise LinkError(f"{text!r}: too many ':' (IPv6 addresses are not supported)")
        port = _port(port_text, text, allow_zero=listens)
        spec = LinkSpec(scheme, host=_resolve(host, text), port=port, text=text)
    if spec.scheme not in allowed:
        raise LinkError(f"{text!r}: scheme {spec.scheme!r} is not usable here; "
                        f"use one of {', '.join(allowed)}")
    return spec


def load_signing_key(path: str | Path) -> bytes:
    """Read a 32-byte MAVLink 2 signing key: 32 raw bytes, or 64 hex digits as text."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise LinkError(f"signing key {str(p)!r}: cannot read ({exc.strerror})") from None
    if len(data) == SIGNING_KEY_BYTES:
        return data
    try:
        txt = data.decode("ascii").strip()
    except UnicodeDecodeError:
        raise LinkError(f"signing key {str(p)!r}: {len(data)} bytes of binary data; expected "
                        f"exactly {SIGNING_KEY_BYTES} raw bytes or 64 hex digits") from None
    if txt.lower().startswith("0x"):
        txt = txt[2:]
    if re.fullmatch(r"[0-9A-Fa-f]{64}", txt):
        return bytes.fromhex(txt)
    raise LinkError(f"signing key {str(p)!r}: expected exactly {SIGNING_KEY_BYTES} raw bytes or "
                    f"64 hex digits, found {len(data)} bytes" +
                    (f" of text ({len(txt)} characters)" if txt else ""))


def mavlink_dialect():
    """The pymavlink dialect module in use, made MAVLink 2 if something chose 1.0 before."""
    if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
        os.environ["MAVLINK20"] = "1"
        mavutil.set_dialect(mavutil.current_dialect)
    return mavutil.mavlink


def open_mavlink(link: str | LinkSpec, source_system: int, source_component: int,
                 signing_key: bytes | None = None, link_id: int = 0,
                 allow_unsigned: Callable[[object, int], bool] | None = None):
    """Open a pymavlink ``mavutil.mavlink_connection`` speaking MAVLink 2.

    With ``signing_key`` (32 bytes) outgoing messages are signed on ``link_id`` and
    incoming unsigned (or badly signed) messages are refused unless ``allow_unsigned(mav,
    msg_id)`` returns True; refused messages come out of the parser as ``BAD_DATA`` with
    reason ``"Invalid signature"``.
    """
    spec = parse_link(link) if isinstance(link, str) else link
    if not (1 <= source_system <= 255 and 0 <= source_component <= 255):
        raise LinkError(f"source system {source_system} / component {source_component} out of range")
    mavlink_dialect()
    if spec.scheme == "serial":
        conn = mavutil.mavlink_connection(spec.device, baud=spec.baud, source_system=source_system,
                                          source_component=source_component)
    else:
        conn = mavutil.mavlink_connection(spec.pymavlink_url, source_system=source_system,
                                          source_component=source_component)
    if signing_key is not None:
        if len(signing_key) != SIGNING_KEY_BYTES:
            conn.close()
            raise LinkError(f"signing key must be {SIGNING_KEY_BYTES} bytes, got {len(signing_key)}")
        conn.setup_signing(bytes(signing_key), sign_outgoing=True, allow_unsigned_callback=allow_unsigned,
                           link_id=int(link_id))
    return conn


def local_port(conn) -> int | None:
    """The local port a network pymavlink connection is bound to (None before it has one)."""
    sock = getattr(conn, "listen", None)  # tcpin: the listening socket
    if not isinstance(sock, socket.socket):
        sock = getattr(conn, "port", None)
    if not isinstance(sock, socket.socket):
        return None
    try:
        return sock.getsockname()[1] or None
    except OSError:
        return None


__all__ = ["LinkSpec", "LinkError", "SCHEMES", "parse_link", "load_signing_key", "open_mavlink",
           "mavlink_dialect", "local_port", "DEFAULT_SERIAL_BAUD"]
