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
from receiver.eval import MULTI_INSTALLATION, bound, decode, focal, static
from receiver.eval import rebound

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def reports(tmp_path_factory):
    """Every experiment once, quick, through the CLI, into one reports directory."""
    out = tmp_path_factory.mktemp("reports")
    codes = {}
    for name in ("static", "posture", "focal", "decode", "dynamic", "latency", "calibrated", "third_lamp", "prior"):
        # Two installations where the experiment takes several: the aggregation is then exact to check.
        extra = ["--installations", "2"] if name in MULTI_INSTALLATION else []
        codes[name] = main(["eval", name, "--out", str(out / name), "--quick", "--workers", "2", "--seed", "3"]
                           + extra)
    return out, codes


def _png_ok(path: Path) -> bool:
    img = cv2.imread(str(path))
    return img is not None and img.shape[0] > 100 and img.shape[1] > 100 and img.std() > 1


def _summary(out: Path, name: str) -> dict:
    return json.loads((out / name / "summary.json").read_text())


def _records(out: Path, name: str) -> list:
    return json.loads((out / name / "records.json").read_text())


# Frames of each experiment's quick design (receiver/eval/<name>.py, quick=True), two installations
# where it takes several (focal: 2 x 2 frames + its ablation, 4 x the first one's tilted frame;
# prior: 2 settings x 2 installations x 3 points; calibrated, third_lamp: 2 installations x 3 points;
# dynamic: 2 walks of 3 frames).
QUICK_FRAMES = {"static": 6, "posture": 10, "focal": 8, "decode": 12, "dynamic": 6, "calibrated": 6, "third_lamp": 6,
                "prior": 12}


def _first(records: list, seed: int = 3) -> list:
    """The records of the first installation (the experiment's seed) of a multi-installation run."""
    return [r for r in records if r["tags"].get("installation", seed) == seed]


def _wrap(a):
    return (np.asarray(a, float) + np.pi) % (2 * np.pi) - np.pi


def _frame_e3d(records: list, variant: str) -> list:
    """3-D errors (m) of the frames where ``variant`` has a fix, from each record's own truth and
    estimate (not from the experiment's statistics code)."""
    return [float(np.linalg.norm(np.subtract(r["variants"][variant]["position_m"], r["truth"]["position_m"])))
            for r in records if r["variants"][variant]["ok"]]


def _failures(records: list, variant: str) -> list:
    """(status, camera tilt in deg) of the frames where ``variant`` has no fix."""
    return [(r["variants"][variant]["status"], math.degrees(r["truth"]["tilt_rad"]))
            for r in records if not r["variants"][variant]["ok"]]


@pytest.mark.parametrize("name,pngs", [
    ("static", ["sample.png", "error_map.png", "cdf.png", "horizontal.png"]),
    ("posture", ["sample.png", "angle_errors.png", "cdf.png"]),
    ("focal", ["sample.png", "focal_vs_tilt.png", "lamp_tilt_ablation.png"]),
    ("decode", ["sample.png", "decode_accuracy.png"]),
    ("dynamic", ["sample.png", "track.png", "error_along_track.png"]),
    ("latency", ["sample.png", "latency.png"]),
    ("calibrated", ["sample.png", "error_map.png", "cdf.png"]),
    ("third_lamp", ["sample.png", "error_map.png", "angle_cdf.png"]),
    ("prior", ["sample.png"]),
])
def test_experiment_outputs(reports, name, pngs):
    out, codes = reports
    assert codes[name] == 0
    for png in pngs:
        assert _png_ok(out / name / png), png
    # The run is the one asked for: its name, seed and the quick design's size.
    s = _summary(out, name)
    assert (s["experiment"], s["seed"], s["quick"]) == (name, 3, True)
    if name == "latency":
        assert s["runs"] == 4                                  # quick: 4 runs over 2 frames
    else:
        assert s["frames"] == QUICK_FRAMES[name] == len(_records(out, name))
    text = (out / name / "report.md").read_text()
    assert "--seed 3" in text and "Quick run" in text
    if name not in ("decode", "calibrated", "prior"):
        assert "paper method" in text and "ours" in text
    if name in MULTI_INSTALLATION:
        assert "--installations 2" in text
    assert "Realism" in text and "k1 k2 p1 p2 k3" in text


def _consistent(stats: dict, records: list, variant: str, failed: int, max_m: float) -> None:
    """The summary's frame statistics are those of the records' own errors, one per frame with a
    fix, and the largest is below ``max_m`` (about 3x the value measured at --seed 3)."""
    e = _frame_e3d(records, variant)
    assert stats["n"] == len(e) == len(records) - failed
    if e:
        assert (stats["min"], stats["median"], stats["max"]) == pytest.approx((min(e), np.median(e), max(e)))
        assert max(e) < max_m, (variant, max(e))


