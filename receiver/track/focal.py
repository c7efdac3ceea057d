"""The focal length from the stream itself: tilted frames fix it, level frames borrow it.

One photo fixes f only when the camera is tilted, and then only as well as the lamps' tilts
allow (reports/focal).  A walk has tilted frames now and then; their lamp observations are kept
and calibrated jointly (receiver.pose.focal_calibration: one f, each frame's pose, each lamp's
tilt), which separates f from the lamps' tilts as `vlp camera calibrate-focal` does for photos.
Frames of one tilt (a wrist flick lasts a few frames) see the same lamps from nearly the same
place and so share their error: the calibration waits for MIN_EVENTS separate tilts and
takes at most MAX_FRAMES frames, spread over the tilts and their lamps.  Its reported sigma
counts the tilts, not the frames (:func:`tilt_sigma`); the track's solves keep the
calibration's own sigma as their prior (FocalEstimate.prior_sigma_px).  A calibration whose
model does not fit its frames (misfit over MAX_MISFIT: the motion during their readout not yet
undone) is only the start of the next smoothing (StreamFocal.latest), never the track's f.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.special import chdtri

from ..pose import CameraModel, InstallationPrior, LampObservation
from ..pose.focal_calibration import CalibrationError, calibrate_focal
from ..pose.refine import N_LAMP

MIN_TILT_RAD = math.radians(5.0)    # frames less tilted than this hardly inform f
EVENT_GAP_S = 0.2                   # tilted frames further apart in time are separate tilts
MIN_EVENTS = 2
# The lamps' installation errors learned from the whole stream (learn_lamps): from at most this
# many frames, spread evenly over it (the joint fit is dense in every frame's pose).
MAX_LAMP_FRAMES = 100
# A lamp's learned offsets beyond this chi-square (5 dof) quantile of its prior say the frames
# were wrong, not the lamp (without the motion model, the turning walk's readout motion went
# into the lamps' tilts: 6-9 deg, chi-square 200-530; the true installations' are below 12).
LAMP_FALSE_ALARM = 1e-3
# Eight frames left the smoothed f 1-5 % off on the near-level walks (seeds 0-2, six smoothing
# passes), 24 frames 1.0-1.7 %: the edge noise of one tilt's few frames is part of the error.
MAX_FRAMES = 24
# A joint calibration over frames whose readout motion was undone only by each lamp's image path
# misfits by 800-40000 and its f is 2-26 % off (near-level walks, seeds 0-2); once the camera's
# path is undone (the tracker's smoothing) it is 3-250 and within 1 %.
MAX_MISFIT = 500.0


class _Frame(NamedTuple):
    """A tilted frame as offered to :meth:`StreamFocal.add`: t s, tilt rad, its own f and sigma px."""

    t: float
    tilt_rad: float
    observations: list
    single_focal_px: float
    single_sigma_px: float
    event: int                      # which tilt (1, 2, ...) the frame belongs to


def tilt_sigma(sigma_px: float, frames: int, events: int) -> float:
    """The calibration's sigma (px) for ``frames`` frames from ``events`` tilts.  The joint
    calibration treats every frame's edge noise as independent, but frames of one tilt share
    the error of their view (the motion left in them, the lamps' tilts seen from one place):
    the effective sample size is the number of tilts, so the sigma grows by sqrt(frames/tilts)."""
    return sigma_px * math.sqrt(max(frames, 1) / max(min(events, frames), 1))


@dataclass(frozen=True)
class FocalEstimate:
    """f (px) and its 1-sigma, from ``frames`` frames of ``events`` separate tilts.
    ``fit_sigma_px``: a joint calibration's own sigma (every frame independent), narrower."""
    focal_px: float
    sigma_px: float
    frames: int
    events: int
    source: str          # "stream" (joint calibration), "frames" (single-frame mean), "profile"
    fit_sigma_px: float | None = None
    # A joint calibration's chi-square per degree of freedom: 3-80 once the readout motion is
    # undone along the track (near-level walks), thousands when it is not, and its f then a guess.
    misfit: float | None = None

    @property
    def prior_sigma_px(self) -> float:
        """The sigma of f as the track's solves take it: the fit's own where there is one.
        The smoothing passes are held by this prior; one as wide as sigma_px lets their fixes
        follow each frame's own f and the passes wander (near-level walk, seed 0: f -22 %)."""
        return self.sigma_px if self.fit_sigma_px is None else self.fit_sigma_px


class StreamFocal:
    """Collects tilted frames (:meth:`add`) and keeps :attr:`estimate` up to date."""

    def __init__(self, camera: CameraModel, installation: InstallationPrior | None = None,
                 start: FocalEstimate | None = None, lamps: dict | None = None):
        self.camera, self.installation = camera, installation
        self.lamps = lamps              # the lamps' learned installation errors (learn_lamps), if any
        self.estimate: FocalEstimate | None = start     # the track's f: the latest that fits its frames
        self.latest: FocalEstimate | None = start       # the latest calibration, whatever its misfit
        self._frames: list[_Frame] = []
        self._events = 0
        self._last_t = -math.inf
        self._calibrated_with = 0
        self._adopted = False

    def add(self, t: float, observations: list[LampObservation], tilt_rad: float,
            single_focal_px: float, single_sigma_px: float) -> bool:
        """Offer a frame (its lamps, camera tilt, and its own f estimate or NaN); returns True
        when it was calibrated again (:attr:`latest` changed).  The joint calibration reruns
        when a new tilt begins (the ones before it are complete)."""
        if tilt_rad < MIN_TILT_RAD or len(observations) < 2:
            return False
        new_event = t - self._last_t > EVENT_GAP_S
        self._last_t = t
        if self._adopted:
            self._events += new_event
            self._frames.append(_Frame(t, tilt_rad, observations, single_focal_px, single_sigma_px, self._events))
            return False
        if new_event and self._events >= MIN_EVENTS and self.calibrate():
            self._events += 1
            self._frames.append(_Frame(t, tilt_rad, observations, single_focal_px, single_sigma_px, self._events))
            return True
        self._events += new_event
        self._frames.append(_Frame(t, tilt_rad, observations, single_focal_px, single_sigma_px, self._events))
        # One tilt's frames share their errors (and a fast one can be far off): no estimate
        # before MIN_EVENTS of them.
        if self._events >= MIN_EVENTS and (self.estimate is None or self.estimate.source == "frames"):
            self._frame_mean()
        return False

    @property
    def events(self) -> int:
        """Separate tilts seen so far."""
        return self._events

    def adopt(self, estimate: FocalEstimate) -> None:
        """Take a better estimate from outside (the tracker's fixed-lag smoothing): the frames'
        own calibration stops, it would only be worse."""
        self.estimate = self.latest = estimate
        self._adopted = True

    def calibrate(self) -> bool:
        """Calibrate jointly on the frames so far (MIN_EVENTS tilts at least); True if it did."""
        if self._adopted or self._events < MIN_EVENTS or len(self._frames) <= self._calibrated_with:
            return False
        chosen = self._chosen()
        try:
            cal = calibrate_focal([fr.observations for fr in chosen], self.camera, installation=self.installation,
                                  lamp_priors=self.lamps)
        except (CalibrationError, ValueError, np.linalg.LinAlgError):
            return False
        if not (np.isfinite(cal.focal_px) and cal.focal_sigma_px > 0):
            return False
        self._calibrated_with = len(self._frames)
        sigma = tilt_sigma(cal.focal_sigma_px, cal.frames_used, len({fr.event for fr in chosen}))
        self.latest = FocalEstimate(cal.focal_px, sigma, cal.frames_used, self._events, "stream",
                                    cal.focal_sigma_px, cal.misfit)
        if cal.misfit <= MAX_MISFIT:
            self.estimate = self.latest
        return True

    def _chosen(self) -> list:
        """At most MAX_FRAMES frames, the most tilted first, one per (tilt, lamp set) before
        any second one."""
        order = sorted(self._frames, key=lambda fr: -fr.tilt_rad)
        seen, first, rest = set(), [], []
        for fr in order:
            key = (round(fr.t / EVENT_GAP_S), tuple(sorted(str(o.lamp_id) for o in fr.observations)))
            (rest if key in seen else first).append(fr)
            seen.add(key)
        return (first + rest)[:MAX_FRAMES]

    def _frame_mean(self) -> bool:
        """Before the joint calibration: the frames' own estimates, inverse-variance weighted,
        widened by their spread (they share the lamps' tilt errors) and to at least 2 %."""
        f = np.array([fr.single_focal_px for fr in self._frames], float)
        s = np.array([fr.single_sigma_px for fr in self._frames], float)
        ok = np.isfinite(f) & np.isfinite(s) & (s > 0)
        if not np.any(ok):
            return False
        w = 1.0 / s[ok] ** 2
        mean = float(np.sum(w * f[ok]) / np.sum(w))
        sigma = max(float(np.sqrt(1.0 / np.sum(w))), float(np.std(f[ok])), 0.02 * mean)
        self.estimate = FocalEstimate(mean, sigma, int(ok.sum()), self._events, "frames")
        if self.latest is None or self.latest.source == "frames":
            self.latest = self.estimate
        return True


def learn_lamps(frames: list[list[LampObservation]], camera: CameraModel, focal: FocalEstimate,
                installation: InstallationPrior | None = None) -> dict | None:
    """What a stream teaches of its lamps: lamp ID -> (mean (5,), sigma (5,)) of each lamp's
    installation offsets (centre 3 m world, tilt 2 rad: receiver.pose.refine's dc, t), from one
    joint MAP over ``frames`` (each frame's identified lamps; at most MAX_LAMP_FRAMES, evenly
    spread) with f free about ``focal`` (receiver.pose.focal_calibration: one f, every frame's
    pose, every lamp's offsets under the installation prior); None if it fails.

    Why: with two lamps in view, the camera's rotation about their baseline comes from the two
    lamps' normals, i.e. from their tilts (0.5 deg sd) which a single frame cannot tell from the
    camera's; the whole stream sees each lamp from many places and together with other lamps.
    The common rotation of all the lamps stays held by the database prior (the joint MAP's zero
    mean): it is the one thing the stream cannot learn.  The sigmas are the fit's own widened by
    the root of its misfit (the frames' errors beyond the edge noise: motion left in them, one
    place's frames sharing their view) and at most the prior's; a lamp whose learned offsets
    the prior finds implausible (LAMP_FALSE_ALARM) keeps the prior."""
    if len(frames) > MAX_LAMP_FRAMES:
        frames = [frames[int(k)] for k in np.linspace(0, len(frames) - 1, MAX_LAMP_FRAMES)]
    search = CameraModel(camera.cx, camera.cy, camera.fy_over_fx, focal_px_prior=focal.focal_px,
                         focal_prior_sigma_rel=max(focal.prior_sigma_px / focal.focal_px, 1e-3))
    try:
        cal = calibrate_focal(frames, search, installation=installation)
    except (CalibrationError, ValueError, np.linalg.LinAlgError):
        return None
    if not np.isfinite(cal.focal_px):
        return None
    inst = InstallationPrior() if installation is None else installation
    by_id = {o.lamp_id: o for lamps in frames for o in lamps}
    out = {}
    for lamp_id, offset in cal.lamp_offset_m.items():
        prior = inst.offset_sigmas(by_id[lamp_id])
        mean = np.r_[offset, cal.lamp_tilt_rad[lamp_id]]
        # (The fit's own sigmas, 0.06 deg and 1 mm on the near-level walk, worked as well; with
        # the misfit at ~70 the widened ones are the prior's: only the mean moves.)
        sigma = np.minimum(np.asarray(cal.lamp_sigma[lamp_id], float) * math.sqrt(max(cal.misfit, 1.0)), prior)
        d2 = np.sum(np.divide(mean, prior, out=np.zeros(N_LAMP), where=prior > 0) ** 2)
        if np.all(np.isfinite(mean)) and np.all(np.isfinite(sigma)) and d2 <= chdtri(N_LAMP, LAMP_FALSE_ALARM):
            out[lamp_id] = (mean, sigma)
    return out or None
