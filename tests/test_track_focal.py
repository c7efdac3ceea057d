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

    def calibrate(frames, camera, installation=None):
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


def test_a_refresh_is_adopted_by_its_fit_and_reported_by_its_tilts(monkeypatch):
    tr = Tracker(DB, UNKNOWN)
    causal = FocalEstimate(1800.0, 90.0, 8, 2, "stream")
    tr.focal.estimate = causal
    # 24 frames of 5 tilts: a fit of 1.4 % is 3 % counted by tilts.
    wide = FocalEstimate(1560.0, tilt_sigma(0.03 * 1560, 24, 5), 24, 5, "stream", 0.03 * 1560)
    fit = 0.014 * 1505.0
    good = FocalEstimate(1505.0, tilt_sigma(fit, 24, 5), 24, 5, "stream", fit)
    results = iter([wide, good])
    monkeypatch.setattr(tr, "_smooth", lambda frames, est, passes: [SimpleNamespace(focal=next(results))])
    tr._refresh_focal(1.0)
    assert tr.focal.estimate is causal                              # a 3 % fit: not adopted
    tr._refresh_focal(2.0)
    assert tr.focal.estimate is good and good.sigma_px == pytest.approx(0.03 * 1505.0, rel=0.03)
    assert tr._camera_now().focal_px_prior == (1505.0, fit)         # the next frames' prior
    assert tr.learned_profile().focal_px_prior == (1505.0, round(good.sigma_px, 2))   # what is reported


def test_a_background_refresh_leaves_update_free_and_is_taken_after_it_is_done(monkeypatch, paper_frames):
    import threading
    tr = Tracker(DB, UNKNOWN, background_refresh=True)
    causal = FocalEstimate(1800.0, 90.0, 8, 2, "stream")
    tr.focal.estimate = causal
    fit = 0.01 * 1505.0
    good = FocalEstimate(1505.0, tilt_sigma(fit, 24, 5), 24, 5, "stream", fit)
    release, calls = threading.Event(), []

    def slow_smooth(frames, est, passes):        # a refresh that takes until it is released
        calls.append(est)
        release.wait(30)
        return [SimpleNamespace(focal=good)]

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
