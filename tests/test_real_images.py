"""Real sensor photos (../shared/real_images/, each folder with its LICENSE): the row time from a
known tone with `vlp camera calibrate-rows --tone-hz`, the readout axis from the stripes, and
negative controls that must give neither.  These are not our renderer's pictures: a front end
tuned to the simulator fails here first."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from receiver import cli
from receiver.cli import camera as cmd_camera
from receiver.image.detect import load_image
from receiver.readout import frame_tone
from receiver.signal.tone import tone_period

REAL = Path(__file__).resolve().parents[2] / "shared" / "real_images"
GYROFLOW = REAL / "gyroflow-rollingshutter" / "frame_example.png"
HORSHACK = REAL / "horshack-dpreview-RollingShutter"
Z9_8K = HORSHACK / "10_Z9_8K30p.jpg"
NO_BANDS = [HORSHACK / "Nikon_D40_LED.jpg", HORSHACK / "CameraSensorReadoutLEDIdealFraming.jpg"]
POSTER = REAL / "Rabby3223-occ-flicker-mitigation" / "2.jpg"

# Known line times (folder READMEs): Nikon 1 J1 1080p30, 15.730 ms readout over 1080 rows
# (gyroflow's measurement), 1000 Hz LED; Nikon Z9 8K30p, 14.42 ms over 4320 rows
# (full_sensor.json), 500 Hz LED.
GYROFLOW_ROW_US = 15.730e3 / 1080
Z9_ROW_US = 14.42e3 / 4320


def test_the_real_photos_are_here_with_their_licences():
    for path in [GYROFLOW, Z9_8K, POSTER, *NO_BANDS]:
        assert path.is_file(), f"{path} is missing: the tests need ../shared/real_images/"
        assert (path.parent / "LICENSE").is_file()


def calibrate(capsys, image: Path, tmp_path: Path, tone_hz: float, *extra) -> tuple[int, str, str, dict]:
    profile = tmp_path / "camera.json"
    rc = cli.main(["camera", "init", str(profile), "--from-image", str(image), "--force"])
    assert rc == 0
    capsys.readouterr()
    rc = cli.main(["camera", "calibrate-rows", str(image), "--camera", str(profile),
                   "--tone-hz", str(tone_hz), "--write", *extra])
    out, err = capsys.readouterr()
    return rc, out, err, json.loads(profile.read_text())


@pytest.mark.parametrize("image, tone_hz, row_us", [(GYROFLOW, 1000, GYROFLOW_ROW_US), (Z9_8K, 500, Z9_ROW_US)],
                         ids=["nikon1-1080p-1kHz", "z9-8k-500Hz"])
def test_row_time_from_a_known_tone_within_one_percent(capsys, tmp_path, image, tone_hz, row_us):
    rc, out, err, profile = calibrate(capsys, image, tmp_path, tone_hz)
    assert rc == 0, err
    assert "stripes along rows" in out
    assert profile["row_time_us"] == pytest.approx(row_us, rel=0.01)
    assert profile["readout_axis"] == "rows"


def test_stripes_along_columns_set_the_readout_axis(capsys, tmp_path):
    """The same frame stored turned by 90 degrees (a portrait phone's raster): the stripes
    run along the columns, and the profile follows them."""
    turned = tmp_path / "turned.png"
    cv2.imwrite(str(turned), cv2.rotate(load_image(GYROFLOW), cv2.ROTATE_90_CLOCKWISE))
    rc, out, err, profile = calibrate(capsys, turned, tmp_path, 1000)
    assert rc == 0, err
    assert 'the stripes say readout_axis = "columns"' in out
    assert profile["readout_axis"] == "columns"
    assert profile["row_time_us"] == pytest.approx(GYROFLOW_ROW_US, rel=0.01)


@pytest.mark.parametrize("image", NO_BANDS, ids=lambda p: p.stem)
def test_photos_without_bands_give_no_row_time(capsys, tmp_path, image):
    rc, out, err, profile = calibrate(capsys, image, tmp_path, 500)
    assert rc == cmd_camera.EXIT_NO_MEASUREMENT, out + err
    assert "no tone" in out and "row_time_us" not in profile
    assert frame_tone(load_image(image)).axis is None


def test_frame_tone_on_the_real_frames():
    assert frame_tone(load_image(GYROFLOW)).period_lines == pytest.approx(1e3 / GYROFLOW_ROW_US, rel=0.005)
    z9 = frame_tone(load_image(Z9_8K))
    # The disc is clipped and a text box covers the middle: only the bands over clean stripes count.
    assert z9.axis == "rows" and 2 <= len(z9.bands) <= 8
    assert z9.period_lines == pytest.approx(2e3 / Z9_ROW_US, rel=0.005)


# -- the tone estimator on profiles with a known period -------------------------------------

def square_profile(n: int, period: float, *, duty=0.5, phase=0.3, exposure_lines=0.0,
                   envelope=None, noise=0.0, seed=0) -> np.ndarray:
    """Mean brightness per line of a square wave seen through a boxcar exposure."""
    rng = np.random.default_rng(seed)
    fine = np.arange(n * 16) / 16.0
    wave = (((fine / period + phase) % 1.0) < duty).astype(float)
    if exposure_lines > 0:
        k = max(1, int(exposure_lines * 16))
        wave = np.convolve(wave, np.ones(k) / k, mode="same")
    y = wave.reshape(n, 16).mean(axis=1)
    if envelope is not None:
        y = y * envelope(np.arange(n) / n)
    return 20 + 100 * y + rng.normal(0, noise, n)


@pytest.mark.parametrize("period", [4.3, 11.0, 37.25, 68.6, 150.0])
@pytest.mark.parametrize("case", ["clean", "disc", "blur", "noisy", "short-duty"])
def test_tone_period_recovers_the_period(period, case):
    n = int(period * 8) + 7
    kw = {"clean": {}, "disc": {"envelope": lambda t: np.sqrt(np.clip(1 - (2 * t - 1) ** 2, 0.05, 1))},
          "blur": {"exposure_lines": 0.4 * period}, "noisy": {"noise": 8.0},
          "short-duty": {"duty": 0.2}}[case]
    est = tone_period(square_profile(n, period, **kw))
    assert est.ok, est.reason
    # Measured over 40 seeds: worst 0.68 % at 4.3 lines with noise (line quantisation), at
    # most 0.3 % from 11 lines on.
    assert est.period_lines == pytest.approx(period, rel=7e-3 if period < 6 else 3e-3)


@pytest.mark.parametrize("profile, words", [
    (np.full(300, 40.0), "flat"),
    (100 * np.sqrt(np.clip(1 - np.linspace(-1, 1, 300) ** 2, 0, 1)), "stripe"),     # a disc, unstriped
    (np.random.default_rng(1).normal(50, 10, 400), "regular stripes"),
    (square_profile(100, 50.0), "stripes"),                                         # two periods only
])
def test_tone_period_refuses_what_is_not_a_tone(profile, words):
    est = tone_period(profile)
    assert not est.ok and words in est.reason


def test_disagreeing_row_times_are_refused_not_divided_by_zero():
    e = [cmd_camera.LampRowTime((0, 0), 100, rt, "autocorrelation", 100.0) for rt in (10e-6, 11e-6, 12.5e-6)]
    with pytest.raises(cmd_camera.DisagreementError, match="disagree"):
        cmd_camera.combine(e)


@pytest.mark.parametrize("image", [GYROFLOW, Z9_8K, POSTER, *NO_BANDS, *sorted(HORSHACK.glob("[AZ]*.jpg"))],
                         ids=lambda p: p.stem)
def test_locate_on_real_photos_finds_no_lamp_of_ours(tmp_path, image):
    """None of these photos shows one of our lamps: no ID, no row time, no fix, whatever the
    stripes (a 1 kHz field, a PWM-lit poster, LED discs at 500 Hz) or their absence."""
    import dataclasses
    from receiver.camera.profile import default_profile
    from receiver.lampdb import Lamp, LampDB
    from receiver.locate import locate
    h, w = load_image(image).shape
    profile = dataclasses.replace(default_profile(), width=w, height=h, cx=(w - 1) / 2, cy=(h - 1) / 2)
    db = tmp_path / "lamps.db"
    with LampDB(db) as d:
        d.add(Lamp(17, (0, 0, 2.5), 0.0875))
    fix = locate(image, str(db), profile, focal_px=1000.0)
    j = fix.to_json()
    assert fix.status in ("no_lamps_found", "decode_failed", "one_lamp_only"), fix.message
    assert all(lamp["id"] is None for lamp in j["lamps"]) and j["row_time_us"] is None


@pytest.mark.parametrize("turn", [False, True], ids=["stored", "turned"])
@pytest.mark.parametrize("image", [GYROFLOW, Z9_8K, POSTER, *NO_BANDS], ids=lambda p: p.stem)
def test_locate_with_readout_axis_auto_on_real_photos(tmp_path, image, turn):
    """A profile with readout_axis auto follows each photo's stripes: the PWM-lit poster's
    striped patches say rows, and columns once the photo is turned; the photos whose lamps
    make no lamp-shaped blob say so.  Never an ID, a row time or a fix."""
    import dataclasses
    from receiver.camera.profile import default_profile
    from receiver.lampdb import Lamp, LampDB
    from receiver.locate import locate
    gray = load_image(image)
    if turn:
        gray = np.ascontiguousarray(cv2.rotate(gray, cv2.ROTATE_90_CLOCKWISE))
    h, w = gray.shape
    profile = dataclasses.replace(default_profile(), width=w, height=h, cx=(w - 1) / 2, cy=(h - 1) / 2,
                                  readout_axis="auto")
    db = tmp_path / "lamps.db"
    with LampDB(db) as d:
        d.add(Lamp(17, (0, 0, 2.5), 0.0875))
    fix = locate(gray, str(db), profile, focal_px=1000.0)
    j = fix.to_json()
    if image == POSTER:
        assert fix.readout_axis_detected == ("columns" if turn else "rows")
        assert fix.status in ("decode_failed", "one_lamp_only", "no_lamps_found"), fix.message
    else:
        assert fix.status in ("no_lamps_found", "readout_axis_unknown"), fix.message
        assert fix.readout_axis_detected is None
    assert all(lamp["id"] is None for lamp in j["lamps"]) and j["row_time_us"] is None
