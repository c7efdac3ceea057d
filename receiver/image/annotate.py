"""Draw what ``receiver.locate`` saw onto the photo: a PNG for a person to check a fix.

    fix = locate("frame.jpg", db, profile, keep_image=True)
    annotate(fix.gray, fix, "frame.annotated.png")

Drawn: every lamp blob's fitted outline (the raw-image ellipse, so it sits on the lamp even
with lens distortion), its ID or why it has none, the lamps the solver used in green (others
orange; unknown IDs, failures and outlines that failed their self-check red), and a text
block with the status, position (m), pitch/roll/azimuth (deg), focal length (px) and its
source.  Line widths and text scale with the image so a 12 MP frame stays readable when
shown scaled down to a screen; the text block
wraps to the frame's width, and lamp labels are placed so they overlap neither each other nor
the text block (clusters of lamps stay readable).
"""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from .ellipse import ROUGH_FLAG
from .outline_check import FLAG as OUTLINE_FLAG

# BGR
GREEN = (60, 220, 60)
ORANGE = (0, 160, 255)
RED = (40, 40, 255)
WHITE = (255, 255, 255)
BLACK = (0, 0, 0)


class AnnotateError(OSError):
    """The annotated image could not be written."""


def _style(width: int, height: int):
    """Line thickness (px), font scale and text line height for this frame size: about
    1/800 of the longer side per line, so ~5 px at 4032 px wide and 1 px at 640."""
    side = max(width, height)
    thick = max(1, round(side / 800))
    scale = max(0.4, side / 1600)
    line_h = int(round(32 * scale))
    return thick, scale, line_h


def _text(img, text, org, scale, thick, colour):
    """Text with a dark outline, readable on bright lamps and dark ceilings alike."""
    x, y = int(round(org[0])), int(round(org[1]))
    cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, BLACK, thick + 3, cv2.LINE_AA)
    cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thick, cv2.LINE_AA)


def _lamp_label(rep) -> tuple[str, tuple]:
    if rep.fit is None:
        return "fit failed", RED
    if getattr(rep, "signal", None) == "not_blinking":
        return "steady light (not blinking)", ORANGE
    if getattr(rep, "signal", None) == "tone":
        hz = rep.tone_hz
        return (f"tone {hz / 1e3:.2f} kHz" if math.isfinite(hz) else "steady tone"), ORANGE
    if OUTLINE_FLAG in rep.fit.flags:
        return f"{'no ID' if rep.id is None else f'ID {rep.id}'}: outline not the lamp (lit outside)", RED
    if ROUGH_FLAG in rep.fit.flags:
        return f"{'no ID' if rep.id is None else f'ID {rep.id}'}: outline rough (edges off it)", RED
    if rep.id is None:
        reason = rep.decode.reason if rep.decode is not None else "not decoded"
        return f"no ID: {reason}", RED
    if rep.known is False:
        return f"ID {rep.id}: not in database", RED
    if rep.used:
        res = "" if not math.isfinite(rep.residual_px) else f" ({rep.residual_px:.2f} px)"
        return f"ID {rep.id} used{res}", GREEN
    return f"ID {rep.id} ({rep.note or 'not used'})", ORANGE


def pose_lines(fix) -> list[str]:
    """The text block: status, then the pose (or the message when there is none)."""
    lines = [f"{fix.status}  [{fix.solver} solver]"]
    if fix.ok:
        x, y, z = fix.position_m
        e = fix.euler_deg
        lines.append(f"position  x {x:+.3f}  y {y:+.3f}  z {z:+.3f} m")
        lines.append(f"pitch {e['pitch']:+.2f}  roll {e['roll']:+.2f}  azimuth {e['azimuth']:+.2f} deg")
        lines.append(f"focal {fix.focal_px:.1f} px ({fix.focal_source})")
    elif fix.message:
        lines.append(fix.message)
    if math.isfinite(fix.row_time_s):
        lines.append(f"row time {fix.row_time_s * 1e6:.3f} us (decoded lamps)")
    return lines


def wrap_to_width(lines: list[str], width_px: float, scale: float, thick: int) -> list[str]:
    """The lines broken at spaces so each one's rendered width fits ``width_px``."""
    out = []
    for line in lines:
        words, cur = line.split(" "), ""
        for word in words:
            trial = word if not cur else f"{cur} {word}"
            if cur and cv2.getTextSize(trial, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)[0][0] > width_px:
                out.append(cur)
                cur = "  " + word
            else:
                cur = trial
        out.append(cur)
    return out


