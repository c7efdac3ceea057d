"""Value Change Dump (IEEE 1364 VCD) files of the LED drive: write one, read one.

Times are seconds in the API.  ``write_vcd`` writes timescale 1 ns and one 1-bit wire
(``led`` by default, identifier ``!``).  ``read_vcd`` reads any VCD whose wanted wire is a
1-bit scalar (or a 1-bit vector written ``b0 id`` / ``b1 id``), with any timescale
(1/10/100 s, ms, us, ns, ps, fs) and any identifier code; the simulated-hardware harness
writes ``$timescale 1ns $end``, a ``$dumpvars`` block and one wire ``led``.
"""
from __future__ import annotations

import datetime as _dt
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["VcdError", "VcdTrace", "write_vcd", "read_vcd", "parse_vcd"]

_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9, "ps": 1e-12, "fs": 1e-15}
_TIMESCALE_RE = re.compile(r"^(1|10|100)\s*(s|ms|us|ns|ps|fs)$")


class VcdError(ValueError):
    """A malformed VCD, or one without the requested wire."""


@dataclass(frozen=True)
class VcdTrace:
    """One wire of a VCD as edges.

    The wire holds ``levels[k]`` (0/1) from ``times_s[k]`` on (s); consecutive levels differ
    and the first entry is the first time the wire has a value.  ``end_s`` is the last
    timestamp in the file (the end of the recording, >= ``times_s[-1]``).
    """

    times_s: np.ndarray
    levels: np.ndarray
    end_s: float
    name: str

    def edges(self):
        """(times_s, levels), as ``protocol.waveform_edges`` returns them."""
        return self.times_s, self.levels


def write_vcd(path, times_s, levels, *, end_s: float | None = None, wire: str = "led",
              comment: str | None = None) -> None:
    """Write edges (``levels[k]`` from ``times_s[k]`` s on) as a VCD with timescale 1 ns.

    Times are rounded to the nearest ns and must be non-decreasing; ``end_s`` (default: the
    last edge) becomes a final timestamp so readers know how long the recording is.
    """
    t = np.asarray(times_s, dtype=float)
    lv = np.asarray(levels)
    if t.ndim != 1 or t.shape != lv.shape or t.size == 0:
        raise ValueError("times_s and levels must be non-empty 1-D arrays of the same length")
    if not np.all((lv == 0) | (lv == 1)):
        raise ValueError("levels must be 0 or 1")
    if np.any(t < 0) or np.any(np.diff(t) < 0):
        raise ValueError("times_s must be >= 0 and non-decreasing")
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", wire):
        raise ValueError(f"wire name must be an identifier, got {wire!r}")
    ns = np.round(t * 1e9).astype(np.int64)
    end_ns = int(round((t[-1] if end_s is None else end_s) * 1e9))
    if end_ns < ns[-1]:
        raise ValueError("end_s is before the last edge")
    date = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")
    lines = [f"$date {date} $end", "$version vlp receiver.vcd 1 $end"]
    if comment:
        lines.append(f"$comment {comment.replace('$end', '')} $end")
    lines += ["$timescale 1 ns $end", "$scope module lamp $end", f"$var wire 1 ! {wire} $end",
              "$upscope $end", "$enddefinitions $end"]
    prev = None
    for stamp, level in zip(ns.tolist(), lv.astype(int).tolist()):
        if level == prev:
            continue
        lines += [f"#{stamp}", f"{level}!"]
        prev = level
    if end_ns > ns[-1]:
        lines.append(f"#{end_ns}")
    Path(path).write_text("\n".join(lines) + "\n")


def read_vcd(path, wire: str = "led") -> VcdTrace:
    """Read the 1-bit wire named ``wire`` from a VCD file (see ``parse_vcd``)."""
    return parse_vcd_file(Path(path).read_bytes(), path, wire)


