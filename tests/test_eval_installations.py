"""The multi-installation machinery of the evaluation (receiver/eval/installations.py): the
median and 10-90 % range over installations, the seeds, the simulated tilt of the prior
experiment, and the paper method's one-time f0 when there is none."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from receiver.eval import common as C
from receiver.eval import installations as I


def test_spread_is_median_and_10_90_range_of_finite_values():
    # 0.1 ... 1.0 and one installation without a number: median 0.55; the 10 % point lies 0.9 of
    # the way from the 1st to the 2nd sorted value (linear interpolation over 9 gaps), 0.19; the
    # 90 % point 0.1 of the way from the 9th to the 10th, 0.91.
    values = [0.1 * k for k in range(10, 0, -1)] + [float("nan")]
    s = I.spread(values)
    assert s["n"] == 10
    assert (s["median"], s["p10"], s["p90"]) == pytest.approx((0.55, 0.19, 0.91), abs=1e-12)
    assert (s["min"], s["max"]) == pytest.approx((0.1, 1.0))
    assert len(s["values"]) == 11 and math.isnan(s["values"][-1])
    assert I.fmt_spread(s, 2, 100) == "55.00 (19.00-91.00)"
    empty = I.spread([None, float("nan")])
    assert empty["n"] == 0 and I.fmt_spread(empty) == "n/a"


def test_aggregate_takes_each_metric_over_installations():
    per = [{"ours|mean_m": 0.02, "paper|mean_m": 0.3}, {"ours|mean_m": 0.06, "paper|mean_m": float("nan")},
           {"ours|mean_m": 0.04, "paper|mean_m": 0.1}]
    agg = I.aggregate(per)
    assert set(agg) == {"ours|mean_m", "paper|mean_m"}
    assert agg["ours|mean_m"]["median"] == pytest.approx(0.04)
    assert (agg["ours|mean_m"]["p10"], agg["ours|mean_m"]["p90"]) == pytest.approx((0.024, 0.056))
    assert agg["paper|mean_m"]["n"] == 2 and agg["paper|mean_m"]["median"] == pytest.approx(0.2)


def test_installation_seeds_start_at_the_run_seed():
    assert I.installation_seeds(7, 3) == [7, 8, 9]
    with pytest.raises(ValueError):
        I.installation_seeds(0, 0)


def test_prior_experiment_tilt_has_the_stated_sd():
    """The simulator's cap of twice the sd gives that per-component sd (what the prior is told)."""
    realism = replace(C.Realism(), lamp_tilt_max_deg=I.tilt_max_for_sd(1.0))
    assert I.tilt_sd_deg(realism) == pytest.approx(1.0)
    comps, tilts = [], []
    for seed in range(600):
        inst = C.make_installation(C.PAPER_LAMPS, realism, seed)
        for lamp in inst.true_lamps:
            n = np.asarray(lamp.normal, float)
            comps += list(np.degrees(n[:2] / -n[2]))
        tilts += [x["tilt_deg"] for x in inst.summary()]
    assert max(tilts) <= 2.0 + 1e-9
    assert np.std(comps) == pytest.approx(1.0, rel=0.05)      # 2400 components: sd of the sd ~1.5 %


def test_paper_f0_variant_without_a_level_photo_has_no_fix():
    """A phone whose level photo gave no f0: the paper+f0 variant reports it, never a fix."""
    scene = replace(C.paper_scene(0, (C.PAPER_F0,)), paper_f0_px=float("nan"))
    job = C.FrameJob(0, (0.3, 0.2, 0.5), math.radians(20), 0.0, 0.3, 3000.0, 1, 0.8)
    rec = C.run_frame((scene, job))
    v = rec["variants"][C.PAPER_F0]
    assert v["status"] == "no_f0" and not v["ok"] and all(math.isnan(x) for x in v["position_m"])
    assert rec["decode"] == [] and not C.pose_errors(rec, C.PAPER_F0)["ok"]


def test_one_frame_per_point_cycles_the_orientations_over_the_grid():
    """calibrated and third_lamp over installations: one frame per point, orientation point mod 3,
    each with the pose that point and orientation have in the full design."""
    from receiver.eval import calibrated, static
    scene = C.paper_scene(0, (C.OURS,))
    full = static.make_jobs(scene, 0, False, n_images=1, focal_px=3000.0)
    jobs = calibrated.one_frame_per_point(full, static.N_ORIENTATIONS)
    assert [j.tags["point"] for j in jobs] == list(range(49))
    assert [j.tags["orientation"] for j in jobs] == [p % 3 for p in range(49)]
    pose = {(j.tags["point"], j.tags["orientation"]): (j.position_m, j.pitch, j.roll, j.azimuth) for j in full}
    assert all(pose[j.tags["point"], j.tags["orientation"]] == (j.position_m, j.pitch, j.roll, j.azimuth) for j in jobs)
    assert calibrated.frames_design(False, 1) == "full" and calibrated.frames_design(False, 10) == "one per point"
