"""Cramér–Rao bound of the static grid: which accuracy targets no estimator can reach from
these photos, and what (a tilt survey, a known focal length, a third lamp) would reach them.

Measurement model (the one receiver/pose/refine.py fits): each lamp gives edge points whose
Sampson distances to the lamp's predicted image conic are independent Gaussian, sigma
``edge_sigma_px``.  Parameters per frame: camera position (3, m, world frame), rotation (3, rad,
a rotation vector applied on the world side: R = exp([w]) R_true), log focal length (1), and per
lamp the installation nuisance: centre offset dc (3, m, world frame; lamp centre = database + dc)
and tilt t (2, rad; the lamp's normal is (t_x, t_y, -1) normalised).  Priors: dc ~ N(0, survey
sd^2), t ~ N(0, tilt sd^2) per component, optionally log f ~ N(log f_prior, focal prior^2).

Edge points where a real fit has them (receiver/image/ellipse.py): two crossings per lit readout line
(image row), lines within ``CAP_FRACTION`` of the outline's half-height; the share of lines that
are lit and the edge noise are measured on rendered frames of the static experiment (calibration
below), the same estimate of the noise the solver makes (RMS of each lamp's points about its own
ellipse, 5 parameters removed).

The Jacobian of the Sampson distances is taken by central differences of this module's own
residual function (receiver.geometry.conic and receiver.pose.projection helpers) at the true pose, lamps
level at their true centres.  Fisher information = (lit share / sigma^2) J^T J + prior
information; its inverse is the Bayesian (van Trees) bound on the error covariance of any
estimator, averaged over the installation prior, marginalised over the nuisance.  Three levels:

- per frame: one photo, all parameters its own (the paper's setting): angles, focal length;
- per grid point, as the static experiment measures it: the mean position of a point's photos
  (3 orientations x 10 photos, each its own focal length), each solved alone by an efficient
  solver (the MAP of this linear model, error covariance = the per-frame bound).  The
  installation is shared by all of them, so its part of the error does not average out;
- per grid point, any estimator of all its photos (the strict lower bound): position and
  installation shared, each photo's rotation and focal length its own.

Photos the solver refuses as "focal_unobservable" (receiver/pose/default.py's rule, applied to
the bound's own sd of f) are left out, as the experiment leaves them out.  Expected |error| of a
Gaussian: Monte Carlo with fixed draws (3-D), sqrt(2/pi) sigma (one angle); the median |f error|
over many frames: of the mixture of their Gaussians.

Sanity check against the solver: the same linear model gives what the efficient solver gets on
*this* installation (the tilts and survey errors the seed drew, plus the residual lens distortion
the receiver does not know: error = -M (J^T W r0 + Lambda x_true)), and on installations drawn
alike, which the measured errors can be held against.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation
from scipy.special import ndtr

from . import common as C
from . import focal as focal_exp
from . import posture as posture_exp
from . import static as static_exp
from .. import simulate
from ..geometry.attitude import euler_from_rotation, rotation_from_euler, tilt_from_rotation
from ..geometry.conic import circle_conic, conic_to_ellipse, intrinsic_matrix
from ..geometry.conic import sampson_distance

NAME = "bound"
THIRD_LAMP = (99, (0.3, 0.6, 2.5))          # m: off the paper's pair's line, in view from every grid pose
CAP_FRACTION = 0.93                         # receiver.image.ellipse.fit_lamp's cap_fraction: lines used
TILT_SWEEP_DEG = (0.0, 0.1, 0.25, 0.5, 0.577, 1.0)
TILT_FINE_DEG = np.round(np.linspace(0.0, 1.0, 21), 3)
FOCAL_PRIORS = (("no focal prior", None), ("5 % focal prior", 0.05), ("1 % focal prior", 0.01),
                ("focal known", 0.0))
SURVEY_SWEEP_M = (0.0, 0.001, 0.003)
N_MC = 4000                                 # Monte Carlo draws of E|e| for a 3-D Gaussian
# Central-difference steps: position (m), rotation (rad), log f; lamp centre (m), tilt (rad).
STEPS = np.array([1e-5, 1e-5, 1e-5, 1e-6, 1e-6, 1e-6, 1e-6, 1e-5, 1e-5, 1e-5, 1e-6, 1e-6])
N_POSE = 7
N_LAMP = 5
# Targets (docs: reports/README.md): metres, radians, relative.
TARGET_MEAN_M = 0.02
TARGET_MAX_M = 0.06
TARGET_ANGLE_RAD = math.radians(0.3)
TARGET_FOCAL_REL = 0.005
FOCAL_MIN_TILT_RAD = math.radians(10.0)
# The efficient solver of the model on an experiment's own installations, as a variant name of
# their ``variant|metric`` keys: f unknown, with the 5 % focal prior, f known.
EFFICIENT, EFFICIENT_PRIOR, EFFICIENT_F_KNOWN = "efficient", "efficient+prior", "efficient+f_known"


def true_tilt_sd_rad(realism: C.Realism) -> float:
    """Per-component sd of the simulated tilt: uniform over a spherical cap of radius R is, for
    small R, uniform over a disc of radius R in (t_x, t_y), whose per-axis sd is R / 2."""
    return math.radians(realism.lamp_tilt_max_deg) / 2.0


# ---------------------------------------------------------------- measurement model

def lamp_residuals_px(theta: np.ndarray, R0: np.ndarray, centre_w: np.ndarray, radius_m: float,
                      cx: float, cy: float, points_px: np.ndarray) -> np.ndarray:
    """Sampson distances (px) of ``points_px`` (N, 2) to one lamp's image conic.

    ``theta`` (12,): camera position (m, world), rotation vector (rad, world side of ``R0`` =
    R_world_from_camera), log focal (f in px), lamp centre offset (m, world) from ``centre_w``,
    lamp tilt (t_x, t_y) (rad, normal (t_x, t_y, -1) normalised).
    """
    R = Rotation.from_rotvec(theta[3:6]).as_matrix() @ R0
    normal = np.array([theta[10], theta[11], -1.0])
    r_cw = R.T
    centre_c = r_cw @ (centre_w + theta[7:10] - theta[:3])
    normal_c = r_cw @ (normal / np.linalg.norm(normal))
    conic = circle_conic(centre_c, normal_c, radius_m, intrinsic_matrix(math.exp(theta[6]), cx, cy))
    return sampson_distance(conic, points_px)


def row_crossings(conic_px: np.ndarray, cap_fraction: float = CAP_FRACTION) -> np.ndarray:
    """Edge points (N, 2, px) where every image row (readout line) within ``cap_fraction`` of the
    outline's half-height crosses the ellipse: two per row, as the fit finds them."""
    centre, (a, b), angle = conic_to_ellipse(conic_px)
    half = math.hypot(a * math.sin(angle), b * math.cos(angle))          # half-height along v
    v = np.arange(math.ceil(centre[1] - cap_fraction * half), math.floor(centre[1] + cap_fraction * half) + 1.0)
    q = conic_px
    # Q(u, v) = q00 u^2 + 2 q01 u v + q11 v^2 + 2 q02 u + 2 q12 v + q22 = 0, solved for u per row.
    qa = q[0, 0]
    qb = 2.0 * (q[0, 1] * v + q[0, 2])
    qc = q[1, 1] * v * v + 2.0 * q[1, 2] * v + q[2, 2]
    disc = qb * qb - 4.0 * qa * qc
    ok = disc > 0
    root = np.sqrt(disc[ok])
    u1, u2 = (-qb[ok] - root) / (2.0 * qa), (-qb[ok] + root) / (2.0 * qa)
    return np.column_stack([np.r_[u1, u2], np.r_[v[ok], v[ok]]])


def lamp_jacobian(R0, position_m, focal_px, centre_w, radius_m, cx, cy, points_px) -> np.ndarray:
    """Central-difference Jacobian (N, 12) of :func:`lamp_residuals_px` at the truth
    (no rotation, no lamp offset or tilt)."""
    theta0 = np.r_[position_m, np.zeros(3), math.log(focal_px), np.zeros(5)]
    jac = np.empty((len(points_px), len(theta0)))
    for j, h in enumerate(STEPS):
        dp, dm = theta0.copy(), theta0.copy()
        dp[j] += h
        dm[j] -= h
        jac[:, j] = (lamp_residuals_px(dp, R0, centre_w, radius_m, cx, cy, points_px)
                     - lamp_residuals_px(dm, R0, centre_w, radius_m, cx, cy, points_px)) / (2.0 * h)
    return jac


def euler_jacobian(R0: np.ndarray) -> np.ndarray:
    """d(pitch, roll, azimuth) / d(rotation vector on the world side of R0), 3 x 3 (central)."""
    jac = np.empty((3, 3))
    h = 1e-6
    for k in range(3):
        dv = np.zeros(3)
        dv[k] = h
        ep = euler_from_rotation(Rotation.from_rotvec(dv).as_matrix() @ R0)
        em = euler_from_rotation(Rotation.from_rotvec(-dv).as_matrix() @ R0)
        jac[:, k] = np.angle(np.exp(1j * (ep - em))) / (2.0 * h)
    return jac


@dataclass(frozen=True)
class FramePose:
    """One camera pose of an experiment: metres, radians, px."""

    position_m: tuple
    euler_rad: tuple            # pitch, roll, azimuth
    focal_px: float
    point: int                  # static grid point, -1 for other experiments' poses
    tags: dict