def parse_vcd_file(data: bytes, path, wire: str = "led") -> VcdTrace:
    """``parse_vcd`` of the bytes read from the file ``path``, errors named by that path."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise VcdError(f"{path}: not a text VCD file ({exc})") from None
    try:
        return parse_vcd(text, wire)
    except VcdError as exc:
        raise VcdError(f"{path}: {exc}") from None


def parse_vcd(text: str, wire: str = "led") -> VcdTrace:
    """Parse VCD text; return the 1-bit wire named ``wire`` (the last name component, so
    ``top.lamp.led`` matches ``led`` too) as edges.

    ``x`` and ``z`` values read as 0: an undriven pin leaves the LED off.  Raises
    ``VcdError`` for a missing header end, a missing or bad timescale, no or several wires of
    that name, a wire wider than 1 bit, a value before the first timestamp, decreasing
    timestamps, unknown identifiers or bad value tokens.
    """
    tokens = text.split()
    pos, n = 0, len(tokens)
    scale = None
    vars_by_name: dict[str, list[tuple[str, int]]] = {}
    ended = False
    while pos < n:
        tok = tokens[pos]
        if not tok.startswith("$"):
            raise VcdError(f"unexpected token {tok!r} in the header")
        try:
            stop = tokens.index("$end", pos + 1)
        except ValueError:
            raise VcdError(f"{tok} without $end") from None
        body = tokens[pos + 1:stop]
        pos = stop + 1
        if tok == "$enddefinitions":
            ended = True
            break
        if tok == "$timescale":
            m = _TIMESCALE_RE.match(" ".join(body).strip())
            if not m:
                raise VcdError(f"bad timescale {' '.join(body)!r}")
            scale = int(m.group(1)) * _UNITS[m.group(2)]
        elif tok == "$var":
            if len(body) < 4:
                raise VcdError(f"bad $var declaration {' '.join(body)!r}")
            try:
                width = int(body[1])
            except ValueError:
                raise VcdError(f"bad $var width {body[1]!r}") from None
            name = body[3].split(".")[-1]
            vars_by_name.setdefault(name, []).append((body[2], width))
    if not ended:
        raise VcdError("no $enddefinitions")
    if scale is None:
        raise VcdError("no $timescale")
    found = vars_by_name.get(wire, [])
    if not found:
        names = ", ".join(sorted(vars_by_name)) or "none"
        raise VcdError(f"no wire named {wire!r} (wires: {names})")
    if len({ident for ident, _ in found}) > 1:
        raise VcdError(f"several wires named {wire!r}")
    ident, width = found[0]
    if width != 1:
        raise VcdError(f"wire {wire!r} is {width} bits wide, expected 1")
    known = {i for decls in vars_by_name.values() for i, _ in decls}

    times, levels = [], []
    now = None
    last_stamp = None
    while pos < n:
        tok = tokens[pos]
        pos += 1
        c = tok[0]
        if c == "#":
            digits = tok[1:]
            # ASCII digits only (int() takes "1_0" and other scripts' digits), and within
            # int64: the times become an int64 array.
            if not (digits.isascii() and digits.isdigit()):
                raise VcdError(f"bad timestamp {tok!r}")
            stamp = int(digits)
            if stamp >= 2 ** 63:
                raise VcdError(f"timestamp {tok[:24]}{'...' if len(tok) > 24 else ''} exceeds 64 bits")
            if last_stamp is not None and stamp < last_stamp:
                raise VcdError(f"timestamp {tok} goes back from #{last_stamp}")
            now = last_stamp = stamp
        elif c == "$":
            # $dumpvars/$dumpall/$dumpon/$dumpoff open a block closed by $end; $comment
            # skips its text.
            if tok == "$comment":
                try:
                    pos = tokens.index("$end", pos) + 1
                except ValueError:
                    raise VcdError("$comment without $end") from None
            elif tok not in ("$dumpvars", "$dumpall", "$dumpon", "$dumpoff", "$end"):
                raise VcdError(f"unexpected {tok} after the header")
        elif c in "01xXzZ":
            _record(tok[1:], c, ident, known, now, times, levels)
        elif c in "bB":
            if pos >= n:
                raise VcdError(f"vector value {tok!r} without identifier")
            bits = tok[1:].lstrip("0") or "0"
            ref = tokens[pos]
            pos += 1
            if ref == ident and len(bits) > 1:
                raise VcdError(f"multi-bit value {tok!r} for 1-bit wire {wire!r}")
            if not re.fullmatch(r"[01xXzZ]+", bits):
                raise VcdError(f"bad vector value {tok!r}")
            _record(ref, bits[-1], ident, known, now, times, levels)
        elif c in "rR":
            pos += 1            # real-valued variable change: not ours
        else:
            raise VcdError(f"bad value change {tok!r}")
    if not times:
        raise VcdError(f"wire {wire!r} never has a value")
    t = np.asarray(times, dtype=np.int64)
    lv = np.asarray(levels, dtype=np.uint8)
    # Several changes at one timestamp: the last one holds.
    keep = np.append(t[1:] != t[:-1], True)
    t, lv = t[keep], lv[keep]
    change = np.concatenate(([True], lv[1:] != lv[:-1]))
    t, lv = t[change], lv[change]
    return VcdTrace(t * scale, lv, float(last_stamp * scale), wire)


def _record(ref, value, ident, known, now, times, levels):
    if ref not in known:
        raise VcdError(f"value change for undeclared identifier {ref!r}")
    if ref != ident:
        return
    if now is None:
        raise VcdError("value change before the first timestamp")
    times.append(now)
    levels.append(1 if value == "1" else 0)
