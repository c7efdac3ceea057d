"""Real luminaires (issue 11): the receiver on the real-luminaire preset of the simulator.

Frames of 2016x1512 (readout along rows) and 1512x2016 (portrait storage, readout along
columns; twice that each way for lamps over LARGE_FROM_PX), 11 us lines, 83 us exposure, f 2000
px, the camera tilted up to 8 deg; every frame has the preset's dim exposure (rims 6-9 DN: the
dim end of real photos' 5-20 DN; background 0-2 DN) and its clutter: a lit window, a specular
streak, a steady round luminaire and a lamp blinking a 2-5 kHz tone.  Cases:

- **disc**: one lamp 20-1200 px across (log-uniform), a centre hotspot 1-8x the rim, a fifth
  of them cut by the frame border;
- **ring**: the same with a ring of LED spots (or an annulus) instead of the hotspot;
- **core**: luminaires 100-400 px across with a saturated LED core (simulate: core_level);
- **bulb**: small bulbs 20-50 px across with a saturated core and a striped glow;
- **pose**: the paper's two lamps at random poses, rendered with the default preset and with
  the real-luminaire preset from the same pose and seed, located with f known; once as the
  other experiments install them (tilted up to 1 deg, surveyed with 3 mm error: common.Realism)
  and once level and exactly surveyed, which leaves only the image model's effect.

Each frame goes through ``locate`` with the profile's true readout axis; the axis is also read
off the frame's stripes as ``vlp camera init --from-image`` does (blobs searched along both
axes, each voting with readout.stripe_axis; a tone lamp's stripes vote too, as they would
there), and per lamp from its own stripes (stripe_axis over its outline's box).  A lamp is
"inside the link budget" when it is whole and spans at least LINK_LINES readout lines
(docs/protocol.md 4.1: 133 lines are the least a frame fits in at 11 us; the outermost lines
are short chords and barely measured).
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np

from . import common as C
from .. import simulate
from ..camera.profile import default_profile
from ..geometry.attitude import rotation_from_euler
from ..image.detect import detect_blobs, lamp_blobs
from ..image.ellipse import REFIT_ROUGHNESS, ROUGH_FLAG
from ..lampdb import Lamp
from ..locate import locate
from ..readout import stripe_axis

NAME = "luminaire"
LONG_PX, SHORT_PX, FOCAL_PX = 2016, 1512, 2000.0
# Lamps wider than this are rendered on a 4032x3024 (12 MP) frame: on 2016x1512 a 1200 px disc would
# fill a third of the frame, which no phone photo of a ceiling does (the 1200 px came from
# a 33 MP frame).
LARGE_FROM_PX = 600.0
ROW_TIME_US, EXPOSURE_US = 11.0, 83.0
JPEG_QUALITY = 90
MAX_TILT_RAD = math.radians(8.0)
LINK_LINES = 160
BIG_PX = 100.0                       # outline targets hold for discs at least this wide
SMALL_RATIO = 0.8                    # a fitted semi-axis below this share of the truth: the hotspot or core
ROUGH_FROM_PX = 50.0                 # unflagged outlines this wide and > 1 % off are counted (smaller: noise)
PAIR = [(17, (0.0, 0.0, 2.5)), (42, (0.6, 0.0, 2.5))]
TONE_PERIODS = 4                     # a tone is named from 3 periods on (signal.tone); targets count those with 4+
# Frames per case and readout axis (full run, quick run).
FRAMES = {"disc": (120, 2), "ring": (40, 1), "core": (20, 1), "bulb": (40, 1), "pose": (30, 1)}
TARGETS = {"axis_right": 0.995, "centre_median_px": 0.1, "centre_p95_px": 0.3, "axes_rel": 0.002,
           "ids_in_budget": 0.99, "pose_ratio": 1.2}


def profile_for(axis: str, large: bool = False):
    """The camera: landscape for readout along rows, portrait storage for columns; ``large``:
    twice the size each way (12 MP)."""
    w, h = (LONG_PX, SHORT_PX) if axis == "rows" else (SHORT_PX, LONG_PX)
    if large:
        w, h = 2 * w, 2 * h
    return default_profile(w, h, row_time_us=ROW_TIME_US, exposure_us=EXPOSURE_US, readout_axis=axis)


def case_knobs(case: str, rng: np.random.Generator) -> dict:
    """The preset knobs drawn for one frame of ``case`` (see :func:`options_of`)."""
    if case == "ring":
        return {"ring_leds": int(rng.choice([0, 8, 12, 16])), "ring_gain": float(rng.uniform(2.0, 4.0)),
                "ring_radius": float(rng.uniform(0.6, 0.85))}
    if case in ("core", "bulb"):
        return {"core_level": float(rng.uniform(1.2, 2.0)), "core_radius": float(rng.uniform(0.15, 0.35))}
    return {"hotspot_gain": float(rng.choice([1.0, 2.0, 4.0, 6.0, 8.0]))}


def lamp_at_pixel(u: float, v: float, diameter_px: float, profile, R) -> tuple[float, float, float]:
    """World centre (m) of a LAMP_RADIUS_M lamp whose image centre is near (u, v) px and whose
    image is about ``diameter_px`` across, for a camera at the origin with orientation R."""
    ray = R @ np.linalg.solve(profile.K(FOCAL_PX), [u, v, 1.0])
    ray /= np.linalg.norm(ray)
    return tuple(map(float, ray * FOCAL_PX * 2 * simulate.LAMP_RADIUS_M / diameter_px))


def draw_placement(rng: np.random.Generator, diameter_px: float, profile, cut: bool) -> tuple[float, float]:
    """A lamp centre (u, v) px: whole in the frame, or (``cut``) crossing one of its edges."""
    w, h = profile.width, profile.height
    if not cut:
        m = 0.55 * diameter_px + 10
        return float(rng.uniform(m, max(m, w - m))), float(rng.uniform(m, max(m, h - m)))
    depth = float(rng.uniform(-0.2, 0.35)) * diameter_px        # the centre's distance inside the edge
    edge = int(rng.integers(4))
    along = float(rng.uniform(0.3, 0.7))
    return [(depth, along * h), (w - 1 - depth, along * h), (along * w, depth), (along * w, h - 1 - depth)][edge]


def make_jobs(seed: int, quick: bool) -> list[dict]:
    """Every frame to render: case, readout axis, pose, lamps, options, seed."""
    rng = np.random.default_rng([seed, 11])
    jobs = []
    for case, (n_full, n_quick) in FRAMES.items():
        for axis in ("rows", "columns"):
            for _ in range(n_quick if quick else n_full):
                pitch, roll = (float(x) for x in rng.uniform(-MAX_TILT_RAD, MAX_TILT_RAD, 2))
                job = {"index": len(jobs), "case": case, "axis": axis, "seed": C.frame_seed(seed, len(jobs))}
                if case == "pose":
                    job.update(position=(float(rng.uniform(-0.1, 0.7)), float(rng.uniform(-0.25, 0.25)),
                                         float(rng.uniform(0.5, 1.0))),
                               pitch=pitch / 2, roll=roll / 2, azimuth=float(rng.uniform(-0.3, 0.3)),
                               lamps=PAIR, knobs={})
                else:
                    lo, hi = {"bulb": (20, 50), "core": (100, 400)}.get(case, (20, 1200))
                    d = float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
                    job["large"] = d > LARGE_FROM_PX
                    profile = profile_for(axis, job["large"])
                    az = float(rng.uniform(-math.pi, math.pi))
                    R = rotation_from_euler(pitch, roll, az)
                    cut = case in ("disc", "ring") and rng.uniform() < 0.2
                    u, v = draw_placement(rng, d, profile, cut)
                    lamp_id = int(rng.integers(0, 256))
                    job.update(position=(0.0, 0.0, 0.0), pitch=pitch, roll=roll, azimuth=az,
                               lamps=[(lamp_id, lamp_at_pixel(u, v, d, profile, R))], diameter_px=d, cut=cut)
                    job["knobs"] = case_knobs(case, rng)
                job["sample"] = not any(j["case"] == case and (j["axis"] == axis or case not in ("disc", "bulb"))
                                        for j in jobs)
                jobs.append(job)
    return jobs


def options_of(job: dict, preset: bool = True) -> simulate.RenderOptions:
    """The render options of a job (``preset`` False: the default image model, for the pose case)."""
    if not preset:
        return simulate.RenderOptions(jpeg_quality=JPEG_QUALITY)
    make = {"ring": simulate.ring_luminaire_options, "core": simulate.bulb_options,
            "bulb": simulate.bulb_options}.get(job["case"], simulate.real_luminaire_options)
    return make(jpeg_quality=JPEG_QUALITY, **job["knobs"])


def frame_axis_vote(gray: np.ndarray, row_time_s: float) -> tuple[str | None, dict]:
    """The readout axis the frame's stripes say, as `vlp camera init --from-image` finds it
    (cli.camera.readout_axis_of_photo): blobs looked for along both axes, each voting with
    readout.stripe_axis; None on a tie."""
    votes = [stripe_axis(gray, b.bbox, row_time_s)[0]
             for axis in ("rows", "columns") for b in lamp_blobs(detect_blobs(gray, readout_axis=axis))]
    counts = {a: votes.count(a) for a in ("rows", "columns")}
    return (None if counts["rows"] == counts["columns"] else max(counts, key=counts.get)), counts


def _near(centre, tol: float, reports: list) -> list:
    """Reports whose outline (else blob) centre lies within ``tol`` px of ``centre``."""
    def d(r):
        return float(np.linalg.norm(np.asarray(r.fit.centre_px if r.fit is not None else r.blob.centre_px) - centre))
    return sorted((r for r in reports if d(r) < tol), key=d)


def lamp_record(lamp: dict, fix, profile, gray: np.ndarray) -> dict:
    """What became of one rendered lamp: found, outline errors, ID, signal, and the axis its
    own stripes say (readout.stripe_axis over its outline's box, clipped to the frame)."""
    e = lamp["ellipse"]
    c, axes = np.asarray(e["centre_px"]), np.sort(np.asarray(e["semi_axes_px"]))
    u0, v0, u1, v1 = lamp["outline_bbox_px"]
    extent = (v1 - v0) if profile.readout_axis == "rows" else (u1 - u0)
    box = (max(u0, 0), max(v0, 0), min(u1 + 1, profile.width), min(v1 + 1, profile.height))
    rec = {"true_id": lamp["id"], "in_frame": lamp["in_frame"], "diameter_px": float(2 * axes[1]),
           "stripe_axis": stripe_axis(gray, box, profile.row_time_s)[0],
           "extent_lines": float(extent), "in_budget": lamp["in_frame"] == "full" and extent >= LINK_LINES,
           "found": False, "fitted": False, "decoded_id": None, "signal": None, "partial": None}
    near = _near(c, 0.5 * axes[0] + 5, fix.lamps)
    if not near:
        return rec
    r = near[0]
    rec.update(found=True, fitted=r.fit is not None, decoded_id=None if r.id is None else int(r.id),
               signal=r.signal, partial=bool(r.partial), error=r.error,
               reason=None if r.decode is None else r.decode.reason)
    if r.fit is not None:
        fit_axes = np.sort(np.asarray(r.fit.semi_axes_px))
        rec.update(centre_err_px=float(np.linalg.norm(np.asarray(r.fit.centre_px) - c)),
                   axes_rel_err=float(np.max(np.abs(fit_axes - axes) / axes)),
                   axes_ratio_min=float(np.min(fit_axes / axes)), fit_semi_axes_px=fit_axes.tolist(),
                   roughness=r.fit.roughness, rough=ROUGH_FLAG in r.fit.flags, refits=list(r.fit.refits),
                   rim_dn=float(r.fit.plateau_dn - r.fit.background_dn))
    return rec


def clutter_record(item: dict, fix, profile) -> dict:
    """What locate made of one clutter item: the signal of the blob at its place, if any; for a
    tone, how many of its periods the item spans along the readout axis."""
    c = np.asarray(item["centre_px"])
    near = _near(c, 0.5 * min(item["size_px"]) + 5, fix.lamps)
    rec = {"kind": item["kind"], "level_dn": 255 * item["level"], "size_px": item["size_px"],
           "tone_hz": item["tone_hz"], "periods": min(item["size_px"]) * item["tone_hz"] * profile.row_time_s,
           "found": bool(near), "signal": near[0].signal if near else None,
           "decoded_id": None if not near or near[0].id is None else int(near[0].id)}
    if near and near[0].tone is not None:
        rec["tone_hz_measured"] = float(near[0].tone_hz)
    return rec


def _jpeg(image: np.ndarray) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    return cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)


