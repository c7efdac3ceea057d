"""Simulated lamps: record their LED after provisioning (record), or serve them as TCP serial ports (serve).

    python -m hil_sim record --id 17 --seconds 2 --vcd out/lamp17.vcd
    python -m hil_sim record --id 17 --id 42 --seconds 1 --vcd 'out/lamp{id}.vcd' \\
        --db out/lamps.db --at 1.2,3.4,2.75 --at 2.4,3.4,2.75

Each lamp is its own lamp_sim process running build/firmware/lamp.hex, so several run at
once.  For each: a fresh (erased) EEPROM, boot, ``tools.provision set-id ID`` through the
simulated UART (and into ``--db`` with ``--at``), power off, power on, record ``--seconds``
of *simulated* time from power-on to the VCD, then check the recording carries the ID.
Exit status: 0 when every lamp was provisioned and its waveform carries its ID; 1 if any
failed (the reason is printed); 2 for bad arguments.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from pathlib import Path

from hil_sim import edges, serve
from hil_sim.lamp import BuildError, LampError, SimLamp, firmware_path, harness_path
from receiver.cli.waveform import _write_keeping_the_old_on_failure as write_keeping_the_old
from receiver.lampdb import parse_decimal, parse_lamp_id

MAX_SECONDS = 600.0
# Lamps provision one at a time: set-id holds the database's write lock while it talks to
# the lamp, and one tool's messages at a time stay readable.  Recording runs in parallel.
_provision_lock = threading.Lock()


# ASCII digits only, as everywhere numbers enter: int() and float() would take "1_7", " 17"
# or full-width digits.
def _lamp_id(text: str) -> int:
    try:
        return parse_lamp_id(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"lamp ID must be 0..255 in ASCII digits, got {text!r}") from None


def _seconds(text: str) -> float:
    try:
        value = parse_decimal(text, "--seconds")
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seconds wants a number in ASCII decimal, got {text!r}") from None
    if not 0 < value <= MAX_SECONDS:
        raise argparse.ArgumentTypeError(f"--seconds must be in (0, {MAX_SECONDS:g}], got {value:g}")
    return value


def _at(text: str) -> str:
    """X,Y,Z checked now as tools/provision.py checks it (usage error, exit 2), before any
    build or lamp; passed on as written."""
    from tools.provision import _position
    _position(text)
    return text


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m hil_sim", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    rec = sub.add_parser("record", help="provision simulated lamps and record their LED waveform",
                         description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    rec.add_argument("--id", dest="ids", type=_lamp_id, action="append", required=True,
                     metavar="ID", help="lamp ID 0..255; repeat for several lamps at once")
    rec.add_argument("--seconds", type=_seconds, required=True, metavar="S",
                     help="simulated seconds to record from power-on")
    rec.add_argument("--vcd", required=True, metavar="OUT.vcd",
                     help="VCD output; with several --id it must contain {id}")
    rec.add_argument("--db", metavar="PATH", help="lamp database for tools/provision.py (with --at)")
    rec.add_argument("--at", type=_at, action="append", default=[], metavar="X,Y,Z",
                     help="lamp position in metres, one per --id, in the same order")
    rec.add_argument("--workdir", metavar="DIR",
                     help="keep each lamp's EEPROM and logs in DIR/lamp<ID> (default: a temp dir)")
    serve.add_parser(sub)
    return parser


def _log(lamp_id: int, msg: str) -> None:
    print(f"[lamp {lamp_id:3d}] {msg}", flush=True)


class _RecordingFailed(Exception):
    """A recording that did not carry its lamp's ID; its text is the reason."""


def record_one(lamp_id: int, seconds: float, vcd: Path, workdir: Path, db: str | None,
               at: str | None) -> str | None:
    """Provision and record one lamp; returns None on success, else the reason."""
    # imported here: tools.provision pulls in the receiver's database module
    from tools import provision

    t0 = time.monotonic()
    eeprom = workdir / "eeprom.bin"
    lamp = None
    try:
        eeprom.unlink(missing_ok=True)      # a blank lamp: erased EEPROM
        lamp = SimLamp(workdir, eeprom=eeprom)
        lamp.start()
        _log(lamp_id, f"blank lamp booted, UART on {lamp.url}")
        argv = ["--port", lamp.url, "set-id", str(lamp_id)]
        if at is not None:
            argv += ["--at", at]
        if db is not None:
            argv += ["--db", db]
        with _provision_lock:
            rc = provision.main(argv)
        if rc != 0:
            return f"tools/provision.py set-id exited {rc}"
        lamp.stop()
        _log(lamp_id, f"provisioned ({lamp.result.eeprom_writes} EEPROM byte writes); power cycle")
        vcd.parent.mkdir(parents=True, exist_ok=True)
        # Into a temporary file, renamed over --vcd only once the recording carries the ID:
        # a failed run leaves an existing VCD as it was (as `vlp waveform` does).
        write_keeping_the_old(vcd, lambda path: _record(lamp, lamp_id, seconds, Path(path)))
        _log(lamp_id, f"done in {time.monotonic() - t0:.1f} s wall -> {vcd}")
        return None
    except (_RecordingFailed, LampError, OSError) as exc:
        return str(exc)
    finally:
        if lamp is not None and lamp.running:
            lamp.stop()


