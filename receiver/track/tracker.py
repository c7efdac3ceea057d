"""Localization and calibration over a stream of frames: :class:`Tracker`.

    tracker = Tracker(db, camera)
    for t, frame in frames:
        tracked = tracker.update(frame, t)      # causal: the filtered state at t
    smoothed = tracker.smoothed()               # every frame again, with all of the stream

Per frame (``update``): a frame that continues the track is measured only in windows around
the lamps it expects (receiver.track.windows; the whole frame every REDETECT_EVERY frames and
whenever that fails), else through ``receiver.locate``; either way with the focal length the
stream has learned so far as a prior (receiver.track.focal), the row time its decoded lamps
measured (after ROW_TIME_FRAMES frames) and each lamp's motion during the readout undone (its
image path extrapolated from its last frames, receiver.track.motion).
The fix is checked against the track's prediction (squared Mahalanobis distance of position and
of attitude, each against GATE_D2): a fix that disagrees is an outlier, reported and not fused;
OUTLIERS_TO_RESTART in a row mean the camera really is elsewhere (a jump) and the track
restarts there.  A frame without a fix coasts on the prediction with a growing sigma; after
MAX_COAST_S without a fused fix the track is lost.  Every REFRESH_FRAMES frames, and whenever
the stream calibrates f again, the last REFRESH_WINDOW_S are smoothed as below for a better
focal length (a fixed-lag smoother): the calibration from the frames as measured has each
lamp's image motion undone but not the camera's turn during the readout, and its f is only a
start (receiver.track.focal.MAX_MISFIT).  A refresh good enough to adopt also brings the lamps'
installation errors learned over its window, the next frames' lamp priors (reports/track: the
causal track once calibrated).

``smoothed``: every frame solved again from its lamps, in passes: each lamp's image path
interpolated between the frames around it, then the camera's path (splines through the fixes
of the pass before), f recalibrated on the tilted frames each pass; filtered forwards and
smoothed backwards (Rauch-Tung-Striebel) within each piece of track between restarts.  Then
each lamp's installation errors (centre offset, tilt) learned from all the frames jointly are
the lamps' prior in LAMP_PASSES passes more (receiver.track.focal.learn_lamps).

Frames: world and camera as in docs/conventions.md; t in seconds (the frame time: the middle
readout line's exposure start); positions m, angles rad, f px.
"""
from __future__ import annotations

import math
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.interpolate import CubicSpline

from ..camera.profile import READOUT_AUTO, READOUT_AXES, CameraProfile
from ..geometry.attitude import rotation_from_euler, tilt_from_rotation, wrap_angle
from ..geometry.conic import conic_centre_value
from ..locate import STATUS_UNREADABLE, Fix, _r, _to_gray, locate, solve_fix
from ..pose import FOCAL_ESTIMATED, CameraModel, InstallationPrior
from .filter import ConstantVelocity, smooth
from .focal import MIN_EVENTS, FocalEstimate, StreamFocal, learn_lamps
from .motion import PosePath, correct_observation, image_path_through, line_times
from .windows import CONFIRM_EVERY, Expected, measure_windows

GATE_D2 = 16.27                 # chi-square 3 dof, 0.999
OUTLIERS_TO_RESTART = 3
MAX_COAST_S = 0.5
POSITION_ACCEL_PSD = 4.0        # (m/s^2)^2/Hz: a hand-held phone's sway and steps
ANGLE_ACCEL_PSD = 400.0         # (rad/s^2)^2/Hz: wrist tilts of ~10 deg within 0.3 s
MAX_GAP_FOR_IMAGE_VELOCITY_S = 0.1   # a lamp's image path only from frames this close
SMOOTHING_PASSES = 10
LAMP_PASSES = 3                 # smoothing passes more with each lamp's learned installation errors
REFRESH_FRAMES = 30             # the causal track re-smooths its recent past this often ...
REFRESH_WINDOW_S = 3.0          # ... over this much of it, for f ...
MAX_ADOPTED_SIGMA_REL = 0.02    # ... taken if at least this good (its prior_sigma_px; and from more
                                # than MIN_EVENTS tilts: two tilts in a short window can agree on a wrong f)
