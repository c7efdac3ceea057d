"""The lamp database: which lamp ID hangs where.

One SQLite file, one schema, written by ``tools/provision.py`` and ``vlp db import``
and read by the receiver.  Positions are in metres in the world frame (right-handed,
z up); every lamp is a disc of ``radius_m`` metres facing down.  Optionally, per lamp, how
well that is known: ``survey_sigma_m`` (1 sigma per axis of the position) and
``tilt_sigma_deg`` (1 sigma per component of the face's tilt from level, degrees as a
surveyor writes it; the receiver converts); None means the
receiver's default (receiver.pose.InstallationPrior: a tape-measure survey, fixtures within
about a degree).  A spirit level or laser survey that did better should say so: with two
lamps the focal length, and so the height, is only as good as the lamps' tilt is known.

    with LampDB("lamps.db") as db:
        lamp = db.get(17)              # UnknownLampError (a KeyError) if not there
        lamp.position_m                # numpy array [x, y, z], metres

Invariants the database keeps, whoever writes it:

* one row per ID (0..255, the OOK frame carries 8 bits);
* no two lamps closer than ``POSITION_TOLERANCE_M`` (1 cm): two IDs at one fixture
  mean a survey or provisioning mistake, and the receiver could not tell which lamp it
  sees.  A write that would break either rule is refused with ``ConflictError`` unless
  the caller passes ``force=True``, which *replaces* the conflicting rows (the usual
  case: a lamp was swapped for a new one) and reports them.

Every write is one ``BEGIN IMMEDIATE`` transaction, so several provisioning stations
can share a file: WAL journalling lets readers run during a write, and the busy
timeout makes a second writer wait instead of failing.  The schema version is
``PRAGMA user_version``; a file from a newer vlp is refused with ``SchemaError``
rather than misread, and a version 1 file (no uncertainty columns) is upgraded in place
when it is opened for writing (read as it is otherwise).

Readers open the file read-only (``create=False``): they never create, upgrade or change
it.  A new file appears only with its first committed write: ``write_transaction`` builds
it under a temporary name and links it into place after the COMMIT, so a provisioning run
that fails leaves no empty database behind; creators of one new file take turns (a flock on
its directory), and the next writer removes what a killed one left, once provably stale.
A path that is not a regular file (a FIFO, /dev/null) is refused by name.

Errors are named: a damaged file raises ``CorruptDatabaseError``, a row written around vlp
that is not a valid lamp ``BadRowError``, a full disk or read-only directory a LampDBError
that says so; every read path (``get``, ``all``, ``in``, ``len``) raises them, never a bare
sqlite3 error.  Numbers in CSV files are plain ASCII decimals within physical ranges
(``parse_decimal``); text (labels, firmware versions) holds no control characters, and is
written to CSV formula-safe (see ``write_csv``).
"""
from __future__ import annotations

import csv
import fcntl
import functools
import io
import itertools
import math
import os
import re
import secrets
import sqlite3
import stat
import struct
import sys
import time
import urllib.parse
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterable, Iterator, TextIO

import numpy as np

SCHEMA_VERSION = 2
ID_MIN, ID_MAX = 0, 255
POSITION_TOLERANCE_M = 0.01
# Long enough for another station to finish a provisioning run (a few seconds of
# serial I/O inside its transaction, see tools/provision.py).
BUSY_TIMEOUT_S = 30.0
# A creator's temporary file (see write_transaction) is removed as stale only when it has
# not changed for this long *and* no process holds an SQLite lock on it: SQLite's own test
# for a hot journal, plus an age for the instants in which a live creator that takes no
# creation lock (an older vlp) holds no SQLite lock (from creating the empty file until
# its write transaction begins: SQLite locks a file only inside a transaction).
STALE_TEMPORARY_S = 60.0
# Physical ranges: a number outside them is a typo or a unit mix-up (mm for m), not a lamp.
POSITION_LIMIT_M = 10_000.0         # |x|, |y|, |z|: 10 km around the origin
RADIUS_MAX_M = 10.0
RADIUS_MIN_M = 1e-4                 # a tenth of a millimetre: below it a radius is a typo (1e-300)
SURVEY_SIGMA_MAX_M = 10.0
TILT_SIGMA_MAX_DEG = 90.0
MAX_REPORTED_ERRORS = 20            # bad CSV rows listed in a message; the rest are counted

CSV_REQUIRED = ("id", "x", "y", "z", "radius")
CSV_OPTIONAL = ("label", "provisioned_at", "firmware_version", "survey_sigma_m", "tilt_sigma_deg")
CSV_COLUMNS = CSV_REQUIRED + CSV_OPTIONAL

_SCHEMA = f"""
CREATE TABLE lamps (
    id               INTEGER PRIMARY KEY CHECK (id BETWEEN {ID_MIN} AND {ID_MAX}),
    x                REAL NOT NULL,  -- metres, world frame (right-handed, z up)
    y                REAL NOT NULL,
    z                REAL NOT NULL,
    radius_m         REAL NOT NULL CHECK (radius_m > 0),
    label            TEXT NOT NULL DEFAULT '',
    provisioned_at   TEXT,           -- UTC ISO 8601; NULL if never provisioned by tools/provision.py
    firmware_version TEXT,           -- as the lamp reported it, e.g. 1.0.0
    {{uncertainty}}
);
"""
# Added in version 2; NULL: the receiver's default installation prior.
_UNCERTAINTY_COLUMNS = (
    "survey_sigma_m REAL CHECK (survey_sigma_m IS NULL OR survey_sigma_m >= 0)",   # per axis, m
    "tilt_sigma_deg REAL CHECK (tilt_sigma_deg IS NULL OR tilt_sigma_deg >= 0)",   # per component
)
_SCHEMA = _SCHEMA.replace("{uncertainty}", ",\n    ".join(_UNCERTAINTY_COLUMNS))


class LampDBError(Exception):
    """Base of every error this module raises on purpose."""


class SchemaError(LampDBError):
    """The file is not a lamp database this version of vlp can read."""


class CorruptDatabaseError(SchemaError):
    """The file is damaged: SQLite finds a malformed page, or no SQLite header at all.
    Not a KeyError: a reader must not take a lamp on a damaged page for an unknown lamp."""


class BadRowError(LampDBError):
    """Rows of the file are not valid lamps (written around vlp, e.g. with the sqlite3 shell)."""


class UnknownLampError(LampDBError, KeyError):
    """No lamp with this ID in the database."""

    def __init__(self, lamp_id: int, path: str | Path):
        super().__init__(lamp_id)
        self.lamp_id = lamp_id
        self.path = str(path)

    def __str__(self) -> str:  # KeyError would print only repr(lamp_id)
        return f"lamp {self.lamp_id} is not in the lamp database {self.path}"


