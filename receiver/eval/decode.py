"""Lamp-ID decoding accuracy (Section IV-D, Fig. 10).

Points: camera-to-ceiling distance 1.0..2.5 m with the camera level; pitch and roll -40..40 deg
at 1.75 m (the camera placed so its axis meets the ceiling at the lamps' midpoint).  Each frame
has both lamps; a lamp counts as decoded only with the right ID, and a frame as a success only
when both are (the paper: "only two lights of a group decoded correctly can keep the system
running").  Wrong IDs are counted apart: they are worse than no ID.

Crops, to save time: only a window of the sensor is rendered, the union of the lamps' outlines
(and the principal point) plus a 48 px margin.  It is the same camera - a CameraProfile of the
window's size with the principal point moved by the window's offset, so every ray, the lens
distortion and the rolling-shutter timing per line are those of the full 4032 x 3024 frame
(the random lamp clock phase absorbs the window's first-line offset).  What differs: no clutter
(it is kept away from lamps anyway) and the ambient gradient spans the window.  A few full
frames through the whole pipeline (locate) check that the crops do not flatter the decoder.
The decoder does not depend on the pose solver; both solvers get the same IDs.
"""
from __future__ import annotations

import math
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from .. import simulate
from ..geometry.attitude import rotation_from_euler
from ..signal.decoder import decode_rows
from ..image.measure import measure_lamps
from . import common as C
from .static import CEILING_Z, CENTRE_XY

NAME = "decode"
HEIGHTS_M = np.arange(1.0, 2.51, 0.25)
ANGLES_DEG = np.arange(-40, 41, 10)
TILT_HEIGHT_M = 1.75
IMAGES_PER_POINT = 500             # as the paper did; the Wilson interval shows what they leave open
CHECK_FULL_FRAMES = 20
CROP_MARGIN_PX = 48


def crop_window(realism: C.Realism, lamps, focal_px, pos, R) -> tuple[int, int, int, int]:
    """(u0, v0, u1, v1) of the window to render: all lamp outlines + principal point + margin."""
    prof = realism.true_profile()
    K = prof.K(focal_px)
    pts = [np.array([[prof.cx, prof.cy]])]
    for lamp in simulate.as_sim_lamps(lamps):
        g = simulate.lamp_geometry(lamp, K, pos, R)
        if g is not None:
            pts.append(simulate.distort_points(simulate.ellipse_points(g["conic"], 72), K, prof.dist_coeffs()))
    p = np.vstack(pts)
    u0, v0 = np.floor(p.min(axis=0)) - CROP_MARGIN_PX
    u1, v1 = np.ceil(p.max(axis=0)) + CROP_MARGIN_PX
    return (int(max(u0, 0)), int(max(v0, 0)), int(min(u1, prof.width)), int(min(v1, prof.height)))


def _crop_profile(profile, box):
    u0, v0, u1, v1 = box
    return replace(profile, width=u1 - u0, height=v1 - v0, cx=profile.cx - u0, cy=profile.cy - v0,
                   name=profile.name + "-crop")


