"""A lamp's edge points line by line: the loops of ``receiver.image.ellipse``'s edge passes, in C
(edges.c, built and loaded by receiver.native).

A pass finds each line's chord (searched outward from the centre, or where the last outline
predicts it), keeps the lit lines and measures both ends of each: a few hundred line ends, each
from ~30 pixels beside it.  In numpy that was a hundred array calls per pass whose overhead, not
their arithmetic, took most of a tracked frame; the C loops give the same points in a tenth.

Every kernel reads a lamp's region (:class:`Region`) in readout coordinates (line, across) in
place in the uint8 frame, through a table of linearised levels; an edge is a line ``r``, a guess
``g`` of its across-position (array index units), the direction ``inw`` (+1 / -1) toward the
lamp along the line, ``st`` the distance along the line per px of distance along the outline's
normal (1 / |n_across|: samples are placed by their normal distance, so a line meeting the
outline obliquely near its caps is sampled at the same distances from the edge as the others),
``gr`` |grad rho^2| of the outline there (1/px; rho^2 is 0 at the lamp's centre and 1 on its
outline; 0 in a first pass, which has no outline) and ``room`` half the line's chord (px; NaN
where one side is cut off).
"""
from __future__ import annotations

import ctypes

import numpy as np

from ..native import address, load

_LIB = load("edges", __file__)
# raw pointers: ndpointer's checks cost more than the kernels (the shapes are set here)
_P, _L, _D = ctypes.c_void_p, ctypes.c_long, ctypes.c_double
_C = _LIB.edge_crossings
_C.restype = ctypes.c_int
_C.argtypes = [_P, _L, _P, _P, _D, _L, ctypes.c_int, _D, ctypes.c_int, _P]
_FIRST = _LIB.first_pass_chords
_FIRST.restype = _L
_FIRST.argtypes = [_P, _D, _D, _L, _D, _D, _P, _P, _P]
_PREDICTED = _LIB.predicted_chords
_PREDICTED.restype = _L
_PREDICTED.argtypes = [_P, _P, _D, _P, _P]
_LINES = _LIB.edge_lines
_LINES.restype = _L
_LINES.argtypes = [_P, _L, _P, _P, _P, _D, _D, _L, _L, ctypes.c_int, ctypes.c_int, _D, _P, _P, _P]
_BODY = _LIB.body_ratio
_BODY.restype = ctypes.c_int
_BODY.argtypes = [_P, _L, _P, _P, _P, _D, _P]
_ROUGH = _LIB.edge_roughness
_ROUGH.restype = ctypes.c_int
_ROUGH.argtypes = [_P, _L, _P, _P, _P, _P]


class _CRegion(ctypes.Structure):
    _fields_ = [("p", _P), ("line_stride", _L), ("across_stride", _L), ("nl", _L), ("nc", _L), ("lut", _P)]


def linear_levels(gamma: float) -> np.ndarray:
    """The 256 linearised levels (float32) of a JPEG with display gamma ``gamma``
    (DN = 255 x^(1/gamma)); the identity for gamma 1."""
    if gamma == 1.0:
        return _IDENTITY
    return (255.0 * (np.arange(256) / 255.0) ** gamma).astype(np.float32)


_IDENTITY = np.arange(256, dtype=np.float32)


class Region:
    """A lamp's search box in readout coordinates: line l0 + i, across c0 + j of a uint8
    frame, read in place (a view: no copy, no transpose for readout along columns), each value
    through ``levels`` (256 float32, e.g. :func:`linear_levels`).  ``bbox``: (u0, v0, u1, v1),
    half-open, clipped to the frame; ``readout_axis``: "rows" (line = v) or "columns" (line = u)."""

    def __init__(self, gray: np.ndarray, bbox, readout_axis: str, levels: np.ndarray = _IDENTITY):
        gray = np.asarray(gray)
        if gray.dtype != np.uint8 or gray.ndim != 2:
            raise TypeError(f"a lamp's region is read from a 2-D uint8 frame, got {gray.dtype} {gray.shape}")
        u0, v0, u1, v1 = (int(x) for x in bbox)
        u0, v0 = max(u0, 0), max(v0, 0)
        roi = gray[v0:v1, u0:u1]
        (sv, su), (nv, nu) = roi.strides, roi.shape
        self.levels = np.ascontiguousarray(levels, dtype=np.float32)
        self._roi = roi                             # (the C struct points into it)
        self._transposed = readout_axis != "rows"
        if readout_axis == "rows":
            self.l0, self.c0, self.nl, self.nc = v0, u0, nv, nu
            strides = (sv, su)
        else:
            self.l0, self.c0, self.nl, self.nc = u0, v0, nu, nv
            strides = (su, sv)
        self._c = _CRegion(address(roi), strides[0], strides[1], self.nl, self.nc, address(self.levels))
        self.ref = ctypes.byref(self._c)

    def array(self) -> np.ndarray:
        """The region's levels as a float32 array [line, across] (a copy)."""
        return self.levels[self._roi.T if self._transposed else self._roi]