def _located(job: dict, profile, preset: bool = True, installation: C.Installation | None = None):
    """(JPEG-decoded frame, truth, locate's Fix) of a job; ``installation``: lamps as hung and
    as surveyed (default: the job's lamps, exactly where the database has them)."""
    if installation is None:
        true_lamps = [simulate.SimLamp(i, p) for i, p in job["lamps"]]
        db = C.MemoryDB([Lamp(i, p, simulate.LAMP_RADIUS_M) for i, p in job["lamps"]])
    else:
        true_lamps, db = list(installation.true_lamps), C.MemoryDB(installation.db_lamps)
    image, truth = simulate.render(true_lamps, profile, FOCAL_PX, job["position"], pitch=job["pitch"],
                                   roll=job["roll"], azimuth=job["azimuth"], seed=job["seed"],
                                   options=options_of(job, preset))
    gray = _jpeg(image)
    return gray, truth, locate(gray, db, profile, focal_px=FOCAL_PX)


def run_frame(job: dict) -> dict:
    """Worker: render one frame, locate it, and record axis, lamps, clutter (and the pose)."""
    profile = profile_for(job["axis"], job.get("large", False))
    t0 = time.perf_counter()
    gray, truth, fix = _located(job, profile, True)
    vote, counts = frame_axis_vote(gray, profile.row_time_s)
    rec = {k: job[k] for k in ("index", "case", "axis", "seed", "knobs")}
    rec.update(axis_vote=vote, axis_counts=counts, status=fix.status,
               lamps=[lamp_record(lamp, fix, profile, gray) for lamp in truth["lamps"] if "ellipse" in lamp
                      and lamp["in_frame"] != "outside"],
               clutter=[clutter_record(item, fix, profile) for item in truth["clutter"]])
    if job["case"] == "pose":
        rec["e3d_m"] = {"preset exact": _e3d(fix, truth)}
        _, truth_d, fix_d = _located(job, profile, False)
        rec["e3d_m"]["default exact"] = _e3d(fix_d, truth_d)
        installed = C.make_installation(PAIR, C.Realism(), job["seed"])
        for name, preset in (("preset", True), ("default", False)):
            _, truth_i, fix_i = _located(job, profile, preset, installed)
            rec["e3d_m"][name] = _e3d(fix_i, truth_i)
    rec["seconds"] = time.perf_counter() - t0
    if job["sample"]:
        rec["crop"] = _crop(gray, truth)
    return rec


