"""Is a fitted outline the lamp?  A self-check on the pixels just outside it.

A lamp's outline has the background outside it: only the lamp's faint veiling glare, a
percent or two of its rim level.  An outline fitted to something inside the lamp does not:
around a luminaire's hotspot lies the rest of its dimmer striped disc, around a small
bulb's saturated core its striped glow.  So the check compares two thin rings of pixels:

* outside: from ``RING_GAP_PX`` to ``RING_WIDTH_FRACTION`` of the semi-axes beyond the outline;
* inside: the mirror image, just within it;

on the same readout lines.  The inside ring says which lines are ON (a rolling shutter
stripes a blinking lamp along its readout lines) and the lamp's ON level there; the
outside ring's level on those ON lines, over the background, is the "lit" share.  The
background is the lower of the frame's (a subsampled median) and the outside ring's own
level on the OFF lines: around a hotspot the OFF stripes are as dark as the ceiling, and a
frame filled by one lamp has no ceiling median to trust.  Beyond the outline's caps (its
first and last readout lines) no line holds the inside ring: there the outside ring is whole
lines, and their upper quartile stands for its ON level (an outline too short along the
readout axis has lamp lines beyond its caps).

A clipped inside (a saturated core) is held to a lower share: its true level is unknown,
and a lamp's glare is a couple of DN, while a bulb's glass around its core is tens.

Only a few pixels per line and ring are read (``SAMPLES_PER_SIDE`` on each side, on at most
``MAX_LINES`` lines), so the check costs a small fraction of a millisecond per lamp.

Coordinates: pixels, (0, 0) at the centre of the top-left pixel, u right, v down; the
outline is the raw-image conic (``EllipseFit.conic_image``).  Levels are DN, linearised with
the JPEG's display gamma as the outline fit does.
"""
from __future__ import annotations

import ctypes
import math
from dataclasses import dataclass

import numpy as np

from ..native import address, load

RING_GAP_PX = 3.0            # the blur and the sub-pixel edge stay inside this gap
RING_WIDTH_FRACTION = 0.15   # of the semi-axes: the outer ring's far edge
MIN_RING_PX = 3.0            # the ring is at least this wide on a small bulb
SAMPLES_PER_SIDE = 4         # pixels read per readout line on each side of each ring
# The outside's ON level over the background, as a share of the inside's, that flags the
# outline.  Measured on simulated frames: the true outline 0.000-0.019 (default and
# real-luminaire presets, 200 lamps), up to 0.07 around a bulb whose core (1-4x full scale)
# glares; an outline on a luminaire's hotspot (1x-8x) or a bulb's core 0.26-1.0.
MAX_LIT_SHARE = 0.15
# A clipped inside hides how bright the lamp is: then the share is of full scale.  True lamps
# up to 3x overexposed: <= 0.009 (a 2 DN glare); a bulb's clipped core inside its 5-40 DN
# striped glass (simulate.bulb_options): 0.033-0.083.
SATURATED_DN = 250.0
MAX_LIT_SHARE_SATURATED = 0.02
MIN_LIT_DN = 1.5             # below this the outside is background whatever the share (JPEG steps)
MIN_LINES = 6                # fewer lines on both rings: nothing to check
MAX_LINES = 240              # a larger lamp is read on every 2nd, 3rd, ... line: ~100 ON and
                             # ~100 OFF lines still, and the cost stays bounded
FRAME_STEP = 32              # frame background: median of every 32nd pixel of every 32nd row

FLAG = "outline_not_lamp"


@dataclass(frozen=True)
class OutlineCheck:
    """``ok``: nothing lit or striped outside the outline.  ``lit_share``: the outside ring's
    ON-line level over the background, over the inside ring's (nan: not checked);
    ``stripe_dn``: the outside ring's ON minus OFF level (DN); ``inside_dn``: the inside
    ring's ON level over the background (DN); ``lines``: readout lines compared;
    ``reason``: why it is flagged (None if ok)."""

    ok: bool
    lit_share: float = math.nan
    stripe_dn: float = math.nan
    inside_dn: float = math.nan
    lines: int = 0
    reason: str | None = None


