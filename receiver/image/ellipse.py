"""Sub-pixel lamp outlines through rolling-shutter stripes, and the decoder's row profile.

The stripes run along the readout lines, and every pixel of one line shares that line's
exposure window, so along a line the lamp is just a bright chord whose brightness is
scaled by the line's on-fraction.  Each *lit* line therefore crosses the outline at two
sub-pixel points: where the line's values pass half-way between the local background
and the lamp's level at its rim (linear interpolation between the two pixel centres that
bracket that level).  Both levels are sampled on the line at fixed distances *along the
outline's normal*: the background 4..10 px outside the guessed edge, the rim level 3..5 px
inside each candidate position (or up to 0.3 of the half chord on a small lamp), and both are
extrapolated to the edge with slopes measured on the lamp itself (inside: the diffuser's
falloff toward its rim; outside: the veiling glare).  Otherwise the points near the caps
(where the outline runs obliquely to the lines) come out too far out and all points too far
in, a shape and size bias of 0.02-0.04 px that dominated the pose error
(scripts/calibrate_sigma.py).  Of the positions that pass half of their own level, the
outermost is the edge (receiver.image.edges, in C): the outline does not depend on what
lies further in (a hotspot 8x the rim, an LED ring at 0.6-0.85 radii, a bulb's saturated
core).  An outline that still ends
well inside where its lines' light does is refused (FitError): no outline is better than one
on the hotspot.  Dark and half-lit lines are skipped.  The points are then fitted with a
Hartley-normalised Halir–Flusser direct ellipse fit.

Why not contours: ``findContours`` returns centres of boundary pixels, which sit about
half a pixel inside the half-level isophote and shrink both semi-axes by ~0.47 px; and a
closed blob's outline follows the stripes, not the lamp.

Coordinates: pixels, (0, 0) at the centre of the top-left pixel, u right, v down.
Internally a region is handled in *readout coordinates* (line, across): for
``readout_axis='rows'`` line = v and across = u; for ``'columns'`` line = u, across = v.
Intensities are DN (0..255), linearised first if the JPEG carries a display gamma.
"""
from __future__ import annotations

import ctypes
import math
from dataclasses import dataclass, field
from statistics import NormalDist

import cv2
import numpy as np

from ..geometry.conic import (conic_centre_value, conic_to_ellipse, ellipse_parameters, ellipse_to_conic,
                              sampson_distance)
from ..native import address, load
from .edges import (Region, edge_lines, edge_roughness, first_pass_chords, linear_levels,
                    predicted_chords)

_SWAP = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


class FitError(ValueError):
    """Not enough good edge points to fit a lamp outline."""


# ---------------------------------------------------------------- conic fitting

def fit_ellipse_direct(points: np.ndarray) -> np.ndarray:
    """Direct least-squares ellipse (Fitzgibbon 1999, Halir & Flusser 1998) through (N, 2) points.

    Points are centred and scaled to RMS distance sqrt(2) first (Hartley), which keeps the
    scatter matrices well conditioned for 100+ px ellipses.  Returns the conic (3x3) in the
    points' coordinates, negative inside, unit Frobenius norm.  FitError if N < 6 or degenerate.

    In C (conic_fit.c: a dozen fits per frame, each tens of numpy calls in Python): the reduced
    3x3 problem's eigenvalues are the roots of its characteristic cubic (trigonometric form)
    and each eigenvector the largest cross product of two rows of m - lambda I; numpy's general
    eigensolver is kept for the rare problem without three distinct real roots.
    """
    pts = np.ascontiguousarray(points, dtype=float).reshape(-1, 2)
    if len(pts) < 6:
        raise FitError(f"need at least 6 edge points, got {len(pts)}")
    q, aux = np.empty(9), np.empty(21)
    status = _FIT(address(pts), len(pts), address(q), address(aux))
    if status == 1:
        evals, evecs = np.linalg.eig(aux[:9].reshape(3, 3))
        evecs = np.real(evecs)
        ok = [(abs(evals[j].real), j) for j in range(3)
              if 4 * evecs[0, j] * evecs[2, j] - evecs[1, j] ** 2 > 0]
        if ok:
            a1 = np.ascontiguousarray(evecs[:, min(ok)[1]])
            _FROM_REDUCED(address(a1), address(aux), address(q))
            status = 0
        else:
            status = -2
    if status == -1:
        raise FitError("degenerate edge points")
    if status != 0:
        raise FitError("no ellipse fits the edge points")
    return q.reshape(3, 3)


_CONIC_FIT = load("conic_fit", __file__)
_FIT = _CONIC_FIT.fit_conic
_FIT.restype = ctypes.c_int
_FIT.argtypes = [ctypes.c_void_p, ctypes.c_long, ctypes.c_void_p, ctypes.c_void_p]
_FROM_REDUCED = _CONIC_FIT.conic_from_reduced
_FROM_REDUCED.restype = None
_FROM_REDUCED.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
_INLIERS = _CONIC_FIT.inliers
_INLIERS.restype = ctypes.c_long
_INLIERS.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_long, ctypes.c_double, ctypes.c_void_p]


def normalise_conic(q: np.ndarray) -> np.ndarray:
    """``q`` symmetrised, scaled to unit Frobenius norm and signed negative inside."""
    return shifted_conic(q, 0.0, 0.0)


