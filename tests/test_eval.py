"""Smoke runs of every `vlp eval` experiment (--quick), the bench, the CLI, and the pieces of
the evaluation that could silently lie: the paper's per-point averaging, the Wilson interval,
the crop rendering used by the decode experiment, the lamp tilt option of the simulator, and the
Cramér-Rao bound against a Monte Carlo of the estimator it bounds."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from receiver import simulate
from receiver.geometry.attitude import rotation_from_euler
from receiver.cli import main
from receiver.eval import common as C
from receiver.eval import bound, decode, focal, static

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def reports(tmp_path_factory):
    """Every experiment once, quick, through the CLI, into one reports directory."""
    out = tmp_path_factory.mktemp("reports")
    codes = {}
    for name in ("static", "posture", "focal", "decode", "dynamic", "latency", "calibrated", "third_lamp"):
        codes[name] = main(["eval", name, "--out", str(out / name), "--quick", "--workers", "2", "--seed", "3"])
    return out, codes


def _png_ok(path: Path) -> bool:
    img = cv2.imread(str(path))
    return img is not None and img.shape[0] > 100 and img.shape[1] > 100 and img.std() > 1


def _summary(out: Path, name: str) -> dict:
    return json.loads((out / name / "summary.json").read_text())


@pytest.mark.parametrize("name,pngs", [
    ("static", ["sample.png", "error_map.png", "cdf.png", "horizontal.png"]),
    ("posture", ["sample.png", "angle_errors.png", "cdf.png"]),
    ("focal", ["sample.png", "focal_vs_tilt.png", "lamp_tilt_ablation.png"]),
    ("decode", ["sample.png", "decode_accuracy.png"]),
    ("dynamic", ["sample.png", "track.png", "error_along_track.png"]),
    ("latency", ["sample.png", "latency.png"]),
    ("calibrated", ["sample.png", "error_map.png", "cdf.png"]),
    ("third_lamp", ["sample.png", "error_map.png", "angle_cdf.png"]),
])
def test_experiment_outputs(reports, name, pngs):
    out, codes = reports
    assert codes[name] == 0
    for png in pngs:
        assert _png_ok(out / name / png), png
    text = (out / name / "report.md").read_text()
    assert "--seed 3" in text and "Quick run" in text
    if name not in ("decode", "calibrated"):
        assert "paper method" in text and "ours" in text
    assert "Realism" in text and "k1 k2 p1 p2 k3" in text


def _consistent(stats: dict, frames: int, failed: int) -> None:
    assert stats["n"] + failed == frames
    if stats["n"]:
        assert 0 <= stats["min"] <= stats["median"] <= stats["max"] < 5.0


def test_static_numbers(reports):
    out, _ = reports
    s = _summary(out, "static")
    assert s["frames"] == 3
    finite = 0
    for name in (C.PAPER, C.OURS):
        v = s["solvers"][name]
        _consistent(v["frame_e3d_m"], 3, v["failed_frames"])
        finite += v["frame_e3d_m"]["n"]
        assert len(s["points"][name]) == 3
    assert finite > 0          # at least one solver produced a fix on the quick grid
    records = json.loads((out / "static" / "records.json").read_text())
    assert all(set(r["variants"]) == {C.PAPER, C.OURS, C.OURS_PRIOR} for r in records)
    # The paper's method always returns a pose; its frame errors are real numbers.
    assert s["solvers"][C.PAPER]["frame_e3d_m"]["n"] >= 1


def test_posture_focal_dynamic_numbers(reports):
    out, _ = reports
    p = _summary(out, "posture")
    for name in (C.PAPER, C.OURS):
        for sweep in ("pitch", "roll", "azimuth"):
            v = p["solvers"][name][sweep]
            o = v["overall_deg"]
            assert o["n"] + v["failed"] == v["frames"] > 0
            if o["n"]:
                assert 0 <= o["mean"] < 180
    f = _summary(out, "focal")
    assert set(f["solvers"]) == {C.PAPER, C.OURS, C.OURS_PRIOR}
    assert set(f["ablation"]) == {f"{label}|{n}" for label in list(focal.ABLATIONS) + [focal.MAIN_LABEL]
                                  for n in (C.PAPER, C.OURS)}
    d = _summary(out, "dynamic")
    assert d["frames"] == 3 and set(d["solvers"]) == {C.PAPER, C.OURS, "ours-2", C.OURS_PRIOR, C.OURS_CALIBRATED}
    for v in d["solvers"].values():
        _consistent(v["e3d_m"], 3, v["failed"])


def test_decode_numbers(reports):
    out, _ = reports
    s = _summary(out, "decode")
    o = s["overall"]
    assert o["frames"] == 12                      # 6 points x 2 frames
    assert 0 <= o["ci95"][0] <= o["rate"] <= o["ci95"][1] <= 1
    assert s["full_frame_check"]["frames"] == 1
    records = json.loads((out / "decode" / "records.json").read_text())
    assert all(len(r["lamps"]) == 2 for r in records)     # both lamps whole in every crop


def test_latency_numbers(reports):
    out, _ = reports
    s = _summary(out, "latency")
    for name in (C.PAPER, C.OURS):
        m = s["median_ms"][name]
        assert all(np.isfinite(m[k]) and m[k] > 0 for k in ("decode_jpeg", "detect", "ellipse", "decode_id", "solve"))
        assert m["pipeline"] >= m["detect"] + m["ellipse"]
        assert s["solver_only_ms"][name]["n"] >= 20
    assert set(s["solver_phase_median_ms"][C.OURS]) == {"search", "refine"}


def test_readme_headline_table(reports):
    out, _ = reports
    readme = (out / "README.md").read_text()
    assert "7.91" in readme and "16.08" in readme and "1.58" in readme and "182" in readme
    assert "(quick)" in readme
    for name in ("static", "posture", "focal", "decode", "dynamic", "latency", "calibrated", "third_lamp"):
        assert f"({name}/report.md)" in readme
    assert main(["eval", "summary", "--out", str(out)]) == 0


def test_cli_exit_codes(tmp_path):
    with pytest.raises(SystemExit) as e:
        main(["eval", "nosuch", "--out", str(tmp_path)])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        main(["eval", "static"])                            # --out is required
    assert e.value.code == 2
    assert main(["eval", "static", "--out", str(tmp_path / "x"), "--workers", "0"]) == 3
    a_file = tmp_path / "file"
    a_file.write_text("")
    assert main(["eval", "static", "--out", str(a_file), "--quick"]) == 3
    assert not (tmp_path / "x").exists()


def test_bench_quick(tmp_path):
    out = tmp_path / "bench.json"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "bench.py"), "--quick", "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "ours/paper" in r.stdout
    data = json.loads(out.read_text())
    for stage in ("detect", "solve", "pipeline", "solver_alone"):
        st = data["stages_ms"][stage]
        assert st["paper_median"] > 0 and st["ours_median"] > 0
        assert st["ours_over_paper"] == pytest.approx(st["ours_median"] / st["paper_median"])
    # Our solver's phases (focal search, MAP fit) are parts of its total.
    phases = data["solver_phases_ms"]
    assert set(phases) == {"search", "refine"} and all(t > 0 for t in phases.values())
    assert sum(phases.values()) <= 1.2 * data["stages_ms"]["solver_alone"]["ours_median"]


# ---------------------------------------------------------------- the pieces


def _rec(point, truth, est, ok=True):
    return {"tags": {"point": point}, "truth": {"position_m": truth, "euler_rad": [0, 0, 0], "focal_px": 3000.0},
            "variants": {"x": {"ok": ok, "position_m": est, "euler_rad": [0, 0, 0], "focal_px": 3000.0}}}


def test_per_point_error_is_the_error_of_the_mean_position():
    # Two fixes 10 cm either side of the truth average to the truth (the paper's averaging),
    # while each frame is 10 cm off; a failed frame is left out of the mean.
    recs = [_rec(0, [0, 0, 0], [0.1, 0, 0]), _rec(0, [0, 0, 0], [-0.1, 0, 0]),
            _rec(0, [0, 0, 0], [float("nan")] * 3, ok=False), _rec(1, [1, 0, 0], [1, 0, 0.05])]
    pts = static.per_point(recs, "x")
    assert pts[0]["e3d"] == pytest.approx(0.0, abs=1e-12)
    assert pts[0]["n_ok"] == 2 and pts[0]["n"] == 3
    assert pts[0]["frame_e3d_median"] == pytest.approx(0.1)
    assert pts[1]["e3d"] == pytest.approx(0.05) and pts[1]["ez"] == pytest.approx(0.05)


def test_wilson_interval():
    lo, hi = C.wilson(100, 100)
    assert hi == pytest.approx(1.0) and lo == pytest.approx(0.963, abs=1e-3)     # 3.84 / (100 + 3.84)
    lo, hi = C.wilson(50, 100)
    assert lo == pytest.approx(0.404, abs=1e-3) and hi == pytest.approx(0.596, abs=1e-3)


def test_crop_profile_sees_the_same_rays():
    """The decode experiment's window is the same camera: every lamp outline lands at the full
    frame's pixels minus the window offset, lens distortion included."""
    realism = C.Realism()
    inst = C.make_installation(C.PAPER_LAMPS, realism, 0)
    R = rotation_from_euler(math.radians(25), math.radians(-10), 0.7)
    pos = (0.3, -0.9, 0.75)
    assert all(C.lamps_fully_in_view(inst.true_lamps, realism.true_profile(), 3100.0, pos, R))
    full = realism.true_profile()
    box = decode.crop_window(realism, inst.true_lamps, 3100.0, pos, R)
    crop = decode._crop_profile(full, box)
    for lamp in inst.true_lamps:
        outlines = []
        for prof in (full, crop):
            K = prof.K(3100.0)
            g = simulate.lamp_geometry(lamp, K, pos, R)
            outlines.append(simulate.distort_points(simulate.ellipse_points(g["conic"], 36), K, prof.dist_coeffs()))
        np.testing.assert_allclose(outlines[1] + [box[0], box[1]], outlines[0], atol=1e-6)
        assert (outlines[1] >= 0).all() and (outlines[1][:, 0] < crop.width).all()


