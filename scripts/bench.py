#!/usr/bin/env python3
"""`make bench`: time the receiver's stages and the two pose solvers on fixed inputs.

    .venv/bin/python scripts/bench.py                 # ~2 min: 3 frames x 30 runs, 200 solver calls,
                                                      # a 16-frame tracked walk 5 times
    .venv/bin/python scripts/bench.py --quick         # seconds (used by the tests)

Inputs are fixed (seed 0 by default): 12 MP frames rendered with the realism of
receiver/eval (docs/simulation.md), 2 m below the lamps, tilted 10-30 deg.  Everything runs in
this process on one thread.  Prints per stage the median of each solver's runs and the ratio
ours / paper method measured in the same run, the tracked frame against the full frame (also
the same run), and writes the numbers to reports/bench.json.
"""
from __future__ import annotations

import os

# One core: keep BLAS and OpenCV from spreading over the machine (must precede the imports).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from receiver.eval import common as C  # noqa: E402
from receiver.eval import latency  # noqa: E402

TARGETS_MS = {"pipeline": 25.0, "solver_alone": 2.0}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny run (1 frame, 3 runs, 10 solver calls)")
    parser.add_argument("--runs", type=int, default=None, help="pipeline runs (default 30, quick 3)")
    parser.add_argument("--solver-calls", type=int, default=None, help="solver-only calls (default 200, quick 10)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=str(ROOT / "reports" / "bench.json"), help="JSON to write")
    args = parser.parse_args(argv)
    runs = args.runs or (3 if args.quick else 30)
    calls = args.solver_calls or (10 if args.quick else 200)
    n_frames = 1 if args.quick else 3
    cv2.setNumThreads(1)

    t0 = time.monotonic()
    scene, frames = latency.make_frames(args.seed, n_frames)
    timing = latency.time_pipeline(scene, frames, runs, progress=False)
    solver_only = latency.time_solvers(scene, frames, calls)
    tracking = time_tracking(4 if args.quick else 16, args.seed, 1 if args.quick else 5)
    elapsed = time.monotonic() - t0

    rows = []
    result = {"seed": args.seed, "runs": runs, "frames": n_frames, "solver_calls": calls,
              "host": C.host_note(), "threads": 1, "stages_ms": {}, "elapsed_s": elapsed}
    stages = list(latency.STAGES) + ["solver_alone"]
    for stage in stages:
        if stage == "solver_alone":
            p, o = float(np.median(solver_only[C.PAPER]["total"])), float(np.median(solver_only[C.OURS]["total"]))
        else:
            p, o = float(np.nanmedian(timing[C.PAPER][stage])), float(np.nanmedian(timing[C.OURS][stage]))
        ratio = o / p if p > 0 else float("nan")
        target = TARGETS_MS.get(stage)
        result["stages_ms"][stage] = {"paper_median": p, "ours_median": o, "ours_over_paper": ratio,
                                      "target_ms": target, "ours_meets_target": None if target is None else o <= target}
        rows.append((stage, p, o, ratio, "" if target is None else f"<= {target:g}"))
    # Where our solver's time goes (its own phases: focal search, then the MAP fit).
    result["solver_phases_ms"] = {phase: float(np.median(t)) for phase, t in solver_only[C.OURS].items()
                                  if phase != "total"}
    result["status"] = {n: {s: rec["status"].count(s) for s in set(rec["status"])} for n, rec in timing.items()}
    result["tracking_ms"] = tracking

    print(f"bench: {runs} runs over {n_frames} fixed 12 MP frames, {calls} solver-only calls, seed {args.seed}, "
          f"one thread ({elapsed:.1f} s)")
    print(f"{'stage':<14}{'paper med ms':>14}{'ours med ms':>14}{'ours/paper':>12}  target")
    for stage, p, o, ratio, target in rows:
        print(f"{stage:<14}{p:>14.3f}{o:>14.3f}{ratio:>12.3f}  {target}")
    print("ours, solver phases (median ms): " + ", ".join(f"{p} {t:.3f}" for p, t in result["solver_phases_ms"].items()))
    print("status: " + "; ".join(f"{n}: {d}" for n, d in result["status"].items()))
    full, tracked = tracking["full_frame"], tracking["tracked"]
    print(f"tracking (a walk's 12 MP frames, same run; median over a walk's frames, best of {tracked['runs']} walks): "
          f"full frame {full['median_ms']:.2f} ms ({full['frames']} frame runs), tracked in windows "
          f"{tracked['median_ms']:.2f} ms ({tracked['frames']} frame runs), ratio "
          f"{tracking['tracked_over_full_frame']:.3f} (target <= 0.25, <= 3 ms); pooled medians "
          f"{full['pooled_median_ms']:.2f} / {tracked['pooled_median_ms']:.2f} ms")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


def time_tracking(n_frames: int, seed: int, repeats: int = 5) -> dict:
    """Per-frame time (ms) of a tracked 12 MP frame in memory (receiver.track: windows around
    the lamps the track expects) against the full-frame pipeline on the same frames, one run
    each, ``repeats`` times over the same frames (fresh trackers each time), both on each frame
    in turn; frames of the paper's walk with the camera moving during the readout and the focal
    length known (the speed, not the calibration, under test).

    Each walk gives each pipeline its median over its frames; the figure is that of the least
    disturbed walk (the smallest median, as timeit takes the best of its repeats): on a shared
    host other work comes in bursts of seconds that slow every stage by up to 2x, and a median
    pooled over the walks still carries them.  The pooled median is reported beside it."""
    from receiver import walk
    from receiver.camera.profile import default_profile
    from receiver.lampdb import Lamp
    from receiver.simulate import LAMP_RADIUS_M
    from receiver.track import Tracker
    profile = default_profile(focal_px=3000.0)
    db = C.MemoryDB([Lamp(i, np.array(c), LAMP_RADIUS_M) for i, c in walk.TEN_LAMPS])
    frames = list(walk.render_walk(walk.walk_by_name("paper", seed), walk.TEN_LAMPS, profile, 3000.0, 30,
                                   seed=seed, n_frames=n_frames))
    walks = {"full_frame": [], "tracked": []}
    for _ in range(repeats):
        trackers = {"full_frame": Tracker(db, profile, windows=False), "tracked": Tracker(db, profile, windows=True)}
        ms = {name: [] for name in trackers}
        for t, image, _ in frames:          # both on each frame in turn: a load that changes hits both
            for name, tracker in trackers.items():
                t0 = time.perf_counter()
                tracked = tracker.update(image, t)
                if tracked.measured == ("windows" if tracker.windows else "frame"):
                    ms[name].append(1e3 * (time.perf_counter() - t0))
        for name, v in ms.items():
            walks[name].append(v)
    out = {}
    for name, per_walk in walks.items():
        medians = [float(np.median(v)) for v in per_walk if v]
        pooled = [x for v in per_walk for x in v]
        out[name] = {"median_ms": min(medians) if medians else float("nan"),
                     "walk_medians_ms": medians,
                     "pooled_median_ms": float(np.median(pooled)) if pooled else float("nan"),
                     "frames": len(pooled), "runs": repeats}
    out["tracked_over_full_frame"] = out["tracked"]["median_ms"] / out["full_frame"]["median_ms"]
    return out


if __name__ == "__main__":
    sys.exit(main())