def test_static_numbers(reports):
    out, _ = reports
    s = _summary(out, "static")
    records = _records(out, "static")
    inst = s["installations"]
    assert (inst["n"], inst["seeds"], inst["frames_per_installation"]) == (2, [3, 4], 3)
    assert all(set(r["variants"]) == {C.PAPER_F0, C.PAPER, C.OURS, C.OURS_PRIOR} for r in records)
    # One phone per installation: all its frames share its f, and the two phones differ.
    for seed, f in zip(inst["seeds"], inst["phones_px"]):
        assert {r["truth"]["focal_px"] for r in _first(records, seed)} == {f}
    assert inst["phones_px"][0] != inst["phones_px"][1]
    # The paper's f0 from each phone's level photo (Eq. 22) is within 2 % of its f (measured
    # -0.9 % and +0.01 %: both lamps near the image centre, where the residual distortion is ~0).
    for level, f in zip(inst["level_photos"], inst["phones_px"]):
        assert level["lamps"] == 2 and abs(level["f0_px"] / f - 1) < 0.02
    # The solver statistics are the first installation's (seed 3). Measured (m): paper 0.16-0.93
    # (both f0s), ours 0.041, ours + prior 0.041-0.10.
    first = _first(records)
    assert len(first) == 3
    for name, max_m in ((C.PAPER_F0, 3.0), (C.PAPER, 3.0), (C.OURS, 0.12), (C.OURS_PRIOR, 0.3)):
        v = s["solvers"][name]
        _consistent(v["frame_e3d_m"], first, name, v["failed_frames"], max_m)
        assert len(s["points"][name]) == 3
    # In each installation ours alone gives up on the level frame (near fronto-parallel f is
    # unobservable) and says so; the other solvers return a fix there.
    for seed in inst["seeds"]:
        (level,) = [r for r in _first(records, seed) if r["tags"]["point"] == 0]
        assert math.degrees(level["truth"]["tilt_rad"]) < 1.0
        assert level["variants"][C.OURS]["status"] == "focal_unobservable"
        assert all(level["variants"][n]["ok"] for n in (C.PAPER_F0, C.PAPER, C.OURS_PRIOR))


def test_posture_focal_dynamic_numbers(reports):
    out, _ = reports
    p = _summary(out, "posture")
    records = _first(_records(out, "posture"))
    # Quick sweeps: pitch and roll at -30 and +30 deg, one azimuth; every frame fixed by both.
    frames = {"pitch": 2, "roll": 2, "azimuth": 1}
    for name in (C.PAPER_F0, C.PAPER, C.OURS):
        for k, sweep in enumerate(("pitch", "roll", "azimuth")):
            v = p["solvers"][name][sweep]
            o = v["overall_deg"]
            assert (v["frames"], v["failed"], o["n"]) == (frames[sweep], 0, frames[sweep])
            # The swept angle's error from each record; measured <= 1.04 deg (paper, pitch),
            # <= 0.85 deg (ours).
            e = [math.degrees(abs(_wrap(r["variants"][name]["euler_rad"][k] - r["truth"]["euler_rad"][k])))
                 for r in records if r["tags"]["sweep"] == sweep]
            assert o["mean"] == pytest.approx(np.mean(e)) and max(e) < 3.0, (name, sweep, e)
    f = _summary(out, "focal")
    assert set(f["solvers"]) == {C.PAPER_F0, C.PAPER, C.OURS, C.OURS_PRIOR}
    assert set(f["ablation"]) == {f"{label}|{n}" for label in list(focal.ABLATIONS) + [focal.MAIN_LABEL]
                                  for n in (C.PAPER, C.OURS)}
    # Median |f error| at tilt > 10 deg (the first installation), measured 7.0 % (paper, either
    # f0) and 0.26 % (ours, with or without the prior: the data fix f there).
    assert f["solvers"][C.PAPER]["median_abs_ef_tilt_gt_10"] < 0.25
    assert f["solvers"][C.PAPER_F0]["median_abs_ef_tilt_gt_10"] < 0.25
    assert f["solvers"][C.OURS]["median_abs_ef_tilt_gt_10"] < 0.007
    assert f["solvers"][C.OURS_PRIOR]["median_abs_ef_tilt_gt_10"] < 0.007
    d = _summary(out, "dynamic")
    all_records = _records(out, "dynamic")
    # One walk per installation, each with its own phone; "solvers" describes the first walk.
    assert (d["installations"]["n"], d["installations"]["seeds"], d["frames"]) == (2, [3, 4], 6)
    for seed, fp in zip(d["installations"]["seeds"], d["installations"]["phones_px"]):
        assert {r["truth"]["focal_px"] for r in _first(all_records, seed)} == {fp}
    records = _first(all_records)
    assert len(records) == 3 and set(d["solvers"]) == {C.PAPER_F0, C.PAPER, C.OURS, "ours-2", C.OURS_PRIOR,
                                                       C.OURS_CALIBRATED}
    # The paper method's f0 as published: each walk's phone, one level photo (all ten lamps in
    # view) below the lamps' centre: within 1 % of its f (measured 0.998-1.004 at seeds 0-2).
    for lv, fp in zip(d["installations"]["level_photos"], d["installations"]["phones_px"]):
        assert lv["true_px"] == fp and lv["lamps"] == 10 and abs(lv["f0_px"] / fp - 1) < 0.01
    # The walk is near level (tilt ~2 deg): ours alone has no f there and says so on every
    # frame; with a prior or the calibrated f every frame is fixed.  Measured (m): paper
    # 0.20-0.25, ours + prior 0.021-0.046, ours + calibrated f 0.0045-0.0097.
    for name, max_m in ((C.PAPER_F0, 0.75), (C.PAPER, 0.75), (C.OURS, 0.0), ("ours-2", 0.0), (C.OURS_PRIOR, 0.15),
                        (C.OURS_CALIBRATED, 0.03)):
        v = d["solvers"][name]
        _consistent(v["e3d_m"], records, name, v["failed"], max_m)
        failures = _failures(records, name)
        if name in (C.OURS, "ours-2"):
            assert len(failures) == 3 and all(st == "focal_unobservable" and t < 5 for st, t in failures)
        else:
            assert failures == []


