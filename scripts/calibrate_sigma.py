"""Are the default solver's sigmas honest on simulated JPEGs?  Error / sigma per component.

    .venv/bin/python scripts/calibrate_sigma.py [--frames 36] [--seed 1] [--cache /tmp/vlp_calib]

Geometry (the paper's): lamps at (0, 0, 2.5) and (0.6, 0, 2.5) m, Ø175 mm; the camera 2 m below
the ceiling anywhere in a 3 m x 3 m square around the lamps, pitch/roll uniform in +-45 deg,
random azimuth, f uniform in 2800..3300 px and unknown to the solver; 4032 x 3024 px, row time
11 us, exposure 83 us, JPEG quality 90.  Poses are drawn with a fixed seed and kept only if both
lamps are whole in the frame, so the set is the same on every run.  Rendered JPEGs are cached
(``--cache``) because rendering dominates the run time; the outline fit and the solver run anew.

The lamps are measured with ``measure.measure_lamps`` and matched to the truth by image centre
(the ID decoder is not what is being calibrated).  Printed: median and 95th percentile of the
position (m), angle (deg) and focal (px) errors, and per component (x, y, z, pitch, roll,
azimuth, f) the median |error| / sigma (0.67 for a Gaussian) and the RMS error / sigma (1).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from receiver.geometry.attitude import rotation_from_euler  # noqa: E402
from receiver.camera.profile import default_profile  # noqa: E402
from receiver.image.measure import measure_lamps  # noqa: E402
from receiver.pose import CameraModel, LampObservation, solve_pose  # noqa: E402
from receiver.simulate import SimLamp, lamp_geometry, render  # noqa: E402

LAMPS = [SimLamp(17, (0.0, 0.0, 2.5)), SimLamp(42, (0.6, 0.0, 2.5))]
NAMES = ("x", "y", "z", "pitch", "roll", "azimuth", "f")


def draw_poses(n: int, seed: int, profile) -> list[dict]:
    """``n`` camera poses with both lamps whole in the frame (margin 20 px), fixed by ``seed``."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        f = rng.uniform(2800.0, 3300.0)
        pos = np.array([rng.uniform(-1.2, 1.8), rng.uniform(-1.5, 1.5), 0.5])
        pitch, roll = np.radians(rng.uniform(-45.0, 45.0, 2))
        azimuth = rng.uniform(-np.pi, np.pi)
        R = rotation_from_euler(pitch, roll, azimuth)
        K = profile.K(f)
        ok = True
        for lamp in LAMPS:
            g = lamp_geometry(lamp, K, pos, R)
            if g is None:
                ok = False
                break
            c, a = g["centre"], max(g["axes"])
            if not (a + 20 < c[0] < profile.width - a - 20 and a + 20 < c[1] < profile.height - a - 20):
                ok = False
                break
        if ok:
            out.append({"f": f, "position_m": pos, "pitch": pitch, "roll": roll, "azimuth": azimuth,
                        "seed": int(rng.integers(0, 2 ** 31 - 1))})
    return out


def frame(pose: dict, profile, cache: Path | None, quality: int = 90) -> np.ndarray:
    """The uint8 gray frame (JPEG-encoded and decoded) for one pose; cached as JPEG if ``cache``."""
    path = None if cache is None else cache / f"f{pose['seed']}.jpg"
    if path is not None and path.exists():
        return cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    img, _ = render(LAMPS, profile, pose["f"], pose["position_m"], pitch=pose["pitch"],
                    roll=pose["roll"], azimuth=pose["azimuth"], seed=pose["seed"])
    _, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if path is not None:
        path.write_bytes(buf.tobytes())
    return cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)


def solve_frame(gray, pose: dict, profile):
    """The default solver on one frame; returns (PoseResult, lamps) or (None, reason)."""
    K = profile.K(pose["f"])
    R = rotation_from_euler(pose["pitch"], pose["roll"], pose["azimuth"])
    meas = [m for m in measure_lamps(gray, profile) if m.fit is not None]
    obs = []
    for lamp in LAMPS:
        c = lamp_geometry(lamp, K, pose["position_m"], R)["centre"]
        if not meas:
            return None, "no fit"
        m = min(meas, key=lambda m: np.linalg.norm(m.fit.centre_px - c))
        if np.linalg.norm(m.fit.centre_px - c) > 5:
            return None, "lamp not found"
        obs.append(LampObservation(lamp.lamp_id, m.fit.conic, np.array(lamp.centre_m), lamp.radius_m,
                                   m.fit.edge_points_px))
    model = CameraModel.from_profile(profile)
    return solve_pose(obs, model, solver="default"), obs


