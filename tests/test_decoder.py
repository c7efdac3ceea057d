"""Rolling-shutter row model and the row-profile decoder.

Envelope (docs/protocol.md section 4): row time 8/11/18/22 us known to +-20 %, exposure
1/12000 s or shorter, lamp image rows from camera-to-ceiling 1-2 m and tilt 0-40 deg
(rows = f D cos^2(tilt) / h, f 2800-3300 px, D = 0.175 m), lamp clock +-0.5 %, shot and read
noise, 8-bit quantisation.  Trial counts are modest so the file runs in well under a minute;
`scripts/bench_decode.py` measures the same rates with many more trials; both draw their
scenes from receiver/signal/decode_envelope.py.
"""
from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from receiver import cli
from receiver.signal import protocol as P, rolling_shutter as rs
from receiver.signal.decode_envelope import EXPOSURES_S as EXPOSURES
from receiver.signal.decode_envelope import ROW_TIMES_S as ROW_TIMES
from receiver.signal.decode_envelope import decode, holds_frame, render
from receiver.signal.decode_envelope import draw_scene as scene
from receiver.signal.decoder import REASONS, decode_rows


# ------------------------------------------------------------------- rolling-shutter model

def test_noiseless_profile_is_the_on_fraction():
    times, levels = P.waveform_edges(85, 0.01)
    y = rs.render_row_profile(times, levels, 3e-4, 11e-6, 83e-6, 200, gain_dn=100, ambient_dn=7)
    f = rs.row_on_fraction(times, levels, 3e-4, 11e-6, 83e-6, 200)
    assert np.allclose(y, 7 + 100 * f)
    # The sync's 3-chip runs (150 us) outlast the 83 us exposure: some rows see all-on and
    # all-off; single chips never fill a row.
    assert f.min() == pytest.approx(0, abs=1e-12) and f.max() == pytest.approx(1, abs=1e-12)


def test_envelope_scales_the_gain_row_by_row():
    times, levels = P.waveform_edges(9, 0.01)
    env = np.linspace(0.7, 1.2, 150)
    y = rs.render_row_profile(times, levels, 1e-4, 18e-6, 50e-6, 150, gain_dn=100, ambient_dn=5,
                              envelope=env)
    f = rs.row_on_fraction(times, levels, 1e-4, 18e-6, 50e-6, 150)
    assert np.allclose(y, 5 + 100 * env * f)
    with pytest.raises(ValueError, match="envelope"):
        rs.render_row_profile(times, levels, 1e-4, 18e-6, 50e-6, 150, envelope=np.ones(10))


def test_noise_matches_shot_plus_read_over_columns():
    rng = np.random.default_rng(0)
    times, levels = np.array([0.0]), np.array([1])     # steady light: all rows alike
    cols = np.full(4000, 25)
    y = rs.render_row_profile(times, levels, 0.0, 10e-6, 50e-6, 4000, gain_dn=80, ambient_dn=20,
                              columns=cols, electrons_per_dn=4, read_noise_dn=3,
                              quantize=False, rng=rng)
    expected = np.sqrt(100 / 4 + 3 ** 2) / 5            # per pixel, then over 25 columns
    assert y.mean() == pytest.approx(100, abs=0.05)
    assert y.std() == pytest.approx(expected, rel=0.05)


def test_quantisation_and_saturation_act_per_pixel():
    rng = np.random.default_rng(1)
    times, levels = P.waveform_edges(3, 0.01)
    cols = rs.disc_columns(300, 40)
    y = rs.render_row_profile(times, levels, 0.0, 11e-6, 20e-6, 300, gain_dn=400, ambient_dn=20,
                              columns=cols, rng=rng)
    assert y.max() <= 255 and np.isclose(y.max(), 255)          # clipped at full scale
    assert np.allclose(y * cols, np.round(y * cols))            # sums of integer pixels