def test_decode_numbers(reports):
    out, _ = reports
    s = _summary(out, "decode")
    o = s["overall"]
    assert o["frames"] == 12                      # 6 points x 2 frames
    # Inside the decoder's envelope every frame decodes both IDs (the decoder's own tests: 100 %),
    # never a wrong one; the rate and its interval are those of that count.
    assert (o["frames_ok"], o["lamps_wrong_id"]) == (12, 0)
    assert o["rate"] == o["frames_ok"] / o["frames"]
    assert o["ci95"] == pytest.approx(list(C.wilson(o["frames_ok"], o["frames"])))
    points = s["points"].values()
    assert len(points) == 6 and sum(pt["frames"] for pt in points) == 12
    assert sum(pt["frames_ok"] for pt in points) == o["frames_ok"]
    assert all(pt["lamps"] == 2 * pt["frames"] for pt in points)
    assert s["full_frame_check"] == {"frames": 1, "frames_ok": 1, "lamps": 2, "lamps_ok": 2}
    records = json.loads((out / "decode" / "records.json").read_text())
    assert all(len(r["lamps"]) == 2 for r in records)     # both lamps whole in every crop


def test_latency_numbers(reports):
    out, _ = reports
    s = _summary(out, "latency")
    med, alone = s["median_ms"], s["solver_only_ms"]
    for name in (C.PAPER, C.OURS):
        m = med[name]
        # The pipeline holds its stages (medians of sums: allow 10 %), the total adds the JPEG.
        stages = m["detect"] + m["ellipse"] + m["decode_id"] + m["solve"]
        assert 0.9 * stages <= m["pipeline"] <= m["total"]
        assert m["total"] == pytest.approx(m["decode_jpeg"] + m["pipeline"], rel=0.1)
        assert alone[name]["n"] == 20                          # max(4 runs, 20) solver calls
        # The solver alone on the first frame's fits against its stage in the pipeline
        # (measured 3.5 vs 4.0 ms, 51 vs 52 ms; a shared host has stalled one side by 2x).
        assert 1 / 3 < alone[name]["median"] / m["solve"] < 3.0
    # The two solvers see the same decoded JPEGs (one decode per run, timed once).
    assert med[C.PAPER]["decode_jpeg"] == med[C.OURS]["decode_jpeg"]
    # Ours is the faster solver: measured 0.07x the paper's method's grid search.
    assert alone[C.OURS]["median"] < 0.3 * alone[C.PAPER]["median"]
    phases = s["solver_phase_median_ms"]
    assert set(phases[C.OURS]) == {"search", "refine"} and set(phases[C.PAPER]) == {"search"}
    assert sum(phases[C.OURS].values()) <= 1.2 * alone[C.OURS]["median"]