def shifted_conic(q: np.ndarray, du: float, dv: float, swap: bool = False) -> np.ndarray:
    """normalise_conic of the curve q in coordinates x' = x - (du, dv) (T^T q T, T the shift by
    (du, dv)); ``swap``: then with its two coordinates exchanged.  On Python floats: every pass
    of every outline moves a conic between the image and its region a few times, where the
    3 x 3 matrix products and the norm's call cost five times the arithmetic."""
    (a, b, d), (b2, c, e), (d2, e2, f) = np.asarray(q, dtype=float).tolist()
    b, d, e = 0.5 * (b + b2), 0.5 * (d + d2), 0.5 * (e + e2)
    if du or dv:
        # the new constant term is q's value at (du, dv)
        f = a * du * du + 2.0 * b * du * dv + c * dv * dv + 2.0 * (d * du + e * dv) + f
        d, e = a * du + b * dv + d, b * du + c * dv + e
    if swap:
        a, c, d, e = c, a, e, d
    scale = 1.0 / math.sqrt(a * a + c * c + f * f + 2.0 * (b * b + d * d + e * e))
    det2 = a * c - b * b
    if det2 != 0:
        u, v = (b * e - c * d) / det2, (b * d - a * e) / det2
        if a * u * u + 2.0 * b * u * v + c * v * v + 2.0 * (d * u + e * v) + f > 0:
            scale = -scale
    return scale * np.array([[a, b, d], [b, c, e], [d, e, f]])


def inliers(q: np.ndarray, points: np.ndarray, outlier_px: float) -> np.ndarray:
    """Mask (N,) of the (N, 2) points within max(``outlier_px``, 4 robust sigma) px of conic
    q, the sigma being 1.4826 x the median absolute deviation of their Sampson distances (in C,
    conic_fit.c: one call where it was eight numpy calls, every pass of every outline)."""
    pts = np.ascontiguousarray(points, dtype=float).reshape(-1, 2)
    q = np.ascontiguousarray(q, dtype=float)
    keep = np.empty(len(pts), dtype=np.bool_)
    if _INLIERS(address(q), address(pts), len(pts), float(outlier_px), address(keep)) < 0:
        raise MemoryError("inliers: out of memory")
    return keep


def _upper_quartile(x: np.ndarray) -> float:
    """The 75th percentile of a non-empty 1-D array, rounded down to one of its values."""
    k = int(0.75 * (len(x) - 1))
    return float(np.partition(x, k)[k])


def _median(x: np.ndarray):
    """``np.median`` of a non-empty 1-D float array: the same value (NaN if it holds one) in
    the same dtype, for a fifth of the time (on a few hundred values np.median's generic
    handling of axes costs four times its partition)."""
    h = len(x) // 2
    odd = len(x) % 2
    part = np.partition(x, [h, -1] if odd else [h - 1, h, -1])
    if np.isnan(part[-1]):
        return part[-1]
    return part[h] if odd else (part[h - 1] + part[h]) / 2


def _chord(q: np.ndarray, line: np.ndarray):
    """Across-coordinates (lo, hi) where readout line y = ``line`` meets conic q
    (in (across, line) coordinates); NaN where it misses."""
    a = q[0, 0]
    b = 2 * (q[0, 1] * line + q[0, 2])
    c = q[1, 1] * line ** 2 + 2 * q[1, 2] * line + q[2, 2]
    disc = b * b - 4 * a * c
    root = np.sqrt(np.where(disc > 0, disc, np.nan))
    lo, hi = (-b - root) / (2 * a), (-b + root) / (2 * a)
    return np.minimum(lo, hi), np.maximum(lo, hi)


def _line_extent(q: np.ndarray) -> tuple[float, float]:
    """(min, max) line coordinate of the ellipse q (in (across, line) coordinates)."""
    _, v, half = _centre_half_height(q)
    return v - half, v + half


# ---------------------------------------------------------------- edge points

