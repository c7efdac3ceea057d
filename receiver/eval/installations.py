"""Many installations: the experiments' unit of comparison, and the paper's one-time f0.

A single installation (one draw of lamp tilts and survey errors) decides most of a static-grid
result (reports/bound: seed 0's draw sits at the 99th percentile of 1000), so the headline
numbers are medians over ``N`` installations, with their 10-90 % range.  Installation ``k`` of a
run with ``--seed s`` is the experiment at seed ``s + k``: its own lamp tilts and survey errors,
its own poses, noise and phone.  The first one (``k = 0``) is the single-installation detail each
report keeps.

Each installation is photographed by one phone (one focal length, px, drawn from the realism's
range, unknown to the solvers), as in the paper (one IQOO phone).  The paper takes its focal
length guess f0 once per phone, from a level photo at a known height (Section IV-A, Eq. 22):
:func:`level_photo_f0` renders that photo and applies Eq. 22; the "paper method, f0 once"
variant searches around it on every photo of that phone.
"""
from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np

from . import common as C

DEFAULT_INSTALLATIONS = 10
LEVEL_PHOTO_HEIGHT_M = 2.0          # H of Eq. 22: camera 2 m below the lamps, as the static grid
SPREAD_PERCENTILES = (10.0, 90.0)


def installation_seeds(seed: int, n: int) -> list[int]:
    """Seeds of the ``n`` installations of a run with ``--seed seed`` (the first is ``seed``)."""
    if n < 1:
        raise ValueError(f"need at least one installation, got {n}")
    return [seed + k for k in range(n)]


def phone_focal_px(realism: C.Realism, seed: int) -> float:
    """The focal length (px) of installation ``seed``'s phone: uniform over the realism's range."""
    return C.draw_focal(np.random.default_rng([seed, 43]), realism)


def spread(values) -> dict:
    """Median and 10-90 % range (numpy's linear percentiles) of the finite ``values``, their
    count, and the values themselves in order (NaN kept: an installation without a number)."""
    vals = [float("nan") if v is None else float(v) for v in values]
    a = np.asarray([v for v in vals if np.isfinite(v)], float)
    if a.size == 0:
        return {"n": 0, "median": float("nan"), "p10": float("nan"), "p90": float("nan"),
                "min": float("nan"), "max": float("nan"), "values": vals}
    lo, hi = np.percentile(a, SPREAD_PERCENTILES)
    return {"n": int(a.size), "median": float(np.median(a)), "p10": float(lo), "p90": float(hi),
            "min": float(a.min()), "max": float(a.max()), "values": vals}


def aggregate(per_installation: list[dict]) -> dict:
    """``spread`` of every metric over installations: ``per_installation`` is one flat dict
    (metric -> number) per installation, all with the same keys."""
    keys = list(dict.fromkeys(k for d in per_installation for k in d))
    return {k: spread([d.get(k) for d in per_installation]) for k in keys}


def fmt_spread(s: dict | None, nd: int = 2, scale: float = 1.0) -> str:
    """``median (p10-p90)`` of a :func:`spread`, scaled; "n/a" without a value."""
    if not s or not s.get("n"):
        return "n/a"
    return f"{C.fmt(s['median'], nd, scale)} ({C.fmt(s['p10'], nd, scale)}-{C.fmt(s['p90'], nd, scale)})"


def run_pooled(name: str, fn, per_installation: list[list], workers: int) -> list[list]:
    """Run ``fn`` on every installation's tasks in one pool (the workers stay busy across
    installations) and give each installation its results back, in order."""
    flat = [task for tasks in per_installation for task in tasks]
    results = C.run_tasks(name, fn, flat, workers)
    out, start = [], 0
    for tasks in per_installation:
        out.append(results[start:start + len(tasks)])
        start += len(tasks)
    return out


def installation_jobs(b: dict, jobs: list[C.FrameJob], first: bool) -> list[C.FrameJob]:
    """An installation's frame jobs tagged with its seed; only the first installation keeps a JPEG."""
    return [replace(j, keep_jpeg=j.keep_jpeg and first, tags=j.tags | {"installation": b["seed"]}) for j in jobs]


