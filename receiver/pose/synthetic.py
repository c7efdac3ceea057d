"""Synthetic two-lamp scenes with exact conics, for the pose tests and the benchmark.

Default geometry follows the paper's experiment: lamps of 175 mm diameter at (0, 0, 2.5) and
(0.6, 0, 2.5) m (world frame), camera about 2 m below anywhere in a 3 m x 3 m area, 4032x3024
image with the principal point at its centre.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from receiver.geometry.attitude import rotation_from_euler
from receiver.pose.types import CameraModel, LampObservation
from receiver.pose.projection import lamp_conic_px, sample_conic_points

LAMP_RADIUS_M = 0.0875
LAMP_CENTRES_M = (np.array([0.0, 0.0, 2.5]), np.array([0.6, 0.0, 2.5]))
IMAGE_SIZE_PX = (4032, 3024)
CX, CY = (IMAGE_SIZE_PX[0] - 1) / 2.0, (IMAGE_SIZE_PX[1] - 1) / 2.0


@dataclass
class Scene:
    """Ground truth of one synthetic image."""
    position_m: np.ndarray          # world frame
    R_world_from_camera: np.ndarray
    focal_px: float
    lamps: list                     # LampObservation with exact conics, no edge points
    fy_over_fx: float = 1.0


def make_scene(position_m, R_world_from_camera, focal_px: float, centres_m=LAMP_CENTRES_M,
               radius_m: float = LAMP_RADIUS_M, ids=None, fy_over_fx: float = 1.0) -> Scene:
    """Exact conics of the lamps ``centres_m`` (world frame) for the given pose."""
    ids = list(range(1, len(centres_m) + 1)) if ids is None else ids
    lamps = [LampObservation(lamp_id=i, conic_px=lamp_conic_px(R_world_from_camera, position_m, focal_px,
                                                              CX, CY, fy_over_fx, c, radius_m),
                             center_world_m=np.asarray(c, float), radius_m=radius_m)
             for i, c in zip(ids, centres_m)]
    return Scene(np.asarray(position_m, float), np.asarray(R_world_from_camera, float), focal_px, lamps,
                 fy_over_fx)


def lamps_in_view(scene: Scene, margin_px: float = 20.0) -> bool:
    """True if every lamp is in front of the camera and its ellipse lies inside the image."""
    r_cw = scene.R_world_from_camera.T
    for lamp in scene.lamps:
        c = r_cw @ (lamp.center_world_m - scene.position_m)
        if c[2] <= 0:
            return False
        try:
            pts = sample_conic_points(lamp.conic_px, 32)
        except ValueError:
            return False
        if (pts.min() < margin_px or pts[:, 0].max() > IMAGE_SIZE_PX[0] - margin_px
                or pts[:, 1].max() > IMAGE_SIZE_PX[1] - margin_px):
            return False
    return True


def random_scene(rng: np.random.Generator, tilt_range_rad=(np.radians(5), np.radians(45)),
                 focal_range_px=(2800.0, 3300.0), half_area_m: float = 1.5) -> Scene:
    """A random pose with both lamps in view: camera in a 3 m x 3 m area centred under the lamp
    pair, about 2 m below the lamps, optical-axis tilt in ``tilt_range_rad``, any azimuth."""
    mid = 0.5 * (LAMP_CENTRES_M[0] + LAMP_CENTRES_M[1])
    while True:
        pos = np.array([mid[0] + rng.uniform(-half_area_m, half_area_m),
                        mid[1] + rng.uniform(-half_area_m, half_area_m), 0.5 + rng.uniform(-0.1, 0.1)])
        tilt = rng.uniform(*tilt_range_rad)
        direction = rng.uniform(-np.pi, np.pi)
        # Tilt the optical axis by `tilt` toward `direction`, then spin about it by `spin`.
        axis_w = np.array([np.sin(tilt) * np.cos(direction), np.sin(tilt) * np.sin(direction), np.cos(tilt)])
        pitch = np.arctan2(axis_w[1], axis_w[2])
        roll = -np.arcsin(axis_w[0])
        R = rotation_from_euler(pitch, roll, rng.uniform(-np.pi, np.pi))
        scene = make_scene(pos, R, rng.uniform(*focal_range_px))
        if lamps_in_view(scene):
            return scene


def with_edge_points(scene: Scene, rng: np.random.Generator, n_points: int = 200,
                     sigma_px: float = 0.3, refit_conic: bool = True) -> list:
    """The scene's lamps with ``n_points`` edge points each: sampled on the exact ellipse (random
    phase) plus isotropic Gaussian noise of ``sigma_px``. With ``refit_conic`` the conic is fitted
    to those points (as an image pipeline would give it), else it stays exact."""
    out = []
    for lamp in scene.lamps:
        pts = sample_conic_points(lamp.conic_px, n_points, rng.uniform(0, 2 * np.pi))
        pts = pts + rng.normal(0.0, sigma_px, pts.shape)
        conic = fit_conic_px(pts) if refit_conic else lamp.conic_px
        out.append(LampObservation(lamp.lamp_id, conic, lamp.center_world_m, lamp.radius_m, pts))
    return out


def fit_conic_px(points_px: np.ndarray) -> np.ndarray:
    """Algebraic ellipse fit (normalised direct least squares, Fitzgibbon / Halir-Flusser) of
    points (N, 2, pixels); the conic of a noisy scene as an image pipeline would give it."""
    m = points_px.mean(axis=0)
    s = np.sqrt(2.0) / np.sqrt(((points_px - m) ** 2).sum(axis=1).mean())
    x, y = ((points_px - m) * s).T
    d1 = np.column_stack([x * x, x * y, y * y])
    d2 = np.column_stack([x, y, np.ones_like(x)])
    s1, s2, s3 = d1.T @ d1, d1.T @ d2, d2.T @ d2
    t = -np.linalg.solve(s3, s2.T)
    mm = s1 + s2 @ t
    mm = np.array([mm[2] / 2, -mm[1], mm[0] / 2])
    w, v = np.linalg.eig(mm)
    v = np.real(v)
    cond = 4 * v[0] * v[2] - v[1] ** 2
    a1 = v[:, np.argmax(cond > 0)]
    a, b, c = a1
    d, e, f = t @ a1
    qn = np.array([[a, b / 2, d / 2], [b / 2, c, e / 2], [d / 2, e / 2, f]])
    # Undo the normalisation: p_n = T p with T = [[s, 0, -s m0], [0, s, -s m1], [0, 0, 1]].
    tm = np.array([[s, 0, -s * m[0]], [0, s, -s * m[1]], [0, 0, 1.0]])
    q = tm.T @ qn @ tm
    return q / np.linalg.norm(q)


def camera_for(scene: Scene, focal_px=None, focal_px_prior=None, **kw) -> CameraModel:
    """CameraModel of the synthetic image (principal point at the centre, square pixels)."""
    return CameraModel(cx=CX, cy=CY, fy_over_fx=scene.fy_over_fx, focal_px=focal_px,
                       focal_px_prior=focal_px_prior, **kw)
