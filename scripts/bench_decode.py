#!/usr/bin/env python3
"""Decode-rate and false-decode benchmark of receiver.signal.decoder over the design envelope.

    .venv/bin/python scripts/bench_decode.py --trials 200 --false-trials 20000 --seed 1

Scenes are drawn from the design envelope in receiver/signal/decode_envelope.py (random lamp ID
and phase, 8-bit quantised).  Trials whose window is shorter than a frame are
counted separately (no decoder can succeed there).  False decodes: random chip patterns
(repeating 30-chip words, DC-balanced or not, and non-repeating chips), the idle square wave,
and flat light with noise, rendered through the same model.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from receiver.signal import decoder, protocol  # noqa: E402
from receiver.signal.decode_envelope import (ROW_TIMES_S, decode, draw_scene,  # noqa: E402
                                             holds_frame, render)

def decode_rates(rng, trials, **pin):
    print(f"decode rate, {trials} trials per row time, envelope pins: {pin or 'none'}")
    print("row time | trials in reach | decoded | wrong | rate | median rows | ms/decode | "
          "failures")
    for rt in ROW_TIMES_S:
        ok = wrong = reach = 0
        fails, rows, ms = Counter(), [], []
        for _ in range(trials):
            scene = draw_scene(rng, rt, **pin)
            lamp = int(rng.integers(protocol.N_IDS))
            y, cols, _ = render(rng, scene, lamp_id=lamp)
            t = time.perf_counter()
            res = decode(scene, y, cols)
            ms.append(1e3 * (time.perf_counter() - t))
            if not holds_frame(scene):
                wrong += res.lamp_id is not None and res.lamp_id != lamp
                continue
            reach += 1
            rows.append(scene["n_rows"])
            ok += res.lamp_id == lamp
            wrong += res.lamp_id is not None and res.lamp_id != lamp
            if res.lamp_id != lamp:
                fails[res.reason] += 1
        rate = ok / reach if reach else float("nan")
        print(f"{rt * 1e6:5.0f} us | {reach:4d}/{trials} | {ok:4d} | {wrong} | {rate:.3f} | "
              f"{np.median(rows) if rows else 0:.0f} | {np.mean(ms):.1f} | {dict(fails)}")


FALSE_KINDS = ("random_balanced_word", "random_word", "random_chips", "idle", "flat")


def edge_rates(rng, trials):
    """Decode rate near the end of reach: images just long enough to hold one frame."""
    print(f"decode rate near the limit, exposure 1/12000 s, {trials} trials per cell "
          "(rows above the minimum that holds a frame)")
    extra = (-4, 0, 2, 5, 10, 20)
    print("row time | min rows | " + " | ".join(f"{x:+d}" for x in extra))
    for rt in ROW_TIMES_S:
        n_min = int(np.ceil(1 + (protocol.FRAME_S * 1.005 + decoder.COVER_GUARD_CHIPS *
                                 protocol.CHIP_S - 1 / 12000) / rt))
        cells = []
        for x in extra:
            ok = wrong = 0
            for _ in range(trials):
                scene = draw_scene(rng, rt, exposure_s=1 / 12000)
                scene.update(n_rows=n_min + x, width_px=1.3 * (n_min + x))
                lamp = int(rng.integers(protocol.N_IDS))
                res = decode(scene, *render(rng, scene, lamp_id=lamp)[:2])
                ok += res.lamp_id == lamp
                wrong += res.lamp_id is not None and res.lamp_id != lamp
            cells.append(f"{ok / trials:.2f}" + (f" ({wrong} wrong)" if wrong else ""))
        print(f"{rt * 1e6:5.0f} us | {n_min} | " + " | ".join(cells))


def snr_rates(rng, trials):
    """Decode rate against noise: a lamp image 20 columns wide, weak stripes."""
    print(f"decode rate against noise, 2 m fronto-parallel (about 260 rows), 20 columns wide, "
          f"4 DN read noise, 40 DN ambient, 2 e-/DN, {trials} trials per cell")
    gains = (3, 5, 8, 12, 20)
    print("row time | " + " | ".join(f"gain {g} DN (SNR {snr:.0f})" for g, snr in
                                     ((g, g / (np.sqrt((40 + g / 2) / 2 + 16) / np.sqrt(20)))
                                      for g in gains)))
    for rt in ROW_TIMES_S:
        cells = []
        for g in gains:
            ok = wrong = 0
            for _ in range(trials):
                scene = draw_scene(rng, rt, height_m=2.0, tilt_deg=0.0, exposure_s=1 / 12000)
                scene.update(width_px=20.0, gain_dn=g, ambient_dn=40.0, read_noise_dn=4.0,
                             electrons_per_dn=2.0)
                lamp = int(rng.integers(protocol.N_IDS))
                res = decode(scene, *render(rng, scene, lamp_id=lamp)[:2])
                ok += res.lamp_id == lamp
                wrong += res.lamp_id is not None and res.lamp_id != lamp
            cells.append(f"{ok / trials:.2f}" + (f" ({wrong} wrong)" if wrong else ""))
        print(f"{rt * 1e6:5.0f} us | " + " | ".join(cells))


def false_rates(rng, trials, kinds=FALSE_KINDS):
    print(f"false decodes, {trials} trials per kind (row time drawn from the four)")
    for kind in kinds:
        bad, reasons = 0, Counter()
        t = time.perf_counter()
        for _ in range(trials):
            scene = draw_scene(rng, ROW_TIMES_S[rng.integers(4)])
            if kind == "random_balanced_word":
                chips = rng.permutation(np.repeat([0, 1], 15))
            elif kind == "random_word":
                chips = rng.integers(0, 2, 30)
            elif kind == "random_chips":
                chips = rng.integers(0, 2, 4000)
            elif kind == "idle":
                chips = np.array(protocol.IDLE_CHIPS)
            else:
                chips = None
            y, cols, _ = render(rng, scene, chips=chips, flat=kind == "flat")
            res = decode(scene, y, cols)
            # A random word that happens to be a valid frame is a correct decode, not a
            # false one: count only IDs the lamp did not send.
            sent = protocol.decode_cyclic(chips) if chips is not None and len(chips) == 30 else None
            if res.lamp_id is not None and (sent is None or sent[0] != res.lamp_id):
                bad += 1
            reasons[res.reason] += 1
        dt = time.perf_counter() - t
        print(f"{kind:22s}: {bad}/{trials} false ({bad / trials:.2e}; 95 % upper bound "
              f"{(3.0 if bad == 0 else bad + 2 * np.sqrt(bad)) / trials:.1e}) "
              f"{1e3 * dt / trials:.1f} ms each; {dict(reasons)}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--edge-trials", type=int, default=0)
    ap.add_argument("--snr-trials", type=int, default=0)
    ap.add_argument("--false-trials", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--height-m", type=float)
    ap.add_argument("--tilt-deg", type=float)
    ap.add_argument("--exposure-us", type=float)
    ap.add_argument("--kinds", default=",".join(FALSE_KINDS),
                    help="comma-separated false-decode kinds (default: all)")
    a = ap.parse_args(argv)
    rng = np.random.default_rng(a.seed)
    pin = {k: v for k, v in dict(height_m=a.height_m, tilt_deg=a.tilt_deg,
                                 exposure_s=None if a.exposure_us is None else a.exposure_us * 1e-6
                                 ).items() if v is not None}
    if a.trials:
        decode_rates(rng, a.trials, **pin)
    if a.edge_trials:
        edge_rates(rng, a.edge_trials)
    if a.snr_trials:
        snr_rates(rng, a.snr_trials)
    if a.false_trials:
        kinds = [k for k in a.kinds.split(",") if k]
        bad = set(kinds) - set(FALSE_KINDS)
        if bad:
            ap.error(f"unknown kinds {sorted(bad)}; choose from {', '.join(FALSE_KINDS)}")
        false_rates(rng, a.false_trials, kinds)


if __name__ == "__main__":
    main()
