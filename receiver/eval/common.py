"""Shared machinery of the experiments: the realistic scene, one frame through both solvers,
the process pool with a progress line, statistics and figure helpers.

Every experiment builds a list of :class:`FrameJob` (pose, focal length, seed), hands them to
:func:`run_jobs` and gets one record (plain dict) per frame: the truth and, per solver variant,
what ``receiver.locate.locate`` made of the *same* JPEG-compressed frame.

Realism (docs/simulation.md lists the values): the lamps are tilted a little and the database
holds surveyed positions a few mm off (:func:`make_installation`); the lens has a residual
distortion the receiver's profile does not know; the focal length is drawn per frame from
``focal_range_px`` and never given to the solvers; lamp clocks are off by up to
``clock_error``; brightness varies per frame so some frames saturate and bloom.
"""
from __future__ import annotations

import json
import math
import multiprocessing
import os
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from .. import simulate
from ..geometry.attitude import rotation_from_euler, tilt_from_rotation, wrap_angle
from ..camera.profile import CameraProfile, default_profile
from ..lampdb import Lamp, UnknownLampError

PAPER_LAMPS = [(17, (0.0, 0.0, 2.5)), (42, (0.6, 0.0, 2.5))]     # Table I, metres

# Solver variants run on every frame.  name -> (locate solver, focal prior relative sigma or None).
PAPER = "paper"
PAPER_F0 = "paper+f0"
OURS = "ours"
OURS_PRIOR = "ours+prior"
OURS_CALIBRATED = "ours+calibrated"
LABELS = {PAPER: "paper method, f0 per photo (Eq. 22 on every photo)",
          PAPER_F0: "paper method, f0 once per phone (as published)", OURS: "ours",
          OURS_PRIOR: "ours + 5 % focal prior",
          OURS_CALIBRATED: "ours, f calibrated from photos", "ours-2": "ours on the paper's two lamps",
          # receiver.eval.bound's efficient solver on the same installations and poses.
          "efficient": "efficient solver on the same installations (bound model)",
          "efficient+prior": "efficient solver, 5 % focal prior (bound model)",
          "efficient+f_known": "efficient solver, f known (bound model)"}


def label(name: str) -> str:
    """A variant's label; ours with a stated installation prior is named ``ours@<tilt sd deg>``."""
    if name in LABELS:
        return LABELS[name]
    if name.startswith("ours@"):
        return f"ours, installation prior tilt sd {name[5:]}°"
    return name


@dataclass(frozen=True)
class Realism:
    """The imperfections every experiment renders by default (SI units, see docs/simulation.md)."""

    width: int = 4032
    height: int = 3024
    row_time_us: float = 11.0
    exposure_us: float = 83.0
    focal_range_px: tuple[float, float] = (2800.0, 3300.0)   # true f, drawn per frame, unknown to solvers
    # Residual lens distortion after a calibration that the receiver does not correct:
    # about 3 px at the frame corner, 0 at the centre.
    distortion: tuple[float, ...] = (0.003, -0.002, 0.0005, -0.0003, 0.0)
    db_sigma_m: float = 0.003        # per-axis survey error of the database lamp positions
    lamp_tilt_max_deg: float = 1.0   # each fixture's face tilted by up to this, random direction
    clock_error: float = 0.005       # lamp oscillator tolerance, +-
    lamp_level_range: tuple[float, float] = (0.6, 1.1)       # >1 saturates the centre: blooming
    psf_sigma_px: float = 0.9
    edge_softness_px: float = 0.8    # diffuser rim softness (added to the PSF in quadrature)
    bloom_fraction: float = 0.3
    jpeg_quality: int = 88
    full_well_e: float = 6000.0
    read_noise_e: float = 3.0

    def true_profile(self) -> CameraProfile:
        """The camera as it is (with distortion) - used only to render."""
        return default_profile(self.width, self.height, row_time_us=self.row_time_us,
                               exposure_us=self.exposure_us, distortion=self.distortion)

    def receiver_profile(self, focal_prior: tuple[float, float] | None = None) -> CameraProfile:
        """The camera as the receiver knows it: no distortion, no focal length (or a prior)."""
        p = default_profile(self.width, self.height, row_time_us=self.row_time_us,
                            exposure_us=self.exposure_us)
        return replace(p, focal_px_prior=focal_prior, name="receiver-uncalibrated")

    def render_options(self, lamp_level: float, clutter: bool = True) -> simulate.RenderOptions:
        return simulate.RenderOptions(lamp_level=lamp_level, psf_sigma_px=self.psf_sigma_px,
                                      edge_softness_px=self.edge_softness_px,
                                      bloom_fraction=self.bloom_fraction, clock_error=self.clock_error,
                                      jpeg_quality=self.jpeg_quality, full_well_e=self.full_well_e,
                                      read_noise_e=self.read_noise_e, clutter=clutter)


