"""``readout_axis: auto`` in a camera profile: locate follows each frame's stripes
(receiver.readout.lamps_readout_axis) and says which axis it took; nothing below it sees "auto"."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from receiver.camera.profile import ProfileError, default_profile, profile_from_dict, profile_to_dict
from receiver.image.measure import measure_lamps
from receiver.locate import STATUS_NO_LAMPS, STATUS_READOUT_AXIS_UNKNOWN, locate
from receiver.readout import lamps_readout_axis
from receiver.simulate import RenderOptions, real_luminaire_options, render, simulate_to_files

from test_real_luminaire import PAIR, pair_db  # noqa: F401 (lamps 17, 42; their database)

AUTO = dataclasses.replace(default_profile(), readout_axis="auto")


def rendered(axis, options, **kw):
    profile = dataclasses.replace(default_profile(), readout_axis=axis)
    return render(PAIR, profile, 3000.0, (0.3, 0.05, 0.6), pitch=np.radians(6), seed=4, options=options, **kw)


@pytest.mark.parametrize("options", [RenderOptions(), real_luminaire_options()], ids=["default", "luminaire"])
def test_the_same_lamps_along_rows_and_columns_locate_with_auto(pair_db, options):
    fixes = {}
    for axis in ("rows", "columns"):
        gray, _ = rendered(axis, options)
        fix = locate(gray, pair_db, AUTO, focal_px=3000.0)
        assert fix.status == "ok", fix.message
        assert fix.readout_axis_detected == axis and fix.to_json()["readout_axis_detected"] == axis
        fixed = locate(gray, pair_db, dataclasses.replace(AUTO, readout_axis=axis), focal_px=3000.0)
        assert np.allclose(fix.position_m, fixed.position_m)        # auto is the right fixed axis
        fixes[axis] = fix
    for fix in fixes.values():
        assert sorted(r.id for r in fix.lamps if r.used) == [17, 42]
    # the same scene either way: the same place, to the rendering noise
    assert np.linalg.norm(fixes["rows"].position_m - fixes["columns"].position_m) < 0.01


def test_a_frame_without_stripes_under_auto_says_the_axis_is_unknown(pair_db):
    # A 15 ms exposure spans ten frames: each line sees the LED on about half the time, no stripes.
    steady = dataclasses.replace(default_profile(exposure_us=15000.0))
    gray, _ = render(PAIR, steady, 3000.0, (0.3, 0.0, 0.6), seed=4, options=RenderOptions(clutter=False))
    fix = locate(gray, pair_db, dataclasses.replace(AUTO, exposure_s=15e-3), focal_px=3000.0)
    assert fix.status == STATUS_READOUT_AXIS_UNKNOWN
    assert "readout_axis auto" in fix.message and "no lamp blob is striped" in fix.message
    assert fix.readout_axis_detected is None and not np.isfinite(fix.position_m).any()
    blank = np.full((AUTO.height, AUTO.width), 12, np.uint8)
    fix = locate(blank, pair_db, AUTO, focal_px=3000.0)
    assert fix.status == STATUS_NO_LAMPS and "along rows and columns" in fix.message


def test_lamps_readout_axis_votes_and_reuses_given_blobs():
    gray, _ = rendered("columns", RenderOptions(clutter=False))
    vote = lamps_readout_axis(gray, 11e-6)
    assert vote.axis == "columns" and vote.counts["columns"] >= 2 > vote.counts["rows"]
    again = lamps_readout_axis(gray, 11e-6, {"rows": []})
    assert again.blobs["rows"] == [] and again.axis == "columns"


def test_an_auto_profile_is_valid_but_must_be_resolved_before_measuring():
    d = profile_to_dict(AUTO)
    assert d["readout_axis"] == "auto" and profile_from_dict(d).readout_axis == "auto"
    with pytest.raises(ProfileError, match="one of"):
        profile_from_dict(dict(d, readout_axis="diagonal"))
    with pytest.raises(ProfileError, match="auto"):
        AUTO.n_lines
    assert AUTO.with_readout_axis("columns").n_lines == AUTO.width
    with pytest.raises(ProfileError):
        AUTO.with_readout_axis("auto")
    gray, _ = rendered("rows", RenderOptions(clutter=False))
    with pytest.raises(ValueError, match="auto"):
        measure_lamps(gray, AUTO)


def test_camera_init_writes_auto_when_asked(tmp_path, capsys):
    from receiver.cli import main as cli_main
    photo = tmp_path / "photo.jpg"
    simulate_to_files(photo, PAIR, dataclasses.replace(default_profile(), readout_axis="columns"), 3000.0,
                      (0.3, 0.0, 0.6), seed=4, options=RenderOptions())
    out = tmp_path / "auto.json"
    assert cli_main(["camera", "init", str(out), "--from-image", str(photo), "--readout-axis", "auto"]) == 0
    assert "readout axis auto" in capsys.readouterr().out
    assert json.loads(out.read_text())["readout_axis"] == "auto"
    detected = tmp_path / "detected.json"                              # default: what the stripes say
    assert cli_main(["camera", "init", str(detected), "--from-image", str(photo)]) == 0
    assert json.loads(detected.read_text())["readout_axis"] == "columns"


def test_calibrate_rows_follows_the_stripes_of_an_auto_profile_and_keeps_it_auto(tmp_path, capsys):
    from receiver.cli import main as cli_main
    photo = tmp_path / "photo.jpg"
    columns = dataclasses.replace(default_profile(), readout_axis="columns")
    simulate_to_files(photo, PAIR, columns, 3000.0, (0.3, 0.0, 0.6), seed=4, options=RenderOptions())
    cam = tmp_path / "cam.json"
    assert cli_main(["camera", "init", str(cam), "--from-image", str(photo), "--readout-axis", "auto",
                     "--exposure-us", "83"]) == 0
    capsys.readouterr()
    assert cli_main(["camera", "calibrate-rows", str(photo), "--camera", str(cam), "--write"]) == 0
    out = capsys.readouterr().out
    assert "decoded ID" in out
    written = json.loads(cam.read_text())
    assert written["readout_axis"] == "auto"
    assert written["row_time_us"] == pytest.approx(11.0, rel=1e-3)


def test_vlp_locate_with_an_auto_profile_file(tmp_path, capsys, pair_db):
    from receiver.cli import main as cli_main
    photo = tmp_path / "portrait.jpg"
    columns = dataclasses.replace(default_profile(), readout_axis="columns")
    simulate_to_files(photo, PAIR, columns, 3000.0, (0.3, 0.05, 0.6), pitch=np.radians(6), seed=4,
                      options=RenderOptions())
    cam = tmp_path / "auto.json"
    cam.write_text(json.dumps(dict(profile_to_dict(AUTO), focal_px=3000.0)))
    assert cli_main(["locate", str(photo), "--db", pair_db, "--camera", str(cam)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "ok" and out["readout_axis_detected"] == "columns"
    assert sorted(d["id"] for d in out["lamps"] if d["used"]) == [17, 42]
    assert all(d["outline_check"]["ok"] for d in out["lamps"] if d["used"])
