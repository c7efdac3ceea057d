"""The MAP pose with every lamp's installation offsets marginalised in closed form.

At a fixed focal length f each lamp's ellipse fixes the lamp in the camera frame: its centre
c_k and emitting normal n_k (receiver.pose.candidates), up to the ellipse's noise. Placed by the
pose (R = R_world_from_camera, t = position_m, world frame), the lamp is off the database by

    e_k = (R c_k + t - C_k,  tilt(R n_k)),   tilt(m) = (m_x, m_y) / -m_z,

which are exactly the installation offsets (centre 3, tilt 2; receiver.pose.refine's dc_k and
t_k) that would make the lamp fit. Their prior covariance is P_k = diag(survey^2 (3), tilt^2 (2));
the ellipse's noise Sigma_k (in receiver.pose.refine.ellipse_coordinates) adds E_k Sigma_k E_k^T,
E_k = d e_k / d g_k. Minimising pose.refine's joint MAP cost (edge data + installation priors)
over the offsets leaves, to second order,

    sum_k e_k^T S_k^-1 e_k,   S_k = P_k + E_k Sigma_k E_k^T,

a cost in (t, R, log f) alone: 7 parameters instead of 7 + 5 per lamp, with Jacobians in closed
form except for the closed form's own derivatives in g and log f (finite differences, each set
in one call of the C candidates, receiver.pose.candidates). E is linearised at the first focal length and again only
where f moves by more than _NOISE_LOGF_TOL (E Sigma E^T is a few % of P and scales with depth). Same minimum
and covariance as the full MAP to second order (tests/test_pose_marginal.py compares the two).
e_k^T S_k^-1 e_k is lamp k's normalised innovation.

Each lamp uses, of its two closed-form candidates, the one whose normal the current rotation
turns closest to world -z (the lamps face down; the candidates' labels can swap between focal
lengths, their geometry cannot).
"""
from __future__ import annotations

import ctypes
from dataclasses import dataclass

import numpy as np

from receiver.native import address, load
from receiver.pose.candidates import circle_candidates
from receiver.pose.refine import CONVERGED_CHI2, conics_from_coordinates, converged_chi2, rotvec_matrices

# Difference steps: ellipse coordinates relative to the ellipse's size (px, px^2); log f.
_G_STEP = 1e-6
_LOGF_STEP = 1e-5
_LOGF_SHIFTS = np.array([-_LOGF_STEP, 0.0, _LOGF_STEP])
# The ellipses' noise propagated through the closed form (E Sigma E^T) is re-linearised when
# log f moved farther than this (it is a few % of the installation's and scales with depth).
_NOISE_LOGF_TOL = 0.1


@dataclass
class Alignment:
    """One fit: the pose, its whitened Jacobian, the lamps' innovations."""
    R: np.ndarray                 # R_world_from_camera
    position_m: np.ndarray        # (3,) world frame
    logf: float
    cost: float                   # sum of the lamps' innovations (+ the focal prior's term)
    nis: np.ndarray               # (m,) each lamp's e_k^T S_k^-1 e_k
    jac: np.ndarray               # (5 m (+ 1), 7) whitened Jacobian in (t, w, log f) (+ the prior's row)
    slope_logf: float             # d cost / d log f with the pose re-fitted: 0 at an interior minimum
    ellipses: np.ndarray          # (m, 5) MAP ellipse of each lamp (pose.refine.ellipse_coordinates)
    state: "_State"


@dataclass
class _State:
    R: np.ndarray
    t: np.ndarray
    logf: float
    cost: float
    r: np.ndarray | None = None           # whitened residuals (n,)
    jac: np.ndarray | None = None         # whitened Jacobian (n, 7)
    s_inv_e: np.ndarray | None = None     # (m, 5) S^-1 e
    normal: tuple | None = None           # (J^T J, J^T r, A66^-1 [J^T r, A_f]_pose): _normal()
    raw: np.ndarray | None = None         # (m, 5, 8) the residuals and Jacobian before whitening
    noise: tuple | None = None            # the linearisation of S it was whitened with


