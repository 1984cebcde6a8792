"""argparse value types shared by the three command lines (`gaprt`, `gaprt-sim`, `gaprt-train`).

Each returns a parser that raises ``argparse.ArgumentTypeError`` with a message saying
what was expected and what was given.
"""
from __future__ import annotations

import argparse
import math


def int_at_least(lo: int, hi: int | None = None):
    """Integers >= ``lo`` (and <= ``hi``)."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if v < lo or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"must be >= {lo}" + (f" and <= {hi}" if hi is not None else "")
                                             + f", got {v}")
        return v
    return parse


positive_int = int_at_least(1)
nonneg_int = int_at_least(0)


def float_in(lo: float, hi: float, what: str = "value", lo_open: bool = False):
    """Finite floats in [lo, hi] (or (lo, hi] with ``lo_open``)."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(v) or v < lo or v > hi or (lo_open and v == lo):
            hi_s = "inf)" if math.isinf(hi) else f"{hi:g}]"
            raise argparse.ArgumentTypeError(f"{what} must be in {'(' if lo_open else '['}{lo:g}, {hi_s}, got {v:g}")
        return v
    return parse


positive_float = float_in(0.0, math.inf, "value", lo_open=True)


def system_id(text: str) -> int:
    """A MAVLink system id, 1..255."""
    v = positive_int(text)
    if v > 255:
        raise argparse.ArgumentTypeError(f"a MAVLink system id is 1..255, got {v}")
    return v


def link(allowed=None):
    """A connection string in pymavlink's forms (:func:`gaprt.link.parse_link`)."""
    def parse(text: str):
        from .link import LinkError, parse_link

        try:
            return parse_link(text, allowed=allowed)
        except LinkError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    return parse
