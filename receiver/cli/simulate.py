"""`vlp simulate`: render a synthetic phone photo of blinking lamps, with ground truth.

    vlp simulate frame.jpg --pitch 30 --roll 10 --seed 1
    vlp simulate frame.jpg --profile phone.json --focal-px 3100 --db lamps.db --position 0.3 0 0.5

Writes the JPEG and ``<stem>.truth.json`` beside it (camera pose, focal length, each
lamp's ID, clock phase t0 and exact image conic in pixels).  Without --lamp/--lamps/--db
it renders the paper's two lamps: ID 17 at (0, 0, 2.5) m and ID 42 at (0.6, 0, 2.5) m.

Exit codes: 0 written, 1 could not write the files, 2 usage, 3 bad input (profile, database,
VCD or a value).
"""
from __future__ import annotations

import argparse
import json
import math
import sys

from .. import simulate
from ..camera.profile import ProfileError, default_profile, load_profile
from ..lampdb import POSITION_LIMIT_M, RADIUS_MAX_M, LampDBError, parse_decimal, parse_lamp_id
from .numbers import ascii_float, ascii_int, range_error

EXIT_OK = 0
EXIT_WRITE = 1
EXIT_BAD_INPUT = 3

DEFAULT_LAMPS = [(17, (0.0, 0.0, 2.5)), (42, (0.6, 0.0, 2.5))]
PRESETS = {"default": simulate.RenderOptions, "real-luminaire": simulate.real_luminaire_options,
           "real-ring": simulate.ring_luminaire_options, "real-bulb": simulate.bulb_options}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", metavar="OUT.jpg", help="image to write (JPEG; .png also works)")
    parser.add_argument("--profile", metavar="PROFILE.json",
                        help="camera profile (default: 4032x3024, row time 11 us, exposure 83 us)")
    parser.add_argument("--focal-px", type=ascii_float, default=None,
                        help="focal length in pixels (default: the profile's, else 3000)")
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--lamp", nargs=4, action="append", metavar=("ID", "X", "Y", "Z"),
                     help="a lamp: ID (0..255) and centre in metres, world frame; repeatable")
    src.add_argument("--lamps", metavar="LAMPS.json",
                     help='JSON list of {"id": .., "position_m": [x, y, z], "radius_m": ..}')
    src.add_argument("--db", metavar="LAMPS.db", help="take every lamp from a lamp database")
    parser.add_argument("--radius", type=ascii_float, default=simulate.LAMP_RADIUS_M,
                        help="lamp radius in metres for --lamp (default: %(default)s)")
    parser.add_argument("--position", nargs=3, type=ascii_float, default=(0.3, 0.0, 0.5),
                        metavar=("X", "Y", "Z"), help="camera optical centre, metres (default: 0.3 0 0.5)")
    parser.add_argument("--pitch", type=ascii_float, default=0.0, help="degrees (docs/conventions.md)")
    parser.add_argument("--roll", type=ascii_float, default=0.0, help="degrees")
    parser.add_argument("--azimuth", type=ascii_float, default=0.0, help="degrees")
    parser.add_argument("--seed", type=ascii_int, default=0, help="random seed (clock phases, clutter, noise)")
    parser.add_argument("--quality", type=ascii_int, default=90, help="JPEG quality (default: %(default)s)")
    parser.add_argument("--gamma", type=ascii_float, default=1.0, help="display gamma of the output (default: linear)")
    parser.add_argument("--no-clutter", action="store_true", help="no window or reflection")
    parser.add_argument("--preset", choices=tuple(PRESETS), default="default",
                        help="image model: our flat bright disc (default), or what real LED "
                             "luminaires look like in a short exposure: dim rims (5-20 DN), a "
                             "centre hotspot ~5x brighter, a near-black background, dim windows, "
                             "steady lamps and 2-5 kHz tone lamps (real-luminaire); the same with "
                             "a ring of 12 LED spots instead of the hotspot (real-ring), or small "
                             "bulbs' saturated core (real-bulb; give --radius ~0.015)")
    parser.add_argument("--vcd", action="append", default=[], metavar="ID=FILE.vcd",
                        help="take lamp ID's stripes from a recorded LED waveform (e.g. from "
                             "python -m hil_sim record) instead of the encoder; repeatable")