@dataclass(frozen=True)
class Installation:
    """Lamps as they hang (tilted, at the true place) and as the database has them."""

    true_lamps: tuple[simulate.SimLamp, ...]
    db_lamps: tuple[Lamp, ...]

    def summary(self) -> list[dict]:
        out = []
        for t, d in zip(self.true_lamps, self.db_lamps):
            n = np.asarray(t.normal if t.normal is not None else simulate.DOWN, float)
            out.append({"id": t.lamp_id, "true_m": list(t.centre_m), "db_m": d.position_m.tolist(),
                        "db_error_mm": float(1e3 * np.linalg.norm(d.position_m - np.asarray(t.centre_m))),
                        "tilt_deg": float(np.degrees(np.arccos(np.clip(-n[2] / np.linalg.norm(n), -1, 1))))})
        return out


def make_installation(nominal, realism: Realism, seed: int) -> Installation:
    """Tilt each lamp by up to ``lamp_tilt_max_deg`` and survey it with ``db_sigma_m`` error."""
    rng = np.random.default_rng([seed, 7001])
    true, db = [], []
    for lamp_id, centre in nominal:
        tilt = math.radians(realism.lamp_tilt_max_deg) * math.sqrt(rng.uniform())   # uniform over the cap
        az = rng.uniform(0, 2 * math.pi)
        normal = (math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), -math.cos(tilt))
        true.append(simulate.SimLamp(lamp_id, tuple(map(float, centre)), simulate.LAMP_RADIUS_M, normal))
        survey = np.asarray(centre, float) + rng.normal(0.0, realism.db_sigma_m, 3)
        db.append(Lamp(lamp_id, survey, simulate.LAMP_RADIUS_M))
    return Installation(tuple(true), tuple(db))


def survey_rotation_rad(installation: Installation) -> float:
    """Angle (rad, about world z, least squares) by which the database's lamp layout is turned
    against the true one: the azimuth error that every fix inherits from the survey."""
    true = np.array([lamp.centre_m for lamp in installation.true_lamps])[:, :2]
    db = np.array([lamp.position_m for lamp in installation.db_lamps])[:, :2]
    a, b = true - true.mean(axis=0), db - db.mean(axis=0)
    return float(np.arctan2(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]), np.sum(a * b)))


class MemoryDB:
    """The part of LampDB that locate uses (``get``), in memory so workers need no file."""

    def __init__(self, lamps):
        self._lamps = {int(lamp.id): lamp for lamp in lamps}

    def get(self, lamp_id: int) -> Lamp:
        if lamp_id not in self._lamps:
            raise UnknownLampError(lamp_id, "<memory>")
        return self._lamps[lamp_id]


# ---------------------------------------------------------------- poses

def axis_from_angles(pitch: float, roll: float) -> np.ndarray:
    """Optical axis in the world (docs/conventions.md)."""
    return np.array([-math.sin(roll), math.sin(pitch) * math.cos(roll), math.cos(pitch) * math.cos(roll)])


