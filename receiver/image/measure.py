"""One call from a frame to per-lamp measurements: blob, sub-pixel outline, its self-check,
row profile.

    gray = detect.load_image("frame.jpg")
    for m in measure_lamps(gray, profile, focal_px=3000.0):
        m.fit.conic           # ideal (undistorted) image conic, pixels -> pose solver
        m.check.ok            # nothing lit or striped just outside the outline (outline_check);
                              #   a failed check also puts outline_check.FLAG in m.fit.flags
        m.rows.profile        # -> decoder.decode_rows(profile.in_time_order(m.rows.profile),
                              #        profile.row_time_s, profile.exposure_s,
                              #        weights=profile.in_time_order(m.rows.weights))
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..camera.profile import READOUT_AUTO, CameraProfile
from .detect import Blob, detect_blobs, lamp_blobs
from .ellipse import EllipseFit, FitError, RowProfile, fit_lamp, row_profile
from .outline_check import FLAG as OUTLINE_FLAG, OutlineCheck, check_outline, frame_background


@dataclass
class LampMeasurement:
    """``fit``/``rows`` are None when the outline could not be fitted (``error`` says why);
    ``check``: the outline's self-check (None without a fit, for a partial lamp, or when not
    asked for)."""

    blob: Blob
    fit: EllipseFit | None
    rows: RowProfile | None
    error: str | None = None
    check: OutlineCheck | None = None


def checked_fit(gray: np.ndarray, fit: EllipseFit, *, readout_axis: str, gamma: float,
                frame_background_dn: float) -> tuple[EllipseFit, OutlineCheck | None]:
    """``fit`` and its outline self-check (outline_check.check_outline); a fit whose outline
    has lit or striped pixels outside it comes back with OUTLINE_FLAG in its flags.  A lamp
    cut by the frame border is not checked (None): the lamp itself lies beyond its arc's
    ellipse there, and such a fit is never used for a pose."""
    if "partial" in fit.flags:
        return fit, None
    check = check_outline(gray, fit.conic_image, readout_axis=readout_axis, gamma=gamma,
                          frame_background_dn=frame_background_dn, clipped=fit.saturated)
    if not check.ok:
        fit = dataclasses.replace(fit, flags=fit.flags | {OUTLINE_FLAG})
    return fit, check


def measure_lamps(gray: np.ndarray, profile: CameraProfile, focal_px: float | None = None, *,
                  gamma: float | None = None, include_partial: bool = False,
                  scale: int = 4, check: bool = True) -> list[LampMeasurement]:
    """Detect lamps in a uint8 grayscale frame and measure each accepted one.

    ``focal_px`` (default: the profile's) is only needed to undistort edge points when the
    profile has distortion.  ``gamma``: the JPEG's display gamma (default: the profile's).
    Row profiles are in increasing line index (``profile.in_time_order`` puts them in
    exposure order).  Partial lamps (touching the border) are measured only with
    ``include_partial``; their outline is an arc and their fit is flagged "partial".
    ``check``: run the outline self-check on each fit (``LampMeasurement.check``).
    """
    if gray.shape != (profile.height, profile.width):
        raise ValueError(f"image is {gray.shape[1]}x{gray.shape[0]} but the camera profile "
                         f"{profile.name!r} is {profile.width}x{profile.height}")
    if profile.readout_axis == READOUT_AUTO:
        raise ValueError(f"the camera profile {profile.name!r} has readout_axis auto: resolve it for the "
                         f"frame first (profile.with_readout_axis, receiver.readout.lamps_readout_axis)")
    gamma = profile.gamma if gamma is None else gamma
    dist = profile.dist_coeffs()
    K = profile.K(focal_px) if dist is not None else None
    out = []
    background = frame_background(gray) if check else None
    for blob in lamp_blobs(detect_blobs(gray, scale=scale, readout_axis=profile.readout_axis),
                           include_partial=include_partial):
        try:
            fit = fit_lamp(gray, blob, readout_axis=profile.readout_axis, K=K, dist=dist, gamma=gamma)
            rows = row_profile(gray, fit, readout_axis=profile.readout_axis, gamma=gamma)
        except (FitError, ValueError) as e:
            out.append(LampMeasurement(blob, None, None, str(e)))
            continue
        outline = None
        if check:
            fit, outline = checked_fit(gray, fit, readout_axis=profile.readout_axis, gamma=gamma,
                                       frame_background_dn=background)
        out.append(LampMeasurement(blob, fit, rows, check=outline))
    return out