def edge_crossings(region: Region, r, g, inw, st, gr, room, min_contrast_dn: float, half_window: int,
                   near_rim: bool = False, body_cap: float = 0.0, curved: bool = False):
    """(x, plateau, background, contrast), each (N,) float, of the N edges of ``region`` (see the
    module docstring): the levels beside each guess (DN: the plateau 3..9
    px inside, the background 4..10 px outside) and the sub-pixel across-position x (array
    index units; NaN if none) of the edge within ``half_window`` px of the guess.

    The edge is the outermost place, coming in from the background, where the line reaches
    half-way from the background to its own level 3..5 px further in along the normal (past
    the blur of ~1 px, and no deeper, so that a hotspot or an LED ring a few px further in does
    not lift it; on a small lamp, no deeper than 0.3 of its half chord), linearly
    interpolated between the two pixel centres that bracket it.  The level is taken beside each
    candidate position rather than beside the guess, and the outermost solution is kept: a
    half-level from a fixed plateau, or the crossing nearest a guess that lies inside the rim,
    follows any brighter structure inward - a hotspot, an LED ring 0.6-0.85 radii in, a bulb's
    core - and each pass, sampling its plateau beside the last outline, moved the outline
    farther onto it.  Positions whose own level is within ``min_contrast_dn`` of the background
    (the background itself) are not candidates.

    The level 3..5 px inside is not the level at the rim: a diffuser is dimmer toward its rim,
    which put the half-level too high and every point ~0.02 px inside the outline (simulation:
    12 % centre-to-rim falloff).  Model: plateau - background = rim level x (1 + k (rho^2 at the
    rim - rho^2)), i.e. a relative slope k |grad rho^2| per px of normal distance, with one k
    per lamp (the stripes scale a line, not the shape of its profile; |grad rho^2| carries the
    ellipse's changing scale around the outline).  k is the median over lines of each line's
    least-squares slope over 3..15 px: the long lever keeps its noise, which moves all of a
    lamp's points together, well below the edge noise (~0.001 px against ~0.003 px for the
    mean of 200 points).  A hotspot's or a bulb's core's light curves the level up away from the
    rim, and the slope over 3..15 px then overstates the rim's: where the lamp's slope 9..15 px
    in is over twice its slope 3..9 px in, k is the latter.  Luminaire eval (seed 0): of the 26
    lamps 20-50 px it changed (21 bulbs), 24 came out closer, median semi-axis error 2.1 -> 1.0 %;
    50-100 px, 11 of 11 closer, 0.67 -> 0.46 %; over 100 px (41 lamps, the shorter lever's
    noise) 0.06 -> 0.07 %.  The default preset's lamps read at most 1.12, and none changed.
    ``curved``: the level is taken to the rim along the parabola fitted over the same span (3..15
    px, or 3..9 px where k is taken there), with one curvature per lamp as k is: a hotspot curves
    the level up all the way in, however gently, and a line put the half-level low.
    :func:`edge_lines` sets it where the lamp's body is over 1.8x its rim (edges.c,
    HOTSPOT_BODY_RATIO, on :func:`body_ratio`'s median: 1.0-1.3 for the luminaire preset's flat
    discs, 1.9-3.6 with its 4-8x hotspots 50 px and over, at most 1.17 on the default preset's
    static grid, which it never changes).  8x hotspots rendered noise-free at 3x the preset's brightness: 120 px
    across, 0.15-0.19 % large -> within 0.06 %; 80 px, 0.16-0.36 % -> within 0.16 %.  Luminaire
    eval (seed 0): of the 18 lamps 50-100 px it changed (17 discs), 15 came out closer, median
    semi-axis error 0.50 -> 0.23 %; pose ratio 1.139 -> 1.120.  Not on every lamp: an LED annulus
    0.77-0.8 radii into a 170-225 px ring luminaire (body ~1.2) begins just past 15 px in, and a
    parabola through its flank put those outlines 0.4-1.5 % small.
    The background 4..10 px outside is likewise extrapolated to the edge
    with one slope per lamp relative to the contrast (veiling glare is part of the lamp's
    light, so the stripes scale it too); at 5 % glare it otherwise moves the points ~0.01 px
    outward.  Only lines whose long windows stay inside the chord and the region measure them.

    ``near_rim``: where the level 3..5 px in is over 1.25x the level 2..3 px in, the latter
    (edges.c, NEAR_RIM_RATIO): for a lamp whose LED spots or ring reach its rim, which lift
    the level 3..5 px in and put the half-level on their flank.  Its shorter lever lies closer
    to the blur and to noise, so a fit uses it only when the usual level leaves the outline
    rough (ellipse.fit_lamp).

    ``body_cap`` (> 0): the level is at most this many times the edge's contrast 3..9 px in (its
    plateau over its background, however small the lamp): :func:`body_ratio` times a factor, for
    a lamp with an LED annulus just inside its rim.  The rim's step runs on into the annulus'
    flank, and on that ramp the half-level of the level a few px further in lies a few px inside
    the rim, however that level is taken; a share of the body's level (ellipse.BODY_CAP) stands
    for the rim's.
    """
    r = np.ascontiguousarray(r, dtype=np.int64)
    n = len(r)
    edges = np.empty((5, n))        # one buffer: each pointer handed to C costs more than a copy
    for k, v in enumerate((g, inw, st, gr, room)):
        edges[k] = v
    out = np.empty((4, n))          # x, plateau, background, contrast
    status = _C(region.ref, n, address(r), address(edges), float(min_contrast_dn), int(half_window),
                int(near_rim), float(body_cap), int(curved), address(out))
    if status == -2:
        raise IndexError(f"edge lines {r.min()}..{r.max()} outside the region's {region.nl} lines")
    if status != 0:
        raise MemoryError("edge_crossings: out of memory")
    return out[0], out[1], out[2], out[3]


