"""Focal length: estimated against true over the camera tilt (Section IV-B3).

The camera is 2 m below the ceiling, tilted by 0..45 deg in a random direction, its axis
meeting the ceiling near the lamps.  Three variants on the same frames: the paper's search,
ours without any prior, and ours with a rough prior (truth times 1 + 5 % noise, sigma 5 %,
as from EXIF).  Reported per tilt: the relative focal error, our predicted sigma against the
spread actually seen, which source our solver claims ("estimated", "prior", "unobservable"),
and the paper's coplanarity check |i . k| at the estimate and at the true focal length.

Why f gets lost: two lamps constrain f only through the angle between their two reconstructed
normals, and near a level camera that angle barely depends on f.  A fixture tilted by a
fraction of a degree then moves f by several percent, so the same frames are also rendered
with perfectly level lamps (and 0.25 deg) to separate that effect from the image noise.
Over several installations (``--installations N``) the frames per tilt are divided among them
(``frames_per_tilt``); headline: median and 10-90 % range of each installation's median |f
error| at tilt > 10 deg; the ablation re-renders the first installation only.
"""
from __future__ import annotations

import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from . import common as C
from . import installations as I
from . import static
from .static import CAMERA_Z, CEILING_Z, CENTRE_XY

NAME = "focal"
TILTS_DEG = np.arange(0, 46, 5)
# The same frames with one imperfection removed at a time: which one costs the focal length?
ABLATIONS = {"lamps level": {"lamp_tilt_max_deg": 0.0},
             "lamps tilted ≤ 0.25°": {"lamp_tilt_max_deg": 0.25},
             "exact database": {"db_sigma_m": 0.0},
             "ideal: level lamps, exact database, no distortion": {"lamp_tilt_max_deg": 0.0, "db_sigma_m": 0.0,
                                                                   "distortion": (0.0,) * 5}}
MAIN_LABEL = "all imperfections (default)"


def frames_per_tilt(quick: bool, installations: int = 1) -> int:
    """The single-installation design's 8 frames per tilt, divided among the installations (at
    least 2, so that each installation's median over tilt > 10 deg has 14 frames)."""
    return 1 if quick else max(2, round(8 / max(installations, 1)))


def make_jobs(realism: C.Realism, lamps, seed: int, quick: bool, installations: int = 1,
              focal_px: float | None = None) -> list[C.FrameJob]:
    """Frames over the tilts (``frames_per_tilt`` each); every frame with the phone's focal
    length ``focal_px`` (px) if given, else one drawn per frame."""
    from ..geometry.attitude import rotation_from_euler
    rng = np.random.default_rng([seed, 3])
    tilts, n_images = (np.array([0, 30]) if quick else TILTS_DEG), frames_per_tilt(quick, installations)
    profile = realism.true_profile()
    jobs = []
    for tilt_deg in tilts:
        for k in range(n_images):
            for _ in range(200):
                psi = rng.uniform(0, 2 * math.pi)
                tau = math.radians(tilt_deg)
                pitch, roll = C.angles_from_axis([math.sin(tau) * math.cos(psi), math.sin(tau) * math.sin(psi),
                                                  math.cos(tau)])
                az = float(rng.uniform(-math.pi, math.pi))
                off = rng.uniform(-0.3, 0.3, 2)
                aim = np.array([CENTRE_XY[0] + off[0], CENTRE_XY[1] + off[1], CEILING_Z])
                axis = C.axis_from_angles(pitch, roll)
                pos = aim - axis * (CEILING_Z - CAMERA_Z) / axis[2]
                if all(C.lamps_fully_in_view(lamps, profile, realism.focal_range_px[1], pos,
                                             rotation_from_euler(pitch, roll, az), margin_px=40)):
                    break
            else:
                raise RuntimeError(f"no pose with both lamps in view at tilt {tilt_deg}")
            idx = len(jobs)
            f = C.draw_focal(rng, realism)               # drawn either way: same poses
            jobs.append(C.FrameJob(idx, tuple(map(float, pos)), pitch, roll, az, f if focal_px is None else float(focal_px),
                                   C.frame_seed(seed, idx), C.draw_level(rng, realism),
                                   {"tilt_deg": float(tilt_deg)}, keep_jpeg=idx == 0))
    return jobs