def decode_frame(args) -> dict:
    """Worker: render the crop of one frame and decode every lamp in it."""
    scene, job = args
    realism = scene.realism
    R = rotation_from_euler(job.pitch, job.roll, job.azimuth)
    box = crop_window(realism, scene.installation.true_lamps, job.focal_px, job.position_m, R)
    true_prof = _crop_profile(realism.true_profile(), box)
    rx_prof = _crop_profile(realism.receiver_profile(), box)
    opts = realism.render_options(job.lamp_level, clutter=False)
    image, truth = simulate.render(list(scene.installation.true_lamps), true_prof, job.focal_px, job.position_m,
                                   R, seed=job.seed, options=opts)
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, realism.jpeg_quality])
    gray = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    t0 = time.perf_counter()
    meas = [m for m in measure_lamps(gray, rx_prof, focal_px=None) if m.fit is not None]
    lamps = []
    for lamp in truth["lamps"]:
        if lamp.get("in_frame") != "full":
            continue
        near = C.at_truth_lamp(lamp, meas)
        if not near:
            lamps.append({"true_id": lamp["id"], "decoded_id": None, "reason": "not_detected"})
            continue
        res = decode_rows(near[0].rows.profile, rx_prof.row_time_s, rx_prof.exposure_s, weights=near[0].rows.weights)
        lamps.append({"true_id": lamp["id"], "decoded_id": res.lamp_id, "reason": res.reason,
                      "rows": int(len(near[0].rows.profile))})
    return {"index": job.index, "tags": job.tags, "seed": job.seed, "crop_px": list(box), "lamps": lamps,
            "n_lamps_expected": len(scene.installation.true_lamps),
            "decode_ms": 1e3 * (time.perf_counter() - t0),
            "jpeg": buf.tobytes() if job.keep_jpeg else None}


def make_jobs(scene: C.Scene, seed: int, quick: bool) -> list[C.FrameJob]:
    rng = np.random.default_rng([seed, 4])
    realism = scene.realism
    n = 2 if quick else IMAGES_PER_POINT
    heights = [1.0, 2.5] if quick else HEIGHTS_M
    angles = [-40, 40] if quick else ANGLES_DEG
    points = [("height", float(h), 0.0, 0.0) for h in heights]
    points += [("pitch", float(a), math.radians(a), 0.0) for a in angles]
    points += [("roll", float(a), 0.0, math.radians(a)) for a in angles]
    jobs = []
    for sweep, value, pitch, roll in points:
        dist = value if sweep == "height" else TILT_HEIGHT_M
        axis = C.axis_from_angles(pitch, roll)
        for _ in range(n):
            az = float(rng.uniform(-math.pi, math.pi))
            aim = np.array([CENTRE_XY[0], CENTRE_XY[1], CEILING_Z])
            pos = tuple(map(float, aim - axis * dist / axis[2]))
            idx = len(jobs)
            jobs.append(C.FrameJob(idx, pos, pitch, roll, az, C.draw_focal(rng, realism), C.frame_seed(seed, idx),
                                   C.draw_level(rng, realism), {"sweep": sweep, "value": value},
                                   keep_jpeg=idx == 0))
    return jobs


def summarise(records) -> dict:
    groups = {}
    for r in records:
        groups.setdefault((r["tags"]["sweep"], r["tags"]["value"]), []).append(r)
    out = {}
    for key, recs in groups.items():
        n_lamps = sum(len(r["lamps"]) for r in recs)
        good = sum(lamp["decoded_id"] == lamp["true_id"] for r in recs for lamp in r["lamps"])
        wrong = sum(lamp["decoded_id"] is not None and lamp["decoded_id"] != lamp["true_id"]
                    for r in recs for lamp in r["lamps"])
        frames_ok = sum(len(r["lamps"]) == r["n_lamps_expected"]
                        and all(lamp["decoded_id"] == lamp["true_id"] for lamp in r["lamps"]) for r in recs)
        reasons = {}
        for r in recs:
            for lamp in r["lamps"]:
                if lamp["decoded_id"] != lamp["true_id"]:
                    reasons[lamp["reason"] or "wrong_id"] = reasons.get(lamp["reason"] or "wrong_id", 0) + 1
        lo, hi = C.wilson(frames_ok, len(recs))
        out[key] = {"frames": len(recs), "frames_ok": frames_ok, "frame_rate": frames_ok / len(recs),
                    "frame_ci95": [lo, hi], "lamps": n_lamps, "lamps_ok": good, "lamps_wrong_id": wrong,
                    "lamp_rate": good / max(n_lamps, 1), "failures": reasons}
    total = sum(v["frames"] for v in out.values())
    total_ok = sum(v["frames_ok"] for v in out.values())
    lo, hi = C.wilson(total_ok, total)
    return {"points": out, "overall": {"frames": total, "frames_ok": total_ok, "rate": total_ok / max(total, 1),
                                       "ci95": [lo, hi],
                                       "lamps_wrong_id": sum(v["lamps_wrong_id"] for v in out.values())}}


