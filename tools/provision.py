"""Provision a lamp: write its ID over serial and record it in the lamp database.

    python tools/provision.py --port /dev/ttyUSB0 info
    python tools/provision.py --port socket://127.0.0.1:5000 get-id
    python tools/provision.py --port /dev/ttyUSB0 set-id 17 --at 1.20,3.40,2.75 --label "hall 3"
    python tools/provision.py --port /dev/ttyUSB0 set-id --next-free --at 1.20,4.60,2.75
    python tools/provision.py --port /dev/ttyUSB0 batch plan.csv --db lamps.db   (tools/batch.py)

The serial protocol is docs/protocol.md §2 (framing in tools/framing.py).  ``--port`` is a
device path or any pyserial URL (``socket://host:port``, ``rfc2217://``, ``loop://``).

Opening an Arduino's USB serial port resets the board (DTR auto-reset), and its
bootloader runs for a second or more, so the tool waits for the firmware's READY banner
instead of sleeping; a board without auto-reset (or a TCP bridge that doesn't reset)
sends no banner, and the tool then asks with INFO.  The tool never sets DTR/RTS itself:
ptys refuse those ioctls and ``socket://`` ignores them.  pyserial's ``socket://`` open
discards input that arrived before it returned; a bridge that resets the lamp on connect
(hil_sim) has it send its banner within a millisecond, so a client descheduled for that
long lost the banner, waited the whole --banner-timeout and asked with INFO.  ``socket://``
ports are therefore opened without that flush (``open_port``): a new TCP connection holds
nothing stale.

Every request is retried, with the reason printed, when the reply times out, arrives
corrupted (bad CRC) or the lamp says our request arrived corrupted
(ERR,CHECKSUM/FRAMING/TOOLONG); a refusal (ERR,RANGE/ARGS/UNKNOWN/EEPROM) is final, and
so is a well-framed reply that makes no sense (an ID that is not ``none`` or ASCII digits
0..255, a protocol version that is not a number): exit 5.  Numbers on the command line
are plain ASCII decimals too (``1_7``, ``+17`` or full-width digits are usage errors).

Order of ``set-id`` with ``--at``, so that a refused database write never leaves the lamp
changed:

1. check the arguments (exit 2) and open the database (exit 8);
2. BEGIN IMMEDIATE: take the database's write lock, so no other provisioning station can
   take this ID or position until we commit;
3. check for a lamp with the same ID or within 1 cm: refuse (exit 7) before the lamp is
   touched, unless --force;
4. connect, SETID, read back with GETID (exit 3/4/5/6 roll the transaction back); if the
   connection is lost meanwhile (the lamp's power cut mid-write, the cable pulled), wait up
   to RECONNECT_S for the lamp and read its ID: the old one (the write did not happen, exit
   4, said so) or the new one (verified, go on), never anything else (docs/protocol.md §3);
5. write the row (provisioned_at, firmware version) and COMMIT.

A database that does not exist yet is created only by that COMMIT (lampdb.write_transaction):
a run that fails leaves no new file, and two stations creating it take turns (the second
checks its conflicts against the first one's row before it touches its lamp).  SIGTERM
unwinds as Ctrl-C does (exit 130).  Only a failure of the COMMIT itself (e.g. a full disk)
leaves a lamp that has its new ID but no row; the tool then says exactly that.  Without --at
nothing is recorded, but an existing database is still checked for the ID (exit 7 unless
--force), opened read-only.
"""
from __future__ import annotations

import argparse
import os
import re
import signal
import stat
import sqlite3
import sys
import time
from dataclasses import dataclass
from pathlib import Path

if __package__ in (None, ""):
    # Run as `python tools/provision.py`: make the repository importable.
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import serial  # noqa: E402
from serial.urlhandler.protocol_socket import Serial as _SocketSerial  # noqa: E402

from receiver import lampdb  # noqa: E402
from tools.framing import ChecksumError, FieldError, FrameError, frame, parse_fields, parse_line  # noqa: E402

PROTOCOL_VERSION = 1
DEFAULT_RADIUS_M = 0.0875           # 175 mm disc, the reference lamp
POLL_S = 0.05                       # serial read granularity; deadlines are ours
MAX_LINE_BYTES = 256                # longer runs without "\n" are noise, dropped
# A lamp that lost its power (or its cable) during SETID is looked for again this long
# (hil_sim serve powers a cut lamp up again within a second; a person replugs a cable).
RECONNECT_S = 10.0
# Upper bound of --timeout and --banner-timeout: a lamp answers in milliseconds, so more
# than an hour is a typo (ms for s); and beyond ~1e9 s select() cannot wait at all.
MAX_WAIT_S = 3600.0

