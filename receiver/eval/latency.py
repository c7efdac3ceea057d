"""Latency per stage (Section IV-D, Fig. 9): 200 runs of the whole receiver on 12 MP frames.

A few frames are rendered once (2 m below the lamps, tilted 10-30 deg) and kept as JPEG bytes.
Each run decodes one of them (cv2.imdecode, timed apart: the paper's 182 ms include it but a
phone's camera API can deliver the decoded frame) and locates it with both solvers on the same
in-memory frame, one after the other, in this process with OpenCV on one thread - the
numbers are for one core.  Stages come from ``locate``'s own timing (``Fix.timing_ms``).
Also used by scripts/bench.py.
"""
from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from . import common as C

NAME = "latency"
RUNS = 200
N_FRAMES = 5
STAGES = ("decode_jpeg", "detect", "ellipse", "decode_id", "solve", "pipeline", "total")


def make_frames(seed: int, n: int, realism: C.Realism | None = None) -> tuple[C.Scene, list[dict]]:
    """``n`` fixed frames: [{"jpeg": bytes, "job": FrameJob}], and their scene."""
    from .focal import make_jobs as focal_jobs
    scene = C.paper_scene(seed, realism=realism)
    realism = scene.realism
    jobs = [j for j in focal_jobs(realism, scene.installation.true_lamps, seed, quick=False)
            if 10 <= j.tags["tilt_deg"] <= 30]
    rng = np.random.default_rng([seed, 6])
    picked = [jobs[k] for k in rng.choice(len(jobs), size=min(n, len(jobs)), replace=False)]
    frames = []
    for job in picked:
        jpeg, truth = C.render_jpeg(scene, job)
        frames.append({"jpeg": jpeg, "job": job, "truth": truth})
    return scene, frames


def time_pipeline(scene: C.Scene, frames: list[dict], runs: int, progress: bool = True) -> dict:
    """Per solver variant, per stage, the list of times (ms) over ``runs`` runs."""
    from ..locate import locate
    cv2.setNumThreads(1)
    db = C.MemoryDB(scene.installation.db_lamps)
    profile = scene.realism.receiver_profile()
    out = {name: {s: [] for s in STAGES} | {"status": []} for name in (C.PAPER, C.OURS)}
    bar = C.Progress(NAME, runs) if progress else None
    for k in range(runs):
        frame = frames[k % len(frames)]
        t0 = time.perf_counter()
        gray = cv2.imdecode(np.frombuffer(frame["jpeg"], np.uint8), cv2.IMREAD_GRAYSCALE)
        t_dec = 1e3 * (time.perf_counter() - t0)
        for name in (C.PAPER, C.OURS):
            fix = locate(gray, db, profile, solver="paper" if name == C.PAPER else "default")
            tm = fix.timing_ms
            rec = out[name]
            rec["decode_jpeg"].append(t_dec)
            for s in ("detect", "ellipse", "decode_id", "solve"):
                rec[s].append(tm.get(s, float("nan")))
            rec["pipeline"].append(tm["total"])             # in-memory frame -> fix
            rec["total"].append(tm["total"] + t_dec)
            rec["status"].append(fix.status)
        if bar:
            bar.step()
    return out


def time_solvers(scene: C.Scene, frames: list[dict], runs: int) -> dict:
    """The solvers alone on fixed observations (the fits of the first frame), ms per call:
    {solver: {"total": [...], and per phase the solver reports in PoseResult.timing_s: [...]}}."""
    from ..locate import locate
    from ..pose import CameraModel, solve_pose
    gray = cv2.imdecode(np.frombuffer(frames[0]["jpeg"], np.uint8), cv2.IMREAD_GRAYSCALE)
    profile = scene.realism.receiver_profile()
    fix = locate(gray, C.MemoryDB(scene.installation.db_lamps), profile)
    obs = [r.observation() for r in fix.lamps if r.lamp is not None and r.fit is not None and not r.partial]
    cam = CameraModel.from_profile(profile)
    out = {}
    for name, solver in ((C.PAPER, "paper"), (C.OURS, "default")):
        times = {"total": []}
        for _ in range(runs):
            t0 = time.perf_counter()
            result = solve_pose(obs, cam, solver=solver)
            times["total"].append(1e3 * (time.perf_counter() - t0))
            for phase, t in (result.timing_s or {}).items():
                if phase != "total":
                    times.setdefault(phase, []).append(1e3 * t)
        out[name] = times
    return out


