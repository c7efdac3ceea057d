"""Default solver vs the paper method under the project's realism (docs/simulation.md), fast.

Frames: receiver/eval's realistic scene (tilted lamps, database off by mm, residual distortion,
f 2800-3300 px unknown), built with receiver.eval.common / focal / dynamic's own job builders:

- "pair": the paper's two lamps, camera 2 m below, tilted 0-45 deg (every third frame of the
  focal experiment's set, seed 0);
- "walk": 3-4 lamps in view, phone near level at hand height (every sixth frame of the
  dynamic walk, seed 0).

Each frame is rendered once and run through receiver.locate once per solver; the default
solver's lamp observations (conics, edge points, database entries) are cached under
``--cache`` (default /tmp/realism_check) so that the solver alone can be re-run in seconds:

    .venv/bin/python scripts/realism_check.py --tag after          # solve, save, print
    .venv/bin/python scripts/realism_check.py --tag before --compare before,after

Printed per variant: fraction of frames with a fix, median / p95 of |position error| (3-D, cm),
|pitch|, |roll|, |azimuth| (deg), |f error| (%), RMS error / sigma per component (x, y, z,
pitch, roll, azimuth, f) over the frames with a fix, and the median solve time (ms).
Variants: "ours" (no focal prior), "ours+prior" (truth x (1 + 5 % noise), sigma 5 %), and the
paper method (as locate runs it, its own lamp choice and distance check).
"""
from __future__ import annotations

import argparse
import json
import pickle
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from receiver.geometry.attitude import wrap_angle  # noqa: E402
from receiver.eval import common as C  # noqa: E402
from receiver.eval import dynamic, focal  # noqa: E402
from receiver.locate import locate  # noqa: E402
from receiver.pose import CameraModel, LampObservation, solve_pose  # noqa: E402

SEED = 0
PRIOR_SIGMA_REL = 0.05


def frame_sets(seed: int):
    """[(tag, scene, jobs)] - built by the experiments' own builders, subsampled."""
    realism = C.Realism()
    pair = C.Scene(C.make_installation(C.PAPER_LAMPS, realism, seed), realism)
    pair_jobs = focal.make_jobs(realism, pair.installation.true_lamps, seed, quick=False)
    pair_jobs = [replace(j, keep_jpeg=False) for j in pair_jobs[::3]]
    walk = C.Scene(C.make_installation(dynamic.lamps(), realism, seed), realism)
    walk_jobs = [replace(j, keep_jpeg=False) for j in dynamic.make_jobs(walk, seed, quick=False)[::6]]
    return [("pair", pair, pair_jobs), ("walk", walk, walk_jobs)]


def _render_one(args):
    """Render one frame, run locate (paper and default), keep what the solver needs."""
    tag, scene, job = args
    jpeg, truth = C.render_jpeg(scene, job)
    gray = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    db = C.MemoryDB(scene.installation.db_lamps)
    profile = scene.realism.receiver_profile()
    paper = locate(gray, db, profile, solver="paper")
    ours = locate(gray, db, profile, solver="default")
    obs = [dict(lamp_id=int(r.id), conic_px=np.asarray(r.fit.conic), center_world_m=np.asarray(r.lamp.position_m),
                radius_m=float(r.lamp.radius_m), edge_points_px=np.asarray(r.fit.edge_points_px))
           for r in ours.lamps if r.used]
    return {"tag": tag, "index": job.index, "seed": job.seed,
            "truth": {"position_m": list(job.position_m), "euler_rad": [job.pitch, job.roll, job.azimuth],
                      "focal_px": job.focal_px},
            "cx": profile.cx, "cy": profile.cy, "fy_over_fx": profile.fy_over_fx, "obs": obs,
            "locate_default_status": ours.status,
            "paper": {"ok": paper.status == "ok", "status": paper.status, "position_m": paper.position_m.tolist(),
                      "euler_rad": paper.euler_rad.tolist(), "focal_px": float(paper.focal_px),
                      "solve_ms": paper.timing_ms.get("solve", float("nan"))}}


def load_frames(cache: Path, seed: int, workers: int) -> list[dict]:
    path = cache / f"frames_seed{seed}.pkl"
    if path.exists():
        return pickle.loads(path.read_bytes())
    tasks = [(tag, scene, job) for tag, scene, jobs in frame_sets(seed) for job in jobs]
    print(f"rendering {len(tasks)} frames (cached in {path}) ...", file=sys.stderr)
    frames = C.run_tasks("realism_check", _render_one, tasks, workers)
    cache.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(frames))
    return frames