def first_pass_chords(region: Region, line_range: tuple[float, float], centre_across: float, min_contrast_dn: float,
                      step: int = 1, blob_q: np.ndarray | None = None):
    """(rows, guess_l, guess_r, rim, threshold) without an outline: the lines ceil(lo)..floor(hi)
    of ``line_range`` (every ``step``-th, within the region), each searched outward from column
    round(``centre_across``) for the first pixel that is back near the background (the median of
    the region's border columns, on every ``step``-th line): within FIRST_PASS_FRACTION of the
    line's level at the centre, or ``min_contrast_dn`` (ellipse.py, "The first pass's rule",
    says why).  Not half-way: a luminaire's centre can be several times brighter than its rim,
    and half its level then lies on the hotspot's edge, not the lamp's.  The guess lands a pixel or two outside the half-level
    edge, which the next passes refine.  A lamp cut by the frame border has only one side on
    some lines: a missing side is NaN.  ``blob_q``: the detected blob's conic in region
    (across, line) coordinates, or None; lines whose lit chord is under MIN_CHORD_SHARE of its
    chord are not lit.  ``rim``: each line's rim level over the background (0 for such a
    line); ``threshold``: its "near the background" level over the background (DN)."""
    nl = region.nl
    rows = np.empty(nl, dtype=np.int64)
    out = np.empty((4, nl))
    q = None if blob_q is None else np.ascontiguousarray(blob_q, dtype=float)
    n = _FIRST(region.ref, float(line_range[0]), float(line_range[1]), int(step), float(centre_across),
               float(min_contrast_dn), None if q is None else address(q), address(rows), address(out))
    if n < 0:
        raise MemoryError("first_pass_chords: out of memory")
    return rows[:n], out[0, :n], out[1, :n], out[2, :n], out[3, :n]


def predicted_chords(region: Region, q_local: np.ndarray, cap_fraction: float):
    """(rows, guess_l, guess_r, interior) where the outline ``q_local`` (region (across, line)
    coordinates) predicts each line's chord ends, on its lines within ``cap_fraction`` of its
    half-height that are over 8 px long; ``interior``: the line's level 3..9 px in from both ends
    minus the background 4..10 px outside (DN).  Not the chord's mean: a saturated core keeps
    that high on lines whose rim is OFF, and the lit lines next to it would look dim beside
    them.  ValueError if q_local is not an ellipse."""
    nl = region.nl
    q = np.ascontiguousarray(q_local, dtype=float)
    rows = np.empty(nl, dtype=np.int64)
    out = np.empty((3, nl))
    n = _PREDICTED(region.ref, address(q), float(cap_fraction), address(rows), address(out))
    if n < 0:
        raise ValueError("the predicted outline is not an ellipse")
    return rows[:n], out[0, :n], out[1, :n], out[2, :n]


