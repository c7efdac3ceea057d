"""A bench of simulated lamps to provision by hand: ``python -m hil_sim serve``.

    python -m hil_sim serve --lamps 5 --port 5000          # lamps on 127.0.0.1:5000..5004
    python tools/provision.py --port socket://127.0.0.1:5000 info

Each lamp is the real firmware (build/firmware/lamp.hex) in its own lamp_sim process, its
UART on a TCP port; connecting resets the MCU as a USB-serial adapter's DTR does, so the
READY banner arrives as from a real board.  The EEPROM of lamp k is DIR/lamp<k>.eeprom,
written through at every byte the firmware programs: a restart of the bench (even after
``kill -9``) finds the IDs it had.  ``--erase`` starts from blank lamps.

``--cut-after-eeprom-writes K`` cuts each lamp's power at its K-th EEPROM byte write (once
per lamp); the lamp then powers up again on the same port, as after a brown-out.  A lamp
whose harness ends by itself is restarted the same way.  Runs until Ctrl-C or SIGTERM, then
stops every lamp cleanly.
"""
from __future__ import annotations

import argparse
import re
import signal
import threading
from pathlib import Path

from hil_sim.lamp import BUILD, BuildError, LampError, SimLamp, firmware_path, harness_path

DEFAULT_EEPROM_DIR = BUILD / "hil_sim" / "serve"
MAX_LAMPS = 64


def _log(msg: str) -> None:
    print(msg, flush=True)


class Bench:
    """N simulated lamps on consecutive TCP ports (or free ones), restarted when they end."""

    def __init__(self, n_lamps: int, port: int, eeprom_dir: Path, cut_after: int | None):
        self.eeprom_dir = eeprom_dir
        self.lamps: list[SimLamp] = []
        self._cut_pending = [cut_after is not None] * n_lamps
        for k in range(n_lamps):
            self.lamps.append(SimLamp(eeprom_dir / f"lamp{k + 1}", eeprom=eeprom_dir / f"lamp{k + 1}.eeprom",
                                      port=port + k if port else 0, cut_after_eeprom_writes=cut_after,
                                      realtime=True))   # a lamp left alone must not take a core

    def start(self) -> None:
        for k, lamp in enumerate(self.lamps):
            lamp.start()
            lamp.requested_port = lamp.port        # a restart keeps the lamp's port
            _log(f"lamp {k + 1}: {lamp.url}  (EEPROM {lamp.eeprom})")

    def watch(self, stop: threading.Event) -> None:
        """Restart lamps that ended (power cut, crash) until ``stop`` is set."""
        while not stop.wait(0.2):
            for k, lamp in enumerate(self.lamps):
                if lamp.running or stop.is_set():
                    continue
                _log(f"lamp {k + 1}: {_how_it_ended(lamp.result)}; powering up again on {lamp.url}")
                if self._cut_pending[k]:
                    self._cut_pending[k] = False
                    lamp.cut_after_eeprom_writes = None
                lamp.start()

    def stop(self) -> None:
        for lamp in self.lamps:
            if lamp.running:
                try:
                    lamp.stop()
                except LampError as e:
                    _log(f"lamp at {lamp.url}: {e}")


def _how_it_ended(result) -> str:
    """A lamp_sim run's end in words: its status line, else how the process ended (a
    ``kill -9`` leaves no line)."""
    if result is None:
        return "ended"
    if result.line:
        return result.line
    if result.returncode < 0:
        return f"killed by {signal.Signals(-result.returncode).name}"
    return f"exited {result.returncode} without a status line"


def run(args) -> int:
    """``python -m hil_sim serve``; returns the exit code (0 after Ctrl-C, 1 if it cannot
    start, 2 for bad arguments)."""
    if args.port and args.port + args.lamps - 1 > 65535:
        _log(f"python -m hil_sim serve: error: ports {args.port}..{args.port + args.lamps - 1} "
             f"go past 65535")
        return 2
    eeprom_dir = Path(args.eeprom_dir) if args.eeprom_dir else DEFAULT_EEPROM_DIR
    try:
        eeprom_dir.mkdir(parents=True, exist_ok=True)
        if args.erase:
            for k in range(args.lamps):
                (eeprom_dir / f"lamp{k + 1}.eeprom").unlink(missing_ok=True)
        firmware_path("hex")
        harness_path()
        bench = Bench(args.lamps, args.port, eeprom_dir, args.cut_after_eeprom_writes)
    except OSError as e:
        # a file where the directory should be, no permission: the path and the reason
        why = "a file is in the way (not a directory)" if isinstance(e, (FileExistsError, NotADirectoryError)) \
            else e.strerror
        _log(f"python -m hil_sim serve: error: cannot use --eeprom-dir {eeprom_dir}: {why} ({e.filename})")
        return 1
    except BuildError as e:
        _log(f"python -m hil_sim serve: error: {e}")
        return 1
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        bench.start()
    except LampError as e:
        _log(f"python -m hil_sim serve: error: {e}")
        bench.stop()
        return 1
    _log(f"{args.lamps} lamp(s) running; Ctrl-C stops them (EEPROMs kept in {eeprom_dir})")
    try:
        bench.watch(stop)
    finally:
        bench.stop()
    _log("stopped")
    return 0


def add_parser(sub) -> None:
    p = sub.add_parser("serve", help="run simulated lamps as TCP serial ports until Ctrl-C",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                       epilog="exit codes: 0 stopped by Ctrl-C/SIGTERM, 1 a lamp could not start "
                              "(port in use, --eeprom-dir not a usable directory, build failed), "
                              "2 bad arguments")
    p.add_argument("--lamps", type=_lamps, default=1, metavar="N", help="number of lamps (default 1)")
    p.add_argument("--port", type=_port, default=0, metavar="P",
                   help="TCP port of lamp 1, the others follow (default: free ports)")
    p.add_argument("--eeprom-dir", metavar="DIR",
                   help=f"where the lamps' EEPROMs are kept (default {DEFAULT_EEPROM_DIR})")
    p.add_argument("--erase", action="store_true", help="start from blank (erased) EEPROMs")
    p.add_argument("--cut-after-eeprom-writes", type=_count, metavar="K",
                   help="cut each lamp's power once, at its K-th EEPROM byte write")


def _whole(text: str, lo: int, hi: int, what: str) -> int:
    if not re.fullmatch(r"[0-9]{1,6}", text) or not lo <= int(text) <= hi:
        raise argparse.ArgumentTypeError(f"must be {what} {lo}..{hi}, got {text!r}")
    return int(text)


def _lamps(text: str) -> int:
    return _whole(text, 1, MAX_LAMPS, "a lamp count")


def _count(text: str) -> int:
    return _whole(text, 1, 100000, "a count")


def _port(text: str) -> int:
    return _whole(text, 0, 65535, "a TCP port")
