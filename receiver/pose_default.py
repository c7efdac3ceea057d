"""The default pose solver: closed form per lamp, deterministic focal search, joint least squares.

Steps (frames: docs/conventions.md):

1. Focal search (skipped if the focal length is known). For the two lamps farthest apart in the
   image, each conic gives two candidate normals at any f (receiver.pose_candidates); coplanar lamps
   share one normal, so f minimises the angle between the best-matching candidate normals. A log
   grid over a decade brackets the minima, successive parabolic interpolation (a Brent-style
   polish, batched) refines them on the squared angle (smooth, quadratic at the minimum; the
   paper's (N1.N2 - 1)^2 is quartic and flat there). Deterministic: no annealing.
2. Closed-form pose: the lamp centres in the camera frame and the shared normal are aligned with
   the database centres and world -z (weighted Kabsch), giving R_world_from_camera and position_m.
3. Database check: every solved lamp-pair distance against the database (a wrong ID or a moved
   lamp changes it) -> "lamp_distance_mismatch".
4. Joint least squares over (position, rotation, log f) on the Sampson distances of the edge points
   of all lamps to their projected circles (points sampled on the input conics when no edge points
   are given), with a covariance s^2 (J^T J)^-1. When the data do not fix f (near fronto-parallel:
   the image is then a scaled copy of the ceiling), the covariance says so; f then comes from
   CameraModel.focal_px_prior as a MAP prior (focal_source "prior"), or, with nothing given, the
   result says "focal_unobservable" (horizontal position is still well determined).
5. Per-lamp residuals -> "residual_too_high". Two coplanar circles can admit a second focal
   solution; the database distances pick between minima, and two that both pass -> "ambiguous".
"""
from __future__ import annotations

import time

import numpy as np
from scipy.spatial.transform import Rotation

from receiver.attitude import euler_from_rotation
from receiver.pose import (FOCAL_ESTIMATED, FOCAL_KNOWN, FOCAL_PRIOR, FOCAL_UNOBSERVABLE, STATUS_AMBIGUOUS,
                           STATUS_FOCAL_UNOBSERVABLE, STATUS_LAMP_DISTANCE_MISMATCH, STATUS_NO_SOLUTION,
                           STATUS_OK, STATUS_RESIDUAL_TOO_HIGH, STATUS_TOO_FEW_LAMPS, CameraModel,
                           LampObservation, LampResidual, PoseResult, failed_result, usable_lamps)
from receiver.pose_candidates import circle_candidates, normal_angle
from receiver.pose_refine import PoseModel, covariance, refine as refine_lsq
from receiver.pose_projection import LAMP_NORMAL_WORLD, ellipse_perimeter_px, sample_conic_points

# Pairings of candidate normals: (candidate of lamp a, candidate of lamp b).
_PAIRINGS = ((0, 0), (0, 1), (1, 0), (1, 1))


def _pair_angles(normals_a, normals_b) -> np.ndarray:
    """Angles (n, 4) between the candidate normals (n, 2, 3) of two lamps per focal length, in
    the order of _PAIRINGS."""
    return normal_angle(normals_a[:, :, None, :], normals_b[:, None, :, :]).reshape(-1, 4)


