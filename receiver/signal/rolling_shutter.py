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


# ---------------------------------------------------------------------------------------
# Row-profile model: what a lamp's image looks like after averaging each row over the disc
# ---------------------------------------------------------------------------------------

def edges_from_chips(chips, chip_s: float, t_start_s: float = 0.0):
    """Edges (times_s, levels) of a drive that sends ``chips`` (0/1), ``chip_s`` seconds each.

    Consecutive equal chips merge into one level, as in ``protocol.waveform_edges``.  The
    last level holds forever (``on_time_integral`` convention), so pass enough chips.
    """
    chips = np.asarray(chips)
    if chips.ndim != 1 or chips.size == 0:
        raise ValueError("chips must be a non-empty 1-D array of 0/1")
    if not np.all((chips == 0) | (chips == 1)):
        raise ValueError("chips must be 0 or 1")
    if not chip_s > 0:
        raise ValueError(f"chip_s must be > 0 s, got {chip_s}")
    chips = chips.astype(np.uint8)
    starts = np.concatenate(([0], np.flatnonzero(np.diff(chips)) + 1))
    return t_start_s + starts * chip_s, chips[starts]


def disc_columns(n_rows: int, width_px: float) -> np.ndarray:
    """Number of image columns a lamp's elliptical image covers in each of its ``n_rows`` rows.

    The ellipse spans ``n_rows`` rows along the readout axis and ``width_px`` columns at its
    widest row.  Every row gets at least one column, so edge rows are noisy but present.
    """
    if n_rows < 1:
        raise ValueError(f"n_rows must be >= 1, got {n_rows}")
    if not width_px >= 1:
        raise ValueError(f"width_px must be >= 1, got {width_px}")
    # Row centres at (i + 0.5) relative to the ellipse's vertical extent [0, n_rows].
    v = (np.arange(n_rows) + 0.5) / n_rows * 2.0 - 1.0
    return np.maximum(1, np.round(width_px * np.sqrt(np.clip(1.0 - v * v, 0.0, 1.0)))).astype(int)


def render_row_profile(times_s, levels, t0_s: float, row_time_s: float, exposure_s: float,
                       n_rows: int, *, gain_dn: float = 180.0, ambient_dn: float = 20.0,
                       columns=None, envelope=None, electrons_per_dn: float = 4.0,
                       read_noise_dn: float = 2.0,
                       quantize: bool = True, full_scale_dn: float = 255.0,
                       rng: np.random.Generator | None = None) -> np.ndarray:
    """Simulated lamp row profile: mean pixel value (DN) of each row over the lamp's columns.

    Each pixel of row ``i`` reads ``ambient_dn + gain_dn * f_i`` (``f_i`` from
    ``row_on_fraction``) plus shot noise (Poisson in electrons, ``electrons_per_dn``
    electrons per DN) and Gaussian read noise (``read_noise_dn``), is clipped to
    [0, ``full_scale_dn``] (saturation) and, with ``quantize``, rounded to an integer as an
    8-bit sensor would.  Row ``i`` averages ``columns[i]`` such pixels (default: 1 column per
    row); pass ``disc_columns(...)`` to model a round lamp.  ``envelope`` (one factor per row,
    default 1) scales the gain row by row: a diffuser brighter in the middle, vignetting.  The noise is drawn from ``rng``
    (a seeded ``numpy.random.Generator``); ``rng=None`` gives the noiseless, unclipped,
    unquantised profile.  Use ``columns`` as the decoder's per-row weights.
    """
    if n_rows < 1:
        raise ValueError(f"n_rows must be >= 1, got {n_rows}")
    if not (row_time_s > 0 and exposure_s > 0):
        raise ValueError("row_time_s and exposure_s must be > 0 s")
    if electrons_per_dn <= 0 or read_noise_dn < 0:
        raise ValueError("electrons_per_dn must be > 0 and read_noise_dn >= 0")
    gain = gain_dn if envelope is None else gain_dn * np.asarray(envelope, dtype=float)
    if np.shape(gain) not in ((), (n_rows,)):
        raise ValueError(f"envelope must have {n_rows} values, got shape {np.shape(gain)}")
    mean_dn = ambient_dn + gain * row_on_fraction(times_s, levels, t0_s, row_time_s,
                                                  exposure_s, n_rows)
    if rng is None:
        return mean_dn
    cols = np.ones(n_rows, dtype=int) if columns is None else np.asarray(columns, dtype=int)
    if cols.shape != (n_rows,) or np.any(cols < 1):
        raise ValueError(f"columns must be {n_rows} integers >= 1")
    # Simulate every pixel (not just the row mean) so that clipping and rounding act on
    # single pixels as they do on a sensor; rows are padded to the widest and masked.
    width = int(cols.max())
    mask = np.arange(width)[None, :] < cols[:, None]
    electrons = np.clip(mean_dn, 0.0, None)[:, None] * electrons_per_dn
    pix = rng.poisson(np.broadcast_to(electrons, (n_rows, width))) / electrons_per_dn
    pix = pix + rng.normal(0.0, read_noise_dn, size=pix.shape) if read_noise_dn > 0 else pix
    pix = np.clip(pix, 0.0, full_scale_dn)
    if quantize:
        pix = np.round(pix)
    return np.where(mask, pix, 0.0).sum(axis=1) / cols


LAMP_DIAMETER_M = 0.175


def lamp_image_extent(height_m: float, tilt_rad: float = 0.0, focal_px: float = 3000.0,
                      diameter_m: float = LAMP_DIAMETER_M) -> tuple[float, float]:
    """Approximate (rows, columns) spanned by a ceiling lamp's image.

    ``height_m`` is the camera-to-ceiling distance; the lamp is seen ``tilt_rad`` off the
    ceiling normal with the camera pointed at it, so it is ``height_m / cos(tilt)`` away and
    its disc is foreshortened by ``cos(tilt)``, taken (worst case) along the readout axis:
    rows = f D cos^2(tilt) / h, columns = f D cos(tilt) / h.
    """
    if not (height_m > 0 and focal_px > 0 and diameter_m > 0):
        raise ValueError("height_m, focal_px and diameter_m must be > 0")
    if not 0 <= tilt_rad < np.pi / 2:
        raise ValueError(f"tilt_rad must be in [0, pi/2), got {tilt_rad}")
    cos_t = np.cos(tilt_rad)
    cols = focal_px * diameter_m * cos_t / height_m
    return cols * cos_t, cols
