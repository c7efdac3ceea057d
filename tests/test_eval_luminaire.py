"""`vlp eval luminaire` (receiver/eval/luminaire.py): a quick run on the real-luminaire preset."""
from __future__ import annotations

import json

import numpy as np
import pytest

from receiver import simulate
from receiver.eval import EXPERIMENTS
from receiver.eval import luminaire as L
from receiver.geometry.attitude import rotation_from_euler


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("luminaire")
    return out, L.run(out, quick=True, workers=1, seed=0)


def test_quick_run_writes_the_report_summary_and_figures(quick):
    out, s = quick
    assert L.NAME in EXPERIMENTS
    for name in ("report.md", "summary.json", "records.json", "outline.png", "sample.png"):
        assert (out / name).stat().st_size > 0, name
    text = (out / "report.md").read_text()
    assert "Quick run" in text and "vlp eval luminaire" in text
    for section in ("## The preset", "## Results against the issue's targets", "## Per case", "## Clutter",
                    "## Lamps that missed a target"):
        assert section in text
    assert "clutter_scale" in text                      # the preset's knobs are listed against the default's
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["quick"] is True and on_disk["frames"] == s["frames"]
    assert s["frames"] == 2 * sum(n for _, n in L.FRAMES.values())
    assert len(json.loads((out / "records.json").read_text())) == s["frames"]
    assert set(s["cases"]) == set(L.FRAMES)


def test_quick_run_measures_what_the_issue_asks(quick):
    _, s = quick
    # Both axes are read off the stripes; every lamp-free frame would make this fail.
    for axis in ("rows", "columns"):
        assert s["axis"][axis]["n"] == s["frames"] / 2 and s["axis"][axis]["rate"] == 1.0
    ob = s["outline_big"]
    assert ob["lamps"] >= 3 and ob["fitted"] >= 3
    assert ob["centre_median_px"] <= 0.1 and ob["axes_rel_max"] <= 0.002
    assert s["outline_on_hotspot_or_core"]["count"] == 0
    # Every frame carries the preset's clutter; steady blobs are never lamps, tones are named.
    assert s["clutter"]["window"]["items"] == s["clutter"]["disc"]["items"] == s["frames"]
    assert s["steady_not_blinking"]["n"] >= 1 and s["steady_not_blinking"]["k"] == s["steady_not_blinking"]["n"]
    assert s["tone_reported_tone"]["n"] >= 1 and s["tone_reported_tone"]["k"] == s["tone_reported_tone"]["n"]
    assert s["tone_frequency_rel_err_max"] < 0.01
    assert s["wrong_ids"] == 0
    assert s["ids_in_budget"]["n"] >= 1
    assert s["pose"]["frames"] == 2 and np.isfinite(s["pose"]["median_3d_m"]["default"])
    for f in s["failing_cases"]:
        assert f["why"] and 0 <= f["index"] < s["frames"]


def test_headline_rows_have_the_summary_layout(quick, tmp_path):
    out, _ = quick
    assert L.headline_rows(tmp_path) == []
    (tmp_path / L.NAME).mkdir()
    (tmp_path / L.NAME / "summary.json").write_text((out / "summary.json").read_text())
    rows = L.headline_rows(tmp_path)
    assert len(rows) == 7 and all(len(r) == 7 for r in rows)
    assert all(r[0].startswith("luminaire: ") and r[0].endswith("(quick)") for r in rows)
    assert rows[0][2] == "100.0 / 100.0" and rows[0][6] == "≥ 99.5"
    from receiver.eval.summary import headline_rows
    assert [r for r in headline_rows(tmp_path) if r[0].startswith("luminaire")] == rows    # in reports/README.md


@pytest.mark.parametrize("axis", ["rows", "columns"])
def test_a_lamp_lands_where_asked_at_the_size_asked(axis):
    profile = L.profile_for(axis)
    R = rotation_from_euler(0.1, -0.05, 0.7)
    for u, v, d in ((300.0, 400.0, 60.0), (700.0, 700.0, 900.0)):
        lamp = simulate.SimLamp(5, L.lamp_at_pixel(u, v, d, profile, R))
        g = simulate.lamp_geometry(lamp, profile.K(L.FOCAL_PX), (0.0, 0.0, 0.0), R)
        assert np.hypot(*(g["centre"] - [u, v])) < 0.02 * d + 1
        assert 0.9 < 2 * g["axes"][1] / d < 1.12


def test_cut_placements_cross_the_frame_border():
    profile = L.profile_for("rows")
    rng = np.random.default_rng(3)
    for _ in range(20):
        d = 300.0
        u, v = L.draw_placement(rng, d, profile, cut=True)
        inside = min(u, v, profile.width - 1 - u, profile.height - 1 - v)
        assert -0.5 * d < inside < 0.5 * d
