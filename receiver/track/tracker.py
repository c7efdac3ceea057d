"""Localization and calibration over a stream of frames: :class:`Tracker`.

    tracker = Tracker(db, camera)
    for t, frame in frames:
        tracked = tracker.update(frame, t)      # causal: the filtered state at t
    smoothed = tracker.smoothed()               # every frame again, with all of the stream

Per frame (``update``): the frame goes through ``receiver.locate`` with the focal length the
stream has learned so far as a prior (receiver.track.focal) and, once the track knows the
camera's velocity and rate of turn, with the motion during the readout undone on every lamp
(receiver.track.motion).  The fix is checked against the track's prediction (squared
Mahalanobis distance of position and of attitude, each against GATE_D2): a fix that disagrees
is an outlier, reported and not fused; OUTLIERS_TO_RESTART in a row mean the camera really is
elsewhere (a jump) and the track restarts there.  A frame without a fix coasts on the
prediction with a growing sigma; after MAX_COAST_S without a fused fix the track is lost.

``smoothed``: every frame is solved again with the final focal length and the motion from the
first pass, filtered forwards and smoothed backwards (Rauch-Tung-Striebel) within each piece
of track between restarts.

Frames: world and camera as in docs/conventions.md; t in seconds (the frame time: the middle
readout line's exposure start); positions m, angles rad, f px.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from ..camera.profile import CameraProfile
from ..geometry.attitude import rotation_from_euler, tilt_from_rotation, wrap_angle
from ..locate import STATUS_UNREADABLE, Fix, _r, locate
from ..pose import FOCAL_ESTIMATED, STATUS_OK, CameraModel, InstallationPrior, solve_pose
from .filter import ConstantVelocity, smooth
from .focal import FocalEstimate, StreamFocal
from .motion import Motion, correct_observation

GATE_D2 = 16.27                 # chi-square 3 dof, 0.999
OUTLIERS_TO_RESTART = 3
MAX_COAST_S = 0.5
POSITION_ACCEL_PSD = 4.0        # (m/s^2)^2/Hz: a hand-held phone's sway and steps
ANGLE_ACCEL_PSD = 400.0         # (rad/s^2)^2/Hz: wrist tilts of ~10 deg within 0.3 s
MAX_GAP_FOR_IMAGE_VELOCITY_S = 0.1
SMOOTHING_PASSES = 3
MIN_FUSED_FOR_RATES = 3
MIN_POSITION_SIGMA_M = 0.002    # a fix is never trusted below this (survey, lamp tilt)
MIN_ANGLE_SIGMA_RAD = math.radians(0.05)

# How a frame was used (TrackedFrame.use).
USE_STARTED = "started"         # the first fix of a (new) track
USE_FUSED = "fused"
USE_OUTLIER = "outlier"         # the fix disagrees with the track beyond its covariance
USE_RESTARTED = "restarted"     # OUTLIERS_TO_RESTART outliers in a row: the track starts again here
USE_COASTING = "coasting"       # no fix: the prediction, with its growing sigma
USE_LOST = "lost"               # no fix and nothing to coast on: no position
USE_BAD_TIME = "bad_timestamp"  # t not after the previous frame's: not used
USES = (USE_STARTED, USE_FUSED, USE_OUTLIER, USE_RESTARTED, USE_COASTING, USE_LOST, USE_BAD_TIME)


@dataclass
class TrackedFrame:
    """One frame: its own ``fix`` (as receiver.locate gives it) and the track's state at ``t_s``
    (NaN when lost).  Rates: ``velocity_m_s`` (world), ``euler_rate_rad_s``."""

    index: int
    t_s: float
    fix: Fix
    use: str
    position_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    velocity_m_s: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    euler_rad: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    euler_rate_rad_s: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    sigma_position_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    sigma_euler_rad: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    focal: FocalEstimate | None = None
    innovation_d2: tuple[float, float] = (math.nan, math.nan)    # position, attitude
    motion_corrected: str | None = None     # "track" (3-D motion), "image" (each lamp's image motion)
    raw_observations: list = field(default_factory=list, repr=False)

    @property
    def has_position(self) -> bool:
        return bool(np.all(np.isfinite(self.position_m)))

    @property
    def R_world_from_camera(self) -> np.ndarray:
        return rotation_from_euler(*self.euler_rad) if self.has_position else np.full((3, 3), np.nan)

    def to_json(self) -> dict:
        """The frame's own fix (every field of `vlp locate`) plus ``t_s``, ``frame`` and ``track``:
        the tracked state in metres, degrees, pixels (NaN -> null)."""
        d = self.fix.to_json()
        has = self.has_position
        f = self.focal
        d.update({"t_s": _r(self.t_s, 6), "frame": self.index, "track": {
            "use": self.use,
            "position_m": _r(self.position_m, 5) if has else None,
            "velocity_m_s": _r(self.velocity_m_s, 4) if has else None,
            "euler_deg": _r(np.degrees(self.euler_rad), 4) if has else None,
            "euler_rate_deg_s": _r(np.degrees(self.euler_rate_rad_s), 3) if has else None,
            "R_world_from_camera": _r(self.R_world_from_camera, 7) if has else None,
            "focal_px": None if f is None else _r(f.focal_px, 2),
            "sigma": {"position_m": _r(self.sigma_position_m, 5) if has else None,
                      "angles_deg": _r(np.degrees(self.sigma_euler_rad), 4) if has else None,
                      "focal_px": None if f is None else _r(f.sigma_px, 2)},
            "focal_from": None if f is None else {"source": f.source, "frames": f.frames, "tilts": f.events},
            "innovation_d2": {"position": _r(self.innovation_d2[0], 2), "attitude": _r(self.innovation_d2[1], 2)},
            "motion_corrected": self.motion_corrected}})
        return d


def _conic_centre(q: np.ndarray) -> np.ndarray:
    return np.linalg.solve(q[:2, :2], -q[:2, 2])


def _measurement(fix: Fix) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(position, its covariance, Euler angles, their covariance) of an ok fix, sigmas floored."""
    sp = np.maximum(np.nan_to_num(fix.sigma_position_m, nan=1.0), MIN_POSITION_SIGMA_M)
    sa = np.maximum(np.nan_to_num(fix.sigma_euler_rad, nan=1.0), MIN_ANGLE_SIGMA_RAD)
    return fix.position_m, np.diag(sp ** 2), fix.euler_rad, np.diag(sa ** 2)


