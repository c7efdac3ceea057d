"""`vlp simulate-walk`: render a walk under the lamps as a video, with per-frame ground truth.

    vlp simulate-walk walk.avi --walk near-level --db lamps.db
    vlp simulate-walk turn.avi --walk turning --no-motion          # every frame taken at rest
    vlp simulate-walk mine.mkv --trajectory traj.csv --profile phone.json --focal-px 1500

Writes the video (codec by suffix: .avi MJPEG, .mkv lossless FFV1, .mp4 MPEG-4) and
``<stem>.truth.jsonl`` beside it: per frame its time, the camera's pose and focal length, and
each lamp's ID and whether it is in view.  --walk is one of receiver.walk's (paper,
near-level, turning: the ten lamps of the paper's dynamic experiment unless --db/--lamps);
--trajectory a CSV of t_s,x_m,y_m,z_m,pitch_deg,roll_deg,azimuth_deg.  --write-trajectory
samples the walk into such a CSV.  The camera moves during each frame's readout (rolling
shutter) unless --no-motion.  Default camera: 2016x1512, row time 11 us, f 1500 px.

Exit codes: 0 written, 1 could not write the files, 2 usage, 3 bad input (profile, database,
lamps, trajectory).
"""
from __future__ import annotations

import argparse
import json
import math
import sys

from .numbers import ascii_float, ascii_int, range_error

EXIT_OK = 0
EXIT_WRITE = 1
EXIT_USAGE = 2
EXIT_BAD_INPUT = 3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..walk import WALKS
    parser.add_argument("out", metavar="OUT.avi", help="video to write (.avi, .mkv or .mp4)")
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--walk", choices=tuple(WALKS), default="near-level", help="a built-in walk (default: %(default)s)")
    src.add_argument("--trajectory", metavar="TRAJ.csv", help="the camera's trajectory as a CSV")
    parser.add_argument("--profile", metavar="PROFILE.json", help="camera profile (default: 2016x1512, 11 us rows)")
    parser.add_argument("--focal-px", type=ascii_float, default=None, help="focal length (default: the profile's, else 1500)")
    lamps = parser.add_mutually_exclusive_group()
    lamps.add_argument("--db", metavar="LAMPS.db", help="take every lamp from a lamp database")
    lamps.add_argument("--lamps", metavar="LAMPS.json", help='JSON list of {"id": .., "position_m": [x, y, z]}')
    parser.add_argument("--fps", type=ascii_float, default=30.0, help="frame rate (default: %(default)s)")
    parser.add_argument("--frames", type=ascii_int, default=None, help="at most this many frames")
    parser.add_argument("--seed", type=ascii_int, default=0, help="seed of the walk's sway, clock phases and noise")
    parser.add_argument("--no-motion", action="store_true", help="render each frame from one pose (no rolling-shutter motion)")
    parser.add_argument("--write-trajectory", metavar="TRAJ.csv", help="also write the walk, sampled at 100 Hz, as CSV")


def _error(code: int, message: str) -> int:
    print(f"vlp simulate-walk: {message}", file=sys.stderr)
    return code


def run(args) -> int:
    import numpy as np
    from .. import walk
    from ..camera.profile import ProfileError, default_profile, load_profile
    from ..lampdb import LampDB, LampDBError

    if not (math.isfinite(args.fps) and 0 < args.fps <= 1000):
        return _error(EXIT_USAGE, f"--fps must be in (0, 1000], got {args.fps}")
    if args.frames is not None and args.frames < 1:
        return _error(EXIT_USAGE, f"--frames must be at least 1, got {args.frames}")
    if args.focal_px is not None and not (math.isfinite(args.focal_px) and args.focal_px > 0):
        return _error(EXIT_USAGE, f"--focal-px must be a positive number, got {args.focal_px}")
    if bad := range_error("--seed", args.seed, 0):
        return _error(EXIT_USAGE, bad)
    if args.out[-4:].lower() not in walk.CODECS:
        return _error(EXIT_USAGE, f"{args.out}: the video must end in {', '.join(walk.CODECS)}")
    try:
        profile = load_profile(args.profile) if args.profile else default_profile(2016, 1512)
        path = walk.read_trajectory(args.trajectory) if args.trajectory else walk.walk_by_name(args.walk, args.seed)
        if args.db:
            with LampDB(args.db, create=False) as db:
                lamps = db.all()
        elif args.lamps:
            with open(args.lamps) as fh:
                lamps = json.load(fh)
        else:
            lamps = walk.TEN_LAMPS
        from ..simulate import as_sim_lamps
        lamps = as_sim_lamps(lamps)
    except (ProfileError, walk.TrajectoryError, LampDBError, OSError, ValueError, TypeError) as e:
        return _error(EXIT_BAD_INPUT, str(e))
    f = args.focal_px or profile.best_focal_px() or 1500.0
    if args.write_trajectory:
        try:
            walk.write_trajectory(args.write_trajectory, path, np.arange(0.0, path.duration_s, 0.01))
        except OSError as e:
            return _error(EXIT_WRITE, f"--write-trajectory: {e.strerror or e}")
    frames = walk.render_walk(path, lamps, profile, f, args.fps, seed=args.seed, motion=not args.no_motion,
                              n_frames=args.frames)
    try:
        n = walk.write_video(args.out, frames, args.fps,
                             progress=lambda k: print(f"vlp simulate-walk: {k} frames", file=sys.stderr)
                             if k % 10 == 0 else None)
    except OSError as e:
        return _error(EXIT_WRITE, str(e))
    print(f"wrote {args.out} ({n} frames) and {walk.truth_path_for(args.out)}")
    return EXIT_OK
