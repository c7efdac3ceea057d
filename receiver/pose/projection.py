"""Forward model: the image conic of a world lamp for a camera pose, and points on a conic.

Used by the least-squares refinement, by the solvers' conic-sampled edge points, and by the
synthetic scenes of the tests (edge-point distances: geometry.conic.sampson_distance).
"""
from __future__ import annotations

import numpy as np

from receiver.geometry.conic import circle_conic, conic_to_ellipse, intrinsic_matrix

LAMP_NORMAL_WORLD = np.array([0.0, 0.0, -1.0])   # lamps face down (docs/conventions.md)


def lamp_conic_px(R_world_from_camera: np.ndarray, position_m: np.ndarray, focal_px: float,
                  cx: float, cy: float, fy_over_fx: float, center_world_m: np.ndarray,
                  radius_m: float) -> np.ndarray:
    """Image conic (pixels, unit Frobenius norm) of a horizontal lamp of centre ``center_world_m``
    (world frame) seen by a camera at ``position_m`` (world) with rotation R_world_from_camera."""
    r_cw = np.asarray(R_world_from_camera).T
    centre_c = r_cw @ (np.asarray(center_world_m, dtype=float) - position_m)
    normal_c = r_cw @ LAMP_NORMAL_WORLD
    return circle_conic(centre_c, normal_c, radius_m, intrinsic_matrix(focal_px, cx, cy, fy_over_fx))


def sample_conic_points(conic_px: np.ndarray, n_points: int, phase_rad: float = 0.0) -> np.ndarray:
    """``n_points`` points (N, 2, pixels) on an ellipse conic, evenly spaced in the ellipse's
    parametric angle starting at ``phase_rad``."""
    centre, (a, b), angle = conic_to_ellipse(conic_px)
    t = phase_rad + 2.0 * np.pi * np.arange(n_points) / n_points
    c, s = np.cos(angle), np.sin(angle)
    x, y = a * np.cos(t), b * np.sin(t)
    return np.column_stack([centre[0] + c * x - s * y, centre[1] + s * x + c * y])


def ellipse_perimeter_px(conic_px: np.ndarray) -> float:
    """Perimeter (pixels) of an ellipse conic (Ramanujan's approximation, ample here)."""
    _, (a, b), _ = conic_to_ellipse(conic_px)
    h = ((a - b) / (a + b)) ** 2
    return float(np.pi * (a + b) * (1 + 3 * h / (10 + np.sqrt(4 - 3 * h))))
