"""The default pose solver: closed form per lamp, deterministic focal search, joint least squares.

Steps (frames: docs/conventions.md):

1. Focal search (skipped if the focal length is known). For the two lamps farthest apart in the
   image, each conic gives two candidate normals at any f (receiver.pose.candidates); coplanar lamps
   share one normal, so f minimises the angle between the best-matching candidate normals. A log
   grid over a decade (32 points, 7.7 % apart) brackets the minima; Newton's method on the
   squared chord between the two normals (the chord vector is smooth in log f, so a five-point
   stencil gives its derivatives) refines them in one or two evaluations. The squared chord is
   quadratic at the minimum; the paper's (N1.N2 - 1)^2 is quartic and flat there.
   Deterministic: no annealing.
2. Closed-form pose: the lamp centres in the camera frame and the shared normal are aligned with
   the database centres and world -z (weighted Kabsch), giving R_world_from_camera and position_m
   (only with refine=False: the fit of step 4 makes its own alignment).
3. Database check: every solved lamp-pair distance against the database (a wrong ID or a moved
   lamp changes it) -> "lamp_distance_mismatch". The tolerance is the modelled uncertainty of the
   difference: survey error of both lamps, the closed form's distance change with f times the f
   uncertainty that the lamps' tilt priors leave (their root-sum-square over the slope of the
   normal angle in log f), and a small image-measurement term (``distance_sigma_rel``); the
   test is two-sided normal at ``false_alarm``. Each lamp's survey and tilt sigmas are its own
   where the lamp database has them (InstallationPrior.for_lamp).
4. Joint MAP over (position, rotation, log f) and, per lamp, its installation offsets (centre 3,
   tilt 2; Gaussian priors from ``installation``, receiver.pose.InstallationPrior) given the edge
   points of all lamps (points sampled on the input conic when no edge points are given). Each
   lamp's points are summarised by their best-fit ellipse and its covariance
   (pose.refine.summarise_edge_points), and the offsets are marginalised in closed form
   (receiver.pose.marginal): each lamp's closed-form centre and normal at f, put in the world by
   the pose, minus the database, weighted by the installation's covariance plus the ellipse's
   noise carried through the closed form. The same minimum and covariance as the joint MAP over
   all 7 + 5 m parameters to second order, on 7. With f estimated, f is found on the profile
   cost (fixed-f fits, each started at the weighted alignment of the closed form's lamps at its
   f, where it is already converged; Newton then secant steps in log f), because the pose moves
   with f far from linearly. The edge noise sigma comes from each lamp's points against its own
   ellipse (independent of the pose); the covariance is (J^T J)^-1 of the whitened system. When
   the data do not fix f (near fronto-parallel: the image is then a scaled copy of the ceiling),
   the covariance says so; f then comes from CameraModel.focal_px_prior as a MAP prior term
   (focal_source "prior"), or, with nothing given, the result says "focal_unobservable"
   (horizontal position is still well determined).
5. Per-lamp normalised innovation (LampResidual.nis: the lamp's offset from the database in units
   of its covariance, i.e. its share of the MAP cost) against the chi-square (5 dof) quantile at
   ``false_alarm`` -> "residual_too_high". Two coplanar circles can admit a second focal solution; the database
   distances pick between minima, and two that both pass -> "ambiguous".
"""
from __future__ import annotations

import dataclasses
import functools
import time

import numpy as np
from scipy.special import chdtri, ndtri

from receiver.geometry.attitude import euler_from_rotation
from receiver.geometry.conic import sampson_distance
from receiver.pose.types import (FOCAL_ESTIMATED, FOCAL_KNOWN, FOCAL_PRIOR, FOCAL_UNOBSERVABLE, STATUS_AMBIGUOUS,
                                 STATUS_FOCAL_UNOBSERVABLE, STATUS_LAMP_DISTANCE_MISMATCH, STATUS_NO_SOLUTION,
                                 STATUS_OK, STATUS_RESIDUAL_TOO_HIGH, STATUS_TOO_FEW_LAMPS, CameraModel,
                                 InstallationPrior, LampObservation, LampResidual, PoseResult, failed_result, usable_lamps)
from receiver.pose.candidates import circle_candidates, normal_angle
from receiver.pose.marginal import LampAlignment, weighted_alignment
from receiver.pose.refine import (N_LAMP, PoseModel, conics_from_coordinates, covariance, last_sigma,
                                  rotvec_from_matrix, summarise_edge_points)
from receiver.pose.projection import ellipse_perimeter_px, sample_conic_points

# Relative sigma of f, marginalised over the installation, above which f is not an estimate
# at all (the images' own limit is ``focal_unobservable_rel``): with lamps tilted by a fraction
# of a degree a camera within ~5 deg of level leaves f free by tens of percent.
_UNOBSERVABLE_MARGINAL = 0.4

# Step in log f of the distance test's derivatives (_Checks).
_DISTANCE_STEP = 1e-3
# Step in log f of the focal polish's five-point stencil (ClosedForm.minimise).
_CHORD_STEP = 1e-3
_STENCIL = np.array([-2.0, -1.0, 0.0, 1.0, 2.0])

# Pairings of candidate normals: (candidate of lamp a, candidate of lamp b).
_PAIRINGS = ((0, 0), (0, 1), (1, 0), (1, 1))