def angles_from_axis(axis) -> tuple[float, float]:
    """(pitch, roll) that point the optical axis along ``axis`` (inverse of axis_from_angles)."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    roll = -math.asin(float(np.clip(a[0], -1, 1)))
    pitch = math.atan2(a[1], a[2])
    return pitch, roll


def lamps_fully_in_view(lamps, profile: CameraProfile, focal_px: float, position_m, R,
                        margin_px: float = 30.0) -> list[bool]:
    """Per lamp: is its whole (distorted) outline inside the frame with ``margin_px`` to spare?"""
    K = profile.K(focal_px)
    out = []
    for lamp in simulate.as_sim_lamps(lamps):
        g = simulate.lamp_geometry(lamp, K, position_m, R)
        if g is None or g["axes"][1] < 5:
            out.append(False)
            continue
        pts = simulate.distort_points(simulate.ellipse_points(g["conic"], 72), K, profile.dist_coeffs())
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        out.append(bool(lo[0] >= margin_px and lo[1] >= margin_px and hi[0] <= profile.width - 1 - margin_px
                        and hi[1] <= profile.height - 1 - margin_px))
    return out


# ---------------------------------------------------------------- one frame

@dataclass
class FrameJob:
    """One frame to render and solve.  Angles in rad, metres, pixels."""

    index: int
    position_m: tuple[float, float, float]
    pitch: float
    roll: float
    azimuth: float
    focal_px: float
    seed: int
    lamp_level: float
    tags: dict = field(default_factory=dict)        # experiment bookkeeping (point, angle, ...)
    keep_jpeg: bool = False                          # return the JPEG bytes (for the sample figure)


@dataclass
class Scene:
    """What every frame of one experiment shares (pickled once per job; small)."""

    installation: Installation
    realism: Realism
    variants: tuple[str, ...] = (PAPER, OURS)
    prior_sigma_rel: float = 0.05                    # OURS_PRIOR: 1-sigma of the focal prior
    calibrated_focal_px: float | None = None         # OURS_CALIBRATED: vlp camera calibrate-focal's f
    clutter: bool = True
    paper_f0_px: float | None = None                 # PAPER_F0: f0 (px) of the phone's level photo, Eq. 22
    # "ours@X" variants: the installation prior ours is told, variant -> (survey sd m, tilt sd deg).
    installation_priors: dict = field(default_factory=dict)


def output_dir(out) -> Path:
    """An experiment's --out directory, created if need be."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return out


def paper_scene(seed: int, variants: tuple[str, ...] = (PAPER, OURS), nominal=PAPER_LAMPS,
                realism: Realism | None = None) -> Scene:
    """The scene most experiments share: ``nominal`` lamps (default Table I's) installed with the
    realism's tilts and survey errors drawn from ``seed``."""
    realism = realism or Realism()
    return Scene(make_installation(nominal, realism, seed), realism, variants=variants)


