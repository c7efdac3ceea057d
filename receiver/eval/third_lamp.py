"""A third lamp in view: the static grid with three lamps, f per photo and f calibrated (beyond the paper).

With the paper's two lamps the bound (reports/bound) puts the accuracy targets out of reach of
any solver: f rests on the angle between two tilted normals, the heading on one surveyed
baseline, the vertical on two tilted fixtures. It also says what would reach them: a third lamp
off the pair's line and a calibrated focal length. This experiment measures exactly that, on
rendered JPEGs with the same realism: a third lamp at ``THIRD_LAMP`` (the bound's), the static
grid's 49 points with all three lamps whole in view, located with f unknown per photo ("ours")
and with f calibrated once from photos (`vlp camera calibrate-focal`, as reports/calibrated).
The paper's method runs on the same frames (its rule uses two of the lamps).
"""
from __future__ import annotations

import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from . import calibrated, static
from . import common as C
from .bound import THIRD_LAMP

NAME = "third_lamp"
LAMPS = C.PAPER_LAMPS + [THIRD_LAMP]
N_ORIENTATIONS = 3
IMAGES_PER_ORIENTATION = 2           # the point means need few frames (as reports/calibrated)
AIM_XY = tuple(np.mean([c[:2] for _, c in LAMPS], axis=0))     # centroid of the three lamps
TILT_FOCAL_DEG = 10.0                # f error quoted where the camera is tilted by more than this


def make_jobs(scene: C.Scene, focal_px: float, seed: int, quick: bool) -> list[C.FrameJob]:
    """The static grid (same points and height), aimed near the three lamps' centroid, every
    lamp whole in view; all frames with the phone's focal length ``focal_px``."""
    rng = np.random.default_rng([seed, 41])
    n_orient, n_images = (1, 1) if quick else (N_ORIENTATIONS, IMAGES_PER_ORIENTATION)
    profile = scene.realism.true_profile()
    target = (AIM_XY[0], AIM_XY[1], static.CEILING_Z)
    jobs = []
    for p_idx, (x, y) in enumerate(static.grid_points(quick)):
        pos = (x, y, static.CAMERA_Z)
        for o in range(n_orient):
            ang = C.aimed_orientation(rng, pos, target, scene.installation.true_lamps, profile,
                                      static.AIM_OFFSET_M if o else 0.0, static.MAX_ANGLE)
            if ang is None:
                raise RuntimeError(f"no orientation keeps all three lamps in view from {pos}")
            for k in range(n_images):
                idx = len(jobs)
                jobs.append(C.FrameJob(idx, pos, *ang, focal_px=focal_px, seed=C.frame_seed(seed + 3000, idx),
                                       lamp_level=C.draw_level(rng, scene.realism),
                                       tags={"point": p_idx, "orientation": o, "xy": [x, y]},
                                       keep_jpeg=idx == 0))
    return jobs


def frame_summary(records: list[dict], name: str) -> dict:
    """Per-frame angle errors (deg, mean as the posture targets) and the median |f error| at
    tilt above TILT_FOCAL_DEG, with the lamps each fix used."""
    errs = [C.pose_errors(r, name) for r in records]
    tilted = [e for e, r in zip(errs, records) if math.degrees(r["truth"]["tilt_rad"]) > TILT_FOCAL_DEG]
    used = [len(r["variants"][name].get("used_ids", [])) for r in records if r["variants"][name]["ok"]]
    return {"angle_mean_deg": {k: C.stats([math.degrees(e["e" + k]) for e in errs])["mean"]
                               for k in ("pitch", "roll", "az")},
            "focal_median_abs_tilted": C.stats([abs(e["ef"]) for e in tilted])["median"],
            "lamps_used": {str(n): used.count(n) for n in sorted(set(used))}}