EXIT_OK = 0
EXIT_USAGE = 2
EXIT_NO_DEVICE = 3
EXIT_NO_RESPONSE = 4
EXIT_DEVICE_ERROR = 5
EXIT_VERIFY = 6
EXIT_DB_CONFLICT = 7
EXIT_DB_ERROR = 8
EXIT_INTERRUPTED = 130

BATCH_DOC = """provision lamps from a plan CSV (id,x,y,z,radius[,label]), one board after another: wait for
a board on the port, write the next planned ID, verify, record it, print its label, wait for the
next board.  The database is the state: run the same command again to resume.  A board that
already has an ID is skipped unless --force."""

EPILOG = """\
numbers are ASCII decimals: ID 0..255, positions within +-10000 m, 0.0001 <= radius <= 10 m; a
label is one line of text without control characters.

exit codes:
  0  success
  2  usage error (bad arguments, e.g. 1_7 or a control character in --label; nothing was sent)
  3  cannot open the port (no such device, busy, no permission, connection refused)
  4  no valid reply from the lamp after all retries (wrong port or baud rate, lamp not
     powered, cable); after SETID the lamp's ID is then unknown: run get-id.  Also: the
     connection was lost during set-id's SETID (power cut, cable) and the lamp came back
     with its old ID (the EEPROM record is never half written), or did not come back within
     10 s; the message says which.  (Back with the new ID, set-id verifies and records it.)
  5  the lamp refused the request (ERR,RANGE/ARGS/UNKNOWN/EEPROM), speaks another
     protocol version, or sent a reply that makes no sense (an ID outside none/0..255,
     a READY or INFO line with a bad id or proto field)
  6  verify failed: after SETID the lamp reports a different ID (database not written)
  7  database conflict: the ID, or a lamp within 1 cm of the position, is already in the
     database; the lamp was not changed (use --force to replace the old entry)
  8  the database cannot be used (not a lamp database, corrupt, newer schema, read-only,
     disk full, I/O error); a run that fails creates no database file
130  interrupted (Ctrl-C or SIGTERM); a database that did not exist is not created
"""

# ERR codes that mean our request was damaged on the way: sending it again can work.
TRANSIENT_ERRORS = {"CHECKSUM", "FRAMING", "TOOLONG"}
ERROR_ADVICE = {
    "RANGE": "the ID is outside 0..255",
    "ARGS": "the lamp did not accept the arguments; its firmware may speak another protocol version",
    "UNKNOWN": "the lamp does not know this command; its firmware may be older than this tool",
    "EEPROM": "the new ID did not read back from EEPROM, the lamp kept its old ID; "
              "try again, and replace the board if it keeps failing",
}


class ProvisionError(Exception):
    """A failure with the exit code that describes it."""

    def __init__(self, exit_code: int, message: str):
        super().__init__(message)
        self.exit_code = exit_code


@dataclass
class LampInfo:
    """What the lamp said about itself, from its READY banner or an INFO reply."""

    firmware: str
    protocol: int
    lamp_id: int | None
    source: str                        # "READY" or "INFO"
    fields: dict

    @classmethod
    def from_fields(cls, source: str, keyed: dict) -> "LampInfo":
        """From a READY or INFO line's key=value fields; EXIT_DEVICE_ERROR naming the field
        that is missing or bad, and what it held."""
        line = ",".join([source] + [f"{k}={v}" for k, v in keyed.items()])
        for name in ("fw", "proto", "id"):
            if name not in keyed:
                raise ProvisionError(EXIT_DEVICE_ERROR, f"the lamp's {source} line has no {name} field: {line}")
        if not _PROTO_TEXT.fullmatch(keyed["proto"]):
            raise ProvisionError(EXIT_DEVICE_ERROR,
                                 f"the lamp's {source} line has a bad proto field: {keyed['proto']!r} "
                                 f"(expected a protocol version number): {line}")
        lamp_id = _id_from_text(keyed["id"])
        if lamp_id is _BAD:
            raise ProvisionError(EXIT_DEVICE_ERROR,
                                 f"the lamp's {source} line has a bad id field: {keyed['id']!r} "
                                 f"(expected none or {lampdb.ID_MIN}..{lampdb.ID_MAX}): {line}")
        return cls(keyed["fw"], int(keyed["proto"]), lamp_id, source, keyed)


_PROTO_TEXT = re.compile(r"[0-9]{1,5}")
_ID_REPLY = re.compile(r"none|[0-9]{1,3}")
_BAD = object()


def _id_from_text(text: str):
    """A lamp's ID as it writes it: None for ``none``, 0..255 for ASCII digits; _BAD for
    anything else (int() would take "4_2", "+42" or " 42")."""
    if not _ID_REPLY.fullmatch(text):
        return _BAD
    if text == "none":
        return None
    value = int(text)
    return value if value <= lampdb.ID_MAX else _BAD


def _id_text(lamp_id: int | None) -> str:
    return "none (unprovisioned)" if lamp_id is None else str(lamp_id)