def _pair_angles(normals_a, normals_b) -> np.ndarray:
    """Angles (n, 4) between the candidate normals (n, 2, 3) of two lamps per focal length, in
    the order of _PAIRINGS."""
    return normal_angle(normals_a[:, :, None, :], normals_b[:, None, :, :]).reshape(-1, 4)


class ClosedForm:
    """The closed form of one frame's lamps at any focal length (camera frame), cached per f
    (the focal search, the database checks and the profile fit ask for the same f repeatedly).
    ``pair``: the indices of the two lamps whose normals fix f."""

    def __init__(self, lamps: list[LampObservation], camera: CameraModel, pair: tuple[int, int]):
        self.lamps, self.cam, self.pair = lamps, camera, pair
        self.conics = np.array([l.conic_px for l in lamps], dtype=float)
        self.radii = np.array([l.radius_m for l in lamps], dtype=float)
        self.centres_w = np.array([l.center_world_m for l in lamps], dtype=float)
        self.distances_w = _pair_distances(self.centres_w)          # the database's, of every lamp pair
        self._candidates, self._poses, self._lamps, self._distances = {}, {}, {}, {}

    def pair_normals(self, f) -> np.ndarray:
        """Both candidate normals (2 lamps, n, 2, 3) of the pair at focal lengths f (n,)
        (vectorised, not cached: for the grid and the polish; _pair_angles gives their angles)."""
        c, pair = self.cam, list(self.pair)
        return circle_candidates(self.conics[pair], f, c.cx, c.cy, self.radii[pair], c.fy_over_fx,
                                 normals_only=True)[0]

    @staticmethod
    def _key(f) -> float:
        """Cache key of a focal length: to a micro-pixel, so that exp(log(f)) finds f again."""
        return round(float(f), 6)

    def prepare(self, fs) -> None:
        """Compute the candidates at several focal lengths in one vectorised pass."""
        keys = {self._key(f): float(f) for f in fs}
        missing = {k: f for k, f in keys.items() if k not in self._candidates}
        if missing:
            c = self.cam
            normals, centres = circle_candidates(self.conics, np.array(list(missing.values())), c.cx, c.cy,
                                                 self.radii, c.fy_over_fx)
            for k, key in enumerate(missing):
                self._candidates[key] = (normals[:, k], centres[:, k])

    def candidates(self, f: float):
        """Every lamp's two candidate (normals (m, 2, 3), centres (m, 2, 3)) at focal length f."""
        key = self._key(f)
        if key not in self._candidates:
            self.prepare([f])
        return self._candidates[key]

    def angles(self, f: float) -> np.ndarray:
        """Angles (4,) between the pair's candidate normals at one focal length f."""
        normals, _ = self.candidates(f)
        ia, ib = self.pair
        return _pair_angles(normals[ia][None], normals[ib][None])[0]

    def lamps_at(self, f, pairing: int):
        """Camera-frame normals (m, 3) and centres (m, 3) of all lamps at focal length f: the
        pair uses ``pairing``; every other lamp the candidate whose normal is closest to the
        pair's. ``f`` a sequence: (len(f), m, 3) each, in one pass.  One f's are cached (the
        checks and the fit ask for them again): not to be modified."""
        if not np.ndim(f):
            key = (self._key(f), pairing)
            if key not in self._lamps:
                self._lamps[key] = self._pick(*self.candidates(f), pairing)
            return self._lamps[key]
        cands = [self.candidates(x) for x in f]
        return self._pick(np.array([c[0] for c in cands]), np.array([c[1] for c in cands]), pairing)

    def distances(self, f: float, pairing: int) -> np.ndarray:
        """Distances of all lamp pairs (as _pair_distances, m) of lamps_at(f, pairing), cached
        (the database check and the result's distance error ask for them)."""
        key = (self._key(f), pairing)
        if key not in self._distances:
            self._distances[key] = _pair_distances(self.lamps_at(f, pairing)[1])
        return self._distances[key]

    def _pick(self, normals_all, centres_all, pairing: int):
        """lamps_at from both candidates (..., m, 2, 3) of every lamp."""
        ia, ib = self.pair
        i, j = _PAIRINGS[pairing]
        n_pair = normals_all[..., ia, i, :] + normals_all[..., ib, j, :]                 # (..., 3)
        second = np.sum((normals_all[..., 1, :] - normals_all[..., 0, :]) * n_pair[..., None, :], axis=-1) > 0
        second[..., ia], second[..., ib] = i == 1, j == 1
        pick = second[..., None]
        normals = np.where(pick, normals_all[..., 1, :], normals_all[..., 0, :])
        centres = np.where(pick, centres_all[..., 1, :], centres_all[..., 0, :])
        return normals, centres

    def pose(self, f: float, pairing: int | None = None):
        """(R_world_from_camera, position_m (world), lamp centres (m, 3, camera frame)) at focal
        length f; ``pairing`` None picks the best-agreeing candidate normals."""
        if pairing is None:
            pairing = int(np.argmin(self.angles(f)))
        key = (self._key(f), pairing)
        if key not in self._poses:
            normals, centres = self.lamps_at(f, pairing)
            ia, ib = self.pair
            m = len(centres)
            # Centres alike; the shared normal weighted like their spread (the pair's baseline
            # squared), so that neither dominates the rotation.
            baseline = np.linalg.norm(self.centres_w[ib] - self.centres_w[ia])
            R, position = weighted_alignment(centres, normals, self.centres_w, np.ones(m), np.full(m, baseline ** 2 / m))
            self._poses[key] = (R, position, centres)
        return self._poses[key]

    def minimise(self, logf: float, step: float, logf_lo: float, logf_hi: float, tol: float = 1e-8,
                 grid_normals=None) -> float:
        """Newton's method on s = |n_a - n_b|^2 / 2, the squared chord between the pair's
        best-agreeing candidate normals (the same minimum as the angle's), in log f from a grid
        minimum ``logf`` with grid spacing ``step``; stays in [logf_lo, logf_hi]. The chord
        vector is smooth in log f, so a five-point stencil gives the first three derivatives of
        s well enough: each step is Newton's, and it is the last when Newton's own error
        estimate (s3 / 2 s2) dx^2 is below a tenth of ``tol`` (log f). ``grid_normals``: the
        pair's normals (2, k, 2, 3) at the grid points around ``logf`` (k = 2-5, ``logf`` the
        middle or an end one, see _grid_start): the start is the minimum of the chord's
        polynomial through them, close enough for one evaluation. Steps are clipped to
        ``step``; where s2 is not positive the step goes downhill by ``step``."""
        x = logf
        if grid_normals is not None:
            x = min(max(x + step * _grid_start(*grid_normals), logf_lo), logf_hi)
        h = _CHORD_STEP
        for _ in range(30):
            r = _chords(self.pair_normals(np.exp(x + h * _STENCIL)), 2)
            r0 = r[2]
            d1 = (r[0] - 8.0 * r[1] + 8.0 * r[3] - r[4]) / (12.0 * h)
            d2 = (-r[0] + 16.0 * r[1] - 30.0 * r0 + 16.0 * r[3] - r[4]) / (12.0 * h * h)
            d3 = (-r[0] + 2.0 * r[1] - 2.0 * r[3] + r[4]) / (2.0 * h ** 3)
            s1, s2, s3 = float(r0 @ d1), float(d1 @ d1 + r0 @ d2), float(3.0 * d1 @ d2 + r0 @ d3)
            if not np.isfinite(s1) or not np.isfinite(s2):
                break
            dx = -step if s1 > 0 else step                   # not convex here: walk downhill
            if s2 > 0:
                dx = min(max(-s1 / s2, -step), step)
            x_new = min(max(x + dx, logf_lo), logf_hi)
            last = s2 > 0 and abs(s3 / (2.0 * s2)) * dx * dx < 0.1 * tol
            if abs(dx) < tol or x_new == x or last:
                # (x_new == x: at an end of the range with the minimum beyond it.)
                x = x_new
                break
            x = x_new
        return x


