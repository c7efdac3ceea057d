"""tools/provision.py and tools/framing.py.

Three layers:
* framing unit tests (CRC-16/XMODEM line framing of docs/protocol.md §2);
* failure modes the real firmware cannot produce, against a small fake lamp served on a
  local TCP socket and reached through real pyserial ``socket://``;
* the real path: the real firmware in the simulator (hil_sim.lamp.SimLamp).
"""
from __future__ import annotations

import os
import re
import select
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from hypothesis import given, strategies as st

from receiver import lampdb
from tools import provision
from tools.framing import (ChecksumError, FrameError, MAX_REQUEST_BYTES, crc16, frame,
                           parse_fields, parse_line)

ROOT = Path(__file__).resolve().parents[1]

# -- framing --------------------------------------------------------------------------------

body_chars = st.characters(min_codepoint=0x20, max_codepoint=0x7E, blacklist_characters="$*")
bodies = st.text(body_chars, min_size=0, max_size=MAX_REQUEST_BYTES - 6)


def test_crc_is_xmodem_check_value():
    # The CRC-16/XMODEM catalogue check value; the firmware's _crc_xmodem_update agrees.
    assert crc16(b"123456789") == 0x31C3


def test_frame_layout():
    line = frame("SETID,42")
    assert line.startswith(b"$SETID,42*") and line.endswith(b"\n")
    assert line[10:14] == b"%04X" % crc16(b"SETID,42")
    assert frame(b"GETID") == frame("GETID")


@given(bodies)
def test_frame_parse_round_trip(body):
    assert parse_line(frame(body)) == body
    assert parse_line(frame(body).rstrip(b"\n") + b"\r\n") == body   # CR before LF ignored


@given(bodies.filter(bool), st.data())
def test_any_changed_body_character_is_a_checksum_error(body, data):
    line = bytearray(frame(body))
    i = data.draw(st.integers(1, len(body)))            # inside BODY
    new = data.draw(body_chars.filter(lambda c: c != chr(line[i])))
    line[i] = ord(new)
    with pytest.raises(ChecksumError):
        parse_line(bytes(line))


@pytest.mark.parametrize("line, words", [
    (b"GETID*997F", "leading '$'"),
    (b"$GETID997F", "no '*'"),
    (b"$GETID*997", "4 uppercase hex"),
    (b"$GETID*997f", "4 uppercase hex"),
    (b"$GETID*99 7F", "4 uppercase hex"),
    (b"$GE\x01TID*997F", "printable"),
])
def test_malformed_lines_are_frame_errors_not_checksum_errors(line, words):
    with pytest.raises(FrameError, match=re.escape(words)) as info:
        parse_line(line)
    assert not isinstance(info.value, ChecksumError)


@pytest.mark.parametrize("body", ["A*B", "$A", "caf\u00e9", "A\nB"])
def test_frame_refuses_bodies_that_cannot_be_framed(body):
    with pytest.raises((FrameError, UnicodeEncodeError)):
        frame(body)


def test_parse_fields():
    assert parse_fields("INFO,fw=1.0.0,proto=1,id=none,seq=3") == (
        "INFO", [], {"fw": "1.0.0", "proto": "1", "id": "none", "seq": "3"})
    assert parse_fields("OK,SETID,7") == ("OK", ["SETID", "7"], {})
    assert parse_fields("ERR,RANGE") == ("ERR", ["RANGE"], {})


# -- a fake lamp on a TCP socket ------------------------------------------------------------

