"""Which way a frame's stripes run, and the tone they carry: the readout axis and stripe
period of a whole frame, from bands of pixels (image) and the tone estimator (signal.tone).

    from receiver.readout import frame_tone
    tone = frame_tone(gray)                  # uint8/float (H, W), stored raster
    tone.axis                                # "rows", "columns" or None (no steady stripes)
    tone.period_lines                        # median over the striped bands, readout lines

A rolling shutter stripes a blinking light across its readout lines, so the line profile of a
lit band of pixels is periodic along the readout axis and flat across it.  The frame is cut
into ``n_bands`` bands across each axis (a band narrower than a lamp holds one lamp's stripes,
even when two lamps blink in anti-phase); each band's mean per line goes to
``signal.tone.tone_period``.  The axis is the one with striped bands; bands that disagree
with their median by more than ``agree`` are left out, and a frame whose striped bands mostly
disagree has no tone.

Per lamp instead of per band (``lamps_readout_axis``: what ``camera init --from-image``,
``locate``'s ``readout_axis_mismatch`` and a profile's ``readout_axis: auto`` go by): the
frame's lamp blobs, looked for along both axes, each vote with ``stripe_axis``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .image.detect import Blob, detect_blobs, lamp_blobs
from .signal import protocol
from .signal.tone import ToneEstimate, stripe_contrast, tone_period

AXES = ("rows", "columns")
STRIPE_RATIO = 3.0      # one axis's stripe contrast over the other's that names the readout axis
N_BANDS = 16
LIT_FRACTION = 0.2      # of the way from a band's darkest line to its brightest
AGREE = 0.01            # striped bands within 1 % of their median period agree (a tone's
                        # bands agree to ~0.1 %; a band cut by a lamp's rim or text drifts)


@dataclass(frozen=True)
class Band:
    """One band of the frame: lines ``lo``..``hi`` (exclusive) across the readout axis."""
    axis: str
    lo: int
    hi: int
    tone: ToneEstimate


@dataclass
class FrameTone:
    """``axis``: readout axis the stripes say ("rows": intensity varies down the rows), or
    None; ``period_lines``: median stripe period of the agreeing bands (nan if none);
    ``bands``: the agreeing striped bands; ``striped``: count of striped bands per axis;
    ``reason``: why there is no tone."""
    axis: str | None
    period_lines: float
    bands: list = field(default_factory=list)
    striped: dict = field(default_factory=dict)
    reason: str | None = None


def band_profiles(gray: np.ndarray, axis: str, n_bands: int = N_BANDS):
    """(lo, hi, profile) per band: the mean brightness of each readout line over a band of
    ``1/n_bands`` of the lines across it, from its first to its last lit line.  ``axis``
    "rows": readout lines are image rows (v), bands are column ranges; "columns": the transpose."""
    g = np.asarray(gray, dtype=np.float32)
    if axis == "columns":
        g = g.T
    elif axis != "rows":
        raise ValueError(f"axis must be 'rows' or 'columns', got {axis!r}")
    n_cross = g.shape[1]
    edges = np.linspace(0, n_cross, n_bands + 1).round().astype(int)
    return [(int(lo), int(hi), lit_span(g[:, lo:hi].mean(axis=1)))
            for lo, hi in zip(edges[:-1], edges[1:]) if hi > lo]


def lit_span(profile: np.ndarray, fraction: float = LIT_FRACTION) -> np.ndarray:
    """The profile from its first to its last line brighter than ``fraction`` of the way from
    its darkest to its brightest line: a lamp's lines with the OFF stripes between them, not
    the background around it."""
    lo, hi = float(np.min(profile)), float(np.max(profile))
    lit = np.flatnonzero(profile > lo + fraction * (hi - lo))
    return profile[lit[0]:lit[-1] + 1] if lit.size else profile[:0]


def frame_tone(gray: np.ndarray, n_bands: int = N_BANDS, agree: float = AGREE) -> FrameTone:
    """The readout axis and stripe period of a frame (see the module docstring)."""
    found = {axis: [Band(axis, lo, hi, tone_period(p)) for lo, hi, p in band_profiles(gray, axis, n_bands)]
             for axis in AXES}
    striped = {axis: [b for b in bands if b.tone.ok] for axis, bands in found.items()}
    counts = {axis: len(b) for axis, b in striped.items()}
    if counts["rows"] == counts["columns"]:
        why = ("no band holds steady stripes" if counts["rows"] == 0 else
               f"as many striped bands along rows as along columns ({counts['rows']})")
        return FrameTone(None, float("nan"), striped=counts, reason=why)
    axis = max(AXES, key=counts.get)
    periods = np.array([b.tone.period_lines for b in striped[axis]])
    med = float(np.median(periods))
    agreeing = [b for b in striped[axis] if abs(b.tone.period_lines / med - 1) <= agree]
    if len(agreeing) < 0.5 * len(periods):
        return FrameTone(None, float("nan"), striped=counts,
                         reason=f"the striped bands disagree (periods {periods.min():.2f}.."
                                f"{periods.max():.2f} lines)")
    period = float(np.median([b.tone.period_lines for b in agreeing]))
    return FrameTone(axis, period, agreeing, counts)


def tone_frequency_hz(period_lines: float, row_time_s: float) -> float:
    """The blink frequency a stripe period means at a row time."""
    return 1.0 / (period_lines * row_time_s) if period_lines > 0 and row_time_s > 0 else math.nan


def stripe_axis(gray: np.ndarray, bbox, row_time_s: float) -> tuple[str | None, float]:
    """Which way one lamp's stripes run: (axis, contrast ratio rows / columns), axis None when
    neither dominates by STRIPE_RATIO.  ``bbox``: (u0, v0, u1, v1) pixels, half-open.

    Along the readout axis the mean per line swings with the blinking; across it each line
    mean averages ON and OFF stripes, leaving only the lamp's shape (signal.tone.stripe_contrast
    over three chips' worth of lines keeps the first and drops the second)."""
    u0, v0, u1, v1 = (int(x) for x in bbox)
    crop = np.asarray(gray)[v0:v1, u0:u1].astype(np.float32)     # crop first: not the whole frame
    if crop.size == 0:
        return None, float("nan")
    window = 3 * protocol.CHIP_S / row_time_s
    rows = stripe_contrast(crop.mean(axis=1) - crop.min(), window)
    cols = stripe_contrast(crop.mean(axis=0) - crop.min(), window)
    ratio = rows / cols if cols > 0 else float("inf")
    if ratio >= STRIPE_RATIO:
        return "rows", ratio
    if ratio <= 1 / STRIPE_RATIO:
        return "columns", ratio
    return None, ratio