def _chords(normals: np.ndarray, centre: int) -> np.ndarray:
    """Differences n_a - n_b (k, 3) of the pair's candidate normals (2, k, 2, 3) at k focal
    lengths: at index ``centre`` the pairing with the smallest angle, elsewhere each lamp's
    candidate that continues it (the labels can swap between f)."""
    i, j = _PAIRINGS[int(np.argmin(_pair_angles(normals[0, centre:centre + 1], normals[1, centre:centre + 1])[0]))]
    ref = np.stack([normals[0, centre, i], normals[1, centre, j]])                # (2, 3)
    second = np.sum((normals[:, :, 1] - normals[:, :, 0]) * ref[:, None], axis=-1) > 0
    chosen = np.where(second[..., None], normals[:, :, 1], normals[:, :, 0])       # (2, k, 3)
    return chosen[0] - chosen[1]


def _grid_start(normals: np.ndarray, centre: int) -> float:
    """Offset (in grid steps from grid point ``centre``) of the minimum of |r(t)|^2, r the
    polynomial through the pair's chords at the k grid points of ``normals`` (2, k, 2, 3),
    searched within one step of ``centre`` (the grid minimum is there) to 0.01 step."""
    fine, interpolate = _chord_interpolation(normals.shape[1], centre)
    p = interpolate @ _chords(normals, centre)
    return float(fine[int(np.argmin(np.sum(p * p, axis=1)))])


@functools.lru_cache(maxsize=16)
def _chord_interpolation(k: int, centre: int):
    """(t (n,), M (n, k)): M @ values at t = 0 - centre, ..., k - 1 - centre gives their
    interpolating polynomial at t, t within one step of ``centre`` and inside the points."""
    t = np.arange(k, dtype=float) - centre
    fine = np.linspace(-1.0, 1.0, 201)
    fine = fine[(fine >= t[0]) & (fine <= t[-1])]
    interpolate = np.vander(fine, k, increasing=True) @ np.linalg.inv(np.vander(t, increasing=True))
    fine.flags.writeable = interpolate.flags.writeable = False
    return fine, interpolate


@functools.lru_cache(maxsize=8)
def _unit_grid(lo: float, hi: float, n: int) -> np.ndarray:
    """The focal grid's relative values, computed once (geomspace costs tens of microseconds)."""
    grid = np.geomspace(lo, hi, n)
    grid.flags.writeable = False
    return grid


def _local_minima(values: np.ndarray) -> np.ndarray:
    """Indices of the interior and end local minima of a 1-D array."""
    v = np.concatenate([[np.inf], values, [np.inf]])
    return np.flatnonzero((v[1:-1] <= v[:-2]) & (v[1:-1] < v[2:]))


