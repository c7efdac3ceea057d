"""`vlp db`: import, export and list the lamp database (receiver/lampdb.py).

    vlp db import lamps.csv [--force]     add lamps from CSV (all or nothing)
    vlp db export [OUT.csv]               write all lamps as CSV (stdout without OUT, or -)
    vlp db list                           print a table of the lamps
    ... --db PATH                         the database file (default lamps.db)
"""
from __future__ import annotations

import argparse
import os
import secrets
import stat
import sys
from pathlib import Path

from receiver import lampdb

EXIT_OK = 0
EXIT_WRITE = 1        # the export cannot be written (as `vlp camera`, `vlp simulate`)
EXIT_USAGE = 2        # argparse
EXIT_BAD_INPUT = 3    # CSV file missing, unreadable or with bad rows
EXIT_CONFLICT = 7     # same numbers as tools/provision.py
EXIT_DB = 8
EXIT_INTERRUPTED = 130

EPILOG = f"""\
CSV columns (header row required, any order): {",".join(lampdb.CSV_REQUIRED)}, in metres
(world frame, right-handed, z up; radius of the lamp disc), and optionally
{",".join(lampdb.CSV_OPTIONAL)} (survey_sigma_m: 1-sigma per axis of the position, m;
tilt_sigma_deg: 1-sigma per component of the fixture's tilt from level; empty: the receiver's
defaults, 3 mm and 0.5 deg).
Import is all or nothing: every bad row is reported with its line number and the
database is left unchanged.  A lamp ID that is already in the database, or a position
within {lampdb.POSITION_TOLERANCE_M * 100:g} cm of another lamp, is refused unless --force, which replaces those lamps.
Numbers are plain ASCII decimals (no 1_000, no other digits than 0-9): positions within
+-{lampdb.POSITION_LIMIT_M:g} m, {lampdb.RADIUS_MIN_M:g} <= radius <= {lampdb.RADIUS_MAX_M:g} m.  Text (label, firmware_version) may not hold
control characters.  The first {lampdb.MAX_REPORTED_ERRORS} bad rows are listed, the rest counted.
A CSV source may be a file, a FIFO or a shell's <(...); "-" is standard input.

Export writes OUT.csv atomically (a temporary file renamed over it; a symlink's target is
written and keeps its permissions); it refuses to replace anything that is not a regular
file (a device, a FIFO, a directory): use standard output for those (vlp db export > OUT).
Text cells that start with = + - @ or ' are written with a leading ' so that a spreadsheet
does not run them as formulas; import removes it again, so the round trip is exact.
list and export open the database read-only: they never create or change a file.  import
also removes what a creator of the database that was killed mid-write left beside it
(.NAME.XXXXXXXX.new and its -wal, -shm), once no process holds it and it is a minute old.

exit codes:
  0  success
  1  the export cannot be written: OUT is not a regular file, its directory does not
     exist, the disk is full, no permission (an existing OUT is left unchanged)
  2  usage error
  3  bad input: CSV file missing, unreadable, not UTF-8, or with bad rows (nothing imported)
  7  conflict with lamps already in the database (nothing imported; see --force)
  8  the database cannot be used: missing for export/list, not a lamp database, corrupt,
     a row that is not a valid lamp, written by a newer vlp, read-only, or the disk is full
130  interrupted (Ctrl-C): nothing imported, an existing OUT left as it was
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EPILOG
    # --db is accepted before or after the action; SUPPRESS keeps the action's parser
    # from overwriting a value given before it.
    parser.add_argument("--db", default="lamps.db", metavar="PATH",
                        help="lamp database file (default: %(default)s)")
    db_opt = dict(default=argparse.SUPPRESS, metavar="PATH",
                  help="lamp database file (default: lamps.db)")
    actions = parser.add_subparsers(dest="db_action", required=True, metavar="ACTION")

    p = actions.add_parser("import", help="add lamps from a CSV file (all or nothing)",
                           epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("csv", metavar="LAMPS.csv", help="CSV file, or - for standard input")
    p.add_argument("--force", action="store_true",
                   help="replace lamps with the same ID or within 1 cm instead of refusing")
    p.add_argument("--db", **db_opt)

    p = actions.add_parser("export", help="write all lamps as CSV", epilog=EPILOG,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", nargs="?", metavar="OUT.csv", help="output file (default or -: standard output)")
    p.add_argument("--db", **db_opt)

    p = actions.add_parser("list", help="print a table of the lamps", epilog=EPILOG,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--db", **db_opt)


def _err(msg: str) -> None:
    print(f"vlp db: error: {msg}", file=sys.stderr)


def run(args) -> int:
    # A file name that is not UTF-8 (--db $'\xff.db': os.fsdecode's surrogates) prints escaped,
    # as Python prints it on stderr, rather than as a UnicodeEncodeError after the import.
    if hasattr(sys.stdout, "reconfigure"):
        sys.stdout.reconfigure(errors="backslashreplace")
    try:
        if args.db_action == "import":
            return _import(args)
        if args.db_action == "export":
            return _export(args)
        return _list(args)
    except (lampdb.CSVError, lampdb.CSVSourceError) as e:
        _err(str(e))
        return EXIT_BAD_INPUT
    except lampdb.ConflictError as e:       # rows of a file another program created meanwhile
        _err(f"{e}; nothing imported")
        return EXIT_CONFLICT
    except KeyboardInterrupt:
        _err("interrupted; nothing imported or exported")
        return EXIT_INTERRUPTED
    except lampdb.LampDBError as e:
        _err(str(e))
        return EXIT_DB


def _import(args) -> int:
    # A path is read whatever it is (a file, a FIFO, /dev/fd/N from <(...)); "-" is stdin.
    source = sys.stdin if args.csv == "-" else Path(args.csv)
    # Check the whole file before the database is even opened (or created).
    name, text = lampdb.read_source(source)
    rows = lampdb.parse_csv(text, name)
    # A new database file appears only if the import commits; a conflict rolls it back.
    try:
        with lampdb.write_transaction(args.db, force=args.force) as db:
            result = db.import_rows(rows, name, force=args.force)
            count = len(db)
    except lampdb.CSVConflictError as e:
        _err(str(e))
        return EXIT_CONFLICT
    for old in result.replaced:
        print(f"replaced lamp {old.id} at {lampdb.format_position(old.position_m)}"
              + (f" ({lampdb.escape_controls(old.label)})" if old.label else ""))
    print(f"imported {len(result.added)} lamp(s) into {args.db}; it now holds {count}")
    return EXIT_OK


class ExportError(Exception):
    """The export target cannot be written (EXIT_WRITE); nothing was changed."""


_KINDS = {stat.S_IFCHR: "a character device", stat.S_IFBLK: "a block device", stat.S_IFIFO: "a FIFO",
          stat.S_IFDIR: "a directory", stat.S_IFSOCK: "a socket"}


def _export(args) -> int:
    with lampdb.LampDB(args.db, readonly=True) as db:
        lamps = db.all()
    if args.out in (None, "-"):           # "-" is standard output, as it is stdin for import
        return _export_to_stdout(lamps)
    out = Path(args.out)
    try:
        _write_atomically(out, lambda f: lampdb.write_csv(lamps, f))
    except ExportError as e:
        _err(str(e))
        return EXIT_WRITE
    print(f"exported {len(lamps)} lamp(s) from {args.db} to {out}", file=sys.stderr)
    return EXIT_OK


def _export_to_stdout(lamps) -> int:
    try:
        lampdb.write_csv(lamps, sys.stdout)
        sys.stdout.flush()
    except OSError as e:
        _err(f"cannot write the CSV to standard output: {e.strerror}")
        _drop_stdout()
        return EXIT_WRITE
    return EXIT_OK


def _drop_stdout() -> None:
    """Point file descriptor 1 at /dev/null: what is still buffered for a full disk or a
    closed pipe would fail again at exit, with a traceback-like "Exception ignored"."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):   # no real file descriptor (a test's capture)
        pass


