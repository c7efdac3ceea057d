"""Image conics of circular lamps.

A conic is a symmetric 3x3 matrix Q with p^T Q p = 0 for homogeneous pixel points
p = (u, v, 1), (u, v) in pixels with (0, 0) at the centre of the top-left pixel.
Camera frame: OpenCV's (x right, y down, z along the optical axis), metres.
"""
from __future__ import annotations

import ctypes
import math

import numpy as np

from ..native import address, load


def intrinsic_matrix(focal_px: float, cx: float, cy: float, fy_over_fx: float = 1.0) -> np.ndarray:
    """Pinhole K mapping camera-frame directions to homogeneous pixels (no skew)."""
    return np.array([[focal_px, 0.0, cx], [0.0, focal_px * fy_over_fx, cy], [0.0, 0.0, 1.0]])


def circle_cone(center_c: np.ndarray, normal_c: np.ndarray, radius_m: float) -> np.ndarray:
    """Cone Q (camera frame) through the optical centre and a circle.

    ``center_c`` (m) and unit ``normal_c`` are in the camera frame.  A direction x lies
    on the cone when x^T Q x = 0: the ray hits the circle's plane at d*x/(n.x), d = n.C,
    and |d*x - (n.x) C|^2 = r^2 (n.x)^2 there.
    """
    c = np.asarray(center_c, dtype=float)
    n = np.asarray(normal_c, dtype=float)
    n = n / np.linalg.norm(n)
    d = n @ c
    q = d * d * np.eye(3) - d * (np.outer(c, n) + np.outer(n, c)) + (c @ c - radius_m**2) * np.outer(n, n)
    return q


def circle_conic(center_c, normal_c, radius_m: float, K: np.ndarray) -> np.ndarray:
    """Image conic (pixels) of a circle given in the camera frame, normalised to unit Frobenius norm."""
    k_inv = np.linalg.inv(K)
    q = k_inv.T @ circle_cone(center_c, normal_c, radius_m) @ k_inv
    q = 0.5 * (q + q.T)
    return q / np.linalg.norm(q)


def is_real_ellipse(q: np.ndarray) -> bool:
    """Whether the conic q (3, 3, any scale or sign) is a real ellipse: its quadratic part is
    definite and the conic's value at the centre, det(q) / det(q[:2, :2]), has the opposite
    sign (the test conic_to_ellipse makes, without its decomposition)."""
    (a, b, d), (b2, c, e), (d2, e2, f) = np.asarray(q, dtype=float).tolist()
    b, d, e = 0.5 * (b + b2), 0.5 * (d + d2), 0.5 * (e + e2)
    det2 = a * c - b * b
    det3 = a * (c * f - e * e) - b * (b * f - e * d) + d * (b * e - c * d)
    return det2 > 0 and (a + c) * det3 < 0


def conic_centre_value(q: np.ndarray) -> tuple[float, float, float] | None:
    """(u, v, value): the centre of conic q (3, 3, any scale or sign) and q's value there; None
    if its quadratic part is singular (no centre).  On Python floats: called for every outline
    several times per frame, where numpy's 2x2 solve costs ten times the arithmetic."""
    (a, b, d), (b2, c, e), (d2, e2, f) = np.asarray(q, dtype=float).tolist()
    b, d, e = 0.5 * (b + b2), 0.5 * (d + d2), 0.5 * (e + e2)
    det2 = a * c - b * b
    if det2 == 0:
        return None
    u = (b * e - c * d) / det2
    v = (b * d - a * e) / det2
    # the full form: stationary at the centre, so the centre's rounding does not reach it
    # (d u + e v + f would lose digits far from the origin)
    return u, v, a * u * u + 2.0 * b * u * v + c * v * v + 2.0 * (d * u + e * v) + f


def conic_to_ellipse(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(centre_px (2,), semi_axes_px (major, minor), angle_rad of the major axis from +u toward +v).

    Raises ValueError if ``q`` is not a real ellipse.
    """
    u, v, major, minor, angle = ellipse_parameters(q)
    return np.array([u, v]), np.array([major, minor]), angle


def ellipse_parameters(q: np.ndarray) -> tuple[float, float, float, float, float]:
    """conic_to_ellipse as five Python floats: (u, v, major, minor, angle_rad)."""
    (a, b, _), (b2, c, _), _ = np.asarray(q, dtype=float).tolist()
    b = 0.5 * (b + b2)
    det2 = a * c - b * b
    if det2 <= 0:
        raise ValueError("conic is not an ellipse")
    u, v, k = conic_centre_value(q)
    p, r, s = -a / k, -b / k, -c / k       # the quadratic part scaled to 1 on the outline
    large = 0.5 * (p + s) + math.hypot(0.5 * (p - s), r)
    small = det2 / (k * k) / large         # the product of the two: no cancellation when elongated
    if large <= 0 or small <= 0:
        raise ValueError("conic is imaginary (no real points)")
    # the major axis is the eigenvector of the smaller eigenvalue, a quarter turn from the larger's
    angle = (0.5 * math.atan2(2.0 * r, p - s) + 0.5 * math.pi) % math.pi
    return u, v, 1.0 / math.sqrt(small), 1.0 / math.sqrt(large), angle


def ellipse_to_conic(centre_px, semi_axes_px, angle_rad: float) -> np.ndarray:
    """Inverse of ``conic_to_ellipse``, normalised to unit Frobenius norm (on Python floats: a
    tracked lamp's predicted outline every frame)."""
    cu, cv = float(centre_px[0]), float(centre_px[1])
    ia, ib = 1.0 / float(semi_axes_px[0]) ** 2, 1.0 / float(semi_axes_px[1]) ** 2
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    # R diag(1/a^2, 1/b^2) R^T, R the turn by the angle
    a11, a12, a22 = c * c * ia + s * s * ib, c * s * (ia - ib), s * s * ia + c * c * ib
    b1, b2 = -(a11 * cu + a12 * cv), -(a12 * cu + a22 * cv)
    f = a11 * cu * cu + 2.0 * a12 * cu * cv + a22 * cv * cv - 1.0
    scale = 1.0 / math.sqrt(a11 * a11 + a22 * a22 + f * f + 2.0 * (a12 * a12 + b1 * b1 + b2 * b2))
    return scale * np.array([[a11, a12, b1], [a12, a22, b2], [b1, b2, f]])


def sampson_distance(q: np.ndarray, points: np.ndarray) -> np.ndarray:
    """First-order geometric distance (pixels, signed: negative inside) of (N, 2) points to the
    conic q (3, 3), in the points' coordinates: p^T q p / (2 |(q p)_{u,v}|), p = (u, v, 1).  In C
    (sampson.c, sampson.h, which the outline fit's kernel shares): every pass of every outline
    and every solve's per-lamp residuals."""
    pts = np.ascontiguousarray(points, dtype=float).reshape(-1, 2)
    q = np.ascontiguousarray(q, dtype=float)
    out = np.empty(len(pts))
    _SAMPSON(address(q), address(pts), len(pts), address(out))
    return out


_SAMPSON = load("sampson", __file__).sampson
_SAMPSON.restype = None
_SAMPSON.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_long, ctypes.c_void_p]
