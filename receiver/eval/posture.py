"""Orientation accuracy (Section IV-B2, Table II, Figs. 5-6).

Pitch swept -45..45 deg with roll 0, then roll swept with pitch 0, each angle at several points
(the camera 2 m below the ceiling, placed so its optical axis meets the ceiling near the lamps'
midpoint, random azimuth).  Azimuth: pitch = roll = 10 deg at ten points, each with its own
azimuth.  Errors are |estimate - truth| of the swept angle, wrapped to (-180, 180] deg.
Over several installations (``--installations N``) the points and frames are divided among them
(``design``); headline: median and 10-90 % range of each installation's mean error per angle.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from . import common as C
from . import installations as I
from . import static
from .static import CAMERA_Z, CEILING_Z, CENTRE_XY

NAME = "posture"
SWEEP_DEG = np.arange(-45, 46, 5)
AIM_OFFSET_M = 0.3
AZ_TILT_DEG = (10.0, 10.0)
AZ_POINTS = 10


def _place(rng, pitch, roll, az, realism, lamps, offset_m):
    """A camera position 2 m below the ceiling whose axis meets it within ``offset_m`` of the
    lamps' midpoint, with both lamps whole in view; None if no such place is found."""
    axis = C.axis_from_angles(pitch, roll)
    profile = realism.true_profile()
    from ..geometry.attitude import rotation_from_euler
    R = rotation_from_euler(pitch, roll, az)
    for k in range(100):
        off = rng.uniform(-1, 1, 2) * offset_m * (1 - k / 100)
        aim = np.array([CENTRE_XY[0] + off[0], CENTRE_XY[1] + off[1], CEILING_Z])
        pos = aim - axis * (CEILING_Z - CAMERA_Z) / axis[2]
        if all(C.lamps_fully_in_view(lamps, profile, realism.focal_range_px[1], pos, R, margin_px=40)):
            return tuple(map(float, pos))
    return None


def design(quick: bool, installations: int = 1) -> tuple:
    """(sweep angles deg, points per angle, frames per point, azimuth points, frames per azimuth
    point): the single-installation design's points and frames divided among the installations,
    so that the run keeps about its frame count (430)."""
    if quick:
        return np.array([-30, 30]), 1, 1, 1, 1
    if installations <= 1:
        return SWEEP_DEG, 5, 2, AZ_POINTS, 5
    return SWEEP_DEG, max(1, round(5 / installations)), 1, AZ_POINTS, max(1, round(5 / installations))


def make_jobs(scene: C.Scene, seed: int, quick: bool, installations: int = 1,
              focal_px: float | None = None) -> list[C.FrameJob]:
    """The sweeps' frames (``design``); every frame with the phone's focal length ``focal_px``
    (px) if given, else one drawn per frame."""
    rng = np.random.default_rng([seed, 2])
    realism, lamps = scene.realism, scene.installation.true_lamps
    sweep, n_points, n_images, az_points, az_images = design(quick, installations)
    jobs = []

    def add(pos, pitch, roll, az, tags):
        idx = len(jobs)
        f = C.draw_focal(rng, realism)                   # drawn either way: same poses
        jobs.append(C.FrameJob(idx, pos, pitch, roll, az, f if focal_px is None else float(focal_px),
                               C.frame_seed(seed, idx), C.draw_level(rng, realism), tags, keep_jpeg=idx == 0))

    for axis_name in ("pitch", "roll"):
        for angle_deg in sweep:
            for p in range(n_points):
                pitch = math.radians(angle_deg) if axis_name == "pitch" else 0.0
                roll = math.radians(angle_deg) if axis_name == "roll" else 0.0
                az = float(rng.uniform(-math.pi, math.pi))
                pos = _place(rng, pitch, roll, az, realism, lamps, AIM_OFFSET_M)
                if pos is None:
                    raise RuntimeError(f"no place keeps both lamps in view at {axis_name} {angle_deg} deg")
                for _ in range(n_images):
                    add(pos, pitch, roll, az, {"sweep": axis_name, "angle_deg": float(angle_deg), "point": p})
    azimuths = np.linspace(-180, 180, az_points, endpoint=False) + 18.0
    for p, az_deg in enumerate(azimuths):
        pitch, roll, az = math.radians(AZ_TILT_DEG[0]), math.radians(AZ_TILT_DEG[1]), math.radians(az_deg)
        pos = _place(rng, pitch, roll, az, realism, lamps, 0.5)
        if pos is None:
            raise RuntimeError(f"no place keeps both lamps in view at azimuth {az_deg} deg")
        for _ in range(az_images):
            add(pos, pitch, roll, az, {"sweep": "azimuth", "angle_deg": float(az_deg), "point": p})
    return jobs


_KEY = {"pitch": "epitch", "roll": "eroll", "azimuth": "eaz"}