def _grid_means(records: list, variant: str) -> list:
    """Per installation (in seed order), the grid mean 3-D error (m) of the points' mean positions,
    from the records alone: the aggregation's input, computed apart from the experiment's code."""
    out = []
    for seed in sorted({r["tags"]["installation"] for r in records}):
        errs = []
        for p in sorted({r["tags"]["point"] for r in _first(records, seed)}):
            recs = [r for r in _first(records, seed) if r["tags"]["point"] == p]
            ok = [r["variants"][variant]["position_m"] for r in recs if r["variants"][variant]["ok"]]
            if ok:
                errs.append(float(np.linalg.norm(np.mean(ok, axis=0) - recs[0]["truth"]["position_m"])))
        out.append(float(np.mean(errs)) if errs else float("nan"))
    return out


def _median_range_cm(values: list) -> str:
    """median (10-90 %) in cm of two values, written out: the 10 % point of two sorted values a, b
    is a + 0.1 (b - a) (linear interpolation)."""
    a, b = sorted(values)
    return f"{50 * (a + b):.2f} ({100 * (a + 0.1 * (b - a)):.2f}-{100 * (b - 0.1 * (b - a)):.2f})"


def _median_range(values: list, nd: int = 2, scale: float = 100.0) -> str:
    """median (10-90 %) of the finite ones of one or two values, written out as _median_range_cm."""
    v = sorted(x for x in values if x is not None and np.isfinite(x))
    a, b = v[0], v[-1]
    return f"{scale * (a + b) / 2:.{nd}f} ({scale * (a + 0.1 * (b - a)):.{nd}f}-{scale * (b - 0.1 * (b - a)):.{nd}f})"


def _bound_from_records(out: Path, name: str) -> list[dict]:
    """Per installation, the bound model's efficient solver recomputed here from the run's records
    (their true poses, phones and seeds) with the edge noise the run measured."""
    s = _summary(out, name)
    inst = s["installations"]
    noise = inst.get("edge_noise") or s["edge_noise"]
    nominal, metrics = rebound.EXPERIMENTS[name]
    runs = rebound.runs_from_records(_records(out, name), inst["seeds"], inst["frames_per_installation"], nominal)
    got = [metrics(r, noise["lit_share"] / noise["sigma_px"] ** 2, 1) for r in runs]
    # What the experiment recorded as it ran is what its records give.
    for g, m in zip(got, inst["per_installation"]):
        assert {k: float("nan") if m[k] is None else m[k] for k in g} == pytest.approx(g, nan_ok=True)
    return got


