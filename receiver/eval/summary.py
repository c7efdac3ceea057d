"""The headline table of a reports directory: ours vs the paper's method measured here vs the
paper's published numbers vs the targets, from each experiment's summary.json."""
from __future__ import annotations

import json
from pathlib import Path

from . import EXPERIMENTS
from .common import OURS, OURS_CALIBRATED, OURS_PRIOR, PAPER, fmt, md_table


def _load(reports: Path, name: str) -> dict | None:
    p = reports / name / "summary.json"
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def _get(d, *keys):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return float("nan")
        d = d[k]
    return float("nan") if d is None else d


def headline_rows(reports: Path) -> list[list[str]]:
    rows = []
    s = _load(reports, "static")
    if s:
        q = " (quick)" if s.get("quick") else ""
        for label, key, published, target in (("mean", "mean", "7.91", "≤ 2"), ("max", "max", "16.08", "≤ 6")):
            rows.append([f"static: {label} 3-D error per point (cm){q}",
                         fmt(_get(s, "solvers", OURS, "point_e3d_m", key), 2, 100),
                         fmt(_get(s, "solvers", PAPER, "point_e3d_m", key), 2, 100), published, target])
        rows.append([f"static: near-centre / grid mean 3-D error{q}",
                     fmt(_get(s, "solvers", OURS, "near_centre", "ratio_to_grid_mean"), 2),
                     fmt(_get(s, "solvers", PAPER, "near_centre", "ratio_to_grid_mean"), 2),
                     "largest errors near the centre", "≤ 1.5"])
        rows.append([f"static: mean / max 3-D error per point, ours + 5 % focal prior (cm){q}",
                     fmt(_get(s, "solvers", OURS_PRIOR, "point_e3d_m", "mean"), 2, 100) + " / "
                     + fmt(_get(s, "solvers", OURS_PRIOR, "point_e3d_m", "max"), 2, 100), "-", "-", "≤ 2 / ≤ 6"])
        n_pts = len(s.get("points", {}).get(PAPER, []))
        rows.append([f"static: frames without a fix; points without any (excluded from the means){q}",
                     f"{_get(s, 'solvers', OURS, 'failed_frames')}/{s.get('frames')}; "
                     f"{_get(s, 'solvers', OURS, 'points_without_fix')}/{n_pts}",
                     f"{_get(s, 'solvers', PAPER, 'failed_frames')}/{s.get('frames')}; "
                     f"{_get(s, 'solvers', PAPER, 'points_without_fix')}/{n_pts}", "n/a", ""])
    s = _load(reports, "calibrated")
    if s:
        q = " (quick)" if s.get("quick") else ""
        rows.append([f"static, one phone with f calibrated from {s['focal']['photos']} photos: mean / max 3-D "
                     f"error per point (cm){q}",
                     fmt(_get(s, "solvers", OURS_CALIBRATED, "point_e3d_m", "mean"), 2, 100) + " / "
                     + fmt(_get(s, "solvers", OURS_CALIBRATED, "point_e3d_m", "max"), 2, 100), "-", "-", "≤ 2 / ≤ 6"])
        rows.append([f"calibrated: f error after `vlp camera calibrate-focal` (%){q}",
                     fmt(abs(_get(s, "focal", "calibrated_px") / _get(s, "focal", "true_px") - 1), 2, 100),
                     "-", "-", "≤ 0.5"])
    s = _load(reports, "third_lamp")
    if s:
        q = " (quick)" if s.get("quick") else ""
        for name, label in ((OURS, "f per photo"), (OURS_CALIBRATED, "f calibrated")):
            a = _get(s, "solvers", name, "angle_mean_deg")
            rows.append([f"third lamp in view, {label}: mean / max 3-D error per point (cm); mean pitch / roll / "
                         f"azimuth error (°); median abs f error, tilt > 10° (%){q}",
                         fmt(_get(s, "solvers", name, "point_e3d_m", "mean"), 2, 100) + " / "
                         + fmt(_get(s, "solvers", name, "point_e3d_m", "max"), 2, 100) + "; "
                         + " / ".join(fmt(_get(a, k), 3) for k in ("pitch", "roll", "az")) + "; "
                         + fmt(_get(s, "solvers", name, "focal_median_abs_tilted"), 2, 100),
                         "-" if name == OURS_CALIBRATED else
                         fmt(_get(s, "solvers", PAPER, "point_e3d_m", "mean"), 2, 100) + " / "
                         + fmt(_get(s, "solvers", PAPER, "point_e3d_m", "max"), 2, 100) + "; "
                         + " / ".join(fmt(_get(s, "solvers", PAPER, "angle_mean_deg", k), 3)
                                      for k in ("pitch", "roll", "az")) + "; "
                         + fmt(_get(s, "solvers", PAPER, "focal_median_abs_tilted"), 2, 100),
                         "-", "≤ 2 / ≤ 6; ≤ 0.3; ≤ 0.5"])
    s = _load(reports, "posture")
    if s:
        q = " (quick)" if s.get("quick") else ""
        for sweep, published in (("pitch", "1.58"), ("roll", "0.89"), ("azimuth", "0.67")):
            rows.append([f"posture: mean {sweep} error (°){q}",
                         fmt(_get(s, "solvers", OURS, sweep, "overall_deg", "mean"), 3),
                         fmt(_get(s, "solvers", PAPER, sweep, "overall_deg", "mean"), 3), published, "≤ 0.3"])
    s = _load(reports, "focal")
    if s:
        q = " (quick)" if s.get("quick") else ""
        rows.append([f"focal: median abs f error, tilt > 10° (%){q}",
                     fmt(_get(s, "solvers", OURS, "median_abs_ef_tilt_gt_10"), 2, 100),
                     fmt(_get(s, "solvers", PAPER, "median_abs_ef_tilt_gt_10"), 2, 100), "not measured", "≤ 0.5"])
        rows.append([f"focal: median abs f error, tilt > 10°, ours + 5 % prior (%){q}",
                     fmt(_get(s, "solvers", OURS_PRIOR, "median_abs_ef_tilt_gt_10"), 2, 100), "-", "-", "≤ 0.5"])
    s = _load(reports, "decode")
    if s:
        q = " (quick)" if s.get("quick") else ""
        o = s.get("overall", {})
        ci = o.get("ci95", [float("nan")] * 2)
        rows.append([f"decode: both IDs right over the envelope (%){q}",
                     f"{fmt(_get(o, 'rate'), 2, 100)} ({fmt(ci[0], 2, 100)}-{fmt(ci[1], 2, 100)})",
                     "same decoder", "≥ 95", "≥ 99.5"])
    s = _load(reports, "dynamic")
    if s:
        q = " (quick)" if s.get("quick") else ""
        def walk(name):
            """Median error (cm) and on how many of the walk's frames (near level: f often unobservable)."""
            return (fmt(_get(s, "solvers", name, "e3d_m", "median"), 2, 100)
                    + f" ({_get(s, 'solvers', name, 'e3d_m', 'n')}/{_get(s, 'solvers', name, 'frames')} frames)")
        rows.append([f"dynamic: median 3-D error along the walk (cm){q}", walk(OURS), walk(PAPER),
                     "\"roughly close\"", ""])
        rows.append([f"dynamic: median 3-D error, ours + 5 % focal prior (cm){q}", walk(OURS_PRIOR), "-", "-", ""])
        if OURS_CALIBRATED in s.get("solvers", {}):
            rows.append([f"dynamic: median 3-D error, ours with f calibrated from photos (cm){q}",
                         walk(OURS_CALIBRATED), "-", "-", ""])
    s = _load(reports, "latency")
    if s:
        q = " (quick)" if s.get("quick") else ""
        rows.append([f"latency: in-memory frame to fix, median (ms, one core){q}",
                     fmt(_get(s, "median_ms", OURS, "pipeline"), 1), fmt(_get(s, "median_ms", PAPER, "pipeline"), 1),
                     "182 (mean, phone, incl. JPEG)", "≤ 25"])
        rows.append([f"latency: JPEG decode, median (ms){q}", fmt(_get(s, "median_ms", OURS, "decode_jpeg"), 1),
                     "same", "included above", "reported apart"])
        rows.append([f"latency: solver alone, median (ms){q}", fmt(_get(s, "solver_only_ms", OURS, "median"), 2),
                     fmt(_get(s, "solver_only_ms", PAPER, "median"), 2), "n/a", "≤ 2"])
    return rows