class FakeLamp:
    """Speaks docs/protocol.md §2 on 127.0.0.1, one connection at a time, with knobs for
    the failures the real firmware cannot produce.  ``requests`` records every request
    body it received."""

    def __init__(self, *, banner=True, lamp_id=None, corrupt_replies=0, silent=False,
                 error_for=None, getid_lies=False, err_checksum_once=False, hang_up=False,
                 err_once=None, banner_delay_s=0.05, banner_body=None, info_body=None,
                 id_reply=None):
        self.banner = banner
        self.lamp_id = lamp_id
        self.corrupt_replies = corrupt_replies
        self.silent = silent
        self.error_for = error_for or {}       # command -> ERR code
        self.getid_lies = getid_lies
        self.err_once = "CHECKSUM" if err_checksum_once else err_once   # ERR code for the 1st request
        self.hang_up = hang_up                 # close the connection at the first request
        self.banner_delay_s = banner_delay_s   # from the connect to the banner
        self.banner_body = banner_body         # a READY body instead of the real one
        self.info_body = info_body             # an INFO body instead of the real one
        self.id_reply = id_reply               # the field of every ID reply instead of the ID
        self.requests: list[str] = []
        self._server = socket.create_server(("127.0.0.1", 0))
        self._server.settimeout(0.1)
        self.url = f"socket://127.0.0.1:{self._server.getsockname()[1]}"
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(5)
        self._server.close()

    def commands(self) -> list[str]:
        return [r.split(",")[0] for r in self.requests]

    def _id(self):
        return "none" if self.lamp_id is None else str(self.lamp_id)

    def _serve(self):
        while not self._stop.is_set():
            try:
                conn, _ = self._server.accept()
            except socket.timeout:
                continue
            with conn:
                self._session(conn)

    def _send(self, conn, body):
        line = frame(body)
        if self.corrupt_replies > 0:
            self.corrupt_replies -= 1
            line = line[:-3] + (b"0" if line[-3:-2] != b"0" else b"1") + line[-2:]  # wrong CRC
        conn.sendall(line)

    def _session(self, conn):
        conn.settimeout(0.1)
        if self.banner:
            # A real board's bootloader runs first.  Sending at once would also race
            # pyserial's socket:// open(), which discards input already received.
            time.sleep(self.banner_delay_s)
            conn.sendall(b"\x00\xff boot noise\r\n")          # what a bootloader might leave
            conn.sendall(frame(self.banner_body or f"READY,fw=1.0.0,proto=1,id={self._id()}"))
        buf = b""
        while not self._stop.is_set():
            try:
                chunk = conn.recv(256)
            except socket.timeout:
                continue
            except OSError:
                return
            if not chunk:
                return
            buf += chunk
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                try:
                    body = parse_line(line)
                except ChecksumError:
                    conn.sendall(frame("ERR,CHECKSUM"))
                    continue
                except FrameError:
                    conn.sendall(frame("ERR,FRAMING"))
                    continue
                self.requests.append(body)
                if self.hang_up:
                    return
                if self.silent:
                    continue
                self._answer(conn, body)

    def _answer(self, conn, body):
        cmd, *args = body.split(",")
        if self.err_once:
            code, self.err_once = self.err_once, None
            conn.sendall(frame(f"ERR,{code}"))
            return
        if cmd in self.error_for:
            conn.sendall(frame(f"ERR,{self.error_for[cmd]}"))
        elif cmd == "INFO":
            self._send(conn, self.info_body or
                       f"INFO,fw=1.0.0,proto=1,id={self._id()},seq=0,chip_cycles=800,frame_chips=30")
        elif cmd == "GETID":
            if self.id_reply is not None:
                self._send(conn, f"ID,{self.id_reply}")
            else:
                self._send(conn, "ID," + (str((self.lamp_id + 1) % 256) if self.getid_lies else self._id()))
        elif cmd == "SETID" and len(args) == 1 and args[0].isdigit():
            self.lamp_id = int(args[0])
            self._send(conn, f"OK,SETID,{self.lamp_id}")
        else:
            conn.sendall(frame("ERR,UNKNOWN"))


# Reply timeout and banner wait short enough for quick tests, long enough that a loaded
# CI machine does not turn a slow fake into a spurious retry.
TIMEOUT_S, BANNER_S = 1.0, 1.0
FAST = ["--timeout", str(TIMEOUT_S), "--retries", "2", "--banner-timeout", str(BANNER_S)]


def run_tool(capsys, *argv):
    code = provision.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_get_id_after_banner(capsys):
    with FakeLamp(lamp_id=42) as lamp:
        code, out, err = run_tool(capsys, "--port", lamp.url, *FAST, "get-id")
    assert (code, out.strip()) == (0, "42")
    assert lamp.commands() == ["GETID"]                 # the banner made INFO unnecessary