def test_readme_headline_table(reports):
    out, _ = reports
    readme = (out / "README.md").read_text()
    table = readme.split("| metric |", 1)[1].split("\n\n", 1)[0].splitlines()[2:]     # the headline table
    rows = {cells[0]: cells[1:] for cells in ([c.strip() for c in line.strip().strip("|").split("|")]
                                              for line in table)}
    # Each headline row holds this run's own numbers (not only the paper's published constants,
    # which are in the template whatever the run gave): the static ones are the median and
    # 10-90 % range over the two installations of grid means recomputed here from the records.
    st, po, la = (_summary(out, n) for n in ("static", "posture", "latency"))
    records = _records(out, "static")
    over = ", median (10-90 %) over 2 installations (quick)"
    setting = rows[f"static: mean 3-D error per point (cm){over}"][0]
    assert "tilt ≤ 1°" in setting and "survey 3 mm" in setting and "matched" in setting
    ours, paper = _grid_means(records, C.OURS), _grid_means(records, C.PAPER_F0)
    bound_means = [m["bound|efficient_mean_m"] for m in st["installations"]["per_installation"]]
    assert rows[f"static: mean 3-D error per point (cm){over}"][1:] == [
        _median_range_cm(ours), _median_range_cm(paper), _median_range_cm(bound_means), "7.91", "≤ 2"]
    assert rows[f"static: mean / max 3-D error per point, paper method with f0 per photo (cm){over}"][2].startswith(
        _median_range_cm(_grid_means(records, C.PAPER)) + " / ")
    # Every row states the simulated installation and our prior.
    assert all(r[0] for r in rows.values())
    for sd, told, matched in ((1, 1, "matched"), (1, 0.25, "mismatched"), (0.25, 0.25, "matched"),
                              (0.25, 1, "mismatched")):
        key = (f"prior, simulated tilt sd {sd:g}°, ours told {told:g}°: mean / max 3-D error per point (cm), "
               "median (10-90 %) over 2 installations, 1 frame per point (quick)")
        assert f"tilt sd {sd:g}°" in rows[key][0] and f"prior tilt sd {told:g}° ({matched})" in rows[key][0]
    for sweep, published in (("pitch", "1.58"), ("roll", "0.89"), ("azimuth", "0.67")):
        vals = sorted(m[f"{C.OURS}|{sweep}_deg"] for m in po["installations"]["per_installation"])
        a, b = vals
        assert rows[f"posture: mean {sweep} error (°){over}"][1] == \
            f"{(a + b) / 2:.3f} ({a + 0.1 * (b - a):.3f}-{b - 0.1 * (b - a):.3f})"
        assert rows[f"posture: mean {sweep} error (°){over}"][4:] == [published, "≤ 0.3"]
    # Calibrated and third lamp: the median (10-90 %) of the two installations' grid means, from the records.
    ca, tl = _records(out, "calibrated"), _records(out, "third_lamp")
    over_cal = ", median (10-90 %) over 2 installations, 3 frames each"
    key = f"static, one phone per installation with f calibrated from 4 photos: mean / max 3-D error per point (cm){over_cal} (quick)"
    assert rows[key][1].startswith(_median_range_cm(_grid_means(ca, C.OURS_CALIBRATED)) + " / ")
    key = ("third lamp in view, f per photo: mean / max 3-D error per point (cm); mean pitch / roll / azimuth error (°); "
           f"median abs f error, tilt > 10° (%){over_cal} (quick)")
    assert rows[key][1].startswith(_median_range_cm(_grid_means(tl, C.OURS)) + " / ")
    assert rows[key][2].startswith(_median_range_cm(_grid_means(tl, C.PAPER_F0)) + " / ")    # f0 as published
    assert rows[key.replace("f per photo", "paper method with f0 per photo")][2].startswith(
        _median_range_cm(_grid_means(tl, C.PAPER)) + " / ")
    # The bound column, recomputed from each experiment's records (the same installations and poses).
    tl_bound = _bound_from_records(out, "third_lamp")
    assert rows[key][3].startswith(" / ".join(_median_range([b[f"efficient|{k}_m"] for b in tl_bound])
                                              for k in ("mean", "max")) + "; ")
    assert rows[key][3].endswith(_median_range([b["efficient|focal_abs_tilted"] for b in tl_bound]))
    key = key.replace("f per photo", "f calibrated")
    assert rows[key][1].startswith(_median_range_cm(_grid_means(tl, C.OURS_CALIBRATED)) + " / ")
    assert rows[key][3].startswith(_median_range([b["efficient+f_known|mean_m"] for b in tl_bound]) + " / ")
    assert rows[key][3].endswith("; n/a: f known")
    ca_bound = _bound_from_records(out, "calibrated")
    key = f"static, one phone per installation with f calibrated from 4 photos: mean / max 3-D error per point (cm){over_cal} (quick)"
    assert rows[key][3] == (" / ".join(_median_range([b[f"efficient+f_known|{k}_m"] for b in ca_bound])
                                       for k in ("mean", "max")) + "; f known (the calibration's error left out)")
    po_bound = _bound_from_records(out, "posture")
    for sweep in ("pitch", "roll", "azimuth"):
        assert rows[f"posture: mean {sweep} error (°){over}"][3] == _median_range(
            [b[f"efficient|{sweep}_deg"] for b in po_bound], 3, 1.0)
    fo_bound = _bound_from_records(out, "focal")
    assert rows[f"focal: median abs f error, tilt > 10° (%){over}"][3] == _median_range(
        [b["efficient|median_abs_ef_tilt_gt_10"] for b in fo_bound])
    assert rows[f"focal: median abs f error, tilt > 10°, ours + 5 % prior (%){over}"][3] == _median_range(
        [b["efficient+prior|median_abs_ef_tilt_gt_10"] for b in fo_bound]) + " (5 % focal prior)"
    dy = _records(out, "dynamic")
    walk_medians = [float(np.median(_frame_e3d(_first(dy, seed), C.OURS_CALIBRATED))) for seed in (3, 4)]
    key = ("dynamic: median 3-D error, ours with f calibrated from photos (cm), median (10-90 %) over 2 walks, "
           "one per installation, 3 frames each (quick)")
    assert rows[key][1].startswith(_median_range_cm(walk_medians) + "; frames with a fix ")
    paper_walks = [float(np.median(_frame_e3d(_first(dy, seed), C.PAPER_F0))) for seed in (3, 4)]
    key0 = ("dynamic: median 3-D error along the walk (cm), median (10-90 %) over 2 walks, one per installation, "
            "3 frames each (quick)")
    assert rows[key0][2].startswith(_median_range_cm(paper_walks) + "; frames with a fix ")     # f0 as published
    dy_bound = _bound_from_records(out, "dynamic")
    assert rows[key][3] == (_median_range([b["efficient+f_known|median_m"] for b in dy_bound]) + "; frames with a fix "
                            + _median_range([b["efficient+f_known|fixed_frames"] for b in dy_bound], 0, 1.0)
                            + " of 3 (f known)")
    # Every headline row of these experiments has a bound, or says why not.
    for metric, cells in rows.items():
        if metric.startswith(("posture", "focal", "static", "third lamp", "calibrated", "dynamic", "decode", "latency")):
            assert cells[3] and cells[3] != "n/a", metric
    assert rows["latency: in-memory frame to fix, median (ms, one core) (quick)"][1:4] == [
        f"{la['median_ms'][n]['pipeline']:.1f}" for n in (C.OURS, C.PAPER)] + ["n/a: the bound model has no decoder or timing"]
    assert rows["decode: both IDs right over the envelope (%) (quick)"][1] == "100.00 (75.75-100.00)"   # 12/12
    # static 6, prior 4, calibrated 2, third lamp 3, posture 4, focal 3, decode 1, dynamic 4, latency 3
    assert len(rows) == 30                       # every experiment's rows, none dropped
    for name in ("static", "posture", "focal", "decode", "dynamic", "latency", "calibrated", "third_lamp", "prior"):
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
    assert main(["eval", "static", "--out", str(tmp_path / "x"), "--installations", "0"]) == 3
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
    # --quick: 1 frame, 3 pipeline runs, 10 solver-only calls; both solvers fix every run.
    assert (data["frames"], data["runs"], data["solver_calls"], data["threads"]) == (1, 3, 10, 1)
    assert data["status"] == {C.PAPER: {"ok": 3}, C.OURS: {"ok": 3}}
    stages = data["stages_ms"]
    assert set(stages) == {"decode_jpeg", "detect", "ellipse", "decode_id", "solve", "pipeline", "total",
                           "solver_alone"}
    for stage, st in stages.items():
        assert st["ours_over_paper"] == pytest.approx(st["ours_median"] / st["paper_median"])
        target = {"pipeline": 25.0, "solver_alone": 2.0}.get(stage)
        assert st["target_ms"] == target
        assert st["ours_meets_target"] == (None if target is None else st["ours_median"] <= target)
    # The same JPEG decode for both; the image stages are the same code for both solvers, timed
    # apart (0.98-0.99 on a quiet host; a 3-run median on a loaded one has read 0.46, so no
    # band is asserted on them); the solver is where they differ (measured 0.07-0.08).
    assert stages["decode_jpeg"]["ours_over_paper"] == 1.0
    for stage in ("detect", "ellipse", "decode_id"):
        assert 0 < stages[stage]["ours_median"] < math.inf and 0 < stages[stage]["paper_median"] < math.inf, stage
    assert stages["solve"]["ours_over_paper"] < 0.3 and stages["solver_alone"]["ours_over_paper"] < 0.3
    for who in ("paper_median", "ours_median"):
        parts = sum(stages[s][who] for s in ("detect", "ellipse", "decode_id", "solve"))
        assert 0.9 * parts <= stages["pipeline"][who] <= stages["total"][who]
    # Our solver's phases (focal search, MAP fit) are parts of its total.
    phases = data["solver_phases_ms"]
    assert set(phases) == {"search", "refine"} and all(t > 0 for t in phases.values())
    assert sum(phases.values()) <= 1.2 * stages["solver_alone"]["ours_median"]
    # The tracked frame against the full frame: each a walk's median, the least disturbed walk's.
    tracking = data["tracking_ms"]
    for name in ("full_frame", "tracked"):
        assert tracking[name]["runs"] == 1 and tracking[name]["frames"] >= 1
        assert tracking[name]["median_ms"] == min(tracking[name]["walk_medians_ms"]) > 0
    assert tracking["tracked_over_full_frame"] == pytest.approx(tracking["tracked"]["median_ms"]
                                                                / tracking["full_frame"]["median_ms"])
    assert tracking["tracked_over_full_frame"] < 0.5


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
    noise = s["edge_noise"]
    # The edge noise the bound uses is the fit's own (measured 0.051 px; the outline tests
    # measure 0.037-0.047 px RMS) and agrees with the points' RMS distance from the true
    # outline (measured 0.052 px, mean -0.0001 px: no bias); about half the rows are lit
    # (15 of 30 chips on; measured 0.49).
    assert 0.03 < noise["sigma_px"] < 0.1
    assert noise["sigma_px"] == pytest.approx(noise["truth_rms_px"], rel=0.2)
    assert abs(noise["truth_mean_px"]) < 0.01
    assert 0.35 < noise["lit_share"] < 0.65
    st = s["realistic"]["static"]
    # The level point (f unobservable from its photo) has no fix; the two tilted ones do.
    assert [p["n_frames"] for p in st["points"]] == [0, 1, 1] and st["point_e3d_m"]["n"] == 2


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
    fc = s["focal"]                   # the first installation's phone
    inst = s["installations"]
    assert (inst["n"], inst["seeds"], inst["frames_per_installation"]) == (2, [3, 4], 3)
    assert inst["phones_px"][0] == fc["true_px"] != inst["phones_px"][1]
    # Every installation's frames are taken with its own phone and located with its own calibration.
    all_records = _records(out, "calibrated")
    for seed, f, f_cal in zip(inst["seeds"], inst["phones_px"], inst["calibrated_px"]):
        recs = _first(all_records, seed)
        assert len(recs) == 3 and {r["truth"]["focal_px"] for r in recs} == {f}
        assert all(r["variants"][C.OURS_CALIBRATED]["focal_px"] == f_cal
                   for r in recs if r["variants"][C.OURS_CALIBRATED]["ok"])
        assert abs(f_cal / f - 1) < 0.005
    # Four quick photos, all used, already put f within 0.5 % (measured 0.16 %, 4.8 px with a
    # reported sigma of 6.7 px; single photos: several percent), and the sigma covers the error.
    assert fc["photos"] == 4 and 1.0 < fc["sigma_px"] < 20.0
    assert abs(fc["calibrated_px"] / fc["true_px"] - 1) < 0.005
    assert abs(fc["calibrated_px"] - fc["true_px"]) < 3 * fc["sigma_px"]
    records = _first(all_records)
    assert all(set(r["variants"]) == {C.OURS, C.OURS_CALIBRATED} for r in all_records)
    assert all(r["variants"][C.OURS_CALIBRATED]["focal_source"] == "known"
               and r["variants"][C.OURS_CALIBRATED]["focal_px"] == fc["calibrated_px"]
               for r in records if r["variants"][C.OURS_CALIBRATED]["ok"])
    # Measured (m): ours 0.041 (one frame), with the calibrated f 0.014-0.019.
    for name, max_m in ((C.OURS, 0.12), (C.OURS_CALIBRATED, 0.06)):
        v = s["solvers"][name]
        _consistent(v["frame_e3d_m"], records, name, v["failed_frames"], max_m)
    # The grid's 47 deg corner is beyond the decoder's envelope: no ID, whatever the f; the
    # level frame has no f of its own, which the calibrated f supplies.
    assert sorted(_failures(records, C.OURS_CALIBRATED)) == [("decode_failed", pytest.approx(46.7, abs=0.1))]
    assert sorted(st for st, _ in _failures(records, C.OURS)) == ["decode_failed", "focal_unobservable"]


