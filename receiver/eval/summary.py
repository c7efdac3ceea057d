"""The headline table of a reports directory: ours vs the paper's method measured here vs the
paper's published numbers vs the targets, from each experiment's summary.json."""
from __future__ import annotations

import json
from pathlib import Path

from . import EXPERIMENTS
from .common import OURS, OURS_CALIBRATED, OURS_PRIOR, PAPER, PAPER_F0, fmt, md_table
from .installations import fmt_spread
from .luminaire import headline_rows as luminaire_rows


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


MATCHED = "tilt ≤ 1° (sd 0.5°), survey 3 mm; our prior matched"
# receiver.eval.bound's efficient solver on an experiment's own installations (its variant names there).
EFFICIENT, EFFICIENT_PRIOR, EFFICIENT_F_KNOWN = "efficient", "efficient+prior", "efficient+f_known"
SAME_BOUND = "as in the row above (same installations and poses)"
SINGLE = "seed 0 only; tilt ≤ 1°, survey 3 mm; our prior matched"


def _spread(s: dict, key: str, nd: int = 2, scale: float = 100.0) -> str:
    """median (10-90 %) of an aggregate metric of a multi-installation summary."""
    agg = s.get("installations", {}).get("aggregate", {}) if "aggregate" not in s else s["aggregate"]
    return fmt_spread(agg.get(key), nd, scale)


def _n_inst(s: dict) -> int:
    inst = s.get("installations")
    return inst["n"] if isinstance(inst, dict) else int(inst or 1)


def _static_rows(s: dict) -> list[list[str]]:
    q = " (quick)" if s.get("quick") else ""
    if "installations" not in s:          # a summary from before the installations
        rows = []
        for label, key, published, target in (("mean", "mean", "7.91", "≤ 2"), ("max", "max", "16.08", "≤ 6")):
            rows.append([f"static: {label} 3-D error per point (cm){q}", SINGLE,
                         fmt(_get(s, "solvers", OURS, "point_e3d_m", key), 2, 100),
                         fmt(_get(s, "solvers", PAPER, "point_e3d_m", key), 2, 100), "", published, target])
        return rows
    n = _n_inst(s)
    over = f", median (10-90 %) over {n} installations"
    rows = []
    for label, key, published, target in (("mean", "mean", "7.91", "≤ 2"), ("max", "max", "16.08", "≤ 6")):
        rows.append([f"static: {label} 3-D error per point (cm){over}{q}", MATCHED, _spread(s, f"{OURS}|{key}_m"),
                     _spread(s, f"{PAPER_F0}|{key}_m"), _spread(s, f"bound|efficient_{key}_m"), published, target])
    rows.append([f"static: mean / max 3-D error per point, paper method with f0 per photo (cm){over}{q}", MATCHED,
                 "-", _spread(s, f"{PAPER}|mean_m") + " / " + _spread(s, f"{PAPER}|max_m"),
                 SAME_BOUND.replace("row above", "rows above"), "7.91 / 16.08", ""])
    rows.append([f"static: near-centre / grid mean 3-D error{over}{q}", MATCHED,
                 _spread(s, f"{OURS}|near_ratio", 2, 1.0), _spread(s, f"{PAPER_F0}|near_ratio", 2, 1.0),
                 "n/a: not derived from the bound's points",
                 "largest errors near the centre", "≤ 1.5"])
    rows.append([f"static: mean / max 3-D error per point, ours + 5 % focal prior (cm){over}{q}", MATCHED,
                 _spread(s, f"{OURS_PRIOR}|mean_m") + " / " + _spread(s, f"{OURS_PRIOR}|max_m"), "-",
                 "n/a: the static bound was run without a focal prior", "-", "≤ 2 / ≤ 6"])
    per = s["installations"].get("frames_per_installation")
    rows.append([f"static: frames without a fix, of {per} per installation{over}{q}", MATCHED,
                 _spread(s, f"{OURS}|failed_frames", 0, 1.0), _spread(s, f"{PAPER_F0}|failed_frames", 0, 1.0),
                 "n/a: a count of the solvers' failures", "n/a", ""])
    return rows


