"""`vlp camera init` (EXIF, OpenCV calibration) and `vlp camera calibrate-rows`.

The JPEGs are real files: OpenCV encodes the pixels and :func:`exif_app1` below writes an
EXIF APP1 segment in the standard layout (TIFF header, IFD0 with an Exif sub-IFD pointer,
values longer than 4 bytes in a data area after the directories), independently of the
parser in receiver/camera/exif.py.
"""
from __future__ import annotations

import json
import math
import re
import struct
from fractions import Fraction

import cv2
import numpy as np
import pytest

from receiver.cli import camera as cmd_camera
from receiver.signal import protocol
from receiver.camera.profile import CameraProfile, load_profile, profile_from_dict
from receiver.cli import main as cli_main
from receiver.image.detect import load_image
from receiver.camera.exif import parse_jpeg, read_jpeg_info
from receiver.simulate import RenderOptions, simulate_to_files

# ---------------------------------------------------------------- EXIF writer (test helper)

ASCII, SHORT, LONG, RATIONAL = 2, 3, 4, 5
TAG = {"Make": 0x010F, "Model": 0x0110, "Orientation": 0x0112, "ExposureTime": 0x829A,
       "FNumber": 0x829D, "ISOSpeedRatings": 0x8827, "FocalLength": 0x920A,
       "PixelXDimension": 0xA002, "PixelYDimension": 0xA003,
       "FocalPlaneXResolution": 0xA20E, "FocalPlaneYResolution": 0xA20F,
       "FocalPlaneResolutionUnit": 0xA210, "FocalLengthIn35mmFilm": 0xA405}
TYPE = {"Make": ASCII, "Model": ASCII, "Orientation": SHORT, "ExposureTime": RATIONAL,
        "FNumber": RATIONAL, "ISOSpeedRatings": SHORT, "FocalLength": RATIONAL,
        "PixelXDimension": LONG, "PixelYDimension": LONG, "FocalPlaneXResolution": RATIONAL,
        "FocalPlaneYResolution": RATIONAL, "FocalPlaneResolutionUnit": SHORT,
        "FocalLengthIn35mmFilm": SHORT}
IFD0_TAGS = ("Make", "Model", "Orientation")


def exif_app1(tags: dict, byte_order: str = "MM") -> bytes:
    """An APP1 segment (FF E1, length, "Exif\\0\\0", TIFF) holding ``tags`` (name -> value)."""
    bo = ">" if byte_order == "MM" else "<"
    ifd0 = sorted((TAG[k], TYPE[k], v) for k, v in tags.items() if k in IFD0_TAGS)
    ifd0 = sorted(ifd0 + [(0x8769, LONG, None)])            # Exif sub-IFD pointer
    sub = sorted((TAG[k], TYPE[k], v) for k, v in tags.items() if k not in IFD0_TAGS)
    size = lambda entries: 2 + 12 * len(entries) + 4        # count, entries, next-IFD offset
    off0 = 8
    off_sub = off0 + size(ifd0)
    data_off = off_sub + size(sub)
    data = bytearray()

    def directory(entries):
        out = struct.pack(bo + "H", len(entries))
        for tag, typ, value in entries:
            if tag == 0x8769:
                raw, count = struct.pack(bo + "I", off_sub), 1
            elif typ == ASCII:
                raw = value.encode("ascii") + b"\x00"
                count = len(raw)
            elif typ == SHORT:
                raw, count = struct.pack(bo + "H", value), 1
            elif typ == LONG:
                raw, count = struct.pack(bo + "I", value), 1
            else:
                f = Fraction(value).limit_denominator(1_000_000)
                raw, count = struct.pack(bo + "II", f.numerator, f.denominator), 1
            if len(raw) <= 4:
                field = raw.ljust(4, b"\x00")
            else:
                field = struct.pack(bo + "I", data_off + len(data))
                data.extend(raw + b"\x00" * (len(raw) % 2))     # word-aligned values
            out += struct.pack(bo + "HHI", tag, typ, count) + field
        return out + struct.pack(bo + "I", 0)

    body = directory(ifd0) + directory(sub)
    tiff = byte_order.encode() + struct.pack(bo + "HI", 42, off0) + body + bytes(data)
    payload = b"Exif\x00\x00" + tiff
    return b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload


def write_jpeg(path, image: np.ndarray, tags: dict | None = None, byte_order: str = "MM"):
    """``image`` as a JPEG, with an EXIF APP1 right after SOI (where cameras put it)."""
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    data = buf.tobytes()
    if tags is not None:
        data = data[:2] + exif_app1(tags, byte_order) + data[2:]
    path.write_bytes(data)
    return path


