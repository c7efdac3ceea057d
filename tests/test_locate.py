"""End to end: simulated phone JPEGs -> receiver.locate / `vlp locate` -> pose, at the paper's geometry.

Lamps 17 at (0, 0, 2.5) m and 42 at (0.6, 0, 2.5) m in a real SQLite lamp database, the camera
2 m below (z = 0.5) anywhere in a 3 m x 3 m area with both lamps in view, pitch and roll up to
+-45 deg, 4032 x 3024, focal length 2800-3300 px unknown to the solver, row time 11 us, exposure
83 us, JPEG quality 90, a window and a specular streak (clutter) in every frame.
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from receiver.image.annotate import draw
from receiver.geometry.attitude import rotation_from_euler
from receiver.camera.profile import default_profile, profile_to_dict, save_profile
from receiver.cli import SUBCOMMANDS
from receiver.cli import main as cli_main
from receiver.image.detect import load_image
from receiver.lampdb import Lamp, LampDB
from receiver.locate import STAGES, locate, visible_arc
from receiver.simulate import RenderOptions, SimLamp, lamp_geometry, simulate_to_files

PROFILE = default_profile()            # 4032 x 3024, 11 us / 83 us, no focal length
PAPER_LAMPS = [SimLamp(17, (0.0, 0.0, 2.5)), SimLamp(42, (0.6, 0.0, 2.5))]
N_ACCURACY_FRAMES = 14


def make_db(path, lamps) -> str:
    with LampDB(path) as db:
        for lamp_id, pos in lamps:
            db.add(Lamp(lamp_id, pos, 0.0875))
    return str(path)


def in_view(lamps, focal_px, position, R, margin_px=40.0) -> bool:
    """Every lamp's whole outline at least ``margin_px`` inside the frame."""
    K = PROFILE.K(focal_px)
    for lamp in lamps:
        g = lamp_geometry(lamp, K, position, R)
        if g is None:
            return False
        m = max(g["axes"]) + margin_px
        if not (m < g["centre"][0] < PROFILE.width - m and m < g["centre"][1] < PROFILE.height - m):
            return False
    return True


def random_scene(rng):
    """Camera anywhere in the 3 m x 3 m area around the lamps at z = 0.5, pitch/roll within
    +-45 deg, any azimuth, f 2800-3300 px; redrawn until both lamps are fully in view."""
    while True:
        position = np.array([rng.uniform(-1.2, 1.8), rng.uniform(-1.5, 1.5), 0.5])
        angles = np.radians([rng.uniform(-45, 45), rng.uniform(-45, 45), rng.uniform(-180, 180)])
        focal = rng.uniform(2800.0, 3300.0)
        if in_view(PAPER_LAMPS, focal, position, rotation_from_euler(*angles)):
            return position, angles, focal


def render_jpeg(path, lamps, focal, position, angles, seed) -> dict:
    pitch, roll, azimuth = angles
    truth = simulate_to_files(path, lamps, PROFILE, focal, position, pitch=pitch, roll=roll,
                              azimuth=azimuth, seed=seed)
    assert truth["clutter"], "every test frame has clutter"
    return truth


def pose_errors(fix, truth):
    """(position error m, rotation error deg, focal error px) against the ground truth."""
    R_true = np.array(truth["camera"]["R_world_from_camera"])
    dR = fix.R_world_from_camera.T @ R_true
    angle = math.degrees(math.acos(np.clip((np.trace(dR) - 1) / 2, -1.0, 1.0)))
    return (float(np.linalg.norm(fix.position_m - truth["camera"]["position_m"])), angle,
            abs(fix.focal_px - truth["focal_px"]))


@pytest.fixture(scope="module")
def db_path(tmp_path_factory):
    return make_db(tmp_path_factory.mktemp("db") / "lamps.db", [(17, (0.0, 0.0, 2.5)), (42, (0.6, 0.0, 2.5))])


@pytest.fixture(scope="module")
def camera_json(tmp_path_factory):
    path = tmp_path_factory.mktemp("camera") / "camera.json"
    save_profile(PROFILE, path)
    return str(path)


@pytest.fixture(scope="module")
def accuracy_frames(tmp_path_factory):
    """The fixed-seed frame set: (jpeg path, truth)."""
    out_dir = tmp_path_factory.mktemp("frames")
    rng = np.random.default_rng(20221)
    frames = []
    for k in range(N_ACCURACY_FRAMES):
        position, angles, focal = random_scene(rng)
        path = out_dir / f"frame{k:02d}.jpg"
        frames.append((str(path), render_jpeg(path, PAPER_LAMPS, focal, position, angles, seed=100 + k)))
    return frames


@pytest.fixture(scope="module")
def good_frame(accuracy_frames):
    return accuracy_frames[0]


def _summary(name, errors, timings):
    e = np.array(errors)
    med, p95 = np.median(e, axis=0), np.percentile(e, 95, axis=0)
    print(f"\n{name}: n={len(e)}  position median {med[0] * 100:.2f} cm, p95 {p95[0] * 100:.2f} cm; "
          f"angle median {med[1]:.3f} deg, p95 {p95[1]:.3f} deg; focal median {med[2]:.1f} px, p95 {p95[2]:.1f} px")
    print("  median timing ms: " + ", ".join(f"{s} {np.median([t[s] for t in timings]):.1f}"
                                           for s in STAGES if all(s in t for t in timings)))