def summarise(records, name) -> dict:
    per_tilt = {}
    for r in records:
        per_tilt.setdefault(r["tags"]["tilt_deg"], []).append(r)
    out = {}
    for tilt, recs in sorted(per_tilt.items()):
        v = [r["variants"][name] for r in recs]
        ef = [C.pose_errors(r, name)["ef"] for r in recs]
        sig = [x["sigma_focal_px"] / x["focal_px"] for x in v if x["ok"] and np.isfinite(x.get("sigma_focal_px", np.nan))]
        sources = {}
        for x in v:
            sources[x["focal_source"]] = sources.get(x["focal_source"], 0) + 1
        out[tilt] = {"abs_ef": C.stats([abs(e) for e in ef]), "ef_rms": float(np.sqrt(np.nanmean(np.square(ef))))
                     if any(np.isfinite(ef)) else float("nan"),
                     "pred_sigma_rel": C.stats(sig), "sources": sources,
                     "ik": C.stats([x.get("ik", np.nan) for x in v]),
                     "ik_true_f": C.stats([x.get("ik_true_f", np.nan) for x in v]),
                     "e3d_m": C.stats([C.pose_errors(r, name)["e3d"] for r in recs]),
                     "n": len(recs), "failed": sum(not x["ok"] for x in v), "ef_all": ef, "records": recs}
    above = [abs(e) for t, s in out.items() if t > 10 for e in s["ef_all"]]
    return {"per_tilt": out, "median_abs_ef_tilt_gt_10": C.stats(above)["median"]}


def _figure(path: Path, summaries: dict, records) -> None:
    plt = C.plt()
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
    ax = axes[0]
    for k, (name, s) in enumerate(summaries.items()):
        xs, ys = [], []
        for r in records:
            e = C.pose_errors(r, name)["ef"]
            xs.append(r["tags"]["tilt_deg"] + (k - 1) * 0.6)
            ys.append(100 * e)
        ax.plot(xs, ys, "o", ms=3, alpha=0.6, label=C.label(name))
    if C.OURS in summaries:
        pt = summaries[C.OURS]["per_tilt"]
        t = np.array(list(pt.keys()))
        sg = np.array([100 * v["pred_sigma_rel"]["median"] for v in pt.values()])
        ax.fill_between(t, -sg, sg, color="C1", alpha=0.15, label="ours: predicted ±1σ (median)")
    ax.axhspan(-0.5, 0.5, color="g", alpha=0.15, label="target ±0.5 %")
    ax.set_xlabel("camera tilt from vertical (deg)")
    ax.set_ylabel("f estimated / f true - 1 (%)")
    ax.set_ylim(-40, 40)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax = axes[1]
    for name, s in summaries.items():
        pt = s["per_tilt"]
        ax.plot(list(pt.keys()), [v["ik"]["median"] for v in pt.values()], "o-", label=f"{C.label(name)}: at estimate")
    name0 = next(iter(summaries))
    pt = summaries[name0]["per_tilt"]
    ax.plot(list(pt.keys()), [v["ik_true_f"]["median"] for v in pt.values()], "k--", label="at the true f")
    ax.axhline(0.2, color="r", lw=0.8, label="paper's gate 0.2")
    C.log_axes(ax, "camera tilt from vertical (deg)", "median |i·k|")
    C.save_figure(fig, path)


def _ablation_figure(path: Path, ablation: dict) -> None:
    plt = C.plt()
    fig, ax = plt.subplots(figsize=(8, 5))
    labels = list(dict.fromkeys(label for label, _ in ablation))
    for (label, name), s in ablation.items():
        pt = {t: v for t, v in s["per_tilt"].items() if t > 10}
        ax.plot(list(pt.keys()), [100 * v["abs_ef"]["median"] for v in pt.values()], "o-" if name == C.OURS else "s--",
                color=f"C{labels.index(label)}", label=f"{C.label(name)}: {label}")
    ax.axhline(0.5, color="g", lw=0.8, label="target 0.5 %")
    C.log_axes(ax, "camera tilt from vertical (deg)", "median |f error| (%)")
    C.save_figure(fig, path)


def bound_metrics(r: dict, weight: float, workers: int) -> dict:
    """The bound model's efficient solver on installation ``r`` (its scene and frames): median |f
    error| at tilt > 10 deg (fraction), f unknown (variant "efficient", frames it refuses left out)
    and with the 5 % focal prior ("efficient+prior", beside ours + prior)."""
    from . import bound as B
    return {f"{name}|median_abs_ef_tilt_gt_10":
            B.frame_means(B.efficient_frames(r["scene"], r["jobs"], weight, prior, workers, r["seed"]))["focal_abs_tilted"]
            for name, prior in ((B.EFFICIENT, None), (B.EFFICIENT_PRIOR, r["scene"].prior_sigma_rel))}


