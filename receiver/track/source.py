"""Frames in time order from a video file or a list of image files.

:func:`open_frames` yields :class:`Frame` (index, t in seconds, uint8 grayscale image or None
with an ``error``): a frame that cannot be decoded is reported in its place and the stream goes
on.  Video times come from the container (OpenCV's CAP_PROP_POS_MSEC, so a variable frame rate
and dropped frames keep their real times); images take ``fps`` or a CSV of times
(``file,t_s`` per line, in any order; every image needs a time).
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from ..image.detect import ImageLoadError, load_image
from ..lampdb import parse_decimal

VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".mjpeg", ".mjpg", ".m4v")


class SourceError(ValueError):
    """The input as a whole cannot be read (not one bad frame: those are Frame.error)."""


@dataclass
class Frame:
    index: int
    t_s: float
    image: np.ndarray | None
    source: str
    error: str | None = None
    path: Path | None = None       # an image file's path (None for a video's frames)


def is_video(path: str | Path) -> bool:
    return Path(path).suffix.lower() in VIDEO_SUFFIXES


def read_times(path: str | Path) -> dict[str, float]:
    """``file,t_s`` lines (a header line is allowed) -> {file name: t}; SourceError names the line."""
    out = {}
    try:
        with open(path, newline="") as fh:
            for n, row in enumerate(csv.reader(fh), 1):
                if not row or n == 1 and row[:2] == ["file", "t_s"]:
                    continue
                # ASCII decimal only (float() takes "1_0" and full-width digits); spaces
                # around a cell are a CSV habit, not part of the number.
                try:
                    name, t = row[0].strip(), parse_decimal(row[1].strip(" \t"), "t_s")
                except IndexError:
                    raise SourceError(f"{path}: line {n}: want file,t_s (seconds), got {','.join(row)!r}") from None
                except ValueError as e:
                    raise SourceError(f"{path}: line {n}: {e}") from None
                out[name] = t
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise SourceError(f"{path}: cannot read the times: {e}") from None
    return out


def _video_frames(path: Path) -> Iterator[Frame]:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise SourceError(f"{path}: OpenCV cannot open this video (missing, not a video, or an unknown codec)")
    fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
    try:
        index = 0
        while True:
            ok, image = cap.read()
            if not ok:
                return
            t = cap.get(cv2.CAP_PROP_POS_MSEC) / 1e3
            if not (math.isfinite(t) and (t > 0 or index == 0)) and fps > 0:
                t = index / fps                   # containers without times: the nominal rate
            gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
            yield Frame(index, float(t), gray, f"{path}#{index}")
            index += 1
    finally:
        cap.release()


def open_frames(inputs: list[str], fps: float | None = None, times_csv: str | None = None) -> Iterator[Frame]:
    """Frames of one video (``inputs`` = [video]) or of image files in the given order.

    Raises SourceError before the first frame for input that cannot work at all: no input, a
    video among images, images without ``fps`` or times, a times CSV missing an image."""
    if not inputs:
        raise SourceError("no input: give a video file or image files")
    paths = [Path(p) for p in inputs]
    if any(is_video(p) for p in paths):
        if len(paths) != 1:
            raise SourceError("give one video, or image files (not both, not several videos)")
        if fps is not None or times_csv is not None:
            raise SourceError("--fps and --times are for image files; a video's times come from the container")
        if not paths[0].is_file():
            raise SourceError(f"{paths[0]}: no such video file")
        return _video_frames(paths[0])
    if times_csv is not None and fps is not None:
        raise SourceError("give --fps or --times, not both")
    if times_csv is not None:
        times = read_times(times_csv)
        missing = [p.name for p in paths if p.name not in times and str(p) not in times]
        if missing:
            raise SourceError(f"{times_csv}: no time for {', '.join(missing[:5])}"
                              + (f" and {len(missing) - 5} more" if len(missing) > 5 else ""))
        stamps = [times.get(str(p), times.get(p.name)) for p in paths]
    elif fps is not None:
        if not (math.isfinite(fps) and fps > 0):
            raise SourceError(f"--fps must be a positive number, got {fps}")
        stamps = [k / fps for k in range(len(paths))]
    else:
        raise SourceError("image files need their times: --fps F or --times TIMES.csv")
    return _image_frames(paths, stamps)


def _image_frames(paths: list[Path], stamps: list[float]) -> Iterator[Frame]:
    for k, (p, t) in enumerate(zip(paths, stamps)):
        try:
            yield Frame(k, float(t), load_image(p), str(p), path=p)
        except ImageLoadError as e:
            yield Frame(k, float(t), None, str(p), str(e), path=p)
