"""Static accuracy over the paper's 3 m x 3 m grid (Section IV-B1, Fig. 4).

49 points on a 0.5 m grid centred under the lamps' midpoint, camera 2 m below the ceiling.
Three orientations per point (aimed at the lamps with a random offset, random azimuth, pitch
and roll within +-45 deg, both lamps whole in view), ten frames each.  As in the paper, a point's
position is the mean of its successful fixes; its error is the 3-D distance of that mean to the
truth.  Per-frame errors are reported too (averaging hides noise).

Over several installations (``--installations N``, receiver.eval.installations) the ten frames per
orientation are divided among them (one each at N = 10), every installation has one phone, and
the headline numbers are the median and 10-90 % range of each installation's grid mean and max,
beside the bound model's efficient solver on the same installations and poses (receiver.eval.bound).
"""
from __future__ import annotations

import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from . import common as C
from . import installations as I

NAME = "static"
CEILING_Z = 2.5
CAMERA_Z = 0.5                       # 2 m below the lamps
GRID_STEP_M = 0.5
GRID_HALF_M = 1.5
CENTRE_XY = (0.3, 0.0)               # midpoint of the two lamps
MAX_ANGLE = math.radians(45)
AIM_OFFSET_M = 0.25
NEAR_CENTRE_M = 0.5                  # "near the centre": the 3 x 3 central points
N_ORIENTATIONS = 3
FRAMES_PER_ORIENTATION = 10          # with one installation; divided among several


def grid_points(quick: bool) -> list[tuple[float, float]]:
    ticks = np.arange(-GRID_HALF_M, GRID_HALF_M + 1e-9, GRID_STEP_M)
    pts = [(CENTRE_XY[0] + dx, CENTRE_XY[1] + dy) for dy in ticks for dx in ticks]
    if quick:
        return [pts[24], pts[0], pts[32]]          # centre, a corner, one in between
    return pts


def frames_per_orientation(installations: int) -> int:
    """Frames per orientation and point: the single-installation design's 10, divided among
    the installations so that the run keeps about its frame count (1470)."""
    return max(1, round(FRAMES_PER_ORIENTATION / max(installations, 1)))


def make_jobs(scene: C.Scene, seed: int, quick: bool, n_images: int | None = None,
              focal_px: float | None = None, n_orient: int | None = None) -> list[C.FrameJob]:
    """The grid's frames: ``n_orient`` orientations per point (default 3), ``n_images`` frames
    each (default 10); every frame with the phone's focal length ``focal_px`` (px) if given,
    else one drawn per frame."""
    rng = np.random.default_rng([seed, 1])
    n_orient = (1 if quick else N_ORIENTATIONS) if n_orient is None else n_orient
    n_images = (1 if quick else FRAMES_PER_ORIENTATION) if n_images is None else n_images
    profile = scene.realism.true_profile()
    target = (CENTRE_XY[0], CENTRE_XY[1], CEILING_Z)
    jobs = []
    for p_idx, (x, y) in enumerate(grid_points(quick)):
        pos = (x, y, CAMERA_Z)
        for o in range(n_orient):
            ang = C.aimed_orientation(rng, pos, target, scene.installation.true_lamps, profile,
                                      AIM_OFFSET_M if o else 0.0, MAX_ANGLE)
            if ang is None:
                raise RuntimeError(f"no orientation keeps both lamps in view from {pos}")
            for k in range(n_images):
                idx = len(jobs)
                f = C.draw_focal(rng, scene.realism)          # drawn either way: same poses
                jobs.append(C.FrameJob(idx, pos, *ang, focal_px=f if focal_px is None else float(focal_px),
                                       seed=C.frame_seed(seed, idx), lamp_level=C.draw_level(rng, scene.realism),
                                       tags={"point": p_idx, "orientation": o, "xy": [x, y]},
                                       keep_jpeg=idx == 0))
    return jobs