class _FocalSearch:
    """Angle between the two lamps' normals as a function of f (camera frame)."""

    def __init__(self, lamp_a: LampObservation, lamp_b: LampObservation, camera: CameraModel):
        self.conics = np.array([lamp_a.conic_px, lamp_b.conic_px], dtype=float)
        self.radii = np.array([lamp_a.radius_m, lamp_b.radius_m])
        self.cam = camera

    def angles(self, f) -> np.ndarray:
        c = self.cam
        normals, _ = circle_candidates(self.conics, f, c.cx, c.cy, self.radii, c.fy_over_fx, normals_only=True)
        return _pair_angles(normals[0], normals[1])

    def sq_angle(self, logf: np.ndarray) -> np.ndarray:
        """Squared best-pairing normal angle at focal lengths exp(logf). The minimum over the
        pairings does not depend on how eigh labels the two candidates (the label can swap
        between neighbouring f), and the squared angle is smooth and quadratic at its minimum."""
        return self.angles(np.exp(logf)).min(axis=1) ** 2

    def minimise(self, logf: float, step: float, logf_lo: float, logf_hi: float, first=None) -> float:
        """Successive parabolic interpolation of sq_angle in log f from a grid minimum ``logf``
        with grid spacing ``step``; stays in [logf_lo, logf_hi]. Near the minimum sq_angle is
        a^2 + k^2 (log f - x*)^2 (a = residual angle from noise), so each parabola lands almost
        exactly on x*: a few batched evaluations instead of Brent's ~25 scalar ones.
        ``first``: sq_angle at (logf - step, logf, logf + step) if already known (the grid)."""
        x, h = logf, step
        for it in range(30):
            if it == 0 and first is not None:
                y0, y1, y2 = first
            else:
                y0, y1, y2 = self.sq_angle(np.array([x - h, x, x + h]))
            curv = y0 - 2.0 * y1 + y2
            if abs(curv) < 1e-9 * y1:
                break                               # below rounding noise: at the minimum
            if not np.isfinite(curv) or curv <= 0.0:
                dx = -h if y0 < y2 else h           # not convex here: walk downhill
            else:
                dx = float(np.clip(0.5 * h * (y0 - y2) / curv, -h, h))
            x = float(np.clip(x + dx, logf_lo, logf_hi))
            if abs(dx) < 1e-9:
                break
            # Clipped step: the minimum is farther, widen; otherwise tighten around it (the
            # parabola gets exact as h shrinks).
            h = min(3.0 * h, step) if abs(dx) >= h else max(2.0 * abs(dx), 1e-10)
        return x


def _local_minima(values: np.ndarray) -> np.ndarray:
    """Indices of the interior and end local minima of a 1-D array."""
    v = np.concatenate([[np.inf], values, [np.inf]])
    return np.flatnonzero((v[1:-1] <= v[:-2]) & (v[1:-1] < v[2:]))


def _kabsch_world_from_camera(centres_c: np.ndarray, centres_w: np.ndarray, normal_c: np.ndarray,
                              normal_weight: float) -> np.ndarray:
    """Rotation R (camera -> world) best aligning the centred lamp centres and the lamp normal
    (camera frame, toward the camera) with the database centres and world -z."""
    a = centres_c - centres_c.mean(axis=0)
    b = centres_w - centres_w.mean(axis=0)
    h = a.T @ b + normal_weight * np.outer(normal_c, LAMP_NORMAL_WORLD)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    return vt.T @ np.diag([1.0, 1.0, d]) @ u.T


def _select_pair(lamps: list[LampObservation]) -> tuple[int, int]:
    """Indices of the two lamps farthest apart in the image (best-conditioned closed form)."""
    centres = []
    for lamp in lamps:
        q = lamp.conic_px
        centres.append(np.linalg.solve(q[:2, :2], -q[:2, 2]))
    centres = np.array(centres)
    d = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    i, j = np.unravel_index(np.argmax(d), d.shape)
    return (int(min(i, j)), int(max(i, j)))


def _data_points(lamp: LampObservation, max_points: int, n_conic_points: int):
    """(points (N, 2) px, source) used in the refinement of one lamp. Edge points are subsampled
    evenly; without edge points, points are sampled on the input conic (source "conic"; the
    covariance then counts them as one edge point per pixel of perimeter)."""
    if lamp.edge_points_px is not None and len(lamp.edge_points_px) >= 5:
        pts = np.asarray(lamp.edge_points_px, dtype=float)
        if len(pts) > max_points:
            pts = pts[np.linspace(0, len(pts) - 1, max_points).astype(int)]
        return pts, "edge_points"
    return sample_conic_points(lamp.conic_px, n_conic_points), "conic"