class LampAlignment:
    """The marginalised MAP cost of one frame's lamps (module docstring) and its minimisation.

    ``ellipses`` (m, 5) and ``ellipse_covs`` (m, 5, 5): each lamp's best-fit ellipse and its
    covariance (px, px^2); ``radii`` (m,) m; ``centres_w`` (m, 3) database centres (world, m);
    ``lamp_sigmas`` (m, 2): survey (m) and tilt (rad) sigma, 0 for exact; camera intrinsics cx,
    cy, fy_over_fx. ``focal_prior``: (mean of log f, sigma) or None, may be set later.
    """

    def __init__(self, ellipses, ellipse_covs, radii, centres_w, lamp_sigmas, cx, cy, fy_over_fx):
        g = np.asarray(ellipses, float)
        self.m = m = len(g)
        self.ellipses, self.ellipse_covs = g, np.ascontiguousarray(ellipse_covs, float)
        self.radii, self.centres_w = np.asarray(radii, float), np.ascontiguousarray(centres_w, float)
        self.cam = (cx, cy, fy_over_fx)
        self.focal_prior: tuple[float, float] | None = None
        sig = np.asarray(lamp_sigmas, float)
        # Weights of the alignment that starts each fit; a pinned offset (sigma 0) is fixed, its
        # lamp's centre or normal then dominates.
        self._w_centre = 1.0 / np.maximum(sig[:, 0], 1e-9) ** 2
        self._w_normal = 1.0 / np.maximum(sig[:, 1], 1e-9) ** 2
        variances = sig[:, [0, 0, 0, 1, 1]] ** 2
        self.prior_cov = np.ascontiguousarray(variances[:, :, None] * np.eye(5))     # (C reads these)
        # Each ellipse, then +h along each coordinate: (m, 6, 5).
        size = np.sqrt(g[:, 2] + g[:, 4])[:, None]
        self.h = np.ascontiguousarray(_G_STEP * size ** np.array([1.0, 1.0, 2.0, 2.0, 2.0]))
        steps = np.concatenate([np.zeros((m, 1, 5)), self.h[:, :, None] * np.eye(5)], axis=1)
        self._conics = conics_from_coordinates(g[:, None] + steps)            # (m, 6, 3, 3)
        self._noise = None            # (log f, whitening of S, of E Sigma E^T, E (m, 5, 5))
        self._last = None

    def _candidates(self, conics, logfs, radii):
        """Both candidates of each conic at each log f, centre and normal side by side (camera
        frame): (k, len(logfs), 2, 6)."""
        cx, cy, a = self.cam
        n, c = circle_candidates(conics, np.exp(logfs), cx, cy, radii, a)
        return np.concatenate([c, n], axis=-1)

    def _needs_noise(self, logf: float) -> bool:
        return self._noise is None or abs(logf - self._noise[0]) > _NOISE_LOGF_TOL

    def _lamp_candidates(self, logf: float):
        """Both candidates of every lamp at log f - h, log f, log f + h (m, 3, 2, 6), as
        _candidates (the last focal length's kept: a fit asks for it again). Where the noise
        is to be linearised at log f, the perturbed ellipses come in the same pass."""
        if self._last is None or self._last[0] != logf:
            if self._needs_noise(logf):
                cn = self._candidates(self._conics.reshape(-1, 3, 3), logf + _LOGF_SHIFTS, np.repeat(self.radii, 6))
                cn = cn.reshape(self.m, 6, 3, 2, 6)
                self._last = (logf, cn[:, 0], cn[:, :, 1])
            else:
                self._last = (logf, self._candidates(self.ellipse_conics, logf + _LOGF_SHIFTS, self.radii), None)
        return self._last[1]

    @staticmethod
    def _chosen(cn, R=None, reference=None):
        """Of each pair of candidates (m, 2, 6) (_candidates) the one facing down under R, or
        the one whose normal is closer to ``reference`` (m, 3): (m, 6).  The rule state() and
        the noise linearisation apply in C (alignment.c), from the same place."""
        cn = np.ascontiguousarray(cn, dtype=float)
        out = np.empty(cn.shape[:-2] + (6,))
        if reference is None:
            R = np.ascontiguousarray(R, dtype=float)
            _NATIVE.choose(len(cn), address(cn), address(R), None, address(out))
        else:
            reference = np.ascontiguousarray(np.broadcast_to(reference, cn.shape[:-2] + (3,)), dtype=float)
            _NATIVE.choose(len(cn), address(cn), None, address(reference), address(out))
        return out

    def _linearise_noise(self, R, logf):
        """E = d e / d g at (R, log f) (forward differences of the closed form) and the whitening
        matrices (inverse Cholesky factors) of S with and without the installation (in C,
        alignment.c, as state())."""
        self._lamp_candidates(logf)
        cn = self._last[2]
        if cn is None:                # (the base ellipses' candidates came without the others)
            cn = self._candidates(self._conics.reshape(-1, 3, 3), np.array([logf]), np.repeat(self.radii, 6))
        cn = np.ascontiguousarray(cn)
        R = np.ascontiguousarray(R, dtype=float)
        E, whiten = np.empty((self.m, 5, 5)), np.empty((2, self.m, 5, 5))
        if _NATIVE.noise(self.m, address(cn), address(R), address(self.h), address(self.ellipse_covs),
                         address(self.prior_cov), address(E), address(whiten)) != 0:
            raise np.linalg.LinAlgError("a lamp's innovation covariance is not positive definite")
        self._noise = (logf, whiten[0], whiten[1], E)

    def state(self, R, t, logf) -> _State:
        """Cost, whitened residuals and Jacobian in (t, w, log f) (w: rotation vector on the
        world side of R) at a pose and focal length.  In C (alignment.c): each lamp's candidate
        facing down at f (and at f -+ h the one that continues it), e and its Jacobian, whitened;
        in numpy it was forty calls per state."""
        if self._needs_noise(logf):
            self._linearise_noise(R, logf)
        cn = np.ascontiguousarray(self._lamp_candidates(logf))
        R, t = np.ascontiguousarray(R, dtype=float), np.ascontiguousarray(t, dtype=float)
        whiten = self._noise[1]
        raw, we, s_inv_e = np.empty((self.m, 5, 8)), np.empty((self.m, 5, 8)), np.empty((self.m, 5))
        _NATIVE.state(self.m, address(cn), _LOGF_STEP, address(R), address(t), address(self.centres_w),
                      address(whiten), address(raw), address(we), address(s_inv_e))
        r, jac = we[..., 0].reshape(-1), we[..., 1:].reshape(-1, 7)
        if self.focal_prior is not None:
            mean, sigma = self.focal_prior
            prior_row = np.zeros((1, 7))
            prior_row[0, 6] = 1.0 / sigma
            r, jac = np.r_[r, (logf - mean) / sigma], np.vstack([jac, prior_row])
        cost = float(r @ r)
        return _State(R, t, logf, cost if np.isfinite(cost) else np.inf, r, jac, s_inv_e, raw=raw, noise=self._noise)

    def images_jacobian(self, st: _State) -> np.ndarray:
        """Whitened Jacobian (5 m, 7) of a state with the lamps exactly as in the database (S from
        the ellipses' noise alone): what the images alone say."""
        return (st.noise[2] @ st.raw[..., 1:]).reshape(-1, 7)

    @property
    def ellipse_conics(self) -> np.ndarray:
        return self._conics[:, 0]

    def aligned(self, logf, R=None, reference=None) -> _State:
        """The state at log f of the weighted alignment (:func:`weighted_alignment`) of the
        closed form's lamps with the database, each lamp's candidate the one facing down under
        R or the one closest to ``reference`` normals (m, 3, camera frame). At fixed f that is
        nearly the MAP (the ellipses' noise is small against the installation's): a fit from it
        is usually converged already."""
        cn = self._chosen(self._lamp_candidates(logf)[:, 1], R, reference)
        R, t = weighted_alignment(cn[:, :3], cn[:, 3:], self.centres_w, self._w_centre, self._w_normal)
        return self.state(R, t, logf)

    def fit(self, start: _State, hold_f: bool, bounds=(-np.inf, np.inf)) -> Alignment:
        """The MAP from ``start``: at its f if ``hold_f``, else with log f in ``bounds`` (a fit
        whose cost only falls toward a bound ends there: see Alignment.slope_logf)."""
        st = self._fit_pose(start)
        if not hold_f:
            st = self._minimise_f(st, bounds)
        slope, _ = self._profile_derivatives(st)
        # MAP ellipses: each lamp's ellipse moved toward the pose by its share of the innovation.
        ellipses = self.ellipses - (self.ellipse_covs @ (st.noise[3].swapaxes(1, 2) @ st.s_inv_e[..., None]))[..., 0]
        nis = np.sum(st.r[:5 * self.m].reshape(self.m, 5) ** 2, axis=1)
        return Alignment(R=st.R, position_m=st.t, logf=st.logf, cost=st.cost, nis=nis, jac=st.jac,
                         slope_logf=2.0 * slope, ellipses=ellipses, state=st)

    def _fit_pose(self, st: _State, max_iterations: int = 10) -> _State:
        """Gauss-Newton on the pose at fixed f (the start is usually converged already)."""
        for _ in range(max_iterations):
            _, g, u = self._normal(st)
            step = -u[:, 0]
            if g[:6] @ u[:, 0] <= converged_chi2(st.cost):          # the predicted decrease
                break
            for _ in range(8):
                trial = self.state(rotvec_matrices(step[None, 3:6])[0] @ st.R, st.t + step[:3], st.logf)
                if trial.cost <= st.cost:
                    break
                step = 0.5 * step
            else:
                break
            st = trial
        return st

    @staticmethod
    def _normal(st: _State):
        """(J^T J, J^T r, A66^-1 [(J^T r)_pose, A_pose,f]) of a state, computed once."""
        if st.normal is None:
            a, g = st.jac.T @ st.jac, st.jac.T @ st.r
            st.normal = (a, g, np.linalg.solve(a[:6, :6], np.column_stack([g[:6], a[:6, 6]])))
        return st.normal

    def _profile_derivatives(self, st: _State) -> tuple[float, float]:
        """(slope, curvature) of half the profile cost in log f at a fixed-f fit: the part of the
        f column that the pose cannot absorb (Schur complement)."""
        a, g, u = self._normal(st)
        return float(g[6] - a[6, :6] @ u[:, 0]), float(a[6, 6] - a[6, :6] @ u[:, 1])

    def _minimise_f(self, st: _State, bounds, max_fits: int = 12, max_step: float = 0.2,
                    tol_sigma: float = 0.05) -> _State:
        """Minimise the profile over log f from the fixed-f fit ``st``: a Newton step, then secant
        steps (Gauss-Newton's curvature underestimates a curved valley's), each from the weighted
        alignment at the new f (the pose moves with f far from linearly), clipped to a trust
        step (``max_step``, doubled after every clipped step that paid off, up to 1, halved after
        every step that did not); stops when the step is below ``tol_sigma`` of the profile's
        own sigma of log f (less for exact data, as in converged_chi2)."""
        slope, curv = self._profile_derivatives(st)
        prev, trust = None, max_step
        for _ in range(max_fits):
            if prev is not None and (prev[1] - slope) * (prev[0] - st.logf) > 0:
                curv = (prev[1] - slope) / (prev[0] - st.logf)
            if curv <= 0:
                break
            wanted = -slope / curv
            step = min(max(wanted, -trust, bounds[0] - st.logf), trust, bounds[1] - st.logf)
            scale = np.sqrt(converged_chi2(st.cost) / CONVERGED_CHI2)
            if abs(step) < max(tol_sigma * scale / np.sqrt(curv), 1e-12):
                break
            trial = self._fit_pose(self.aligned(st.logf + step, R=st.R))
            if trial.cost < st.cost:
                prev = (st.logf, slope)
                st = trial
                slope, curv = self._profile_derivatives(st)
                if abs(wanted) > trust:
                    trust = min(2.0 * trust, 1.0)
            else:
                trust = 0.5 * abs(step)
        return st


