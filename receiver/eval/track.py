"""Tracking over a walk (issue 14): `vlp track` against per-frame `vlp locate` on the same frames.

Walks of receiver.walk under the ten lamps of the dynamic experiment, installed with the
realism's tilts and survey errors (seed-drawn), rendered as 2016x1512 video frames at 30 fps
with 11 us rows (a 16.6 ms readout) while the camera moves during each readout; f 1500 px.

- near-level walk, nothing known of f (no prior, no calibration): per-frame locate, the causal
  track and the smoothed track (receiver.track.Tracker);
- turning walk, f known: the smoothed track with and without the motion model, and per-frame
  locate, to separate the readout motion from the calibration.

Metrics (for the walk without f, over the frames after its first second; "causal, once
calibrated": over the frames from the first whose f is a joint calibration of the stream that
fits its frames, the time given): the share with a fix of their own (not coasting),
median and 95th percentile 3-D error of those, median attitude error (the angle of R_est^T R_true),
and the final f error.
"""
from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

from . import common as C
from .. import walk
from ..camera.profile import default_profile
from ..locate import locate
from ..track import Tracker

NAME = "track"
WIDTH, HEIGHT, FOCAL_PX, FPS = 2016, 1512, 1500.0, 30.0
SETTLE_S = 1.0                      # without f the metrics leave out the first second (f is being learned)
OWN_FIX = ("started", "fused", "restarted")
CALIBRATED = "track, causal, once calibrated"


