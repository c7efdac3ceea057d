"""JPEG size and the few EXIF tags a camera profile needs, with the standard library only.

A JPEG is a chain of marker segments (FF xx, then a big-endian 16-bit length that counts
itself) up to the start of scan (FF DA).  This module walks that chain and reads

* the frame header (SOF0..SOF15 except DHT/JPG/DAC): the stored image size;
* the first APP1 segment that starts with ``Exif\\0\\0``: a TIFF structure (byte order "II" or
  "MM", IFD0 at the offset in the header, the Exif sub-IFD at tag 0x8769), from which the
  tags in :data:`TAGS` are decoded.  Offsets inside EXIF count from the TIFF header.

Nothing here decodes pixels: a truncated scan is the image loader's business
(``detect.load_image``).  Every malformed structure raises :class:`JpegError` (the file is
not a usable JPEG) or :class:`ExifError` (the JPEG is fine but its EXIF block is not; the
size can still be used).

Orientation: ``JpegInfo.width``/``height`` are the *stored* raster, which is the one the
receiver decodes (``detect.load_image`` ignores the orientation tag) and the one a camera
profile describes; focal estimates are along its u axis.  ``JpegInfo.orientation`` only says
how the phone was held (docs/conventions.md).
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from pathlib import Path

# Tag number -> name, for the tags we decode (IFD0 and the Exif sub-IFD).
TAGS = {
    0x010F: "Make",
    0x0110: "Model",
    0x0112: "Orientation",
    0x829A: "ExposureTime",            # s, RATIONAL
    0x829D: "FNumber",
    0x8827: "ISOSpeedRatings",
    0x920A: "FocalLength",             # mm, RATIONAL
    0xA002: "PixelXDimension",
    0xA003: "PixelYDimension",
    0xA20E: "FocalPlaneXResolution",   # pixels per FocalPlaneResolutionUnit, RATIONAL
    0xA20F: "FocalPlaneYResolution",
    0xA210: "FocalPlaneResolutionUnit",
    0xA405: "FocalLengthIn35mmFilm",   # mm, SHORT
}
EXIF_IFD_POINTER = 0x8769

# FocalPlaneResolutionUnit -> millimetres per unit (TIFF/EXIF: 2 inch, 3 cm; 4 mm and 5 um
# are common extensions written by some phones).
RESOLUTION_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 1e-3}

# The 35 mm film frame is 36 mm x 24 mm; "35 mm equivalent" focal lengths scale by its diagonal.
FILM_DIAGONAL_MM = math.hypot(36.0, 24.0)

# Start-of-frame markers carry the image size: C0..CF except C4 (DHT), C8 (JPG), CC (DAC).
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}

# TIFF field types -> (struct code, size in bytes)
_TYPES = {1: ("B", 1), 2: ("s", 1), 3: ("H", 2), 4: ("I", 4), 5: ("II", 8),
          6: ("b", 1), 7: ("B", 1), 8: ("h", 2), 9: ("i", 4), 10: ("ii", 8)}


class JpegError(ValueError):
    """The file is not a JPEG we can read the size of (not JPEG, truncated header, ...)."""


class ExifError(ValueError):
    """The JPEG's EXIF block is malformed (the image size is still known)."""


@dataclass(frozen=True)
class JpegInfo:
    """What :func:`read_jpeg_info` found.

    ``width``, ``height``: stored raster size from the SOF header (pixels).
    ``exif``: tag name -> value (ints, floats for RATIONALs, str for ASCII); empty when the
    file has no EXIF.  ``exif_error``: why the EXIF block was ignored, or None.
    """

    width: int
    height: int
    exif: dict = field(default_factory=dict)
    exif_error: str | None = None

    @property
    def has_exif(self) -> bool:
        return bool(self.exif)

    @property
    def orientation(self) -> int:
        """EXIF orientation 1..8 (1 when absent or out of range): how a viewer turns the
        stored raster for display (5..8 turn it by 90 degrees).  The receiver ignores it."""
        o = self.exif.get("Orientation", 1)
        return o if isinstance(o, int) and 1 <= o <= 8 else 1