def test_disc_columns_and_lamp_extent():
    cols = rs.disc_columns(200, 180)
    assert cols.shape == (200,) and cols.min() >= 1 and cols.max() <= 180
    assert np.array_equal(cols, cols[::-1]) and cols[100] >= 179
    rows, width = rs.lamp_image_extent(2.0, np.deg2rad(40), 3000)
    assert 150 <= rows <= 160 and width == pytest.approx(3000 * 0.175 * np.cos(np.deg2rad(40)) / 2)
    assert rs.lamp_image_extent(1.0)[0] == pytest.approx(525)
    with pytest.raises(ValueError, match="tilt"):
        rs.lamp_image_extent(1.0, 2.0)


def test_edges_from_chips_round_trip():
    chips = np.array([1, 1, 0, 1, 0, 0, 0, 1])
    times, levels = rs.edges_from_chips(chips, 40e-6, t_start_s=1e-3)
    assert levels.tolist() == [1, 0, 1, 0, 1]
    assert times == pytest.approx(1e-3 + 40e-6 * np.array([0, 2, 3, 4, 7]))
    with pytest.raises(ValueError, match="0 or 1"):
        rs.edges_from_chips([0, 2], 40e-6)


# ------------------------------------------------------------------------------- decoder

@pytest.mark.parametrize("row_time_s", ROW_TIMES)
def test_decode_rate_over_the_envelope(row_time_s):
    rng = np.random.default_rng(int(row_time_s * 1e6))
    ok = reach = 0
    for _ in range(40):
        sc = scene(rng, row_time_s)
        lamp = int(rng.integers(256))
        y, cols, _ = render(rng, sc, lamp_id=lamp)
        res = decode(sc, y, cols)
        assert res.lamp_id in (None, lamp)                  # never a wrong ID
        if holds_frame(sc):
            reach += 1
            ok += res.lamp_id == lamp
        else:
            assert res.lamp_id is None or res.reason is None
    # Measured 100 % (bench: 150/150 per row time); the margin allows one or two misses.
    assert reach >= 30 and ok >= reach - 2


@pytest.mark.parametrize("row_time_s", (11e-6, 18e-6, 22e-6))
def test_worst_geometry_decodes_except_at_8us(row_time_s):
    # 2 m camera-to-ceiling, 40 deg tilt: about 150-170 rows, the smallest image in the envelope.
    rng = np.random.default_rng(7)
    ok = 0
    for _ in range(12):
        sc = scene(rng, row_time_s, height_m=2.0, tilt_deg=40.0, exposure_s=1 / 12000)
        lamp = int(rng.integers(256))
        y, cols, _ = render(rng, sc, lamp_id=lamp)
        ok += decode(sc, y, cols).lamp_id == lamp
    assert ok >= 11


def test_8us_at_2m_40deg_is_out_of_reach():
    rng = np.random.default_rng(8)
    reasons = Counter()
    for _ in range(12):
        sc = scene(rng, 8e-6, height_m=2.0, tilt_deg=40.0, exposure_s=1 / 12000)
        y, cols, _ = render(rng, sc, lamp_id=int(rng.integers(256)))
        res = decode(sc, y, cols)
        assert res.lamp_id is None
        reasons[res.reason] += 1
    assert set(reasons) <= {"window_shorter_than_frame", "no_valid_frame", "residual_too_high"}
    # Even with the prior at its most generous (row time +20 %) 1.2 ms of rows is no frame.
    res = decode_rows(np.zeros(150) + np.arange(150) % 7, 8e-6 / 1.2, 1 / 12000)
    assert res.reason == "window_shorter_than_frame"


