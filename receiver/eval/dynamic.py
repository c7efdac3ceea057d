"""A walker under ten lamps (Section IV-C/D, Figs. 7-8).

Ten lamps in two rows (y = 0 and 1.2 m, x = 0..2.4 m every 0.6 m, ceiling 2.5 m).  The walker
goes in a straight line along x between the rows with the phone at hand height (1.2 m) held
face up, long side across the rows (azimuth 90 deg), with natural sway: a step-frequency bob and
pitch wobble, a slower lateral sway and roll, small heading wiggle, plus jitter.  Per frame:
the paper's method uses the two whole lamps nearest the image centre (so the group switches as
the walker moves), with f0 as published (Eq. 22 once per phone, on a level photo 2 m below the
lamps' centre) and with f0 per photo, ours uses every whole lamp in view, and "ours on the paper's two lamps" runs
our solver on exactly the paper's pair, to separate the solver from the lamp choice; "ours +
prior" adds a 5 % focal prior as a phone app would have from EXIF (the phone is nearly level, so
the images alone hardly fix f).

Over several installations (``--installations N``, receiver.eval.installations) the walk is
repeated once per installation (its own lamp tilts, survey errors, sway and phone, calibrated
from its own photos); the headline numbers are the median and 10-90 % range of each walk's
median 3-D error.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from . import common as C
from . import installations as I

NAME = "dynamic"
CEILING_Z = 2.5
ROW_Y = (0.0, 1.2)
LAMP_X = (0.0, 0.6, 1.2, 1.8, 2.4)
WALK_Y = 0.6
HAND_Z = 1.2
WALK_X = (-0.3, 2.7)
STEP_M = 0.05
STRIDE_M = 0.7                 # one step: bob and pitch wobble
VARIANTS = (C.PAPER_F0, C.PAPER, C.OURS, "ours-2", C.OURS_PRIOR, C.OURS_CALIBRATED)
LEVEL_XY = (float(np.mean(LAMP_X)), float(np.mean(ROW_Y)))    # the paper's level photo (f0), below the lamps' centre
N_CALIBRATION = 12             # photos for `vlp camera calibrate-focal` (receiver/eval/calibrated.py)


def lamps() -> list[tuple[int, tuple[float, float, float]]]:
    out = []
    for r, y in enumerate(ROW_Y):
        for k, x in enumerate(LAMP_X):
            out.append((20 + 10 * r + k, (x, y, CEILING_Z)))
    return out


def make_jobs(scene: C.Scene, seed: int, quick: bool) -> list[C.FrameJob]:
    rng = np.random.default_rng([seed, 5])
    xs = np.arange(WALK_X[0], WALK_X[1] + 1e-9, STEP_M)
    if quick:
        xs = np.array([0.3, 1.5, 2.1])
    f = C.draw_focal(rng, scene.realism)           # one phone for the whole walk
    phase = rng.uniform(0, 2 * math.pi, 4)
    jobs = []
    for x in xs:
        s = x - WALK_X[0]
        y = WALK_Y + 0.03 * math.sin(2 * math.pi * s / (2 * STRIDE_M) + phase[0]) + rng.normal(0, 0.005)
        z = HAND_Z + 0.02 * math.sin(2 * math.pi * s / STRIDE_M + phase[1]) + rng.normal(0, 0.003)
        pitch = math.radians(4 * math.sin(2 * math.pi * s / STRIDE_M + phase[2]) + rng.normal(0, 1))
        roll = math.radians(3 * math.sin(2 * math.pi * s / (2 * STRIDE_M) + phase[3]) + rng.normal(0, 1))
        az = math.radians(90 + 2 * math.sin(2 * math.pi * s / (3 * STRIDE_M)) + rng.normal(0, 0.5))
        idx = len(jobs)
        jobs.append(C.FrameJob(idx, (float(x), float(y), float(z)), pitch, roll, az, f, C.frame_seed(seed, idx),
                               C.draw_level(rng, scene.realism), {"x": float(x)}, keep_jpeg=idx == 0))
    return jobs


def _track_figure(path: Path, records, installation) -> None:
    plt = C.plt()
    fig, axes = plt.subplots(len(VARIANTS), 1, figsize=(10, 3.2 * len(VARIANTS)), sharex=True)
    truth = np.array([r["truth"]["position_m"] for r in records])
    lx = [lamp.position_m[0] for lamp in installation.db_lamps]
    ly = [lamp.position_m[1] for lamp in installation.db_lamps]
    for ax, name in zip(axes, VARIANTS):
        est = np.array([r["variants"][name]["position_m"] for r in records], float)
        ax.plot(lx, ly, "o", color="orange", ms=9, label="lamps")
        for lamp in installation.db_lamps:
            ax.annotate(str(lamp.id), lamp.position_m[:2], fontsize=7, ha="center", va="bottom",
                        xytext=(0, 6), textcoords="offset points")
        ax.plot(truth[:, 0], truth[:, 1], "b-", lw=1.5, label="actual")
        ax.plot(est[:, 0], est[:, 1], "r.-", lw=0.8, ms=4, label="estimated")
        e = [C.pose_errors(r, name)["e3d"] for r in records]
        ax.set_title(f"{C.LABELS[name]}: median 3-D error {C.fmt(C.stats(e)['median'], 1, 100)} cm, "
                     f"{sum(not r['variants'][name]['ok'] for r in records)} of {len(records)} frames without fix",
                     fontsize=9)
        ax.set_ylabel("y (m)")
        ax.set_ylim(-0.4, 1.6)
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right", ncol=3)
    axes[-1].set_xlabel("x (m)")
    C.save_figure(fig, path)


def _error_figure(path: Path, records) -> None:
    plt = C.plt()
    fig, ax = plt.subplots(figsize=(10, 4))
    x = np.array([r["tags"]["x"] for r in records])
    for name in VARIANTS:
        e = np.array([C.pose_errors(r, name)["e3d"] for r in records]) * 100
        ax.plot(x, e, ".-", label=C.LABELS[name])
    groups = [tuple(sorted(r["variants"][C.PAPER]["used_ids"])) for r in records]
    for k in range(1, len(groups)):
        if groups[k] != groups[k - 1]:
            ax.axvline(0.5 * (x[k] + x[k - 1]), color="0.6", lw=0.7, ls=":")
    C.log_axes(ax, "walker x (m); dotted: the paper's lamp pair switches", "3-D error (cm)", 8)
    C.save_figure(fig, path)


def walk_summary(records: list[dict], name: str) -> dict:
    """One walk's statistics of variant ``name`` (m, counts)."""
    errs = [C.pose_errors(r, name) for r in records]
    return {"e3d_m": C.stats([e["e3d"] for e in errs]), "eh_m": C.stats([e["eh"] for e in errs]),
            "abs_ez_m": C.stats([abs(e["ez"]) for e in errs]),
            "failed": sum(not e["ok"] for e in errs), "frames": len(errs),
            "n_lamps_used": C.stats([len(r["variants"][name]["used_ids"]) for r in records])}