def _prior_rows(s: dict) -> list[list[str]]:
    q = " (quick)" if s.get("quick") else ""
    rows = []
    for st in s.get("settings", {}).values():
        sim = st["sim_tilt_sd_deg"]
        for pr in st["priors"]:
            v = pr["variant"]
            rows.append([f"prior, simulated tilt sd {sim:g}°, ours told {pr['tilt_sd_deg']:g}°: mean / max 3-D error "
                         f"per point (cm), median (10-90 %) over {s['installations']} installations, 1 frame per "
                         f"point{q}",
                         f"tilt sd {sim:g}° (≤ {2 * sim:g}°), survey 3 mm; our prior tilt sd {pr['tilt_sd_deg']:g}° "
                         f"({'matched' if pr['matched'] else 'mismatched'})",
                         _spread(st, f"{v}|mean_m") + " / " + _spread(st, f"{v}|max_m"), "-",
                         _spread(st, "bound|efficient_mean_m") + " / " + _spread(st, "bound|efficient_max_m"),
                         "-", "≤ 2 / ≤ 6"])
    return rows


def _calibrated_rows(s: dict) -> list[list[str]]:
    q = " (quick)" if s.get("quick") else ""
    photos = s["focal"]["photos"]
    if "installations" not in s:          # a summary from before the installations
        return [[f"static, one phone with f calibrated from {photos} photos: mean / max 3-D "
                 f"error per point (cm){q}",
                 fmt(_get(s, "solvers", OURS_CALIBRATED, "point_e3d_m", "mean"), 2, 100) + " / "
                 + fmt(_get(s, "solvers", OURS_CALIBRATED, "point_e3d_m", "max"), 2, 100), "-", "-", "≤ 2 / ≤ 6"],
                [f"calibrated: f error after `vlp camera calibrate-focal` (%){q}",
                 fmt(abs(_get(s, "focal", "calibrated_px") / _get(s, "focal", "true_px") - 1), 2, 100),
                 "-", "-", "≤ 0.5"]]
    inst = s["installations"]
    over = f", median (10-90 %) over {inst['n']} installations, {inst['frames_per_installation']} frames each"
    return [[f"static, one phone per installation with f calibrated from {photos} photos: mean / max 3-D error "
             f"per point (cm){over}{q}", MATCHED,
             _spread(s, f"{OURS_CALIBRATED}|mean_m") + " / " + _spread(s, f"{OURS_CALIBRATED}|max_m"), "-",
             _spread(s, f"{EFFICIENT_F_KNOWN}|mean_m") + " / " + _spread(s, f"{EFFICIENT_F_KNOWN}|max_m")
             + "; f known (the calibration's error left out)", "-", "≤ 2 / ≤ 6"],
            [f"calibrated: abs f error after `vlp camera calibrate-focal` (%), median (10-90 %) over {inst['n']} "
             f"installations{q}", MATCHED,
             _spread(s, "focal|abs_error"), "-", "n/a: the bound model has no calibration step (it takes f known)",
             "-", "≤ 0.5"]]