def select_pair(lamps: list[LampObservation]) -> tuple[int, int]:
    """Indices of the two lamps farthest apart in the image (best-conditioned closed form)."""
    if len(lamps) == 2:
        return (0, 1)
    centres = []
    for lamp in lamps:
        q = lamp.conic_px
        centres.append(np.linalg.solve(q[:2, :2], -q[:2, 2]))
    centres = np.array(centres)
    d = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    i, j = np.unravel_index(np.argmax(d), d.shape)
    return (int(min(i, j)), int(max(i, j)))


def lamp_data_points(lamp: LampObservation, max_points: int, n_conic_points: int):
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
    """d(pitch, roll, azimuth) / d(rotation vector applied on the world side of R0), 3x3.

    Turning R0 by a small w on the world side turns r = R0^T (receiver.geometry.attitude's
    R_camera_from_world) into r (I - [w]x), so d r[row] / d w_i = -r[row] [e_i]x = e_i x r[row]
    (row vectors); the angles' derivatives follow from their formulas (pitch = atan2(r21, r22),
    roll = -asin(r20), azimuth = atan2(r10, r00)). Scalar arithmetic: cheaper than numpy's
    calls for 3x3."""
    r = R0.T.tolist()
    e = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))

    def dr(row, i):                       # e_i x r[row]
        a, b = e[i], r[row]
        return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])

    p_den = r[2][1] ** 2 + r[2][2] ** 2
    roll_den = max(1.0 - r[2][0] ** 2, 1e-300) ** 0.5
    a_den = r[0][0] ** 2 + r[1][0] ** 2
    out = np.empty((3, 3))
    for i in range(3):
        d0, d1, d2 = dr(0, i), dr(1, i), dr(2, i)
        out[0, i] = (r[2][2] * d2[1] - r[2][1] * d2[2]) / p_den
        out[1, i] = -d2[0] / roll_den
        out[2, i] = (r[0][0] * d1[0] - r[1][0] * d0[0]) / a_den
    return out


