"""Robustness of receiver/lampdb.py and `vlp db` (issue 13): export targets, corrupt and
hand-edited files, strict numbers, control characters, read-only commands, big bad files.

Everything runs on real parts: SQLite files, symlinks, FIFOs, device nodes, /dev/full,
subprocesses with real standard input, a directory made read-only for real.
"""
from __future__ import annotations

import errno
import hashlib
import os
import resource
import signal
import sqlite3
import stat
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

from receiver import cli, lampdb
from receiver.cli import db as db_cli
from receiver.lampdb import CSVError, Lamp, LampDB, LampDBError, SchemaError

ROOT = Path(__file__).resolve().parents[1]
VLP = [sys.executable, "-c", "import sys; from receiver import cli; sys.exit(cli.main())"]


def vlp(capsys, *argv):
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def vlp_process(*argv, stdin: bytes = b"", stdout=subprocess.PIPE) -> subprocess.CompletedProcess:
    """`vlp` in a child process: real standard input and output."""
    return subprocess.run(VLP + list(argv), cwd=ROOT, input=stdin, stdout=stdout,
                          stderr=subprocess.PIPE, timeout=60)


def make_db(path: Path, lamps=None) -> Path:
    with LampDB(path) as d:
        for lamp in lamps if lamps is not None else [Lamp(1, [0, 0, 3], 0.1, label="a"),
                                                      Lamp(2, [1, 0, 3], 0.1, label="b")]:
            d.add(lamp)
    return path


def snapshot(directory: Path) -> dict:
    """Every file in a directory with its type, mode and content hash."""
    out = {}
    for p in sorted(directory.iterdir()):
        st = os.lstat(p)
        digest = hashlib.sha256(p.read_bytes()).hexdigest() if stat.S_ISREG(st.st_mode) else None
        out[p.name] = (stat.S_IFMT(st.st_mode), stat.S_IMODE(st.st_mode), digest)
    return out