def _range_error(args) -> str | None:
    """The first numeric argument out of its range, as a message naming it; None if all fit."""
    checks = [("--quality", args.quality, 1, 100), ("--seed", args.seed, 0, None),
              ("--gamma", args.gamma, 0, None, True), ("--focal-px", args.focal_px, 0, None, True),
              ("--radius", args.radius, 0, RADIUS_MAX_M, True)]
    checks += [("--position", v, -POSITION_LIMIT_M, POSITION_LIMIT_M) for v in args.position]
    checks += [(f"--{name}", getattr(args, name), -360, 360) for name in ("pitch", "roll", "azimuth")]
    return next((msg for flag, value, low, high, *open_ in checks
                 if (msg := range_error(flag, value, low, high, low_open=bool(open_)))), None)


def _lamps(args):
    if args.lamp:
        out = []
        for lamp_id, x, y, z in args.lamp:
            try:
                centre = tuple(parse_decimal(v, "--lamp coordinate") for v in (x, y, z))
                out.append(simulate.SimLamp(parse_lamp_id(lamp_id), centre, args.radius))
            except ValueError as e:
                raise ValueError(f"--lamp wants an ID 0..255 and three numbers in metres, got "
                                 f"{lamp_id} {x} {y} {z} ({e})") from None
            if any(abs(v) > POSITION_LIMIT_M for v in centre):
                raise ValueError(f"--lamp {lamp_id}: its centre must be within +-{POSITION_LIMIT_M:g} m")
        return out
    if args.lamps:
        with open(args.lamps) as fh:
            return json.load(fh)
    if args.db:
        from ..lampdb import LampDB
        with LampDB(args.db, create=False) as db:
            return db.all()
    return DEFAULT_LAMPS


def _recordings(specs: list[str]) -> dict:
    """``["17=a.vcd", ...]`` -> {17: VcdTrace}."""
    from ..signal.vcd import read_vcd
    out = {}
    for spec in specs:
        lamp_id, sep, path = spec.partition("=")
        try:
            lamp_id = parse_lamp_id(lamp_id)
        except ValueError:
            raise ValueError(f"--vcd wants ID=FILE.vcd with an ID 0..255, got {spec!r}") from None
        if not sep:
            raise ValueError(f"--vcd wants ID=FILE.vcd, got {spec!r}")
        out[lamp_id] = read_vcd(path)
    return out


def run(args) -> int:
    try:
        bad = _range_error(args)
        if bad:
            raise ValueError(bad)
        profile = load_profile(args.profile) if args.profile else default_profile()
        focal = args.focal_px or profile.best_focal_px() or 3000.0
        lamps = simulate.as_sim_lamps(_lamps(args))
        import cv2
        if not cv2.haveImageWriter(str(args.out)):     # checked before minutes of rendering
            raise ValueError(f"{args.out}: not an image name OpenCV can write (end it with .jpg or .png)")
    except (ProfileError, LampDBError, ValueError, OSError, KeyError, TypeError) as e:
        print(f"vlp simulate: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        recordings = _recordings(args.vcd)
    except (ValueError, OSError) as e:
        print(f"vlp simulate: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    opts = PRESETS[args.preset](jpeg_quality=args.quality, gamma=args.gamma, clutter=not args.no_clutter)
    try:
        truth = simulate.simulate_to_files(
            args.out, lamps, profile, focal, args.position,
            pitch=math.radians(args.pitch), roll=math.radians(args.roll),
            azimuth=math.radians(args.azimuth), seed=args.seed, options=opts,
            recordings=recordings)
    except ValueError as e:
        print(f"vlp simulate: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as e:
        print(f"vlp simulate: {e}", file=sys.stderr)
        return EXIT_WRITE
    print(f"wrote {args.out} and {simulate.truth_path_for(args.out)}")
    for lamp in truth["lamps"]:
        if "ellipse" in lamp:
            e = lamp["ellipse"]
            print(f"  lamp {lamp['id']}: {lamp['in_frame']}, centre ({e['centre_px'][0]:.2f}, "
                  f"{e['centre_px'][1]:.2f}) px, semi-axes {e['semi_axes_px'][0]:.2f} x "
                  f"{e['semi_axes_px'][1]:.2f} px")
        else:
            print(f"  lamp {lamp['id']}: {lamp['in_frame']}")
    return EXIT_OK