def _third_lamp_rows(s: dict) -> list[list[str]]:
    q = " (quick)" if s.get("quick") else ""
    rows = []
    if "installations" not in s:          # a summary from before the installations
        for name, label in ((OURS, "f per photo"), (OURS_CALIBRATED, "f calibrated")):
            def one(n):
                return (fmt(_get(s, "solvers", n, "point_e3d_m", "mean"), 2, 100) + " / "
                        + fmt(_get(s, "solvers", n, "point_e3d_m", "max"), 2, 100) + "; "
                        + " / ".join(fmt(_get(s, "solvers", n, "angle_mean_deg", k), 3) for k in ("pitch", "roll", "az"))
                        + "; " + fmt(_get(s, "solvers", n, "focal_median_abs_tilted"), 2, 100))
            rows.append([f"third lamp in view, {label}: mean / max 3-D error per point (cm); mean pitch / roll / "
                         f"azimuth error (°); median abs f error, tilt > 10° (%){q}",
                         one(name), "-" if name == OURS_CALIBRATED else one(PAPER), "-", "≤ 2 / ≤ 6; ≤ 0.3; ≤ 0.5"])
        return rows
    inst = s["installations"]
    over = f", median (10-90 %) over {inst['n']} installations, {inst['frames_per_installation']} frames each"

    def spread(n, focal=True):
        return (_spread(s, f"{n}|mean_m") + " / " + _spread(s, f"{n}|max_m") + "; "
                + " / ".join(_spread(s, f"{n}|{k}_deg", 3, 1.0) for k in ("pitch", "roll", "az")) + "; "
                + (_spread(s, f"{n}|focal_abs_tilted") if focal else "n/a: f known"))
    agg = inst["aggregate"]
    metric = ("mean / max 3-D error per point (cm); mean pitch / roll / azimuth error (°); median abs f error, "
              f"tilt > 10° (%){over}")
    f0_once = f"{PAPER_F0}|mean_m" in agg             # summaries since the paper method got f0 as published
    for name, label, bound in ((OURS, "f per photo", EFFICIENT), (OURS_CALIBRATED, "f calibrated", EFFICIENT_F_KNOWN)):
        paper = "-" if name == OURS_CALIBRATED else spread(PAPER_F0 if f0_once else PAPER)
        rows.append([f"third lamp in view, {label}: {metric}"
                     + ("; paper method: f0 per photo" if name == OURS and not f0_once else "") + q, MATCHED,
                     spread(name), paper,
                     spread(bound, name == OURS) if f"{bound}|mean_m" in agg else "", "-", "≤ 2 / ≤ 6; ≤ 0.3; ≤ 0.5"])
    if f0_once:
        rows.append([f"third lamp in view, paper method with f0 per photo: {metric}{q}", MATCHED, "-", spread(PAPER),
                     "as in the f per photo row (same installations and poses)", "-", ""])
    return rows


def _dynamic_rows(s: dict) -> list[list[str]]:
    q = " (quick)" if s.get("quick") else ""
    if "installations" not in s:          # a summary from before the installations
        def walk(name):
            """Median error (cm) and on how many of the walk's frames (near level: f often unobservable)."""
            return (fmt(_get(s, "solvers", name, "e3d_m", "median"), 2, 100)
                    + f" ({_get(s, 'solvers', name, 'e3d_m', 'n')}/{_get(s, 'solvers', name, 'frames')} frames)")
        rows = [[f"dynamic: median 3-D error along the walk (cm){q}", walk(OURS), walk(PAPER), "\"roughly close\"", ""],
                [f"dynamic: median 3-D error, ours + 5 % focal prior (cm){q}", walk(OURS_PRIOR), "-", "-", ""]]
        if OURS_CALIBRATED in s.get("solvers", {}):
            rows.append([f"dynamic: median 3-D error, ours with f calibrated from photos (cm){q}",
                         walk(OURS_CALIBRATED), "-", "-", ""])
        return rows
    inst = s["installations"]
    per = inst["frames_per_installation"]
    over = f", median (10-90 %) over {inst['n']} walks, one per installation, {per} frames each"

    def walk(name):
        """The walks' median errors (cm), and their frames with a fix (near level: f often unobservable)."""
        return (_spread(s, f"{name}|median_m") + "; frames with a fix " + _spread(s, f"{name}|fixed_frames", 0, 1.0)
                + f" of {per}")
    def bound(name, note=""):
        """The efficient solver's walks (frames with a fix: those it would not refuse)."""
        return walk(name) + note if f"{name}|median_m" in inst["aggregate"] else ""
    f0_once = f"{PAPER_F0}|median_m" in inst["aggregate"]      # summaries since the paper method got f0 as published
    per_photo = ([[f"dynamic: median 3-D error along the walk, paper method with f0 per photo (cm){over}{q}", MATCHED,
                   "-", walk(PAPER), SAME_BOUND.replace("row above", "first dynamic row"), "\"roughly close\"", ""]]
                 if f0_once else [])
    return [[f"dynamic: median 3-D error along the walk (cm){over}{q}", MATCHED, walk(OURS),
             walk(PAPER_F0 if f0_once else PAPER), bound(EFFICIENT), "\"roughly close\"", ""], *per_photo,
            [f"dynamic: median 3-D error, ours + 5 % focal prior (cm){over}{q}", MATCHED, walk(OURS_PRIOR), "-",
             bound(EFFICIENT_PRIOR, " (5 % focal prior)"), "-", ""],
            [f"dynamic: median 3-D error, ours with f calibrated from photos (cm){over}{q}", MATCHED,
             walk(OURS_CALIBRATED), "-", bound(EFFICIENT_F_KNOWN, " (f known)"), "-", ""]]