def frame_information(args) -> dict:
    """Worker: per lamp, the unit-weight information J^T J (12 x 12: pose 7 + that lamp's 5) of the
    edge points of one frame, the distortion term J^T r0 (12,), the number of design points,
    and whether the lamp is whole in view.  ``args`` = (pose, lamps [(centre_m, radius_m)],
    realism)."""
    pose, lamps, realism = args
    prof = realism.true_profile()
    R0 = rotation_from_euler(*pose.euler_rad)
    pos = np.asarray(pose.position_m, float)
    K = prof.K(pose.focal_px)
    out = {"A": [], "g": [], "n": [], "in_view": []}
    for centre, radius in lamps:
        centre = np.asarray(centre, float)
        sim = simulate.SimLamp(0, tuple(centre), radius)
        visible = C.lamps_fully_in_view([sim], prof, pose.focal_px, pos, R0)[0]
        out["in_view"].append(bool(visible))
        if not visible:
            out["A"].append(np.zeros((12, 12)))
            out["g"].append(np.zeros(12))
            out["n"].append(0)
            continue
        theta0 = np.r_[pos, np.zeros(3), math.log(pose.focal_px), np.zeros(5)]
        conic = circle_conic(R0.T @ (centre - pos), R0.T @ simulate.DOWN, radius, K)
        pts = row_crossings(conic)
        jac = lamp_jacobian(R0, pos, pose.focal_px, centre, radius, prof.cx, prof.cy, pts)
        # The receiver does not know the residual lens distortion: its edge points are the
        # distorted outline, r0 their Sampson distances to the ideal conic of the true pose.
        observed = simulate.distort_points(pts, K, prof.dist_coeffs())
        r0 = lamp_residuals_px(theta0, R0, centre, radius, prof.cx, prof.cy, observed)
        out["A"].append(jac.T @ jac)
        out["g"].append(jac.T @ r0)
        out["n"].append(len(pts))
    out["euler_jac"] = euler_jacobian(R0)
    out["tilt_rad"] = tilt_from_rotation(R0)
    return out


def _chunk_information(chunk) -> list[dict]:
    return [frame_information(a) for a in chunk]


# ---------------------------------------------------------------- bounds

@dataclass(frozen=True)
class Setting:
    """Priors of one bound: sd 0 means known exactly (the parameter is dropped), None no prior."""

    n_lamps: int = 2
    tilt_sd_rad: float = math.radians(0.5)
    survey_sd_m: float = 0.003
    focal_prior_rel: float | None = None

    def label(self) -> str:
        names = {v: k for k, v in FOCAL_PRIORS}
        fp = names[self.focal_prior_rel] if self.focal_prior_rel in names else f"{self.focal_prior_rel:.1%} focal prior"
        return (f"{self.n_lamps} lamps, tilt sd {math.degrees(self.tilt_sd_rad):.3g}°, "
                f"survey sd {self.survey_sd_m * 1e3:.3g} mm, {fp}")


def _layout(setting: Setting):
    """Free parameter indices of the assembled vector (pose 7 + 5 per lamp) and their prior
    information (1 / sd^2, 0 for none)."""
    prior = np.zeros(N_POSE + N_LAMP * setting.n_lamps)
    free = np.ones_like(prior, bool)
    if setting.focal_prior_rel == 0.0:
        free[6] = False
    elif setting.focal_prior_rel is not None:
        prior[6] = 1.0 / setting.focal_prior_rel ** 2
    for k in range(setting.n_lamps):
        s = N_POSE + N_LAMP * k
        for sl, sd in ((slice(s, s + 3), setting.survey_sd_m), (slice(s + 3, s + 5), setting.tilt_sd_rad)):
            if sd == 0.0:
                free[sl] = False
            else:
                prior[sl] = 1.0 / sd ** 2
    return np.flatnonzero(free), prior


def assemble(infos: list[dict], n_lamps: int, weight: float) -> tuple[np.ndarray, np.ndarray]:
    """Data information (F, n, n) and distortion gradient (F, n) of frames for the first
    ``n_lamps`` lamps; ``weight`` = lit share / edge sigma^2 (1/px^2)."""
    n = N_POSE + N_LAMP * n_lamps
    F = np.zeros((len(infos), n, n))
    g = np.zeros((len(infos), n))
    for i, info in enumerate(infos):
        for k in range(n_lamps):
            idx = np.r_[0:N_POSE, N_POSE + N_LAMP * k:N_POSE + N_LAMP * (k + 1)]
            F[i][np.ix_(idx, idx)] += info["A"][k]
            g[i, idx] += info["g"][k]
    return weight * F, weight * g


def _inverse(F: np.ndarray) -> np.ndarray:
    """Inverse of stacked symmetric information matrices (..., n, n); a direction without
    information gets a huge variance (eigenvalues floored at 1e-14 of the largest, after scaling
    every parameter to unit information)."""
    d = 1.0 / np.sqrt(np.maximum(np.diagonal(F, axis1=-2, axis2=-1), 1e-300))
    A = F * d[..., :, None] * d[..., None, :]
    w, v = np.linalg.eigh(A)
    w = np.maximum(w, 1e-14 * w[..., -1:])
    inv = (v / w[..., None, :]) @ np.swapaxes(v, -1, -2)
    return inv * d[..., :, None] * d[..., None, :]


def frame_bounds(F_data: np.ndarray, setting: Setting) -> np.ndarray:
    """Bayesian CRB covariance (F, n, n) per frame over all (assembled) parameters; rows and
    columns of known parameters are 0."""
    free, prior = _layout(setting)
    Ff = F_data[:, free][:, :, free] + np.diag(prior[free])
    cov = np.zeros_like(F_data)
    cov[np.ix_(np.arange(len(F_data)), free, free)] = _inverse(Ff)
    return cov


def point_bounds(F_data: np.ndarray, points: np.ndarray, setting: Setting) -> dict[int, np.ndarray]:
    """Position covariance (3, 3) of a grid point estimated jointly from all its frames (any
    estimator): position and installation shared, rotation and focal length per frame."""
    free, prior = _layout(setting)
    glob = np.array([i for i in free if i < 3 or i >= N_POSE])
    loc = np.array([i for i in free if 3 <= i < N_POSE])
    Fgg = F_data[:, glob][:, :, glob]
    Fgl = F_data[:, glob][:, :, loc]
    Fll = F_data[:, loc][:, :, loc] + np.diag(prior[loc])
    schur = Fgg - Fgl @ _inverse(Fll) @ np.swapaxes(Fgl, 1, 2)
    out = {}
    for p in np.unique(points):
        S = schur[points == p].sum(axis=0) + np.diag(prior[glob])
        out[int(p)] = _inverse(S)[:3, :3]
    return out


def point_mean_parts(F_data: np.ndarray, cov: np.ndarray, sel: np.ndarray, setting: Setting):
    """The mean position of efficient single-photo fixes (per frame the MAP of this linear model,
    error covariance ``cov`` = its bound) over the frames ``sel``: (A (3, n), noise covariance
    (3, 3)) with error = A x_nuisance + noise.  The installation is shared by the frames, so its
    part does not average out; edge noise and focal-prior draws are independent per frame."""
    _, prior = _layout(setting)
    lam_theta = np.r_[np.zeros(N_POSE), prior[N_POSE:]]
    lam_local = prior - lam_theta
    M = cov[sel]
    A = -(M[:, :3, :] * lam_theta).mean(axis=0)
    indep = M @ (F_data[sel] + np.diag(lam_local)) @ M
    return A, indep[:, :3, :3].sum(axis=0) / sel.sum() ** 2


def refused(sd_f_images: np.ndarray, sd_f: np.ndarray, setting: Setting) -> np.ndarray:
    """Frames the solver would refuse as "focal_unobservable" (receiver/pose/default.py: without
    a focal prior, f's sd from the images alone above 10 % or marginalised above 40 %); the
    static experiment leaves them out of its means, so the bound does too."""
    if setting.focal_prior_rel is not None:
        return np.zeros(len(sd_f), bool)
    return (sd_f_images > 0.1) | (sd_f > 0.4)


def summarise_setting(F_data, infos, poses, setting: Setting, z3, z1, sd_f_images) -> dict:
    """Statistics of one setting's bound (m, rad, relative): per frame (one photo), per grid
    point as the static experiment averages single-photo fixes, and per grid point for any
    estimator of all its photos.  ``sd_f_images``: per frame sd of log f from the images alone."""
    cov = frame_bounds(F_data, setting)
    ej = np.array([i["euler_jac"] for i in infos])
    cov_e = ej @ cov[:, 3:6, 3:6] @ np.swapaxes(ej, 1, 2)
    sd_e = np.sqrt(np.diagonal(cov_e, axis1=1, axis2=2))
    sd_f = np.sqrt(cov[:, 6, 6])
    keep = ~refused(sd_f_images, sd_f, setting)
    frame_e3d = expected_norm(cov[:, :3, :3], z3)
    tilt = np.array([i["tilt_rad"] for i in infos])
    out = {"frames_refused": int((~keep).sum()), "frame_e3d_m": C.stats(frame_e3d[keep]),
           "mean_abs_deg": {k: float(np.degrees(math.sqrt(2 / math.pi) * sd_e[keep, j].mean())) if keep.any()
                            else float("nan") for j, k in enumerate(("pitch", "roll", "azimuth"))},
           "median_abs_f_tilt_gt_10": mixture_median_abs(sd_f[keep & (tilt > FOCAL_MIN_TILT_RAD)], z1),
           "cov": cov, "keep": keep, "sd_euler_rad": sd_e}
    points = np.array([p.point for p in poses])
    if (points >= 0).all():
        _, prior = _layout(setting)
        p_theta = np.where(prior[N_POSE:] > 0, 1.0 / np.maximum(prior[N_POSE:], 1e-300), 0.0)
        # Any estimator of the photos the solver accepts (a point of level photos only has no
        # height without a focal prior, and the experiment has no fix there either).
        joint = point_bounds(F_data[keep], points[keep], setting)
        rows = []
        for p in np.unique(points):
            sel = (points == p) & keep
            row = {"point": int(p), "xy": poses[int(np.flatnonzero(points == p)[0])].tags["xy"],
                   "e3d_any": float(expected_norm(joint[int(p)], z3)) if sel.any() else float("nan"),
                   "n_frames": int(sel.sum())}
            if sel.any():
                A, noise = point_mean_parts(F_data, cov, sel, setting)
                shared = A[:, N_POSE:] @ np.diag(p_theta) @ A[:, N_POSE:].T
                row["e3d"] = float(expected_norm(shared + noise, z3))
            else:
                row["e3d"] = float("nan")
            rows.append(row)
        out["points"] = rows
        out["point_e3d_m"] = C.stats([r["e3d"] for r in rows])
        out["point_e3d_any_m"] = C.stats([r["e3d_any"] for r in rows])
    return out