class LampLink:
    """Framed request/reply over an open pyserial port, with retries.

    ``timeout_s`` is how long one attempt waits for its reply; ``retries`` is how many
    further attempts follow a failed one.
    """

    def __init__(self, ser, *, timeout_s: float, retries: int, log=None):
        self.ser = ser
        self.timeout_s = timeout_s
        self.retries = retries
        self.log = log or (lambda msg: print(msg, file=sys.stderr))
        self._buf = bytearray()
        self.dropped = 0               # bytes of over-long lines thrown away (noise)

    def read_line(self, deadline: float) -> bytes | None:
        """The next line (without ``\\r\\n``), or None if ``deadline`` (time.monotonic) passes."""
        while True:
            nl = self._buf.find(b"\n")
            if nl >= 0:
                line = bytes(self._buf[:nl]).rstrip(b"\r")
                del self._buf[:nl + 1]
                return line
            if len(self._buf) > MAX_LINE_BYTES:
                self.dropped += len(self._buf)
                self._buf.clear()
            if time.monotonic() >= deadline:
                return None
            self._buf += self.ser.read(max(1, self.ser.in_waiting))

    def discard_input(self) -> None:
        """Drop whatever the lamp sent so far (boot noise, a late reply to a retried request)."""
        self.ser.reset_input_buffer()
        self._buf.clear()

    def wait_banner(self, timeout_s: float) -> LampInfo | None:
        """The READY banner if one arrives within ``timeout_s``; other lines are boot noise."""
        deadline = time.monotonic() + timeout_s
        while (line := self.read_line(deadline)) is not None:
            try:
                body = parse_line(line)
            except FrameError:
                continue               # bootloader output, or a banner damaged on the line
            kind, _, keyed = _fields(body)
            if kind == "READY":
                return LampInfo.from_fields("READY", keyed)
        return None

    def request(self, body: str, want: str) -> tuple[list[str], dict]:
        """Send ``body`` until a reply of kind ``want`` arrives; its (positional, keyed) fields.

        Raises ProvisionError: EXIT_DEVICE_ERROR at once for a final ERR reply,
        EXIT_NO_RESPONSE when every attempt failed.
        """
        command = body.split(",")[0]
        attempts = 1 + self.retries
        for attempt in range(1, attempts + 1):
            reason = self._attempt(body, want)
            if isinstance(reason, tuple):
                return reason
            if attempt < attempts:
                self.log(f"{command}: attempt {attempt} of {attempts} failed: {reason}; retrying")
        raise ProvisionError(EXIT_NO_RESPONSE,
                             f"{command}: no valid reply after {attempts} attempt(s); last: {reason}. "
                             f"Check --port, --baud ({self.ser.baudrate}), the cable and the lamp's power")

    def _attempt(self, body: str, want: str):
        """One try: the reply's fields, or a string saying why it failed."""
        self.discard_input()
        self.dropped = 0
        request = frame(body)
        self.ser.write(request)
        self.ser.flush()
        deadline = time.monotonic() + self.timeout_s
        while (line := self.read_line(deadline)) is not None:
            if not line.strip() or line == request.rstrip(b"\n"):
                continue               # blank, or our own request echoed (loop://, a terminal adapter)
            try:
                reply = parse_line(line)
            except ChecksumError as e:
                return f"corrupted reply: {e}"
            except FrameError as e:
                if line.startswith(b"$"):
                    return f"garbled reply: {e}"
                continue               # not a protocol line at all (noise): keep listening
            kind, positional, keyed = _fields(reply)
            if kind == "ERR":
                code = positional[0] if positional else "?"
                if code in TRANSIENT_ERRORS:
                    return f"the lamp received a corrupted request (ERR,{code})"
                advice = ERROR_ADVICE.get(code, "unknown error code")
                raise ProvisionError(EXIT_DEVICE_ERROR,
                                     f"lamp refused {body!r} with ERR,{code}: {advice}")
            if kind == "READY":
                return "the lamp restarted (READY banner) before it answered"
            if kind == want:
                return positional, keyed
            # Otherwise a stale reply to an earlier request: not ours, keep listening.
        if self.dropped:
            return (f"no reply within {self.timeout_s:g} s, only noise ({self.dropped} bytes without a "
                    f"line end; a wrong --baud, or not a lamp on this port?)")
        return f"no reply within {self.timeout_s:g} s"


def _fields(body: str) -> tuple[str, list[str], dict]:
    """parse_fields of a line that arrived intact: a key given twice is the lamp's fault,
    not the line's, so it is final (EXIT_DEVICE_ERROR), not retried."""
    try:
        return parse_fields(body)
    except FieldError as e:
        raise ProvisionError(EXIT_DEVICE_ERROR, f"the lamp sent a line that makes no sense: {e}; "
                                                f"its firmware may be faulty") from None