def _figure(path: Path, summary: dict) -> None:
    plt = C.plt()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for ax, sweep, xlabel in zip(axes, ("height", "pitch", "roll"),
                                 ("camera-to-ceiling distance (m), level", "pitch (deg) at 1.75 m",
                                  "roll (deg) at 1.75 m")):
        pts = sorted((k[1], v) for k, v in summary["points"].items() if k[0] == sweep)
        x = np.array([p[0] for p in pts])
        y = np.array([100 * p[1]["frame_rate"] for p in pts])
        lo = np.array([100 * p[1]["frame_ci95"][0] for p in pts])
        hi = np.array([100 * p[1]["frame_ci95"][1] for p in pts])
        # clip: at 100 % the Wilson upper bound is 1 - 1e-16, a "negative" error bar
        ax.errorbar(x, y, yerr=[np.clip(y - lo, 0, None), np.clip(hi - y, 0, None)], fmt="o-", capsize=3,
                    label="both lamps right (95 % Wilson)")
        ax.plot(x, [100 * p[1]["lamp_rate"] for p in pts], "s--", ms=4, label="per lamp")
        ax.axhline(95, color="r", lw=0.8, label="paper: ≥ 95 %")
        ax.axhline(99.5, color="g", lw=0.8, label="target 99.5 %")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("decoding accuracy (%)")
        ax.set_ylim(min(90, np.nanmin(lo) - 2) if len(lo) else 90, 100.5)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower left")
    C.save_figure(fig, path)


def _sample(path: Path, rec: dict) -> None:
    plt = C.plt()
    gray = cv2.imdecode(np.frombuffer(rec["jpeg"], np.uint8), cv2.IMREAD_GRAYSCALE)
    u0, v0, u1, v1 = rec["crop_px"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [4, 3]})
    axes[0].add_patch(plt.Rectangle((0, 0), 4032, 3024, fc="0.1"))
    axes[0].imshow(gray, cmap="gray", vmin=0, vmax=255, extent=(u0, u1, v1, v0))
    axes[0].set_xlim(0, 4032)
    axes[0].set_ylim(3024, 0)
    axes[0].set_title("rendered window inside the 4032x3024 sensor", fontsize=9)
    h = min(400, gray.shape[0])
    axes[1].imshow(gray[:h, : min(600, gray.shape[1])], cmap="gray", vmin=0, vmax=255, interpolation="nearest")
    axes[1].set_title("top-left of the window, full resolution", fontsize=9)
    C.save_figure(fig, path, dpi=100)