# ---------------------------------------------------------------- accuracy

def test_default_solver_accuracy_on_random_poses(accuracy_frames, db_path):
    errors, timings = [], []
    with LampDB(db_path, create=False) as db:
        for path, truth in accuracy_frames:
            fix = locate(path, db, PROFILE)
            assert fix.status == "ok", (path, fix.status, fix.message)
            # Both lamps decoded, the clutter rejected, both lamps used.
            assert sorted(r.id for r in fix.lamps) == [17, 42]
            assert all(r.used for r in fix.lamps)
            assert fix.focal_input["kind"] == "none" and fix.focal_source == "estimated"
            # measured within 2.9e-5 of the true 11 us (the lamps' clocks are exact here)
            assert abs(fix.row_time_s - PROFILE.row_time_s) < 1e-4 * PROFILE.row_time_s
            assert set(STAGES) <= set(fix.timing_ms)
            assert sum(fix.timing_ms[s] for s in STAGES[:-1]) <= fix.timing_ms["total"] + 1e-6
            errors.append(pose_errors(fix, truth))
            timings.append(fix.timing_ms)
    _summary("default solver", errors, timings)
    e = np.array(errors)
    # Measured medians: 0.13 cm, 0.014 deg, 1.8 px (max 0.64 cm, 0.037 deg, 9 px).
    assert np.median(e[:, 0]) < 0.005
    assert np.median(e[:, 1]) < 0.05
    assert np.median(e[:, 2]) < 6.0
    assert e[:, 0].max() < 0.025


def test_paper_solver_on_the_same_frames(accuracy_frames, db_path):
    errors, timings = [], []
    with LampDB(db_path, create=False) as db:
        for path, truth in accuracy_frames:
            fix = locate(path, db, PROFILE, solver="paper")
            assert fix.status == "ok", (path, fix.status, fix.message)
            assert fix.focal_source == "search" and sum(r.used for r in fix.lamps) == 2
            errors.append(pose_errors(fix, truth))
            timings.append(fix.timing_ms)
    _summary("paper solver", errors, timings)
    # The baseline is looser than the default solver (its focal search has no refinement),
    # but it must still be a fix, not noise: measured medians 0.97 cm and 0.076 deg.
    e = np.array(errors)
    assert np.median(e[:, 0]) < 0.03 and np.median(e[:, 1]) < 0.25


def test_paper_solver_uses_the_two_lamps_nearest_the_centre(tmp_path):
    lamps = [SimLamp(17, (0.0, 0.0, 2.5)), SimLamp(42, (0.6, 0.0, 2.5)), SimLamp(77, (0.0, 0.45, 2.5))]
    db = make_db(tmp_path / "three.db", [(l.lamp_id, l.centre_m) for l in lamps])
    truth = render_jpeg(tmp_path / "three.jpg", lamps, 3000.0, (0.45, 0.1, 0.5), np.radians([5, -8, 20]), seed=7)
    centre = np.array([PROFILE.cx, PROFILE.cy])
    dist = {l["id"]: np.linalg.norm(np.array(l["ellipse"]["centre_px"]) - centre) for l in truth["lamps"]}
    nearest = sorted(dist, key=dist.get)[:2]
    paper = locate(tmp_path / "three.jpg", db, PROFILE, solver="paper")
    default = locate(tmp_path / "three.jpg", db, PROFILE)
    assert paper.status == "ok" and default.status == "ok"
    assert sorted(r.id for r in paper.lamps if r.used) == sorted(nearest)
    assert sorted(r.id for r in default.lamps if r.used) == [17, 42, 77]
    assert pose_errors(default, truth)[0] < 0.003          # measured 0.075 cm


def test_an_unknown_third_lamp_is_reported_but_not_fatal(tmp_path, db_path):
    lamps = PAPER_LAMPS + [SimLamp(99, (0.3, 0.4, 2.5))]
    position, angles = (0.84, 0.48, 0.5), np.radians([-10, 15, 40])      # looking back at the lamps
    assert in_view(lamps, 2900.0, position, rotation_from_euler(*angles))
    truth = render_jpeg(tmp_path / "three.jpg", lamps, 2900.0, position, angles, seed=9)
    fix = locate(tmp_path / "three.jpg", db_path, PROFILE)
    assert fix.status == "ok"
    by_id = {r.id: r for r in fix.lamps}
    assert set(by_id) == {17, 42, 99}
    assert by_id[99].known is False and not by_id[99].used and by_id[17].used and by_id[42].used
    assert fix.to_json()["lamps"][[r.id for r in fix.lamps].index(99)]["in_database"] is False
    assert pose_errors(fix, truth)[0] < 0.004              # measured 0.09 cm


