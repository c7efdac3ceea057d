"""A lamp's shading along its readout lines, divided out before decoding.

The decoder models a lamp's row profile as gain x (ON fraction of each line) + offset, one
gain for the whole lamp: right for our flat diffuser, wrong for a real luminaire whose centre
is several times brighter than its rim (the lines through the hotspot are brighter when ON).
receiver.locate decodes a lamp as it is first, and divides its shading out only when that
fails and the lamp is shaded: the envelope below follows the frame's chip pattern too (a
one-chip ON run never fills an 83 us exposure), which a flat lamp's decode is better without.
The ON lines trace the shading as an upper envelope: the running maximum over a window longer
than the longest OFF run of a frame, smoothed over the same window.  Dividing it out leaves
the ON fractions the decoder models; the weights (pixel counts, i.e. inverse noise variances)
are scaled by the envelope squared so each line keeps its noise.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import uniform_filter1d

from . import protocol

# A frame holds the LED off for at most this many chips (docs/protocol.md §1).
MAX_OFF_CHIPS = 4
# Below this swing of the envelope (max / min over the weighted lines) the lamp is flat
# enough for the decoder's one gain, and the profile is left as it is.
MIN_SHADING_RATIO = 1.3


def envelope_window_lines(row_time_s: float, exposure_s: float) -> int:
    """Lines of the longest OFF run of a frame plus the exposure, and a margin."""
    return max(5, int(math.ceil((MAX_OFF_CHIPS * protocol.CHIP_S + exposure_s) / row_time_s)) + 3)


def well_measured_lines(weights: np.ndarray) -> np.ndarray:
    """The lines holding a quarter or more of the widest chord's pixels."""
    w = np.asarray(weights, dtype=float)
    return w >= 0.25 * w.max() if w.size and w.max() > 0 else np.zeros(len(w), bool)


def shading_envelope(profile, weights, window_lines: int) -> np.ndarray:
    """The ON level of each line (same units as ``profile``): upper envelope of the
    well-measured lines, extended flat past them."""
    y = np.asarray(profile, dtype=float)
    good = well_measured_lines(weights)
    if not good.any():
        return np.ones_like(y)
    idx = np.flatnonzero(good)
    core = y[idx[0]:idx[-1] + 1]
    n, win = len(core), min(window_lines, len(core))
    # Every window a whole one, shifted inward at the ends: a window cut short by the end
    # of the lamp can hold only an OFF run, and the envelope would drop into it.
    maxes = np.lib.stride_tricks.sliding_window_view(core, win).max(axis=1)
    start = np.clip(np.arange(n) - win // 2, 0, n - win)
    env = uniform_filter1d(maxes[start], win, mode="nearest")
    out = np.empty_like(y)
    out[idx[0]:idx[-1] + 1] = env
    out[:idx[0]] = env[0]
    out[idx[-1] + 1:] = env[-1]
    return out


def flatten_shading(profile, weights, row_time_s: float, exposure_s: float):
    """(profile, weights) with the lamp's shading divided out when it swings by
    MIN_SHADING_RATIO or more, else unchanged; and the swing."""
    y = np.asarray(profile, dtype=float)
    w = np.asarray(weights, dtype=float)
    env = shading_envelope(y, w, envelope_window_lines(row_time_s, exposure_s))
    good = well_measured_lines(w)
    lo = env[good].min() if good.any() else 0.0
    if not lo > 0:
        return y, w, float("nan")
    ratio = float(env[good].max() / lo)
    if ratio < MIN_SHADING_RATIO:
        return y, w, ratio
    env = np.maximum(env, lo)
    scale = env / env[good].max()
    return y / scale, w * scale ** 2, ratio
