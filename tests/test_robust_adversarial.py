"""Robustness, third pass (issue 13): what a hostile or clumsy user found after the first two.

Two provisioning stations creating one new database, a creator killed mid-write, SIGTERM and
Ctrl-C, a power cut during the EEPROM write (real firmware in ``python -m hil_sim serve``), a
lamp that repeats a field or floods the line, and the unbounded inputs of ``vlp
decode-waveform`` / ``vlp waveform``.  Real parts throughout: pyserial over TCP, SQLite files,
subprocesses receiving real signals.
"""
from __future__ import annotations

import binascii
import errno
import os
import re
import resource
import signal
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

from receiver import cli, lampdb
from receiver.cli import db as db_cli
from receiver.lampdb import Lamp, LampDB
from fuzz_helpers import run_main
from test_provision import FAST, FakeLamp, run_tool
from test_provision_batch import free_ports, start_serve
from tools import provision
from tools.framing import FieldError, parse_fields

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
VLP = [PY, "-c", "import sys; from receiver import cli; sys.exit(cli.main())"]


def tool(*argv: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen([PY, "tools/provision.py", *argv], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kwargs)


def wait_until(predicate, timeout_s: float = 30.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def temporaries(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if ".new" in p.name)


def interrupt_once_reading(fifo: Path, argv: list[str]) -> subprocess.CompletedProcess:
    """Run ``argv`` with ``fifo`` as its input file and send SIGINT once it is blocked reading
    it: the FIFO's write end opens only when the child has opened the read end, so the
    signal cannot land during the interpreter's start-up."""
    run = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    writer = None
    try:
        deadline = time.monotonic() + 60
        while writer is None:
            try:
                writer = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)
            except OSError as e:
                if e.errno != errno.ENXIO or run.poll() is not None or time.monotonic() > deadline:
                    raise AssertionError(f"the child never opened {fifo}: {run.poll()}") from None
                time.sleep(0.02)
        time.sleep(0.2)                   # from open() into read()
        run.send_signal(signal.SIGINT)
        out, err = run.communicate(timeout=30)
    finally:
        if writer is not None:
            os.close(writer)
        if run.poll() is None:
            run.kill()
    return subprocess.CompletedProcess(argv, run.returncode, out, err)


def vlp(capsys, *argv):
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


# -- two stations, one new database ------------------------------------------------------------

def test_two_stations_creating_one_database_never_give_two_lamps_one_id(tmp_path):
    # Before: each station built its own temporary database, found no conflict in it,
    # programmed its lamp with ID 5, and the second failed only at the merge (exit 8):
    # two lamps on the ceiling with ID 5.  Now the second waits for the first, then refuses
    # before it touches its lamp.
    db = tmp_path / "lamps.db"
    with FakeLamp(lamp_id=None, banner_delay_s=1.5) as slow, FakeLamp(lamp_id=None) as other:
        first = tool("--port", slow.url, *FAST, "set-id", "5", "--at", "0,0,2.5", "--db", str(db))
        try:
            wait_until(lambda: temporaries(tmp_path), what="the first station's temporary file")
            second = tool("--port", other.url, *FAST, "set-id", "5", "--at", "1,0,2.5", "--db", str(db))
            out2, err2 = second.communicate(timeout=60)
            out1, err1 = first.communicate(timeout=60)
        finally:
            for p in (first, locals().get("second")):
                if p is not None and p.poll() is None:
                    p.kill()
        assert first.returncode == 0, err1
        assert second.returncode == provision.EXIT_DB_CONFLICT, err2
        assert "lamp ID 5 is already in the database" in err2 and "The lamp was not changed" in err2
        assert other.requests == [] and other.lamp_id is None        # never even asked
        assert slow.lamp_id == 5
    with LampDB(db, readonly=True) as d:
        assert [(l.id, l.position_m.tolist()) for l in d.all()] == [(5, [0.0, 0.0, 2.5])]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lamps.db"]


def test_a_second_creator_in_one_process_waits_and_joins_the_first_ones_file(tmp_path):
    path = tmp_path / "l.db"
    inside = threading.Event()

    def first():
        with lampdb.write_transaction(path) as d:
            d.add(Lamp(1, [0, 0, 3], 0.1))
            inside.set()
            time.sleep(0.5)                # a lamp being programmed

    t = threading.Thread(target=first)
    t.start()
    inside.wait(10)
    with lampdb.write_transaction(path) as d:      # waits for the first, then joins its file
        assert [l.id for l in d.all()] == [1]
        d.add(Lamp(2, [1, 0, 3], 0.1))
    t.join()
    with LampDB(path, readonly=True) as d:
        assert [l.id for l in d.all()] == [1, 2]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["l.db"]


def test_force_applies_to_a_file_another_program_created_meanwhile(tmp_path):
    path = tmp_path / "l.db"
    with lampdb.write_transaction(path, force=True) as d:
        d.add(Lamp(1, [0, 0, 3], 0.1))
        with LampDB(path) as other:                # a writer that takes no creation lock
            other.add(Lamp(1, [7, 7, 3], 0.1))
    with LampDB(path, readonly=True) as d:
        assert [(l.id, l.position_m.tolist()) for l in d.all()] == [(1, [0.0, 0.0, 3.0])]


# -- a creator that dies -----------------------------------------------------------------------

@contextmanager
def set_id_creating(tmp_path, db):
    """A set-id creating ``db``, held up by a silent lamp once its temporary database exists."""
    with FakeLamp(banner=False, silent=True) as lamp:
        run = tool("--port", lamp.url, "--banner-timeout", "30", "set-id", "9", "--at", "0,0,2.5",
                   "--db", str(db))
        try:
            wait_until(lambda: temporaries(tmp_path), what="the temporary database")
            yield run
        finally:
            if run.poll() is None:
                run.kill()


def age(directory: Path, seconds: float) -> None:
    """Make every file in ``directory`` look last changed ``seconds`` ago."""
    then = time.time() - seconds
    for p in directory.iterdir():
        os.utime(p, (then, then))


def import_one(capsys, tmp_path, db: Path, lamp_id: int) -> None:
    csv = tmp_path / f"l{lamp_id}.csv"
    csv.write_text(f"id,x,y,z,radius\n{lamp_id},{lamp_id},2,2.5,0.1\n")
    code, out, err = vlp(capsys, "db", "import", str(csv), "--db", str(db))
    assert code == 0, err
    csv.unlink()


def test_a_creator_killed_mid_write_leaves_nothing_the_next_writer_keeps(capsys, tmp_path):
    db = tmp_path / "lamps.db"
    with set_id_creating(tmp_path, db) as run:
        run.kill()                                        # kill -9: no clean-up runs
        run.wait(timeout=10)
    left = temporaries(tmp_path)
    assert left                                           # what a SIGKILL leaves
    code, _, err = vlp(capsys, "db", "list", "--db", str(db))
    assert code == db_cli.EXIT_DB and "no lamp database at" in err   # never taken for the DB
    # Unlocked but just written: not yet provably stale (a live creator of an older vlp
    # holds no lock either, in the instant before its transaction), so it is kept ...
    import_one(capsys, tmp_path, db, 3)
    assert temporaries(tmp_path) == left
    code, _, err = vlp(capsys, "db", "list", "--db", str(db))     # readers change no file
    assert code == 0 and temporaries(tmp_path) == left, err
    # ... and the next writer of the now existing DB removes it once it is.
    age(tmp_path, lampdb.STALE_TEMPORARY_S + 1)
    import_one(capsys, tmp_path, db, 4)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lamps.db"]


# An older vlp, which creates a new DB without the directory lock and cleans up nothing.
_OLD_CREATOR = """
import sys
from contextlib import contextmanager
from receiver import lampdb

@contextmanager
def no_lock(path, timeout_s, wait=True):
    yield False

lampdb._creation_lock = no_lock
lampdb._remove_stale_temporaries = lambda path: None
with lampdb.write_transaction(sys.argv[1]) as db:
    db.add(lampdb.Lamp(1, [0, 0, 2.5], 0.1))
    print("inside", flush=True)
    sys.stdin.readline()              # a lamp being programmed, for as long as the test likes
print(sorted(l.id for l in lampdb.LampDB(sys.argv[1], readonly=True).all()))
"""


def test_a_live_creator_without_the_lock_keeps_its_temporary_file(capsys, tmp_path):
    # Before: a new creator took every .lamps.db.XXXXXXXX.new for stale while it held the
    # directory lock, and removed the older vlp's live one: that run then failed at its
    # link, after programming its lamp.  Its SQLite lock now proves it live, however old.
    db = tmp_path / "lamps.db"
    old = subprocess.Popen([PY, "-c", _OLD_CREATOR, str(db)], cwd=ROOT, stdin=subprocess.PIPE,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert old.stdout.readline() == "inside\n", old.stderr.read()
        age(tmp_path, lampdb.STALE_TEMPORARY_S + 1)    # only its lock says it is live
        left = temporaries(tmp_path)
        import_one(capsys, tmp_path, db, 2)            # creates lamps.db, cleaning up first
        assert temporaries(tmp_path) == left
        out, err = old.communicate("go\n", timeout=60)
    finally:
        if old.poll() is None:
            old.kill()
    assert old.returncode == 0, err
    assert out == "[1, 2]\n"                          # its row merged into the new file
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lamps.db"]


@pytest.mark.parametrize("seconds_ago, stale", [(0, False), (lampdb.STALE_TEMPORARY_S - 5, False),
                                                (lampdb.STALE_TEMPORARY_S + 5, True)])
def test_an_unlocked_temporary_file_is_stale_only_once_old(tmp_path, seconds_ago, stale):
    # A 0-byte file: a creator of an older vlp between creating it and its first statement.
    tmp = tmp_path / ".l.db.0123abcd.new"
    tmp.write_bytes(b"")
    age(tmp_path, seconds_ago)
    with lampdb.write_transaction(tmp_path / "l.db") as d:
        d.add(Lamp(1, [0, 0, 3], 0.1))
    assert tmp.exists() != stale


@pytest.mark.parametrize("code", [errno.ENOLCK, errno.EOPNOTSUPP])
def test_creating_where_flock_fails_relies_on_the_merge(capsys, tmp_path, monkeypatch, code):
    # NFS without lock support: flock raises ENOLCK or EOPNOTSUPP.  Creation still works,
    # and a file another creator made meanwhile gets the rows merged, conflicts refused.
    def no_flock(fd, op):
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(lampdb.fcntl, "flock", no_flock)
    db = tmp_path / "lamps.db"
    import_one(capsys, tmp_path, db, 2)
    other = tmp_path / "other.db"
    with pytest.raises(lampdb.ConflictError, match="lamp ID 1 is already in the database"):
        with lampdb.write_transaction(other) as d:
            d.add(Lamp(1, [0, 0, 3], 0.1))
            with LampDB(other) as meanwhile:               # the other creator
                meanwhile.add(Lamp(1, [5, 0, 3], 0.1))
    with LampDB(other, readonly=True) as d:
        assert [(l.id, l.position_m.tolist()) for l in d.all()] == [(1, [5.0, 0.0, 3.0])]
    with LampDB(db, readonly=True) as d:
        assert [l.id for l in d.all()] == [2]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lamps.db", "other.db"]


def test_sigterm_during_set_id_rolls_back_and_leaves_no_file(tmp_path):
    db = tmp_path / "lamps.db"
    with set_id_creating(tmp_path, db) as run:
        run.send_signal(signal.SIGTERM)
        _, err = run.communicate(timeout=30)
    assert run.returncode == provision.EXIT_INTERRUPTED, err
    assert "interrupted" in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_ctrl_c_during_db_import_exits_130_and_creates_nothing(tmp_path):
    fifo = tmp_path / "in.csv"
    os.mkfifo(fifo)                       # nothing written: the import blocks reading it
    run = interrupt_once_reading(fifo, VLP + ["db", "import", str(fifo), "--db", str(tmp_path / "l.db")])
    err = run.stderr
    assert run.returncode == db_cli.EXIT_INTERRUPTED, err
    assert "interrupted; nothing imported" in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.csv"]


@pytest.mark.parametrize("kind", ["fifo", "device"])
def test_a_database_path_that_is_not_a_file_is_named(capsys, tmp_path, kind):
    # SQLite called both a "disk I/O error: the disk may be full or failing".
    if kind == "fifo":
        path = tmp_path / "l.db"
        os.mkfifo(path)
        words = "is a FIFO"
    else:
        path = Path("/dev/null")
        words = "is a character device"
    csv = tmp_path / "l.csv"
    csv.write_text("id,x,y,z,radius\n3,1,2,2.5,0.1\n")
    for argv in (["db", "import", str(csv)], ["db", "list"]):
        code, _, err = vlp(capsys, *argv, "--db", str(path))
        assert code == db_cli.EXIT_DB and words in err and "disk" not in err, err


# -- the power cut during the EEPROM write: real firmware in hil_sim serve ----------------------

def writes_of_first_set_id(lamp_id: int) -> int:
    """EEPROM byte writes of the first SETID on an erased lamp, from docs/protocol.md §3: slot A
    is cleared (magic 0x00), bytes 1..7 are written where they differ from the erased 0xFF,
    then the magic commits it."""
    head = bytes([0x56, 0x4C, 1, 1, lamp_id, 0])           # magic, layout, seq 1, ID (LE)
    record = head + binascii.crc_hqx(head, 0).to_bytes(2, "little")
    return 1 + sum(b != 0xFF for b in record[1:]) + 1


@pytest.mark.parametrize("cut", ["mid-record", "after the commit byte"])
def test_set_id_through_a_power_cut_says_which_id_the_lamp_has(capsys, tmp_path, cut):
    # Before: "lost the connection ... run get-id".  Now the tool finds the lamp again
    # (serve powers it up on the same port) and says: the old ID, the write did not happen,
    # or the new one, verified and recorded.
    k = 3 if cut == "mid-record" else writes_of_first_set_id(17)
    port = free_ports(1)
    url = f"socket://127.0.0.1:{port}"
    serve = start_serve(1, port, tmp_path / "eeprom", "--erase", "--cut-after-eeprom-writes", str(k))
    db = tmp_path / "lamps.db"
    try:
        code, out, err = run_tool(capsys, "--port", url, "--timeout", "2", "set-id", "17", "--at", "0,0,2.5",
                                  "--db", str(db))
        recorded = db.exists()
        after = run_tool(capsys, "--port", url, "--timeout", "2", "get-id")
        # "run the same command again": serve cuts each lamp's power once, so it works now
        again = run_tool(capsys, "--port", url, "--timeout", "2", "set-id", "17", "--at", "0,0,2.5",
                         "--db", str(db), "--force")
    finally:
        serve.send_signal(signal.SIGINT)
        serve.wait(timeout=30)
    assert sum("CUT reason=eeprom" in line for line in serve.lines) == 1, "".join(serve.lines)
    assert again[0] == 0 and "lost the connection" not in again[2], again[2]
    assert "lost the connection" in err and "during SETID,17" in err, err
    if cut == "mid-record":
        assert code == provision.EXIT_NO_RESPONSE, err
        assert "still has its old ID none" in err and "the write did not happen" in err
        assert after[1].strip() == "none" and not recorded
    else:
        assert code == 0, err
        assert "verified after the connection was lost" in out
        assert after[1].strip() == "17" and recorded
    with LampDB(db, readonly=True) as d:
        assert [l.id for l in d.all()] == [17]


class _Vanishing(FakeLamp):
    """Hangs up at the first request and is gone for good (unplugged, not coming back)."""

    def _session(self, conn):
        super()._session(conn)
        self._stop.set()
        self._server.close()


def test_a_lamp_that_never_comes_back_leaves_the_id_old_or_new(capsys, monkeypatch):
    monkeypatch.setattr(provision, "RECONNECT_S", 1.0)
    with _Vanishing(lamp_id=4, hang_up=True) as lamp:
        code, _, err = run_tool(capsys, "--port", lamp.url, *FAST, "set-id", "6")
    assert code == provision.EXIT_NO_RESPONSE, err
    assert "did not come back within 1 s" in err and "old ID 4 or the new one 6, nothing else" in err


# -- what the lamp says ------------------------------------------------------------------------

def test_parse_fields_refuses_a_repeated_key():
    with pytest.raises(FieldError, match="'id' appears twice"):
        parse_fields("READY,fw=1.0.0,proto=1,id=5,id=7")


@pytest.mark.parametrize("knobs, words", [
    (dict(banner_body="READY,fw=1.0.0,proto=1,id=5,id=7"), "'id' appears twice"),
    (dict(banner=False, info_body="INFO,fw=1.0.0,proto=1,proto=2,id=5"), "'proto' appears twice"),
    (dict(lamp_id=5, id_reply="5,id=7"), "ID,5,id=7: not a lamp ID"),
])
def test_a_lamp_that_repeats_or_adds_a_field_is_a_device_error(capsys, knobs, words):
    # Before: the last id= won (a banner id=5,id=7 read as 7), and ID,5,id=7 read as 5.
    with FakeLamp(**knobs) as lamp:
        code, out, err = run_tool(capsys, "--port", lamp.url, *FAST, "get-id")
    assert code == provision.EXIT_DEVICE_ERROR and out == "", err
    assert words in err


def test_a_lamp_that_floods_the_line_is_named_noise(capsys):
    server = socket.create_server(("127.0.0.1", 0))
    stop = threading.Event()

    def flood():
        server.settimeout(5)
        conn, _ = server.accept()
        with conn:
            while not stop.is_set():
                try:
                    conn.sendall(b"\x55" * 4096)        # no line end, ever
                except OSError:
                    return

    t = threading.Thread(target=flood, daemon=True)
    t.start()
    try:
        code, _, err = run_tool(capsys, "--port", f"socket://127.0.0.1:{server.getsockname()[1]}",
                                "--timeout", "0.5", "--retries", "0", "--banner-timeout", "0.5", "get-id")
    finally:
        stop.set()
        t.join(5)
        server.close()
    assert code == provision.EXIT_NO_RESPONSE, err
    assert re.search(r"only noise \(\d+ bytes without a line end; a wrong --baud", err), err


# -- vlp decode-waveform / vlp waveform ---------------------------------------------------------

@pytest.fixture(scope="module")
def vcd17(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("vcd") / "w17.vcd"
    assert cli.main(["waveform", "--id", "17", "--seconds", "0.01", "--vcd", str(path)]) == 0
    return path


@pytest.mark.parametrize("extra, words", [
    (["--trials", "1000000000"], "--trials must be 1..10000"),
    (["--trials", "200", "--rows", "3000", "--columns", "3000"], "more than 1e+09 pixels in all"),
    (["--expect", "1_7"], "--expect must be an ID 0..255 in ASCII digits"),
    (["--expect", " 17"], "--expect must be an ID 0..255 in ASCII digits"),
])
def test_decode_waveform_bounds_its_work_and_reads_ids_strictly(vcd17, extra, words):
    # Before: 1e9 trials ran for weeks (the alarm turns that into a failure here).
    run = run_main(cli.main, ["decode-waveform", str(vcd17), "--row-time-us", "11", "--rows", "260",
                              *extra], timeout_s=10)
    assert run.exception is None and run.code == 2 and words in run.out, (run.exception, run.out)


def test_decode_waveform_refuses_a_device_instead_of_reading_it_forever():
    run = run_main(cli.main, ["decode-waveform", "/dev/zero", "--row-time-us", "11", "--rows", "260"],
                   timeout_s=10)
    assert run.exception is None and run.code == 2, run.exception
    assert "/dev/zero is a device, not a VCD file" in run.out


def test_decode_waveform_bounds_the_file_it_reads(capsys, tmp_path, monkeypatch):
    from receiver.cli import decode_waveform
    monkeypatch.setattr(decode_waveform, "MAX_VCD_BYTES", 1000)
    big = tmp_path / "big.vcd"
    big.write_bytes(b"$comment " + b"x" * 2000 + b" $end\n")
    code, out, _ = vlp(capsys, "decode-waveform", str(big), "--row-time-us", "11", "--rows", "260")
    assert code == 2 and "is larger than 0 MiB" in out


@pytest.mark.parametrize("text", ["1_7", " 17", "\uff11\uff17"])
def test_waveform_reads_ids_strictly(capsys, tmp_path, text):
    with pytest.raises(SystemExit) as e:
        cli.main(["waveform", "--id", text, "--vcd", str(tmp_path / "w.vcd")])
    assert e.value.code == 2 and "ASCII digits" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_waveform_that_fails_midway_keeps_the_old_file(tmp_path):
    out = tmp_path / "w.vcd"
    out.write_text("precious\n")

    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))

    r = subprocess.run(VLP + ["waveform", "--id", "17", "--seconds", "1", "--vcd", str(out)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60, preexec_fn=limit)
    assert r.returncode == 1, r.stdout + r.stderr
    assert f"could not write {out}: {os.strerror(errno.EFBIG)}" in r.stderr and "Traceback" not in r.stderr
    assert out.read_text() == "precious\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w.vcd"]


# -- hil_sim serve -----------------------------------------------------------------------------

def test_serve_with_a_file_for_its_eeprom_dir_says_so(tmp_path):
    in_the_way = tmp_path / "eeproms"
    in_the_way.write_text("")
    r = subprocess.run([PY, "-m", "hil_sim", "serve", "--eeprom-dir", str(in_the_way)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "Traceback" not in r.stdout + r.stderr
    assert f"cannot use --eeprom-dir {in_the_way}: a file is in the way" in r.stdout


# -- boundaries the mutation pass found unguarded ---------------------------------------------

@pytest.mark.parametrize("lamp_id", [0, 255])
def test_the_extreme_ids_in_a_lamps_reply_are_ids(capsys, lamp_id):
    # A plant of `value < ID_MAX` (255 refused as "not a lamp ID") passed every test.
    with FakeLamp(lamp_id=lamp_id) as lamp:
        code, out, err = run_tool(capsys, "--port", lamp.url, *FAST, "get-id")
    assert (code, out.strip()) == (0, str(lamp_id)), err


@pytest.mark.parametrize("text, code", [("255", 0), ("256", 2), ("0", 0)])
def test_waveform_id_range_ends_at_255(tmp_path, text, code):
    run = run_main(cli.main, ["waveform", "--id", text, "--seconds", "0.005", "--vcd", str(tmp_path / "w.vcd")])
    assert run.exception is None and run.code == code, (run.exception, run.err)
    assert (tmp_path / "w.vcd").exists() == (code == 0)


@pytest.mark.parametrize("code", ["FRAMING", "CHECKSUM", "TOOLONG"])
def test_every_damaged_request_error_is_retried(capsys, code):
    # A plant that dropped FRAMING from the retried errors passed every test: a request
    # whose '$' was lost on the line made set-id give up (exit 5) instead of sending again.
    with FakeLamp(lamp_id=3, err_once=code) as lamp:
        c, out, err = run_tool(capsys, "--port", lamp.url, *FAST, "get-id")
    assert (c, out.strip()) == (0, "3"), err
    assert f"(ERR,{code}); retrying" in err and lamp.commands() == ["GETID", "GETID"]


def test_ctrl_c_during_decode_waveform_exits_130_without_a_traceback(tmp_path):
    fifo = tmp_path / "w.vcd"
    os.mkfifo(fifo)
    run = interrupt_once_reading(fifo, VLP + ["decode-waveform", str(fifo), "--row-time-us", "11",
                                              "--rows", "260"])
    assert run.returncode == 130, run.stdout + run.stderr
    assert "vlp decode-waveform: interrupted" in run.stdout and "Traceback" not in run.stderr


def test_record_with_an_unusable_workdir_fails_instead_of_counting_the_lamp_recorded(capsys, tmp_path):
    # Before: a traceback in the lamp's thread, then "1 of 1 lamps recorded" and exit 0.
    from hil_sim.__main__ import main as hil_sim_main
    in_the_way = tmp_path / "work"
    in_the_way.write_text("")
    code = hil_sim_main(["record", "--id", "17", "--seconds", "0.01", "--vcd", str(tmp_path / "l.vcd"),
                         "--workdir", str(in_the_way)])
    out = capsys.readouterr().out
    assert code == 1 and "0 of 1 lamps recorded" in out and "FAILED: " in out, out
    assert not (tmp_path / "l.vcd").exists()


@pytest.mark.parametrize("what, words", [("file", "a regular file"), ("directory", "a directory"),
                                         ("/dev/null", "a device that is not a terminal")])
def test_a_port_path_that_is_no_serial_port_is_named(capsys, tmp_path, what, words):
    # Before: "Could not configure port: (25, 'Inappropriate ioctl for device')".
    if what == "file":
        port = tmp_path / "ttyUSB0"
        port.write_text("")
    else:
        port = tmp_path if what == "directory" else Path(what)
    code, _, err = run_tool(capsys, "--port", str(port), *FAST, "get-id")
    assert code == provision.EXIT_NO_DEVICE and f"it is {words}, not a serial port" in err, err


# -- Ctrl-C while vlp starts up, and the harness's own field parser --------------------------

def test_ctrl_c_while_a_command_module_is_imported_exits_130_without_a_traceback(tmp_path):
    # Before: a KeyboardInterrupt traceback (killed by SIGINT, no exit code of vlp's own).
    # No real command blocks while importing, so a stand-in one does: it reads a FIFO at
    # import time, which pins the signal inside main's importlib.import_module.
    fifo = tmp_path / "gate"
    os.mkfifo(fifo)
    (tmp_path / "slow_start.py").write_text(f"open({str(fifo)!r}).read()\n")
    argv = [PY, "-c", f"import sys; sys.path.insert(0, {str(tmp_path)!r}); from receiver import cli; "
                      "cli.SUBCOMMANDS['slow'] = ('slow_start', 'imports slowly'); sys.exit(cli.main())",
            "slow"]
    run = interrupt_once_reading(fifo, argv)
    assert run.returncode == cli.EXIT_INTERRUPTED == 130, run.stderr
    assert run.stderr == "vlp: interrupted\n" and run.stdout == ""


def test_the_harness_field_parser_refuses_a_repeated_key():
    from hil_sim.serial_link import fields
    assert fields("READY,fw=1.0.0,proto=1,id=17") == {"": "READY", "fw": "1.0.0", "proto": "1", "id": "17"}
    with pytest.raises(FieldError, match=r"'id' appears twice \(id=5, id=7\)"):
        fields("READY,fw=1.0.0,proto=1,id=5,id=7")


# -- a fourth pass: what the same list, tried again with variations, still found ---------------

@pytest.mark.parametrize("flag, value", [("--timeout", "1e10"), ("--timeout", "3601"),
                                         ("--banner-timeout", "1e10")])
def test_a_wait_too_long_to_mean_anything_is_a_usage_error(capsys, flag, value):
    # Before: --timeout 1e10 was an OverflowError traceback from select() (exit 1).
    with FakeLamp(lamp_id=3) as lamp:
        code, out, err = run_tool(capsys, "--port", lamp.url, *FAST, flag, value, "get-id")
        assert lamp.requests == []
    assert code == provision.EXIT_USAGE and "Traceback" not in err, err
    assert f"argument {flag}: must be a" in err and "number of seconds" in err and "up to 3600" in err


@pytest.mark.parametrize("url", ["socket://127.0.0.1:99999", "socket://127.0.0.1", "socket://127.0.0.1:0",
                                 "socket://127.0.0.1:5000?bogus=1", "socket://127.0.0.1:5000\udcff"])
def test_a_malformed_socket_url_is_a_usage_error_that_says_what_a_url_is(capsys, url):
    # pyserial called these "'debug|info|warning|error'" or "'<=' not supported between
    # instances of 'int' and 'NoneType'" (exit 3, "is the bridge listening?").
    code, _, err = run_tool(capsys, "--port", url, *FAST, "get-id")
    assert code == provision.EXIT_USAGE, err
    assert "a socket:// URL is socket://HOST:PORT with PORT 1..65535" in err
    assert "debug|info|warning|error'" not in err and "NoneType" not in err


@pytest.mark.parametrize("text", ["line\u2028break", "x\u202eevil"])
def test_csv_text_that_would_break_or_reorder_a_printed_line_is_refused(capsys, tmp_path, text):
    csv = tmp_path / "l.csv"
    csv.write_text(f"id,x,y,z,radius,label\n3,1,2,2.5,0.1,{text}\n", encoding="utf-8")
    code, _, err = vlp(capsys, "db", "import", str(csv), "--db", str(tmp_path / "l.db"))
    assert code == db_cli.EXIT_BAD_INPUT and "l.csv:2: label must be one line of text" in err, err
    assert lampdb.escape_controls(text) == text.encode("unicode_escape").decode()   # as listed


def test_a_database_name_that_is_not_utf8_is_a_file_name_like_any_other(capsys, tmp_path):
    # Before: `vlp db import --db $'\xff.db'` was a UnicodeEncodeError traceback (the SQLite
    # URI was built from the str); list and provisioning the same.
    # (pytest's capture, like a UTF-8 terminal's stdout, refuses surrogates: that is checked too)
    db = tmp_path / os.fsdecode(b"\xff.db")
    import_one(capsys, tmp_path, db, 3)
    assert os.listdir(os.fsencode(tmp_path)) == [b"\xff.db"]
    code, out, err = vlp(capsys, "db", "list", "--db", str(db))
    assert code == 0 and "1 lamp(s) in" in out, err
    with FakeLamp(lamp_id=None) as lamp:
        code, _, err = run_tool(capsys, "--port", lamp.url, *FAST, "set-id", "4", "--at", "0,0,2.5",
                                "--db", str(db))
    assert code == 0, err
    with LampDB(db, readonly=True) as d:
        assert [l.id for l in d.all()] == [3, 4]


def test_a_missing_directory_names_the_database_not_its_temporary_file(capsys, tmp_path):
    # Before: "cannot create the lamp database /x/.l.db.d8303151.new: the directory /x does
    # not exist" (a file name the user never gave).
    db = tmp_path / "nodir" / "l.db"
    with FakeLamp(lamp_id=None) as lamp:
        code, _, err = run_tool(capsys, "--port", lamp.url, *FAST, "set-id", "4", "--at", "0,0,2.5",
                                "--db", str(db))
        assert lamp.lamp_id is None
    assert code == provision.EXIT_DB_ERROR, err
    assert f"cannot create the lamp database {db}: the directory {db.parent} does not exist" in err
    assert ".new" not in err


@pytest.mark.parametrize("argv", [
    ["waveform", "--id", "17", "--seconds", "1_0"],
    ["waveform", "--id", "17", "--seconds", "\uff10.01"],
    ["waveform", "--id", "17", "--seconds", "0.01", "--clock-error-ppm", " 5"],
    ["decode-waveform", "VCD", "--row-time-us", "1_1", "--rows", "260"],
    ["decode-waveform", "VCD", "--row-time-us", "11", "--rows", "\uff12\uff16\uff10"],
    ["decode-waveform", "VCD", "--row-time-us", "11", "--rows", "260", "--trials", "1_0"],
    ["decode-waveform", "VCD", "--row-time-us", "11", "--rows", "260", "--seed", " 1"],
])
def test_vlp_numbers_are_ascii_decimals(tmp_path, vcd17, argv):
    # Before: float()/int() read "1_0" as 10 and full-width digits as digits (row 5).
    argv = [str(vcd17) if a == "VCD" else a for a in argv]
    if argv[0] == "waveform":
        argv += ["--vcd", str(tmp_path / "w.vcd")]
    run = run_main(cli.main, argv, timeout_s=20)
    assert run.exception is None and run.code == 2, (run.exception, run.out, run.err)
    assert "ASCII" in run.err
    assert list(tmp_path.iterdir()) == []


def test_vlp_numbers_still_take_what_the_range_checks_name(tmp_path, vcd17):
    run = run_main(cli.main, ["waveform", "--id", "17", "--seconds", "nan", "--vcd", str(tmp_path / "w.vcd")])
    assert run.code == 2 and "--seconds must be in (0, 100], got nan" in run.out
    run = run_main(cli.main, ["decode-waveform", str(vcd17), "--row-time-us", "+11.0", "--rows", "+260",
                              "--trials", "2", "--expect", "17"], timeout_s=30)
    assert run.exception is None and run.code == 0 and "success rate 1.0000 (2/2)" in run.out, run.out


@pytest.mark.parametrize("extra, words", [
    (["--id", "1_7", "--seconds", "0.01"], "argument --id: lamp ID must be 0..255 in ASCII digits"),
    (["--id", "\uff11\uff17", "--seconds", "0.01"], "in ASCII digits"),
    (["--id", "17", "--seconds", "0.0_1"], "argument --seconds: --seconds wants a number in ASCII decimal"),
    (["--id", "17", "--seconds", "\uff10.01"], "in ASCII decimal"),
])
def test_hil_sim_record_numbers_are_ascii_decimals(capsys, tmp_path, extra, words):
    from hil_sim.__main__ import main as hil_sim_main
    code = hil_sim_main(["record", *extra, "--vcd", str(tmp_path / "l.vcd")])
    assert code == 2 and words in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_hil_sim_record_that_cannot_write_its_vcd_fails(capsys, tmp_path):
    # Before: lamp_sim ignored the failed writes to /dev/full, and record said "1 of 1 lamps
    # recorded", exit 0, with no VCD anywhere.
    from hil_sim.__main__ import main as hil_sim_main
    code = hil_sim_main(["record", "--id", "17", "--seconds", "0.01", "--vcd", "/dev/full",
                         "--workdir", str(tmp_path)])
    out = capsys.readouterr().out
    assert code == 1 and "0 of 1 lamps recorded" in out, out
    assert "FAILED: lamp_sim: cannot write the VCD: No space left on device" in out


def test_db_export_to_dash_writes_standard_output(capsys, tmp_path):
    # Before: `vlp db export -` wrote a file named "-" (import - reads standard input).
    db = tmp_path / "l.db"
    import_one(capsys, tmp_path, db, 3)
    code, out, err = vlp(capsys, "db", "export", "-", "--db", str(db))
    assert code == 0, err
    assert out.splitlines()[1].startswith("3,3.0,2.0,2.5,0.1")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["l.db"]


def test_serve_says_how_a_killed_lamp_ended(tmp_path):
    # Before: "lamp 1: ; powering up again" (a kill -9 leaves no status line to quote).
    port = free_ports(1)
    serve = start_serve(1, port, tmp_path / "eeprom", "--erase")
    try:
        lamp_sim = subprocess.run(["pgrep", "-P", str(serve.pid), "lamp_sim"], capture_output=True,
                                  text=True).stdout.split()
        assert len(lamp_sim) == 1, lamp_sim
        os.kill(int(lamp_sim[0]), signal.SIGKILL)
        wait_until(lambda: any("powering up again" in line for line in serve.lines), what="the restart")
    finally:
        serve.send_signal(signal.SIGINT)
        serve.wait(timeout=30)
    said = [line for line in serve.lines if "powering up again" in line]
    assert said == [f"lamp 1: killed by SIGKILL; powering up again on socket://127.0.0.1:{port}\n"], said


# -- boundaries a fourth mutation pass found unguarded ------------------------------------------

def test_lamps_exactly_one_centimetre_apart_are_not_a_conflict(tmp_path):
    # A plant of `<=` for `<` in find_conflicts passed every test.  The rule is "closer than
    # 1 cm": 0.01 - 0 is exactly 0.01, so this pair sits on the boundary to the bit.
    with LampDB(tmp_path / "l.db") as d:
        d.add(Lamp(1, [0, 0, 3], 0.1))
        d.add(Lamp(2, [0.01, 0, 3], 0.1))
        with pytest.raises(lampdb.ConflictError, match="within 1 cm"):
            d.add(Lamp(3, [0.0099, 0, 3], 0.1))
    rows = lampdb.parse_csv("id,x,y,z,radius\n1,0,0,3,0.1\n2,0.01,0,3,0.1\n")
    assert [lamp.id for _, lamp in rows] == [1, 2]


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("first, second", [(0.009, 0.015), (0.015, 0.009)])
def test_the_position_index_compares_the_cells_on_both_sides(tmp_path, axis, first, second):
    # A plant that searched only the cells at +0 and +1 on each axis passed every test: a lamp
    # 6 mm away in the 1 cm cell below was never compared.
    def at(offset):
        p = [1.0, 1.0, 3.0]
        p[axis] += offset
        return p

    text = "id,x,y,z,radius\n" + "".join(f"{i},{','.join(map(str, at(o)))},0.1\n"
                                         for i, o in ((1, first), (2, second)))
    with pytest.raises(lampdb.CSVError, match="same position"):
        lampdb.parse_csv(text)
    with LampDB(tmp_path / "l.db") as d:
        d.add(Lamp(1, at(first), 0.1))
        with pytest.raises(lampdb.CSVConflictError, match="within 1 cm"):
            d.import_rows([(2, Lamp(2, at(second), 0.1))])


@pytest.mark.parametrize("bad", [lampdb.MAX_REPORTED_ERRORS, lampdb.MAX_REPORTED_ERRORS + 1])
def test_the_count_of_errors_left_out_appears_only_when_some_were(bad):
    # A plant of `>=` for `>` printed "... and 0 more" under exactly 20 errors; it passed.
    text = "id,x,y,z,radius\n" + "".join(f"{i},x,0,3,0.1\n" for i in range(bad))
    with pytest.raises(lampdb.CSVError) as e:
        lampdb.parse_csv(text, "p.csv")
    lines = str(e.value).splitlines()
    assert sum(line.startswith("p.csv:") for line in lines) == lampdb.MAX_REPORTED_ERRORS
    assert [line for line in lines if "more" in line] == ([] if bad == lampdb.MAX_REPORTED_ERRORS
                                                          else ["... and 1 more"])


def test_a_temporary_file_is_live_while_any_of_its_files_changed_lately(tmp_path):
    # A plant that looked at the age of the main file only passed every test; a creator
    # writes its rows to the -wal, and the main file keeps the schema's time.
    tmp = tmp_path / ".l.db.0123abcd.new"
    tmp.write_bytes(b"")
    wal = Path(f"{tmp}-wal")
    wal.write_bytes(b"")
    age(tmp_path, lampdb.STALE_TEMPORARY_S + 5)
    assert lampdb._is_stale_temporary(tmp, time.time())
    os.utime(wal)                                        # just written
    assert not lampdb._is_stale_temporary(tmp, time.time())


_READER = """
import sqlite3, sys
conn = sqlite3.connect(sys.argv[1], isolation_level=None)
conn.execute("BEGIN")
conn.execute("SELECT * FROM lamps").fetchall()           # a read transaction: read locks only
print("reading", flush=True)
sys.stdin.readline()
"""


def test_a_temporary_file_with_a_reader_in_it_is_live(tmp_path):
    # A plant that counted write locks only passed every test.  A creator holds only read
    # locks while it reads its rows back after the COMMIT (write_transaction, before the link).
    tmp = tmp_path / ".l.db.0123abcd.new"
    with LampDB(tmp) as d:
        d.add(Lamp(1, [0, 0, 3], 0.1))
    reader = subprocess.Popen([PY, "-c", _READER, str(tmp)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              text=True)
    try:
        assert reader.stdout.readline() == "reading\n"
        age(tmp_path, lampdb.STALE_TEMPORARY_S + 5)
        assert not lampdb._is_stale_temporary(tmp, time.time())
        reader.communicate("done\n", timeout=30)
    finally:
        if reader.poll() is None:
            reader.kill()
    age(tmp_path, lampdb.STALE_TEMPORARY_S + 5)
    assert lampdb._is_stale_temporary(tmp, time.time())


def test_a_fast_lamp_clock_makes_every_chip_longer_by_its_ppm(tmp_path):
    # A plant of (1 - ppm) for (1 + ppm) passed every test: --clock-error-ppm +1e4 made the
    # chips 1 % shorter, not longer as the help says.
    from receiver.signal.vcd import read_vcd
    edges = {}
    for ppm in ("0", "10000"):
        path = tmp_path / f"w{ppm}.vcd"
        assert cli.main(["waveform", "--id", "none", "--seconds", "0.01", "--clock-error-ppm", ppm,
                         "--vcd", str(path)]) == 0
        times = read_vcd(path).times_s
        edges[ppm] = times[times > 0][:50]
    assert edges["10000"] / edges["0"] == pytest.approx(1.01, rel=1e-9)


def test_decode_waveform_takes_a_lamp_image_of_exactly_the_pixel_limit():
    # A plant of `>=` for `>` at MAX_PIXELS passed every test.
    import argparse
    from receiver.cli import decode_waveform as dw
    parser = argparse.ArgumentParser()
    dw.add_arguments(parser)
    rows = 1000
    args = parser.parse_args(["w.vcd", "--row-time-us", "11", "--rows", str(rows), "--trials", "1",
                              "--columns", str(dw.MAX_PIXELS // rows)])
    assert args.rows * args.columns == dw.MAX_PIXELS and dw._check(args) is None
    args.rows += 1
    assert "too large to simulate" in dw._check(args)


def test_the_longest_wait_and_the_highest_tcp_port_are_accepted(capsys):
    # Plants of `<` for `<=` at --timeout 3600 and at port 65535 passed every test.
    with FakeLamp(lamp_id=3) as lamp:
        code, out, err = run_tool(capsys, "--port", lamp.url, "--timeout", "3600", "--banner-timeout", "3600",
                                  "get-id")
    assert (code, out.strip()) == (0, "3"), err
    code, _, err = run_tool(capsys, "--port", "socket://127.0.0.1:65535", "--timeout", "0.2",
                            "--retries", "0", "--banner-timeout", "0", "get-id")
    assert code == provision.EXIT_NO_DEVICE and "cannot open socket://127.0.0.1:65535" in err, err


def test_serve_stops_cleanly_on_sigterm(tmp_path):
    # The help promises exit 0 on Ctrl-C or SIGTERM; a plant that handled SIGINT only passed
    # every test (SIGTERM then killed serve: exit -15, without stopping its lamps).
    serve = start_serve(1, free_ports(1), tmp_path / "eeprom", "--erase")
    try:
        serve.send_signal(signal.SIGTERM)
        assert serve.wait(timeout=30) == 0
    finally:
        if serve.poll() is None:
            serve.kill()
    wait_until(lambda: serve.lines[-1:] == ["stopped\n"], timeout_s=10, what="serve's last line")


def test_two_valid_firmware_records_with_one_sequence_number_give_slot_a(firmware_build):
    # A plant of `>= 0` for `> 0` in vlp_record_load (a tie then picked slot B) passed every
    # test.  The firmware never writes a tie, but a hand-made or copied EEPROM image can
    # hold one; docs/protocol.md §3 says slot A.
    from test_firmware_host import erased, load, load_lib, record_bytes
    lib = load_lib(firmware_build / "host" / "libvlpfw.so")
    image = erased()
    image[0:8], image[16:24] = record_bytes(7, 1), record_bytes(7, 2)
    assert load(lib, image) == (1, 7)
    image[16:24] = record_bytes(8, 2)                    # and the newer one wins otherwise
    assert load(lib, image) == (2, 8)


def test_a_symlink_loop_or_dangling_link_is_named_not_called_missing(capsys, tmp_path):
    loop, dangling = tmp_path / "loop.db", tmp_path / "dangling.db"
    loop.symlink_to(loop.name)
    dangling.symlink_to(tmp_path / "gone.db")
    for link, why in ((loop, "Too many levels of symbolic links"), (dangling, "No such file")):
        code, _, err = vlp(capsys, "db", "list", "--db", str(link))
        assert code == db_cli.EXIT_DB and "symbolic link that cannot be followed" in err and why in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dangling.db", "loop.db"]      # nothing created


@pytest.mark.parametrize("radius", ["1e-300", "0.00001"])
def test_a_radius_below_a_tenth_of_a_millimetre_is_refused(capsys, tmp_path, radius):
    csv = tmp_path / "lamps.csv"
    csv.write_text(f"id,x,y,z,radius\n5,0,0,2.5,{radius}\n")
    code, _, err = vlp(capsys, "db", "import", str(csv), "--db", str(tmp_path / "lamps.db"))
    assert code != 0 and "radius must be" in err and "0.0001" in err, err
    assert not (tmp_path / "lamps.db").exists()
