"""The tracked frame: measure only around the lamps the track expects.

A lamp seen in the previous frame is expected where its outline was, moved on by its image
velocity; its window is that outline's bounding box with WINDOW_MARGIN of its size (at least
MIN_MARGIN_PX) to spare.  The outline is fitted inside the window only (no detection over the
frame) and the lamp keeps the ID its track decoded; every CONFIRM_EVERY frames the window's
row profile is decoded again, and a lamp whose ID does not confirm ends the fast path (the
tracker then runs the whole frame).  New lamps are found by the tracker's full-frame
re-detection on a schedule.

Pixels: the stored raster, (0, 0) at the centre of the top-left pixel; velocities px/s.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..camera.profile import CameraProfile
from ..geometry.conic import ellipse_to_conic
from ..image.ellipse import ROUGH_FLAG, FitError, fit_lamp, row_profile
from ..image.measure import checked_fit
from ..image.outline_check import FRAME_STEP, frame_background
from ..locate import SIGNAL_OOK, STATUS_OK, Fix, LampReport, focal_input, solve_fix
from ..signal.decoder import decode_rows

WINDOW_MARGIN = 0.25
MIN_MARGIN_PX = 12
CONFIRM_EVERY = 10
MAX_SIZE_CHANGE = 1.2           # a lamp's outline between two frames (1/30 s) changes less
# The outline checks' frame background from about this many pixels (each a cache miss on a frame
# fresh from the camera) on large frames: every 63rd of every 63rd row of 12 MP, where a still
# photo's check takes every 32nd.
BACKGROUND_SAMPLES = 3000
# A tracked lamp's outline from this many of its lit lines: 128 edge points fix it to ~0.01 px
# (tests/test_detect_ellipse.py), far below what its tilt and survey error do to the pose: the
# near-level walks' smoothed tracks (seeds 0-2) moved by <= 0.07 cm and 0.03 deg, for 4 % less
# time per tracked frame (make bench, median of 3 runs each: 10.2 -> 9.8 ms).
MAX_LINES = 64


@dataclass(frozen=True)
class Window:
    """What ``ellipse.fit_lamp`` needs of a blob: a search box and a rough outline."""
    bbox: tuple[int, int, int, int]
    centre_px: tuple[float, float]
    semi_axes_px: tuple[float, float]
    angle_rad: float = 0.0
    flags: frozenset = frozenset()
    partial: bool = False


@dataclass
class Expected:
    """A lamp the track expects: its last report (fit, ID, database entry), where and when,
    and how fast its image's centre and semi-axes were changing (px/s)."""
    report: LampReport
    t_s: float
    velocity_px_s: np.ndarray
    axes_rate_px_s: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def outline_at(self, t: float) -> np.ndarray:
        """The raw-image conic of the outline expected at t: the last one moved on at its rates
        (a lamp's size changes by px per frame as the camera moves; the fit from it converges
        in one pass when the guess is within a px)."""
        centre, axes, angle = self.report.image_ellipse()
        dt = t - self.t_s
        return ellipse_to_conic(np.asarray(centre) + self.velocity_px_s * dt,
                                np.maximum(np.asarray(axes) + self.axes_rate_px_s * dt, 1.0), angle)


def window_for(report: LampReport, shift_px: np.ndarray, width: int, height: int) -> Window | None:
    """The window of a lamp whose last outline was ``report.fit``, moved by ``shift_px``; None
    if it would leave the frame (the lamp may be cut by the border: the full frame decides)."""
    centre, axes, angle = report.image_ellipse()
    c = np.asarray(centre, float) + shift_px
    a = float(max(axes))
    margin = max(MIN_MARGIN_PX, WINDOW_MARGIN * a)
    half = a + margin
    u0, v0, u1, v1 = int(np.floor(c[0] - half)), int(np.floor(c[1] - half)), int(np.ceil(c[0] + half)) + 1, \
        int(np.ceil(c[1] + half)) + 1
    if u0 < 0 or v0 < 0 or u1 > width or v1 > height:
        return None
    return Window((u0, v0, u1, v1), (float(c[0]), float(c[1])), (float(axes[0]), float(axes[1])), float(angle))


