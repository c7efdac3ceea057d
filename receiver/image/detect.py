"""Loading photos and finding lamp blobs in them.

Detection runs on a reduced copy of the frame (1/``scale`` per side, area averages, so 1/16
of the pixels by default): threshold above the background, a morphological
close along the readout axis that bridges the dark rolling-shutter stripes, then
connected components.  Each component becomes a :class:`Blob` with a full-resolution
box for the sub-pixel work in ``receiver.image.ellipse``.  Components that cannot be lamps
are kept but flagged, so callers can report why something bright was ignored.

Pixel (u, v): (0, 0) is the centre of the top-left full-resolution pixel.  A reduced
pixel (j, i) covers full-resolution pixels u = s*j .. s*j+s-1, so its centre is at
u = s*j + (s - 1) / 2.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..geometry.conic import conic_to_ellipse
from .ellipse import FitError, fit_ellipse_direct, sampson_distance


# ---------------------------------------------------------------- loading

class ImageLoadError(OSError):
    """An image file could not be used; subclasses say why."""


class ImageNotFoundError(ImageLoadError, FileNotFoundError):
    """The path does not exist (or is not a file)."""


class EmptyImageError(ImageLoadError):
    """The file has zero bytes."""


class TruncatedImageError(ImageLoadError):
    """The file ends before the image data does (an interrupted copy or upload)."""


class UnreadableImageError(ImageLoadError):
    """The bytes are not an image format OpenCV can decode, or the data is corrupt."""


def _jpeg_truncated(data: bytes) -> bool:
    """True if no end-of-image marker follows the last start-of-scan marker.

    Entropy-coded JPEG data stuffs every 0xFF as FF 00, so FF DA / FF D9 only occur
    as markers.  An EXIF thumbnail has its own SOS/EOI, but it sits before the main
    image's scan, so looking after the *last* SOS checks the main image.
    Depending on the OpenCV build a truncated JPEG decodes with grey rows (libjpeg only
    warns) or fails without a reason; this check gives a specific error either way.
    """
    sos = data.rfind(b"\xff\xda")
    return sos < 0 or data.find(b"\xff\xd9", sos) < 0


def load_image(path: str | Path) -> np.ndarray:
    """Read an image file as a uint8 grayscale array (H x W) in its stored raster.

    The EXIF orientation tag is not applied: a phone stores the sensor's raster and only
    tags how it was held, and the rolling shutter reads the sensor's rows, so the stored
    raster is the one a camera profile describes (docs/conventions.md).

    Raises ImageNotFoundError, EmptyImageError, TruncatedImageError (JPEG without its
    end marker, PNG without IEND) or UnreadableImageError; all are ImageLoadError.
    """
    path = Path(path)
    if not path.is_file():
        raise ImageNotFoundError(f"{path}: no such image file")
    data = path.read_bytes()
    if not data:
        raise EmptyImageError(f"{path}: the file is empty (0 bytes)")
    if data[:2] == b"\xff\xd8" and _jpeg_truncated(data):
        raise TruncatedImageError(f"{path}: JPEG is truncated ({len(data)} bytes, no end-of-image marker)")
    if data[:8] == b"\x89PNG\r\n\x1a\n" and b"IEND" not in data[-12:]:
        raise TruncatedImageError(f"{path}: PNG is truncated ({len(data)} bytes, no IEND chunk)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8),
                       cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None or img.size == 0:
        raise UnreadableImageError(f"{path}: not a readable image ({len(data)} bytes, "
                                   f"starts with {data[:4].hex(' ')})")
    return img


# ---------------------------------------------------------------- blobs

REJECT_FLAGS = frozenset({"too_small", "too_large", "not_elliptical", "elongated"})


@dataclass(frozen=True)
class Blob:
    """A bright region of the frame (full-resolution pixels unless stated).

    ``bbox``: half-open (u0, v0, u1, v1) search box with a margin around the region.
    ``centre_px``, ``semi_axes_px`` (major, minor), ``angle_rad`` (major axis from +u toward
    +v): the region's moment ellipse, good to a few pixels.
    ``area_px``: region area; ``fill_ratio``: intersection over union of the region and its
    moment ellipse (1 for an ellipse, 0.83 for a rectangle); ``peak_dn``: brightest reduced pixel.
    ``outline_residual``: RMS distance of the reduced mask's outline from its best-fit
    ellipse over the mean radius (see :func:`outline_residual`).
    ``flags``: "partial" (touches the frame border: the lamp is partly outside), or reasons
    to reject: "too_small", "too_large", "not_elliptical", "elongated".
    Steady bright ellipses (a lamp that does not blink) pass; the decoder rejects them.
    """

    bbox: tuple[int, int, int, int]
    centre_px: tuple[float, float]
    semi_axes_px: tuple[float, float]
    angle_rad: float
    area_px: float
    fill_ratio: float
    peak_dn: float
    flags: frozenset
    outline_residual: float = float("nan")

    @property
    def accepted(self) -> bool:
        """Looks like a lamp (possibly a partial one)."""
        return not (self.flags & REJECT_FLAGS)

    @property
    def partial(self) -> bool:
        return "partial" in self.flags


def reduce_image(gray: np.ndarray, scale: int) -> np.ndarray:
    """Area-average ``gray`` by an integer ``scale`` per side (ragged edge pixels dropped).

    Factors of 2 are taken one halving at a time: OpenCV's INTER_AREA has a fast path for
    exactly 2x that makes two halvings ~3x cheaper than one 4x step on a 12 MP frame.  Each
    step rounds to whole DN, so at the default scale a reduced pixel can be up to 1 DN off the
    exact mean (+0.2 DN on average), nothing against the 25 DN detection threshold.
    """
    h, w = gray.shape[0] // scale * scale, gray.shape[1] // scale * scale
    small = gray[:h, :w]
    while scale % 2 == 0:
        small = cv2.resize(small, (small.shape[1] // 2, small.shape[0] // 2), interpolation=cv2.INTER_AREA)
        scale //= 2
    if scale > 1:
        small = cv2.resize(small, (small.shape[1] // scale, small.shape[0] // scale), interpolation=cv2.INTER_AREA)
    return small


def _count_at_most(small: np.ndarray, level: int) -> int:
    """Number of pixels of a uint8 image at or below ``level`` DN (one vectorised pass)."""
    return small.size - cv2.countNonZero(cv2.threshold(small, level, 255, cv2.THRESH_BINARY)[1])


def _count_within(small: np.ndarray, centre: int, dev: int) -> int:
    """Number of pixels of a uint8 image within ``dev`` DN of ``centre`` DN (inclusive)."""
    return cv2.countNonZero(cv2.inRange(small, centre - dev, centre + dev))


# The least contrast a lamp's rim must have over the frame's background: a few DN of JPEG
# quantisation, not a lamp level (real luminaires in a short exposure have rims of 5-20 DN
# over a 0-2 DN background; a 25 DN floor put their outline on the hotspot).
MIN_CONTRAST_DN = 4.0


def background_threshold(small: np.ndarray, min_contrast_dn: float = MIN_CONTRAST_DN,
                         noise_factor: float = 8.0, sample_step: int = 8) -> tuple[float, float]:
    """(background DN, threshold DN) of a reduced frame.

    Lamps cover ~1% of a frame, so the median is the background; the threshold sits
    ``min_contrast_dn`` above it, or ``noise_factor`` robust noise sigmas if the frame is
    noisier.  It deliberately ignores how bright the brightest thing is: a saturated
    window must not lift the threshold above a dim lamp's half-lit rows.

    Both the median and the MAD (median of |x - median|) are exact over the whole frame: the
    histogram of every ``sample_step``-th row guesses them and counts over the frame move the
    guesses to the smallest level with at least half of the pixels at or below (within) it.
    Each count is one SIMD pass (threshold or inRange, then countNonZero), so the usual two
    per statistic cost a quarter of one full histogram (calcHist is a scalar loop).
    """
    half = 0.5 * small.size
    sample = np.ascontiguousarray(small[::sample_step])
    hist = cv2.calcHist([sample], [0], None, [256], [0, 256]).ravel().astype(np.int64)
    n = hist.sum()
    bg = int(np.searchsorted(hist.cumsum(), 0.5 * n))
    while _count_at_most(small, bg) < half:               # at most 255: all pixels
        bg += 1
    while bg > 0 and _count_at_most(small, bg - 1) >= half:
        bg -= 1
    # MAD: the smallest deviation d with half of the pixels within d of the background
    dev = np.abs(np.arange(256) - bg)
    order = np.argsort(dev, kind="stable")
    mad = int(dev[order][np.searchsorted(hist[order].cumsum(), 0.5 * n)])
    while _count_within(small, bg, mad) < half:            # at most max(bg, 255 - bg): all pixels
        mad += 1
    while mad > 0 and _count_within(small, bg, mad - 1) >= half:
        mad -= 1
    return float(bg), float(bg) + max(min_contrast_dn, noise_factor * 1.4826 * float(mad))


def outline_residual(mask: np.ndarray) -> float:
    """RMS distance of a binary region's outline from its best-fit ellipse, relative to the
    ellipse's mean radius (0 for an ellipse; ~0.1 for a rectangle, whose corners stick out).

    The outline is the region's outer contour (pixel centres; the half-pixel shrink does
    not matter for a ratio) fitted by the direct least-squares ellipse fit.
    """
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return float("inf")
    pts = max(contours, key=len).reshape(-1, 2).astype(float)
    try:
        q = fit_ellipse_direct(pts)
        _, axes, _ = conic_to_ellipse(q)
    except (FitError, ValueError):
        return float("inf")
    return float(np.sqrt(np.mean(sampson_distance(q, pts) ** 2)) / np.sqrt(axes[0] * axes[1]))


def _moment_ellipse(mask: np.ndarray):
    """(cx, cy, a, b, angle, iou) of a binary mask's moment ellipse, in mask pixels."""
    m = cv2.moments(mask, binaryImage=True)
    if m["m00"] <= 0:
        return None
    cx, cy = m["m10"] / m["m00"], m["m01"] / m["m00"]
    cov = np.array([[m["mu20"], m["mu11"]], [m["mu11"], m["mu02"]]]) / m["m00"]
    evals, evecs = np.linalg.eigh(cov)
    evals = np.maximum(evals, 1e-6)
    a, b = 2 * np.sqrt(evals[1]), 2 * np.sqrt(evals[0])    # uniform ellipse: var = a^2/4
    angle = float(np.arctan2(evecs[1, 1], evecs[0, 1]) % np.pi)
    dx = np.arange(mask.shape[1]) - cx                # broadcast as rows x columns below
    dy = np.arange(mask.shape[0])[:, None] - cy
    c, s = np.cos(angle), np.sin(angle)
    # ((c dx + s dy) / a)^2 + ((-s dx + c dy) / b)^2 <= 1, in place (the same arithmetic)
    u = c * dx + s * dy
    u /= a
    u *= u
    v = -s * dx + c * dy
    v /= b
    v *= v
    u += v
    inside = u <= 1
    region = mask > 0
    iou = np.count_nonzero(inside & region) / max(np.count_nonzero(inside | region), 1)
    return cx, cy, a, b, angle, iou


