"""Pitch, roll and azimuth of the camera (paper Eq. 19), see docs/conventions.md.

R_camera_from_world = R_world_from_camera.T = Rz(azimuth) @ Ry(roll) @ Rx(pitch); all angles in
rad, zero = camera looking straight up with image +u along world +x.
"""
from __future__ import annotations

import math

import numpy as np


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(b: float) -> np.ndarray:
    c, s = np.cos(b), np.sin(b)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(g: float) -> np.ndarray:
    c, s = np.cos(g), np.sin(g)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_from_euler(pitch: float, roll: float, azimuth: float) -> np.ndarray:
    """R_world_from_camera for (pitch, roll, azimuth) in rad."""
    return (_rz(azimuth) @ _ry(roll) @ _rx(pitch)).T


def rotations_from_euler(angles: np.ndarray) -> np.ndarray:
    """R_world_from_camera (n, 3, 3) for (n, 3) (pitch, roll, azimuth) in rad, vectorised."""
    a = np.asarray(angles, float).reshape(-1, 3)
    cp, sp = np.cos(a[:, 0]), np.sin(a[:, 0])
    cr, sr = np.cos(a[:, 1]), np.sin(a[:, 1])
    ca, sa = np.cos(a[:, 2]), np.sin(a[:, 2])
    # (Rz Ry Rx)^T written out
    r = np.empty((len(a), 3, 3))
    r[:, 0, 0], r[:, 1, 0], r[:, 2, 0] = ca * cr, ca * sr * sp - sa * cp, ca * sr * cp + sa * sp
    r[:, 0, 1], r[:, 1, 1], r[:, 2, 1] = sa * cr, sa * sr * sp + ca * cp, sa * sr * cp - ca * sp
    r[:, 0, 2], r[:, 1, 2], r[:, 2, 2] = -sr, cr * sp, cr * cp
    return r


def euler_from_rotation(R_world_from_camera: np.ndarray) -> np.ndarray:
    """(pitch, roll, azimuth) in rad from R_world_from_camera (inverse of rotation_from_euler)."""
    r = np.asarray(R_world_from_camera, dtype=float).T.tolist()     # R_camera_from_world = Rz Ry Rx
    roll = -math.asin(min(max(r[2][0], -1.0), 1.0)) if math.isfinite(r[2][0]) else math.nan
    pitch = math.atan2(r[2][1], r[2][2])
    azimuth = math.atan2(r[1][0], r[0][0])
    return np.array([pitch, roll, azimuth])


def tilt_from_rotation(R_world_from_camera: np.ndarray) -> float:
    """Angle (rad) between the optical axis and world +z (0 = looking straight up)."""
    return float(np.arccos(np.clip(np.asarray(R_world_from_camera)[2, 2], -1.0, 1.0)))


def wrap_angle(a):
    """Angle(s) wrapped to (-pi, pi], for comparing Euler angles."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi
