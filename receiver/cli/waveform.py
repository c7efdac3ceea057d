"""`vlp waveform`: the encoder's reference LED drive for one lamp ID, as a VCD file.

Exit codes: 0 written, 1 the VCD could not be written, 2 bad arguments.
"""
from __future__ import annotations

import argparse
import sys

from ..signal import protocol
from ..signal.vcd import write_vcd


def _lamp_id(text: str) -> int | None:
    if text.lower() == "none":
        return None
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"ID must be 0..255 or 'none', got {text!r}") from None
    if not 0 <= value < protocol.N_IDS:
        raise argparse.ArgumentTypeError(f"ID must be 0..255 or 'none', got {value}")
    return value


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--id", type=_lamp_id, required=True,
                   help="lamp ID 0..255, or 'none' for the unprovisioned idle square wave")
    p.add_argument("--seconds", type=float, default=0.1, help="recording length in s (default 0.1)")
    p.add_argument("--vcd", required=True, help="output VCD file (timescale 1 ns, wire 'led')")
    p.add_argument("--clock-error-ppm", type=float, default=0.0,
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
        write_vcd(args.vcd, times, levels, end_s=args.seconds,
                  comment=f"vlp waveform {label} chip_s={chip_s:.9g} "
                          f"protocol={protocol.PROTOCOL_VERSION}")
    except OSError as e:
        print(f"vlp waveform: could not write {args.vcd}: {e}", file=sys.stderr)
        return 1
    print(f"wrote {args.vcd}: {label}, {args.seconds:g} s, {len(times)} edges")
    return 0