def headline_rows(reports: Path) -> list[list[str]]:
    """One row per headline metric: metric, setting (simulated installation and our prior),
    ours, the paper method (f0 as published where measured), the bound for the same
    installations, the paper's published number, the target."""
    rows = []
    s = _load(reports, "static")
    if s:
        rows += _static_rows(s)
    s = _load(reports, "prior")
    if s:
        rows += _prior_rows(s)
    s = _load(reports, "calibrated")
    if s:
        rows += _calibrated_rows(s)
    s = _load(reports, "third_lamp")
    if s:
        rows += _third_lamp_rows(s)
    s = _load(reports, "posture")
    if s:
        q = " (quick)" if s.get("quick") else ""
        multi = "installations" in s
        over = f", median (10-90 %) over {_n_inst(s)} installations" if multi else ""
        for sweep, published in (("pitch", "1.58"), ("roll", "0.89"), ("azimuth", "0.67")):
            if multi:
                rows.append([f"posture: mean {sweep} error (°){over}{q}", MATCHED,
                             _spread(s, f"{OURS}|{sweep}_deg", 3, 1.0), _spread(s, f"{PAPER_F0}|{sweep}_deg", 3, 1.0),
                             _spread(s, f"{EFFICIENT}|{sweep}_deg", 3, 1.0), published, "≤ 0.3"])
            else:
                rows.append([f"posture: mean {sweep} error (°){q}",
                             fmt(_get(s, "solvers", OURS, sweep, "overall_deg", "mean"), 3),
                             fmt(_get(s, "solvers", PAPER, sweep, "overall_deg", "mean"), 3), published, "≤ 0.3"])
        if multi:
            rows.append([f"posture: mean pitch / roll / azimuth error, paper method with f0 per photo (°){over}{q}",
                         MATCHED, "-", " / ".join(_spread(s, f"{PAPER}|{k}_deg", 3, 1.0)
                                                  for k in ("pitch", "roll", "azimuth")),
                         SAME_BOUND.replace("row above", "three rows above"), "1.58 / 0.89 / 0.67", ""])
    s = _load(reports, "focal")
    if s:
        q = " (quick)" if s.get("quick") else ""
        if "installations" in s:
            over = f", median (10-90 %) over {_n_inst(s)} installations"
            key = "median_abs_ef_tilt_gt_10"
            rows.append([f"focal: median abs f error, tilt > 10° (%){over}{q}", MATCHED, _spread(s, f"{OURS}|{key}"),
                         _spread(s, f"{PAPER_F0}|{key}"), _spread(s, f"{EFFICIENT}|{key}"), "not measured", "≤ 0.5"])
            rows.append([f"focal: median abs f error, tilt > 10°, paper method with f0 per photo (%){over}{q}", MATCHED,
                         "-", _spread(s, f"{PAPER}|{key}"), SAME_BOUND, "not measured", ""])
            rows.append([f"focal: median abs f error, tilt > 10°, ours + 5 % prior (%){over}{q}", MATCHED,
                         _spread(s, f"{OURS_PRIOR}|{key}"), "-", _spread(s, f"{EFFICIENT_PRIOR}|{key}")
                         + " (5 % focal prior)", "-", "≤ 0.5"])
        else:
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
        rows += _dynamic_rows(s)
    s = _load(reports, "track")
    if s:
        rows += _track_rows(s)
    rows += luminaire_rows(reports)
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
    return [row if len(row) == 7 else _with_setting(row) for row in rows]