def bound_metrics(r: dict, weight: float, workers: int) -> dict:
    """The bound model's efficient solver on walk ``r`` (its scene, all ten lamps, its frames):
    the walk's median 3-D error (m) over the frames it does not refuse and how many those are,
    f unknown ("efficient"), with the 5 % focal prior ("efficient+prior") and f known
    ("efficient+f_known"), as the walk's own ``variant|metric`` keys."""
    from . import bound as B
    out = {}
    for name, focal_prior in ((B.EFFICIENT, None), (B.EFFICIENT_PRIOR, r["scene"].prior_sigma_rel),
                              (B.EFFICIENT_F_KNOWN, 0.0)):
        f = B.frame_means(B.efficient_frames(r["scene"], r["jobs"], weight, focal_prior, workers, r["seed"]))
        out |= {f"{name}|median_m": f["median_m"], f"{name}|fixed_frames": f["kept_frames"]}
    return out


def run(out: Path, *, quick: bool = False, workers: int = 2, seed: int = 0,
        installations: int = I.DEFAULT_INSTALLATIONS) -> dict:
    from .calibrated import run_phones
    out = C.output_dir(out)
    seeds = I.installation_seeds(seed, installations)
    # The walker's phone calibrated beforehand: photos of neighbouring lamps of a row from nearby.
    n_row = len(LAMP_X)
    pairs = [(r * n_row + k, r * n_row + k + 1) for r in range(len(ROW_Y)) for k in range(n_row - 1)]

    def phone(realism, s):
        # The walk draws its phone first (make_jobs); the same draw, without the scene.
        return C.draw_focal(np.random.default_rng([s, 5]), realism)

    def make_test(scene, focal_px, s):
        jobs = make_jobs(scene, s, quick)
        if jobs[0].focal_px != focal_px:       # the calibration photos must be of the walk's phone
            raise RuntimeError(f"walk phone {jobs[0].focal_px} px is not the calibrated phone {focal_px} px")
        return jobs

    n_cal = 4 if quick else N_CALIBRATION
    t0 = time.monotonic()
    runs = run_phones(NAME, seeds, VARIANTS, n_cal, workers, phone, make_test,
                      nominal=lamps(), pairs=pairs, spread_m=1.0, camera_z_m=HAND_Z, level_xy=LEVEL_XY)
    from .bound import EFFICIENT, EFFICIENT_F_KNOWN, EFFICIENT_PRIOR, with_bounds
    noise = with_bounds(runs, quick, workers, bound_metrics)
    for r in runs:
        r["summaries"] = {name: walk_summary(r["records"], name) for name in VARIANTS}
        r["metrics"] = {f"{n}|{k}": v for n, s in r["summaries"].items()
                        for k, v in (("median_m", s["e3d_m"]["median"]), ("fixed_frames", s["frames"] - s["failed"]))}
        r["metrics"] |= r["bound"]
    solvers = VARIANTS + (EFFICIENT, EFFICIENT_PRIOR, EFFICIENT_F_KNOWN)
    agg = I.aggregate([r["metrics"] for r in runs])
    elapsed = time.monotonic() - t0
    first = runs[0]
    scene, records, cal, summaries = first["scene"], first["records"], first["cal"], first["summaries"]
    jobs = first["jobs"]
    C.sample_figure(out / "sample.png", records[0], "dynamic")
    _track_figure(out / "track.png", records, scene.installation)
    _error_figure(out / "error_along_track.png", records)
    groups = [tuple(sorted(r["variants"][C.PAPER]["used_ids"])) for r in records]
    switches = sum(groups[k] != groups[k - 1] for k in range(1, len(groups)))
    rows = [[C.LABELS[n], C.fmt(s["e3d_m"]["median"], 2, 100), C.fmt(s["e3d_m"]["mean"], 2, 100),
             C.fmt(s["e3d_m"]["max"], 2, 100), C.fmt(s["eh_m"]["median"], 2, 100),
             C.fmt(s["abs_ez_m"]["median"], 2, 100), C.fmt(s["n_lamps_used"]["mean"], 1),
             f"{s['failed']}/{s['frames']}"] for n, s in summaries.items()]
    params = {"installations": f"{installations} (seeds {seeds[0]}-{seeds[-1]}): each its own lamp tilts, survey "
                               "errors, walk (sway, noise) and phone, one walk each",
              "lamps": f"10, rows y = {ROW_Y} m, x = {LAMP_X} m, z = {CEILING_Z} m",
              "walk": f"x {WALK_X[0]}..{WALK_X[1]} m every {STEP_M} m at y = {WALK_Y} m" if not quick
              else "3 frames (quick)",
              "phone": f"hand height {HAND_Z} m, face up, azimuth 90° (long side across the rows), one focal "
                       f"length per walk (first: {jobs[0].focal_px:.0f} px, unknown to the solvers)",
              "paper method's f0": f"as published: once per phone, Eq. 22 on a level photo 2 m below {LEVEL_XY} m "
                                   f"(first walk: f0 / f = {first['level']['f0_px'] / first['focal_px']:.4f}); or Eq. "
                                   "22 per photo",
              "calibrated f": f"first walk's phone: {cal.focal_px:.1f} px ± {cal.focal_sigma_px:.1f} from {cal.frames_used} photos "
                              f"of neighbouring lamps (`vlp camera calibrate-focal`), error "
                              f"{100 * (cal.focal_px / jobs[0].focal_px - 1):+.2f} %",
              "sway": "bob ±2 cm and pitch ±4° per 0.7 m step, lateral ±3 cm and roll ±3° per stride, "
                      "heading ±2°, plus 1° / 5 mm jitter"}
    n_frames = sum(len(r["records"]) for r in runs)
    text = C.report_header("A walker under ten lamps (Figs. 7-8)", NAME, seed, quick, params, scene,
                           n_frames + n_cal * len(runs), elapsed, installations)
    agg_rows = [[C.LABELS[n], I.fmt_spread(agg[f"{n}|median_m"], 2, 100), I.fmt_spread(agg[f"{n}|fixed_frames"], 0)]
                for n in solvers]
    per_rows = [[r["seed"], f"{r['focal_px']:.0f}", f"{100 * (r['cal'].focal_px / r['focal_px'] - 1):+.2f}"]
                + [C.fmt(r["metrics"][f"{n}|median_m"], 1, 100) for n in solvers] for r in runs]
    text += "\n".join([
        "## Over installations", "",
        f"Median and 10-90 % range over the {installations} walks (one per installation) of each walk's median "
        f"3-D error (cm) and of its frames with a fix (of {len(records)}):", "",
        C.md_table(["solver", "median 3-D per walk (cm)", "frames with a fix"], agg_rows), "",
        "The efficient solvers are the bound model's (receiver.eval.bound) on each walk's own ten lamps and the very "
        "same poses, using every lamp whole in view; \"frames with a fix\" for them: the frames they would not "
        "refuse as focal_unobservable.", "",
        "Per installation (median 3-D error of the walk, cm):", "",
        C.md_table(["seed", "phone f (px)", "calibrated f error (%)"] + [C.LABELS[n] for n in solvers], per_rows), "",
        f"## Results: the first installation (seed {seed})", "",
        C.md_table(["solver", "median 3-D (cm)", "mean 3-D", "max 3-D", "median horizontal", "median |dz|",
                    "lamps used (mean)", "frames without fix"], rows), "",
        f"The paper's lamp pair switched {switches} times along the walk.", "",
        "![track](track.png)", "", "![error along the track](error_along_track.png)", "",
        "Solver status over the first walk's frames:", "", C.status_table(records, VARIANTS), ""])
    (out / "report.md").write_text(text)
    js = {"experiment": NAME, "seed": seed, "quick": quick, "frames": n_frames, "elapsed_s": elapsed,
          "group_switches": switches, "solvers": summaries,
          "installations": {"n": installations, "seeds": seeds, "frames_per_installation": len(records),
                            "phones_px": [r["focal_px"] for r in runs],
                            "calibrated_px": [r["cal"].focal_px for r in runs], "edge_noise": noise,
                            "level_photos": [r["level"] for r in runs],
                            "per_installation": [r["metrics"] | {"seed": r["seed"]} for r in runs],
                            "aggregate": agg}}
    C.write_json(out / "summary.json", js)
    C.write_json(out / "records.json", C.strip_records([x for r in runs for x in r["records"]]), indent=None)
    return js
