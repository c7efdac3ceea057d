"""A walk under the lamps as a video: camera trajectories and their frames, with ground truth.

A :class:`Walk` is the camera's pose as a function of time: ``pose(t)`` for times t (s, array)
gives the optical centre (n, 3, world frame, m) and R_world_from_camera (n, 3, 3) as in
docs/conventions.md.  Three walks come built in (:data:`WALKS`), all under the ten lamps of
the paper's dynamic experiment (:data:`TEN_LAMPS`, Figs. 7-8), phone at hand height, face up:

- ``paper``: Fig. 8's straight line between the two rows with natural sway;
- ``near-level``: the same line held near level as people walk with a phone (small sway), with
  a brief wrist tilt of ~12 deg every third of a second: the frames that can fix f;
- ``turning``: a faster walk on an S-curve, turning up to ~100 deg/s, so the camera moves and
  turns noticeably while one frame is read out (``simulate.render``'s ``motion``).

Any other walk comes as a CSV (:func:`read_trajectory`: t_s, x_m, y_m, z_m, pitch_deg,
roll_deg, azimuth_deg), interpolated with cubic splines.  :func:`render_walk` renders the frames
(each band of readout lines from the pose at its exposure time unless ``motion=False``) and
:func:`write_video` stores them; the truth goes beside as JSON lines (:func:`truth_path_for`).
Frame time t is the exposure start of the frame's middle readout line.
"""
from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np
from scipy.interpolate import CubicSpline

from . import simulate
from .camera.profile import CameraProfile
from .geometry.attitude import euler_from_rotation, rotations_from_euler
from .signal import protocol

CEILING_Z = 2.5
TEN_LAMPS = [(20 + 10 * r + k, (x, y, CEILING_Z)) for r, y in enumerate((0.0, 1.2))
             for k, x in enumerate((0.0, 0.6, 1.2, 1.8, 2.4))]
HAND_Z = 1.2
TRAJECTORY_FIELDS = ("t_s", "x_m", "y_m", "z_m", "pitch_deg", "roll_deg", "azimuth_deg")
# Codec per video suffix: MJPEG keeps each frame a JPEG (as a phone's photo), FFV1 is lossless.
CODECS = {".avi": "MJPG", ".mkv": "FFV1", ".mp4": "mp4v"}


class TrajectoryError(ValueError):
    """A trajectory file that cannot be read (names the line and field)."""


@dataclass(frozen=True)
class Walk:
    """A camera trajectory: ``euler(t)`` -> (n, 3) pitch, roll, azimuth (rad) and ``centre(t)``
    -> (n, 3) world m, for times t (s) in [0, ``duration_s``]."""

    name: str
    duration_s: float
    centre: Callable[[np.ndarray], np.ndarray]
    euler: Callable[[np.ndarray], np.ndarray]

    def pose(self, t) -> tuple[np.ndarray, np.ndarray]:
        """(positions (n, 3) world m, R_world_from_camera (n, 3, 3)) at times ``t`` (s)."""
        t = np.atleast_1d(np.asarray(t, float))
        return self.centre(t), rotations_from_euler(self.euler(t))


def _line_walk(name: str, speed_m_s: float, sway: float, tilt_deg: float, tilt_every_s: float,
               seed: int) -> Walk:
    """Along x from -0.3 to 2.7 m at y = 0.6 m between the lamp rows, azimuth 90 deg (the long
    side across the rows): a step-frequency bob and pitch wobble, a stride-frequency lateral
    sway and roll, scaled by ``sway``; every ``tilt_every_s`` a wrist tilt of ``tilt_deg``
    (raised cosine over 0.3 s, alternating pitch and roll)."""
    rng = np.random.default_rng([seed, 14])
    phase = rng.uniform(0, 2 * math.pi, 6)
    step_hz = 1.8 * speed_m_s / 1.2             # ~1.8 steps per second at 1.2 m/s
    x0, x1 = -0.3, 2.7
    duration = (x1 - x0) / speed_m_s

    def centre(t):
        w = 2 * math.pi * step_hz * t
        return np.column_stack([x0 + speed_m_s * t,
                                0.6 + sway * 0.03 * np.sin(w / 2 + phase[0]),
                                HAND_Z + sway * 0.02 * np.sin(w + phase[1])])

    def euler(t):
        w = 2 * math.pi * step_hz * t
        pitch = sway * np.radians(4.0) * np.sin(w + phase[2])
        roll = sway * np.radians(3.0) * np.sin(w / 2 + phase[3])
        az = np.radians(90.0) + sway * np.radians(2.0) * np.sin(w / 3 + phase[4])
        if tilt_deg > 0:
            k = np.floor(t / tilt_every_s)
            s = t - (k + 0.5) * tilt_every_s             # tilts centred between the marks
            bump = np.where(np.abs(s) < 0.15, 0.5 * (1 + np.cos(np.pi * s / 0.15)), 0.0)
            amp = np.radians(tilt_deg) * bump
            pitch = pitch + np.where(k % 2 == 0, amp, 0.0)
            roll = roll + np.where(k % 2 == 1, amp, 0.0)
        return np.column_stack([pitch, roll, az])

    return Walk(name, duration, centre, euler)