class _KeepEarlyInput(_SocketSerial):
    """pyserial's ``socket://`` port without the input flush at the end of open(): what
    the lamp sent right after the connect (hil_sim's banner, a millisecond after the
    reset the connect causes) is kept.  A new TCP connection holds nothing stale."""

    _opening = False

    def open(self):
        self._opening = True
        try:
            super().open()
        finally:
            self._opening = False

    def reset_input_buffer(self):
        if not self._opening:
            super().reset_input_buffer()


def open_port(port: str, **kwargs):
    """A pyserial port for a device path or URL; ``socket://`` keeps early input."""
    if port.lower().startswith("socket://"):
        return _KeepEarlyInput(port, **kwargs)
    return serial.serial_for_url(port, **kwargs)


class Session:
    """An open port to a lamp that has been heard from (banner or INFO)."""

    def __init__(self, args, log, port: str | None = None, *, keep_refused: bool = False):
        """``keep_refused``: a board whose banner or INFO this tool refuses (another protocol,
        a malformed reply) keeps the port open with ``refused`` set (batch sets the board aside
        and waits for the next) instead of raising."""
        self.log = log
        self.refused: ProvisionError | None = None
        self.port = port = port or args.port
        try:
            self.ser = open_port(port, baudrate=args.baud, timeout=POLL_S,
                                 write_timeout=max(1.0, args.timeout))
        except (serial.SerialException, ValueError, OSError) as e:
            not_serial = _not_a_serial_port(port, e)
            if not_serial:
                raise ProvisionError(EXIT_NO_DEVICE, f"cannot open {port}: it is {not_serial}, not a "
                                                     f"serial port. {_port_hint(port)}") from None
            raise ProvisionError(EXIT_NO_DEVICE, f"cannot open {port}: {e}. {_port_hint(port)}") from None
        self.link = LampLink(self.ser, timeout_s=args.timeout, retries=args.retries, log=log)
        try:
            self.info = self._hello(args.banner_timeout)
        except ProvisionError as e:
            if not (keep_refused and e.exit_code == EXIT_DEVICE_ERROR):
                self.ser.close()
                raise
            self.info, self.refused = None, e
        except BaseException:
            self.ser.close()
            raise

    def _hello(self, banner_timeout_s: float) -> LampInfo:
        info = self.link.wait_banner(banner_timeout_s) if banner_timeout_s > 0 else None
        if info is None:
            if banner_timeout_s > 0:
                self.log(f"no READY banner within {banner_timeout_s:g} s "
                         f"(a board without auto-reset, or a banner damaged on the line); asking with INFO")
            info = self.get_info()
        return check_protocol(info)

    def get_info(self) -> LampInfo:
        _, keyed = self.link.request("INFO", "INFO")
        return LampInfo.from_fields("INFO", keyed)

    def get_id(self) -> int | None:
        positional, keyed = self.link.request("GETID", "ID")
        return _parse_id(positional, keyed, "ID")

    def set_id(self, lamp_id: int) -> None:
        positional, keyed = self.link.request(f"SETID,{lamp_id}", "OK")
        if positional[:1] != ["SETID"] or _parse_id(positional[1:], keyed, "OK,SETID") != lamp_id:
            raise ProvisionError(EXIT_VERIFY, f"SETID,{lamp_id} was answered with OK,{','.join(positional)}")

    def close(self) -> None:
        self.ser.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def check_protocol(info: LampInfo) -> LampInfo:
    if info.protocol != PROTOCOL_VERSION:
        raise ProvisionError(EXIT_DEVICE_ERROR,
                             f"the lamp speaks protocol {info.protocol}, this tool speaks "
                             f"{PROTOCOL_VERSION}; use a matching tools/provision.py")
    return info


def _parse_id(fields: list[str], keyed: dict, what: str) -> int | None:
    """The ID of an ``ID`` or ``OK,SETID`` reply: exactly ``none`` or ASCII digits 0..255,
    and nothing else (``ID,5,id=7`` is no answer: which one would it be?)."""
    lamp_id = _id_from_text(fields[0]) if len(fields) == 1 and not keyed else _BAD
    if lamp_id is _BAD:
        text = ",".join([what] + fields + [f"{k}={v}" for k, v in keyed.items()])
        raise ProvisionError(EXIT_DEVICE_ERROR,
                             f"the lamp replied {text}: not a lamp ID "
                             f"(none or {lampdb.ID_MIN}..{lampdb.ID_MAX}); its firmware may be faulty")
    return lamp_id


def _not_a_serial_port(port: str, error: Exception) -> str | None:
    """What a --port path is when it is no serial port (pyserial says only "Inappropriate
    ioctl for device" for /dev/null or a regular file), else None."""
    if "://" in port:
        return None
    try:
        mode = os.stat(port).st_mode
    except OSError:
        return None
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISREG(mode):
        return "a regular file"
    if "Inappropriate ioctl" in str(error):
        return "a device that is not a terminal"
    return None


