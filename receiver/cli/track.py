"""`vlp track`: position, attitude and focal length over a video, not one photo at a time.

    vlp track walk.avi --db lamps.db --camera phone.json --out track.jsonl
    vlp track frames/*.jpg --fps 30 --db lamps.db --camera phone.json --causal
    vlp track frames/*.jpg --times times.csv --db lamps.db --camera phone.json --write-profile

INPUT: one video (mp4, avi, mkv, ...; each frame's time from the container) or image files in
time order with --fps or --times (a CSV of ``file,t_s``).  Writes one JSON line per frame:
every field of `vlp locate` for the frame's own fix (solved with the focal length the stream
has taught so far), plus ``t_s``, ``frame`` and ``track``: the tracked position, velocity,
attitude and rates, f, their sigmas, and how the frame was used (started, fused, outlier,
restarted, coasting, lost, bad_timestamp; receiver.track.tracker).  By default the track is
smoothed over the whole stream (each frame solved again with the final f); --causal gives
the real-time (filtered) one as each frame arrived.  A coasting frame has a position with a
growing sigma but no fix of its own; a lost frame has no position at all.

How good it is (reports/track, simulated 2016x1512 walks, seeds 0-2): without any focal
length the smoothed track of a near-level walk with a wrist tilt every half second has a fix
of its own on every frame after the first second, 0.3-0.6 cm median error, 0.07-0.14 deg
median attitude error and f within 0.4 %; the causal one has 1.4-15 cm median error: it
follows the tilted frames' own f (10-20 % wide) until its first fixed-lag refresh that fits
(3-5 tilts in, 1.2-2.2 s), and 0.7-1.3 cm after it.  The camera's motion during each readout
is undone (--no-motion-model to compare): on a turning walk it cuts the smoothed median error
from 1.5-2.2 cm to 0.2-0.6 cm and turns ~15 % of frames with a fix into 100 %.

--write-profile stores the focal length learned from the stream in the --camera file as its
``focal_px_prior`` (mean, sigma), and the row time its lamps measured if it differs from the
file's, so the next run starts calibrated.  --annotate-video writes
each frame with its lamps and the tracked pose drawn on it (codec by suffix: .avi MJPEG,
.mkv FFV1, .mp4 MPEG-4).  Progress goes to stderr.

Exit codes: 0 done (the track has at least one fused frame), 1 no frame could be located,
2 usage, 3 bad input (camera file, database, video or image list, times CSV), 5 an output
could not be written.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

from .numbers import ascii_float

EXIT_OK = 0
EXIT_NO_TRACK = 1
EXIT_USAGE = 2
EXIT_BAD_INPUT = 3
EXIT_WRITE = 5


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("inputs", nargs="+", metavar="INPUT", help="a video file, or image files in time order")
    parser.add_argument("--db", required=True, metavar="LAMPS.db", help="lamp database")
    parser.add_argument("--camera", required=True, metavar="CAMERA.json", help="camera profile")
    parser.add_argument("--fps", type=ascii_float, default=None, help="frame rate of image files (frame k at k/fps s)")
    parser.add_argument("--times", metavar="TIMES.csv", help="image files' times: file,t_s per line")
    parser.add_argument("--out", metavar="TRACK.jsonl", help="where the JSON lines go (default: stdout)")
    parser.add_argument("--causal", action="store_true",
                        help="the real-time track (each frame filtered as it came), not the smoothed one")
    parser.add_argument("--no-motion-model", action="store_true",
                        help="treat every frame as taken at rest (no correction of the motion during the readout)")
    parser.add_argument("--write-profile", action="store_true",
                        help="store the focal length learned from the stream in the --camera file")
    parser.add_argument("--annotate-video", metavar="OUT.avi", help="write the frames with lamps and pose drawn")


def _error(code: int, message: str) -> int:
    print(f"vlp track: {message}", file=sys.stderr)
    return code


def run(args) -> int:
    from ..camera.profile import ProfileError, load_profile, profile_to_dict
    from ..lampdb import LampDB, LampDBError
    from ..track import Tracker
    from ..track.source import SourceError, open_frames

    if args.fps is not None and not (math.isfinite(args.fps) and args.fps > 0):
        return _error(EXIT_USAGE, f"--fps must be a positive number, got {args.fps}")
    if args.annotate_video and Path(args.annotate_video).suffix.lower() not in (".avi", ".mkv", ".mp4"):
        return _error(EXIT_USAGE, f"--annotate-video {args.annotate_video}: end it in .avi, .mkv or .mp4")
    try:
        profile = load_profile(args.camera)
    except ProfileError as e:
        return _error(EXIT_BAD_INPUT, f"bad --camera file: {e}")
    try:
        frames = open_frames(args.inputs, args.fps, args.times)
    except SourceError as e:
        return _error(EXIT_BAD_INPUT, str(e))
    try:
        db = LampDB(args.db, create=False)
    except LampDBError as e:
        return _error(EXIT_BAD_INPUT, f"bad --db file: {e}")

    tracker = Tracker(db, profile, motion_model=not args.no_motion_model)
    annotate = _VideoAnnotation(args.annotate_video) if args.annotate_video else None
    with db:
        try:
            for frame in frames:
                # An image that did not load goes in by its path: locate names what is wrong with it.
                image = frame.image if frame.image is not None else frame.path
                tracked = tracker.update(image, frame.t_s, source=frame.source)
                if annotate is not None and frame.image is not None:
                    annotate.add(frame.image, tracked)
                if (frame.index + 1) % 10 == 0:
                    print(f"vlp track: {frame.index + 1} frames, {tracked.use}", file=sys.stderr, flush=True)
        except SourceError as e:
            return _error(EXIT_BAD_INPUT, str(e))
        except OSError as e:
            return _error(EXIT_WRITE, f"--annotate-video: {e}")
        finally:
            if annotate is not None:
                annotate.close()
        result = tracker.frames if args.causal else tracker.smoothed()
    code = EXIT_OK if any(fr.use in ("started", "fused", "restarted") for fr in result) else EXIT_NO_TRACK
    try:
        out = open(args.out, "w") if args.out else sys.stdout
    except OSError as e:
        return _error(EXIT_WRITE, f"--out {args.out}: {e.strerror or e}")
    try:
        for fr in result:
            out.write(json.dumps(fr.to_json(), allow_nan=False) + "\n")
        out.flush()
    except BrokenPipeError:               # `vlp track ... | head`: the reader has gone
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except OSError as e:
        return _error(EXIT_WRITE, f"--out {args.out}: {e.strerror or e}")
    finally:
        if out is not sys.stdout:
            out.close()
    if args.write_profile:
        learned = tracker.learned_profile()
        if learned is None:
            print("vlp track: the stream did not fix the focal length and measured the profile's row time; "
                  "--camera left as it was", file=sys.stderr)
        else:
            tmp = Path(args.camera).with_suffix(".json.tmp")
            try:
                tmp.write_text(json.dumps(profile_to_dict(learned), indent=1) + "\n")
                os.replace(tmp, args.camera)
            except OSError as e:
                return _error(EXIT_WRITE, f"--write-profile {args.camera}: {e.strerror or e}")
            wrote = []
            if learned.focal_px_prior != profile.focal_px_prior:
                f, s = learned.focal_px_prior
                wrote.append(f"focal_px_prior {f:.1f} +- {s:.1f} px")
            if learned.row_time_s != profile.row_time_s:
                wrote.append(f"row_time_us {learned.row_time_s * 1e6:.4f} (was {profile.row_time_s * 1e6:.4f})")
            print(f"vlp track: wrote {', '.join(wrote)} to {args.camera}", file=sys.stderr)
    return code


class _VideoAnnotation:
    """Each frame with its lamps and the tracked pose drawn (receiver.image.annotate)."""

    def __init__(self, path: str):
        self.path, self.writer = path, None

    def add(self, image, tracked) -> None:
        import cv2
        from ..image.annotate import draw
        from ..walk import video_writer
        picture = draw(image, tracked.fix)
        if self.writer is None:
            self.writer = video_writer(self.path, 30.0, (picture.shape[1], picture.shape[0]), colour=True)
        line = f"t {tracked.t_s:.3f} s  track: {tracked.use}"
        if tracked.has_position:
            line += "  x y z " + " ".join(f"{v:.3f}" for v in tracked.position_m) + " m"
        cv2.putText(picture, line, (10, picture.shape[0] - 20), cv2.FONT_HERSHEY_SIMPLEX,
                    max(picture.shape[1] / 2000, 0.5), (0, 255, 255), 2, cv2.LINE_AA)
        self.writer.write(picture)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.release()
