"""The decoder's design envelope as random lamp-profile scenes (docs/protocol.md §4).

Each scene draws uniformly: camera-to-ceiling height 1-2 m, tilt 0-40 deg, focal length
2800-3300 px (lamp image rows = f D cos^2(tilt) / h, columns = f D cos(tilt) / h,
D = 0.175 m), exposure 1/12000 s or 50 or 20 us, lamp clock +-0.5 %, row-time prior off by up
to +-20 %, lamp gain 60-200 DN over 5-60 DN ambient, the image up to 30 % brighter in the
middle and +-10 % from side to side, read noise 1-4 DN, 2-4 e-/DN.  Shared by
tests/test_decoder.py and scripts/bench_decode.py so both measure the same envelope.
"""
from __future__ import annotations

import numpy as np

from . import protocol
from . import rolling_shutter as rs
from .decoder import COVER_GUARD_CHIPS, DecodeResult, decode_rows

ROW_TIMES_S = (8e-6, 11e-6, 18e-6, 22e-6)
EXPOSURES_S = (1 / 12000, 50e-6, 20e-6)


def draw_scene(rng: np.random.Generator, row_time_s: float, *, height_m=None, tilt_deg=None,
               exposure_s=None) -> dict:
    """Random scene parameters inside the envelope (keyword arguments pin some of them)."""
    h = rng.uniform(1.0, 2.0) if height_m is None else height_m
    tilt = np.deg2rad(rng.uniform(0, 40) if tilt_deg is None else tilt_deg)
    rows, cols = rs.lamp_image_extent(h, tilt, rng.uniform(2800, 3300))
    return dict(row_time_s=row_time_s, n_rows=int(round(rows)), width_px=cols,
                exposure_s=EXPOSURES_S[rng.integers(3)] if exposure_s is None else exposure_s,
                clock=rng.uniform(-0.005, 0.005), prior=rng.uniform(-0.2, 0.2),
                gain_dn=rng.uniform(60, 200), ambient_dn=rng.uniform(5, 60),
                read_noise_dn=rng.uniform(1, 4), electrons_per_dn=rng.uniform(2, 4),
                # gain across the image: centre up to 30 % brighter, +-10 % tilt
                envelope_curve=rng.uniform(0, 0.3), envelope_slope=rng.uniform(-0.1, 0.1))


def envelope(scene: dict) -> np.ndarray:
    """Per-row gain factor: the lamp image brighter in the middle and a little on one side."""
    x = np.linspace(-1, 1, scene["n_rows"])
    return (1 + scene["envelope_curve"] * (1 - x * x)) * (1 + scene["envelope_slope"] * x)


def render(rng: np.random.Generator, scene: dict, *, lamp_id=None, chips=None, flat=False):
    """(profile in DN, columns per row, t0_s) of a lamp sending ``lamp_id``'s frame, or
    ``chips`` repeated, or constant light at the mean level (``flat``)."""
    chip_s = protocol.CHIP_S * (1 + scene["clock"])
    t0 = rng.uniform(0, 2 * protocol.FRAME_S)
    n = int(np.ceil((t0 + scene["n_rows"] * scene["row_time_s"] + scene["exposure_s"]) / chip_s)) + 2
    if flat:
        times, levels, gain = np.array([0.0]), np.array([1]), scene["gain_dn"] / 2
    else:
        pattern = protocol.frame_chips(lamp_id) if chips is None else np.asarray(chips)
        times, levels = rs.edges_from_chips(np.resize(pattern, n), chip_s)
        gain = scene["gain_dn"]
    cols = rs.disc_columns(scene["n_rows"], scene["width_px"])
    y = rs.render_row_profile(times, levels, t0, scene["row_time_s"], scene["exposure_s"],
                              scene["n_rows"], gain_dn=gain, ambient_dn=scene["ambient_dn"],
                              columns=cols, envelope=envelope(scene),
                              electrons_per_dn=scene["electrons_per_dn"],
                              read_noise_dn=scene["read_noise_dn"], rng=rng)
    return y, cols, t0


def decode(scene: dict, y: np.ndarray, cols: np.ndarray) -> DecodeResult:
    """Decode with the scene's row-time prior (the true row time is within +-20 % of it)."""
    return decode_rows(y, scene["row_time_s"] / (1 + scene["prior"]), scene["exposure_s"],
                       weights=cols)


def holds_frame(scene: dict) -> bool:
    """Does the lamp image's window span one frame (plus the decoder's guard, clock included)?"""
    window = (scene["n_rows"] - 1) * scene["row_time_s"] + scene["exposure_s"]
    return window >= protocol.FRAME_S * (1 + scene["clock"]) + COVER_GUARD_CHIPS * protocol.CHIP_S