def _track_rows(s: dict) -> list[list[str]]:
    """vlp track over a walk (one installation, seed as run): the smoothed track against
    per-frame locate on the same frames, and the turning walk with and without the motion model."""
    q = " (quick)" if s.get("quick") else ""
    setting = f"tilt ≤ 1°, survey 3 mm; our prior matched; one installation and walk (seed {s.get('seed', 0)})"
    no_bound = "n/a: the bound model is one photo's"

    def cells(v: dict, focal: bool = True) -> str:
        text = (f"{fmt(v['own_fix_share'], 1, 100)} %; {fmt(v['median_3d_m'], 2, 100)} / "
                f"{fmt(v['p95_3d_m'], 2, 100)}; {fmt(v['median_attitude_deg'], 3)}")
        return text + (f"; {fmt(v['focal_error_rel'], 2, 100)}" if focal else "")
    near, turning = s["walks"].get("near-level", {}), s["walks"].get("turning", {})
    rows = []
    if near:
        rows.append([f"track, near-level walk, f unknown (no prior, no calibration): own fixes; median / p95 3-D "
                     f"error (cm); median attitude error (°); f error (%), after the first second{q}", setting,
                     cells(near["track, smoothed"]) + f" (per-frame locate: {cells(near['per-frame locate'], False)})",
                     "-", no_bound, "-", "≥ 98 %; ≤ 1 / ≤ 3; ≤ 0.2; ≤ 0.5"])
    if "track, causal" in near:
        calibrated = near.get("track, causal, once calibrated")
        once = ("" if calibrated is None else f" (once calibrated, from {calibrated['calibrated_at_s']:.2f} s: "
                f"{cells(calibrated, False)})")
        rows.append([f"track, near-level walk, f unknown, causal (real time): own fixes; median / p95 3-D error (cm); "
                     f"median attitude error (°); f error at the end (%), after the first second{q}", setting,
                     cells(near["track, causal"]) + once, "-", no_bound, "-", "-"])
    if turning:
        rows.append([f"track, turning walk, f known: own fixes; median / p95 3-D error (cm); median attitude error "
                     f"(°), with the motion model (without it){q}", setting,
                     f"{cells(turning['track, smoothed'], False)} "
                     f"({cells(turning['track, smoothed, no motion model'], False)})",
                     "-", no_bound, "-", "median halved by the motion model"])
    return rows


def _with_setting(row: list[str]) -> list[str]:
    """A single-installation row [metric, ours, paper, published, target] in the 7-column table."""
    metric = row[0]
    if metric.startswith(("decode", "latency")):
        setting = "seed 0 only (does not depend on the installation)"
    else:
        setting = SINGLE
    bound = "n/a: the bound model has no decoder or timing" if metric.startswith(("decode", "latency")) else ""
    return [metric, setting, row[1], row[2], bound, row[3], row[4]]


TITLE = "# Results: Chen et al. 2022 re-run on simulated frames"


class ForeignReadmeError(Exception):
    """The directory holds a README.md that vlp eval did not write: it is left alone."""


