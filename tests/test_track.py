"""receiver.track and `vlp track`: the motion during the readout, the filter, bad streams, the CLI."""
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from receiver import walk
from receiver.camera.profile import default_profile, load_profile, profile_to_dict
from receiver.eval.common import MemoryDB
from receiver.lampdb import Lamp, LampDB
from receiver.locate import locate
from receiver.simulate import LAMP_RADIUS_M
from receiver.track import Tracker
from receiver.track.filter import ConstantVelocity, smooth
from receiver.track.motion import Motion, correct_observation
from receiver.track import tracker as T

F = 1500.0
PROFILE = default_profile(2016, 1512, focal_px=F)
DB = MemoryDB([Lamp(i, np.array(c), LAMP_RADIUS_M) for i, c in walk.TEN_LAMPS])
VLP = [sys.executable, "-c", "import sys; from receiver import cli; sys.exit(cli.main())"]


def true_motion(w: walk.Walk, t: float) -> Motion:
    h = 1e-4
    at = lambda fn, s: fn(np.array([s]))[0]
    return Motion(at(w.centre, t), at(w.euler, t), (at(w.centre, t + h) - at(w.centre, t - h)) / (2 * h),
                  (at(w.euler, t + h) - at(w.euler, t - h)) / (2 * h))


@pytest.fixture(scope="module")
def paper_frames():
    """Eight frames of the paper's walk, each taken at rest (the stream, not the readout, under
    test), known f."""
    return list(walk.render_walk(walk.walk_by_name("paper"), walk.TEN_LAMPS, PROFILE, F, 30, n_frames=8,
                                 motion=False))


def test_undoing_the_true_motion_restores_a_turning_frame():
    w = walk.walk_by_name("turning")
    t, image, truth = next(walk.render_walk(w, walk.TEN_LAMPS, PROFILE, F, 30, frame_times_s=[0.1]))
    at_rest = locate(image, DB, PROFILE)
    m = true_motion(w, t)
    K = PROFILE.K(F)
    moved = locate(image, DB, PROFILE, adjust_observations=lambda obs: [correct_observation(o, m, K, PROFILE) for o in obs])
    assert moved.ok, moved.message
    err = np.linalg.norm(moved.position_m - truth["camera"]["position_m"])
    assert err < 0.01
    # Solved as if taken at rest, the frame either fails its residual check or is far off.
    assert not at_rest.ok or np.linalg.norm(at_rest.position_m - truth["camera"]["position_m"]) > 3 * err


def test_a_camera_at_rest_needs_no_correction(paper_frames):
    t, image, truth = paper_frames[0]
    fix = locate(image, DB, PROFILE)
    still = Motion(np.array(truth["camera"]["position_m"]), walk.truth_euler(truth), np.zeros(3), np.zeros(3))
    assert fix.observations
    for obs in fix.observations:
        same = correct_observation(obs, still, PROFILE.K(F), PROFILE)
        np.testing.assert_allclose(same.edge_points_px, obs.edge_points_px, atol=1e-6)
        np.testing.assert_allclose(same.conic_px, obs.conic_px / np.linalg.norm(obs.conic_px) * np.sign(
            same.conic_px.ravel() @ obs.conic_px.ravel()), atol=1e-9)


def test_smoothing_beats_filtering_and_coasting_grows_the_sigma():
    rng = np.random.default_rng(1)
    kf = ConstantVelocity(accel_psd=0.01, rate_sigma=1.0)
    times = np.arange(0, 3, 1 / 30)
    truth = np.column_stack([1.2 * times, 0.1 * np.sin(times), np.full_like(times, 1.2)])
    R = np.eye(3) * 0.01 ** 2
    kf.start(times[0], truth[0] + rng.normal(0, 0.01, 3), R)
    for t, p in zip(times[1:], truth[1:]):
        kf.step(t, p + rng.normal(0, 0.01, 3), R)
    filtered = np.array([s.x[:3] for s in kf.steps])
    smoothed = np.array([x[:3] for x, _ in smooth(kf.steps)])
    e_f = np.median(np.linalg.norm(filtered - truth, axis=1))
    e_s = np.median(np.linalg.norm(smoothed - truth, axis=1))
    assert e_s < 0.8 * e_f
    sig = []
    for k in range(1, 4):
        kf.step(times[-1] + k / 30)
        sig.append(np.sqrt(kf.P[0, 0]))
    assert sig[0] < sig[1] < sig[2]


