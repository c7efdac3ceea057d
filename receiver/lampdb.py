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
on opening.
"""
from __future__ import annotations

import csv
import io
import math
import re
import sqlite3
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
        lines = [f"{path}:{line}: {msg}" for line, msg in errors]
        super().__init__(f"{len(errors)} bad row(s), nothing imported:\n" + "\n".join(lines))


class CSVConflictError(CSVError):
    """CSV rows collide with lamps already in the database (IDs or positions)."""


def format_position(p) -> str:
    """``(x, y, z) m`` with millimetre resolution, for messages."""
    return "(" + ", ".join(f"{float(v):.3f}" for v in p) + ") m"


def utc_now_iso() -> str:
    """The current UTC time as ISO 8601 with seconds, e.g. 2026-12-14T01:50:00Z."""
    return datetime.now(timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")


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
    if not (math.isfinite(lamp.radius_m) and lamp.radius_m > 0):
        raise ValueError(f"radius must be a positive number of metres, got {lamp.radius_m!r}")
    if not isinstance(lamp.label, str) or any(ord(c) < 0x20 or ord(c) == 0x7F for c in lamp.label):
        raise ValueError(f"label must be one line of text without control characters, got {lamp.label!r}")
    for name, unit in (("survey_sigma_m", "metres"), ("tilt_sigma_deg", "degrees")):
        v = getattr(lamp, name)
        if v is not None and not (isinstance(v, float) and math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be empty or a non-negative number of {unit}, got {v!r}")
    if lamp.provisioned_at is not None:
        try:
            when = datetime.fromisoformat(lamp.provisioned_at)
        except (TypeError, ValueError):
            when = None
        if when is None or when.utcoffset() is None:
            raise ValueError(f"provisioned_at must be an ISO 8601 time with its UTC offset, "
                             f"e.g. 2026-12-14T01:50:00Z; got {lamp.provisioned_at!r}")


def find_conflicts(lamp: Lamp, others: Iterable[Lamp]) -> list[Conflict]:
    """The lamps in ``others`` that share ``lamp``'s ID or sit within 1 cm of it."""
    out = []
    for o in others:
        if o.id == lamp.id:
            out.append(Conflict(o, "id"))
        elif np.linalg.norm(o.position_m - lamp.position_m) < POSITION_TOLERANCE_M:
            out.append(Conflict(o, "position"))
    return out


_COLUMNS = "id, x, y, z, radius_m, label, provisioned_at, firmware_version, survey_sigma_m, tilt_sigma_deg"


def _row_to_lamp(row) -> Lamp:
    return Lamp(id=row[0], position_m=(row[1], row[2], row[3]), radius_m=row[4],
                label=row[5], provisioned_at=row[6], firmware_version=row[7], survey_sigma_m=row[8],
                tilt_sigma_deg=row[9])


class LampDB:
    """A lamp database file.  Created with the current schema if it does not exist.

    Use as a context manager, or call ``close()``.
    """

    def __init__(self, path: str | Path, *, create: bool = True,
                 busy_timeout_s: float = BUSY_TIMEOUT_S):
        self.path = Path(path)
        self.busy_timeout_s = busy_timeout_s
        if not create and not self.path.exists():
            raise LampDBError(f"no lamp database at {self.path} (create one with "
                              f"`vlp db import LAMPS.csv` or tools/provision.py set-id --at)")
        try:
            # isolation_level=None: no implicit transactions, we open them ourselves.
            self._conn = sqlite3.connect(str(self.path), timeout=busy_timeout_s,
                                         isolation_level=None)
        except sqlite3.Error as e:
            raise LampDBError(f"cannot open lamp database {self.path}: {e}") from e
        try:
            self._conn.execute(f"PRAGMA busy_timeout = {int(busy_timeout_s * 1000)}")
            self._init_schema()
        except sqlite3.DatabaseError as e:
            self._conn.close()
            raise SchemaError(f"{self.path} is not a lamp database: {e}") from e
        except BaseException:
            self._conn.close()
            raise

    # -- setup ---------------------------------------------------------------------------

    def _init_schema(self) -> None:
        version = self._conn.execute("PRAGMA user_version").fetchone()[0]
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
        if version == 1:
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
        if version != SCHEMA_VERSION:
            raise SchemaError(f"{self.path} has unknown lamp database schema version {version}")
        # WAL: readers (the receiver) don't block on a provisioning write.  It is a
        # property of the file, so setting it again is a no-op.
        # (A file system without shared memory keeps the old journal mode: still correct,
        # only readers then wait for writers.)
        self._conn.execute("PRAGMA journal_mode = WAL")

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        """One write transaction: BEGIN IMMEDIATE takes the write lock up front, so the
        checks made inside it still hold when we commit.  Inside an open transaction it
        joins that one."""
        if self._conn.in_transaction:
            yield self._conn
            return
        try:
            self._conn.execute("BEGIN IMMEDIATE")
        except sqlite3.OperationalError as e:
            # After the busy timeout: another writer held the lock all along.
            raise LampDBError(f"cannot write {self.path}: {e} (another program kept it "
                              f"locked for more than {self.busy_timeout_s:g} s)") from e
        try:
            yield self._conn
        except BaseException:
            self._conn.execute("ROLLBACK")
            raise
        else:
            self._conn.execute("COMMIT")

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

    def get(self, lamp_id: int) -> Lamp:
        """The lamp with this ID; raises UnknownLampError (a KeyError) if there is none."""
        row = self._conn.execute(f"SELECT {_COLUMNS} FROM lamps WHERE id = ?",
                                 (int(lamp_id),)).fetchone()
        if row is None:
            raise UnknownLampError(int(lamp_id), self.path)
        return _row_to_lamp(row)

    def all(self) -> list[Lamp]:
        """All lamps, by ascending ID."""
        return [_row_to_lamp(r) for r in
                self._conn.execute(f"SELECT {_COLUMNS} FROM lamps ORDER BY id")]

    def __len__(self) -> int:
        return self._conn.execute("SELECT COUNT(*) FROM lamps").fetchone()[0]

    def __contains__(self, lamp_id: int) -> bool:
        return self._conn.execute("SELECT 1 FROM lamps WHERE id = ?", (int(lamp_id),)).fetchone() is not None

    def check_conflicts(self, lamp: Lamp) -> list[Conflict]:
        """Existing lamps with ``lamp``'s ID or within 1 cm of its position."""
        return find_conflicts(lamp, self.all())

    # -- writing -------------------------------------------------------------------------

    def add(self, lamp: Lamp, *, force: bool = False) -> list[Lamp]:
        """Insert ``lamp`` in one transaction (or in the open ``transaction()``).

        Raises ConflictError, writing nothing, if its ID exists or another lamp is within
        1 cm; with ``force`` the conflicting lamps are deleted first.  Returns the lamps
        that were replaced.
        """
        if self._conn.in_transaction:
            return self._add(lamp, force)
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

    def import_rows(self, rows: list[tuple[int, Lamp]], name: str = "<csv>", *,
                    force: bool = False) -> "ImportResult":
        """Add the (line number, Lamp) rows of ``parse_csv`` in one transaction; rows that
        collide with lamps in the database raise CSVConflictError (nothing written)
        unless ``force``, which replaces those lamps."""
        with self._write():
            existing = self.all()
            errors, replaced = [], {}
            for line, lamp in rows:
                conflicts = find_conflicts(lamp, existing)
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


