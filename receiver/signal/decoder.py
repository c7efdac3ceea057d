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
winner by a continuous fit of (chip_rows, psi).  The grid first spans only a few percent
around a chip length the profile suggests (where it repeats itself one frame later, or the
row time another lamp of the same frame decoded with) and the prior's whole range only if
that finds no decode.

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

from dataclasses import dataclass, replace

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
NARROW_TOLERANCE = 2 * CLOCK_TOLERANCE   # narrow searches: an estimate off by two lamps' clocks
SEARCH_MARGIN = 0.02              # extra relative margin on the chip-length search range
MIN_SNR = 2.0                     # fitted stripe power / residual power below this: no stripes
MIN_PERIOD_CORR = 0.5             # frame-lag correlation a chip-length estimate needs
PERIOD_PEAK_FRACTION = 0.9        # ... and shorter lags must stay below this share of it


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
    pos = np.minimum(np.searchsorted(_VALID_WORDS, words), len(_VALID_WORDS) - 1)
    valid = _VALID_WORDS[pos] == words
    return valid, _VALID_INFO[pos, 0], _VALID_INFO[pos, 1]


def _cyclic_id(s):
    """(ID, rotation) as ``protocol.decode_cyclic`` gives for the 30 chips ``s``, or None;
    from the table of valid words, without trying the 30 rotations."""
    valid, lamp_id, rot = _lookup(np.asarray([np.asarray(s, dtype=np.int64) @ _BITS]))
    return (int(lamp_id[0]), int(rot[0])) if valid[0] else None


def _sampling(rows, c, psi, i_ref, e):
    """Sparse boxcar-sampling matrices for hypotheses (c, psi): first chip and weights.

    Returns (K0, V): row i of hypothesis h starts exposing in chip K0[h, i] (0..29) and
    overlaps chip K0[h, i] + m (mod 30) for a fraction V[m, h, i] of its exposure,
    m = 0..J-1; K0 is (n_hyp, n_rows), V is (J, n_hyp, n_rows).
    """
    u = psi[:, None] + (rows[None, :] - i_ref) / c[:, None]
    j0 = np.floor(u)
    f = u - j0                                     # start within its chip, [0, 1)
    J = int(np.ceil(e)) + 1
    V = np.empty((J,) + u.shape)
    np.minimum(1.0 - f, e, out=V[0])
    for m in range(1, J):
        np.clip(f + (e - m), 0.0, 1.0, out=V[m])
    V /= e
    return np.mod(j0, N).astype(np.int64), V


def _normal_equations(K0, V, w, y):
    """(A, b) of the weighted free fit y ~ H x for every hypothesis of ``_sampling``:
    A = H^T W H (n_hyp, 30, 30) and b = H^T W y (n_hyp, 30).

    Each row touches J consecutive chips, so A is cyclic banded: its diagonals A[k, k+d],
    d < J, are sums over the pairs (m, m + d) of chips a row touches.  The sums are binned by
    chip K0 + m without the wrap-around (one index array per m, not per term), into whole
    frames of 30 bins per hypothesis, which are then folded onto chips 0..29.
    """
    J, n_hyp = V.shape[:2]
    n_frames = (N + J - 2) // N + 1                # chips K0 + m <= 29 + J - 1
    idx = (K0 + (n_frames * N) * np.arange(n_hyp)[:, None]).ravel()
    chip_idx = [idx + m for m in range(J)]
    size = n_frames * N * n_hyp

    def binned(terms):
        """sum over (m, weights) of the weights binned by chip K0 + m (mod 30), (n_hyp, N)."""
        out = sum(np.bincount(chip_idx[m], weights=wt.ravel(), minlength=size) for m, wt in terms)
        return out.reshape(n_hyp, n_frames, N).sum(axis=1)

    wv = V * w
    A = np.zeros((n_hyp, N, N))
    k = np.arange(N)
    for d in range(J):
        diag = binned((m, wv[m] * V[m + d]) for m in range(J - d))
        A[:, k, (k + d) % N] += diag
        if d:
            A[:, (k + d) % N, k] += diag
    return A, binned((m, wv[m] * y) for m in range(J))


