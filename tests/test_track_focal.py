"""The stream's focal length (receiver.track.focal): its sigma counts tilts, not frames, and the
causal track (receiver.track.tracker) adopts a refreshed f by that sigma."""
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from receiver.pose.focal_calibration import FocalCalibration
from receiver.track import Tracker
from receiver.track import focal as FOC
from receiver.track.focal import FocalEstimate, StreamFocal, tilt_sigma

from test_track import DB, PROFILE, paper_frames  # noqa: F401 (a fixture)

UNKNOWN = replace(PROFILE, focal_px=None)


def test_frames_of_one_tilt_count_once_in_the_sigma():
    assert tilt_sigma(2.0, 24, 6) == pytest.approx(4.0)     # 24 frames, 6 tilts: 2x
    assert tilt_sigma(2.0, 5, 5) == pytest.approx(2.0)      # one frame per tilt: as calibrated
    assert tilt_sigma(2.0, 3, 7) == pytest.approx(2.0)      # never narrower than the frames allow


def _tilts(frames_per_tilt, gap_s=0.5):
    """(t, observations) of tilted frames, ``frames_per_tilt[k]`` frames 1/30 s apart per tilt."""
    out = []
    for k, n in enumerate(frames_per_tilt):
        out += [(k * gap_s + j / 30, [SimpleNamespace(lamp_id=1), SimpleNamespace(lamp_id=2)]) for j in range(n)]
    return out


def test_the_streams_calibration_sigma_counts_its_tilts(monkeypatch):
    seen = []

    def calibrate(frames, camera, installation=None, lamp_priors=None):
        seen.append(len(frames))
        return FocalCalibration(1500.0, 2.0, len(frames), 1.0, [])

    monkeypatch.setattr(FOC, "calibrate_focal", calibrate)
    sf = StreamFocal(None)
    for t, obs in _tilts([6, 6, 2]):
        sf.add(t, obs, np.radians(10.0), np.nan, np.nan)
    # The third tilt's first frame calibrated on the two complete ones: 12 frames, 2 tilts.
    assert seen == [12] and sf.estimate.sigma_px == pytest.approx(2.0 * np.sqrt(12 / 2))
    assert sf.calibrate() and seen[-1] == 14
    assert sf.estimate.sigma_px == pytest.approx(2.0 * np.sqrt(14 / 3)) and sf.estimate.events == 3
    assert sf.estimate.prior_sigma_px == 2.0                  # the track's prior: the fit's own
    assert sf.estimate.misfit == 1.0                          # how well the joint fit explains the ellipses


def test_a_calibration_that_misfits_its_frames_only_starts_the_next_smoothing(monkeypatch):
    # Image-path motion left in the tilted frames: the near-level walks' first joint
    # calibrations misfit by thousands and were 8-26 % off, and the causal track followed them.
    results = iter([(1800.0, 2000.0), (1505.0, 20.0)])          # (f, misfit)

    def calibrate(frames, camera, installation=None, lamp_priors=None):
        f, misfit = next(results)
        return FocalCalibration(f, 2.0, len(frames), misfit, [])

    monkeypatch.setattr(FOC, "calibrate_focal", calibrate)
    sf = StreamFocal(None)
    changed = [sf.add(t, obs, np.radians(10.0), 1600.0, 200.0) for t, obs in _tilts([6, 6, 2])]
    assert changed.count(True) == 1 and changed[12]             # calibrated when the third tilt began
    assert sf.latest.focal_px == 1800.0 and sf.latest.misfit == 2000.0
    assert sf.estimate.source == "frames" and sf.estimate.focal_px == pytest.approx(1600.0)   # not followed
    tr = Tracker(DB, UNKNOWN)
    tr.focal = sf
    starts = []
    monkeypatch.setattr(tr, "_smooth", lambda frames, est, *_, **__: starts.append(est) or ([SimpleNamespace(focal=None)], None))
    tr._refresh_focal(1.0)
    assert starts == [sf.latest]                                # the smoothing starts from it
    assert sf.calibrate() and sf.estimate is sf.latest and sf.estimate.focal_px == 1505.0      # one that fits


