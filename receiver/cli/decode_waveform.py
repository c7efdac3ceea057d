"""`vlp decode-waveform`: decode a recorded (or reference) LED drive through the
rolling-shutter model at random phases, and report the success rate.

Exit codes: 0 the success rate is at least --min-rate and no other ID was decoded, 1 otherwise,
2 bad input: an argument out of range (NaN and infinities included; --trials over 10000, or
more than 1e9 simulated pixels in all), a missing, unreadable, malformed or too large (over
512 MiB) VCD, a device instead of a file, or a recording shorter than one image; 130
interrupted (Ctrl-C).
"""
from __future__ import annotations

import argparse
import math
import os
import re
import stat
import time
from collections import Counter

import numpy as np

from ..signal import protocol
from ..signal.decoder import decode_rows
from ..signal.rolling_shutter import disc_columns, render_row_profile
from ..signal.vcd import VcdError, parse_vcd_file
from .numbers import ascii_float, ascii_int


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.epilog = ("Each trial renders the lamp image's row profile at a random start time within "
                "the recording (shot and read noise, 8-bit pixels, a disc of --columns) and "
                "decodes it with the row-time prior.  Exit status: 0 when the success rate is "
                "at least --min-rate and no other ID was decoded, 1 otherwise, 2 on bad input "
                "(arguments out of range, --trials over 10000 or 1e9 simulated pixels in all, "
                "an unreadable, malformed or too large VCD, a recording shorter than one image), "
                "130 interrupted.")
    p.add_argument("vcd", help="VCD file with the LED drive (from `vlp waveform` or the harness)")
    p.add_argument("--wire", default="led", help="name of the LED wire in the VCD (default led)")
    p.add_argument("--row-time-us", type=ascii_float, required=True, help="true camera row time, us")
    p.add_argument("--exposure-us", type=ascii_float, default=1e6 / 12000,
                   help="exposure, us (default 1/12000 s = 83.3 us)")
    p.add_argument("--rows", type=ascii_int, required=True, help="rows of the lamp image")
    p.add_argument("--columns", type=ascii_float, default=None,
                   help="width of the lamp image in columns at its widest row (default = rows)")
    p.add_argument("--trials", type=ascii_int, default=100, help="random phases to decode (default 100)")
    p.add_argument("--seed", type=ascii_int, default=0, help="random seed (default 0)")
    p.add_argument("--prior-error", type=ascii_float, default=0.0,
                   help="the decoder's row-time prior is off by up to this fraction (uniform, "
                        "true = prior * (1 + err)); default 0")
    p.add_argument("--tolerance", type=ascii_float, default=0.2,
                   help="row-time tolerance given to the decoder (default 0.2)")
    p.add_argument("--gain-dn", type=ascii_float, default=180.0,
                   help="lamp on minus off, DN (default 180)")
    p.add_argument("--ambient-dn", type=ascii_float, default=20.0, help="background, DN (default 20)")
    p.add_argument("--read-noise-dn", type=ascii_float, default=2.0, help="read noise, DN (default 2)")
    p.add_argument("--electrons-per-dn", type=ascii_float, default=4.0,
                   help="shot noise scale (default 4)")
    p.add_argument("--start-us", type=ascii_float, default=0.0,
                   help="ignore the recording before this time (e.g. the lamp's boot), us")
    p.add_argument("--expect", default=None,
                   help="expected ID (or 'none'): success = decoding exactly that; default: "
                        "success = any ID, and all decodes must agree")
    p.add_argument("--min-rate", type=ascii_float, default=0.9,
                   help="exit 0 only when the success rate is at least this (default 0.9)")


def run(args) -> int:
    try:
        return _run(args)
    except KeyboardInterrupt:
        print("vlp decode-waveform: interrupted")
        return 130


