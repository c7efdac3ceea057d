"""Draw what ``receiver.locate`` saw onto the photo: a PNG for a person to check a fix.

    fix = locate("frame.jpg", db, profile, keep_image=True)
    annotate(fix.gray, fix, "frame.annotated.png")

Drawn: every lamp blob's fitted outline (the raw-image ellipse, so it sits on the lamp even
with lens distortion), its ID or why it has none, the lamps the solver used in green (others
orange, unknown IDs and failures red), and a text block with the status, position (m),
pitch/roll/azimuth (deg), focal length (px) and its source.  Line widths and text scale with
the image so a 12 MP frame stays readable when shown scaled down to a screen.
"""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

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
        lines.append(fix.message[:100])
    if math.isfinite(fix.row_time_s):
        lines.append(f"row time {fix.row_time_s * 1e6:.3f} us (measured)")
    return lines


def draw(gray: np.ndarray, fix) -> np.ndarray:
    """BGR copy of ``gray`` (H x W uint8, or BGR) with the lamps and the pose drawn on it."""
    img = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR) if gray.ndim == 2 else gray.copy()
    height, width = img.shape[:2]
    thick, scale, line_h = _style(width, height)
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
        # Label below the lamp, kept inside the frame.
        (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
        x = min(max(centre[0] - tw / 2, 4), width - tw - 4)
        y = centre[1] + max(axes) + 1.3 * line_h
        if y > height - 4:
            y = centre[1] - max(axes) - 0.5 * line_h
        _text(img, label, (x, min(max(y, th + 4), height - 4)), scale, thick, colour)
    colour = GREEN if fix.ok else RED
    for k, line in enumerate(pose_lines(fix)):
        _text(img, line, (line_h // 2, line_h * (k + 1.3)), scale, thick, colour if k == 0 else WHITE)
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