def _e3d(fix, truth) -> float:
    return float(np.linalg.norm(fix.position_m - truth["camera"]["position_m"])) if fix.ok else math.nan


def _crop(gray: np.ndarray, truth: dict) -> list:
    """The frame around its first lamp (for the sample figure), at most 500 px a side."""
    lamp = truth["lamps"][0]
    u0, v0, u1, v1 = lamp["outline_bbox_px"]
    cu, cv_, r = (u0 + u1) / 2, (v0 + v1) / 2, min(250, max(u1 - u0, v1 - v0) * 0.7 + 20)
    a, b = int(max(cv_ - r, 0)), int(max(cu - r, 0))
    return gray[a:int(cv_ + r), b:int(cu + r)].tolist()


# ---------------------------------------------------------------- summary

def _share(k: int, n: int) -> dict:
    lo, hi = C.wilson(k, n)
    return {"n": n, "k": k, "rate": k / n if n else math.nan, "ci95": [lo, hi]}


def summarise(records: list[dict]) -> dict:
    """The issue's numbers from the frame records (see the module docstring)."""
    lamps = [dict(lamp, case=r["case"], axis=r["axis"], hotspot=r["knobs"].get("hotspot_gain"))
             for r in records for lamp in r["lamps"]]
    whole = [lamp for lamp in lamps if lamp["in_frame"] == "full"]
    big = [lamp for lamp in whole if lamp["diameter_px"] >= BIG_PX and lamp["case"] != "bulb"]
    fitted_big = [lamp for lamp in big if lamp.get("centre_err_px") is not None]
    ce = [lamp["centre_err_px"] for lamp in fitted_big]
    ae = [lamp["axes_rel_err"] for lamp in fitted_big]
    on_hotspot = [lamp for lamp in whole if lamp.get("axes_ratio_min", 1.0) < SMALL_RATIO]
    whole_fitted = [lamp for lamp in whole if lamp.get("centre_err_px") is not None]
    rough = [lamp for lamp in whole_fitted if lamp["rough"]]
    budget = [lamp for lamp in lamps if lamp["in_budget"]]
    clutter = [c for r in records for c in r["clutter"]]
    out = {
        "frames": len(records),
        "axis": {axis: _share(sum(r["axis_vote"] == axis for r in records if r["axis"] == axis),
                              sum(r["axis"] == axis for r in records)) for axis in ("rows", "columns")},
        "outline_big": {"lamps": len(big), "fitted": len(fitted_big),
                        "centre_median_px": _pct(ce, 50), "centre_p95_px": _pct(ce, 95),
                        "centre_max_px": _pct(ce, 100), "axes_rel_median": _pct(ae, 50),
                        "axes_rel_p95": _pct(ae, 95), "axes_rel_max": _pct(ae, 100),
                        "rim_dn_p10_p50_p90": [_pct([lamp.get("rim_dn") for lamp in fitted_big], q)
                                               for q in (10, 50, 90)]},
        "outline_on_hotspot_or_core": {"count": len(on_hotspot), "of_whole_fitted":
                                       sum(lamp.get("axes_ratio_min") is not None for lamp in whole),
                                       "cases": sorted({lamp["case"] for lamp in on_hotspot})},
        "outline_rough": {"count": len(rough), "axes_rel_err": sorted(lamp["axes_rel_err"] for lamp in rough),
                          "unflagged_over_1pct": sum(lamp["axes_rel_err"] > 0.01 and lamp["diameter_px"] >= ROUGH_FROM_PX
                                                     for lamp in whole_fitted if not lamp["rough"]),
                          "refitted": {kind: sum(kind in lamp.get("refits", ()) for lamp in whole_fitted)
                                       for kind in ("near_rim", "body_cap")}},
        "ids_in_budget": _share(sum(lamp["decoded_id"] == lamp["true_id"] for lamp in budget), len(budget)),
        "wrong_ids": sum(lamp["decoded_id"] is not None and lamp["decoded_id"] != lamp["true_id"] for lamp in lamps)
        + sum(c["decoded_id"] is not None for c in clutter),
        "partial": {"lamps": sum(lamp["in_frame"] == "partial" for lamp in lamps),
                    "found": sum(lamp["in_frame"] == "partial" and lamp["found"] for lamp in lamps),
                    "flagged_partial": sum(lamp["in_frame"] == "partial" and bool(lamp["partial"]) for lamp in lamps)},
        "clutter": {}, "cases": {}}
    for kind in ("window", "streak", "disc", "tone"):
        items = [c for c in clutter if c["kind"] == kind]
        signals = {}
        for c in items:
            key = c["signal"] if c["found"] else "not a blob"
            signals[key] = signals.get(key, 0) + 1
        out["clutter"][kind] = {"items": len(items), "signals": signals}
    steady = [c for c in clutter if c["kind"] != "tone" and c["found"]]
    tones = [c for c in clutter if c["kind"] == "tone" and c["found"] and c["periods"] >= TONE_PERIODS]
    out["tone_short"] = _count(c["signal"] or "not a blob" for c in clutter
                               if c["kind"] == "tone" and c["periods"] < TONE_PERIODS)
    out["steady_not_blinking"] = _share(sum(c["signal"] == "not_blinking" for c in steady), len(steady))
    out["tone_reported_tone"] = _share(sum(c["signal"] == "tone" for c in tones), len(tones))
    f_err = [abs(c["tone_hz_measured"] / c["tone_hz"] - 1) for c in tones if "tone_hz_measured" in c]
    out["tone_frequency_rel_err_max"] = _pct(f_err, 100)
    for case in FRAMES:
        cl = [lamp for lamp in lamps if lamp["case"] == case]
        cw = [lamp for lamp in cl if lamp["in_frame"] == "full"]
        cf = [lamp for lamp in cw if lamp.get("centre_err_px") is not None]
        cb = [lamp for lamp in cl if lamp["in_budget"]]
        out["cases"][case] = {
            "lamps": len(cl), "whole": len(cw), "whole_fitted": len(cf),
            "axis_right": sum(r["axis_vote"] == r["axis"] for r in records if r["case"] == case),
            "lamp_axis_right": sum(lamp["stripe_axis"] == lamp["axis"] for lamp in cl),
            "frames": sum(r["case"] == case for r in records),
            "centre_median_px": _pct([lamp["centre_err_px"] for lamp in cf], 50),
            "centre_p95_px": _pct([lamp["centre_err_px"] for lamp in cf], 95),
            "axes_rel_max": _pct([lamp["axes_rel_err"] for lamp in cf], 100),
            "on_hotspot_or_core": sum(lamp.get("axes_ratio_min", 1.0) < SMALL_RATIO for lamp in cw),
            "rough": sum(bool(lamp.get("rough")) for lamp in cf),
            "in_budget": len(cb), "ids_right_in_budget": sum(lamp["decoded_id"] == lamp["true_id"] for lamp in cb),
            "fit_failures": _count((lamp.get("error") or "not found").split(", got")[0]
                                   for lamp in cw if not lamp["fitted"])}
    pose = [r["e3d_m"] for r in records if "e3d_m" in r]
    keys = ("preset", "default", "preset exact", "default exact")
    med = {k: _pct([p[k] for p in pose], 50) for k in keys}
    out["pose"] = {"frames": len(pose), "median_3d_m": med,
                   "fixes": {k: int(sum(np.isfinite(p[k]) for p in pose)) for k in keys},
                   "ratio": med["preset"] / med["default"] if med["default"] > 0 else math.nan,
                   "ratio_exact": (med["preset exact"] / med["default exact"] if med["default exact"] > 0
                                   else math.nan)}
    out["failing_cases"] = failing_cases(records)
    return out