def _port_hint(port: str) -> str:
    if port.startswith("socket://"):
        return "Is the bridge (e.g. hil_sim) listening on that host and port?"
    if "://" in port:
        return "Check the URL (pyserial URL handlers: socket://, rfc2217://, loop://)."
    return ("Check that the lamp is plugged in (ls /dev/serial/by-id/), that no other program "
            "(serial monitor, avrdude) has the port open, and that you may use it "
            "(member of the dialout group).")


# -- commands -------------------------------------------------------------------------------

def cmd_info(args, log) -> int:
    with Session(args, log) as s:
        info = s.get_info()
        if s.info.source == "READY":
            print(f"banner: firmware {s.info.firmware}, protocol {s.info.protocol}, "
                  f"ID {_id_text(s.info.lamp_id)}")
        print(f"firmware: {info.firmware}")
        print(f"protocol: {info.protocol}")
        print(f"id: {_id_text(info.lamp_id)}")
        for key, value in info.fields.items():
            if key not in ("fw", "proto", "id"):
                print(f"{key}: {value}")
    return EXIT_OK


def cmd_get_id(args, log) -> int:
    with Session(args, log) as s:
        lamp_id = s.get_id()
    print("none" if lamp_id is None else lamp_id)
    return EXIT_OK


def cmd_set_id(args, log) -> int:
    """SETID, verify with GETID, record in the database; the order is in the module docstring."""
    db_path = Path(args.db)
    if args.at is None:
        return _set_id_unrecorded(args, log, db_path)
    programmed = False
    try:
        # The write lock is held while the lamp is programmed, so the conflict check (and
        # the free ID) still holds at COMMIT; any failure before COMMIT rolls back, and a
        # database that did not exist is not created.
        with lampdb.write_transaction(db_path, force=args.force) as db:
            lamp = lampdb.Lamp(_next_free_id(db, db_path) if args.next_free else args.id,
                               args.at, args.radius, args.label)
            _refuse_conflicts(db.check_conflicts(lamp), args, db_path)
            with Session(args, log) as s:
                info = _program_through_a_cut(s, args, lamp.id, log)
            programmed = True
            row = lampdb.Lamp(lamp.id, lamp.position_m, lamp.radius_m, lamp.label,
                              provisioned_at=lampdb.utc_now_iso(),
                              firmware_version=info.firmware)
            replaced = db.add(row, force=args.force)
    except (sqlite3.Error, lampdb.LampDBError) as e:
        if programmed:
            raise ProvisionError(
                EXIT_DB_ERROR, f"the lamp now has ID {lamp.id}, but recording it in {db_path} "
                               f"failed: {e}. Fix the database and run set-id again with --force") from None
        raise ProvisionError(EXIT_DB_ERROR, f"database {db_path}: {e}; the lamp was not changed") from None
    for old in replaced:
        log(f"replaced database entry: lamp {old.id} at {lampdb.format_position(old.position_m)}"
            + (f" ({old.label})" if old.label else ""))
    print(f"recorded lamp {row.id} at {lampdb.format_position(row.position_m)}, radius "
          f"{row.radius_m:g} m, in {db_path}")
    return EXIT_OK


def _set_id_unrecorded(args, log, db_path: Path) -> int:
    """set-id without --at: no row to write, but an existing database is still asked
    whether another lamp has this ID (no database is created)."""
    if db_path.exists():
        with _open_db(db_path) as db:
            try:
                known = db.get(args.id) if args.id in db else None
            except lampdb.LampDBError as e:
                raise ProvisionError(EXIT_DB_ERROR, f"{e}; the lamp was not changed") from None
            if known is not None:
                _refuse_conflicts([lampdb.Conflict(known, "id")], args, db_path)
    with Session(args, log) as s:
        _program_through_a_cut(s, args, args.id, log)
    log(f"note: not recorded in {db_path} (give --at X,Y,Z to record the lamp)")
    return EXIT_OK


def _next_free_id(db: lampdb.LampDB, db_path: Path) -> int:
    """The lowest lamp ID the database does not have (call inside its write transaction)."""
    taken = {lamp.id for lamp in db.all()}
    for lamp_id in range(lampdb.ID_MIN, lampdb.ID_MAX + 1):
        if lamp_id not in taken:
            return lamp_id
    raise ProvisionError(EXIT_DB_CONFLICT, f"{db_path} already has every ID "
                                           f"{lampdb.ID_MIN}..{lampdb.ID_MAX}")


def _open_db(db_path: Path) -> lampdb.LampDB:
    """An existing database, opened read-only (writers use lampdb.write_transaction)."""
    try:
        return lampdb.LampDB(db_path, readonly=True)
    except lampdb.LampDBError as e:
        raise ProvisionError(EXIT_DB_ERROR, f"{e}; the lamp was not changed") from None


