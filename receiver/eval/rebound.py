"""The bound column of an experiment that has already run, from its records (no re-rendering).

Each multi-installation experiment computes the bound model's efficient solver on its own
installations and poses as it runs (its ``bound_metrics``).  A run recorded before it did can
get the same numbers afterwards: every record holds its frame's true pose, phone, noise seed and
tags (receiver.eval.bound.job_from_record), and an installation is its seed
(receiver.eval.common.paper_scene).  Only the edge noise is measured again, on four rendered
frames of the first installation, as the experiment itself does.  The summary gains the
``efficient*`` keys per installation, their median and 10-90 % range, the noise and the time
this took (``bound_from_records``); the report gains a section with them.

    python -m receiver.eval.rebound posture reports/posture
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from . import bound as B
from . import calibrated, dynamic, focal, posture, third_lamp
from . import common as C
from . import installations as I

# experiment -> (its nominal lamps, its bound_metrics)
EXPERIMENTS = {"posture": (C.PAPER_LAMPS, posture.bound_metrics), "focal": (C.PAPER_LAMPS, focal.bound_metrics),
               "calibrated": (C.PAPER_LAMPS, calibrated.bound_metrics),
               "third_lamp": (third_lamp.LAMPS, third_lamp.bound_metrics),
               "dynamic": (dynamic.lamps(), dynamic.bound_metrics)}


def runs_from_records(records: list[dict], seeds: list[int], per_installation: int, nominal) -> list[dict]:
    """Per installation (``seeds``): seed, scene, its first ``per_installation`` records (the focal
    experiment's ablation re-renders follow them) and the jobs they were made from."""
    by_seed = {}
    for rec in records:
        by_seed.setdefault(rec["tags"]["installation"], []).append(rec)
    runs = []
    for s in seeds:
        recs = by_seed[s][:per_installation]
        runs.append({"seed": s, "scene": C.paper_scene(s, nominal=nominal), "records": recs,
                     "jobs": [B.job_from_record(r) for r in recs]})
    return runs


def efficient_keys(metrics: dict) -> dict:
    """The bound model's ``efficient*|metric`` entries of an installation's metrics."""
    return {k: v for k, v in metrics.items() if k.split("|")[0] in (B.EFFICIENT, B.EFFICIENT_PRIOR, B.EFFICIENT_F_KNOWN)}


def report_section(agg: dict) -> list[str]:
    """Markdown: the efficient solvers' median (10-90 %) over installations, metric by metric."""
    rows = []
    for key, spread in efficient_keys(agg).items():
        name, metric = key.split("|", 1)
        unit, nd, scale = ((" (cm)", 2, 100) if metric.endswith("_m") else (" (°)", 3, 1) if metric.endswith("_deg")
                           else ("", 0, 1) if metric.endswith("frames") else (" (%)", 2, 100))
        rows.append([C.label(name), metric + unit, I.fmt_spread(spread, nd, scale)])
    return ["## The bound on the same installations (added from the records)", "",
            "The bound model's efficient solver (receiver.eval.bound) on each installation's own lamps and the "
            "very same poses, computed afterwards from this run's records (`python -m receiver.eval.rebound`); "
            "median (10-90 %) over installations:", "",
            C.md_table(["solver", "metric", "median (10-90 %)"], rows), ""]


def rebound(name: str, out: Path, workers: int = 1) -> dict:
    """Adds the bound to the recorded run of experiment ``name`` in ``out`` (summary.json,
    records.json, report.md); returns the new summary."""
    out = Path(out)
    summary = json.loads((out / "summary.json").read_text())
    records = json.loads((out / "records.json").read_text())
    inst = summary["installations"]
    nominal, metrics = EXPERIMENTS[name]
    t0 = time.monotonic()
    runs = runs_from_records(records, inst["seeds"], inst["frames_per_installation"], nominal)
    noise = B.with_bounds(runs, summary.get("quick", False), workers, metrics)
    for m, r in zip(inst["per_installation"], runs):
        m |= r["bound"]
    inst["aggregate"] = I.aggregate([{k: v for k, v in m.items() if k != "seed"} for m in inst["per_installation"]])
    inst["edge_noise"] = noise
    summary["bound_from_records"] = {"elapsed_s": time.monotonic() - t0, "workers": workers}
    C.write_json(out / "summary.json", summary)
    report = out / "report.md"
    text = report.read_text().split("\n## The bound on the same installations (added from the records)")[0]
    report.write_text(text.rstrip("\n") + "\n\n" + "\n".join(report_section(inst["aggregate"])))
    return summary


if __name__ == "__main__":
    rebound(sys.argv[1], Path(sys.argv[2]), int(sys.argv[3]) if len(sys.argv) > 3 else 1)