def frame_seed(seed: int, index: int) -> int:
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def render_jpeg(scene: Scene, job: FrameJob) -> tuple[bytes, dict]:
    """Render the frame and JPEG-encode it as the phone would."""
    opts = scene.realism.render_options(job.lamp_level, scene.clutter)
    image, truth = simulate.render(list(scene.installation.true_lamps), scene.realism.true_profile(),
                                   job.focal_px, job.position_m, pitch=job.pitch, roll=job.roll,
                                   azimuth=job.azimuth, seed=job.seed, options=opts)
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(opts.jpeg_quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes(), truth


def i_dot_k(conics, radii, focal_px: float, profile: CameraProfile) -> float:
    """The paper's coplanarity check |i . k| (Eq. 18-19) of two lamps' conics at ``focal_px``:
    0 when the focal length makes the two reconstructed lamp planes agree."""
    from ..pose import CameraModel
    from ..pose.paper import paper_candidates
    cam = CameraModel.from_profile(profile)
    c1 = paper_candidates(conics[0], focal_px, radii[0], cam)
    c2 = paper_candidates(conics[1], focal_px, radii[1], cam)
    best, pair = np.inf, None
    for a in c1:
        for b in c2:
            cost = (a[0] @ b[0] - 1.0) ** 2
            if cost < best:
                best, pair = cost, (a, b)
    if pair is None:
        return float("nan")
    (n1, p1), (_, p2) = pair
    i = (p2 - p1) / np.linalg.norm(p2 - p1)
    return float(abs(i @ n1))


def _fix_record(fix, true_focal_px, profile) -> dict:
    ok = fix.status == "ok"
    used = [r for r in fix.lamps if r.used]
    rec = {"status": fix.status, "message": fix.message[:200], "ok": ok,
           "position_m": fix.position_m.tolist(), "euler_rad": fix.euler_rad.tolist(),
           "focal_px": float(fix.focal_px), "focal_source": fix.focal_source,
           "sigma_focal_px": float(fix.sigma_focal_px), "sigma_position_m": fix.sigma_position_m.tolist(),
           "timing_ms": dict(fix.timing_ms), "used_ids": [int(r.id) for r in used]}
    if ok and len(used) >= 2:
        rec["ik"] = i_dot_k([used[0].fit.conic, used[1].fit.conic], [used[0].lamp.radius_m, used[1].lamp.radius_m],
                            fix.focal_px, profile)
    if len(used) >= 2 and all(r.fit is not None for r in used[:2]):
        # The same check at the true focal length: what the lamps' tilt alone leaves.
        rec["ik_true_f"] = i_dot_k([used[0].fit.conic, used[1].fit.conic],
                                   [used[0].lamp.radius_m, used[1].lamp.radius_m], true_focal_px, profile)
    return rec


def at_truth_lamp(lamp: dict, fitted: list) -> list:
    """The items of ``fitted`` (anything with ``.fit.centre_px``, px) whose outline centre lies
    within half the truth lamp's minor semi-axis (+5 px) of its true centre."""
    c = np.asarray(lamp["ellipse"]["centre_px"])
    tol = 0.5 * lamp["ellipse"]["semi_axes_px"][1] + 5
    return [m for m in fitted if np.linalg.norm(np.asarray(m.fit.centre_px) - c) < tol]


def _decode_record(fix, truth) -> list[dict]:
    """Per whole lamp in the truth: the ID the pipeline decoded on the blob at its place."""
    out = []
    reports = [r for r in fix.lamps if r.fit is not None and not r.partial]
    for lamp in truth["lamps"]:
        if lamp.get("in_frame") != "full":
            continue
        near = at_truth_lamp(lamp, reports)
        out.append({"true_id": lamp["id"], "found": bool(near),
                    "decoded_id": None if not near or near[0].id is None else int(near[0].id),
                    "reason": near[0].decode.reason if near and near[0].decode is not None else "not_detected"})
    return out


def run_frame(args) -> dict:
    """Worker: render one frame, locate it with every variant of the scene.  A plain dict."""
    from ..locate import locate
    from ..pose import CameraModel, solve_pose
    scene, job = args
    jpeg, truth = render_jpeg(scene, job)
    gray = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    db = MemoryDB(scene.installation.db_lamps)
    R_true = np.asarray(truth["camera"]["R_world_from_camera"])
    rec = {"index": job.index, "tags": job.tags, "seed": job.seed,
           "truth": {"position_m": list(job.position_m), "euler_rad": [job.pitch, job.roll, job.azimuth],
                     "focal_px": job.focal_px, "tilt_rad": tilt_from_rotation(R_true),
                     "lamp_level": job.lamp_level,
                     "in_frame": {str(lamp["id"]): lamp["in_frame"] for lamp in truth["lamps"]}},
           "variants": {}}
    profile = scene.realism.receiver_profile()
    fixes = {}
    for name in scene.variants:
        if name == "ours-2":
            continue
        if name == OURS_PRIOR:
            # A rough prior as from EXIF: the truth off by a draw of the stated sigma.
            rng = np.random.default_rng([job.seed, 31])
            mean = job.focal_px * (1 + scene.prior_sigma_rel * rng.standard_normal())
            prof = scene.realism.receiver_profile((float(mean), float(mean * scene.prior_sigma_rel)))
            fixes[name] = locate(gray, db, prof, solver="default")
        elif name == OURS_CALIBRATED:
            fixes[name] = locate(gray, db, replace(profile, focal_px=scene.calibrated_focal_px), solver="default")
        elif name == PAPER_F0:
            if scene.paper_f0_px is None or not np.isfinite(scene.paper_f0_px):
                # The level photo gave no f0: the paper's method cannot start on this phone.
                rec["variants"][name] = {"status": "no_f0", "ok": False, "message": "the level photo gave no f0",
                                         "position_m": [float("nan")] * 3, "euler_rad": [float("nan")] * 3,
                                         "focal_px": float("nan"), "focal_source": "none",
                                         "sigma_focal_px": float("nan"), "used_ids": [], "timing_ms": {}}
                continue
            # The paper solver centres its search window on CameraModel.focal_px_prior when given:
            # the f0 of the phone's one level photo, kept for all its photos (sigma unused there).
            fixes[name] = locate(gray, db, replace(profile, focal_px_prior=(float(scene.paper_f0_px), None)),
                                 solver="paper")
        elif name in scene.installation_priors:
            from ..pose import InstallationPrior
            survey_m, tilt_deg = scene.installation_priors[name]
            prior = InstallationPrior(position_sigma_m=float(survey_m), tilt_sigma_rad=math.radians(tilt_deg))
            fixes[name] = locate(gray, db, profile, solver="default", solver_options={"installation": prior})
        else:
            fixes[name] = locate(gray, db, profile, solver="paper" if name == PAPER else "default")
        rec["variants"][name] = _fix_record(fixes[name], job.focal_px, profile)
    if "ours-2" in scene.variants and PAPER in fixes:
        # Our solver on exactly the two lamps the paper's rule picked (group switching).
        used = [r for r in fixes[PAPER].lamps if r.used]
        t0 = time.perf_counter()
        if len(used) == 2:
            obs = [r.observation() for r in used]
            res = solve_pose(obs, CameraModel.from_profile(profile), solver="default")
            ok = res.status == "ok"
            rec["variants"]["ours-2"] = {
                "status": res.status, "ok": ok, "message": res.message[:200],
                "position_m": np.asarray(res.position_m if ok else np.full(3, np.nan)).tolist(),
                "euler_rad": np.asarray(res.euler if ok else np.full(3, np.nan)).tolist(),
                "focal_px": float(res.focal_px) if ok else float("nan"), "focal_source": res.focal_source,
                "sigma_focal_px": float(res.focal_sigma_px), "used_ids": [int(r.id) for r in used],
                "timing_ms": {"solve": 1e3 * (time.perf_counter() - t0)}}
        else:
            rec["variants"]["ours-2"] = {"status": fixes[PAPER].status, "ok": False, "message": "no two lamps",
                                         "position_m": [float("nan")] * 3, "euler_rad": [float("nan")] * 3,
                                         "focal_px": float("nan"), "used_ids": [], "timing_ms": {}}
    first = fixes.get(OURS) or next(iter(fixes.values()), None)
    rec["decode"] = _decode_record(first, truth) if first is not None else []
    if job.keep_jpeg:
        rec["jpeg"] = jpeg
        rec["truth_full"] = truth
    return rec


def pose_errors(rec: dict, name: str) -> dict:
    """Errors of one variant on one frame: 3-D/horizontal/z (m), angles (rad), focal (relative)."""
    v = rec["variants"][name]
    t = rec["truth"]
    if not v["ok"]:
        nan = float("nan")
        return {"ok": False, "e3d": nan, "eh": nan, "ez": nan, "epitch": nan, "eroll": nan, "eaz": nan, "ef": nan,
                "dpos": [nan] * 3}
    d = np.asarray(v["position_m"]) - np.asarray(t["position_m"])
    da = np.abs(wrap_angle(np.asarray(v["euler_rad"]) - np.asarray(t["euler_rad"])))
    return {"ok": True, "e3d": float(np.linalg.norm(d)), "eh": float(np.hypot(d[0], d[1])), "ez": float(d[2]),
            "epitch": float(da[0]), "eroll": float(da[1]), "eaz": float(da[2]),
            "ef": float(v["focal_px"] / t["focal_px"] - 1), "dpos": d.tolist()}


# ---------------------------------------------------------------- running

class Progress:
    """``[name] done/total  rate/s  ETA`` on stderr, at most twice a second."""

    def __init__(self, name: str, total: int, stream=None):
        self.name, self.total, self.done = name, total, 0
        self.stream = stream or sys.stderr
        self.t0 = self.last = time.monotonic()

    def step(self, n: int = 1) -> None:
        self.done += n
        now = time.monotonic()
        if now - self.last >= 0.5 or self.done == self.total:
            self.last = now
            rate = self.done / max(now - self.t0, 1e-9)
            eta = (self.total - self.done) / rate if rate > 0 else float("inf")
            eta_s = f"{int(eta // 60)}m{int(eta % 60):02d}s" if math.isfinite(eta) else "?"
            self.stream.write(f"\r[{self.name}] {self.done}/{self.total}  {rate:.2f}/s  ETA {eta_s}   ")
            if self.done == self.total:
                self.stream.write(f"\n[{self.name}] done in {now - self.t0:.1f} s\n")
            self.stream.flush()


def _worker_init():
    cv2.setNumThreads(1)        # the pool is the parallelism; OpenCV threads would oversubscribe


def run_tasks(name: str, fn, tasks: list, workers: int) -> list:
    """``fn`` over ``tasks`` in a process pool (in order), with a progress line."""
    progress = Progress(name, len(tasks))
    out = []
    if workers <= 1 or len(tasks) <= 1:
        _worker_init()
        for t in tasks:
            out.append(fn(t))
            progress.step()
        return out
    # Not "fork": the parent may already run OpenCV/BLAS worker threads, and a forked
    # child can inherit one of their locks held forever (seen as a hung pool in pytest).
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(workers, initializer=_worker_init) as pool:
        for r in pool.imap(fn, tasks, chunksize=1):
            out.append(r)
            progress.step()
    return out


def run_jobs(name: str, scene: Scene, jobs: list[FrameJob], workers: int) -> list[dict]:
    return run_tasks(name, run_frame, [(scene, j) for j in jobs], workers)


# ---------------------------------------------------------------- statistics

def stats(values) -> dict:
    """mean/median/min/max/std/p90 of the finite values, and how many there were."""
    a = np.asarray([v for v in values if v is not None and np.isfinite(v)], float)
    if a.size == 0:
        return {"n": 0, "mean": float("nan"), "median": float("nan"), "min": float("nan"),
                "max": float("nan"), "std": float("nan"), "p90": float("nan")}
    return {"n": int(a.size), "mean": float(a.mean()), "median": float(np.median(a)), "min": float(a.min()),
            "max": float(a.max()), "std": float(a.std(ddof=1)) if a.size > 1 else 0.0,
            "p90": float(np.percentile(a, 90))}


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a proportion."""
    if n == 0:
        return float("nan"), float("nan")
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def fmt(x, nd: int = 2, scale: float = 1.0) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{x * scale:.{nd}f}"


def status_table(records: list[dict], names) -> str:
    """How often each solver returned which status (failures are part of the result)."""
    counts = {n: {} for n in names}
    for r in records:
        for n in names:
            st = r["variants"][n]["status"]
            counts[n][st] = counts[n].get(st, 0) + 1
    statuses = sorted({st for c in counts.values() for st in c}, key=lambda s: (s != "ok", s))
    return md_table(["solver"] + statuses, [[label(n)] + [counts[n].get(st, 0) for st in statuses]
                                            for n in names])


def md_table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


# ---------------------------------------------------------------- figures

def plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as pyplot
    return pyplot


def log_axes(ax, xlabel: str, ylabel: str, legend_fontsize: float | None = 7) -> None:
    """Label an error plot: log y, grid on major and minor ticks, and a legend (None: none)."""
    ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3, which="both")
    if legend_fontsize is not None:
        ax.legend(fontsize=legend_fontsize)


def save_figure(fig, path: Path, dpi: int = 110) -> None:
    """Lay out, write as PNG and free a figure."""
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt().close(fig)


def cdf_figure(path: Path, series: dict, xlabel: str, title: str) -> None:
    """Empirical CDFs of several error samples on one axis."""
    p = plt()
    fig, ax = p.subplots(figsize=(6, 4))
    for label, values in series.items():
        a = np.sort(np.asarray([v for v in values if np.isfinite(v)], float))
        if a.size:
            ax.step(a, np.arange(1, a.size + 1) / a.size, where="post", label=f"{label} (n={a.size})")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("fraction ≤ x")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    save_figure(fig, path)


def sample_figure(path: Path, rec: dict, title: str) -> None:
    """One rendered frame (downscaled) next to a full-resolution crop of its first lamp."""
    gray = cv2.imdecode(np.frombuffer(rec["jpeg"], np.uint8), cv2.IMREAD_GRAYSCALE)
    truth = rec["truth_full"]
    p = plt()
    fig, axes = p.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [4, 3]})
    axes[0].imshow(gray[::4, ::4], cmap="gray", vmin=0, vmax=255, extent=(0, gray.shape[1], gray.shape[0], 0))
    axes[0].set_title(f"{title}: full frame {gray.shape[1]}x{gray.shape[0]} (1/4 scale)", fontsize=9)
    lamps = [lamp for lamp in truth["lamps"] if lamp.get("in_frame") == "full"]
    if lamps:
        box = lamps[0]["outline_bbox_px"]
        u0, v0 = max(int(box[0]) - 40, 0), max(int(box[1]) - 40, 0)
        u1, v1 = min(int(box[2]) + 40, gray.shape[1]), min(int(box[3]) + 40, gray.shape[0])
        axes[1].imshow(gray[v0:v1, u0:u1], cmap="gray", vmin=0, vmax=255, extent=(u0, u1, v1, v0),
                       interpolation="nearest")
        axes[1].set_title(f"lamp {lamps[0]['id']}, full resolution (JPEG q{truth['options']['jpeg_quality']})",
                          fontsize=9)
        axes[0].add_patch(p.Rectangle((u0, v0), u1 - u0, v1 - v0, fill=False, ec="r", lw=1))
    save_figure(fig, path, dpi=100)


# ---------------------------------------------------------------- report files

def realism_table(realism: Realism, installation: Installation) -> str:
    r = realism
    rows = [["image", f"{r.width}x{r.height}, row time {r.row_time_us} us, exposure {r.exposure_us} us"],
            ["true focal length", f"uniform {r.focal_range_px[0]:.0f}-{r.focal_range_px[1]:.0f} px, per frame or "
                                  "per phone (see Parameters), not given to the solvers"],
            ["residual lens distortion (unknown to the receiver)", f"k1 k2 p1 p2 k3 = {list(r.distortion)}"],
            ["database survey error", f"{r.db_sigma_m * 1e3:.1f} mm per axis (1 sigma)"],
            ["lamp tilt", f"up to {r.lamp_tilt_max_deg} deg, random direction (uniform over the cap: "
                          f"sd {r.lamp_tilt_max_deg / 2:g} deg per component)"],
            ["lamp clock tolerance", f"±{r.clock_error * 100:.1f} %"],
            ["lamp brightness", f"{r.lamp_level_range[0]}-{r.lamp_level_range[1]} of full scale (>1 blooms)"],
            ["blur", f"PSF {r.psf_sigma_px} px, diffuser edge {r.edge_softness_px} px, bloom {r.bloom_fraction}"],
            ["sensor", f"full well {r.full_well_e:.0f} e-, read noise {r.read_noise_e} e-"],
            ["JPEG quality", str(r.jpeg_quality)]]
    inst = installation.summary()
    rows.append(["this installation", "; ".join(f"ID {x['id']}: DB off {x['db_error_mm']:.1f} mm, tilt "
                                                 f"{x['tilt_deg']:.2f} deg" for x in inst[:10])])
    return md_table(["realism knob", "value"], rows)


def write_json(path: Path, data, indent: int | None = 1) -> None:
    def default(o):
        if isinstance(o, (np.floating, np.integer)):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, bytes):
            return None
        raise TypeError(type(o))
    text = json.dumps(data, indent=indent, default=default, allow_nan=True)
    Path(path).write_text(text.replace("NaN", "null") + "\n")


def strip_records(records: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in ("jpeg", "truth_full")} for r in records]


def host_note() -> str:
    return f"{os.cpu_count()} CPUs visible, python {sys.version.split()[0]}, OpenCV {cv2.__version__}"


def report_header(title: str, experiment: str, seed: int, quick: bool, params: dict, scene: Scene,
                  n_frames: int, elapsed_s: float, installations: int | None = None) -> str:
    """The common top of every report.md: how to reproduce, parameters, realism, sample frame."""
    cmd = (f"vlp eval {experiment} --out reports/{experiment}/ --seed {seed}"
           + ("" if installations is None else f" --installations {installations}") + (" --quick" if quick else ""))
    lines = [f"# {title}", "",
             f"Reproduce: `{cmd}`  ({n_frames} frames, {elapsed_s:.0f} s wall on {host_note()}).",
             "" if not quick else "**Quick run (smoke test size): the numbers below are not the experiment.**", "",
             ("Both solvers run on the very same JPEG frames: **paper** = the published method "
              "(receiver/pose/paper.py: two lamps nearest the image centre, f by simulated annealing of "
              "(N1·N2-1)² on [(1-t) f0, (1+t) f0], accepted when |i·k| < 0.2; f0 by Eq. 22 "
              + ("either on every photo or, as published, once per phone from a level photo"
                 if PAPER_F0 in scene.variants else "on every photo (the paper: once, from a level photo)")
              + "), **ours** = receiver/pose/default.py on every whole lamp. Neither is told the focal length; "
              "neither knows the lens distortion, the lamp tilts or the survey error."
              if PAPER in scene.variants or PAPER_F0 in scene.variants else
              "Solvers, all on the very same JPEG frames: " + "; ".join(f"**{label(v)}**" for v in scene.variants)
              + " (receiver/pose/default.py on every whole lamp). None knows the lens distortion, the lamp "
              "tilts or the survey error."),
             "", "## Parameters", "",
             md_table(["parameter", "value"], [[k, v] for k, v in params.items()] + [["seed", seed]]), "",
             "## Realism (docs/simulation.md)", "", realism_table(scene.realism, scene.installation), "",
             "![sample frame](sample.png)", "",
             "One rendered frame as the solvers get it, and a full-resolution crop of a lamp.", "", ""]
    return "\n".join(lines)


def draw_level(rng: np.random.Generator, realism: Realism) -> float:
    return float(rng.uniform(*realism.lamp_level_range))


def draw_focal(rng: np.random.Generator, realism: Realism) -> float:
    return float(rng.uniform(*realism.focal_range_px))


def aimed_orientation(rng, position_m, target_m, lamps, profile, offset_m: float, max_angle: float,
                      tries: int = 200, focal_px: float = 3300.0):
    """(pitch, roll, azimuth) pointing the optical axis at ``target_m`` moved by a random offset of up
    to ``offset_m`` in the ceiling plane, random azimuth, |pitch|, |roll| <= ``max_angle``, with every
    lamp whole in view at ``focal_px`` (the narrowest field of view).  None if nothing is found."""
    pos = np.asarray(position_m, float)
    for k in range(tries):
        shrink = 1.0 - k / tries
        off = rng.uniform(-1, 1, 2) * offset_m * shrink
        aim = np.asarray(target_m, float) + np.array([off[0], off[1], 0.0])
        pitch, roll = angles_from_axis(aim - pos)
        pitch, roll = float(np.clip(pitch, -max_angle, max_angle)), float(np.clip(roll, -max_angle, max_angle))
        az = float(rng.uniform(-math.pi, math.pi))
        R = rotation_from_euler(pitch, roll, az)
        if all(lamps_fully_in_view(lamps, profile, focal_px, pos, R, margin_px=40)):
            return pitch, roll, az
    return None