@dataclass(frozen=True)
class Conflict:
    """An existing lamp that a new one collides with."""

    existing: "Lamp"
    reason: str          # "id" or "position"

    def describe(self) -> str:
        e = self.existing
        if self.reason == "id":
            return f"lamp ID {e.id} is already in the database at {format_position(e.position_m)}"
        return (f"lamp {e.id} is already at {format_position(e.position_m)} "
                f"(within {POSITION_TOLERANCE_M * 100:g} cm)")


class ConflictError(LampDBError):
    """A write would duplicate an ID or a position; nothing was written."""

    def __init__(self, conflicts: list[Conflict], hint: str = "use --force to replace"):
        self.conflicts = conflicts
        super().__init__("; ".join(c.describe() for c in conflicts) + f" ({hint})")


class CSVError(LampDBError, ValueError):
    """A CSV file has bad rows; ``errors`` holds (line number, message) for each."""

    def __init__(self, path: str, errors: list[tuple[int, str]]):
        self.path = path
        self.errors = errors
        super().__init__(f"{len(errors)} bad row(s), nothing imported:\n" + format_errors(path, errors))


class CSVConflictError(CSVError):
    """CSV rows collide with lamps already in the database (IDs or positions)."""


class CSVSourceError(LampDBError):
    """The CSV source cannot be read at all (missing, a directory, no permission)."""


def format_errors(path: str, errors: list[tuple[int, str]]) -> str:
    """``path:line: message`` lines for the first MAX_REPORTED_ERRORS errors, then a count:
    a file of 100,000 bad rows is one screen, not 100,000 lines."""
    lines = [f"{path}:{line}: {msg}" for line, msg in errors[:MAX_REPORTED_ERRORS]]
    if len(errors) > MAX_REPORTED_ERRORS:
        lines.append(f"... and {len(errors) - MAX_REPORTED_ERRORS} more")
    return "\n".join(lines)


def format_position(p) -> str:
    """``(x, y, z) m`` with millimetre resolution, for messages."""
    return "(" + ", ".join(f"{float(v):.3f}" for v in p) + ") m"