def test_column_readout_profile(tmp_path, db_path):
    # A phone that saved its frame rotated: the rolling shutter runs along u.
    profile = default_profile(readout_axis="columns")
    truth = simulate_to_files(tmp_path / "cols.jpg", PAPER_LAMPS, profile, 3100.0, (0.5, -0.3, 0.5),
                              pitch=math.radians(-12), roll=math.radians(8), azimuth=1.0, seed=31)
    assert all(l["in_frame"] == "full" for l in truth["lamps"])
    fix = locate(tmp_path / "cols.jpg", db_path, profile)
    assert fix.status == "ok" and sorted(r.id for r in fix.lamps) == [17, 42]
    assert pose_errors(fix, truth)[0] < 0.01               # measured 0.27 cm
    # Read with a row-readout profile the stripes run the other way: no fix (and no confident
    # wrong one), and the reason names the axis to set.
    wrong = locate(tmp_path / "cols.jpg", db_path, PROFILE)
    assert wrong.status == "readout_axis_mismatch" and wrong.to_json()["position_m"] is None
    assert "set readout_axis to columns" in wrong.message


# ---------------------------------------------------------------- focal length

@pytest.fixture(scope="module")
def fronto_frame(tmp_path_factory):
    path = tmp_path_factory.mktemp("fronto") / "fronto.jpg"
    return str(path), render_jpeg(path, PAPER_LAMPS, 3050.0, (0.3, 0.1, 0.5), np.radians([0, 0, 25]), seed=11)


def test_fronto_parallel_without_focal_is_honest(fronto_frame, db_path):
    path, truth = fronto_frame
    fix = locate(path, db_path, PROFILE)
    # Straight up, the image is a scaled copy of the ceiling: f and height are not observable.
    assert fix.status == "focal_unobservable" and fix.focal_source == "unobservable"
    out = fix.to_json()
    assert out["position_m"] is None and out["euler_deg"] is None and out["focal_px"] is None
    assert sorted(l["id"] for l in out["lamps"]) == [17, 42]


def test_fronto_parallel_with_a_focal_prior(fronto_frame, db_path):
    path, truth = fronto_frame
    profile = dataclasses.replace(PROFILE, focal_px_prior=(3050.0 * 1.01, 60.0))
    fix = locate(path, db_path, profile)
    assert fix.status == "ok" and fix.focal_source == "prior"
    assert fix.focal_input == {"kind": "prior", "from": "profile.focal_px_prior", "value_px": 3050.0 * 1.01,
                               "sigma_px": 60.0}
    err = fix.position_m - truth["camera"]["position_m"]
    assert np.hypot(err[0], err[1]) < 0.003                 # measured 0.06 cm
    # f is the prior (1 % long), so the 2 m height is 1 % long and the camera 2 cm low; the fit
    # adds 0.01 cm (measured -2.01 cm).
    assert fix.focal_px == pytest.approx(3050.0 * 1.01, rel=1e-4)
    assert err[2] == pytest.approx(-0.02, abs=0.003)


def test_known_focal_argument_is_used(fronto_frame, db_path):
    path, truth = fronto_frame
    fix = locate(path, db_path, PROFILE, focal_px=3050.0)
    assert fix.status == "ok" and fix.focal_source == "known" and fix.focal_px == 3050.0
    assert np.linalg.norm(fix.position_m - truth["camera"]["position_m"]) < 0.003     # measured 0.064 cm


# ---------------------------------------------------------------- database consistency

@pytest.mark.parametrize("solver", ["default", "paper"])
def test_moved_lamp_in_database_is_an_error_not_a_fix(good_frame, tmp_path, solver):
    path, _ = good_frame
    db = make_db(tmp_path / "moved.db", [(17, (0.0, 0.0, 2.5)), (42, (0.8, 0.0, 2.5))])   # 42 moved 20 cm
    fix = locate(path, db, PROFILE, solver=solver)
    assert fix.status == "lamp_distance_mismatch", fix.message
    out = fix.to_json()
    assert out["position_m"] is None and "rejected_pose" in out
    assert out["lamp_distance_error_m"] == pytest.approx(0.2, abs=0.01)       # the 20 cm move


def test_surveyed_lamps_in_the_database_narrow_the_focal_sigma(good_frame, db_path, tmp_path):
    """The simulated lamps hang level at their database positions; a database that says so
    (survey 0.5 mm, tilt 0.02 deg) must reach the solver and tighten f, still covering the truth."""
    path, truth = good_frame
    surveyed = tmp_path / "surveyed.db"
    with LampDB(surveyed) as db:
        for lamp_id, pos in [(17, (0.0, 0.0, 2.5)), (42, (0.6, 0.0, 2.5))]:
            db.add(Lamp(lamp_id, pos, 0.0875, survey_sigma_m=0.0005, tilt_sigma_deg=0.02))
    default, tight = locate(path, db_path, PROFILE), locate(path, str(surveyed), PROFILE)
    assert default.ok and tight.ok
    assert tight.sigma_focal_px < 0.15 * default.sigma_focal_px      # measured 0.048 (2.6 vs 56 px)
    assert abs(tight.focal_px - truth["focal_px"]) < 4 * tight.sigma_focal_px


