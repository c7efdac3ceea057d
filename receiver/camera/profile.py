"""Camera profiles: the per-phone constants the receiver needs, stored as JSON.

A profile file looks like::

    {
      "name": "example-phone-main",
      "width": 4032, "height": 3024,
      "cx": 2015.5, "cy": 1511.5,
      "fy_over_fx": 1.0,
      "distortion": [0.0, 0.0, 0.0, 0.0, 0.0],
      "row_time_us": 11.0,
      "exposure_us": 83.0,
      "readout_axis": "rows",
      "readout_reversed": false,
      "gamma": 1.0,
      "focal_px": 3000.0,
      "focal_px_prior": {"mean": 3000.0, "sigma": 90.0}
    }

The profile describes the *stored* raster of the camera's files: ``detect.load_image``
ignores the EXIF orientation tag (a phone stores the sensor's raster and only tags how it
was held), so one profile serves portrait and landscape photos alike, width/height/cx/cy
and the focal lengths are in stored pixels, and a pose computed with it is in the
sensor's camera frame whatever the tag says (docs/conventions.md).

Units: pixels for width/height/cx/cy/focal (pixel (0, 0) is the centre of the
top-left pixel, so the centre of a W-wide image is (W - 1) / 2), microseconds in
the file and seconds in the :class:`CameraProfile` fields.  ``distortion`` is
OpenCV's (k1, k2, p1, p2, k3) on normalised coordinates.  ``readout_axis`` says
which stored lines the rolling shutter reads one after the other:

* ``"rows"`` (a phone's own files): stored row v starts exposing at t0 + v * row_time
  (stripes run along u);
* ``"columns"``: the pixels were turned by 90 degrees when saved (by software that then
  dropped the orientation tag), so column u starts exposing at t0 + u * row_time
  (stripes run along v);
* ``"auto"``: whichever of the two each frame's stripes say (photos from one camera stored
  either way).  ``vlp locate`` resolves it once per frame, before anything measures
  (receiver.readout.lamps_readout_axis) and reports ``readout_axis_detected``; code that
  takes a profile with a fixed axis gets it from :meth:`CameraProfile.with_readout_axis`.

``readout_reversed`` (optional, default false): the readout runs toward decreasing line
index, line k starting at t0 + (n_lines - 1 - k) * row_time, as in pixels turned by 180
degrees, or by 90 degrees clockwise, when saved.  ``vlp camera calibrate-rows`` detects it.

``gamma`` (optional, default 1.0 = linear): the display gamma of the camera's JPEGs
(DN = 255 * x**(1/gamma)), undone before measuring; a command's ``--gamma`` overrides it.

``focal_px`` is a calibrated focal length (fx, pixels) if one is known;
``focal_px_prior`` is a looser prior (e.g. from EXIF), a number or
``{"mean": ..., "sigma": ...}``.
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..geometry.conic import intrinsic_matrix

READOUT_AXES = ("rows", "columns")                    # what a frame is measured along
READOUT_AUTO = "auto"                                 # a profile's: follow each frame's stripes
PROFILE_READOUT_AXES = READOUT_AXES + (READOUT_AUTO,)
MAX_SIDE_PX = 100_000          # an image side beyond this is a typo, not a sensor
_REQUIRED = ("width", "height", "cx", "cy", "row_time_us", "exposure_us")
_OPTIONAL = ("name", "fy_over_fx", "distortion", "readout_axis", "readout_reversed", "gamma",
             "focal_px", "focal_px_prior")


class ProfileError(ValueError):
    """A camera profile is missing a field or has an out-of-range value."""


@dataclass(frozen=True)
class CameraProfile:
    """One camera mode (resolution, readout timing, intrinsics), SI units.

    All pixel quantities refer to the stored raster (see the module docstring).
    ``row_time_s``: delay between the exposure starts of consecutive readout lines (s).
    ``exposure_s``: exposure time of each line (s).
    ``readout_reversed``: the readout runs toward decreasing line index.
    ``gamma``: display gamma of the JPEGs (1.0: linear).
    ``distortion``: (k1, k2, p1, p2, k3) or None for an ideal pinhole.
    ``focal_px_prior``: (mean_px, sigma_px) or None; sigma may be None if unknown.
    """

    width: int
    height: int
    cx: float
    cy: float
    row_time_s: float
    exposure_s: float
    readout_axis: str = "rows"
    readout_reversed: bool = False
    gamma: float = 1.0
    fy_over_fx: float = 1.0
    distortion: tuple[float, ...] | None = None
    focal_px: float | None = None
    focal_px_prior: tuple[float, float | None] | None = None
    name: str = ""

    def __post_init__(self):
        validate_profile(self)

    @property
    def n_lines(self) -> int:
        """Number of readout lines (rows, or columns for ``readout_axis='columns'``)."""
        if self.readout_axis == READOUT_AUTO:
            raise ProfileError(f"profile {self.name!r} has readout_axis auto: resolve it for the frame first")
        return self.height if self.readout_axis == "rows" else self.width

    def with_readout_axis(self, axis: str) -> "CameraProfile":
        """This profile with the readout axis of one frame ("rows" or "columns"), e.g. an
        ``auto`` profile's, resolved from the frame's stripes."""
        if axis not in READOUT_AXES:
            raise ProfileError(f"a frame's readout axis is one of {READOUT_AXES}, got {axis!r}")
        return dataclasses.replace(self, readout_axis=axis)

    def in_time_order(self, per_line: np.ndarray) -> np.ndarray:
        """Values per readout line, given in increasing line index, in exposure order
        (reversed for ``readout_reversed``), as ``decoder.decode_rows`` wants them."""
        return per_line[::-1] if self.readout_reversed else per_line

    def best_focal_px(self) -> float | None:
        """The calibrated focal length if known, else the prior's mean, else None."""
        if self.focal_px is not None:
            return self.focal_px
        return None if self.focal_px_prior is None else self.focal_px_prior[0]

    def K(self, focal_px: float | None = None) -> np.ndarray:
        """3x3 intrinsic matrix for ``focal_px`` (default: :meth:`best_focal_px`)."""
        f = self.best_focal_px() if focal_px is None else focal_px
        if f is None:
            raise ProfileError(f"profile {self.name!r} has no focal_px or focal_px_prior; pass focal_px")
        return intrinsic_matrix(f, self.cx, self.cy, self.fy_over_fx)

    def dist_coeffs(self) -> np.ndarray | None:
        """Distortion as the (5,) float array OpenCV wants, or None."""
        return None if self.distortion is None else np.array(self.distortion, dtype=float)