def test_installation_tilts_lamps_and_offsets_the_database():
    realism = C.Realism()
    inst = C.make_installation(C.PAPER_LAMPS, realism, 5)
    for x in inst.summary():
        assert 0 < x["tilt_deg"] <= realism.lamp_tilt_max_deg + 1e-9
        assert 0 < x["db_error_mm"] < 8 * 1e3 * realism.db_sigma_m
    # The tilt reaches the image: a tilted lamp's conic differs from the level one's.
    lamp = inst.true_lamps[0]
    level = simulate.SimLamp(lamp.lamp_id, lamp.centre_m, lamp.radius_m)
    K = realism.true_profile().K(3000.0)
    q_t = simulate.lamp_geometry(lamp, K, (0.3, 0.0, 0.5), np.eye(3))["axes"]
    q_l = simulate.lamp_geometry(level, K, (0.3, 0.0, 0.5), np.eye(3))["axes"]
    assert abs(q_t[0] - q_l[0]) + abs(q_t[1] - q_l[1]) > 1e-3


# ---------------------------------------------------------------- the Cramér-Rao bound

def test_bound_quick_writes_report_and_figures(tmp_path):
    assert main(["eval", "bound", "--out", str(tmp_path / "bound"), "--quick", "--workers", "1"]) == 0
    out = tmp_path / "bound"
    text = (out / "report.md").read_text()
    assert "Quick run" in text and "--seed 0" in text and "What would reach each target" in text
    for png in ("bound_vs_tilt.png", "bound_map.png"):
        assert _png_ok(out / png), png
    s = json.loads((out / "summary.json").read_text())
    assert 0.01 < s["edge_noise"]["sigma_px"] < 0.5 and 0.2 < s["edge_noise"]["lit_share"] < 1.0
    st = s["realistic"]["static"]
    assert len(st["points"]) == 3 and st["point_e3d_m"]["n"] >= 1     # a level point may have no fix