def test_swapped_ids_among_three_lamps_are_an_error(tmp_path):
    # (With exactly two equal lamps a swap is a 180 deg turn of the room: undetectable.)
    lamps = [SimLamp(17, (0.0, 0.0, 2.5)), SimLamp(42, (0.6, 0.0, 2.5)), SimLamp(77, (0.0, 0.45, 2.5))]
    db = make_db(tmp_path / "swapped.db", [(17, (0.0, 0.0, 2.5)), (42, (0.0, 0.45, 2.5)), (77, (0.6, 0.0, 2.5))])
    render_jpeg(tmp_path / "three.jpg", lamps, 3100.0, (0.2, 0.2, 0.5), np.radians([-6, 4, 0]), seed=8)
    fix = locate(tmp_path / "three.jpg", db, PROFILE)
    assert fix.status in ("lamp_distance_mismatch", "residual_too_high"), fix.status
    assert fix.to_json()["position_m"] is None


# ---------------------------------------------------------------- bad input, through the CLI

def _cli(capsys, *argv):
    code = cli_main(["locate", *map(str, argv)])
    out = capsys.readouterr().out
    return code, [json.loads(line) for line in out.splitlines() if line.strip()]


@pytest.fixture(scope="module")
def bad_inputs(tmp_path_factory, good_frame):
    """name -> (image path, expected status)."""
    d = tmp_path_factory.mktemp("bad")
    good = open(good_frame[0], "rb").read()
    (d / "unreadable.jpg").write_bytes(b"this is not a JPEG, it is a text file\n" * 10)
    (d / "truncated.jpg").write_bytes(good[:len(good) * 6 // 10])
    (d / "empty.jpg").write_bytes(b"")
    half = cv2.resize(cv2.imread(good_frame[0], cv2.IMREAD_GRAYSCALE), (2016, 1512), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(d / "small.jpg"), half)
    render_jpeg(d / "one.jpg", PAPER_LAMPS[:1], 3000.0, (0.1, 0.0, 0.5), np.radians([3, -2, 10]), seed=21)
    render_jpeg(d / "unknown.jpg", [SimLamp(17, (0.0, 0.0, 2.5)), SimLamp(99, (0.6, 0.0, 2.5))], 3000.0,
                (0.3, 0.0, 0.5), np.radians([4, 3, 0]), seed=22)
    # Camera 0.88 m left of the lamps: lamp 42 straddles the right border, a third of its
    # outline in the frame (too little to stand in for a whole lamp).
    truth = render_jpeg(d / "partial.jpg", PAPER_LAMPS, 3000.0, (-0.88, 0.0, 0.5), np.radians([3, -2, 0]), seed=23)
    assert [l["in_frame"] for l in truth["lamps"]] == ["full", "partial"]
    return {"unreadable": (d / "unreadable.jpg", "unreadable_image"),
            "truncated": (d / "truncated.jpg", "truncated_image"),
            "empty": (d / "empty.jpg", "empty_image"),
            "missing": (d / "missing.jpg", "image_not_found"),
            "wrong_size": (d / "small.jpg", "image_size_mismatch"),
            "one_lamp": (d / "one.jpg", "one_lamp_only"),
            "unknown_id": (d / "unknown.jpg", "unknown_lamp_ids"),
            "partly_outside": (d / "partial.jpg", "lamps_partly_outside")}


@pytest.mark.parametrize("case", ["unreadable", "truncated", "empty", "missing", "wrong_size", "one_lamp",
                                  "unknown_id", "partly_outside"])
def test_bad_input_gives_its_status_and_exit_1(case, bad_inputs, db_path, camera_json, capsys):
    path, status = bad_inputs[case]
    code, out = _cli(capsys, path, "--db", db_path, "--camera", camera_json)
    assert code == 1 and len(out) == 1
    assert out[0]["status"] == status and out[0]["message"] and out[0]["position_m"] is None


@pytest.mark.parametrize("x_m, arc", [(-0.80, (0.6, 0.75)), (-0.84, (0.5, 0.6))])
def test_a_lamp_mostly_in_the_frame_stands_in_for_a_whole_one(tmp_path, db_path, x_m, arc):
    # Lamp 42 cut by the right border with two thirds / half of its outline in the frame:
    # its arc and the whole lamp 17 give the fix (measured 0.6 / 1.5 mm, 0.014 / 0.036 deg).
    truth = render_jpeg(tmp_path / "cut.jpg", PAPER_LAMPS, 3000.0, (x_m, 0.0, 0.5), np.radians([3, -2, 0]), seed=23)
    assert [l["in_frame"] for l in truth["lamps"]] == ["full", "partial"]
    fix = locate(tmp_path / "cut.jpg", db_path, PROFILE, focal_px=3000.0)
    assert fix.status == "ok"
    cut = [r for r in fix.lamps if r.id == 42]
    assert len(cut) == 1 and cut[0].used and cut[0].partial and cut[0].outline.ok
    assert arc[0] <= visible_arc(cut[0].fit.conic_image, PROFILE.width, PROFILE.height) < arc[1]
    position_error, angle_error, _ = pose_errors(fix, truth)
    assert position_error < 0.004 and angle_error < 0.1


def test_without_a_pose_every_lamp_is_still_reported(bad_inputs, db_path, camera_json, capsys):
    code, (out,) = _cli(capsys, bad_inputs["unknown_id"][0], "--db", db_path, "--camera", camera_json)
    assert code == 1 and out["status"] == "unknown_lamp_ids" and "99" in out["message"]
    by_id = {l["id"]: l for l in out["lamps"]}
    assert set(by_id) == {17, 99}
    assert by_id[17]["in_database"] is True and by_id[99]["in_database"] is False
    assert not any(l["used"] for l in out["lamps"])
    for lamp in out["lamps"]:
        # 0.0875 m at 2 m with f = 3000 px: 131 px, a little more off-axis (measured 129.7-134.6)
        assert 128 < lamp["ellipse"]["semi_axes_px"][1] <= lamp["ellipse"]["semi_axes_px"][0] < 137
        assert lamp["decode"]["reason"] is None
    assert out["row_time_us"] == pytest.approx(11.0, rel=1e-4)        # measured 11.0001
    # The partial lamp is listed with its flag and the decoder's reason.
    code, (out,) = _cli(capsys, bad_inputs["partly_outside"][0], "--db", db_path, "--camera", camera_json)
    partial = [l for l in out["lamps"] if l["partial"]]
    assert len(partial) == 1 and "partial" in partial[0]["flags"] and partial[0]["decode"] is not None


def test_wrong_row_time_in_profile_is_decode_failed(good_frame, db_path):
    profile = default_profile(row_time_us=20.0)       # the phone reads out at 11 us
    fix = locate(good_frame[0], db_path, profile)
    assert fix.status == "decode_failed"
    assert all(r.id is None and r.decode.reason for r in fix.lamps) and len(fix.lamps) == 2


def test_array_input_without_lamps(db_path):
    fix = locate(np.full((3024, 4032), 18, np.uint8), db_path, PROFILE)
    assert fix.status == "no_lamps_found" and fix.lamps == [] and fix.timing_ms["total"] >= 0


def test_bad_camera_db_and_usage_exit_codes(tmp_path, good_frame, db_path, camera_json, capsys):
    bad_camera = tmp_path / "camera.json"
    bad_camera.write_text(json.dumps({**profile_to_dict(PROFILE), "row_time_us": -1}))
    assert cli_main(["locate", good_frame[0], "--db", db_path, "--camera", str(bad_camera)]) == 3
    assert "row_time_us" in capsys.readouterr().err
    # A directory or a non-UTF-8 file given as --camera: exit 3 with the reason (were tracebacks).
    latin1 = tmp_path / "latin1.json"
    latin1.write_bytes(json.dumps({**profile_to_dict(PROFILE), "name": "caf\u00e9"}, ensure_ascii=False)
                       .encode("latin-1"))
    for camera, reason in ((tmp_path, "is a directory"), (latin1, "not a UTF-8 text file")):
        assert cli_main(["locate", good_frame[0], "--db", db_path, "--camera", str(camera)]) == 3
        err = capsys.readouterr().err
        assert err.startswith(f"vlp locate: bad --camera file: {camera}: {reason}") and "Traceback" not in err
    assert cli_main(["locate", good_frame[0], "--db", str(tmp_path / "nope.db"), "--camera", camera_json]) == 8
    not_a_db = tmp_path / "text.db"
    not_a_db.write_text("not sqlite")
    assert cli_main(["locate", good_frame[0], "--db", str(not_a_db), "--camera", camera_json]) == 8
    assert "bad --db" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        cli_main(["locate", good_frame[0], "--camera", camera_json])      # no --db
    assert e.value.code == 2


# ---------------------------------------------------------------- CLI output and annotation

def test_json_lines_and_annotation_for_several_images(accuracy_frames, bad_inputs, db_path, camera_json,
                                                      tmp_path, capsys):
    assert SUBCOMMANDS["locate"][0] == "receiver.cli.locate"
    good, _ = accuracy_frames[1]
    one, _ = bad_inputs["one_lamp"]
    empty, _ = bad_inputs["empty"]
    pattern = str(tmp_path / "ann" / "{stem}.annotated.png")
    (tmp_path / "ann").mkdir()
    code, out = _cli(capsys, good, one, empty, "--db", db_path, "--camera", camera_json, "--annotate", pattern)
    assert code == 1
    assert [o["status"] for o in out] == ["ok", "one_lamp_only", "empty_image"]
    ok = out[0]
    assert len(ok["position_m"]) == 3 and set(ok["euler_deg"]) == {"pitch", "roll", "azimuth"}
    assert ok["focal_source"] == "estimated" and ok["sigma"]["position_m"][0] > 0
    assert np.allclose(np.array(ok["R_world_from_camera"]) @ np.array(ok["R_world_from_camera"]).T,
                       np.eye(3), atol=1e-5)
    assert out[2]["annotation"] == {"path": None, "error": "no image to draw on"}
    original = cv2.imread(good)
    for o in out[:2]:
        png = cv2.imread(o["annotation"]["path"], cv2.IMREAD_UNCHANGED)
        assert png is not None and png.shape == (3024, 4032, 3)
        assert open(o["annotation"]["path"], "rb").read(8) == b"\x89PNG\r\n\x1a\n"
        b, g, r = (png[..., k].astype(int) for k in range(3))
        coloured = (np.abs(g - r) > 60) | (np.abs(g - b) > 60)
        assert np.count_nonzero(coloured) > 5000         # outlines and text were drawn
    png = cv2.imread(out[0]["annotation"]["path"])
    green = (png[..., 1].astype(int) - png[..., 2] > 100) & (png[..., 1].astype(int) - png[..., 0] > 100)
    # The used lamps are outlined in green near their fitted ellipses.
    for lamp in ok["lamps"]:
        u, v = lamp["ellipse"]["centre_px"]
        a = lamp["ellipse"]["semi_axes_px"][0]
        box = green[int(v - a - 20):int(v + a + 20), int(u - a - 20):int(u + a + 20)]
        assert np.count_nonzero(box) > 500
    assert np.count_nonzero(np.abs(original.astype(int) - png).sum(axis=2)) > 5000


def test_photos_with_the_same_name_get_their_own_annotations(accuracy_frames, db_path, camera_json,
                                                             tmp_path, capsys):
    # a/photo.jpg and b/photo.jpg (two phones' folders): one <stem>.png each would overwrite the
    # first annotation with the second and name that one file in both JSON lines.
    photos = []
    for folder, (frame, _) in zip("ab", accuracy_frames[:2]):
        (tmp_path / folder).mkdir()
        photos.append(tmp_path / folder / "photo.jpg")
        photos[-1].write_bytes(open(frame, "rb").read())
    out_dir = tmp_path / "ann"
    code, out = _cli(capsys, *photos, "--db", db_path, "--camera", camera_json, "--annotate", out_dir)
    assert code == 0 and [o["status"] for o in out] == ["ok", "ok"]
    paths = [o["annotation"]["path"] for o in out]
    assert paths == [str(out_dir / "a_photo.png"), str(out_dir / "b_photo.png")]
    assert sorted(p.name for p in out_dir.iterdir()) == ["a_photo.png", "b_photo.png"]
    # Each annotation is drawn on its own photo: outside the overlay it is that photo's pixels.
    grays = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE).astype(int) for p in photos]
    for k, path in enumerate(paths):
        drawn = cv2.cvtColor(cv2.imread(path), cv2.COLOR_BGR2GRAY).astype(int)
        same = [np.mean(np.abs(drawn - g) <= 2) for g in grays]
        assert same[k] > 0.8 and same[k] > same[1 - k] + 0.05, same