def solve_frames(frames: list[dict]) -> dict:
    """Per variant, per frame: ok, estimate, sigmas, solve time."""
    out = {"ours": [], "ours+prior": [], "paper": []}
    for fr in frames:
        obs = [LampObservation(**o) for o in fr["obs"]]
        t = fr["truth"]
        rng = np.random.default_rng([fr["seed"], 31])          # as receiver/eval's OURS_PRIOR
        prior = t["focal_px"] * (1 + PRIOR_SIGMA_REL * rng.standard_normal())
        for name, cam in (("ours", CameraModel(fr["cx"], fr["cy"], fr["fy_over_fx"])),
                          ("ours+prior", CameraModel(fr["cx"], fr["cy"], fr["fy_over_fx"], focal_px_prior=prior,
                                                     focal_prior_sigma_rel=PRIOR_SIGMA_REL))):
            if len(obs) < 2:
                out[name].append({"ok": False, "status": fr["locate_default_status"], "ms": float("nan")})
                continue
            t0 = time.perf_counter()
            r = solve_pose(obs, cam)
            ms = 1e3 * (time.perf_counter() - t0)
            out[name].append({"ok": r.status == "ok", "status": r.status, "ms": ms,
                              "position_m": r.position_m.tolist(), "euler_rad": r.euler.tolist(),
                              "focal_px": float(r.focal_px), "sigma": np.r_[r.position_sigma_m, r.euler_sigma_rad,
                                                                            r.focal_sigma_px].tolist()})
        p = fr["paper"]
        out["paper"].append({**p, "ms": p["solve_ms"]})
    return out


def summarise(frames: list[dict], results: list[dict], tags=None) -> dict:
    e3d, ep, er, ea, ef, z, ms, n, nok = [], [], [], [], [], [], [], 0, 0
    for fr, res in zip(frames, results):
        if tags is not None and fr["tag"] not in tags:
            continue
        n += 1
        if np.isfinite(res.get("ms", np.nan)):
            ms.append(res["ms"])
        if not res["ok"]:
            continue
        nok += 1
        t = fr["truth"]
        d = np.asarray(res["position_m"]) - np.asarray(t["position_m"])
        da = wrap_angle(np.asarray(res["euler_rad"]) - np.asarray(t["euler_rad"]))
        dfr = res["focal_px"] / t["focal_px"] - 1
        e3d.append(np.linalg.norm(d))
        ep.append(abs(da[0]))
        er.append(abs(da[1]))
        ea.append(abs(da[2]))
        ef.append(abs(dfr))
        if "sigma" in res:
            z.append(np.r_[d, da, res["focal_px"] - t["focal_px"]] / np.asarray(res["sigma"]))

    def q(v, p, scale):
        return float(np.percentile(v, p) * scale) if v else float("nan")

    out = {"frames": n, "fix": nok / max(n, 1), "solve_ms_median": float(np.median(ms)) if ms else float("nan")}
    for key, v, scale in (("e3d_cm", e3d, 100), ("pitch_deg", ep, np.degrees(1)), ("roll_deg", er, np.degrees(1)),
                          ("azimuth_deg", ea, np.degrees(1)), ("f_pct", ef, 100)):
        out[key] = (q(v, 50, scale), q(v, 95, scale))
    out["rms_z"] = np.sqrt(np.mean(np.square(z), axis=0)).tolist() if z else None
    return out


def table(rows: dict) -> str:
    head = ("| variant | frames | fix | 3-D cm med/p95 | pitch ° med/p95 | roll ° med/p95 | azimuth ° med/p95 "
            "| f % med/p95 | RMS e/σ (x y z pitch roll az f) | solve ms |")
    lines = [head, "|" + "---|" * 10]
    for name, s in rows.items():
        def mp(k, nd=2):
            return f"{s[k][0]:.{nd}f} / {s[k][1]:.{nd}f}"
        z = " ".join(f"{v:.2f}" for v in s["rms_z"]) if s["rms_z"] else "-"
        lines.append(f"| {name} | {s['frames']} | {100 * s['fix']:.0f} % | {mp('e3d_cm', 1)} | {mp('pitch_deg')} "
                     f"| {mp('roll_deg')} | {mp('azimuth_deg')} | {mp('f_pct')} | {z} | {s['solve_ms_median']:.1f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, default=Path("/tmp/realism_check"))
    ap.add_argument("--seed", type=int, default=SEED)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--tag", default="current", help="name the solver results are saved under")
    ap.add_argument("--compare", default="", help="comma-separated saved tags to print next to this run")
    args = ap.parse_args(argv)
    frames = load_frames(args.cache, args.seed, args.workers)
    results = solve_frames(frames)
    (args.cache / f"results_{args.tag}_seed{args.seed}.json").write_text(json.dumps(results))
    runs = {}
    for tag in [t for t in args.compare.split(",") if t and t != args.tag]:
        p = args.cache / f"results_{tag}_seed{args.seed}.json"
        if p.exists():
            runs[tag] = json.loads(p.read_text())
    runs[args.tag] = results
    for subset, tags in (("all frames", None), ("paper's pair, tilt 0-45°", ("pair",)), ("walk, 3-4 lamps", ("walk",))):
        rows = {"paper method": summarise(frames, results["paper"], tags)}
        for tag, res in runs.items():
            for name in ("ours", "ours+prior"):
                rows[f"{name} ({tag})"] = summarise(frames, res[name], tags)
        print(f"\n### {subset}\n\n{table(rows)}")
    statuses = {}
    for name in ("ours", "ours+prior"):
        for r in results[name]:
            statuses.setdefault(name, {}).setdefault(r["status"], 0)
            statuses[name][r["status"]] += 1
    statuses["paper"] = {}
    for r in results["paper"]:
        statuses["paper"][r["status"]] = statuses["paper"].get(r["status"], 0) + 1
    print(f"\nstatuses ({args.tag}): {json.dumps(statuses)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
