"""What one rolling-shutter row sees of a blinking lamp.

Time is in seconds on the lamp's clock.  Row ``i`` of the sensor (counted along the
readout axis) integrates light over [t0 + i*row_time, t0 + i*row_time + exposure].
"""
from __future__ import annotations

import numpy as np


def on_time_integral(times_s: np.ndarray, levels: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Integral of the LED drive from times_s[0] to each t (s), for a piecewise-constant drive.

    ``times_s``/``levels`` are edges as from ``protocol.waveform_edges``: the drive is
    ``levels[k]`` on [times_s[k], times_s[k+1]); the last level holds forever.
    """
    times_s = np.asarray(times_s, dtype=float)
    levels = np.asarray(levels, dtype=float)
    cum = np.concatenate(([0.0], np.cumsum(np.diff(times_s) * levels[:-1])))
    k = np.clip(np.searchsorted(times_s, t, side="right") - 1, 0, len(times_s) - 1)
    return cum[k] + (np.asarray(t, dtype=float) - times_s[k]) * levels[k]


def row_on_fraction(times_s, levels, t0_s: float, row_time_s: float, exposure_s: float,
                    n_rows: int) -> np.ndarray:
    """Fraction of each row's exposure (0..1) during which the LED was on.

    Rows 0..n_rows-1 start exposing at t0_s + i*row_time_s.  The edges must cover
    [t0_s, t0_s + (n_rows-1)*row_time_s + exposure_s].
    """
    start = t0_s + np.arange(n_rows) * row_time_s
    on = on_time_integral(times_s, levels, start + exposure_s) - on_time_integral(times_s, levels, start)
    return on / exposure_s