def utc_now_iso() -> str:
    """The current UTC time as ISO 8601 with seconds, e.g. 2026-12-14T01:50:00Z."""
    return datetime.now(timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")


# -- text and numbers -------------------------------------------------------------------

# Unicode category Cc: the C0 controls, DEL and the C1 controls (U+0080..U+009F; \x9b is
# a terminal's CSI as ESC [ is).  None of them belongs in a one-line label.  Nor do the
# line and paragraph separators (U+2028, U+2029), the bidirectional embeddings, overrides
# and isolates, which make a printed line read other than it is stored ("Trojan Source",
# U+202A..U+202E, U+2066..U+2069), or a lone surrogate (an undecodable byte of a command
# line argument; SQLite cannot store it).
_CONTROL = re.compile("[\x00-\x1f\x7f-\x9f\u2028\u2029\u202a-\u202e\u2066-\u2069\ud800-\udfff]")


def has_control_characters(text: str) -> bool:
    return _CONTROL.search(text) is not None


def escape_controls(text: str) -> str:
    """``text`` with every control character written as Python writes it (``\\x1b``,
    ``\\n``): text that did not pass vlp's checks must not drive a terminal."""
    return _CONTROL.sub(lambda m: repr(m.group())[1:-1], text)


# ASCII decimal only.  Python's float() and int() also take "1_000", " 7", Arabic-Indic
# and full-width digits, "nan" and "infinity": a typo would quietly become a number.
_DECIMAL = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_ID_TEXT = re.compile(r"[0-9]{1,10}")       # bounded: int() of 5000 digits is an error of its own


def parse_decimal(text: str, what: str) -> float:
    """A finite number written in ASCII decimal (``2.75``, ``-1.5e-3``, ``+2.``); ValueError
    naming ``what`` and the text otherwise."""
    if not _DECIMAL.fullmatch(text):
        raise ValueError(f"{what} {text!r} is not a number (write ASCII decimal, e.g. 2.75 or -1.5e-3)")
    value = float(text)
    if not math.isfinite(value):            # 1e999
        raise ValueError(f"{what} {text!r} is not a finite number")
    return value


def parse_lamp_id(text: str) -> int:
    """A lamp ID written in ASCII digits, 0..255; ValueError otherwise."""
    if not _ID_TEXT.fullmatch(text) or int(text) > ID_MAX:
        raise ValueError(f"id {text!r} is not an integer {ID_MIN}..{ID_MAX}")
    return int(text)


# What each number may be: (check, wording).  validate() and the CSV reader share them, so
# a lamp from any source (CSV, provision.py, a row read back) obeys one set of ranges.
LIMITS = {
    "position": (lambda v: abs(v) <= POSITION_LIMIT_M,
                 f"within +-{POSITION_LIMIT_M:g} m (10 km) of the origin"),
    "radius": (lambda v: RADIUS_MIN_M <= v <= RADIUS_MAX_M,
               f"a positive number of metres, from {RADIUS_MIN_M:g} up to {RADIUS_MAX_M:g}"),
    "survey_sigma_m": (lambda v: 0 <= v <= SURVEY_SIGMA_MAX_M,
                       f"empty or a non-negative number of metres up to {SURVEY_SIGMA_MAX_M:g}"),
    "tilt_sigma_deg": (lambda v: 0 <= v <= TILT_SIGMA_MAX_DEG,
                       f"empty or a non-negative number of degrees up to {TILT_SIGMA_MAX_DEG:g}"),
}


@dataclass(frozen=True, eq=False)
class Lamp:
    """One lamp: ``position_m`` is [x, y, z] in metres, world frame; ``radius_m`` in metres."""

    id: int
    position_m: np.ndarray
    radius_m: float
    label: str = ""
    provisioned_at: str | None = None
    firmware_version: str | None = None
    survey_sigma_m: float | None = None      # 1 sigma per axis of position_m; None: default
    tilt_sigma_deg: float | None = None      # 1 sigma per tilt component, degrees; None: default

    def __post_init__(self):
        pos = np.array(self.position_m, dtype=float).reshape(-1)
        if pos.shape != (3,):
            raise ValueError(f"position_m must be 3 numbers [x, y, z], got {self.position_m!r}")
        pos.setflags(write=False)   # the dataclass is frozen; so is its array
        object.__setattr__(self, "position_m", pos)
        object.__setattr__(self, "radius_m", float(self.radius_m))
        # Labels are one line of text; outer whitespace is never meaningful (and a CSV
        # reader strips it), so it is dropped here and the CSV round trip is exact.
        object.__setattr__(self, "label", (self.label or "").strip())
        for name in ("survey_sigma_m", "tilt_sigma_deg"):
            v = getattr(self, name)
            if v is not None and not isinstance(v, bool) and isinstance(v, (int, float, np.integer, np.floating)):
                object.__setattr__(self, name, float(v))
        validate(self)

    def __eq__(self, other) -> bool:
        if not isinstance(other, Lamp):
            return NotImplemented
        return (self.id == other.id and np.array_equal(self.position_m, other.position_m)
                and self.radius_m == other.radius_m and self.label == other.label
                and self.provisioned_at == other.provisioned_at
                and self.firmware_version == other.firmware_version
                and self.survey_sigma_m == other.survey_sigma_m and self.tilt_sigma_deg == other.tilt_sigma_deg)

    def __repr__(self) -> str:
        return (f"Lamp(id={self.id}, position_m={self.position_m.tolist()}, radius_m={self.radius_m}, "
                f"label={self.label!r}, provisioned_at={self.provisioned_at!r}, "
                f"firmware_version={self.firmware_version!r}, survey_sigma_m={self.survey_sigma_m!r}, "
                f"tilt_sigma_deg={self.tilt_sigma_deg!r})")


def validate(lamp: Lamp) -> None:
    """Raise ValueError with a specific message if a lamp's fields are out of range."""
    if isinstance(lamp.id, bool) or not isinstance(lamp.id, (int, np.integer)):
        raise ValueError(f"lamp ID must be an integer, got {lamp.id!r}")
    if not ID_MIN <= lamp.id <= ID_MAX:
        raise ValueError(f"lamp ID must be {ID_MIN}..{ID_MAX}, got {lamp.id}")
    if not np.all(np.isfinite(lamp.position_m)):
        raise ValueError(f"position must be finite, got {lamp.position_m.tolist()}")
    ok, wording = LIMITS["position"]
    if not all(ok(v) for v in lamp.position_m):
        raise ValueError(f"position must be {wording} on every axis, got {lamp.position_m.tolist()}")
    ok, wording = LIMITS["radius"]
    if not (math.isfinite(lamp.radius_m) and ok(lamp.radius_m)):
        raise ValueError(f"radius must be {wording}, got {lamp.radius_m!r}")
    if not isinstance(lamp.label, str) or has_control_characters(lamp.label):
        raise ValueError(f"label must be one line of text without control characters, got {lamp.label!r}")
    if lamp.firmware_version is not None and (not isinstance(lamp.firmware_version, str)
                                              or has_control_characters(lamp.firmware_version)):
        raise ValueError(f"firmware_version must be text without control characters, "
                         f"got {lamp.firmware_version!r}")
    for name in ("survey_sigma_m", "tilt_sigma_deg"):
        v = getattr(lamp, name)
        ok, wording = LIMITS[name]
        if v is not None and not (isinstance(v, float) and math.isfinite(v) and ok(v)):
            raise ValueError(f"{name} must be {wording}, got {v!r}")
    if lamp.provisioned_at is not None:
        try:
            when = datetime.fromisoformat(lamp.provisioned_at)
        except (TypeError, ValueError):
            when = None
        if when is None or when.utcoffset() is None:
            raise ValueError(f"provisioned_at must be an ISO 8601 time with its UTC offset, "
                             f"e.g. 2026-12-14T01:50:00Z; got {lamp.provisioned_at!r}")


# -- conflicts --------------------------------------------------------------------------------

def _distance(a, b) -> float:
    """Euclidean distance in metres (not per axis: 8 mm along x and y is 11.3 mm)."""
    return math.dist([float(v) for v in a], [float(v) for v in b])


def find_conflicts(lamp: Lamp, others: Iterable[Lamp]) -> list[Conflict]:
    """The lamps in ``others`` that share ``lamp``'s ID or sit within 1 cm of it."""
    out = []
    for o in others:
        if o.id == lamp.id:
            out.append(Conflict(o, "id"))
        elif _distance(o.position_m, lamp.position_m) < POSITION_TOLERANCE_M:
            out.append(Conflict(o, "position"))
    return out


class _PositionIndex:
    """Items by cell of a POSITION_TOLERANCE_M grid.  Everything closer than the tolerance
    to a point lies in the point's cell or one of the 26 around it, so a check is a few
    dict lookups instead of a pass over every lamp: a 100,000-row CSV is checked in O(n)."""

    def __init__(self):
        self._cells: dict[tuple[int, int, int], list[tuple[np.ndarray, object]]] = {}

    @staticmethod
    def _cell(p) -> tuple[int, int, int]:
        return tuple(math.floor(float(v) / POSITION_TOLERANCE_M) for v in p)

    def add(self, position, item) -> None:
        self._cells.setdefault(self._cell(position), []).append((position, item))

    def near(self, position) -> list:
        """The items closer than POSITION_TOLERANCE_M (Euclidean) to ``position``, in the
        order they were added."""
        cx, cy, cz = self._cell(position)
        found = []
        for dx, dy, dz in itertools.product((-1, 0, 1), repeat=3):
            for p, item in self._cells.get((cx + dx, cy + dy, cz + dz), ()):
                if _distance(p, position) < POSITION_TOLERANCE_M:
                    found.append(item)
        return found


def _indexed_conflicts(lamp: Lamp, by_id: dict[int, Lamp], index: _PositionIndex) -> list[Conflict]:
    """find_conflicts against lamps held in a dict by ID and a _PositionIndex of them."""
    out = [Conflict(by_id[lamp.id], "id")] if lamp.id in by_id else []
    near = sorted((o for o in index.near(lamp.position_m) if o.id != lamp.id), key=lambda o: o.id)
    return out + [Conflict(o, "position") for o in near]


# -- the database -----------------------------------------------------------------------------

_COLUMNS = "id, x, y, z, radius_m, label, provisioned_at, firmware_version, survey_sigma_m, tilt_sigma_deg"
# A version 1 file read without upgrading it (a reader never writes): no uncertainty columns.
_COLUMNS_V1 = "id, x, y, z, radius_m, label, provisioned_at, firmware_version, NULL, NULL"


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _row_to_lamp(row, path) -> Lamp:
    """A Lamp from a row; BadRowError naming the lamp if the row is not a valid one.

    SQLite keeps whatever was written around vlp (a REAL column holds the text 'abc' as
    text), so types are checked here.  Control characters in the text fields are escaped
    rather than refused: the lamp stays usable for the receiver, and nothing printed can
    drive a terminal."""
    lamp_id = row[0]
    try:
        for name, v in zip(("x", "y", "z", "radius_m"), row[1:5]):
            if not _is_number(v):
                raise ValueError(f"{name} is {v!r}, not a number")
        for name, v in (("survey_sigma_m", row[8]), ("tilt_sigma_deg", row[9])):
            if v is not None and not _is_number(v):
                raise ValueError(f"{name} is {v!r}, not a number")
        for name, v in (("label", row[5]), ("provisioned_at", row[6]), ("firmware_version", row[7])):
            if v is not None and not isinstance(v, str):
                raise ValueError(f"{name} is {v!r}, not text")
        return Lamp(id=lamp_id, position_m=(row[1], row[2], row[3]), radius_m=row[4],
                    label=escape_controls(row[5] or ""), provisioned_at=row[6],
                    firmware_version=None if row[7] is None else escape_controls(row[7]),
                    survey_sigma_m=row[8], tilt_sigma_deg=row[9])
    except ValueError as e:
        raise BadRowError(f"{path}: the row of lamp {lamp_id} is not a valid lamp: {e} "
                          f"(written around vlp? correct or delete it with the sqlite3 shell)") from None


def _sqlite_errors(method):
    """Turn the sqlite3 errors of a LampDB method into the specific LampDBError."""
    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        try:
            return method(self, *args, **kwargs)
        except (sqlite3.Error, UnicodeDecodeError) as e:
            raise self._error(e) from e
    return wrapper


def _create_empty(path: Path, *, named: Path | None = None) -> bool:
    """Create ``path`` as an empty file (the umask applies, as for any new file); False if
    it exists already.  Done here rather than by SQLite for the errno: SQLite says only
    "unable to open database file" for a read-only or missing directory.  Errors name
    ``named`` (the database a temporary file is for), else ``path``."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    except FileExistsError:
        return False
    except FileNotFoundError:
        raise LampDBError(f"cannot create the lamp database {named or path}: the directory "
                          f"{path.parent} does not exist") from None
    except OSError as e:
        raise LampDBError(f"cannot create the lamp database {named or path}: {e.strerror} "
                          f"(is the directory {path.parent} read-only?)") from None
    os.close(fd)
    return True


def _remove(path: Path) -> None:
    for p in (path, Path(f"{path}-wal"), Path(f"{path}-shm"), Path(f"{path}-journal")):
        try:
            p.unlink()
        except FileNotFoundError:
            pass


class LampDB:
    """A lamp database file.

    ``create=True`` (writers): the file is created with the current schema if it does not
    exist, and a version 1 file is upgraded.  ``create=False`` (readers: the receiver,
    ``vlp db list``): the file must exist and is opened read-only, so a reader never
    creates, upgrades or changes it.  ``readonly`` overrides that choice.
    Use as a context manager, or call ``close()``.
    """

    def __init__(self, path: str | Path, *, create: bool = True, readonly: bool | None = None,
                 busy_timeout_s: float = BUSY_TIMEOUT_S):
        self.path = Path(path)
        self.readonly = (not create) if readonly is None else readonly
        create = create and not self.readonly
        self.busy_timeout_s = busy_timeout_s
        self._columns = _COLUMNS
        if not create and not self.path.exists():
            if self.path.is_symlink():
                try:
                    os.stat(self.path)
                except OSError as e:        # a loop, or a link to a missing file
                    raise LampDBError(f"{self.path} is a symbolic link that cannot be followed: "
                                      f"{e.strerror}") from None
            raise LampDBError(f"no lamp database at {self.path} (create one with "
                              f"`vlp db import LAMPS.csv` or tools/provision.py set-id --at)")
        if self.path.is_dir():
            raise LampDBError(f"{self.path} is a directory, not a lamp database")
        if self.path.exists() and not self.path.is_file():
            # SQLite would call a FIFO or /dev/null a "disk I/O error": name what it is.
            kind = {stat.S_IFCHR: "a character device", stat.S_IFBLK: "a block device",
                    stat.S_IFIFO: "a FIFO", stat.S_IFSOCK: "a socket"}.get(
                stat.S_IFMT(os.stat(self.path).st_mode), "not a regular file")
            raise LampDBError(f"{self.path} is {kind}, not a lamp database file")
        # (through a dangling symlink: its target is created, as SQLite itself would)
        created = create and _create_empty(Path(os.path.realpath(self.path)))
        try:
            self._conn = self._connect(immutable=False)
            try:
                self._open()
            except sqlite3.OperationalError as e:
                if not (self.readonly and "unable to open" in str(e) and self._on_read_only_medium()):
                    raise
                # A WAL file on a read-only medium: SQLite cannot create the -shm file it
                # needs, but nobody can write the file either, so it may be read as immutable.
                self._conn.close()
                self._conn = self._connect(immutable=True)
                self._open()
        except (sqlite3.Error, UnicodeDecodeError) as e:
            self._close_quietly()
            if created:       # nobody else can have a row in it: the schema was never committed
                _remove(Path(os.path.realpath(self.path)))
            raise self._error(e, opening=True) from e
        except BaseException:
            self._close_quietly()
            if created:
                _remove(Path(os.path.realpath(self.path)))
            raise

    def _connect(self, *, immutable: bool) -> sqlite3.Connection:
        # A URI, so that SQLite never creates a file itself (mode=rw).  Readers use mode=rw
        # too, with query_only: a mode=ro connection to a WAL file leaves -wal and -shm
        # files behind (it may not delete them), a read-write one removes them on close.
        # isolation_level=None: no implicit transactions, we open them ourselves.
        mode = "mode=ro&immutable=1" if immutable else "mode=rw"
        # From the file name's bytes: a name that is not UTF-8 is a valid file name too.
        uri = f"file:{urllib.parse.quote(os.fsencode(self.path.absolute()))}?{mode}"
        try:
            return sqlite3.connect(uri, uri=True, timeout=self.busy_timeout_s, isolation_level=None)
        except sqlite3.Error as e:
            raise self._error(e, opening=True) from e

    def _open(self) -> None:
        if self.readonly:
            self._conn.execute("PRAGMA query_only = ON")
        self._conn.execute(f"PRAGMA busy_timeout = {int(self.busy_timeout_s * 1000)}")
        self._init_schema()

    def _on_read_only_medium(self) -> bool:
        return not os.access(self.path.parent, os.W_OK) and not os.access(self.path, os.W_OK)

    def _close_quietly(self) -> None:
        conn = getattr(self, "_conn", None)
        if conn is not None:
            conn.close()

    # -- errors --------------------------------------------------------------------------

    def _error(self, e: Exception, *, opening: bool = False) -> LampDBError:
        """The LampDBError that says what an sqlite3 error means for this file."""
        msg = str(e)
        if isinstance(e, UnicodeDecodeError):       # SQLite text must be UTF-8: damaged bytes
            return CorruptDatabaseError(f"{self.path} is corrupt: text in it is not UTF-8 ({msg})")
        if "malformed" in msg:
            return CorruptDatabaseError(f"{self.path} is corrupt (SQLite: {msg}); restore it from a "
                                        f"backup, or rebuild it with `vlp db import`")
        if "file is not a database" in msg:
            return CorruptDatabaseError(f"{self.path} is corrupt or not a lamp database at all "
                                        f"(SQLite: {msg})")
        if "no such table" in msg or "no such column" in msg:
            return SchemaError(f"{self.path} lacks part of the lamp database schema (SQLite: {msg}); "
                               f"the file is damaged")
        if "database or disk is full" in msg:
            return LampDBError(f"cannot write {self.path}: the disk is full (SQLite: {msg}); "
                               f"nothing was written")
        if "readonly database" in msg:
            return LampDBError(f"cannot write {self.path}: the file or its directory is read-only "
                               f"(SQLite: {msg}); nothing was written")
        if "unable to open database file" in msg:
            return LampDBError(self._why_unopenable(msg))
        if "disk I/O error" in msg:
            return LampDBError(f"{self.path}: disk I/O error (SQLite: {msg}): the disk may be full "
                               f"or failing")
        if opening:
            return SchemaError(f"{self.path} is not a lamp database: {msg}")
        return LampDBError(f"{self.path}: {msg}")

    def _why_unopenable(self, msg: str) -> str:
        path, parent = self.path, self.path.parent
        if not parent.is_dir():
            return f"cannot open {path}: the directory {parent} does not exist"
        if path.exists() and not os.access(path, os.R_OK):
            return f"cannot read {path}: no permission"
        if not os.access(parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
            return (f"cannot {'read' if self.readonly else 'write'} {path}: the file or its directory "
                    f"is read-only, and SQLite must create its -wal and -shm files next to it "
                    f"(SQLite: {msg})")
        return f"cannot open {path} (SQLite: {msg})"

    # -- setup ---------------------------------------------------------------------------

    def _init_schema(self) -> None:
        version = self._conn.execute("PRAGMA user_version").fetchone()[0]
        if version == 0 and self.readonly:
            self._refuse_unversioned()
        if version == 0:
            # Creating happens in a write transaction so that two processes opening a new
            # file at once don't both create the table.
            with self._write() as c:
                version = c.execute("PRAGMA user_version").fetchone()[0]
                if version == 0:
                    tables = c.execute("SELECT name FROM sqlite_master WHERE type='table'").fetchall()
                    if tables:
                        raise SchemaError(
                            f"{self.path} is an SQLite file but not a lamp database "
                            f"(tables {', '.join(t[0] for t in tables)}, no schema version)")
                    c.execute(_SCHEMA)   # not executescript: it would COMMIT
                    c.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
                    version = SCHEMA_VERSION
        if version == 1 and self.readonly:
            self._columns = _COLUMNS_V1          # read as it is; the next writer upgrades it
        elif version == 1:
            with self._write() as c:
                if c.execute("PRAGMA user_version").fetchone()[0] == 1:   # not upgraded meanwhile
                    for column in _UNCERTAINTY_COLUMNS:
                        c.execute(f"ALTER TABLE lamps ADD COLUMN {column}")
                    c.execute("PRAGMA user_version = 2")
            version = 2
        if version > SCHEMA_VERSION:
            raise SchemaError(
                f"{self.path} has lamp database schema version {version}, but this vlp only "
                f"knows version {SCHEMA_VERSION}; upgrade vlp to use this file")
        if version not in (1, SCHEMA_VERSION):
            raise SchemaError(f"{self.path} has unknown lamp database schema version {version}")
        if not self._conn.execute("SELECT 1 FROM sqlite_master WHERE type='table' AND name='lamps'").fetchone():
            raise SchemaError(f"{self.path} has lamp database schema version {version} but no lamps "
                              f"table: the file is damaged (restore it from a backup, or rebuild it "
                              f"with `vlp db import`)")
        if not self.readonly:
            # WAL: readers (the receiver) don't block on a provisioning write.  It is a
            # property of the file, so setting it again is a no-op.
            # (A file system without shared memory keeps the old journal mode: still correct,
            # only readers then wait for writers.)
            self._conn.execute("PRAGMA journal_mode = WAL")

    def _refuse_unversioned(self) -> None:
        """A reader's answer to a file without a schema version (a writer would create the
        schema in an empty one)."""
        tables = [t[0] for t in self._conn.execute("SELECT name FROM sqlite_master WHERE type='table'")]
        if tables:
            raise SchemaError(f"{self.path} is an SQLite file but not a lamp database "
                              f"(tables {', '.join(tables)}, no schema version)")
        size = self.path.stat().st_size
        if size == 0:
            raise SchemaError(f"{self.path} is empty (0 bytes): not a lamp database")
        raise SchemaError(f"{self.path} is an empty SQLite file: not a lamp database")

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        """One write transaction: BEGIN IMMEDIATE takes the write lock up front, so the
        checks made inside it still hold when we commit.  Inside an open transaction it
        joins that one."""
        if self.readonly:
            raise LampDBError(f"{self.path} was opened read-only; nothing was written")
        if self._conn.in_transaction:
            yield self._conn
            return
        try:
            self._conn.execute("BEGIN IMMEDIATE")
        except sqlite3.OperationalError as e:
            if "locked" not in str(e) and "busy" not in str(e):
                raise self._error(e) from e
            # After the busy timeout: another writer held the lock all along.
            raise LampDBError(f"cannot write {self.path}: {e} (another program kept it "
                              f"locked for more than {self.busy_timeout_s:g} s)") from e
        try:
            yield self._conn
        except BaseException:
            self._rollback()
            raise
        try:
            self._conn.execute("COMMIT")
        except sqlite3.Error as e:
            self._rollback()
            raise self._error(e) from e

    def _rollback(self) -> None:
        # SQLite may have rolled back already (after SQLITE_FULL, for one): only if needed,
        # and never hiding the error that got us here.
        if self._conn.in_transaction:
            try:
                self._conn.execute("ROLLBACK")
            except sqlite3.Error:
                pass

    def transaction(self):
        """A write transaction (a context manager) for callers that must do something
        between the conflict check and the write: tools/provision.py programs the lamp
        inside it, so no other writer can take the ID or position meanwhile.  ``add``
        and ``check_conflicts`` called inside join it; an exception rolls it back."""
        return self._write()

    def close(self) -> None:
        self._conn.close()

    def __enter__(self) -> "LampDB":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- reading -------------------------------------------------------------------------

    @_sqlite_errors
    def get(self, lamp_id: int) -> Lamp:
        """The lamp with this ID; raises UnknownLampError (a KeyError) if there is none,
        CorruptDatabaseError or BadRowError if it cannot be read."""
        row = self._conn.execute(f"SELECT {self._columns} FROM lamps WHERE id = ?",
                                 (int(lamp_id),)).fetchone()
        if row is None:
            raise UnknownLampError(int(lamp_id), self.path)
        return _row_to_lamp(row, self.path)

    @_sqlite_errors
    def all(self) -> list[Lamp]:
        """All lamps, by ascending ID; BadRowError naming every row that is not a valid lamp."""
        lamps, bad = [], []
        for row in self._conn.execute(f"SELECT {self._columns} FROM lamps ORDER BY id"):
            try:
                lamps.append(_row_to_lamp(row, self.path))
            except BadRowError as e:
                bad.append(str(e))
        if bad:
            more = f"\n... and {len(bad) - MAX_REPORTED_ERRORS} more" if len(bad) > MAX_REPORTED_ERRORS else ""
            raise BadRowError("\n".join(bad[:MAX_REPORTED_ERRORS]) + more)
        return lamps

    @_sqlite_errors
    def __len__(self) -> int:
        return self._conn.execute("SELECT COUNT(*) FROM lamps").fetchone()[0]

    @_sqlite_errors
    def __contains__(self, lamp_id: int) -> bool:
        return self._conn.execute("SELECT 1 FROM lamps WHERE id = ?", (int(lamp_id),)).fetchone() is not None

    def check_conflicts(self, lamp: Lamp) -> list[Conflict]:
        """Existing lamps with ``lamp``'s ID or within 1 cm of its position."""
        return find_conflicts(lamp, self.all())

    # -- writing -------------------------------------------------------------------------

    @_sqlite_errors
    def add(self, lamp: Lamp, *, force: bool = False) -> list[Lamp]:
        """Insert ``lamp`` in one transaction (or in the open ``transaction()``).

        Raises ConflictError, writing nothing, if its ID exists or another lamp is within
        1 cm; with ``force`` the conflicting lamps are deleted first.  Returns the lamps
        that were replaced.
        """
        with self._write():
            return self._add(lamp, force)

    def _add(self, lamp: Lamp, force: bool) -> list[Lamp]:
        conflicts = self.check_conflicts(lamp)
        if conflicts and not force:
            raise ConflictError(conflicts)
        replaced = [c.existing for c in conflicts]
        for old in replaced:
            self._conn.execute("DELETE FROM lamps WHERE id = ?", (old.id,))
        self._insert(lamp)
        return replaced

    def _insert(self, lamp: Lamp) -> None:
        x, y, z = (float(v) for v in lamp.position_m)
        self._conn.execute(
            f"INSERT INTO lamps ({_COLUMNS}) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (int(lamp.id), x, y, z, lamp.radius_m, lamp.label, lamp.provisioned_at,
             lamp.firmware_version, lamp.survey_sigma_m, lamp.tilt_sigma_deg))

    @_sqlite_errors
    def remove(self, lamp_id: int) -> Lamp:
        """Delete one lamp and return it; UnknownLampError if it isn't there."""
        with self._write():
            lamp = self.get(lamp_id)
            self._conn.execute("DELETE FROM lamps WHERE id = ?", (int(lamp_id),))
            return lamp

    # -- CSV -----------------------------------------------------------------------------

    def import_csv(self, source: str | Path | TextIO, *, force: bool = False) -> "ImportResult":
        """Add the lamps of a CSV file, all or nothing.

        Columns (header row required, any order): ``id,x,y,z,radius`` in metres, and
        optionally ``label``, ``provisioned_at``, ``firmware_version``.  Every bad row is
        reported by its line number in one CSVError and nothing is written.  Rows that
        collide with lamps already in the database are errors too unless ``force``, which
        replaces those lamps.
        """
        name, text = read_source(source)
        rows = parse_csv(text, name)            # CSVError for bad syntax/values/in-file dups
        return self.import_rows(rows, name, force=force)

    @_sqlite_errors
    def import_rows(self, rows: list[tuple[int, Lamp]], name: str = "<csv>", *,
                    force: bool = False) -> "ImportResult":
        """Add the (line number, Lamp) rows of ``parse_csv`` in one transaction; rows that
        collide with lamps in the database raise CSVConflictError (nothing written)
        unless ``force``, which replaces those lamps."""
        with self._write():
            existing = self.all()
            by_id = {lamp.id: lamp for lamp in existing}
            index = _PositionIndex()
            for lamp in existing:
                index.add(lamp.position_m, lamp)
            errors, replaced = [], {}
            for line, lamp in rows:
                conflicts = _indexed_conflicts(lamp, by_id, index)
                if conflicts and not force:
                    errors.append((line, "; ".join(c.describe() for c in conflicts)
                                   + " (use --force to replace)"))
                for c in conflicts:
                    replaced[c.existing.id] = c.existing
            if errors:
                raise CSVConflictError(name, errors)
            for old in replaced.values():
                self._conn.execute("DELETE FROM lamps WHERE id = ?", (old.id,))
            for _, lamp in rows:
                self._insert(lamp)
        return ImportResult(added=[lamp for _, lamp in rows], replaced=list(replaced.values()))

    def export_csv(self, out: TextIO) -> int:
        """Write all lamps as CSV (``CSV_COLUMNS``; floats written exactly); returns the count."""
        lamps = self.all()
        write_csv(lamps, out)
        return len(lamps)