def _evaluate(y, w, rows, c, psi, i_ref, e):
    """Free 30-chip fit, slicing and binary refit for every hypothesis (vectorised).

    Returns a dict of per-hypothesis arrays: r_free, r_bin, gain, offset, s (n_hyp, 30),
    valid, lamp_id, rotation.

    Everything after the normal equations works on them alone, not on the rows: the
    residual of a fit x is y'Wy - 2 x.b + x'Ax, and the binary refit's sums are
    H^T W 1 (= A 1, since each row of H sums to 1), b and A evaluated at the sliced chips.
    y is centred first (a constant is a shift of all chip levels), which keeps those
    differences of large sums accurate.
    """
    sw = w.sum()
    ym = (w * y).sum() / sw
    yc = y - ym
    syy = (w * yc * yc).sum()
    A, b = _normal_equations(*_sampling(rows, c, psi, i_ref, e), w, yc)
    # A tiny ridge keeps chips that no row sees (shouldn't happen) from blowing up.
    k = np.arange(N)
    A_ridge = A.copy()
    A_ridge[:, k, k] += 1e-9 * np.trace(A, axis1=1, axis2=2)[:, None] / N
    x = np.linalg.solve(A_ridge, b[..., None])[..., 0]
    r_free = np.maximum(syy - 2 * (x * b).sum(1) + ((A @ x[..., None])[..., 0] * x).sum(1), 0.0)
    # Slice: the 15 highest free levels are the on chips.
    s = np.zeros(x.shape)
    top = np.argpartition(-x, N_ON - 1, axis=1)[:, :N_ON]
    s[np.arange(len(s))[:, None], top] = 1.0
    # Binary refit y ~ gain * H s + offset (as _linfit, from the sums).
    As = (A @ s[..., None])[..., 0]
    zm = As.sum(1) / sw                    # sum_k (A 1)_k s_k, A symmetric
    szz = (As * s).sum(1) - sw * zm * zm
    szy = (b * s).sum(1)
    gain = np.maximum(np.where(szz > 0, szy / np.where(szz > 0, szz, 1.0), 0.0), 0.0)
    offset = ym - gain * zm
    r_bin = np.maximum(syy - gain * szy, 0.0)
    s = s.astype(np.int64)
    valid, lamp_id, rot = _lookup(s @ _BITS)
    valid &= gain > 0
    return dict(r_free=r_free, r_bin=r_bin, gain=gain, offset=offset, s=s, valid=valid,
                lamp_id=lamp_id, rotation=rot)


def _wmean(a, w, sw):
    """np.average(a, weights=w) with ``sw`` = w.sum() at hand: the same sums, a tenth of the
    time (np.average validates its arguments on every call)."""
    return (a * w).sum() / sw


def _y_sums(y, w):
    """(sum of w, weighted mean of y, y minus that mean, weighted sum of squares of the
    latter): the parts of ``_linfit`` that do not depend on z."""
    sw = w.sum()
    ym = (w * y).sum() / sw
    yc = y - ym
    return sw, ym, yc, (w * yc ** 2).sum()


def _linfit(y, w, z, y_sums=None):
    """Weighted y ~ gain * z + offset along the last axis; (gain, offset, residual sum).
    ``y_sums``: ``_y_sums(y, w)`` when fitting the same y to many z."""
    sw, ym, yc, syy = _y_sums(y, w) if y_sums is None else y_sums
    zm = (w * z).sum(-1) / sw
    dz = z - zm[..., None]
    szz = (w * dz * dz).sum(-1)
    szy = (w * dz * yc).sum(-1)
    gain = np.where(szz > 0, szy / np.where(szz > 0, szz, 1.0), 0.0)
    gain = np.maximum(gain, 0.0)          # the lamp is brighter when on
    offset = ym - gain * zm
    r_bin = np.maximum(syy - gain * szy, 0.0)
    return gain, offset, r_bin