def weighted_alignment(centres_c, normals_c, centres_w, w_centre, w_normal):
    """(R_world_from_camera, position_m (world)) minimising
    sum_k w_centre_k |R c_k + position - C_k|^2 + w_normal_k |R n_k - (0, 0, -1)|^2 for lamp
    centres c_k and emitting normals n_k (camera frame) and database centres C_k (world), all
    (m, 3) but the weights (m,).  In C (alignment.c): the rotation is Horn's quaternion, the
    top eigenvector of a 4x4 (Jacobi, as the cones'), where numpy's SVD and its glue were a
    tenth of a tracked solve."""
    cc, nc, cw, wc, wn = (np.ascontiguousarray(a, dtype=float)
                          for a in (centres_c, normals_c, centres_w, w_centre, w_normal))
    R, t = np.empty((3, 3)), np.empty(3)
    _NATIVE.weighted_alignment(len(wc), address(cc), address(nc), address(cw), address(wc), address(wn),
                               address(R), address(t))
    return R, t


_NATIVE = load("alignment", __file__)
_NATIVE.state.restype = None
_NATIVE.state.argtypes = [ctypes.c_long, ctypes.c_void_p, ctypes.c_double] + [ctypes.c_void_p] * 7
_NATIVE.noise.restype = ctypes.c_int
_NATIVE.noise.argtypes = [ctypes.c_long] + [ctypes.c_void_p] * 7
_NATIVE.choose.restype = None
_NATIVE.choose.argtypes = [ctypes.c_long] + [ctypes.c_void_p] * 4
_NATIVE.weighted_alignment.restype = None
_NATIVE.weighted_alignment.argtypes = [ctypes.c_long] + [ctypes.c_void_p] * 7
