"""Calibrate the phone's focal length once from a few photos, then locate with it (beyond the paper).

The paper estimates f in every photo; with two lamps that f rests on the angle between their
normals, so the fixtures' fraction-of-a-degree tilts make it the largest error in the budget
(reports/focal, reports/bound). A phone's f is a constant of the phone, though, and
`vlp camera calibrate-focal` fits it once to a handful of photos together with the lamps' tilts
(receiver.pose.focal_calibration). This experiment does exactly that for one phone: calibration
photos from random places, then the static grid (as reports/static, same realism) located with
f unknown per photo ("ours") and with the calibrated f ("ours, f calibrated from photos").

Over several installations (``--installations N``, receiver.eval.installations) every installation
has its own phone, calibrated from its own photos, and one grid frame per point; the headline
numbers are the median and 10-90 % range of each installation's grid mean and max and f error.
"""
from __future__ import annotations

import math
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from . import common as C
from . import installations as I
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



def one_frame_per_point(jobs: list[C.FrameJob], n_orient: int) -> list[C.FrameJob]:
    """Of a grid design with ``n_orient`` orientations per point and one frame each, the frame of
    orientation ``point mod n_orient``: one frame per point, the orientations (aimed, offset)
    still mixed over the grid, with the poses of the full design."""
    return [j for j in jobs if j.tags["orientation"] == j.tags["point"] % n_orient]


def run_phones(name: str, seeds: list[int], variants: tuple[str, ...], n_cal: int, workers: int, phone_px,
               make_test, nominal=C.PAPER_LAMPS, pairs=None, spread_m: float = 1.5,
               camera_z_m: float = static.CAMERA_Z, level_xy=static.CENTRE_XY) -> list[dict]:
    """Each installation (``seeds``) with its phone (``phone_px(realism, seed)``, px): ``n_cal``
    calibration photos, `vlp camera calibrate-focal` on them, then ``make_test(scene, focal_px,
    seed)``'s frames through ``variants`` with that calibrated f (``pairs``, ``spread_m``, ``camera_z_m``:
    where the photos are taken, :func:`calibration_jobs`).  With the "paper method, f0 once"
    variant, the phone's level photo 2 m below ``level_xy`` (m) gives its f0 (Eq. 22) first.  The
    photos of all phones run in one pool, then the frames of all (the workers stay busy across
    installations); only the first installation keeps a JPEG.  Per installation: seed, scene,
    focal_px, level (the level photo, or None), cal, jobs, records."""
    from ..pose.focal_calibration import calibrate_focal
    from ..pose import CameraModel
    base = []
    for s in seeds:
        scene = C.paper_scene(s, variants, nominal=nominal)
        base.append({"seed": s, "scene": scene, "focal_px": phone_px(scene.realism, s), "level": None})
    if C.PAPER_F0 in variants:
        I.with_level_f0(name, base, workers, level_xy, static.CEILING_Z)
    photo_tasks = [[(b["scene"], j) for j in calibration_jobs(b["scene"], b["focal_px"], b["seed"], n_cal, pairs,
                                                            spread_m, camera_z_m)] for b in base]
    for b, photos in zip(base, I.run_pooled(f"{name} (calibration photos)", observe, photo_tasks, workers)):
        b["cal"] = calibrate_focal(photos, CameraModel.from_profile(b["scene"].realism.receiver_profile()))
        b["scene"] = replace(b["scene"], calibrated_focal_px=b["cal"].focal_px)
    return I.run_frames(name, base, lambda b: make_test(b["scene"], b["focal_px"], b["seed"]), workers)


def bound_metrics(r: dict, weight: float, workers: int) -> dict:
    """The bound model's efficient solver on installation ``r`` (its scene and frames) with f
    known (the calibration's error left out: a lower bound for the calibrated f): grid mean and
    max (m) over the points where ours with the calibrated f has a fix, variant "efficient+f_known"."""
    from . import bound as B
    eff = B.efficient_frames(r["scene"], r["jobs"], weight, 0.0, workers, r["seed"])
    g = B.grid_means(eff, [p["n_ok"] > 0 for p in static.per_point(r["records"], C.OURS_CALIBRATED)])
    return {f"{B.EFFICIENT_F_KNOWN}|mean_m": g["efficient_mean"], f"{B.EFFICIENT_F_KNOWN}|max_m": g["efficient_max"]}


