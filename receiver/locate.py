"""One photo -> one position fix: the whole receiver pipeline behind one call.

    from receiver.locate import locate
    fix = locate("frame.jpg", "lamps.db", load_profile("phone.json"))       # or solver="paper"
    if fix.status == "ok":
        fix.position_m, fix.R_world_from_camera, fix.euler_deg, fix.focal_px
    print(json.dumps(fix.to_json()))

Stages, one direction only (each timed in ``fix.timing_ms``):

    decode_jpeg   file -> uint8 grayscale in the stored raster (detect.load_image ignores the
                  EXIF orientation tag), checked against the profile size
    detect        bright blobs; accepted lamp shapes, partial ones (cut by the border) included
    ellipse       sub-pixel outline (ellipse.fit_lamp), its self-check (image.outline_check:
                  nothing lit or striped just outside it) and row profile (ellipse.row_profile)
    decode_id     lamp ID per blob (decoder.decode_rows with the profile's row time, exposure
                  and readout direction)
    lookup        IDs -> lamps in the database (unknown IDs are reported per lamp)
    solve         lamps chosen for the solver -> pose.solve_pose; its status is the database check

Pixels and the pose refer to the stored raster: the pose is in the sensor's camera frame
whatever the EXIF orientation tag says (docs/conventions.md).

Lamps used: whole lamps (a lamp cut by the frame border only to make up two, when at least
MIN_PARTIAL_ARC of its outline is in the frame and that part passes the self-check) whose
outline passed its self-check (an outline on a luminaire's hotspot or a bulb's core has the
rest of the lamp lit outside it: note "outline_not_lamp") and is not rough (edge points farther
off it than their noise: note "outline_rough") with an ID that decoded once in the frame and is
in the database.  The paper solver gets the two nearest the principal point (as
the paper does); the default solver gets all of them.

Readout axis: a profile with ``readout_axis: auto`` is resolved once per frame, before
detection, from the lamps' stripes (readout.lamps_readout_axis: lamp blobs along both axes
vote); ``fix.readout_axis_detected`` says which, and a frame whose lamps are not striped
gets status "readout_axis_unknown".

Focal length given to the solver, first found: ``focal_px`` argument (known), the profile's
``focal_px`` (known), the profile's ``focal_px_prior`` (prior), the JPEG's EXIF focal length
(prior, receiver.camera.exif), else nothing (the solver estimates it from the ellipses).
``fix.focal_input`` says which; ``fix.focal_source`` is what the solver made of it
("known", "estimated", "prior", "unobservable", "search").

Bad input never raises: ``fix.status`` is "ok" or one of STATUSES (plus the solver's codes),
``fix.message`` says why.  Only a bad database argument raises (lampdb.LampDBError): that is
configuration, not a property of the photo.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .camera.profile import READOUT_AUTO, CameraProfile
from .signal.decoder import DecodeResult, decode_rows
from .image.detect import (Blob, EmptyImageError, ImageLoadError, ImageNotFoundError, TruncatedImageError,
                           UnreadableImageError, detect_blobs, lamp_blobs, load_image)
from .image.ellipse import ROUGH_FLAG, EllipseFit, FitError, fit_lamp, row_profile
from .image.measure import checked_fit
from .image.outline_check import FLAG as OUTLINE_FLAG, OutlineCheck, check_outline, frame_background
from .lampdb import Lamp, LampDB, UnknownLampError
from .readout import lamps_readout_axis, tone_frequency_hz
from .signal import protocol
from .signal.shading import MIN_SHADING_RATIO, flatten_shading, well_measured_lines
from .signal.tone import MIN_TONE_CORR, ToneEstimate, still_share, stripe_contrast, tone_period
from .pose import (STATUS_LAMP_DISTANCE_MISMATCH, STATUS_NO_SOLUTION, CameraModel, LampObservation, PoseResult,
                   solve_pose)
from .pose.projection import sample_conic_points

# What a lamp blob's light does (LampReport.signal).
SIGNAL_OOK = "ook"                 # stripes: a blinking lamp (decoded or not)
SIGNAL_STEADY = "not_blinking"     # no stripes: a window, a fluorescent tube, a mains lamp
SIGNAL_TONE = "tone"               # a steady square wave: another system, an unprovisioned lamp
# signal.tone.stripe_contrast of a blinking lamp is ~0.5, of a steady light a few 0.01.
MIN_STRIPE_CONTRAST = 0.12
# Every frame of ours holds its SYNC's edges (whatever the exposure does to the Manchester chips),
# so any stretch of a frame and a sync holds an edge: a striped blob still for longer over a
# quarter of its lines or more (signal.tone.still_share; our lamps and tones: 0, the windows
# that reached this in the real-luminaire eval: 0.55-0.74) is a steady light whose own shape
# makes the few edges, such as a window's panes and mullions in an outline too large for it.
STILL_CHIPS = protocol.FRAME_CHIPS + len(protocol.SYNC)
MAX_STILL_SHARE = 0.25

# Statuses of this module (the solver adds its own: receiver.pose STATUS_*).
STATUS_OK = "ok"
STATUS_IMAGE_NOT_FOUND = "image_not_found"
STATUS_UNREADABLE = "unreadable_image"
STATUS_TRUNCATED = "truncated_image"
STATUS_EMPTY = "empty_image"
STATUS_SIZE_MISMATCH = "image_size_mismatch"
STATUS_NO_LAMPS = "no_lamps_found"
STATUS_ONE_LAMP = "one_lamp_only"
STATUS_PARTLY_OUTSIDE = "lamps_partly_outside"
STATUS_UNKNOWN_IDS = "unknown_lamp_ids"
STATUS_DECODE_FAILED = "decode_failed"
STATUS_FIT_FAILED = "ellipse_fit_failed"
STATUS_DUPLICATE_IDS = "duplicate_lamp_ids"
STATUS_NEEDS_FOCAL = "focal_needed_for_distortion"
STATUS_READOUT_AXIS = "readout_axis_mismatch"   # the stripes run along the other axis
STATUS_READOUT_AXIS_UNKNOWN = "readout_axis_unknown"   # readout_axis auto, and no lamp is striped
STATUS_OUTLINE = "outline_not_lamp"             # lamps left out: their outline is not their rim
STATUS_INTERNAL = "internal_error"
STATUSES = (STATUS_OK, STATUS_IMAGE_NOT_FOUND, STATUS_UNREADABLE, STATUS_TRUNCATED, STATUS_EMPTY,
            STATUS_SIZE_MISMATCH, STATUS_NO_LAMPS, STATUS_ONE_LAMP, STATUS_PARTLY_OUTSIDE,
            STATUS_UNKNOWN_IDS, STATUS_DECODE_FAILED, STATUS_FIT_FAILED, STATUS_DUPLICATE_IDS,
            STATUS_NEEDS_FOCAL, STATUS_READOUT_AXIS, STATUS_READOUT_AXIS_UNKNOWN, STATUS_OUTLINE,
            STATUS_INTERNAL)

_LOAD_STATUS = ((EmptyImageError, STATUS_EMPTY), (TruncatedImageError, STATUS_TRUNCATED),
                (ImageNotFoundError, STATUS_IMAGE_NOT_FOUND), (UnreadableImageError, STATUS_UNREADABLE))

# The paper solver has no database check of its own (only its i.k test); locate applies one:
# the solved distance of its two lamps against the database.  Looser than the default
# solver's 3 % because the paper's focal search leaves f (and so the scale) a few % off;
# a wrong or moved lamp at the paper's 0.6 m spacing is off by far more (20 cm = 33 %).
PAPER_DISTANCE_TOL_REL = 0.10

# A lamp cut by the frame border stands in for a missing whole one when at least this share of
# its outline is in the frame: with half to two thirds of it in view the paper pair's fix is
# within 1.5 mm (tests/test_locate.py; at a third the arc is refused), and the solver's
# covariance grows with the missing arc.
MIN_PARTIAL_ARC = 0.5

STAGES = ("decode_jpeg", "detect", "ellipse", "decode_id", "lookup", "solve", "total")


@dataclass
class LampReport:
    """One lamp blob of the frame and what became of it (pixels, SI).

    ``id``: decoded lamp ID or None; ``decode``: the decoder's result (None if not reached);
    ``fit``: the outline (None if it failed, ``error`` says why); ``lamp``: the database entry
    (None if not looked up or unknown); ``known``: True/False once looked up; ``used``: given to
    the solver; ``note``: why a decoded, known lamp was not used; ``residual_px``: the solver's
    RMS edge residual for this lamp; ``outline``: the outline's self-check (None without a fit
    or for a lamp cut by the border).
    """

    blob: Blob
    fit: EllipseFit | None = None
    error: str | None = None
    decode: DecodeResult | None = None
    id: int | None = None
    lamp: Lamp | None = None
    known: bool | None = None
    used: bool = False
    note: str | None = None
    residual_px: float = float("nan")
    signal: str | None = None         # "ook" (stripes), "not_blinking" or "tone"; None: not measured
    tone: ToneEstimate | None = None  # the stripe period of a "tone"
    row_time_s: float = float("nan")  # the profile's, to turn a tone's period into Hz
    outline: OutlineCheck | None = None

    @property
    def is_lamp(self) -> bool:
        """A blinking light that may be one of ours: not a steady region, not a tone."""
        return self.signal not in (SIGNAL_STEADY, SIGNAL_TONE)

    @property
    def partial(self) -> bool:
        return self.blob.partial

    @property
    def tone_hz(self) -> float:
        return tone_frequency_hz(self.tone.period_lines, self.row_time_s) if self.tone else float("nan")

    def observation(self) -> LampObservation:
        """What the pose solver takes of a fitted, identified, known lamp (with the database's
        survey and tilt uncertainty of that lamp, where it has them)."""
        tilt = self.lamp.tilt_sigma_deg
        return LampObservation(self.id, self.fit.conic, self.lamp.position_m, self.lamp.radius_m,
                               self.fit.edge_points_px, survey_sigma_m=self.lamp.survey_sigma_m,
                               tilt_sigma_rad=None if tilt is None else math.radians(tilt))

    def image_ellipse(self):
        """(centre (2,), semi-axes (2,), angle rad) of the outline as seen in the raw image
        (the fit's distorted conic), else the blob's moment ellipse."""
        if self.fit is not None:
            return self.fit.image_ellipse()
        return np.array(self.blob.centre_px), np.array(self.blob.semi_axes_px), self.blob.angle_rad

    def to_json(self) -> dict:
        d = {"id": self.id, "used": self.used, "partial": self.partial,
             "flags": sorted(set(self.blob.flags) | (set(self.fit.flags) if self.fit else set())),
             "blob": {"centre_px": _r(self.blob.centre_px, 2), "semi_axes_px": _r(self.blob.semi_axes_px, 2)}}
        if self.fit is not None:
            d["ellipse"] = {"centre_px": _r(self.fit.centre_px, 3), "semi_axes_px": _r(self.fit.semi_axes_px, 3),
                            "angle_deg": _r(math.degrees(self.fit.angle_rad), 3),
                            "fit_rms_px": _r(self.fit.rms_px, 3), "roughness": _r(self.fit.roughness, 2),
                            "refits": list(self.fit.refits),
                            "edge_points": int(len(self.fit.edge_points_px))}
        else:
            d["ellipse"] = None
            d["fit_error"] = self.error
        if self.outline is not None:
            d["outline_check"] = {"ok": self.outline.ok, "lit_share": _r(self.outline.lit_share, 3),
                                  "reason": self.outline.reason}
        if self.decode is not None:
            dec = self.decode
            d["decode"] = {"reason": dec.reason, "row_time_us": _r(dec.row_time_s * 1e6, 4),
                           "chip_rows": _r(dec.chip_rows, 3), "residual": _r(dec.residual, 4),
                           "noise_ratio": _r(dec.noise_ratio, 3)}
        else:
            d["decode"] = None
        d["signal"] = self.signal
        if self.signal == SIGNAL_TONE:
            d["tone"] = {"period_lines": _r(self.tone.period_lines, 3), "cycles": _r(self.tone.cycles, 1),
                         "frequency_hz": _r(self.tone_hz, 1)}
        d["in_database"] = self.known
        d["position_m"] = None if self.lamp is None else _r(self.lamp.position_m, 4)
        d["residual_px"] = _r(self.residual_px, 3)
        if self.note:
            d["note"] = self.note
        return d


@dataclass
class Fix:
    """The result of :func:`locate`.  Pose fields are NaN unless ``status == "ok"``; a
    solver failure keeps its best guess in ``pose`` (diagnostics only, never a fix)."""

    status: str
    message: str = ""
    solver: str = "default"
    source: str = ""
    image_size: tuple[int, int] | None = None          # (width, height) px
    position_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    R_world_from_camera: np.ndarray = field(default_factory=lambda: np.full((3, 3), np.nan))
    euler_rad: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))  # pitch, roll, azimuth
    focal_px: float = float("nan")
    focal_source: str = "none"
    focal_input: dict = field(default_factory=lambda: {"kind": "none", "from": None})
    sigma_position_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    sigma_euler_rad: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    sigma_focal_px: float = float("nan")
    lamp_distance_error_m: float = float("nan")
    lamps: list[LampReport] = field(default_factory=list)
    row_time_s: float = float("nan")                    # measured (median over decoded lamps)
    readout_axis_detected: str | None = None            # STATUS_READOUT_AXIS, or the axis an auto profile followed
    timing_ms: dict = field(default_factory=dict)
    pose: PoseResult | None = None
    observations: list[LampObservation] = field(default_factory=list)   # what the solver was given
    gray: np.ndarray | None = field(default=None, repr=False)   # the frame, for receiver.image.annotate

    @property
    def ok(self) -> bool:
        return self.status == STATUS_OK

    @property
    def euler_deg(self) -> dict:
        p, r, a = np.degrees(self.euler_rad)
        return {"pitch": float(p), "roll": float(r), "azimuth": float(a)}

    def to_json(self) -> dict:
        """Plain JSON types; metres, degrees, pixels, microseconds, milliseconds; NaN -> null."""
        ok = self.ok
        d = {"source": self.source, "status": self.status, "message": self.message, "solver": self.solver,
             "image_size_px": None if self.image_size is None else list(self.image_size),
             "position_m": _r(self.position_m, 5) if ok else None,
             "R_world_from_camera": _r(self.R_world_from_camera, 7) if ok else None,
             "euler_deg": {k: _r(v, 4) for k, v in self.euler_deg.items()} if ok else None,
             "focal_px": _r(self.focal_px, 2) if ok else None,
             "focal_source": self.focal_source, "focal_input": self.focal_input,
             "sigma": {"position_m": _r(self.sigma_position_m, 5) if ok else None,
                       "angles_deg": _r(np.degrees(self.sigma_euler_rad), 4) if ok else None,
                       "focal_px": _r(self.sigma_focal_px, 2) if ok else None},
             "lamp_distance_error_m": _r(self.lamp_distance_error_m, 4),
             "row_time_us": _r(self.row_time_s * 1e6, 4),
             "readout_axis_detected": self.readout_axis_detected,
             "lamps": [lamp.to_json() for lamp in self.lamps],
             "timing_ms": {k: _r(v, 2) for k, v in self.timing_ms.items()}}
        if not ok and self.pose is not None and np.all(np.isfinite(self.pose.position_m)):
            # What the solver found, so a rejected fix can be inspected; not a position.
            d["rejected_pose"] = {"position_m": _r(self.pose.position_m, 4),
                                  "euler_deg": _r(np.degrees(self.pose.euler), 3),
                                  "focal_px": _r(self.pose.focal_px, 1)}
        return d


def _r(x, nd):
    """Round for JSON; NaN/inf -> None; arrays -> (nested) lists."""
    if isinstance(x, (np.ndarray, list, tuple)):
        return [_r(v, nd) for v in x]
    x = float(x)
    return round(x, nd) if math.isfinite(x) else None


# ---------------------------------------------------------------- focal input

def exif_focal(path) -> tuple[float, float, str] | None:
    """(focal px, sigma px, tag) from the JPEG's EXIF, or None (no file, no tags, no module)."""
    try:
        from .camera import exif
    except ImportError:          # receiver/camera/exif.py is optional
        return None
    try:
        estimates = exif.focal_estimates(exif.read_jpeg_info(path))
    except (OSError, ValueError):
        return None
    if not estimates:
        return None
    e = estimates[0]
    return float(e.focal_px), float(e.sigma_px), e.source


def focal_input(profile: CameraProfile, focal_px: float | None, path) -> tuple[CameraModel, dict]:
    """The CameraModel for the solver and a record of where its focal length came from."""
    base = CameraModel.from_profile(profile)
    if focal_px is not None:
        return (CameraModel(base.cx, base.cy, base.fy_over_fx, focal_px=float(focal_px)),
                {"kind": "known", "from": "argument", "value_px": float(focal_px)})
    if profile.focal_px is not None:
        return base, {"kind": "known", "from": "profile.focal_px", "value_px": float(profile.focal_px)}
    if profile.focal_px_prior is not None:
        mean, sigma = profile.focal_px_prior
        return base, {"kind": "prior", "from": "profile.focal_px_prior", "value_px": float(mean),
                      "sigma_px": None if sigma is None else float(sigma)}
    ex = exif_focal(path) if path is not None else None
    if ex is not None:
        f, sigma, tag = ex
        return (CameraModel(base.cx, base.cy, base.fy_over_fx, focal_px_prior=f, focal_prior_sigma_rel=sigma / f),
                {"kind": "prior", "from": f"exif:{tag}", "value_px": f, "sigma_px": sigma})
    return base, {"kind": "none", "from": None}


# ---------------------------------------------------------------- pipeline

def _to_gray(image) -> np.ndarray:
    a = np.asarray(image)
    if a.dtype != np.uint8:
        raise UnreadableImageError(f"image array must be uint8, got {a.dtype}")
    if a.ndim == 3 and a.shape[2] in (3, 4):
        return cv2.cvtColor(a, cv2.COLOR_BGR2GRAY if a.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if a.ndim != 2 or a.size == 0:
        raise UnreadableImageError(f"image array must be H x W (or H x W x 3), got shape {a.shape}")
    return a


def _median_row_time(reports: list[LampReport]) -> float:
    """Row time measured by the decoder: the median over decoded lamps (a failed decode's
    fitted row time is not a measurement), nan without one."""
    t = [r.decode.row_time_s for r in reports
         if r.decode is not None and r.decode.ok and np.isfinite(r.decode.row_time_s)]
    return float(np.median(t)) if t else float("nan")


def _classify_signal(rep: LampReport, rp, row_time_s: float) -> None:
    """Why an outlined blob did not decode, from its row profile: no stripes at all (a steady
    light, "not_blinking"), a steady square wave ("tone": another system's beacon, an
    unprovisioned lamp), or stripes that are not a valid frame ("ook": a lamp that failed).
    Stripes over only a few of its lines, the rest still, are a steady light's own shape (a
    window's mullions): "not_blinking" too."""
    y = np.asarray(rp.profile, float)[well_measured_lines(rp.weights)]
    rep.row_time_s = row_time_s
    # A window of three chips keeps the stripes whole and averages out slow shading.
    if not stripe_contrast(y, 3 * protocol.CHIP_S / row_time_s) >= MIN_STRIPE_CONTRAST:
        rep.signal = SIGNAL_STEADY
        return
    tone = tone_period(y)
    if tone.ok and tone.corr >= MIN_TONE_CORR:
        rep.signal, rep.tone = SIGNAL_TONE, tone
        return
    # After the tone: a slow one (under ~300 Hz) is still between its edges too.
    if still_share(y, STILL_CHIPS * protocol.CHIP_S / row_time_s) > MAX_STILL_SHARE:
        rep.signal = SIGNAL_STEADY
        return
    rep.signal = SIGNAL_OOK


def _no_pose_status(all_reports: list[LampReport]) -> tuple[str, str]:
    """Why fewer than two lamps could be used: the most specific reason.  Steady lights and
    tones are not lamps: they never make a frame decode_failed or one_lamp_only."""
    reports = [r for r in all_reports if r.is_lamp]
    others = _not_lamps_text(all_reports)
    n = len(reports)
    if n < 2 and others:
        what = "no blinking lamp" if n == 0 else "only one blinking lamp; a fix needs two"
        return (STATUS_NO_LAMPS if n == 0 else STATUS_ONE_LAMP), f"{what} ({others})"
    whole = [r for r in reports if not r.partial]
    partial = [r for r in reports if r.partial]
    if n == 0:
        return STATUS_NO_LAMPS, "no lamp-shaped bright blob in the frame"
    if n == 1:
        return STATUS_ONE_LAMP, "only one lamp in the frame; a fix needs two"
    decoded_partial = [r for r in partial if r.id is not None]
    if len(whole) < 2 and decoded_partial:
        return STATUS_PARTLY_OUTSIDE, (f"{len(decoded_partial)} lamp(s) cut by the frame border, "
                                       f"{len(whole)} whole; a fix needs two whole lamps")
    # Decoded lamps only: an undecoded one would not have been used anyway (decode_failed below).
    suspect = [r for r in whole if r.note in (OUTLINE_FLAG, ROUGH_FLAG)]
    usable = [r for r in whole if r.known and r.note is None]
    if suspect and len(usable) < 2:
        why = {OUTLINE_FLAG: "lit or striped pixels outside it: a hotspot or a core, not the lamp's rim",
               ROUGH_FLAG: "edge points farther off it than their noise: LED light at the rim"}
        lamps = "; ".join(f"ID {r.id} ({why[r.note]})" for r in suspect)
        return STATUS_OUTLINE, (f"{len(suspect)} lamp outline(s) not used: {lamps}; {len(usable)} usable "
                                f"lamp(s), a fix needs two")
    unknown = sorted({r.id for r in whole if r.known is False})
    if unknown:
        return STATUS_UNKNOWN_IDS, f"lamp ID(s) {', '.join(map(str, unknown))} not in the database"
    dup = [r for r in whole if r.note == "duplicate_id"]
    if dup:
        return STATUS_DUPLICATE_IDS, f"ID {dup[0].id} decoded on {len(dup)} lamps"
    failed = [r for r in reports if r.fit is not None and r.id is None]
    if failed:
        reasons = sorted({r.decode.reason for r in failed if r.decode is not None})
        cut = sum(r.partial for r in failed)
        return STATUS_DECODE_FAILED, (f"{len(failed)} lamp ID(s) not decoded ({', '.join(reasons)})"
                                      + (f"; {cut} of them cut by the frame border" if cut else ""))
    return STATUS_FIT_FAILED, "; ".join(r.error for r in whole if r.error) or "no lamp outline could be fitted"


def visible_arc(conic_image: np.ndarray, width: int, height: int, samples: int = 360) -> float:
    """The share of the outline ``conic_image`` (raw image pixels) that lies inside a
    ``width`` x ``height`` frame, by equal steps of the ellipse's parameter."""
    u, v = sample_conic_points(conic_image, samples).T
    return float(np.mean((u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)))


def _partial_stand_ins(gray: np.ndarray, reports: list[LampReport], wanted: int, camera: CameraProfile,
                       gamma: float, background: float | None) -> list[LampReport]:
    """Up to ``wanted`` lamps cut by the frame border to make up the two a fix needs: decoded,
    known, at least MIN_PARTIAL_ARC of their outline in the frame and passing the outline
    self-check on that part (a loose arc fit leaves the lamp's lit pixels outside it).  The
    solver weighs each lamp's edge points by what they constrain, so an arc counts for less.
    Most visible first; each gets note None (usable) and keeps its "partial" flag."""
    h, w = gray.shape
    found = []
    for rep in reports:
        if rep.note != "partial" or not rep.known:
            continue
        arc = visible_arc(rep.fit.conic_image, w, h)
        if arc < MIN_PARTIAL_ARC:
            continue
        check = check_outline(gray, rep.fit.conic_image, readout_axis=camera.readout_axis, gamma=gamma,
                              frame_background_dn=background, clipped=rep.fit.saturated)
        if check.ok:
            found.append((arc, rep, check))
    found.sort(key=lambda x: -x[0])
    for _, rep, check in found[:wanted]:
        rep.note, rep.outline = None, check
    return [rep for _, rep, _ in found[:wanted]]


def _other_readout_axis(gray: np.ndarray, camera: CameraProfile, reports: list[LampReport]) -> str | None:
    """The other axis when the frame's lamps are striped along it, else None (the lamps are
    looked for again along the other axis: readout.lamps_readout_axis)."""
    vote = lamps_readout_axis(gray, camera.row_time_s, {camera.readout_axis: [r.blob for r in reports]})
    return vote.axis if vote.axis not in (None, camera.readout_axis) else None


def _not_lamps_text(reports: list[LampReport]) -> str:
    steady = sum(r.signal == SIGNAL_STEADY for r in reports)
    tones = [r for r in reports if r.signal == SIGNAL_TONE]
    parts = []
    if steady:
        parts.append(f"{steady} steady bright region(s), not blinking")
    if tones:
        parts.append(f"{len(tones)} light(s) blinking a steady tone (stripes every "
                     + ", ".join(f"{r.tone.period_lines:.1f}" for r in tones) + " lines)")
    return "; ".join(parts)


def _choose_lamps(candidates: list[LampReport], solver: str, profile: CameraProfile) -> list[LampReport]:
    if solver != "paper":
        return candidates
    centre = np.array([profile.cx, profile.cy])
    return sorted(candidates, key=lambda r: (float(np.linalg.norm(r.fit.centre_px - centre)), r.id))[:2]


def locate(image, db, camera: CameraProfile, *, solver: str = "default", focal_px: float | None = None,
           gamma: float | None = None, keep_image: bool = False, solver_options: dict | None = None,
           adjust_observations=None) -> Fix:
    """Locate the camera from one photo (a path or a uint8 array, grayscale or BGR).

    ``db``: a LampDB or the path of one (opened read-only-ish, closed again).
    ``camera``: the phone's CameraProfile; the frame (stored raster) must be its size.
    ``focal_px``: a known focal length (px) that overrides the profile.
    ``gamma``: the JPEG's display gamma, undone before measuring (1: linear; default: the
    profile's ``gamma``).
    ``keep_image``: keep the decoded frame in ``fix.gray`` (for receiver.image.annotate).
    ``solver_options``: passed to pose.solve_pose (e.g. ``{"installation": InstallationPrior.exact()}``
    for the default solver).
    ``adjust_observations``: list[LampObservation] -> list[LampObservation], applied just before
    the solver (receiver.track undoes the camera's motion during the readout with it).
    """
    if solver not in ("default", "paper"):
        raise ValueError(f"unknown solver {solver!r} (use 'default' or 'paper')")
    if isinstance(db, (str, Path)):
        with LampDB(db, create=False) as opened:
            return locate(image, opened, camera, solver=solver, focal_px=focal_px, gamma=gamma,
                          keep_image=keep_image, solver_options=solver_options,
                          adjust_observations=adjust_observations)
    gamma = camera.gamma if gamma is None else gamma
    path = image if isinstance(image, (str, Path)) else None
    fix = Fix(status=STATUS_OK, solver=solver, source=str(path) if path is not None else "<array>")
    timing = fix.timing_ms
    t_start = time.perf_counter()

    def stage(name, t0):
        timing[name] = 1e3 * (time.perf_counter() - t0)
        return time.perf_counter()

    def done(status, message):
        fix.status, fix.message = status, message
        fix.row_time_s = _median_row_time(fix.lamps)
        timing["total"] = 1e3 * (time.perf_counter() - t_start)
        return fix

    # decode_jpeg
    t = time.perf_counter()
    try:
        gray = load_image(path) if path is not None else _to_gray(image)
    except ImageLoadError as e:
        status = next((s for cls, s in _LOAD_STATUS if isinstance(e, cls)), STATUS_UNREADABLE)
        stage("decode_jpeg", t)
        return done(status, str(e))
    t = stage("decode_jpeg", t)
    if keep_image:
        fix.gray = gray
    fix.image_size = (int(gray.shape[1]), int(gray.shape[0]))
    if gray.shape != (camera.height, camera.width):
        turned = gray.shape == (camera.width, camera.height)
        turned = (" (its transpose: vlp reads the stored raster, ignoring the EXIF orientation; "
                  "make the profile from a photo with `vlp camera init --from-image`)" if turned else "")
        return done(STATUS_SIZE_MISMATCH, f"image is {gray.shape[1]}x{gray.shape[0]} px but the camera profile "
                                          f"{camera.name!r} is {camera.width}x{camera.height} px{turned}")
    model, fix.focal_input = focal_input(camera, focal_px, path)

    # detect (an auto profile's readout axis first: nothing below may see "auto")
    auto = camera.readout_axis == READOUT_AUTO
    if auto:
        vote = lamps_readout_axis(gray, camera.row_time_s)
        if vote.axis is None:
            stage("detect", t)
            n = {axis: len(b) for axis, b in vote.blobs.items()}
            if not any(n.values()):
                return done(STATUS_NO_LAMPS, "no lamp-shaped bright blob in the frame (looked for along rows "
                                             "and columns)")
            return done(STATUS_READOUT_AXIS_UNKNOWN,
                        f"the camera profile says readout_axis auto, but the frame's stripes do not tell "
                        f"the axis: {vote.reason} ({n['rows']} lamp blob(s) along rows, {n['columns']} "
                        f"along columns); no blinking lamp in view, or set readout_axis")
        camera = camera.with_readout_axis(vote.axis)
        fix.readout_axis_detected = vote.axis
        blobs = vote.blobs[vote.axis]
    else:
        blobs = lamp_blobs(detect_blobs(gray, readout_axis=camera.readout_axis), include_partial=True)
    fix.lamps = [LampReport(b) for b in blobs]
    t = stage("detect", t)

    # ellipse (outline and row profile)
    dist = camera.dist_coeffs()
    K = None
    if dist is not None:
        f_guess = model.focal_px or model.focal_px_prior
        if f_guess is None:
            return done(STATUS_NEEDS_FOCAL, "the profile has lens distortion but no focal length "
                                            "(focal_px, focal_px_prior or EXIF) to undistort with")
        K = camera.K(f_guess)
    rows = {}
    background = frame_background(gray) if fix.lamps else None
    for k, rep in enumerate(fix.lamps):
        try:
            fit = fit_lamp(gray, rep.blob, readout_axis=camera.readout_axis, K=K, dist=dist, gamma=gamma)
            fit, outline = checked_fit(gray, fit, readout_axis=camera.readout_axis, gamma=gamma,
                                       frame_background_dn=background)
            rows[k] = row_profile(gray, fit, readout_axis=camera.readout_axis, gamma=gamma)
            rep.fit, rep.outline = fit, outline
        except (FitError, ValueError, np.linalg.LinAlgError) as e:
            rep.fit, rep.error, rep.outline = None, f"outline fit failed: {e}", None
    t = stage("ellipse", t)

    # decode_id (the first lamp decoded measures the frame's row time, a tight prior for the rest)
    frame_row_time = None
    for k, rp in rows.items():
        rep = fix.lamps[k]
        try:
            rep.decode = decode_rows(camera.in_time_order(rp.profile), camera.row_time_s, camera.exposure_s,
                                     weights=camera.in_time_order(rp.weights), frame_row_time_s=frame_row_time)
            if not rep.decode.ok:
                # A luminaire's hotspot makes its ON lines unequal, which the decoder's one gain
                # cannot fit: try again with the shading divided out.
                profile, weights, ratio = flatten_shading(rp.profile, rp.weights, camera.row_time_s,
                                                          camera.exposure_s)
                if ratio >= MIN_SHADING_RATIO:
                    flat = decode_rows(camera.in_time_order(profile), camera.row_time_s, camera.exposure_s,
                                       weights=camera.in_time_order(weights), frame_row_time_s=frame_row_time)
                    if flat.ok:
                        rep.decode = flat
        except ValueError as e:          # a profile the decoder cannot take (e.g. non-finite rows)
            rep.decode = DecodeResult(None, f"invalid_row_profile: {e}")
        rep.id = rep.decode.lamp_id
        if frame_row_time is None and rep.decode.ok:
            frame_row_time = rep.decode.row_time_s
        if rep.decode.ok:
            rep.signal = SIGNAL_OOK
        else:
            _classify_signal(rep, rp, camera.row_time_s)
    t = stage("decode_id", t)

    # lookup
    ids = [r.id for r in fix.lamps if r.id is not None]
    for rep in fix.lamps:
        if rep.id is None:
            continue
        try:
            rep.lamp, rep.known = db.get(rep.id), True
        except UnknownLampError:
            rep.known = False
            continue
        if ids.count(rep.id) > 1:
            # Two blobs with one ID: a reflection or a misdecode; neither can be trusted.
            rep.note = "duplicate_id"
        elif rep.partial:
            rep.note = "partial"
        elif OUTLINE_FLAG in rep.fit.flags:
            rep.note = OUTLINE_FLAG
        elif ROUGH_FLAG in rep.fit.flags:
            rep.note = ROUGH_FLAG
    candidates = [r for r in fix.lamps if r.known and r.note is None]
    if len(candidates) < 2:
        candidates += _partial_stand_ins(gray, fix.lamps, 2 - len(candidates), camera, gamma, background)
    t = stage("lookup", t)
    if not auto and not any(r.decode is not None and r.decode.ok for r in fix.lamps):
        other = _other_readout_axis(gray, camera, fix.lamps)
        if other is not None:
            fix.readout_axis_detected = other
            return done(STATUS_READOUT_AXIS, f"the lamps' stripes run along {other}, but the camera profile "
                                             f"says readout_axis {camera.readout_axis}: set readout_axis to "
                                             f"{other} (`vlp camera calibrate-rows --write` measures it)")
    if len(candidates) < 2:
        return done(*_no_pose_status(fix.lamps))

    # solve
    chosen = _choose_lamps(candidates, solver, camera)
    for rep in candidates:
        if rep not in chosen:
            rep.note = "not_chosen_by_paper_solver"
    for rep in chosen:
        rep.used = True
    obs = [r.observation() for r in chosen]
    if adjust_observations is not None:
        obs = adjust_observations(obs)
    status, message = solve_fix(fix, obs, model, solver=solver, solver_options=solver_options)
    stage("solve", t)
    return done(status, message)


def solve_fix(fix: Fix, observations: list[LampObservation], model: CameraModel, *, solver: str = "default",
              solver_options: dict | None = None) -> tuple[str, str]:
    """The solve stage: pose from ``observations`` into ``fix`` (its pose fields, ``pose``,
    ``observations``, focal source, the used lamps' residuals); returns (status, message)."""
    fix.observations = observations
    try:
        result = solve_pose(observations, model, solver=solver, **(solver_options or {}))
    except (ValueError, np.linalg.LinAlgError) as e:     # degenerate geometry the solver did not foresee
        return STATUS_NO_SOLUTION, f"pose solver failed: {e}"
    fix.pose = result
    residuals = {res.lamp_id: res.rms_px for res in result.lamp_residuals}
    for rep in fix.lamps:
        if rep.id in residuals and rep.used:
            rep.residual_px = float(residuals[rep.id])
    fix.focal_source = result.focal_source
    fix.lamp_distance_error_m = float(result.lamp_distance_error_m)
    if solver == "paper" and result.status == STATUS_OK:
        spacing = float(np.linalg.norm(observations[1].center_world_m - observations[0].center_world_m))
        if not fix.lamp_distance_error_m <= PAPER_DISTANCE_TOL_REL * spacing:
            result.status = STATUS_LAMP_DISTANCE_MISMATCH
            result.message = (f"lamp-pair distance off by {fix.lamp_distance_error_m:.3f} m vs database "
                              f"({spacing:.3f} m)")
    if result.status == STATUS_OK:
        fix.position_m = np.asarray(result.position_m, float)
        fix.R_world_from_camera = np.asarray(result.R_world_from_camera, float)
        fix.euler_rad = np.asarray(result.euler, float)
        fix.focal_px = float(result.focal_px)
        fix.sigma_position_m = np.asarray(result.position_sigma_m, float)
        fix.sigma_euler_rad = np.asarray(result.euler_sigma_rad, float)
        fix.sigma_focal_px = float(result.focal_sigma_px)
    return result.status, result.message or (f"{len(observations)} lamps: "
                                             + ", ".join(str(o.lamp_id) for o in observations))