def _read_trace(path: str, wire: str):
    """read_vcd with a bound: the file is read whole, so a device (/dev/zero) or a huge
    file would otherwise be read until memory runs out."""
    st = os.stat(path)
    if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode):
        raise VcdError(f"{path} is a device, not a VCD file")
    with open(path, "rb") as f:
        data = f.read(MAX_VCD_BYTES + 1)
    if len(data) > MAX_VCD_BYTES:
        raise VcdError(f"{path} is larger than {MAX_VCD_BYTES >> 20} MiB: not a recording this "
                       f"command can take (hil_sim record's longest is about half that)")
    return parse_vcd_file(data, path, wire)


def _run(args) -> int:
    err = _check(args)
    if err:
        print(f"vlp decode-waveform: {err}")
        return 2
    try:
        trace = _read_trace(args.vcd, args.wire)
    except (OSError, VcdError) as exc:
        print(f"vlp decode-waveform: {exc}")
        return 2
    if not (math.isfinite(trace.end_s) and trace.end_s < MAX_RECORDING_S):
        print(f"vlp decode-waveform: {args.vcd}: the recording ends at {trace.end_s:.3g} s, beyond "
              f"the {MAX_RECORDING_S:g} s this command takes (seconds that large no longer resolve "
              "a row time)")
        return 2
    row_s, exp_s = args.row_time_us * 1e-6, args.exposure_us * 1e-6
    start = max(args.start_us * 1e-6, float(trace.times_s[0]))
    last_t0 = trace.end_s - ((args.rows - 1) * row_s + exp_s)
    if last_t0 < start:
        print(f"vlp decode-waveform: the recording ({trace.end_s * 1e3:.6g} ms, from "
              f"{start * 1e3:.6g} ms) is shorter than one image of the lamp "
              f"({((args.rows - 1) * row_s + exp_s) * 1e3:.6g} ms)")
        return 2
    expect = None
    if args.expect is not None and args.expect.lower() != "none":
        expect = int(args.expect)           # _check: 1 to 3 ASCII digits
    rng = np.random.default_rng(args.seed)
    cols = disc_columns(args.rows, args.columns or args.rows)
    ids, reasons, chip_rows = Counter(), Counter(), []
    t_dec = 0.0
    for _ in range(args.trials):
        t0 = rng.uniform(start, last_t0)
        y = render_row_profile(trace.times_s, trace.levels, t0, row_s, exp_s, args.rows,
                               gain_dn=args.gain_dn, ambient_dn=args.ambient_dn, columns=cols,
                               read_noise_dn=args.read_noise_dn,
                               electrons_per_dn=args.electrons_per_dn, rng=rng)
        prior = row_s / (1 + rng.uniform(-args.prior_error, args.prior_error))
        t = time.perf_counter()
        res = decode_rows(y, prior, exp_s, row_time_tolerance=args.tolerance, weights=cols)
        t_dec += time.perf_counter() - t
        ids[res.lamp_id] += 1
        reasons[res.reason or "decoded"] += 1
        if res.lamp_id is not None:
            chip_rows.append(res.chip_rows)
    decoded = {k: v for k, v in ids.items() if k is not None}
    if args.expect is None:
        success = sum(decoded.values())
        agree = len(decoded) <= 1
    else:
        success = ids[expect]
        agree = all(k == expect for k in decoded)
    rate = success / args.trials
    print(f"{args.vcd}: {args.trials} trials, row time {args.row_time_us:g} us, exposure "
          f"{args.exposure_us:g} us, {args.rows} rows "
          f"(window {((args.rows - 1) * row_s + exp_s) / protocol.FRAME_S:.2f} frames)")
    for k, v in sorted(decoded.items()):
        print(f"  id {k}: {v}")
    for k, v in sorted(reasons.items()):
        print(f"  {k}: {v}")
    if chip_rows:
        cr = np.asarray(chip_rows)
        print(f"  chip length {np.median(cr):.4f} rows (row time "
              f"{protocol.CHIP_S / np.median(cr) * 1e6:.4f} us "
              f"if the lamp clock is exact), spread {np.std(cr):.2g} rows")
    print(f"  mean decode time {1e3 * t_dec / args.trials:.1f} ms")
    print(f"success rate {rate:.4f} ({success}/{args.trials})"
          + ("" if agree else "; IDs disagree"))
    return 0 if rate >= args.min_rate and agree else 1


