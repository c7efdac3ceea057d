"""The sub-pixel edge crossings of a lamp's lines: the inner loop of ``receiver.image.ellipse``'s
edge passes, in C (crossings.c, built and loaded by receiver.image.native).

Every pass measures a few hundred line ends, each from ~30 pixels beside it.  In numpy that was
tens of array calls whose overhead, not their arithmetic, took 0.46 ms for 128 ends; the C loop
gives the same crossings (to 4e-7 px) in a twentieth of that.

Arrays are a lamp's region in readout coordinates, ``a[line, across]`` (ellipse._Region); an
edge is a line ``r`` (row index of ``a``), a guess ``g`` of its across-position (array index
units), the direction ``inw`` (+1 / -1) toward the lamp along the line, ``st`` the distance along
the line per px of distance along the outline's normal (1 / |n_across|: samples are placed by
their normal distance, so a line meeting the outline obliquely near its caps is sampled at the
same distances from the edge as the others), ``gr`` |grad rho^2| of the outline there (1/px; rho^2
is 0 at the lamp's centre and 1 on its outline; 0 in a first pass, which has no outline) and
``room`` half the line's chord (px; NaN where one side is cut off).
"""
from __future__ import annotations

import ctypes

import numpy as np

from .native import load

_C = load("crossings").edge_crossings
_C.restype = ctypes.c_int
# raw pointers: ndpointer's checks cost more than the kernel (the shapes are set here)
_C.argtypes = [ctypes.c_void_p, ctypes.c_long, ctypes.c_long, ctypes.c_long, ctypes.c_void_p, ctypes.c_void_p,
               ctypes.c_double, ctypes.c_long, ctypes.c_void_p]


def edge_crossings(a, r, g, inw, st, gr, room, min_contrast_dn: float, half_window: int):
    """(x, plateau, background, contrast), each (N,) float, of the N edges (see the module
    docstring; ``a`` is taken as float32): the levels beside each guess (DN: the plateau 3..9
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
    mean of 200 points).  The background 4..10 px outside is likewise extrapolated to the edge
    with one slope per lamp relative to the contrast (veiling glare is part of the lamp's
    light, so the stripes scale it too); at 5 % glare it otherwise moves the points ~0.01 px
    outward.  Only lines whose long windows stay inside the chord and the region measure them.
    """
    a = np.ascontiguousarray(a, dtype=np.float32)
    r = np.ascontiguousarray(r, dtype=np.int64)
    n = len(r)
    edges = np.empty((5, n))        # one buffer: each pointer handed to C costs more than a copy
    for k, v in enumerate((g, inw, st, gr, room)):
        edges[k] = v
    out = np.empty((4, n))          # x, plateau, background, contrast
    status = _C(a.ctypes.data, a.shape[0], a.shape[1], n, r.ctypes.data, edges.ctypes.data,
                float(min_contrast_dn), int(half_window), out.ctypes.data)
    if status == -2:
        raise IndexError(f"edge lines {r.min()}..{r.max()} outside the region's {a.shape[0]} lines")
    if status != 0:
        raise MemoryError("edge_crossings: out of memory")
    return out[0], out[1], out[2], out[3]