def _bound_frames(n):
    """``n`` static-grid poses tilted by more than 15 deg (f well observed), their information."""
    realism = C.Realism()
    scene = C.Scene(C.make_installation(C.PAPER_LAMPS, realism, 0), realism)
    poses = [bound._pose(j) for j in static.make_jobs(scene, 0, quick=False)[::30]]
    poses = [p for p in poses if math.hypot(p.euler_rad[0], p.euler_rad[1]) > math.radians(15)][:n]
    lamps = [(c, simulate.LAMP_RADIUS_M) for _, c in C.PAPER_LAMPS]
    return realism, poses, [bound.frame_information((p, lamps, realism)) for p in poses]


def test_bound_matches_least_squares_scatter_and_grows_with_tilt_prior():
    """Edge noise alone (lamps level, database exact): the bound on log f must equal the scatter
    of a Gauss-Newton fit on noisy edge points (a wrong Jacobian or weight shows here); with the
    tilt prior it must grow monotonically, far above the edge-noise limit at the simulated tilt."""
    realism, poses, infos = _bound_frames(4)
    sigma = 0.05
    F, _ = bound.assemble(infos[:1], 2, 1.0 / sigma ** 2)
    sd_bound = math.sqrt(bound.frame_bounds(F, bound.Setting(2, 0.0, 0.0, None))[0, 6, 6])
    pose, prof = poses[0], realism.true_profile()
    R0 = rotation_from_euler(*pose.euler_rad)
    K = prof.K(pose.focal_px)
    truth = []
    for _, c in C.PAPER_LAMPS:
        c = np.asarray(c, float)
        q = simulate.lamp_geometry(simulate.SimLamp(0, tuple(c)), K, pose.position_m, R0)["conic"]
        pts = bound.row_crossings(q)
        grad = np.column_stack([pts, np.ones(len(pts))]) @ q[:, :2]
        truth.append((c, pts, grad / np.linalg.norm(grad, axis=1, keepdims=True)))
    rng = np.random.default_rng(4)
    logf = []
    for _ in range(40):
        data = [(c, pts + sigma * rng.standard_normal(len(pts))[:, None] * n) for c, pts, n in truth]
        pos, R, f = np.asarray(pose.position_m, float), R0, pose.focal_px
        for _ in range(3):                   # Gauss-Newton over the 7 pose parameters
            th = np.r_[pos, np.zeros(3), math.log(f), np.zeros(5)]
            r = np.concatenate([bound.lamp_residuals_px(th, R, c, simulate.LAMP_RADIUS_M, prof.cx, prof.cy, p)
                                for c, p in data])
            J = np.vstack([bound.lamp_jacobian(R, pos, f, c, simulate.LAMP_RADIUS_M, prof.cx, prof.cy, p)[:, :7]
                           for c, p in data])
            step = np.linalg.lstsq(J, -r, rcond=None)[0]
            pos = pos + step[:3]
            R = Rotation.from_rotvec(step[3:6]).as_matrix() @ R     # world-side, as the bound's
            f = f * math.exp(step[6])
        logf.append(math.log(f / pose.focal_px))
    assert 0.7 < np.std(logf) / sd_bound < 1.3
    # The tilt prior: monotone growth, and at the simulated tilt far above the edge-noise limit.
    F, _ = bound.assemble(infos, 2, 0.5 / sigma ** 2)
    sd = [np.sqrt(bound.frame_bounds(F, bound.Setting(2, math.radians(t), 0.003, None))[:, 6, 6])
          for t in bound.TILT_SWEEP_DEG]
    assert all((b >= a * (1 - 1e-9)).all() for a, b in zip(sd, sd[1:]))
    limit = np.sqrt(bound.frame_bounds(F, bound.Setting(2, 0.0, 0.0, None))[:, 6, 6])
    assert (sd[3] > 10 * limit).all()