def _windows(mask: np.ndarray, max_boxes: int = 24) -> list[tuple[int, int, int, int]]:
    """Boxes (x0, y0, x1, y1), half-open, that hold every foreground pixel of a binary mask
    with no connected component split between two boxes.

    Recursive XY cut: a box is trimmed to its foreground and cut along its empty rows, else
    its empty columns; a lamp frame's few bright regions end up in boxes of a few percent of
    the frame.  A frame that would need more than ``max_boxes`` (a noisy one's specks) gets
    its foreground's bounding box alone: labelling many small boxes costs more than one
    large one.
    """
    boxes, stack, whole = [], [(0, 0, mask.shape[1], mask.shape[0])], None
    while stack:
        x0, y0, x1, y1 = stack.pop()
        win = mask[y0:y1, x0:x1]
        rows = np.flatnonzero(cv2.reduce(win, 1, cv2.REDUCE_MAX).ravel())
        if rows.size == 0:
            continue
        cols = np.flatnonzero(win.max(axis=0))     # cv2.reduce down the columns is 15x slower
        y0, y1, x0 = y0 + int(rows[0]), y0 + int(rows[-1]) + 1, x0 + int(cols[0])
        x1 = x0 + int(cols[-1] - cols[0]) + 1
        whole = whole or (x0, y0, x1, y1)          # the first box holds all the foreground
        row_breaks = np.flatnonzero(np.diff(rows) > 1)
        col_breaks = np.flatnonzero(np.diff(cols) > 1)
        if row_breaks.size:
            starts, ends = rows[np.r_[0, row_breaks + 1]], rows[np.r_[row_breaks, -1]] + 1
            pieces = [(x0, y0 + int(a - rows[0]), x1, y0 + int(b - rows[0])) for a, b in zip(starts, ends)]
        elif col_breaks.size:
            starts, ends = cols[np.r_[0, col_breaks + 1]], cols[np.r_[col_breaks, -1]] + 1
            pieces = [(x0 + int(a - cols[0]), y0, x0 + int(b - cols[0]), y1) for a, b in zip(starts, ends)]
        else:
            boxes.append((x0, y0, x1, y1))
            continue
        if len(boxes) + len(stack) + len(pieces) > max_boxes:
            return [whole]
        stack += pieces
    return boxes


