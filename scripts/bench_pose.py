#!/usr/bin/env python3
"""Accuracy and timing of the pose solvers on fixed-seed synthetic sets (not a test).

Sets: "exact" (conics from receiver.geometry.conic.circle_conic) and "noisy" (200 edge points per lamp
sampled on the exact ellipse + 0.3 px Gaussian noise, conic refitted from them), camera about 2 m
below two 175 mm lamps 0.6 m apart, anywhere in 3 m x 3 m, tilt 5-45 deg, f 2800-3300 px unknown
to the solvers. Prints median and 95th percentile of the errors and of the solve time (per
scene the fastest of --repeats identical solves, because the cores are shared).

    .venv/bin/python scripts/bench_pose.py [--n 100] [--seed 2026]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from receiver.geometry.attitude import euler_from_rotation, wrap_angle  # noqa: E402
from receiver.pose import solve_pose  # noqa: E402
from receiver.pose.synthetic import camera_for, random_scene, with_edge_points  # noqa: E402


def run(scenes, lamp_sets, solver, repeats, **options):
    rows, statuses = [], {}
    for scene, lamps in zip(scenes, lamp_sets):
        # Best of `repeats` identical solves: the cores are shared, the minimum is the solver's
        # own cost (the results are deterministic, only the clock differs).
        runs = [solve_pose(lamps, camera_for(scene), solver=solver, **options) for _ in range(repeats)]
        r = min(runs, key=lambda x: x.timing_s["total"])
        statuses[r.status] = statuses.get(r.status, 0) + 1
        if not np.all(np.isfinite(r.position_m)):
            continue
        e_pos = r.position_m - scene.position_m
        e_ang = wrap_angle(r.euler - euler_from_rotation(scene.R_world_from_camera))
        e_f = r.focal_px - scene.focal_px
        z = np.r_[e_pos / r.position_sigma_m, e_ang / r.euler_sigma_rad, e_f / r.focal_sigma_px]
        rows.append(np.r_[np.linalg.norm(e_pos), np.abs(e_ang).max(), abs(e_f) / scene.focal_px,
                          r.timing_s["total"], z])
    return np.array(rows), statuses


def report(name, rows, statuses):
    q = lambda col: (np.median(rows[:, col]), np.percentile(rows[:, col], 95))  # noqa: E731
    pos, ang, f, t = q(0), q(1), q(2), q(3)
    print(f"{name:34s} pos {pos[0] * 1e3:9.4f} / {pos[1] * 1e3:9.4f} mm | "
          f"angle {np.degrees(ang[0]):8.5f} / {np.degrees(ang[1]):8.5f} deg | "
          f"f {f[0] * 1e2:8.5f} / {f[1] * 1e2:8.5f} % | time {t[0] * 1e3:6.2f} / {t[1] * 1e3:6.2f} ms | {statuses}")
    z = rows[:, 4:]
    if np.all(np.isfinite(z)):
        print(f"{'':34s} RMS error/sigma (x y z pitch roll azimuth f): {np.round(np.sqrt(np.mean(z ** 2, 0)), 2)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--repeats", type=int, default=3, help="solves per scene; the fastest is timed")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    scenes = [random_scene(rng) for _ in range(args.n)]
    exact = [s.lamps for s in scenes]
    noisy = [with_edge_points(s, rng, 200, 0.3) for s in scenes]
    conic_only = [[type(l)(l.lamp_id, l.conic_px, l.center_world_m, l.radius_m) for l in ls] for ls in noisy]
    print(f"{args.n} scenes, seed {args.seed}; columns: median / 95th percentile")
    solve_pose(exact[0], camera_for(scenes[0]))            # warm up imports
    for set_name, lamp_sets in (("exact", exact), ("noisy conics", conic_only), ("noisy + edge points", noisy)):
        print(f"-- {set_name}")
        report("default", *run(scenes, lamp_sets, "default", args.repeats))
        report("default, no refinement", *run(scenes, lamp_sets, "default", args.repeats, refine=False))
        report("paper", *run(scenes, lamp_sets, "paper", args.repeats))


if __name__ == "__main__":
    main()