def failing_cases(records: list[dict]) -> list[dict]:
    """Every whole lamp that missed a target, with how to render it again (job index, seed)."""
    bad = []
    for r in records:
        for lamp in r["lamps"]:
            if lamp["in_frame"] != "full":
                continue
            why = []
            if not lamp["fitted"]:
                why.append(f"no outline ({lamp.get('error') or 'not found'})")
            elif lamp.get("axes_ratio_min", 1.0) < SMALL_RATIO:
                why.append(f"outline on the hotspot/core (semi-axes {lamp['fit_semi_axes_px']})")
            elif lamp["diameter_px"] >= BIG_PX and r["case"] != "bulb" and (
                    lamp["centre_err_px"] > TARGETS["centre_p95_px"] or lamp["axes_rel_err"] > TARGETS["axes_rel"]):
                why.append(f"outline off by {lamp['centre_err_px']:.2f} px, "
                           f"semi-axes {100 * lamp['axes_rel_err']:.2f} %")
            if lamp["in_budget"] and lamp["decoded_id"] != lamp["true_id"]:
                why.append(f"ID {lamp['decoded_id']} for {lamp['true_id']} ({lamp.get('reason')})")
            if why:
                bad.append({"index": r["index"], "case": r["case"], "axis": r["axis"], "knobs": r["knobs"],
                            "diameter_px": round(lamp["diameter_px"], 1), "why": "; ".join(why)})
    return bad