@pytest.mark.parametrize("exposure_s", EXPOSURES)
def test_estimates_row_time_and_phase(exposure_s):
    rng = np.random.default_rng(9)
    for rt in ROW_TIMES:
        sc = scene(rng, rt, height_m=1.3, tilt_deg=10, exposure_s=exposure_s)
        lamp = int(rng.integers(256))
        y, cols, t0 = render(rng, sc, lamp_id=lamp)
        res = decode(sc, y, cols)
        assert res.lamp_id == lamp and res.reason is None
        chip_s = P.CHIP_S * (1 + sc["clock"])
        # chip_rows is the true chip (lamp clock included) over the true row time.
        assert res.chip_rows == pytest.approx(chip_s / rt, rel=2e-4)
        assert res.row_time_s == pytest.approx(P.CHIP_S / res.chip_rows)
        d = (res.phase_chips - t0 / chip_s + 15) % 30 - 15
        assert abs(d) < 0.02
        assert np.array_equal(res.chips, P.frame_chips(lamp))
        assert res.residual < 0.05 and 0.5 < res.noise_ratio < 2


@pytest.mark.parametrize("prior", (-0.2, 0.2))
@pytest.mark.parametrize("clock", (-0.005, 0.005))
def test_prior_and_lamp_clock_at_their_limits(prior, clock):
    # True row time = prior * (1 + prior error), the lamp's chips 0.5 % long or short.
    rng = np.random.default_rng(14)
    for rt in ROW_TIMES:
        sc = scene(rng, rt, height_m=1.8, tilt_deg=20, exposure_s=1 / 12000)
        sc.update(prior=prior, clock=clock)
        lamp = int(rng.integers(256))
        y, cols, _ = render(rng, sc, lamp_id=lamp)
        res = decode(sc, y, cols)
        assert res.lamp_id == lamp, (rt, res.reason)
        assert res.chip_rows == pytest.approx(P.CHIP_S * (1 + clock) / rt, rel=5e-4)


def test_weights_exclude_bad_rows():
    rng = np.random.default_rng(10)
    sc = scene(rng, 11e-6, height_m=1.0, tilt_deg=0)
    y, cols, _ = render(rng, sc, lamp_id=77)
    bad = y.copy()
    bad[100:130] = np.nan            # e.g. a specular highlight masked out
    bad[200:210] = 1e4
    w = cols.astype(float)
    w[100:130] = w[200:210] = 0
    assert decode_rows(bad, 11e-6, sc["exposure_s"], weights=w).lamp_id == 77
    with pytest.raises(ValueError, match="non-finite"):
        decode_rows(bad, 11e-6, sc["exposure_s"], weights=cols)


def test_narrow_searches_find_the_same_decode():
    # Before the prior's +-20 % the decoder searches a few percent around the chip length at
    # which the profile repeats itself, or around a row time another lamp of the frame
    # decoded with: the same decode from a fraction of the hypotheses.  Where neither helps
    # (a gap in the rows stops the period estimate; a hint 15 % off) the full range decodes.
    rng = np.random.default_rng(15)
    sc = scene(rng, 11e-6, height_m=1.5, tilt_deg=10, exposure_s=1 / 12000)
    sc.update(prior=0.0)
    y, cols, _ = render(rng, sc, lamp_id=99)
    w = cols.astype(float)
    gap = w.copy()
    gap[50:53] = 0
    rt, ex = sc["row_time_s"], sc["exposure_s"]
    full = decode_rows(y, rt, ex, weights=gap)
    near = decode_rows(y, rt, ex, weights=w)
    hinted = decode_rows(y, rt, ex, weights=gap, frame_row_time_s=rt * 1.004)
    wrong = decode_rows(y, rt, ex, weights=gap, frame_row_time_s=rt * 1.15)
    for res in (full, near, hinted, wrong):
        assert res.lamp_id == 99
        assert res.chip_rows == pytest.approx(P.CHIP_S * (1 + sc["clock"]) / rt, rel=2e-4)
    assert near.n_hypotheses < full.n_hypotheses / 4 and hinted.n_hypotheses < full.n_hypotheses / 4
    assert wrong.n_hypotheses > full.n_hypotheses