def focal_metrics(r: dict) -> dict:
    """One installation's calibration: |f error| (fraction) and the reported 1-sigma (px)."""
    cal = r["cal"]
    return {"focal|abs_error": abs(cal.focal_px / r["focal_px"] - 1), "focal|sigma_px": cal.focal_sigma_px,
            "focal|photos_used": cal.frames_used}


def grid_metrics(summaries: dict) -> dict:
    """One installation's grid numbers (m, counts), flat ``variant|metric`` keys."""
    out = {}
    for n, s in summaries.items():
        out |= {f"{n}|mean_m": s["point_e3d_m"]["mean"], f"{n}|max_m": s["point_e3d_m"]["max"],
                f"{n}|near_ratio": s["near_centre"]["ratio_to_grid_mean"],
                f"{n}|frame_median_m": s["frame_e3d_m"]["median"], f"{n}|failed_frames": s["failed_frames"]}
    return out


def write_results(out: Path, name: str, seed: int, quick: bool, runs: list[dict], elapsed: float,
                  n_frames_per: int, extra: dict | None = None) -> dict:
    """summary.json and records.json of an experiment with one calibrated phone per installation:
    the first installation's detail (focal, solvers, points, as before the installations) and the
    ``installations`` block (per installation metrics, their median and 10-90 % range); the summary."""
    first = runs[0]
    cal = first["cal"]
    records = [x for r in runs for x in r["records"]]
    summary = {"experiment": name, "seed": seed, "quick": quick, "frames": len(records), "elapsed_s": elapsed,
               "focal": {"true_px": first["focal_px"], "calibrated_px": cal.focal_px, "sigma_px": cal.focal_sigma_px,
                         "photos": cal.frames_used},
               "solvers": {n: {k: v for k, v in s.items() if k != "points"} for n, s in first["summaries"].items()},
               "points": {n: s["points"] for n, s in first["summaries"].items()},
               "installations": {"n": len(runs), "seeds": [r["seed"] for r in runs],
                                 "frames_per_installation": n_frames_per,
                                 "phones_px": [r["focal_px"] for r in runs],
                                 "calibrated_px": [r["cal"].focal_px for r in runs],
                                 "per_installation": [r["metrics"] | {"seed": r["seed"]} for r in runs],
                                 "aggregate": I.aggregate([r["metrics"] for r in runs])}} | (extra or {})
    C.write_json(out / "summary.json", summary)
    C.write_json(out / "records.json", C.strip_records(records), indent=None)
    return summary


def installation_table(runs: list[dict], agg: dict, names: tuple[str, ...]) -> tuple[str, str]:
    """Markdown: the median (10-90 %) table of ``names`` (grid mean, max, failed frames) with the
    calibration's f error, and one row per installation."""
    rows = static.solver_rows(agg, names)
    rows.append(["calibrated f: abs error (%)", I.fmt_spread(agg.get("focal|abs_error"), 2, 100), "", "", ""])
    table = C.md_table(["solver", "mean 3-D per point (cm)", "max 3-D per point (cm)", "near-centre / grid mean",
                        "failed frames"], rows)
    per = []
    for r in runs:
        m = r["metrics"]
        tilts = ", ".join(f"{x['tilt_deg']:.2f}" for x in r["scene"].installation.summary())
        per.append([r["seed"], tilts, f"{r['focal_px']:.0f}", f"{100 * (r['cal'].focal_px / r['focal_px'] - 1):+.2f}"]
                   + [f"{C.fmt(m.get(f'{n}|mean_m'), 1, 100)} / {C.fmt(m.get(f'{n}|max_m'), 1, 100)}" for n in names])
    head = (["seed", "lamp tilts (°)", "phone f (px)", "calibrated f error (%)"]
            + [f"{C.label(n)}: mean / max (cm)" for n in names])
    return table, C.md_table(head, per)


def frames_design(quick: bool, installations: int) -> str:
    """The test frames of each installation: the single-installation design (``IMAGES_PER_ORIENTATION``
    frames per orientation, 294) on one, one frame per point (49) on several."""
    if quick:
        return "quick"
    return "full" if installations == 1 else "one per point"