def test_third_lamp_numbers(reports):
    out, _ = reports
    s = _summary(out, "third_lamp")
    assert s["frames"] == 6 and s["focal"]["photos"] == 4
    assert (s["installations"]["n"], s["installations"]["seeds"]) == (2, [3, 4])
    all_records = _records(out, "third_lamp")
    assert all(set(r["variants"]) == {C.PAPER_F0, C.PAPER, C.OURS, C.OURS_CALIBRATED} for r in all_records)
    # The paper method's f0 as published: once per phone, from its level photo (all three lamps in
    # view, Eq. 22 on two of them): within 1.5 % of the phone's f (measured +0.5-0.7 %).
    for lv, f in zip(s["level_photos"], s["installations"]["phones_px"]):
        assert lv["true_px"] == f and lv["lamps"] == 3 and abs(lv["f0_px"] / f - 1) < 0.015
    assert all(len(r["truth"]["in_frame"]) == 3 for r in all_records)
    records = _first(all_records)           # the first installation: what "solvers" describes
    # mm of survey error over 0.6 m: measured 0.256 deg at --seed 3.
    assert 0 < abs(s["survey_rotation_deg"]) < 0.8
    # Ours uses every whole lamp it identified (three on both fixed frames); the paper's rule
    # takes two.
    assert s["solvers"][C.OURS]["lamps_used"] == {"3": 2} == s["solvers"][C.OURS_CALIBRATED]["lamps_used"]
    assert s["solvers"][C.PAPER]["lamps_used"] == {"2": 2} == s["solvers"][C.PAPER_F0]["lamps_used"]
    assert all(len(r["variants"][C.PAPER]["used_ids"]) <= 2 for r in records)
    # Measured (m): paper 0.15-0.65, ours 0.038-0.30, calibrated f 0.017-0.022; mean angle errors
    # <= 1.48 deg (paper pitch), <= 0.98 (ours), <= 0.61 (calibrated).
    for name, max_m, max_deg in ((C.PAPER_F0, 2.0, 4.5), (C.PAPER, 2.0, 4.5), (C.OURS, 0.9, 3.0),
                                 (C.OURS_CALIBRATED, 0.07, 1.8)):
        v = s["solvers"][name]
        _consistent(v["frame_e3d_m"], records, name, v["failed_frames"], max_m)
        assert all(0 <= a < max_deg for a in v["angle_mean_deg"].values()), (name, v["angle_mean_deg"])
        # The 48.6 deg corner is beyond the decoder's envelope for all four.
        assert [st for st, _ in _failures(records, name)] == ["decode_failed"]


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