def test_calibrated_numbers(reports):
    out, _ = reports
    s = _summary(out, "calibrated")
    assert s["focal"]["photos"] >= 3 and s["focal"]["sigma_px"] > 0
    # Four quick photos already put f within a percent (single photos: several percent).
    assert abs(s["focal"]["calibrated_px"] / s["focal"]["true_px"] - 1) < 0.01
    records = json.loads((out / "calibrated" / "records.json").read_text())
    assert all(set(r["variants"]) == {C.OURS, C.OURS_CALIBRATED} for r in records)
    assert all(r["variants"][C.OURS_CALIBRATED]["focal_source"] == "known"
               for r in records if r["variants"][C.OURS_CALIBRATED]["ok"])


def test_third_lamp_numbers(reports):
    out, _ = reports
    s = _summary(out, "third_lamp")
    assert s["frames"] == 3 and s["focal"]["photos"] >= 3
    records = json.loads((out / "third_lamp" / "records.json").read_text())
    assert all(set(r["variants"]) == {C.PAPER, C.OURS, C.OURS_CALIBRATED} for r in records)
    assert all(len(r["truth"]["in_frame"]) == 3 for r in records)
    assert 0 < abs(s["survey_rotation_deg"]) < 2       # mm of survey error over 0.6 m
    # Ours uses every whole lamp it identified; the paper's rule takes two.
    assert any(len(r["variants"][C.OURS]["used_ids"]) == 3 for r in records)
    assert all(len(r["variants"][C.PAPER]["used_ids"]) <= 2 for r in records)
    for name in (C.OURS, C.OURS_CALIBRATED):
        v = s["solvers"][name]
        _consistent(v["frame_e3d_m"], 3, v["failed_frames"])
        assert all(0 <= a < 10 for a in v["angle_mean_deg"].values() if np.isfinite(a))