def test_a_refresh_is_adopted_by_its_fit_and_reported_by_its_tilts_with_the_lamps_it_learned(monkeypatch):
    tr = Tracker(DB, UNKNOWN)
    causal = FocalEstimate(1800.0, 90.0, 8, 2, "stream")
    tr.focal.estimate = tr.focal.latest = causal
    # 24 frames of 5 tilts: a fit of 1.4 % is 3 % counted by tilts.
    wide = FocalEstimate(1560.0, tilt_sigma(0.03 * 1560, 24, 5), 24, 5, "stream", 0.03 * 1560)
    fit = 0.014 * 1505.0
    good = FocalEstimate(1505.0, tilt_sigma(fit, 24, 5), 24, 5, "stream", fit)
    lamps = [{1: (np.full(5, 1e-3), np.full(5, 1e-3))}, {1: (np.full(5, 2e-3), np.full(5, 1e-3))}]
    results = iter(zip([wide, good], lamps))
    monkeypatch.setattr(tr, "_smooth", lambda frames, est, passes, learn, lamp_passes:
                        (lambda f, lp: ([SimpleNamespace(focal=f)], lp))(*next(results)))
    tr._refresh_focal(1.0)
    assert tr.focal.estimate is causal                              # a 3 % fit: not adopted
    assert "lamp_priors" not in tr._causal_options()                # nor its lamps
    tr._refresh_focal(2.0)
    assert tr.focal.estimate is good and good.sigma_px == pytest.approx(0.03 * 1505.0, rel=0.03)
    assert tr._causal_options()["lamp_priors"] is lamps[1]          # the next frames' lamp priors
    assert tr._camera_now().focal_px_prior == (1505.0, fit)         # the next frames' prior
    assert tr.learned_profile().focal_px_prior == (1505.0, round(good.sigma_px, 2))   # what is reported


def test_a_background_refresh_leaves_update_free_and_is_taken_after_it_is_done(monkeypatch, paper_frames):
    import threading
    tr = Tracker(DB, UNKNOWN, background_refresh=True)
    causal = FocalEstimate(1800.0, 90.0, 8, 2, "stream")
    tr.focal.estimate = tr.focal.latest = causal
    fit = 0.01 * 1505.0
    good = FocalEstimate(1505.0, tilt_sigma(fit, 24, 5), 24, 5, "stream", fit)
    release, calls = threading.Event(), []

    def slow_smooth(frames, est, passes, learn, lamp_passes):      # a refresh that takes until released
        calls.append(est)
        release.wait(30)
        return [SimpleNamespace(focal=good)], None

    monkeypatch.setattr(tr, "_smooth", slow_smooth)
    tr._refresh_focal(1.0)                       # returns at once: the refresh runs in its thread
    assert tr._refresh is not None and not tr._refresh.done() and tr.focal.estimate is causal
    (t, image, _), (t2, image2, _) = paper_frames[:2]
    tr.update(image, t)                          # a frame while it runs: the old f
    assert tr.focal.estimate is causal and calls == [causal]
    release.set()
    tr._refresh.result(timeout=30)
    assert tr.focal.estimate is causal           # done, but taken only by the next frame ...
    assert tr.update(image2, t2).focal is good and tr._refresh is None   # ... which uses it


# ---------------------------------------------------------------- the lamps the stream learns

def _tilted_installation():
    """Four lamps in a 0.6 m square, each off its database centre by a few mm and tilted by up
    to 1 deg (lamp ID -> (database centre, true offsets (5,): dc m, t rad))."""
    rng = np.random.default_rng(4)
    out = {}
    for k, (x, y) in enumerate(((0.0, 0.0), (0.6, 0.0), (0.0, 0.6), (0.6, 0.6))):
        out[k + 1] = (np.array([x, y, 2.5]), np.r_[rng.normal(0, 0.003, 3), rng.uniform(-1, 1, 2) * np.radians(1.0)])
    return out


def _view(lamps, R, position, focal_px):
    """Exact LampObservations (database centres) of the tilted lamps seen by one camera."""
    from receiver.geometry.conic import circle_conic, intrinsic_matrix
    from receiver.pose import LampObservation
    from receiver.pose.synthetic import CX, CY, LAMP_RADIUS_M
    out = []
    for lamp_id, (centre, offsets) in lamps.items():
        normal = np.r_[offsets[3:], -1.0]
        normal /= np.linalg.norm(normal)
        q = circle_conic(R.T @ (centre + offsets[:3] - position), R.T @ normal, LAMP_RADIUS_M,
                         intrinsic_matrix(focal_px, CX, CY, 1.0))
        out.append(LampObservation(lamp_id, q, centre, LAMP_RADIUS_M))
    return out