def write_readme(reports: Path) -> Path:
    reports = Path(reports)
    rows = headline_rows(reports)
    present = [n for n in EXPERIMENTS if (reports / n / "report.md").exists()]
    text = "\n".join([
        "# Results: Chen et al. 2022 re-run on simulated frames", "",
        "Generated by `vlp eval` from each experiment's summary.json; rerun an experiment with "
        "`vlp eval NAME --out reports/NAME/` (and `vlp eval summary --out reports/` to rebuild this table). "
        "**ours** = receiver/pose/default.py, **paper method** = our implementation of the published "
        "solver (receiver/pose/paper.py), both on the very same frames; **published** = the numbers in "
        "the paper (a real phone and real lamps). The simulation's imperfections are listed in "
        "docs/simulation.md and in each report.", "",
        md_table(["metric", "ours", "paper method (measured here)", "paper (published)", "target"], rows)
        if rows else "No experiment has been run yet.", "",
        "Reports: " + ", ".join(f"[{n}]({n}/report.md)" for n in present), "",
        *_bound(reports),
        *_limits(reports)])
    path = reports / "README.md"
    path.write_text(text)
    return path


def _limits(reports: Path) -> list[str]:
    """What bounds the numbers: the focal experiment's ablation, if it has been run."""
    s = _load(reports, "focal")
    lines = ["## What limits the numbers", "",
             "- **Focal length, hence distance.** With a survey of a few mm, two lamps fix f practically only "
             "through the angle between their two reconstructed normals; a fixture tilted by a fraction of a degree moves f by percents, and "
             "every percent of f is a percent of the camera-to-ceiling distance (2 cm at 2 m). The lamps' "
             "surveyed positions would fix f as well, but only surveyed (and declared) well below 1 mm "
             "(bound/report.md, survey table). A phone's f is a constant of the phone, though: "
             "`vlp camera calibrate-focal` fits it once to a handful of photos together with the lamps' "
             "tilts (which the photos share), and every fix after that uses it (calibrated/report.md).",
             "- **Azimuth.** With two lamps the heading is the direction between their surveyed centres: "
             "a few mm of survey error over the 0.6 m baseline is ~0.5° (atan(5 mm / 0.6 m)), whatever the solver.",
             "- **Pitch and roll.** The ceiling's normal is the lamps' normal; a lamp tilted by up to 1° "
             "biases the vertical by that much unless more lamps (positions) average it out.",
             "- **Decoding envelope.** The decode experiment covers the paper's envelope (level at 1-2.5 m, "
             "pitch/roll ≤ 40° at 1.75 m). The static grid's corners go beyond it (tilt up to 47° at ~2.9 m "
             "slant range); the static frames whose IDs did not decode are there (static/report.md, status "
             "`decode_failed`).",
             "- **Timing** was measured on a shared 2-core VM while other jobs ran; `make bench` "
             "(scripts/bench.py, reports/bench.json) repeats it on fixed inputs.", ""]
    if s and "ablation" in s:
        rows = []
        labels = list(dict.fromkeys(k.split("|")[0] for k in s["ablation"]))
        for label in labels:
            rows.append([label, fmt(s["ablation"].get(f"{label}|{OURS}"), 2, 100),
                         fmt(s["ablation"].get(f"{label}|{PAPER}"), 2, 100)])
        lines += ["Median |f error| (%) at tilt > 10°, the same frames rendered with one imperfection removed "
                  "(focal experiment" + (", quick" if s.get("quick") else "") + "):", "",
                  md_table(["rendered with", "ours", "paper method"], rows), ""]
    return lines