@contextmanager
def write_transaction(path: str | Path, *, busy_timeout_s: float = BUSY_TIMEOUT_S,
                      force: bool = False) -> Iterator[LampDB]:
    """A LampDB in one write transaction, for a writer that may fail before it commits
    (tools/provision.py programs a lamp inside it): a file that did not exist appears
    only if the transaction commits, with its rows.

    An existing file is opened and written as with ``LampDB(path).transaction()``.  A new
    one is built under a temporary name next to ``path`` and linked into place after the
    COMMIT (os.link: it fails rather than replace a file), so no run that fails leaves an
    empty database behind.

    Creators of the same new file take turns: each holds an exclusive flock on the
    directory from before its temporary file exists until it is linked (or removed), so a
    second provisioning station waits, then finds the file and checks its conflicts
    against the first one's rows, before it touches its lamp.  Where the directory cannot
    be locked (NFS without lock support: flock fails with ENOLCK or EOPNOTSUPP) creators
    do not wait for each other, and the merge below keeps the rules.

    Every writer of ``path`` removes the ``.NAME.XXXXXXXX.new`` files that creators killed
    mid-write (``kill -9``, a power cut) left, once they are provably stale
    (``_is_stale_temporary``): a live creator's file, even one of an older vlp that takes
    no creation lock, is never touched.  Readers leave them: they change no file.

    If a program that does not take that lock (an older vlp, the sqlite3 shell) created
    ``path`` meanwhile, the new rows are added to that file in one transaction, conflicts
    checked: ConflictError if any, nothing written there, unless ``force``, which
    replaces those lamps as ``add(force=True)`` does."""
    path = Path(path)
    if os.path.lexists(path):
        with _creation_lock(path, busy_timeout_s, wait=False) as locked:
            if locked:                    # a creator holding it cleans up for itself
                _remove_stale_temporaries(path)
        with LampDB(path, busy_timeout_s=busy_timeout_s) as db, db.transaction():
            yield db
        return
    with _creation_lock(path, busy_timeout_s):
        _remove_stale_temporaries(path)
        if os.path.lexists(path):         # created by the station we waited for
            with LampDB(path, busy_timeout_s=busy_timeout_s) as db, db.transaction():
                yield db
            return
        tmp = None
        try:
            # Inside the try: a Ctrl-C or SIGTERM (KeyboardInterrupt) right after the file
            # appears must still remove it.
            tmp = _new_temporary(path)
            with LampDB(tmp, busy_timeout_s=busy_timeout_s) as new:
                with new.transaction():
                    yield new
                rows = new.all()
            # Closed: its WAL is checkpointed into the file and removed.
            try:
                os.link(tmp, path)
            except FileExistsError:
                with LampDB(path, busy_timeout_s=busy_timeout_s) as db, db.transaction():
                    for lamp in rows:
                        db.add(lamp, force=force)
            except OSError as e:
                raise LampDBError(f"cannot create the lamp database {path}: {e.strerror}") from None
        finally:
            if tmp is not None:
                _remove(tmp)