def run(out: Path, *, quick: bool = False, workers: int = 2, seed: int = 0) -> dict:
    from ..pose.focal_calibration import calibrate_focal
    from ..pose import CameraModel
    out = C.output_dir(out)
    scene = C.paper_scene(seed, (C.PAPER, C.OURS, C.OURS_CALIBRATED), nominal=LAMPS)
    realism = scene.realism
    focal_px = C.draw_focal(np.random.default_rng([seed, 43]), realism)       # one phone
    t0 = time.monotonic()
    n_cal = 4 if quick else calibrated.N_CALIBRATION
    cal_jobs = calibrated.calibration_jobs(scene, focal_px, seed, n_cal, pairs=[(0, 1), (0, 2), (1, 2)])
    photos = C.run_tasks(f"{NAME} (calibration photos)", calibrated.observe, [(scene, j) for j in cal_jobs], workers)
    cal = calibrate_focal(photos, CameraModel.from_profile(realism.receiver_profile()))
    scene = replace(scene, calibrated_focal_px=cal.focal_px)
    records = C.run_jobs(NAME, scene, make_jobs(scene, focal_px, seed, quick), workers)
    elapsed = time.monotonic() - t0

    C.sample_figure(out / "sample.png", records[0], "third lamp")
    summaries = {name: static.summarise(records, name) | frame_summary(records, name) for name in scene.variants}
    static.map_figure(out / "error_map.png", summaries, [c[:2] for _, c in LAMPS])
    C.cdf_figure(out / "angle_cdf.png", {f"{C.LABELS[n]}, {k}": [math.degrees(C.pose_errors(r, n)["e" + k])
                                                                 for r in records]
                                         for n in (C.OURS, C.OURS_CALIBRATED) for k in ("pitch", "roll", "az")},
                 "angle error (°)", "Three lamps: CDF of the per-frame angle errors")
    rows = []
    for name, s in summaries.items():
        e, a = s["point_e3d_m"], s["angle_mean_deg"]
        rows.append([C.LABELS[name], C.fmt(e["mean"], 2, 100), C.fmt(e["max"], 2, 100),
                     C.fmt(s["near_centre"]["ratio_to_grid_mean"], 2), C.fmt(a["pitch"], 3), C.fmt(a["roll"], 3),
                     C.fmt(a["az"], 3), C.fmt(s["focal_median_abs_tilted"], 2, 100),
                     f"{s['failed_frames']}/{s['frames']}",
                     ", ".join(f"{n}: {c}" for n, c in s["lamps_used"].items())])
    rows.append(["target", "≤ 2", "≤ 6", "≤ 1.5", "≤ 0.3", "≤ 0.3", "≤ 0.3", "≤ 0.5", "", ""])
    params = {"lamps": ", ".join(f"{i} at {c} m" for i, c in LAMPS) + " (the third one is the bound's)",
              "phone": f"one focal length, {focal_px:.1f} px, unknown to the receiver",
              "calibration": f"{n_cal} photos aimed at pairs of the lamps from random places, `vlp camera "
                             f"calibrate-focal`: f = {cal.focal_px:.1f} ± {cal.focal_sigma_px:.1f} px "
                             f"({100 * (cal.focal_px / focal_px - 1):+.3f} %) from {cal.frames_used} photos",
              "test frames": f"the static grid's points and height, {1 if quick else N_ORIENTATIONS} orientations "
                             f"x {1 if quick else IMAGES_PER_ORIENTATION} frames, aimed near the lamps' centroid "
                             f"{tuple(round(float(v), 2) for v in AIM_XY)} m, all three lamps whole in view"}
    text = C.report_header("A third lamp in view, f per photo and f calibrated", NAME, seed, quick,
                           params, scene, len(records) + n_cal, elapsed)
    text += "\n".join([
        "## Static grid with three lamps", "",
        "3-D error of each point's mean position (cm, as reports/static averages); angle errors per frame "
        "(mean, °, the posture targets); focal error per frame (median, %, tilt > 10°):", "",
        C.md_table(["solver", "mean 3-D (cm)", "max 3-D", "near-centre / grid mean", "pitch (°)", "roll (°)",
                    "azimuth (°)", "|f error| (%)", "failed frames", "lamps used (fixes)"], rows), "",
        f"Azimuth: the database's lamp layout is turned by {math.degrees(C.survey_rotation_rad(scene.installation)):+.3f}° "
        "against the true one (survey error, least squares about z); every fix inherits that, whatever the solver "
        f"(the paper's two lamps alone: {math.degrees(C.survey_rotation_rad(C.paper_scene(seed).installation)):+.3f}°).", "",
        "Two lamps on the same kind of frames: reports/static (f per photo) and reports/calibrated (f calibrated); "
        "what the bound expects of each configuration: reports/bound (\"What would reach each target\").", "",
        "![error map](error_map.png)", "",
        "![angle CDF](angle_cdf.png)", "",
        "Solver status over all frames:", "", C.status_table(records, scene.variants), ""])
    (out / "report.md").write_text(text)
    return calibrated.write_results(out, NAME, seed, quick, records, elapsed, focal_px, cal, summaries,
                                    {"survey_rotation_deg": math.degrees(C.survey_rotation_rad(scene.installation))})