def _euler_jacobian(R0: np.ndarray) -> np.ndarray:
    """d(pitch, roll, azimuth) / d(rotation vector applied on the world side of R0), 3x3."""
    e0 = euler_from_rotation(R0)
    jac = np.empty((3, 3))
    h = 1e-7
    for k in range(3):
        dv = np.zeros(3)
        dv[k] = h
        e = euler_from_rotation(Rotation.from_rotvec(dv).as_matrix() @ R0)
        jac[:, k] = (np.angle(np.exp(1j * (e - e0)))) / h
    return jac


def solve_pose_default(lamps: list[LampObservation], camera: CameraModel, refine: bool = True,
                       max_points_per_lamp: int = 200, n_conic_points: int = 48,
                       assumed_edge_sigma_px: float = 0.3, distance_tol_rel: float = 0.03,
                       residual_max_px: float = 1.0, focal_unobservable_rel: float = 0.1,
                       ambiguity_angle_rad: float = 1e-3, grid_points: int = 64,
                       secondary_max_rad: float = 0.2) -> PoseResult:
    """Pose from two or more identified lamps (see the module docstring).

    ``assumed_edge_sigma_px``: edge noise assumed for the covariance when only conics are given.
    ``distance_tol_rel``: allowed relative error of solved lamp-pair distances vs the database.
    ``residual_max_px``: allowed RMS Sampson distance of a lamp's points to its projected circle.
    ``focal_unobservable_rel``: relative sigma of f above which f counts as not determined.
    ``ambiguity_angle_rad``: a second focal minimum whose normal angle is below twice the best one
    plus this, with lamp distances that also match the database, makes the result "ambiguous".
    ``grid_points``, ``secondary_max_rad``: focal grid size; grid minima with a larger angle than
    this are not refined unless they are the best.
    """
    t0 = time.perf_counter()
    timing = {}
    lamps = usable_lamps(lamps)
    if len(lamps) < 2:
        return failed_result(STATUS_TOO_FEW_LAMPS, "default", "need two or more lamps", t0)
    try:
        ia, ib = _select_pair(lamps)
    except np.linalg.LinAlgError:
        return failed_result(STATUS_NO_SOLUTION, "default", "a conic is degenerate", t0)
    search = _FocalSearch(lamps[ia], lamps[ib], camera)

    # 1. Focal length.
    ambiguous = False
    if camera.focal_px is not None:
        f_hat = float(camera.focal_px)
        pairing = int(np.argmin(search.angles(f_hat)[0]))
        angle = float(search.angles(f_hat)[0, pairing])
    else:
        # A decade around the prior (or the image width): fields of view from about 150 to 20 deg
        # without a prior; a rough prior only centres the range, it must not exclude the truth.
        f_ref = camera.focal_px_prior if camera.focal_px_prior else 2.0 * max(camera.cx, camera.cy) + 1.0
        lo, hi = 0.3, 3.0
        grid = f_ref * np.geomspace(lo, hi, grid_points)
        with np.errstate(invalid="ignore"):
            ang = search.angles(grid)
        ang = np.where(np.isfinite(ang), ang, np.inf)
        best = ang.min(axis=1)
        minima = _local_minima(best)
        minima = minima[np.argsort(best[minima])][:3]
        if len(minima) == 0 or not np.isfinite(best[minima[0]]):
            return failed_result(STATUS_NO_SOLUTION, "default", "no focal length makes the normals agree", t0)
        step = np.log(hi / lo) / (grid_points - 1)
        log_lo, log_hi = np.log(grid[0]), np.log(grid[-1])
        found = []
        # Secondary minima are refined only if they could be a second solution: interior and
        # within a few grid steps' worth of angle of agreeing (steep cases change ~2 deg/step).
        minima = [m for k, m in enumerate(minima)
                  if k == 0 or (0 < m < grid_points - 1 and best[m] < secondary_max_rad)]
        for m in minima:
            first = (best[m - 1] ** 2, best[m] ** 2, best[m + 1] ** 2) if 0 < m < grid_points - 1 else None
            logf = search.minimise(np.log(grid[m]), step, log_lo, log_hi, first)
            a_m = search.angles(np.exp(logf))[0]
            found.append((float(a_m.min()), float(np.exp(logf)), int(np.argmin(a_m))))
        found.sort()
        # Two coplanar circles can have a second exact focal solution. Among the minima where
        # the normals agree, the database distances choose; two that both pass are ambiguous.
        # A minimum pinned at the end of the search range is not a solution, only a slope.
        interior = [m for m in found if log_lo + 1e-6 < np.log(m[1]) < log_hi - 1e-6] or found
        plausible = [m for m in interior if m[0] < 2 * interior[0][0] + ambiguity_angle_rad]
        consistent = [m for m in plausible
                      if _distances_consistent(lamps, camera, m[1], ia, ib, m[2], distance_tol_rel)]
        angle, f_hat, pairing = consistent[0] if consistent else interior[0]
        ambiguous = any(abs(np.log(m[1] / f_hat)) > 0.02 for m in consistent)
    timing["search"] = time.perf_counter() - t0

    # 2. Closed form at f_hat: centres of all lamps, the normal shared by the pair.
    R, position, centres = _closed_form_pose(lamps, camera, f_hat, ia, ib, pairing)
    centres_w = np.array([l.center_world_m for l in lamps], dtype=float)

    # 3. Database check on the closed-form lamp geometry.
    dist_err = _max_distance_error(centres, centres_w)
    dist_bad = _distance_mismatch(centres, centres_w, distance_tol_rel)

    result = PoseResult(status=STATUS_OK, solver="default", position_m=position, R_world_from_camera=R,
                        euler=euler_from_rotation(R), focal_px=f_hat,
                        focal_source=FOCAL_KNOWN if camera.focal_px is not None else FOCAL_ESTIMATED,
                        lamp_distance_error_m=dist_err, normal_angle_rad=angle,
                        lamps_used=tuple(l.lamp_id for l in lamps))
    # 4. Joint refinement.
    t1 = time.perf_counter()
    if refine:
        _refine(result, lamps, camera, (ia, ib), max_points_per_lamp, n_conic_points,
                assumed_edge_sigma_px, focal_unobservable_rel)
    else:
        result.lamp_residuals = _lamp_residuals(lamps, camera, result, max_points_per_lamp, n_conic_points)
    timing["refine"] = time.perf_counter() - t1

    # 5. Status, most severe first.
    if dist_bad:
        result.status = STATUS_LAMP_DISTANCE_MISMATCH
        result.message = f"lamp-pair distance off by {dist_err:.3f} m vs database"
    elif any(r.rms_px > residual_max_px for r in result.lamp_residuals):
        worst = max(result.lamp_residuals, key=lambda r: r.rms_px)
        result.status = STATUS_RESIDUAL_TOO_HIGH
        result.message = f"lamp {worst.lamp_id}: RMS residual {worst.rms_px:.2f} px"
    elif ambiguous and result.focal_source == FOCAL_ESTIMATED:
        # (A second focal minimum only matters when the data choose f.)
        result.status = STATUS_AMBIGUOUS
        result.message = "a second focal length explains the ellipses as well"
    elif result.focal_source == FOCAL_UNOBSERVABLE:
        result.status = STATUS_FOCAL_UNOBSERVABLE
        result.message = "focal length not observable (near fronto-parallel); give focal_px or a prior"
    timing["total"] = time.perf_counter() - t0
    result.timing_s = timing
    return result


