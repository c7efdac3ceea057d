"""`vlp camera`: make a camera profile without a lab.

    vlp camera init phone.json --from-image IMG_0001.jpg [--row-time-us 11] [--gamma 2.2]
    vlp camera init phone.json --from-opencv calibration.yml [--from-image IMG_0001.jpg]
    vlp camera calibrate-rows IMG_0001.jpg IMG_0002.jpg --camera phone.json --write
    vlp camera calibrate-focal IMG_01.jpg ... IMG_12.jpg --camera phone.json --db lamps.db --write

``init`` writes a profile from a photo's size and EXIF (focal length prior, exposure time)
and/or from OpenCV's camera calibration output (focal length, principal point,
distortion).  It leaves ``row_time_us`` out unless ``--row-time-us`` is given: such a
profile is only a starting point for ``calibrate-rows``, which measures the row time from
photos of any blinking lamp.

Both work in the photo's stored raster, as ``vlp locate`` does: the EXIF orientation tag
only says how the phone was held, the sensor reads the stored rows whatever it says, so
the profile's size, principal point and focal prior are the stored ones and its readout
axis is ``rows`` for a phone's own files (camera.py, docs/conventions.md).

How the row time is measured.  The lamps repeat a 30-chip frame of 50 us chips, i.e. every
1.5 ms exactly (to the lamp's clock tolerance), so the stripe pattern along the readout
lines repeats every 1.5 ms / row_time lines.  For each lamp (``measure.measure_lamps``):

1. the normalised autocorrelation of its row profile gives the frame period in lines
   (the smallest strong peak inside the search range, refined to 1e-4 line);
2. the decoder (``decoder.decode_rows``) runs with that period as a tight prior (then,
   if that fails, over the whole search range), in the profile's readout direction and
   then in the other one (no frame read backwards is a valid frame, so a decode also
   tells the direction: ``--write`` corrects ``readout_reversed`` when every decoded lamp
   says it is wrong); when the ID decodes, its fitted chip length (``chip_rows``, a fit of
   the whole stripe pattern) gives the row time;
3. otherwise the autocorrelation period does, but only when it is conclusive on its own
   (a strong correlation over most of a second frame, see :func:`lamp_row_time`);
4. the estimates are combined over lamps and images by their median (:func:`combine`);
   estimates that mostly disagree are refused (exit 4), never written.

With ``--tone-hz F`` the photos show a light blinking a steady square wave instead (an
unprovisioned lamp's 10 kHz idle pattern, an Arduino LED, another system's beacon): the
frame's striped bands (receiver.readout) give the stripe period P along whichever axis the
stripes say, and the row time is 1 / (F P); ``--write`` also sets the readout axis.  On real
photos (tests/test_real_images.py): 0.1 % from the known line time of a Nikon 1 J1 (1000 Hz)
and of a Nikon Z9 8K frame (500 Hz); photos without bands give none.

A lamp must cover more than one frame period along the readout axis (at 11 us per row,
136 lines plus the exposure) to decode, and two frame periods for the autocorrelation
alone.  Measured accuracy (simulated frames and model profiles, see
tests/test_camera_tools.py and the lead's report): decoded estimates within 0.002 % on
clean simulated frames and 0.13 % (95th percentile) on very noisy profiles; the
autocorrelation alone within 0.04 % on simulated frames and 0.13 % (95th percentile,
0.42 % worst) on model profiles.

Exit codes: 0 ok, 1 could not write the output, 2 usage (argparse), 3 bad input (missing or
corrupt file, bad profile, wrong image size), 4 nothing measurable (no lamp gave a row time).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..signal import protocol
from ..camera.profile import PROFILE_READOUT_AXES, READOUT_AUTO, CameraProfile, ProfileError, profile_from_dict
from ..camera.exif import JpegError, focal_estimates, read_jpeg_info
from ..signal.tone import MIN_CYCLES as MIN_TONE_CYCLES, MIN_TONE_CORR, tone_period
from .numbers import ascii_float

EXIT_OK = 0
EXIT_WRITE = 1
EXIT_BAD_INPUT = 3
EXIT_NO_MEASUREMENT = 4

# Row-time search range (s) when the profile has no row time: phone sensors read a line
# in about 5..40 us depending on the mode.
WIDE_ROW_TIME_S = (5e-6, 40e-6)
# With --tone-hz and no row time to start from: from an 8K sensor's 3 us to a slow mode's.
TONE_ROW_TIME_S = (0.5e-6, 500e-6)
# Relative search half-width around the profile's row time.  Wide enough for a profile
# from another mode of the same phone (20 % off), narrow enough to keep the frame repeat
# apart from its multiples (a factor of 2 is outside the range).
DEFAULT_TOLERANCE = 0.3
# Autocorrelation peaks within PEAK_FRACTION of the strongest one are the frame and its
# multiples; the smallest is the frame.  (Other cyclic shifts of a valid frame correlate by
# at most 0.73 in chip units, at 2 chips: Manchester.)
PEAK_FRACTION = 0.9
HARMONIC_FRACTION = 0.8        # see frame_period()
MIN_PEAK_CORR = 0.6            # a blinking lamp correlates > 0.9 with itself one frame later
MIN_OVERLAP_LINES = 24         # a shorter lamp profile is not searched
DECODE_TOLERANCE = 0.05        # decoder prior half-width around the autocorrelation estimate
# Without a decode, the frame lag must overlap this many chips (the lamp spans two frames)
# with correlation FALLBACK_MIN_CORR.  Shorter overlaps can match a shifted piece of
# Manchester code: on random model profiles (row time 5..40 us, exposure 20..300 us, noise,
# 60..500 lines) 20 chips let 1 wrong estimate in 3000 through, 30 none in 4200.
FALLBACK_OVERLAP_CHIPS = 30.0
FALLBACK_MIN_CORR = 0.9
OUTLIER_FRACTION = 0.02        # see combine()
# Per-lamp one-sigma accuracy of each method (relative), measured on simulated frames
# (tests/test_camera_tools.py): used when too few lamps show their spread.
METHOD_SIGMA = {"decoded": 0.001, "autocorrelation": 0.003, "tone": 0.003}


class CameraToolError(ValueError):
    """Bad input to `vlp camera` (the message names the file and the problem)."""


# ================================================================ init

def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="camera_command", required=True)
    from . import exit_codes
    epilog = exit_codes(__doc__)
    p = sub.add_parser("init", help="write a profile from a photo's EXIF and/or an OpenCV calibration",
                       description="Write a camera profile from a photo (JPEG: size, EXIF focal length "
                                   "and exposure; PNG: size) and/or OpenCV calibration output.",
                       epilog=epilog)
    p.add_argument("out", metavar="OUT.json", help="profile to write")
    p.add_argument("--from-image", metavar="IMG.jpg", help="a JPEG from the camera mode to profile")
    p.add_argument("--from-opencv", metavar="CALIB",
                   help="OpenCV calibration output (.yml/.yaml/.xml/.json with camera_matrix, "
                        "distortion_coefficients, image_width, image_height)")
    p.add_argument("--row-time-us", type=ascii_float, help="row (line) time in us, if known")
    p.add_argument("--exposure-us", type=ascii_float, help="exposure time in us (default: EXIF ExposureTime)")
    p.add_argument("--readout-axis", choices=PROFILE_READOUT_AXES,
                   help="stored lines the rolling shutter reads in turn (default: what the stripes "
                        "of --from-image say, else rows, as a phone stores them whatever its EXIF "
                        "orientation; columns for pixels turned by 90 degrees when saved; auto: "
                        "`vlp locate` follows each frame's stripes)")
    p.add_argument("--gamma", type=ascii_float,
                   help="display gamma of the camera's JPEGs (default: none written, i.e. 1 = linear)")
    p.add_argument("--focal-px", type=ascii_float, help="calibrated focal length in px (overrides)")
    p.add_argument("--name", help="profile name (default: EXIF make/model and size)")
    p.add_argument("--force", action="store_true", help="overwrite OUT.json if it exists")

    c = sub.add_parser("calibrate-rows", help="measure the row time from photos of blinking lamps",
                       description="Measure the rolling-shutter row time from photos of any "
                                   "blinking lamp(s), or of a light blinking a known tone "
                                   "(--tone-hz), and optionally write it into the profile.",
                       epilog=epilog)
    c.add_argument("images", nargs="+", metavar="IMAGE", help="photos (same camera mode)")
    c.add_argument("--camera", required=True, metavar="camera.json", help="camera profile")
    c.add_argument("--write", action="store_true", help="write the measured row time into the profile")
    c.add_argument("--search-us", nargs=2, type=ascii_float, metavar=("LO", "HI"),
                   help="row-time search range in us (default: the profile's row time +-30 %%, "
                        "or 5..40 us when it has none)")
    c.add_argument("--gamma", type=ascii_float, default=None,
                   help="display gamma of the JPEGs, undone before decoding (default: the "
                        "profile's gamma, else 1 = linear)")
    c.add_argument("--tone-hz", type=ascii_float, metavar="F",
                   help="the photos show a light blinking a steady square wave of F Hz (an "
                        "unprovisioned lamp: 10000, an Arduino LED): the row time is 1 / (F x the "
                        "stripe period), and the stripes also tell the readout axis")
    c.add_argument("--clock-tolerance", type=ascii_float, default=0.005,
                   help="lamp clock tolerance (fraction, uniform) added to the uncertainty "
                        "(default: 0.005, a ceramic resonator; 0 for crystals)")

    from .calibrate_focal import add_parser as add_calibrate_focal
    add_calibrate_focal(sub)


def run(args) -> int:
    if args.camera_command == "init":
        return run_init(args)
    if args.camera_command == "calibrate-focal":
        from .calibrate_focal import run as run_calibrate_focal
        return run_calibrate_focal(args)
    return run_calibrate_rows(args)


def _err(msg: str) -> None:
    print(f"vlp camera: {msg}", file=sys.stderr)


@dataclass
class ImageFacts:
    """What ``init`` takes from a photo: stored size (px) and EXIF-derived values."""

    width: int
    height: int
    exposure_us: float | None
    focal: list                 # exif.FocalEstimate, best first
    make_model: str
    notes: list


def image_facts(path: str | Path) -> ImageFacts:
    """Stored size (as ``detect.load_image`` decodes it, whatever the EXIF orientation) and
    EXIF values (focal estimates along the stored u axis)."""
    if Path(path).is_file() and Path(path).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n":
        return _png_facts(path)
    try:
        info = read_jpeg_info(path)
    except FileNotFoundError as e:
        raise CameraToolError(str(e)) from None
    except JpegError as e:
        raise CameraToolError(str(e)) from None
    notes = []
    if info.exif_error:
        notes.append(f"warning: {path}: EXIF ignored ({info.exif_error}); using the image size only")
    elif not info.has_exif:
        notes.append(f"warning: {path}: no EXIF data; using the image size only "
                     f"(no focal length prior, no exposure time)")
    width, height = info.width, info.height
    if info.orientation != 1:
        notes.append(f"EXIF orientation {info.orientation} (how the phone was held) is ignored: the "
                     f"profile describes the stored {width}x{height} raster, as the sensor reads it, "
                     f"and serves photos held any way")
    exposure = info.exif.get("ExposureTime")
    exposure_us = exposure * 1e6 if isinstance(exposure, float) and math.isfinite(exposure) \
        and exposure > 0 else None
    make = " ".join(str(info.exif[k]) for k in ("Make", "Model") if info.exif.get(k))
    return ImageFacts(width, height, exposure_us, focal_estimates(info), make, notes)


def _png_facts(path: str | Path) -> ImageFacts:
    """A PNG (a video frame grab, a screenshot of a sensor tool): its size, and no EXIF."""
    from ..image.detect import ImageLoadError, load_image
    try:
        gray = load_image(path)
    except ImageLoadError as e:
        raise CameraToolError(str(e)) from None
    height, width = gray.shape
    return ImageFacts(width, height, None, [], "", [
        f"warning: {path}: a PNG, no EXIF: the profile has the image size only (give "
        f"--exposure-us and --focal-px if known)"])


def readout_axis_of_photo(path: str | Path, row_time_us: float | None) -> tuple[str | None, str]:
    """The readout axis a photo's lamps say (their stripes run along it), and a line saying
    how it was found; None when the photo does not tell (no striped lamp, or lamps that
    disagree).  Lamps are looked for along both axes: along the wrong one a lamp's stripes
    are not bridged into one blob."""
    from ..image.detect import ImageLoadError, load_image
    from ..readout import lamps_readout_axis
    try:
        gray = load_image(path)
    except ImageLoadError:
        return None, f"readout axis: {path} could not be read for its stripes"
    if min(gray.shape) < 16:
        return None, f"readout axis: {path} is too small to show stripes"
    row_time_s = (row_time_us or 11.0) * 1e-6       # only sets the stripe window: 3 chips of lines
    vote = lamps_readout_axis(gray, row_time_s)
    counts = vote.counts
    if vote.axis is None:
        return None, (f"readout axis: the photo's lamps do not tell ({counts['rows']} striped along "
                      f"rows, {counts['columns']} along columns)")
    axis = vote.axis
    return axis, (f"readout axis {axis} from the stripes of the photo's lamps ({counts[axis]} blob(s) "
                  f"striped along {axis}, {counts['rows' if axis == 'columns' else 'columns']} along the other)")


def load_opencv_calibration(path: str | Path) -> dict:
    """camera_matrix (3x3), distortion (5,), image_width/height (or None) from OpenCV output.

    Reads cv2.FileStorage files (YAML/XML/JSON as OpenCV's calibration samples write them)
    and plain JSON with the same keys (matrices as nested lists, flat lists or
    {"rows", "cols", "data"}).  OpenCV's pixel (0, 0) is the centre of the top-left pixel,
    as ours, so cx, cy are taken unchanged.
    """
    path = Path(path)
    if not path.is_file():
        raise CameraToolError(f"{path}: no such calibration file")
    d = None
    if path.suffix.lower() == ".json":
        try:
            d = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise CameraToolError(f"{path}: not valid JSON ({e})") from None
        if not isinstance(d, dict):
            raise CameraToolError(f"{path}: calibration JSON must be an object")
        K = _matrix(d.get("camera_matrix"), path, "camera_matrix")
        dist = _matrix(d.get("distortion_coefficients"), path, "distortion_coefficients")
        w, h = d.get("image_width"), d.get("image_height")
    else:
        import cv2
        try:
            fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        except (cv2.error, SystemError) as e:
            # a parse error comes as cv2.error, or as SystemError wrapping it (OpenCV 4.14)
            cause = e.__cause__ or e.__context__ or e
            raise CameraToolError(f"{path}: not a readable OpenCV FileStorage file "
                                  f"({str(cause).strip().splitlines()[-1]})") from None
        if not fs.isOpened():
            raise CameraToolError(f"{path}: not a readable OpenCV FileStorage file")
        try:
            K = _fs_mat(fs, "camera_matrix", path)
            dist = _fs_mat(fs, "distortion_coefficients", path)
            w, h = _fs_int(fs, "image_width"), _fs_int(fs, "image_height")
        finally:
            fs.release()
    if K is None:
        raise CameraToolError(f"{path}: no camera_matrix")
    K = np.asarray(K, dtype=float)
    if K.size != 9 or not np.all(np.isfinite(K)):
        raise CameraToolError(f"{path}: camera_matrix must be 3x3 numbers, got {K.size} values")
    K = K.reshape(3, 3)
    fx, fy, skew = K[0, 0], K[1, 1], K[0, 1]
    if not (fx > 0 and fy > 0) or np.any(K[2] != [0, 0, 1]) or K[1, 0] != 0:
        raise CameraToolError(f"{path}: camera_matrix is not an intrinsic matrix "
                              f"[[fx 0 cx] [0 fy cy] [0 0 1]]: {K.tolist()}")
    if abs(skew) > 1e-6 * fx:
        raise CameraToolError(f"{path}: camera_matrix has skew {skew:g}; profiles model none")
    coeffs = [0.0] * 5
    if dist is not None:
        dist = np.asarray(dist, dtype=float).ravel()
        if not np.all(np.isfinite(dist)):
            raise CameraToolError(f"{path}: distortion_coefficients has non-finite values")
        if dist.size not in (4, 5, 8, 12, 14):
            raise CameraToolError(f"{path}: distortion_coefficients has {dist.size} values; OpenCV "
                                  f"writes 4, 5, 8, 12 or 14")
        if dist.size > 5 and np.any(dist[5:] != 0):
            raise CameraToolError(f"{path}: distortion uses OpenCV's rational/thin-prism/tilted "
                                  f"terms (k4.. = {dist[5:].tolist()}); profiles hold k1 k2 p1 p2 k3 only")
        coeffs[:min(dist.size, 5)] = dist[:5].tolist()
    for name, v in (("image_width", w), ("image_height", h)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or v <= 0
                              or not math.isfinite(v) or v != int(v)):
            raise CameraToolError(f"{path}: {name} must be a positive integer, got {v!r}")
    return {"fx": float(fx), "fy": float(fy), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
            "distortion": coeffs, "width": None if w is None else int(w),
            "height": None if h is None else int(h)}


def _matrix(v, path, name):
    """A matrix from plain or OpenCV-style JSON: list (nested or flat) or {rows, cols, data}."""
    if v is None:
        return None
    if isinstance(v, dict):
        if "data" not in v:
            raise CameraToolError(f"{path}: {name} object needs a 'data' list")
        v = v["data"]
    try:
        return np.asarray(v, dtype=float).ravel()
    except (TypeError, ValueError):
        raise CameraToolError(f"{path}: {name} must hold numbers, got {v!r}") from None


def _fs_mat(fs, name, path):
    import cv2
    node = fs.getNode(name)
    if node.empty():
        return None
    try:
        m = node.mat()
    except (cv2.error, SystemError) as e:       # rows x cols not what the data holds, a bad dt
        cause = e.__cause__ or e.__context__ or e
        raise CameraToolError(f"{path}: {name} is not a valid OpenCV matrix "
                              f"({str(cause).strip().splitlines()[-1]})") from None
    if m is None:
        raise CameraToolError(f"{path}: {name} is not an OpenCV matrix")
    return m


def _fs_int(fs, name):
    node = fs.getNode(name)
    if node.empty():
        return None
    return node.real()


def build_init_profile(*, image: str | None = None, opencv: str | None = None,
                       row_time_us: float | None = None, exposure_us: float | None = None,
                       readout_axis: str | None = None, focal_px: float | None = None,
                       gamma: float | None = None, name: str | None = None) -> tuple[dict, list[str]]:
    """The profile dict (JSON form, us) ``init`` writes, and lines describing its sources.

    ``row_time_us``/``exposure_us`` are left out of the dict when unknown: such a profile
    is an input for ``calibrate-rows`` (and ``init --exposure-us``), not for decoding.
    """
    if image is None and opencv is None:
        raise CameraToolError("init needs --from-image and/or --from-opencv")
    lines = []
    d = {}
    facts = image_facts(image) if image else None
    calib = load_opencv_calibration(opencv) if opencv else None
    if facts:
        lines += facts.notes
        d["width"], d["height"] = facts.width, facts.height
        lines.append(f"size {facts.width}x{facts.height} px from the image header of {image}")
    if calib:
        cw, ch = calib["width"], calib["height"]
        if cw is None or ch is None:
            if not facts:
                raise CameraToolError(f"{opencv}: no image_width/image_height; add --from-image "
                                      f"with a photo of the calibrated mode")
        elif facts and (cw, ch) == (facts.height, facts.width):
            # cv2.imread applies the EXIF orientation, so a calibration from portrait photos
            # is in the displayed raster, not the stored one the receiver uses.
            raise CameraToolError(f"{opencv} was calibrated at {cw}x{ch} px, the transpose of the "
                                  f"stored {facts.width}x{facts.height} px raster of {image}: "
                                  f"calibrate on images read with cv2.IMREAD_IGNORE_ORIENTATION")
        elif facts and (cw, ch) != (facts.width, facts.height):
            raise CameraToolError(f"{opencv} was calibrated at {cw}x{ch} px but {image} is "
                                  f"{facts.width}x{facts.height} px: not the same camera mode")
        else:
            d["width"], d["height"] = cw, ch
    width, height = d["width"], d["height"]
    if calib:
        d["cx"], d["cy"] = calib["cx"], calib["cy"]
        d["fy_over_fx"] = calib["fy"] / calib["fx"]
        d["distortion"] = calib["distortion"]
        d["focal_px"] = calib["fx"]
        lines.append(f"focal_px {calib['fx']:.2f}, cx {calib['cx']:.2f}, cy {calib['cy']:.2f}, "
                     f"fy/fx {d['fy_over_fx']:.6f}, distortion {calib['distortion']} from {opencv}")
    else:
        d["cx"], d["cy"] = (width - 1) / 2, (height - 1) / 2
        d["fy_over_fx"] = 1.0
        lines.append(f"principal point at the image centre ({d['cx']}, {d['cy']}) px; "
                     f"square pixels; no distortion")
    if facts and facts.focal:
        best = facts.focal[0]
        d["focal_px_prior"] = {"mean": round(best.focal_px, 2), "sigma": round(best.sigma_px, 2)}
        lines.append(f"focal_px_prior {best.focal_px:.1f} +- {best.sigma_px:.1f} px from EXIF "
                     f"{best.source} ({best.detail})")
        for other in facts.focal[1:]:
            rel = other.focal_px / best.focal_px - 1
            lines.append(f"  (EXIF {other.source} gives {other.focal_px:.1f} px, {rel:+.1%})")
            if abs(rel) > 0.1:
                lines.append(f"warning: the EXIF focal lengths disagree by {rel:+.0%}; check one "
                             f"against a measured calibration")
    elif facts and not calib:
        lines.append("no focal length in EXIF: the profile has no focal_px_prior")
    if focal_px is not None:
        d["focal_px"] = float(focal_px)
        lines.append(f"focal_px {focal_px} from --focal-px")
    if exposure_us is not None:
        d["exposure_us"] = float(exposure_us)
        lines.append(f"exposure {exposure_us} us from --exposure-us")
    elif facts and facts.exposure_us is not None:
        d["exposure_us"] = round(facts.exposure_us, 3)
        lines.append(f"exposure {d['exposure_us']} us from EXIF ExposureTime")
    else:
        lines.append("warning: no exposure time (EXIF ExposureTime or --exposure-us): add "
                     "exposure_us before decoding")
    if row_time_us is not None:
        d["row_time_us"] = float(row_time_us)
        lines.append(f"row time {row_time_us} us from --row-time-us")
    else:
        lines.append("no row time yet: run `vlp camera calibrate-rows IMAGES --camera OUT.json --write`")
    if readout_axis == READOUT_AUTO:
        lines.append("readout axis auto from --readout-axis: each frame's stripes decide it")
    if readout_axis is None and image:
        readout_axis, why = readout_axis_of_photo(image, row_time_us)
        lines.append(why)
    if readout_axis is None:
        readout_axis = "rows"
        lines.append("readout axis rows (default: the sensor reads the stored rows)")
    d["readout_axis"] = readout_axis
    if gamma is not None:
        d["gamma"] = float(gamma)
        lines.append(f"gamma {gamma} from --gamma")
    d["name"] = name if name is not None else " ".join(
        x for x in ((facts.make_model if facts else ""), f"{width}x{height}") if x)
    # Check everything but the timings with the profile's own validation.
    check = dict(d, row_time_us=d.get("row_time_us", 10.0), exposure_us=d.get("exposure_us", 100.0))
    try:
        profile_from_dict(check, "the new profile")
    except ProfileError as e:
        raise CameraToolError(str(e)) from None
    order = ("name", "width", "height", "cx", "cy", "fy_over_fx", "distortion", "row_time_us",
             "exposure_us", "readout_axis", "gamma", "focal_px", "focal_px_prior")
    return {k: d[k] for k in order if k in d}, lines


def run_init(args) -> int:
    for opt in ("row_time_us", "exposure_us", "focal_px", "gamma"):
        v = getattr(args, opt)
        if v is not None and not (math.isfinite(v) and v > 0):
            _err(f"--{opt.replace('_', '-')} must be a positive number, got {v}")
            return EXIT_BAD_INPUT
    out = Path(args.out)
    if out.exists() and not args.force:
        _err(f"{out} exists; pass --force to overwrite it")
        return EXIT_BAD_INPUT
    try:
        d, lines = build_init_profile(image=args.from_image, opencv=args.from_opencv,
                                      row_time_us=args.row_time_us, exposure_us=args.exposure_us,
                                      readout_axis=args.readout_axis, focal_px=args.focal_px,
                                      gamma=args.gamma, name=args.name)
    except CameraToolError as e:
        _err(str(e))
        return EXIT_BAD_INPUT
    try:
        out.write_text(json.dumps(d, indent=2) + "\n")
    except OSError as e:
        _err(f"could not write {out}: {e}")
        return EXIT_WRITE
    for line in lines:
        print(line, file=sys.stderr if line.startswith("warning") else sys.stdout)
    print(f"wrote {out}")
    return EXIT_OK


# ================================================================ calibrate-rows

@dataclass
class PeriodEstimate:
    """Frame period of a row profile from its autocorrelation.

    ``period_lines``: lag (readout lines, fractional) of the frame repeat, nan if none;
    ``corr``: normalised correlation there; ``reason``: why there is none, else None.
    """

    period_lines: float
    corr: float
    reason: str | None = None
    overlap_chips: float = float("nan")


def _prepare(profile: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The profile's well-measured lines: drop the caps where the chord holds few pixels
    (their means are noisy), i.e. lines under a quarter of the widest chord."""
    y = np.asarray(profile, dtype=float)
    w = np.asarray(weights, dtype=float)
    good = np.flatnonzero(w >= 0.25 * w.max()) if w.size and w.max() > 0 else np.array([], int)
    if good.size == 0:
        return np.empty(0)
    return y[good[0]:good[-1] + 1]


def _corr_at(y: np.ndarray, spline, lag: float) -> float:
    """Pearson correlation of y(i) and y(i + lag) over the overlap (y(i + lag) from ``spline``)."""
    n = len(y)
    i = np.arange(0, int(np.floor(n - 1 - lag)) + 1)
    if len(i) < 3:
        return float("nan")
    a, b = y[i], spline(i + lag)
    a, b = a - a.mean(), b - b.mean()
    den = math.sqrt(float(a @ a) * float(b @ b))
    return float(a @ b) / den if den > 0 else float("nan")


def frame_period(profile, weights, lag_min: float, lag_max: float,
                 min_overlap_chips: float = 3.0) -> PeriodEstimate:
    """Frame period (lines) of a lamp's row profile, searched in [lag_min, lag_max] lines.

    The normalised autocorrelation (on a cubic-spline interpolation of the profile, in
    quarter-line steps) gives the local maxima; each one that could matter (past the first
    zero crossing, correlation > 0.5) is refined to 1e-4 line.
    A lag L is a frame hypothesis with chips of L / 30 lines; it counts only if the
    overlap, n - L lines, holds ``min_overlap_chips`` such chips.  Among the hypotheses in
    the range, those with PEAK_FRACTION of the strongest correlation are the frame and its
    multiples: the smallest is taken.  It is rejected when a lag below the range correlates
    as well: a pattern with a shorter period (an unprovisioned lamp's 1 0 1 0, or a row
    time outside the range).
    """
    from scipy.interpolate import CubicSpline
    from scipy.optimize import minimize_scalar

    y = _prepare(profile, weights)
    n = len(y)
    top = min(int(np.floor(lag_max)) + 1, n - 3)
    if n < MIN_OVERLAP_LINES or top < lag_min:
        return PeriodEstimate(float("nan"), float("nan"),
                              f"lamp spans {n} lines; a frame period in the search range needs "
                              f"more than {max(lag_min + 3, MIN_OVERLAP_LINES):.1f}")
    if np.ptp(y) <= 0:
        return PeriodEstimate(float("nan"), float("nan"), "no stripes (flat profile)")
    # Quarter-line steps: a sharp pattern (short exposure, chips of ~1 line) decorrelates
    # within half a line of misalignment, so integer lags could miss the frame repeat.
    lags = np.arange(1.0, top + 0.01, 0.25)
    spline = CubicSpline(np.arange(n), y)
    corr = np.array([_corr_at(y, spline, k) for k in lags])
    corr = np.nan_to_num(corr, nan=-1.0)
    zero = np.flatnonzero(corr < 0)
    if zero.size == 0:
        return PeriodEstimate(float("nan"), float("nan"), "no stripes (the profile never decorrelates)")
    is_max = np.zeros(len(lags), bool)
    is_max[1:-1] = (corr[1:-1] >= corr[:-2]) & (corr[1:-1] >= corr[2:])
    is_max[-1] = corr[-1] > corr[-2]
    peaks = []                                  # (lag, corr) refined
    for k in np.flatnonzero(is_max & (np.arange(len(lags)) > zero[0]) & (corr > 0.5)):
        lo, hi = lags[k] - 0.25, min(lags[k] + 0.25, n - 3.0)
        res = minimize_scalar(lambda L: -_corr_at(y, spline, L), bounds=(lo, hi),
                              method="bounded", options={"xatol": 1e-4})
        peaks.append((float(res.x), float(-res.fun)))
    enough = [(L, c) for L, c in peaks if lag_min <= L <= lag_max
              and (n - 1 - L) * protocol.FRAME_CHIPS / L >= min_overlap_chips]
    if not enough:
        return PeriodEstimate(float("nan"), float("nan"),
                              "no autocorrelation peak in the search range (the lamp may span "
                              "less than one frame period plus a few chips)")
    best = max(c for _, c in enough)
    if best < MIN_PEAK_CORR:
        return PeriodEstimate(float("nan"), best,
                              f"no periodic stripes (best correlation {best:.2f} < {MIN_PEAK_CORR})")
    L, c = min((L, c) for L, c in enough if c >= PEAK_FRACTION * best)
    # Interpolation loses more at some fractional lags than at others when chips are only
    # ~1 line long, so the frame can correlate less than its multiple: prefer a clear peak
    # at L / m (m = 2..4; frames match themselves at 15 or 10 chips by at most 0.6).
    for m in (4, 3, 2):
        sub = [(Ls, cs) for Ls, cs in enough
               if abs(Ls * m - L) <= max(1.0, 0.01 * L) and cs >= HARMONIC_FRACTION * c]
        if sub:
            L, c = max(sub, key=lambda p: p[1])
            break
    shorter = [(Ls, cs) for Ls, cs in peaks if Ls < lag_min and cs >= PEAK_FRACTION * c]
    if shorter:
        Ls = max(shorter, key=lambda p: p[1])[0]
        return PeriodEstimate(float("nan"), c,
                              f"the stripes repeat every {Ls:.1f} lines, below the search range "
                              f"(an unprovisioned lamp, or the row time is outside it)")
    return PeriodEstimate(L, c, None, (n - 1 - L) * protocol.FRAME_CHIPS / L)


@dataclass
class LampRowTime:
    """Row-time estimate of one lamp in one image.

    ``row_time_s``: nan when there is none (``reason`` says why).  ``method``: "decoded"
    (decoder's chip length, ID in ``lamp_id``) or "autocorrelation".  ``period_lines``:
    the frame period the estimate corresponds to.  ``centre_px``: the lamp in the image.
    ``readout_reversed``: for a decode, whether time ran toward decreasing line index
    (None without a decode: the autocorrelation does not tell the direction).
    """

    centre_px: tuple[float, float]
    n_lines: int
    row_time_s: float
    method: str | None
    period_lines: float
    lamp_id: int | None = None
    corr: float = float("nan")
    reason: str | None = None
    readout_reversed: bool | None = None


def lamp_row_time(rows, exposure_s: float | None, search_s: tuple[float, float],
                  centre_px=(float("nan"), float("nan")), readout_reversed: bool = False) -> LampRowTime:
    """Row time of one lamp from its ``ellipse.RowProfile`` (see the module docstring).

    ``search_s``: (lo, hi) row-time range in s.  ``exposure_s``: None skips the decoder.
    The decoder runs first with the autocorrelation period as a tight prior, then over the
    whole range, each time in the profile's readout direction (``readout_reversed``) first
    and then in the other one; its validity checks (a valid frame, a residual at the noise level) make a
    decode trustworthy even when the lamp covers barely one frame.  The autocorrelation
    alone is trusted only when the frame lag overlaps FALLBACK_OVERLAP_CHIPS chips with a
    strong correlation: a whole frame cannot match itself at another cyclic shift, but a
    few chips can match a shifted piece of Manchester code.
    """
    from ..signal.decoder import decode_rows

    lo, hi = search_s
    y, w = rows.profile, rows.weights
    n_lines = int(np.count_nonzero(w > 0))
    # lamp clock +-0.5 % on top of the row-time range
    per = frame_period(y, w, protocol.FRAME_S / hi * 0.995, protocol.FRAME_S / lo * 1.005)
    tried = []
    if exposure_s is not None:
        priors = [(0.5 * (lo + hi), (hi - lo) / (hi + lo))]
        if math.isfinite(per.period_lines):
            priors.insert(0, (protocol.FRAME_S / per.period_lines, DECODE_TOLERANCE))
        for prior, tol in priors:
            # The other direction finds a profile whose readout_reversed is wrong (pixels
            # turned when saved); a frame read backwards never decodes as a valid frame.
            for reverse in (readout_reversed, not readout_reversed):
                yy, ww = (y[::-1], w[::-1]) if reverse else (y, w)
                r = decode_rows(yy, prior, exposure_s, row_time_tolerance=tol, weights=ww)
                if r.ok:
                    return LampRowTime(centre_px, n_lines, r.row_time_s, "decoded",
                                       protocol.FRAME_CHIPS * r.chip_rows, r.lamp_id, per.corr,
                                       None, reverse)
                tried.append(r.reason)
    why = f"decode: {tried[0]}" if tried else None
    # A square wave repeats at every multiple of its period, so its autocorrelation would
    # pass for a frame repeat: a steady tone is named, not measured as frames.
    tone = tone_period(_prepare(y, w))
    if tone.ok and tone.corr >= MIN_TONE_CORR:
        return LampRowTime(centre_px, n_lines, float("nan"), None, float("nan"), None, per.corr,
                           f"tone: steady stripes every {tone.period_lines:.2f} lines, not lamp frames "
                           f"(another system's beacon, or an unprovisioned lamp: 10 kHz); "
                           f"`--tone-hz F` measures the row time from a known tone")
    if (math.isfinite(per.period_lines) and per.overlap_chips >= FALLBACK_OVERLAP_CHIPS
            and per.corr >= FALLBACK_MIN_CORR):
        return LampRowTime(centre_px, n_lines, protocol.FRAME_S / per.period_lines,
                           "autocorrelation", per.period_lines, None, per.corr, why)
    if math.isfinite(per.period_lines):
        reason = (f"stripe autocorrelation {per.corr:.2f} at {per.period_lines:.1f} lines is not "
                  f"conclusive without a decode (needs > {FALLBACK_MIN_CORR} over "
                  f"{1 + FALLBACK_OVERLAP_CHIPS / protocol.FRAME_CHIPS:.2f} frames; the lamp "
                  f"spans {per.overlap_chips / protocol.FRAME_CHIPS + 1:.2f})")
    else:
        reason = per.reason
    return LampRowTime(centre_px, n_lines, float("nan"), None, float("nan"), None, per.corr,
                       reason + (f"; {why}" if why else ""))


@dataclass
class ImageRowTimes:
    path: str
    lamps: list               # LampRowTime
    error: str | None = None
    hint: str | None = None   # e.g. the stripes seem to run along the other axis
    axis: str | None = None   # --tone-hz: the readout axis the stripes say
    tone: object = None       # --tone-hz: the readout.FrameTone


def _load_frame(path: str | Path, profile: CameraProfile):
    """(gray, None) for a photo of the profile's size, else (None, why)."""
    from ..image.detect import ImageLoadError, load_image
    try:
        gray = load_image(path)
    except ImageLoadError as e:
        return None, str(e)
    if gray.shape != (profile.height, profile.width):
        h, w = gray.shape
        hint = (" (its transpose: vlp reads the stored raster, ignoring the EXIF orientation; "
                "make the profile with `vlp camera init --from-image`)"
                if (w, h) == (profile.height, profile.width) else "")
        return None, f"{path}: image is {w}x{h} px but the profile is {profile.width}x{profile.height}{hint}"
    return gray, None


def image_row_times(path: str | Path, profile: CameraProfile, exposure_s: float | None,
                    search_s: tuple[float, float], gamma: float | None = None) -> ImageRowTimes:
    """Row-time estimates of every lamp in one photo, in its stored raster (errors become
    ``error``).  ``gamma``: the JPEG's display gamma (default: the profile's)."""
    from ..image.measure import measure_lamps

    gray, error = _load_frame(path, profile)
    if error:
        return ImageRowTimes(str(path), [], error)
    if profile.readout_axis == READOUT_AUTO:
        from ..readout import lamps_readout_axis
        # unknown (no striped lamp): rows, and the hint below says if columns would do
        profile = profile.with_readout_axis(lamps_readout_axis(gray, profile.row_time_s).axis or "rows")
    out = []
    for m in measure_lamps(gray, profile, gamma=gamma):
        c = tuple(float(x) for x in m.blob.centre_px)
        if m.rows is None:
            out.append(LampRowTime(c, 0, float("nan"), None, float("nan"), reason=m.error))
            continue
        out.append(lamp_row_time(m.rows, exposure_s, search_s, c, profile.readout_reversed))
    result = ImageRowTimes(str(path), out)
    if not any(math.isfinite(x.row_time_s) for x in out):
        other = "columns" if profile.readout_axis == "rows" else "rows"
        alt = dataclasses.replace(profile, readout_axis=other)
        if any(math.isfinite(lamp_row_time(m.rows, exposure_s, search_s).row_time_s)
               for m in measure_lamps(gray, alt, gamma=gamma) if m.rows is not None):
            result.hint = (f"the stripes run along {other}: is the readout axis '{other}'? "
                           f"(fix readout_axis in the profile)")
    return result


@dataclass
class RowTimeSummary:
    """Combined estimate: ``row_time_s`` (median), ``sigma_s`` (one sigma, total),
    ``spread_sigma_s`` (from the estimates' scatter or the method floor), ``clock_sigma_s``
    (lamp clock tolerance), ``n`` estimates, ``n_lamps`` distinct lamps (decoded IDs count
    once), ``lo_s``/``hi_s`` the extreme estimates used, ``outliers`` the estimates left out."""

    row_time_s: float
    sigma_s: float
    spread_sigma_s: float
    clock_sigma_s: float
    n: int
    n_lamps: int
    lo_s: float
    hi_s: float
    outliers: list = dataclasses.field(default_factory=list)


class DisagreementError(ValueError):
    """The row-time estimates disagree: no value can be trusted."""


def combine(estimates: list[LampRowTime], clock_tolerance: float = 0.005) -> RowTimeSummary | None:
    """Median of the per-lamp row times with a one-sigma uncertainty, or None if none.

    With 3 or more estimates, those more than OUTLIER_FRACTION from the median are left out;
    when that leaves fewer than half of them, the estimates disagree: DisagreementError.
    Scatter: 1.4826 MAD (sample standard deviation below 4 estimates) x 1.2533 (median's
    efficiency) / sqrt(n), at least the methods' measured accuracy / sqrt(n).  Each lamp's
    clock is off by up to ``clock_tolerance`` (uniform: sigma = tol / sqrt(3)), which the
    row time inherits (the protocol fixes chips in lamp-clock time); that averages over
    distinct lamps only.
    """
    good = [e for e in estimates if math.isfinite(e.row_time_s)]
    if not good:
        return None
    outliers = []
    if len(good) >= 3:
        # True estimates agree to a few 0.1 % (lamp clocks); a wrong one is off by a chip
        # or more (> 3 %), so a 2 % cut keeps the first and drops the second.
        m0 = float(np.median([e.row_time_s for e in good]))
        outliers = [e for e in good if abs(e.row_time_s / m0 - 1) > OUTLIER_FRACTION]
        kept = [e for e in good if abs(e.row_time_s / m0 - 1) <= OUTLIER_FRACTION]
        if 2 * len(kept) < len(good):
            values = sorted(e.row_time_s * 1e6 for e in good)
            raise DisagreementError(f"the {len(good)} estimates disagree: only {len(kept)} lie within "
                                    f"{OUTLIER_FRACTION:.0%} of their median {m0 * 1e6:.4f} us (range "
                                    f"{values[0]:.4f}..{values[-1]:.4f} us); no row time is trusted")
        good = kept
    r = np.array([e.row_time_s for e in good])
    n = len(r)
    med = float(np.median(r))
    floor = float(np.mean([METHOD_SIGMA[e.method] for e in good])) * med / math.sqrt(n)
    if n >= 4:
        s = 1.4826 * float(np.median(np.abs(r - med)))
    elif n >= 2:
        s = float(np.std(r, ddof=1))
    else:
        s = 0.0
    spread = max(1.2533 * s / math.sqrt(n), floor)
    ids = {e.lamp_id for e in good if e.lamp_id is not None}
    n_lamps = len(ids) + sum(1 for e in good if e.lamp_id is None)
    clock = clock_tolerance / math.sqrt(3) * med / math.sqrt(n_lamps)
    return RowTimeSummary(med, math.hypot(spread, clock), spread, clock, n, n_lamps,
                          float(r.min()), float(r.max()), outliers)


def image_tone_row_times(path: str | Path, profile: CameraProfile, tone_hz: float,
                         search_s: tuple[float, float]) -> ImageRowTimes:
    """Row-time estimates from a steady tone of ``tone_hz`` in one photo: one per striped band
    of the frame (receiver.readout), in whichever readout axis the stripes say.  Bands whose row
    time falls outside ``search_s`` are reported without one."""
    from ..readout import frame_tone

    gray, error = _load_frame(path, profile)
    if error:
        return ImageRowTimes(str(path), [], error)
    tone = frame_tone(gray)
    result = ImageRowTimes(str(path), [], axis=tone.axis, tone=tone)
    lo, hi = search_s
    for b in tone.bands:
        rt = 1.0 / (tone_hz * b.tone.period_lines)
        mid = 0.5 * (b.lo + b.hi)
        centre = (mid, float("nan")) if tone.axis == "rows" else (float("nan"), mid)
        if lo <= rt <= hi:
            result.lamps.append(LampRowTime(centre, gray.shape[0 if tone.axis == "rows" else 1], rt, "tone",
                                            b.tone.period_lines, f"tone {tone_hz:g} Hz", b.tone.corr))
        else:
            result.lamps.append(LampRowTime(centre, 0, float("nan"), None, b.tone.period_lines,
                                            reason=f"stripe period {b.tone.period_lines:.2f} lines at "
                                                   f"{tone_hz:g} Hz means {rt * 1e6:.3f} us, outside the "
                                                   f"search range {lo * 1e6:.2f}..{hi * 1e6:.2f} us"))
    return result


def _load_profile_dict(path: Path) -> tuple[dict, CameraProfile]:
    """The profile file as a dict (kept for --write) and a CameraProfile to measure with.

    Missing row_time_us / exposure_us are allowed here (an ``init`` profile): placeholders
    fill them for validation and are never used.
    """
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise CameraToolError(f"{path}: camera profile file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CameraToolError(f"{path}: not valid JSON ({e})") from None
    except RecursionError:
        raise CameraToolError(f"{path}: JSON nested too deeply to be a camera profile") from None
    except OSError as e:
        raise CameraToolError(f"{path}: cannot read the camera profile ({e.strerror or e})") from None
    if not isinstance(d, dict):
        raise CameraToolError(f"{path}: a camera profile must be a JSON object")
    for key in ("row_time_us", "exposure_us"):
        if key in d and d[key] is None:       # "unknown" written as null: same as absent
            del d[key]
    check = dict(d)
    check.setdefault("row_time_us", 10.0)
    check.setdefault("exposure_us", 100.0)
    try:
        p = profile_from_dict(check, str(path))
    except ProfileError as e:
        raise CameraToolError(str(e)) from None
    # Distortion moves lamps but not readout times, and row_profile works in raw image
    # lines, so the measurement runs without it (and needs no focal length).
    return d, dataclasses.replace(p, distortion=None)


def search_range(d: dict, search_us, tolerance: float = DEFAULT_TOLERANCE) -> tuple[float, float]:
    """Row-time search range (s): ``--search-us``, else the profile's +-tolerance, else 5..40 us."""
    if search_us is not None:
        lo, hi = search_us
        if not (0 < lo < hi and math.isfinite(hi)):
            raise CameraToolError(f"--search-us wants 0 < LO < HI, got {lo} {hi}")
        return lo * 1e-6, hi * 1e-6
    if "row_time_us" in d:
        rt = d["row_time_us"] * 1e-6
        return rt * (1 - tolerance), rt * (1 + tolerance)
    return WIDE_ROW_TIME_S


def _backwards(axis: str) -> str:
    """How a readout toward decreasing line index reads in the image."""
    return f"time runs toward -{'v' if axis == 'rows' else 'u'}"


def _band(e: LampRowTime) -> str:
    """A --tone-hz band: its centre across the readout axis (the other coordinate is nan)."""
    u, v = e.centre_px
    return f"band at u = {u:.0f} px" if math.isfinite(u) else f"band at v = {v:.0f} px"


def _describe(e: LampRowTime, axis: str) -> str:
    where = f"lamp at ({e.centre_px[0]:.0f}, {e.centre_px[1]:.0f}) px"
    if not math.isfinite(e.row_time_s) and np.isnan(e.centre_px).any():
        return f"  {_band(e)}: no estimate ({e.reason})"
    if not math.isfinite(e.row_time_s):
        return f"  {where}: no estimate ({e.reason})"
    if e.method == "tone":
        return f"  {_band(e)}: row time {e.row_time_s * 1e6:.4f} us (stripe period {e.period_lines:.3f} lines)"
    if e.method == "decoded":
        how = (f"decoded ID {e.lamp_id}, frame = {e.period_lines:.2f} lines"
               + (f", read backwards ({_backwards(axis)})" if e.readout_reversed else ""))
    else:
        how = (f"stripe autocorrelation {e.corr:.2f}, frame = {e.period_lines:.2f} lines"
               + (f"; {e.reason}" if e.reason else ""))
    return f"  {where}, {e.n_lines} lines: row time {e.row_time_s * 1e6:.4f} us ({how})"


def _setting_found(found: set, current, who: str, key: str):
    """The value every photo agrees on for a profile setting when it is not the profile's
    (``--write`` then corrects it), else None; says which."""
    if len(found) > 1:
        print(f"warning: the {who} disagree on {key}; it is left as it is", file=sys.stderr)
    elif found and found != {current}:
        value = next(iter(found))
        print(f"the {who} say {key} = {json.dumps(value)} (the profile has {json.dumps(current)}; "
              f"--write corrects it)")
        return value
    return None


def run_calibrate_rows(args) -> int:
    path = Path(args.camera)
    tone_hz = getattr(args, "tone_hz", None)
    try:
        if tone_hz is not None and not (math.isfinite(tone_hz) and tone_hz > 0):
            raise CameraToolError(f"--tone-hz must be a positive frequency, got {tone_hz}")
        d, profile = _load_profile_dict(path)
        if tone_hz is not None and args.search_us is None and "row_time_us" not in d:
            search = TONE_ROW_TIME_S           # a tone's period is unambiguous
        else:
            search = search_range(d, args.search_us)
        if args.gamma is not None and not (math.isfinite(args.gamma) and args.gamma > 0):
            raise CameraToolError(f"--gamma must be positive, got {args.gamma}")
        if not 0 <= args.clock_tolerance < 0.1:
            raise CameraToolError(f"--clock-tolerance is a fraction 0..0.1, got {args.clock_tolerance}")
    except CameraToolError as e:
        _err(str(e))
        return EXIT_BAD_INPUT
    exposure_s = d["exposure_us"] * 1e-6 if "exposure_us" in d else None
    prior = f"{d['row_time_us']} us in the profile" if "row_time_us" in d else "none in the profile"
    gamma = profile.gamma if args.gamma is None else args.gamma
    direction = f", reversed ({_backwards(profile.readout_axis)})" if profile.readout_reversed else ""
    print(f"searching row times {search[0] * 1e6:.2f}..{search[1] * 1e6:.2f} us (prior: {prior}), "
          f"readout axis {profile.readout_axis}{direction}, gamma {gamma:g} "
          f"({'--gamma' if args.gamma is not None else 'profile'})")
    if exposure_s is None and tone_hz is None:
        print("warning: the profile has no exposure_us: IDs are not decoded, only the stripe "
              "autocorrelation is used", file=sys.stderr)
    estimates, bad_input, axes = [], False, set()
    for img in args.images:
        if tone_hz is not None:
            res = image_tone_row_times(img, profile, tone_hz, search)
        else:
            res = image_row_times(img, profile, exposure_s, search, gamma)
        if res.error:
            _err(res.error)
            bad_input = True
            continue
        got = [e for e in res.lamps if math.isfinite(e.row_time_s)]
        if tone_hz is not None:
            if res.axis is None:
                print(f"{img}: no tone ({res.tone.reason})")
            else:
                axes.add(res.axis)
                print(f"{img}: stripes along {res.axis} (readout axis {res.axis}), period "
                      f"{res.tone.period_lines:.3f} lines in {len(res.lamps)} band(s), "
                      f"{len(got)} with a row time")
        else:
            print(f"{img}: {len(res.lamps)} lamp(s), {len(got)} with a row time")
        for e in res.lamps:
            print(_describe(e, profile.readout_axis))
        if res.hint:
            print(f"  hint: {res.hint}")
        estimates += got
    try:
        summary = combine(estimates, args.clock_tolerance)
    except DisagreementError as e:
        _err(str(e))
        return EXIT_NO_MEASUREMENT
    if summary is None:
        if tone_hz is not None:
            advice = (f" (the light must stripe {MIN_TONE_CYCLES:g} or more periods of the tone "
                      f"across the photo; check --tone-hz and --search-us)")
        else:
            advice = (" (photograph a blinking lamp so it covers > 1.5 ms / row time lines; check "
                      "the readout axis and --search-us)")
        _err(("no tone gave a row time" if tone_hz is not None else "no lamp gave a row time")
             + ("" if bad_input else advice))
        return EXIT_BAD_INPUT if bad_input else EXIT_NO_MEASUREMENT
    us = 1e6
    print(f"row_time_us = {summary.row_time_s * us:.4f} +- {summary.sigma_s * us:.4f} "
          f"(1 sigma; median of {summary.n} estimate(s) from {summary.n_lamps} lamp(s), "
          f"range {summary.lo_s * us:.4f}..{summary.hi_s * us:.4f}; scatter +-{summary.spread_sigma_s * us:.4f}, "
          f"lamp clocks +-{args.clock_tolerance:.1%} -> +-{summary.clock_sigma_s * us:.4f})")
    for e in summary.outliers:
        print(f"warning: left out an outlier, {e.row_time_s * us:.4f} us (lamp at "
              f"({e.centre_px[0]:.0f}, {e.centre_px[1]:.0f}) px, {e.method})", file=sys.stderr)
    if summary.hi_s - summary.lo_s > 0.01 * summary.row_time_s:
        print(f"warning: the estimates disagree by more than 1 % "
              f"({summary.lo_s * us:.4f}..{summary.hi_s * us:.4f} us): are all images from the "
              f"same camera mode?", file=sys.stderr)
    if "row_time_us" in d:
        print(f"profile had {d['row_time_us']} us ({summary.row_time_s * us / d['row_time_us'] - 1:+.2%})")
    # Decodes tell the readout direction (a frame read backwards is never valid).
    reversed_found = _setting_found({e.readout_reversed for e in estimates if e.method == "decoded"},
                                    profile.readout_reversed, "decoded lamps", "readout_reversed")
    # An auto profile stays auto: each frame's stripes decide.
    axis_found = (None if profile.readout_axis == READOUT_AUTO
                  else _setting_found(axes, profile.readout_axis, "stripes", "readout_axis"))
    if args.write and bad_input:
        _err(f"{path} not written: some images could not be measured (see above)")
    elif args.write:
        d["row_time_us"] = round(summary.row_time_s * us, 4)
        if reversed_found is not None:
            d["readout_reversed"] = reversed_found
        if axis_found is not None:
            d["readout_axis"] = axis_found
        try:
            path.write_text(json.dumps(d, indent=2) + "\n")
        except OSError as e:
            _err(f"could not write {path}: {e}")
            return EXIT_WRITE
        print(f"wrote row_time_us = {d['row_time_us']}"
              + ("" if reversed_found is None else f", readout_reversed = {json.dumps(reversed_found)}")
              + ("" if axis_found is None else f", readout_axis = {axis_found}")
              + f" into {path}")
    return EXIT_BAD_INPUT if bad_input else EXIT_OK
