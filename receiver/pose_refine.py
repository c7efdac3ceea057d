"""Joint least-squares refinement of camera pose and focal length over lamp edge points.

Parameters x = (position_m (3, world frame), rotation vector (3, world side: R = exp([w]) R0),
log focal_px). Residuals: Sampson (first-order geometric) distances, in pixels, of each lamp's
edge points to the image conic of that lamp predicted by x. Levenberg-Marquardt with a central-
difference Jacobian; all 2p+1 parameter vectors of one Jacobian are evaluated in one vectorised
pass, which is what keeps this at a few hundred microseconds per iteration in numpy.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

# Central-difference steps: position (m), rotation vector (rad), log f.
_STEPS = np.array([1e-6, 1e-6, 1e-6, 1e-7, 1e-7, 1e-7, 1e-7])


@dataclass
class RefineResult:
    x: np.ndarray                 # (7,) final parameters
    jac: np.ndarray               # (n_residuals, n_free) Jacobian of the data residuals
    lamp_residuals: list          # per lamp, Sampson distances (px) at x
    iterations: int


class PoseModel:
    """Sampson residuals of lamps' points for parameter vectors x around rotation R0.

    ``centres_w`` (m, 3): lamp centres (world frame); ``radii`` (m,); ``points`` list of (N_k, 2)
    pixel arrays; camera intrinsics cx, cy, fy_over_fx. Lamps are horizontal, facing down.
    """

    def __init__(self, centres_w, radii, points, cx, cy, fy_over_fx, R0):
        self.centres_w = np.asarray(centres_w, dtype=float)
        self.radii = np.asarray(radii, dtype=float)
        self.sizes = [len(p) for p in points]
        self.points_h = [np.column_stack([p, np.ones(len(p))]) for p in points]   # homogeneous
        self.cx, self.cy, self.a = cx, cy, fy_over_fx
        self.R0 = np.asarray(R0, dtype=float)

    def rotations(self, xs: np.ndarray) -> np.ndarray:
        """R_world_from_camera (P, 3, 3) for parameter vectors xs (P, 7)."""
        return Rotation.from_rotvec(xs[:, 3:6]).as_matrix() @ self.R0

    def residuals(self, xs: np.ndarray) -> np.ndarray:
        """Sampson distances (P, N) in pixels for parameter vectors xs (P, 7)."""
        xs = np.atleast_2d(xs)
        r_cw = self.rotations(xs).transpose(0, 2, 1)                  # camera <- world
        f = np.exp(xs[:, 6])
        # Lamp centres and the common normal (world -z) in the camera frame: (P, m, 3), (P, 3).
        c = np.einsum("pij,pmj->pmi", r_cw, self.centres_w[None] - xs[:, None, :3])
        n = -r_cw[:, :, 2]
        d = np.einsum("pmi,pi->pm", c, n)
        cc = np.einsum("pmi,pmi->pm", c, c) - self.radii[None] ** 2
        # Cone of each circle (receiver.conic.circle_cone), (P, m, 3, 3).
        nc = np.einsum("pi,pmj->pmij", n, c)
        q = (d[..., None, None] ** 2 * np.eye(3) - d[..., None, None] * (nc + nc.transpose(0, 1, 3, 2))
             + cc[..., None, None] * np.einsum("pi,pj->pij", n, n)[:, None])
        # Image conic K^-T Q K^-1 with K^-1 = [[1/f, 0, -cx/f], [0, 1/(a f), -cy/(a f)], [0, 0, 1]].
        kinv = np.zeros((len(xs), 3, 3))
        kinv[:, 0, 0] = 1.0 / f
        kinv[:, 0, 2] = -self.cx / f
        kinv[:, 1, 1] = 1.0 / (self.a * f)
        kinv[:, 1, 2] = -self.cy / (self.a * f)
        kinv[:, 2, 2] = 1.0
        conic = kinv.transpose(0, 2, 1)[:, None] @ q @ kinv[:, None]          # (P, m, 3, 3)
        # Sampson distance of each point to its own lamp's conic.
        out = []
        for k, pk in enumerate(self.points_h):
            cp = pk[None] @ conic[:, k]                                       # (P, N_k, 3), symmetric
            alg = np.sum(cp * pk[None], axis=2)
            out.append(alg / (2.0 * np.sqrt(cp[..., 0] ** 2 + cp[..., 1] ** 2)))
        return np.concatenate(out, axis=1)

    def split(self, r: np.ndarray) -> list:
        """Per-lamp pieces of a residual vector (N,)."""
        return np.split(r, np.cumsum(self.sizes)[:-1])


def refine(model: PoseModel, x0: np.ndarray, free: np.ndarray, prior_logf: float | None = None,
           prior_sigma: float | None = None, max_iterations: int = 20) -> RefineResult:
    """Levenberg-Marquardt from x0 (7,) over the parameters where ``free`` (7 bools) is True.

    With ``prior_logf``, a residual (log f - prior_logf) / prior_sigma is added (MAP on f).
    """
    free_idx = np.flatnonzero(free)
    steps = _STEPS[free_idx]

    def batch(x):
        xs = np.repeat(x[None], 2 * len(free_idx) + 1, axis=0)
        for k, (i, h) in enumerate(zip(free_idx, steps)):
            xs[1 + 2 * k, i] += h
            xs[2 + 2 * k, i] -= h
        rs = model.residuals(xs)
        jac = ((rs[1::2] - rs[2::2]) / (2 * steps[:, None])).T
        return rs[0], jac

    def with_prior(x, r, jac):
        if prior_logf is None:
            return r, jac
        row = np.zeros((1, len(free_idx)))
        row[0, list(free_idx).index(6)] = 1.0 / prior_sigma
        return np.r_[r, (x[6] - prior_logf) / prior_sigma], np.vstack([jac, row])

    x = np.asarray(x0, dtype=float).copy()
    r, jac = batch(x)
    rr, jj = with_prior(x, r, jac)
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
            r_new, jac_new = batch(x_new)
            rr_new, jj_new = with_prior(x_new, r_new, jac_new)
            cost_new = rr_new @ rr_new
            if cost_new <= cost:
                accepted = True
                break
            lam *= 10.0
        if not accepted:
            break
        decrease = cost - cost_new
        x, r, jac, rr, jj, cost = x_new, r_new, jac_new, rr_new, jj_new, cost_new
        lam = max(lam / 10.0, 1e-9)
        # Converged when the step is a tiny fraction of each parameter's standard error
        # (sqrt(s^2 / (J^T J)_ii) with s^2 ~ cost / n), or the cost stops moving.
        scale = np.sqrt(np.maximum(np.diag(a), 1e-300) * len(rr) / max(cost, 1e-300))
        if decrease <= 1e-12 * cost or np.max(np.abs(step) * scale) < 1e-4:
            break
        if cost < 1e-20 * len(rr):
            break                           # exact data: RMS residual below 1e-10 px
    return RefineResult(x=x, jac=jac, lamp_residuals=model.split(r), iterations=it)


def covariance(jac: np.ndarray, s2: float) -> np.ndarray:
    """s^2 (J^T J)^-1; directions the data do not constrain get a huge variance, not a tiny one."""
    w, v = np.linalg.eigh(jac.T @ jac)
    w = np.maximum(w, 1e-12 * max(w.max(), 1e-300))
    return s2 * (v / w) @ v.T
