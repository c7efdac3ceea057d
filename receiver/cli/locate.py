"""`vlp locate`: camera position, attitude and focal length from photos of the lamps.

    vlp locate frame.jpg --db lamps.db --camera phone.json
    vlp locate a.jpg b.jpg --db lamps.db --camera phone.json --solver paper --annotate out/
    vlp locate *.jpg --db lamps.db --camera phone.json --annotate 'out/{stem}.png'

Prints one JSON object per image on its own line (JSON Lines for several images): status,
message, position_m, R_world_from_camera, euler_deg {pitch, roll, azimuth}, focal_px,
focal_source, sigma, every lamp blob found (ellipse, decode result or reason, whether used),
the measured row time and timing_ms per stage.  Without a pose the lamps are still listed.
A lamp whose outline has lit or striped pixels outside it (its hotspot or core, not its
rim: ``outline_check`` in its entry) is not used.  With ``readout_axis: auto`` in the
profile each photo's stripes set the axis, reported as ``readout_axis_detected``.

Pixels, the pose and the annotation are in the photo's stored raster (the sensor's), which
is what the camera profile describes: the EXIF orientation tag is ignored, so portrait and
landscape photos of one phone use one profile and the pose is in the sensor's camera frame
(docs/conventions.md).  A viewer that applies the tag shows the photo turned relative to
the annotation.

--annotate: for one image a file name; for several a directory (``<stem>.png`` in it) or a
pattern containing ``{stem}``.  Photos with the same stem in different folders
(``a/photo.jpg b/photo.jpg``) get their folder's name in front (``a_photo.png``, ``b_photo.png``),
and a name still taken a counter (``photo-2.png``): every image its own annotation, named in its
JSON line.  An annotation that would overwrite an input image is a usage error.  --gamma
overrides the profile's ``gamma``.

Exit codes: 0 every image located, 1 any not (its JSON says why), 2 usage, 3 bad --camera
file (missing, unreadable, not UTF-8 JSON, bad values), 5 an annotation could not be written,
8 bad --db file.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

from .numbers import ascii_float

EXIT_OK = 0
EXIT_NOT_LOCATED = 1
EXIT_USAGE = 2
EXIT_BAD_CAMERA = 3
EXIT_WRITE = 5
EXIT_BAD_DB = 8          # as `vlp db`


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("images", nargs="+", metavar="IMAGE", help="photo(s) of the ceiling lamps (JPEG)")
    parser.add_argument("--db", required=True, metavar="LAMPS.db", help="lamp database (vlp db import)")
    parser.add_argument("--camera", required=True, metavar="CAMERA.json", help="camera profile JSON")
    parser.add_argument("--solver", choices=("default", "paper"), default="default",
                        help="pose solver (default: %(default)s)")
    parser.add_argument("--focal-px", type=ascii_float, default=None,
                        help="known focal length in pixels (overrides the profile)")
    parser.add_argument("--gamma", type=ascii_float, default=None,
                        help="display gamma of the JPEGs, undone before measuring (default: the "
                             "profile's gamma, else 1 = linear)")
    parser.add_argument("--annotate", metavar="OUT.png",
                        help="write an annotated PNG (several images: a directory or a pattern with {stem})")


def annotate_path(pattern: str, image: str, n_images: int, stem: str | None = None) -> Path:
    """Where the annotation of ``image`` goes (see the module docstring); ``stem``: the name to
    use instead of the image's own stem (``annotation_paths`` makes them unique)."""
    stem = Path(image).stem if stem is None else stem
    if "{stem}" in pattern:
        return Path(pattern.replace("{stem}", stem))
    p = Path(pattern)
    if n_images > 1 or p.is_dir() or pattern.endswith(("/", "\\")):
        return p / f"{stem}.png"
    return p


def annotation_stems(images: list[str]) -> list[str]:
    """One distinct name per image for its annotation: its stem; where images in different
    folders share a stem, the folder's name in front (``a_photo``); where a name is still taken
    (the same photo twice, equal folder names), ``-2``, ``-3``... after it.  Compared without
    case (a case-insensitive file system would merge ``A.png`` and ``a.png``)."""
    stems = [Path(image).stem for image in images]
    folders = [Path(image).absolute().parent.name for image in images]
    groups: dict[str, set] = {}
    for stem, folder in zip(stems, folders):
        groups.setdefault(stem.casefold(), set()).add(folder.casefold())
    used, out = set(), []
    for stem, folder in zip(stems, folders):
        name = stem
        if len(groups[stem.casefold()]) > 1 and folder:     # the folders tell them apart
            name = f"{folder}_{stem}"
        base, k = name, 2
        while name.casefold() in used:
            name, k = f"{base}-{k}", k + 1
        used.add(name.casefold())
        out.append(name)
    return out