def write_readme(reports: Path) -> Path:
    """Rebuild ``reports``/README.md, the headline table, from the experiments' summaries.
    Raises ForeignReadmeError (and writes nothing) if a README.md there is not one of ours."""
    reports = Path(reports)
    path = reports / "README.md"
    if path.exists() and path.read_text(errors="replace").split("\n", 1)[0] != TITLE:
        raise ForeignReadmeError(f"{path} was not written by vlp eval: left alone")
    rows = headline_rows(reports)
    present = [n for n in EXPERIMENTS if (reports / n / "report.md").exists()]
    text = "\n".join([
        TITLE, "",
        "Generated by `vlp eval` from each experiment's summary.json; rerun an experiment with "
        "`vlp eval NAME --out reports/NAME/` (and `vlp eval summary --out reports/` to rebuild this table). "
        "**ours** = receiver/pose/default.py, **paper method** = our implementation of the published "
        "solver (receiver/pose/paper.py), both on the very same frames; **published** = the numbers in "
        "the paper (a real phone and real lamps). The simulation's imperfections are listed in "
        "docs/simulation.md and in each report. Rows over installations give the median and, in brackets, "
        "the 10-90 % range over that many installations (each its own lamp tilts, survey errors and phone; "
        "docs/simulation.md, Installations); the **bound** column is the efficient solver of the Cramér–Rao "
        "model (receiver/eval/bound.py, reports/bound) on the very same installations and poses, told what the "
        "row's solver is told about f (nothing, unless the cell says \"5 % focal prior\" or \"f known\": the "
        "calibrated rows' bound takes f as known exactly, the calibration's error (its own row) left out, so it "
        "is a lower bound for them), the frames it would refuse as focal-unobservable left out and grid means over "
        "the points where ours has a fix; \"n/a: ...\" says why a row has none. Every row states the simulated "
        "installation and the installation prior ours was told.", "",
        *_run_times(reports),
        md_table(["metric", "simulated installation; our prior", "ours", "paper method (measured here; f0 as "
                  "published where stated)", "bound: efficient solver, same installations", "paper (published)",
                  "target"], rows)
        if rows else "No experiment has been run yet.", "",
        "Reports: " + ", ".join(f"[{n}]({n}/report.md)" for n in present), "",
        *_comparison(reports),
        *_bound(reports),
        *_limits(reports)])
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
                      "photos", "efficient solver, this installation", "ours (as measured when the bound ran: seed 0, "
                      "one installation of the bound's design; n/a where the experiment ran over installations, "
                      "whose own bound column is in the headline table)", "target"], rows), ""]


def _below(values, limit: float) -> str:
    """'k of n' finite values at or below ``limit``."""
    v = [x for x in values if x is not None and x == x]
    return f"{sum(x <= limit for x in v)} of {len(v)}"