@contextmanager
def _creation_lock(path: Path, timeout_s: float, *, wait: bool = True) -> Iterator[bool]:
    """Hold an exclusive flock on ``path``'s directory (True), waiting up to ``timeout_s``
    as SQLite waits for its own lock; False where the directory cannot be locked (not
    readable, a file system without flock): creation then relies on the merge.  With
    ``wait=False``, False at once if another creator holds it."""
    try:
        fd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        yield False
        return
    try:
        deadline = time.monotonic() + timeout_s
        locked = True
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if not wait:
                    locked = False
                    break
                if time.monotonic() >= deadline:
                    raise LampDBError(f"cannot create {path}: another program has been creating a lamp "
                                      f"database in {path.parent} for more than {timeout_s:g} s") from None
                time.sleep(0.05)
            except OSError:
                locked = False
                break
        yield locked
    finally:
        os.close(fd)      # releases the flock


def _temporary_name(path: Path) -> re.Pattern:
    return re.compile(rf"\.{re.escape(path.name)}\.[0-9a-f]{{8}}\.new")


def _remove_stale_temporaries(path: Path) -> None:
    """Remove what creators of ``path`` that died left behind: the temporary files that
    ``_is_stale_temporary`` proves stale, with their -wal and -shm."""
    pattern = _temporary_name(path)
    try:
        names = os.listdir(path.parent)
    except OSError:
        return
    for name in names:
        tmp = path.parent / name
        if pattern.fullmatch(name) and _is_stale_temporary(tmp, time.time()):
            _remove(tmp)


