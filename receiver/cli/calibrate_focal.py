"""`vlp camera calibrate-focal`: the camera's focal length from several photos of the lamps.

    vlp camera calibrate-focal IMG_01.jpg ... IMG_12.jpg --camera phone.json --db lamps.db --write

Each photo is located as by ``vlp locate`` (its lamps detected, fitted, decoded and looked up);
then one focal length is fitted to all of them together with every photo's pose and every
lamp's tilt and survey offset (receiver.pose.focal_calibration). A single photo's f is only as good
as the lamps are level (a 1 deg tilt costs percents); over photos from several places the tilts
separate from f. Take them from different spots and angles (tilted 10 deg or more: a level
camera sees no f at all). ``--write`` stores the result as the profile's ``focal_px``.

Exit codes: 0 ok, 1 could not write the profile, 3 bad input (profile, database or an image),
4 too few usable photos.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from .numbers import ascii_float

EXIT_OK, EXIT_WRITE, EXIT_BAD_INPUT, EXIT_TOO_FEW = 0, 1, 3, 4


def add_parser(sub) -> None:
    from . import exit_codes
    c = sub.add_parser("calibrate-focal", help="fit the focal length to several photos of the lamps",
                       description="Fit one focal length to several photos of identified lamps (with "
                                   "every photo's pose and every lamp's tilt), and optionally write it "
                                   "into the profile.",
                       epilog=exit_codes(__doc__))
    c.add_argument("images", nargs="+", metavar="IMAGE", help="photos (same camera mode), three or more")
    c.add_argument("--camera", required=True, metavar="camera.json", help="camera profile")
    c.add_argument("--db", default="lamps.db", metavar="PATH", help="lamp database (default: lamps.db)")
    c.add_argument("--gamma", type=ascii_float, default=None,
                   help="display gamma of the JPEGs (default: the profile's)")
    c.add_argument("--write", action="store_true", help="write the fitted focal_px into the profile")


def _err(msg: str) -> None:
    print(f"vlp camera: {msg}", file=sys.stderr)


def run(args) -> int:
    from dataclasses import replace

    from ..camera.profile import ProfileError, load_profile
    from ..pose.focal_calibration import CalibrationError, calibrate_focal
    from ..lampdb import LampDB, LampDBError
    from ..locate import (STATUS_EMPTY, STATUS_IMAGE_NOT_FOUND, STATUS_SIZE_MISMATCH, STATUS_TRUNCATED,
                          STATUS_UNREADABLE, locate)
    from ..pose import CameraModel

    if args.gamma is not None and not (math.isfinite(args.gamma) and args.gamma > 0):
        _err(f"--gamma must be positive, got {args.gamma}")
        return EXIT_BAD_INPUT
    path = Path(args.camera)
    try:
        profile = load_profile(path)
    except ProfileError as e:
        _err(f"bad --camera file: {e}")
        return EXIT_BAD_INPUT
    if profile.focal_px is not None:
        print(f"the profile's focal_px ({profile.focal_px:g} px) is set aside: the photos decide")
        profile = replace(profile, focal_px=None)
    try:
        db = LampDB(args.db, create=False)
    except LampDBError as e:
        _err(f"bad --db file: {e}")
        return EXIT_BAD_INPUT
    frames, bad_input = [], False
    with db:
        for img in args.images:
            fix = locate(img, db, profile, gamma=args.gamma)
            used = [r for r in fix.lamps if r.used]
            if fix.status in (STATUS_IMAGE_NOT_FOUND, STATUS_EMPTY, STATUS_TRUNCATED, STATUS_UNREADABLE,
                              STATUS_SIZE_MISMATCH):
                _err(f"{img}: {fix.status}: {fix.message}")
                bad_input = True
                continue
            if len(used) < 2:
                print(f"{img}: left out ({fix.status}: {fix.message})")
                continue
            single = f"{fix.focal_px:.1f} px ({fix.focal_source})" if fix.ok else f"none ({fix.status})"
            print(f"{img}: lamps {', '.join(str(r.id) for r in used)}; this photo alone: f {single}")
            frames.append([r.observation() for r in used])
    try:
        cal = calibrate_focal(frames, CameraModel.from_profile(profile))
    except CalibrationError as e:
        _err(f"{e} (photograph two or more lamps from different places, tilted 10 deg or more)")
        return EXIT_BAD_INPUT if bad_input else EXIT_TOO_FEW
    singles = [f for f in cal.single_frame_focal_px if math.isfinite(f)]
    spread = (f"; photos that fix f alone: {min(singles):.1f}..{max(singles):.1f} px" if singles else "")
    print(f"focal_px = {cal.focal_px:.2f} +- {cal.focal_sigma_px:.2f} (1 sigma) from {cal.frames_used} photos{spread}")
    if cal.misfit > 3.0:
        print(f"warning: the photos disagree {math.sqrt(cal.misfit):.1f}x more than their edge noise (sigma widened "
              f"to match): an uncalibrated lens distortion? a moved lamp?", file=sys.stderr)
    for lamp_id, tilt in cal.lamp_tilt_rad.items():
        print(f"  lamp {lamp_id}: tilt {math.degrees(math.hypot(*tilt)):.2f} deg toward "
              f"{math.degrees(math.atan2(tilt[1], tilt[0])):.0f} deg from +x (world)")
    if args.write:
        try:
            d = json.loads(path.read_text())
            d["focal_px"] = round(cal.focal_px, 2)
            path.write_text(json.dumps(d, indent=2) + "\n")
        except OSError as e:
            _err(f"could not write {path}: {e}")
            return EXIT_WRITE
        print(f"wrote focal_px = {d['focal_px']} into {path}")
    return EXIT_BAD_INPUT if bad_input else EXIT_OK