def test_bad_streams_give_statuses_not_crashes(paper_frames):
    tr = Tracker(DB, PROFILE, motion_model=False)
    uses = []
    for t, image, _ in paper_frames[:4]:
        uses.append(tr.update(image, t).use)
    assert uses[0] == T.USE_STARTED and set(uses[1:]) <= {T.USE_FUSED}
    t = paper_frames[3][0]
    dark = np.zeros((PROFILE.height, PROFILE.width), np.uint8)
    coast = [tr.update(dark, t + k / 30) for k in (1, 2)]               # lamps lost
    assert [c.use for c in coast] == [T.USE_COASTING] * 2
    assert coast[0].fix.status == "no_lamps_found" and coast[1].sigma_position_m[0] > coast[0].sigma_position_m[0]
    corrupt = tr.update(None, t + 3 / 30, source="frame7.jpg")          # a frame that would not decode
    assert corrupt.use == T.USE_COASTING and corrupt.fix.status == "unreadable_image"
    back = tr.update(paper_frames[4][1], paper_frames[4][0] + 4 / 30)   # found again, later than taken
    assert back.use in (T.USE_FUSED, T.USE_OUTLIER)
    assert tr.update(paper_frames[5][1], back.t_s).use == T.USE_BAD_TIME  # a time that does not advance
    gone = tr.update(dark, back.t_s + T.MAX_COAST_S + 0.1)              # nothing for longer than the coast
    assert gone.use == T.USE_LOST and not gone.has_position
    js = [json.dumps(fr.to_json(), allow_nan=False) for fr in tr.frames]
    assert all('"track"' in line for line in js)


def test_a_jump_restarts_the_track(paper_frames):
    tr = Tracker(DB, PROFILE, motion_model=False)
    for t, image, _ in paper_frames[:3]:
        tr.update(image, t)
    far = list(walk.render_walk(walk.walk_by_name("paper"), walk.TEN_LAMPS, PROFILE, F, 30,
                                frame_times_s=[1.8, 1.833, 1.867], motion=False))
    uses = [tr.update(image, paper_frames[2][0] + (k + 1) / 30).use for k, (_, image, _) in enumerate(far)]
    assert uses == [T.USE_OUTLIER, T.USE_OUTLIER, T.USE_RESTARTED]
    assert np.linalg.norm(tr.frames[-1].position_m - far[-1][2]["camera"]["position_m"]) < 0.02


def test_trajectory_csv_round_trip_and_errors(tmp_path):
    w = walk.walk_by_name("near-level")
    csv_path = tmp_path / "traj.csv"
    walk.write_trajectory(csv_path, w, np.arange(0, 1, 0.01))
    back = walk.read_trajectory(csv_path)
    t = np.array([0.105, 0.5])
    np.testing.assert_allclose(back.centre(t), w.centre(t), atol=1e-4)
    np.testing.assert_allclose(back.euler(t), w.euler(t), atol=1e-4)
    lines = csv_path.read_text().splitlines()
    lines[3] = lines[3].replace(lines[3].split(",")[2], "north", 1)
    csv_path.write_text("\n".join(lines) + "\n")
    with pytest.raises(walk.TrajectoryError, match="line 4: y_m"):
        walk.read_trajectory(csv_path)