MIN_RUN = 4                     # tracked frames in a row for a spline through their poses
REDETECT_EVERY = 15             # a full frame at least this often: lamps come into view
MIN_POSITION_SIGMA_M = 0.002    # a fix is never trusted below this (survey, lamp tilt)
MIN_ANGLE_SIGMA_RAD = math.radians(0.05)
ROW_TIME_FRAMES = 5             # frames with a decoded lamp whose median row time replaces the profile's
ROW_TIME_CHANGE_REL = 1e-3      # --write-profile stores the row time if it moved by more (decoder: ~1e-5)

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
    measured: str = "frame"                 # "frame" (the whole frame), "windows" (around expected lamps)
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
            "focal_from": None if f is None else {"source": f.source, "frames": f.frames, "tilts": f.events,
                                                  "misfit": None if f.misfit is None else _r(f.misfit, 1)},
            "innovation_d2": {"position": _r(self.innovation_d2[0], 2), "attitude": _r(self.innovation_d2[1], 2)},
            "motion_corrected": self.motion_corrected, "measured": self.measured}})
        return d


def _conic_centre(q: np.ndarray) -> np.ndarray:
    u, v, _ = conic_centre_value(q)
    return np.array([u, v])


def _pooled(calibrations: list[FocalEstimate]) -> FocalEstimate:
    """The passes' calibrations pooled (inverse-variance mean by their prior sigmas; the sigmas
    of the best one, as they share most of their frames).  One pass's calibration scatters by
    its own sigma (a few %, focal.MAX_FRAMES frames): iterating on the last one alone wanders."""
    w = np.array([1.0 / c.prior_sigma_px ** 2 for c in calibrations])
    f = float(np.sum(w * [c.focal_px for c in calibrations]) / np.sum(w))
    best = min(calibrations, key=lambda c: c.prior_sigma_px)
    return replace(best, focal_px=f)


def _image_paths(frames: list[TrackedFrame], camera: CameraProfile) -> list[dict]:
    """Per frame, lamp ID -> its image's path in time (receiver.track.motion.undo_image_motion):
    the quadratic through its centres in the frames before, this and after (each at the time
    its own lines were read, relative to this frame's time), or the straight line through two
    of them at the ends of a run of frames."""
    centres = [{o.lamp_id: _conic_centre(o.conic_px) for o in fr.raw_observations} for fr in frames]
    out = []
    for k, fr in enumerate(frames):
        paths = {}
        for lamp_id, c in centres[k].items():
            near = [j for j in (k - 1, k, k + 1) if 0 <= j < len(frames) and lamp_id in centres[j]
                    and abs(frames[j].t_s - fr.t_s) <= MAX_GAP_FOR_IMAGE_VELOCITY_S]
            if len(near) < 2:
                continue
            times = [frames[j].t_s - fr.t_s + float(line_times(centres[j][lamp_id][None, :], camera)[0])
                     for j in near]
            points = [centres[j][lamp_id] for j in near]
            if len(near) == 3:
                paths[lamp_id] = image_path_through(times, points)
            else:
                paths[lamp_id] = (points[1] - points[0]) / (times[1] - times[0])
        out.append(paths)
    return out


def _pose_paths(frames: list[TrackedFrame]) -> list:
    """Per frame, the camera's path around it (motion.PosePath: cubic splines through the
    tracked poses of its run of frames), or None for a frame outside any run of MIN_RUN."""
    out = [None] * len(frames)
    run: list[int] = []
    for k in range(len(frames) + 1):
        fr = frames[k] if k < len(frames) else None
        tracked = fr is not None and fr.has_position and fr.use not in (USE_LOST, USE_BAD_TIME)
        if tracked and (not run or fr.t_s - frames[run[-1]].t_s <= MAX_GAP_FOR_IMAGE_VELOCITY_S):
            run.append(k)
            continue
        if len(run) >= MIN_RUN:
            # Each frame's own fix where it has one: the smoother damps a flick's peak rate.
            t = np.array([frames[j].t_s for j in run])
            own = [frames[j].fix.ok for j in run]
            angles = np.array([frames[j].fix.euler_rad if ok else frames[j].euler_rad for j, ok in zip(run, own)])
            angles[:, 2] = np.unwrap(angles[:, 2])
            position = CubicSpline(t, np.array([frames[j].fix.position_m if ok else frames[j].position_m
                                                for j, ok in zip(run, own)]))
            euler = CubicSpline(t, angles)
            for j in run:
                out[j] = PosePath(position, euler, frames[j].t_s)
        run = [k] if tracked else []
    return out