def test_no_banner_falls_back_to_info(capsys):
    with FakeLamp(banner=False, lamp_id=None) as lamp:
        t0 = time.monotonic()
        code, out, err = run_tool(capsys, "--port", lamp.url, *FAST, "get-id")
        elapsed = time.monotonic() - t0
    assert (code, out.strip()) == (0, "none")
    assert "no READY banner within 1 s" in err
    assert lamp.commands() == ["INFO", "GETID"]
    assert BANNER_S <= elapsed < BANNER_S + 2 * TIMEOUT_S   # waited for the banner, no retry


def test_corrupted_replies_are_retried_with_reason(capsys):
    with FakeLamp(lamp_id=9, corrupt_replies=2) as lamp:
        code, out, err = run_tool(capsys, "--port", lamp.url, *FAST, "get-id")
    assert (code, out.strip()) == (0, "9")
    assert err.count("corrupted reply") == 2
    assert "GETID: attempt 1 of 3 failed: corrupted reply" in err
    assert lamp.commands() == ["GETID"] * 3


def test_err_checksum_from_lamp_is_retried(capsys):
    with FakeLamp(lamp_id=3, err_checksum_once=True) as lamp:
        code, out, err = run_tool(capsys, "--port", lamp.url, *FAST, "get-id")
    assert (code, out.strip()) == (0, "3")
    assert "received a corrupted request (ERR,CHECKSUM)" in err
    assert lamp.commands() == ["GETID", "GETID"]   # the banner was seen: no INFO


def test_err_toolong_from_lamp_is_retried(capsys, tmp_path):
    # Our request arrived longer than 40 bytes: noise on the line ran into it; sent again, it fits.
    with FakeLamp(lamp_id=None, err_once="TOOLONG") as lamp:
        code, out, err = run_tool(capsys, "--port", lamp.url, *FAST, "set-id", "12",
                                  "--db", str(tmp_path / "lamps.db"))
    assert code == 0, err
    assert "SETID: attempt 1 of 3 failed: the lamp received a corrupted request (ERR,TOOLONG)" in err
    assert lamp.commands() == ["SETID", "SETID", "GETID"] and lamp.lamp_id == 12


def test_too_many_corrupted_replies_is_no_response(capsys):
    with FakeLamp(lamp_id=9, corrupt_replies=10) as lamp:
        code, out, err = run_tool(capsys, "--port", lamp.url, *FAST, "get-id")
    assert code == provision.EXIT_NO_RESPONSE == 4
    assert "no valid reply after 3 attempt(s); last: corrupted reply" in err


def test_lamp_that_never_answers_exits_4(capsys):
    with FakeLamp(banner=False, silent=True) as lamp:
        t0 = time.monotonic()
        code, out, err = run_tool(capsys, "--port", lamp.url, *FAST, "get-id")
        elapsed = time.monotonic() - t0
    assert code == 4 and out == ""
    assert "no reply within 1 s" in err and "Check --port, --baud (115200)" in err
    assert lamp.commands() == ["INFO"] * 3           # 1 + --retries 2, then it gives up
    assert BANNER_S + 3 * TIMEOUT_S <= elapsed < BANNER_S + 3 * TIMEOUT_S + 2.0


def test_connection_lost_midway_exits_4_with_advice(capsys):
    with FakeLamp(lamp_id=5, hang_up=True) as lamp:
        code, out, err = run_tool(capsys, "--port", lamp.url, *FAST, "set-id", "6")
    # set-id reconnects to read the ID, and the lamp hangs up again at that GETID
    assert code == provision.EXIT_NO_RESPONSE and lamp.commands() == ["SETID", "GETID"]
    assert "lost the connection" in err and "run get-id" in err


class _PtyWriter:
    """``sendall`` onto a pty master, so FakeLamp can answer on a device path."""

    def __init__(self, fd):
        self.fd = fd

    def sendall(self, data: bytes) -> None:
        os.write(self.fd, data)