def test_annotation_names_are_distinct():
    from receiver.cli.locate import annotation_paths, annotation_stems
    assert annotation_stems(["a/photo.jpg", "b/photo.jpg", "c.jpg"]) == ["a_photo", "b_photo", "c"]
    # The same photo twice, or stems differing only in case: a counter.
    assert annotation_stems(["x.jpg", "x.jpg", "X.JPG"]) == ["x", "x-2", "X-3"]
    # A folder-prefixed name that another photo already has; equal folder names.
    assert annotation_stems(["a/photo.jpg", "b/photo.jpg", "a_photo.jpg"]) == ["a_photo", "b_photo", "a_photo-2"]
    assert annotation_stems(["p/a/photo.jpg", "q/a/photo.jpg"]) == ["photo", "photo-2"]
    assert annotation_paths("out/{stem}.ann.png", ["a/photo.jpg", "b/photo.jpg"]) == [
        Path("out/a_photo.ann.png"), Path("out/b_photo.ann.png")]
    assert annotation_paths("one.png", ["a/photo.jpg"]) == [Path("one.png")]      # one image: as given


def test_an_annotation_may_not_overwrite_an_input_image(good_frame, db_path, camera_json, tmp_path, capsys):
    photo = tmp_path / "photo.png"
    photo.write_bytes(cv2.imencode(".png", cv2.imread(good_frame[0], cv2.IMREAD_GRAYSCALE))[1].tobytes())
    before = photo.read_bytes()
    assert cli_main(["locate", str(photo), "--db", db_path, "--camera", camera_json,
                     "--annotate", str(tmp_path / "{stem}.png")]) == 2
    assert "would overwrite an input image" in capsys.readouterr().err
    assert photo.read_bytes() == before