def _bound(reports: Path) -> list[str]:
    """The Cramér–Rao bound experiment's headline: what no solver can beat as simulated."""
    s = _load(reports, "bound")
    if not s:
        return []
    q = " (quick)" if s.get("quick") else ""
    cmp, real, this = s.get("compared", {}), s.get("realistic", {}), s.get("this_installation", {})
    meas = s.get("measured", {})
    rows = [["static: mean 3-D error per point (cm)", fmt(_get(cmp, "per_photo", "mean"), 2, 100),
             fmt(_get(cmp, "any", "mean"), 2, 100), fmt(_get(cmp, "this_installation", "mean"), 2, 100),
             fmt(_get(meas, "static", "mean"), 2, 100), "≤ 2"],
            ["static: max 3-D error per point (cm)", fmt(_get(cmp, "per_photo", "max"), 2, 100),
             fmt(_get(cmp, "any", "max"), 2, 100), fmt(_get(cmp, "this_installation", "max"), 2, 100),
             fmt(_get(meas, "static", "max"), 2, 100), "≤ 6"]]
    for k in ("pitch", "roll", "azimuth"):
        rows.append([f"posture: mean {k} error (°)", fmt(_get(real, "posture_mean_abs_deg", k), 3), "",
                     fmt(_get(this, "posture_mean_abs_deg", k), 3), fmt(_get(meas, "posture", k), 3), "≤ 0.3"])
    rows.append(["focal: median abs f error, tilt > 10° (%)", fmt(_get(real, "focal_median_abs_f_tilt_gt_10"), 2, 100),
                 "", fmt(_get(this, "focal_median_abs_f_tilt_gt_10"), 2, 100), fmt(_get(meas, "focal", "ours"), 2, 100),
                 "≤ 0.5"])
    return ["## The Cramér–Rao bound" + q, "",
            f"What no solver can beat on these photos as simulated ({real.get('setting', '')}; edge noise "
            f"{fmt(_get(s, 'edge_noise', 'sigma_px'), 3)} px as measured), averaged over installations; "
            "\"this installation\": an efficient solver on the lamps this seed drew. Sweeps over the tilt "
            "survey, a focal prior and a third lamp, and which of them reach each target: "
            "[bound/report.md](bound/report.md).", "",
            md_table(["metric", "bound per photo (as averaged by the experiment)", "bound, any estimator of a point's "
                      "photos", "efficient solver, this installation", "ours", "target"], rows), ""]