def point_mean_error_model(F_data, g, b: dict, poses, setting: Setting) -> list[dict]:
    """Per grid point, the error of the mean of efficient single-photo fixes as a function of
    the installation: error = A x_nuisance + d + noise, with d the lens distortion's part (the
    MAP step -M J^T W r0 of each frame, averaged) and noise ~ N(0, noise)."""
    points = np.array([p.point for p in poses])
    cov, keep = b["cov"], b["keep"]
    out = []
    for p in np.unique(points):
        sel = (points == p) & keep
        if not sel.any():
            out.append(None)
            continue
        A, noise = point_mean_parts(F_data, cov, sel, setting)
        d = -np.einsum("fij,fj->fi", cov[sel], g[sel])[:, :3].mean(axis=0)
        out.append({"A": A[:, N_POSE:], "d": d, "noise": noise})
    return out


def installation_truth(installation: C.Installation) -> np.ndarray:
    """(5 per lamp): database-to-truth centre offset (m) and tilt (t_x, t_y) (rad) of each lamp."""
    out = []
    for t, d in zip(installation.true_lamps, installation.db_lamps):
        n = np.asarray(t.normal if t.normal is not None else simulate.DOWN, float)
        out += list(np.asarray(t.centre_m) - d.position_m) + [n[0] / -n[2], n[1] / -n[2]]
    return np.asarray(out)


def expected_norm(cov: np.ndarray, z: np.ndarray, mean: np.ndarray | None = None) -> np.ndarray:
    """E|e| for e ~ N(mean, cov) (cov (..., 3, 3)) by Monte Carlo over fixed draws z (K, 3)."""
    w, v = np.linalg.eigh(cov)
    L = v * np.sqrt(np.maximum(w, 0.0))[..., None, :]
    e = np.einsum("...ij,kj->...ki", L, z)
    if mean is not None:
        e = e + np.asarray(mean)[..., None, :]
    return np.linalg.norm(e, axis=-1).mean(axis=-1)


def mixture_median_abs(sigmas: np.ndarray, z: np.ndarray) -> float:
    """Median |e| over frames whose errors are N(0, sigma_k^2) (sigmas (F,), draws z (K,))."""
    s = np.asarray(sigmas, float)
    if s.size == 0:
        return float("nan")
    return float(np.median(np.abs(s[:, None] * z[None, :])))


# ---------------------------------------------------------------- edge noise, measured

def calibrate_frame(args) -> list[dict]:
    """Worker: render one static frame, measure its lamps as the receiver does, and per lamp
    return the edge points' count, their RMS about their own ellipse, the design count of
    :func:`row_crossings`, the lag-1 correlation of neighbouring residuals, and their offset
    from the true outline (after removing the distortion the renderer applied)."""
    from ..image.measure import measure_lamps
    scene, job = args
    jpeg, _ = C.render_jpeg(scene, job)
    gray = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    fits = [m.fit for m in measure_lamps(gray, scene.realism.receiver_profile()) if m.fit is not None]
    prof = scene.realism.true_profile()
    K = prof.K(job.focal_px)
    R = rotation_from_euler(job.pitch, job.roll, job.azimuth)
    out = []
    for lamp in scene.installation.true_lamps:
        geo = simulate.lamp_geometry(lamp, K, job.position_m, R)
        if geo is None or not fits:
            continue
        centre_d = simulate.distort_points(geo["centre"][None], K, prof.dist_coeffs())[0]
        fit = min(fits, key=lambda f: np.linalg.norm(f.centre_px - centre_d))
        if np.linalg.norm(fit.centre_px - centre_d) > 10:
            continue
        pts = fit.edge_points_px
        r = sampson_distance(fit.conic, pts)
        lag1 = []
        for side in (pts[:, 0] < fit.centre_px[0], pts[:, 0] >= fit.centre_px[0]):
            rs = r[side][np.argsort(pts[side, 1])]
            if len(rs) > 10:
                lag1.append(float(np.corrcoef(rs[:-1], rs[1:])[0, 1]))
        to_truth = sampson_distance(geo["conic"], simulate.undistort_points(pts, K, prof.dist_coeffs()))
        out.append({"index": job.index, "lamp": lamp.lamp_id, "n": len(pts), "ssr": float(r @ r),
                    "n_design": len(row_crossings(geo["conic"])), "lag1": float(np.mean(lag1)) if lag1 else float("nan"),
                    "truth_mean_px": float(to_truth.mean()), "truth_rms_px": float(np.sqrt(np.mean(to_truth ** 2))),
                    "saturated": bool(fit.saturated), "lamp_level": job.lamp_level})
    return out


def edge_noise(rows: list[dict]) -> dict:
    """Pooled edge sigma (px, as the solver pools it: sum of squares / (N - 5) per lamp) and the
    share of readout lines that give points (measured count / design count)."""
    ssr = sum(r["ssr"] for r in rows)
    dof = sum(r["n"] - 5 for r in rows)
    return {"sigma_px": math.sqrt(ssr / dof), "lit_share": float(np.median([r["n"] / r["n_design"] for r in rows])),
            "n_lamps": len(rows), "n_median": float(np.median([r["n"] for r in rows])),
            "lag1_median": float(np.nanmedian([r["lag1"] for r in rows])),
            "truth_mean_px": float(np.median([r["truth_mean_px"] for r in rows])),
            "truth_rms_px": float(np.median([r["truth_rms_px"] for r in rows])),
            "n_saturated": sum(r["saturated"] for r in rows)}


# ---------------------------------------------------------------- measured numbers

def _measured(reports: Path, frames: dict | None = None) -> dict:
    """The headline numbers of the sibling experiments (static, posture, focal: their first
    installation), where they have been run; each only if that installation had as many frames
    as the bound's own pose set of it (``frames``: experiment -> count; None: no check), since a
    multi-installation run has fewer frames per installation, hence other poses and means."""
    import json

    def load(name):
        try:
            s = json.loads((reports / name / "summary.json").read_text())
        except (OSError, ValueError):
            return None
        per_installation = s.get("installations", {}).get("frames_per_installation", s.get("frames")) \
            if isinstance(s.get("installations"), dict) else s.get("frames")
        if s.get("quick") or (frames is not None and per_installation != frames.get(name)):
            return None
        return s
    out = {}
    s = load("static")
    if s:
        v = s["solvers"][C.OURS]["point_e3d_m"]
        out["static"] = {"mean": v["mean"], "max": v["max"], "points": s["points"][C.OURS],
                         "frame_e3d_median": s["solvers"][C.OURS]["frame_e3d_m"]["median"],
                         "prior_mean": s["solvers"][C.OURS_PRIOR]["point_e3d_m"]["mean"],
                         "prior_max": s["solvers"][C.OURS_PRIOR]["point_e3d_m"]["max"]}
    s = load("posture")
    if s:
        out["posture"] = {k: s["solvers"][C.OURS][k]["overall_deg"]["mean"] for k in ("pitch", "roll", "azimuth")}
    s = load("focal")
    if s:
        out["focal"] = {"ours": s["solvers"][C.OURS]["median_abs_ef_tilt_gt_10"],
                        "prior": s["solvers"][C.OURS_PRIOR]["median_abs_ef_tilt_gt_10"]}
    return out


# ---------------------------------------------------------------- figures

def _sweep_figure(path: Path, fine: dict, realistic_deg: float, measured: dict) -> None:
    plt = C.plt()
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.6))
    styles = {2: "-", 3: "--"}
    for (n_lamps, label), rows in fine.items():
        k = [lab for lab, _ in FOCAL_PRIORS].index(label)
        t = [r["tilt_deg"] for r in rows]
        kw = dict(ls=styles[n_lamps], color=f"C{k}", label=f"{n_lamps} lamps, {label}")
        axes[0].plot(t, [100 * r["point_mean_m"] for r in rows], **kw)
        axes[1].plot(t, [100 * r["point_max_m"] for r in rows], **kw)
        if label != "focal known":
            axes[2].plot(t, [100 * r["focal_median_rel"] for r in rows], **kw)
    for ax, target, key, ylabel in ((axes[0], 100 * TARGET_MEAN_M, "mean", "grid mean of the point bound E|e| (cm)"),
                                    (axes[1], 100 * TARGET_MAX_M, "max", "grid max of the point bound E|e| (cm)"),
                                    (axes[2], 100 * TARGET_FOCAL_REL, None, "median |f error| bound, tilt > 10° (%)")):
        ax.axhline(target, color="g", lw=1.2, label="target")
        ax.axvline(realistic_deg, color="0.5", lw=0.8, ls=":", label="simulated tilt sd")
        if key and "static" in measured:
            ax.plot([realistic_deg], [100 * measured["static"][key]], "r*", ms=12, label="ours, measured")
        if key is None and "focal" in measured:
            ax.plot([realistic_deg], [100 * measured["focal"]["ours"]], "r*", ms=12, label="ours, measured")
        C.log_axes(ax, "lamp tilt prior sd per component (deg)", ylabel, None)
    axes[0].legend(fontsize=6, ncol=2)
    C.save_figure(fig, path)