def read_jpeg_info(path: str | Path) -> JpegInfo:
    """Stored size and EXIF tags of a JPEG file.

    Raises FileNotFoundError, :class:`JpegError` if the file is not a JPEG or its
    header is cut short.  A broken EXIF block does not raise: ``exif_error`` says why.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such image file")
    data = path.read_bytes()
    return parse_jpeg(data, str(path))


def parse_jpeg(data: bytes, source: str = "<jpeg>") -> JpegInfo:
    """:func:`read_jpeg_info` on bytes already in memory."""
    if len(data) == 0:
        raise JpegError(f"{source}: the file is empty (0 bytes)")
    if data[4:8] == b"ftyp":
        raise JpegError(f"{source}: an ISO media file ({data[8:12].decode('ascii', 'replace')}: "
                        f"HEIF/HEIC or MP4), not a JPEG; export the photo as JPEG")
    if data[:2] != b"\xff\xd8":
        raise JpegError(f"{source}: not a JPEG file (starts with {data[:4].hex(' ')}, "
                        f"a JPEG starts with ff d8)")
    pos = 2
    size = None
    app1 = None
    while pos < len(data):
        # Markers may be preceded by any number of 0xFF fill bytes.
        if data[pos] != 0xFF:
            raise JpegError(f"{source}: corrupt JPEG header (no marker at byte {pos})")
        while pos < len(data) and data[pos] == 0xFF:
            pos += 1
        if pos >= len(data):
            break
        marker = data[pos]
        pos += 1
        if marker == 0xD8 or 0xD0 <= marker <= 0xD7 or marker == 0x01:
            continue                          # markers without a length field
        if marker == 0xD9:
            break                             # end of image before any scan
        if pos + 2 > len(data):
            break
        (length,) = struct.unpack(">H", data[pos:pos + 2])
        if length < 2 or pos + length > len(data):
            raise JpegError(f"{source}: corrupt JPEG header (segment FF{marker:02X} at byte "
                            f"{pos - 2} claims {length} bytes, {len(data) - pos} left)")
        body = data[pos + 2:pos + length]
        if marker in _SOF_MARKERS and size is None:
            if len(body) < 6:
                raise JpegError(f"{source}: corrupt JPEG frame header ({len(body)} bytes)")
            height, width = struct.unpack(">HH", body[1:5])
            size = (width, height)
        elif marker == 0xE1 and app1 is None and body[:6] == b"Exif\x00\x00":
            app1 = body[6:]
        if marker == 0xDA:                    # start of scan: the headers are over
            break
        pos += length
    if size is None:
        raise JpegError(f"{source}: corrupt or truncated JPEG (no frame header with the image size)")
    width, height = size
    if width == 0 or height == 0:
        # SOF height 0 means "defined by a DNL marker later": legal, but no phone writes it.
        raise JpegError(f"{source}: JPEG frame header gives a {width}x{height} image")
    if app1 is None:
        return JpegInfo(width, height)
    try:
        exif = parse_tiff(app1)
    except ExifError as e:
        return JpegInfo(width, height, {}, str(e))
    return JpegInfo(width, height, exif)


def parse_tiff(tiff: bytes) -> dict:
    """Decode :data:`TAGS` from a TIFF structure (the APP1 payload after ``Exif\\0\\0``)."""
    if len(tiff) < 8:
        raise ExifError(f"EXIF block too short ({len(tiff)} bytes)")
    order = tiff[:2]
    if order == b"II":
        bo = "<"
    elif order == b"MM":
        bo = ">"
    else:
        raise ExifError(f"EXIF block has no TIFF byte order mark (got {order!r})")
    magic, ifd0 = struct.unpack(bo + "HI", tiff[2:8])
    if magic != 42:
        raise ExifError(f"EXIF TIFF header has magic {magic}, expected 42")
    out = {}
    sub = _read_ifd(tiff, bo, ifd0, out)
    if sub is not None:
        _read_ifd(tiff, bo, sub, out)
    return out


def _read_ifd(tiff: bytes, bo: str, offset: int, out: dict) -> int | None:
    """Read one IFD at ``offset`` into ``out``; returns the Exif sub-IFD offset if it has one."""
    if offset + 2 > len(tiff):
        raise ExifError(f"EXIF directory offset {offset} lies outside the {len(tiff)}-byte block")
    (count,) = struct.unpack(bo + "H", tiff[offset:offset + 2])
    if offset + 2 + 12 * count > len(tiff):
        raise ExifError(f"EXIF directory at {offset} with {count} entries runs past the block")
    sub = None
    for k in range(count):
        entry = tiff[offset + 2 + 12 * k: offset + 14 + 12 * k]
        tag, typ, n = struct.unpack(bo + "HHI", entry[:8])
        if tag == EXIF_IFD_POINTER:
            (sub,) = struct.unpack(bo + "I", entry[8:12])
            continue
        if tag not in TAGS or typ not in _TYPES or n == 0:
            continue
        code, size = _TYPES[typ]
        nbytes = size * n
        if nbytes <= 4:
            raw = entry[8:8 + nbytes]
        else:
            (ptr,) = struct.unpack(bo + "I", entry[8:12])
            if ptr + nbytes > len(tiff):
                raise ExifError(f"EXIF tag {TAGS[tag]} points outside the block "
                                f"({ptr}+{nbytes} > {len(tiff)})")
            raw = tiff[ptr:ptr + nbytes]
        out[TAGS[tag]] = _value(raw, bo, typ, code, n)
    return sub


def _value(raw: bytes, bo: str, typ: int, code: str, n: int):
    """The first value of a field (RATIONALs as float, nan for x/0), ASCII as str."""
    if typ == 2:
        return raw.split(b"\x00", 1)[0].decode("ascii", errors="replace").strip()
    if typ in (5, 10):
        num, den = struct.unpack(bo + code, raw[:8])
        return num / den if den else float("nan")
    (v,) = struct.unpack(bo + code, raw[:struct.calcsize(code)])
    return int(v)


# ---------------------------------------------------------------- focal length

@dataclass(frozen=True)
class FocalEstimate:
    """A focal length in pixels along the stored raster's u axis, and where it came from.

    ``source``: "FocalLength+FocalPlaneXResolution" or "FocalLengthIn35mmFilm".
    ``sigma_px``: a one-sigma allowance for how loose that source is (see
    :func:`focal_from_exif`).  ``detail``: the numbers used, for printing.
    """

    focal_px: float
    sigma_px: float
    source: str
    detail: str


# One-sigma relative allowances.  The 35 mm equivalent is an integer number of mm (26 mm:
# +-2 %), and makers differ on whether they match the diagonal or the width of the film
# frame (3 % apart at 4:3), so 5 %.  The focal-plane resolution is the sensor's pixel pitch,
# but FocalLength is the nominal lens value (focus breathing, rounding), so 3 %.
SIGMA_35MM = 0.05
SIGMA_FOCAL_PLANE = 0.03


def focal_from_35mm(f35_mm: float, width: int, height: int) -> float:
    """Focal length (px) from a 35 mm-equivalent focal length (mm) on the diagonal:
    f_px = f35 * sqrt(w^2 + h^2) / sqrt(36^2 + 24^2)."""
    return f35_mm * math.hypot(width, height) / FILM_DIAGONAL_MM


def focal_estimates(info: JpegInfo) -> list[FocalEstimate]:
    """Every focal length (px, along the stored raster's u axis) the EXIF tags allow, best first.

    FocalLength x FocalPlaneXResolution comes first when present: it is the lens's focal
    length over the actual pixel pitch along the stored rows.  The resolution refers to the
    image as recorded (PixelXDimension, the stored width whatever the orientation tag says),
    so it is scaled if the JPEG was resized since.
    """
    ex = info.exif
    out = []
    w, h = info.width, info.height
    f_mm = ex.get("FocalLength")
    unit = RESOLUTION_UNIT_MM.get(ex.get("FocalPlaneResolutionUnit", 2))
    res = ex.get("FocalPlaneXResolution")
    if _good(f_mm) and _good(res) and unit is not None:
        px_per_mm = res / unit
        scale = 1.0
        recorded_w = ex.get("PixelXDimension")
        if isinstance(recorded_w, int) and recorded_w > 0 and recorded_w != info.width:
            scale = info.width / recorded_w          # resized after EXIF was written
        f_px = f_mm * px_per_mm * scale
        detail = f"FocalLength {f_mm:g} mm x {px_per_mm:.6g} px/mm"
        if scale != 1.0:
            detail += f" x {scale:.6g} (resized from {recorded_w} px)"
        out.append(FocalEstimate(f_px, SIGMA_FOCAL_PLANE * f_px,
                                 "FocalLength+FocalPlaneXResolution", detail))
    f35 = ex.get("FocalLengthIn35mmFilm")
    if _good(f35):
        f_px = focal_from_35mm(f35, w, h)
        out.append(FocalEstimate(f_px, SIGMA_35MM * f_px, "FocalLengthIn35mmFilm",
                                 f"{f35:g} mm (35 mm equivalent) x {math.hypot(w, h):.1f} px / "
                                 f"{FILM_DIAGONAL_MM:.2f} mm diagonal"))
    return out


def _good(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0