def edge_lines(region: Region, rows, guess_l, guess_r, interior, q_local: np.ndarray | None, *, lit_fraction: float,
               min_contrast_dn: float, max_lines: int | None, half_window: int, resample: bool = False,
               near_rim: bool = False, body_cap: float = 0.0):
    """(points (N, 2) as (across, line), plateau (N,), background (N,), lines_lit, body) of one pass
    over the chords (rows, guess_l, guess_r, interior): the lit lines (``interior`` at least
    ``lit_fraction`` of the brightest within 61 lines, those capped at twice the upper
    quartile, so that a line ending at a saturated core does not darken the rim's lines beside
    it; on a lamp 100 px and over whose LED spots light some of its ends, a middle line's body
    level where that is lower: edges.c, SPOT_BODY_RATIO), at most ``max_lines`` of them spread
    evenly, both ends of each through
    ``edge_crossings`` within ``half_window`` px of the guess.  ``q_local``: the outline that
    predicted the chords (samples along its normal) or None (a first pass: along the lines).
    ``resample``: the levels taken again beside the crossings found and searched within 3 px;
    ``near_rim``: as :func:`edge_crossings`; ``body_cap`` (> 0): the edge level at most this many
    times the lamp's body level (:func:`edge_crossings`' ``body_cap`` is this times the median
    :func:`body_ratio` beside these chords, measured as the edges' contrasts are).  Also returned:
    that :func:`body_ratio` (median, 90th percentile), which sets :func:`edge_crossings`'
    ``curved``."""
    n = len(rows)
    rows = np.ascontiguousarray(rows, dtype=np.int64)
    chords = np.empty((3, n))
    chords[0], chords[1], chords[2] = guess_l, guess_r, interior
    q = None if q_local is None else np.ascontiguousarray(q_local, dtype=float)
    out = np.empty((4, 2 * n))
    counts = np.zeros(1, dtype=np.int64)
    body = np.zeros(3)
    m = _LINES(region.ref, n, address(rows), address(chords), None if q is None else address(q),
               float(lit_fraction), float(min_contrast_dn), int(max_lines or 0), int(half_window), int(resample),
               int(near_rim), float(body_cap), address(out), address(counts), address(body))
    if m < 0:
        raise MemoryError("edge_lines: out of memory")
    return out[:2, :m].T.copy(), out[2, :m], out[3, :m], int(counts[0]), (float(body[0]), float(body[1]))


def body_ratio(region: Region, rows, guess_l, guess_r, min_contrast_dn: float) -> tuple[float, float]:
    """(median, 90th percentile) of a lamp's body level over its rim level, from the chords
    (rows, guess_l, guess_r) of :func:`predicted_chords`: on the lines through its middle (at
    most 48, spread evenly), the level 0.35..0.6 of the half chord from the chord's middle over
    the level 3..9 px inside each end (both over the background 4..10 px outside that end), over
    those ends (edges.c).  About 1 for a flat disc, 1.1 with a diffuser's falloff, more with a
    hotspot; under 1 where an LED ring near the rim lifts the light there, and the 90th
    percentile too only if it does so all around (an annulus, not a few spots).  (0, 0) if
    fewer than 5 ends have a rim over ``min_contrast_dn``."""
    rows = np.ascontiguousarray(rows, dtype=np.int64)
    lo = np.ascontiguousarray(guess_l, dtype=float)
    hi = np.ascontiguousarray(guess_r, dtype=float)
    out = np.empty(3)
    if _BODY(region.ref, len(rows), address(rows), address(lo), address(hi), float(min_contrast_dn), address(out)):
        raise MemoryError("body_ratio: out of memory")
    return float(out[0]), float(out[1])


def edge_roughness(region: Region, points, q_local: np.ndarray, distances=None) -> tuple[float, float]:
    """(residual, noise), DN, of edge points (N, 2) as (across, line) fitted by the outline
    ``q_local`` (both in region coordinates): the rms of each point's distance off the outline
    (``distances``, px, e.g. from the undistorted fit; default: the Sampson distances to
    ``q_local``) times the edge's slope there, i.e. its offset as a level, and the pixel noise
    beside the points (rms second difference along each line 3..9 px inside, over sqrt(6)).
    Edges that only noise moves have a residual near the noise, whatever the lamp's level or
    blur; light that the edge model does not expect (LED spots at the rim) moves points by
    more.  ValueError if q_local is not an ellipse."""
    pts = np.ascontiguousarray(points, dtype=float).reshape(-1, 2)
    q = np.ascontiguousarray(q_local, dtype=float)
    d = None if distances is None else np.ascontiguousarray(distances, dtype=float)
    if d is not None and d.shape != (len(pts),):
        raise ValueError(f"edge_roughness: {len(pts)} points but {d.shape} distances")
    out = np.empty(2)
    status = _ROUGH(region.ref, len(pts), address(pts), address(q), None if d is None else address(d), address(out))
    if status == -1:
        raise ValueError("edge_roughness: the outline is not an ellipse")
    if status == -2:
        raise IndexError("edge_roughness: a point's line is outside the region")
    return float(out[0]), float(out[1])
