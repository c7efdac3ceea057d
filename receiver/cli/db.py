"""`vlp db`: import, export and list the lamp database (receiver/lampdb.py).

    vlp db import lamps.csv [--force]     add lamps from CSV (all or nothing)
    vlp db export [OUT.csv]               write all lamps as CSV (stdout without OUT)
    vlp db list                           print a table of the lamps
    ... --db PATH                         the database file (default lamps.db)
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

from receiver import lampdb

EXIT_OK = 0
EXIT_USAGE = 2        # argparse
EXIT_BAD_INPUT = 3    # CSV file missing, unreadable or with bad rows
EXIT_CONFLICT = 7     # same numbers as tools/provision.py
EXIT_DB = 8

EPILOG = f"""\
CSV columns (header row required, any order): {",".join(lampdb.CSV_REQUIRED)}, in metres
(world frame, right-handed, z up; radius of the lamp disc), and optionally
{",".join(lampdb.CSV_OPTIONAL)} (survey_sigma_m: 1-sigma per axis of the position, m;
tilt_sigma_deg: 1-sigma per component of the fixture's tilt from level; empty: the receiver's
defaults, 3 mm and 0.5 deg).
Import is all or nothing: every bad row is reported with its line number and the
database is left unchanged.  A lamp ID that is already in the database, or a position
within {lampdb.POSITION_TOLERANCE_M * 100:g} cm of another lamp, is refused unless --force, which replaces those lamps.

exit codes:
  0  success
  2  usage error
  3  bad input: CSV file missing, unreadable, or with bad rows (nothing imported)
  7  conflict with lamps already in the database (nothing imported; see --force)
  8  the database cannot be used (missing for export/list, not a lamp database,
     or written by a newer vlp)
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

    p = actions.add_parser("export", help="write all lamps as CSV")
    p.add_argument("out", nargs="?", metavar="OUT.csv", help="output file (default: standard output)")
    p.add_argument("--db", **db_opt)

    p = actions.add_parser("list", help="print a table of the lamps")
    p.add_argument("--db", **db_opt)


def _err(msg: str) -> None:
    print(f"vlp db: error: {msg}", file=sys.stderr)


def run(args) -> int:
    try:
        if args.db_action == "import":
            return _import(args)
        if args.db_action == "export":
            return _export(args)
        return _list(args)
    except lampdb.CSVError as e:
        _err(str(e))
        return EXIT_BAD_INPUT
    except lampdb.LampDBError as e:
        _err(str(e))
        return EXIT_DB


def _import(args) -> int:
    if args.csv == "-":
        source = sys.stdin
    else:
        source = Path(args.csv)
        if not source.is_file():
            _err(f"no such CSV file: {source}")
            return EXIT_BAD_INPUT
    # Check the whole file before the database is even opened (or created).
    name, text = lampdb.read_source(source)
    rows = lampdb.parse_csv(text, name)
    with lampdb.LampDB(args.db) as db:
        try:
            result = db.import_rows(rows, name, force=args.force)
        except lampdb.CSVConflictError as e:
            _err(str(e))
            return EXIT_CONFLICT
        for old in result.replaced:
            print(f"replaced lamp {old.id} at {lampdb.format_position(old.position_m)}"
                  + (f" ({old.label})" if old.label else ""))
        print(f"imported {len(result.added)} lamp(s) into {args.db}; it now holds {len(db)}")
    return EXIT_OK


def _export(args) -> int:
    with lampdb.LampDB(args.db, create=False) as db:
        lamps = db.all()
    if args.out is None:
        lampdb.write_csv(lamps, sys.stdout)
        return EXIT_OK
    out = Path(args.out)
    # Write a temporary file and rename it, so a failed export never leaves a
    # half-written OUT.csv in place of a good old one.
    fd, tmp = tempfile.mkstemp(dir=out.parent if str(out.parent) else ".",
                               prefix=f".{out.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            lampdb.write_csv(lamps, f)
        os.replace(tmp, out)
    except BaseException:
        os.unlink(tmp)
        raise
    print(f"exported {len(lamps)} lamp(s) from {args.db} to {out}", file=sys.stderr)
    return EXIT_OK


def _list(args) -> int:
    with lampdb.LampDB(args.db, create=False) as db:
        lamps = db.all()
    if not lamps:
        print(f"no lamps in {args.db}")
        return EXIT_OK
    print(f"{'id':>3}  {'x/m':>8} {'y/m':>8} {'z/m':>8}  {'radius/m':>8}  {'survey/mm':>9} {'tilt/deg':>8}  "
          f"{'provisioned_at':<20}  {'fw':<8}  label")
    for lamp in lamps:
        x, y, z = lamp.position_m
        survey = "-" if lamp.survey_sigma_m is None else f"{lamp.survey_sigma_m * 1e3:.2f}"
        tilt = "-" if lamp.tilt_sigma_deg is None else f"{lamp.tilt_sigma_deg:.3f}"
        print(f"{lamp.id:>3}  {x:8.3f} {y:8.3f} {z:8.3f}  {lamp.radius_m:8.4f}  {survey:>9} {tilt:>8}  "
              f"{lamp.provisioned_at or '-':<20}  {lamp.firmware_version or '-':<8}  {lamp.label}")
    print(f"{len(lamps)} lamp(s) in {args.db}")
    return EXIT_OK
