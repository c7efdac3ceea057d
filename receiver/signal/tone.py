"""A steady tone in a line profile: the stripe period of a lamp blinking a square wave.

A lamp that blinks at a fixed frequency F (another system's 2-5 kHz beacon, an unprovisioned
lamp's 10 kHz idle pattern, an Arduino LED) stripes a rolling-shutter image with a period of
1 / (F row_time) readout lines, whatever the exposure (which only blurs the stripes) and the
duty cycle.  Given F, the period is a row-time measurement; without it, a tone is what tells
a blinking lamp that is not sending frames.

    from receiver.signal.tone import tone_period
    est = tone_period(profile)          # profile: mean brightness per readout line (any units)
    if est.ok:
        row_time_s = 1 / (tone_hz * est.period_lines)

The estimate is the mean spacing of the crossings of the profile through its running mean
over one period (a moving average of exactly one period removes the lamp's shape and keeps
the whole tone; next to an end, the period next to the end), rising and falling ones on grids
of one spacing, fitted by least squares over every period in view: sub-line accurate with a
few periods, unbiased by exposure, duty cycle and a slowly varying envelope.  Three periods
in view are enough: every crossing up to both ends counts.

Our own lamps' frames hold runs of one rhythm (equal Manchester bits are chips 1 0 1 0 ..,
alternating bits 1 0 0 1 1 0 0 1 ..): a few periods of one, alone on a small lamp, can pass
for a tone here, though such a piece repeats itself one period on less well (correlation
0.6-0.95) than a square-wave lamp (0.99+; real photos' bands from 0.6).  Where a blob may be
one of ours, receiver.locate and calibrate-rows ask for more (MIN_TONE_CORR).

``stripe_contrast`` says how striped a profile is; ``still_share`` how much of it holds no
edge for a while (a steady light whose own shape makes a few edges: a window's mullions).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MIN_CYCLES = 3.0        # whole periods the profile must hold
MIN_PERIOD_LINES = 3.0  # a shorter period is below what the crossings can resolve
MIN_CORR = 0.6          # the tone correlates with itself one period later
MAX_HALF_CORR = -0.2    # ... and against itself half a period later
MAX_JITTER = 0.08       # RMS deviation of the crossings from the fitted grid, in periods
# Where a blob may be one of ours (receiver.locate, calibrate-rows), a tone must repeat itself
# one period on at least this well (corr: a square-wave lamp 0.99+): a run of one rhythm inside
# our frames (equal or alternating Manchester bits), alone on a small lamp of ours, passes for a
# few periods of a tone but repeats less well (0.6-0.95).
MIN_TONE_CORR = 0.9
EDGE_DEPTH = 0.25       # a stripe edge: a change by this share of the profile's 10-90 % spread


@dataclass(frozen=True)
class ToneEstimate:
    """``period_lines``: stripe period in readout lines (nan when there is no tone, with
    ``reason``); ``cycles``: periods in view (the profile's lines over the period); ``corr`` /
    ``half_corr``: the high-passed profile's correlation with itself one and a half period later;
    ``jitter``: RMS crossing deviation from the fitted grid, in periods."""

    period_lines: float
    cycles: float = float("nan")
    corr: float = float("nan")
    half_corr: float = float("nan")
    jitter: float = float("nan")
    reason: str | None = None

    @property
    def ok(self) -> bool:
        return self.reason is None and math.isfinite(self.period_lines)


def _coarse_period(y: np.ndarray, min_cycles: float) -> float:
    """The strongest period of the profile between ``min_cycles`` periods in view and
    MIN_PERIOD_LINES (a linear trend removed and a Hann window: the lamp's shape keeps to
    the lowest frequencies; a square wave's fundamental is its strongest line)."""
    n = len(y)
    t = np.arange(n)
    detrended = y - np.polyval(np.polyfit(t, y, 1), t)
    spec = np.abs(np.fft.rfft(detrended * np.hanning(n))) ** 2
    k_lo = max(int(math.ceil(min_cycles)), 1)
    k_hi = min(len(spec) - 2, int(n / MIN_PERIOD_LINES))
    if k_hi <= k_lo:
        return float("nan")
    k = k_lo + int(np.argmax(spec[k_lo:k_hi + 1]))
    # Parabolic interpolation of the log spectrum around the peak bin.
    a, b, c = spec[k - 1:k + 2]
    if min(a, b, c) > 0 and b >= max(a, c):
        a, b, c = np.log([a, b, c])
        k = k + 0.5 * (a - c) / (a - 2 * b + c) if a - 2 * b + c < 0 else k
    return n / k


def _high_pass(y: np.ndarray, period: float) -> np.ndarray:
    """y minus its moving average over one period (the last tap weighs the fraction): the
    average of a periodic signal over its period is its mean, so the tone stays whole."""
    n_full = int(period)
    kernel = np.r_[np.ones(n_full), period - n_full] / period
    pad = len(kernel)
    yp = np.pad(y, pad, mode="reflect")
    return y - np.convolve(yp, kernel, mode="same")[pad:-pad]


def _minus_period_mean(y: np.ndarray, period: float) -> np.ndarray:
    """y minus its mean over one period around each line (the last tap weighs the fraction),
    within half a period of an end over the period next to that end: the mean of a periodic
    signal over any whole period is its mean, so the tone stays whole up to both ends and
    every crossing in view counts."""
    n_full = int(period)
    kernel = np.r_[np.ones(n_full), period - n_full] / period
    if len(kernel) > len(y):
        return y - np.mean(y)
    inside = np.convolve(y, kernel, mode="valid")
    lead = (len(kernel) - 1) // 2
    mean = np.r_[np.full(lead, inside[0]), inside, np.full(len(y) - lead - len(inside), inside[-1])]
    return y - mean


def _corr(h: np.ndarray, lag: float) -> float:
    n = len(h)
    i = np.arange(0, int(n - 1 - lag))
    if len(i) < 3:
        return float("nan")
    b = np.interp(i + lag, np.arange(n), h)
    a = h[i]
    den = math.sqrt(float(a @ a) * float(b @ b))
    return float(a @ b) / den if den > 0 else float("nan")


def rising_crossings(h: np.ndarray) -> np.ndarray:
    """Sub-line positions where h goes from below 0 to at or above 0 (linear interpolation)."""
    k = np.flatnonzero((h[:-1] < 0) & (h[1:] >= 0))
    return k + (-h[k]) / (h[k + 1] - h[k])


def _on_grid(x: np.ndarray, period: float) -> tuple[np.ndarray, np.ndarray]:
    """The crossings that sit on a grid of ``period`` (phase by their circular mean, within a
    quarter period; one per cycle, the nearest), and their cycle numbers from 0.  Noise can
    add a crossing on a falling edge or at a plateau; it is off the grid and left out."""
    if len(x) == 0:
        return x, x
    phase = np.angle(np.mean(np.exp(2j * np.pi * x / period))) / (2 * np.pi)
    u = x / period - phase
    cycle = np.round(u)
    off = np.abs(u - cycle)
    best = {}
    for i in np.flatnonzero(off < 0.25):
        c = cycle[i]
        if c not in best or off[i] < off[best[c]]:
            best[c] = i
    idx = np.array(sorted(best.values()), dtype=int)
    return x[idx], cycle[idx] - (cycle[idx[0]] if len(idx) else 0)


def tone_period(profile, *, min_cycles: float = MIN_CYCLES) -> ToneEstimate:
    """Stripe period (readout lines) of a steady square-wave tone in ``profile``, the mean
    brightness per readout line over the lamp (any linear or gamma-encoded units), or the
    reason it holds none."""
    y = np.asarray(profile, dtype=float)
    y = y[np.isfinite(y)]
    n = len(y)
    if n < min_cycles * MIN_PERIOD_LINES + 2:
        return ToneEstimate(float("nan"), reason=f"profile of {n} lines is too short for a tone")
    if np.ptp(y) <= 0:
        return ToneEstimate(float("nan"), reason="no stripes (flat profile)")
    period = _coarse_period(y, min_cycles)
    if not math.isfinite(period) or period > n / min_cycles:
        return ToneEstimate(float("nan"), reason=f"fewer than {min_cycles:g} stripe periods")
    for _ in range(3):          # crossings -> period -> high-pass with that period -> ...
        h = _minus_period_mean(y, period)
        # Rising and falling crossings: each kind on its own grid (the duty cycle sets the
        # offset between them), one spacing for both.
        rise, r_cycle = _on_grid(rising_crossings(h), period)
        fall, f_cycle = _on_grid(rising_crossings(-h), period)
        if len(rise) < 2 or len(fall) < 2:
            return ToneEstimate(float("nan"), reason="no regular stripes")
        x, cycle = np.r_[rise, fall], np.r_[r_cycle, f_cycle]
        kind = np.r_[np.zeros(len(rise)), np.ones(len(fall))]
        design = np.column_stack([cycle, 1 - kind, kind])
        coef = np.linalg.lstsq(design, x, rcond=None)[0]
        if not coef[0] > 0:
            return ToneEstimate(float("nan"), reason="no regular stripes")
        converged = abs(coef[0] / period - 1) < 1e-6
        period = float(coef[0])
        if converged:
            break
    jitter = float(np.sqrt(np.mean((x - design @ coef) ** 2))) / period
    cycles = n / period
    corr, half = _corr(h, period), _corr(h, 0.5 * period)
    est = dict(period_lines=period, cycles=cycles, corr=corr, half_corr=half, jitter=jitter)
    if cycles < min_cycles:
        return ToneEstimate(**{**est, "period_lines": float("nan")},
                            reason=f"stripes over {cycles:.1f} period(s) only, {min_cycles:g} needed")
    # One rising and one falling crossing per period in view (one of each may fall off an end).
    if len(x) < 0.8 * 2 * math.floor(cycles):
        return ToneEstimate(**{**est, "period_lines": float("nan")},
                            reason=f"no regular stripes ({len(x)} crossings over {cycles:.1f} periods)")
    if not (corr >= MIN_CORR and half <= MAX_HALF_CORR and jitter <= MAX_JITTER):
        return ToneEstimate(**{**est, "period_lines": float("nan")},
                            reason=f"not a steady tone (correlation {corr:.2f} one period on, {half:.2f} "
                                   f"half a period on, crossings off the grid by {jitter:.2f} period RMS)")
    return ToneEstimate(**est)


def stripe_contrast(profile, window_lines: float) -> float:
    """How strongly a lamp's light is striped: the RMS of its profile (brightness above the
    background per readout line) about a moving average over ``window_lines``, over the
    profile's mean.  Stripes a few lines wide stay whole (a blinking lamp: ~0.5); a steady
    light's shading, even a bright centre, is slow and averages out (noise only: a few 0.01)."""
    y = np.asarray(profile, dtype=float)
    y = y[np.isfinite(y)]
    mean = float(np.mean(y)) if y.size else 0.0
    if y.size < 3 or not mean > 0:
        return float("nan")
    return float(np.std(_high_pass(y, min(float(window_lines), y.size / 2)))) / mean


def still_share(profile, window_lines: float) -> float:
    """The share of a profile's lines (brightness per readout line) with no stripe edge within
    the ``window_lines`` around them (near an end: the ``window_lines`` next to it): the
    profile's range there is below EDGE_DEPTH of its 10-90 % spread.  A light that changes
    within every ``window_lines`` is still nowhere (0); a steady light whose own shape makes a
    few edges far apart (a window's panes and mullions, the border of a lit region) is still
    over most of its lines.  nan for an empty profile."""
    y = np.asarray(profile, dtype=float)
    y = y[np.isfinite(y)]
    if y.size == 0:
        return float("nan")
    spread = float(np.quantile(y, 0.9) - np.quantile(y, 0.1))
    if not spread > 0:
        return 1.0
    # The stretch around each line, or the one next to an end: never shorter near the ends.
    size = min(max(int(round(window_lines)), 1), y.size)
    windows = np.lib.stride_tricks.sliding_window_view(y, size)
    ranges = windows.max(axis=1) - windows.min(axis=1)
    start = np.clip(np.arange(y.size) - size // 2, 0, y.size - size)
    return float(np.mean(ranges[start] < EDGE_DEPTH * spread))
