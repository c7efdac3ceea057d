"""argparse types for numbers on vlp's command lines: written in ASCII, or refused.

Python's float() and int() also take "1_0", " 10" and full-width or Arabic-Indic digits, so
``--seconds 1_0`` would quietly record ten seconds (issue 13, row 5).  These types read the
text only; each command still checks its own ranges (``range_error``), so "nan" and "inf"
pass through to those checks, which name the flag and its range and exit with the command's
own bad-input code.
"""
from __future__ import annotations

import argparse
import math
import re

_FLOAT = re.compile(r"[+-]?(?:(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?|nan|inf|infinity)",
                    re.IGNORECASE)
# int() refuses more than 4300 digits with a ValueError of its own; argparse reports it.
_INT = re.compile(r"[+-]?[0-9]+")


def ascii_float(text: str) -> float:
    """A float written as an ASCII decimal (``2.5``, ``-1e-3``) or as nan/inf."""
    if not _FLOAT.fullmatch(text):
        raise argparse.ArgumentTypeError(f"not a number in ASCII decimal (e.g. 2.5 or -1e-3): {text!r}")
    return float(text)


def ascii_int(text: str) -> int:
    """An integer written in ASCII digits, with an optional sign."""
    if not _INT.fullmatch(text):
        raise argparse.ArgumentTypeError(f"not a whole number in ASCII digits: {text!r}")
    return int(text)


def range_error(flag: str, value, low: float | None = None, high: float | None = None, *,
                low_open: bool = False) -> str | None:
    """None when ``value`` (None: the flag was not given) is finite and within [low, high]
    ((low, high] with ``low_open``), else a message naming ``flag`` and its range.  Each
    command returns that message with its own bad-input exit code."""
    if value is None:
        return None
    finite = not isinstance(value, float) or math.isfinite(value)     # ints may exceed a float
    ok = finite and (low is None or (value > low if low_open else value >= low)) \
        and (high is None or value <= high)
    if ok:
        return None
    bounds = []
    if low is not None:
        bounds.append(f"{'>' if low_open else '>='} {low:g}")
    if high is not None:
        bounds.append(f"<= {high:g}")
    return f"{flag} must be a finite number{' ' + ' and '.join(bounds) if bounds else ''}, got {value}"
