"""Joint least-squares (MAP) refinement of camera pose, focal length and lamp installation errors.

Parameters x = (position_m (3, world frame), rotation vector (3, world side: R = exp([w]) R0),
log focal_px) and, with ``nuisance=True``, per lamp k five installation parameters
(dc_k (3, m, world frame): the lamp centre is database + dc_k; t_k (2, rad): the lamp's normal is
(t_x, t_y, -1) / |(t_x, t_y, -1)|, i.e. tilted from world -z by about |t| toward +x / +y).
Data residuals: Sampson (first-order geometric) distances, in pixels, of each lamp's edge points
to the image conic of that lamp predicted by x (PoseModel), or the same to second order from
five numbers per lamp, its points' best-fit ellipse and information matrix
(EllipseSummaryModel, what the solvers use). ``refine`` minimises the whitened data residuals
plus Gaussian prior terms (x - prior_mean) / prior_sigma: a MAP least squares when priors are
given. Levenberg-Marquardt with a forward-difference Jacobian; all parameter vectors of one
Jacobian are evaluated in one vectorised pass, and a lamp's own nuisance parameters only on
that lamp's residuals (they touch nothing else). ``FocalProfile`` minimises over log f by fits
at fixed f, for the curved valley that f, height and the lamps' tilts form.
"""
from __future__ import annotations

import ctypes
from dataclasses import dataclass

import numpy as np

from receiver.native import address, load

# Difference steps: position (m), rotation vector (rad), log f; per lamp dc (m), t (rad).
_STEPS_POSE = np.array([1e-6, 1e-6, 1e-6, 1e-7, 1e-7, 1e-7, 1e-7])
_STEPS_LAMP = np.array([1e-6, 1e-6, 1e-6, 1e-7, 1e-7])
N_POSE = 7          # pose + log f parameters
N_LAMP = 5          # installation parameters per lamp
# Converged when a step promises to reduce the whitened cost by less than CONVERGED_CHI2: no
# parameter then moves by more than ~0.03 of its standard error. A cost below EXACT_COST (real
# data have a chi-square near their degrees of freedom) means exact data: the threshold then
# shrinks with the cost, so that they converge to rounding level.
CONVERGED_CHI2 = 1e-3
EXACT_COST = 1e-2


def converged_chi2(cost: float) -> float:
    """The decrease of the whitened cost below which a fit of that cost counts as converged."""
    return CONVERGED_CHI2 * min(1.0, cost / EXACT_COST)


@dataclass
class RefineResult:
    x: np.ndarray                 # (n_params,) final parameters
    jac: np.ndarray               # (n_residuals, n_free) Jacobian of the whitened data residuals
    jac_prior: np.ndarray         # (n_prior, n_free) Jacobian of the prior residuals (whitened)
    lamp_residuals: list          # per lamp, Sampson distances (px) at x
    prior_residuals: np.ndarray   # (n_params,) (x - mean) / sigma, 0 where there is no prior
    iterations: int
    cost: float = 0.0             # sum of squared whitened data and prior residuals at x
    whitened: np.ndarray | None = None   # (n_residuals + n_prior,) whitened residuals at x