def solve_pose_default(lamps: list[LampObservation], camera: CameraModel, refine: bool = True,
                       max_points_per_lamp: int = 200, n_conic_points: int = 48,
                       assumed_edge_sigma_px: float = 0.3,
                       installation: InstallationPrior | None = None, false_alarm: float = 1e-4,
                       distance_sigma_rel: float = 0.005, focal_unobservable_rel: float = 0.1,
                       ambiguity_angle_rad: float = 1e-3, grid_points: int = 32,
                       secondary_max_rad: float = 0.2, lamp_priors: dict | None = None) -> PoseResult:
    """Pose from two or more identified lamps (see the module docstring).

    ``assumed_edge_sigma_px``: edge noise assumed for the covariance when only conics are given.
    ``installation``: prior on the lamps' survey error and tilt (None: InstallationPrior()).
    ``false_alarm``: probability that one check (one lamp pair's distance, one lamp's residual
    test) rejects a frame whose lamps are as the installation prior says.
    ``distance_sigma_rel``: 1-sigma relative error of a closed-form lamp-pair distance from the
    image measurement alone (ellipse fit, residual distortion).
    ``focal_unobservable_rel``: relative sigma of f from the images alone (installation as in the
    database) above which f counts as not determined; f also counts as not determined when the
    pair's normals never agree in the search range, or when its sigma marginalised over the
    installation exceeds _UNOBSERVABLE_MARGINAL.
    ``refine=False``: closed form only; the per-lamp innovation test (it needs the fit) is skipped.
    ``ambiguity_angle_rad``: a second focal minimum whose normal angle is below twice the best one
    plus this, with lamp distances that also match the database, makes the result "ambiguous".
    ``grid_points``, ``secondary_max_rad``: focal grid size; grid minima with a larger angle than
    this are not refined unless they are the best.
    ``lamp_priors``: lamp ID -> (mean (5,), sigma (5,)) of that lamp's installation offsets
    (dc (3, m, world), t (2, rad), as in receiver.pose.refine), e.g. what a stream has learned of
    each lamp; it replaces the installation prior's zero mean and sigmas in the joint fit (step 4)
    and in the lamp's innovation (step 5). Lamps not in it, and the database check (step 3),
    keep ``installation``'s.
    """
    t0 = time.perf_counter()
    timing = {}
    installation = InstallationPrior() if installation is None else installation
    checks = _Checks(installation, false_alarm, distance_sigma_rel, camera.focal_px is not None)
    lamps = usable_lamps(lamps)
    if len(lamps) < 2:
        return failed_result(STATUS_TOO_FEW_LAMPS, "default", "need two or more lamps", t0)
    try:
        ia, ib = select_pair(lamps)
    except np.linalg.LinAlgError:
        return failed_result(STATUS_NO_SOLUTION, "default", "a conic is degenerate", t0)
    closed = ClosedForm(lamps, camera, (ia, ib))

    # 1. Focal length.
    ambiguous = False
    pinned = False
    if camera.focal_px is not None:
        f_hat = float(camera.focal_px)
        angles = closed.angles(f_hat)
        pairing = int(np.argmin(angles))
        angle = float(angles[pairing])
    else:
        # A decade around the prior (or the image width): fields of view from about 150 to 20 deg
        # without a prior; a rough prior only centres the range, it must not exclude the truth.
        f_ref = camera.focal_px_prior if camera.focal_px_prior else 2.0 * max(camera.cx, camera.cy) + 1.0
        lo, hi = 0.3, 3.0
        grid = f_ref * _unit_grid(lo, hi, grid_points)
        with np.errstate(invalid="ignore"):
            grid_normals = closed.pair_normals(grid)
            ang = _pair_angles(grid_normals[0], grid_normals[1])
        ang = np.where(np.isfinite(ang), ang, np.inf)
        best = ang.min(axis=1)
        minima = _local_minima(best)
        minima = minima[np.argsort(best[minima])][:3]
        if len(minima) == 0 or not np.isfinite(best[minima[0]]):
            return failed_result(STATUS_NO_SOLUTION, "default", "no focal length makes the normals agree", t0)
        step = np.log(hi / lo) / (grid_points - 1)
        log_lo, log_hi = np.log(grid[0]), np.log(grid[-1])
        found = []
        # The refinement moves f by far more than 1e-5 (log f); only the closed form alone needs
        # the search to rounding level.
        search_tol = 1e-5 if refine else 1e-8
        # Secondary minima are refined only if they could be a second solution: interior and
        # within a few grid steps' worth of angle of agreeing (steep cases change ~4 deg/step).
        minima = [m for k, m in enumerate(minima)
                  if k == 0 or (0 < m < grid_points - 1 and best[m] < secondary_max_rad)]
        for m in minima:
            near = slice(max(m - 2, 0), min(m + 3, grid_points))
            logf = closed.minimise(np.log(grid[m]), step, log_lo, log_hi, tol=search_tol,
                                   grid_normals=(grid_normals[:, near], m - near.start))
            closed.prepare(np.exp(logf + np.array([0.0, -_DISTANCE_STEP, _DISTANCE_STEP])))   # + the distance test's
            a_m = closed.angles(np.exp(logf))
            found.append((float(a_m.min()), float(np.exp(logf)), int(np.argmin(a_m))))
        found.sort()
        # Two coplanar circles can have a second exact focal solution. Among the minima where
        # the normals agree, the database distances choose; two that both pass are ambiguous.
        # A minimum pinned at the end of the search range is not a solution, only a slope.
        interior = [m for m in found if log_lo + 1e-6 < np.log(m[1]) < log_hi - 1e-6]
        pinned = not interior           # the normals never agree: f is not found by the pair
        interior = interior or found
        plausible = [m for m in interior if m[0] < 2 * interior[0][0] + ambiguity_angle_rad]
        consistent = [m for m in plausible
                      if not checks.distances(closed, m[1], m[2])[0]]
        angle, f_hat, pairing = consistent[0] if consistent else interior[0]
        ambiguous = any(abs(np.log(m[1] / f_hat)) > 0.02 for m in consistent)
    timing["search"] = time.perf_counter() - t0

    # 2. Closed form at f_hat: centres of all lamps, the normal shared by the pair. (The fit
    # starts from its own alignment: with it the closed form's pose is not needed.)
    if refine:
        R, position = np.full((3, 3), np.nan), np.full(3, np.nan)
    else:
        R, position, _ = closed.pose(f_hat, pairing)

    # 3. Database check on the closed-form lamp geometry.
    dist_err = float(np.max(np.abs(closed.distances(f_hat, pairing) - closed.distances_w)))
    dist_bad, dist_z = checks.distances(closed, f_hat, pairing)

    result = PoseResult(status=STATUS_OK, solver="default", position_m=position, R_world_from_camera=R,
                        euler=euler_from_rotation(R), focal_px=f_hat,
                        focal_source=FOCAL_KNOWN if camera.focal_px is not None else FOCAL_ESTIMATED,
                        lamp_distance_error_m=dist_err, normal_angle_rad=angle,
                        lamps_used=tuple(l.lamp_id for l in lamps))
    # 4. Joint refinement.
    t1 = time.perf_counter()
    if refine:
        _refine(result, closed, pairing, max_points_per_lamp, n_conic_points,
                assumed_edge_sigma_px, focal_unobservable_rel, installation, pinned,
                None if camera.focal_px is not None else (log_lo, log_hi), lamp_priors)
    else:
        result.lamp_residuals = _lamp_residuals(lamps, camera, result, max_points_per_lamp, n_conic_points)
    timing["refine"] = time.perf_counter() - t1

    # 5. Status, most severe first.
    if dist_bad:
        result.status = STATUS_LAMP_DISTANCE_MISMATCH
        result.message = (f"lamp-pair distance off by {dist_err:.3f} m vs database "
                          f"({dist_z:.1f} sigma of the modelled uncertainty)")
    elif refine and any(r.nis > checks.nis_max for r in result.lamp_residuals):
        worst = max(result.lamp_residuals, key=lambda r: r.nis)
        result.status = STATUS_RESIDUAL_TOO_HIGH
        result.message = (f"lamp {worst.lamp_id}: normalised innovation {worst.nis:.1f} > {checks.nis_max:.1f} "
                          f"(RMS residual {worst.rms_px:.2f} px)")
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


@functools.lru_cache(maxsize=16)
def _pairs(n: int):
    """Index arrays (i, j) of all lamp pairs i < j."""
    return np.triu_indices(n, 1)


