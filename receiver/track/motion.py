"""The camera's motion during one frame's readout, undone on a lamp's edge points.

A rolling shutter exposes readout line l at t + (l - l_mid) * row_time (lines in time order,
``CameraProfile.in_time_order``; t is the frame time, the middle line's): at walking speed the
camera moves centimetres and turns degrees within one frame, so the two lamps (and the two
sides of one lamp) are seen from different poses.  With the camera's velocity and rate of
turn (from the track), each edge point is moved to where the camera at t would have seen it:
its ray from the pose of its own line meets the lamp's plane (horizontal, at the database
height; a fraction of a degree of tilt changes nothing here), and that point is projected
from the pose at t.  The corrected points give the corrected conic.

Frames: world and camera as in docs/conventions.md; pixels are undistorted (ideal) pixels.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..camera.profile import CameraProfile
from ..geometry.attitude import rotation_from_euler, rotations_from_euler
from ..image.ellipse import FitError, fit_ellipse_direct
from ..pose import LampObservation


@dataclass(frozen=True)
class Motion:
    """The camera at the frame time: ``position_m`` (3, world), ``euler_rad`` (pitch, roll,
    azimuth), their rates ``velocity_m_s`` (world) and ``euler_rate_rad_s``."""

    position_m: np.ndarray
    euler_rad: np.ndarray
    velocity_m_s: np.ndarray
    euler_rate_rad_s: np.ndarray

    def angular_velocity(self) -> np.ndarray:
        """omega (rad/s, world frame): R(t + h) ~ exp([omega h]x) R(t)."""
        h = 1e-3
        R0 = rotation_from_euler(*self.euler_rad)
        R1 = rotation_from_euler(*(self.euler_rad + h * self.euler_rate_rad_s))
        return _log_rotation(R1 @ R0.T) / h


@dataclass(frozen=True)
class PosePath:
    """The camera's pose around one frame from a track: ``position`` and ``euler`` are functions
    of time (s, array) -> (n, 3) (world m; pitch, roll, azimuth rad), e.g. cubic splines through
    the tracked poses of the frames around it; ``t_s`` the frame's time.  A call gives
    (positions (n, 3), R_world_from_camera (n, 3, 3)) at dt (array) from the frame time, for
    :func:`undo_motion`.  Unlike Motion's constant rates it follows a turn that speeds up or
    slows down within the frame (a wrist flick turns at ~40 rad/s^2): a spline through the
    poses of the frames around it gives the outline to ~0.02 px where constant rates leave
    0.1-0.4 px."""

    position: object
    euler: object
    t_s: float

    def __call__(self, dt):
        t = self.t_s + np.atleast_1d(np.asarray(dt, float))
        return np.asarray(self.position(t)), rotations_from_euler(np.asarray(self.euler(t)))


def _log_rotation(R: np.ndarray) -> np.ndarray:
    angle = np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2
    return w if angle < 1e-9 else w * angle / np.sin(angle)


def _rotate(omega_dt: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """exp([omega_dt_i]x) @ vectors_i for (n, 3) rotation vectors (Rodrigues, vectorised)."""
    angle = np.linalg.norm(omega_dt, axis=1, keepdims=True)
    axis = np.divide(omega_dt, angle, out=np.zeros_like(omega_dt), where=angle > 0)
    c, s = np.cos(angle), np.sin(angle)
    return vectors * c + np.cross(axis, vectors) * s + axis * np.sum(axis * vectors, axis=1, keepdims=True) * (1 - c)


def line_times(points_px: np.ndarray, camera: CameraProfile) -> np.ndarray:
    """Exposure time (s) of each pixel's readout line relative to the frame time (the middle
    line's), for (N, 2) pixels (u, v)."""
    line = points_px[:, 1] if camera.readout_axis == "rows" else points_px[:, 0]
    n = camera.n_lines
    order = (n - 1 - line) if camera.readout_reversed else line
    return (order - 0.5 * (n - 1)) * camera.row_time_s