def test_per_lamp_prior_means_move_the_solve_and_the_true_ones_recover_the_pose():
    from receiver.geometry.attitude import rotation_from_euler
    from receiver.pose import CameraModel, InstallationPrior, solve_pose
    from receiver.pose.synthetic import CX, CY
    lamps = _tilted_installation()
    R, position = rotation_from_euler(np.radians(2.0), np.radians(-1.0), 0.3), np.array([0.3, 0.3, 0.5])
    obs = _view(lamps, R, position, 3000.0)
    camera = CameraModel(CX, CY, focal_px=3000.0)
    plain = solve_pose(obs, camera)
    inst = InstallationPrior()
    sigma = np.r_[[inst.position_sigma_m] * 3, [inst.tilt_sigma_rad] * 2]
    same = solve_pose(obs, camera, lamp_priors={i: (np.zeros(5), sigma) for i in lamps})
    true = solve_pose(obs, camera, lamp_priors={i: (off, np.full(5, 1e-6)) for i, (_, off) in lamps.items()})
    # The installation's own prior given per lamp changes nothing; the true offsets as the
    # lamps' prior mean remove the lamps' error from the pose (it was ~0.1 deg, ~1 mm).
    assert np.array_equal(same.position_m, plain.position_m)
    assert np.array_equal(same.R_world_from_camera, plain.R_world_from_camera)
    err = lambda r: np.arccos(np.clip((np.trace(r.R_world_from_camera @ R.T) - 1) / 2, -1, 1))
    assert err(plain) > np.radians(0.02)
    assert true.status == "ok" and err(true) < 1e-6 and np.abs(true.position_m - position).max() < 1e-6


def test_the_stream_learns_its_lamps_tilts_and_keeps_the_prior_for_implausible_ones(monkeypatch):
    from receiver.geometry.attitude import rotation_from_euler
    from receiver.pose import CameraModel
    from receiver.pose.synthetic import CX, CY
    lamps = _tilted_installation()
    rng = np.random.default_rng(8)
    frames = []
    for _ in range(12):                   # tilted views from around the square, f unknown
        R = rotation_from_euler(*rng.uniform(-1, 1, 2) * np.radians(15.0), rng.uniform(-np.pi, np.pi))
        frames.append(_view(lamps, R, np.r_[rng.uniform(-0.2, 0.8, 2), rng.uniform(0.3, 0.7)], 3000.0))
    camera = CameraModel(CX, CY)
    learned = FOC.learn_lamps(frames, camera, FocalEstimate(2950.0, 30.0, 12, 6, "stream"))
    assert set(learned) == set(lamps)
    error = np.array([learned[i][0][3:] - offsets[3:] for i, (_, offsets) in lamps.items()])
    truth = np.array([offsets[3:] for _, offsets in lamps.values()])
    # Each lamp's tilt against the others to ~0.01 deg (exact data); what is left is common
    # to all lamps: the installation's rotation with every camera, which only the prior holds.
    assert np.abs(error - error.mean(axis=0)).max() < np.radians(0.03)
    assert np.sqrt(np.mean(error ** 2)) < 0.35 * np.sqrt(np.mean(truth ** 2))
    for mean, sigma in learned.values():
        assert np.all(sigma > 0) and np.all(sigma <= np.r_[[0.003] * 3, [np.radians(0.5)] * 2] + 1e-12)
    # Offsets the prior finds implausible (a 6 deg tilt: motion taken for the lamp) are not learned.
    real = FOC.calibrate_focal

    def wild(*args, **kwargs):
        cal = real(*args, **kwargs)
        cal.lamp_tilt_rad[1] = np.radians([6.0, 0.0])
        return cal

    monkeypatch.setattr(FOC, "calibrate_focal", wild)
    learned = FOC.learn_lamps(frames, camera, FocalEstimate(2950.0, 30.0, 12, 6, "stream"))
    assert 1 not in learned and set(learned) == {2, 3, 4}


def test_a_long_stream_teaches_its_lamps_from_frames_spread_over_all_of_it(monkeypatch):
    from receiver.geometry.attitude import rotation_from_euler
    from receiver.pose import CameraModel
    from receiver.pose.synthetic import CX, CY
    lamps = _tilted_installation()
    rng = np.random.default_rng(9)
    frames = []
    for k in range(130):                  # a walk: lamps 1 and 2 for 110 frames, then 3 and 4
        seen = (1, 2) if k < 110 else (3, 4)
        centre = np.mean([lamps[i][0][:2] for i in seen], axis=0)
        R = rotation_from_euler(*rng.uniform(-1, 1, 2) * np.radians(15.0), rng.uniform(-np.pi, np.pi))
        frames.append(_view({i: lamps[i] for i in seen}, R, np.r_[centre + rng.uniform(-0.2, 0.2, 2), 0.5], 3000.0))
    used, real = [], FOC.calibrate_focal

    def spy(frames, *args, **kwargs):
        used.append(frames)
        return real(frames, *args, **kwargs)

    monkeypatch.setattr(FOC, "calibrate_focal", spy)
    learned = FOC.learn_lamps(frames, CameraModel(CX, CY), FocalEstimate(2950.0, 30.0, 130, 20, "stream"))
    assert len(used) == 1 and len(used[0]) == FOC.MAX_LAMP_FRAMES
    assert used[0][0] is frames[0] and used[0][-1] is frames[-1]        # the whole stream, evenly
    assert set(learned) == set(lamps)                                   # the last lamps too