def _pair_distances(centres):
    """Distances of all lamp pairs i < j, (n (n - 1) / 2,); ``centres`` (..., n, 3)."""
    i, j = _pairs(centres.shape[-2])
    d = centres[..., i, :] - centres[..., j, :]
    return np.sqrt(np.sum(d * d, axis=-1))


def _pair_sums(values):
    """values[i] + values[j] for all lamp pairs i < j, in the order of _pair_distances."""
    i, j = _pairs(len(values))
    return values[i] + values[j]


@functools.lru_cache(maxsize=8)
def _check_quantiles(false_alarm: float) -> tuple[float, float]:
    """(two-sided normal quantile per lamp pair, chi-square (5 dof) quantile per lamp) at
    ``false_alarm``."""
    return float(-ndtri(false_alarm / 2.0)), float(chdtri(N_LAMP, false_alarm))


class _Checks:
    """The statistical database checks (module docstring, steps 3 and 5)."""

    def __init__(self, installation: InstallationPrior, false_alarm: float, distance_sigma_rel: float,
                 focal_known: bool):
        self.inst = installation
        self.sigma_rel = distance_sigma_rel
        self.focal_known = focal_known
        self.z_max, self.nis_max = _check_quantiles(false_alarm)
        self._distances = {}

    def distances(self, closed: ClosedForm, f: float, pairing: int):
        """(any lamp-pair distance at f off the database?, largest |error| / sigma)."""
        if (f, pairing) not in self._distances:
            self._distances[f, pairing] = self._distance_test(closed, f, pairing)
        return self._distances[f, pairing]

    def _distance_test(self, closed: ClosedForm, f: float, pairing: int):
        dw = closed.distances_w
        sigma = np.array([self.inst.for_lamp(l) for l in closed.lamps])        # (m, 2): survey, tilt
        var = _pair_sums(sigma[:, 0] ** 2) + (self.sigma_rel * dw) ** 2
        tilt_sigma = np.sqrt(np.sum(sigma[list(closed.pair), 1] ** 2))       # of the pair's difference
        if self.focal_known or tilt_sigma <= 0:
            dc = closed.distances(f, pairing)
        else:
            # f comes from the angle between the pair's normals: near its minimum the squared
            # angle is a^2 + k^2 (log f - x*)^2, so the lamps' tilts move log f by
            # sqrt(sigma_ta^2 + sigma_tb^2) / k, and the closed-form distances move with it.
            h = _DISTANCE_STEP
            fs = f * np.exp(np.array([-h, 0.0, h]))
            closed.prepare(fs)
            normals, centres = closed.lamps_at(fs, pairing)              # (3, m, 3) each
            d_lo, dc, d_hi = _pair_distances(centres)
            ia, ib = closed.pair
            y = normal_angle(normals[:, ia], normals[:, ib]) ** 2
            k = np.sqrt(max(0.5 * (y[0] - 2.0 * y[1] + y[2]) / h ** 2, 1e-12))
            var = var + ((d_hi - d_lo) / (2.0 * h) * tilt_sigma / k) ** 2
        z = np.abs(dc - dw) / np.sqrt(var)
        return bool(np.any(z > self.z_max)), float(np.max(z))


def edge_noise_variance(own_residuals, sources, assumed_sigma) -> float:
    """Edge noise variance (px^2) from each lamp's points against its own best-fit ellipse
    (``own_residuals``, px): 5 parameters per lamp, independent of the pose, so model errors of
    the pose cannot inflate it. Exact conics (points sampled on them) carry no noise estimate:
    assumed_sigma."""
    if all(s == "conic" for s in sources):
        return assumed_sigma ** 2
    ssr, n = 0.0, 0
    for d, src in zip(own_residuals, sources):
        if src == "edge_points":
            ssr += float(d @ d)
            n += len(d) - 5
    # Floor: noise-free synthetic points would make the whitening (and the covariance) degenerate.
    return max(ssr / max(n, 1), 1e-4)


def _lamp_residuals(lamps, camera, result, max_points, n_conic_points) -> list[LampResidual]:
    """Per-lamp Sampson residuals (px) of the lamp's points for the pose in ``result``."""
    data = [lamp_data_points(l, max_points, n_conic_points) for l in lamps]
    model = PoseModel([l.center_world_m for l in lamps], [l.radius_m for l in lamps], [p for p, _ in data],
                      camera.cx, camera.cy, camera.fy_over_fx, result.R_world_from_camera)
    x = np.r_[result.position_m, np.zeros(3), np.log(result.focal_px)]
    pieces = model.split(model.residuals(x[None])[0])
    return [LampResidual(l.lamp_id, float(np.sqrt(np.mean(d * d))), float(np.abs(d).max()), len(d), src)
            for l, d, (_, src) in zip(lamps, pieces, data)]