def annotation_paths(pattern: str, images: list[str]) -> list[Path]:
    """The annotation path of each image, all distinct (see the module docstring)."""
    return [annotate_path(pattern, image, len(images), stem)
            for image, stem in zip(images, annotation_stems(images))]


def _usage(message: str) -> int:
    print(f"vlp locate: {message}", file=sys.stderr)
    return EXIT_USAGE


def run(args) -> int:
    from ..camera.profile import ProfileError, load_profile
    from ..lampdb import LampDB, LampDBError

    if args.focal_px is not None and not (math.isfinite(args.focal_px) and args.focal_px > 0):
        return _usage(f"--focal-px must be a positive number of pixels, got {args.focal_px}")
    if args.gamma is not None and not (math.isfinite(args.gamma) and args.gamma > 0):
        return _usage(f"--gamma must be positive, got {args.gamma}")
    if args.annotate and len(args.images) > 1 and "{stem}" not in args.annotate:
        target = Path(args.annotate)
        if target.exists() and not target.is_dir():
            return _usage(f"--annotate {args.annotate}: several images need a directory "
                          "or a pattern with {stem}")
    targets = annotation_paths(args.annotate, args.images) if args.annotate else [None] * len(args.images)
    if args.annotate:
        inputs = {_same_file_key(image) for image in args.images}
        clash = next((t for t in targets if _same_file_key(t) in inputs), None)
        if clash is not None:
            return _usage(f"--annotate {args.annotate}: the annotation {clash} would overwrite an input image")
    try:
        profile = load_profile(args.camera)
    except ProfileError as e:
        print(f"vlp locate: bad --camera file: {e}", file=sys.stderr)
        return EXIT_BAD_CAMERA
    try:
        db = LampDB(args.db, create=False)
    except LampDBError as e:
        print(f"vlp locate: bad --db file: {e}", file=sys.stderr)
        return EXIT_BAD_DB

    if args.annotate and len(args.images) > 1 and "{stem}" not in args.annotate:
        try:       # only now: a run refused for its inputs leaves no directory behind
            Path(args.annotate).mkdir(parents=True, exist_ok=True)
        except OSError as e:
            db.close()
            print(f"vlp locate: --annotate {args.annotate}: {e.strerror or e}", file=sys.stderr)
            return EXIT_WRITE

    from ..locate import STATUS_INTERNAL, Fix, locate

    code = EXIT_OK
    with db:
        for image, target in zip(args.images, targets):
            fix = None
            try:
                fix = locate(image, db, profile, solver=args.solver, focal_px=args.focal_px,
                             gamma=args.gamma, keep_image=bool(args.annotate))
                out = fix.to_json()
                if args.annotate:
                    out["annotation"], failed = _annotate(fix, target)
                    if failed:
                        code = max(code, EXIT_WRITE)
                line = json.dumps(out, allow_nan=False)      # strict JSON: NaN must not leak out
                ok = fix.ok
            except Exception as e:          # one bad image must not stop the others
                line = json.dumps(Fix(status=STATUS_INTERNAL, message=f"{type(e).__name__}: {e}",
                                      solver=args.solver, source=str(image)).to_json())
                ok = False
            finally:
                if fix is not None:
                    fix.gray = None         # 12 MP per image: don't keep it around
            try:
                print(line, flush=True)
            except BrokenPipeError:       # `vlp locate ... | head`: the reader has gone
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
                return code
            if not ok and code == EXIT_OK:
                code = EXIT_NOT_LOCATED
    return code


def _same_file_key(path) -> str:
    """A path's identity for the overwrite check: absolute, symlinks resolved, case folded
    where the file system may ignore case (a false clash only costs a usage error)."""
    try:
        resolved = Path(path).resolve()
    except (OSError, RuntimeError):
        resolved = Path(path).absolute()
    return str(resolved).casefold()


def _annotate(fix, path: Path) -> tuple[dict, bool]:
    """Write the annotated PNG; (JSON record, True if writing failed)."""
    from ..image.annotate import AnnotateError, annotate
    if fix.gray is None:
        return {"path": None, "error": "no image to draw on"}, False
    try:
        return {"path": str(annotate(fix.gray, fix, path)), "error": None}, False
    except AnnotateError as e:
        return {"path": None, "error": str(e)}, True