def place_labels(sizes, anchors, width: int, height: int, gap: float, taken=()) -> list[tuple[float, float]]:
    """Top-left corners for text boxes of ``sizes`` (w, h) near ``anchors`` (centre u, v, the
    lamp's outline radius) that overlap neither each other nor the ``taken`` boxes (x, y, w,
    h), inside the frame: below the lamp, else above, else pushed down past the boxes in the
    way (greedy, in order)."""
    placed = list(taken)
    out = []
    for (w, h), (u, v, r) in zip(sizes, anchors):
        x = min(max(u - w / 2, 4), width - w - 4)
        candidates = [v + r + gap, v - r - gap - h]
        pad = 0.5 * gap            # a little air between neighbouring labels

        def box(y):
            return (x - pad, y - pad, w + 2 * pad, h + 2 * pad)
        y = next((c for c in candidates if 4 <= c <= height - h - 4
                  and not any(_overlap(box(c), b) for b in placed)), None)
        if y is None:
            y = min(max(candidates[0], 4), height - h - 4)
            for _ in range(len(placed) + 1):
                hit = [b for b in placed if _overlap(box(y), b)]
                if not hit:
                    break
                y = max(b[1] + b[3] for b in hit) + pad + 1
            y = min(y, height - h - 4)
        placed.append((x, y, w, h))
        out.append((x, y))
    return out


def _overlap(a, b) -> bool:
    return a[0] < b[0] + b[2] and b[0] < a[0] + a[2] and a[1] < b[1] + b[3] and b[1] < a[1] + a[3]


def draw(gray: np.ndarray, fix) -> np.ndarray:
    """BGR copy of ``gray`` (H x W uint8, or BGR) with the lamps and the pose drawn on it."""
    img = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR) if gray.ndim == 2 else gray.copy()
    height, width = img.shape[:2]
    thick, scale, line_h = _style(width, height)
    labels, sizes, anchors = [], [], []
    for rep in fix.lamps:
        label, colour = _lamp_label(rep)
        centre, axes, angle = rep.image_ellipse()
        t = thick * 2 if rep.used else thick
        # cv2.ellipse wants integers; shift=4 keeps 1/16 px of the sub-pixel fit.
        cv2.ellipse(img, (int(round(centre[0] * 16)), int(round(centre[1] * 16))),
                    (int(round(axes[0] * 16)), int(round(axes[1] * 16))), math.degrees(angle),
                    0, 360, colour, t, cv2.LINE_AA, 4)
        cv2.drawMarker(img, (int(round(centre[0])), int(round(centre[1]))), colour, cv2.MARKER_CROSS,
                       4 * line_h // 3, thick)
        (tw, th), base = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
        labels.append((label, colour, th))
        sizes.append((tw, th + base + 2 * thick))
        anchors.append((centre[0], centre[1], max(axes)))
    # The header first, so labels keep out of it; drawn last, over the outlines.
    header = wrap_to_width(pose_lines(fix), width - line_h, scale, thick)
    header_h = int(line_h * (len(header) + 0.6))
    header_w = min(width, line_h + max(cv2.getTextSize(line, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)[0][0]
                                       for line in header))
    corners = place_labels(sizes, anchors, width, height, 0.5 * line_h, taken=[(0, 0, header_w, header_h)])
    for (label, colour, th), (x, y) in zip(labels, corners):
        _text(img, label, (x, y + th + thick), scale, thick, colour)
    shade = img[:header_h, :header_w]
    shade[:] = (shade * 0.35).astype(np.uint8)        # the outlines under the header fade out
    colour = GREEN if fix.ok else RED
    for k, line in enumerate(header):
        _text(img, line, (line_h // 2, line_h * (k + 1.1)), scale, thick, colour if k == 0 else WHITE)
    return img


def annotate(gray: np.ndarray, fix, out_path: str | Path) -> Path:
    """Write :func:`draw` as a PNG to ``out_path``; AnnotateError if that fails."""
    out_path = Path(out_path)
    if gray is None:
        raise AnnotateError(f"{out_path}: no image to annotate ({fix.status})")
    img = draw(gray, fix)
    # Encoded in memory so the file is a PNG whatever its suffix says.
    ok, data = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise AnnotateError(f"{out_path}: cannot encode the PNG")
    try:
        out_path.write_bytes(data.tobytes())
    except OSError as e:
        raise AnnotateError(f"{out_path}: cannot write PNG ({e.strerror or e})") from None
    return out_path