def _angle_deg(Ra, Rb) -> float:
    c = (np.trace(np.asarray(Ra).T @ np.asarray(Rb)) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


def _tilt_azimuth_deg(Ra, Rb) -> tuple[float, float]:
    """The rotation from Rb to Ra (world side) split into its tilt (about a horizontal axis)
    and its azimuth (about world z), degrees."""
    d = np.asarray(Ra) @ np.asarray(Rb).T
    w = 0.5 * np.array([d[2, 1] - d[1, 2], d[0, 2] - d[2, 0], d[1, 0] - d[0, 1]])
    return float(np.degrees(np.hypot(w[0], w[1]))), float(np.degrees(abs(w[2])))


def _frame_errors(position, R, truth) -> tuple[float, float, float, float]:
    """(3-D error m, attitude error deg, its tilt and azimuth parts deg), NaN without a fix."""
    cam = truth["camera"]
    if not np.all(np.isfinite(position)):
        return math.nan, math.nan, math.nan, math.nan
    return (float(np.linalg.norm(np.asarray(position) - cam["position_m"])),
            _angle_deg(R, cam["R_world_from_camera"]), *_tilt_azimuth_deg(R, cam["R_world_from_camera"]))


def _summary(times, own, errors, focal, settle_s: float) -> dict:
    """``focal``: the final FocalEstimate of a stream that learned f, else None."""
    late = np.asarray(times) > times[0] + settle_s
    own = np.asarray(own, bool)
    e = np.array([e for e, o, l in zip(errors, own, late) if o and l and np.isfinite(e[0])]).reshape(-1, 4)
    med = (lambda k: float(np.median(e[:, k])) if len(e) else math.nan)
    return {"frames": int(late.sum()), "own_fix_share": float(own[late].mean()) if late.any() else math.nan,
            "median_3d_m": med(0), "p95_3d_m": float(np.percentile(e[:, 0], 95)) if len(e) else math.nan,
            "median_attitude_deg": med(1), "median_tilt_deg": med(2), "median_azimuth_deg": med(3),
            "focal_error_rel": (focal.focal_px / FOCAL_PX - 1) if focal is not None else math.nan,
            "focal_sigma_rel": (focal.sigma_px / FOCAL_PX) if focal is not None else math.nan,
            "focal_misfit": focal.misfit if focal is not None and focal.misfit is not None else math.nan}


def _run_walk(name: str, scene: C.Scene, known_f: bool, seed: int, n_frames: int | None, progress):
    """Every variant on one walk's frames: summaries and per-frame series for the figures."""
    profile = default_profile(WIDTH, HEIGHT, focal_px=FOCAL_PX if known_f else None)
    render_profile = default_profile(WIDTH, HEIGHT)
    db = C.MemoryDB(scene.installation.db_lamps)
    frames = []
    for k, frame in enumerate(walk.render_walk(walk.walk_by_name(name, seed), list(scene.installation.true_lamps),
                                               render_profile, FOCAL_PX, FPS, seed=seed, n_frames=n_frames)):
        frames.append(frame)
        progress(f"{name}: rendered {k + 1} frames")
    times = [t for t, _, _ in frames]
    truths = [tr for _, _, tr in frames]
    out, series = {}, {"t_s": times, "truth": [tr["camera"]["position_m"] for tr in truths]}
    single = [locate(image, db, profile) for _, image, _ in frames]
    errs = [_frame_errors(f.position_m, f.R_world_from_camera, tr) for f, tr in zip(single, truths)]
    settle = 0.0 if known_f else SETTLE_S
    out["per-frame locate"] = _summary(times, [f.ok for f in single], errs, None, settle)
    series["per-frame locate"] = [f.position_m.tolist() for f in single]
    for motion in ((True, False) if known_f else (True,)):
        tracker = Tracker(db, profile, motion_model=motion)
        for k, (t, image, _) in enumerate(frames):
            tracker.update(image, t)
            progress(f"{name}: tracked {k + 1} frames")
        label = "" if motion else ", no motion model"
        variants = {f"track, smoothed{label}": tracker.smoothed()}
        if not known_f:
            variants["track, causal"] = tracker.frames
        for key, tracked in variants.items():
            errs = [_frame_errors(fr.position_m, fr.R_world_from_camera, tr) for fr, tr in zip(tracked, truths)]
            f = tracked[-1].focal
            own = [fr.use in OWN_FIX for fr in tracked]
            out[key] = _summary(times, own, errs, None if known_f else f, settle)
            series[key] = [fr.position_m.tolist() for fr in tracked]
            series[key + " f"] = [math.nan if fr.focal is None else fr.focal.focal_px for fr in tracked]
            if key == "track, causal":
                # What a live app gets once the stream's f is a joint calibration that fits its
                # frames (before it, the tilted frames' own mean: 10-20 % wide).
                calibrated = [fr.t_s for fr in tracked if fr.focal is not None and fr.focal.source == "stream"]
                if calibrated:
                    since = calibrated[0] - times[0] - 1e-9
                    out[CALIBRATED] = _summary(times, own, errs, f, since)
                    out[CALIBRATED]["calibrated_at_s"] = calibrated[0] - times[0]
    return out, series


def _figures(out: Path, walks: dict, series: dict, scene: C.Scene) -> None:
    plt = C.plt()
    fig, axes = plt.subplots(len(series), 1, figsize=(10, 3.4 * len(series)))
    lamps = np.array([lamp.position_m for lamp in scene.installation.db_lamps])
    for ax, (name, s) in zip(np.atleast_1d(axes), series.items()):
        ax.plot(lamps[:, 0], lamps[:, 1], "o", color="orange", ms=8, label="lamps")
        truth = np.array(s["truth"])
        ax.plot(truth[:, 0], truth[:, 1], "b-", lw=1.5, label="actual")
        for key, style in (("per-frame locate", "k."), ("track, smoothed", "r.-")):
            est = np.array(s[key], float)
            ax.plot(est[:, 0], est[:, 1], style, lw=0.8, ms=3, label=key)
        ax.set_title(f"{name} walk", fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right", ncol=4)
    C.save_figure(fig, out / "track.png")
    s = series.get("near-level")
    if s is not None:
        fig, ax = plt.subplots(figsize=(10, 3.5))
        for key in ("track, causal f", "track, smoothed f"):
            ax.plot(s["t_s"], s[key], ".-", label=key.replace(" f", ""))
        ax.axhline(FOCAL_PX, color="k", lw=0.8, label="true f")
        ax.set_xlabel("t (s)")
        ax.set_ylabel("f (px)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        C.save_figure(fig, out / "focal.png")


def run(out: Path, *, quick: bool = False, workers: int = 1, seed: int = 0) -> dict:
    """``workers`` is accepted for the common interface; a track is sequential."""
    out = C.output_dir(out)
    scene = C.paper_scene(seed, (C.OURS,), nominal=walk.TEN_LAMPS)
    t0 = time.monotonic()
    last = [0.0]

    def progress(text):
        if time.monotonic() - last[0] > 2:
            print(f"\r{NAME}: {text}   ", end="", file=sys.stderr, flush=True)
            last[0] = time.monotonic()

    walks, series = {}, {}
    for name, known_f, n in (("near-level", False, 36 if quick else None), ("turning", True, 8 if quick else None)):
        walks[name], series[name] = _run_walk(name, scene, known_f, seed, n, progress)
    elapsed = time.monotonic() - t0
    print(file=sys.stderr)
    _figures(out, walks, series, scene)
    rows = []
    for name, variants in walks.items():
        for key, s in variants.items():
            label = key if "calibrated_at_s" not in s else f"{key} (from {s['calibrated_at_s']:.2f} s)"
            rows.append([name, label, C.fmt(100 * s["own_fix_share"], 1), C.fmt(s["median_3d_m"], 2, 100),
                         C.fmt(s["p95_3d_m"], 2, 100), C.fmt(s["median_attitude_deg"], 3),
                         f'{C.fmt(s["median_tilt_deg"], 3)} / {C.fmt(s["median_azimuth_deg"], 3)}',
                         C.fmt(100 * s["focal_error_rel"], 2), C.fmt(100 * s["focal_sigma_rel"], 2),
                         C.fmt(s["focal_misfit"], 0)])
    text = "\n".join([
        "# Tracking over a walk: `vlp track` against per-frame `vlp locate`", "",
        f"Reproduce: `vlp eval {NAME} --out reports/{NAME}/ --seed {seed}" + (" --quick" if quick else "")
        + f"` ({elapsed:.0f} s wall on {C.host_note()}).", "",
        "**Quick run (smoke test size): the numbers below are not the experiment.**" if quick else "", "",
        __doc__.split("\n\n", 1)[1], "",
        "## Realism (docs/simulation.md)", "", C.realism_table(scene.realism, scene.installation), "",
        "## Results", "",
        C.md_table(["walk", "receiver", "own fix (%)", "median 3-D (cm)", "p95 3-D (cm)",
                    "median attitude (°)", "its tilt / azimuth (°)", "f error (%)", "f sigma (%)",
                    "f misfit (χ²/dof)"], rows), "",
        f"The database's layout is turned by {abs(math.degrees(C.survey_rotation_rad(scene.installation))):.3f}° "
        "against the true one (common.survey_rotation_rad): an azimuth error every fix inherits.", "",
        "![tracks](track.png)", "", "![f against time](focal.png)" if "near-level" in series else "", ""])
    (out / "report.md").write_text(text)
    js = {"experiment": NAME, "seed": seed, "quick": quick, "elapsed_s": elapsed, "walks": walks}
    C.write_json(out / "summary.json", js)
    return js