def _pct(values, q: float) -> float:
    a = np.asarray([v for v in values if v is not None and np.isfinite(v)], float)
    return float(np.percentile(a, q)) if a.size else math.nan


def _count(items) -> dict:
    out = {}
    for x in items:
        out[x] = out.get(x, 0) + 1
    return out


# ---------------------------------------------------------------- report

def _figure(path: Path, records: list[dict]) -> None:
    plt = C.plt()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    for case, marker in (("disc", "o"), ("ring", "s"), ("core", "^"), ("bulb", "v"), ("pose", "x")):
        pts = [(lamp["diameter_px"], lamp["centre_err_px"], lamp["axes_rel_err"]) for r in records
               if r["case"] == case for lamp in r["lamps"]
               if lamp["in_frame"] == "full" and lamp.get("centre_err_px") is not None]
        if pts:
            d, ce, ae = np.array(pts).T
            axes[0].plot(d, np.maximum(ce, 1e-4), marker, ms=4, alpha=0.7, label=case)
            axes[1].plot(d, np.maximum(100 * ae, 1e-4), marker, ms=4, alpha=0.7, label=case)
    for ax, target, ylabel in ((axes[0], TARGETS["centre_p95_px"], "outline centre error (px)"),
                               (axes[1], 100 * TARGETS["axes_rel"], "largest semi-axis error (%)")):
        ax.axhline(target, color="r", lw=0.8, label="target (p95 / max)")
        ax.axvline(BIG_PX, color="0.5", lw=0.8, ls=":")
        ax.set_xscale("log")
        C.log_axes(ax, "lamp diameter (px)", ylabel)
    C.save_figure(fig, path)


