"""Calibrate the phone's focal length once from a few photos, then locate with it (beyond the paper).

The paper estimates f in every photo; with two lamps that f rests on the angle between their
normals, so the fixtures' fraction-of-a-degree tilts make it the largest error in the budget
(reports/focal, reports/bound). A phone's f is a constant of the phone, though, and
`vlp camera calibrate-focal` fits it once to a handful of photos together with the lamps' tilts
(receiver.pose.focal_calibration). This experiment does exactly that for one phone: calibration
photos from random places, then the static grid (as reports/static, same realism) located with
f unknown per photo ("ours") and with the calibrated f ("ours, f calibrated from photos").
"""
from __future__ import annotations

import math
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from . import common as C
from . import static

NAME = "calibrated"
N_CALIBRATION = 12
IMAGES_PER_ORIENTATION = 2           # of static's 10 (the point means need few frames here)


def calibration_jobs(scene: C.Scene, focal_px: float, seed: int, n: int, pairs=None, spread_m: float = 1.5,
                     camera_z_m: float = static.CAMERA_Z) -> list[C.FrameJob]:
    """Photos aimed at a pair of neighbouring lamps (``pairs``: index pairs into the installation;
    default: its two lamps) from random places within ``spread_m`` of the pair's midpoint,
    camera about ``camera_z_m`` high and tilted 10-45 deg."""
    rng = np.random.default_rng([seed, 23])
    profile = scene.realism.true_profile()
    lamps = scene.installation.true_lamps
    pairs = [(0, 1)] if pairs is None else pairs
    jobs = []
    while len(jobs) < n:
        pair = pairs[int(rng.integers(len(pairs)))] if len(pairs) > 1 else pairs[0]
        target = np.mean([lamps[i].centre_m for i in pair], axis=0)
        pos = (target[0] + rng.uniform(-spread_m, spread_m), target[1] + rng.uniform(-spread_m, spread_m),
               camera_z_m + rng.uniform(-0.2, 0.3))
        ang = C.aimed_orientation(rng, pos, target, [lamps[i] for i in pair], profile, 0.4, static.MAX_ANGLE)
        if ang is None or math.degrees(math.acos(math.cos(ang[0]) * math.cos(ang[1]))) < 10:
            continue
        idx = len(jobs)
        jobs.append(C.FrameJob(idx, pos, *ang, focal_px=focal_px, seed=C.frame_seed(seed + 1000, idx),
                               lamp_level=C.draw_level(rng, scene.realism)))
    return jobs


def observe(args) -> list:
    """Worker: render one calibration photo and return its identified lamps (LampObservation)."""
    from ..locate import locate
    scene, job = args
    jpeg, _ = C.render_jpeg(scene, job)
    gray = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    fix = locate(gray, C.MemoryDB(scene.installation.db_lamps), scene.realism.receiver_profile())
    return [r.observation() for r in fix.lamps if r.used]


def write_results(out: Path, name: str, seed: int, quick: bool, records: list[dict], elapsed: float,
                  focal_px: float, cal, summaries: dict, extra: dict | None = None) -> dict:
    """summary.json (with ``extra`` entries) and records.json of an experiment with one
    calibrated phone; the summary."""
    summary = {"experiment": name, "seed": seed, "quick": quick, "frames": len(records), "elapsed_s": elapsed,
               "focal": {"true_px": focal_px, "calibrated_px": cal.focal_px, "sigma_px": cal.focal_sigma_px,
                         "photos": cal.frames_used},
               "solvers": {n: {k: v for k, v in s.items() if k != "points"} for n, s in summaries.items()},
               "points": {n: s["points"] for n, s in summaries.items()}} | (extra or {})
    C.write_json(out / "summary.json", summary)
    C.write_json(out / "records.json", C.strip_records(records), indent=None)
    return summary