def _turning_walk(seed: int) -> Walk:
    """An S-curve at 1.5 m/s under the lamps: the heading swings +-45 deg at 0.35 Hz (~100 deg/s
    peak turn rate) with a brisk pitch and roll wobble."""
    rng = np.random.default_rng([seed, 15])
    phase = rng.uniform(0, 2 * math.pi, 3)
    speed, f_turn = 1.5, 0.35
    duration = 2.0

    def heading(t):
        return np.radians(45.0) * np.sin(2 * math.pi * f_turn * t + phase[0])

    # The path's x, y: the heading integrated on a fine grid, interpolated at t.
    grid = np.linspace(0.0, duration, 2001)
    h = heading(grid)
    dx = np.r_[0, np.cumsum(np.cos(h[1:]) * np.diff(grid))] * speed
    dy = np.r_[0, np.cumsum(np.sin(h[1:]) * np.diff(grid))] * speed

    def centre(t):
        return np.column_stack([-0.3 + np.interp(t, grid, dx), 0.6 + 0.25 * np.interp(t, grid, dy),
                                HAND_Z + 0.02 * np.sin(2 * math.pi * 2.2 * t)])

    def euler(t):
        w = 2 * math.pi * 2.2 * t
        return np.column_stack([np.radians(6.0) * np.sin(w + phase[1]), np.radians(5.0) * np.sin(w / 2 + phase[2]),
                                np.radians(90.0) + heading(t)])

    return Walk("turning", duration, centre, euler)


WALKS = {
    "paper": lambda seed=0: _line_walk("paper", 1.2, 1.0, 0.0, 1.0, seed),
    "near-level": lambda seed=0: _line_walk("near-level", 1.2, 0.5, 10.0, 0.5, seed),
    "turning": _turning_walk,
}


def walk_by_name(name: str, seed: int = 0) -> Walk:
    if name not in WALKS:
        raise ValueError(f"unknown walk {name!r} (choose from {', '.join(WALKS)})")
    return WALKS[name](seed)


# ---------------------------------------------------------------- trajectory files

def write_trajectory(path: str | Path, walk: Walk, times_s) -> None:
    """Sample ``walk`` at ``times_s`` into a CSV of TRAJECTORY_FIELDS (degrees at the edge)."""
    t = np.asarray(times_s, float)
    P, angles = walk.centre(t), np.degrees(walk.euler(t))
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(TRAJECTORY_FIELDS)
        for row in zip(t, *P.T, *angles.T):
            w.writerow([f"{v:.6f}" for v in row])


def read_trajectory(path: str | Path) -> Walk:
    """A Walk from a CSV of TRAJECTORY_FIELDS (times increasing, at least 4 rows), interpolated
    with cubic splines (angles unwrapped first).  Raises TrajectoryError naming what is wrong."""
    path = Path(path)
    try:
        with open(path, newline="") as fh:
            reader = csv.DictReader(fh)
            rows = list(reader)
            fields = tuple(reader.fieldnames or ())
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise TrajectoryError(f"{path}: cannot read: {e}") from None
    missing = [f for f in TRAJECTORY_FIELDS if f not in fields]
    if missing:
        raise TrajectoryError(f"{path}: needs columns {', '.join(TRAJECTORY_FIELDS)}; missing {', '.join(missing)}")
    data = np.empty((len(rows), len(TRAJECTORY_FIELDS)))
    for i, row in enumerate(rows):
        for j, name in enumerate(TRAJECTORY_FIELDS):
            try:
                data[i, j] = float(row[name])
            except (TypeError, ValueError):
                data[i, j] = math.nan
            if not math.isfinite(data[i, j]):
                raise TrajectoryError(f"{path}: line {i + 2}: {name} is {row[name]!r}, not a finite number")
    if len(data) < 4:
        raise TrajectoryError(f"{path}: {len(data)} rows; a trajectory needs at least 4")
    t = data[:, 0]
    if np.any(np.diff(t) <= 0):
        bad = int(np.argmax(np.diff(t) <= 0)) + 3
        raise TrajectoryError(f"{path}: line {bad}: t_s does not increase")
    t0 = t[0]
    centre = CubicSpline(t - t0, data[:, 1:4])
    euler = CubicSpline(t - t0, np.unwrap(np.radians(data[:, 4:7]), axis=0))
    return Walk(path.stem, float(t[-1] - t0), lambda s: centre(s), lambda s: euler(s))