class _Segment:
    """One piece of track between (re)starts: a position and an attitude filter."""

    def __init__(self, t: float, fix: Fix):
        p, Rp, a, Ra = _measurement(fix)
        self.position = ConstantVelocity(POSITION_ACCEL_PSD, rate_sigma=1.5)
        self.attitude = ConstantVelocity(ANGLE_ACCEL_PSD, rate_sigma=math.radians(60))
        self.position.start(t, p, Rp)
        self.attitude.start(t, a, Ra)
        self.last_fused_t = t
        self.fused = 1
        self.frames: list[int] = []

    def motion_at(self, t: float) -> Motion:
        xp, _, _ = self.position.predict(t)
        xa, _, _ = self.attitude.predict(t)
        return Motion(xp[:3], xa[:3], xp[3:], xa[3:])

    def gate(self, t: float, fix: Fix) -> tuple[float, float]:
        p, Rp, a, Ra = _measurement(fix)
        xa, _, _ = self.attitude.predict(t)
        a = xa[:3] + wrap_angle(a - xa[:3])
        return self.position.innovation(t, p, Rp)[1], self.attitude.innovation(t, a, Ra)[1]

    def fuse(self, t: float, fix: Fix | None) -> None:
        if fix is None:
            self.position.step(t)
            self.attitude.step(t)
            return
        p, Rp, a, Ra = _measurement(fix)
        xa, _, _ = self.attitude.predict(t)
        self.position.step(t, p, Rp)
        self.attitude.step(t, xa[:3] + wrap_angle(a - xa[:3]), Ra)
        self.last_fused_t = t
        self.fused += 1