@contextmanager
def read_only(*paths: Path):
    """Make ``paths`` read-only for real: permissions for a normal user, the immutable
    attribute for root (who ignores permissions).  Skips the test if neither works."""
    if os.geteuid() != 0:
        modes = {p: stat.S_IMODE(os.stat(p).st_mode) for p in paths}
        for p in paths:
            os.chmod(p, modes[p] & ~0o222)
        try:
            yield
        finally:
            for p, m in modes.items():
                os.chmod(p, m)
        return
    r = subprocess.run(["chattr", "+i", *map(str, paths)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot make a read-only directory here: {r.stderr.strip()}")
    try:
        yield
    finally:
        subprocess.run(["chattr", "-i", *map(str, paths)], check=True)


# -- row 1: export targets --------------------------------------------------------------------

def test_export_through_a_symlink_writes_the_target_and_keeps_its_mode(capsys, tmp_path):
    dbp = make_db(tmp_path / "l.db")
    target = tmp_path / "real.csv"
    target.write_text("old\n")
    os.chmod(target, 0o640)
    link = tmp_path / "link.csv"
    link.symlink_to(target.name)
    code, _, err = vlp(capsys, "db", "export", str(link), "--db", str(dbp))
    assert code == 0, err
    assert link.is_symlink() and os.readlink(link) == target.name      # the link stays a link
    assert target.read_text().startswith("id,x,y,z,radius")
    assert stat.S_IMODE(target.stat().st_mode) == 0o640                 # its mode is kept
    assert sorted(p.name for p in tmp_path.iterdir()) == ["l.db", "link.csv", "real.csv"]


def test_export_through_a_dangling_symlink_creates_the_target(capsys, tmp_path):
    dbp = make_db(tmp_path / "l.db")
    (tmp_path / "out").mkdir()
    link = tmp_path / "link.csv"
    link.symlink_to("out/new.csv")
    code, _, err = vlp(capsys, "db", "export", str(link), "--db", str(dbp))
    assert code == 0, err
    assert link.is_symlink() and (tmp_path / "out" / "new.csv").read_text().startswith("id,")


def test_export_to_a_new_file_gets_the_usual_mode_not_0600(capsys, tmp_path):
    dbp = make_db(tmp_path / "l.db")
    old = os.umask(0o022)
    try:
        code, _, err = vlp(capsys, "db", "export", str(tmp_path / "new.csv"), "--db", str(dbp))
    finally:
        os.umask(old)
    assert code == 0, err
    assert stat.S_IMODE((tmp_path / "new.csv").stat().st_mode) == 0o644


def _char_device_like_dev_full(tmp_path: Path) -> Path:
    """A real character device node (1, 7), the same device as /dev/full, in tmp_path: a
    test of a broken export then damages only its own copy of the node."""
    node = tmp_path / "full"
    try:
        os.mknod(node, stat.S_IFCHR | 0o666, os.makedev(1, 7))
    except PermissionError:
        pytest.skip("mknod needs root")
    return node


@pytest.mark.parametrize("kind", ["device", "fifo", "directory", "symlink to device"])
def test_export_refuses_a_target_that_is_not_a_regular_file(capsys, tmp_path, kind):
    dbp = make_db(tmp_path / "l.db")
    if kind == "device":
        target = _char_device_like_dev_full(tmp_path)
    elif kind == "fifo":
        target = tmp_path / "pipe"
        os.mkfifo(target)
    elif kind == "directory":
        target = tmp_path / "dir"
        target.mkdir()
    else:
        node = _char_device_like_dev_full(tmp_path)
        target = tmp_path / "link"
        target.symlink_to(node)
    before = snapshot(tmp_path)
    code, out, err = vlp(capsys, "db", "export", str(target), "--db", str(dbp))
    assert code == db_cli.EXIT_WRITE == 1, err
    assert "not a regular file" in err and "Traceback" not in err
    assert ("vlp db export > " in err) == (kind != "directory")    # how to write to it anyway
    assert snapshot(tmp_path) == before                 # the node is still a node


def test_export_into_a_missing_directory_is_a_clear_error(capsys, tmp_path):
    dbp = make_db(tmp_path / "l.db")
    code, _, err = vlp(capsys, "db", "export", str(tmp_path / "no" / "such" / "o.csv"), "--db", str(dbp))
    assert code == db_cli.EXIT_WRITE
    assert f"the directory {tmp_path / 'no' / 'such'} does not exist" in err


def test_export_to_standard_output_on_dev_full_says_disk_full(tmp_path):
    dbp = make_db(tmp_path / "l.db")
    with open("/dev/full", "w") as full:
        r = vlp_process("db", "export", "--db", str(dbp), stdout=full)
    err = r.stderr.decode()
    assert r.returncode == db_cli.EXIT_WRITE, err
    assert "standard output" in err and os.strerror(errno.ENOSPC) in err and "Traceback" not in err
    assert stat.S_ISCHR(os.stat("/dev/full").st_mode)


def test_a_write_that_fails_midway_keeps_the_old_file(tmp_path):
    # A real short write: the child may not grow any file beyond 40 kB (RLIMIT_FSIZE, with
    # SIGXFSZ ignored the write fails with EFBIG), the export is ~90 kB.
    lamps = [Lamp(i, [0.1 * i, 0, 3], 0.1, label="x" * 400) for i in range(200)]
    dbp = make_db(tmp_path / "l.db", lamps)
    out = tmp_path / "o.csv"
    out.write_text("precious\n")

    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (40_000, 40_000))

    r = subprocess.run(VLP + ["db", "export", str(out), "--db", str(dbp)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60, preexec_fn=limit)
    assert r.returncode == db_cli.EXIT_WRITE, r.stderr
    assert f"cannot write {out}" in r.stderr and os.strerror(errno.EFBIG) in r.stderr
    assert "unchanged" in r.stderr and "Traceback" not in r.stderr
    assert out.read_text() == "precious\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["l.db", "o.csv"]   # no temp file left


def test_exit_codes_are_documented():
    for code in ("1", "3", "7", "8"):
        assert f"\n  {code}  " in db_cli.EPILOG
    assert "not a regular file" in db_cli.EPILOG and "corrupt" in db_cli.EPILOG


# -- row 4: corruption -------------------------------------------------------------------------

def corrupt_page(path: Path, page: int = 1) -> None:
    """Overwrite one page (of 4096 bytes) of an SQLite file with garbage."""
    data = bytearray(path.read_bytes())
    data[page * 4096:(page + 1) * 4096] = b"\xab" * 4096
    path.write_bytes(bytes(data))


def test_a_corrupted_page_is_named_as_corruption_on_every_read(tmp_path):
    path = make_db(tmp_path / "l.db", [Lamp(i, [i, 0, 3], 0.1) for i in (17, 42, 99)])
    corrupt_page(path)
    with LampDB(path, readonly=True) as d:
        for read in (lambda: d.get(17), d.all, lambda: 42 in d, lambda: len(d),
                     lambda: d.check_conflicts(Lamp(1, [5, 5, 3], 0.1))):
            with pytest.raises(lampdb.CorruptDatabaseError, match="corrupt") as info:
                read()
            assert isinstance(info.value, LampDBError) and not isinstance(info.value, KeyError)
    with LampDB(path) as d:
        with pytest.raises(lampdb.CorruptDatabaseError):
            d.add(Lamp(1, [5, 5, 3], 0.1))


def test_vlp_db_on_a_corrupt_file_exits_8_saying_so(capsys, tmp_path):
    path = make_db(tmp_path / "l.db")
    corrupt_page(path)
    good = tmp_path / "g.csv"
    good.write_text("id,x,y,z,radius\n5,9,9,3,0.1\n")
    for argv in (["list"], ["export"], ["import", str(good)]):
        code, out, err = vlp(capsys, "db", *argv, "--db", str(path))
        assert code == db_cli.EXIT_DB == 8, (argv, err)
        assert f"{path} is corrupt" in err and "Traceback" not in err


def test_a_file_with_a_garbage_header_is_corrupt_too(tmp_path):
    path = make_db(tmp_path / "l.db")
    data = bytearray(path.read_bytes())
    data[0:16] = b"not an sqlite db"
    path.write_bytes(bytes(data))
    with pytest.raises(lampdb.CorruptDatabaseError, match="not a lamp database"):
        LampDB(path, readonly=True)


# -- row 5: numbers that are not numbers ----------------------------------------------------

@pytest.mark.parametrize("column, value", [
    ("id", "1_0"), ("id", "+1"), ("id", "\u0661"), ("id", "\uff11"), ("id", "0x1"),
    ("x", "1_000"), ("x", "\u0661\u0662"), ("x", "\uff11"), ("x", "1e300"), ("x", "-10000.5"),
    ("x", "nan"), ("x", "Infinity"), ("x", "1.5 2"), ("x", "0x10"),
    ("radius", "1e300"), ("radius", "10.5"), ("radius", "0"), ("radius", "1_0"),
    ("survey_sigma_m", "1_0"), ("survey_sigma_m", "11"), ("tilt_sigma_deg", "\uff15"),
    ("tilt_sigma_deg", "91"),
])
def test_csv_numbers_are_strict_ascii_and_in_physical_ranges(column, value):
    cells = {"id": "5", "x": "1", "y": "2", "z": "3", "radius": "0.1", "survey_sigma_m": "",
             "tilt_sigma_deg": ""} | {column: value}
    text = ",".join(cells) + "\n" + ",".join(cells.values()) + "\n"
    with pytest.raises(CSVError) as info:
        lampdb.parse_csv(text, "p.csv")
    [(line, msg)] = info.value.errors
    assert line == 2 and repr(value) in msg, msg


@pytest.mark.parametrize("value, want", [
    ("1", 1.0), ("-1.5", -1.5), ("+2.", 2.0), (".5", 0.5), ("1e3", 1000.0), ("-2.5E-3", -0.0025),
    ("10000", 10000.0), ("-10000", -10000.0),
])
def test_csv_numbers_that_are_numbers(value, want):
    [(_, lamp)] = lampdb.parse_csv(f"id,x,y,z,radius\n5,{value},0,3,10\n")
    assert lamp.position_m[0] == want and lamp.radius_m == 10.0


# -- row 7: control characters and formulas ---------------------------------------------------

@pytest.mark.parametrize("column, value", [
    ("label", "red\x1b[31m"), ("label", "csi\x9b2J"), ("label", "bell\x07"),
    ("firmware_version", "1.0\x1b]0;owned\x07"), ("firmware_version", '"1.0\nfake row"'),
])
def test_csv_text_with_control_characters_is_refused(tmp_path, column, value):
    text = f"id,x,y,z,radius,{column}\n5,1,2,3,0.1,{value}\n"
    with pytest.raises(CSVError) as info:
        lampdb.parse_csv(text, "c.csv")
    [(line, msg)] = info.value.errors
    assert line == 2 and "control character" in msg and column in msg


def test_db_list_escapes_control_characters_of_hand_edited_rows(capsys, tmp_path):
    path = make_db(tmp_path / "l.db")
    with sqlite3.connect(path) as c:                      # written around vlp, e.g. by hand
        c.execute("UPDATE lamps SET label = ?, firmware_version = ? WHERE id = 1",
                  ("evil\x1b[2J\x9bX", "1.0\nfake line"))
    code, out, err = vlp(capsys, "db", "list", "--db", str(path))
    assert code == 0, err
    assert "\x1b" not in out and "\x9b" not in out and "1.0\nfake" not in out
    assert "evil\\x1b[2J\\x9bX" in out and "1.0\\nfake line" in out
    with LampDB(path, readonly=True) as d:                 # the receiver can still use the lamp
        assert d.get(1).label == "evil\\x1b[2J\\x9bX"


FORMULAS = ["=HYPERLINK(\"http://x\",\"y\")", "+1+1", "-2", "@SUM(A1)", "'=quoted", "'plain'",
            "it's = fine"]


def test_csv_export_is_formula_safe_and_the_round_trip_is_exact(tmp_path):
    lamps = [Lamp(i, [i, 0, 3], 0.1, label=label, firmware_version=label)
             for i, label in enumerate(FORMULAS)]
    path = tmp_path / "o.csv"
    with LampDB(tmp_path / "a.db") as a:
        for lamp in lamps:
            a.add(lamp)
        with open(path, "w", newline="") as f:
            a.export_csv(f)
    import csv
    rows = list(csv.DictReader(path.open()))
    for row in rows:
        for cell in (row["label"], row["firmware_version"]):
            assert cell[0] not in "=+-@\t\r", cell
    assert rows[0]["label"] == "'=HYPERLINK(\"http://x\",\"y\")" and rows[4]["label"] == "''=quoted"
    assert rows[6]["label"] == "it's = fine"
    with LampDB(tmp_path / "b.db") as b:
        b.import_csv(path)
        assert b.all() == lamps
    # A quote typed in front of a formula by hand (a spreadsheet's way) is dropped too.
    [(_, lamp)] = lampdb.parse_csv("id,x,y,z,radius,label\n1,0,0,3,0.1,'=A1\n")
    assert lamp.label == "=A1"


# -- row 8: read-only commands do not write ------------------------------------------------

def test_list_and_export_of_an_empty_file_change_nothing(capsys, tmp_path):
    empty = tmp_path / "empty.db"
    empty.touch()
    for argv in (["list"], ["export"], ["export", str(tmp_path / "o.csv")]):
        before = snapshot(tmp_path)
        code, _, err = vlp(capsys, "db", *argv, "--db", str(empty))
        assert code == db_cli.EXIT_DB, err
        assert "empty" in err and "not a lamp database" in err
        assert snapshot(tmp_path) == before and empty.stat().st_size == 0


def test_list_of_a_version_1_file_reads_it_without_upgrading(capsys, tmp_path):
    path = tmp_path / "v1.db"
    with sqlite3.connect(path) as c:
        c.execute("""CREATE TABLE lamps (id INTEGER PRIMARY KEY, x REAL NOT NULL, y REAL NOT NULL,
                     z REAL NOT NULL, radius_m REAL NOT NULL, label TEXT NOT NULL DEFAULT '',
                     provisioned_at TEXT, firmware_version TEXT)""")
        c.execute("INSERT INTO lamps VALUES (17, 0, 0, 2.5, 0.0875, 'hall', NULL, '1.0.0')")
        c.execute("PRAGMA user_version = 1")
    c.close()
    before = snapshot(tmp_path)
    code, out, err = vlp(capsys, "db", "list", "--db", str(path))
    assert code == 0 and "hall" in out, err
    assert snapshot(tmp_path) == before


def test_read_only_commands_leave_no_trace(capsys, tmp_path):
    path = make_db(tmp_path / "l.db")
    before = snapshot(tmp_path)
    assert vlp(capsys, "db", "list", "--db", str(path))[0] == 0
    assert vlp(capsys, "db", "export", "--db", str(path))[0] == 0
    with LampDB(path, readonly=True) as d:
        assert [l.id for l in d.all()] == [1, 2]
        with pytest.raises(LampDBError, match="read-only"):
            d.add(Lamp(3, [2, 0, 3], 0.1))
    assert snapshot(tmp_path) == before                   # no -wal/-shm left, nothing changed


def test_a_new_database_appears_only_when_its_first_write_commits(tmp_path):
    path = tmp_path / "l.db"
    with pytest.raises(RuntimeError):
        with lampdb.write_transaction(path) as d:
            d.add(Lamp(1, [0, 0, 3], 0.1))
            raise RuntimeError("the lamp did not answer")
    assert list(tmp_path.iterdir()) == []
    with lampdb.write_transaction(path) as d:
        d.add(Lamp(1, [0, 0, 3], 0.1))
        assert not path.exists()                          # not before the COMMIT
    assert [p.name for p in tmp_path.iterdir()] == ["l.db"]
    with LampDB(path, readonly=True) as d:
        assert [l.id for l in d.all()] == [1]


def test_a_database_another_station_created_meanwhile_gets_the_rows(tmp_path):
    path = tmp_path / "l.db"
    with lampdb.write_transaction(path) as d:
        d.add(Lamp(1, [0, 0, 3], 0.1))
        make_db(path, [Lamp(9, [5, 5, 3], 0.1)])          # the other station, meanwhile
    with LampDB(path, readonly=True) as d:
        assert [l.id for l in d.all()] == [1, 9]
    other = tmp_path / "m.db"
    with pytest.raises(lampdb.ConflictError, match="lamp ID 1 is already in the database"):
        with lampdb.write_transaction(other) as d:
            d.add(Lamp(1, [0, 0, 3], 0.1))
            make_db(other, [Lamp(1, [7, 7, 3], 0.1)])
    with LampDB(other, readonly=True) as d:                # the other station's row, untouched
        assert [(l.id, l.position_m.tolist()) for l in d.all()] == [(1, [7.0, 7.0, 3.0])]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["l.db", "m.db"]


def test_a_read_only_directory_gives_an_accurate_message(capsys, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    existing = make_db(ro / "l.db")
    good = tmp_path / "g.csv"
    good.write_text("id,x,y,z,radius\n5,9,9,3,0.1\n")
    with read_only(ro, existing):
        code, _, err = vlp(capsys, "db", "import", str(good), "--db", str(ro / "new.db"))
        assert code == db_cli.EXIT_DB, err
        assert "cannot create" in err and "not a lamp database" not in err
        assert os.strerror(errno.EPERM if os.geteuid() == 0 else errno.EACCES) in err
        code, _, err = vlp(capsys, "db", "import", str(good), "--db", str(existing))
        assert code == db_cli.EXIT_DB and "read-only" in err and "not a lamp database" not in err, err
        code, out, err = vlp(capsys, "db", "list", "--db", str(existing))   # reading still works
        assert code == 0 and "2 lamp(s)" in out, err
    assert sorted(p.name for p in ro.iterdir()) == ["l.db"]


def test_a_full_database_disk_is_named(tmp_path):
    path = make_db(tmp_path / "l.db")
    with LampDB(path) as d:
        # SQLite's own size cap makes the write fail with SQLITE_FULL, as a full disk does.
        pages = d._conn.execute("PRAGMA page_count").fetchone()[0]
        d._conn.execute(f"PRAGMA max_page_count = {pages}")
        with pytest.raises(LampDBError, match="disk is full"):
            d.add(Lamp(3, [2, 0, 3], 0.1, label="x" * 5000))
        assert [l.id for l in d.all()] == [1, 2]


# -- row 9: tracebacks -------------------------------------------------------------------------

@pytest.mark.parametrize("column, value, words", [
    ("x", float("inf"), "finite"),                    # a hand-typed 9e999
    ("x", "abc", "x is 'abc', not a number"),
    ("provisioned_at", "never", "provisioned_at"),
    ("radius_m", -1.0, "radius"),
])
def test_hand_edited_bad_rows_are_named_not_tracebacks(capsys, tmp_path, column, value, words):
    path = make_db(tmp_path / "l.db")
    with sqlite3.connect(path) as c:
        c.execute("PRAGMA ignore_check_constraints = 1")
        c.execute(f"UPDATE lamps SET {column} = ? WHERE id = 2", (value,))
    for argv in (["list"], ["export"]):
        code, out, err = vlp(capsys, "db", *argv, "--db", str(path))
        assert code == db_cli.EXIT_DB, err
        assert "lamp 2" in err and words in err and "Traceback" not in err
    with LampDB(path, readonly=True) as d:
        assert d.get(1).label == "a"                      # the good rows can still be read
        with pytest.raises(lampdb.BadRowError, match="lamp 2"):
            d.get(2)


def test_a_missing_lamps_table_is_named(capsys, tmp_path):
    path = make_db(tmp_path / "l.db")
    with sqlite3.connect(path) as c:
        c.execute("DROP TABLE lamps")
    code, _, err = vlp(capsys, "db", "list", "--db", str(path))
    assert code == db_cli.EXIT_DB and "no lamps table" in err, err
    with pytest.raises(SchemaError, match="no lamps table"):
        LampDB(path)


def test_a_huge_csv_field_is_a_bad_row(capsys, tmp_path):
    csv_path = tmp_path / "big.csv"
    csv_path.write_text("id,x,y,z,radius,label\n1,0,0,3,0.1,ok\n2,1,0,3,0.1,\"" + "x" * 200_000 + "\"\n")
    code, _, err = vlp(capsys, "db", "import", str(csv_path), "--db", str(tmp_path / "l.db"))
    assert code == db_cli.EXIT_BAD_INPUT, err
    assert f"{csv_path}:3:" in err and "longer than" in err
    assert not (tmp_path / "l.db").exists()


def test_non_utf8_standard_input_is_a_bad_input(tmp_path):
    r = vlp_process("db", "import", "-", "--db", str(tmp_path / "l.db"),
                    stdin=b"id,x,y,z,radius,label\n1,0,0,3,0.1,ok\n2,1,0,3,0.1,B\xfcro\n")
    err = r.stderr.decode()
    assert r.returncode == db_cli.EXIT_BAD_INPUT, err
    assert "<stdin>:3: not UTF-8 text" in err and "Traceback" not in err
    assert not (tmp_path / "l.db").exists()


# -- row 10: misleading messages ------------------------------------------------------------

def test_a_bom_on_standard_input_is_accepted(tmp_path):
    r = vlp_process("db", "import", "-", "--db", str(tmp_path / "l.db"),
                    stdin="\ufeffid,x,y,z,radius\n1,0,0,3,0.1\n".encode())
    assert r.returncode == 0, r.stderr.decode()


def test_a_fifo_is_read_as_a_csv_source(capsys, tmp_path):
    fifo = tmp_path / "lamps.fifo"
    os.mkfifo(fifo)

    def writer():
        with open(fifo, "w") as f:
            f.write("id,x,y,z,radius\n1,0,0,3,0.1\n")

    t = threading.Thread(target=writer, daemon=True)
    t.start()
    code, out, err = vlp(capsys, "db", "import", str(fifo), "--db", str(tmp_path / "l.db"))
    t.join(5)
    assert code == 0 and "imported 1 lamp(s)" in out, err


def test_a_process_substitution_is_read_as_a_csv_source(tmp_path):
    # bash's <(...) hands over /dev/fd/N, a pipe.
    r = subprocess.run(["bash", "-c", 'exec "$@" <(printf "id,x,y,z,radius\\n1,0,0,3,0.1\\n")', "vlp",
                        *VLP, "db", "import", "--db", str(tmp_path / "l.db")],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    # (`exec "$@" <(...)` appends the /dev/fd path as the last argument: the CSV source)
    assert r.returncode == 0 and "imported 1 lamp(s)" in r.stdout, r.stderr


def test_a_directory_as_csv_source_says_so(capsys, tmp_path):
    code, _, err = vlp(capsys, "db", "import", str(tmp_path), "--db", str(tmp_path / "l.db"))
    assert code == db_cli.EXIT_BAD_INPUT and "is a directory" in err


# -- row 11: a big bad file ---------------------------------------------------------------

def test_a_100k_row_bad_file_is_rejected_in_seconds_with_a_short_report(capsys, tmp_path):
    csv_path = tmp_path / "big.csv"
    csv_path.write_text("id,x,y,z,radius\n" + "".join(f"{i % 256},{i * 0.1:.1f},0,3,0.1\n"
                                                      for i in range(100_000)))
    t0 = time.monotonic()
    code, _, err = vlp(capsys, "db", "import", str(csv_path), "--db", str(tmp_path / "l.db"))
    elapsed = time.monotonic() - t0
    assert code == db_cli.EXIT_BAD_INPUT
    assert "99744 bad row(s), nothing imported" in err
    assert f"{csv_path}:258: same ID as line 2 (lamp 0)" in err
    assert err.count(f"{csv_path}:") == lampdb.MAX_REPORTED_ERRORS == 20
    assert "... and 99724 more" in err
    assert elapsed < 10, elapsed


def test_in_file_position_conflicts_are_found_by_euclidean_distance():
    # 11.3 mm apart diagonally (8 mm per axis): two fixtures; 9.9 mm (7 mm per axis): one.
    rows = lampdb.parse_csv("id,x,y,z,radius\n1,5,5,3,0.1\n2,5.008,5.008,3,0.1\n")
    assert [lamp.id for _, lamp in rows] == [1, 2]
    with pytest.raises(CSVError) as info:
        lampdb.parse_csv("id,x,y,z,radius\n1,5,5,3,0.1\n2,4.993,4.993,3,0.1\n")
    assert info.value.errors == [(3, "same position (within 1 cm) as line 2 (lamp 1)")]