def test_unwritable_annotation_is_exit_5_with_the_fix_still_printed(good_frame, db_path, camera_json,
                                                                   tmp_path, capsys):
    target = tmp_path / "no_such_dir" / "out.png"
    code, (out,) = _cli(capsys, good_frame[0], "--db", db_path, "--camera", camera_json, "--annotate", target)
    assert code == 5 and out["status"] == "ok" and out["annotation"]["path"] is None
    assert "cannot write" in out["annotation"]["error"] and not target.exists()


def test_single_image_json_and_exit_0(good_frame, db_path, camera_json, capsys):
    code, out = _cli(capsys, good_frame[0], "--db", db_path, "--camera", camera_json, "--solver", "paper")
    assert code == 0 and len(out) == 1 and out[0]["status"] == "ok" and out[0]["solver"] == "paper"
    assert set(out[0]["timing_ms"]) == set(STAGES)


def test_annotation_scales_with_the_image(good_frame, db_path):
    fix = locate(good_frame[0], db_path, PROFILE, keep_image=True)
    big = draw(fix.gray, fix)
    small_gray = cv2.resize(fix.gray, (1008, 756), interpolation=cv2.INTER_AREA)
    small = draw(small_gray, fix)                 # same fix, a quarter-size canvas
    changed_big = np.count_nonzero(np.any(big != cv2.cvtColor(fix.gray, cv2.COLOR_GRAY2BGR), axis=2))
    changed_small = np.count_nonzero(np.any(small != cv2.cvtColor(small_gray, cv2.COLOR_GRAY2BGR), axis=2))
    # Line widths and text grow with the canvas: the drawn share of the frame stays the same
    # (measured ratio 0.985; a fixed-size overlay would cover 1/16 of the share at 4x the width).
    ratio = (changed_big / big.shape[0] / big.shape[1]) / (changed_small / small.shape[0] / small.shape[1])
    assert 0.6 < ratio < 1.6