def errors(result, pose: dict) -> tuple[np.ndarray, np.ndarray]:
    """(error, sigma) per component NAMES: m, rad, px."""
    truth_e = np.array([pose["pitch"], pose["roll"], pose["azimuth"]])
    de = np.angle(np.exp(1j * (np.asarray(result.euler) - truth_e)))
    err = np.r_[np.asarray(result.position_m) - pose["position_m"], de, result.focal_px - pose["f"]]
    sig = np.r_[result.position_sigma_m, result.euler_sigma_rad, result.focal_sigma_px]
    return err, sig


def run(n: int, seed: int, cache: Path | None, verbose: bool = False) -> dict:
    """Errors and sigmas over the fixed set; returns a dict of (n_ok, 7) arrays and statuses."""
    profile = default_profile()
    poses = draw_poses(n, seed, profile)
    errs, sigs, statuses = [], [], []
    for k, pose in enumerate(poses):
        gray = frame(pose, profile, cache)
        result, _ = solve_frame(gray, pose, profile)
        status = "measure_failed" if result is None else result.status
        statuses.append(status)
        if result is None or status != "ok":
            if verbose:
                print(f"{k:3d} {status}")
            continue
        e, s = errors(result, pose)
        errs.append(e)
        sigs.append(s)
        if verbose:
            print(f"{k:3d} tilt {np.degrees(np.hypot(pose['pitch'], pose['roll'])):5.1f} deg  "
                  + " ".join(f"{nm} {ei / si:+5.1f}" for nm, ei, si in zip(NAMES, e, s))
                  + f"  dz {1e3 * e[2]:+6.1f} mm  df {e[6]:+6.1f} px (sigma {s[6]:5.1f})")
    return {"err": np.array(errs), "sig": np.array(sigs), "statuses": statuses}


def summary(res: dict) -> str:
    err, sig = res["err"], res["sig"]
    lines = [f"frames ok: {len(err)} / {len(res['statuses'])}"
             f"  (others: {sorted(set(s for s in res['statuses'] if s != 'ok'))})"]
    pos = np.linalg.norm(err[:, :3], axis=1)
    ang = np.degrees(np.abs(err[:, 3:6]))
    lines.append(f"position error (m):  median {np.median(pos):.4f}  p95 {np.percentile(pos, 95):.4f}")
    lines.append(f"|z| error (m):       median {np.median(np.abs(err[:, 2])):.4f}"
                 f"  p95 {np.percentile(np.abs(err[:, 2]), 95):.4f}")
    lines.append(f"angle error (deg):   median {np.median(ang):.3f}  p95 {np.percentile(ang, 95):.3f}")
    lines.append(f"focal error (px):    median {np.median(np.abs(err[:, 6])):.1f}"
                 f"  p95 {np.percentile(np.abs(err[:, 6]), 95):.1f}"
                 f"  mean {np.mean(err[:, 6]):+.1f}  low in {int(np.sum(err[:, 6] < 0))}")
    z = err / sig
    lines.append("component       " + " ".join(f"{n:>8s}" for n in NAMES))
    lines.append("median|e|/sigma " + " ".join(f"{v:8.2f}" for v in np.median(np.abs(z), axis=0)))
    lines.append("RMS e/sigma     " + " ".join(f"{v:8.2f}" for v in np.sqrt(np.mean(z ** 2, axis=0))))
    lines.append("mean e/sigma    " + " ".join(f"{v:8.2f}" for v in np.mean(z, axis=0)))
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=36)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--cache", default="/tmp/vlp_calib", help="JPEG cache directory ('' for none)")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args()
    cache = Path(args.cache) if args.cache else None
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
    print(summary(run(args.frames, args.seed, cache, args.verbose)))


if __name__ == "__main__":
    main()