@pytest.fixture(scope="module")
def walk_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("walk")
    with LampDB(d / "lamps.db") as db:
        for i, c in walk.TEN_LAMPS:
            db.add(Lamp(i, np.array(c), LAMP_RADIUS_M))
    (d / "cam.json").write_text(json.dumps(profile_to_dict(PROFILE)))
    run = subprocess.run(VLP + ["simulate-walk", str(d / "walk.avi"), "--walk", "paper", "--frames", "5", "--no-motion",
                                "--db", str(d / "lamps.db")], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    return d


def test_vlp_track_on_a_video(walk_files):
    d = walk_files
    out = d / "track.jsonl"
    run = subprocess.run(VLP + ["track", str(d / "walk.avi"), "--db", str(d / "lamps.db"), "--camera",
                                str(d / "cam.json"), "--out", str(out), "--annotate-video", str(d / "ann.avi"),
                                "--no-motion-model", "--write-profile"],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    # The profile knows f: nothing to learn, and the file is left as it was.
    assert "did not fix the focal length" in run.stderr
    assert load_profile(d / "cam.json") == PROFILE
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    truth = walk.read_truth(d / "walk.avi")
    assert len(rows) == len(truth) == 5
    for row, tr in zip(rows, truth):
        assert row["track"]["use"] in ("started", "fused")
        assert np.linalg.norm(np.array(row["track"]["position_m"]) - tr["camera"]["position_m"]) < 0.02
        assert set(row) >= {"source", "status", "position_m", "R_world_from_camera", "focal_px", "sigma", "lamps"}
    cap = cv2.VideoCapture(str(d / "ann.avi"))
    assert cap.isOpened() and int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 5


def test_vlp_track_input_errors(walk_files, tmp_path):
    d = walk_files
    base = ["--db", str(d / "lamps.db"), "--camera", str(d / "cam.json"), "--no-motion-model"]
    bad_video = tmp_path / "broken.mp4"
    bad_video.write_bytes(b"not a video at all")
    run = subprocess.run(VLP + ["track", str(bad_video)] + base, capture_output=True, text=True)
    assert run.returncode == 3 and "cannot open this video" in run.stderr and "Traceback" not in run.stderr
    cap = cv2.VideoCapture(str(d / "walk.avi"))
    frames = []
    for k in range(3):
        ok, image = cap.read()
        frames.append(tmp_path / f"f{k}.jpg")
        cv2.imwrite(str(frames[-1]), cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
    run = subprocess.run(VLP + ["track"] + [str(f) for f in frames] + base, capture_output=True, text=True)
    assert run.returncode == 3 and "--fps" in run.stderr
    frames[1].write_bytes(frames[1].read_bytes()[:5000])          # a truncated JPEG mid-stream
    times = tmp_path / "times.csv"
    times.write_text("file,t_s\nf0.jpg,0.0\nf1.jpg,0.04\nf2.jpg,0.1\n")  # variable frame rate
    run = subprocess.run(VLP + ["track"] + [str(f) for f in frames] + base + ["--times", str(times), "--causal"],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    rows = [json.loads(line) for line in run.stdout.splitlines()]
    assert [r["t_s"] for r in rows] == [0.0, 0.04, 0.1]
    assert rows[1]["status"] == "truncated_image" and rows[1]["track"]["use"] == "coasting"
    assert rows[2]["track"]["use"] == "fused"


def _moving_outline(w: walk.Walk, t: float, lamp, K):
    """Edge points of a lamp as the renderer draws it from a moving camera: each row's two
    crossings of the conic at that row's pose (bands of MOTION_BAND_LINES)."""
    from receiver.simulate import MOTION_BAND_LINES, lamp_geometry
    from receiver.geometry.conic import conic_to_ellipse
    P, R = w.pose(t)
    q_t = lamp_geometry(lamp, K, P[0], R[0])["conic"]
    c, axes, _ = conic_to_ellipse(q_t)
    points = []
    for v in range(int(c[1] - axes[0]) - 3, int(c[1] + axes[0]) + 4):
        band = (v // MOTION_BAND_LINES) * MOTION_BAND_LINES + 0.5 * (MOTION_BAND_LINES - 1)
        Pb, Rb = w.pose(t + (band - 0.5 * (PROFILE.n_lines - 1)) * PROFILE.row_time_s)
        q = lamp_geometry(lamp, K, Pb[0], Rb[0])["conic"]
        a, b, cc = q[0, 0], 2 * (q[0, 1] * v + q[0, 2]), q[1, 1] * v * v + 2 * q[1, 2] * v + q[2, 2]
        disc = b * b - 4 * a * cc
        if disc > 0:
            points += [((-b - np.sqrt(disc)) / (2 * a), v), ((-b + np.sqrt(disc)) / (2 * a), v)]
    return np.array(points), q_t


def test_a_path_through_the_tracked_poses_follows_a_flick_where_constant_rates_do_not():
    from scipy.interpolate import CubicSpline
    from receiver.image.ellipse import normalise_conic, sampson_distance
    from receiver.simulate import SimLamp
    from receiver.track.motion import PosePath, undo_motion
    w = walk.walk_by_name("near-level")
    t, K = 0.775, PROFILE.K(F)                     # mid-flick: the roll rate changes by ~40 rad/s^2
    frames = t + np.arange(-3, 4) / 30
    path = PosePath(CubicSpline(frames, w.centre(frames)), CubicSpline(frames, w.euler(frames)), t)
    lamp = SimLamp(31, dict(walk.TEN_LAMPS)[31])
    seen, q_t = _moving_outline(w, t, lamp, K)
    rms = lambda pts: float(np.sqrt(np.mean(sampson_distance(normalise_conic(q_t), pts) ** 2)))
    assert rms(seen) > 2.0                          # the motion during the readout: pixels, not noise
    assert rms(undo_motion(seen, 2.5, path, K, PROFILE)) < 0.03
    assert rms(undo_motion(seen, 2.5, true_motion(w, t), K, PROFILE)) > 0.06


def test_tracked_frames_are_measured_in_windows_like_the_whole_frame(paper_frames):
    fast = Tracker(DB, PROFILE, motion_model=False)
    full = Tracker(DB, PROFILE, motion_model=False, windows=False)
    for t, image, _ in paper_frames:
        a, b = fast.update(image, t), full.update(image, t)
        if a.measured == "windows":
            assert a.fix.ok and b.fix.ok
            assert np.linalg.norm(a.fix.position_m - b.fix.position_m) < 0.002
            assert a.to_json()["track"]["measured"] == "windows"
    assert sum(fr.measured == "windows" for fr in fast.frames) >= len(paper_frames) - 2
    assert all(fr.measured == "frame" for fr in full.frames)


def test_a_window_whose_id_does_not_confirm_ends_the_fast_path(paper_frames):
    from receiver.track.windows import measure_windows
    tr = Tracker(DB, PROFILE, motion_model=False)
    for t, image, _ in paper_frames[:3]:
        tr.update(image, t)
    t, image, _ = paper_frames[3]
    expected = dict(tr._expected)
    assert len(expected) >= 2
    assert measure_windows(image, expected, t, PROFILE, confirm=True).ok
    a, b = list(expected)[:2]
    swapped = dict(expected)
    swapped[a], swapped[b] = expected[b], expected[a]          # each window now claims the other's ID
    assert measure_windows(image, swapped, t, PROFILE, confirm=True) is None


def test_an_auto_profile_follows_the_streams_readout_axis(paper_frames):
    """readout_axis "auto": the first frame whose stripes tell the axis sets it for the track;
    the same frames stored turned a quarter (a portrait phone) are read along columns."""
    import dataclasses
    auto = dataclasses.replace(PROFILE, readout_axis="auto")
    portrait = dataclasses.replace(default_profile(1512, 2016, focal_px=F), readout_axis="auto")
    for profile, stored, axis in ((auto, lambda im: im, "rows"), (portrait, lambda im: np.ascontiguousarray(np.rot90(im)), "columns")):
        tr = Tracker(DB, profile, motion_model=False)          # the frames were taken at rest
        out = [tr.update(stored(image), t) for t, image, _ in paper_frames]
        assert tr.camera.readout_axis == axis
        assert sum(fr.fix.ok for fr in out) >= len(out) - 1
        assert sum(fr.measured == "windows" for fr in out) >= len(out) - 3


def test_a_window_whose_outline_fails_its_self_check_is_not_used(paper_frames):
    """A tracked lamp whose window holds a bright ring around the expected outline (a reflection,
    a lamp behind it): its fit has lit pixels outside, so the window drops it and the frame falls
    back to the full frame (fewer than two lamps are left for the fast path here)."""
    from receiver.track.windows import measure_windows
    tr = Tracker(DB, PROFILE, motion_model=False)
    for t, image, _ in paper_frames[:3]:
        tr.update(image, t)
    t, image, _ = paper_frames[3]
    expected = dict(tr._expected)
    assert measure_windows(image, expected, t, PROFILE, confirm=False).ok
    lit = image.copy()
    for exp in expected.values():
        centre, axes, angle = exp.report.image_ellipse()
        centre = np.asarray(centre) + exp.velocity_px_s * (t - exp.t_s)
        size = (int(max(axes) * 1.12), int(max(axes) * 1.12))
        cv2.ellipse(lit, (int(centre[0]), int(centre[1])), size, 0, 0, 360, 255, 6)
    assert measure_windows(lit, expected, t, PROFILE, confirm=False) is None


def test_a_window_whose_outline_is_rough_is_not_used(paper_frames, monkeypatch):
    """A tracked lamp whose fit comes out rough (edge points farther off it than their noise)
    is dropped from the window path like one that fails its self-check."""
    import dataclasses
    from receiver.image.ellipse import ROUGH_FLAG
    from receiver.track import windows
    tr = Tracker(DB, PROFILE, motion_model=False)
    for t, image, _ in paper_frames[:3]:
        tr.update(image, t)
    t, image, _ = paper_frames[3]
    expected = dict(tr._expected)
    assert windows.measure_windows(image, expected, t, PROFILE, confirm=False).ok
    real_fit = windows.fit_lamp
    monkeypatch.setattr(windows, "fit_lamp", lambda *a, **kw: dataclasses.replace(
        real_fit(*a, **kw), flags=frozenset({ROUGH_FLAG}), roughness=5.0))
    assert windows.measure_windows(image, expected, t, PROFILE, confirm=False) is None


def test_the_passes_calibrations_are_pooled_by_their_sigmas():
    from receiver.track.focal import FocalEstimate
    pooled = T._pooled([FocalEstimate(1400.0, 20.0, 8, 5, "stream"), FocalEstimate(1500.0, 10.0, 8, 5, "stream")])
    assert pooled.focal_px == pytest.approx((1400 / 400 + 1500 / 100) / (1 / 400 + 1 / 100))
    assert pooled.sigma_px == 10.0


def test_what_the_stream_learned_goes_into_the_profile_as_a_prior():
    from dataclasses import replace
    from receiver.track.focal import FocalEstimate
    unknown = replace(PROFILE, focal_px=None)
    tr = Tracker(DB, unknown)
    assert tr.learned_profile() is None                       # nothing learned yet
    tr.focal.adopt(FocalEstimate(1503.456, 4.321, 8, 5, "stream"))
    learned = tr.learned_profile()
    assert learned.focal_px_prior == (1503.46, 4.32) and learned.focal_px is None
    assert Tracker(DB, learned).focal.estimate.focal_px == pytest.approx(1503.46)   # the next run starts there


def test_the_stream_measures_the_row_time_and_the_profile_learns_it(paper_frames):
    from dataclasses import replace
    off = replace(PROFILE, row_time_s=11.4e-6)                # the profile's row time 3.6 % off
    tr = Tracker(DB, off)
    for t, image, _ in paper_frames:
        tr.update(image, t)
    assert tr.camera.row_time_s == pytest.approx(11.0e-6, rel=1e-4)
    learned = tr.learned_profile()
    assert learned.row_time_s == pytest.approx(11.0e-6, rel=1e-4) and learned.focal_px == F
    # A profile that had it right learns nothing (f is known too).
    same = Tracker(DB, PROFILE)
    for t, image, _ in paper_frames[:T.ROW_TIME_FRAMES]:
        same.update(image, t)
    assert same.camera.row_time_s == pytest.approx(11.0e-6, rel=1e-4) and same.learned_profile() is None


def test_vlp_eval_track_quick(tmp_path):
    run = subprocess.run(VLP + ["eval", "track", "--quick", "--out", str(tmp_path / "track")],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    summary = json.loads((tmp_path / "track" / "summary.json").read_text())
    walks = summary["walks"]
    assert set(walks) == {"near-level", "turning"}
    assert set(walks["turning"]) == {"per-frame locate", "track, smoothed", "track, smoothed, no motion model"}
    # Even a quick turning walk: the motion model gives more frames a fix of their own.
    assert walks["turning"]["track, smoothed"]["own_fix_share"] > walks["turning"]["track, smoothed, no motion model"]["own_fix_share"]
    for name in ("report.md", "track.png", "focal.png"):
        assert (tmp_path / "track" / name).stat().st_size > 0
    # reports/README.md's headline rows come from the same summary
    from receiver.eval.summary import headline_rows
    rows = {r[0]: r for r in headline_rows(tmp_path) if r[0].startswith("track")}
    assert len(rows) == 3 and all(len(r) == 7 for r in rows.values())     # smoothed, causal, turning
    causal = next(r for m, r in rows.items() if "causal" in m)
    assert causal[2].startswith(f"{100 * walks['near-level']['track, causal']['own_fix_share']:.1f} %; ")
    turning = next(r for m, r in rows.items() if "turning" in m)
    smoothed, bare = walks["turning"]["track, smoothed"], walks["turning"]["track, smoothed, no motion model"]
    assert turning[2].startswith(f"{100 * smoothed['own_fix_share']:.1f} %; {100 * smoothed['median_3d_m']:.2f} / ")
    assert f"({100 * bare['own_fix_share']:.1f} %; {100 * bare['median_3d_m']:.2f} / " in turning[2]
