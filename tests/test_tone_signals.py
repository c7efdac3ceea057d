"""What a striped blob that did not decode is (locate._classify_signal, signal.tone): a tone from
three periods in view on (its frequency within 1 %), a window whose panes and mullions make a
few edges "not_blinking", and a piece of one of our own frames "ook" however tone-like a run of
its Manchester bits looks (issue 11)."""
from __future__ import annotations

import numpy as np
import pytest

from receiver.camera.profile import default_profile
from receiver.image.ellipse import RowProfile
from receiver.lampdb import Lamp
from receiver.locate import (MAX_STILL_SHARE, MIN_STRIPE_CONTRAST, SIGNAL_OOK, SIGNAL_STEADY, SIGNAL_TONE,
                             STILL_CHIPS, LampReport, _classify_signal, locate)
from receiver.eval.common import MemoryDB
from receiver.signal import protocol
from receiver.signal.rolling_shutter import edges_from_chips, row_on_fraction
from receiver.signal.tone import still_share, stripe_contrast, tone_period
from receiver.simulate import Clutter, SimLamp, real_luminaire_options, render

ROW_S, EXPOSURE_S = 11e-6, 83e-6


def tone_profile(n: int, tone_hz: float, t0_s: float, level: float = 12.0, noise: float = 0.3,
                 seed: int = 0) -> np.ndarray:
    """Brightness per readout line (DN above the background) of a lamp blinking a 50 % square
    wave, lines ROW_S apart exposed for EXPOSURE_S."""
    half = 0.5 / tone_hz
    t_end = t0_s + n * ROW_S + EXPOSURE_S
    times, levels = edges_from_chips(np.resize([1, 0], int(np.ceil(t_end / half)) + 2), half)
    y = level * row_on_fraction(times, levels, t0_s, ROW_S, EXPOSURE_S, n)
    return y + np.random.default_rng(seed).normal(0, noise, n)


def ook_profile(lamp_id: int, n: int, t0_s: float, level: float = 12.0, exposure_s: float = EXPOSURE_S) -> np.ndarray:
    """The same for one of our lamps sending its frame (protocol.frame_chips) over and over."""
    chips = np.tile(protocol.frame_chips(lamp_id), int(np.ceil((t0_s + n * ROW_S) / protocol.FRAME_S)) + 2)
    times, levels = edges_from_chips(chips, protocol.CHIP_S)
    return level * row_on_fraction(times, levels, t0_s, ROW_S, exposure_s, n)


def classify(y: np.ndarray) -> LampReport:
    rep = LampReport(blob=None)
    _classify_signal(rep, RowProfile(np.asarray(y, float), np.full(len(y), 100.0), 0, "rows", 0.0), ROW_S)
    return rep


@pytest.mark.parametrize("periods", [3.1, 3.5, 4.0, 4.4])
@pytest.mark.parametrize("tone_hz", [2000.0, 3300.0, 5000.0])
@pytest.mark.parametrize("phase", [0.0, 0.25, 0.5, 0.75])
def test_a_tone_is_named_from_three_periods_in_view(periods, tone_hz, phase):
    """The crossings count up to both ends of the profile: a lamp 3-4 periods across is a
    tone at its frequency, whatever the phase of its stripes (the old estimator needed 4-5)."""
    n = int(round(periods / (tone_hz * ROW_S)))
    rep = classify(tone_profile(n, tone_hz, phase / tone_hz))
    assert rep.signal == SIGNAL_TONE, rep.tone
    assert rep.tone_hz == pytest.approx(tone_hz, rel=0.01)


def test_fewer_than_three_periods_are_not_a_tone():
    est = tone_period(tone_profile(int(2.6 / (3000.0 * ROW_S)), 3000.0, 0.0))
    assert not est.ok and "period" in est.reason