def _refine(result: PoseResult, closed: ClosedForm, pairing: int, max_points, n_conic_points,
            assumed_sigma, unobservable_rel, installation: InstallationPrior, pinned: bool = False,
            logf_bounds: tuple[float, float] | None = None, lamp_priors: dict | None = None) -> None:
    """Joint MAP fit (installation marginalised: receiver.pose.marginal), covariance, focal-source
    policy and per-lamp innovations; updates ``result`` in place. ``pairing``: the focal
    search's pairing at result.focal_px; ``logf_bounds``: its range (log f); ``lamp_priors``:
    as in solve_pose_default."""
    lamps, camera = closed.lamps, closed.cam
    data = [lamp_data_points(l, max_points, n_conic_points) for l in lamps]
    points = [p for p, _ in data]
    sources = [s for _, s in data]
    conic_only = all(s == "conic" for s in sources)
    # Conic-sampled points stand for the whole perimeter (one point per pixel) in the covariance.
    weight = sum(len(p) for p in points) / sum(ellipse_perimeter_px(l.conic_px) for l in lamps) if conic_only else 1.0
    summaries = [summarise_edge_points(p, l.conic_px) for p, l in zip(points, lamps)]
    s2 = edge_noise_variance([own for _, _, own in summaries], sources, assumed_sigma)
    r_inv = np.linalg.inv(np.array([r for _, r, _ in summaries]))
    ellipse_covs = s2 * weight * (r_inv @ r_inv.swapaxes(1, 2))
    lamp_sigmas = np.array([installation.for_lamp(l) for l in lamps])          # (m, 2)
    if lamp_priors and any(l.lamp_id in lamp_priors for l in lamps):
        fit = _lamp_prior_alignment([g for g, _, _ in summaries], ellipse_covs, closed, lamp_sigmas, lamp_priors)
    else:
        fit = LampAlignment([g for g, _, _ in summaries], ellipse_covs, closed.radii, closed.centres_w, lamp_sigmas,
                            camera.cx, camera.cy, camera.fy_over_fx)
    known = camera.focal_px is not None
    bounds = (-np.inf, np.inf) if logf_bounds is None else logf_bounds

    def fit_from_closed_form(logf, hold_f, pairing=None):
        # The closed form's lamps at f choose each lamp's candidate.
        f = float(np.exp(logf))
        pairing = int(np.argmin(closed.angles(f))) if pairing is None else pairing
        return fit.fit(fit.aligned(logf, reference=closed.lamps_at(f, pairing)[0]), hold_f, bounds)

    focal_source = FOCAL_KNOWN if known else FOCAL_ESTIMATED
    tested = None               # the fit the per-lamp test judges, if not the one reported
    sol = fit_from_closed_form(np.log(result.focal_px), hold_f=True, pairing=pairing)
    if not known:
        # The fit at the search's f gives the covariance that decides how f is to be found.
        # Marginalised over the installation, and what the images alone say (installation as
        # in the database): "unobservable" is a property of the geometry (near fronto-parallel),
        # not of the installation's tolerance, which only widens the reported sigma.
        sigma_logf, sigma_logf_images = last_sigma(np.stack([sol.jac, fit.images_jacobian(sol.state)]))
        prior = camera.focal_px_prior

        def with_prior():
            # MAP with the prior on log f, from the closed form at the prior.
            fit.focal_prior = (float(np.log(prior)), camera.focal_prior_sigma_rel)
            return fit_from_closed_form(float(np.clip(np.log(prior), *bounds)), hold_f=False)

        if prior and (sigma_logf > camera.focal_prior_sigma_rel or pinned):
            # The data fix f worse than the prior does (or the pair's normals found no f at all).
            sol, focal_source = with_prior(), FOCAL_PRIOR
        elif pinned or sigma_logf_images > unobservable_rel or sigma_logf > _UNOBSERVABLE_MARGINAL:
            # Nothing fixes f: keep it at the search value so that it cannot wander along the
            # degenerate direction and drag the horizontal position with it. The covariance is
            # that of f free, which is the honest uncertainty (huge in f and height).
            focal_source = FOCAL_UNOBSERVABLE
        else:
            fitted = fit.fit(sol.state, False, bounds)
            # Near level the cost can keep falling toward the end of the search range (a wider
            # field of view with the camera closer, the lamps' tilts paying for it): the data
            # then do not find f, whatever the first covariance said.
            at_bound = ((fitted.logf - bounds[0] < 1e-9 and fitted.slope_logf > 0)
                        or (bounds[1] - fitted.logf < 1e-9 and fitted.slope_logf < 0))
            # The fit can also slide f far from the search's along the degenerate direction, to
            # where it is not an estimate at all: the marginal test again at the f found (dynamic
            # walk: 46 "ok" fixes had sigma_f / f of 0.7-5 and were 0.1-0.9 m off).
            sigma_fitted = last_sigma(fitted.jac)
            lost = sigma_fitted > _UNOBSERVABLE_MARGINAL
            # And where the images fix f worse than the prior does at the f found, the prior
            # decides, as at the search's f (focal eval: 2815 px "estimated" at 5.01 % against a
            # 5 % prior, 20 cm off; with the prior 2967 px, 8 cm; truth 3068).
            wider = bool(prior) and sigma_fitted > camera.focal_prior_sigma_rel
            if (at_bound or lost or wider) and prior:
                sol, focal_source = with_prior(), FOCAL_PRIOR
            elif at_bound or lost:
                # The pose is reported at the search's f; the lamps are judged at the best f
                # found (holding a wrong f must not look like a moved lamp).
                focal_source, tested = FOCAL_UNOBSERVABLE, fitted
            else:
                sol = fitted
    # Covariance of (position, euler, focal_px): that of (position, rotation vector, log f),
    # marginalised over the installation offsets; f's column only where f was estimated.
    n_free = 6 if known else 7
    cov = covariance(sol.jac[:, :n_free], 1.0)
    R, f = sol.R, float(camera.focal_px) if known else float(np.exp(sol.logf))
    result.position_m, result.R_world_from_camera, result.focal_px = sol.position_m.copy(), R, f
    result.euler = euler_from_rotation(R)
    result.focal_source = focal_source
    t = np.zeros((7, 7))
    t[:3, :3] = np.eye(3)
    t[3:6, 3:6] = _euler_jacobian(R)
    t[6, 6] = f
    t = t[:, :n_free]
    full = t @ cov @ t.T
    result.covariance = full
    result.position_sigma_m = np.sqrt(np.diag(full)[:3])
    result.euler_sigma_rad = np.sqrt(np.diag(full)[3:6])
    result.focal_sigma_px = float(np.sqrt(full[6, 6]))
    # Per-lamp normalised innovation: the lamp's share of the MAP cost beyond its own ellipse
    # (its offset from the database in units of the installation's and the ellipse's sigma).
    tested = sol if tested is None else tested
    conics = conics_from_coordinates(sol.ellipses)
    result.lamp_residuals = []
    for k, (l, p, s) in enumerate(zip(lamps, points, sources)):
        d = sampson_distance(conics[k], p)
        result.lamp_residuals.append(LampResidual(l.lamp_id, float(np.sqrt(d @ d / len(d))), float(np.abs(d).max()),
                                                  len(d), s, nis=float(tested.nis[k])))