def test_noise_limit():
    # A lamp image 20 columns wide with weak stripes (per-row SNR = gain / row noise): at SNR
    # ~14 it decodes; at SNR ~2 it must be rejected, never misread (bench: the cliff is at
    # SNR 6-9).
    rng = np.random.default_rng(13)
    results = {3.0: [], 20.0: []}
    for gain, out in results.items():
        for i in range(12):
            sc = scene(rng, ROW_TIMES[i % 4], height_m=2.0, tilt_deg=0.0, exposure_s=1 / 12000)
            sc.update(width_px=20.0, gain_dn=gain, ambient_dn=40.0, read_noise_dn=4.0,
                      electrons_per_dn=2.0)
            lamp = int(rng.integers(256))
            y, cols, _ = render(rng, sc, lamp_id=lamp)
            res = decode(sc, y, cols)
            assert res.lamp_id in (None, lamp)
            out.append(res.lamp_id == lamp)
    assert sum(results[20.0]) == 12 and sum(results[3.0]) == 0


def test_second_lamp_light_is_rejected_not_misread():
    # Light of a second lamp (another ID, slightly different clock) mixed into the profile:
    # a small share is tolerated, a large one makes the binary fit too poor to accept.
    rng = np.random.default_rng(11)
    got = {0.05: Counter(), 0.3: Counter()}
    for frac in got:
        for _ in range(10):
            a, b = (int(v) for v in rng.choice(256, 2, replace=False))
            t0 = rng.uniform(0, 3e-3)
            ya = rs.render_row_profile(*P.waveform_edges(a, 0.01), t0, 11e-6, 1 / 12000, 300)
            yb = rs.render_row_profile(*P.waveform_edges(b, 0.01, P.CHIP_S * 1.003), t0, 11e-6,
                                       1 / 12000, 300)
            y = (1 - frac) * ya + frac * yb + rng.normal(0, 0.2, 300)
            res = decode_rows(y, 11e-6, 1 / 12000)
            assert res.lamp_id in (None, a)
            got[frac][res.reason or "ok"] += 1
    assert got[0.05]["ok"] == 10
    assert got[0.3]["ok"] == 0 and got[0.3]["residual_too_high"] >= 8


def test_reason_codes():
    rng = np.random.default_rng(12)
    assert decode_rows(rng.normal(size=40), 11e-6, 1 / 12000).reason == "too_few_rows"
    assert decode_rows(rng.normal(size=100), 11e-6, 1 / 12000).reason == "window_shorter_than_frame"
    assert decode_rows(np.full(300, 100.0), 11e-6, 1 / 12000).reason == "no_stripes"
    assert decode_rows(100 + rng.normal(size=300), 11e-6, 1 / 12000).reason == "no_stripes"
    idle = rs.render_row_profile(*P.waveform_edges(None, 0.01), 1e-4, 11e-6, 1 / 12000, 300)
    res = decode_rows(idle, 11e-6, 1 / 12000)
    assert res.reason == "no_valid_frame" and res.lamp_id is None
    # Weighted rows count: 300 rows with only 50 weighted are too few.
    w = np.zeros(300)
    w[:50] = 1
    assert decode_rows(idle, 11e-6, 1 / 12000, weights=w).reason == "too_few_rows"
    assert set(REASONS) == {"too_few_rows", "window_shorter_than_frame", "no_stripes",
                            "no_valid_frame", "residual_too_high"}