def _sample(path: Path, records: list[dict]) -> None:
    plt = C.plt()
    crops = [r for r in records if "crop" in r]
    if not crops:
        return
    fig, axes = plt.subplots(1, len(crops), figsize=(2.6 * len(crops), 2.9))
    for ax, r in zip(np.atleast_1d(axes), crops):
        img = np.asarray(r["crop"], np.uint8)
        ax.imshow(img, cmap="gray", vmin=0, vmax=max(40, int(np.percentile(img, 99.5))), interpolation="nearest")
        ax.set_title(f"{r['case']}, {r['axis']}\n" + ", ".join(f"{k} {v:.3g}" for k, v in r["knobs"].items()),
                     fontsize=7)
        ax.axis("off")
    C.save_figure(fig, path, dpi=100)


def _preset_table() -> str:
    base, preset = asdict(simulate.RenderOptions()), asdict(simulate.real_luminaire_options())
    rows = [[k, base[k], preset[k]] for k in preset if preset[k] != base[k]]
    rows += [["ring (case ring)", "-", "annulus or 8/12/16 spots at 0.6-0.85 radii, ring_gain 2-4 (3-5x the diffuser), no hotspot"],
             ["core (cases core, bulb)", "-", "flat core 0.15-0.35 radii at 1.2-2x full scale (blooms), glare 8 % "
                                                 "at 4 px, no hotspot"],
             ["camera", "-", f"{LONG_PX}x{SHORT_PX} (rows) / {SHORT_PX}x{LONG_PX} (columns), twice that for lamps "
                             f"over {LARGE_FROM_PX:.0f} px, {ROW_TIME_US} us lines, "
                             f"{EXPOSURE_US} us exposure, f {FOCAL_PX:.0f} px (given to locate), JPEG q{JPEG_QUALITY}"]]
    return C.md_table(["knob (simulate.RenderOptions)", "default preset", "real-luminaire preset"], rows)


def _pose_cell(pose: dict, which: str) -> str:
    med, fixes = pose["median_3d_m"], pose["fixes"]
    ratio = pose["ratio" + which.replace(" ", "_")]
    return (f"{C.fmt(med['preset' + which], 2, 1000)} / {C.fmt(med['default' + which], 2, 1000)} mm = "
            f"{C.fmt(ratio, 2)}x (fixes {fixes['preset' + which]} / {fixes['default' + which]} of {pose['frames']})")


def _verdict(ok: bool) -> str:
    return "meets" if ok else "**misses**"


def _rough_text(rough: dict) -> str:
    errs = rough["axes_rel_err"]
    found = (f"{rough['count']} whole outline(s) were flagged rough (ellipse.ROUGH_FLAG: edge points farther off the "
             f"outline than their noise) and are not used for a pose; their semi-axes are "
             f"{C.fmt(100 * errs[0], 2)}-{C.fmt(100 * errs[-1], 2)} % off." if errs else
             "No whole outline was flagged rough (ellipse.ROUGH_FLAG).")
    refitted = rough.get("refitted", {})
    return (f"{found} An outline rougher than {REFIT_ROUGHNESS:g} is first fitted again with the rim's level "
            f"taken 2..3 px in (edges.edge_crossings, near_rim) and the smoother of the two kept, which recovers "
            f"most ring luminaires whose LED spots reach the rim (kept for {refitted.get('near_rim', '-')} whole "
            f"outlines). A lamp brighter just inside its rim than in its body all around (an LED annulus there) is "
            f"fitted again with its edge level capped at its body's (ellipse._body_refit; kept for "
            f"{refitted.get('body_cap', '-')}). "
            f"Unflagged whole outlines ≥ {ROUGH_FROM_PX:.0f} px more than 1 % off: {rough['unflagged_over_1pct']}.")


def _rim_text(rims: list | None) -> str:
    if not rims:
        return ""
    return (f"These discs' rims (the plateau 3..9 px inside their outlines, over the background) are "
            f"{C.fmt(rims[0], 1)} / {C.fmt(rims[1], 1)} / {C.fmt(rims[2], 1)} DN (10th / 50th / 90th percentile): "
            f"the dim end of the 5-20 DN of real photos.")