# Times are float seconds: at 1e6 s (11.6 days, far longer than any recording) they still
# resolve 0.2 ns; at the 1e17 s of a 64-bit nanosecond stamp only 16 s.
MAX_RECORDING_S = 1e6
# The trials simulate every pixel of the lamp image: cap its size (a lamp in a 12 MP frame has
# ~1e5 pixels; 1e7 is ~80 MB per array).
MAX_PIXELS = 10_000_000
# Each trial renders and decodes one image (5-50 ms for a typical lamp): bound the run to
# minutes, not days.  A typo (--trials 1000000000) is an error, not a hang.
MAX_TRIALS = 10_000
MAX_PIXEL_TRIALS = 1_000_000_000
# The VCD is read whole; hil_sim record's longest recording (600 s) is about 250 MB.
MAX_VCD_BYTES = 512 << 20
_ID_TEXT = re.compile(r"[0-9]{1,3}")


def _check(args) -> str | None:
    """The first bad argument's message, or None.  NaN fails every comparison, so each range
    is written as the condition that must hold, with an explicit finiteness check."""
    def finite(x):
        return isinstance(x, (int, float)) and math.isfinite(x)

    if not (finite(args.row_time_us) and args.row_time_us > 0):
        return f"--row-time-us must be a positive number of us, got {args.row_time_us}"
    if not (finite(args.exposure_us) and args.exposure_us > 0):
        return f"--exposure-us must be a positive number of us, got {args.exposure_us}"
    if args.rows < 1:
        return f"--rows must be >= 1, got {args.rows}"
    if not 1 <= args.trials <= MAX_TRIALS:
        return f"--trials must be 1..{MAX_TRIALS}, got {args.trials}"
    if args.seed < 0:
        return f"--seed must be >= 0, got {args.seed}"
    if not 0 <= args.prior_error < 1 or not 0 <= args.tolerance < 1:
        return "--prior-error and --tolerance must be in [0, 1)"
    if args.columns is not None and not (finite(args.columns) and args.columns >= 1):
        return f"--columns must be a number >= 1, got {args.columns}"
    if args.rows * (args.columns or args.rows) > MAX_PIXELS:
        return (f"a lamp image of {args.rows} rows x {args.columns or args.rows:g} columns is too large "
                f"to simulate (at most {MAX_PIXELS:.0e} pixels)")
    if args.trials * args.rows * (args.columns or args.rows) > MAX_PIXEL_TRIALS:
        return (f"{args.trials} trials of a {args.rows} x {args.columns or args.rows:g} pixel lamp image "
                f"simulate more than {MAX_PIXEL_TRIALS:.0e} pixels in all (hours): use fewer --trials")
    for flag, value, low, strict in (("--gain-dn", args.gain_dn, 0.0, False),
                                     ("--ambient-dn", args.ambient_dn, 0.0, False),
                                     ("--read-noise-dn", args.read_noise_dn, 0.0, False),
                                     ("--electrons-per-dn", args.electrons_per_dn, 0.0, True)):
        if not (finite(value) and (value > low if strict else value >= low)):
            return f"{flag} must be a number {'>' if strict else '>='} {low:g}, got {value}"
    if not finite(args.start_us):
        return f"--start-us must be a number of us, got {args.start_us}"
    if not (finite(args.min_rate) and 0 <= args.min_rate <= 1):
        return f"--min-rate must be in [0, 1], got {args.min_rate}"
    if args.expect is not None and args.expect.lower() != "none":
        # ASCII digits only: int() would take "1_7", " 17" or full-width digits.
        if not _ID_TEXT.fullmatch(args.expect) or not int(args.expect) < protocol.N_IDS:
            return f"--expect must be an ID 0..255 in ASCII digits, or 'none'; got {args.expect!r}"
    return None