def run(out: Path, *, quick: bool = False, workers: int = 2, seed: int = 0,
        installations: int = I.DEFAULT_INSTALLATIONS) -> dict:
    out = C.output_dir(out)
    variants = (C.PAPER_F0, C.PAPER, C.OURS, C.OURS_PRIOR)
    seeds = I.installation_seeds(seed, installations)
    t0 = time.monotonic()
    runs = static.run_installations(
        NAME, seeds, variants, quick, workers, 1,
        make=lambda sc, s, f: make_jobs(sc.realism, sc.installation.true_lamps, s, quick, installations, f))
    from .bound import EFFICIENT, EFFICIENT_PRIOR, with_bounds
    noise = with_bounds(runs, quick, workers, bound_metrics)
    inst = []
    for r in runs:
        m = {f"{n}|median_abs_ef_tilt_gt_10": summarise(r["records"], n)["median_abs_ef_tilt_gt_10"] for n in variants}
        r["metrics"] = m | r["bound"]
        inst.append(r["metrics"] | {"seed": r["seed"]})
    agg = I.aggregate([r["metrics"] for r in runs])
    # The first installation in detail: the ablation re-renders its tilted frames (tilt > 10 deg,
    # where f is meant to be observable) with one imperfection removed at a time.
    scene, jobs = runs[0]["scene"], runs[0]["jobs"]
    realism = scene.realism
    abl_jobs = [replace(j, keep_jpeg=False) for j in jobs if j.tags["tilt_deg"] > 10]
    ablation_scenes = []
    for label, change in ABLATIONS.items():
        r = replace(realism, **change)
        ablation_scenes.append((label, C.paper_scene(seed, realism=r)))
    tasks = []
    for _, sc in ablation_scenes:
        tasks += [(sc, j) for j in abl_jobs]
    results = runs[0]["records"] + C.run_tasks(f"{NAME}: ablation", C.run_frame, tasks, workers)
    elapsed = time.monotonic() - t0
    records = results[:len(jobs)]
    frames = sum(len(r["records"]) for r in runs) + len(tasks)
    C.sample_figure(out / "sample.png", records[0], "focal")
    summaries = {name: summarise(records, name) for name in scene.variants}
    ablation = {}
    for name in (C.PAPER, C.OURS):
        ablation[(MAIN_LABEL, name)] = summaries[name]
    for k, (label, _) in enumerate(ablation_scenes):
        recs = results[len(jobs) + len(abl_jobs) * k:len(jobs) + len(abl_jobs) * (k + 1)]
        for name in (C.PAPER, C.OURS):
            ablation[(label, name)] = summarise(recs, name)
    _figure(out / "focal_vs_tilt.png", summaries, records)
    _ablation_figure(out / "lamp_tilt_ablation.png", ablation)

    rows = []
    tilts = list(next(iter(summaries.values()))["per_tilt"].keys())
    for t in tilts:
        row = [f"{t:.0f}"]
        for name, s in summaries.items():
            v = s["per_tilt"][t]
            src = ", ".join(f"{k} {n}" for k, n in sorted(v["sources"].items()))
            row += [C.fmt(v["abs_ef"]["median"], 2, 100),
                    C.fmt(v["pred_sigma_rel"]["median"], 2, 100) if name != C.PAPER else "-",
                    C.fmt(v["ik"]["median"], 4), src]
        row.append(C.fmt(summaries[C.PAPER]["per_tilt"][t]["ik_true_f"]["median"], 4))
        rows.append(row)
    header = ["tilt (°)"]
    for name in summaries:
        lab = C.label(name)
        header += [f"{lab}: median abs f err (%)", "predicted σ (%)", "median abs i·k", "focal source"]
    header.append("abs i·k at true f")
    abl_rows = [[label, C.label(n), C.fmt(s["median_abs_ef_tilt_gt_10"], 2, 100),
                 C.fmt(C.stats([e for t, v in s["per_tilt"].items() if t > 10
                                for e in [C.pose_errors(r, n)["e3d"] for r in v["records"]]])["median"], 2, 100),
                 f"{sum(v['failed'] for t, v in s['per_tilt'].items() if t > 10)}/"
                 f"{sum(v['n'] for t, v in s['per_tilt'].items() if t > 10)}"]
                for (label, n), s in ablation.items()]
    head_rows = [[C.label(n), C.fmt(s["median_abs_ef_tilt_gt_10"], 2, 100),
                  C.fmt(C.stats([v["e3d_m"]["median"] for v in s["per_tilt"].values()])["median"], 2, 100)]
                 for n, s in summaries.items()] + [["target", "≤ 0.5", ""]]
    params = {"installations": f"{installations} (seeds {seeds[0]}-{seeds[-1]}): each its own lamp tilts, survey "
                               "errors, poses, noise and phone",
              "tilts": f"{list(TILTS_DEG) if not quick else [0, 30]} deg, random tilt direction and azimuth",
              "frames per tilt": frames_per_tilt(quick, installations),
              "phone": "one per installation, f uniform over the realism's range, unknown to the solvers",
              "paper method's f0": "as published: once per phone from a level photo (Eq. 22); or Eq. 22 per photo",
              "prior (ours + prior)": f"mean = true f × (1 + {scene.prior_sigma_rel} N(0,1)), σ = {scene.prior_sigma_rel:.0%}",
              "ablation": "the frames with tilt > 10° again, one imperfection removed at a time: "
                          + "; ".join(f"{k}: {v}" for k, v in ABLATIONS.items()) + " (paper and ours only)"}
    agg_rows = [[C.label(n), I.fmt_spread(agg[f"{n}|median_abs_ef_tilt_gt_10"], 2, 100)]
                for n in variants + (EFFICIENT, EFFICIENT_PRIOR)]
    per_rows = [[r["seed"], ", ".join(f"{x['tilt_deg']:.2f}" for x in r["scene"].installation.summary()),
                 f"{r['focal_px']:.0f}", C.fmt(r["level"]["f0_px"] / r["focal_px"], 3)]
                + [C.fmt(r["metrics"][f"{n}|median_abs_ef_tilt_gt_10"], 2, 100)
                   for n in variants + (EFFICIENT, EFFICIENT_PRIOR)]
                for r in runs]
    text = C.report_header("Focal length against tilt (Section IV-B3)", NAME, seed, quick, params, scene,
                           frames, elapsed, installations)
    text += "\n".join([
        "## Over installations", "",
        f"Median and 10-90 % range over the {installations} installations of each installation's median "
        "|f error| at tilt > 10° (%):", "",
        C.md_table(["solver", "median abs f error, tilt > 10° (%)"], agg_rows), "",
        "Per installation (median |f error| at tilt > 10°, %):", "",
        C.md_table(["seed", "lamp tilts (°)", "phone f (px)", "level-photo f0 / f"]
                   + [C.label(n) for n in variants + (EFFICIENT, EFFICIENT_PRIOR)], per_rows), "",
        "The efficient solvers are the bound model's (receiver.eval.bound, the installation prior the simulator "
        "draws from; f unknown, or the 5 % focal prior of ours + prior) on each installation's own lamps and the "
        "very same poses; frames they would refuse as focal_unobservable are left out.", "",
        f"## Results: the first installation (seed {seed})", "",
        "Median |f error| over the frames with tilt > 10° (target ≤ 0.5 %) and median 3-D error:", "",
        C.md_table(["solver", "median abs f error, tilt > 10° (%)", "median 3-D error (cm)"], head_rows), "",
        "![focal vs tilt](focal_vs_tilt.png)", "",
        "Left: every frame's relative focal error, our predicted ±1σ band. Right: the paper's coplanarity "
        "check |i·k| at each solver's estimate and at the true focal length (the residual the lamp tilts "
        "leave even with the right f).", "",
        C.md_table(header, rows), "",
        "Focal source is what our solver claims: `estimated` from the images, `prior` when the data are "
        "too weak and the prior dominates, `unobservable` when the data are too weak and no prior was "
        "given (the fix is then refused rather than returned with an arbitrary f).", "",
        "### Which imperfection costs the focal length", "",
        "The same poses and seeds (tilt > 10°) rendered with one imperfection removed at a time:", "",
        C.md_table(["rendered with", "solver", "median abs f error (%)", "median 3-D error (cm)", "no fix"],
                   abl_rows), "",
        "![ablation](lamp_tilt_ablation.png)", "",
        "Solver status over all frames:", "", C.status_table(records, scene.variants), ""])
    (out / "report.md").write_text(text)
    summary = {"experiment": NAME, "seed": seed, "quick": quick, "frames": frames, "elapsed_s": elapsed,
               "installations": {"n": installations, "seeds": seeds, "frames_per_installation": len(records),
                                 "edge_noise": noise,
                                 "phones_px": [r["focal_px"] for r in runs],
                                 "level_photos": [r["level"] for r in runs], "per_installation": inst,
                                 "aggregate": agg},
               "solvers": {n: {"median_abs_ef_tilt_gt_10": s["median_abs_ef_tilt_gt_10"],
                               "per_tilt": {t: {k: v for k, v in pt.items() if k not in ("ef_all", "records")}
                                            for t, pt in s["per_tilt"].items()}}
                           for n, s in summaries.items()},
               "ablation": {f"{label}|{n}": s["median_abs_ef_tilt_gt_10"] for (label, n), s in ablation.items()}}
    C.write_json(out / "summary.json", summary)
    C.write_json(out / "records.json", C.strip_records([x for r in runs for x in r["records"]] + results[len(jobs):]),
                 indent=None)
    return summary