def rotvec_matrices(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (P, 3, 3) of rotation vectors w (P, 3) (rad), by Rodrigues' formula
    (scipy's Rotation costs more in call overhead than the whole formula for a few vectors)."""
    theta = np.sqrt(np.sum(w * w, axis=1))[:, None, None]
    k = np.zeros((len(w), 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    k -= k.transpose(0, 2, 1)
    small = theta < 1e-4
    # Series for small angles: sin(t)/t and (1 - cos(t))/t^2 without cancellation.
    t = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta ** 2 / 6.0, np.sin(t) / t)
    b = np.where(small, 0.5 - theta ** 2 / 24.0, (1.0 - np.cos(t)) / t ** 2)
    return np.eye(3) + a * k + b * (k @ k)


def rotvec_from_matrix(R: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) (rad) of a rotation matrix R (3, 3) by an angle below pi (the
    inverse of rotvec_matrices; the fits only turn R0 by small angles)."""
    skew = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = 0.5 * np.sqrt(skew @ skew)                          # sin(theta)
    theta = np.arctan2(s, 0.5 * (np.trace(R) - 1.0))
    # theta / sin(theta), by its series where both vanish.
    return 0.5 * skew * (1.0 + theta ** 2 / 6.0 if s < 1e-4 else theta / s)


class PoseModel:
    """Sampson residuals of lamps' points for parameter vectors x around rotation R0.

    ``centres_w`` (m, 3): database lamp centres (world frame, m); ``radii`` (m,) m; ``points``
    list of (N_k, 2) pixel arrays; camera intrinsics cx, cy, fy_over_fx. Without ``nuisance``
    lamps are exactly at ``centres_w``, horizontal and facing down (x has 7 entries).
    """

    def __init__(self, centres_w, radii, points, cx, cy, fy_over_fx, R0, nuisance: bool = False):
        self.centres_w = np.asarray(centres_w, dtype=float)
        self.radii = np.asarray(radii, dtype=float)
        self.sizes = [len(p) for p in points]
        self.points_h = [np.column_stack([p, np.ones(len(p))]) for p in points]   # homogeneous
        self.cx, self.cy, self.a = cx, cy, fy_over_fx
        self.R0 = np.asarray(R0, dtype=float)
        self.nuisance = nuisance
        self.n_lamps = len(self.centres_w)
        self.n_params = N_POSE + (N_LAMP * self.n_lamps if nuisance else 0)
        self.steps = np.r_[_STEPS_POSE, np.tile(_STEPS_LAMP, self.n_lamps if nuisance else 0)]
        self._columns = {}

    def rotations(self, xs: np.ndarray) -> np.ndarray:
        """R_world_from_camera (P, 3, 3) for parameter vectors xs (P, n_params)."""
        return rotvec_matrices(xs[:, 3:6]) @ self.R0

    def lamps_world(self, xs: np.ndarray):
        """Lamp centres (P, m, 3) and emitting normals (P, m, 3), world frame, for xs (P, n)."""
        p, m = len(xs), self.n_lamps
        if not self.nuisance:
            n = np.broadcast_to(np.array([0.0, 0.0, -1.0]), (p, m, 3))
            return np.broadcast_to(self.centres_w, (p, m, 3)), n
        lam = xs[:, N_POSE:].reshape(p, m, N_LAMP)
        centres = self.centres_w[None] + lam[..., :3]
        n = np.concatenate([lam[..., 3:5], -np.ones((p, m, 1))], axis=2)
        return centres, n / np.linalg.norm(n, axis=2, keepdims=True)

    def conics(self, xs: np.ndarray) -> np.ndarray:
        """Image conics (P, m, 3, 3), pixels, of every lamp for parameter vectors xs (P, n)."""
        r_cw = self.rotations(xs).transpose(0, 2, 1)                  # camera <- world
        f = np.exp(xs[:, 6])
        centres_w, normals_w = self.lamps_world(xs)
        # Lamp centres and normals in the camera frame: (P, m, 3).
        c = np.einsum("pij,pmj->pmi", r_cw, centres_w - xs[:, None, :3])
        n = np.einsum("pij,pmj->pmi", r_cw, normals_w)
        d = np.einsum("pmi,pmi->pm", c, n)
        cc = np.einsum("pmi,pmi->pm", c, c) - self.radii[None] ** 2
        # Cone of each circle (receiver.geometry.conic.circle_cone), (P, m, 3, 3).
        nc = np.einsum("pmi,pmj->pmij", n, c)
        q = (d[..., None, None] ** 2 * np.eye(3) - d[..., None, None] * (nc + nc.transpose(0, 1, 3, 2))
             + cc[..., None, None] * np.einsum("pmi,pmj->pmij", n, n))
        # Image conic K^-T Q K^-1 with K^-1 = [[1/f, 0, -cx/f], [0, 1/(a f), -cy/(a f)], [0, 0, 1]].
        kinv = np.zeros((len(xs), 3, 3))
        kinv[:, 0, 0] = 1.0 / f
        kinv[:, 0, 2] = -self.cx / f
        kinv[:, 1, 1] = 1.0 / (self.a * f)
        kinv[:, 1, 2] = -self.cy / (self.a * f)
        kinv[:, 2, 2] = 1.0
        return kinv.transpose(0, 2, 1)[:, None] @ q @ kinv[:, None]

    def lamp_residuals(self, conic_k: np.ndarray, k: int) -> np.ndarray:
        """Residuals (P, N_k) of lamp k's data for its predicted conics (P, 3, 3): here the
        Sampson distances (px) of its edge points."""
        return sampson_batch(conic_k, self.points_h[k])

    def residuals(self, xs: np.ndarray) -> np.ndarray:
        """Residuals (P, N) (px) of all lamps for parameter vectors xs (P, n_params)."""
        xs = np.atleast_2d(xs)
        conic = self.conics(xs)
        return np.concatenate([self.lamp_residuals(conic[:, k], k) for k in range(self.n_lamps)], axis=1)

    def jacobian(self, x: np.ndarray, free_idx: np.ndarray):
        """Residuals (N,) at x and their forward-difference Jacobian (N, len(free_idx)). (The
        steps are so small that the truncation error is ~1e-6 relative: it costs a little rate
        of convergence, never the fixed point; central differences cost twice as much.)"""
        steps = self.steps[free_idx]
        xs = np.repeat(x[None], len(free_idx) + 1, axis=0)
        xs[1 + np.arange(len(free_idx)), free_idx] += steps
        conic = self.conics(xs)                                   # cheap: (P, m) 3x3 matrices
        r0, jac = [], np.zeros((sum(self.sizes), len(free_idx)))
        start = 0
        for k, (cols, rows) in enumerate(self._lamp_columns(free_idx)):
            rs = self.lamp_residuals(conic[rows, k], k)
            r0.append(rs[0])
            jac[start:start + self.sizes[k], cols] = ((rs[1:] - rs[0]) / steps[cols, None]).T
            start += self.sizes[k]
        return np.concatenate(r0), jac

    def _lamp_columns(self, free_idx: np.ndarray) -> list:
        """Per lamp, the Jacobian columns (indices into free_idx) that can touch its residuals
        (the pose and its own nuisance: the other lamps' columns are zero), and the parameter
        vectors of a Jacobian pass (0: the point itself) that change them."""
        key = free_idx.tobytes()
        if key not in self._columns:
            owner = np.where(free_idx < N_POSE, -1, (free_idx - N_POSE) // N_LAMP)   # lamp of a column
            cols = [np.flatnonzero((owner == -1) | (owner == k)) for k in range(self.n_lamps)]
            self._columns[key] = [(c, np.r_[0, 1 + c]) for c in cols]
        return self._columns[key]

    def split(self, r: np.ndarray) -> list:
        """Per-lamp pieces of a residual vector (N,)."""
        return np.split(r, np.cumsum(self.sizes)[:-1])



def sampson_batch(conics: np.ndarray, points_h: np.ndarray) -> np.ndarray:
    """Sampson distances (P, N) (px) of homogeneous pixel points (N, 3) to conics (P, 3, 3)."""
    cp = points_h[None] @ conics                                      # (P, N, 3), conics symmetric
    alg = np.sum(cp * points_h[None], axis=2)
    return alg / (2.0 * np.sqrt(cp[..., 0] ** 2 + cp[..., 1] ** 2))


def ellipse_coordinates(conics: np.ndarray) -> np.ndarray:
    """Ellipse coordinates (..., 5) of ellipse conics (..., 3, 3) (pixels, any scale or sign):
    the centre (u, v) (px) and the entries (m11, m12, m22) (px^2) of the shape matrix M with
    (p - centre)^T M^-1 (p - centre) = 1 on the ellipse (M's eigenvalues are the squared
    semi-axes). Smooth everywhere, unlike (axes, angle), whose angle is undefined for a circle."""
    a11, a12, a22 = conics[..., 0, 0], conics[..., 0, 1], conics[..., 1, 1]
    b1, b2, f = conics[..., 0, 2], conics[..., 1, 2], conics[..., 2, 2]
    det = a11 * a22 - a12 * a12
    cu = (a12 * b2 - a22 * b1) / det
    cv = (a12 * b1 - a11 * b2) / det
    k = -(cu * b1 + cv * b2) - f                   # conic value at the centre, negated
    return np.stack([cu, cv, k * a22 / det, -k * a12 / det, k * a11 / det], axis=-1)


def conics_from_coordinates(g: np.ndarray) -> np.ndarray:
    """Inverse of :func:`ellipse_coordinates`: conics (..., 3, 3) for coordinates (..., 5) (in C,
    summary.c: a dozen per solve, each twenty numpy calls)."""
    g = np.ascontiguousarray(g, dtype=float)
    out = np.empty(g.shape[:-1] + (3, 3))
    _NATIVE.conics_from_coordinates(address(g), g.size // 5, address(out))
    return out


def summarise_edge_points(points_px: np.ndarray, conic_px: np.ndarray):
    """The Sampson least-squares ellipse of edge points and its information matrix.

    Returns (g (5,) ellipse coordinates of the best-fit ellipse; R (5, 5) upper triangular with
    R^T R = J^T J, J the Jacobian of the points' Sampson distances (px) in g; own (N,) the
    distances at g). Near g the points' sum of squared distances to any ellipse g' is
    |own|^2 + |R (g' - g)|^2 to second order. One Gauss-Newton step from ``conic_px`` (a direct
    ellipse fit) is the minimum of that quadratic model, and its residuals are the model's.

    The distance's gradient in g is that of the algebraic distance p^T C p over |grad| (the
    change of |grad| itself multiplies the algebraic distance, ~0 on the edge); with A = M^-1
    the conic is [[A, -A c], [-(A c)^T, c^T A c - 1]] (c the centre), so d A = -A dM A and the
    centre enters only the last row and column.  In C (summary.c): per lamp and frame, a few
    hundred points through a 5 x 5 normal matrix, which in numpy was a dozen calls' overhead.
    """
    pts = np.ascontiguousarray(points_px, dtype=float).reshape(-1, 2)
    q = np.ascontiguousarray(conic_px, dtype=float)
    g, R, own, jac = np.empty(5), np.empty((5, 5)), np.empty(len(pts)), np.empty((len(pts), 5))
    if _SUMMARISE(address(pts), len(pts), address(q), address(g), address(R), address(own),
                  address(jac)) != 0:
        raise np.linalg.LinAlgError("the edge points' normal matrix is not positive definite")
    return g, R, own


_NATIVE = load("summary", __file__)
_NATIVE.conics_from_coordinates.restype = None
_NATIVE.conics_from_coordinates.argtypes = [ctypes.c_void_p, ctypes.c_long, ctypes.c_void_p]
_SUMMARISE = _NATIVE.summarise
_SUMMARISE.restype = ctypes.c_int
_SUMMARISE.argtypes = [ctypes.c_void_p, ctypes.c_long] + [ctypes.c_void_p] * 5
_COVARIANCE = load("covariance", __file__).covariance
_COVARIANCE.restype = None
_COVARIANCE.argtypes = [ctypes.c_void_p, ctypes.c_long, ctypes.c_long, ctypes.c_double, ctypes.c_void_p,
                        ctypes.c_void_p]


class EllipseSummaryModel(PoseModel):
    """A PoseModel whose data are each lamp's best-fit ellipse instead of its edge points.

    Each lamp's edge points are replaced by their Sampson least-squares ellipse g_k and its
    information R_k (:func:`summarise_edge_points`); the residuals of lamp k are
    R_k (g(x) - g_k) (5 numbers, px-like units), whose squared norm equals the change of the
    points' squared Sampson distances to second order. So the fit has the same minimum and the
    same covariance as over the points, at a cost that does not grow with their number.
    ``conics_px``: each lamp's fitted conic (the starting point of its ellipse fit).
    """

    def __init__(self, centres_w, radii, points, conics_px, cx, cy, fy_over_fx, R0, nuisance: bool = False):
        super().__init__(centres_w, radii, points, cx, cy, fy_over_fx, R0, nuisance=nuisance)
        summaries = [summarise_edge_points(p, q) for p, q in zip(points, conics_px)]
        self.ellipses = np.array([g for g, _, _ in summaries])
        self.info = [r for _, r, _ in summaries]
        self.own_residuals = [own for _, _, own in summaries]
        self.sizes = [5] * self.n_lamps

    def lamp_residuals(self, conic_k: np.ndarray, k: int) -> np.ndarray:
        return (ellipse_coordinates(conic_k) - self.ellipses[k]) @ self.info[k].T

    def point_residuals(self, x: np.ndarray) -> list:
        """Per lamp, the Sampson distances (px) of its edge points at parameters x (n_params,)."""
        conic = self.conics(np.atleast_2d(x))
        return [sampson_batch(conic[:, k], self.points_h[k])[0] for k in range(self.n_lamps)]


def refine(model: PoseModel, x0: np.ndarray, free: np.ndarray, data_sigma: float = 1.0,
           prior_mean: np.ndarray | None = None, prior_sigma: np.ndarray | None = None,
           max_iterations: int = 20, hold: np.ndarray | None = None) -> RefineResult:
    """Levenberg-Marquardt from x0 (n_params,) over the parameters where ``free`` is True.

    Minimises sum((r_data / data_sigma)^2) + sum(((x - prior_mean) / prior_sigma)^2) over the
    free parameters with a finite ``prior_sigma`` (np.inf: no prior on that parameter):
    the MAP estimate for Gaussian edge noise of ``data_sigma`` px and Gaussian priors.
    ``hold``: free parameters kept at x0 (their Jacobian columns are still returned, so a
    caller can take derivatives of the minimised cost along them: a profile).
    """
    free_idx = np.flatnonzero(free)
    n = model.n_params
    mean = np.zeros(n) if prior_mean is None else np.asarray(prior_mean, float)
    sig = np.full(n, np.inf) if prior_sigma is None else np.asarray(prior_sigma, float)
    has_prior = free_idx[np.isfinite(sig[free_idx])]
    jac_prior = np.zeros((len(has_prior), len(free_idx)))
    jac_prior[np.arange(len(has_prior)), np.searchsorted(free_idx, has_prior)] = 1.0 / sig[has_prior]
    moving = np.ones(len(free_idx), bool) if hold is None else ~np.asarray(hold, bool)[free_idx]
    step_idx = free_idx[moving]

    def evaluate(x):
        r, jac = model.jacobian(x, free_idx)
        rr = np.r_[r / data_sigma, (x[has_prior] - mean[has_prior]) / sig[has_prior]]
        return r, rr, np.vstack([jac / data_sigma, jac_prior])

    x = np.asarray(x0, dtype=float).copy()
    r, rr, jj = evaluate(x)
    cost = rr @ rr
    lam = 1e-6          # start near Gauss-Newton: the closed form is already close
    it = 0
    for it in range(1, max_iterations + 1):
        jm = jj[:, moving]
        a = jm.T @ jm
        g = jm.T @ rr
        diag = np.maximum(np.diag(a), 1e-12 * max(np.diag(a).max(), 1e-300))
        accepted = False
        for _ in range(8):
            step = np.linalg.solve(a + lam * np.diag(diag), -g)
            predicted = cost - np.sum((rr + jm @ step) ** 2)
            # The linear model promises nothing that matters: converged without paying for
            # another evaluation.
            if predicted <= converged_chi2(cost):
                break
            x_new = x.copy()
            x_new[step_idx] += step
            # A wild trial step (f overflowing, a lamp behind the camera) gives a non-finite
            # cost: rejected like any other step that does not decrease it.
            with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
                r_new, rr_new, jj_new = evaluate(x_new)
                cost_new = rr_new @ rr_new
            if cost_new <= cost:
                accepted = True
                break
            lam *= 10.0
        if not accepted:
            break
        decrease = cost - cost_new
        x, r, rr, jj, cost = x_new, r_new, rr_new, jj_new, cost_new
        # Nielsen's damping update from the gain ratio (actual / predicted decrease): cutting the
        # damping tenfold after every success made each next step overshoot along the curved
        # valley that f, height and the lamps' tilts form, so every other trial was rejected.
        rho = decrease / predicted
        lam = max(lam * max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3), 1e-9)
        if cost < 1e-20 * len(rr):
            break                           # exact data: RMS residual below 1e-10 px
    n_data = len(r)
    prior_res = np.zeros(n)
    prior_res[has_prior] = (x[has_prior] - mean[has_prior]) / sig[has_prior]
    return RefineResult(x=x, jac=jj[:n_data], jac_prior=jj[n_data:], lamp_residuals=model.split(r),
                        prior_residuals=prior_res, iterations=it, cost=float(cost), whitened=rr)


class FocalProfile:
    """The MAP cost minimised over everything but log f, as a function of log f.

    When f, height and the lamps' tilts form a long curved valley, Gauss-Newton steps on all
    parameters follow it only slowly, while at a fixed f the rest is well conditioned. So: fits at
    fixed f, each from ``start(logf, base)`` (a parameter vector at log f, from the fit ``base``
    at another f or from scratch when None), and Newton then secant steps on log f, whose slope
    and curvature come from the part of the f column of the Jacobian that the other parameters
    cannot absorb. ``i_f``: index of log f in the parameter vector.
    """

    def __init__(self, model, start, free, data_sigma, prior_mean, prior_sigma, i_f: int = 6,
                 max_iterations: int = 8):
        self.model, self.start = model, start
        self.free, self.data_sigma, self.prior_mean, self.prior_sigma = free, data_sigma, prior_mean, prior_sigma
        self.i_f, self.max_iterations = i_f, max_iterations
        self.hold = np.zeros_like(free)
        self.hold[i_f] = True
        self.col_f = int(np.searchsorted(np.flatnonzero(free), i_f))

    def at(self, logf: float, base: RefineResult | None = None) -> RefineResult:
        """The fit at f = exp(logf), with the f column in its Jacobian."""
        return refine(self.model, self.start(logf, base), self.free, self.data_sigma, self.prior_mean,
                      self.prior_sigma, max_iterations=self.max_iterations, hold=self.hold)

    def derivatives(self, sol: RefineResult) -> tuple[float, float]:
        """(slope, Gauss-Newton curvature) of the profile cost in log f at the fixed-f fit ``sol``."""
        jj = np.vstack([sol.jac, sol.jac_prior])
        jf = jj[:, self.col_f]
        jx = np.delete(jj, self.col_f, axis=1)
        # The part of the f column that the other parameters cannot absorb: its squared norm is
        # the Schur complement, its dot product with the residuals the profile's slope (also
        # where the fixed-f fit stopped short of its own minimum).
        jf_own = jf - jx @ np.linalg.lstsq(jx, jf, rcond=None)[0]
        return 2.0 * float(jf_own @ sol.whitened), 2.0 * float(jf_own @ jf_own)

    def minimise(self, sol: RefineResult, bounds: tuple[float, float] = (-np.inf, np.inf),
                 max_fits: int = 12, max_step: float = 0.2, tol_sigma: float = 0.05) -> tuple[RefineResult, bool]:
        """Minimise the profile from the fixed-f fit ``sol`` within ``bounds`` (log f): a Newton
        step, then secant steps (the Gauss-Newton curvature underestimates a curved valley's),
        each clipped to a trust step (``max_step`` (log f), doubled after every clipped step that
        paid off, up to 1, halved after every step that did not); stops when the step is
        below ``tol_sigma`` of the profile's own sigma of log f (less for exact data, as in
        :func:`converged_chi2`). Returns (the best fit, whether the minimum lies at a bound: the
        profile only falls toward it, i.e. the data do not find f there)."""
        slope, curvature = self.derivatives(sol)
        prev, trust = None, max_step
        for _ in range(max_fits):
            logf = float(sol.x[self.i_f])
            if prev is not None and (prev[1] - slope) * (prev[0] - logf) > 0:
                curvature = (prev[1] - slope) / (prev[0] - logf)
            if curvature <= 0:
                break
            wanted = -slope / curvature
            step = float(np.clip(np.clip(wanted, -trust, trust), bounds[0] - logf, bounds[1] - logf))
            scale = np.sqrt(converged_chi2(sol.cost) / CONVERGED_CHI2)
            if abs(step) < max(tol_sigma * scale * np.sqrt(2.0 / curvature), 1e-12):
                break
            trial = self.at(logf + step, sol)
            if trial.cost < sol.cost:
                prev = (logf, slope)
                sol = trial
                slope, curvature = self.derivatives(sol)
                if abs(wanted) > trust:
                    trust = min(2.0 * trust, 1.0)
            else:
                trust = 0.5 * abs(step)         # halves the next step
        logf = float(sol.x[self.i_f])
        at_bound = (logf - bounds[0] < 1e-9 and slope > 0) or (bounds[1] - logf < 1e-9 and slope < 0)
        return sol, at_bound


def covariance(jac: np.ndarray, s2: float) -> np.ndarray:
    """s^2 (J^T J)^-1; directions the data do not constrain get a huge variance, not a tiny one.

    From the QR factor of J rather than from J^T J: the whitened curvatures span ~1e12 (0.05 px
    edges against degree-sized tilt priors), past what the normal equations resolve, and a
    floor of 1e-12 of the largest eigenvalue had clipped genuine, prior-held directions (f near
    level) to half their sigma. A diagonal of R at rounding level (a column nothing
    constrains) is floored there.  In C (covariance.c, Householder): once per solve, where
    numpy's QR, inverse and their glue were ten calls (and no LAPACK call that goes
    multi-threaded: numpy's symmetric eigensolver from ~25 parameters and scipy's triangular
    solve had, with the other core busy, waited milliseconds per call)."""
    n = jac.shape[1]
    if len(jac) < n:                       # fewer residuals than parameters: the rest are free
        jac = np.vstack([jac, np.zeros((n - len(jac), n))])
    jac = np.ascontiguousarray(jac, dtype=float)
    out, work = np.empty((n, n)), np.empty(jac.shape)
    _COVARIANCE(address(jac), len(jac), n, float(s2), address(out), address(work))
    return out


def last_sigma(jac: np.ndarray):
    """sqrt of the last diagonal entry of (J^T J)^-1, i.e. the sigma of the last parameter with
    the others free: 1 / |R_nn| of J's QR factor (the last row of R^-1 is (0, ..., 1 / R_nn)),
    floored as in :func:`covariance`. ``jac`` (n, k), or a stack (s, n, k): one sigma each."""
    if jac.shape[-2] < jac.shape[-1]:
        return np.full(jac.shape[:-2], np.inf) if jac.ndim > 2 else np.inf
    d = np.abs(np.diagonal(np.linalg.qr(jac, mode="r"), axis1=-2, axis2=-1))
    sigma = 1.0 / np.maximum(d[..., -1], 1e-13 * np.maximum(d.max(axis=-1), 1e-300))
    return sigma if jac.ndim > 2 else float(sigma)
