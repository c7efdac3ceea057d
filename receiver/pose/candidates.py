"""Circle pose from image conics at given focal lengths (Chen et al., paper Eqs. 5-16).

For a focal length f a conic's cone Q = K^T C K (camera frame) is eigen-decomposed; a circle of
known radius on that cone has exactly two (normal, centre) solutions in front of the camera.
Everything is vectorised over lamps and focal lengths because the focal search evaluates many.

Frames: normals and centres are in the camera frame (OpenCV: x right, y down, z forward), metres.
The normal returned points from the lamp toward the camera (N . C < 0), i.e. it is the lamp's
emitting normal, world -z.
"""
from __future__ import annotations

import ctypes

import numpy as np

from receiver.native import address, load


def normal_angle(n1: np.ndarray, n2: np.ndarray) -> np.ndarray:
    """Angle (rad) between unit vectors along the last axis, from their chord (accurate near zero,
    where the dot product's arccos is not)."""
    d = n1 - n2
    return 2.0 * np.arcsin(np.minimum(0.5 * np.sqrt(np.sum(d * d, axis=-1)), 1.0))


def _contiguous(conics_px, focal_px):
    c = np.ascontiguousarray(np.asarray(conics_px, dtype=float).reshape(-1, 3, 3))
    f = np.ascontiguousarray(np.atleast_1d(np.asarray(focal_px, dtype=float)))
    return c, f


def cone_stack(conics_px: np.ndarray, focal_px, cx: float, cy: float, fy_over_fx: float = 1.0) -> np.ndarray:
    """Cones K^T C K / f^2 (camera frame), shape (m, n, 3, 3), of m conics (m, 3, 3) for n focal
    lengths, scaled to unit norm and signed so that their signature is (+, +, -): that of a real
    ellipse whose 2x2 block is positive definite (K^T C K keeps it for every f). The 1/f^2 keeps
    entries O(1) (conditioning of the eigen-decomposition)."""
    c, f = _contiguous(conics_px, focal_px)
    out = np.empty((len(c), len(f), 3, 3))
    _CONES.cone_stack(address(c), len(c), address(f), len(f), float(cx), float(cy), float(fy_over_fx),
                      address(out))
    return out


def circle_candidates(conics_px: np.ndarray, focal_px, cx: float, cy: float, radii_m,
                      fy_over_fx: float = 1.0, normals_only: bool = False):
    """Both circle solutions of each conic for each focal length.

    ``conics_px``: (m, 3, 3) or one (3, 3); ``radii_m``: (m,) or a scalar; ``focal_px``: (n,) or a
    scalar. Returns (normals_c, centres_c), each (m, n, 2, 3), camera frame: candidate j of conic
    i at focal length k is [i, k, j] (centres_c is None if ``normals_only``).  Which candidate
    is j = 0 follows the eigenvectors' signs: users tell them apart by geometry.

    Each cone (cone_stack) has eigenvalues lambda3 < 0 < lambda2 <= lambda1, which is what makes
    the formulas valid for any conic scale or sign.  Its eigenvectors of the largest and smallest
    eigenvalue, scaled, are a and b: the normal is a - b and the centre's direction (unscaled)
    p a - q b (p, q = lambda3 / lambda2, lambda1 / lambda2); with a . b = 0 their dot product is
    positive (lambda2 (lambda1 - lambda3) / (lambda2 den) = 1 times the scale).  Both signs of a
    are distinct circles; the other two sign choices are the same circle mirrored through the
    optical centre: the one in front of the camera is kept, and so the normal toward the camera
    (N . C < 0).  The centre lies at r lambda2 / sqrt(-lambda1 lambda3) along its direction.

    In C (cones.c), the eigen-decomposition too (cyclic Jacobi): a focal search asks for
    hundreds of small stacks, where numpy's per-call cost (eigh's included) was most of the time.
    """
    c, f = _contiguous(conics_px, focal_px)
    m, n = len(c), len(f)
    radii = np.asarray(radii_m, dtype=float).reshape(-1)
    radii = np.ascontiguousarray(radii) if len(radii) == m else np.full(m, radii[0])
    nrm = np.empty((m, n, 2, 3))
    ctr = None if normals_only else np.empty((m, n, 2, 3))
    _CONES.circle_candidates(address(c), m, address(f), n, float(cx), float(cy), float(fy_over_fx),
                             address(radii), address(nrm), None if ctr is None else address(ctr))
    return nrm, ctr


_CONES = load("cones", __file__)
_CONES.cone_stack.restype = None
_CONES.cone_stack.argtypes = [ctypes.c_void_p, ctypes.c_long, ctypes.c_void_p, ctypes.c_long, ctypes.c_double,
                              ctypes.c_double, ctypes.c_double, ctypes.c_void_p]
_CONES.circle_candidates.restype = None
_CONES.circle_candidates.argtypes = [ctypes.c_void_p, ctypes.c_long, ctypes.c_void_p, ctypes.c_long, ctypes.c_double,
                                     ctypes.c_double, ctypes.c_double, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