def _refuse_conflicts(conflicts, args, db_path) -> None:
    if conflicts and not args.force:
        raise ProvisionError(EXIT_DB_CONFLICT,
                             f"refusing: {'; '.join(c.describe() for c in conflicts)} in {db_path}. "
                             f"The lamp was not changed. Use --force to replace the old entry")


def _program(s: Session, lamp_id: int, log) -> LampInfo:
    """SETID on a connected lamp, read back with GETID; returns what the lamp said at connect."""
    log(f"lamp on {s.port}: firmware {s.info.firmware}, ID {_id_text(s.info.lamp_id)}")
    s.set_id(lamp_id)
    got = s.get_id()
    if got != lamp_id:
        raise ProvisionError(EXIT_VERIFY,
                             f"verify failed: after SETID,{lamp_id} the lamp reports ID "
                             f"{_id_text(got)}; nothing recorded")
    print(f"lamp ID set to {lamp_id} and verified (was {_id_text(s.info.lamp_id)})")
    return s.info


def _program_through_a_cut(s: Session, args, lamp_id: int, log) -> LampInfo:
    """_program, and if the port goes away during SETID or its read-back (the lamp lost
    power, the cable was pulled), find the lamp again and say which ID it has: its record
    is written so that a cut leaves the old ID or the new one (docs/protocol.md §3), and
    only the new one, read back, counts as done.  Returns what the lamp said at connect."""
    old = s.info.lamp_id
    try:
        return _program(s, lamp_id, log)
    except (serial.SerialException, OSError) as e:
        lost = f"{e}".rstrip(".")
    s.close()
    log(f"lost the connection to {s.port} during SETID,{lamp_id} ({lost}); waiting up to "
        f"{RECONNECT_S:g} s for the lamp to come back, to read its ID")
    back = _reconnect(args, log, s.port)
    if back is None:
        raise ProvisionError(EXIT_NO_RESPONSE,
                             f"lost the connection to {s.port} during SETID,{lamp_id} ({lost}), and "
                             f"the lamp did not come back within {RECONNECT_S:g} s: it has its old ID "
                             f"{_id_text(old)} or the new one {lamp_id}, nothing else; nothing "
                             f"recorded. Check the power and the cable, then run get-id")
    with back:
        got = back.get_id()
        if got == lamp_id:
            print(f"lamp ID set to {lamp_id} and verified after the connection was lost and "
                  f"came back (was {_id_text(old)})")
            return back.info
    if got == old:
        raise ProvisionError(EXIT_NO_RESPONSE,
                             f"lost the connection to {s.port} during SETID,{lamp_id} ({lost}); the lamp "
                             f"is back and still has its old ID {_id_text(old)}: the write did not "
                             f"happen (its EEPROM record is intact); nothing recorded. Check the "
                             f"lamp's power and run the same command again")
    raise ProvisionError(EXIT_VERIFY,
                         f"lost the connection to {s.port} during SETID,{lamp_id} ({lost}); the lamp "
                         f"came back with ID {_id_text(got)}, neither its old ID {_id_text(old)} nor "
                         f"the new one: another board on the port? nothing recorded")


def _reconnect(args, log, port: str) -> Session | None:
    """A new session with the lamp on ``port`` within RECONNECT_S, or None."""
    deadline = time.monotonic() + RECONNECT_S
    while True:
        try:
            return Session(args, log, port=port)
        except ProvisionError as e:
            if e.exit_code not in (EXIT_NO_DEVICE, EXIT_NO_RESPONSE):
                raise
        except (serial.SerialException, OSError):
            pass
        if time.monotonic() >= deadline:
            return None
        time.sleep(0.2)


# -- argument parsing ---------------------------------------------------------------------

# Numbers are ASCII decimals only (lampdb.parse_decimal): int() and float() would take
# "1_7", "+17" and full-width or Arabic-Indic digits, and str.isdigit() takes those digits.
_WHOLE = re.compile(r"[0-9]{1,9}")


def _lamp_id(text: str) -> int:
    if not re.fullmatch(r"[0-9]{1,10}", text):
        raise argparse.ArgumentTypeError(f"lamp ID must be an integer 0..255 in ASCII digits, got {text!r}")
    value = int(text)
    if not lampdb.ID_MIN <= value <= lampdb.ID_MAX:
        raise argparse.ArgumentTypeError(f"lamp ID must be 0..255, got {value}")
    return value


def _decimal(text: str) -> float | None:
    try:
        return lampdb.parse_decimal(text, "")
    except ValueError:
        return None