def _figure(path: Path, timing: dict) -> None:
    plt = C.plt()
    fig, axes = plt.subplots(1, 2, figsize=(13, 4), gridspec_kw={"width_ratios": [3, 2]})
    ax = axes[0]
    for name, rec in timing.items():
        t = np.array(rec["total"])
        ax.plot(np.arange(1, len(t) + 1), t, ".-", ms=3, lw=0.6, label=f"{C.LABELS[name]} (mean {t.mean():.1f} ms)")
        ax.axhline(t.mean(), color="r" if name == C.PAPER else "k", lw=0.8)
    ax.axhline(182, color="m", ls="--", lw=0.8, label="paper, published: 182 ms (phone)")
    C.log_axes(ax, "run", "JPEG decode + pipeline (ms)")
    ax = axes[1]
    stages = ("decode_jpeg", "detect", "ellipse", "decode_id", "solve")
    x = np.arange(len(timing))
    bottom = np.zeros(len(timing))
    for s in stages:
        m = np.array([np.nanmedian(rec[s]) for rec in timing.values()])
        ax.bar(x, m, bottom=bottom, label=s)
        bottom += m
    ax.set_xticks(x, [C.LABELS[n] for n in timing], fontsize=8)
    ax.set_ylabel("median per stage (ms)")
    ax.legend(fontsize=7)
    C.save_figure(fig, path)


def stage_table(timing: dict) -> tuple[str, dict]:
    med = {n: {s: float(np.nanmedian(rec[s])) for s in STAGES} for n, rec in timing.items()}
    rows = []
    for s in STAGES:
        p, o = med[C.PAPER][s], med[C.OURS][s]
        rows.append([s, C.fmt(p, 2), C.fmt(o, 2), C.fmt(o / p if p > 0 else float("nan"), 2),
                     C.fmt(float(np.nanpercentile(timing[C.OURS][s], 90)), 2)])
    return C.md_table(["stage", "paper method median (ms)", "ours median (ms)", "ours / paper", "ours p90 (ms)"],
                      rows), med


def run(out: Path, *, quick: bool = False, workers: int = 2, seed: int = 0) -> dict:
    out = C.output_dir(out)
    runs, n_frames = (4, 2) if quick else (RUNS, N_FRAMES)
    t0 = time.monotonic()
    scene, frames = make_frames(seed, n_frames)
    timing = time_pipeline(scene, frames, runs)
    solver_only = time_solvers(scene, frames, max(runs, 20))
    elapsed = time.monotonic() - t0
    C.sample_figure(out / "sample.png", {"jpeg": frames[0]["jpeg"], "truth_full": frames[0]["truth"]}, "latency")
    _figure(out / "latency.png", timing)
    table, med = stage_table(timing)
    so = {n: C.stats(v["total"]) for n, v in solver_only.items()}
    phases = {n: {p: C.stats(t)["median"] for p, t in v.items() if p != "total"} for n, v in solver_only.items()}
    params = {"runs": runs, "frames": f"{n_frames} fixed 12 MP frames, tilt 10-30°, cycled",
              "threads": "one (cv2.setNumThreads(1)); both solvers in this process, one after the other",
              "workers": "ignored: timing runs in one process"}
    text = C.report_header("Latency per stage (Fig. 9)", NAME, seed, quick, params, scene, runs, elapsed)
    text += "\n".join([
        "## Results", "",
        "`pipeline` = in-memory 8-bit frame to fix (detect + ellipse + decode_id + lookup + solve); "
        "`total` = JPEG decode + pipeline.", "",
        table, "",
        "Targets: pipeline ≤ 25 ms median on one core, solver ≤ 2 ms. Paper, published: 182 ms mean "
        "(157-220 ms) on a Snapdragon 855 phone, JPEG decode and ID decoding included.", "",
        "Solvers alone on the fixed lamp fits of the first frame ({} calls): ".format(len(solver_only[C.PAPER]["total"]))
        + "; ".join(f"{C.LABELS[n]}: median {C.fmt(s['median'], 3)} ms, p90 {C.fmt(s['p90'], 3)} ms"
                    + "".join(f", {p} {C.fmt(m, 3)}" for p, m in phases[n].items())
                    for n, s in so.items())
        + f"; ours / paper = {C.fmt(so[C.OURS]['median'] / so[C.PAPER]['median'], 3)}.", "",
        "![latency](latency.png)", "",
        "Status of the runs: " + "; ".join(
            f"{C.LABELS[n]}: " + ", ".join(f"{s} {rec['status'].count(s)}" for s in sorted(set(rec["status"])))
            for n, rec in timing.items()), "",
        f"Host: {C.host_note()}. Times on a shared VM include interference from other processes; medians are "
        "robust to it, means and maxima are not.", ""])
    (out / "report.md").write_text(text)
    js = {"experiment": NAME, "seed": seed, "quick": quick, "runs": runs, "elapsed_s": elapsed,
          "median_ms": med, "solver_only_ms": so, "solver_phase_median_ms": phases,
          "mean_total_ms": {n: float(np.mean(rec["total"])) for n, rec in timing.items()}}
    C.write_json(out / "summary.json", js)
    return js