def summarise(records, name) -> dict:
    out = {}
    for sweep, key in _KEY.items():
        recs = [r for r in records if r["tags"]["sweep"] == sweep]
        errs = [(r["tags"]["angle_deg"], C.pose_errors(r, name)) for r in recs]
        per_angle = {}
        for a, e in errs:
            per_angle.setdefault(a, []).append(math.degrees(e[key]) if e["ok"] else float("nan"))
        out[sweep] = {"overall_deg": C.stats([math.degrees(e[key]) for _, e in errs]),
                      "per_angle": {a: C.stats(v) for a, v in sorted(per_angle.items())},
                      "frames": len(recs), "failed": sum(not e["ok"] for _, e in errs),
                      "all_deg": [math.degrees(e[key]) for _, e in errs]}
    allrecs = [C.pose_errors(r, name) for r in records]
    out["all_frames_deg"] = {k: C.stats([math.degrees(e[_KEY[k]]) for e in allrecs]) for k in _KEY}
    return out


def _sweep_figure(path: Path, summaries: dict) -> None:
    plt = C.plt()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for ax, sweep in zip(axes, _KEY):
        for name, s in summaries.items():
            pa = s[sweep]["per_angle"]
            a = np.array(list(pa.keys()), float)
            m = np.array([v["mean"] for v in pa.values()])
            lo = np.array([v["min"] for v in pa.values()])
            hi = np.array([v["max"] for v in pa.values()])
            ax.errorbar(a, m, yerr=[np.clip(m - lo, 0, None), np.clip(hi - m, 0, None)], fmt="o-", capsize=3, label=C.label(name), ms=4)
        C.log_axes(ax, f"true {sweep} (deg)" + (" at pitch = roll = 10°" if sweep == "azimuth" else ""),
                   f"|{sweep} error| (deg): mean, min-max", 8)
    C.save_figure(fig, path)


def installation_metrics(summaries: dict) -> dict:
    """One installation's headline numbers: mean |error| (deg) of each swept angle, per variant."""
    return {f"{n}|{sw}_deg": s[sw]["overall_deg"]["mean"] for n, s in summaries.items() for sw in _KEY}


def bound_metrics(r: dict, weight: float, workers: int) -> dict:
    """The bound model's efficient solver on installation ``r`` (its scene and frames), f unknown:
    mean |swept angle error| (deg) as :func:`installation_metrics` keys of variant "efficient"."""
    from . import bound as B
    eff = B.efficient_frames(r["scene"], r["jobs"], weight, None, workers, r["seed"])
    return {f"{B.EFFICIENT}|{sw}_deg": v for sw, v in B.posture_means(eff).items()}