def _chip_integrals(s):
    """Running sums of the cyclic chips ``s``: cs[k] = s[0] + ... + s[k-1], k = 0..30."""
    return np.concatenate(([0.0], np.cumsum(s, dtype=float)))


def _binary_profile(s, rows, c, psi, i_ref, e, cs=None):
    """Noiseless boxcar samples of the cyclic chips ``s`` for one hypothesis; ``cs``: their
    ``_chip_integrals`` when already at hand."""
    cs = _chip_integrals(s) if cs is None else cs

    def integral(u):
        q, r = np.divmod(u, N)
        k = np.minimum(r.astype(int), N - 1)
        return q * cs[N] + cs[k] + (r - k) * s[k]

    u = psi + (rows - i_ref) / c
    # both ends of every row's exposure in one pass (the array ops cost more than their data)
    ends = integral(np.concatenate([u + e, u]))
    return (ends[:len(u)] - ends[len(u):]) / e


def _chip_at(s, u):
    """Value of the cyclic chips ``s`` at chip positions ``u``."""
    return s[np.mod(np.floor(u), N).astype(int)]


def _lstsq(X, t):
    """Coefficients of the least-squares fit X coef ~ t for a tall, narrow X: the normal
    equations of X with its columns scaled to unit norm, which keeps them well conditioned
    here (half the time of np.linalg.lstsq on these 200 x 8 systems, same result to ~1e-14);
    lstsq where they are singular."""
    norm = np.sqrt(np.einsum("ij,ij->j", X, X))
    norm = np.where(norm > 0, norm, 1.0)
    Xs = X / norm
    try:
        return np.linalg.solve(Xs.T @ Xs, Xs.T @ t) / norm
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(X, t, rcond=None)[0]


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
    cs = _chip_integrals(s)
    di = rows - i_ref
    di_max = np.abs(di).max()
    P = _envelope_basis(rows, order)
    sw = np.sqrt(w)
    ysw = y * sw
    n_p = P.shape[1]
    # What every fit of this y shares, computed once (the same arithmetic as inside the fits)
    y_sums = _y_sums(y, w)
    w_sum = y_sums[0]

    def fit(c, psi):
        z = _binary_profile(s, rows, c, psi, i_ref, e, cs)
        if order == 0:
            g, b, r = _linfit(y, w, z, y_sums)
            return z, np.full_like(z, g), np.full_like(z, b), float(g), float(r)
        X = np.concatenate([z[:, None] * P, P], axis=1) * sw[:, None]
        coef = _lstsq(X, ysw)
        gi = P @ coef[:n_p]
        r = float(np.sum((ysw - X @ coef) ** 2))
        return z, gi, P @ coef[n_p:], float(_wmean(gi, w, w_sum)), r

    z, gi, bi, g, r = fit(c, psi)
    for _ in range(iterations):
        if g <= 0:
            break
        u = psi + di / c
        at = _chip_at(s, np.concatenate([u + e, u]))
        dz = gi * (at[:len(u)] - at[len(u):]) / e
        X = np.concatenate([z[:, None] * P, P, (-dz * di / c ** 2)[:, None], dz[:, None]], axis=1)
        coef = _lstsq(X * sw[:, None], ysw)
        dc, dpsi = coef[-2], coef[-1]
        # Keep steps inside the region where the linearisation holds (about a tenth of a
        # chip of drift anywhere in the window).  min/max: np.clip on scalars, without its
        # overhead.
        lim = 0.1 / max(di_max / c ** 2, 1e-12)
        dc, dpsi = min(max(dc, -lim), lim), min(max(dpsi, -0.1), 0.1)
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