def _chord_sums(integral: np.ndarray, rows: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Sum of each row's values over across-indices lo..hi-1, from the region's integral."""
    return integral[rows + 1, hi] - integral[rows, hi] - integral[rows + 1, lo] + integral[rows, lo]


@dataclass
class EdgeStats:
    lines_lit: int = 0
    lines_total: int = 0
    plateau_dn: float = float("nan")
    background_dn: float = float("nan")
    saturated_fraction: float = 0.0
    # (plateau, background) DN of the last pass's good points; the levels above are their
    # medians, taken once after the last pass (fit_lamp) rather than after every pass
    edge_levels: tuple | None = None
    # (rows, left, right, offset) of the first pass's lines with light on them (lit or partly
    # exposed): where each comes back near the background on either side (NaN: that side is
    # cut off), and how far outside the rim (px) that is expected to be
    lit_extent: tuple | None = None
    # (median, 90th percentile) of edges.body_ratio beside the last pass's chords
    body: tuple = (0.0, 0.0)


# The first pass's rule (its constants are in edges.c): a row's edge guess is where it falls
# within FIRST_PASS_FRACTION (5 %) of its centre level of the background: a centre 8x the rim
# (luminaire hotspot) and a 30 % diffuser falloff leave the rim at ~9 % of the centre, and 5 %
# stays below it; or within RIM_FRACTION (30 %) of its rim level (3..9 px inside the chord ends)
# if that is lower: a saturated LED core (a bulb, a luminaire's LED board) is 10-20x the rim,
# and 5 % of it is the rim's own level.  A line's lit chord shorter than MIN_CHORD_SHARE (0.7)
# of the blob's chord there ends at a saturated core that stays lit while the rim is OFF (a core
# is at most ~0.35 of the lamp's radius; its blooming edge makes it ~0.5 of a 20-50 px bulb's,
# whose lines then looked lit at the core's level).


def _edge_pass(reg: Region, q_local: np.ndarray | None, centre_local, blob_lines, *,
               lit_fraction: float, min_contrast_dn: float, cap_fraction: float,
               half_window: int, stats: EdgeStats, resample: bool = False,
               blob_q: np.ndarray | None = None, max_lines: int | None = None, near_rim: bool = False,
               body_cap: float = 0.0) -> np.ndarray:
    """Edge points (N, 2) as (across, line) array indices, from one pass over the region.

    Without ``q_local`` (first pass) every row is searched outward from ``centre_local``;
    with it, the previous fit predicts where each row's chord ends (``blob_q``: the detected
    blob's ellipse, for the first pass: see edges.first_pass_chords).  Both ends of all rows
    are handled as one batch: the left ends (rising, inward +1), then the right ends.
    ``resample``: the levels are taken again beside the crossings found (not the guesses)
    and the crossings searched again within 3 px: what a second pass would give, when the
    guesses were a few px off, without predicting the chords again.  ``max_lines``: at most
    this many of the lit lines, spread evenly over them, are searched.  ``near_rim``,
    ``body_cap``: as edges.edge_lines.
    """
    if q_local is None:
        rows, guess_l, guess_r, interior, threshold = first_pass_chords(reg, blob_lines, centre_local[0],
                                                                        min_contrast_dn, blob_q=blob_q)
    else:
        rows, guess_l, guess_r, interior = predicted_chords(reg, q_local, cap_fraction)
    stats.lines_total = len(rows)
    if q_local is None and len(rows):
        # how far outside the rim the guesses land: where a blurred edge (PSF ~1 px) has fallen
        # to the threshold's share of the rim level (1.6 px at the default preset's 5 %, 0.5 px
        # at a dim rim's 30 %), to the nearest pixel boundary
        share = min(max(float(_median(threshold / interior)), 0.02), 0.5)
        stats.lit_extent = (rows, guess_l, guess_r, NormalDist().inv_cdf(1.0 - share))
    # Lit rows: within lit_fraction of the brightest rows nearby (the envelope follows the
    # diffuser falloff and the short chords near the caps).  Half the chord bounds how deep a
    # small lamp's plateau is sampled, in the first pass too: else a hotspot 3..9 px in puts the
    # half-level on it and the next passes stay there.
    pts, plateau, background, stats.lines_lit, stats.body = edge_lines(
        reg, rows, guess_l, guess_r, interior, q_local, lit_fraction=lit_fraction,
        min_contrast_dn=min_contrast_dn, max_lines=max_lines, half_window=half_window, resample=resample,
        near_rim=near_rim, body_cap=body_cap)
    if len(pts):
        stats.edge_levels = (plateau, background)
    return pts


# ---------------------------------------------------------------- public API

@dataclass
class EllipseFit:
    """A lamp outline (pixels, (0, 0) at the centre of the top-left pixel).

    ``conic``: 3x3, ideal (undistorted) pixels, negative inside, unit Frobenius norm.
    ``centre_px``, ``semi_axes_px`` (major, minor), ``angle_rad`` (major axis from +u toward +v).
    ``edge_points_px``: (N, 2) undistorted points the fit used.  ``rms_px``: RMS Sampson
    distance of those points.  ``conic_image``: the same fit in the raw (distorted) image,
    used to sample the lamp's pixels.  ``saturated``: the plateau next to the edge is
    clipped, so the half-level and hence the outline are biased outward.  ``roughness``: how
    far the edge points lie off the outline against their noise (about 1-2 for a rim's edges;
    over MAX_ROUGHNESS: flagged ROUGH_FLAG, not the rim).  ``refits``: how the edge level was
    taken again, in order ("body_cap": capped at the lamp's body level, "near_rim": 2..3 px in;
    empty: neither was needed or kept).
    """

    conic: np.ndarray
    centre_px: np.ndarray
    semi_axes_px: np.ndarray
    angle_rad: float
    edge_points_px: np.ndarray
    rms_px: float
    conic_image: np.ndarray
    plateau_dn: float
    background_dn: float
    lines_lit: int
    lines_total: int
    saturated: bool
    flags: frozenset = field(default_factory=frozenset)
    roughness: float = math.nan
    refits: tuple = ()
    _image_ellipse: tuple | None = field(default=None, init=False, repr=False, compare=False)

    def image_ellipse(self) -> tuple[np.ndarray, np.ndarray, float]:
        """conic_to_ellipse of ``conic_image`` (raw pixels), computed once: a tracked lamp's
        window, prediction and image velocity all ask for it (the arrays are not to be modified)."""
        if self._image_ellipse is None:
            self._image_ellipse = conic_to_ellipse(self.conic_image)
        return self._image_ellipse


@dataclass
class RowProfile:
    """Mean lamp brightness per readout line, for ``decoder.decode_rows``.

    ``profile[k]``: mean DN minus the local background over the lamp's pixels on readout
    line ``first_line + k`` (inside the fitted outline shrunk by a few pixels);
    ``weights[k]``: how many pixels that mean has.  Lines are in increasing line index (time order
    unless the profile has ``readout_reversed``: CameraProfile.in_time_order).
    """

    profile: np.ndarray
    weights: np.ndarray
    first_line: int
    readout_axis: str
    background_dn: float


def _to_image(points_rc: np.ndarray, reg: Region, readout_axis: str) -> np.ndarray:
    """(across, line) region indices -> image (u, v)."""
    if readout_axis == "rows":
        return points_rc + np.array([reg.c0, reg.l0], dtype=float)
    return points_rc[:, ::-1] + np.array([reg.l0, reg.c0], dtype=float)


def _conic_from_local(q_local: np.ndarray, reg: Region, readout_axis: str) -> np.ndarray:
    """Conic in region (across, line) index coordinates -> conic in image (u, v)."""
    return shifted_conic(q_local, -reg.c0, -reg.l0, swap=readout_axis != "rows")


def _conic_to_local(q_image: np.ndarray, reg: Region, readout_axis: str) -> np.ndarray:
    """Conic in image (u, v) -> conic in region (across, line) index coordinates."""
    if readout_axis == "rows":
        return shifted_conic(q_image, reg.c0, reg.l0)
    return shifted_conic(q_image, reg.l0, reg.c0, swap=True)       # (swapped, then shifted by (c0, l0))


# A fit this close to the outline that guided its pass needs no further pass (fit_lamp);
# from a prediction, whose levels were taken again at the edge found, the shape may be farther.
PREDICTION_TOLERANCE_PX = 0.25
PREDICTED_SHAPE_TOLERANCE_PX = 2.0
# Every this many lines, the chords that put a predicted outline where the lamp is now.
RECENTRE_STEP = 8
# How far (px along a line) the first pass from a predicted outline looks for the edge.
PREDICTED_HALF_WINDOW = 8


def _recentred(reg: Region, q_local: np.ndarray, min_contrast_dn: float) -> np.ndarray:
    """The predicted outline ``q_local`` moved to the lamp's centre in this frame.

    A lamp's image moves tens of px from frame to frame in a swaying hand, but its size and
    shape change by a fraction of a px: the first pass over every RECENTRE_STEP-th line finds
    the centre (its guesses lie 1-2 px outside the edge on both sides, so the centre is
    unbiased), and the predicted shape is kept."""
    u, v, half = _centre_half_height(q_local)
    rows, guess_l, guess_r, _, _ = first_pass_chords(reg, (v - half, v + half), u, min_contrast_dn, RECENTRE_STEP,
                                                     blob_q=q_local)
    both = np.isfinite(guess_l) & np.isfinite(guess_r)
    m = int(np.count_nonzero(both))
    pts = np.empty((2 * m, 2))
    pts[:m, 0], pts[m:, 0] = guess_l[both], guess_r[both]
    pts[:m, 1] = pts[m:, 1] = rows[both]
    found = conic_centre_value(fit_ellipse_direct(pts))
    return shifted_conic(q_local, u - found[0], v - found[1])


def _centre_half_height(q: np.ndarray) -> tuple[float, float, float]:
    """(u, v, h): the centre of the ellipse q and its half extent h along v (q's coordinates);
    FitError if q is not an ellipse."""
    a, b, c = float(q[0, 0]), 0.5 * float(q[0, 1] + q[1, 0]), float(q[1, 1])
    det2 = a * c - b * b
    cv = conic_centre_value(q) if det2 > 0 else None
    h2 = None if cv is None else -cv[2] * a / det2
    if not (h2 is not None and h2 > 0):
        raise FitError("the outline is not an ellipse")
    return cv[0], cv[1], math.sqrt(h2)


def _ellipse_moved_px(qa: np.ndarray, qb: np.ndarray) -> float:
    """About the largest distance (px) between two ellipses' outlines: the change of the
    centre, of either semi-axis, or the turn of the axes times their difference."""
    ua, va, a0, a1, ta = ellipse_parameters(qa)
    ub, vb, b0, b1, tb = ellipse_parameters(qb)
    turn = abs((ta - tb + 0.5 * math.pi) % math.pi - 0.5 * math.pi)
    return max(math.hypot(ua - ub, va - vb), abs(a0 - b0), abs(a1 - b1), turn * abs(a0 - a1))


# The fitted outline may lie at most this far inside where its lines come back near the
# background (the first pass's guesses, beyond the distance they are expected to land outside
# the rim: EdgeStats.lit_extent), as the upper quartile over the ends of the lines with light on
# them: px, or this share of its minor semi-axis if that is more.  Farther in, it is the
# outline of a hotspot, an LED ring or a core inside the lamp (luminaire eval frames, seeds
# 0-1: outlines within 10 % of the truth <= 0.12 of the minor semi-axis (99th percentile);
# outlines on a hotspot, a ring or a core >= 0.18 and >= 1.9 px; default preset, 16-40 px
# across: <= 2.7 px, expected 1.6 + 1.5).
MAX_INSET_PX = 1.5
MAX_INSET_SHARE = 0.15


def _check_lit_extent(q_local: np.ndarray, lit_extent) -> None:
    """FitError if the outline ``q_local`` lies farther inside the lamp's lit extent
    (``EdgeStats.lit_extent``) than MAX_INSET_PX / MAX_INSET_SHARE.  Whatever the lamp's
    luminance shape, its light ends at its rim: an outline that ends well before its light
    does is not the rim, and no outline is better than one on the hotspot."""
    if lit_extent is None:
        return
    rows, left, right, guess_offset = lit_extent
    lo, hi = _chord(q_local, rows.astype(float))
    # a line the outline misses altogether has its whole lit chord outside the outline
    lo, hi = np.where(np.isfinite(lo), lo, right), np.where(np.isfinite(hi), hi, left)
    inset = np.concatenate([lo - left, right - hi])
    inset = inset[np.isfinite(inset)]
    if not len(inset):
        return
    q75 = _upper_quartile(inset)
    minor = float(min(conic_to_ellipse(q_local)[1]))
    if q75 > max(MAX_INSET_PX + guess_offset, MAX_INSET_SHARE * minor):
        raise FitError(f"the outline ends {q75:.1f} px inside where the lamp's light does (upper quartile): "
                       f"a hotspot, an LED ring or a core, not the rim")


# An outline whose edge points lie farther off it than this many times their noise (as a level:
# edges.edge_roughness) is not the rim: its edges followed light the edge model does not
# expect.  Measured: at most 2.4 (median 1.6) on the luminaire eval's other 486 outlines (seed
# 0: discs, hotspots, cores, bulbs, rings whose LEDs stay clear of the rim), at most 1.7 on
# the static grid's (default preset), 1.6-1.8 on the real LED disc in ../shared/real_images;
# 4.6-6.9 on its six ring luminaires with LED spots within a few px of the rim, whose outlines
# were 1-8 % small.
MAX_ROUGHNESS = 3.0
# Over this, an outline is fitted again with the rim's level 2..3 px in, and the smoother of the
# two kept: LED spots reaching the rim leave some outlines at 2.5-2.8, 1.7-6 % small, which the
# refit brings to 1.0-1.4 and 0.5-1.5 % (8 spots at 0.85 radii, 140 px: four of six frames
# along rows); a rim's own outline is refitted rarely (8 of the luminaire eval's other 486, none
# on the static grid).
REFIT_ROUGHNESS = 2.0
ROUGH_FLAG = "outline_rough"
# The noise below which a level's steps are the JPEG's own integers (1 DN: sd 1/sqrt(12)).
MIN_NOISE_DN = 0.3


# An outline with more of its plateau samples clipped than this is flagged saturated.
MAX_SATURATED_SHARE = 0.1


def _saturated_share(stats: EdgeStats, saturation: float) -> float:
    """The share of the last pass's edge points whose plateau is at or above ``saturation``."""
    if stats.edge_levels is None:
        return 0.0
    plateau = stats.edge_levels[0]
    return int(np.count_nonzero(plateau >= saturation)) / len(plateau)


def _roughness(reg: Region, q_local: np.ndarray, pts: np.ndarray, distances: np.ndarray) -> float:
    """How far the edge points ``pts`` (region coordinates; ``distances`` off their outline,
    px) lie off it against their noise: edges.edge_roughness's residual over its noise (at
    least MIN_NOISE_DN)."""
    residual, noise = edge_roughness(reg, pts, q_local, distances)
    return residual / max(noise, MIN_NOISE_DN)


def _scored(reg: Region, readout_axis: str, q_local: np.ndarray, pts: np.ndarray, K, dist):
    """(_ideal's tuple, roughness) of the outline ``q_local`` fitted to region points ``pts``."""
    ideal = _ideal(reg, readout_axis, q_local, pts, K, dist)
    return ideal, _roughness(reg, q_local, pts, ideal[3])


def _ideal(reg: Region, readout_axis: str, q_local: np.ndarray, pts: np.ndarray, K, dist):
    """(raw image conic, points, conic, Sampson distances) of the outline ``q_local`` fitted to
    region points ``pts``: in the raw image, then in ideal pixels (undistorted with ``dist``,
    the conic fitted again there)."""
    q_image = _conic_from_local(q_local, reg, readout_axis)
    pts_img = _to_image(pts, reg, readout_axis)
    if dist is None:
        pts_ideal, q_ideal = pts_img, q_image
    else:
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
        pts_ideal = cv2.undistortPointsIter(pts_img.reshape(-1, 1, 2), K, np.asarray(dist, float),
                                            None, K, crit).reshape(-1, 2)
        q_ideal = fit_ellipse_direct(pts_ideal)
    return q_image, pts_ideal, q_ideal, sampson_distance(q_ideal, pts_ideal)


def _outline(reg: Region, start, *, near_rim: bool, lit_fraction: float, min_contrast_dn: float,
             cap_fraction: float, max_lines: int | None, outlier_px: float, body_cap: float = 0.0):
    """(q, points, stats) of fit_lamp's passes, in region coordinates: from a first pass over
    every line, or from a predicted outline; ``start`` is (predicted q or None, centre, line
    range, blob q) as fit_lamp sets it up; ``near_rim``, ``body_cap``: the edge level
    edges.edge_lines takes for light that rises right inside the rim.  Raises FitError if
    too few points remain; the lit extent is checked by the caller (_check_lit_extent)."""
    predicted, centre_local, blob_lines, blob_q = start
    stats = EdgeStats()
    opts = dict(lit_fraction=lit_fraction, min_contrast_dn=min_contrast_dn, cap_fraction=cap_fraction,
                stats=stats, max_lines=max_lines, near_rim=near_rim, body_cap=body_cap)
    if predicted is None:
        pts = _edge_pass(reg, None, centre_local, blob_lines, half_window=3, blob_q=blob_q, **opts)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        q = fit_ellipse_direct(pts)
    else:
        q = predicted
    for k in range(2 if predicted is None else 3):      # re-predict the chords from the fit, then clean up
        guide = q
        # A predicted shape can be a few px off (a lamp near the frame's edge changes fast):
        # search farther, then take the levels again beside what was found.
        from_prediction = predicted is not None and k == 0
        pts = _edge_pass(reg, q, None, None, half_window=PREDICTED_HALF_WINDOW if from_prediction else 3,
                         resample=from_prediction, **opts)
        q = fit_ellipse_direct(pts)
        keep = inliers(q, pts, outlier_px)
        if not keep.all():              # else the same points: the same fit
            pts = pts[keep]
            q = fit_ellipse_direct(pts)
        if predicted is not None and _ellipse_moved_px(guide, q) <= (
                PREDICTED_SHAPE_TOLERANCE_PX if from_prediction else PREDICTION_TOLERANCE_PX):
            break
    return q, pts, stats


# A lamp whose light 3..9 px inside its rim is brighter than its body all around (the 90th
# percentile of edges.body_ratio under 1 / BODY_RIM_RATIO) has an LED annulus just inside the
# rim.  Its rim's step runs on into the annulus' flank, a ramp on which the half-level of any
# level taken a few px further in lies a few px inside the rim: outlines 6-9 % small with
# smooth edges and nothing lit outside them, or refused as ending inside their light.  Such a
# lamp is fitted again with the edge level capped at BODY_CAP times its body's.  Measured, the
# 90th percentile: >= 1.09 on the static grid (default preset, 294 outlines); on the real photos
# >= 1.05 but for two stripe bands of the PWM-lit poster (no lamp: 0.44, 0.79; their refits not
# kept, both refused as ending inside their light); on the luminaire eval (seed 0) 0.29-0.72 for
# its seven annulus lamps at 0.69-0.85 radii, 0.78 for one bulb (its refit not kept), >= 0.87 for
# the others (LED spots; discs >= 0.95).
BODY_RIM_RATIO = 1.25
# The cap in body levels: a diffuser is dimmer at its rim than in its body (0.76x at the
# real-luminaire preset's 30 % falloff).  Annuli at 0.79-0.85 radii, rendered at 60-100 px and
# in the luminaire eval, come out within 1.4 % (caps 0.7, 0.9, 1.0: 1.9, 2.6, 5.0 %).
BODY_CAP = 0.8
# The refit is kept if it is the same ellipse, concentric and a little larger (an outline on the
# annulus' flank is the rim's, scaled down): centres within this share of the minor semi-axis,
# axis ratios within this much, and up to this scale; and no rougher than REFIT_ROUGHNESS or
# the first fit.
BODY_REFIT_CENTRE_SHARE = 0.05
BODY_REFIT_RATIO_TOLERANCE = 0.03
BODY_REFIT_MAX_SCALE = 1.25


def _body_refit(reg: Region, q: np.ndarray, stats: EdgeStats, opts: dict):
    """(q, points, stats) of the outline ``q`` (its passes' ``stats``) fitted again from it
    with the edge level capped at BODY_CAP of the lamp's body level (edges.edge_lines
    ``body_cap``), or None: the lamp's rim is no brighter than its body, or the refit is not
    ``q`` grown concentrically.  The body is measured on the last pass's chords."""
    if not 0 < stats.body[1] < 1.0 / BODY_RIM_RATIO:
        return None
    try:
        q2, pts2, stats2 = _outline(reg, (q, None, None, None), near_rim=False, body_cap=BODY_CAP, **opts)
    except FitError:
        return None
    (c1, a1, _), (c2, a2, _) = conic_to_ellipse(q), conic_to_ellipse(q2)
    scale = float(np.mean(np.asarray(a2) / np.asarray(a1)))
    if (float(np.hypot(*(np.asarray(c2) - c1))) > BODY_REFIT_CENTRE_SHARE * min(a1)
            or abs(min(a2) / max(a2) - min(a1) / max(a1)) > BODY_REFIT_RATIO_TOLERANCE
            or not 1.0 <= scale <= BODY_REFIT_MAX_SCALE):
        return None
    return q2, pts2, stats2


def fit_lamp(gray: np.ndarray, blob, *, readout_axis: str = "rows", K: np.ndarray | None = None,
             dist=None, gamma: float = 1.0, lit_fraction: float = 0.5,
             min_contrast_dn: float = 3.0, cap_fraction: float = 0.93,
             outlier_px: float = 1.0, predicted: np.ndarray | None = None,
             max_lines: int | None = None) -> EllipseFit:
    """Sub-pixel outline of the lamp in ``blob`` on a uint8 grayscale frame.

    ``blob``: a ``detect.Blob``, or anything with ``bbox`` (u0, v0, u1, v1; half-open, must
    hold the whole lamp plus ~10 px), ``centre_px`` (within a few px) and ``semi_axes_px``.

    ``K``/``dist``: intrinsics and OpenCV distortion (k1 k2 p1 p2 k3); with ``dist`` the edge
    points are undistorted before the final fit.  ``gamma``: the JPEG's display gamma
    (DN = 255 x^(1/gamma)), undone before taking half-levels.  ``lit_fraction``: lines
    dimmer than this share of the nearby brightest lines are skipped.  ``cap_fraction``:
    lines beyond this share of the half-height are skipped, where the outline runs
    nearly along the line and a crossing is ill-defined.  ``min_contrast_dn``: the least
    rim-over-background contrast of a line (a few DN of JPEG quantisation, not a lamp level:
    real luminaires in a short exposure have 5-20 DN rims).  ``outlier_px``: points farther
    than max(outlier_px, 4 x robust sigma) from the first fit are dropped.
    ``predicted``: the outline expected in this frame (raw image conic, e.g. the last frame's
    outline moved on by its image velocity): moved to where every RECENTRE_STEP-th line puts
    the lamp's centre, it replaces the first pass over every line; passes (up to three) stop
    once a fit lands within PREDICTION_TOLERANCE_PX of its guide (the side samples are placed
    from the guess, and a guess that close moves the points by ~0.001 px).  ``max_lines``: the
    edge points come from at most this many lit lines per pass (None: all of them).
    Raises FitError if too few points remain, or (without ``predicted``) if the outline ends
    well inside where its lines' light does: a hotspot's, an LED ring's or a core's outline
    (_check_lit_extent), which is worse than none.  A lamp brighter just inside its rim than in
    its body all around (an LED annulus there) is fitted again with its edge level capped at the
    body's (``_body_refit``; edges.edge_lines ``body_cap``), and the refit kept if it is the
    same outline grown concentrically and no rougher.  An outline whose points lie farther off it
    than their noise would put them (``roughness`` over REFIT_ROUGHNESS) is fitted again with
    the rim's level taken nearer the edge (edges.edge_crossings, ``near_rim``), the smoother of
    the two kept; over MAX_ROUGHNESS it carries ROUGH_FLAG, and a pose does not use it.  A
    saturated outline is not judged by its roughness (its clipped plateau has no noise).
    """
    if readout_axis not in ("rows", "columns"):
        raise ValueError(f"readout_axis must be 'rows' or 'columns', got {readout_axis!r}")
    if dist is not None and K is None:
        raise ValueError("undistorting edge points needs K (a focal length)")
    reg = Region(gray, blob.bbox, readout_axis, linear_levels(gamma))
    cu, cv = blob.centre_px
    if readout_axis == "rows":
        centre_local = (cu - reg.c0, cv - reg.l0)
    else:
        centre_local = (cv - reg.c0, cu - reg.l0)
    half = max(blob.semi_axes_px) * 1.1
    # 250 DN in the JPEG, in the linearised units the region is in
    saturation = 255.0 * (250.0 / 255.0) ** gamma
    opts = dict(lit_fraction=lit_fraction, min_contrast_dn=min_contrast_dn, cap_fraction=cap_fraction,
                max_lines=max_lines, outlier_px=outlier_px)
    if predicted is None:
        blob_q = None
        if hasattr(blob, "semi_axes_px") and np.all(np.isfinite(blob.semi_axes_px)):
            blob_q = _conic_to_local(ellipse_to_conic(np.asarray(blob.centre_px, float), np.asarray(blob.semi_axes_px, float),
                                                      float(getattr(blob, "angle_rad", 0.0))), reg, readout_axis)
        start = (None, centre_local, (centre_local[1] - half, centre_local[1] + half), blob_q)
    else:
        start = (_recentred(reg, _conic_to_local(predicted, reg, readout_axis), min_contrast_dn), None, None, None)
    q, pts, stats = _outline(reg, start, near_rim=False, **opts)
    lit_extent = stats.lit_extent
    ideal, roughness = _scored(reg, readout_axis, q, pts, K, dist)
    body_cap, refits = 0.0, ()
    refit = _body_refit(reg, q, stats, opts)
    if refit is not None:
        q2, pts2, stats2 = refit
        ideal2, roughness2 = _scored(reg, readout_axis, q2, pts2, K, dist)
        if roughness2 <= max(REFIT_ROUGHNESS, roughness):
            q, pts, stats, ideal, roughness, body_cap = q2, pts2, stats2, ideal2, roughness2, BODY_CAP
            start, refits = (q, None, None, None), ("body_cap",)
    _check_lit_extent(q, lit_extent)
    flags = set()
    # A clipped plateau has no noise to compare with, and its steep edge's offsets are large as
    # levels (roughness 2.6-47 at 1.2-3x full scale): such an outline is flagged saturated instead.
    if roughness > REFIT_ROUGHNESS and _saturated_share(stats, saturation) <= MAX_SATURATED_SHARE:
        # Light the edge model does not expect may have moved the points (LED spots or a ring
        # reaching the rim): the rim's own level, 2..3 px in, where it helps; a rough outline
        # either way is flagged.
        try:
            q2, pts2, stats2 = _outline(reg, start, near_rim=True, body_cap=body_cap, **opts)
            _check_lit_extent(q2, stats2.lit_extent)
            ideal2, roughness2 = _scored(reg, readout_axis, q2, pts2, K, dist)
            if roughness2 < roughness:
                q, pts, stats, ideal, roughness = q2, pts2, stats2, ideal2, roughness2
                refits += ("near_rim",)
        except FitError:
            pass
        if roughness > MAX_ROUGHNESS:
            flags.add(ROUGH_FLAG)
    if stats.edge_levels is not None:
        plateau, background = stats.edge_levels
        stats.plateau_dn = float(_median(plateau))
        stats.saturated_fraction = _saturated_share(stats, saturation)
        stats.background_dn = float(_median(background))
    q_image, pts_ideal, q_ideal, d = ideal
    centre, axes, angle = conic_to_ellipse(q_ideal)
    rms = math.sqrt(float(d @ d) / len(d))
    # Clipped plateaus put the half-level too low and blooming widens the lamp: the
    # outline comes out too large (about +0.3 px at 1.5x full scale in simulation).
    saturated = stats.saturated_fraction > MAX_SATURATED_SHARE
    if saturated:
        flags.add("saturated")
    if getattr(blob, "partial", False):
        flags.add("partial")
    return EllipseFit(conic=q_ideal, centre_px=centre, semi_axes_px=axes, angle_rad=angle,
                      edge_points_px=pts_ideal, rms_px=rms, conic_image=q_image,
                      plateau_dn=stats.plateau_dn, background_dn=stats.background_dn,
                      lines_lit=stats.lines_lit, lines_total=stats.lines_total,
                      saturated=saturated, flags=frozenset(flags), roughness=roughness, refits=refits)


# Pixels at or above this (JPEG DN) are clipped: they hold no stripe.
SATURATED_DN = 250
# Clipped pixels that all lie within this share of the outline's radius are a lamp's core (an
# LED board, a bulb's LED) inside a striped rim, not a clipped striped lamp.
CORE_MAX_SHARE = 0.75
# A core's blooming edge (px) beyond its clipped pixels.
CORE_EDGE_PX = 3
# A lamp whose brightest pixels are this many times its rim has a hotspot; its lines are
# measured outside this share of the radius (a hotspot of e^-1/2 radius 0.3 is 1.5x the rim
# level at 0.7, 8x at the centre).
HOTSPOT_RATIO = 2.5
HOTSPOT_SHARE = 0.7


def _core_share(block: np.ndarray, q_rc: np.ndarray, lines: np.ndarray, a0: int) -> float | None:
    """The share of the outline's radius (``q_rc``: its conic in (across, line) coordinates)
    that a lamp's saturated core fills, or None if the lamp has no core.  ``block``: uint8,
    lines x across; line k is readout line ``lines[k]``, column j is across position a0 + j.

    The core is the outline scaled down to hold every clipped pixel, plus CORE_EDGE_PX for its
    blooming edge: on ON lines it clips, on partly exposed ones it is bright but not clipped,
    and either way its level is not the rim's on-fraction."""
    if int(block.max()) < SATURATED_DN:
        return None
    k, j = np.nonzero(block >= SATURATED_DN)
    centre, axes, angle = conic_to_ellipse(q_rc)
    c, s = math.cos(angle), math.sin(angle)
    du, dv = a0 + j - centre[0], lines[k] - centre[1]
    rho = np.hypot((c * du + s * dv) / axes[0], (-s * du + c * dv) / axes[1])
    share = float(np.percentile(rho, 99)) + CORE_EDGE_PX / float(min(axes))
    return share if share <= CORE_MAX_SHARE else None


def _hotspot_share(block: np.ndarray, fit: EllipseFit, background_dn: float) -> float | None:
    """HOTSPOT_SHARE if the lamp's brightest pixels are over HOTSPOT_RATIO times its rim
    (``fit.plateau_dn``, both over ``background_dn``), else None.  A hotspot makes the ON lines
    through the centre several times brighter than the others, a shading the decoder's one gain
    cannot fit and an envelope over the stripes follows only where a frame has long ON runs."""
    rim = fit.plateau_dn - background_dn
    if not rim > 0:
        return None
    step = max(1, min(block.shape) // 64)           # ~4000 pixels at most: a lamp's hotspot is large
    sample = block[::step, ::step].ravel()
    k = int(0.995 * (sample.size - 1))
    peak = float(np.partition(sample, k)[k]) - background_dn
    return HOTSPOT_SHARE if peak > HOTSPOT_RATIO * rim else None


def _centre_chords(q_rc: np.ndarray, share: float, lines: np.ndarray, a0: int):
    """(lo, hi) across-index ranges [lo, hi) of a block starting at across position ``a0``
    that the outline ``q_rc`` ((across, line) coordinates) scaled by ``share`` about its centre
    covers on each of ``lines`` (empty where it misses)."""
    centre, axes, angle = conic_to_ellipse(q_rc)
    lo, hi = _chord(ellipse_to_conic(centre, axes * share, angle), lines.astype(float))
    lo = np.ceil(np.nan_to_num(lo, nan=0.0)).astype(int) - a0
    hi = np.floor(np.nan_to_num(hi, nan=-1.0)).astype(int) + 1 - a0
    return lo, np.maximum(hi, lo)


def row_profile(gray: np.ndarray, fit: EllipseFit, *, readout_axis: str = "rows",
                shrink_px: float = 3.0, gamma: float = 1.0,
                background_dn: float | None = None) -> RowProfile:
    """Per-readout-line mean brightness inside ``fit``'s outline (shrunk by ``shrink_px``).

    Uses ``fit.conic_image`` (raw image coordinates), so it works with distortion.
    The background (``fit.background_dn`` unless given) is subtracted.  Lines whose
    shrunk chord holds no pixel centre (the very caps) are left out at both ends.  A saturated
    core's pixels, or a hotspot's, are left out of every line (_core_share, _hotspot_share).
    """
    height, width = gray.shape
    centre, axes, angle = conic_to_ellipse(fit.conic_image)
    shrunk = np.maximum(axes - shrink_px, 1.0)
    q = ellipse_to_conic(centre, shrunk, angle)
    q_rc = q if readout_axis == "rows" else _SWAP @ q @ _SWAP
    q_full = fit.conic_image if readout_axis == "rows" else _SWAP @ fit.conic_image @ _SWAP
    lo_line, hi_line = _line_extent(q_rc)
    n_lines = height if readout_axis == "rows" else width
    lines = np.arange(max(int(np.ceil(lo_line)), 0), min(int(np.floor(hi_line)) + 1, n_lines))
    lo, hi = _chord(q_rc, lines.astype(float))
    n_across = width if readout_axis == "rows" else height
    c_lo = np.clip(np.ceil(np.nan_to_num(lo, nan=0.0)).astype(int), 0, n_across)
    c_hi = np.clip(np.floor(np.nan_to_num(hi, nan=-1.0)).astype(int) + 1, 0, n_across)
    valid = np.isfinite(lo) & (c_hi > c_lo)
    if not np.any(valid):
        raise FitError("the lamp's outline holds no pixels")
    first, last = np.flatnonzero(valid)[[0, -1]]
    lines, c_lo, c_hi = lines[first:last + 1], c_lo[first:last + 1], c_hi[first:last + 1]
    a0, a1 = int(c_lo.min()), int(c_hi.max())
    if readout_axis == "rows":
        block = gray[lines[0]:lines[-1] + 1, a0:a1]
    else:
        block = np.ascontiguousarray(gray[a0:a1, lines[0]:lines[-1] + 1].T)
    bg = fit.background_dn if background_dn is None else background_dn
    share = _core_share(block, q_full, lines, a0)      # clipping: in JPEG DN
    if gamma != 1.0:
        block = (255.0 * (np.arange(256) / 255.0) ** gamma)[block]      # linear light, as fit_lamp reads its region
    if share is None and np.isfinite(bg):
        share = _hotspot_share(block, fit, bg)           # levels: in the fit's (linear) units
    n = np.maximum(c_hi - c_lo, 0)
    idx, lo_b, hi_b = np.arange(len(lines)), np.clip(c_lo - a0, 0, a1 - a0), np.clip(c_hi - a0, 0, a1 - a0)
    integral = cv2.integral(block, sdepth=cv2.CV_64F)
    sums = _chord_sums(integral, idx, lo_b, hi_b)
    if share is not None:                 # the part of each line's chord that the centre covers
        lo_c, hi_c = _centre_chords(q_full, share, lines, a0)
        lo_c, hi_c = np.clip(lo_c, lo_b, hi_b), np.clip(hi_c, lo_b, hi_b)
        n, sums = n - (hi_c - lo_c), sums - _chord_sums(integral, idx, lo_c, hi_c)
    prof = np.where(n > 0, sums / np.maximum(n, 1), 0.0) - (bg if np.isfinite(bg) else 0.0)
    return RowProfile(profile=np.where(n > 0, prof, 0.0), weights=n.astype(float),
                      first_line=int(lines[0]), readout_axis=readout_axis,
                      background_dn=float(bg))
