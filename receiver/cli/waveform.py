"""`vlp waveform`: the encoder's reference LED drive for one lamp ID, as a VCD file.

Exit codes: 0 written, 1 the VCD could not be written (an existing file is then left as it
was), 2 bad arguments (an ID that is not 0..255 in ASCII digits or 'none', a length or clock
error out of range).
"""
from __future__ import annotations

import argparse
import os
import re
import secrets
import stat
import sys
from pathlib import Path

from ..signal import protocol
from .numbers import ascii_float
from ..signal.vcd import write_vcd


def _lamp_id(text: str) -> int | None:
    if text.lower() == "none":
        return None
    # ASCII digits only: int() would take "1_7", " 17" or full-width digits.
    if not re.fullmatch(r"[0-9]{1,3}", text):
        raise argparse.ArgumentTypeError(f"ID must be 0..255 in ASCII digits or 'none', got {text!r}")
    value = int(text)
    if not 0 <= value < protocol.N_IDS:
        raise argparse.ArgumentTypeError(f"ID must be 0..255 or 'none', got {value}")
    return value


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--id", type=_lamp_id, required=True,
                   help="lamp ID 0..255, or 'none' for the unprovisioned idle square wave")
    p.add_argument("--seconds", type=ascii_float, default=0.1, help="recording length in s (default 0.1)")
    p.add_argument("--vcd", required=True, help="output VCD file (timescale 1 ns, wire 'led')")
    p.add_argument("--clock-error-ppm", type=ascii_float, default=0.0,
                   help="lamp oscillator error in ppm: chips last 50 us * (1 + ppm/1e6)")


def run(args) -> int:
    if not 0 < args.seconds <= 100:
        print(f"vlp waveform: --seconds must be in (0, 100], got {args.seconds}")
        return 2
    if not abs(args.clock_error_ppm) <= 1e5:        # NaN too
        print(f"vlp waveform: --clock-error-ppm must be within +-1e5, got {args.clock_error_ppm}")
        return 2
    chip_s = protocol.CHIP_S * (1 + args.clock_error_ppm * 1e-6)
    times, levels = protocol.waveform_edges(args.id, args.seconds, chip_s)
    label = "idle" if args.id is None else f"id={args.id}"
    try:
        _write_keeping_the_old_on_failure(
            args.vcd, lambda path: write_vcd(path, times, levels, end_s=args.seconds,
                                             comment=f"vlp waveform {label} chip_s={chip_s:.9g} "
                                                     f"protocol={protocol.PROTOCOL_VERSION}"))
    except OSError as e:
        print(f"vlp waveform: could not write {args.vcd}: {e.strerror or e}", file=sys.stderr)
        return 1
    print(f"wrote {args.vcd}: {label}, {args.seconds:g} s, {len(times)} edges")
    return 0


def _write_keeping_the_old_on_failure(out: str, write) -> None:
    """``write(path)`` into a temporary file next to OUT's target, renamed over it once
    complete: a full disk leaves an existing VCD as it was, not cut short.  Anything but a
    regular file (/dev/null, a FIFO) is written directly: renaming over it would replace it."""
    target = Path(os.path.realpath(out))
    try:
        st = os.stat(target)
    except FileNotFoundError:
        st = None
    if st is not None and not stat.S_ISREG(st.st_mode):
        write(out)
        return
    tmp = target.parent / f".{target.name}.{secrets.token_hex(4)}.tmp"
    try:
        write(tmp)
        if st is not None:
            os.chmod(tmp, stat.S_IMODE(st.st_mode))
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