def frame_background(gray: np.ndarray, step: int = FRAME_STEP) -> float:
    """The frame's background level (DN, stored values): the median of a sparse grid of
    pixels.  Once per frame; lamps cover far less than half of a ceiling photo."""
    sample = np.asarray(gray)[step // 2::step, step // 2::step].ravel()
    if sample.dtype != np.uint8 or not len(sample):
        return float(np.median(sample))
    # the same median from the histogram: a tenth of np.median's time on 12 MP frames
    below = np.cumsum(np.bincount(sample, minlength=256))
    n = len(sample)
    upper = int(np.searchsorted(below, n // 2, side="right"))
    lower = upper if n % 2 else int(np.searchsorted(below, n // 2 - 1, side="right"))
    return 0.5 * (lower + upper)


def ring_scales(minor_px: float) -> tuple[float, float]:
    """(near, far) scale factors of the outline that bound the outside ring: RING_GAP_PX
    beyond it at the minor semi-axis ``minor_px``, to RING_WIDTH_FRACTION beyond (and at least
    MIN_RING_PX wider)."""
    near = 1.0 + RING_GAP_PX / minor_px
    return near, max(1.0 + RING_WIDTH_FRACTION, near + MIN_RING_PX / minor_px)


def _centred_form(q: np.ndarray):
    """(centre (2,), m (2, 2)) with the ellipse q as (p - c)^T m (p - c) = 1 (pixels); in
    closed form (2 x 2), a tenth of the time of the linear-algebra calls."""
    q = np.asarray(q, float)
    a, b, c = float(q[0, 0]), 0.5 * float(q[0, 1] + q[1, 0]), float(q[1, 1])
    d, e = 0.5 * float(q[0, 2] + q[2, 0]), 0.5 * float(q[1, 2] + q[2, 1])
    det = a * c - b * b
    if not det > 0:
        raise ValueError("the outline is not an ellipse")
    cu, cv = (b * e - c * d) / det, (b * d - a * e) / det               # where the gradient vanishes
    k = -(d * cu + e * cv + float(q[2, 2]))                               # minus the value at the centre
    if not k * a > 0:
        raise ValueError("the outline is not a real ellipse")
    return np.array([cu, cv]), np.array([[a, b], [b, c]]) / k


_RINGS_LIB = load("rings", __file__)
_RINGS = _RINGS_LIB.ring_levels           # (rings.c; its SAMPLES is SAMPLES_PER_SIDE)
_RINGS.restype = None
_RINGS.argtypes = [ctypes.c_void_p] + [ctypes.c_long] * 4 + [ctypes.c_void_p, ctypes.c_long, ctypes.c_void_p,
                   ctypes.c_void_p, ctypes.c_double, ctypes.c_void_p, ctypes.c_long, ctypes.c_void_p, ctypes.c_int,
                   ctypes.c_void_p]


_STATISTICS = _RINGS_LIB.ring_statistics
_STATISTICS.restype = None
_STATISTICS.argtypes = [ctypes.c_void_p, ctypes.c_long, ctypes.c_void_p, ctypes.c_void_p]


def _ring_levels(gray, lut, lines, d_line, centre_across, m, scales, axis) -> np.ndarray:
    """(lines, rings) mean linearised level of each ring on each line, both sides, from
    SAMPLES_PER_SIDE pixels per side (evenly between the ring's bounds, to the nearest pixel);
    ``scales``: (rings, 2) scale factors of the outline that bound each ring.  ``lines`` must
    lie within the line extent of every scale.  Samples beyond the frame are left out (a lamp
    cut by the border: its outline runs on outside the frame); a ring with no sample in the
    frame on a line is NaN there.  In C (rings.c): a few thousand pixels per lamp, each an
    index computed from the line's chord."""
    gray = np.asarray(gray, dtype=np.uint8)        # read in place through its strides: a view costs no copy
    lines = np.ascontiguousarray(lines, dtype=np.int64)
    d_line = np.ascontiguousarray(d_line, dtype=float)
    m = np.ascontiguousarray(m, dtype=float)
    scales = np.ascontiguousarray(scales, dtype=float)
    table = None if lut is None else np.ascontiguousarray(lut, dtype=float)
    out = np.empty((len(lines), len(scales)))
    _RINGS(address(gray), gray.shape[0], gray.shape[1], gray.strides[0], gray.strides[1],
           None if table is None else address(table),
           len(lines), address(lines), address(d_line), float(centre_across), address(m), len(scales),
           address(scales), int(axis), address(out))
    return out


def _beyond_caps_on_level(gray, lut, c_line, centre_across, m, d_near, d_far, far, axis) -> float:
    """The ON level beyond the outline's caps (-inf if those lines are outside the frame):
    the lines ``d_near``..``d_far`` from the centre on either side hold no inside ring, so the
    outside ring there (the chord of the ``far`` scale) is whole lines, and their upper
    quartile stands for the level of their ON lines."""
    caps = np.concatenate([np.arange(math.ceil(c_line - d_far), math.floor(c_line - d_near) + 1),
                           np.arange(math.ceil(c_line + d_near), math.floor(c_line + d_far) + 1)])
    caps = caps[(caps >= 0) & (caps < gray.shape[axis])]
    if not len(caps):
        return -math.inf
    cap = _ring_levels(gray, lut, caps, caps - c_line, centre_across, m, np.array([[0.0, far]]), axis)[:, 0]
    cap = cap[np.isfinite(cap)]
    if not len(cap):
        return -math.inf
    k = int(0.75 * (len(cap) - 1))
    return float(np.partition(cap, k)[k])


def check_outline(gray: np.ndarray, conic_image: np.ndarray, *, readout_axis: str = "rows",
                  gamma: float = 1.0, frame_background_dn: float | None = None,
                  clipped: bool = False) -> OutlineCheck:
    """Check that nothing lit or striped lies just outside the outline ``conic_image`` (raw
    image pixels) on a uint8 frame (see the module docstring).  ``readout_axis``: "rows" or
    "columns" (resolved, not "auto").  ``frame_background_dn``: :func:`frame_background` of
    the frame, in stored DN (computed here if not given).  ``clipped``: the outline's fit
    found its plateau clipped (``EllipseFit.saturated``); a clipped inside ring counts as
    clipped too."""
    if readout_axis not in ("rows", "columns"):
        raise ValueError(f"readout_axis must be 'rows' or 'columns', got {readout_axis!r}")
    centre, m = _centred_form(conic_image)
    axis = 0 if readout_axis == "rows" else 1            # index of the across coordinate in (u, v)
    tr, det = m[0, 0] + m[1, 1], m[0, 0] * m[1, 1] - m[0, 1] ** 2
    minor = 1.0 / math.sqrt(0.5 * tr + math.sqrt(max(0.25 * tr * tr - det, 0.0)))   # largest eigenvalue
    near, far = ring_scales(minor)
    inner_lo = max(2.0 - far, 0.5)
    extent = math.sqrt(m[axis, axis] / det)              # the outline's half extent in lines
    # Lines where the inside ring is two pieces: within the line extent of its inner scale.
    half_extent = inner_lo * extent
    c_line = float(centre[1 - axis])
    first = max(math.ceil(c_line - half_extent), 0)
    last = min(math.floor(c_line + half_extent), gray.shape[axis] - 1)
    lines = np.arange(first, last + 1, max(1, math.ceil((last + 1 - first) / MAX_LINES)))
    if len(lines) < MIN_LINES:
        return OutlineCheck(True, lines=len(lines))
    lut = (255.0 * (np.arange(256) / 255.0) ** gamma) if gamma != 1.0 else None
    levels = _ring_levels(gray, lut, lines, lines - c_line, float(centre[axis]), m,
                          np.array([[2.0 - near, inner_lo], [near, far]]), axis)
    # In C (rings.c): the lines whose rings are in the frame; the inside ring's 10th and 90th
    # percentiles; the ON lines, inside at least half-way between them: the outside ring's median
    # on them and on the OFF lines (all of them if none is OFF), the inside ring's median and
    # 90th percentile on them.
    stats, work = np.empty(7), np.empty(6 * len(levels))
    _STATISTICS(address(levels), len(levels), address(work), address(stats))
    n_lines, _, _, out_on, out_off, inside_on, inside_p90 = stats.tolist()
    if n_lines < MIN_LINES:
        return OutlineCheck(True, lines=int(n_lines))
    frame_bg = frame_background(gray) if frame_background_dn is None else frame_background_dn
    frame_bg = min(max(float(frame_bg), 0.0), 255.0)
    bg = min(frame_bg if lut is None else float(255.0 * (frame_bg / 255.0) ** gamma), out_off)
    out_on = max(out_on, _beyond_caps_on_level(gray, lut, c_line, float(centre[axis]), m, extent * near,
                                               extent * far, far, axis))
    # clipped: a tenth of the inside ring's ON lines at full scale (its median may not be)
    saturated = clipped or inside_p90 >= (SATURATED_DN if lut is None else lut[int(SATURATED_DN)])
    inside = inside_on - bg
    lit = out_on - bg
    share = lit / inside if inside > 0 else math.inf
    stripe = out_on - out_off
    result = dict(lit_share=share, stripe_dn=stripe, inside_dn=inside, lines=int(n_lines))
    if lit >= MIN_LIT_DN and share > (MAX_LIT_SHARE_SATURATED if saturated else MAX_LIT_SHARE):
        return OutlineCheck(False, reason=f"lit pixels outside the outline ({lit:.1f} DN over the background, "
                                          f"{share:.0%} of the {inside:.1f} DN inside, stripes {stripe:.1f} DN): "
                                          f"a hotspot or a core, not the lamp's rim", **result)
    return OutlineCheck(True, **result)