def _position(text: str):
    xyz = [_decimal(p) for p in text.split(",")]
    if len(xyz) != 3 or None in xyz:
        raise argparse.ArgumentTypeError(f"position must be X,Y,Z in metres, e.g. 1.2,3.4,2.75; got {text!r}")
    ok, wording = lampdb.LIMITS["position"]
    if not all(ok(v) for v in xyz):
        raise argparse.ArgumentTypeError(f"position must be {wording} on every axis "
                                         f"(|X|, |Y|, |Z| <= {lampdb.POSITION_LIMIT_M:g}), got {text!r}")
    return xyz


def _radius(text: str) -> float:
    value = _decimal(text)
    ok, wording = lampdb.LIMITS["radius"]
    if value is None or not ok(value):
        raise argparse.ArgumentTypeError(f"radius must be {wording}, got {text!r}")
    return value


def _seconds(*, zero_ok: bool):
    """An argparse type: seconds, an ASCII decimal > 0 (>= 0 if ``zero_ok``), up to MAX_WAIT_S."""
    def parse(text: str) -> float:
        value = _decimal(text)
        if value is None or not (0 <= value <= MAX_WAIT_S) or (value == 0 and not zero_ok):
            what = "a number of seconds >= 0" if zero_ok else "a positive number of seconds"
            raise argparse.ArgumentTypeError(f"must be {what} up to {MAX_WAIT_S:g}, got {text!r}")
        return value
    return parse


def _positive_int(text: str) -> int:
    if not _WHOLE.fullmatch(text) or int(text) == 0:
        raise argparse.ArgumentTypeError(f"must be a whole number > 0, got {text!r}")
    return int(text)


def _non_negative_int(text: str) -> int:
    if not _WHOLE.fullmatch(text):
        raise argparse.ArgumentTypeError(f"must be a whole number >= 0, got {text!r}")
    return int(text)


def _non_negative(text: str) -> float:
    value = _decimal(text)
    if value is None or not value >= 0:
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text!r}")
    return value


# pyserial's socket:// URL, as its from_url() takes it.  It misreports a missing or
# out-of-range port or an unknown option (as "'debug|info|warning|error'", or "'<=' not
# supported between instances of 'int' and 'NoneType'"): checked here instead.
_SOCKET_URL = re.compile(r"socket://(?:\[[0-9A-Fa-f:.]*\]|[^:/?#\[\]]*):(?P<port>[0-9]{1,5})"
                         r"(?:\?logging=(?:debug|info|warning|error))?", re.IGNORECASE)


def _port(text: str) -> str:
    """A port as given; a socket:// URL must be socket://HOST:PORT[?logging=LEVEL]."""
    if text[:9].lower() == "socket://":
        m = _SOCKET_URL.fullmatch(text)
        if m is None or not 1 <= int(m["port"]) <= 65535:
            raise argparse.ArgumentTypeError(
                f"a socket:// URL is socket://HOST:PORT with PORT 1..65535, optionally "
                f"?logging=debug|info|warning|error; got {text!r}")
    return text