def _finite(value) -> bool:
    """math.isfinite that is False, not OverflowError, for an integer beyond a float (10**400)."""
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def _positive(name: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not _finite(value) or value <= 0:
        raise ProfileError(f"{name} must be a positive number, got {value!r}")


def validate_profile(p: CameraProfile) -> None:
    """Raise :class:`ProfileError` naming the first bad field of ``p``."""
    for name in ("width", "height"):
        v = getattr(p, name)
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 < v <= MAX_SIDE_PX:
            raise ProfileError(f"{name} must be a positive integer number of pixels up to "
                               f"{MAX_SIDE_PX}, got {v!r}")
    for name, size in (("cx", p.width), ("cy", p.height)):
        v = getattr(p, name)
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) \
                or not _finite(v):
            raise ProfileError(f"{name} must be a number of pixels, got {v!r}")
        if not -0.5 <= v <= size - 0.5:
            raise ProfileError(f"{name} = {v} lies outside the image (0..{size - 1} px)")
    _positive("row_time", p.row_time_s)
    _positive("exposure", p.exposure_s)
    _positive("fy_over_fx", p.fy_over_fx)
    if p.readout_axis not in PROFILE_READOUT_AXES:
        raise ProfileError(f"readout_axis must be one of {PROFILE_READOUT_AXES}, got {p.readout_axis!r}")
    if not isinstance(p.readout_reversed, (bool, np.bool_)):
        raise ProfileError(f"readout_reversed must be true or false, got {p.readout_reversed!r}")
    if isinstance(p.gamma, bool) or not isinstance(p.gamma, (int, float, np.integer, np.floating)) \
            or not _finite(p.gamma) or p.gamma <= 0:
        raise ProfileError(f"gamma (the JPEGs' display gamma, 1.0 = linear) must be a positive "
                           f"number, got {p.gamma!r}")
    if p.distortion is not None:
        d = p.distortion
        if len(d) != 5 or not all(isinstance(x, (int, float, np.integer, np.floating))
                                  and not isinstance(x, bool) and _finite(x) for x in d):
            raise ProfileError(f"distortion must be 5 numbers (k1 k2 p1 p2 k3), got {d!r}")
    if p.focal_px is not None:
        _positive("focal_px", p.focal_px)
    if p.focal_px_prior is not None:
        mean, sigma = p.focal_px_prior
        _positive("focal_px_prior mean", mean)
        if sigma is not None:
            _positive("focal_px_prior sigma", sigma)


