"""Static accuracy over the paper's 3 m x 3 m grid (Section IV-B1, Fig. 4).

49 points on a 0.5 m grid centred under the lamps' midpoint, camera 2 m below the ceiling.
Three orientations per point (aimed at the lamps with a random offset, random azimuth, pitch
and roll within +-45 deg, both lamps whole in view), ten frames each.  As in the paper, a point's
position is the mean of its successful fixes; its error is the 3-D distance of that mean to the
truth.  Per-frame errors are reported too (averaging hides noise).
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from . import common as C

NAME = "static"
CEILING_Z = 2.5
CAMERA_Z = 0.5                       # 2 m below the lamps
GRID_STEP_M = 0.5
GRID_HALF_M = 1.5
CENTRE_XY = (0.3, 0.0)               # midpoint of the two lamps
MAX_ANGLE = math.radians(45)
AIM_OFFSET_M = 0.25
NEAR_CENTRE_M = 0.5                  # "near the centre": the 3 x 3 central points


def grid_points(quick: bool) -> list[tuple[float, float]]:
    ticks = np.arange(-GRID_HALF_M, GRID_HALF_M + 1e-9, GRID_STEP_M)
    pts = [(CENTRE_XY[0] + dx, CENTRE_XY[1] + dy) for dy in ticks for dx in ticks]
    if quick:
        return [pts[24], pts[0], pts[32]]          # centre, a corner, one in between
    return pts


def make_jobs(scene: C.Scene, seed: int, quick: bool) -> list[C.FrameJob]:
    rng = np.random.default_rng([seed, 1])
    n_orient, n_images = (1, 1) if quick else (3, 10)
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
                jobs.append(C.FrameJob(idx, pos, *ang, focal_px=C.draw_focal(rng, scene.realism),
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
        ax.set_title(f"{C.LABELS.get(name, name)}: mean {C.fmt(s['point_e3d_m']['mean'], 2, 100)} cm, "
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
        ax.set_title(C.LABELS.get(name, name), fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    C.save_figure(fig, path)


def run(out: Path, *, quick: bool = False, workers: int = 2, seed: int = 0) -> dict:
    out = C.output_dir(out)
    # ours + prior: what a phone app would run, with a 5 % focal prior as from EXIF.
    scene = C.paper_scene(seed, (C.PAPER, C.OURS, C.OURS_PRIOR))
    jobs = make_jobs(scene, seed, quick)
    t0 = time.monotonic()
    records = C.run_jobs(NAME, scene, jobs, workers)
    elapsed = time.monotonic() - t0
    C.sample_figure(out / "sample.png", records[0], "static")
    summaries = {name: summarise(records, name) for name in scene.variants}
    map_figure(out / "error_map.png", summaries)
    _scatter_figure(out / "horizontal.png", summaries)
    C.cdf_figure(out / "cdf.png", {f"{C.LABELS[n]}, per point": [p["e3d"] * 100 for p in s["points"]]
                                   for n, s in summaries.items()}
                 | {f"{C.LABELS[n]}, per frame": [C.pose_errors(r, n)["e3d"] * 100 for r in records]
                    for n in summaries},
                 "3-D error (cm)", "Static grid: CDF of 3-D error")

    params = {"grid": f"{len(grid_points(quick))} points, {GRID_STEP_M} m step, centre {CENTRE_XY} m",
              "camera height": f"z = {CAMERA_Z} m (lamps at {CEILING_Z} m)",
              "orientations per point": 1 if quick else 3, "frames per orientation": 1 if quick else 10,
              "orientation": f"aimed at the lamps' midpoint + up to {AIM_OFFSET_M} m offset (first one: none), "
                             f"random azimuth, |pitch|, |roll| ≤ 45°",
              "near centre": f"points within {NEAR_CENTRE_M} m (Chebyshev) of the grid centre"}
    rows = []
    for name, s in summaries.items():
        e, nc = s["point_e3d_m"], s["near_centre"]
        rows.append([C.LABELS[name], C.fmt(e["mean"], 2, 100), C.fmt(e["min"], 2, 100), C.fmt(e["max"], 2, 100),
                     C.fmt(e["std"], 2, 100), C.fmt(s["frame_e3d_m"]["median"], 2, 100),
                     C.fmt(s["frame_abs_ez_m"]["median"], 2, 100), C.fmt(nc["e3d_mean_m"], 2, 100),
                     C.fmt(nc["abs_ez_mean_m"], 2, 100), C.fmt(nc["ratio_to_grid_mean"], 2),
                     f"{s['failed_frames']}/{s['frames']}"])
    rows.append(["paper, published (Fig. 4)", "7.91", "2.86", "16.08", "3.16", "", "", "largest errors here", "", "", ""])
    rows.append(["target", "≤ 2", "", "≤ 6", "", "", "", "", "", "≤ 1.5", ""])
    table = C.md_table(["solver", "mean 3-D (cm)", "min", "max", "std", "median per frame", "median |dz| per frame",
                        "near-centre mean 3-D", "near-centre mean |dz|", "near-centre / grid mean", "failed frames"],
                       rows)
    text = C.report_header("Static accuracy on the 3 m × 3 m grid (Fig. 4)", NAME, seed, quick, params, scene,
                           len(records), elapsed)
    text += "\n".join(["## Results", "",
                       "3-D error of each point's mean position (the paper's averaging over its frames), cm:", "",
                       table, "",
                       "![error map](error_map.png)", "",
                       "Solver status over all frames:", "", C.status_table(records, scene.variants), "",
                       "![CDF](cdf.png)", "",
                       "![horizontal](horizontal.png)", "",
                       "Per point (cm): " + "; ".join(
                           f"{C.LABELS[n]}: " + ", ".join(C.fmt(p['e3d'], 1, 100) for p in s["points"])
                           for n, s in summaries.items()), ""])
    (out / "report.md").write_text(text)
    summary = {"experiment": NAME, "seed": seed, "quick": quick, "frames": len(records),
               "elapsed_s": elapsed, "solvers": {n: {k: v for k, v in s.items() if k != "points"}
                                                 for n, s in summaries.items()},
               "points": {n: s["points"] for n, s in summaries.items()}}
    C.write_json(out / "summary.json", summary)
    C.write_json(out / "records.json", C.strip_records(records), indent=None)
    return summary