def _with_exif(jpeg: bytes, *, orientation: int | None = None, f35_mm: int | None = None) -> bytes:
    """``jpeg`` with a minimal EXIF block inserted after the SOI marker (little-endian TIFF:
    IFD0 with the Orientation tag and/or a pointer to an Exif IFD holding only
    FocalLengthIn35mmFilm)."""
    import struct
    n0 = (orientation is not None) + (f35_mm is not None)
    exif_ifd_offset = 8 + 2 + 12 * n0 + 4
    ifd0 = struct.pack("<H", n0)
    if orientation is not None:
        ifd0 += struct.pack("<HHIHH", 0x0112, 3, 1, orientation, 0)
    if f35_mm is not None:
        ifd0 += struct.pack("<HHII", 0x8769, 4, 1, exif_ifd_offset)
    tiff = b"II*\x00" + struct.pack("<I", 8) + ifd0 + struct.pack("<I", 0)
    if f35_mm is not None:
        tiff += struct.pack("<H", 1) + struct.pack("<HHIHH", 0xA405, 3, 1, f35_mm, 0) + struct.pack("<I", 0)
    payload = b"Exif\x00\x00" + tiff
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload + jpeg[2:]


def test_exif_focal_length_is_the_last_fallback(fronto_frame, db_path, tmp_path):
    path, truth = fronto_frame
    f35 = round(3050.0 / math.hypot(4032, 3024) * math.hypot(36, 24))      # 26 mm: 0.7 % off
    tagged = tmp_path / "exif.jpg"
    tagged.write_bytes(_with_exif(open(path, "rb").read(), f35_mm=f35))
    fix = locate(tagged, db_path, PROFILE)
    assert fix.focal_input["kind"] == "prior" and fix.focal_input["from"] == "exif:FocalLengthIn35mmFilm"
    assert fix.status == "ok" and fix.focal_source == "prior"
    err = fix.position_m - truth["camera"]["position_m"]
    # f is the EXIF prior (26 mm: 0.7 % short), so the height is 0.7 % short: the camera
    # 1.4 cm high (measured +1.39 cm; horizontal 0.06 cm).
    assert fix.focal_px == pytest.approx(f35 / math.hypot(36, 24) * math.hypot(4032, 3024), rel=1e-3)
    assert np.hypot(err[0], err[1]) < 0.003
    assert err[2] == pytest.approx(-2.0 * (fix.focal_px / 3050.0 - 1), abs=0.003)
    # A profile prior wins over EXIF.
    profile = dataclasses.replace(PROFILE, focal_px_prior=(3050.0, 30.0))
    assert locate(tagged, db_path, profile).focal_input["from"] == "profile.focal_px_prior"


# ---------------------------------------------------------------- stored raster, readout direction, gamma

def _same_fix(a: dict, b: dict) -> bool:
    """Two fixes (JSON form) agree exactly, apart from the file name and the timings."""
    drop = ("source", "timing_ms", "annotation")
    return {k: v for k, v in a.items() if k not in drop} == {k: v for k, v in b.items() if k not in drop}


@pytest.mark.parametrize("orientation", [3, 6, 8])
def test_exif_orientation_tag_changes_nothing(good_frame, db_path, camera_json, tmp_path, capsys, orientation):
    # A portrait or upside-down shot of one phone: the same stored raster (the sensor's), only
    # the tag differs.  One profile serves both, and the pose is in the sensor's camera frame.
    path, truth = good_frame
    tagged = tmp_path / f"tagged{orientation}.jpg"
    tagged.write_bytes(_with_exif(open(path, "rb").read(), orientation=orientation))
    shown = cv2.imread(str(tagged), cv2.IMREAD_GRAYSCALE)          # a viewer applies the tag
    stored = load_image(tagged)
    assert stored.shape == (3024, 4032)
    assert shown.shape != stored.shape or not np.array_equal(shown, stored)
    fix = locate(tagged, db_path, PROFILE)
    assert fix.status == "ok" and fix.image_size == (4032, 3024), fix.message
    assert _same_fix(fix.to_json(), locate(path, db_path, PROFILE).to_json())
    assert pose_errors(fix, truth)[0] < 0.003               # measured 0.057 cm
    # The annotation is drawn on the stored raster, where the JSON's pixel coordinates are.
    png = tmp_path / "annotated.png"
    code, (out,) = _cli(capsys, tagged, "--db", db_path, "--camera", camera_json, "--annotate", png)
    assert code == 0 and _same_fix(out, fix.to_json())
    assert cv2.imread(str(png)).shape == (3024, 4032, 3)