def profile_from_dict(d: dict, source: str = "<profile>") -> CameraProfile:
    """Build a profile from the JSON form (µs timings); ProfileError on bad input."""
    if not isinstance(d, dict):
        raise ProfileError(f"{source}: a camera profile must be a JSON object, got {type(d).__name__}")
    missing = [k for k in _REQUIRED if k not in d]
    if missing:
        hints = []
        if "row_time_us" in missing:
            hints.append("measure row_time_us from a photo of a lamp: vlp camera calibrate-rows IMAGE "
                         "--camera PROFILE --write")
        if "exposure_us" in missing:
            hints.append("exposure_us is the photo's exposure time (EXIF ExposureTime; without EXIF: "
                         "vlp camera init PROFILE --from-image IMAGE --exposure-us US --force)")
        hint = f" ({'; '.join(hints)})" if hints else ""
        raise ProfileError(f"{source}: missing field(s) {', '.join(missing)}{hint}")
    unknown = sorted(set(d) - set(_REQUIRED) - set(_OPTIONAL))
    if unknown:
        raise ProfileError(f"{source}: unknown field(s) {', '.join(unknown)}")
    prior = d.get("focal_px_prior")
    if prior is not None:
        if isinstance(prior, dict):
            if "mean" not in prior:
                raise ProfileError(f"{source}: focal_px_prior needs a 'mean'")
            prior = (prior["mean"], prior.get("sigma"))
        else:
            prior = (prior, None)
    dist = d.get("distortion")
    if dist is not None:
        if not isinstance(dist, (list, tuple)):
            raise ProfileError(f"{source}: distortion must be a list of 5 numbers, got {dist!r}")
        dist = tuple(dist)

    def us(name):
        v = d[name]
        _positive(name, v)     # checked here so the message names the JSON field
        return v * 1e-6

    try:
        return CameraProfile(
            width=d["width"], height=d["height"], cx=d["cx"], cy=d["cy"],
            row_time_s=us("row_time_us"), exposure_s=us("exposure_us"),
            readout_axis=d.get("readout_axis", "rows"),
            readout_reversed=d.get("readout_reversed", False), gamma=d.get("gamma", 1.0),
            fy_over_fx=d.get("fy_over_fx", 1.0),
            distortion=dist, focal_px=d.get("focal_px"), focal_px_prior=prior,
            name=str(d.get("name", "")))
    except ProfileError as e:
        raise ProfileError(f"{source}: {e}") from None


def profile_to_dict(p: CameraProfile) -> dict:
    """The JSON form of ``p`` (µs timings); inverse of :func:`profile_from_dict`."""
    d = {"name": p.name, "width": int(p.width), "height": int(p.height),
         "cx": float(p.cx), "cy": float(p.cy), "fy_over_fx": float(p.fy_over_fx),
         "row_time_us": p.row_time_s * 1e6, "exposure_us": p.exposure_s * 1e6,
         "readout_axis": p.readout_axis, "readout_reversed": bool(p.readout_reversed),
         "gamma": float(p.gamma)}
    if p.distortion is not None:
        d["distortion"] = [float(x) for x in p.distortion]
    if p.focal_px is not None:
        d["focal_px"] = float(p.focal_px)
    if p.focal_px_prior is not None:
        mean, sigma = p.focal_px_prior
        d["focal_px_prior"] = {"mean": float(mean), "sigma": None if sigma is None else float(sigma)}
    return d


def load_profile(path: str | Path) -> CameraProfile:
    """Read a profile JSON file (UTF-8, as JSON is; a leading byte-order mark is allowed);
    ProfileError (a ValueError) says what is wrong with it: missing, a directory, unreadable,
    not UTF-8 text, not JSON, or bad fields."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ProfileError(f"{path}: camera profile file not found") from None
    except IsADirectoryError:
        raise ProfileError(f"{path}: is a directory, not a camera profile file") from None
    except OSError as e:               # permissions, a device, an I/O error
        raise ProfileError(f"{path}: cannot read the camera profile ({e.strerror or e})") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise ProfileError(f"{path}: not a UTF-8 text file (byte 0x{data[e.start]:02x} at offset "
                           f"{e.start}); a camera profile is JSON") from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise ProfileError(f"{path}: not valid JSON ({e})") from None
    except RecursionError:
        raise ProfileError(f"{path}: not a camera profile (JSON nested too deeply)") from None
    return profile_from_dict(d, str(path))


def save_profile(p: CameraProfile, path: str | Path) -> None:
    """Write ``p`` as pretty JSON."""
    Path(path).write_text(json.dumps(profile_to_dict(p), indent=2) + "\n")


def default_profile(width: int = 4032, height: int = 3024, *, row_time_us: float = 11.0,
                    exposure_us: float = 83.0, readout_axis: str = "rows",
                    focal_px: float | None = None, distortion=None) -> CameraProfile:
    """A 12 MP phone main camera with the principal point at the image centre."""
    return CameraProfile(width=width, height=height, cx=(width - 1) / 2, cy=(height - 1) / 2,
                         row_time_s=row_time_us * 1e-6, exposure_s=exposure_us * 1e-6,
                         readout_axis=readout_axis, focal_px=focal_px,
                         distortion=None if distortion is None else tuple(distortion),
                         name=f"default-{width}x{height}")