def test_a_readme_not_written_by_vlp_eval_is_never_overwritten(tmp_path, capsys):
    mine = "# My notes\n\nnot a headline table\n"
    (tmp_path / "README.md").write_text(mine)
    assert main(["eval", "summary", "--out", str(tmp_path)]) == 3
    assert "not written by vlp eval" in capsys.readouterr().err
    # An experiment run into a subdirectory still runs; only its headline table is skipped.
    assert main(["eval", "track", "--quick", "--out", str(tmp_path / "track")]) == 0
    assert "headline table not written" in capsys.readouterr().err
    assert (tmp_path / "README.md").read_text() == mine and (tmp_path / "track" / "report.md").exists()
    (tmp_path / "README.md").unlink()
    assert main(["eval", "summary", "--out", str(tmp_path)]) == 0      # ours is rebuilt as before
    assert main(["eval", "summary", "--out", str(tmp_path)]) == 0


def test_survey_rotation_is_the_turn_of_the_database_layout():
    true = [simulate.SimLamp(i, c, simulate.LAMP_RADIUS_M, (0.0, 0.0, -1.0))
            for i, c in ((1, (0.0, 0.0, 2.5)), (2, (0.6, 0.0, 2.5)), (3, (0.3, 0.6, 2.5)))]
    turn = math.radians(0.4)
    rot = np.array([[math.cos(turn), -math.sin(turn)], [math.sin(turn), math.cos(turn)]])
    shift = np.array([0.01, -0.02])
    db = [C.Lamp(l.lamp_id, np.r_[rot @ np.asarray(l.centre_m[:2]) + shift, 2.5], l.radius_m) for l in true]
    got = C.survey_rotation_rad(C.Installation(tuple(true), tuple(db)))
    assert got == pytest.approx(turn, abs=1e-12)