def per_point(records: list[dict], name: str) -> list[dict]:
    """The paper's averaging: mean position of a point's successful fixes, and its error."""
    points = {}
    for r in records:
        points.setdefault(r["tags"]["point"], []).append(r)
    out = []
    for p_idx in sorted(points):
        recs = points[p_idx]
        truth = np.asarray(recs[0]["truth"]["position_m"])
        good = [np.asarray(r["variants"][name]["position_m"]) for r in recs if r["variants"][name]["ok"]]
        errs = [C.pose_errors(r, name) for r in recs]
        if good:
            d = np.mean(good, axis=0) - truth
            e3d, ez, mean_xy = float(np.linalg.norm(d)), float(d[2]), (truth[:2] + d[:2]).tolist()
        else:
            e3d = ez = float("nan")
            mean_xy = [float("nan")] * 2
        out.append({"point": p_idx, "xy": truth[:2].tolist(), "n": len(recs), "n_ok": len(good),
                    "e3d": e3d, "ez": ez, "est_xy": mean_xy,
                    "frame_e3d_median": C.stats([e["e3d"] for e in errs])["median"]})
    return out


def summarise(records: list[dict], name: str) -> dict:
    pts = per_point(records, name)
    frame = [C.pose_errors(r, name) for r in records]
    e_pts = [p["e3d"] for p in pts]
    grid_mean = C.stats(e_pts)["mean"]
    near = [p for p in pts if max(abs(p["xy"][0] - CENTRE_XY[0]), abs(p["xy"][1] - CENTRE_XY[1])) <= NEAR_CENTRE_M + 1e-9]
    near_mean = C.stats([p["e3d"] for p in near])["mean"]
    return {"points": pts,
            "point_e3d_m": C.stats(e_pts),
            "frame_e3d_m": C.stats([e["e3d"] for e in frame]),
            "frame_eh_m": C.stats([e["eh"] for e in frame]),
            "frame_abs_ez_m": C.stats([abs(e["ez"]) for e in frame]),
            "near_centre": {"n_points": len(near), "e3d_mean_m": near_mean,
                            "abs_ez_mean_m": C.stats([abs(p["ez"]) for p in near])["mean"],
                            "ratio_to_grid_mean": near_mean / grid_mean if grid_mean > 0 else float("nan")},
            "frames": len(records), "failed_frames": sum(not e["ok"] for e in frame),
            "points_without_fix": sum(p["n_ok"] == 0 for p in pts)}