def _is_stale_temporary(tmp: Path, now_s: float) -> bool:
    """True if no creator can still be using ``tmp``: none of its files (itself, -wal,
    -shm) changed in the last STALE_TEMPORARY_S seconds (``now_s``: Unix time, s) and no
    process holds a lock on any of them.  Whatever cannot be checked counts as in use.

    The age is checked first, so a fresh file is never even opened: closing a file
    releases every POSIX lock this process holds on it, SQLite's included."""
    files = [tmp, Path(f"{tmp}-wal"), Path(f"{tmp}-shm")]
    for f in files:
        try:
            if os.stat(f).st_mtime > now_s - STALE_TEMPORARY_S:
                return False
        except FileNotFoundError:
            continue
        except OSError:
            return False
    return not any(_locked_by_anyone(f) for f in files)


# struct flock on Linux: short l_type, short l_whence, off_t l_start, off_t l_len, pid_t l_pid.
_FLOCK = struct.Struct("hhqqi4x")


def _locked_by_anyone(path: Path) -> bool:
    """Whether any process, this one included, holds a POSIX or OFD lock on ``path`` (as an
    SQLite connection does on its database and -shm files while it has them open): an
    F_OFD_GETLK query for a write lock on the whole file.  True where that cannot be
    asked (not Linux, a file system without locks): unknown counts as in use."""
    if not sys.platform.startswith("linux") or not hasattr(fcntl, "F_OFD_GETLK"):
        return True
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return False
    except OSError:
        return True
    try:
        answer = fcntl.fcntl(fd, fcntl.F_OFD_GETLK, _FLOCK.pack(fcntl.F_WRLCK, os.SEEK_SET, 0, 0, 0))
        return _FLOCK.unpack(answer)[0] != fcntl.F_UNLCK
    except OSError:
        return True
    finally:
        os.close(fd)