def test_device_path_on_a_pty_without_auto_reset(capsys):
    # A serial *device path* (a pty: termios works, DTR ioctls would not), and a board
    # that does not reset on open: no banner arrives, the tool falls back to INFO.
    master, slave = os.openpty()
    fake = FakeLamp(banner=False, lamp_id=77)      # only its answers are used, not its socket
    fake._server.close()
    stop = threading.Event()

    def serve():
        buf = b""
        while not stop.is_set():
            if not select.select([master], [], [], 0.05)[0]:
                continue
            try:
                buf += os.read(master, 256)
            except OSError:
                return
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                body = parse_line(line)
                fake.requests.append(body)
                fake._answer(_PtyWriter(master), body)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        code, out, err = run_tool(capsys, "--port", os.ttyname(slave), *FAST, "get-id")
    finally:
        stop.set()
        thread.join(5)
        os.close(master)
        os.close(slave)
    assert (code, out.strip()) == (0, "77"), err
    assert "asking with INFO" in err and fake.commands() == ["INFO", "GETID"]


def test_err_range_is_final_and_leaves_database_alone(capsys, tmp_path):
    db = tmp_path / "lamps.db"
    with FakeLamp(lamp_id=1, error_for={"SETID": "RANGE"}) as lamp:
        code, out, err = run_tool(capsys, "--port", lamp.url, *FAST, "set-id", "7",
                                  "--at", "1,2,3", "--db", str(db))
    assert code == provision.EXIT_DEVICE_ERROR == 5
    assert "ERR,RANGE" in err and "retrying" not in err
    assert lamp.commands() == ["SETID"]               # no retry of a refusal
    assert not db.exists()                            # a failed run creates no database


def test_verify_mismatch_exits_6_and_records_nothing(capsys, tmp_path):
    db = tmp_path / "lamps.db"
    with FakeLamp(lamp_id=1, getid_lies=True) as lamp:
        code, out, err = run_tool(capsys, "--port", lamp.url, *FAST, "set-id", "7",
                                  "--at", "1,2,3", "--db", str(db))
    assert code == provision.EXIT_VERIFY == 6
    assert "verify failed" in err and "reports ID 8" in err
    assert not db.exists()


def test_set_id_records_row_and_conflict_refused_before_lamp_is_touched(capsys, tmp_path):
    db = tmp_path / "lamps.db"
    with FakeLamp(lamp_id=None) as lamp:
        code, out, err = run_tool(capsys, "--port", lamp.url, *FAST, "set-id", "7",
                                  "--at", "1.5,2.0,2.75", "--radius", "0.1", "--label", "hall",
                                  "--db", str(db))
        assert code == 0, err
        assert "recorded lamp 7 at (1.500, 2.000, 2.750) m" in out
        assert lamp.commands() == ["SETID", "GETID"]
        # Same position (5 mm off), new ID: refused, and the lamp never hears a SETID.
        code, out, err = run_tool(capsys, "--port", lamp.url, *FAST, "set-id", "8",
                                  "--at", "1.505,2.0,2.75", "--db", str(db))
        assert code == provision.EXIT_DB_CONFLICT == 7
        assert "lamp 7 is already at (1.500, 2.000, 2.750) m" in err and "--force" in err
        assert "was not changed" in err
        assert lamp.commands() == ["SETID", "GETID"] and lamp.lamp_id == 7
    with lampdb.LampDB(db) as d:
        row = d.get(7)
        assert row.position_m.tolist() == [1.5, 2.0, 2.75] and row.radius_m == 0.1
        assert row.label == "hall" and row.firmware_version == "1.0.0"
        assert row.provisioned_at.endswith("Z") and 8 not in d


def test_database_failure_after_programming_says_what_state_things_are_in(capsys, tmp_path, monkeypatch):
    # A disk that fails at the last moment can't be produced with a real file on demand,
    # so the row write itself is made to fail.
    def failing_add(self, lamp, *, force=False):
        raise sqlite3.OperationalError("disk I/O error")
    monkeypatch.setattr(lampdb.LampDB, "add", failing_add)
    db = tmp_path / "lamps.db"
    with FakeLamp(lamp_id=None) as lamp:
        code, out, err = run_tool(capsys, "--port", lamp.url, *FAST, "set-id", "7",
                                  "--at", "0,0,3", "--db", str(db))
    assert code == provision.EXIT_DB_ERROR
    assert "the lamp now has ID 7, but recording it" in err and "disk I/O error" in err
    assert lamp.lamp_id == 7
    assert not db.exists()                            # rolled back: no database was created