def _closed_form(lamps, camera, f, ia, ib, pairing):
    """Camera-frame normals (n, 3) and centres (n, 3) of all lamps at focal length f: the pair uses
    ``pairing``; every other lamp the candidate whose normal is closest to the pair's."""
    normals_all, centres_all = circle_candidates(np.array([l.conic_px for l in lamps], dtype=float), f,
                                                 camera.cx, camera.cy, [l.radius_m for l in lamps],
                                                 camera.fy_over_fx)
    cands = [(normals_all[k], centres_all[k]) for k in range(len(lamps))]
    i, j = _PAIRINGS[pairing]
    n_pair = cands[ia][0][0, i] + cands[ib][0][0, j]
    n_pair /= np.linalg.norm(n_pair)
    normals, centres = [], []
    for k, (ns, cs) in enumerate(cands):
        pick = i if k == ia else j if k == ib else int(np.argmax(ns[0] @ n_pair))
        normals.append(ns[0, pick])
        centres.append(cs[0, pick])
    return np.array(normals), np.array(centres)


def _closed_form_pose(lamps, camera, f, ia, ib, pairing=None):
    """(R_world_from_camera, position_m (world), lamp centres (n, 3, camera frame)) from the closed
    form at focal length f; ``pairing`` None picks the best-agreeing candidate normals."""
    if pairing is None:
        pairing = int(np.argmin(_FocalSearch(lamps[ia], lamps[ib], camera).angles(f)[0]))
    normals, centres = _closed_form(lamps, camera, f, ia, ib, pairing)
    normal_c = normals.mean(axis=0)
    normal_c /= np.linalg.norm(normal_c)
    centres_w = np.array([l.center_world_m for l in lamps], dtype=float)
    baseline = np.linalg.norm(centres_w[ib] - centres_w[ia])
    R = _kabsch_world_from_camera(centres, centres_w, normal_c, normal_weight=baseline ** 2)
    position = (centres_w - centres @ R.T).mean(axis=0)
    return R, position, centres