@dataclass
class AxisVote:
    """Which way a frame's lamps are striped.  ``axis``: "rows", "columns" or None (no
    striped lamp, or as many each way); ``counts``: striped blobs per axis; ``blobs``: the
    lamp blobs (partial ones included) detected along each axis searched (always the winning
    one); ``reason``: why no axis."""
    axis: str | None
    counts: dict
    blobs: dict
    reason: str | None = None


def lamps_readout_axis(gray: np.ndarray, row_time_s: float, blobs: dict | None = None) -> AxisVote:
    """The readout axis a frame's lamps say: lamp blobs found along either axis vote with
    :func:`stripe_axis`; the axis with more votes wins.  Both axes are searched because
    along the wrong one a lamp's OFF stripes are not bridged: its ON stripes come apart as
    thin bars that are no lamp shape.  Only when the blobs of the first axis searched all
    vote for that axis is the other not searched (a frame's lamps share one readout).
    ``blobs``: lamp blobs already detected along an axis ({axis: [Blob]}), voted first and
    not detected again; else rows first.  ``row_time_s`` only sets stripe_axis's window."""
    found: dict[str, list[Blob]] = dict(blobs or {})
    votes = []
    for k, axis in enumerate(sorted(AXES, key=lambda a: (a not in found, a != "rows"))):
        if axis not in found:
            found[axis] = lamp_blobs(detect_blobs(gray, readout_axis=axis), include_partial=True)
        own = [stripe_axis(gray, b.bbox, row_time_s)[0] for b in found[axis]]
        votes += own
        if k == 0 and own and all(v == axis for v in own):
            break
    counts = {axis: votes.count(axis) for axis in AXES}
    if counts["rows"] == counts["columns"]:
        why = ("no lamp blob is striped" if counts["rows"] == 0 else
               f"as many lamp blobs striped along rows as along columns ({counts['rows']})")
        return AxisVote(None, counts, found, why)
    return AxisVote(max(AXES, key=counts.get), counts, found)