def run(out: Path, *, quick: bool = False, workers: int = 2, seed: int = 0,
        installations: int = I.DEFAULT_INSTALLATIONS) -> dict:
    out = C.output_dir(out)
    variants = (C.PAPER_F0, C.PAPER, C.OURS)
    seeds = I.installation_seeds(seed, installations)
    t0 = time.monotonic()
    runs = static.run_installations(NAME, seeds, variants, quick, workers, 1,
                                    make=lambda sc, s, f: make_jobs(sc, s, quick, installations, focal_px=f))
    from .bound import EFFICIENT, with_bounds
    noise = with_bounds(runs, quick, workers, bound_metrics)
    for r in runs:
        r["summaries"] = {name: summarise(r["records"], name) for name in variants}
        r["metrics"] = installation_metrics(r["summaries"]) | r["bound"]
    agg = I.aggregate([r["metrics"] for r in runs])
    elapsed = time.monotonic() - t0
    scene, records, summaries = runs[0]["scene"], runs[0]["records"], runs[0]["summaries"]
    frames = sum(len(r["records"]) for r in runs)
    C.sample_figure(out / "sample.png", records[0], "posture")
    _sweep_figure(out / "angle_errors.png", summaries)
    C.cdf_figure(out / "cdf.png", {f"{C.label(n)}, {sw}": s[sw]["all_deg"] for n, s in summaries.items()
                                   for sw in _KEY}, "|angle error| (deg)", "CDF of orientation errors (Figs. 5b, 6b)")
    rows = []
    for name, s in summaries.items():
        for sweep in _KEY:
            o = s[sweep]["overall_deg"]
            rows.append([C.label(name), sweep, C.fmt(o["mean"], 3), C.fmt(o["min"], 3), C.fmt(o["max"], 3),
                         C.fmt(o["std"], 3), C.fmt(o["median"], 3), f"{s[sweep]['failed']}/{s[sweep]['frames']}"])
    for sweep, vals in zip(_KEY, ([1.58, 0.04, 3.29, 0.70], [0.89, 0.07, 4.16, 0.78], [0.67, 0.03, 1.70, 0.52])):
        rows.append(["paper, published (Table II)", sweep] + [f"{v:.2f}" for v in vals] + ["", ""])
    rows.append(["target", "each", "≤ 0.3", "", "", "", "", ""])
    table = C.md_table(["solver", "angle", "mean (°)", "min", "max", "std", "median", "failed"], rows)
    per_angle_rows = []
    for sweep in _KEY:
        angles = list(next(iter(summaries.values()))[sweep]["per_angle"].keys())
        for a in angles:
            per_angle_rows.append([sweep, f"{a:.0f}"] + [C.fmt(s[sweep]["per_angle"][a]["mean"], 3)
                                                         for s in summaries.values()])
    sw, n_points, n_images, az_points, az_images = design(quick, installations)
    agg_rows = [[C.label(n)] + [I.fmt_spread(agg[f"{n}|{k}_deg"], 3) for k in _KEY] for n in variants + (EFFICIENT,)]
    agg_rows.append(["paper, published (Table II)", "1.58", "0.89", "0.67"])
    per_rows = [[r["seed"], ", ".join(f"{x['tilt_deg']:.2f}" for x in r["scene"].installation.summary()),
                 f"{r['focal_px']:.0f}", C.fmt(r["level"]["f0_px"] / r["focal_px"], 3)]
                + [" / ".join(C.fmt(r["metrics"][f"{n}|{k}_deg"], 3) for k in _KEY) for n in variants + (EFFICIENT,)]
                for r in runs]
    params = {"installations": f"{installations} (seeds {seeds[0]}-{seeds[-1]}): each its own lamp tilts, survey "
                               "errors, poses, noise and phone",
              "sweep": f"{list(sw)} deg, pitch (roll 0) then roll (pitch 0)",
              "points per angle": n_points, "frames per point": n_images,
              "azimuth": f"pitch = roll = 10°, {az_points} points, one azimuth each, {az_images} frames per point",
              "placement": f"2 m below the ceiling, optical axis meets it within {AIM_OFFSET_M} m of the midpoint",
              "phone": "one per installation, f uniform over the realism's range, unknown to the solvers",
              "paper method's f0": "as published: once per phone from a level photo (Eq. 22); or Eq. 22 per photo"}
    text = C.report_header("Orientation accuracy (Table II, Figs. 5-6)", NAME, seed, quick, params, scene,
                           frames, elapsed, installations)
    text += "\n".join(["## Over installations", "",
                       f"Median and 10-90 % range over the {installations} installations of each installation's "
                       "mean |error| of the swept angle (°):", "",
                       C.md_table(["solver", "pitch", "roll", "azimuth"], agg_rows), "",
                       "Per installation (pitch / roll / azimuth, °):", "",
                       C.md_table(["seed", "lamp tilts (°)", "phone f (px)", "level-photo f0 / f"]
                                  + [C.label(n) for n in variants + (EFFICIENT,)], per_rows), "",
                       "The efficient solver is the bound model's (receiver.eval.bound, f unknown, the installation "
                       "prior the simulator draws from) on each installation's own lamps and the very same poses; "
                       "frames it would refuse as focal_unobservable are left out.", "",
                       f"## Results: the first installation (seed {seed})", "",
                       "Absolute error of the swept angle over all its frames:", "", table, "",
                       "![angle errors](angle_errors.png)", "", "![CDF](cdf.png)", "",
                       "Solver status over all frames:", "", C.status_table(records, scene.variants), "",
                       "Mean error per angle (°):", "",
                       C.md_table(["sweep", "angle (°)"] + [C.label(n) for n in summaries], per_angle_rows), "",
                       "All three angles over every frame (mean °): " + "; ".join(
                           f"{C.label(n)}: " + ", ".join(f"{k} {C.fmt(v['mean'], 3)}"
                                                          for k, v in s["all_frames_deg"].items())
                           for n, s in summaries.items()), ""])
    (out / "report.md").write_text(text)
    summary = {"experiment": NAME, "seed": seed, "quick": quick, "frames": frames, "elapsed_s": elapsed,
               "solvers": {n: {sw: {k: v for k, v in s[sw].items() if k != "all_deg"} for sw in _KEY}
                           | {"all_frames_deg": s["all_frames_deg"]} for n, s in summaries.items()},
               "installations": {"n": installations, "seeds": seeds, "frames_per_installation": len(records),
                                 "edge_noise": noise,
                                 "phones_px": [r["focal_px"] for r in runs],
                                 "level_photos": [r["level"] for r in runs],
                                 "per_installation": [r["metrics"] | {"seed": r["seed"]} for r in runs],
                                 "aggregate": agg}}
    C.write_json(out / "summary.json", summary)
    C.write_json(out / "records.json", C.strip_records([x for r in runs for x in r["records"]]), indent=None)
    return summary