def _pair_distances(centres):
    """Distances of all lamp pairs i < j, (n (n - 1) / 2,)."""
    n = len(centres)
    return np.array([np.sqrt(np.sum((centres[i] - centres[j]) ** 2)) for i in range(n) for j in range(i + 1, n)])


def _max_distance_error(centres_c, centres_w) -> float:
    return float(np.max(np.abs(_pair_distances(centres_c) - _pair_distances(centres_w))))


def _distance_mismatch(centres_c, centres_w, tol_rel) -> bool:
    dc, dw = _pair_distances(centres_c), _pair_distances(centres_w)
    return bool(np.any(np.abs(dc - dw) > tol_rel * dw))


def _distances_consistent(lamps, camera, f, ia, ib, pairing, tol_rel) -> bool:
    _, centres = _closed_form(lamps, camera, f, ia, ib, pairing)
    return not _distance_mismatch(centres, np.array([l.center_world_m for l in lamps], float), tol_rel)


def _lamp_residuals(lamps, camera, result, max_points, n_conic_points) -> list[LampResidual]:
    """Per-lamp Sampson residuals (px) of the lamp's points for the pose in ``result``."""
    data = [_data_points(l, max_points, n_conic_points) for l in lamps]
    model = PoseModel([l.center_world_m for l in lamps], [l.radius_m for l in lamps], [p for p, _ in data],
                      camera.cx, camera.cy, camera.fy_over_fx, result.R_world_from_camera)
    x = np.r_[result.position_m, np.zeros(3), np.log(result.focal_px)]
    pieces = model.split(model.residuals(x[None])[0])
    return [LampResidual(l.lamp_id, float(np.sqrt(np.mean(d * d))), float(np.abs(d).max()), len(d), src)
            for l, d, (_, src) in zip(lamps, pieces, data)]