def _fit_in(gray, win: Window, last: LampReport, predicted: np.ndarray, options: dict):
    """The lamp's outline in its window, searched from the ``predicted`` outline (raw-image
    conic); None if the fit fails or is not this lamp: its size more than MAX_SIZE_CHANGE off
    the last frame's, or its outline reaching the window's edge (a window that cut the lamp)."""
    try:
        fit = fit_lamp(gray, win, predicted=predicted, max_lines=MAX_LINES, **options)
    except (FitError, ValueError, np.linalg.LinAlgError):
        return None
    ratio = np.asarray(fit.semi_axes_px) / np.asarray(last.fit.semi_axes_px)
    if not np.all((ratio > 1 / MAX_SIZE_CHANGE) & (ratio < MAX_SIZE_CHANGE)):
        return None
    u0, v0, u1, v1 = win.bbox
    c, axes, _ = fit.image_ellipse()          # raw pixels, as the window
    a = float(max(axes))
    if c[0] - a < u0 + 2 or c[1] - a < v0 + 2 or c[0] + a > u1 - 3 or c[1] + a > v1 - 3:
        return None
    return fit


def measure_windows(gray: np.ndarray, expected: dict, t: float, camera: CameraProfile, *, confirm: bool,
                    solver_options: dict | None = None, adjust_observations=None, source: str = "<array>") -> Fix | None:
    """A Fix of the frame from the expected lamps' windows, or None if the fast path cannot
    stand in for the full frame (an ID does not confirm, or fewer than two lamps are left once
    those whose window leaves the frame, whose fit fails or whose outline fails its self-check
    (image.outline_check) or is rough (image.ellipse.ROUGH_FLAG) are dropped).  ``camera``: a profile with its readout axis resolved
    (not "auto")."""
    t_start = time.perf_counter()
    fix = Fix(status=STATUS_OK, source=source, image_size=(int(gray.shape[1]), int(gray.shape[0])))
    height, width = gray.shape
    dist = camera.dist_coeffs()
    model, fix.focal_input = focal_input(camera, None, None)
    K = camera.K(model.focal_px or model.focal_px_prior) if dist is not None else None
    background = None
    for lamp_id, exp in expected.items():
        shift = exp.velocity_px_s * (t - exp.t_s)
        win = window_for(exp.report, shift, width, height)
        if win is None:
            continue            # leaving the frame: the other lamps may still do
        rep = LampReport(win, id=lamp_id, lamp=exp.report.lamp, known=True, used=True, signal=SIGNAL_OOK)
        rep.fit = _fit_in(gray, win, exp.report, exp.outline_at(t), dict(readout_axis=camera.readout_axis, K=K, dist=dist,
                                                                          gamma=camera.gamma))
        if rep.fit is None:
            continue
        if background is None:
            background = frame_background(gray, step=max(FRAME_STEP, int(math.sqrt(gray.size / BACKGROUND_SAMPLES))))
        rep.fit, rep.outline = checked_fit(gray, rep.fit, readout_axis=camera.readout_axis, gamma=camera.gamma,
                                           frame_background_dn=background)
        if (rep.outline is not None and not rep.outline.ok) or ROUGH_FLAG in rep.fit.flags:
            continue            # lit or striped outside it, or rough: not this lamp's rim (the full frame decides)
        if confirm:
            rp = row_profile(gray, rep.fit, readout_axis=camera.readout_axis, gamma=camera.gamma)
            rep.decode = decode_rows(camera.in_time_order(rp.profile), camera.row_time_s, camera.exposure_s,
                                     weights=camera.in_time_order(rp.weights))
            if rep.decode.lamp_id != lamp_id:
                return None
        fix.lamps.append(rep)
    if len(fix.lamps) < 2:
        return None
    fix.timing_ms["ellipse"] = 1e3 * (time.perf_counter() - t_start)
    t_solve = time.perf_counter()
    obs = [r.observation() for r in fix.lamps]
    if adjust_observations is not None:
        obs = adjust_observations(obs)
    fix.status, fix.message = solve_fix(fix, obs, model, solver_options=solver_options)
    fix.timing_ms["solve"] = 1e3 * (time.perf_counter() - t_solve)
    fix.timing_ms["total"] = 1e3 * (time.perf_counter() - t_start)
    return fix