def run_frames(name: str, base: list[dict], make_jobs, workers: int) -> list[dict]:
    """Each installation ``b`` of ``base`` gets its frame jobs (``make_jobs(b)``, tagged by
    installation_jobs) and their records, all run in one pool; returns ``base``."""
    for k, b in enumerate(base):
        b["jobs"] = installation_jobs(b, make_jobs(b), k == 0)
    for b, records in zip(base, run_pooled(name, C.run_frame, [[(b["scene"], j) for j in b["jobs"]]
                                                               for b in base], workers)):
        b["records"] = records
    return base


def level_photo_job(realism: C.Realism, focal_px: float, seed: int, centre_xy, ceiling_z: float) -> C.FrameJob:
    """The paper's one-time calibration photo: the phone level (pitch = roll = 0), azimuth 0,
    ``LEVEL_PHOTO_HEIGHT_M`` below the lamps' midpoint ``centre_xy`` (m)."""
    pos = (float(centre_xy[0]), float(centre_xy[1]), float(ceiling_z - LEVEL_PHOTO_HEIGHT_M))
    lamp_level = float(np.mean(realism.lamp_level_range))
    return C.FrameJob(-1, pos, 0.0, 0.0, 0.0, focal_px, C.frame_seed(seed + 2000, 0), lamp_level,
                      {"level_photo": True})


def level_photo_f0(args) -> dict:
    """Worker: render the level photo of ``(scene, job)``, find its two lamps as the receiver
    does and apply Eq. 22, f0 = d H / D (d: px between the ellipse centres, D: m between the
    database centres, H: the known height).  ``f0_px`` is NaN if fewer than two lamps are found."""
    from ..locate import locate
    scene, job = args
    jpeg, _ = C.render_jpeg(scene, job)
    gray = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    fix = locate(gray, C.MemoryDB(scene.installation.db_lamps), scene.realism.receiver_profile(), solver="paper")
    lamps = [r for r in fix.lamps if r.fit is not None and r.known and r.lamp is not None]
    out = {"f0_px": float("nan"), "true_px": float(job.focal_px), "lamps": len(lamps),
           "height_m": LEVEL_PHOTO_HEIGHT_M}
    if len(lamps) < 2:
        return out
    a, b = lamps[:2]

    def centre(q):
        q = np.asarray(q, float)
        return np.linalg.solve(q[:2, :2], -q[:2, 2])
    d_px = float(np.linalg.norm(centre(a.fit.conic) - centre(b.fit.conic)))
    D_m = float(np.linalg.norm(np.asarray(a.lamp.position_m) - np.asarray(b.lamp.position_m)))
    out["f0_px"] = d_px * LEVEL_PHOTO_HEIGHT_M / D_m
    return out


def with_level_f0(name: str, base: list[dict], workers: int, centre_xy, ceiling_z: float) -> None:
    """The paper's f0 for every installation of ``base`` (seed, scene, focal_px): its phone's
    level photo below ``centre_xy`` (m, :func:`level_photo_job`) into ``b["level"]``, and the
    scene told that f0 for the "paper method, f0 once" variant."""
    tasks = [(b["scene"], level_photo_job(b["scene"].realism, b["focal_px"], b["seed"], centre_xy, ceiling_z))
             for b in base]
    for b, lv in zip(base, C.run_tasks(f"{name}: level photos", level_photo_f0, tasks, workers)):
        b["level"] = lv
        b["scene"] = replace(b["scene"], paper_f0_px=lv["f0_px"])


def tilt_max_for_sd(tilt_sd_deg: float) -> float:
    """The simulator's ``lamp_tilt_max_deg`` (uniform over a cap) whose per-component sd is
    ``tilt_sd_deg``: the cap's radius is twice the sd (receiver.eval.bound.true_tilt_sd_rad)."""
    return 2.0 * float(tilt_sd_deg)


def tilt_sd_deg(realism: C.Realism) -> float:
    """Per-component sd (deg) of the simulator's lamp tilt (uniform over a cap of the max)."""
    return math.degrees(math.radians(realism.lamp_tilt_max_deg) / 2.0)