def _refine(result: PoseResult, lamps, camera: CameraModel, pair, max_points, n_conic_points,
            assumed_sigma, unobservable_rel) -> None:
    """Joint least squares, covariance and focal-source policy; updates ``result`` in place."""
    data = [_data_points(l, max_points, n_conic_points) for l in lamps]
    points = [p for p, _ in data]
    sources = [s for _, s in data]
    n_meas = sum(len(p) for p in points)
    conic_only = all(s == "conic" for s in sources)
    # Conic-sampled points stand for the whole perimeter (one point per pixel) in the covariance.
    weight = n_meas / sum(ellipse_perimeter_px(l.conic_px) for l in lamps) if conic_only else 1.0
    known = camera.focal_px is not None
    model = PoseModel([l.center_world_m for l in lamps], [l.radius_m for l in lamps], points,
                      camera.cx, camera.cy, camera.fy_over_fx, result.R_world_from_camera)
    x0 = np.r_[result.position_m, np.zeros(3), np.log(result.focal_px)]
    free = np.array([True] * 6 + [not known])
    sol = refine_lsq(model, x0, free)
    n_par = int(free.sum())
    ssr = float(np.sum(np.concatenate(sol.lamp_residuals) ** 2))
    s2 = ssr / max(n_meas - n_par, 1)
    if conic_only:
        s2 = max(s2, assumed_sigma ** 2)        # exact conics carry no noise estimate
    cov = covariance(sol.jac, s2) * weight
    focal_source = FOCAL_KNOWN if known else FOCAL_ESTIMATED

    if not known:
        sigma_logf = float(np.sqrt(cov[6, 6]))
        prior = camera.focal_px_prior
        if prior and sigma_logf > camera.focal_prior_sigma_rel:
            # The data fix f worse than the prior does: MAP with the prior on log f, restarted
            # from the closed form at the prior so a wandering f (the degenerate direction:
            # f and height trade off) does not leak into the rest of the pose.
            R_p, pos_p, _ = _closed_form_pose(lamps, camera, prior, *pair)
            rotvec = Rotation.from_matrix(R_p @ result.R_world_from_camera.T).as_rotvec()
            x0p = np.r_[pos_p, rotvec, np.log(prior)]
            # Data residuals are in px with variance s2 * weight (per effective point), the prior
            # in units of its sigma: scale the prior so that both enter as whitened residuals.
            data_sigma = np.sqrt(s2 * weight)
            sol = refine_lsq(model, x0p, free, np.log(prior), camera.focal_prior_sigma_rel / data_sigma)
            prior_row = np.zeros((1, 7))
            prior_row[0, 6] = 1.0 / camera.focal_prior_sigma_rel
            cov = covariance(np.vstack([sol.jac / data_sigma, prior_row]), 1.0)
            focal_source = FOCAL_PRIOR
        elif sigma_logf > unobservable_rel:
            # Nothing fixes f: hold it at the search value so that it cannot wander along the
            # degenerate direction and drag the horizontal position with it. The covariance stays
            # that of the free fit, which is the honest uncertainty (huge in f and height).
            sol = refine_lsq(model, x0, np.array([True] * 6 + [False]))
            focal_source = FOCAL_UNOBSERVABLE

    x = sol.x
    R = model.rotations(x[None])[0]
    f = float(camera.focal_px) if known else float(np.exp(x[6]))
    result.position_m, result.R_world_from_camera, result.focal_px = x[:3].copy(), R, f
    result.euler = euler_from_rotation(R)
    result.focal_source = focal_source
    # Covariance of (position, euler, focal_px) from that of the free parameters.
    t = np.zeros((7, 7))
    t[:3, :3] = np.eye(3)
    t[3:6, 3:6] = _euler_jacobian(R)
    t[6, 6] = f
    t = t[:, free]
    full = t @ cov @ t.T
    result.covariance = full
    result.position_sigma_m = np.sqrt(np.diag(full)[:3])
    result.euler_sigma_rad = np.sqrt(np.diag(full)[3:6])
    result.focal_sigma_px = float(np.sqrt(full[6, 6]))
    result.lamp_residuals = [
        LampResidual(l.lamp_id, float(np.sqrt(np.mean(r * r))), float(np.abs(r).max()), len(r), s)
        for l, r, s in zip(lamps, sol.lamp_residuals, sources)]
