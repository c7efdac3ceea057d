"""Camera profiles, the frame simulator and `vlp simulate`."""
from __future__ import annotations

import json
import time

import cv2
import numpy as np
import pytest

from receiver.signal import protocol
from receiver.geometry.attitude import rotation_from_euler
from receiver.camera.profile import (CameraProfile, ProfileError, default_profile, load_profile,
                                     profile_from_dict, save_profile)
from receiver.cli import SUBCOMMANDS
from receiver.cli import main as cli_main
from receiver.geometry.conic import conic_to_ellipse, ellipse_to_conic
from receiver.image.detect import load_image
from receiver.signal.rolling_shutter import row_on_fraction
from receiver.simulate import (RenderOptions, SimLamp, _signed_conic, disc_coverage, distort_points,
                               render, simulate_to_files, truth_path_for, undistort_points)

# A lamp model without anything that varies across a row except the disc itself.
FLAT = RenderOptions(falloff=0.0, glare_fraction=0.0, full_well_e=1e9, read_noise_e=0.0,
                     ambient=0.05, ambient_gradient=0.0, clutter=False, bloom_fraction=0.0)


# ---------------------------------------------------------------- camera profile

def test_profile_json_round_trip(tmp_path):
    p = CameraProfile(width=4032, height=3024, cx=2010.0, cy=1500.25, row_time_s=11e-6,
                      exposure_s=83e-6, readout_axis="columns", fy_over_fx=1.001,
                      distortion=(0.1, -0.2, 0.001, 0.0, 0.05), focal_px=3012.5,
                      focal_px_prior=(3000.0, 90.0), name="phone")
    save_profile(p, tmp_path / "p.json")
    raw = json.loads((tmp_path / "p.json").read_text())
    assert raw["row_time_us"] == pytest.approx(11.0) and raw["exposure_us"] == pytest.approx(83.0)
    q = load_profile(tmp_path / "p.json")
    assert q == p
    assert q.K()[0, 0] == 3012.5 and q.K()[1, 1] == pytest.approx(3012.5 * 1.001)
    assert q.n_lines == 4032          # columns are the readout lines


def test_profile_defaults_and_prior_forms():
    d = {"width": 100, "height": 80, "cx": 49.5, "cy": 39.5, "row_time_us": 10, "exposure_us": 50,
         "focal_px_prior": 120}
    p = profile_from_dict(d)
    assert p.readout_axis == "rows" and p.fy_over_fx == 1.0 and p.distortion is None
    assert p.focal_px_prior == (120, None) and p.best_focal_px() == 120
    assert p.row_time_s == pytest.approx(10e-6)


@pytest.mark.parametrize("change, message", [
    ({"row_time_us": None}, "missing field"),
    ({"row_time_us": -1}, "row_time_us must be a positive"),
    ({"readout_axis": "diagonal"}, "readout_axis"),
    ({"cx": 5000}, "cx = 5000 lies outside"),
    ({"distortion": [0.1, 0.2]}, "distortion must be 5 numbers"),
    ({"width": 10.5}, "width must be a positive integer"),
    ({"focal": 3000}, "unknown field"),
])
def test_profile_validation_names_the_field(change, message):
    d = {"width": 4032, "height": 3024, "cx": 2015.5, "cy": 1511.5, "row_time_us": 11, "exposure_us": 83}
    for k, v in change.items():
        if v is None:
            del d[k]
        else:
            d[k] = v
    with pytest.raises(ProfileError, match=message):
        profile_from_dict(d, "phone.json")