@dataclass
class ImportResult:
    added: list[Lamp] = field(default_factory=list)
    replaced: list[Lamp] = field(default_factory=list)


def write_csv(lamps: Iterable[Lamp], out: TextIO) -> None:
    """Lamps as CSV with the columns ``CSV_COLUMNS`` that ``import_csv`` reads back."""
    w = csv.writer(out, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for lamp in lamps:
        # repr() of a float is the shortest text that reads back to the same float.
        w.writerow([lamp.id, *(repr(float(v)) for v in lamp.position_m), repr(lamp.radius_m),
                    lamp.label, lamp.provisioned_at or "", lamp.firmware_version or "",
                    "" if lamp.survey_sigma_m is None else repr(lamp.survey_sigma_m),
                    "" if lamp.tilt_sigma_deg is None else repr(lamp.tilt_sigma_deg)])


def read_source(source) -> tuple[str, str]:
    if hasattr(source, "read"):
        return getattr(source, "name", "<csv>"), source.read()
    path = Path(source)
    try:
        # utf-8-sig: spreadsheets like to start CSV files with a byte-order mark.
        return str(path), path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise LampDBError(f"no such CSV file: {path}") from None
    except UnicodeDecodeError as e:
        raise CSVError(str(path), [(path.read_bytes()[:e.start].count(b"\n") + 1,
                                    "not UTF-8 text")]) from None
    except OSError as e:
        raise LampDBError(f"cannot read {path}: {e.strerror}") from None


def _number(text: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"{what} {text!r} is not a number") from None
    if not math.isfinite(v):
        raise ValueError(f"{what} {text!r} is not a finite number")
    return v


def _optional_number(text: str | None, what: str) -> float | None:
    return None if not text else _number(text, what)


def parse_csv(text: str, name: str = "<csv>") -> list[tuple[int, Lamp]]:
    """(line number, Lamp) for every data row of a lamp CSV; CSVError listing all bad rows."""
    reader = csv.reader(io.StringIO(text))
    header, header_line = None, 0
    for row in reader:
        if any(cell.strip() for cell in row):
            header, header_line = [c.strip().lower() for c in row], reader.line_num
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

    errors: list[tuple[int, str]] = []
    rows: list[tuple[int, Lamp]] = []
    for row in reader:
        line = reader.line_num
        if not any(cell.strip() for cell in row):
            continue
        # Trailing optional fields may be left off (e.g. no label on this row).
        n_needed = max(i for i, c in enumerate(header) if c in CSV_REQUIRED) + 1
        if not n_needed <= len(row) <= len(header):
            errors.append((line, f"expected {len(header)} fields ({','.join(header)}), got {len(row)}"))
            continue
        f = {k: v.strip() for k, v in zip(header, row)}
        try:
            if not re.fullmatch(r"[0-9]+", f["id"]):
                raise ValueError(f"id {f['id']!r} is not an integer {ID_MIN}..{ID_MAX}")
            lamp = Lamp(id=int(f["id"]),
                        position_m=[_number(f[k], k) for k in ("x", "y", "z")],
                        radius_m=_number(f["radius"], "radius"),
                        label=f.get("label", ""),
                        provisioned_at=f.get("provisioned_at") or None,
                        firmware_version=f.get("firmware_version") or None,
                        survey_sigma_m=_optional_number(f.get("survey_sigma_m"), "survey_sigma_m"),
                        tilt_sigma_deg=_optional_number(f.get("tilt_sigma_deg"), "tilt_sigma_deg"))
        except ValueError as e:
            errors.append((line, str(e)))
            continue
        for other_line, other in rows:
            c = find_conflicts(lamp, [other])
            if c:
                what = "ID" if c[0].reason == "id" else "position (within 1 cm)"
                errors.append((line, f"same {what} as line {other_line} (lamp {other.id})"))
                break
        else:
            rows.append((line, lamp))
    if errors:
        raise CSVError(name, errors)
    return rows