def _new_temporary(path: Path) -> Path:
    """A new empty file next to ``path`` (same directory: os.link needs one file system)."""
    for _ in range(100):
        tmp = path.parent / f".{path.name}.{secrets.token_hex(4)}.new"
        try:
            if _create_empty(tmp, named=path):
                return tmp
        except KeyboardInterrupt:       # between creating the file and handing it over
            _remove(tmp)
            raise
    raise LampDBError(f"cannot create a temporary file next to {path}")


@dataclass
class ImportResult:
    added: list[Lamp] = field(default_factory=list)
    replaced: list[Lamp] = field(default_factory=list)


# -- CSV --------------------------------------------------------------------------------------

# A spreadsheet runs a cell that starts with one of these as a formula ("CSV injection"),
# so text cells that start with one are written with a leading apostrophe, the usual
# "this is text" marker, which is stripped again on import.  A text that itself starts
# with an apostrophe gets one more, so the round trip is exact.
_FORMULA_START = "=+-@\t\r"


def _csv_text_out(text: str) -> str:
    return "'" + text if text and text[0] in _FORMULA_START + "'" else text


def _csv_text_in(cell: str) -> str:
    return cell[1:] if len(cell) >= 2 and cell[0] == "'" and cell[1] in _FORMULA_START + "'" else cell


