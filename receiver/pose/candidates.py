"""Circle pose from image conics at given focal lengths (Chen et al., paper Eqs. 5-16).

For a focal length f a conic's cone Q = K^T C K (camera frame) is eigen-decomposed; a circle of
known radius on that cone has exactly two (normal, centre) solutions in front of the camera.
Everything is vectorised over lamps and focal lengths because the focal search evaluates many.

Frames: normals and centres are in the camera frame (OpenCV: x right, y down, z forward), metres.
The normal returned points from the lamp toward the camera (N . C < 0), i.e. it is the lamp's
emitting normal, world -z.
"""
from __future__ import annotations

import numpy as np


def normal_angle(n1: np.ndarray, n2: np.ndarray) -> np.ndarray:
    """Angle (rad) between unit vectors along the last axis, from their chord (accurate near zero,
    where the dot product's arccos is not)."""
    d = n1 - n2
    return 2.0 * np.arcsin(np.minimum(0.5 * np.sqrt(np.sum(d * d, axis=-1)), 1.0))


def cone_stack(conics_px: np.ndarray, focal_px, cx: float, cy: float, fy_over_fx: float = 1.0) -> np.ndarray:
    """Cones K^T C K / f^2 (camera frame), shape (m, n, 3, 3), of m conics (m, 3, 3) for n focal
    lengths, scaled to unit norm and signed so that their signature is (+, +, -): that of a real
    ellipse whose 2x2 block is positive definite (K^T C K keeps it for every f). The 1/f^2 keeps
    entries O(1) (eigh conditioning)."""
    f = np.atleast_1d(np.asarray(focal_px, dtype=float))
    c = np.asarray(conics_px, dtype=float).reshape(-1, 3, 3)
    c = 0.5 * (c + c.transpose(0, 2, 1))
    sign = np.copysign(1.0, c[:, 0, 0] + c[:, 1, 1])
    c = c * (sign / np.sqrt(np.sum(c * c, axis=(1, 2))))[:, None, None]
    # K / f = diag(1, a, 0) + (1 / f) [[0, 0, cx], [0, 0, cy], [0, 0, 1]].
    k = (np.array([[1.0, 0.0, 0.0], [0.0, fy_over_fx, 0.0], [0.0, 0.0, 0.0]])
         + (1.0 / f)[:, None, None] * np.array([[0.0, 0.0, cx], [0.0, 0.0, cy], [0.0, 0.0, 1.0]]))
    return k.transpose(0, 2, 1)[None] @ c[:, None] @ k[None]


_S2 = np.array([1.0, -1.0])[:, None]      # the two sign choices that are distinct circles


def circle_candidates(conics_px: np.ndarray, focal_px, cx: float, cy: float, radii_m,
                      fy_over_fx: float = 1.0, normals_only: bool = False):
    """Both circle solutions of each conic for each focal length.

    ``conics_px``: (m, 3, 3) or one (3, 3); ``radii_m``: (m,) or a scalar; ``focal_px``: (n,) or a
    scalar. Returns (normals_c, centres_c), each (m, n, 2, 3), camera frame: candidate j of conic
    i at focal length k is [i, k, j] (centres_c is None if ``normals_only``).
    The cone's eigenvalues are lambda3 < 0 < lambda2 <= lambda1 (cone_stack fixes its sign),
    which is what makes the formulas valid for any conic scale or sign.
    """
    w, v = np.linalg.eigh(cone_stack(conics_px, focal_px, cx, cy, fy_over_fx))
    l3, l2, l1 = w[..., 0], w[..., 1], w[..., 2]
    den = l1 - l3
    # lambda1 - lambda2 goes slightly negative from rounding for a circle seen head-on.
    a = (np.sqrt(np.maximum((l1 - l2) / den, 0.0))[..., None] * v[..., :, 2])[..., None, :] * _S2
    b = (np.sqrt(np.maximum((l2 - l3) / den, 0.0))[..., None] * v[..., :, 0])[..., None, :]
    # Normal a - b and the centre's direction (unscaled); with a . b = 0 their dot product is
    # positive (lambda2 (lambda1 - lambda3) / (lambda2 den) = 1 times the scale). The other two
    # sign choices are the same circle mirrored through the optical centre: keep the one in
    # front of the camera, and so the normal toward the camera (N . C < 0).
    p, q = (l3 / l2)[..., None, None], (l1 / l2)[..., None, None]
    side = np.copysign(1.0, p * a[..., 2:] - q * b[..., 2:])
    nrm = side * (b - a)
    if normals_only:
        return nrm, None
    ctr = p * a - q * b
    radii = np.asarray(radii_m, dtype=float).reshape(-1, 1)
    z0 = radii * l2 / np.sqrt(np.maximum(-l1 * l3, 1e-300))
    return nrm, (side * ctr) * z0[..., None, None]