# ---------------------------------------------------------------- frames and video

def readout_s(profile: CameraProfile) -> float:
    """Time (s) from the first readout line's exposure start to the last one's."""
    return (profile.n_lines - 1) * profile.row_time_s


def render_walk(walk: Walk, lamps, profile: CameraProfile, focal_px: float, fps: float, *,
                seed: int = 0, options: simulate.RenderOptions | None = None, motion: bool = True,
                n_frames: int | None = None, frame_times_s=None) -> Iterator[tuple[float, np.ndarray, dict]]:
    """Yield (t s, uint8 frame, truth) for each frame of the walk.

    Frames at ``frame_times_s`` (default: every 1/fps from half a readout after the walk's start
    until it ends, at most ``n_frames``).  Each lamp's blinking runs on continuously from frame to
    frame (its clock phase is drawn once).  ``motion``: render the camera's motion during the
    readout; False renders every line from the pose at t (a camera that stands still per frame).
    """
    lamps = simulate.as_sim_lamps(lamps)
    rng = np.random.default_rng([seed, 16])
    phase = rng.uniform(0, protocol.FRAME_S, len(lamps))
    half = 0.5 * readout_s(profile)
    if frame_times_s is None:
        frame_times_s = np.arange(half, walk.duration_s - half, 1.0 / fps)
    times = np.asarray(frame_times_s, float)[:n_frames]
    for k, t in enumerate(times):
        P, R = walk.pose(t)
        line0 = t - half                            # exposure start of readout line 0 in time order
        t0 = [(p + line0) % protocol.FRAME_S for p in phase]
        move = (lambda dt, t=t: walk.pose(t + np.asarray(dt, float))) if motion else None
        image, truth = simulate.render(lamps, profile, focal_px, P[0], R[0], seed=int(rng.integers(2 ** 31)),
                                       options=options, t0_s=t0, motion=move)
        truth["t_s"] = float(t)
        truth["frame"] = k
        truth["motion"] = bool(motion)
        yield float(t), image, truth


def truth_path_for(video_path: str | Path) -> Path:
    """Where a video's per-frame truth goes: ``<stem>.truth.jsonl`` beside it."""
    p = Path(video_path)
    return p.with_name(p.stem + ".truth.jsonl")


def video_writer(path: str | Path, fps: float, size: tuple[int, int], quality: int = 95,
                 colour: bool = False) -> cv2.VideoWriter:
    """An open cv2.VideoWriter (grayscale unless ``colour``) for ``path`` (codec by suffix, :data:`CODECS`)."""
    path = Path(path)
    codec = CODECS.get(path.suffix.lower())
    if codec is None:
        raise ValueError(f"{path}: video must end in {', '.join(CODECS)} (MJPEG, lossless FFV1, MPEG-4)")
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), float(fps), size, colour)
    if not writer.isOpened():
        raise OSError(f"{path}: OpenCV cannot write {codec} video here")
    writer.set(cv2.VIDEOWRITER_PROP_QUALITY, quality)
    return writer


def write_video(path: str | Path, frames, fps: float, progress=None) -> int:
    """Write (t, image, truth) frames as a video and its truth JSON lines; returns the count."""
    path = Path(path)
    writer, n = None, 0
    with open(truth_path_for(path), "w") as truth_out:
        try:
            for t, image, truth in frames:
                if writer is None:
                    writer = video_writer(path, fps, (image.shape[1], image.shape[0]))
                writer.write(image)
                truth_out.write(json.dumps({"t_s": t, "frame": n, "camera": truth["camera"],
                                            "focal_px": truth["focal_px"], "motion": truth["motion"],
                                            "lamps": [{k: l[k] for k in ("id", "in_frame") if k in l}
                                                      for l in truth["lamps"]]}) + "\n")
                n += 1
                if progress:
                    progress(n)
        finally:
            if writer is not None:
                writer.release()
    return n


def read_truth(path: str | Path) -> list[dict]:
    """The per-frame truth of a walk video (give the video or the .truth.jsonl path)."""
    p = Path(path)
    if not p.name.endswith(".truth.jsonl"):
        p = truth_path_for(p)
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]


def truth_euler(truth: dict) -> np.ndarray:
    """(pitch, roll, azimuth) rad of a truth record's camera."""
    return euler_from_rotation(np.asarray(truth["camera"]["R_world_from_camera"], float))