def run(out: Path, *, quick: bool = False, workers: int = 2, seed: int = 0) -> dict:
    out = C.output_dir(out)
    scene = C.paper_scene(seed)
    realism = scene.realism
    jobs = make_jobs(scene, seed, quick)
    t0 = time.monotonic()
    records = C.run_tasks(NAME, decode_frame, [(scene, j) for j in jobs], workers)
    # Full frames at 1.75 m, level, through the whole pipeline: do the crops flatter the decoder?
    n_check = 1 if quick else CHECK_FULL_FRAMES
    rng = np.random.default_rng([seed, 44])
    check_jobs = []
    for k in range(n_check):
        pos = (CENTRE_XY[0], CENTRE_XY[1], CEILING_Z - TILT_HEIGHT_M)
        check_jobs.append(C.FrameJob(100000 + k, pos, 0.0, 0.0, float(rng.uniform(-math.pi, math.pi)),
                                     C.draw_focal(rng, realism), C.frame_seed(seed, 100000 + k),
                                     C.draw_level(rng, realism), {"sweep": "full-frame check"}))
    check = C.run_jobs(NAME + " full-frame check", replace(scene, variants=(C.OURS,)), check_jobs, workers)
    elapsed = time.monotonic() - t0
    _sample(out / "sample.png", records[0])
    summary = summarise(records)
    _figure(out / "decode_accuracy.png", summary)
    check_lamps = [d for r in check for d in r["decode"]]
    check_ok = sum(d["decoded_id"] == d["true_id"] for d in check_lamps)
    check_frames_ok = sum(len(r["decode"]) == 2 and all(d["decoded_id"] == d["true_id"] for d in r["decode"])
                          for r in check)
    crop_level = summary["points"].get(("height", TILT_HEIGHT_M)) or summary["points"].get(("pitch", 0.0))
    rows = []
    for (sweep, value), v in sorted(summary["points"].items()):
        rows.append([sweep, f"{value:g}", f"{v['frames_ok']}/{v['frames']}", C.fmt(100 * v["frame_rate"], 1),
                     f"{100 * v['frame_ci95'][0]:.1f}-{100 * v['frame_ci95'][1]:.1f}", C.fmt(100 * v["lamp_rate"], 2),
                     v["lamps_wrong_id"], ", ".join(f"{k} {n}" for k, n in sorted(v["failures"].items())) or "-"])
    o = summary["overall"]
    params = {"heights": f"{[float(h) for h in HEIGHTS_M] if not quick else [1.0, 2.5]} m camera-to-ceiling, level",
              "tilts": f"pitch, roll {[int(a) for a in ANGLES_DEG] if not quick else [-40, 40]} deg at {TILT_HEIGHT_M} m",
              "frames per point": 2 if quick else IMAGES_PER_POINT,
              "azimuth": "uniform random", "rendering": f"sensor window around the lamps, margin {CROP_MARGIN_PX} px "
                                                        "(see the module docstring), no clutter",
              "full-frame check": f"{n_check} whole 12 MP frames through locate at {TILT_HEIGHT_M} m"}
    text = C.report_header("ID decoding accuracy (Fig. 10)", NAME, seed, quick, params, scene,
                           len(records) + len(check), elapsed)
    text = text.replace("One rendered frame as the solvers get it, and a full-resolution crop of a lamp.",
                        "One rendered window (where it lies on the sensor) and its corner at full resolution.")
    text += "\n".join([
        "## Results", "",
        f"Overall: **{o['frames_ok']}/{o['frames']} frames with both IDs right = {100 * o['rate']:.2f} %** "
        f"(95 % Wilson {100 * o['ci95'][0]:.2f}-{100 * o['ci95'][1]:.2f} %), "
        f"{o['lamps_wrong_id']} lamps decoded to a wrong ID. Paper: ≥ 95 % per point; target ≥ 99.5 %.", "",
        "![decoding accuracy](decode_accuracy.png)", "",
        C.md_table(["sweep", "value", "frames ok", "frame %", "95 % CI", "lamp %", "wrong IDs", "failures (reason count)"],
                   rows), "",
        "### Crops against full frames", "",
        f"{check_frames_ok}/{len(check)} full frames at {TILT_HEIGHT_M} m had both IDs right through the whole "
        f"pipeline ({check_ok}/{len(check_lamps)} lamps); the crops at the same distance: "
        + (f"{crop_level['frames_ok']}/{crop_level['frames']}." if crop_level else "n/a in this run."), ""])
    (out / "report.md").write_text(text)
    js = {"experiment": NAME, "seed": seed, "quick": quick, "frames": len(records), "elapsed_s": elapsed,
          "overall": o, "points": {f"{k[0]}={k[1]:g}": v for k, v in summary["points"].items()},
          "full_frame_check": {"frames": len(check), "frames_ok": check_frames_ok, "lamps": len(check_lamps),
                               "lamps_ok": check_ok}}
    C.write_json(out / "summary.json", js)
    C.write_json(out / "records.json", [{k: v for k, v in r.items() if k != "jpeg"} for r in records],
                 indent=None)
    return js