def _frame_period_chip_rows(y, rows, c_min, c_max, min_overlap_chips=4.0):
    """Chip length (rows, c_min..c_max) at which the profile repeats itself one frame
    (30 chips) later, or None: rows not contiguous, too little more than a frame to tell,
    no clear repeat, or a repeat at a shorter lag as well (the idle pattern's 1 0 1 0).

    The score of a lag is the correlation of the profile with itself that many rows later
    (over their overlap, so that the slow envelope matters little).  The best lag in the
    range must score MIN_PERIOD_CORR, and no lag below the range (past the first zero
    crossing) PERIOD_PEAK_FRACTION of it: a frame matches itself shifted by 10 or 15 chips
    by at most ~0.6 (receiver/cli/camera.py).  The peak is interpolated to a fraction of a
    row.  On the design envelope it is within 0.1 % of the true chip length when the lamp
    image holds 1.2 frames or more.
    """
    n = len(y)
    if rows[-1] - rows[0] != n - 1:
        return None
    lags = np.arange(1, min(int(np.ceil(N * c_max)) + 1, n - 1))
    frame = (lags >= N * c_min) & (n - lags >= min_overlap_chips * c_max)
    if np.count_nonzero(frame) < 3:
        return None
    cs = np.concatenate(([0.0], np.cumsum(y)))
    cs2 = np.concatenate(([0.0], np.cumsum(y * y)))
    m = n - lags                                        # overlap: y[:m] against y[lag:]
    sa, sb = cs[m], cs[n] - cs[lags]
    var_a = cs2[m] - sa * sa / m
    var_b = cs2[n] - cs2[lags] - sb * sb / m
    cross = np.correlate(y, y, "full")[n - 1 + lags]    # sum_i y[i] y[i + lag]
    # An overlap with no variance (a clipped lamp's flat profile) matches nothing: 0, not 0 / 0.
    varied = (var_a > 1e-12 * cs2[n]) & (var_b > 1e-12 * cs2[n])
    corr = np.zeros(len(lags))
    corr[varied] = (cross - sa * sb / m)[varied] / np.sqrt(var_a[varied] * var_b[varied])
    k = int(np.flatnonzero(frame)[np.argmax(corr[frame])])
    decorrelated = np.flatnonzero(corr < 0)
    inside = 0 < k < len(lags) - 1 and frame[k - 1]     # a peak, not the range's end
    if not inside or corr[k] < MIN_PERIOD_CORR or not decorrelated.size:
        return None
    shorter = corr[decorrelated[0]:np.flatnonzero(frame)[0]]
    if shorter.size and shorter.max() >= PERIOD_PEAK_FRACTION * corr[k]:
        return None
    curvature = corr[k - 1] - 2 * corr[k] + corr[k + 1]
    shift = 0.5 * (corr[k - 1] - corr[k + 1]) / curvature if curvature < 0 else 0.0
    return (lags[k] + shift) / N


def _geomgrid(lo, hi, rel_step):
    n = max(1, int(np.ceil(np.log(hi / lo) / np.log1p(rel_step))))
    return lo * (hi / lo) ** (np.arange(n + 1) / n)