def _calibrates(fix: Fix) -> bool:
    """Does this fix take part in the stream's focal calibration?  Not with a lamp cut by the
    frame border: its arc's ellipse is good for a pose but biases f (the ellipse's size)."""
    return fix.ok and not any(r.used and r.partial for r in fix.lamps)


def _measurement(fix: Fix) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(position, its covariance, Euler angles, their covariance) of an ok fix, sigmas floored."""
    sp, sa = np.asarray(fix.sigma_position_m, float), np.asarray(fix.sigma_euler_rad, float)
    sp = np.maximum(np.where(np.isnan(sp), 1.0, sp), MIN_POSITION_SIGMA_M)
    sa = np.maximum(np.where(np.isnan(sa), 1.0, sa), MIN_ANGLE_SIGMA_RAD)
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
        self.frames: list[int] = []
        self._last = None

    def _measured(self, t: float, fix: Fix):
        """_measurement of the fix with its angles unwrapped next to the prediction at t (kept:
        a frame is gated, then fused)."""
        if self._last is None or self._last[0] is not fix or self._last[1] != t:
            p, Rp, a, Ra = _measurement(fix)
            xa, _, _ = self.attitude.predict(t)
            self._last = (fix, t, (p, Rp, xa[:3] + wrap_angle(a - xa[:3]), Ra))
        return self._last[2]

    def gate(self, t: float, fix: Fix) -> tuple[float, float]:
        p, Rp, a, Ra = self._measured(t, fix)
        return self.position.innovation(t, p, Rp)[1], self.attitude.innovation(t, a, Ra)[1]

    def fuse(self, t: float, fix: Fix | None) -> None:
        if fix is None:
            self.position.step(t)
            self.attitude.step(t)
            return
        p, Rp, a, Ra = self._measured(t, fix)
        self.position.step(t, p, Rp)
        self.attitude.step(t, a, Ra)
        self._last = None
        self.last_fused_t = t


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
        at = {fr.index: k for k, fr in enumerate(frames)}
        for seg in self.segments:
            for i, (xp, Pp), (xa, Pa) in zip(seg.frames, smooth(seg.position.steps), smooth(seg.attitude.steps)):
                _fill(frames[at[i]], xp, Pp, xa, Pa)


class Tracker:
    """See the module docstring.  ``db``: a LampDB (or anything with ``get(id)``); ``camera``:
    the CameraProfile of the frames; ``installation``: the solver's installation prior;
    ``motion_model``: undo the motion during the readout (False: treat each frame as taken at
    rest); ``windows``: measure a tracked frame only around the lamps it expects (windows.py),
    the whole frame every REDETECT_EVERY frames and whenever that fails; ``background_refresh``:
    run the causal track's fixed-lag refresh in a thread, for a live stream: ``update`` then
    keeps its usual time (a refresh takes seconds: 3-11 s on the near-level walk) and the first
    ``update`` after the refresh is done takes its f (so the track then depends on timing; off,
    the refresh runs inside the ``update`` that starts it and the track is reproducible)."""

    def __init__(self, db, camera: CameraProfile, *, installation: InstallationPrior | None = None,
                 motion_model: bool = True, windows: bool = True, background_refresh: bool = False):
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
        self._centres: dict = {}          # lamp ID -> [(t, image centre px)] in its last two frames
        self._expected: dict = {}         # lamp ID -> windows.Expected for the next frame
        self._windowed = 0                # frames measured in windows since the last full frame
        self._refreshed_at = 0            # len(self.frames) at the last fixed-lag focal refresh
        self._row_times: list[float] = []  # the first frames' row times measured by their lamps (s)
        self.profile_row_time_s = camera.row_time_s
        self.windows = windows
        self._refresher = ThreadPoolExecutor(1, thread_name_prefix="vlp-refresh") if background_refresh else None
        self._refresh: Future | None = None     # a refresh running in the background
        self._lamps: dict | None = None         # lamp ID -> installation errors (focal.learn_lamps)

    # ------------------------------------------------------------ one frame

    def _camera_now(self) -> CameraProfile:
        est = self.focal.estimate
        if est is None or est.source == "profile" and self.camera.focal_px is not None:
            return self.camera
        return replace(self.camera, focal_px=None, focal_px_prior=(est.focal_px, est.prior_sigma_px))

    def _solver_options(self) -> dict:
        return {} if self.installation is None else {"installation": self.installation}

    def _causal_options(self) -> dict:
        """The solver's options for a new frame: with the lamps' installation errors that the
        last adopted refresh learned as their priors."""
        return self._solver_options() if self._lamps is None else dict(self._solver_options(), lamp_priors=self._lamps)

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
        camera = self._camera_now()
        raw, how = [], []

        def adjust(observations):
            raw.extend(observations)
            if not self.motion_model or camera.readout_axis == READOUT_AUTO:
                return observations        # (the line times need the axis: known from the next frame)
            # Each lamp's own path across the image, from its last frames: the camera's rates
            # from the track would need f and a pose, and lag a flick by a frame.
            out = []
            for o in observations:
                path = self._image_path(o, t, camera)
                out.append(o if path is None else correct_observation(o, None, None, camera, path))
                if path is not None:
                    how.append("image")
            return out

        fix, measured = None, "frame"
        if self.windows and isinstance(frame, np.ndarray) and self._fast_path_open(t):
            self._windowed += 1
            fix = measure_windows(_to_gray(frame), self._expected, t, camera,
                                  confirm=self._windowed % CONFIRM_EVERY == 0,
                                  solver_options=self._causal_options(), adjust_observations=adjust)
            if fix is not None and fix.ok:
                measured = "windows"
            else:
                fix, how[:], raw[:] = None, [], []
        if fix is None:
            self._windowed = 0
            fix = locate(frame, self.db, camera, solver_options=self._causal_options(), adjust_observations=adjust)
            if self.camera.readout_axis == READOUT_AUTO and fix.readout_axis_detected in READOUT_AXES:
                # One phone reads out along one axis for a whole video: the first frame whose
                # stripes tell it sets it for the rest.
                self.camera = self.camera.with_readout_axis(fix.readout_axis_detected)
        if source is not None:
            fix.source = source
        self._learn_row_time(fix)
        if camera.focal_px_prior != self.camera.focal_px_prior:
            fix.focal_input = {"kind": "prior", "from": "track"}
        self._remember(fix, raw, t)
        out = TrackedFrame(index, t, fix, USE_LOST, motion_corrected=how[0] if how else None,
                           raw_observations=raw, measured=measured)
        self._track.use(out, fix)
        calibrated = False
        if _calibrates(fix) and self.camera.focal_px is None:
            calibrated = self.focal.add(t, fix.observations, tilt_from_rotation(fix.R_world_from_camera),
                                        fix.focal_px if fix.focal_source == FOCAL_ESTIMATED else math.nan,
                                        fix.sigma_focal_px)
        self.frames.append(out)
        if self._refresh is not None and self._refresh.done():
            refresh, self._refresh = self._refresh, None
            self._adopt(refresh.result())
        if (self._refresh is None and self.camera.focal_px is None
                and (calibrated or len(self.frames) - self._refreshed_at >= REFRESH_FRAMES)
                and self.focal.events > MIN_EVENTS):
            self._refresh_focal(t)
        out.focal = self.focal.estimate
        return out

    def _refresh_focal(self, t: float) -> None:
        """The fixed-lag part of the causal track: the last REFRESH_WINDOW_S smoothed (as
        :meth:`smoothed` does the whole stream) for its focal length, used from the next frame
        (in the background: from the first frame after it is done)."""
        self._refreshed_at = len(self.frames)
        window = [fr for fr in self.frames if fr.t_s > t - REFRESH_WINDOW_S]
        if self._refresher is None:
            self._adopt(self._smooth(window, self.focal.latest, SMOOTHING_PASSES, learn=True, lamp_passes=0))
        else:     # (the thread reads only the frames' fixes and lamps, which no later update changes)
            self._refresh = self._refresher.submit(self._smooth, window, self.focal.latest, SMOOTHING_PASSES, True, 0)

    def _adopt(self, refreshed: tuple[list[TrackedFrame], dict | None]) -> None:
        """Take a refresh's focal length if it is good enough (MAX_ADOPTED_SIGMA_REL), and with
        it the lamps' installation errors it learned (the next frames' lamp priors)."""
        frames, lamps = refreshed
        est = frames[-1].focal
        if est is not None and est.source == "stream" and est.prior_sigma_px <= MAX_ADOPTED_SIGMA_REL * est.focal_px:
            self.focal.adopt(est)
            self._lamps = lamps or self._lamps

    def _learn_row_time(self, fix: Fix) -> None:
        """The row time is the phone's, the same in every frame: the median of the first
        ROW_TIME_FRAMES frames' measurements (each ~1e-5 relative) replaces the profile's in the
        line times of the motion model and in the decoder's prior, once."""
        if len(self._row_times) >= ROW_TIME_FRAMES or not math.isfinite(fix.row_time_s):
            return
        self._row_times.append(fix.row_time_s)
        if len(self._row_times) == ROW_TIME_FRAMES:
            self.camera = replace(self.camera, row_time_s=float(np.median(self._row_times)))

    def _fast_path_open(self, t: float) -> bool:
        """Can this frame be measured in windows around the expected lamps?"""
        if len(self._expected) < 2 or self._windowed + 1 >= REDETECT_EVERY:
            return False
        return all(0 < t - e.t_s <= MAX_GAP_FOR_IMAGE_VELOCITY_S for e in self._expected.values())

    def _remember(self, fix: Fix, raw, t: float) -> None:
        """Keep the lamps this frame used (and their image velocities) for the next frame."""
        previous = self._expected
        for o in raw:          # each lamp's centre at the time its own lines were read
            c = _conic_centre(o.conic_px)
            self._centres.setdefault(o.lamp_id, []).append((t + float(line_times(c[None, :], self.camera)[0]), c))
            del self._centres[o.lamp_id][:-2]
        self._expected = {}
        if not fix.ok:
            return
        for rep in fix.lamps:
            if rep.used and rep.fit is not None:
                before = previous.get(rep.id)
                v, growth = np.zeros(2), np.zeros(2)
                if before is not None and t > before.t_s:
                    (c1, a1, _), (c0, a0, _) = rep.image_ellipse(), before.report.image_ellipse()
                    v, growth = (np.asarray(c1) - c0) / (t - before.t_s), (np.asarray(a1) - a0) / (t - before.t_s)
                self._expected[rep.id] = Expected(rep, t, v, growth)

    def _image_path(self, obs, t: float, camera: CameraProfile):
        """This lamp's image path (motion.undo_image_motion) extrapolated from its centres in
        the last frames that saw it (quadratic through three, else the line through two), or
        None if it was not seen in the last MAX_GAP_FOR_IMAGE_VELOCITY_S."""
        past = [(s, c) for s, c in self._centres.get(obs.lamp_id, []) if 0 < t - s <= 2 * MAX_GAP_FOR_IMAGE_VELOCITY_S]
        if not past or t - past[-1][0] > MAX_GAP_FOR_IMAGE_VELOCITY_S:
            return None
        here = _conic_centre(obs.conic_px)
        times = [s - t for s, _ in past[-2:]] + [float(line_times(here[None, :], camera)[0])]
        points = [c for _, c in past[-2:]] + [here]
        if len(points) == 3:
            return image_path_through(times, points)
        return (points[1] - points[0]) / (times[1] - times[0])

    # ------------------------------------------------------------ the whole stream

    def smoothed(self, passes: int = SMOOTHING_PASSES) -> list[TrackedFrame]:
        """Every frame again with everything the stream taught (see the module docstring).

        The first pass undoes each lamp's own motion across the image (the quadratic through its
        centre in the frames before and after: no f or pose needed), with the causal track's
        focal length as the prior; each further pass undoes the camera's motion along cubic
        splines through the previous pass's fixes, with f calibrated on the previous pass's
        tilted frames and pooled over the later half of the passes (one pass's calibration
        scatters by a few %; the first ones are biased by the motion they could not undo).
        Then each lamp's installation errors (centre offset, tilt) are learned from all the
        frames of the last pass jointly (focal.learn_lamps) and LAMP_PASSES passes more solve
        every frame with them as its lamps' prior (the lamps' tilts otherwise set the camera's
        rotation about the baseline of two lamps in view), f recalibrated from the second on."""
        return self._smooth(self.frames, self.focal.latest, passes, learn=True)[0]

    def _smooth(self, previous: list[TrackedFrame], est: FocalEstimate | None, passes: int,
                learn: bool = False, lamp_passes: int = LAMP_PASSES) -> tuple[list[TrackedFrame], dict | None]:
        """(the frames smoothed, the lamps' installation errors learned (``learn``) or None): see
        smoothed; ``lamp_passes`` after learning them."""
        image_motion = _image_paths(previous, self.camera) if self.motion_model else None
        best = self._smoothing_pass(previous, est, image_motion)
        # The later half of the passes' calibrations only: the first passes' motion was undone
        # less well (each lamp's image path, then splines through poses of a wrong f), and their
        # calibrations are off by percents where the later ones agree within 0.3 %.
        best, est = self._passes(best, est, image_motion, passes - 1, pool_from_half=True)
        lamps = None
        if learn and est is not None:
            lamps = learn_lamps([fr.fix.observations for fr in best if _calibrates(fr.fix)],
                                self.focal.camera, est, self.installation)
            if lamps:
                # The poses of a pass with the lamps known undo the readout motion better: f
                # from their tilted frames from the second such pass on (near-level walk, seed 2:
                # -0.88 % -> -0.37 %).
                best, est = self._passes(best, est, image_motion, lamp_passes, lamps=lamps, first_calibrates=False)
        return best, lamps

    def _passes(self, best: list[TrackedFrame], est: FocalEstimate | None, image_motion, n: int,
                lamps: dict | None = None, pool_from_half: bool = False,
                first_calibrates: bool = True) -> tuple[list[TrackedFrame], FocalEstimate | None]:
        """``n`` smoothing passes after ``best``, each undoing the camera's motion along the pass
        before's poses, with f (unless known) recalibrated on the pass before's tilted frames and
        pooled over these passes' calibrations (the later half only: ``pool_from_half``; none
        before the first pass unless ``first_calibrates``); (the last pass, its f)."""
        known = self.camera.focal_px is not None
        calibrations = []
        for k in range(n):
            if not known and (k or first_calibrates):
                new = self._calibrated(best, None, lamps)
                if new is not None:
                    calibrations.append(new)
                    est = _pooled(calibrations[len(calibrations) // 2:] if pool_from_half else calibrations)
            if est is None:
                break
            poses = _pose_paths(best) if self.motion_model else None
            best = self._smoothing_pass(best, est, image_motion, poses, lamps)
            if known and not self.motion_model:
                break                 # nothing changes from pass to pass
        return best, est

    def _calibrated(self, frames: list[TrackedFrame], est: FocalEstimate | None,
                    lamps: dict | None = None) -> FocalEstimate | None:
        """f calibrated on the tilted frames of a pass (``est`` if they do not fix it), with
        ``lamps``' learned installation errors as the lamps' priors if given."""
        focal = StreamFocal(self.focal.camera, self.installation, lamps=lamps)
        for fr in frames:
            if _calibrates(fr.fix):
                focal.add(fr.t_s, fr.fix.observations, tilt_from_rotation(fr.fix.R_world_from_camera),
                          fr.fix.focal_px if fr.fix.focal_source == FOCAL_ESTIMATED else math.nan,
                          fr.fix.sigma_focal_px)
        return focal.latest if focal.calibrate() else est

    def _smoothing_pass(self, previous: list[TrackedFrame], est: FocalEstimate | None,
                        image_motion: list[dict] | None, poses: list | None = None,
                        lamps: dict | None = None) -> list[TrackedFrame]:
        """Each frame solved again from its raw lamps, with ``est`` as the focal prior (the
        profile's f if it knows one) and the motion during its readout undone: by the camera's
        path (``poses``: per frame a motion.PosePath or None) where there is one, else by each
        lamp's image path (``image_motion``: per frame, lamp ID -> path; None: as seen).
        ``lamps``: the lamps' learned installation errors (focal.learn_lamps) as their priors."""
        if self.camera.focal_px is not None or est is None:
            model = CameraModel.from_profile(self.camera)
        else:
            model = CameraModel.from_profile(replace(self.camera, focal_px_prior=(est.focal_px, est.prior_sigma_px)))
        track, out = _Track(), []
        for k, fr in enumerate(previous):
            fix, corrected = fr.fix, None
            if fr.use != USE_BAD_TIME and len(fr.raw_observations) >= 2:
                obs = fr.raw_observations
                if poses is not None and poses[k] is not None and est is not None:
                    K = self.camera.K(self.camera.focal_px or est.focal_px)
                    obs = [correct_observation(o, poses[k], K, self.camera) for o in obs]
                    corrected = "track"
                elif image_motion is not None and image_motion[k]:
                    speeds = image_motion[k]
                    obs = [correct_observation(o, None, None, self.camera, speeds[o.lamp_id])
                           if o.lamp_id in speeds else o for o in obs]
                    corrected = "image"
                fix = self._resolve(fix, obs, model, lamps)
            new = TrackedFrame(fr.index, fr.t_s, fix, USE_BAD_TIME if fr.use == USE_BAD_TIME else USE_LOST,
                               focal=est, motion_corrected=corrected, raw_observations=fr.raw_observations,
                               measured=fr.measured)
            if fr.use != USE_BAD_TIME:
                track.use(new, fix)
            out.append(new)
        track.smooth_into(out)
        return out

    def _resolve(self, fix: Fix, observations, model: CameraModel, lamps: dict | None = None) -> Fix:
        """A copy of ``fix`` solved again from ``observations`` with ``model``'s focal length
        (and ``lamps``' learned installation errors as the lamps' priors, if given)."""
        new = replace(fix, lamps=[replace(r) for r in fix.lamps], position_m=np.full(3, np.nan), R_world_from_camera=np.full((3, 3), np.nan),
                      euler_rad=np.full(3, np.nan), focal_px=math.nan, sigma_position_m=np.full(3, np.nan),
                      sigma_euler_rad=np.full(3, np.nan), sigma_focal_px=math.nan, pose=None,
                      focal_input=({"kind": "known", "from": "profile"} if model.focal_px is not None
                                   else {"kind": "prior", "from": "track"}))
        options = self._solver_options() if lamps is None else dict(self._solver_options(), lamp_priors=lamps)
        new.status, new.message = solve_fix(new, observations, model, solver_options=options)
        return new

    def learned_profile(self) -> CameraProfile | None:
        """The camera profile with what the stream learned: its focal length as the prior
        (mean, sigma) and its row time where it moved by more than ROW_TIME_CHANGE_REL from the
        profile's; None if it learned neither."""
        est = self.focal.estimate
        learned_f = est is not None and est.source != "profile"
        learned_row = abs(self.camera.row_time_s / self.profile_row_time_s - 1) > ROW_TIME_CHANGE_REL
        if not (learned_f or learned_row):
            return None
        out = replace(self.camera, row_time_s=round(self.camera.row_time_s * 1e6, 4) * 1e-6 if learned_row
                      else self.profile_row_time_s)
        return replace(out, focal_px_prior=(round(est.focal_px, 2), round(est.sigma_px, 2))) if learned_f else out