def test_negative_coordinates_after_at(capsys, tmp_path):
    db = tmp_path / "lamps.db"
    with FakeLamp(lamp_id=None) as lamp:
        code, out, err = run_tool(capsys, "--port", lamp.url, *FAST, "set-id", "9",
                                  "--at", "-1.5,-2,2.75", "--db", str(db))
    assert code == 0, err
    with lampdb.LampDB(db) as d:
        assert d.get(9).position_m.tolist() == [-1.5, -2.0, 2.75]


def test_set_id_without_position_checks_existing_database(capsys, tmp_path):
    db = tmp_path / "lamps.db"
    with lampdb.LampDB(db) as d:
        d.add(lampdb.Lamp(7, (0, 0, 3), 0.0875))
    with FakeLamp(lamp_id=None) as lamp:
        code, _, err = run_tool(capsys, "--port", lamp.url, *FAST, "set-id", "7", "--db", str(db))
        assert code == 7 and lamp.commands() == []
        code, _, err = run_tool(capsys, "--port", lamp.url, *FAST, "set-id", "7", "--db", str(db),
                                "--force")
        assert code == 0 and lamp.lamp_id == 7
        assert "not recorded" in err
    code, _, _ = run_tool(capsys, "--port", "socket://127.0.0.1:1", "set-id", "5",
                          "--db", str(tmp_path / "none.db"))
    assert not (tmp_path / "none.db").exists()        # no --at: no database is created
    assert code == provision.EXIT_NO_DEVICE


def test_newer_database_schema_exits_8_before_touching_lamp(capsys, tmp_path):
    db = tmp_path / "lamps.db"
    lampdb.LampDB(db).close()
    with sqlite3.connect(db) as c:
        c.execute("PRAGMA user_version = 99")
    with FakeLamp(lamp_id=None) as lamp:
        code, _, err = run_tool(capsys, "--port", lamp.url, *FAST, "set-id", "7", "--at", "0,0,3",
                                "--db", str(db))
        assert code == provision.EXIT_DB_ERROR == 8
        assert "schema version 99" in err and lamp.commands() == []


def test_cannot_open_port_exits_3(capsys, tmp_path):
    free = socket.create_server(("127.0.0.1", 0))
    port = free.getsockname()[1]
    free.close()                                      # nothing listens there now
    code, _, err = run_tool(capsys, "--port", f"socket://127.0.0.1:{port}", "info")
    assert code == provision.EXIT_NO_DEVICE == 3 and "Connection refused" in err
    code, _, err = run_tool(capsys, "--port", str(tmp_path / "ttyNONE"), "info")
    assert code == 3 and "ttyNONE" in err and "dialout" in err


@pytest.mark.parametrize("argv, words", [
    (["set-id", "256"], "0..255"),
    (["set-id", "x"], "integer"),
    (["set-id", "1", "--at", "1,2"], "X,Y,Z"),
    (["set-id", "1", "--at", "1,2,nan"], "X,Y,Z"),
    (["set-id", "1", "--at", "0,0,3", "--radius", "0"], "positive"),
    (["--retries", "-1", "info"], ">= 0"),
    (["--baud", "0", "info"], "> 0"),
    (["info", "extra"], "unrecognized"),
])
def test_usage_errors_exit_2_and_send_nothing(capsys, argv, words):
    with FakeLamp() as lamp:
        code, _, err = run_tool(capsys, "--port", lamp.url, *argv)
        assert code == 2 and words in err and lamp.requests == []


def test_script_and_module_entry_points_show_exit_codes():
    for argv in ([sys.executable, "tools/provision.py", "--help"],
                 [sys.executable, "-m", "tools.provision", "--help"]):
        r = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=30)
        assert r.returncode == 0, r.stderr
        assert "exit codes:" in r.stdout and "database conflict" in r.stdout


# -- the real firmware in the simulator ------------------------------------------------------