def _map_figure(path: Path, panels: list[tuple[str, list[dict]]]) -> None:
    """Per-point 3-D error maps on one colour scale; a red frame marks a point above the 6 cm target."""
    plt = C.plt()
    ncol = 3 if len(panels) > 4 else 2
    nrow = -(-len(panels) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(5.5 * ncol, 4.6 * nrow), layout="constrained", squeeze=False)
    allv = [p["e3d"] * 100 for _, pts in panels for p in pts if np.isfinite(p["e3d"])]
    vmax = max(allv) if allv else 1.0
    for ax, (title, pts) in zip(axes.flat, panels):
        xy = np.array([p["xy"] for p in pts])
        e = np.array([p["e3d"] for p in pts]) * 100
        good = np.isfinite(e)
        over = good & (e > 100 * TARGET_MAX_M)
        sc = ax.scatter(xy[good, 0], xy[good, 1], c=e[good], s=330, marker="s", cmap="viridis", vmin=0, vmax=vmax,
                        edgecolors=np.where(over[good], "r", "none"), linewidths=2)
        ax.scatter(xy[~good, 0], xy[~good, 1], c="0.75", s=330, marker="s")
        for (x, y), v in zip(xy, e):
            ax.text(x, y, "x" if not np.isfinite(v) else f"{v:.1f}", ha="center", va="center", fontsize=6,
                    color="w" if np.isfinite(v) and v < 0.7 * vmax else "k")
        ax.plot([0, 0.6], [0, 0], "r*", ms=10, label="lamps")
        ok = e[good]
        ax.set_title(f"{title}\nmean {ok.mean():.2f} cm (target ≤ 2), max {ok.max():.2f} cm (target ≤ 6)", fontsize=8)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal")
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    fig.colorbar(sc, ax=axes, label="3-D error of the point mean (cm); red frame: above the 6 cm target; x: no fix",
                 shrink=0.8)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _check_figure(path: Path, bound_pts, ideal_pts, measured_pts) -> None:
    plt = C.plt()
    fig, ax = plt.subplots(figsize=(6, 5))
    b = np.array([p["e3d"] for p in bound_pts]) * 100
    i = np.array([p["e3d"] for p in ideal_pts]) * 100
    m = np.array([np.nan if p["e3d"] is None else p["e3d"] for p in measured_pts]) * 100
    ax.plot(b, m, "o", ms=4, label="measured vs bound E|e| (installation prior)")
    ax.plot(i, m, "s", ms=4, mfc="none", label="measured vs ideal MAP on this installation")
    hi = np.nanmax(np.r_[b[np.isfinite(m)], i[np.isfinite(m)], m]) * 1.1
    ax.plot([0, hi], [0, hi], "k-", lw=0.8, label="equal")
    ax.set_xlabel("predicted 3-D error of the point mean (cm)")
    ax.set_ylabel("ours, measured (cm)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    C.save_figure(fig, path)


# ---------------------------------------------------------------- run

def _pose(job: C.FrameJob) -> FramePose:
    """A job's pose; ``point`` only for the static grid (its tags carry the point's xy)."""
    point = int(job.tags["point"]) if "xy" in job.tags else -1
    return FramePose(tuple(job.position_m), (job.pitch, job.roll, job.azimuth), job.focal_px, point, dict(job.tags))


def run(out: Path, *, quick: bool = False, workers: int = 2, seed: int = 0) -> dict:
    out = C.output_dir(out)
    t0 = time.monotonic()
    scene = C.paper_scene(seed)
    realism, installation = scene.realism, scene.installation
    static_jobs = static_exp.make_jobs(scene, seed, quick)
    pose_sets = {"static": [_pose(j) for j in static_jobs],
                 "posture": [_pose(j) for j in posture_exp.make_jobs(scene, seed, quick)],
                 "focal": [_pose(j) for j in focal_exp.make_jobs(realism, installation.true_lamps, seed, quick)]}
    radius = simulate.LAMP_RADIUS_M
    lamps3 = [(c, radius) for _, c in C.PAPER_LAMPS] + [(THIRD_LAMP[1], radius)]

    # 1. Edge noise and point count, measured on rendered static frames.
    n_cal = 2 if quick else 16
    cal_jobs = [replace(j, keep_jpeg=False) for j in static_jobs[::max(1, len(static_jobs) // n_cal)][:n_cal]]
    cal_rows = [r for rows in C.run_tasks(f"{NAME}: edge noise", calibrate_frame,
                                          [(scene, j) for j in cal_jobs], workers) for r in rows]
    noise = edge_noise(cal_rows)
    weight = noise["lit_share"] / noise["sigma_px"] ** 2

    # 2. Per-frame information of every pose set (three lamps; the 2-lamp bounds use the first two).
    tasks, keys = [], []
    for name, poses in pose_sets.items():
        for s in range(0, len(poses), 20):
            tasks.append([(p, lamps3, realism) for p in poses[s:s + 20]])
            keys.append(name)
    chunks = C.run_tasks(f"{NAME}: Fisher information", _chunk_information, tasks, workers)
    infos = {name: [i for k, ch in zip(keys, chunks) if k == name for i in ch] for name in pose_sets}
    third_in_view = float(np.mean([i["in_view"][2] for i in infos["static"]]))

    rng = np.random.default_rng([seed, 9001])
    z3, z1 = rng.standard_normal((N_MC, 3)), rng.standard_normal(400)
    F = {(name, m): assemble(infos[name], m, weight) for name in pose_sets for m in (2, 3)}
    # sd of log f from the images alone (installation exact): the solver's refusal rule needs it.
    sd_f_images = {name: np.sqrt(frame_bounds(F[(name, 2)][0], Setting(2, 0.0, 0.0, None))[:, 6, 6])
                   for name in pose_sets}
    realistic = Setting(2, true_tilt_sd_rad(realism), realism.db_sigma_m, None)

    def bound(name, setting):
        return summarise_setting(F[(name, setting.n_lamps)][0], infos[name], pose_sets[name], setting, z3, z1,
                                 sd_f_images[name])

    # 3. The realistic bound on each experiment's own poses, and the sweeps on the static grid.
    real = {name: bound(name, realistic) for name in pose_sets}
    post_bound = _posture_means(pose_sets["posture"], real["posture"]["keep"],
                                math.sqrt(2 / math.pi) * real["posture"]["sd_euler_rad"])
    sweep = [(Setting(m, math.radians(t), realism.db_sigma_m, fp), label, t)
             for m in (2, 3) for label, fp in FOCAL_PRIORS for t in TILT_SWEEP_DEG]
    sweep = [(st, label, t, bound("static", st)) for st, label, t in sweep]
    fine = {}
    for m in (2, 3):
        for label, fp in FOCAL_PRIORS:
            fine[(m, label)] = [_fine_row(t, bound("static", Setting(m, math.radians(t), realism.db_sigma_m, fp)))
                                for t in TILT_FINE_DEG]
    survey = [(Setting(m, true_tilt_sd_rad(realism), sv, fp), label)
              for m in (2, 3) for label, fp in (FOCAL_PRIORS[0], FOCAL_PRIORS[3]) for sv in SURVEY_SWEEP_M]
    survey = [(st, label, bound("static", st)) for st, label in survey]
    limit = bound("static", Setting(2, 0.0, 0.0, None))                      # edge noise alone
    best = bound("static", replace(realistic, n_lamps=3, focal_prior_rel=0.01))     # meets every target

    # 4. Sanity check: an efficient single-photo solver of this model on this very installation
    #    (and on many others drawn the way the simulation draws them).
    #    Compared on the grid points where ours has a fix (the experiment's means leave the others out).
    measured = _measured(out.parent, {k: len(v) for k, v in pose_sets.items()})
    n_points = len(real["static"]["points"])
    with_fix = np.array([p["e3d"] is not None for p in measured["static"]["points"]]) \
        if "static" in measured and len(measured["static"]["points"]) == n_points else np.ones(n_points, bool)
    F2, g2 = F[("static", 2)]
    theta = installation_truth(installation)
    model = point_mean_error_model(F2, g2, real["static"], pose_sets["static"], realistic)
    ideal = _installation_points(model, theta, z3, real["static"]["points"])
    ideal_no_dist = _installation_points([None if m is None else {**m, "d": 0 * m["d"]} for m in model],
                                         theta, z3, real["static"]["points"])
    abs_e, _, _ = installation_frame_errors(*F[("posture", 2)], real["posture"], realistic, theta, infos["posture"])
    post_this = _posture_means(pose_sets["posture"], real["posture"]["keep"], abs_e)
    _, mu_f, sd_f = installation_frame_errors(*F[("focal", 2)], real["focal"], realistic, theta, infos["focal"])
    sel = real["focal"]["keep"] & (np.array([i["tilt_rad"] for i in infos["focal"]]) > FOCAL_MIN_TILT_RAD)
    focal_this = float(np.median(np.abs(mu_f[sel, None] + sd_f[sel, None] * z1[None]))) if sel.any() else float("nan")
    n_inst = 40 if quick else 1000
    draws = np.array([installation_truth(C.make_installation(C.PAPER_LAMPS, realism, seed + 1 + k))
                      for k in range(n_inst)])
    luck = _installation_spread([m for m, w in zip(model, with_fix) if w], draws, z3[:50])
    elapsed = time.monotonic() - t0

    _sweep_figure(out / "bound_vs_tilt.png", fine, math.degrees(realistic.tilt_sd_rad), measured)
    def masked(pts, key="e3d"):        # the points the experiment averages (ours has a fix there)
        return [{**p, "e3d": p[key] if w else float("nan")} for p, w in zip(pts, with_fix)]
    panels = [("bound per photo, averaged: 2 lamps as simulated", masked(real["static"]["points"])),
              ("bound, any estimator of a point's photos: 2 lamps as simulated",
               masked(real["static"]["points"], "e3d_any")),
              ("efficient solver on this seed's installation", masked(ideal))]
    if "static" in measured:
        panels.append(("ours, measured (static experiment)",
                       [{**p, "e3d": np.nan if p["e3d"] is None else p["e3d"]} for p in measured["static"]["points"]]))
    panels.append(("bound per photo, averaged: a 3rd lamp and a 1 % focal prior", best["points"]))
    _map_figure(out / "bound_map.png", panels)
    if "static" in measured and len(measured["static"]["points"]) == len(ideal):
        _check_figure(out / "measured_vs_bound.png", real["static"]["points"], ideal, measured["static"]["points"])

    summary = {"experiment": NAME, "seed": seed, "quick": quick, "elapsed_s": elapsed,
               "frames": {k: len(v) for k, v in pose_sets.items()}, "edge_noise": noise,
               "lit_share_weight_per_px2": weight, "third_lamp_in_view": third_in_view,
               "realistic": {"setting": realistic.label(), "static": _strip(real["static"]),
                             "posture_mean_abs_deg": post_bound,
                             "focal_median_abs_f_tilt_gt_10": real["focal"]["median_abs_f_tilt_gt_10"],
                             "focal_frames_refused": real["focal"]["frames_refused"]},
               "edge_noise_limit": _strip(limit),
               "sweep": [{"setting": st.label(), "n_lamps": st.n_lamps, "focal_prior": label, "tilt_sd_deg": t,
                          **_brief(b)} for st, label, t, b in sweep],
               "fine": {f"{m}|{label}": rows for (m, label), rows in fine.items()},
               "survey": [{"setting": st.label(), **_brief(b)} for st, _, b in survey],
               "points_with_fix": with_fix.tolist(),
               "compared": {key: C.stats([p[field] for p, w in zip(pts, with_fix) if w])
                            for key, pts, field in (("any", real["static"]["points"], "e3d_any"),
                                                    ("per_photo", real["static"]["points"], "e3d"),
                                                    ("this_installation", ideal, "e3d"),
                                                    ("this_installation_no_distortion", ideal_no_dist, "e3d"))},
               "this_installation": {"points": ideal, "posture_mean_abs_deg": post_this,
                                     "focal_median_abs_f_tilt_gt_10": focal_this},
               "installation_spread": luck, "installation": installation.summary(),
               "sanity": _sanity(measured, ideal, real["static"]["points"], luck),
               "measured": {k: {kk: vv for kk, vv in v.items() if kk != "points"} for k, v in measured.items()}}
    text = _report(summary, real, sweep, fine, survey, limit, measured, cal_rows, realism, scene,
                   seed, quick, elapsed)
    (out / "report.md").write_text(text)
    C.write_json(out / "summary.json", summary)
    return summary


def _sanity(measured: dict, ideal: list[dict], bound_points: list[dict], luck: dict) -> dict:
    """Ours measured per point against the efficient solver on this installation and against the
    bound; where this installation's grid mean falls among installations drawn alike."""
    out = {}
    if "static" in measured and len(measured["static"]["points"]) == len(ideal):
        m = np.array([np.nan if p["e3d"] is None else p["e3d"] for p in measured["static"]["points"]])
        i = np.array([p["e3d"] for p in ideal])
        b = np.array([p["e3d"] for p in bound_points])
        ok = np.isfinite(m) & np.isfinite(i)
        r = m[ok] / i[ok]
        out = {"n_points": int(ok.sum()), "ratio_to_this_installation": C.stats(r),
               "points_below_0.8_of_this_installation": int(np.sum(r < 0.8)),
               "ratio_to_bound": C.stats(m[ok & np.isfinite(b)] / b[ok & np.isfinite(b)]),
               "points_below_bound": int(np.sum(m[ok & np.isfinite(b)] < b[ok & np.isfinite(b)]))}
        this_mean = float(np.mean(i[ok]))
        out["this_installation_mean_percentile"] = float(100 * np.mean(np.asarray(luck["means_m"]) <= this_mean))
    return out


def _fine_row(tilt_deg: float, b: dict) -> dict:
    return {"tilt_deg": float(tilt_deg), "point_mean_m": b["point_e3d_m"]["mean"], "point_max_m": b["point_e3d_m"]["max"],
            "point_any_mean_m": b["point_e3d_any_m"]["mean"], "point_any_max_m": b["point_e3d_any_m"]["max"],
            "focal_median_rel": b["median_abs_f_tilt_gt_10"],
            **{f"{k}_deg": v for k, v in b["mean_abs_deg"].items()}}


def _strip(b: dict) -> dict:
    """A setting's summary without the per-frame arrays."""
    return {k: v for k, v in b.items() if k not in ("cov", "keep", "sd_euler_rad")}


def _brief(b: dict) -> dict:
    """A sweep setting's summary: also without the per-point rows (only the realistic setting's
    are kept, for its map)."""
    return {k: v for k, v in _strip(b).items() if k != "points"}


def _posture_means(poses, keep: np.ndarray, abs_err: np.ndarray) -> dict:
    """Mean |swept angle error| (deg) as posture.summarise takes it: pitch over the pitch sweep,
    roll over the roll sweep, azimuth over the azimuth set; ``abs_err`` (F, 3) rad per frame,
    frames the solver would refuse (``keep`` False) left out."""
    out = {}
    for j, key in enumerate(("pitch", "roll", "azimuth")):
        rows = [k for k, p in enumerate(poses) if p.tags.get("sweep") == key and keep[k]]
        out[key] = float(np.degrees(abs_err[rows, j].mean())) if rows else float("nan")
    return out


def _abs_mean_normal(mu: np.ndarray, sd: np.ndarray) -> np.ndarray:
    """E|X| for X ~ N(mu, sd^2), elementwise."""
    sd = np.maximum(sd, 1e-300)
    ratio = np.clip(mu / sd, -40.0, 40.0)           # exp(-800) is 0 already: no overflow to get there
    return sd * math.sqrt(2 / math.pi) * np.exp(-0.5 * ratio ** 2) + mu * (1 - 2 * ndtr(-ratio))


def _efficient_moments(F_data, g, cov, setting: Setting, theta: np.ndarray):
    """Per frame, the efficient single-photo solver (the MAP of this linear model, error
    covariance ``cov`` = the bound) on one installation ``theta`` (5 per lamp) with the lens
    distortion (``g``): the mean (F, n) and covariance (F, n, n) of its error over all
    parameters (m, rad, log f)."""
    _, prior = _layout(setting)
    lam_theta = np.r_[np.zeros(N_POSE), prior[N_POSE:]]
    x = np.r_[np.zeros(N_POSE), theta[:F_data.shape[1] - N_POSE]]
    bias = -np.einsum("fij,fj->fi", cov, g + lam_theta * x)
    return bias, cov @ (F_data + np.diag(prior - lam_theta)) @ cov


def installation_frame_errors(F_data, g, b: dict, setting: Setting, theta: np.ndarray, infos):
    """Per frame, the efficient single-photo solver on one installation ``theta`` (5 per lamp)
    with the lens distortion (``g``): E|pitch|, E|roll|, E|azimuth| error (F, 3, rad) and the log f
    error's mean and sd (F,) each."""
    bias, indep = _efficient_moments(F_data, g, b["cov"], setting, theta)
    ej = np.array([i["euler_jac"] for i in infos])
    mu_e = np.einsum("fij,fj->fi", ej, bias[:, 3:6])
    # Clipped at 0: rounding in the unobservable directions of near-level (refused) photos.
    var_e = np.diagonal(ej @ indep[:, 3:6, 3:6] @ np.swapaxes(ej, 1, 2), axis1=1, axis2=2)
    return _abs_mean_normal(mu_e, np.sqrt(np.maximum(var_e, 0.0))), bias[:, 6], np.sqrt(np.maximum(indep[:, 6, 6], 0.0))


def _installation_points(model, theta, z3, points) -> list[dict]:
    """Per grid point: expected 3-D error of the averaged efficient single-photo fixes on the
    installation ``theta`` (5 per lamp), with the lens distortion's part."""
    out = []
    for m, p in zip(model, points):
        if m is None:
            out.append({"point": p["point"], "xy": p["xy"], "e3d": float("nan"), "bias_m": [float("nan")] * 3})
            continue
        bias = m["A"] @ theta[:m["A"].shape[1]] + m["d"]
        out.append({"point": p["point"], "xy": p["xy"], "e3d": float(expected_norm(m["noise"], z3, bias)),
                    "bias_m": bias.tolist()})
    return out


def _installation_spread(model, draws: np.ndarray, z3) -> dict:
    """Grid mean and max of the averaged efficient single-photo fixes over installations drawn
    as the simulation draws them (``draws`` (D, 10)): the seed's installation is one of these.
    ``model``: the grid points to take (point_mean_error_model's entries)."""
    ok = [m for m in model if m is not None]
    A = np.array([m["A"] for m in ok])                       # (P, 3, 10)
    d = np.array([m["d"] for m in ok])
    bias = np.einsum("pij,kj->kpi", A, draws[:, :A.shape[2]]) + d[None]
    e = expected_norm(np.array([m["noise"] for m in ok])[None], z3, bias)     # (D, P)
    means, maxes = e.mean(axis=1), e.max(axis=1)
    q = [5, 50, 95]
    return {"n": len(draws), "mean_m_percentiles": dict(zip(map(str, q), np.percentile(means, q).tolist())),
            "max_m_percentiles": dict(zip(map(str, q), np.percentile(maxes, q).tolist())),
            "mean_m_average": float(means.mean()), "means_m": means.tolist(),
            "share_mean_le_target": float(np.mean(means <= TARGET_MEAN_M)),
            "share_max_le_target": float(np.mean(maxes <= TARGET_MAX_M))}


# ---------------------------------------------------------------- report

def _max_tilt_meeting(rows: list[dict], key: str, target: float) -> str:
    """Largest tilt sd (deg) of the fine sweep whose bound meets ``target``, if the bound grows
    with the tilt sd; "-" if not even level lamps reach it."""
    ok = [r["tilt_deg"] for r in rows if np.isfinite(r[key]) and r[key] <= target]
    if not ok:
        return "-"
    if max(ok) == 0.0:
        return "0 only"
    return f"≥ {max(ok):.2f}" if max(ok) == rows[-1]["tilt_deg"] else f"{max(ok):.2f}"


def _report(summary, real, sweep, fine, survey, limit, measured, cal_rows, realism, scene,
            seed, quick, elapsed) -> str:
    f = C.fmt
    noise = summary["edge_noise"]
    rs, luck = real["static"], summary["installation_spread"]
    ms = measured.get("static", {})
    mp, mf = measured.get("posture", {}), measured.get("focal", {})
    this = summary["compared"]["this_installation"]
    cmp = summary["compared"]
    params = {"poses": f"the static experiment's ({summary['frames']['static']} frames, seed {seed}); the posture "
                       f"({summary['frames']['posture']}) and focal ({summary['frames']['focal']}) experiments' "
                       "own poses for their metrics",
              "parameters per frame": "position 3, rotation 3, log f; per lamp centre offset 3 and tilt 2",
              "edge noise σ": f"{noise['sigma_px']:.4f} px per edge point (measured, below)",
              "edge points": f"2 per lit image row within {CAP_FRACTION} of the half-height; lit share "
                             f"{noise['lit_share']:.3f} (measured)",
              "survey prior": f"{realism.db_sigma_m * 1e3:.1f} mm per axis (as simulated)",
              "tilt prior (realistic)": f"{math.degrees(true_tilt_sd_rad(realism)):.3f}° per component: the "
                                        f"simulation tilts each lamp uniformly over a cap of "
                                        f"{realism.lamp_tilt_max_deg}° (a disc of radius R in (t_x, t_y), sd R/2)",
              "third lamp": f"{THIRD_LAMP[1]} m, whole in view in {100 * summary['third_lamp_in_view']:.0f} % of the "
                            "static frames",
              "frames the solver refuses": "without a focal prior, sd of f from the images alone > 10 % or "
                                           "marginalised > 40 % (receiver/pose/default.py); left out as the "
                                           f"experiment leaves them out ({rs['frames_refused']} static frames)",
              "Monte Carlo": f"{N_MC} fixed normal draws per E|e|; {luck['n']} installations for the spread"}
    cmd = f"vlp eval {NAME} --out reports/{NAME}/ --seed {seed}" + (" --quick" if quick else "")
    lines = [f"# Cramér–Rao bound: which targets the photos allow", "",
             f"Reproduce: `{cmd}`  ({elapsed:.0f} s wall on {C.host_note()}).", "",
             "**Quick run (smoke test size): the numbers below are not the experiment.**" if quick else "", "",
             "A linearised Bayesian Cramér–Rao (van Trees) bound of the measurement model the solver fits "
             "(receiver/pose/refine.py: Sampson distances of each lamp's edge points to its predicted image conic, "
             "lamp centre offsets and tilts as nuisance with Gaussian priors). No estimator that uses these edge "
             "points and these priors can have a smaller error covariance, averaged over installations drawn "
             "from the priors. Module docstring: receiver/eval/bound.py.", "",
             "## Parameters", "", C.md_table(["parameter", "value"], [[k, v] for k, v in params.items()]), "",
             "## Edge noise, measured", "",
             f"{len(cal_rows)} lamps in {len(set(r['index'] for r in cal_rows))} rendered static frames, measured as "
             "the receiver measures them (receiver.image.measure.measure_lamps). σ is the solver's own estimate "
             "(pose.default.edge_noise_variance: RMS Sampson distance of each lamp's points about its own ellipse, 5 "
             "parameters removed, pooled).", "",
             C.md_table(["quantity", "value"], [
                 ["edge σ (px)", f"{noise['sigma_px']:.4f}"],
                 ["edge points per lamp (median)", f"{noise['n_median']:.0f}"],
                 ["lit share (points / 2 per row in the cap span)", f"{noise['lit_share']:.3f}"],
                 ["lag-1 correlation of neighbouring residuals (median)", f"{noise['lag1_median']:.2f}"],
                 ["offset of the points from the true outline (median of per-lamp mean, px)",
                  f"{noise['truth_mean_px']:+.4f}"],
                 ["RMS about the true outline (median, px)", f"{noise['truth_rms_px']:.4f}"],
                 ["lamps with a saturated plateau (outline biased outward, not in the bound)",
                  f"{noise['n_saturated']} of {noise['n_lamps']}"]]), "",
             "Neighbouring residuals are nearly uncorrelated, so independent noise is a fair model; the RMS "
             "about the true outline is close to σ, so the fit's shape bias is small next to σ.", "",
             "## Headline: bound vs measured vs target", "",
             f"Realistic model: {summary['realistic']['setting']}. \"single-photo fixes averaged\" is the "
             "static experiment's metric for a solver that reaches the per-photo bound (MAP of this linear "
             "model): the installation is the same for all 30 photos of a point, so averaging does not remove "
             "it. \"any estimator\" pools a point's photos with one shared position (the strict lower bound). "
             "\"this installation\" is the same efficient solver on the lamps the seed drew (plus the residual "
             "lens distortion the receiver does not know). Grid mean and max over the "
             f"{cmp['per_photo']['n']} points where ours has a fix (the experiment leaves the others out); the "
             "sweeps below take every point the solver's rule accepts.", ""]
    cmp = summary["compared"]
    rows = [
        ["static: mean 3-D per point (cm)", "≤ 2", f(cmp["any"]["mean"], 2, 100),
         f(cmp["per_photo"]["mean"], 2, 100), f(luck["mean_m_percentiles"]["50"], 2, 100),
         f(cmp["this_installation"]["mean"], 2, 100), f(ms.get("mean"), 2, 100)],
        ["static: max 3-D per point (cm)", "≤ 6", f(cmp["any"]["max"], 2, 100),
         f(cmp["per_photo"]["max"], 2, 100), f(luck["max_m_percentiles"]["50"], 2, 100),
         f(cmp["this_installation"]["max"], 2, 100), f(ms.get("max"), 2, 100)],
        ["static: per-frame 3-D, median (cm)", "", "", f(rs["frame_e3d_m"]["median"], 2, 100), "", "",
         f(ms.get("frame_e3d_median"), 2, 100)]]
    for k in ("pitch", "roll", "azimuth"):
        rows.append([f"posture: mean {k} error (°)", "≤ 0.3", "", f(summary["realistic"]["posture_mean_abs_deg"][k], 3),
                     "", f(summary["this_installation"]["posture_mean_abs_deg"][k], 3), f(mp.get(k), 3)])
    rows.append(["focal: median abs f error, tilt > 10° (%)", "≤ 0.5", "",
                 f(summary["realistic"]["focal_median_abs_f_tilt_gt_10"], 2, 100), "",
                 f(summary["this_installation"]["focal_median_abs_f_tilt_gt_10"], 2, 100), f(mf.get("ours"), 2, 100)])
    lines += [C.md_table(["metric", "target", "bound, any estimator of a point's photos", "bound per photo, averaged as the experiment does",
                          "same, median installation", "same, this installation", "ours, measured"], rows), ""]
    if not measured:
        lines += ["(No full static/posture/focal run in the parent directory: measured numbers not shown.)", ""]
    lines += ["Edge noise alone (lamps level, database exact, 2 lamps, no focal prior): mean 3-D per point "
              f"{f(limit['point_e3d_m']['mean'], 3, 100)} cm, per-frame median {f(limit['frame_e3d_m']['median'], 3, 100)} "
              f"cm, median f error {f(limit['median_abs_f_tilt_gt_10'], 3, 100)} %, mean pitch/roll/azimuth "
              + "/".join(f(limit["mean_abs_deg"][k], 4) for k in ("pitch", "roll", "azimuth")) + " °.", "",
              "![bound vs tilt](bound_vs_tilt.png)", "",
              "The bound against the lamp tilt prior (2 lamps solid, 3 dashed; colours: focal prior). Red star: "
              "ours, measured, at the simulated tilt.", "",
              "![bound map](bound_map.png)", ""]
    # What reaches each target.
    tg = [("point_mean_m", TARGET_MEAN_M, "mean 3-D ≤ 2 cm"), ("point_max_m", TARGET_MAX_M, "max 3-D ≤ 6 cm"),
          ("point_any_mean_m", TARGET_MEAN_M, "mean 3-D ≤ 2 cm, any estimator"),
          ("pitch_deg", 0.3, "pitch ≤ 0.3°"), ("roll_deg", 0.3, "roll ≤ 0.3°"), ("azimuth_deg", 0.3, "azimuth ≤ 0.3°"),
          ("focal_median_rel", TARGET_FOCAL_REL, "focal ≤ 0.5 %")]
    rows = [[f"{m} lamps, {label}"] + [_max_tilt_meeting(r, key, t) for key, t, _ in tg]
            for (m, label), r in fine.items()]
    lines += ["## What would reach each target", "",
              "Largest lamp-tilt sd (° per component, fine sweep 0-1° in 0.05° steps) at which the bound meets the "
              "target (\"≥ 1.00\": met over the whole sweep; \"0 only\": only with the tilts known exactly; \"-\": "
              "not even then, the survey error decides); angles and focal per frame, static poses; survey sd 3 mm "
              "throughout. Without a focal prior the max is the point under the lamps' midpoint, whose photos are "
              "nearly level: there f, hence height, is barely observable, and which of its photos the solver's "
              "rule accepts changes with the tilt prior (the step in the max curve).", "",
              C.md_table(["lamps, focal"] + [lab for _, _, lab in tg], rows), ""]
    rows = []
    for st, label, t, b in sweep:
        rows.append([st.n_lamps, label, f"{t:g}", f(b["point_e3d_m"]["mean"], 2, 100), f(b["point_e3d_m"]["max"], 2, 100),
                     f(b["point_e3d_any_m"]["mean"], 2, 100), f(b["frame_e3d_m"]["median"], 2, 100),
                     *[f(b["mean_abs_deg"][k], 3) for k in ("pitch", "roll", "azimuth")],
                     f(b["median_abs_f_tilt_gt_10"], 3, 100)])
    lines += ["## Sweep (static poses)", "",
              C.md_table(["lamps", "focal", "tilt sd (°)", "mean 3-D per point (cm)", "max 3-D per point (cm)",
                          "mean 3-D, any estimator (cm)", "per-frame 3-D median (cm)", "pitch (°)", "roll (°)",
                          "azimuth (°)", "median f (%), tilt > 10°"], rows), "",
              "Survey error of the database (tilt sd as simulated):", ""]
    rows = [[st.n_lamps, label, f"{st.survey_sd_m * 1e3:g}", f(b["point_e3d_m"]["mean"], 2, 100),
             f(b["point_e3d_m"]["max"], 2, 100), *[f(b["mean_abs_deg"][k], 3) for k in ("pitch", "roll", "azimuth")],
             f(b["median_abs_f_tilt_gt_10"], 3, 100)] for st, label, b in survey]
    lines += [C.md_table(["lamps", "focal", "survey sd (mm)", "mean 3-D per point (cm)", "max 3-D per point (cm)",
                          "pitch (°)", "roll (°)", "azimuth (°)", "median f (%)"], rows), ""]
    # Sanity check against the solver.
    lines += ["## Sanity check: the solver against the bound", "",
              "The installation is drawn once per seed and shared by every photo of the grid, so the measured "
              "grid mean is one draw of a wide distribution. Grid mean / max of the averaged efficient "
              f"single-photo fixes over {luck['n']} installations drawn as the simulation draws them: mean "
              f"{f(luck['mean_m_percentiles']['5'], 1, 100)} / {f(luck['mean_m_percentiles']['50'], 1, 100)} / "
              f"{f(luck['mean_m_percentiles']['95'], 1, 100)} cm (5 / 50 / 95 %), max "
              f"{f(luck['max_m_percentiles']['5'], 1, 100)} / {f(luck['max_m_percentiles']['50'], 1, 100)} / "
              f"{f(luck['max_m_percentiles']['95'], 1, 100)} cm; {100 * luck['share_mean_le_target']:.0f} % of "
              f"installations meet the 2 cm mean and {100 * luck['share_max_le_target']:.0f} % the 6 cm max. "
              f"This seed's installation gives {f(this['mean'], 1, 100)} cm mean, {f(this['max'], 1, 100)} cm max "
              f"({f(cmp['this_installation_no_distortion']['mean'], 1, 100)} cm mean without the "
              "lens distortion).", ""]
    san = summary["sanity"]
    if san:
        r, rb = san["ratio_to_this_installation"], san["ratio_to_bound"]
        lines += [f"Per point, ours measured / efficient solver on this installation: median {r['median']:.2f}, "
                  f"range {r['min']:.2f}-{r['max']:.2f} over {san['n_points']} points "
                  f"({san['points_below_0.8_of_this_installation']} below 0.8). Ours measured / bound averaged over "
                  f"installations: median {rb['median']:.2f}, range {rb['min']:.2f}-{rb['max']:.2f}; "
                  f"{san['points_below_bound']} points below it, which a single installation allows (the bound is an "
                  f"average over installations). This installation's grid mean is at the "
                  f"{san['this_installation_mean_percentile']:.0f}th percentile of the installations drawn alike.", "",
                  "![measured vs bound](measured_vs_bound.png)", "",
                  "Ours measured per point against the bound (dots) and against the efficient solver on this very "
                  "installation (squares).", ""]
    lines += ["## Conclusion", "", *_conclusion(summary, real, fine, survey, ms, mp, mf), "",
              "## Realism (docs/simulation.md)", "", C.realism_table(realism, scene.installation), ""]
    return "\n".join(lines)


def _all_targets_tilt(rows: list[dict]) -> float | None:
    """Largest tilt sd (deg) of a fine sweep at which the bound meets every target, or None."""
    ok = [r["tilt_deg"] for r in rows
          if r["point_mean_m"] <= TARGET_MEAN_M and r["point_max_m"] <= TARGET_MAX_M
          and max(r["pitch_deg"], r["roll_deg"], r["azimuth_deg"]) <= math.degrees(TARGET_ANGLE_RAD)
          and r["focal_median_rel"] <= TARGET_FOCAL_REL]
    return max(ok) if ok else None


def _conclusion(summary, real, fine, survey, ms, mp, mf) -> list[str]:
    """Plain sentences, from the numbers."""
    f = C.fmt
    cmp = summary["compared"]
    post = summary["realistic"]["posture_mean_abs_deg"]
    foc = summary["realistic"]["focal_median_abs_f_tilt_gt_10"]
    out_of_reach = [name for name, v, t in (("mean 3-D", cmp["per_photo"]["mean"], TARGET_MEAN_M),
                                            ("max 3-D", cmp["per_photo"]["max"], TARGET_MAX_M),
                                            ("pitch", post["pitch"], 0.3), ("roll", post["roll"], 0.3),
                                            ("azimuth", post["azimuth"], 0.3), ("focal", foc, TARGET_FOCAL_REL))
                    if v > t]
    out = [f"- **As simulated** (2 lamps, tilts of sd {math.degrees(true_tilt_sd_rad(C.Realism())):.1f}° unknown, "
           f"3 mm survey, no focal prior) no solver that fixes each photo alone can meet: "
           f"{', '.join(out_of_reach) or 'none'}. The bound, averaged over installations: "
           f"{f(cmp['per_photo']['mean'], 1, 100)} cm mean / {f(cmp['per_photo']['max'], 1, 100)} cm max per point, "
           "pitch/roll/azimuth " + "/".join(f(post[k], 2) for k in ("pitch", "roll", "azimuth"))
           + f" °, focal {f(foc, 2, 100)} %.",
           f"- **Pooling photos learns the installation**: an estimator of all 30 photos of a point with one "
           f"position and one installation has {f(cmp['any']['mean'], 1, 100)} cm mean / {f(cmp['any']['max'], 1, 100)} "
           "cm max: the lamps' tilts bias each orientation's f differently, so together the photos pin them down. "
           "The installation is static, so a solver that estimates the lamps' tilts jointly over many fixes "
           "(self-calibration, kept in the database) gets that information without a survey."]
    san = summary["sanity"]
    if ms and san:
        r = san["ratio_to_this_installation"]
        inst = "; ".join(f"ID {x['id']}: database off {x['db_error_mm']:.1f} mm, tilted {x['tilt_deg']:.2f}°"
                         for x in summary["installation"])
        out.append(f"- **Ours is at the bound for its installation**: measured {f(ms['mean'], 1, 100)} / "
                   f"{f(ms['max'], 1, 100)} cm; an efficient solver on the same lamps gets "
                   f"{f(cmp['this_installation']['mean'], 1, 100)} / {f(cmp['this_installation']['max'], 1, 100)} cm, "
                   f"point by point {r['min']:.2f}-{r['max']:.2f} times it. The measured numbers sit above the average "
                   f"bound because of the installation this seed drew ({inst}): its grid mean is at the "
                   f"{san['this_installation_mean_percentile']:.0f}th percentile of installations drawn alike. Better "
                   "code will not close the gap; better information will.")
    if not (ms and mp and mf):
        out.append("- Where no measured number of ours stands here, that experiment ran over installations (another "
                   "design than this one's seed-0 poses): its rows of reports/README.md hold ours beside this model's "
                   "efficient solver on the very same installations and poses.")
    if mp and mf:
        out.append(f"- Angles and focal on their own experiments' frames: ours {f(mp['pitch'], 2)}/{f(mp['roll'], 2)}/"
                   f"{f(mp['azimuth'], 2)} ° vs {'/'.join(f(summary['this_installation']['posture_mean_abs_deg'][k], 2) for k in ('pitch', 'roll', 'azimuth'))} ° "
                   f"for an efficient solver on this installation; focal {f(mf['ours'], 2, 100)} % vs "
                   f"{f(summary['this_installation']['focal_median_abs_f_tilt_gt_10'], 2, 100)} %.")
    exact_db = next(r for r in summary["survey"] if r["setting"].startswith("2 lamps") and "survey sd 0 mm" in r["setting"]
                    and "no focal prior" in r["setting"])
    level = fine[(2, "no focal prior")][0]
    out.append(f"- **Focal needs the tilts or a sub-mm survey, and the two compound**: with the tilts known f is bounded "
               f"at {f(level['focal_median_rel'], 2, 100)} %, with an exact database at "
               f"{f(exact_db['median_abs_f_tilt_gt_10'], 2, 100)} %, with neither {f(foc, 2, 100)} %. The 0.5 % focal target "
               f"needs tilt sd ≤ {_max_tilt_meeting(fine[(2, 'no focal prior')], 'focal_median_rel', TARGET_FOCAL_REL)}° "
               f"(2 lamps) or ≤ {_max_tilt_meeting(fine[(3, 'no focal prior')], 'focal_median_rel', TARGET_FOCAL_REL)}° "
               "(3 lamps): a per-lamp tilt survey (an inclinometer on each fixture) in the database.")
    out.append("- **Azimuth is the survey's**: with 2 lamps it stays at ~0.33° whatever the tilt or focal (3 mm over "
               "a 0.6 m baseline); a 3rd lamp or a ~1 mm survey brings it under 0.3° (survey table). Pitch (the tilt "
               "across the pair) needs tilt sd ≤ "
               f"{_max_tilt_meeting(fine[(2, 'focal known')], 'pitch_deg', 0.3)}° with 2 lamps, "
               f"{_max_tilt_meeting(fine[(3, 'no focal prior')], 'pitch_deg', 0.3)}° with 3.")
    recipes = []
    for (m, label), rows in fine.items():
        t = _all_targets_tilt(rows)
        if t is not None:
            recipes.append(f"{m} lamps with {label}: " + ("only with the tilts known exactly" if t == 0.0
                                                          else f"tilt sd ≤ {t:.2f}°"))
    out.append("- **Every target at once** (bound, survey 3 mm): " + ("; ".join(recipes) if recipes else "no combination")
               + f". As simulated (tilt sd {math.degrees(true_tilt_sd_rad(C.Realism())):.2f}°) that means a third lamp "
               "and a calibrated focal length (1 % or better).")
    out.append("- Caveats: linearised at the truth (the solver's valley in f is curved; near-level photos are "
               "refused by the solver's rule, not bounded); the tilt prior is Gaussian with the simulated tilts' "
               "covariance (the simulation's are bounded at 1°); edge noise independent, as measured; the lens "
               "distortion is a bias outside the bound (the installation check includes it: it is small).")
    return out


# ---------------------------------------------------------------- bound of other experiments' installations

def measured_weight(scene: C.Scene, jobs: list[C.FrameJob], workers: int, n_frames: int) -> tuple[float, dict]:
    """lit share / edge sigma^2 (1/px^2) measured on ``n_frames`` of ``jobs`` rendered (as
    step 1 of :func:`run`), and the edge-noise record."""
    step = max(1, len(jobs) // max(n_frames, 1))
    cal = [replace(j, keep_jpeg=False) for j in jobs[::step][:n_frames]]
    rows = [r for rows in C.run_tasks(f"{NAME}: edge noise", calibrate_frame, [(scene, j) for j in cal], workers)
            for r in rows]
    noise = edge_noise(rows)
    return noise["lit_share"] / noise["sigma_px"] ** 2, noise


def job_from_record(rec: dict) -> C.FrameJob:
    """The frame job a record of :func:`receiver.eval.common.run_frame` was made from (its true
    pose, phone, noise seed and tags): what the bound needs of a run that has been recorded."""
    t = rec["truth"]
    return C.FrameJob(rec["index"], tuple(t["position_m"]), *t["euler_rad"], focal_px=t["focal_px"], seed=rec["seed"],
                      lamp_level=t["lamp_level"], tags=dict(rec["tags"]))


def efficient_frames(scene: C.Scene, jobs: list[C.FrameJob], weight: float, focal_prior_rel: float | None = None,
                     workers: int = 1, seed: int = 0) -> dict:
    """The efficient single-photo solver of the bound model on one installation (``scene``: its
    true tilts and survey errors, the lens distortion the receiver does not know, every lamp of
    it) at the poses of ``jobs``, with the installation prior the simulator draws from and the
    focal prior ``focal_prior_rel`` (None: f unknown, 0: f known, else a relative sd).  Per frame:
    ``keep`` (not refused as "focal_unobservable"), ``tilt_rad``, ``abs_euler_rad`` (F, 3: E|pitch|,
    E|roll|, E|azimuth| error), ``e3d_m`` (E|3-D error|), ``logf_mu`` / ``logf_sd`` (the log f
    error's mean and sd); on a grid design (jobs tagged with their point) also ``points``, per
    point the bound per photo (``e3d``) and the efficient solver's mean of the point's photos
    (``efficient_e3d``), m."""
    realism = scene.realism
    poses = [_pose(j) for j in jobs]
    lamps = [(t.centre_m, t.radius_m) for t in scene.installation.true_lamps]
    chunks = [[(p, lamps, realism) for p in poses[s:s + 50]] for s in range(0, len(poses), 50)]
    infos = [i for ch in C.run_tasks(f"{NAME}: Fisher information", _chunk_information, chunks, workers) for i in ch]
    rng = np.random.default_rng([seed, 9001])
    z3, z1 = rng.standard_normal((N_MC, 3)), rng.standard_normal(400)
    F, g = assemble(infos, len(lamps), weight)
    sd_f_images = np.sqrt(frame_bounds(F, Setting(len(lamps), 0.0, 0.0, None))[:, 6, 6])
    setting = Setting(len(lamps), true_tilt_sd_rad(realism), realism.db_sigma_m, focal_prior_rel)
    b = summarise_setting(F, infos, poses, setting, z3, z1, sd_f_images)
    theta = installation_truth(scene.installation)
    abs_e, mu_f, sd_f = installation_frame_errors(F, g, b, setting, theta, infos)
    bias, indep = _efficient_moments(F, g, b["cov"], setting, theta)
    out = {"setting": setting.label(), "poses": poses, "keep": b["keep"],
           "tilt_rad": np.array([i["tilt_rad"] for i in infos]), "abs_euler_rad": abs_e,
           "e3d_m": expected_norm(indep[:, :3, :3], z3, bias[:, :3]), "logf_mu": mu_f, "logf_sd": sd_f, "z1": z1}
    if "points" in b:
        model = point_mean_error_model(F, g, b, poses, setting)
        ideal = _installation_points(model, theta, z3, b["points"])
        out["points"] = [{**p, "efficient_e3d": q["e3d"]} for p, q in zip(b["points"], ideal)]
    return out


def grid_means(eff: dict, with_fix) -> dict:
    """Grid mean and max (m) of :func:`efficient_frames` ``eff`` of a grid design over the points
    where ``with_fix`` (per point, in order) is true, as the experiment averages only points with
    a fix: the bound per photo (``bound_*``) and the efficient solver (``efficient_*``)."""
    with_fix = list(with_fix)
    per_photo = C.stats([p["e3d"] for p, w in zip(eff["points"], with_fix) if w])
    this = C.stats([p["efficient_e3d"] for p, w in zip(eff["points"], with_fix) if w])
    return {"bound_mean": per_photo["mean"], "bound_max": per_photo["max"],
            "efficient_mean": this["mean"], "efficient_max": this["max"]}


def frame_means(eff: dict) -> dict:
    """The efficient solver over the frames it does not refuse: mean |pitch|, |roll|, |azimuth|
    error (deg), median |f error| at tilt > 10 deg (fraction; NaN with f known or no such frame),
    median 3-D error (m) and the number of frames kept."""
    keep = eff["keep"]
    # 1e-6 rad: a pose designed at exactly 10 deg stays out, as in the experiments' "> 10".
    tilted = keep & (eff["tilt_rad"] > FOCAL_MIN_TILT_RAD + 1e-6)
    known = not np.any(eff["logf_sd"] > 0)
    f_err = np.abs(eff["logf_mu"][tilted, None] + eff["logf_sd"][tilted, None] * eff["z1"][None])
    return {**{f"{k}_deg": float(np.degrees(eff["abs_euler_rad"][keep, j].mean())) if keep.any() else float("nan")
               for j, k in enumerate(("pitch", "roll", "azimuth"))},
            "focal_abs_tilted": float(np.median(f_err)) if tilted.any() and not known else float("nan"),
            "median_m": C.stats(eff["e3d_m"][keep])["median"], "kept_frames": int(keep.sum())}


def posture_means(eff: dict) -> dict:
    """Mean |swept angle error| (deg) of the efficient solver as receiver.eval.posture takes it
    (pitch over the pitch sweep, ...), frames it refuses left out."""
    return _posture_means(eff["poses"], eff["keep"], eff["abs_euler_rad"])


def with_bounds(runs: list[dict], quick: bool, workers: int, metrics) -> dict:
    """Adds to every installation of ``runs`` (seed, scene, jobs, records) its bound numbers,
    ``run["bound"] = metrics(run, weight, workers)``, with the edge noise measured on the first
    installation's frames (``weight`` = lit share / sigma^2, 1/px^2); returns that noise."""
    weight, noise = measured_weight(runs[0]["scene"], runs[0]["jobs"], workers, 1 if quick else 4)
    for r in runs:
        r["bound"] = metrics(r, weight, workers)
    return noise


def static_installation_bound(scene: C.Scene, jobs: list[C.FrameJob], weight: float, with_fix,
                              workers: int = 1, seed: int = 0) -> dict:
    """The bound for one installation of a static-grid design (``jobs``: its frames, tagged with
    their grid point): per point, the bound per photo averaged over the installation prior the
    simulator draws from (``bound_*``), and the efficient single-photo solver on *this*
    installation's tilts and survey errors, with the lens distortion (``efficient_*``); grid
    mean and max (m) over the points where ``with_fix`` (per point, in order) is true, as the
    experiment averages only points with a fix."""
    eff = efficient_frames(scene, jobs, weight, None, workers, seed)
    return {**grid_means(eff, with_fix), "setting": eff["setting"],
            "points_efficient_m": [p["efficient_e3d"] for p in eff["points"]],
            "points_bound_m": [p["e3d"] for p in eff["points"]]}