def write_csv(lamps: Iterable[Lamp], out: TextIO) -> None:
    """Lamps as CSV with the columns ``CSV_COLUMNS`` that ``import_csv`` reads back.

    Numbers are written exactly (repr); text cells (label, firmware_version) that start
    with = + - @ or ' get a leading ' so that a spreadsheet does not run them as formulas;
    ``parse_csv`` removes it again."""
    w = csv.writer(out, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for lamp in lamps:
        # repr() of a float is the shortest text that reads back to the same float.
        w.writerow([lamp.id, *(repr(float(v)) for v in lamp.position_m), repr(lamp.radius_m),
                    _csv_text_out(lamp.label), lamp.provisioned_at or "",
                    _csv_text_out(lamp.firmware_version or ""),
                    "" if lamp.survey_sigma_m is None else repr(lamp.survey_sigma_m),
                    "" if lamp.tilt_sigma_deg is None else repr(lamp.tilt_sigma_deg)])


def read_source(source) -> tuple[str, str]:
    """(name, text) of a CSV source: a path (a file, a FIFO, /dev/fd/N from a shell's
    ``<(...)``) or an open file such as sys.stdin, read as bytes and decoded as UTF-8 with
    an optional byte-order mark (spreadsheets like to write one).  CSVSourceError if it
    cannot be read, CSVError (with the line) if it is not UTF-8."""
    if hasattr(source, "read"):
        name = getattr(source, "name", "<csv>")
        data = source.buffer.read() if hasattr(source, "buffer") else source.read()
        if isinstance(data, str):
            return name, data.removeprefix("\ufeff")
        return name, _decode(data, name)
    path = Path(source)
    if path.is_dir():
        raise CSVSourceError(f"{path} is a directory, not a CSV file")
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise CSVSourceError(f"no such CSV file: {path}") from None
    except OSError as e:
        raise CSVSourceError(f"cannot read {path}: {e.strerror}") from None
    return str(path), _decode(data, str(path))


def _decode(data: bytes, name: str) -> str:
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise CSVError(name, [(data[:e.start].count(b"\n") + 1, "not UTF-8 text")]) from None


def _csv_number(text: str, column: str, limit: str) -> float:
    value = parse_decimal(text, column)
    ok, wording = LIMITS[limit]
    if not ok(value):
        raise ValueError(f"{column} must be {wording}, got {text!r}")
    return value


def _optional_number(text: str | None, column: str) -> float | None:
    return None if not text else _csv_number(text, column, column)


def _csv_records(reader, name: str, errors: list):
    """(first line, cells) of each record; a record the csv module cannot read (a field
    over its size limit) ends the file with a CSVError, the errors so far included."""
    while True:
        first = reader.line_num + 1
        try:
            row = next(reader)
        except StopIteration:
            return
        except csv.Error as e:
            if "field larger than field limit" in str(e):
                why = f"a field is longer than {csv.field_size_limit()} characters"
            else:
                why = f"not valid CSV: {e}"
            raise CSVError(name, errors + [(first, why + " (the rest of the file was not read)")]) from None
        yield first, row


def parse_csv(text: str, name: str = "<csv>") -> list[tuple[int, Lamp]]:
    """(line number, Lamp) for every data row of a lamp CSV; CSVError listing all bad rows.

    A row's line number is its first line (a quoted field may span several)."""
    reader = csv.reader(io.StringIO(text.removeprefix("\ufeff")))
    errors: list[tuple[int, str]] = []
    records = _csv_records(reader, name, errors)
    header, header_line = None, 0
    for line, row in records:
        if any(cell.strip() for cell in row):
            header, header_line = [c.strip().lower() for c in row], line
            break
    if header is None:
        raise CSVError(name, [(1, "empty file: expected a header row " + ",".join(CSV_REQUIRED))])
    missing = [c for c in CSV_REQUIRED if c not in header]
    unknown = [c for c in header if c not in CSV_COLUMNS]
    dup_cols = sorted({c for c in header if header.count(c) > 1})
    problems = []
    if missing:
        problems.append("missing column(s) " + ", ".join(missing))
    if unknown:
        problems.append("unknown column(s) " + ", ".join(repr(c) for c in unknown)
                        + " (known: " + ",".join(CSV_COLUMNS) + ")")
    if dup_cols:
        problems.append("repeated column(s) " + ", ".join(dup_cols))
    if problems:
        raise CSVError(name, [(header_line, "header: " + "; ".join(problems))])

    # Trailing optional fields may be left off (e.g. no label on this row).
    n_needed = max(i for i, c in enumerate(header) if c in CSV_REQUIRED) + 1
    rows: list[tuple[int, Lamp]] = []
    line_of_id: dict[int, int] = {}
    index = _PositionIndex()
    for line, row in records:
        if not any(cell.strip() for cell in row):
            continue
        if not n_needed <= len(row) <= len(header):
            errors.append((line, f"expected {len(header)} fields ({','.join(header)}), got {len(row)}"))
            continue
        f = {k: v.strip() for k, v in zip(header, row)}
        try:
            lamp_id = parse_lamp_id(f["id"])
            xyz = [_csv_number(f[k], k, "position") for k in ("x", "y", "z")]
            radius = _csv_number(f["radius"], "radius", "radius")
            survey = _optional_number(f.get("survey_sigma_m"), "survey_sigma_m")
            tilt = _optional_number(f.get("tilt_sigma_deg"), "tilt_sigma_deg")
            # Before the Lamp is built (the costly part): in a big file of repeated rows
            # nearly every row fails here.
            if lamp_id in line_of_id:
                errors.append((line, f"same ID as line {line_of_id[lamp_id]} (lamp {lamp_id})"))
                continue
            fw = _csv_text_in(f.get("firmware_version", ""))
            lamp = Lamp(id=lamp_id, position_m=xyz, radius_m=radius,
                        label=_csv_text_in(f.get("label", "")),
                        provisioned_at=f.get("provisioned_at") or None,
                        firmware_version=fw or None, survey_sigma_m=survey, tilt_sigma_deg=tilt)
        except ValueError as e:
            errors.append((line, str(e)))
            continue
        near = index.near(lamp.position_m)
        if near:
            other_line, other = min(near, key=lambda item: item[0])
            errors.append((line, f"same position (within 1 cm) as line {other_line} (lamp {other.id})"))
            continue
        line_of_id[lamp.id] = line
        index.add(lamp.position_m, (line, lamp))
        rows.append((line, lamp))
    if errors:
        raise CSVError(name, errors)
    return rows