def _comparison(reports: Path) -> list[str]:
    """How the simulated numbers compare with the published ones, from the static summary."""
    s = _load(reports, "static")
    if not s or "installations" not in s:
        return []
    inst = s["installations"]
    per = inst["per_installation"]
    n = inst["n"]
    q = " (quick run: not the experiment)" if s.get("quick") else ""
    ours = [m.get(f"{OURS}|mean_m") for m in per]
    paper = [m.get(f"{PAPER_F0}|mean_m") for m in per]
    paper_each = [m.get(f"{PAPER}|mean_m") for m in per]
    better = sum(o < p for o, p in zip(ours, paper) if o == o and p == p)
    both = sum(1 for o, p in zip(ours, paper) if o == o and p == p)
    paper_agg = inst["aggregate"].get(f"{PAPER_F0}|mean_m", {})
    below_all = paper_agg.get("n") and paper_agg.get("p10", float("nan")) > 0.0791
    f0 = [lv["f0_px"] / f for lv, f in zip(inst["level_photos"], inst["phones_px"]) if lv]
    f0_text = "The level photos' f0: not available."
    if f0:
        f0_text = f"The level photos' f0 is {min(f0):.3f}-{max(f0):.3f} of the true f"
        f0_text += (": the first search window, [0.5 f0, 1.5 f0], always holds the true f, so the method's errors "
                    "come from where (N1·N2 - 1)² is least on each photo, not from the window."
                    if all(1 / 1.5 < x < 2 for x in f0) else ".")
    luck_text = (" The published 7.91 cm lies below the whole 10-90 % range: the real installation was most likely "
                 "closer to level or better surveyed than ours (or the real images favour the method in a way our "
                 "renderings do not); the simulation cannot tell which." if below_all else "")
    lines = ["## Comparing with the published numbers" + q, "",
             "- **What our simulation assumes about the installation.** Each lamp's face is tilted in a random "
             "direction, uniformly over a 1° cap (per component of the tilt a sd of 0.5°, a typical lamp 0.67° "
             "off level); the database holds each lamp's centre 3 mm (1σ per axis) off; the lens keeps a residual "
             "distortion of ~3 px at the frame corners that the receiver does not know; the focal length is "
             "unknown. Each installation draws its own tilts, survey errors and phone; the static headline is "
             f"the median over {n} installations, {inst['frames_per_installation']} frames each "
             f"({inst['frames_per_orientation']} per orientation, 3 orientations per point, where the paper "
             "averages ten images per point: our point means are noisier, the bound column is for our design).",
             "- **What the paper's setup may have had.** One room, i.e. one installation: two circular lamps "
             "(175 mm) \"mounted parallel to the ground\" 600 mm apart, one phone (intrinsics calibrated except f; "
             "f0 from one level photo). The paper states neither how level the lamps' faces were nor how their "
             "positions were measured. Faces within a fraction of a degree and a tape-measure survey of a few mm, "
             "as simulated here, are plausible; better or worse are too, and the paper's method depends on it "
             "most" + _level_gain(reports) + ".",
             f"- **The paper's method, f0 as published**, on our installations: grid mean "
             f"{fmt_spread(paper_agg, 2, 100)} cm; at or below the published 7.91 cm on {_below(paper, 0.0791)} "
             f"installations (f0 per photo: {_below(paper_each, 0.0791)}). " + f0_text + luck_text,
             f"- **Ours** on the same installations: grid mean {fmt_spread(inst['aggregate'].get(f'{OURS}|mean_m'), 2, 100)} "
             f"cm, at or below 7.91 cm on {_below(ours, 0.0791)} installations, below the paper's method on "
             f"{better} of {both}.",
             "- **Which numbers compare.** The published 7.91 / 16.08 cm and Table II are one installation measured "
             "with the paper's method: they compare with the paper method's range over installations (same "
             "grid, height, per-point averaging and f0 procedure), and only as far as the real lamps hung as ours "
             "are simulated. Ours against the published numbers mixes two differences (the solver and the "
             "installation); ours against the paper method in the same row does not. The prior rows say how ours "
             "fares when the installation prior it is told is wrong by a factor of four.", ""]
    return lines


def _level_gain(reports: Path) -> str:
    """The focal ablation's paper-method f error, all imperfections vs level lamps, as a clause."""
    s = _load(reports, "focal")
    abl = (s or {}).get("ablation", {})
    a, b = abl.get(f"all imperfections (default)|{PAPER}"), abl.get(f"lamps level|{PAPER}")
    if a is None or b is None:
        return ""
    return (f" (focal experiment, first installation: its median |f error| at tilt > 10° is {fmt(a, 2, 100)} % "
            f"with the lamps as simulated, {fmt(b, 2, 100)} % with the same frames rendered with level lamps)")


def _run_times(reports: Path) -> list[str]:
    """One command for every row, and each experiment's wall time as its summary recorded it."""
    parts = []
    for name in EXPERIMENTS:
        s = _load(reports, name)
        if s and isinstance(s.get("elapsed_s"), (int, float)):
            frames = s.get("frames")
            frames = sum(frames.values()) if isinstance(frames, dict) else frames
            n = _n_inst(s) if ("installations" in s) else 1
            what = ([f"{frames} frames"] if frames else []) + [f"{n} installation{'s' if n > 1 else ''}"]
            later = (s.get("bound_from_records") or {}).get("elapsed_s")
            what += [f"+ {later / 60:.1f} min for its bound column, added from its records"] if later else []
            parts.append(f"{name} {s['elapsed_s'] / 60:.1f} min ({', '.join(what)}{', quick' if s.get('quick') else ''})")
    if not parts:
        return []
    return ["Every row: `vlp eval all --out reports/` (10 installations where an experiment takes several). Wall "
            "time of each run, as recorded on a shared 2-core VM (the multi-installation runs with one worker each, "
            "niced, while other jobs ran): " + "; ".join(parts) + ".", ""]