def _export_target(out: Path) -> tuple[Path, os.stat_result | None]:
    """The file to write for OUT and its stat (None if new).  A symlink is followed: the
    link stays and its target gets the CSV.  Anything but a regular file is refused, and
    never replaced: renaming over /dev/full would replace the device node with a file."""
    target = Path(os.path.realpath(out))
    try:
        st = os.stat(target)
    except FileNotFoundError:
        st = None
    except OSError as e:
        raise ExportError(f"cannot write {out}: {e.strerror}") from None
    if st is not None and not stat.S_ISREG(st.st_mode):
        kind = _KINDS.get(stat.S_IFMT(st.st_mode), "not a file")
        hint = "" if stat.S_ISDIR(st.st_mode) else \
            f"; to write the CSV into it, use standard output: vlp db export > {out}"
        raise ExportError(f"{out} is not a regular file ({kind}); refusing to replace it{hint}")
    if not target.parent.is_dir():
        raise ExportError(f"cannot write {out}: the directory {target.parent} does not exist")
    return target, st


def _write_atomically(out: Path, write) -> None:
    """Write OUT through ``write(file)`` into a temporary file next to its target, then
    rename it over the target: a failed export never leaves a half-written OUT in place
    of a good old one.  The new file keeps an existing target's permission bits (and
    owner, where allowed); a new target gets the usual mode (0666 less the umask)."""
    target, st = _export_target(out)
    before = f"{out} is unchanged" if st is not None else f"{out} was not created"
    try:
        tmp = target.parent / f".{target.name}.{secrets.token_hex(4)}.tmp"
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666 if st is None else 0o600)
    except OSError as e:
        raise ExportError(f"cannot write {out}: {e.strerror} (in {target.parent}); {before}") from None
    try:
        if st is not None:
            os.fchmod(fd, stat.S_IMODE(st.st_mode))
            try:
                os.fchown(fd, st.st_uid, st.st_gid)
            except PermissionError:
                pass                        # not ours to give away: it stays the writer's
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise ExportError(f"cannot write {out}: {e.strerror}; {before}") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _list(args) -> int:
    with lampdb.LampDB(args.db, readonly=True) as db:
        lamps = db.all()
    if not lamps:
        print(f"no lamps in {args.db}")
        return EXIT_OK
    print(f"{'id':>3}  {'x/m':>8} {'y/m':>8} {'z/m':>8}  {'radius/m':>8}  {'survey/mm':>9} {'tilt/deg':>8}  "
          f"{'provisioned_at':<20}  {'fw':<8}  label")
    # Text is printed with its control characters escaped (\x1b): LampDB escapes them in
    # rows written around vlp already, this keeps any other Lamp off the terminal's controls.
    clean = lampdb.escape_controls
    for lamp in lamps:
        x, y, z = lamp.position_m
        survey = "-" if lamp.survey_sigma_m is None else f"{lamp.survey_sigma_m * 1e3:.2f}"
        tilt = "-" if lamp.tilt_sigma_deg is None else f"{lamp.tilt_sigma_deg:.3f}"
        print(f"{lamp.id:>3}  {x:8.3f} {y:8.3f} {z:8.3f}  {lamp.radius_m:8.4f}  {survey:>9} {tilt:>8}  "
              f"{clean(lamp.provisioned_at or '-'):<20}  {clean(lamp.firmware_version or '-'):<8}  "
              f"{clean(lamp.label)}")
    print(f"{len(lamps)} lamp(s) in {args.db}")
    return EXIT_OK