def decode_rows(profile, row_time_s: float, exposure_s: float, *,
                row_time_tolerance: float = 0.2, weights=None, noise_factor: float = 3.0,
                model_floor: float = 0.03, max_residual: float = 0.25,
                envelope_order: int = 2, frame_row_time_s: float | None = None) -> DecodeResult:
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
    frame_row_time_s : float, optional
        The row time another lamp of the same frame decoded with (its ``row_time_s``).  Only
        the lamps' clocks set the two apart, so it is searched first, within
        ``NARROW_TOLERANCE`` (about a sixth of the hypotheses of the default +-20 % prior);
        the prior's whole range is searched only if that finds no decode.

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
    if frame_row_time_s is not None and not (np.isfinite(frame_row_time_s) and frame_row_time_s > 0):
        raise ValueError(f"frame_row_time_s must be a positive time in s, got {frame_row_time_s}")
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

    # Narrow searches first, each a sixth of the prior's hypotheses or less: around the row time
    # another lamp of the frame measured, and around the chip length at which the profile
    # repeats itself.  They stay inside the prior's range and accept only what the full search
    # would (a valid frame fitted as well as the noise allows); when they find nothing, the
    # whole range is searched, so no decode is lost.
    estimates = [] if frame_row_time_s is None else [protocol.CHIP_S / frame_row_time_s]
    estimates += [c for c in [_frame_period_chip_rows(y, rows, c_min, c_max)] if c is not None]
    accept = dict(noise_factor=noise_factor, model_floor=model_floor, max_residual=max_residual,
                  envelope_order=envelope_order)
    n_hyp = 0
    for c0 in estimates:
        lo = max(c_min, c0 * (1 - CLOCK_TOLERANCE - SEARCH_MARGIN) / (1 + NARROW_TOLERANCE))
        hi = min(c_max, c0 * (1 + CLOCK_TOLERANCE + SEARCH_MARGIN) / (1 - NARROW_TOLERANCE))
        if lo < hi:
            near = _search(y, w, rows, e, lo, hi, **accept)
            if near.ok:
                return replace(near, n_hypotheses=near.n_hypotheses + n_hyp)
            n_hyp += near.n_hypotheses
    full = _search(y, w, rows, e, c_min, c_max, **accept)
    return replace(full, n_hypotheses=full.n_hypotheses + n_hyp)


def _search(y, w, rows, e, c_min, c_max, *, noise_factor, model_floor, max_residual,
            envelope_order) -> DecodeResult:
    """The search (module docstring) over chip lengths c_min..c_max rows, for decode_rows's
    checked profile: values ``y`` and weights ``w`` (mean 1) of ``rows``; ``e``: exposure
    in chips."""
    span = rows[-1] - rows[0]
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
    w_sum = w.sum()
    dof_bin = len(rows) - 2 * (envelope_order + 1)
    dof_free = max(len(rows) - N - 1, 1)
    final = []
    for h in picks:
        s = st1["s"][h]
        c, psi = cc[h], pp[h]
        for _ in range(2):
            c, psi, *_ = _refine(y[sel], w[sel], r1, s, c, psi, i_ref, e)
            c, psi, gi, bi, r = _refine(y, w, rows, s, c, psi, i_ref, e, envelope_order)
            g_mean = float(_wmean(gi, w, w_sum))
            if not (g_mean > 0 and gi.min() > 0.2 * g_mean):
                break                     # no sensible stripe amplitude: not a lamp here
            m = float(_wmean(gi * gi, w, w_sum))
            ev = _evaluate((y - bi) / gi, w * gi * gi / m, rows, np.array([c]), np.array([psi]),
                           i_ref, e)
            n_hyp += 1
            noise_rel = min(noise_rel, float(ev["r_free"][0]) / dof_free)
            final.append((r / m, c, psi, g_mean, float(_wmean(bi, w, w_sum)), s))
            if np.array_equal(ev["s"][0], s) or ev["r_bin"][0] >= r / m:
                break
            s = ev["s"][0]        # the finer alignment sliced differently: refit with it
    if not final:
        return DecodeResult(None, "no_stripes", n_hypotheses=n_hyp)

    r, c_f, psi_f, gain, offset, s = min(final, key=lambda f: f[0])
    # Fitted stripe power against residual power: pure noise or a flat lamp has none.
    z_best = _binary_profile(s, rows, c_f, psi_f, i_ref, e)
    stripe_var = _wmean((z_best - _wmean(z_best, w, w_sum)) ** 2, w, w_sum)
    if not stripe_var > MIN_SNR * r / dof_bin:
        return DecodeResult(None, "no_stripes", n_hypotheses=n_hyp)
    valid_final = [f for f in final if _cyclic_id(f[5]) is not None]
    if not valid_final:
        return DecodeResult(None, "no_valid_frame", **_fields(r, c_f, psi_f, gain, offset, s,
                                                                i_ref, noise_rel, dof_bin, n_hyp))
    r, c_f, psi_f, gain, offset, s = min(valid_final, key=lambda f: f[0])
    lamp_id, rot = _cyclic_id(s)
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