@pytest.fixture(params=[True, False], ids=["optiboot", "no-bootloader"])
def sim_lamp(request, firmware_build, hil_sim_build, tmp_path):
    """The real lamp firmware on a simulated ATmega328P, its UART bridged to
    socket://127.0.0.1:PORT; a new connection resets it like the DTR auto-reset.  With
    Optiboot (an Arduino Nano) the firmware answers only after the bootloader's ~1.4 s."""
    from hil_sim.lamp import SimLamp
    with SimLamp(tmp_path / "sim", bootloader=request.param) as lamp:
        yield lamp


def read_banner(url: str, timeout_s: float = 5.0) -> str:
    """Open the port (which resets the lamp) and return the banner body.  Through the tool's
    open_port: plain pyserial's socket:// open discards what arrived before it returned, and
    the simulated lamp without a bootloader sends its banner a millisecond after the connect,
    so on a loaded machine this helper itself used to miss it now and then."""
    with provision.open_port(url, baudrate=115200, timeout=0.1) as ser:
        deadline = time.monotonic() + timeout_s
        buf = b""
        while time.monotonic() < deadline:
            buf += ser.read(64)
            for line in buf.split(b"\n")[:-1]:
                if line.startswith(b"$READY"):
                    return parse_line(line)
    raise AssertionError(f"no READY banner within {timeout_s} s; got {buf!r}")


def test_real_firmware_set_id_survives_power_cycle_and_is_recorded(sim_lamp, tmp_path, capsys):
    db = str(tmp_path / "lamps.db")
    url = sim_lamp.url
    assert url.startswith("socket://")
    code, out, err = run_tool(capsys, "--port", url, "info")
    assert code == 0, err
    assert "banner: firmware 1.0.0, protocol 1, ID none" in out and "chip_cycles: 800" in out

    # --timeout 3: generous, so that on a loaded machine only a real problem retries.
    code, out, err = run_tool(capsys, "--port", url, "--timeout", "3", "set-id", "42",
                              "--at", "1.2,3.4,2.75", "--label", "lab door", "--db", db)
    assert code == 0, err
    assert "lamp ID set to 42 and verified (was none" in out
    assert "retrying" not in err                      # a clean link needs no retries

    sim_lamp.power_cycle()                            # EEPROM kept, MCU restarted
    url = sim_lamp.url                                # (the bridge may have a new port)
    assert read_banner(url) == "READY,fw=1.0.0,proto=1,id=42"
    code, out, err = run_tool(capsys, "--port", url, "get-id")
    assert (code, out.strip()) == (0, "42"), err

    with lampdb.LampDB(db) as d:
        row = d.get(42)
    assert row.position_m.tolist() == [1.2, 3.4, 2.75] and row.label == "lab door"
    assert row.radius_m == provision.DEFAULT_RADIUS_M and row.firmware_version == "1.0.0"

    # A second lamp at the same fixture (4 mm off): refused, and the lamp keeps ID 42.
    code, out, err = run_tool(capsys, "--port", url, "set-id", "43", "--at", "1.204,3.4,2.75",
                              "--db", db)
    assert code == provision.EXIT_DB_CONFLICT and "lamp 42 is already at" in err
    assert run_tool(capsys, "--port", url, "get-id")[1].strip() == "42"

    code, out, err = run_tool(capsys, "--port", url, "set-id", "43", "--at", "1.204,3.4,2.75",
                              "--db", db, "--force")
    assert code == 0, err
    assert "replaced database entry: lamp 42" in err
    assert run_tool(capsys, "--port", url, "get-id")[1].strip() == "43"
    with lampdb.LampDB(db) as d:
        assert [l.id for l in d.all()] == [43]


@pytest.mark.parametrize("sim_lamp", [True], ids=["optiboot"], indirect=True)
def test_real_firmware_without_banner_wait_recovers_from_the_boot(sim_lamp, capsys):
    # --banner-timeout 0: the first INFO goes to the bootloader and is lost; the tool
    # must retry (saying why) until the firmware answers.
    code, out, err = run_tool(capsys, "--port", sim_lamp.url, "--banner-timeout", "0",
                              "--timeout", "0.5", "--retries", "8", "get-id")
    assert (code, out.strip()) == (0, "none"), err
    assert "attempt 1 of 9 failed" in err