def test_a_window_is_steady_though_its_mullion_stripes_it():
    """A dim window in a too-large outline: background, a pane, the mullion, a pane,
    background (the profile locate measured in the real-luminaire eval).  Its few edges make it
    striped enough to pass for a lamp, but it is still over most of its lines."""
    y = np.zeros(850)
    y[130:205] = 13.0                      # a pane
    y[215:295] = 13.0                      # the other pane, past a 10-line mullion
    y = np.convolve(y, np.ones(5) / 5, mode="same") + np.random.default_rng(1).normal(0, 0.1, len(y))
    assert stripe_contrast(y, 3 * protocol.CHIP_S / ROW_S) >= MIN_STRIPE_CONTRAST
    assert still_share(y, STILL_CHIPS * protocol.CHIP_S / ROW_S) > MAX_STILL_SHARE
    assert classify(y).signal == SIGNAL_STEADY
    # The same pane-mullion-pane filling its outline holds no still frame: only the outline
    # around it (the background lines) made it still.
    assert still_share(y[120:305], STILL_CHIPS * protocol.CHIP_S / ROW_S) < MAX_STILL_SHARE


@pytest.mark.parametrize("exposure_s", [EXPOSURE_S, 2 * protocol.CHIP_S, 150e-6])
@pytest.mark.parametrize("lamp_id", [0, 17, 0xAA, 255])
def test_our_frames_are_never_still(lamp_id, exposure_s):
    """Every frame of ours holds its SYNC's edges, even where an exposure of two chips wipes
    out a run of equal Manchester bits (IDs 0 and 255): no line of a lamp of ours is still."""
    for t0 in np.linspace(0, protocol.FRAME_S, 7, endpoint=False):
        for n in (60, 200, 600):
            assert still_share(ook_profile(lamp_id, n, t0, exposure_s=exposure_s),
                               STILL_CHIPS * protocol.CHIP_S / ROW_S) == 0.0


@pytest.mark.parametrize("lamp_id", [0, 17, 0xAA, 255])
def test_an_undecoded_lamp_of_ours_is_ook(lamp_id):
    for t0 in np.linspace(0, protocol.FRAME_S, 7, endpoint=False):
        assert classify(ook_profile(lamp_id, 200, t0)).signal == SIGNAL_OOK


def test_pieces_of_our_frames_are_seldom_tones():
    """A run of equal (or alternating) Manchester bits is a few periods of a 10 kHz (5 kHz)
    square wave: alone on a small lamp it can pass tone_period; locate asks the tone to
    repeat itself better than such a run does.  Measured here (every ID, 40-100 lines, 2
    phases): 1.3 % named tone; tone_period alone 13 %, and 5.9 % before issue 11's change."""
    rng = np.random.default_rng(3)
    signals = [classify(ook_profile(i, n, rng.uniform(0, protocol.FRAME_S)) + rng.normal(0, 0.3, n)).signal
               for i in range(256) for n in (40, 64, 100) for _ in range(2)]
    assert signals.count(SIGNAL_TONE) <= 0.02 * len(signals)
    assert signals.count(SIGNAL_STEADY) == 0


def test_a_tone_lamp_four_periods_across_is_a_tone_beside_our_lamps():
    """Rendered: the real-luminaire preset, our two lamps and a 2.1 kHz tone lamp 4.1 periods
    across (184 px at 11 us lines)."""
    profile = default_profile()
    tone = Clutter("tone", (3300.0, 2300.0), (184.0, 178.0), 0.0, 0.06, tone_hz=2100.0)
    lamps = [SimLamp(17, (0.0, 0.0, 2.5)), SimLamp(42, (0.6, 0.0, 2.5))]
    gray, _ = render(lamps, profile, 3000.0, (0.3, 0.0, 0.5), seed=4, clutter=[tone],
                     options=real_luminaire_options(clutter_kinds=()))
    db = MemoryDB([Lamp(17, (0.0, 0.0, 2.5), 0.0875), Lamp(42, (0.6, 0.0, 2.5), 0.0875)])
    fix = locate(gray, db, profile, focal_px=3000.0)
    near = [r for r in fix.lamps if abs(r.blob.centre_px[0] - 3300) < 20 and abs(r.blob.centre_px[1] - 2300) < 20]
    assert len(near) == 1 and near[0].signal == SIGNAL_TONE
    assert near[0].tone_hz == pytest.approx(2100.0, rel=0.01)
    assert sorted(r.id for r in fix.lamps if r.id is not None) == [17, 42]
