"""Lamp ID from a rolling-shutter row profile (one value per sensor row across a lamp's image).

Model.  Row ``i`` (counted along the readout axis) integrates the light over
[t0 + i*row_time, t0 + i*row_time + exposure].  In chip units (one chip = ``protocol.CHIP_S``)
row ``i`` starts at ``u_i = psi + (i - i_ref) / chip_rows`` and lasts ``e = exposure / CHIP_S``
chips; the lamp repeats its 30-chip frame forever, so chip ``k`` holds on [k, k+1) modulo 30.
The row profile is then

    y = gain * H(chip_rows, psi) s + offset + noise,        H_ik = |[u_i, u_i+e] n chip k| / e

with ``s`` the 30 cyclic chip values (0/1).  ``H`` is the boxcar-sampling matrix: each row
sums to 1, so ``offset`` is the same as adding a constant to every chip.

Search.  For a grid of chip lengths in rows (from the row-time prior) and sub-chip phases,
solve the linear least-squares problem y ~ H x for the 30 free chip levels x (linear
equalisation; a chip rotation is just a rotation of x, so only sub-chip phases need a grid),
slice x (the 15 highest levels are "on": every valid frame holds exactly 15 on chips), refit
y ~ gain * H s + offset with the sliced chips and keep the hypothesis with the lowest
residual whose chips are a valid frame (``protocol.decode_cyclic``).  A coarse grid runs on a
sub-window of about 45 chips; the best candidates are refined on the full window and the
winner by a continuous fit of (chip_rows, psi).

Rejection.  The window must hold one frame.  The final fit lets the stripe amplitude and the
background vary slowly along the rows (polynomials of degree ``envelope_order``), and its
residual is measured relative to that amplitude.  A decode is accepted only when this
residual is no larger than the noise allows: its variance at most ``noise_factor`` times the
residual variance of the best 30-parameter fit (an estimate of the noise that does not assume
the chips are binary; a random chip pattern fits best where it really is), with a floor of
``model_floor`` for model mismatch (quantisation, clock drift), and its RMS at most
``max_residual`` in absolute terms.  A random pattern can only be decoded where the binary fit
of a *valid* frame is as good as the best fit of anything, so it rarely passes.

The profile must be linear in light: undo a JPEG/sRGB tone curve before decoding, and leave
out saturated rows (weight 0).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import protocol

__all__ = ["DecodeResult", "decode_rows", "REASONS"]

REASONS = ("too_few_rows", "window_shorter_than_frame", "no_stripes", "no_valid_frame",
           "residual_too_high")

N = protocol.FRAME_CHIPS
N_ON = N // 2                     # on chips per valid frame (DC balance)
MIN_ROWS = 2 * N                  # fewer than 2 rows per chip cannot resolve 30 chips
COVER_GUARD_CHIPS = 0.5           # the rows must see every chip with some margin
STAGE1_CHIPS = 36.0               # coarse search window (chips at the longest chip length)
STAGE1_DRIFT_CHIPS = 0.25        # tolerated misalignment at the sub-window ends, coarse grid
STAGE1_PHASES = 3                 # sub-chip phases per chip in the coarse grid
N_VALID_CANDIDATES = 3           # best valid coarse fits refined
N_BEST_CANDIDATES = 2            # best coarse fits overall refined (and re-sliced)
CLOCK_TOLERANCE = 0.005           # lamp oscillator +-0.5 %
SEARCH_MARGIN = 0.02              # extra relative margin on the chip-length search range
MIN_SNR = 2.0                     # fitted stripe power / residual power below this: no stripes


@dataclass(frozen=True)
class DecodeResult:
    """Outcome of ``decode_rows``.

    lamp_id      decoded ID (0..255) or None.
    reason       None when decoded, else one of ``REASONS``.
    chip_rows    estimated chip length in rows (nan when no fit was made); the row time is
                 ``protocol.CHIP_S / chip_rows``.
    row_time_s   that row-time estimate (s), assuming the lamp's clock is exact.
    phase_chips  frame position (chips after the start of the first sync chip, 0..30) at which
                 row 0 of the profile starts exposing; ``phase_chips * CHIP_S`` in seconds.
    residual     RMS residual of the binary fit relative to the fitted stripe amplitude
                 (gain), per row of mean weight.
    noise_ratio  residual variance of the binary fit / that of the best 30-parameter fit
                 (about 1 for a clean decode).
    gain, offset fitted y = gain * H s + offset, in the profile's units (means over the rows
                 when they vary along the rows).
    chips        the 30 sliced chips of the best hypothesis, in frame order (from the sync)
                 when decoded, else in model order; None when no fit was made.
    n_hypotheses number of (chip length, phase) hypotheses evaluated.
    """

    lamp_id: int | None
    reason: str | None
    chip_rows: float = float("nan")
    row_time_s: float = float("nan")
    phase_chips: float = float("nan")
    residual: float = float("nan")
    noise_ratio: float = float("nan")
    gain: float = float("nan")
    offset: float = float("nan")
    chips: np.ndarray | None = None
    n_hypotheses: int = 0

    @property
    def ok(self) -> bool:
        return self.lamp_id is not None


def _valid_table():
    """Sorted 30-bit words (bit k = chip k) of every rotation of every valid frame."""
    words, info = [], []
    weights = 1 << np.arange(N, dtype=np.int64)
    for lamp_id in range(protocol.N_IDS):
        frame = protocol.frame_chips(lamp_id).astype(np.int64)
        for r in range(N):
            # decode_cyclic convention: chips[r] is the first sync chip.
            words.append(int(np.roll(frame, r) @ weights))
            info.append((lamp_id, r))
    order = np.argsort(words)
    return np.asarray(words, dtype=np.int64)[order], np.asarray(info)[order]


_VALID_WORDS, _VALID_INFO = _valid_table()
_BITS = 1 << np.arange(N, dtype=np.int64)


def _lookup(words: np.ndarray):
    """(valid, lamp_id, rotation) for each 30-bit chip word."""
    pos = np.clip(np.searchsorted(_VALID_WORDS, words), 0, len(_VALID_WORDS) - 1)
    valid = _VALID_WORDS[pos] == words
    return valid, _VALID_INFO[pos, 0], _VALID_INFO[pos, 1]


def _sampling(rows, c, psi, i_ref, e):
    """Sparse boxcar-sampling matrices for hypotheses (c, psi): chip indices and weights.

    Returns (K, V), each of shape (n_hyp, n_rows, J): row i of hypothesis h overlaps chip
    K[h, i, m] (mod 30) for a fraction V[h, i, m] of its exposure.
    """
    u = psi[:, None] + (rows[None, :] - i_ref) / c[:, None]
    j0 = np.floor(u)
    J = int(np.ceil(e)) + 1
    K = np.empty(u.shape + (J,), dtype=np.int64)
    V = np.empty(u.shape + (J,))
    for m in range(J):
        j = j0 + m
        V[..., m] = np.clip(np.minimum(u + e, j + 1) - np.maximum(u, j), 0.0, None) / e
        K[..., m] = np.mod(j, N).astype(np.int64)
    return K, V


def _evaluate(y, w, rows, c, psi, i_ref, e):
    """Free 30-chip fit, slicing and binary refit for every hypothesis (vectorised).

    Returns a dict of per-hypothesis arrays: r_free, r_bin, gain, offset, s (n_hyp, 30),
    valid, lamp_id, rotation.
    """
    n_hyp, n_rows = len(c), len(rows)
    K, V = _sampling(rows, c, psi, i_ref, e)
    J = K.shape[-1]
    hh = np.arange(n_hyp)[:, None, None]
    # Normal equations A x = b.  Each row touches J consecutive chips, so A is cyclic
    # banded: accumulate its diagonals A[k, k+d], d < J, and mirror them.
    wv = w[None, :, None] * V
    A = np.zeros((n_hyp, N, N))
    k = np.arange(N)
    for d in range(J):
        diag = np.bincount((hh[..., :J - d] * N + K[..., :J - d]).ravel(),
                           weights=(wv[..., :J - d] * V[..., d:]).ravel(),
                           minlength=n_hyp * N).reshape(n_hyp, N)
        A[:, k, (k + d) % N] += diag
        if d:
            A[:, (k + d) % N, k] += diag
    b = np.bincount((hh * N + K).ravel(), weights=(wv * y[None, :, None]).ravel(),
                    minlength=n_hyp * N).reshape(n_hyp, N)
    # A tiny ridge keeps chips that no row sees (shouldn't happen) from blowing up.
    ridge = 1e-9 * np.trace(A, axis1=1, axis2=2)[:, None, None] / N
    x = np.linalg.solve(A + ridge * np.eye(N), b[..., None])[..., 0]
    flatK = K.reshape(n_hyp, -1)
    fit = (np.take_along_axis(x, flatK, axis=1).reshape(n_hyp, n_rows, J) * V).sum(-1)
    r_free = ((y[None, :] - fit) ** 2 * w[None, :]).sum(1)
    # Slice: the 15 highest free levels are the on chips.
    s = np.zeros((n_hyp, N), dtype=np.int64)
    top = np.argpartition(-x, N_ON - 1, axis=1)[:, :N_ON]
    np.put_along_axis(s, top, 1, axis=1)
    z = (np.take_along_axis(s, flatK, axis=1).reshape(n_hyp, n_rows, J) * V).sum(-1)
    gain, offset, r_bin = _linfit(y, w, z)
    valid, lamp_id, rot = _lookup(s @ _BITS)
    valid &= gain > 0
    return dict(r_free=r_free, r_bin=r_bin, gain=gain, offset=offset, s=s, valid=valid,
                lamp_id=lamp_id, rotation=rot)


def _linfit(y, w, z):
    """Weighted y ~ gain * z + offset along the last axis; (gain, offset, residual sum)."""
    sw = w.sum()
    ym = (w * y).sum() / sw
    zm = (w * z).sum(-1) / sw
    dz = z - zm[..., None]
    szz = (w * dz * dz).sum(-1)
    szy = (w * dz * (y - ym)).sum(-1)
    syy = (w * (y - ym) ** 2).sum()
    gain = np.where(szz > 0, szy / np.where(szz > 0, szz, 1.0), 0.0)
    gain = np.maximum(gain, 0.0)          # the lamp is brighter when on
    offset = ym - gain * zm
    r_bin = np.maximum(syy - gain * szy, 0.0)
    return gain, offset, r_bin


def _binary_profile(s, rows, c, psi, i_ref, e):
    """Noiseless boxcar samples of the cyclic chips ``s`` for one hypothesis."""
    cs = np.concatenate(([0.0], np.cumsum(s, dtype=float)))

    def integral(u):
        q, r = np.divmod(u, N)
        k = np.minimum(r.astype(int), N - 1)
        return q * cs[N] + cs[k] + (r - k) * s[k]

    u = psi + (rows - i_ref) / c
    return (integral(u + e) - integral(u)) / e


def _chip_at(s, u):
    """Value of the cyclic chips ``s`` at chip positions ``u``."""
    return s[np.mod(np.floor(u), N).astype(int)]


def _envelope_basis(rows, order):
    """Legendre-like polynomial basis (n_rows, order+1) over the rows, scaled to [-1, 1]."""
    t = rows - 0.5 * (rows[0] + rows[-1])
    t = t / max(np.abs(t).max(), 1.0)
    return np.stack([t ** k for k in range(order + 1)], axis=1)


def _refine(y, w, rows, s, c, psi, i_ref, e, order=0, iterations=8):
    """Gauss-Newton least-squares refinement of (chip_rows, psi) with the chips ``s`` fixed.

    Model: y = gain(i) * z_i + offset(i), with gain and offset polynomials of degree
    ``order`` in the row index (a lamp's image is rarely uniformly bright: diffuser and
    vignetting make the stripe amplitude and the background vary slowly along the rows).
    z(u) is piecewise linear in the row start u with slope (s(u+e) - s(u)) / e, so each step
    is one linear fit of [gain coefficients, offset coefficients, dc, dpsi].
    Returns (c, psi, gain per row, offset per row, residual sum).
    """
    s = np.asarray(s, dtype=float)
    di = rows - i_ref
    P = _envelope_basis(rows, order)
    sw = np.sqrt(w)
    n_p = P.shape[1]

    def fit(c, psi):
        z = _binary_profile(s, rows, c, psi, i_ref, e)
        if order == 0:
            g, b, r = _linfit(y, w, z)
            return z, np.full_like(z, g), np.full_like(z, b), float(g), float(r)
        X = np.concatenate([z[:, None] * P, P], axis=1) * sw[:, None]
        coef, *_ = np.linalg.lstsq(X, y * sw, rcond=None)
        gi = P @ coef[:n_p]
        r = float(np.sum((y * sw - X @ coef) ** 2))
        return z, gi, P @ coef[n_p:], float(np.average(gi, weights=w)), r

    z, gi, bi, g, r = fit(c, psi)
    for _ in range(iterations):
        if g <= 0:
            break
        u = psi + di / c
        dz = gi * (_chip_at(s, u + e) - _chip_at(s, u)) / e
        X = np.concatenate([z[:, None] * P, P, (-dz * di / c ** 2)[:, None], dz[:, None]], axis=1)
        coef = np.linalg.lstsq(X * sw[:, None], y * sw, rcond=None)[0]
        dc, dpsi = coef[-2], coef[-1]
        # Keep steps inside the region where the linearisation holds (about a tenth of a
        # chip of drift anywhere in the window).
        lim = 0.1 / max(np.abs(di).max() / c ** 2, 1e-12)
        dc, dpsi = np.clip(dc, -lim, lim), np.clip(dpsi, -0.1, 0.1)
        for _half in range(4):
            z2, gi2, bi2, g2, r2 = fit(c + dc, psi + dpsi)
            if r2 < r:
                break
            dc, dpsi = dc / 2, dpsi / 2
        else:
            break
        c, psi, z, gi, bi, g, r_old, r = c + dc, psi + dpsi, z2, gi2, bi2, g2, r, r2
        if r_old - r < 1e-9 * r_old:
            break
    return c, psi, gi, bi, r


def _geomgrid(lo, hi, rel_step):
    n = max(1, int(np.ceil(np.log(hi / lo) / np.log1p(rel_step))))
    return lo * (hi / lo) ** (np.arange(n + 1) / n)


def decode_rows(profile, row_time_s: float, exposure_s: float, *,
                row_time_tolerance: float = 0.2, weights=None, noise_factor: float = 3.0,
                model_floor: float = 0.03, max_residual: float = 0.25,
                envelope_order: int = 2) -> DecodeResult:
    """Decode a lamp ID from a row profile.

    Parameters
    ----------
    profile : (n_rows,) array
        Mean pixel value of each sensor row across the lamp's image, in readout order, in any
        linear unit (e.g. DN).  Rows with zero weight are ignored (and may be NaN).
    row_time_s : float
        Prior row (line) time in s; the true one may differ by ``row_time_tolerance``
        (relative).  The search also allows the lamp's clock to be off by 0.5 %.
    exposure_s : float
        Exposure time in s (each row integrates this long).
    weights : (n_rows,) array, optional
        Non-negative relative weights, proportional to the inverse noise variance of each row:
        the number of lamp columns averaged in that row.  Default: all 1.
    noise_factor, model_floor, max_residual : float
        Acceptance thresholds (see the module docstring).
    envelope_order : int
        Degree of the polynomials (in the row index) that model the stripe amplitude and the
        background in the final fit: 0 = constant gain and offset; the default 2 absorbs a
        lamp image that is brighter in the middle, vignetting and ambient gradients.

    Returns
    -------
    DecodeResult
    """
    y = np.asarray(profile, dtype=float)
    if y.ndim != 1:
        raise ValueError(f"profile must be 1-D, got shape {y.shape}")
    if not (np.isfinite(row_time_s) and row_time_s > 0):
        raise ValueError(f"row_time_s must be a positive time in s, got {row_time_s}")
    if not (np.isfinite(exposure_s) and exposure_s > 0):
        raise ValueError(f"exposure_s must be a positive time in s, got {exposure_s}")
    if not 0 <= row_time_tolerance < 1:
        raise ValueError(f"row_time_tolerance must be in [0, 1), got {row_time_tolerance}")
    if not (isinstance(envelope_order, (int, np.integer)) and 0 <= envelope_order <= 4):
        raise ValueError(f"envelope_order must be an integer 0..4, got {envelope_order!r}")
    w = np.ones_like(y) if weights is None else np.asarray(weights, dtype=float)
    if w.shape != y.shape:
        raise ValueError(f"weights shape {w.shape} does not match profile shape {y.shape}")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError("weights must be finite and >= 0")
    used = w > 0
    if not np.all(np.isfinite(y[used])):
        raise ValueError("profile has non-finite values in rows with non-zero weight")
    rows = np.flatnonzero(used)
    if len(rows) < MIN_ROWS:
        return DecodeResult(None, "too_few_rows")
    y, w = y[rows], w[rows] / w[rows].mean()   # mean weight 1: residuals are per typical row

    e = exposure_s / protocol.CHIP_S
    c_min = protocol.CHIP_S * (1 - CLOCK_TOLERANCE - SEARCH_MARGIN) / (
        row_time_s * (1 + row_time_tolerance))
    c_max = protocol.CHIP_S * (1 + CLOCK_TOLERANCE + SEARCH_MARGIN) / (
        row_time_s * (1 - row_time_tolerance))
    span = rows[-1] - rows[0]
    # Row starts span `span` rows; the last row adds one exposure.  Every chip must be seen.
    c_cover = span / (N + COVER_GUARD_CHIPS - e)
    if c_cover < c_min:
        return DecodeResult(None, "window_shorter_than_frame")
    c_max = min(c_max, c_cover)
    if np.ptp(y) <= 1e-12 * max(1.0, np.abs(y).max()):
        return DecodeResult(None, "no_stripes")

    # Stage 1: coarse grid on the heaviest sub-window of about STAGE1_CHIPS chips.
    sub_len = int(np.ceil((STAGE1_CHIPS - e) * c_max))
    if span <= sub_len:
        sel = np.arange(len(rows))
    else:
        csum = np.concatenate(([0.0], np.cumsum(w)))
        ends = np.searchsorted(rows, rows + sub_len, side="right")
        k0 = int(np.argmax(csum[ends] - csum[:len(rows)]))
        sel = np.arange(k0, ends[k0])
    # Rows closer than 2.5 per chip add little to a coarse fit: thin them for speed.
    sel = sel[::max(1, int(c_min // 2.5))]
    r1 = rows[sel]
    i_ref = 0.5 * (r1[0] + r1[-1])
    w1_chips = (r1[-1] - r1[0]) / c_min
    c_grid = _geomgrid(c_min, c_max, 2 * STAGE1_DRIFT_CHIPS / w1_chips)
    phases = np.arange(STAGE1_PHASES) / STAGE1_PHASES
    cc, pp = (a.ravel() for a in np.meshgrid(c_grid, phases, indexing="ij"))
    st1 = _evaluate(y[sel], w[sel], r1, cc, pp, i_ref, e)
    n_hyp = len(cc)
    dof1 = max(len(sel) - N - 1, 1)
    noise_var = float(st1["r_free"].min()) / dof1      # in the profile's units
    noise_rel = np.inf                                 # relative to the stripe amplitude

    # Candidates: the best valid binary fits of stage 1 (the decode must be one of these
    # or come from re-slicing near the best fits), the best binary fits overall and the
    # best free fit (the noise reference: whatever the lamp sends, it fits best there).
    order = np.argsort(st1["r_bin"])
    valid_order = order[st1["valid"][order]]
    picks, seen = [], set()
    for h in (list(valid_order[:N_VALID_CANDIDATES]) + list(order[:N_BEST_CANDIDATES])
              + [int(np.argmin(st1["r_free"]))]):
        key = (int(st1["lamp_id"][h]), int(st1["rotation"][h])) if st1["valid"][h] else int(h)
        if key not in seen:
            seen.add(key)
            picks.append(int(h))

    # Stage 2: continuous refinement, first on the sub-window (where the coarse grid is
    # accurate enough to converge), then on the full window; re-slice once at the result.
    # Residuals from here on are relative to the fitted stripe amplitude: the profile is
    # normalised by each candidate's gain and offset envelopes.
    dof_bin = len(rows) - 2 * (envelope_order + 1)
    dof_free = max(len(rows) - N - 1, 1)
    final = []
    for h in picks:
        s = st1["s"][h]
        c, psi = cc[h], pp[h]
        for _ in range(2):
            c, psi, *_ = _refine(y[sel], w[sel], r1, s, c, psi, i_ref, e)
            c, psi, gi, bi, r = _refine(y, w, rows, s, c, psi, i_ref, e, envelope_order)
            g_mean = float(np.average(gi, weights=w))
            if not (g_mean > 0 and gi.min() > 0.2 * g_mean):
                break                     # no sensible stripe amplitude: not a lamp here
            m = float(np.average(gi * gi, weights=w))
            ev = _evaluate((y - bi) / gi, w * gi * gi / m, rows, np.array([c]), np.array([psi]),
                           i_ref, e)
            n_hyp += 1
            noise_rel = min(noise_rel, float(ev["r_free"][0]) / dof_free)
            final.append((r / m, c, psi, g_mean, float(np.average(bi, weights=w)), s))
            if np.array_equal(ev["s"][0], s) or ev["r_bin"][0] >= r / m:
                break
            s = ev["s"][0]        # the finer alignment sliced differently: refit with it
    if not final:
        return DecodeResult(None, "no_stripes", n_hypotheses=n_hyp)

    r, c_f, psi_f, gain, offset, s = min(final, key=lambda f: f[0])
    # Fitted stripe power against residual power: pure noise or a flat lamp has none.
    z_best = _binary_profile(s, rows, c_f, psi_f, i_ref, e)
    stripe_var = np.average((z_best - np.average(z_best, weights=w)) ** 2, weights=w)
    if not stripe_var > MIN_SNR * r / dof_bin:
        return DecodeResult(None, "no_stripes", n_hypotheses=n_hyp)
    valid_final = [f for f in final if protocol.decode_cyclic(f[5]) is not None]
    if not valid_final:
        return DecodeResult(None, "no_valid_frame", **_fields(r, c_f, psi_f, gain, offset, s,
                                                                i_ref, noise_rel, dof_bin, n_hyp))
    r, c_f, psi_f, gain, offset, s = min(valid_final, key=lambda f: f[0])
    lamp_id, rot = protocol.decode_cyclic(s)
    # The raw free fits (stage 1, no envelope) are a reference too, in this candidate's units.
    noise_rel = min(noise_rel, noise_var / gain ** 2)
    fields = _fields(r, c_f, psi_f, gain, offset, s, i_ref, noise_rel, dof_bin, n_hyp, rot)
    var_rel = r / dof_bin
    allowed = noise_factor * max(noise_rel, model_floor ** 2)
    if fields["residual"] > max_residual or var_rel > allowed:
        return DecodeResult(None, "residual_too_high", **fields)
    return DecodeResult(int(lamp_id), None, **fields)


def _fields(r, c, psi, gain, offset, s, i_ref, noise_rel, dof, n_hyp, rot=0):
    """DecodeResult fields of a final hypothesis (``r``: residual sum relative to the gain);
    ``rot`` puts the chips in frame order."""
    var = r / dof
    return dict(chip_rows=float(c), row_time_s=protocol.CHIP_S / c,
                phase_chips=float(np.mod(psi - i_ref / c - rot, N)),
                residual=float(np.sqrt(var)),
                noise_ratio=float(var / noise_rel) if noise_rel > 0 else float("inf"),
                gain=float(gain), offset=float(offset),
                chips=np.roll(np.asarray(s), -rot).astype(np.uint8), n_hypotheses=n_hyp)
