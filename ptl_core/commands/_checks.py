"""Argument types shared by the subcommands: a bad value is refused by argparse, naming the flag.

``ptl STEP --flag VALUE`` with a value out of range exits with status 2 and one line such as
``ptl timelapse: error: argument --fps: expected a positive number, not '0'``.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def _number(kind: type, ok: Callable[[float], bool], expected: str) -> Callable[[str], float]:
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, not {text!r}") from None
        if not (math.isfinite(value) and ok(value)):
            raise argparse.ArgumentTypeError(f"expected {expected}, not {text!r}")
        return value

    parse.__name__ = expected  # argparse names the type in some messages
    return parse


positive_int = _number(int, lambda v: v >= 1, "a whole number >= 1")
positive_float = _number(float, lambda v: v > 0, "a positive number")
non_negative_float = _number(float, lambda v: v >= 0, "a number >= 0")
latitude = _number(float, lambda v: -90 <= v <= 90, "a latitude from -90 to 90 degrees")
longitude = _number(float, lambda v: -180 <= v <= 180, "a longitude from -180 to 180 degrees")


def at_least(minimum: int, what: str) -> Callable[[str], int]:
    """A whole number >= ``minimum`` (``what`` says what it counts)."""
    return _number(int, lambda v: v >= minimum, f"{what} of at least {minimum}")