def _label(text: str) -> str:
    """One line of text: a control character would end up in the database and, printed,
    could drive the terminal of whoever lists it."""
    if lampdb.has_control_characters(text):
        raise argparse.ArgumentTypeError(f"label must be one line of text without control characters, "
                                         f"got {text!r}")
    return text


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="provision.py", description=__doc__.splitlines()[0], epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--port", "-p", required=True, action="append", type=_port,
                        help="serial device (/dev/ttyUSB0, COM3) or pyserial URL (socket://HOST:PORT); "
                             "batch takes several")
    parser.add_argument("--baud", "-b", type=_positive_int, default=115200,
                        help="baud rate (default %(default)s, what the firmware uses)")
    parser.add_argument("--timeout", type=_seconds(zero_ok=False), default=1.0, metavar="S",
                        help="seconds to wait for each reply (default %(default)s)")
    parser.add_argument("--retries", type=_non_negative_int, default=3, metavar="N",
                        help="further attempts after a failed request (default %(default)s)")
    parser.add_argument("--banner-timeout", type=_seconds(zero_ok=True), default=3.0, metavar="S",
                        help="seconds to wait for the READY banner after opening the port "
                             "(board reset); 0 skips the wait (default %(default)s)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    sub.add_parser("info", help="print the lamp's firmware, protocol and ID")
    sub.add_parser("get-id", help="print the lamp's ID (or none)")
    p = sub.add_parser("set-id", help="write the lamp's ID, verify it, record it in the database",
                       epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("id", type=_lamp_id, metavar="ID", nargs="?", help="lamp ID, 0..255")
    p.add_argument("--next-free", action="store_true",
                   help="instead of ID: the lowest ID the database does not have (needs --at)")
    p.add_argument("--at", type=_position, metavar="X,Y,Z",
                   help="lamp centre in metres, world frame (right-handed, z up); "
                        "without it nothing is recorded")
    p.add_argument("--radius", type=_radius, default=DEFAULT_RADIUS_M, metavar="R",
                   help="lamp disc radius in metres (default %(default)s)")
    p.add_argument("--label", type=_label, default="", help="free text, e.g. the room (one line)")
    p.add_argument("--db", default="lamps.db", metavar="PATH", help="lamp database (default %(default)s)")
    p.add_argument("--force", action="store_true",
                   help="replace a database entry with the same ID or within 1 cm")
    b = sub.add_parser("batch", help="provision lamps from a plan CSV, one board after another",
                       description=BATCH_DOC, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    b.add_argument("plan", metavar="PLAN.csv", help="planned lamps: id,x,y,z,radius[,label] (metres)")
    b.add_argument("--db", default="lamps.db", metavar="PATH", help="lamp database (default %(default)s)")
    b.add_argument("--force", action="store_true",
                   help="go ahead despite conflicts with the database, and overwrite boards that have an ID")
    b.add_argument("--wait", type=_non_negative, default=0.0, metavar="S",
                   help="give up (exit 3) when no board appears within S seconds (default 0: wait for ever)")
    return parser


def _join_negative_at(argv: list[str]) -> list[str]:
    """``--at -1.5,2,3`` -> ``--at=-1.5,2,3``: argparse would take -1.5,2,3 for an option."""
    out = []
    i = 0
    while i < len(argv):
        if argv[i] == "--at" and i + 1 < len(argv) and re.match(r"-[0-9.]", argv[i + 1]):
            out.append(f"--at={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


def cmd_batch(args, log) -> int:
    from tools.batch import cmd_batch as run_batch
    return run_batch(args, log)


COMMANDS = {"info": cmd_info, "get-id": cmd_get_id, "set-id": cmd_set_id, "batch": cmd_batch}


def _check_args(parser, args) -> None:
    """What argparse cannot say: one --port except for batch; set-id's ID or --next-free."""
    args.ports = args.port
    if len(args.port) > 1 and args.command != "batch":
        parser.error(f"{args.command} takes one --port, got {len(args.port)}")
    args.port = args.port[0]
    if args.command == "set-id":
        if (args.id is None) == (not args.next_free):
            parser.error("set-id: give an ID or --next-free (not both)")
        if args.next_free and args.at is None:
            parser.error("set-id --next-free needs --at X,Y,Z (the ID is taken in the database)")


def main(argv=None) -> int:
    """Run the tool; returns the exit code (see EPILOG)."""
    parser = build_parser()
    try:
        argv = _join_negative_at(sys.argv[1:] if argv is None else list(argv))
        for arg in argv:        # Python 3.11's argparse gives `--option=--` an empty list
            if arg.startswith("--") and arg.endswith("=--"):
                parser.error(f"{arg}: '--' is not a value")
        args = parser.parse_args(argv)
        _check_args(parser, args)
    except SystemExit as e:                 # --help (0) or a usage error (2)
        return int(e.code or 0)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    # A file name that is not UTF-8 (--db $'\xff.db': os.fsdecode's surrogates) prints escaped,
    # as Python prints it on stderr, rather than as a UnicodeEncodeError after the lamp is set.
    if hasattr(sys.stdout, "reconfigure"):
        sys.stdout.reconfigure(errors="backslashreplace")
    restore = _terminate_as_interrupt()
    try:
        return COMMANDS[args.command](args, log)
    except ProvisionError as e:
        print(f"provision.py: error: {e}", file=sys.stderr)
        return e.exit_code
    except serial.SerialException as e:
        # The port went away after it opened: unplugged, lamp lost power, bridge closed.
        print(f"provision.py: error: lost the connection to {args.port}: {e}. Check the cable "
              f"and the lamp's power; after set-id, run get-id to see which ID the lamp has",
              file=sys.stderr)
        return EXIT_NO_RESPONSE
    except KeyboardInterrupt:
        if args.command == "batch":
            print("provision.py: interrupted; the lamps recorded so far are in the database: "
                  "run the same command to go on", file=sys.stderr)
        else:
            print("provision.py: interrupted (nothing recorded; if a SETID was on its way, "
                  "run get-id to see the lamp's ID)", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        restore()


def _terminate_as_interrupt():
    """SIGTERM (kill, a service manager, a closed terminal's shell) raises KeyboardInterrupt,
    so it unwinds as Ctrl-C does: the open transaction rolls back and the temporary file of
    a database being created is removed.  Returns what puts the previous handler back (a
    no-op off the main thread, where Python allows no handler: hil_sim record's threads)."""
    def interrupt(signum, frame):
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, interrupt)
    except ValueError:
        return lambda: None
    return lambda: signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)


if __name__ == "__main__":
    # Run as tools.provision, the module tools/batch.py imports: one ProvisionError class.
    from tools.provision import main as _main
    sys.exit(_main())
