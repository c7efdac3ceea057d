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
      "focal_px": 3000.0,
      "focal_px_prior": {"mean": 3000.0, "sigma": 90.0}
    }

Units: pixels for width/height/cx/cy/focal (pixel (0, 0) is the centre of the
top-left pixel, so the centre of a W-wide image is (W - 1) / 2), microseconds in
the file and seconds in the :class:`CameraProfile` fields.  ``distortion`` is
OpenCV's (k1, k2, p1, p2, k3) on normalised coordinates.  ``readout_axis`` says
which image lines the rolling shutter reads one after the other:

* ``"rows"``: image row v starts exposing at t0 + v * row_time (stripes run along u);
* ``"columns"``: the image was saved rotated, so image column u starts exposing at
  t0 + u * row_time (stripes run along v).

``focal_px`` is a calibrated focal length (fx, pixels) if one is known;
``focal_px_prior`` is a looser prior (e.g. from EXIF), a number or
``{"mean": ..., "sigma": ...}``.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .conic import intrinsic_matrix

READOUT_AXES = ("rows", "columns")
_REQUIRED = ("width", "height", "cx", "cy", "row_time_us", "exposure_us")
_OPTIONAL = ("name", "fy_over_fx", "distortion", "readout_axis", "focal_px", "focal_px_prior")


class ProfileError(ValueError):
    """A camera profile is missing a field or has an out-of-range value."""


@dataclass(frozen=True)
class CameraProfile:
    """One camera mode (resolution, readout timing, intrinsics), SI units.

    ``row_time_s``: delay between the exposure starts of consecutive readout lines (s).
    ``exposure_s``: exposure time of each line (s).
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
        return self.height if self.readout_axis == "rows" else self.width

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


def _positive(name: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not math.isfinite(value) or value <= 0:
        raise ProfileError(f"{name} must be a positive number, got {value!r}")


def validate_profile(p: CameraProfile) -> None:
    """Raise :class:`ProfileError` naming the first bad field of ``p``."""
    for name in ("width", "height"):
        v = getattr(p, name)
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
            raise ProfileError(f"{name} must be a positive integer number of pixels, got {v!r}")
    for name, size in (("cx", p.width), ("cy", p.height)):
        v = getattr(p, name)
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) \
                or not math.isfinite(v):
            raise ProfileError(f"{name} must be a number of pixels, got {v!r}")
        if not -0.5 <= v <= size - 0.5:
            raise ProfileError(f"{name} = {v} lies outside the image (0..{size - 1} px)")
    _positive("row_time", p.row_time_s)
    _positive("exposure", p.exposure_s)
    _positive("fy_over_fx", p.fy_over_fx)
    if p.readout_axis not in READOUT_AXES:
        raise ProfileError(f"readout_axis must be one of {READOUT_AXES}, got {p.readout_axis!r}")
    if p.distortion is not None:
        d = p.distortion
        if len(d) != 5 or not all(isinstance(x, (int, float, np.integer, np.floating))
                                  and not isinstance(x, bool) and math.isfinite(x) for x in d):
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
        hint = (" (measure it from a photo of a lamp: vlp camera calibrate-rows IMAGE --camera "
                "PROFILE --write)" if "row_time_us" in missing else "")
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
            readout_axis=d.get("readout_axis", "rows"), fy_over_fx=d.get("fy_over_fx", 1.0),
            distortion=dist, focal_px=d.get("focal_px"), focal_px_prior=prior,
            name=str(d.get("name", "")))
    except ProfileError as e:
        raise ProfileError(f"{source}: {e}") from None


def profile_to_dict(p: CameraProfile) -> dict:
    """The JSON form of ``p`` (µs timings); inverse of :func:`profile_from_dict`."""
    d = {"name": p.name, "width": int(p.width), "height": int(p.height),
         "cx": float(p.cx), "cy": float(p.cy), "fy_over_fx": float(p.fy_over_fx),
         "row_time_us": p.row_time_s * 1e6, "exposure_us": p.exposure_s * 1e6,
         "readout_axis": p.readout_axis}
    if p.distortion is not None:
        d["distortion"] = [float(x) for x in p.distortion]
    if p.focal_px is not None:
        d["focal_px"] = float(p.focal_px)
    if p.focal_px_prior is not None:
        mean, sigma = p.focal_px_prior
        d["focal_px_prior"] = {"mean": float(mean), "sigma": None if sigma is None else float(sigma)}
    return d


def load_profile(path: str | Path) -> CameraProfile:
    """Read a profile JSON file; ProfileError (a ValueError) says what is wrong with it."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ProfileError(f"{path}: camera profile file not found") from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise ProfileError(f"{path}: not valid JSON ({e})") from None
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
