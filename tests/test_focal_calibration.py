"""Focal length from several photos (receiver.pose.focal_calibration, `vlp camera calibrate-focal`).

The lamps are tilted by 1 deg in different directions, which biases every single photo's f by
percents; the joint fit over photos must separate the tilts from f.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from receiver.camera.profile import default_profile, save_profile
from receiver.cli import main as cli_main
from receiver.geometry.conic import circle_conic, intrinsic_matrix
from receiver.pose.focal_calibration import CalibrationError, calibrate_focal
from receiver.lampdb import Lamp, LampDB
from receiver.pose import CameraModel, LampObservation
from receiver.pose.projection import sample_conic_points
from receiver.pose.synthetic import CX, CY, LAMP_CENTRES_M, LAMP_RADIUS_M, fit_conic_px, random_scene
from receiver.simulate import SimLamp, lamp_geometry, simulate_to_files

F_TRUE = 3000.0


def tilted(tilt_deg: float, toward_deg: float) -> np.ndarray:
    """Unit emitting normal (world) tilted from straight down by tilt_deg toward azimuth toward_deg."""
    t, a = math.radians(tilt_deg), math.radians(toward_deg)
    return np.array([math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), -math.cos(t)])


NORMALS = (tilted(1.0, 30.0), tilted(1.0, 200.0))


def synthetic_frames(rng, n: int, edge_sigma_px: float = 0.1) -> list:
    """n photos of the two paper lamps (tilted as NORMALS) from random poses: noisy edge points
    on the exact ellipses and the conics refitted from them."""
    frames = []
    K = intrinsic_matrix(F_TRUE, CX, CY)
    for _ in range(n):
        scene = random_scene(rng)
        R, p = scene.R_world_from_camera, scene.position_m
        lamps = []
        for lamp_id, (c, normal) in enumerate(zip(LAMP_CENTRES_M, NORMALS), start=1):
            q = circle_conic(R.T @ (c - p), R.T @ normal, LAMP_RADIUS_M, K)
            pts = sample_conic_points(q, 200, rng.uniform(0, 2 * np.pi)) + rng.normal(0, edge_sigma_px, (200, 2))
            lamps.append(LampObservation(lamp_id, fit_conic_px(pts), c, LAMP_RADIUS_M, pts))
        frames.append(lamps)
    return frames


def test_joint_fit_separates_lamp_tilts_from_focal_length():
    cal = calibrate_focal(synthetic_frames(np.random.default_rng(5), 12), CameraModel(CX, CY))
    singles = np.array([f for f in cal.single_frame_focal_px if np.isfinite(f)])
    assert np.median(np.abs(singles / F_TRUE - 1)) > 0.01          # the tilts do bias single photos
    err = cal.focal_px / F_TRUE - 1
    assert abs(err) < 0.002 and abs(err) < 4 * cal.focal_sigma_px / F_TRUE
    assert cal.frames_used == 12
    # The tilt difference is observable (the common rotation about the baseline is not).
    true_t = [n[:2] / -n[2] for n in NORMALS]
    fitted = cal.lamp_tilt_rad[2] - cal.lamp_tilt_rad[1]
    assert np.degrees(np.abs(fitted - (true_t[1] - true_t[0]))).max() < 0.15


def test_too_few_photos_is_a_clear_error():
    with pytest.raises(CalibrationError, match="need at least 3"):
        calibrate_focal(synthetic_frames(np.random.default_rng(1), 2), CameraModel(CX, CY))


PROFILE = default_profile()            # 4032 x 3024, 11 us / 83 us, no focal length
SIM_LAMPS = [SimLamp(17, tuple(LAMP_CENTRES_M[0]), normal=tuple(NORMALS[0])),
             SimLamp(42, tuple(LAMP_CENTRES_M[1]), normal=tuple(NORMALS[1]))]


def _in_view(position, R, margin_px=60.0) -> bool:
    K = PROFILE.K(F_TRUE)
    for lamp in SIM_LAMPS:
        g = lamp_geometry(lamp, K, position, R)
        m = None if g is None else max(g["axes"]) + margin_px
        if g is None or not (m < g["centre"][0] < PROFILE.width - m and m < g["centre"][1] < PROFILE.height - m):
            return False
    return True


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    """Six JPEGs of one phone (one f) from different places, camera tilted 15-40 deg."""
    from receiver.geometry.attitude import rotation_from_euler
    d = tmp_path_factory.mktemp("calibrate_focal")
    with LampDB(d / "lamps.db") as db:
        for lamp in SIM_LAMPS:
            db.add(Lamp(lamp.lamp_id, lamp.centre_m, LAMP_RADIUS_M))
    save_profile(PROFILE, d / "phone.json")
    rng = np.random.default_rng(8)
    paths = []
    while len(paths) < 6:
        position = np.array([rng.uniform(-1.0, 1.6), rng.uniform(-1.2, 1.2), 0.5])
        tilt, toward = math.radians(rng.uniform(15, 40)), rng.uniform(-math.pi, math.pi)
        angles = (tilt * math.cos(toward), tilt * math.sin(toward), rng.uniform(-math.pi, math.pi))
        if _in_view(position, rotation_from_euler(*angles)):
            path = d / f"img_{len(paths)}.jpg"
            simulate_to_files(path, SIM_LAMPS, PROFILE, F_TRUE, position, pitch=angles[0], roll=angles[1],
                              azimuth=angles[2], seed=len(paths))
            paths.append(str(path))
    return d, paths


def test_cli_writes_a_focal_length_better_than_any_single_photo(photos, capsys):
    d, paths = photos
    code = cli_main(["camera", "calibrate-focal", *paths, "--camera", str(d / "phone.json"),
                     "--db", str(d / "lamps.db"), "--write"])
    out = capsys.readouterr().out
    assert code == 0, out
    written = json.loads((d / "phone.json").read_text())["focal_px"]
    singles = [float(line.split("alone: f ")[1].split(" px")[0]) for line in out.splitlines()
               if "this photo alone: f " in line and "f none" not in line]
    assert len(singles) >= 4
    assert abs(written / F_TRUE - 1) < 0.004
    assert abs(written - F_TRUE) < np.median(np.abs(np.array(singles) - F_TRUE))
    assert "lamp 17: tilt" in out and "from 6 photos" in out


def test_cli_bad_input_and_too_few_photos(photos, tmp_path, capsys):
    d, paths = photos
    assert cli_main(["camera", "calibrate-focal", *paths[:2], "--camera", str(d / "phone.json"),
                     "--db", str(d / "lamps.db")]) == 4
    assert "need at least 3" in capsys.readouterr().err
    assert cli_main(["camera", "calibrate-focal", *paths, "--camera", str(d / "phone.json"),
                     "--db", str(tmp_path / "missing.db")]) == 3
    assert "bad --db file" in capsys.readouterr().err
    assert cli_main(["camera", "calibrate-focal", *paths[:3], str(tmp_path / "nope.jpg"),
                     "--camera", str(d / "phone.json"), "--db", str(d / "lamps.db")]) == 3
    assert "image_not_found" in capsys.readouterr().err
