"""Joint least-squares (MAP) refinement of camera pose, focal length and lamp installation errors.

Parameters x = (position_m (3, world frame), rotation vector (3, world side: R = exp([w]) R0),
log focal_px) and, with ``nuisance=True``, per lamp k five installation parameters
(dc_k (3, m, world frame): the lamp centre is database + dc_k; t_k (2, rad): the lamp's normal is
(t_x, t_y, -1) / |(t_x, t_y, -1)|, i.e. tilted from world -z by about |t| toward +x / +y).
Data residuals: Sampson (first-order geometric) distances, in pixels, of each lamp's edge points
to the image conic of that lamp predicted by x. ``refine`` minimises the whitened data residuals
plus Gaussian prior terms (x - prior_mean) / prior_sigma: a MAP least squares when priors are
given. Levenberg-Marquardt with a forward-difference Jacobian; all parameter vectors of one
Jacobian are evaluated in one vectorised pass, and a lamp's own nuisance parameters are only
evaluated on that lamp's points (they touch nothing else), which keeps the cost at a few
hundred microseconds per iteration in numpy.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

# Difference steps: position (m), rotation vector (rad), log f; per lamp dc (m), t (rad).
_STEPS_POSE = np.array([1e-6, 1e-6, 1e-6, 1e-7, 1e-7, 1e-7, 1e-7])
_STEPS_LAMP = np.array([1e-6, 1e-6, 1e-6, 1e-7, 1e-7])
N_POSE = 7          # pose + log f parameters
N_LAMP = 5          # installation parameters per lamp


@dataclass
class RefineResult:
    x: np.ndarray                 # (n_params,) final parameters
    jac: np.ndarray               # (n_residuals, n_free) Jacobian of the whitened data residuals
    jac_prior: np.ndarray         # (n_prior, n_free) Jacobian of the prior residuals (whitened)
    lamp_residuals: list          # per lamp, Sampson distances (px) at x
    prior_residuals: np.ndarray   # (n_params,) (x - mean) / sigma, 0 where there is no prior
    iterations: int
    cost: float = 0.0             # sum of squared whitened data and prior residuals at x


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

    def rotations(self, xs: np.ndarray) -> np.ndarray:
        """R_world_from_camera (P, 3, 3) for parameter vectors xs (P, n_params)."""
        return Rotation.from_rotvec(xs[:, 3:6]).as_matrix() @ self.R0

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
        # Cone of each circle (receiver.conic.circle_cone), (P, m, 3, 3).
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

    def _sampson(self, conic_k: np.ndarray, k: int) -> np.ndarray:
        """Sampson distances (P, N_k) of lamp k's points to conics (P, 3, 3)."""
        pk = self.points_h[k]
        cp = pk[None] @ conic_k                                               # (P, N_k, 3), symmetric
        alg = np.sum(cp * pk[None], axis=2)
        return alg / (2.0 * np.sqrt(cp[..., 0] ** 2 + cp[..., 1] ** 2))

    def residuals(self, xs: np.ndarray) -> np.ndarray:
        """Sampson distances (P, N) in pixels for parameter vectors xs (P, n_params)."""
        xs = np.atleast_2d(xs)
        conic = self.conics(xs)
        return np.concatenate([self._sampson(conic[:, k], k) for k in range(self.n_lamps)], axis=1)

    def jacobian(self, x: np.ndarray, free_idx: np.ndarray):
        """Residuals (N,) at x and their forward-difference Jacobian (N, len(free_idx)). (The
        steps are so small that the truncation error is ~1e-6 relative: it costs a little rate
        of convergence, never the fixed point; central differences cost twice as much.)"""
        steps = self.steps[free_idx]
        xs = np.repeat(x[None], len(free_idx) + 1, axis=0)
        xs[1 + np.arange(len(free_idx)), free_idx] += steps
        conic = self.conics(xs)                                   # cheap: (P, m) 3x3 matrices
        owner = np.where(free_idx < N_POSE, -1, (free_idx - N_POSE) // N_LAMP)   # lamp of a column
        r0, jac = [], np.zeros((sum(self.sizes), len(free_idx)))
        start = 0
        for k in range(self.n_lamps):
            cols = np.flatnonzero((owner == -1) | (owner == k))  # the other lamps' nuisance: zero
            rs = self._sampson(conic[np.r_[0, 1 + cols], k], k)
            r0.append(rs[0])
            jac[start:start + self.sizes[k], cols] = ((rs[1:] - rs[0]) / steps[cols, None]).T
            start += self.sizes[k]
        return np.concatenate(r0), jac

    def split(self, r: np.ndarray) -> list:
        """Per-lamp pieces of a residual vector (N,)."""
        return np.split(r, np.cumsum(self.sizes)[:-1])


def refine(model: PoseModel, x0: np.ndarray, free: np.ndarray, data_sigma: float = 1.0,
           prior_mean: np.ndarray | None = None, prior_sigma: np.ndarray | None = None,
           max_iterations: int = 20) -> RefineResult:
    """Levenberg-Marquardt from x0 (n_params,) over the parameters where ``free`` is True.

    Minimises sum((r_data / data_sigma)^2) + sum(((x - prior_mean) / prior_sigma)^2) over the
    free parameters with a finite ``prior_sigma`` (np.inf: no prior on that parameter):
    the MAP estimate for Gaussian edge noise of ``data_sigma`` px and Gaussian priors.
    """
    free_idx = np.flatnonzero(free)
    n = model.n_params
    mean = np.zeros(n) if prior_mean is None else np.asarray(prior_mean, float)
    sig = np.full(n, np.inf) if prior_sigma is None else np.asarray(prior_sigma, float)
    has_prior = free_idx[np.isfinite(sig[free_idx])]
    jac_prior = np.zeros((len(has_prior), len(free_idx)))
    jac_prior[np.arange(len(has_prior)), np.searchsorted(free_idx, has_prior)] = 1.0 / sig[has_prior]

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
        a = jj.T @ jj
        g = jj.T @ rr
        diag = np.maximum(np.diag(a), 1e-12 * max(np.diag(a).max(), 1e-300))
        accepted = False
        for _ in range(8):
            step = np.linalg.solve(a + lam * np.diag(diag), -g)
            predicted = cost - np.sum((rr + jj @ step) ** 2)
            if predicted <= 1e-12 * cost:
                break                       # the linear model promises nothing: converged
            x_new = x.copy()
            x_new[free_idx] += step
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
        # Converged when the step is a tiny fraction of each parameter's standard error
        # (sqrt(s^2 / (J^T J)_ii) with s^2 ~ cost / n), or the cost stops moving.
        scale = np.sqrt(np.maximum(np.diag(a), 1e-300) * len(rr) / max(cost, 1e-300))
        if decrease <= 1e-12 * cost or np.max(np.abs(step) * scale) < 1e-4:
            break
        if decrease < 1e-6:
            break                           # whitened cost: a chi-square change of 1e-6 is nothing
        if cost < 1e-20 * len(rr):
            break                           # exact data: RMS residual below 1e-10 px
    n_data = len(r)
    prior_res = np.zeros(n)
    prior_res[has_prior] = (x[has_prior] - mean[has_prior]) / sig[has_prior]
    return RefineResult(x=x, jac=jj[:n_data], jac_prior=jj[n_data:], lamp_residuals=model.split(r),
                        prior_residuals=prior_res, iterations=it, cost=float(cost))


def covariance(jac: np.ndarray, s2: float) -> np.ndarray:
    """s^2 (J^T J)^-1; directions the data do not constrain get a huge variance, not a tiny one."""
    w, v = np.linalg.eigh(jac.T @ jac)
    w = np.maximum(w, 1e-12 * max(w.max(), 1e-300))
    return s2 * (v / w) @ v.T