def _fill(out: TrackedFrame, xp, Pp, xa, Pa) -> None:
    out.position_m, out.velocity_m_s = xp[:3].copy(), xp[3:].copy()
    out.euler_rad = np.r_[xa[:2], wrap_angle(xa[2])]
    out.euler_rate_rad_s = xa[3:].copy()
    out.sigma_position_m = np.sqrt(np.diag(Pp)[:3])
    out.sigma_euler_rad = np.sqrt(np.diag(Pa)[:3])


class _Track:
    """The pieces of track (segments) and the rule that feeds them one frame at a time."""

    def __init__(self):
        self.segment: _Segment | None = None
        self.segments: list[_Segment] = []
        self.outliers = 0

    def current(self, t: float) -> _Segment | None:
        """The segment a frame at t continues, or None (none yet, or lost: MAX_COAST_S)."""
        if self.segment is not None and t - self.segment.last_fused_t > MAX_COAST_S:
            self.segment = None
        return self.segment

    def _start(self, t: float, fix: Fix) -> _Segment:
        self.outliers = 0
        self.segment = _Segment(t, fix)
        self.segments.append(self.segment)
        return self.segment

    def use(self, out: TrackedFrame, fix: Fix) -> None:
        """Gate, fuse or coast the frame; fills ``out``'s use and state."""
        t = out.t_s
        seg = self.current(t)
        if fix.ok and seg is None:
            out.use = USE_STARTED
            seg = self._start(t, fix)
        elif fix.ok:
            out.innovation_d2 = seg.gate(t, fix)
            if max(out.innovation_d2) <= GATE_D2:
                out.use = USE_FUSED
                self.outliers = 0
                seg.fuse(t, fix)
            elif self.outliers + 1 >= OUTLIERS_TO_RESTART:
                out.use = USE_RESTARTED
                seg = self._start(t, fix)
            else:
                out.use = USE_OUTLIER
                self.outliers += 1
                seg.fuse(t, None)
        elif seg is not None:
            out.use = USE_COASTING
            seg.fuse(t, None)
        if seg is not None:
            seg.frames.append(out.index)
            _fill(out, seg.position.x, seg.position.P, seg.attitude.x, seg.attitude.P)

    def smooth_into(self, frames: list[TrackedFrame]) -> None:
        """Replace each tracked frame's state by the smoothed one (RTS within each segment)."""
        for seg in self.segments:
            for k, (xp, Pp), (xa, Pa) in zip(seg.frames, smooth(seg.position.steps), smooth(seg.attitude.steps)):
                _fill(frames[k], xp, Pp, xa, Pa)