def report_text(s: dict, seed: int, quick: bool, elapsed: float) -> str:
    ax, ob, hs, ids, pose = s["axis"], s["outline_big"], s["outline_on_hotspot_or_core"], s["ids_in_budget"], s["pose"]
    axis_rate = min(ax["rows"]["rate"], ax["columns"]["rate"])
    lines = [
        "# Real luminaires: the receiver on the real-luminaire preset (issue 11)", "",
        f"Reproduce: `vlp eval {NAME} --out reports/{NAME}/ --seed {seed}" + (" --quick" if quick else "")
        + f"` ({s['frames']} frames, {elapsed:.0f} s wall on {C.host_note()}).", "",
        "**Quick run (smoke test size): the numbers below are not the experiment.**" if quick else "", "",
        __doc__.split("\n\n", 1)[1], "",
        "## The preset", "", _preset_table(), "",
        "![sample crops](sample.png)", "",
        "## Results against the issue's targets", "",
        C.md_table(["metric", "measured", "target", ""], [
            ["readout axis right, rows / columns (% of frames)",
             f"{C.fmt(100 * ax['rows']['rate'], 1)} ({ax['rows']['k']}/{ax['rows']['n']}) / "
             f"{C.fmt(100 * ax['columns']['rate'], 1)} ({ax['columns']['k']}/{ax['columns']['n']})", "≥ 99.5",
             _verdict(axis_rate >= TARGETS["axis_right"])],
            [f"outline centre error median / p95 (px), whole discs ≥ {BIG_PX:.0f} px ({ob['fitted']}/{ob['lamps']} "
             "outlined)", f"{C.fmt(ob['centre_median_px'], 3)} / {C.fmt(ob['centre_p95_px'], 3)}", "≤ 0.1 / ≤ 0.3",
             _verdict(ob["centre_median_px"] <= 0.1 and ob["centre_p95_px"] <= 0.3 and ob["fitted"] == ob["lamps"])],
            ["semi-axis error median / p95 / max (%)", f"{C.fmt(ob['axes_rel_median'], 3, 100)} / "
             f"{C.fmt(ob['axes_rel_p95'], 3, 100)} / {C.fmt(ob['axes_rel_max'], 3, 100)}", "≤ 0.2",
             _verdict(ob["axes_rel_max"] <= TARGETS["axes_rel"])],
            [f"outlines on a hotspot or core (semi-axis < {SMALL_RATIO} of the truth), of {hs['of_whole_fitted']} "
             "whole outlined lamps", f"{hs['count']}" + (f" ({', '.join(hs['cases'])})" if hs["cases"] else ""), "0",
             _verdict(hs["count"] == 0)],
            ["steady blobs (windows, streaks, steady discs) reported not_blinking",
             f"{s['steady_not_blinking']['k']}/{s['steady_not_blinking']['n']}", "all",
             _verdict(s["steady_not_blinking"]["k"] == s["steady_not_blinking"]["n"])],
            [f"tone lamps (2-5 kHz, ≥ {TONE_PERIODS} periods) reported tone",
             f"{s['tone_reported_tone']['k']}/{s['tone_reported_tone']['n']}"
             f" (frequency within {C.fmt(100 * s['tone_frequency_rel_err_max'], 2)} %)", "all",
             _verdict(s["tone_reported_tone"]["k"] == s["tone_reported_tone"]["n"])],
            [f"IDs right inside the link budget (whole, ≥ {LINK_LINES} lines)",
             f"{C.fmt(100 * ids['rate'], 1)} % ({ids['k']}/{ids['n']})", "≥ 99 %",
             _verdict(ids["rate"] >= TARGETS["ids_in_budget"])],
            ["wrong IDs (any lamp or clutter)", str(s["wrong_ids"]), "0", _verdict(s["wrong_ids"] == 0)],
            ["pose: median 3-D error, preset / default preset, same poses; lamps tilted ≤ 1°, survey 3 mm",
             _pose_cell(pose, ""), "≤ 1.2x", _verdict(pose["ratio"] <= TARGETS["pose_ratio"])],
            ["the same, lamps level and exactly where the database has them (the image model alone)",
             _pose_cell(pose, " exact"), "-", ""]]), "",
        f"Tone lamps spanning fewer than {TONE_PERIODS} periods (not counted above): "
        + (", ".join(f"{k} {n}" for k, n in sorted(s["tone_short"].items())) or "none") + ".", "",
        "Where the semi-axis errors come from: the 300 discs, rings and cores ≥ 100 px of this eval (seed 0) "
        "rendered again with one step of the rendering changed at a time (a script outside this eval; the lamp "
        "brightness by `lamp_level`, the noise by `full_well_e` and `read_noise_e`, the JPEG step left out).  "
        + _rim_text(ob.get("rim_dn_p10_p50_p90")), "",
        C.md_table(["rendered", "p95 (%)", "max (%)", "discs' max (%)", "over 0.2 %"],
                   [["as in this eval", "0.19", "0.47", "0.47", "8 discs, 4 cores, 1 ring"],
                    ["no sensor noise", "0.19", "0.53", "0.44", "9 discs, 1 core, 1 ring"],
                    ["no JPEG", "0.13", "0.28", "0.20", "2 discs, 1 ring"],
                    ["neither", "0.12", "0.29", "0.29", "3 discs"],
                    ["2x as bright (rims ~13 DN)", "0.11", "0.24", "0.24", "2 discs"],
                    ["3x as bright (rims ~19 DN)", "0.09", "0.198", "0.11", "none"],
                    ["3x, neither noise nor JPEG", "0.054", "0.17", "0.07", "none"]]), "",
        "At these dim rims most of the error is the JPEG's: quality 90 quantises a 6-7 DN step coarsely, and "
        "without the JPEG the discs come out within 0.20 %.  The largest errors lie across the lines (sd 0.10 % "
        "there, 0.06 % along them, as rendered): the OFF stripes leave an outline's caps, where the lines meet it "
        "obliquely, with few edge points or none, and a frame whose caps are OFF has its extent across the lines "
        "extrapolated from the arcs beside them (job 103: no edge points over the top quarter of its half-height, "
        "0.47 %).  At 3x, the upper part of real photos' 5-20 DN, no lamp is over 0.2 % (the largest 0.198 %, a lamp "
        "with a saturated core; 0.17 % with neither noise nor JPEG).", "",
        _rough_text(s["outline_rough"]), "",
        "![outline errors](outline.png)", "",
        "## Per case", "",
        C.md_table(["case", "frames", "axis right (frames; lamps by their own stripes)", "whole lamps (outlined)",
                    "centre median / p95 (px)",
                    "semi-axis max (%)", "on hotspot/core", "rough (flagged)", "IDs right in budget",
                    "no outline (why)"],
                   [[case, v["frames"], f"{v['axis_right']}; {v['lamp_axis_right']}/{v['lamps']}",
                     f"{v['whole']} ({v['whole_fitted']})",
                     f"{C.fmt(v['centre_median_px'], 3)} / {C.fmt(v['centre_p95_px'], 3)}",
                     C.fmt(v["axes_rel_max"], 2, 100), v["on_hotspot_or_core"], v["rough"],
                     f"{v['ids_right_in_budget']}/{v['in_budget']}",
                     "; ".join(f"{k[:60]} ×{n}" for k, n in v["fit_failures"].items()) or "-"]
                    for case, v in s["cases"].items()]), "",
        "Border-cut lamps: " f"{s['partial']['found']}/{s['partial']['lamps']} found, "
        f"{s['partial']['flagged_partial']} flagged partial (a pose uses one only to make up two lamps, with half its outline in the frame: locate.MIN_PARTIAL_ARC).", "",
        "## Clutter: what locate called it", "",
        C.md_table(["kind", "items", "signal reported (count)"],
                   [[k, v["items"], ", ".join(f"{sig} {n}" for sig, n in sorted(v["signals"].items(), key=str))]
                    for k, v in s["clutter"].items()]), "",
        "## Lamps that missed a target", "",
        "Rerun one: `receiver.eval.luminaire.make_jobs(seed, quick)[index]` then `run_frame(job)`.", ""]
    if s["failing_cases"]:
        lines.append(C.md_table(["index", "case", "axis", "diameter (px)", "knobs", "what"],
                                [[f["index"], f["case"], f["axis"], f["diameter_px"],
                                  ", ".join(f"{k} {v:.3g}" for k, v in f["knobs"].items()), f["why"]]
                                 for f in s["failing_cases"][:40]]))
        if len(s["failing_cases"]) > 40:
            lines.append(f"\n... and {len(s['failing_cases']) - 40} more (summary.json).")
    else:
        lines.append("None.")
    return "\n".join(lines) + "\n"