def test_a_profile_of_the_displayed_raster_is_a_size_mismatch(good_frame, db_path, tmp_path):
    # What `vlp camera init` used to write for a portrait photo: the displayed size.
    path, _ = good_frame
    tagged = tmp_path / "portrait.jpg"
    tagged.write_bytes(_with_exif(open(path, "rb").read(), orientation=6))
    fix = locate(tagged, db_path, default_profile(3024, 4032, readout_axis="columns"))
    assert fix.status == "image_size_mismatch"
    assert "its transpose: vlp reads the stored raster, ignoring the EXIF orientation" in fix.message


def test_readout_reversed_profile_for_pixels_turned_when_saved(good_frame, db_path, tmp_path):
    # Software turned the pixels by 180 deg and dropped the tag.  That is the camera turned by
    # 180 deg about its optical axis (the principal point is the image centre) with a readout
    # running bottom to top.
    path, truth = good_frame
    turned = tmp_path / "turned.jpg"
    cv2.imwrite(str(turned), cv2.rotate(load_image(path), cv2.ROTATE_180), [cv2.IMWRITE_JPEG_QUALITY, 95])
    fix = locate(turned, db_path, dataclasses.replace(PROFILE, readout_reversed=True))
    assert fix.status == "ok" and sorted(r.id for r in fix.lamps if r.used) == [17, 42], fix.message
    R_turned = np.array(truth["camera"]["R_world_from_camera"]) @ np.diag([-1.0, -1.0, 1.0])
    turned_truth = {**truth, "camera": {**truth["camera"], "R_world_from_camera": R_turned.tolist()}}
    position_error, angle_error, _ = pose_errors(fix, turned_truth)
    assert position_error < 0.005 and angle_error < 0.04    # measured 0.11 cm, 0.009 deg
    # A forward profile sees every frame backwards: no ID decodes.
    assert locate(turned, db_path, PROFILE).status == "decode_failed"


@pytest.fixture(scope="module")
def gamma_frame(tmp_path_factory):
    """A frame whose JPEG carries a display gamma of 2.2."""
    path = tmp_path_factory.mktemp("gamma") / "gamma.jpg"
    simulate_to_files(path, PAPER_LAMPS, PROFILE, 3000.0, (0.2, 0.1, 0.5), pitch=math.radians(8),
                      roll=math.radians(-6), azimuth=0.3, seed=41, options=RenderOptions(gamma=2.2))
    return str(path)


def test_profile_gamma_is_used_unless_the_argument_overrides_it(gamma_frame, db_path):
    encoded = dataclasses.replace(PROFILE, gamma=2.2)
    by_profile = locate(gamma_frame, db_path, encoded)
    assert by_profile.status == "ok", by_profile.message
    lamps = [r for r in by_profile.lamps if r.signal == "ook"]        # the clutter is not_blinking
    assert len(lamps) == 2 and all(r.decode.residual < 0.01 for r in lamps)   # linearised: clean decodes
    assert _same_fix(by_profile.to_json(), locate(gamma_frame, db_path, PROFILE, gamma=2.2).to_json())
    linear = locate(gamma_frame, db_path, PROFILE).to_json()
    assert _same_fix(locate(gamma_frame, db_path, encoded, gamma=1.0).to_json(), linear)
    assert not _same_fix(by_profile.to_json(), linear)


def test_cli_gamma_from_the_profile_file(gamma_frame, db_path, camera_json, tmp_path, capsys):
    encoded = tmp_path / "encoded.json"
    save_profile(dataclasses.replace(PROFILE, gamma=2.2), encoded)
    runs = {}
    for name, camera, flag in [("profile", encoded, []), ("flag", camera_json, ["--gamma", 2.2]),
                               ("override", encoded, ["--gamma", 1]), ("linear", camera_json, [])]:
        runs[name] = _cli(capsys, gamma_frame, "--db", db_path, "--camera", camera, *flag)[1][0]
    assert runs["profile"]["status"] == "ok"
    assert _same_fix(runs["profile"], runs["flag"]) and _same_fix(runs["override"], runs["linear"])
    assert not _same_fix(runs["profile"], runs["linear"])
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**profile_to_dict(PROFILE), "gamma": -1}))
    assert cli_main(["locate", gamma_frame, "--db", db_path, "--camera", str(bad)]) == 3
    assert "gamma (the JPEGs' display gamma, 1.0 = linear) must be a positive number, got -1" \
        in capsys.readouterr().err