class _MeanShiftedAlignment(LampAlignment):
    """A LampAlignment whose lamps' tilts have a prior mean (``tilt_mean`` (m, 2) rad) and whose
    installation covariance is ``prior_cov`` (m, 5, 5): each lamp's innovation is its tilt minus
    the mean (the centre offsets' mean is in ``centres_w``). The residuals' Jacobian does not
    change (the mean is a constant)."""

    def __init__(self, *args, tilt_mean: np.ndarray, prior_cov: np.ndarray):
        super().__init__(*args)
        self.tilt_mean = np.asarray(tilt_mean, float)
        self.prior_cov = np.ascontiguousarray(prior_cov, float)     # (before any state: S is built from it)

    def state(self, R, t, logf):
        st = super().state(R, t, logf)
        m = self.m
        raw = st.raw.copy()
        raw[:, 3:, 0] -= self.tilt_mean
        whiten = st.noise[1]
        we = whiten @ raw[..., :1]
        r = st.r.copy()
        r[:5 * m] = we[..., 0].reshape(-1)
        s_inv_e = (whiten.swapaxes(1, 2) @ we)[..., 0]
        cost = float(r @ r)
        # (normal: None, for _normal() to build again from these residuals)
        return dataclasses.replace(st, cost=cost if np.isfinite(cost) else np.inf, r=r, s_inv_e=s_inv_e, raw=raw,
                                   normal=None)


def _lamp_prior_alignment(ellipses, ellipse_covs, closed: ClosedForm, lamp_sigmas: np.ndarray,
                          lamp_priors: dict) -> LampAlignment:
    """The marginalised fit with the lamps of ``lamp_priors`` (lamp ID -> (mean (5,), sigma (5,)))
    at their prior mean and sigma: the centre offset's mean moves the lamp's database centre,
    the tilt's mean is subtracted from its innovation (_MeanShiftedAlignment)."""
    m = len(closed.lamps)
    centres = closed.centres_w.copy()
    tilt_mean = np.zeros((m, 2))
    sigma = lamp_sigmas[:, [0, 0, 0, 1, 1]].astype(float)
    for k, lamp in enumerate(closed.lamps):
        if lamp.lamp_id in lamp_priors:
            mean, sig = (np.asarray(v, float) for v in lamp_priors[lamp.lamp_id])
            centres[k] += mean[:3]
            tilt_mean[k] = mean[3:]
            sigma[k] = sig
    # The start's alignment weights: a scalar per lamp (the centres' and the tilts' mean sigma).
    start_sigmas = np.column_stack([np.sqrt(np.mean(sigma[:, :3] ** 2, axis=1)),
                                    np.sqrt(np.mean(sigma[:, 3:] ** 2, axis=1))])
    cam = closed.cam
    return _MeanShiftedAlignment(ellipses, ellipse_covs, closed.radii, centres, start_sigmas,
                                 cam.cx, cam.cy, cam.fy_over_fx, tilt_mean=tilt_mean,
                                 prior_cov=sigma[:, :, None] ** 2 * np.eye(5))


def closed_form_start(closed: ClosedForm, R0: np.ndarray, logf: float, base=None) -> np.ndarray:
    """(position_m (world), rotation vector (world side of R0)) (6,) to start a fit at log f from.

    f, height and the lamps' tilts form a long curved valley that the closed form traces, so the
    start is the closed form at f, or ``base`` = (log f, position_m, R_world_from_camera) of a fit
    at another f moved by the closed form's change between the two focal lengths.
    """
    R_f, pos_f, _ = closed.pose(np.exp(logf))
    if base is not None:
        logf_b, pos_fit, R_fit = base
        R_b, pos_b, _ = closed.pose(np.exp(logf_b))
        R_f, pos_f = R_f @ R_b.T @ R_fit, pos_fit + pos_f - pos_b
    return np.r_[pos_f, rotvec_from_matrix(R_f @ R0.T)]