def run(out: Path, *, quick: bool = False, workers: int = 1, seed: int = 0) -> dict:
    out = C.output_dir(out)
    jobs = make_jobs(seed, quick)
    t0 = time.monotonic()
    records = C.run_tasks(NAME, run_frame, jobs, workers)
    elapsed = time.monotonic() - t0
    summary = summarise(records)
    _figure(out / "outline.png", records)
    _sample(out / "sample.png", records)
    (out / "report.md").write_text(report_text(summary, seed, quick, elapsed))
    js = {"experiment": NAME, "seed": seed, "quick": quick, "elapsed_s": elapsed, **summary}
    C.write_json(out / "summary.json", js)
    C.write_json(out / "records.json", [{k: v for k, v in r.items() if k != "crop"} for r in records], indent=None)
    return js


# ---------------------------------------------------------------- headline rows

def headline_rows(reports: Path) -> list[list[str]]:
    """Rows for reports/README.md's headline table, in summary.headline_rows' layout: metric,
    setting, ours, paper method, bound, published, target.  Empty without reports/luminaire."""
    path = Path(reports) / NAME / "summary.json"
    if not path.exists():
        return []
    import json
    s = json.loads(path.read_text())
    q = " (quick)" if s.get("quick") else ""
    setting = "real-luminaire preset (simulate.real_luminaire_options), seed 0; f known"
    ax, ob, ids, pose = s["axis"], s["outline_big"], s["ids_in_budget"], s["pose"]

    def row(metric, ours, target):
        return [f"luminaire: {metric}{q}", setting, ours, "-", "n/a: the bound model has no image model",
                "not measured", target]
    return [
        row("readout axis right, rows / columns (% of frames)",
            f"{C.fmt(100 * ax['rows']['rate'], 1)} / {C.fmt(100 * ax['columns']['rate'], 1)}", "≥ 99.5"),
        row(f"outline centre error median / p95, discs ≥ {BIG_PX:.0f} px, hotspots 1-8x (px)",
            f"{C.fmt(ob['centre_median_px'], 3)} / {C.fmt(ob['centre_p95_px'], 3)} "
            f"({ob['fitted']}/{ob['lamps']} outlined)", "≤ 0.1 / ≤ 0.3"),
        row("semi-axis error, max (%)", C.fmt(ob["axes_rel_max"], 3, 100), "≤ 0.2"),
        row("outlines on a hotspot or core", str(s["outline_on_hotspot_or_core"]["count"]), "0"),
        row("steady blobs not_blinking / tone lamps tone",
            f"{s['steady_not_blinking']['k']}/{s['steady_not_blinking']['n']} / "
            f"{s['tone_reported_tone']['k']}/{s['tone_reported_tone']['n']}", "all / all"),
        row("IDs right inside the link budget (%), wrong IDs",
            f"{C.fmt(100 * ids['rate'], 1)}, {s['wrong_ids']}", "≥ 99, 0"),
        row("pose: median 3-D error, preset / default preset", f"{C.fmt(pose['ratio'], 2)}x", "≤ 1.2x")]