PHONE = {"Make": "Acme", "Model": "Phone 7", "ExposureTime": Fraction(1, 12000),
         "FNumber": 1.8, "ISOSpeedRatings": 50, "FocalLengthIn35mmFilm": 26}


def gray(w=400, h=300):
    img = np.full((h, w), 40, np.uint8)
    cv2.circle(img, (w // 2, h // 2), 40, 220, -1)
    return img


def run_cli(capsys, *argv):
    rc = cli_main(["camera", *map(str, argv)])
    out, err = capsys.readouterr()
    return rc, out, err


# ---------------------------------------------------------------- init --from-image

@pytest.mark.parametrize("byte_order", ["MM", "II"])
def test_init_from_image_uses_size_35mm_focal_and_exposure(tmp_path, capsys, byte_order):
    img = write_jpeg(tmp_path / "a.jpg", gray(400, 300), PHONE, byte_order)
    rc, out, err = run_cli(capsys, "init", tmp_path / "p.json", "--from-image", img)
    assert rc == 0, err
    d = json.loads((tmp_path / "p.json").read_text())
    assert (d["width"], d["height"]) == (400, 300)
    assert (d["cx"], d["cy"]) == (199.5, 149.5)
    f = 26 * math.hypot(400, 300) / math.hypot(36, 24)          # 300.46 px
    assert d["focal_px_prior"]["mean"] == pytest.approx(f, abs=0.01)
    assert d["focal_px_prior"]["sigma"] == pytest.approx(0.05 * f, abs=0.01)
    assert d["exposure_us"] == pytest.approx(83.333, abs=1e-3)
    assert "row_time_us" not in d and d["readout_axis"] == "rows"
    assert d["name"] == "Acme Phone 7 400x300"
    assert "FocalLengthIn35mmFilm" in out and "ExposureTime" in out
    # With a row time it is a complete profile for the rest of the receiver.
    p = profile_from_dict(dict(d, row_time_us=11.0))
    assert p.best_focal_px() == pytest.approx(f, abs=0.01) and p.exposure_s == pytest.approx(83.333e-6)


def test_init_prefers_focal_plane_resolution_and_reports_both(tmp_path, capsys):
    # 4.25 mm lens, 1.4 um pixels (714.29 px/mm), on a 4000-px-wide sensor image that was
    # downscaled to 400 px before we got it: the recorded PixelXDimension says 4000.
    tags = dict(PHONE, FocalLength=4.25, FocalPlaneXResolution=1 / 0.0014,
                FocalPlaneYResolution=1 / 0.0014, FocalPlaneResolutionUnit=4,
                PixelXDimension=4000, PixelYDimension=3000)
    img = write_jpeg(tmp_path / "a.jpg", gray(400, 300), tags)
    rc, out, _ = run_cli(capsys, "init", tmp_path / "p.json", "--from-image", img)
    assert rc == 0
    d = json.loads((tmp_path / "p.json").read_text())
    f = 4.25 / 0.0014 * 400 / 4000                                # 303.57 px
    assert d["focal_px_prior"]["mean"] == pytest.approx(f, abs=0.01)
    assert d["focal_px_prior"]["sigma"] == pytest.approx(0.03 * f, abs=0.01)
    assert "from EXIF FocalLength+FocalPlaneXResolution" in out
    f35 = 26 * 500 / math.hypot(36, 24)                          # the other source, shown
    assert f"FocalLengthIn35mmFilm gives {f35:.1f} px" in out


def test_init_focal_plane_inch_unit(tmp_path, capsys):
    tags = {"FocalLength": 5.0, "FocalPlaneXResolution": 25.4 * 500, "FocalPlaneResolutionUnit": 2}
    img = write_jpeg(tmp_path / "a.jpg", gray(), tags)
    assert run_cli(capsys, "init", tmp_path / "p.json", "--from-image", img)[0] == 0
    assert json.loads((tmp_path / "p.json").read_text())["focal_px_prior"]["mean"] == pytest.approx(2500.0)


@pytest.mark.parametrize("orientation", [3, 6, 8])
def test_init_on_a_tagged_photo_profiles_the_stored_raster(tmp_path, capsys, orientation):
    # Non-square focal-plane resolutions tell which axis the focal prior is measured along.
    tags = dict(PHONE, Orientation=orientation, FocalLength=4.0, FocalPlaneXResolution=1000.0,
                FocalPlaneYResolution=800.0, FocalPlaneResolutionUnit=4)
    img = write_jpeg(tmp_path / "a.jpg", gray(400, 300), tags)
    rotated = cv2.imdecode(np.frombuffer(img.read_bytes(), np.uint8), cv2.IMREAD_GRAYSCALE)
    assert rotated.shape == ((400, 300) if orientation >= 5 else (300, 400))   # the tag is live
    assert load_image(img).shape == (300, 400)                                  # the receiver ignores it
    rc, out, err = run_cli(capsys, "init", tmp_path / "p.json", "--from-image", img)
    assert rc == 0, err
    d = json.loads((tmp_path / "p.json").read_text())
    assert (d["width"], d["height"], d["cx"], d["cy"]) == (400, 300, 199.5, 149.5)
    assert d["readout_axis"] == "rows" and "readout_reversed" not in d
    assert d["focal_px_prior"]["mean"] == pytest.approx(4.0 * 1000.0)          # stored u: X resolution
    assert d["name"] == "Acme Phone 7 400x300"
    assert f"EXIF orientation {orientation} (how the phone was held) is ignored" in out


def test_init_options_override(tmp_path, capsys):
    img = write_jpeg(tmp_path / "a.jpg", gray(), dict(PHONE, Orientation=6))
    rc, _, err = run_cli(capsys, "init", tmp_path / "p.json", "--from-image", img,
                         "--readout-axis", "columns", "--row-time-us", 12.5, "--exposure-us", 100,
                         "--focal-px", 310, "--gamma", 2.2, "--name", "bench")
    assert rc == 0, err
    p = load_profile(tmp_path / "p.json")               # complete: loads as is
    assert (p.readout_axis, p.row_time_s, p.exposure_s, p.focal_px, p.gamma, p.name) == \
        ("columns", pytest.approx(12.5e-6), pytest.approx(100e-6), 310.0, 2.2, "bench")


def test_init_without_exif_uses_the_size_only(tmp_path, capsys):
    img = write_jpeg(tmp_path / "a.jpg", gray(320, 240))
    rc, out, err = run_cli(capsys, "init", tmp_path / "p.json", "--from-image", img)
    assert rc == 0
    d = json.loads((tmp_path / "p.json").read_text())
    assert (d["width"], d["height"], d["cx"], d["cy"]) == (320, 240, 159.5, 119.5)
    assert "focal_px_prior" not in d and "exposure_us" not in d and "row_time_us" not in d
    assert "no EXIF data" in err and "no exposure time" in err


def test_init_with_broken_exif_warns_and_keeps_the_size(tmp_path, capsys):
    img = write_jpeg(tmp_path / "a.jpg", gray(320, 240), PHONE)
    data = bytearray(img.read_bytes())
    tiff = data.index(b"Exif\x00\x00") + 6
    data[tiff + 2:tiff + 4] = b"\x00\x2b"               # TIFF magic 43 instead of 42
    img.write_bytes(bytes(data))
    assert parse_jpeg(bytes(data)).exif_error == "EXIF TIFF header has magic 43, expected 42"
    rc, _, err = run_cli(capsys, "init", tmp_path / "p.json", "--from-image", img)
    assert rc == 0 and "EXIF ignored (EXIF TIFF header has magic 43" in err
    assert json.loads((tmp_path / "p.json").read_text())["width"] == 320


@pytest.mark.parametrize("content, message", [
    (b"", "the file is empty"),
    (b"GIF89a" + bytes(100), "not a JPEG file"),
    (b"\x00\x00\x00\x18ftypheic" + bytes(40), "HEIF/HEIC or MP4), not a JPEG"),
    ("cut", "corrupt JPEG header"),           # a segment length running past the end
    ("no_sof", "no frame header"),
])
def test_init_rejects_bad_images(tmp_path, capsys, content, message):
    path = tmp_path / "bad.jpg"
    good = write_jpeg(tmp_path / "good.jpg", gray(), PHONE).read_bytes()
    if content == "cut":
        content = good[:40]                   # inside the EXIF APP1 segment
    elif content == "no_sof":
        sof = good.index(b"\xff\xc0")
        content = good[:sof]
    path.write_bytes(content)
    rc, _, err = run_cli(capsys, "init", tmp_path / "p.json", "--from-image", path)
    assert rc == cmd_camera.EXIT_BAD_INPUT and message in err
    assert not (tmp_path / "p.json").exists()


def test_init_usage_errors(tmp_path, capsys):
    img = write_jpeg(tmp_path / "a.jpg", gray(), PHONE)
    rc, _, err = run_cli(capsys, "init", tmp_path / "p.json", "--from-image", tmp_path / "none.jpg")
    assert rc == 3 and "no such image file" in err
    rc, _, err = run_cli(capsys, "init", tmp_path / "p.json")
    assert rc == 3 and "needs --from-image and/or --from-opencv" in err
    rc, _, err = run_cli(capsys, "init", tmp_path / "p.json", "--from-image", img, "--row-time-us", -3)
    assert rc == 3 and "--row-time-us must be a positive number" in err
    rc, _, err = run_cli(capsys, "init", tmp_path / "p.json", "--from-image", img, "--gamma", 0)
    assert rc == 3 and "--gamma must be a positive number" in err
    assert not (tmp_path / "p.json").exists()
    (tmp_path / "p.json").write_text("{}")
    rc, _, err = run_cli(capsys, "init", tmp_path / "p.json", "--from-image", img)
    assert rc == 3 and "exists; pass --force" in err
    assert run_cli(capsys, "init", tmp_path / "p.json", "--from-image", img, "--force")[0] == 0


# ---------------------------------------------------------------- init --from-opencv

K = np.array([[3012.5, 0.0, 2019.25], [0.0, 3016.0, 1507.75], [0.0, 0.0, 1.0]])
DIST = np.array([[0.11], [-0.23], [0.001], [-0.0005], [0.08]])


def write_opencv(path, K=K, dist=DIST, size=(4032, 3024)):
    """Calibration output the way OpenCV's calibration sample writes it (cv2.FileStorage)."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("calibration_time", "Mon Dec 14 02:00:00 2026")
    if size is not None:
        fs.write("image_width", size[0])
        fs.write("image_height", size[1])
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", dist)
    fs.write("avg_reprojection_error", 0.31)
    fs.release()
    return path


@pytest.mark.parametrize("suffix", [".yml", ".xml"])
def test_init_from_opencv_filestorage(tmp_path, capsys, suffix):
    calib = write_opencv(tmp_path / f"calib{suffix}")
    rc, out, err = run_cli(capsys, "init", tmp_path / "p.json", "--from-opencv", calib,
                           "--row-time-us", 11, "--exposure-us", 83)
    assert rc == 0, err
    p = load_profile(tmp_path / "p.json")
    assert (p.width, p.height) == (4032, 3024)
    assert (p.cx, p.cy) == (2019.25, 1507.75)           # same pixel convention: unchanged
    assert p.focal_px == 3012.5 and p.fy_over_fx == pytest.approx(3016.0 / 3012.5)
    assert p.distortion == pytest.approx(tuple(DIST.ravel()))
    np.testing.assert_allclose(p.K(), K)


def test_init_from_plain_json_and_four_coefficients(tmp_path, capsys):
    calib = tmp_path / "calib.json"
    calib.write_text(json.dumps({"camera_matrix": K.tolist(), "distortion_coefficients":
                                 [0.1, -0.2, 0.0, 0.001], "image_width": 4032, "image_height": 3024}))
    assert run_cli(capsys, "init", tmp_path / "p.json", "--from-opencv", calib)[0] == 0
    d = json.loads((tmp_path / "p.json").read_text())
    assert d["distortion"] == [0.1, -0.2, 0.0, 0.001, 0.0] and d["focal_px"] == 3012.5


def test_init_from_opencv_plus_image_takes_exposure_from_exif(tmp_path, capsys):
    calib = write_opencv(tmp_path / "calib.yml", K=np.array([[310.0, 0, 201], [0, 310.0, 148], [0, 0, 1]]),
                         size=None)
    img = write_jpeg(tmp_path / "a.jpg", gray(400, 300), PHONE)
    rc, _, err = run_cli(capsys, "init", tmp_path / "p.json", "--from-opencv", calib, "--from-image", img)
    assert rc == 0, err
    d = json.loads((tmp_path / "p.json").read_text())
    assert (d["width"], d["cx"], d["focal_px"]) == (400, 201.0, 310.0)
    assert d["exposure_us"] == pytest.approx(83.333, abs=1e-3) and "focal_px_prior" in d


@pytest.mark.parametrize("case, message", [
    ("rational", "rational/thin-prism/tilted"),
    ("size", "calibrated at 4032x3024 px but"),
    ("nosize", "no image_width/image_height"),
    ("garbage", "not a readable OpenCV FileStorage"),
    ("skew", "skew"),
    ("transposed", "the transpose of the stored 4032x3024 px raster"),
])
def test_init_from_opencv_errors(tmp_path, capsys, case, message):
    path = tmp_path / "calib.yml"
    extra = []
    if case == "rational":
        write_opencv(path, dist=np.array([0.1, -0.2, 0, 0, 0.05, 0.01, 0, 0]))
    elif case == "size":
        write_opencv(path)
        extra = ["--from-image", write_jpeg(tmp_path / "a.jpg", gray(400, 300), PHONE)]
    elif case == "nosize":
        write_opencv(path, size=None)
    elif case == "transposed":
        # calibrated on portrait photos decoded with the orientation applied
        write_opencv(path, size=(3024, 4032))
        extra = ["--from-image", write_jpeg(tmp_path / "a.jpg", gray(4032, 3024), dict(PHONE, Orientation=6))]
    elif case == "garbage":
        path.write_text("%YAML:1.0\ncamera_matrix: [1, 2\n")
    else:
        k = K.copy()
        k[0, 1] = 2.0
        write_opencv(path, K=k)
    rc, _, err = run_cli(capsys, "init", tmp_path / "p.json", "--from-opencv", path, *extra)
    assert rc == cmd_camera.EXIT_BAD_INPUT and message in err, err


# ---------------------------------------------------------------- calibrate-rows

W, H, FOCAL = 1600, 1200, 1500.0
LAMPS = [(17, (0.0, 0.0, 1.0)), (42, (0.35, 0.0, 1.0)), (99, (-0.35, 0.1, 1.0))]   # ~260 px wide


def sim_frame(path, row_time_us, readout_axis="rows", seed=0, lamps=LAMPS, options=None):
    """A simulated photo; returns the profile it was rendered with."""
    p = CameraProfile(width=W, height=H, cx=(W - 1) / 2, cy=(H - 1) / 2,
                      row_time_s=row_time_us * 1e-6, exposure_s=83e-6, readout_axis=readout_axis)
    simulate_to_files(path, lamps, p, FOCAL, (0.0, 0.0, 0.0), seed=seed, options=options)
    return p


def init_profile(path, readout_axis="rows", **fields):
    """An `init`-style profile file: no row time unless given."""
    d = {"name": "sim", "width": W, "height": H, "cx": (W - 1) / 2, "cy": (H - 1) / 2,
         "fy_over_fx": 1.0, "exposure_us": 83.0, "readout_axis": readout_axis,
         "focal_px_prior": {"mean": 1480.0, "sigma": 74.0}, **fields}
    d = {k: v for k, v in d.items() if v is not None}
    path.write_text(json.dumps(d))
    return path


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """Simulated frames at three row times, 8 / 11 / 16 us (frame = 187.5 / 136.4 / 93.8 lines)."""
    d = tmp_path_factory.mktemp("frames")
    return {rt: (sim_frame(d / f"rt{rt}.jpg", rt, seed=rt), d / f"rt{rt}.jpg") for rt in (8, 11, 16)}


# Measured on these frames: the decoded estimates are within 0.002 % of the truth (see the
# report); the assertions leave a 50x margin.
DECODED_TOL = 1e-3
AUTOCORR_TOL = 5e-3


@pytest.mark.parametrize("rt", [8, 11, 16])
@pytest.mark.parametrize("prior", [None, 0.8, 1.2])
def test_calibrate_rows_recovers_the_row_time(tmp_path, capsys, frames, rt, prior):
    _, img = frames[rt]
    cam = init_profile(tmp_path / "cam.json", row_time_us=None if prior is None else rt * prior)
    rc, out, err = run_cli(capsys, "calibrate-rows", img, "--camera", cam)
    assert rc == 0, err
    lines = [ln for ln in out.splitlines() if "row time" in ln and "decoded ID" in ln]
    assert len(lines) == 3                                   # each lamp decodes
    ids = sorted(int(ln.split("decoded ID ")[1].split(",")[0]) for ln in lines)
    assert ids == [17, 42, 99]
    value = float(out.split("row_time_us = ")[1].split()[0])
    assert value == pytest.approx(rt, rel=DECODED_TOL)
    assert "searching row times 5.00..40.00" in out if prior is None else f"{rt * prior * 0.7:.2f}" in out


def test_calibrate_rows_write_keeps_the_other_fields(tmp_path, capsys, frames):
    _, img8 = frames[8]
    cam = init_profile(tmp_path / "cam.json", row_time_us=9.6)             # 20 % off
    before = json.loads(cam.read_text())
    rc, out, _ = run_cli(capsys, "calibrate-rows", img8, "--camera", cam, "--write")
    assert rc == 0
    after = json.loads(cam.read_text())
    assert after.pop("row_time_us") == pytest.approx(8.0, rel=DECODED_TOL)
    before.pop("row_time_us")
    assert after == before
    assert "wrote row_time_us" in out
    # Without --write the file is left alone.
    cam2 = init_profile(tmp_path / "cam2.json")
    text = cam2.read_text()
    assert run_cli(capsys, "calibrate-rows", img8, "--camera", cam2)[0] == 0
    assert cam2.read_text() == text


@pytest.mark.parametrize("orientation", [3, 6])
def test_calibrate_rows_on_a_tagged_photo_reads_the_stored_rows(tmp_path, capsys, frames, orientation):
    # The same stored pixels tagged "held upside down" / "held in portrait": the sensor still
    # read the stored rows top to bottom, so init + calibrate-rows need no reversal and no
    # rotated profile.
    _, img = frames[11]
    data = img.read_bytes()
    tagged = tmp_path / "tagged.jpg"
    tagged.write_bytes(data[:2] + exif_app1(dict(PHONE, Orientation=orientation,
                                                 ExposureTime=Fraction(83, 1_000_000))) + data[2:])
    cam = tmp_path / "cam.json"
    assert run_cli(capsys, "init", cam, "--from-image", tagged)[0] == 0
    rc, out, err = run_cli(capsys, "calibrate-rows", tagged, "--camera", cam, "--write")
    assert rc == 0, err
    assert out.count("decoded ID") == 3 and "read backwards" not in out
    d = json.loads(cam.read_text())
    assert (d["width"], d["height"], d["readout_axis"]) == (W, H, "rows")
    assert d["row_time_us"] == pytest.approx(11.0, rel=DECODED_TOL) and "readout_reversed" not in d


@pytest.mark.parametrize("turn, axis, backwards", [
    (cv2.ROTATE_180, "rows", True),                     # stored row 0 -> the bottom row
    (cv2.ROTATE_90_CLOCKWISE, "columns", True),         # -> the last column
    (cv2.ROTATE_90_COUNTERCLOCKWISE, "columns", False),  # -> the first column
], ids=["180", "90cw", "90ccw"])
def test_calibrate_rows_detects_and_writes_the_readout_direction(tmp_path, capsys, frames, turn, axis,
                                                                 backwards):
    # Pixels turned when saved, without a tag: the readout can run toward decreasing line index.
    _, img = frames[11]
    pixels = cv2.rotate(load_image(img), turn)
    turned = tmp_path / "turned.jpg"
    cv2.imwrite(str(turned), pixels, [cv2.IMWRITE_JPEG_QUALITY, 95])
    h, w = pixels.shape
    cam = init_profile(tmp_path / "cam.json", axis, width=w, height=h, cx=(w - 1) / 2, cy=(h - 1) / 2)
    cam.write_text(json.dumps(dict(json.loads(cam.read_text()), row_time_us=None)))   # null = unknown
    rc, out, err = run_cli(capsys, "calibrate-rows", turned, "--camera", cam, "--write")
    assert rc == 0, err
    toward = "-v" if axis == "rows" else "-u"
    assert out.count(f"read backwards (time runs toward {toward})") == (3 if backwards else 0)
    assert ("readout_reversed = true" in out) is backwards
    d = json.loads(cam.read_text())
    assert d["row_time_us"] == pytest.approx(11.0, rel=DECODED_TOL)
    assert d.get("readout_reversed", False) is backwards
    assert load_profile(cam).readout_reversed is backwards
    # The written profile is right: a second run proposes no change.
    rc, out, _ = run_cli(capsys, "calibrate-rows", turned, "--camera", cam)
    assert rc == 0 and "--write corrects it" not in out


def test_calibrate_rows_takes_the_gamma_from_the_profile(tmp_path, capsys):
    img = tmp_path / "gamma.jpg"
    sim_frame(img, 11.0, seed=3, options=RenderOptions(gamma=2.2))
    linear = init_profile(tmp_path / "linear.json", row_time_us=11.0)
    encoded = init_profile(tmp_path / "encoded.json", row_time_us=11.0, gamma=2.2)
    runs = {}
    for name, cam, flag in [("profile", encoded, []), ("flag", linear, ["--gamma", 2.2]),
                            ("override", encoded, ["--gamma", 1]), ("linear", linear, [])]:
        out = run_cli(capsys, "calibrate-rows", img, "--camera", cam, *flag)[1]
        header, *rest = out.splitlines()
        runs[name] = header, [ln for ln in rest if "lamp at" in ln]
    assert "gamma 2.2 (profile)" in runs["profile"][0] and "gamma 1 (--gamma)" in runs["override"][0]
    assert len(runs["profile"][1]) == 3
    # Per-lamp results depend on the gamma in effect only: profile = flag, override = linear.
    assert runs["profile"][1] == runs["flag"][1] and runs["override"][1] == runs["linear"][1]
    assert runs["profile"][1] != runs["linear"][1]
    assert all("decoded ID" in ln for ln in runs["profile"][1])


def test_calibrate_rows_combines_images_and_lamps():
    est = [cmd_camera.LampRowTime((0, 0), 200, rt, m, 136.0, lamp_id)
           for rt, m, lamp_id in [(11.00e-6, "decoded", 1), (11.02e-6, "decoded", 2),
                                  (10.99e-6, "autocorrelation", None), (11.01e-6, "decoded", 1),
                                  (14.0e-6, "autocorrelation", None)]]
    s = cmd_camera.combine(est, clock_tolerance=0.005)
    assert s.row_time_s == pytest.approx(11.005e-6)
    assert len(s.outliers) == 1 and s.outliers[0].row_time_s == 14.0e-6
    assert s.n == 4 and s.n_lamps == 3                       # ID 1 twice counts once
    assert s.clock_sigma_s == pytest.approx(0.005 / math.sqrt(3) * 11.005e-6 / math.sqrt(3))
    assert s.spread_sigma_s > 0 and s.sigma_s == pytest.approx(math.hypot(s.spread_sigma_s, s.clock_sigma_s))


def test_calibrate_rows_columns_readout(tmp_path, capsys):
    img = tmp_path / "cols.jpg"
    sim_frame(img, 12.0, readout_axis="columns", seed=5, lamps=LAMPS[:2])
    cam = init_profile(tmp_path / "cam.json", readout_axis="columns")
    rc, out, err = run_cli(capsys, "calibrate-rows", img, "--camera", cam, "--write")
    assert rc == 0, err
    assert json.loads(cam.read_text())["row_time_us"] == pytest.approx(12.0, rel=DECODED_TOL)
    # The same photo with the wrong axis measures nothing, and says which axis to use.
    cam_rows = init_profile(tmp_path / "rows.json", readout_axis="rows")
    rc, out, err = run_cli(capsys, "calibrate-rows", img, "--camera", cam_rows)
    assert rc == cmd_camera.EXIT_NO_MEASUREMENT
    assert "the stripes run along columns" in out


def test_calibrate_rows_without_exposure_uses_the_autocorrelation(tmp_path, capsys, frames):
    _, img = frames[16]
    cam = init_profile(tmp_path / "cam.json", exposure_us=None)
    rc, out, err = run_cli(capsys, "calibrate-rows", img, "--camera", cam)
    assert rc == 0 and "IDs are not decoded" in err
    assert out.count("stripe autocorrelation") == 3 and "decoded ID" not in out
    assert float(out.split("row_time_us = ")[1].split()[0]) == pytest.approx(16.0, rel=AUTOCORR_TOL)


def test_calibrate_rows_rejects_an_unprovisioned_lamp(tmp_path, capsys):
    # The idle pattern 1 0 1 0 repeats every 2 chips: no frame to measure, and the
    # 9-line repeat must not pass for a frame at 4, 5, 6... x 9 lines.
    img = tmp_path / "idle.jpg"
    sim_frame(img, 11.0, seed=3, lamps=[(None, (0.0, 0.0, 1.0))],
              options=RenderOptions(clutter=False))
    cam = init_profile(tmp_path / "cam.json")
    rc, out, err = run_cli(capsys, "calibrate-rows", img, "--camera", cam)
    assert rc == cmd_camera.EXIT_NO_MEASUREMENT
    assert "tone: steady stripes every 9.0" in out and "no lamp gave a row time" in err


def test_a_steady_tone_is_named_not_read_as_frames_and_measures_the_row_time(tmp_path, capsys):
    """The unprovisioned lamp's 10 kHz idle pattern: with a wide search range its 9-line
    stripes were taken for a frame (a row time of ~165 us written with exit 0)."""
    img = tmp_path / "idle.jpg"
    sim_frame(img, 11.0, seed=3, lamps=[(None, (0.0, 0.0, 1.0))], options=RenderOptions(clutter=False))
    cam = init_profile(tmp_path / "cam.json")
    rc, out, err = run_cli(capsys, "calibrate-rows", img, "--camera", cam, "--search-us", "1", "200")
    assert rc == cmd_camera.EXIT_NO_MEASUREMENT, out
    assert "tone: steady stripes every 9.0" in out and "--tone-hz" in out
    rc, out, err = run_cli(capsys, "calibrate-rows", img, "--camera", cam, "--tone-hz", "10000", "--write")
    assert rc == 0, err
    assert json.loads(cam.read_text())["row_time_us"] == pytest.approx(11.0, rel=3e-3)


def test_frame_period_on_row_profiles():
    """The autocorrelation estimate alone, on noisy model profiles (fast, many cases)."""
    from receiver.signal.rolling_shutter import row_on_fraction
    rng = np.random.default_rng(7)
    errors = []
    for rt in (6e-6, 9e-6, 13e-6, 21e-6, 33e-6):
        for lamp_id in (0, 17, 255):
            n = int(2.3 * protocol.FRAME_S / rt)               # the lamp spans 2.3 frames
            t, lv = protocol.waveform_edges(lamp_id, n * rt + 4e-3)
            y = row_on_fraction(t, lv, rng.uniform(0, 1.5e-3), rt, 83e-6, n) + rng.normal(0, 0.03, n)
            per = cmd_camera.frame_period(y, np.ones(n), protocol.FRAME_S / 40e-6, protocol.FRAME_S / 5e-6)
            errors.append(per.period_lines * rt / protocol.FRAME_S - 1)
    assert np.max(np.abs(errors)) < AUTOCORR_TOL
    # Shorter than a frame: no estimate rather than a wrong one.
    n = int(0.8 * protocol.FRAME_S / 11e-6)
    t, lv = protocol.waveform_edges(17, 4e-3)
    y = row_on_fraction(t, lv, 0.0, 11e-6, 83e-6, n)
    assert math.isnan(cmd_camera.frame_period(y, np.ones(n), 37.5, 300.0).period_lines)


def test_calibrate_rows_errors(tmp_path, capsys, frames):
    p8, img8 = frames[8]
    rc, _, err = run_cli(capsys, "calibrate-rows", img8, "--camera", tmp_path / "none.json")
    assert rc == 3 and "camera profile file not found" in err
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"width": W, "height": H, "cx": 5000, "cy": 599.5}))
    rc, _, err = run_cli(capsys, "calibrate-rows", img8, "--camera", bad)
    assert rc == 3 and "cx = 5000 lies outside" in err
    small = init_profile(tmp_path / "small.json", width=800, height=600, cx=399.5, cy=299.5)
    rc, _, err = run_cli(capsys, "calibrate-rows", img8, "--camera", small)
    assert rc == 3 and "image is 1600x1200 px but the profile is 800x600" in err
    cam = init_profile(tmp_path / "cam.json")
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(img8.read_bytes()[:5000])
    rc, out, err = run_cli(capsys, "calibrate-rows", broken, img8, "--camera", cam, "--write")
    # The good image is still measured and shown, but a failed run changes no file: the
    # exit code reports the bad image and the profile keeps what it had.
    before = cam.read_bytes()
    assert rc == 3 and "JPEG is truncated" in err and "not written" in err
    assert "row_time_us = 8.0" in out and cam.read_bytes() == before
    rc, _, err = run_cli(capsys, "calibrate-rows", img8, "--camera", cam, "--search-us", 20, 10)
    assert rc == 3 and "--search-us wants 0 < LO < HI" in err
    rc, _, err = run_cli(capsys, "calibrate-rows", img8, "--camera", cam, "--gamma", -2)
    assert rc == 3 and "--gamma must be positive" in err
    for field, value, message in [("gamma", 0, "gamma (the JPEGs' display gamma, 1.0 = linear) must be "
                                                  "a positive number, got 0"),
                                  ("readout_reversed", "yes", "readout_reversed must be true or false")]:
        bad = init_profile(tmp_path / f"bad_{field}.json", **{field: value})
        rc, _, err = run_cli(capsys, "calibrate-rows", img8, "--camera", bad)
        assert rc == 3 and f"bad_{field}.json: {message}" in err, err


def test_read_jpeg_info_of_a_simulated_frame(frames):
    _, img = frames[11]
    info = read_jpeg_info(img)
    assert (info.width, info.height, info.has_exif, info.orientation) == (W, H, False, 1)


@pytest.mark.parametrize("argv", [["locate"], ["camera", "init"], ["camera", "calibrate-rows"],
                                  ["camera", "calibrate-focal"], ["simulate"], ["waveform"], ["eval"],
                                  ["db"], ["decode-waveform"]])
def test_every_command_help_lists_its_exit_codes(capsys, argv):
    with pytest.raises(SystemExit) as e:
        cli_main([*argv, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert re.search(r"exit (codes|status)", out, re.I) and re.search(r"\b0\b.*\b(ok|success|written|done|every)", out, re.I | re.S)


def test_vlp_version(capsys):
    from importlib.metadata import version
    with pytest.raises(SystemExit) as e:
        cli_main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"vlp {version('vlp')}"
