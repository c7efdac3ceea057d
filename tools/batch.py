"""``provision.py batch``: provision a ceiling of lamps from a plan, one board after another.

    python tools/provision.py --port /dev/ttyUSB0 batch plan.csv --db lamps.db

The plan is a CSV with columns id,x,y,z,radius[,label] (metres, world frame), as for
``vlp db import``.  For each planned lamp not yet in the database, in plan order: wait for a
board on the port (the port appearing, or a READY banner from a new board on an adapter that
stays plugged in), write the planned ID, read it back, record the lamp and print the label to
stick on the fixture; then wait for that board to go away before taking the next one.  With
several ``--port`` the boards are taken from them in turn.

The database is the batch's state: a planned lamp whose ID is recorded at its planned
position is done, so after an interruption (Ctrl-C, a power cut, a crash) the same command
goes on where it stopped.  Before any board is touched the whole plan is checked against the
database (an ID recorded elsewhere, another lamp within 1 cm): conflicts are listed and the
batch stops (exit 7) unless ``--force``.

A board that already has an ID is shown and skipped (``--force`` writes the plan's ID over
it), except one that has the very ID being written: a write whose reply was lost (power cut
after the EEPROM commit), which is verified and recorded.  A board lost during the write
(unplugged, power cut) is waited for again; its ID is read when it is back.  A board this
tool cannot talk to (another protocol version, a malformed banner or reply) is named and set
aside: the batch waits for the next board.
"""
from __future__ import annotations

import sqlite3
import time
from pathlib import Path

import numpy as np
import serial

from receiver import lampdb
from tools.provision import (EXIT_DB_CONFLICT, EXIT_DB_ERROR, EXIT_DEVICE_ERROR, EXIT_NO_DEVICE,
                             EXIT_NO_RESPONSE, EXIT_OK, EXIT_USAGE, EXIT_VERIFY, ProvisionError, Session,
                             _open_db, _program, check_protocol)

RETRY_OPEN_S = 0.5                  # how often a missing port is tried again


def read_plan(path: str) -> list[lampdb.Lamp]:
    """The planned lamps of a plan CSV, in file order (ProvisionError EXIT_USAGE listing every bad row)."""
    try:
        name, text = lampdb.read_source(path)
        return [lamp for _, lamp in lampdb.parse_csv(text, name)]
    except lampdb.CSVError as e:
        raise ProvisionError(EXIT_USAGE, f"{len(e.errors)} bad row(s) in the plan, no board was touched:\n"
                             + lampdb.format_errors(e.path, e.errors)) from None
    except lampdb.LampDBError as e:
        raise ProvisionError(EXIT_USAGE, f"plan {path}: {e}") from None


def plan_state(plan: list[lampdb.Lamp], db: lampdb.LampDB | None) -> tuple[list, list, list]:
    """(done, to do, conflicts) of a plan against the database (None: there is none yet).
    Done: its ID is recorded at its position (within 1 cm); a conflict: a lamp.Conflict
    with the planned lamp."""
    done, todo, conflicts = [], [], []
    recorded = db.all() if db is not None else []
    for lamp in plan:
        same = next((r for r in recorded if r.id == lamp.id), None)
        if same is not None and np.linalg.norm(same.position_m - lamp.position_m) < lampdb.POSITION_TOLERANCE_M:
            done.append(lamp)
            continue
        found = lampdb.find_conflicts(lamp, recorded)
        if found:
            conflicts.append((lamp, found))
        todo.append(lamp)
    return done, todo, conflicts


def label_text(lamp: lampdb.Lamp) -> str:
    """What to write on the fixture's sticker."""
    return f"LAMP {lamp.id}  {lampdb.format_position(lamp.position_m)}" + (f"  {lamp.label}" if lamp.label else "")


class Bench:
    """The ports boards are plugged into, and the board last handled on each (kept open
    to see it go away)."""

    def __init__(self, args, log):
        self.args = args
        self.log = log
        self.ports = list(args.ports)
        self.sessions: dict[str, Session | None] = {p: None for p in self.ports}
        self.turn = 0

    def next_board(self) -> Session:
        """A session with a board not handled yet, on the next port in turn."""
        port = self.ports[self.turn % len(self.ports)]
        self.turn += 1
        deadline = time.monotonic() + self.args.wait if self.args.wait else None
        old = self.sessions[port]
        if old is not None:
            if self._wait_gone(old, deadline):
                return old
            self.sessions[port] = None
        waiting_said = False
        while True:
            try:
                s = Session(self.args, self.log, port=port, keep_refused=True)
                self.sessions[port] = s
                return s
            except ProvisionError as e:
                if e.exit_code not in (EXIT_NO_DEVICE, EXIT_NO_RESPONSE):
                    raise
                reason = str(e)
            except serial.SerialException as e:
                reason = str(e)
            if not waiting_said:
                self.log(f"waiting for a board on {port} ({reason.split('. ')[0]})")
                waiting_said = True
            if deadline is not None and time.monotonic() > deadline:
                raise ProvisionError(EXIT_NO_DEVICE, f"no board on {port} within {self.args.wait:g} s")
            time.sleep(RETRY_OPEN_S)

    def _wait_gone(self, s: Session, deadline) -> bool:
        """Wait until the board on ``s`` goes away (False) or a new one says READY (True, with
        ``s.info`` its info, or ``s.refused`` why this tool cannot talk to it)."""
        self.log(f"unplug the board from {s.port} and plug in the next one")
        while True:
            try:
                info = s.link.wait_banner(1.0)
                if info is not None:
                    s.info, s.refused = check_protocol(info), None
                    return True
            except (serial.SerialException, OSError):
                s.close()
                return False
            except ProvisionError as e:
                if e.exit_code != EXIT_DEVICE_ERROR:
                    raise
                s.info, s.refused = None, e
                return True
            if deadline is not None and time.monotonic() > deadline:
                raise ProvisionError(EXIT_NO_DEVICE, f"the board on {s.port} was not replaced "
                                                     f"within {self.args.wait:g} s")

    def forget(self, s: Session) -> None:
        """The board is gone (lost mid-request): wait for the port anew."""
        s.close()
        for port, open_s in self.sessions.items():
            if open_s is s:
                self.sessions[port] = None
        self.turn -= 1          # the same port again

    def close(self) -> None:
        for s in self.sessions.values():
            if s is not None:
                s.close()