def test_window_check_is_exact_at_one_frame():
    # The window check's boundary to the row: with the prior at its longest row time
    # (prior * (1 + tolerance), plus the clock and search margins) the row starts of n rows
    # span n - 1 row times and the last row adds one exposure; one frame plus the 0.5-chip
    # guard needs n_min rows.  For 11 us / 1/12000 s that is 108 rows (106.49 row times
    # + 1), the existing reason-code test (100 rows) is far from it.  A lamp whose true
    # row time sits just inside that longest one decodes from n_min rows, and n_min - 1 rows
    # are window_shorter_than_frame (a span counted one row long lets them through).
    from receiver.signal import decoder as D
    prior, exposure, tolerance = 11e-6, 1 / 12000, 0.2
    rt_max = prior * (1 + tolerance) / (1 - D.CLOCK_TOLERANCE - D.SEARCH_MARGIN)
    row_starts = (P.FRAME_S + D.COVER_GUARD_CHIPS * P.CHIP_S - exposure) / rt_max
    n_min = int(np.ceil(row_starts)) + 1
    assert n_min == 108 and 0.3 < row_starts % 1 < 0.7      # not a rounding coincidence
    rng = np.random.default_rng(21)
    cols = rs.disc_columns(n_min, 60)
    for lamp, t0 in ((17, 1.5e-4), (200, 8.1e-4), (85, 1.6e-3), (3, 2.7e-3)):
        times, levels = P.waveform_edges(lamp, 0.01)
        y = rs.render_row_profile(times, levels, t0, rt_max / 1.002, exposure, n_min, columns=cols,
                                  rng=rng)
        full = decode_rows(y, prior, exposure, row_time_tolerance=tolerance, weights=cols)
        assert full.lamp_id == lamp, full.reason
        short = decode_rows(y[:-1], prior, exposure, row_time_tolerance=tolerance, weights=cols[:-1])
        assert short.reason == "window_shorter_than_frame" and short.lamp_id is None
        # The span runs from the first to the last weighted row, wherever they are.
        w = np.r_[np.zeros(5), cols, np.zeros(3)]
        padded = decode_rows(np.r_[np.full(5, np.nan), y, np.zeros(3)], prior, exposure, weights=w)
        assert padded.lamp_id == lamp
        w[5 + n_min - 1] = 0
        assert decode_rows(np.r_[np.full(5, np.nan), y, np.zeros(3)], prior, exposure,
                           weights=w).reason == "window_shorter_than_frame"


@pytest.mark.parametrize("kwargs, message", [
    (dict(profile=np.zeros((10, 10))), "1-D"),
    (dict(row_time_s=-1e-6), "row_time_s"),
    (dict(exposure_s=0.0), "exposure_s"),
    (dict(row_time_tolerance=1.0), "tolerance"),
    (dict(weights=np.ones(5)), "shape"),
    (dict(weights=-np.ones(300)), ">= 0"),
    (dict(frame_row_time_s=0.0), "frame_row_time_s"),
])
def test_bad_input(kwargs, message):
    args = dict(profile=np.zeros(300), row_time_s=11e-6, exposure_s=1 / 12000)
    args.update(kwargs)
    profile, rt, ex = args.pop("profile"), args.pop("row_time_s"), args.pop("exposure_s")
    with pytest.raises(ValueError, match=message):
        decode_rows(profile, rt, ex, **args)


# ------------------------------------------------------------------------- false decodes

FALSE_KINDS = {"random_balanced_word": 250, "random_word": 150, "random_chips": 150,
               "idle": 60, "flat": 120}


@pytest.mark.parametrize("kind", FALSE_KINDS)
def test_no_false_decodes(kind):
    # The real rate (< 1e-4) needs ~1e5 trials: scripts/bench_decode.py --false-trials.
    rng = np.random.default_rng(sum(map(ord, kind)))
    for i in range(FALSE_KINDS[kind]):
        sc = scene(rng, ROW_TIMES[i % 4])
        chips = {"random_balanced_word": lambda: rng.permutation(np.repeat([0, 1], 15)),
                 "random_word": lambda: rng.integers(0, 2, 30),
                 "random_chips": lambda: rng.integers(0, 2, 4000),
                 "idle": lambda: np.array(P.IDLE_CHIPS),
                 "flat": lambda: None}[kind]()
        y, cols, _ = render(rng, sc, chips=chips, flat=kind == "flat")
        res = decode(sc, y, cols)
        sent = P.decode_cyclic(chips) if chips is not None and len(chips) == 30 else None
        # A random word that is itself a valid frame (p = 5e-5) may decode to its own ID.
        assert res.lamp_id is None or (sent is not None and res.lamp_id == sent[0]), (i, res)