def map_figure(path: Path, summaries: dict, lamps_xy=((0.0, 0.0), (0.6, 0.0))) -> None:
    """Per variant, each grid point's 3-D error (cm) on the floor plan; ``lamps_xy`` (m) marked."""
    plt = C.plt()
    fig, axes = plt.subplots(1, len(summaries), figsize=(5.6 * len(summaries), 4.6), layout="constrained")
    for ax, (name, s) in zip(np.atleast_1d(axes), summaries.items()):
        xy = np.array([p["xy"] for p in s["points"]])
        e = np.array([p["e3d"] for p in s["points"]]) * 100
        bad = ~np.isfinite(e)
        sc = ax.scatter(xy[~bad, 0], xy[~bad, 1], c=e[~bad], s=300, cmap="viridis", marker="s")
        ax.scatter(xy[bad, 0], xy[bad, 1], c="0.7", s=300, marker="s", label="no fix")
        for (x, y), v in zip(xy, e):
            ax.text(x, y, "x" if not np.isfinite(v) else f"{v:.1f}", ha="center", va="center", fontsize=6,
                    color="w")
        ax.plot(*np.transpose(lamps_xy), "r*", ms=10, label="lamps")
        if (~bad).any():
            fig.colorbar(sc, ax=ax, label="3-D error of the point mean (cm)", shrink=0.8)
        ax.set_xlim(CENTRE_XY[0] - GRID_HALF_M - 0.3, CENTRE_XY[0] + GRID_HALF_M + 0.3)
        ax.set_ylim(CENTRE_XY[1] - GRID_HALF_M - 0.3, CENTRE_XY[1] + GRID_HALF_M + 0.3)
        ax.set_title(f"{C.label(name)}: mean {C.fmt(s['point_e3d_m']['mean'], 2, 100)} cm, "
                     f"max {C.fmt(s['point_e3d_m']['max'], 2, 100)} cm", fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal")
        ax.legend(fontsize=7, loc="lower right")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _scatter_figure(path: Path, summaries: dict) -> None:
    """Fig. 4(c): horizontal estimates (red) against the truth (blue), Z ignored."""
    plt = C.plt()
    fig, axes = plt.subplots(1, len(summaries), figsize=(5 * len(summaries), 4.6))
    for ax, (name, s) in zip(np.atleast_1d(axes), summaries.items()):
        xy = np.array([p["xy"] for p in s["points"]])
        est = np.array([p["est_xy"] for p in s["points"]])
        ax.plot(xy[:, 0], xy[:, 1], "b*", ms=8, label="actual")
        ax.plot(est[:, 0], est[:, 1], "r*", ms=6, label="estimated (point mean)")
        ax.set_title(C.label(name), fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    C.save_figure(fig, path)


def run_installations(name: str, seeds: list[int], variants: tuple[str, ...], quick: bool, workers: int,
                      n_images: int, realism: C.Realism | None = None, installation_priors: dict | None = None,
                      n_orient: int | None = None, make=None) -> list[dict]:
    """The grid (or ``make(scene, seed, focal_px)``'s frames) on each installation (``seeds``): one
    phone each (its f, px), its level photo's f0 (Eq. 22) when the paper+f0 variant runs, then
    every frame through ``variants``.  Per installation: seed, scene, focal_px, level photo
    record, jobs and records (in one pool, so the workers stay busy across installations).
    Only the first installation keeps a JPEG."""
    if make is None:
        def make(scene, s, focal_px):
            return make_jobs(scene, s, quick, n_images, focal_px=focal_px, n_orient=n_orient)
    base = []
    for s in seeds:
        scene = C.paper_scene(s, variants, realism=realism)
        if installation_priors:
            scene = replace(scene, installation_priors=dict(installation_priors))
        base.append({"seed": s, "scene": scene, "focal_px": I.phone_focal_px(scene.realism, s), "level": None})
    if C.PAPER_F0 in variants:
        I.with_level_f0(name, base, workers, CENTRE_XY, CEILING_Z)
    return I.run_frames(name, base, lambda b: make(b["scene"], b["seed"], b["focal_px"]), workers)


def installation_metrics(summaries: dict, bound: dict | None = None) -> dict:
    """One installation's headline numbers (m, counts), flat ``variant|metric`` keys."""
    out = {}
    for n, s in summaries.items():
        out |= {f"{n}|mean_m": s["point_e3d_m"]["mean"], f"{n}|max_m": s["point_e3d_m"]["max"],
                f"{n}|near_ratio": s["near_centre"]["ratio_to_grid_mean"],
                f"{n}|frame_median_m": s["frame_e3d_m"]["median"],
                f"{n}|failed_frames": s["failed_frames"], f"{n}|points_without_fix": s["points_without_fix"]}
    for k in ("bound_mean", "bound_max", "efficient_mean", "efficient_max"):
        if bound is not None:
            out[f"bound|{k}_m"] = bound[k]
    return out


def with_bound(runs: list[dict], quick: bool, workers: int, name: str = C.OURS) -> dict:
    """Adds to every installation of ``runs`` the bound of its design and lamps (run["bound"]) over
    the points where variant ``name`` has a fix, with the edge noise measured on the first
    installation's frames; returns that noise."""
    from . import bound as B

    def metrics(r, weight, workers):
        fixed = [p["n_ok"] > 0 for p in per_point(r["records"], name)]
        return B.static_installation_bound(r["scene"], r["jobs"], weight, fixed, workers, r["seed"])
    return B.with_bounds(runs, quick, workers, metrics)


def solver_rows(agg: dict, names) -> list[list[str]]:
    """Per solver in ``names``: grid mean, max (cm), near-centre ratio and failed frames, median
    (10-90 %) over installations, as in the reports' installation tables."""
    return [[C.label(n)] + [I.fmt_spread(agg.get(f"{n}|{k}"), 2, 100) for k in ("mean_m", "max_m")]
            + [I.fmt_spread(agg.get(f"{n}|near_ratio"), 2), I.fmt_spread(agg.get(f"{n}|failed_frames"), 0)]
            for n in names]


def installation_rows(runs: list[dict], agg: dict, names: tuple[str, ...]) -> tuple[str, str]:
    """Markdown: the median (10-90 %) table of ``names`` and the bound, and one row per installation."""
    rows = solver_rows(agg, names)
    if "bound|efficient_mean_m" in agg:
        rows.append(["efficient solver on the same installations (bound model)"]
                    + [I.fmt_spread(agg[f"bound|efficient_{k}_m"], 2, 100) for k in ("mean", "max")] + ["", ""])
        rows.append(["bound per photo, averaged over the installation prior"]
                    + [I.fmt_spread(agg[f"bound|bound_{k}_m"], 2, 100) for k in ("mean", "max")] + ["", ""])
    table = C.md_table(["solver", "mean 3-D per point (cm)", "max 3-D per point (cm)", "near-centre / grid mean",
                        "failed frames"], rows)
    per = []
    for r in runs:
        m = r["metrics"]
        tilts = ", ".join(f"{x['tilt_deg']:.2f}" for x in r["scene"].installation.summary())
        lv = r.get("level") or {}
        per.append([r["seed"], tilts, f"{r['focal_px']:.0f}",
                    C.fmt(lv.get("f0_px", float("nan")) / r["focal_px"], 3) if lv else "-"]
                   + [f"{C.fmt(m.get(f'{n}|mean_m'), 1, 100)} / {C.fmt(m.get(f'{n}|max_m'), 1, 100)}" for n in names]
                   + ([f"{C.fmt(m['bound|efficient_mean_m'], 1, 100)} / {C.fmt(m['bound|efficient_max_m'], 1, 100)}"]
                      if "bound|efficient_mean_m" in m else []))
    head = (["seed", "lamp tilts (°)", "phone f (px)", "level-photo f0 / f"]
            + [f"{C.label(n)}: mean / max (cm)" for n in names]
            + (["efficient solver: mean / max (cm)"] if "bound|efficient_mean_m" in runs[0]["metrics"] else []))
    return table, C.md_table(head, per)


def run(out: Path, *, quick: bool = False, workers: int = 2, seed: int = 0,
        installations: int = I.DEFAULT_INSTALLATIONS) -> dict:
    out = C.output_dir(out)
    # ours + prior: what a phone app would run, with a 5 % focal prior as from EXIF.
    variants = (C.PAPER_F0, C.PAPER, C.OURS, C.OURS_PRIOR)
    seeds = I.installation_seeds(seed, installations)
    n_images = 1 if quick else frames_per_orientation(installations)
    t0 = time.monotonic()
    runs = run_installations(NAME, seeds, variants, quick, workers, n_images)
    noise = with_bound(runs, quick, workers)
    for r in runs:
        r["summaries"] = {name: summarise(r["records"], name) for name in variants}
        r["metrics"] = installation_metrics(r["summaries"], r["bound"])
    agg = I.aggregate([r["metrics"] for r in runs])
    elapsed = time.monotonic() - t0
    first = runs[0]
    scene, records, summaries = first["scene"], first["records"], first["summaries"]
    C.sample_figure(out / "sample.png", records[0], "static")
    map_figure(out / "error_map.png", summaries)
    _scatter_figure(out / "horizontal.png", summaries)
    C.cdf_figure(out / "cdf.png", {f"{C.label(n)}, per point": [p["e3d"] * 100 for p in s["points"]]
                                   for n, s in summaries.items()}
                 | {f"{C.label(n)}, per frame": [C.pose_errors(r, n)["e3d"] * 100 for r in records]
                    for n in summaries},
                 "3-D error (cm)", "Static grid: CDF of 3-D error")
    frames = sum(len(r["records"]) for r in runs)
    params = {"installations": f"{installations} (seeds {seeds[0]}-{seeds[-1]}): each its own lamp tilts, survey "
                               "errors, poses, noise and phone",
              "grid": f"{len(grid_points(quick))} points, {GRID_STEP_M} m step, centre {CENTRE_XY} m",
              "camera height": f"z = {CAMERA_Z} m (lamps at {CEILING_Z} m)",
              "orientations per point": 1 if quick else N_ORIENTATIONS, "frames per orientation": n_images,
              "orientation": f"aimed at the lamps' midpoint + up to {AIM_OFFSET_M} m offset (first one: none), "
                             f"random azimuth, |pitch|, |roll| ≤ 45°",
              "phone": "one per installation, f uniform over the realism's range, unknown to the solvers",
              "paper method's f0": f"as published: once per phone, Eq. 22 on one level photo "
                                   f"{I.LEVEL_PHOTO_HEIGHT_M} m below the lamps' midpoint (H known exactly); "
                                   "the per-photo variant applies Eq. 22 to every photo (H = 2 m)",
              "our installation prior": "3 mm survey, tilt sd 0.5° per component: matched to the simulator "
                                        "(tilt uniform over a 1° cap = sd 0.5°); mismatched: reports/prior",
              "near centre": f"points within {NEAR_CENTRE_M} m (Chebyshev) of the grid centre",
              "edge noise (bound)": f"{noise['sigma_px']:.3f} px, lit share {noise['lit_share']:.2f}, measured on "
                                    f"{noise['n_lamps']} lamps of the first installation"}
    rows = []
    for name, s in summaries.items():
        e, nc = s["point_e3d_m"], s["near_centre"]
        rows.append([C.label(name), C.fmt(e["mean"], 2, 100), C.fmt(e["min"], 2, 100), C.fmt(e["max"], 2, 100),
                     C.fmt(e["std"], 2, 100), C.fmt(s["frame_e3d_m"]["median"], 2, 100),
                     C.fmt(s["frame_abs_ez_m"]["median"], 2, 100), C.fmt(nc["e3d_mean_m"], 2, 100),
                     C.fmt(nc["abs_ez_mean_m"], 2, 100), C.fmt(nc["ratio_to_grid_mean"], 2),
                     f"{s['failed_frames']}/{s['frames']}"])
    rows.append(["paper, published (Fig. 4)", "7.91", "2.86", "16.08", "3.16", "", "", "largest errors here", "", "", ""])
    rows.append(["target", "≤ 2", "", "≤ 6", "", "", "", "", "", "≤ 1.5", ""])
    table = C.md_table(["solver", "mean 3-D (cm)", "min", "max", "std", "median per frame", "median |dz| per frame",
                        "near-centre mean 3-D", "near-centre mean |dz|", "near-centre / grid mean", "failed frames"],
                       rows)
    agg_table, per_table = installation_rows(runs, agg, variants)
    text = C.report_header("Static accuracy on the 3 m × 3 m grid (Fig. 4)", NAME, seed, quick, params, scene,
                           frames, elapsed, installations)
    text += "\n".join(["## Over installations", "",
                       f"Median and 10-90 % range over the {installations} installations of each installation's "
                       "grid mean and max (3-D error of a point's mean position; points without a fix left out), "
                       "all solvers on the same frames:", "", agg_table, "",
                       "Per installation:", "", per_table, "",
                       f"## Results: the first installation (seed {seed})", "",
                       "3-D error of each point's mean position (the paper's averaging over its frames), cm:", "",
                       table, "",
                       "![error map](error_map.png)", "",
                       "Solver status over all frames:", "", C.status_table(records, scene.variants), "",
                       "![CDF](cdf.png)", "",
                       "![horizontal](horizontal.png)", "",
                       "Per point (cm): " + "; ".join(
                           f"{C.label(n)}: " + ", ".join(C.fmt(p['e3d'], 1, 100) for p in s["points"])
                           for n, s in summaries.items()), ""])
    (out / "report.md").write_text(text)
    summary = {"experiment": NAME, "seed": seed, "quick": quick, "frames": frames,
               "elapsed_s": elapsed, "solvers": {n: {k: v for k, v in s.items() if k != "points"}
                                                 for n, s in summaries.items()},
               "points": {n: s["points"] for n, s in summaries.items()},
               "installations": {"n": installations, "seeds": seeds, "frames_per_orientation": n_images,
                                 "frames_per_installation": len(records), "edge_noise": noise,
                                 "tilt_sd_deg": I.tilt_sd_deg(scene.realism), "prior_tilt_sd_deg": 0.5,
                                 "phones_px": [r["focal_px"] for r in runs],
                                 "level_photos": [r["level"] for r in runs],
                                 "per_installation": [r["metrics"] | {"seed": r["seed"]} for r in runs],
                                 "aggregate": agg}}
    C.write_json(out / "summary.json", summary)
    C.write_json(out / "records.json", C.strip_records([x for r in runs for x in r["records"]]), indent=None)
    return summary