class Tracker:
    """See the module docstring.  ``db``: a LampDB (or anything with ``get(id)``); ``camera``:
    the CameraProfile of the frames; ``installation``: the solver's installation prior;
    ``motion_model``: undo the motion during the readout (False: treat each frame as taken at
    rest)."""

    def __init__(self, db, camera: CameraProfile, *, installation: InstallationPrior | None = None,
                 motion_model: bool = True):
        self.db, self.camera = db, camera
        self.installation = installation
        self.motion_model = motion_model
        start = None
        if camera.focal_px is not None:
            start = FocalEstimate(camera.focal_px, 0.0, 0, 0, "profile")
        elif camera.focal_px_prior is not None:
            mean, sigma = camera.focal_px_prior
            start = FocalEstimate(mean, sigma if sigma else 0.05 * mean, 0, 0, "profile")
        self.focal = StreamFocal(CameraModel.from_profile(replace(camera, focal_px=None, focal_px_prior=None)),
                                 installation, start)
        self.frames: list[TrackedFrame] = []
        self._track = _Track()
        self._centres: dict = {}          # lamp ID -> (t, image centre px) in the previous frame

    # ------------------------------------------------------------ one frame

    def _camera_now(self) -> CameraProfile:
        est = self.focal.estimate
        if est is None or est.source == "profile" and self.camera.focal_px is not None:
            return self.camera
        return replace(self.camera, focal_px=None, focal_px_prior=(est.focal_px, est.sigma_px))

    def _solver_options(self) -> dict:
        return {} if self.installation is None else {"installation": self.installation}

    def update(self, frame, t: float, *, source: str | None = None) -> TrackedFrame:
        """Process one frame (a uint8 array, grayscale or BGR, or an image path) taken at t (s).
        ``frame`` None: a frame that could not be decoded (the track coasts over it)."""
        index = len(self.frames)
        last = self.frames[-1].t_s if self.frames else -math.inf
        t = float(t)
        if not math.isfinite(t) or t <= last:
            fix = Fix(status=USE_BAD_TIME, message=f"frame time {t} s is not after the previous frame's ({last} s)",
                      source=source or "")
            out = TrackedFrame(index, t, fix, USE_BAD_TIME)
            self.frames.append(out)
            return out
        if frame is None:
            out = TrackedFrame(index, t, Fix(status=STATUS_UNREADABLE, message="the frame could not be decoded",
                                             source=source or ""), USE_LOST, focal=self.focal.estimate)
            self._track.use(out, out.fix)
            self.frames.append(out)
            return out
        seg = self._track.current(t)
        motion = seg.motion_at(t) if seg is not None and self.motion_model else None
        camera = self._camera_now()
        raw = []

        f = camera.best_focal_px()
        # The track's rates only once they are measured, and with an f worth projecting with.
        use_state = (motion is not None and f is not None and seg.fused >= MIN_FUSED_FOR_RATES
                     and self.focal.estimate.source != "frames")
        how = []

        def adjust(observations):
            raw.extend(observations)
            if not self.motion_model:
                return observations
            if use_state:
                how.append("track")
                return [correct_observation(o, motion, camera.K(f), camera) for o in observations]
            # Before the track knows f and its rates: each lamp's own motion across the image.
            out = []
            for o in observations:
                v = self._image_velocity(o, t)
                out.append(o if v is None else correct_observation(o, None, None, camera, v))
                if v is not None:
                    how.append("image")
            return out

        fix = locate(frame, self.db, camera, solver_options=self._solver_options(), adjust_observations=adjust)
        if source is not None:
            fix.source = source
        if camera is not self.camera:
            fix.focal_input = {"kind": "prior", "from": "track"}
        self._centres = {o.lamp_id: (t, _conic_centre(o.conic_px)) for o in raw}
        out = TrackedFrame(index, t, fix, USE_LOST, motion_corrected=how[0] if how else None,
                           raw_observations=raw)
        self._track.use(out, fix)
        if fix.ok and self.camera.focal_px is None:
            self.focal.add(t, fix.observations, tilt_from_rotation(fix.R_world_from_camera),
                           fix.focal_px if fix.focal_source == FOCAL_ESTIMATED else math.nan,
                           fix.sigma_focal_px)
        out.focal = self.focal.estimate
        self.frames.append(out)
        return out

    def _image_velocity(self, obs, t: float):
        """px/s of this lamp's image since the previous frame (None if it was not seen there)."""
        last = self._centres.get(obs.lamp_id)
        if last is None or not 0 < t - last[0] <= MAX_GAP_FOR_IMAGE_VELOCITY_S:
            return None
        return (_conic_centre(obs.conic_px) - last[1]) / (t - last[0])

    # ------------------------------------------------------------ the whole stream

    def smoothed(self, passes: int = SMOOTHING_PASSES) -> list[TrackedFrame]:
        """Every frame again with everything the stream taught (see the module docstring),
        ``passes`` times: each pass undoes the motion that the previous one tracked, with the
        focal length calibrated on the previous pass's tilted frames."""
        known = self.camera.focal_px is not None
        if not known:
            self.focal.calibrate()
        frames, est = self.frames, self.focal.estimate
        best, best_fused = None, -1
        for _ in range(passes):
            if est is None:
                break
            frames = self._smoothing_pass(frames, est)
            fused = sum(fr.use in (USE_STARTED, USE_FUSED, USE_RESTARTED) for fr in frames)
            if fused < best_fused:
                # A pass that explains fewer frames went the wrong way (its f or motion from
                # frames that were themselves off): keep the better one before it.
                break
            best, best_fused = frames, fused
            if known:
                continue
            focal = StreamFocal(self.focal.camera, self.installation, est)
            for fr in frames:
                if fr.fix.ok:
                    focal.add(fr.t_s, fr.fix.observations, tilt_from_rotation(fr.fix.R_world_from_camera),
                              math.nan, math.nan)
            if focal.calibrate():
                est = focal.estimate
        # No focal length at all: nothing to solve again with; the causal track is all there is.
        return best if best is not None else list(self.frames)

    def _smoothing_pass(self, previous: list[TrackedFrame], est: FocalEstimate) -> list[TrackedFrame]:
        model = CameraModel.from_profile(self.camera if self.camera.focal_px is not None else
                                         replace(self.camera, focal_px_prior=(est.focal_px, est.sigma_px)))
        K = self.camera.K(est.focal_px)
        track, out = _Track(), []
        for fr in previous:
            fix, corrected = fr.fix, None
            if fr.use != USE_BAD_TIME and len(fr.raw_observations) >= 2:
                obs = fr.raw_observations
                if self.motion_model and fr.has_position:
                    motion = Motion(fr.position_m, fr.euler_rad, fr.velocity_m_s, fr.euler_rate_rad_s)
                    obs = [correct_observation(o, motion, K, self.camera) for o in obs]
                    corrected = "track"
                fix = self._resolve(fix, obs, model)
            new = TrackedFrame(fr.index, fr.t_s, fix, USE_BAD_TIME if fr.use == USE_BAD_TIME else USE_LOST,
                               focal=est, motion_corrected=corrected, raw_observations=fr.raw_observations)
            if fr.use != USE_BAD_TIME:
                track.use(new, fix)
            out.append(new)
        track.smooth_into(out)
        return out

    def _resolve(self, fix: Fix, observations, model: CameraModel) -> Fix:
        """``fix`` solved again from ``observations`` with the stream's focal length as prior."""
        try:
            result = solve_pose(observations, model, **self._solver_options())
        except (ValueError, np.linalg.LinAlgError):
            return fix
        new = replace(fix, status=result.status, message=result.message or fix.message, pose=result,
                      focal_input=({"kind": "known", "from": "profile"} if model.focal_px is not None
                                   else {"kind": "prior", "from": "track"}),
                      focal_source=result.focal_source,
                      observations=observations)
        if result.status == STATUS_OK:
            new.position_m = np.asarray(result.position_m, float)
            new.R_world_from_camera = np.asarray(result.R_world_from_camera, float)
            new.euler_rad = np.asarray(result.euler, float)
            new.focal_px = float(result.focal_px)
            new.sigma_position_m = np.asarray(result.position_sigma_m, float)
            new.sigma_euler_rad = np.asarray(result.euler_sigma_rad, float)
            new.sigma_focal_px = float(result.focal_sigma_px)
        else:
            for name in ("position_m", "euler_rad", "sigma_position_m", "sigma_euler_rad"):
                setattr(new, name, np.full(3, np.nan))
            new.R_world_from_camera = np.full((3, 3), np.nan)
            new.focal_px = new.sigma_focal_px = math.nan
        return new

    def learned_profile(self) -> CameraProfile | None:
        """The camera profile with the stream's focal length stored as its prior (mean, sigma),
        or None if the stream did not fix f."""
        est = self.focal.estimate
        if est is None or est.source == "profile":
            return None
        return replace(self.camera, focal_px_prior=(round(est.focal_px, 2), round(est.sigma_px, 2)))