# ------------------------------------------------------------------------------------ CLI

def test_cli_waveform_then_decode(tmp_path, capsys):
    vcd = tmp_path / "lamp.vcd"
    assert cli.main(["waveform", "--id", "42", "--seconds", "0.03", "--vcd", str(vcd),
                     "--clock-error-ppm", "3000"]) == 0
    assert vcd.read_text().startswith("$date")
    capsys.readouterr()
    argv = ["decode-waveform", str(vcd), "--row-time-us", "18", "--rows", "160", "--trials", "25",
            "--seed", "3", "--prior-error", "0.2"]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "id 42: 25" in out and "success rate 1.0000 (25/25)" in out
    # The wrong expectation fails; so does the idle pattern when an ID is wanted.
    assert cli.main(argv + ["--expect", "41"]) == 1
    idle = tmp_path / "idle.vcd"
    assert cli.main(["waveform", "--id", "none", "--seconds", "0.03", "--vcd", str(idle)]) == 0
    assert cli.main(["decode-waveform", str(idle), "--row-time-us", "11", "--rows", "250",
                     "--trials", "10"]) == 1
    assert cli.main(["decode-waveform", str(idle), "--row-time-us", "11", "--rows", "250",
                     "--trials", "10", "--expect", "none"]) == 0
    capsys.readouterr()


def test_cli_decodes_a_harness_style_vcd_after_boot(tmp_path, capsys):
    # Like hil_sim's trace: LED off during boot, then the frame; timescale written "1ns".
    times, levels = P.waveform_edges(200, 0.02)
    boot = 4e-3
    lines = ["$timescale 1ns $end", "$scope module lamp $end", "$var wire 1 ! led $end",
             "$upscope $end", "$enddefinitions $end", "#0", "$dumpvars", "0!", "$end"]
    for t, lv in zip(times + boot, levels):
        lines += [f"#{round(t * 1e9)}", f"{lv}!"]
    lines.append(f"#{round((0.02 + boot) * 1e9)}")
    path = tmp_path / "sim.vcd"
    path.write_text("\n".join(lines) + "\n")
    argv = ["decode-waveform", str(path), "--row-time-us", "11", "--rows", "200", "--trials", "15",
            "--start-us", "4000", "--expect", "200"]
    assert cli.main(argv) == 0
    assert "success rate 1.0000" in capsys.readouterr().out


def test_cli_errors(tmp_path, capsys):
    assert cli.main(["decode-waveform", str(tmp_path / "missing.vcd"), "--row-time-us", "11",
                     "--rows", "200"]) == 2
    short = tmp_path / "short.vcd"
    cli.main(["waveform", "--id", "1", "--seconds", "0.001", "--vcd", str(short)])
    assert cli.main(["decode-waveform", str(short), "--row-time-us", "11", "--rows", "200"]) == 2
    assert "shorter than one image" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        cli.main(["waveform", "--id", "256", "--vcd", str(short)])


@pytest.fixture
def ref_vcd(tmp_path):
    path = tmp_path / "ref.vcd"
    assert cli.main(["waveform", "--id", "42", "--seconds", "0.01", "--vcd", str(path)]) == 0
    return path


