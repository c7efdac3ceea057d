"""Focal length from several photos of the same lamps: one f, every photo's pose, every lamp's tilt.

In one photo f is fixed only through the angle between the lamps' normals, so a fixture tilted by
a fraction of a degree biases f by percents, and the height with it (reports/focal). A lamp's
tilt is the same in every photo while the camera's view of it changes, so over photos taken from
several places the tilts and f separate. :func:`calibrate_focal` is a MAP least squares over the
lamp ellipses of all photos (receiver.pose.refine.EllipseSummaryModel per photo) of one log f, a
pose per photo, and per lamp (by ID) its centre offset and tilt under the installation prior;
log f by its profile (receiver.pose.refine.FocalProfile), everything else jointly at each f.

Not observable even so: a rotation of the whole installation about the line through two lamps
(it tilts both normals alike and every camera with them). The prior holds it at its sigma; f
does not depend on it. Frames: world and camera as in docs/conventions.md.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from receiver.pose.solve import solve_pose
from receiver.pose.types import (FOCAL_ESTIMATED, CameraModel, InstallationPrior, LampObservation,
                                 usable_lamps)
from receiver.pose.default import ClosedForm, closed_form_start, edge_noise_variance, lamp_data_points, select_pair
from receiver.pose.refine import N_LAMP, EllipseSummaryModel, FocalProfile, covariance

MIN_FRAMES = 3


class CalibrationError(ValueError):
    """Too few usable photos to calibrate from."""


@dataclass
class FocalCalibration:
    """Result of :func:`calibrate_focal`. Angles in rad, lengths in m, focal lengths in px."""
    focal_px: float
    focal_sigma_px: float                 # 1 sigma, marginalised over poses and installation
    frames_used: int
    misfit: float                         # chi-square per degree of freedom of the joint fit (1: as modelled)
    single_frame_focal_px: list           # each photo's own estimate (nan where it had none)
    lamp_tilt_rad: dict = field(default_factory=dict)      # lamp ID -> (t_x, t_y), see pose.refine
    lamp_offset_m: dict = field(default_factory=dict)      # lamp ID -> (3,) world frame
    # lamp ID -> (5,) 1-sigma of (offset (3, m), tilt (2, rad)), marginalised over f and the poses:
    # the fit's own (every photo's edge noise as modelled; ``misfit`` says how far from that), at
    # most the prior's. (Frames of one place share their errors: the caller may widen it.)
    lamp_sigma: dict = field(default_factory=dict)


class MultiFrameModel:
    """Whitened residuals of several photos for one parameter vector.

    x = (log f, then per photo k its position_m (3, world) and rotation vector (3, world side of
    that photo's R0), then per lamp j its installation offsets (N_LAMP, as in pose.refine)).
    ``frames``: one EllipseSummaryModel (with nuisance) per photo; ``slots[k]``: the lamp index j
    of each of photo k's lamps; ``sigmas[k]``: photo k's edge noise (px).
    """

    def __init__(self, frames: list[EllipseSummaryModel], slots: list[list[int]], sigmas: list[float],
                 n_lamps: int):
        self.frames, self.sigmas, self.n_lamps = frames, sigmas, n_lamps
        self.n_frames = len(frames)
        self.n_params = 1 + 6 * self.n_frames + N_LAMP * n_lamps
        lamp0 = 1 + 6 * self.n_frames
        # Global index of every local parameter of each photo's PoseModel (pose, log f, its lamps).
        self.local = [np.r_[1 + 6 * k + np.arange(6), 0,
                            [lamp0 + N_LAMP * j + i for j in s for i in range(N_LAMP)]].astype(int)
                      for k, s in enumerate(slots)]
        self.sizes = [sum(m.sizes) for m in frames]

    def lamp_block(self, j: int) -> slice:
        start = 1 + 6 * self.n_frames + N_LAMP * j
        return slice(start, start + N_LAMP)

    def pose_block(self, k: int) -> slice:
        return slice(1 + 6 * k, 7 + 6 * k)

    def jacobian(self, x: np.ndarray, free_idx: np.ndarray):
        """Whitened residuals (N,) at x and their Jacobian (N, len(free_idx))."""
        column = np.full(self.n_params, -1)
        column[free_idx] = np.arange(len(free_idx))
        r, jac = [], np.zeros((sum(self.sizes), len(free_idx)))
        start = 0
        for k, (model, idx, s) in enumerate(zip(self.frames, self.local, self.sigmas)):
            cols = np.flatnonzero(column[idx] >= 0)
            rk, jk = model.jacobian(x[idx], cols)
            r.append(rk / s)
            jac[start:start + len(rk), column[idx[cols]]] = jk / s
            start += len(rk)
        return np.concatenate(r), jac

    def split(self, r: np.ndarray) -> list:
        return np.split(r, np.cumsum(self.sizes)[:-1])


class _Start:
    """Starting points of the fixed-f joint fits: every photo on its closed form's curve."""

    def __init__(self, model: MultiFrameModel, closed: list[ClosedForm]):
        self.model, self.closed = model, closed

    def __call__(self, logf: float, base=None) -> np.ndarray:
        m = self.model
        x0 = np.zeros(m.n_params) if base is None else base.x.copy()
        for k, (frame, closed) in enumerate(zip(m.frames, self.closed)):
            fit = None
            if base is not None:
                pose = base.x[m.pose_block(k)]
                R_fit = frame.rotations(np.r_[pose, 0.0][None])[0]
                fit = (base.x[0], pose[:3], R_fit)
            x0[m.pose_block(k)] = closed_form_start(closed, frame.R0, logf, fit)
        x0[0] = logf
        return x0


def calibrate_focal(frames: list[list[LampObservation]], camera: CameraModel,
                    installation: InstallationPrior | None = None, max_points_per_lamp: int = 200,
                    n_conic_points: int = 48, assumed_edge_sigma_px: float = 0.3,
                    lamp_priors: dict | None = None) -> FocalCalibration:
    """One focal length (px) from several photos of the same lamps (see the module docstring).

    ``frames``: per photo its identified lamps (two or more, as for solve_pose; lamps are matched
    across photos by ``lamp_id``). ``camera``: intrinsics except f (``focal_px_prior``, if any,
    only centres the single-frame searches). Photos whose single-frame solve finds no pose at
    all are left out. Raises CalibrationError with fewer than MIN_FRAMES usable photos.
    """
    installation = InstallationPrior() if installation is None else installation
    search_camera = CameraModel(camera.cx, camera.cy, camera.fy_over_fx, focal_px_prior=camera.focal_px_prior,
                                focal_prior_sigma_rel=camera.focal_prior_sigma_rel)
    singles, kept = [], []
    for lamps in frames:
        lamps = usable_lamps(lamps)
        res = (solve_pose(lamps, search_camera, installation=installation, lamp_priors=lamp_priors)
               if len(lamps) >= 2 else None)
        ok = res is not None and np.all(np.isfinite(res.position_m))
        singles.append(res.focal_px if ok and res.focal_source == FOCAL_ESTIMATED else float("nan"))
        if ok:
            kept.append((lamps, res))
    if len(kept) < MIN_FRAMES:
        raise CalibrationError(f"{len(kept)} usable photos (two or more identified lamps and a pose); "
                               f"need at least {MIN_FRAMES}")
    estimates = [f for f in singles if np.isfinite(f)]
    f0 = float(np.median(estimates)) if estimates else camera.focal_px_prior
    if f0 is None:
        raise CalibrationError("no photo determines f on its own and there is no focal prior to start from")

    by_id = {l.lamp_id: l for lamps, _ in kept for l in lamps}
    ids = sorted(by_id, key=str)
    slot = {i: j for j, i in enumerate(ids)}
    models, slots, sigmas, closed = [], [], [], []
    for lamps, res in kept:
        data = [lamp_data_points(l, max_points_per_lamp, n_conic_points) for l in lamps]
        points = [p for p, _ in data]
        sources = [s for _, s in data]
        model = EllipseSummaryModel([l.center_world_m for l in lamps], [l.radius_m for l in lamps], points,
                                    [l.conic_px for l in lamps], camera.cx, camera.cy, camera.fy_over_fx,
                                    res.R_world_from_camera, nuisance=True)
        models.append(model)
        slots.append([slot[l.lamp_id] for l in lamps])
        sigmas.append(float(np.sqrt(edge_noise_variance(model.own_residuals, sources, assumed_edge_sigma_px))))
        closed.append(ClosedForm(lamps, camera, select_pair(lamps)))
    model = MultiFrameModel(models, slots, sigmas, len(ids))

    free = np.ones(model.n_params, bool)
    prior_mean = np.zeros(model.n_params)
    prior_sigma = np.full(model.n_params, np.inf)
    for j, lamp_id in enumerate(ids):
        lamp_sigma = installation.offset_sigmas(by_id[lamp_id])
        if lamp_priors and lamp_id in lamp_priors:
            mean, lamp_sigma = (np.asarray(v, float) for v in lamp_priors[lamp_id])
            prior_mean[model.lamp_block(j)] = mean
        prior_sigma[model.lamp_block(j)] = lamp_sigma
        free[model.lamp_block(j)] = lamp_sigma > 0
    profile = FocalProfile(model, _Start(model, closed), free, 1.0, prior_mean, prior_sigma, i_f=0,
                           max_iterations=12)
    # Within a factor 3 of the single photos' median (as the single-photo search range).
    sol, at_bound = profile.minimise(profile.at(np.log(f0)), (np.log(f0 / 3), np.log(3 * f0)))
    if at_bound:
        raise CalibrationError("the photos do not fix f (its profile falls toward the end of the range): "
                               "take them tilted 10 deg or more, from different places")
    cov = covariance(np.vstack([sol.jac, sol.jac_prior]), 1.0)
    # Photos that disagree more than their edge noise (an uncalibrated lens distortion, say) widen
    # the sigma by the root of the misfit; systematic errors can still make it too small.
    misfit = sol.cost / max(len(sol.whitened) - int(free.sum()), 1)
    f = float(np.exp(sol.x[0]))
    out = FocalCalibration(focal_px=f, focal_sigma_px=f * float(np.sqrt(cov[0, 0] * max(misfit, 1.0))),
                           frames_used=len(kept), misfit=float(misfit), single_frame_focal_px=singles)
    free_idx = np.flatnonzero(free)
    for j, i in enumerate(ids):
        offsets = sol.x[model.lamp_block(j)]
        out.lamp_offset_m[i] = offsets[:3].copy()
        out.lamp_tilt_rad[i] = offsets[3:].copy()
        block = np.arange(model.lamp_block(j).start, model.lamp_block(j).stop)
        sigma = prior_sigma[block].copy()           # (0 for an exact lamp: not free)
        col = np.searchsorted(free_idx, block[free[block]])
        sigma[free[block]] = np.sqrt(np.diag(cov)[col])
        out.lamp_sigma[i] = sigma
    return out