def run(out: Path, *, quick: bool = False, workers: int = 2, seed: int = 0) -> dict:
    from ..pose.focal_calibration import calibrate_focal
    from ..pose import CameraModel
    out = C.output_dir(out)
    scene = C.paper_scene(seed, (C.OURS, C.OURS_CALIBRATED))
    realism, installation = scene.realism, scene.installation
    focal_px = C.draw_focal(np.random.default_rng([seed, 29]), realism)       # one phone
    t0 = time.monotonic()
    n_cal = 4 if quick else N_CALIBRATION
    frames = C.run_tasks(f"{NAME} (calibration photos)", observe,
                         [(scene, j) for j in calibration_jobs(scene, focal_px, seed, n_cal)], workers)
    cal = calibrate_focal(frames, CameraModel.from_profile(realism.receiver_profile()))
    scene = replace(scene, calibrated_focal_px=cal.focal_px)
    jobs = [replace(j, focal_px=focal_px) for j in static.make_jobs(scene, seed, quick)
            if quick or j.index % 10 < IMAGES_PER_ORIENTATION]
    records = C.run_jobs(NAME, scene, jobs, workers)
    elapsed = time.monotonic() - t0

    C.sample_figure(out / "sample.png", records[0], "calibrated")
    summaries = {name: static.summarise(records, name) for name in scene.variants}
    static.map_figure(out / "error_map.png", summaries)
    C.cdf_figure(out / "cdf.png", {f"{C.LABELS[n]}, per point": [p["e3d"] * 100 for p in s["points"]]
                                   for n, s in summaries.items()}
                 | {f"{C.LABELS[n]}, per frame": [C.pose_errors(r, n)["e3d"] * 100 for r in records]
                    for n in summaries},
                 "3-D error (cm)", "Static grid, one phone: CDF of 3-D error")
    singles = np.array([f for f in cal.single_frame_focal_px if np.isfinite(f)])
    cal_rows = [["true f of the phone (px)", f"{focal_px:.1f}"],
                ["calibrated f (px)", f"{cal.focal_px:.1f} ± {cal.focal_sigma_px:.1f} (1σ), error "
                                      f"{100 * (cal.focal_px / focal_px - 1):+.3f} %"],
                ["photos used", f"{cal.frames_used} of {n_cal}"],
                ["single-photo f errors", f"median |error| {C.fmt(np.median(np.abs(singles / focal_px - 1)), 2, 100)} %, "
                                          f"max {C.fmt(np.max(np.abs(singles / focal_px - 1)), 2, 100)} %"
                 if len(singles) else "none"]]
    for t, lamp_id in zip(installation.true_lamps, cal.lamp_tilt_rad):
        n = np.asarray(t.normal, float)
        true_t = n[:2] / -n[2]
        cal_rows.append([f"lamp {lamp_id} tilt (x, y) deg", f"true ({np.degrees(true_t[0]):+.2f}, "
                         f"{np.degrees(true_t[1]):+.2f}), fitted ({np.degrees(cal.lamp_tilt_rad[lamp_id][0]):+.2f}, "
                         f"{np.degrees(cal.lamp_tilt_rad[lamp_id][1]):+.2f})"])
    rows = []
    for name, s in summaries.items():
        e, nc = s["point_e3d_m"], s["near_centre"]
        rows.append([C.LABELS[name], C.fmt(e["mean"], 2, 100), C.fmt(e["max"], 2, 100), C.fmt(e["std"], 2, 100),
                     C.fmt(s["frame_e3d_m"]["median"], 2, 100), C.fmt(nc["ratio_to_grid_mean"], 2),
                     f"{s['failed_frames']}/{s['frames']}"])
    rows.append(["target", "≤ 2", "≤ 6", "", "", "≤ 1.5", ""])
    params = {"phone": f"one focal length, {focal_px:.1f} px, unknown to the receiver",
              "calibration": f"{n_cal} photos from random places in the 3 m × 3 m area, camera tilted 10-45°, "
                             "`vlp camera calibrate-focal` (receiver.pose.focal_calibration)",
              "test frames": f"the static grid (reports/static) with {1 if quick else IMAGES_PER_ORIENTATION} of "
                             "its frames per orientation, all with the phone's f"}
    text = C.report_header("One phone: focal length calibrated from photos, then located", NAME, seed, quick,
                           params, scene, len(records) + n_cal, elapsed)
    text += "\n".join(["## Calibration", "", C.md_table(["", "value"], cal_rows), "",
                       "The tilts' common rotation about the line through the two lamps is not observable "
                       "(it turns every camera with it); the installation prior holds it.", "",
                       "## Static grid with the calibrated f", "",
                       "3-D error of each point's mean position, cm:", "",
                       C.md_table(["solver", "mean 3-D (cm)", "max", "std", "median per frame",
                                   "near-centre / grid mean", "failed frames"], rows), "",
                       "![error map](error_map.png)", "",
                       "Solver status over all frames:", "", C.status_table(records, scene.variants), "",
                       "![CDF](cdf.png)", ""])
    (out / "report.md").write_text(text)
    return write_results(out, NAME, seed, quick, records, elapsed, focal_px, cal, summaries)