def test_profile_file_errors(tmp_path):
    with pytest.raises(ProfileError, match="not found"):
        load_profile(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{width: 1")
    with pytest.raises(ProfileError, match="not valid JSON"):
        load_profile(tmp_path / "bad.json")
    # A directory and a Latin-1 file were an IsADirectoryError and a UnicodeDecodeError
    # traceback (`vlp locate --camera DIR`), not a ProfileError that names the problem.
    with pytest.raises(ProfileError, match="is a directory, not a camera profile file"):
        load_profile(tmp_path)
    good = {"width": 100, "height": 80, "cx": 49.5, "cy": 39.5, "row_time_us": 10, "exposure_us": 50}
    (tmp_path / "latin1.json").write_bytes(json.dumps({**good, "name": "caf\u00e9"}, ensure_ascii=False)
                                           .encode("latin-1"))
    with pytest.raises(ProfileError, match=r"not a UTF-8 text file \(byte 0xe9 at offset \d+\)"):
        load_profile(tmp_path / "latin1.json")
    (tmp_path / "deep.json").write_text("[" * 100000 + "]" * 100000)
    with pytest.raises(ProfileError, match="nested too deeply"):
        load_profile(tmp_path / "deep.json")
    # JSON is UTF-8 whatever the locale; a byte-order mark (Windows editors) is allowed.
    (tmp_path / "bom.json").write_bytes(b"\xef\xbb\xbf" + json.dumps({**good, "name": "caf\u00e9"},
                                                                       ensure_ascii=False).encode("utf-8"))
    assert load_profile(tmp_path / "bom.json").name == "caf\u00e9"
    with pytest.raises(ProfileError, match="no focal_px"):
        default_profile().K()


# ---------------------------------------------------------------- geometry of the render

def test_truth_conic_is_the_projected_circle():
    """Points of the world circle, projected with the pose conventions, lie on the truth conic."""
    prof = default_profile(1200, 900)
    R = rotation_from_euler(np.radians(25), np.radians(-15), np.radians(40))
    pos = np.array([0.2, -0.1, 0.4])
    lamp = SimLamp(5, (0.1, 0.2, 2.5), 0.0875)
    _, truth = render([lamp], prof, 900.0, pos, R, seed=0, options=FLAT)
    rec = truth["lamps"][0]
    q = np.array(rec["conic_px"])
    t = np.linspace(0, 2 * np.pi, 50)
    world = np.column_stack([0.1 + 0.0875 * np.cos(t), 0.2 + 0.0875 * np.sin(t), np.full_like(t, 2.5)])
    cam = (world - pos) @ R                     # rows: R.T @ (X - position)
    pix = cam @ prof.K(900.0).T
    pix = pix / pix[:, 2:]
    assert np.max(np.abs(np.einsum("ij,jk,ik->i", pix, q, pix))) < 1e-9
    centre_cam = R.T @ (np.array(lamp.centre_m) - pos)
    c = prof.K(900.0) @ centre_cam
    assert np.allclose(rec["projected_centre_px"], c[:2] / c[2])
    # the ellipse centre is not the image of the circle centre under perspective
    assert np.hypot(*np.subtract(rec["ellipse"]["centre_px"], rec["projected_centre_px"])) > 0.1
    assert truth["camera"]["pitch_roll_azimuth_rad"] == pytest.approx(np.radians([25, -15, 40]))


def test_disc_coverage_area_and_antialiasing():
    q = _signed_conic(ellipse_to_conic((60.3, 50.7), (40.0, 25.0), 0.3))
    cover, rho2 = disc_coverage(q, 0, 0, 130, 110, supersample=16)
    assert cover.sum() == pytest.approx(np.pi * 40 * 25, rel=2e-4)
    edge = (cover > 0) & (cover < 1)
    assert 200 < edge.sum() < 600                     # a one-pixel antialiased band
    assert rho2[51, 60] < 0.01 and rho2[0, 0] == 1.0


def test_distortion_round_trip():
    K = default_profile().K(3000.0)
    dist = (0.08, -0.15, 0.0005, -0.0003, 0.05)
    pts = np.array([[100.0, 100.0], [2015.5, 1511.5], [3900.0, 2900.0], [3000.0, 500.0]])
    d = distort_points(pts, K, dist)
    assert np.max(np.abs(d[0] - pts[0])) > 5          # the corners move by many pixels
    assert np.allclose(undistort_points(d, K, dist), pts, atol=1e-6)


# ---------------------------------------------------------------- stripes

@pytest.mark.parametrize("axis", ["rows", "columns"])
def test_stripes_follow_row_on_fraction(tmp_path, axis):
    """Every readout line of a lamp, read back from the JPEG, is lit by its row_on_fraction."""
    prof = default_profile(640, 480, readout_axis=axis)
    lamp_id, t0 = 77, 0.37e-3
    img, truth = render([SimLamp(lamp_id, (0.0, 0.0, 2.5))], prof, 1800.0, (0.0, 0.0, 0.5),
                        seed=3, options=FLAT, t0_s=[t0])
    path = tmp_path / "stripes.jpg"
    cv2.imwrite(str(path), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    gray = load_image(path).astype(float)
    if axis == "columns":
        gray = gray.T                      # now axis 0 = readout line
    (cu, cv), (a, _), _ = conic_to_ellipse(np.array(truth["lamps"][0]["conic_px"]))
    line_c, across_c = (cv, cu) if axis == "rows" else (cu, cv)
    lines = np.arange(int(line_c - 0.8 * a), int(line_c + 0.8 * a) + 1)
    cols = np.arange(int(across_c) - 15, int(across_c) + 16)
    measured = (gray[lines][:, cols].mean(axis=1) - 255 * FLAT.ambient) / (255 * FLAT.lamp_level)
    times, levels = protocol.waveform_edges(lamp_id, 0.05)
    expected = row_on_fraction(times, levels, t0 + lines[0] * prof.row_time_s, prof.row_time_s,
                               prof.exposure_s, len(lines))
    assert expected.min() < 0.2 and expected.max() > 0.95          # real stripes in the window
    # measured 0.007 / 0.002; a 2 us error in the line timing gives 0.03 / 0.015
    assert np.max(np.abs(measured - expected)) < 0.02
    assert np.mean(np.abs(measured - expected)) < 0.006
    # across a line the level is flat: the stripes run along the lines
    assert np.max(np.std(gray[lines][:, cols], axis=1)) < 3.0


def test_random_clock_phase_per_lamp():
    prof = default_profile(800, 600)
    lamps = [SimLamp(9, (-0.15, 0.0, 2.5)), SimLamp(9, (0.15, 0.0, 2.5))]
    _, t1 = render(lamps, prof, 1200.0, (0, 0, 0.5), seed=1, options=FLAT)
    _, t2 = render(lamps, prof, 1200.0, (0, 0, 0.5), seed=2, options=FLAT)
    phases = [lamp["t0_s"] for lamp in t1["lamps"]]
    assert phases[0] != phases[1] and all(0 <= p < protocol.FRAME_S for p in phases)
    assert phases != [lamp["t0_s"] for lamp in t2["lamps"]]
    img_a, _ = render(lamps, prof, 1200.0, (0, 0, 0.5), seed=1, options=FLAT)
    img_b, _ = render(lamps, prof, 1200.0, (0, 0, 0.5), seed=1, options=FLAT)
    assert np.array_equal(img_a, img_b)              # a seed fixes the frame


def test_sensor_saturates_and_blooms():
    prof = default_profile(400, 300)
    hot = RenderOptions(lamp_level=3.0, clutter=False, glare_fraction=0.0)
    img, truth = render([SimLamp(None, (0.0, 0.0, 2.5))], prof, 600.0, (0, 0, 0.5), seed=0, options=hot)
    assert img.max() == 255 and np.count_nonzero(img == 255) > 500
    cold = RenderOptions(lamp_level=3.0, clutter=False, glare_fraction=0.0, bloom_fraction=0.0)
    img0, _ = render([SimLamp(None, (0.0, 0.0, 2.5))], prof, 600.0, (0, 0, 0.5), seed=0, options=cold)
    assert np.count_nonzero(img == 255) > np.count_nonzero(img0 == 255)   # blooming spreads


def test_12mp_render_time():
    prof = default_profile()
    t = time.perf_counter()
    img, _ = render([(17, (0, 0, 2.5)), (42, (0.6, 0, 2.5))], prof, 3000.0, (0.3, 0, 0.5),
                    pitch=np.radians(20), seed=0)
    elapsed = time.perf_counter() - t
    assert img.shape == (3024, 4032) and img.dtype == np.uint8
    assert elapsed < 5.0, f"rendering 12 MP took {elapsed:.2f} s"


# ---------------------------------------------------------------- vlp simulate

def _vlp_simulate(argv):
    assert SUBCOMMANDS["simulate"][0] == "receiver.cli.simulate"
    return cli_main(["simulate", *argv])


def test_vlp_simulate_writes_jpeg_and_truth(tmp_path, capsys):
    prof = default_profile(1280, 960, focal_px=1000.0)
    save_profile(prof, tmp_path / "phone.json")
    out = tmp_path / "frame.jpg"
    rc = _vlp_simulate([str(out), "--profile", str(tmp_path / "phone.json"), "--lamp", "17", "0", "0", "2.5",
                        "--lamp", "42", "0.6", "0", "2.5", "--position", "0.3", "0", "0.5",
                        "--pitch", "10", "--seed", "4"])
    assert rc == 0
    assert "lamp 17: full" in capsys.readouterr().out
    img = load_image(out)
    assert img.shape == (960, 1280)
    truth = json.loads(truth_path_for(out).read_text())
    assert truth["image"] == "frame.jpg" and truth["focal_px"] == 1000.0
    assert [lamp["id"] for lamp in truth["lamps"]] == [17, 42]
    for lamp in truth["lamps"]:
        (u, v), axes, _ = conic_to_ellipse(np.array(lamp["conic_px"]))
        assert lamp["in_frame"] == "full" and axes[1] > 20
        # the lamp's pixels are bright on its lit rows, the background is not
        h = int(0.6 * axes[1])
        assert img[int(v) - h:int(v) + h, int(u) - 3:int(u) + 4].max() > 120
    assert np.median(img) < 40


def test_vlp_simulate_rejects_bad_input(tmp_path, capsys):
    assert _vlp_simulate([str(tmp_path / "x.jpg"), "--lamp", "300", "0", "0", "2.5"]) == 3
    assert "0..255" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text('{"width": 10}')
    assert _vlp_simulate([str(tmp_path / "x.jpg"), "--profile", str(tmp_path / "bad.json")]) == 3
    assert "missing field" in capsys.readouterr().err
    assert not (tmp_path / "x.jpg").exists()


def test_simulate_to_files_round_trip(tmp_path):
    truth = simulate_to_files(tmp_path / "a.jpg", [{"id": 3, "position_m": [0, 0, 2.5]}],
                              default_profile(320, 240), 400.0, (0, 0, 0.5), seed=1)
    assert truth["lamps"][0]["id"] == 3 and (tmp_path / "a.truth.json").exists()
    assert truth["jpeg_quality"] == 90


def test_vlp_simulate_takes_lamps_from_the_database(tmp_path):
    from receiver.lampdb import Lamp, LampDB
    with LampDB(tmp_path / "lamps.db") as db:
        db.add(Lamp(id=8, position_m=(0.0, 0.0, 2.5), radius_m=0.0875))
        db.add(Lamp(id=99, position_m=(0.6, 0.0, 2.5), radius_m=0.0875))
    prof = default_profile(640, 480, focal_px=500.0)
    save_profile(prof, tmp_path / "phone.json")
    out = tmp_path / "db.jpg"
    assert _vlp_simulate([str(out), "--profile", str(tmp_path / "phone.json"),
                          "--db", str(tmp_path / "lamps.db"), "--no-clutter"]) == 0
    truth = json.loads(truth_path_for(out).read_text())
    assert sorted(lamp["id"] for lamp in truth["lamps"]) == [8, 99]
    assert truth["clutter"] == []


def test_lamps_out_of_view_are_recorded_not_drawn():
    prof = default_profile(320, 240)
    lamps = [SimLamp(1, (0.0, 0.0, 2.5)), SimLamp(2, (5.0, 0.0, 2.5)), SimLamp(3, (0.0, 0.0, -1.0))]
    img, truth = render(lamps, prof, 300.0, (0, 0, 0.5), seed=0, options=FLAT)
    assert [lamp["in_frame"] for lamp in truth["lamps"]] == ["full", "outside", "not_visible"]
    assert "conic_px" in truth["lamps"][1] and "conic_px" not in truth["lamps"][2]
    alone, _ = render(lamps[:1], prof, 300.0, (0, 0, 0.5), seed=0, options=FLAT, t0_s=[truth["lamps"][0]["t0_s"]])
    assert np.abs(img.astype(int) - alone).max() <= 1     # only noise-free rounding differs


def test_stripes_from_a_recorded_vcd_decode_to_its_id(tmp_path):
    """A lamp rendered from a recorded waveform (as hil_sim writes it: boot delay, then
    frames) shows that waveform's ID, at a time inside the recording."""
    from receiver.signal.decoder import decode_rows
    from receiver.image.measure import measure_lamps
    from receiver.signal.vcd import VcdTrace, read_vcd, write_vcd

    boot_s = 0.0003
    times, levels = protocol.waveform_edges(99, 0.06)
    vcd = tmp_path / "lamp99.vcd"
    write_vcd(vcd, np.concatenate(([0.0], times + boot_s)), np.concatenate(([0], levels)),
              end_s=0.06 + boot_s)
    trace = read_vcd(vcd)
    profile = default_profile()
    lamps = [SimLamp(99, (0.0, 0.0, 2.5)), SimLamp(42, (0.6, 0.0, 2.5))]
    image, truth = render(lamps, profile, 3000.0, (0.3, 0.0, 0.5), seed=3,
                          options=RenderOptions(clutter=False), recordings={99: trace})
    rec = {lamp["id"]: lamp for lamp in truth["lamps"]}
    assert rec[99]["waveform"] == "recording" and rec[42]["waveform"] == "encoder"
    readout_s = profile.height * profile.row_time_s + profile.exposure_s
    assert boot_s + protocol.FRAME_S <= rec[99]["t0_s"] <= trace.end_s - readout_s
    decoded = set()
    for m in measure_lamps(image, profile):
        result = decode_rows(m.rows.profile, profile.row_time_s, profile.exposure_s,
                             weights=m.rows.weights)
        decoded.add(result.lamp_id)
    assert decoded == {99, 42}

    short = VcdTrace(trace.times_s, trace.levels, 0.01, "led")
    with pytest.raises(ValueError, match="shorter than one readout"):
        render(lamps, profile, 3000.0, (0.3, 0.0, 0.5), recordings={99: short})