def _components(mask: np.ndarray, min_area: float):
    """The 8-connected components of a binary uint8 mask with at least ``min_area`` pixels, as
    (x, y, w, h, area, sub) in the label order of OpenCV's connected components on the whole
    mask; ``sub``: the component's own uint8 0/1 mask over its box (x, y, w, h).

    Labelling each box of :func:`_windows` instead of the whole frame skips the empty pixels,
    which cost most of the time (the statistics visit every pixel).  OpenCV numbers components
    by the first 2x2 block (block row, then block column) that holds one of their pixels, the
    order its block-based scan meets them in; sorting by that key restores the whole-mask
    order (blobs of equal area keep it).
    """
    found = []
    for bx0, by0, bx1, by1 in _windows(mask):
        # Grana's block-based algorithm: same labels as the default, 2.5x faster on one thread.
        n, labels, stats, _ = cv2.connectedComponentsWithStatsWithAlgorithm(
            mask[by0:by1, bx0:bx1], 8, cv2.CV_32S, cv2.CCL_BBDT)
        # specks are dropped in one go: a noisy frame has thousands
        for i in (np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] >= min_area) + 1).tolist():
            x, y, w, h, area = stats[i].tolist()
            sub = (labels[y:y + h, x:x + w] == i).astype(np.uint8)
            x, y = x + bx0, y + by0
            top = sub[:1] if y % 2 else sub[:2]              # the pixels of the block row of y
            key = (y // 2, (x + int(np.argmax(top.any(axis=0)))) // 2)
            found.append((key, (x, y, w, h, area, sub)))
    found.sort(key=lambda f: f[0])
    return [c for _, c in found]


# The least margin (px) of a blob's search box around its region: the outline fit samples the
# background 4..16 px outside the edge (receiver/image/edges.c), and a box that leaves
# no room for them gives a small lamp no edge points at all.
BOX_MARGIN_PX = 20.0


def detect_blobs(gray: np.ndarray, *, scale: int = 4, readout_axis: str = "rows",
                 max_gap_px: float = 32.0, min_radius_px: float = 8.0,
                 max_area_frac: float = 0.25, min_fill: float = 0.92, max_aspect: float = 3.0,
                 max_outline_residual: float = 0.03, threshold_dn: float | None = None) -> list[Blob]:
    """Bright blobs of a uint8 grayscale frame, largest first, each flagged (see :class:`Blob`).

    ``max_gap_px``: the longest dark stripe to bridge, along the readout axis.  The OOK v1
    frame holds the LED off for at most 4 chips (200 us); rows are fully dark for
    (200 us - exposure) / row time, 11 rows at 11 us / 83 us, so 32 px covers row times
    down to ~4 us.
    ``min_radius_px``: smaller regions are "too_small".  ``min_fill`` and ``max_aspect``
    gate the shape (a lamp seen at up to ~60 degrees stays below aspect 2).
    Blobs touching the border are flagged "partial" and not shape-tested, since the cut
    changes their shape.

    Shape test ("not_elliptical"): IoU with the moment ellipse below
    ``min_fill - 0.6 / R`` or outline residual above ``max_outline_residual + 1.6 / R``,
    R = mean radius in reduced pixels.  The 1/R terms are what pixelisation and stripe
    notches cost a lamp (measured on simulated frames); a rectangle sits at IoU ~0.83-0.89
    and residual ~0.11 at any size, so blobs under ~15 reduced pixels (60 px at scale 4)
    are told apart from rectangles by the IoU alone, with less margin.
    """
    if gray.ndim != 2 or gray.dtype != np.uint8:
        raise ValueError("detect_blobs wants a 2-D uint8 grayscale image")
    if readout_axis not in ("rows", "columns"):
        raise ValueError(f"readout_axis must be 'rows' or 'columns', got {readout_axis!r}")
    height, width = gray.shape
    small = reduce_image(gray, scale)
    bg, thr = background_threshold(small)
    if threshold_dn is not None:
        thr = threshold_dn
    if np.isfinite(thr):
        # small > thr as 0/1: OpenCV compares whole DN with floor(thr), the same test for
        # integer pixels, 10x faster than numpy's (which a non-finite thr still needs)
        mask = cv2.threshold(small, thr, 1, cv2.THRESH_BINARY)[1]
    else:
        mask = (small > thr).astype(np.uint8)
    k = int(np.ceil(max_gap_px / scale)) + 2
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (1, k) if readout_axis == "rows" else (k, 1))
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel)
    hs, ws = small.shape
    min_area_small = np.pi * (min_radius_px / scale) ** 2
    blobs = []
    # noise specks (below a tenth of the smallest lamp) are not worth a record
    for x, y, w, h, area, sub in _components(mask, 0.1 * min_area_small):
        cx, cy, a, b, angle, iou = _moment_ellipse(sub)
        resid = outline_residual(sub)
        flags = set()
        if x == 0 or y == 0 or x + w >= ws or y + h >= hs:
            flags.add("partial")
        if area < min_area_small:
            flags.add("too_small")
        if area > max_area_frac * hs * ws:
            flags.add("too_large")
        if "partial" not in flags:
            r = max(np.sqrt(a * b), 1.0)
            if iou < min_fill - 0.6 / r or resid > max_outline_residual + 1.6 / r:
                flags.add("not_elliptical")
            if a > max_aspect * b:
                flags.add("elongated")
        margin = max(BOX_MARGIN_PX, 0.2 * max(w, h) * scale)
        bbox = (max(int(np.floor(x * scale - margin)), 0), max(int(np.floor(y * scale - margin)), 0),
                min(int(np.ceil((x + w) * scale + margin)), width),
                min(int(np.ceil((y + h) * scale + margin)), height))
        peak = float(small[y:y + h, x:x + w][sub > 0].max())
        centre = (scale * (x + cx) + (scale - 1) / 2, scale * (y + cy) + (scale - 1) / 2)
        blobs.append(Blob(bbox=bbox,
                          centre_px=centre,
                          semi_axes_px=(scale * a, scale * b), angle_rad=angle,
                          area_px=float(area) * scale * scale, fill_ratio=float(iou), peak_dn=peak,
                          flags=frozenset(flags), outline_residual=resid))
    blobs.sort(key=lambda bl: -bl.area_px)
    return blobs


def lamp_blobs(blobs: list[Blob], *, include_partial: bool = False) -> list[Blob]:
    """The accepted blobs; partial ones only if asked (their outline is incomplete)."""
    return [b for b in blobs if b.accepted and (include_partial or not b.partial)]
