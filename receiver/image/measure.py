"""One call from a frame to per-lamp measurements: blob, sub-pixel outline, row profile.

    gray = detect.load_image("frame.jpg")
    for m in measure_lamps(gray, profile, focal_px=3000.0):
        m.fit.conic           # ideal (undistorted) image conic, pixels -> pose solver
        m.rows.profile        # -> decoder.decode_rows(profile.in_time_order(m.rows.profile),
                              #        profile.row_time_s, profile.exposure_s,
                              #        weights=profile.in_time_order(m.rows.weights))
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..camera.profile import CameraProfile
from .detect import Blob, detect_blobs, lamp_blobs
from .ellipse import EllipseFit, FitError, RowProfile, fit_lamp, row_profile


@dataclass
class LampMeasurement:
    """``fit``/``rows`` are None when the outline could not be fitted (``error`` says why)."""

    blob: Blob
    fit: EllipseFit | None
    rows: RowProfile | None
    error: str | None = None


def measure_lamps(gray: np.ndarray, profile: CameraProfile, focal_px: float | None = None, *,
                  gamma: float | None = None, include_partial: bool = False,
                  scale: int = 4) -> list[LampMeasurement]:
    """Detect lamps in a uint8 grayscale frame and measure each accepted one.

    ``focal_px`` (default: the profile's) is only needed to undistort edge points when the
    profile has distortion.  ``gamma``: the JPEG's display gamma (default: the profile's).
    Row profiles are in increasing line index (``profile.in_time_order`` puts them in
    exposure order).  Partial lamps (touching the border) are measured only with
    ``include_partial``; their outline is an arc and their fit is flagged "partial".
    """
    if gray.shape != (profile.height, profile.width):
        raise ValueError(f"image is {gray.shape[1]}x{gray.shape[0]} but the camera profile "
                         f"{profile.name!r} is {profile.width}x{profile.height}")
    gamma = profile.gamma if gamma is None else gamma
    dist = profile.dist_coeffs()
    K = profile.K(focal_px) if dist is not None else None
    out = []
    for blob in lamp_blobs(detect_blobs(gray, scale=scale, readout_axis=profile.readout_axis),
                           include_partial=include_partial):
        try:
            fit = fit_lamp(gray, blob, readout_axis=profile.readout_axis, K=K, dist=dist, gamma=gamma)
            rows = row_profile(gray, fit, readout_axis=profile.readout_axis, gamma=gamma)
        except (FitError, ValueError) as e:
            out.append(LampMeasurement(blob, None, None, str(e)))
            continue
        out.append(LampMeasurement(blob, fit, rows))
    return out