@pytest.mark.parametrize("user_value", [None, "2"])
def test_cli_runs_blas_on_one_thread_unless_told(monkeypatch, tmp_path, user_value):
    # Set before numpy loads in a `vlp` process (and inherited by eval's spawned workers).
    import os
    if user_value is None:
        monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    else:
        monkeypatch.setenv("OPENBLAS_NUM_THREADS", user_value)
    assert main(["eval", "summary", "--out", str(tmp_path)]) == 0
    assert os.environ["OPENBLAS_NUM_THREADS"] == (user_value or "1")


def test_survey_rotation_is_the_turn_of_the_database_layout():
    true = [simulate.SimLamp(i, c, simulate.LAMP_RADIUS_M, (0.0, 0.0, -1.0))
            for i, c in ((1, (0.0, 0.0, 2.5)), (2, (0.6, 0.0, 2.5)), (3, (0.3, 0.6, 2.5)))]
    turn = math.radians(0.4)
    rot = np.array([[math.cos(turn), -math.sin(turn)], [math.sin(turn), math.cos(turn)]])
    shift = np.array([0.01, -0.02])
    db = [C.Lamp(l.lamp_id, np.r_[rot @ np.asarray(l.centre_m[:2]) + shift, 2.5], l.radius_m) for l in true]
    got = C.survey_rotation_rad(C.Installation(tuple(true), tuple(db)))
    assert got == pytest.approx(turn, abs=1e-12)