def undo_motion(points_px: np.ndarray, plane_z_m: float, motion, K: np.ndarray,
                camera: CameraProfile) -> np.ndarray:
    """(N, 2) ideal pixels of points on the plane z = ``plane_z_m`` (world), each seen at its
    line's time, -> where the camera at the frame time sees them.  ``motion``: a Motion
    (constant velocity and rate about the frame time) or a function dt (s, array) -> (positions
    (n, 3), R_world_from_camera (n, 3, 3)) with the pose at dt = 0 the frame's."""
    dt = line_times(points_px, camera)
    rays = np.column_stack([points_px, np.ones(len(points_px))]) @ np.linalg.inv(K).T
    if isinstance(motion, Motion):
        R = rotation_from_euler(*motion.euler_rad)
        p0 = motion.position_m
        rays_world = _rotate(motion.angular_velocity()[None, :] * dt[:, None], rays @ R.T)
        centres = p0[None, :] + motion.velocity_m_s[None, :] * dt[:, None]
    else:
        P, Rs = motion(np.r_[0.0, dt])
        p0, R = P[0], Rs[0]
        rays_world = np.einsum("nij,nj->ni", Rs[1:], rays)
        centres = P[1:]
    motion_p0 = p0
    scale = (plane_z_m - centres[:, 2:3]) / rays_world[:, 2:3]
    cam = (centres + scale * rays_world - motion_p0) @ R       # R^T (X - p), row-wise
    px = cam @ K.T
    return px[:, :2] / px[:, 2:3]


def undo_image_motion(points_px: np.ndarray, image_path, camera: CameraProfile) -> np.ndarray:
    """(N, 2) pixels of a lamp moving across the image, each seen at its line's time, -> where
    they are at the frame time.  ``image_path``: (2,) velocity (px/s, u and v), or (3, 2)
    polynomial coefficients of the lamp's image position in time relative to the frame time
    (c0 + c1 dt + c2 dt^2): a turn that speeds up or slows down within the frame.  The lamp's
    image moves as a whole, which needs neither f nor the camera's pose."""
    dt = line_times(points_px, camera)[:, None]
    c = np.atleast_2d(np.asarray(image_path, float))
    if len(c) == 1:
        return points_px - dt * c[0][None, :]
    return points_px - (dt * c[1][None, :] + dt ** 2 * c[2][None, :])


def image_path_through(times_s, centres_px) -> np.ndarray:
    """(3, 2) coefficients of the quadratic through three (time s, centre px) samples of one
    lamp's image (times relative to the frame time), for :func:`undo_image_motion`."""
    (t0, t1, t2), (p0, p1, p2) = (float(t) for t in times_s), np.asarray(centres_px, float)
    # Newton's divided differences, on floats: a 3 x 3 solve's call costs more than this
    d01, d12 = (p1 - p0) / (t1 - t0), (p2 - p1) / (t2 - t1)
    c2 = (d12 - d01) / (t2 - t0)
    c1 = d01 - c2 * (t0 + t1)
    return np.array([p0 - c1 * t0 - c2 * t0 * t0, c1, c2])


def correct_observation(obs: LampObservation, motion: Motion | None, K: np.ndarray | None,
                        camera: CameraProfile, image_path=None) -> LampObservation:
    """The lamp as the camera at the frame time would see it: edge points moved by
    :func:`undo_motion` (or, given ``image_path`` instead of a motion, :func:`undo_image_motion`)
    and the conic refitted to them (unchanged if the refit fails).  ``obs.conic_px`` is taken
    to be the direct fit of its edge points, as every ``fit_lamp`` outline is (the direct fit is
    similarity-invariant, so a camera at rest gets its conic back to rounding)."""
    if obs.edge_points_px is None or len(obs.edge_points_px) < 6:
        return obs
    seen = np.asarray(obs.edge_points_px, float)
    if motion is not None:
        points = undo_motion(seen, float(obs.center_world_m[2]), motion, K, camera)
    else:
        points = undo_image_motion(seen, image_path, camera)
    if not np.all(np.isfinite(points)):           # a ray parallel to the lamp's plane
        return obs
    try:
        conic = fit_ellipse_direct(points)
    except (FitError, np.linalg.LinAlgError):
        return obs
    return replace(obs, conic_px=conic, edge_points_px=points)