def _record(lamp: SimLamp, lamp_id: int, seconds: float, vcd: Path) -> None:
    """Power the provisioned lamp on and record ``seconds`` of simulated time into ``vcd``;
    _RecordingFailed unless it ran to the end and its waveform carries ``lamp_id``."""
    lamp.power_cycle(vcd=vcd, port=None, seconds=seconds, progress=True)
    _log(lamp_id, f"recording {seconds:g} s of simulated time")
    deadline = time.monotonic() + 60 + 20 * seconds
    shown = 0
    while lamp.running and time.monotonic() < deadline:
        try:
            lamp.wait(timeout=1.0)
        except LampError:
            pass
        ticks = [e for e in lamp.events if e.startswith("TIME ")]
        if len(ticks) > shown:
            shown = len(ticks)
            _log(lamp_id, f"  {shown} of {seconds:g} s recorded")
    result = lamp.wait(timeout=max(0.0, deadline - time.monotonic()))
    if result.kind != "DONE":
        raise _RecordingFailed(f"recording ended with {result.line or result.returncode}")
    if result.returncode != 0:          # it ran to the end but could not save its files
        said = lamp.stderr_text().strip().splitlines()
        raise _RecordingFailed(said[-1] if said else f"lamp_sim exited {result.returncode}")
    cycles, levels = lamp.read_edges()
    try:
        start = edges.find_sync(cycles, levels, lamp_id)
    except ValueError:
        raise _RecordingFailed(f"the recorded waveform carries no frame of ID {lamp_id}") from None
    _log(lamp_id, f"{len(cycles)} edges, first frame at {start / 16e6 * 1e3:.3f} ms")


def cmd_record(args) -> int:
    ids = args.ids
    if len(set(ids)) != len(ids):
        print("python -m hil_sim record: error: each --id may appear once", file=sys.stderr)
        return 2
    if args.at and len(args.at) != len(ids):
        print(f"python -m hil_sim record: error: give one --at per --id ({len(ids)}), "
              f"got {len(args.at)}", file=sys.stderr)
        return 2
    if len(ids) > 1 and "{id}" not in args.vcd:
        print("python -m hil_sim record: error: with several --id, --vcd must contain {id}",
              file=sys.stderr)
        return 2
    try:
        print("building firmware and harness (make) ...", flush=True)
        firmware_path("hex")
        harness_path()
    except BuildError as exc:
        print(f"python -m hil_sim record: error: {exc}", file=sys.stderr)
        return 1

    if args.db:
        try:
            Path(args.db).parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            print(f"python -m hil_sim record: error: cannot create the directory of --db {args.db}: "
                  f"{exc.strerror}", file=sys.stderr)
            return 1
    tmp = None
    if args.workdir:
        root = Path(args.workdir)
    else:
        tmp = tempfile.TemporaryDirectory(prefix="hil_sim_record_")
        root = Path(tmp.name)
    failures: dict[int, str] = {}
    threads = []
    for i, lamp_id in enumerate(ids):
        vcd = Path(args.vcd.replace("{id}", str(lamp_id)))
        at = args.at[i] if args.at else None

        def run(lamp_id=lamp_id, vcd=vcd, at=at):
            try:
                reason = record_one(lamp_id, args.seconds, vcd, root / f"lamp{lamp_id}", args.db, at)
            except Exception as exc:        # noqa: BLE001 -- a lamp that did not finish is a failure,
                reason = f"{type(exc).__name__}: {exc}"    # never "recorded"
            if reason:
                failures[lamp_id] = reason
                _log(lamp_id, f"FAILED: {reason}")

        t = threading.Thread(target=run, name=f"lamp{lamp_id}")
        t.start()
        threads.append(t)
    for t in threads:
        t.join()
    if tmp is not None:
        tmp.cleanup()
    ok = len(ids) - len(failures)
    print(f"{ok} of {len(ids)} lamps recorded", flush=True)
    return 1 if failures else 0


def main(argv=None) -> int:
    parser = build_parser()
    try:
        argv = sys.argv[1:] if argv is None else list(argv)
        for arg in argv:        # Python 3.11's argparse gives `--option=--` an empty list
            if arg.startswith("--") and arg.endswith("=--"):
                parser.error(f"{arg}: '--' is not a value")
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    if args.command == "serve":
        return serve.run(args)
    return cmd_record(args)


if __name__ == "__main__":
    sys.exit(main())