def run(out: Path, *, quick: bool = False, workers: int = 2, seed: int = 0,
        installations: int = I.DEFAULT_INSTALLATIONS) -> dict:
    out = C.output_dir(out)
    variants = (C.OURS, C.OURS_CALIBRATED)
    seeds = I.installation_seeds(seed, installations)
    design = frames_design(quick, installations)
    n_cal = 4 if quick else N_CALIBRATION

    def make_test(scene, focal_px, s):
        if design == "one per point":
            # One frame per orientation of the full design, then one orientation per point.
            jobs = static.make_jobs(scene, s, quick, n_images=1, focal_px=focal_px)
            return one_frame_per_point(jobs, static.N_ORIENTATIONS)
        return [replace(j, focal_px=focal_px) for j in static.make_jobs(scene, s, quick)
                if quick or j.index % 10 < IMAGES_PER_ORIENTATION]

    def phone(realism, s):
        return C.draw_focal(np.random.default_rng([s, 29]), realism)       # this experiment's own phone draw

    t0 = time.monotonic()
    runs = run_phones(NAME, seeds, variants, n_cal, workers, phone, make_test)
    from .bound import EFFICIENT_F_KNOWN, with_bounds
    noise = with_bounds(runs, quick, workers, bound_metrics)
    for r in runs:
        r["summaries"] = {name: static.summarise(r["records"], name) for name in variants}
        r["metrics"] = grid_metrics(r["summaries"]) | focal_metrics(r) | r["bound"]
    agg = I.aggregate([r["metrics"] for r in runs])
    elapsed = time.monotonic() - t0

    first = runs[0]
    scene, records, summaries, cal, focal_px = (first["scene"], first["records"], first["summaries"], first["cal"],
                                                first["focal_px"])
    installation = scene.installation
    C.sample_figure(out / "sample.png", records[0], "calibrated")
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
    frames_text = {"quick": "the quick grid, one frame per point",
                   "full": f"the static grid (reports/static) with {IMAGES_PER_ORIENTATION} of its frames per "
                           "orientation, all with the phone's f",
                   "one per point": f"the static grid (reports/static), one frame per point (its {static.N_ORIENTATIONS} "
                                    "orientations taken in turn over the points), all with the phone's f"}[design]
    params = {"installations": f"{installations} (seeds {seeds[0]}-{seeds[-1]}): each its own lamp tilts, survey "
                               "errors, poses, noise and phone",
              "phone": "one per installation, f uniform over the realism's range, unknown to the receiver",
              "calibration": f"{n_cal} photos per phone from random places in the 3 m × 3 m area, camera tilted "
                             "10-45°, `vlp camera calibrate-focal` (receiver.pose.focal_calibration)",
              "test frames": f"{frames_text}; {len(records)} per installation"}
    agg_table, per_table = installation_table(runs, agg, variants + (EFFICIENT_F_KNOWN,))
    text = C.report_header("One phone: focal length calibrated from photos, then located", NAME, seed, quick,
                           params, scene, sum(len(r["records"]) for r in runs) + n_cal * len(runs), elapsed,
                           installations)
    text += "\n".join(["## Over installations", "",
                       f"Median and 10-90 % range over the {installations} installations of each installation's "
                       "grid mean and max (3-D error of a point's mean position; points without a fix left out) "
                       "and of its phone's calibrated f error:", "", agg_table, "",
                       "The efficient solver is the bound model's (receiver.eval.bound) on each installation's own "
                       "lamps and the very same poses, told f exactly: a lower bound for any f calibrated to "
                       "within a fraction of a percent.", "",
                       "Per installation:", "", per_table, "",
                       f"## Calibration: the first installation (seed {seed})", "", C.md_table(["", "value"], cal_rows), "",
                       "The tilts' common rotation about the line through the two lamps is not observable "
                       "(it turns every camera with it); the installation prior holds it.", "",
                       "## Static grid with the calibrated f: the first installation", "",
                       "3-D error of each point's mean position, cm:", "",
                       C.md_table(["solver", "mean 3-D (cm)", "max", "std", "median per frame",
                                   "near-centre / grid mean", "failed frames"], rows), "",
                       "![error map](error_map.png)", "",
                       "Solver status over the first installation's frames:", "",
                       C.status_table(records, scene.variants), "",
                       "![CDF](cdf.png)", ""])
    (out / "report.md").write_text(text)
    return write_results(out, NAME, seed, quick, runs, elapsed, len(records), {"edge_noise": noise})