def test_prior_numbers(reports):
    """Ours matched and mismatched on the very same frames of each simulated tilt, and the
    aggregate of each setting is the median (10-90 %) of its installations' grid means."""
    out, _ = reports
    s = _summary(out, "prior")
    records = _records(out, "prior")
    assert (s["installations"], s["seeds"], s["frames"]) == (2, [3, 4], 12)
    for key, sim, told in (("tilt_sd_1", 1.0, (1.0, 0.25)), ("tilt_sd_0.25", 0.25, (0.25, 1.0))):
        st = s["settings"][key]
        assert st["sim_tilt_sd_deg"] == sim
        assert [(p["tilt_sd_deg"], p["matched"]) for p in st["priors"]] == [(told[0], True), (told[1], False)]
        recs = [r for r in records if r["tags"]["sim_tilt_sd_deg"] == sim]
        assert len(recs) == 6
        variants = [p["variant"] for p in st["priors"]]
        assert all(set(r["variants"]) == set(variants) for r in recs)
        for v in variants:
            means = _grid_means(recs, v)
            agg = st["aggregate"][f"{v}|mean_m"]
            a, b = sorted(means)
            assert (agg["median"], agg["p10"], agg["p90"]) == pytest.approx(((a + b) / 2, a + 0.1 * (b - a),
                                                                              b - 0.1 * (b - a)), rel=1e-12)
        # The prior reaches the solver: on some fixed frame the two priors give different f.
        f = [(r["variants"][variants[0]]["focal_px"], r["variants"][variants[1]]["focal_px"]) for r in recs
             if r["variants"][variants[0]]["ok"] and r["variants"][variants[1]]["ok"]]
        assert f and any(abs(x - y) > 1.0 for x, y in f)


def test_the_causal_track_row_gives_its_figures_once_calibrated_and_since_when():
    from receiver.eval import summary
    walk = {"own_fix_share": 0.9, "median_3d_m": 0.0163, "p95_3d_m": 0.31, "median_attitude_deg": 0.5,
            "focal_error_rel": -0.0007}
    near = {"track, smoothed": walk, "per-frame locate": walk, "track, causal": walk,
            "track, causal, once calibrated": dict(walk, median_3d_m=0.0108, calibrated_at_s=1.71)}
    rows = summary._track_rows({"seed": 0, "walks": {"near-level": near}})
    causal = [r for r in rows if "causal" in r[0]]
    assert len(causal) == 1 and "1.63 / 31.00" in causal[0][2]
    assert "once calibrated, from 1.71 s: 90.0 %; 1.08 / 31.00; 0.500)" in causal[0][2]
    del near["track, causal, once calibrated"]           # a stream that never calibrated
    assert "once calibrated" not in [r for r in summary._track_rows({"walks": {"near-level": near}})
                                     if "causal" in r[0]][0][2]
