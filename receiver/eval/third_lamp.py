"""A third lamp in view: the static grid with three lamps, f per photo and f calibrated (beyond the paper).

With the paper's two lamps the bound (reports/bound) puts the accuracy targets out of reach of
any solver: f rests on the angle between two tilted normals, the heading on one surveyed
baseline, the vertical on two tilted fixtures. It also says what would reach them: a third lamp
off the pair's line and a calibrated focal length. This experiment measures exactly that, on
rendered JPEGs with the same realism: a third lamp at ``THIRD_LAMP`` (the bound's), the static
grid's 49 points with all three lamps whole in view, located with f unknown per photo ("ours")
and with f calibrated once from photos (`vlp camera calibrate-focal`, as reports/calibrated).
The paper's method runs on the same frames (its rule uses two of the lamps), with f0 as published
(Eq. 22 once per phone, on a level photo below the lamps' centroid) and with f0 per photo.
The bound model's efficient solver (receiver.eval.bound) runs on the same installations and poses,
f unknown and f known.

Over several installations (``--installations N``, receiver.eval.installations) every installation
has its own lamp tilts, survey errors and phone (calibrated from its own photos) and one grid
frame per point; the headline numbers are the median and 10-90 % range over installations.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from . import calibrated, static
from . import common as C
from . import installations as I
from .bound import THIRD_LAMP

NAME = "third_lamp"
LAMPS = C.PAPER_LAMPS + [THIRD_LAMP]
N_ORIENTATIONS = 3
IMAGES_PER_ORIENTATION = 2           # the point means need few frames (as reports/calibrated)
AIM_XY = tuple(np.mean([c[:2] for _, c in LAMPS], axis=0))     # centroid of the three lamps
TILT_FOCAL_DEG = 10.0                # f error quoted where the camera is tilted by more than this


def make_jobs(scene: C.Scene, focal_px: float, seed: int, quick: bool,
              n_images: int = IMAGES_PER_ORIENTATION) -> list[C.FrameJob]:
    """The static grid (same points and height), aimed near the three lamps' centroid, every
    lamp whole in view, ``n_images`` frames per orientation; all frames with the phone's focal
    length ``focal_px``."""
    rng = np.random.default_rng([seed, 41])
    n_orient, n_images = (1, 1) if quick else (N_ORIENTATIONS, n_images)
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


def installation_metrics(summaries: dict) -> dict:
    """One installation's numbers: grid mean and max (m), mean angle errors (deg), median |f error|
    at tilt > 10 deg (fraction), failed frames; flat ``variant|metric`` keys."""
    out = calibrated.grid_metrics(summaries)
    for n, s in summaries.items():
        out |= {f"{n}|{k}_deg": v for k, v in s["angle_mean_deg"].items()}
        out[f"{n}|focal_abs_tilted"] = s["focal_median_abs_tilted"]
    return out


def bound_metrics(r: dict, weight: float, workers: int) -> dict:
    """The bound model's efficient solver on installation ``r`` (its scene, three lamps, frames),
    f unknown (variant "efficient", beside ours with f per photo) and f known ("efficient+f_known",
    beside ours with the calibrated f): :func:`installation_metrics` keys, grid means over the
    points where the ours variant beside it has a fix."""
    from . import bound as B
    out = {}
    for name, focal_prior, ours in ((B.EFFICIENT, None, C.OURS), (B.EFFICIENT_F_KNOWN, 0.0, C.OURS_CALIBRATED)):
        eff = B.efficient_frames(r["scene"], r["jobs"], weight, focal_prior, workers, r["seed"])
        g = B.grid_means(eff, [p["n_ok"] > 0 for p in static.per_point(r["records"], ours)])
        f = B.frame_means(eff)
        out |= {f"{name}|mean_m": g["efficient_mean"], f"{name}|max_m": g["efficient_max"],
                f"{name}|pitch_deg": f["pitch_deg"], f"{name}|roll_deg": f["roll_deg"],
                f"{name}|az_deg": f["azimuth_deg"], f"{name}|focal_abs_tilted": f["focal_abs_tilted"]}
    return out


def run(out: Path, *, quick: bool = False, workers: int = 2, seed: int = 0,
        installations: int = I.DEFAULT_INSTALLATIONS) -> dict:
    out = C.output_dir(out)
    variants = (C.PAPER_F0, C.PAPER, C.OURS, C.OURS_CALIBRATED)
    seeds = I.installation_seeds(seed, installations)
    design = calibrated.frames_design(quick, installations)
    n_cal = 4 if quick else calibrated.N_CALIBRATION

    def make_test(scene, focal_px, s):
        if design == "one per point":
            return calibrated.one_frame_per_point(make_jobs(scene, focal_px, s, quick, n_images=1), N_ORIENTATIONS)
        return make_jobs(scene, focal_px, s, quick)

    t0 = time.monotonic()
    runs = calibrated.run_phones(NAME, seeds, variants, n_cal, workers, I.phone_focal_px, make_test,
                                 nominal=LAMPS, pairs=[(0, 1), (0, 2), (1, 2)], level_xy=AIM_XY)
    from .bound import EFFICIENT, EFFICIENT_F_KNOWN, with_bounds
    noise = with_bounds(runs, quick, workers, bound_metrics)
    for r in runs:
        r["summaries"] = {name: static.summarise(r["records"], name) | frame_summary(r["records"], name)
                          for name in variants}
        r["metrics"] = (installation_metrics(r["summaries"]) | calibrated.focal_metrics(r) | r["bound"]
                        | {"survey_rotation_deg": math.degrees(C.survey_rotation_rad(r["scene"].installation))})
    solvers = variants + (EFFICIENT, EFFICIENT_F_KNOWN)
    agg = I.aggregate([r["metrics"] for r in runs])
    elapsed = time.monotonic() - t0

    first = runs[0]
    scene, records, summaries, cal, focal_px = (first["scene"], first["records"], first["summaries"], first["cal"],
                                                first["focal_px"])
    C.sample_figure(out / "sample.png", records[0], "third lamp")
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
    agg_rows = [[C.LABELS[n]] + [I.fmt_spread(agg.get(f"{n}|{k}"), 2, 100) for k in ("mean_m", "max_m")]
                + [I.fmt_spread(agg.get(f"{n}|{k}_deg"), 3) for k in ("pitch", "roll", "az")]
                + [I.fmt_spread(agg.get(f"{n}|focal_abs_tilted"), 2, 100), I.fmt_spread(agg.get(f"{n}|failed_frames"), 0)]
                for n in solvers]
    agg_rows.append(["target", "≤ 2", "≤ 6", "≤ 0.3", "≤ 0.3", "≤ 0.3", "≤ 0.5", ""])
    per_rows = [[r["seed"], ", ".join(f"{x['tilt_deg']:.2f}" for x in r["scene"].installation.summary()),
                 f"{r['focal_px']:.0f}", f"{100 * (r['cal'].focal_px / r['focal_px'] - 1):+.2f}",
                 f"{r['metrics']['survey_rotation_deg']:+.3f}"]
                + [f"{C.fmt(r['metrics'][f'{n}|mean_m'], 1, 100)} / {C.fmt(r['metrics'][f'{n}|max_m'], 1, 100)}"
                   for n in solvers] for r in runs]
    frames_text = {"quick": "the quick grid, one frame per point",
                   "full": f"{N_ORIENTATIONS} orientations x {IMAGES_PER_ORIENTATION} frames per point",
                   "one per point": f"one frame per point (its {N_ORIENTATIONS} orientations taken in turn over "
                                    "the points)"}[design]
    params = {"lamps": ", ".join(f"{i} at {c} m" for i, c in LAMPS) + " (the third one is the bound's)",
              "installations": f"{installations} (seeds {seeds[0]}-{seeds[-1]}): each its own lamp tilts, survey "
                               "errors, poses, noise and phone",
              "phone": f"one per installation, f uniform over the realism's range, unknown to the receiver "
                       f"(first: {focal_px:.1f} px)",
              "calibration": f"{n_cal} photos per phone aimed at pairs of the lamps from random places, `vlp camera "
                             f"calibrate-focal`; first installation: f = {cal.focal_px:.1f} ± {cal.focal_sigma_px:.1f} "
                             f"px ({100 * (cal.focal_px / focal_px - 1):+.3f} %) from {cal.frames_used} photos",
              "test frames": f"the static grid's points and height, {frames_text}, aimed near the lamps' centroid "
                             f"{tuple(round(float(v), 2) for v in AIM_XY)} m, all three lamps whole in view; "
                             f"{len(records)} per installation"}
    text = C.report_header("A third lamp in view, f per photo and f calibrated", NAME, seed, quick,
                           params, scene, sum(len(r["records"]) for r in runs) + n_cal * len(runs), elapsed,
                           installations)
    text += "\n".join([
        "## Over installations", "",
        f"Median and 10-90 % range over the {installations} installations of each installation's grid mean and "
        "max (3-D error of a point's mean position, cm), mean angle errors (°) and median |f error| at tilt > 10° "
        "(%):", "",
        C.md_table(["solver", "mean 3-D (cm)", "max 3-D", "pitch (°)", "roll (°)", "azimuth (°)", "abs f error (%)",
                    "failed frames"], agg_rows), "",
        "Per installation:", "",
        C.md_table(["seed", "lamp tilts (°)", "phone f (px)", "calibrated f error (%)", "survey rotation (°)"]
                   + [f"{C.LABELS[n]}: mean / max (cm)" for n in solvers], per_rows), "",
        "The efficient solvers are the bound model's (receiver.eval.bound) on each installation's own three lamps "
        "and the very same poses, f unknown (beside ours, f per photo) and told f exactly (beside ours, f "
        "calibrated); frames they would refuse as focal_unobservable are left out, and the grid means take the "
        "points where the ours variant beside them has a fix. The paper method's f0 as published comes from one "
        f"level photo per phone, {I.LEVEL_PHOTO_HEIGHT_M:g} m below the lamps' centroid (Eq. 22).", "",
        f"## Static grid with three lamps: the first installation (seed {seed})", "",
        "3-D error of each point's mean position (cm, as reports/static averages); angle errors per frame "
        "(mean, °, the posture targets); focal error per frame (median, %, tilt > 10°):", "",
        C.md_table(["solver", "mean 3-D (cm)", "max 3-D", "near-centre / grid mean", "pitch (°)", "roll (°)",
                    "azimuth (°)", "abs f error (%)", "failed frames", "lamps used (fixes)"], rows), "",
        f"Azimuth: the database's lamp layout is turned by {math.degrees(C.survey_rotation_rad(scene.installation)):+.3f}° "
        "against the true one (survey error, least squares about z); every fix inherits that, whatever the solver "
        f"(the paper's two lamps alone: {math.degrees(C.survey_rotation_rad(C.paper_scene(seed).installation)):+.3f}°).", "",
        "Two lamps on the same kind of frames: reports/static (f per photo) and reports/calibrated (f calibrated); "
        "what the bound expects of each configuration: reports/bound (\"What would reach each target\").", "",
        "![error map](error_map.png)", "",
        "![angle CDF](angle_cdf.png)", "",
        "Solver status over the first installation's frames:", "", C.status_table(records, scene.variants), ""])
    (out / "report.md").write_text(text)
    return calibrated.write_results(out, NAME, seed, quick, runs, elapsed, len(records),
                                    {"survey_rotation_deg": math.degrees(C.survey_rotation_rad(scene.installation)),
                                     "edge_noise": noise, "level_photos": [r["level"] for r in runs]})