def provision_board(s: Session, lamp: lampdb.Lamp, db_path: Path, args, log) -> bool:
    """Write ``lamp`` to the board on ``s`` and record it; False when the board is skipped."""
    current = s.get_id()
    if current is not None and current != lamp.id and not args.force:
        known = _recorded(db_path, current)
        where = (f"recorded at {lampdb.format_position(known.position_m)}" if known
                 else f"not in {db_path}; --force writes the plan's ID over it")
        log(f"skipped: this board already has ID {current} ({where})")
        return False
    programmed = False
    try:
        # A database that does not exist yet appears with this board's row, not before.
        with lampdb.write_transaction(db_path, force=args.force) as db:
            conflicts = db.check_conflicts(lamp)
            if conflicts and not args.force:
                raise ProvisionError(EXIT_DB_CONFLICT, "another station recorded "
                                     + "; ".join(c.describe() for c in conflicts) + "; the board was not changed")
            if current == lamp.id:
                log(f"this board already has ID {lamp.id} (a write whose reply was lost); verifying")
            _program(s, lamp.id, log)
            programmed = True
            db.add(lampdb.Lamp(lamp.id, lamp.position_m, lamp.radius_m, lamp.label,
                               provisioned_at=lampdb.utc_now_iso(), firmware_version=s.info.firmware),
                   force=args.force)
    except (sqlite3.Error, lampdb.LampDBError) as e:
        state = (f"the board now has ID {lamp.id}, but recording it failed" if programmed
                 else "the board was not changed")
        raise ProvisionError(EXIT_DB_ERROR, f"database {db_path}: {e}; {state}") from None
    print(f"recorded lamp {lamp.id} at {lampdb.format_position(lamp.position_m)} in {db_path}")
    print(f"label: {label_text(lamp)}", flush=True)
    return True


def _recorded(db_path: Path, lamp_id: int) -> lampdb.Lamp | None:
    """The database's lamp with this ID, if there is a database and it has one."""
    if not db_path.exists():
        return None
    with _open_db(db_path) as db:
        try:
            return db.get(lamp_id) if lamp_id in db else None
        except lampdb.LampDBError as e:
            raise ProvisionError(EXIT_DB_ERROR, str(e)) from None


def cmd_batch(args, log) -> int:
    plan = read_plan(args.plan)
    db_path = Path(args.db)
    # Read-only: the database file is created with the first recorded board.
    if db_path.exists():
        with _open_db(db_path) as db:
            try:
                done, todo, conflicts = plan_state(plan, db)
            except lampdb.LampDBError as e:
                raise ProvisionError(EXIT_DB_ERROR, f"{e}; no board was touched") from None
    else:
        done, todo, conflicts = plan_state(plan, None)
    if conflicts and not args.force:
        lines = [f"lamp {lamp.id} of the plan: " + "; ".join(c.describe() for c in found)
                 for lamp, found in conflicts]
        raise ProvisionError(EXIT_DB_CONFLICT, f"the plan conflicts with {db_path}, no board was touched:\n  "
                             + "\n  ".join(lines) + "\nFix the plan or the database, or use --force")
    print(f"plan {args.plan}: {len(plan)} lamp(s), {len(done)} already recorded, {len(todo)} to do", flush=True)
    bench = Bench(args, log)
    try:
        for k, lamp in enumerate(todo, 1):
            while True:
                print(f"[{k}/{len(todo)}] next: lamp {lamp.id} at {lampdb.format_position(lamp.position_m)}"
                      + (f" ({lamp.label})" if lamp.label else ""), flush=True)
                s = bench.next_board()
                if s.refused is not None:
                    # A board this tool cannot talk to: the others on the bench still can.
                    log(f"skipped: {s.refused}; set this board aside")
                    continue
                try:
                    if provision_board(s, lamp, db_path, args, log):
                        break
                except (ProvisionError, serial.SerialException, OSError) as e:
                    code = getattr(e, "exit_code", EXIT_NO_RESPONSE)
                    if code == EXIT_NO_RESPONSE:
                        log(f"lost the board during the write ({e}); its ID is read when it is back")
                        bench.forget(s)
                    elif code in (EXIT_DEVICE_ERROR, EXIT_VERIFY):
                        log(f"skipped: {e}; set this board aside")
                    else:
                        raise
    finally:
        bench.close()
    print(f"batch done: all {len(plan)} planned lamp(s) recorded in {db_path}")
    return EXIT_OK