@pytest.mark.parametrize("flag, value, message", [
    # Each was a traceback (exit 1, read as "rate below --min-rate"): numpy's uniform, Poisson,
    # seed or disc code rejected the value deep inside the first trial.
    ("--start-us", "nan", "--start-us must be a number of us, got nan"),
    ("--gain-dn", "nan", "--gain-dn must be a number >= 0, got nan"),
    ("--ambient-dn", "inf", "--ambient-dn must be a number >= 0, got inf"),
    ("--columns", "inf", "--columns must be a number >= 1, got inf"),
    ("--seed", "-1", "--seed must be >= 0, got -1"),
    ("--read-noise-dn", "-5", "--read-noise-dn must be a number >= 0, got -5.0"),
    ("--electrons-per-dn", "nan", "--electrons-per-dn must be a number > 0, got nan"),
    ("--exposure-us", "inf", "--exposure-us must be a positive number of us, got inf"),
    # NaN passed every check and, at 100 % success, exited 1 (rate >= nan is false).
    ("--min-rate", "nan", "--min-rate must be in [0, 1], got nan"),
    # 25 million simulated pixels per trial: a MemoryError or minutes, not a lamp image.
    ("--rows", "5000", "a lamp image of 5000 rows x 5000 columns is too large to simulate"),
])
def test_cli_bad_numbers_are_usage_errors(ref_vcd, capsys, flag, value, message):
    argv = ["decode-waveform", str(ref_vcd), "--row-time-us", "11", "--rows", "200", "--trials", "3"]
    assert cli.main(argv + [flag, value]) == 2
    assert f"vlp decode-waveform: {message}" in capsys.readouterr().out


def test_cli_min_rate_bounds(ref_vcd, capsys):
    # The same 100 % run: rate 1 meets --min-rate 1, and 0 is the loosest rate that exists.
    argv = ["decode-waveform", str(ref_vcd), "--row-time-us", "11", "--rows", "200", "--trials", "3"]
    assert cli.main(argv + ["--min-rate", "1"]) == 0
    assert "success rate 1.0000 (3/3)" in capsys.readouterr().out
    assert cli.main(argv + ["--min-rate", "0"]) == 0
    assert cli.main(argv + ["--min-rate", "1.01"]) == 2


def test_cli_vcd_with_an_absurd_timestamp(ref_vcd, tmp_path, capsys):
    # A stamp beyond int64 overflowed (OverflowError traceback) where receiver/signal/vcd.py packed
    # the times into an int64 array (it now refuses it); one that fits but ends the recording at
    # 1e17 s made every trial a steady light (float seconds that large resolve only 16 s), exit 1.
    lines = ref_vcd.read_text().splitlines()
    argv = ["--row-time-us", "11", "--rows", "200", "--trials", "3"]
    huge = tmp_path / "huge.vcd"
    huge.write_text("\n".join(lines[:-1] + ["#99999999999999999999999999", "1!"]) + "\n")
    assert cli.main(["decode-waveform", str(huge), *argv]) == 2
    assert "exceeds 64 bits" in capsys.readouterr().out
    late = tmp_path / "late.vcd"
    late.write_text("\n".join(lines + ["#99999999999999999"]) + "\n")
    assert cli.main(["decode-waveform", str(late), *argv]) == 2
    assert "the recording ends at 1e+08 s, beyond the 1e+06 s" in capsys.readouterr().out


def test_a_flat_clipped_profile_has_no_frame_period_and_no_0_over_0():
    """A clipped lamp's row profile is flat at the clip level over long runs (luminaire eval
    job 133: 13.0 DN exactly): the frame-lag correlation of such an overlap was 0 / 0, a NaN
    that numpy warned about and argmax could pick.  A flat overlap now scores 0: no period,
    no warning; a striped profile beside it still gives its period."""
    import warnings

    from receiver.signal.decoder import _frame_period_chip_rows
    rng = np.random.default_rng(3)
    flat = np.full(140, 13.0)                   # clipped at both ends, a little texture between
    flat[25:115] += rng.normal(0.0, 0.1, 90)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _frame_period_chip_rows(flat, np.arange(140), 3.7, 4.8) is None
        chips = np.repeat(rng.integers(0, 2, 30), 4).astype(float)     # one 30-chip frame of 4 rows each
        striped = np.concatenate([chips, chips, chips[:40]]) * 10.0 + rng.normal(0.0, 0.2, 280)
        period = _frame_period_chip_rows(striped, np.arange(280), 3.7, 4.8)
    assert period is not None and abs(period - 4.0) < 0.05
