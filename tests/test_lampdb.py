"""receiver/lampdb.py and `vlp db` (receiver/cli/db.py), on real SQLite files."""
from __future__ import annotations

import io
import json
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings, strategies as st

from receiver import cli, lampdb
from receiver.lampdb import (ConflictError, CSVConflictError, CSVError, Lamp, LampDB,
                             LampDBError, SchemaError, UnknownLampError)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def db(tmp_path):
    with LampDB(tmp_path / "lamps.db") as d:
        yield d


def write(path: Path, text: str) -> Path:
    path.write_text(textwrap.dedent(text).lstrip("\n"), encoding="utf-8")
    return path


# -- schema ---------------------------------------------------------------------------------

def test_new_file_gets_schema_version_and_wal(tmp_path):
    LampDB(tmp_path / "lamps.db").close()
    with sqlite3.connect(tmp_path / "lamps.db") as c:
        assert c.execute("PRAGMA user_version").fetchone()[0] == lampdb.SCHEMA_VERSION
        assert c.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        cols = [r[1] for r in c.execute("PRAGMA table_info(lamps)")]
    assert cols == ["id", "x", "y", "z", "radius_m", "label", "provisioned_at", "firmware_version",
                    "survey_sigma_m", "tilt_sigma_deg"]


def test_version_1_file_is_upgraded_in_place_keeping_its_lamps(tmp_path):
    path = tmp_path / "v1.db"
    with sqlite3.connect(path) as c:          # a file written by the first release
        c.execute("""CREATE TABLE lamps (id INTEGER PRIMARY KEY CHECK (id BETWEEN 0 AND 255),
                     x REAL NOT NULL, y REAL NOT NULL, z REAL NOT NULL,
                     radius_m REAL NOT NULL CHECK (radius_m > 0), label TEXT NOT NULL DEFAULT '',
                     provisioned_at TEXT, firmware_version TEXT)""")
        c.execute("INSERT INTO lamps VALUES (17, 0, 0, 2.5, 0.0875, 'hall', NULL, '1.0.0')")
        c.execute("PRAGMA user_version = 1")
    with LampDB(path) as db:
        lamp = db.get(17)
        assert lamp.firmware_version == "1.0.0" and lamp.survey_sigma_m is None and lamp.tilt_sigma_deg is None
        db.add(Lamp(42, [0.6, 0, 2.5], 0.0875, survey_sigma_m=0.001, tilt_sigma_deg=0.1))
    with sqlite3.connect(path) as c:
        assert c.execute("PRAGMA user_version").fetchone()[0] == lampdb.SCHEMA_VERSION
    with LampDB(path) as db:
        assert db.get(42).survey_sigma_m == 0.001 and db.get(42).tilt_sigma_deg == 0.1


def test_installation_uncertainty_is_validated():
    with pytest.raises(ValueError, match="survey_sigma_m must be empty or a non-negative number of metres"):
        Lamp(1, [0, 0, 3], 0.1, survey_sigma_m=-0.001)
    with pytest.raises(ValueError, match="tilt_sigma_deg must be empty or a non-negative number of degrees"):
        Lamp(1, [0, 0, 3], 0.1, tilt_sigma_deg=float("nan"))


def test_newer_schema_is_refused_with_clear_message(tmp_path):
    path = tmp_path / "lamps.db"
    LampDB(path).close()
    with sqlite3.connect(path) as c:
        c.execute("PRAGMA user_version = 3")
    with pytest.raises(SchemaError, match="schema version 3.*only knows version 2.*upgrade vlp"):
        LampDB(path)


def test_foreign_sqlite_file_and_non_sqlite_file_are_refused(tmp_path):
    other = tmp_path / "other.db"
    with sqlite3.connect(other) as c:
        c.execute("CREATE TABLE photos (id INTEGER)")
    with pytest.raises(SchemaError, match="not a lamp database.*photos"):
        LampDB(other)
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(SchemaError, match="not a lamp database"):
        LampDB(junk)
    assert junk.read_bytes() == b"this is not sqlite" * 100        # left untouched


def test_missing_file_without_create(tmp_path):
    with pytest.raises(LampDBError, match="no lamp database"):
        LampDB(tmp_path / "nope.db", create=False)
    assert not (tmp_path / "nope.db").exists()


# -- reading and writing --------------------------------------------------------------------

def test_get_returns_lamp_with_numpy_position(db):
    db.add(Lamp(17, [1.25, -3.5, 2.75], 0.0875, label="hall"))
    lamp = db.get(17)
    assert isinstance(lamp.position_m, np.ndarray) and lamp.position_m.dtype == float
    np.testing.assert_array_equal(lamp.position_m, [1.25, -3.5, 2.75])
    assert (lamp.radius_m, lamp.label) == (0.0875, "hall")
    assert 17 in db and 18 not in db and len(db) == 1


def test_unknown_id_is_a_specific_key_error(db):
    db.add(Lamp(1, [0, 0, 3], 0.1))
    with pytest.raises(UnknownLampError) as info:
        db.get(2)
    assert isinstance(info.value, KeyError) and info.value.lamp_id == 2
    assert "lamp 2 is not in the lamp database" in str(info.value)


@pytest.mark.parametrize("kwargs, words", [
    (dict(id=256), "0..255"), (dict(id=-1), "0..255"), (dict(id=True), "integer"),
    (dict(radius_m=0.0), "positive"), (dict(radius_m=float("nan")), "positive"),
    (dict(position_m=[0, np.inf, 3]), "finite"), (dict(position_m=[0, 3]), "3 numbers"),
])
def test_invalid_lamp_fields(kwargs, words):
    fields = dict(id=1, position_m=[0, 0, 3], radius_m=0.1) | kwargs
    with pytest.raises(ValueError, match=words):
        Lamp(**fields)


def test_duplicate_id_and_position_refused_then_forced(db):
    db.add(Lamp(1, [0, 0, 3], 0.1, label="a"))
    db.add(Lamp(2, [1, 0, 3], 0.1, label="b"))
    with pytest.raises(ConflictError, match="lamp ID 1 is already in the database"):
        db.add(Lamp(1, [5, 5, 3], 0.1))
    with pytest.raises(ConflictError, match="lamp 2 is already at .*within 1 cm") as info:
        db.add(Lamp(3, [1.006, 0.006, 3], 0.1))          # 8.5 mm from lamp 2
    assert [c.reason for c in info.value.conflicts] == ["position"]
    assert [l.id for l in db.all()] == [1, 2]            # nothing written
    db.add(Lamp(4, [1.012, 0, 3], 0.1))                   # 1.2 cm away: a different fixture
    # --force: lamp 2's fixture now holds lamp 3; both rules still hold afterwards.
    replaced = db.add(Lamp(3, [1.006, 0.006, 3], 0.1), force=True)
    assert [l.id for l in replaced] == [2, 4]
    assert [l.id for l in db.all()] == [1, 3]


def test_position_conflict_is_euclidean_distance_not_per_axis(db):
    # 8 mm along x and y is 11.3 mm away: another fixture.  7 mm along both is 9.9 mm: the same.
    db.add(Lamp(1, [2.0, 3.0, 2.5], 0.1))
    near = Lamp(2, [2.007, 3.007, 2.5], 0.1)
    assert [c.existing.id for c in lampdb.find_conflicts(near, db.all())] == [1]
    with pytest.raises(ConflictError, match="lamp 1 is already at"):
        db.add(near)
    apart = Lamp(3, [2.008, 3.008, 2.5], 0.1)
    assert lampdb.find_conflicts(apart, db.all()) == []
    db.add(apart)
    assert [l.id for l in db.all()] == [1, 3]


def test_transaction_rolls_back_on_error(db):
    with pytest.raises(RuntimeError):
        with db.transaction():
            db.add(Lamp(5, [0, 0, 3], 0.1))
            raise RuntimeError("device failed")
    assert len(db) == 0


def test_readers_are_not_blocked_by_a_writer_and_writers_wait(tmp_path):
    path = tmp_path / "lamps.db"
    with LampDB(path) as a:
        a.add(Lamp(1, [0, 0, 3], 0.1))
        with LampDB(path, busy_timeout_s=0.3) as b:
            with a.transaction():
                a.add(Lamp(2, [1, 0, 3], 0.1))
                assert [l.id for l in b.all()] == [1]     # WAL: reads the committed state
                t0 = time.monotonic()
                with pytest.raises(LampDBError, match="locked"):
                    b.add(Lamp(3, [2, 0, 3], 0.1))
                assert time.monotonic() - t0 >= 0.25       # it waited for the busy timeout
            assert [l.id for l in b.all()] == [1, 2]


WRITER = """
import json, sys, time
from receiver.lampdb import LampDB, Lamp, ConflictError
path, k, start = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
db = LampDB(path)
while time.time() < start:
    time.sleep(0.001)
out = {"ok": 0, "conflicts": 0}
for i in range(12):
    lamp_id = k * 12 + i
    db.add(Lamp(lamp_id, [0.1 * lamp_id, k, 3.0], 0.0875, label=f"p{k}"))
    out["ok"] += 1
    try:    # every process also claims the same ID and the same fixture: one may win
        db.add(Lamp(200 + i % 2, [50.0, 50.0 + i % 2, 3.0], 0.0875, label=f"race{k}"))
        out["ok"] += 1
    except ConflictError:
        out["conflicts"] += 1
print(json.dumps(out))
"""


def test_concurrent_writers_from_several_processes(tmp_path):
    path = tmp_path / "lamps.db"
    start = time.time() + 1.5                               # all start writing together
    n = 4
    procs = [subprocess.Popen([sys.executable, "-c", WRITER, str(path), str(k), str(start)],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for k in range(n)]
    results = []
    for p in procs:
        out, err = p.communicate(timeout=60)
        assert p.returncode == 0, err
        results.append(json.loads(out))
    with LampDB(path) as d:
        lamps = d.all()
        assert d._conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    assert sum(r["ok"] for r in results) == len(lamps) == n * 12 + 2
    assert sum(r["conflicts"] for r in results) == n * 12 - 2
    assert [l.id for l in lamps] == list(range(n * 12)) + [200, 201]


# -- CSV ------------------------------------------------------------------------------------

TRICKY = [
    Lamp(0, [0.0, 0.0, 2.5], 0.0875),
    Lamp(7, [0.1 + 0.2, -1e-3, 3.0000000000000004], 0.05, label='corridor, "east"'),
    Lamp(255, [123.456789012345, 6.02e2, 2.75], 0.175, label="Büro 3",
         provisioned_at="2026-12-14T01:50:00Z", firmware_version="1.0.0"),
]


def test_csv_round_trip_is_exact(tmp_path):
    with LampDB(tmp_path / "a.db") as a:
        for lamp in TRICKY:
            a.add(lamp)
        with open(tmp_path / "out.csv", "w", newline="") as f:
            assert a.export_csv(f) == 3
    with LampDB(tmp_path / "b.db") as b:
        result = b.import_csv(tmp_path / "out.csv")
        assert len(result.added) == 3 and result.replaced == []
        assert b.all() == TRICKY


lamp_lists = st.lists(
    st.builds(Lamp,
              id=st.integers(0, 255),
              position_m=st.lists(st.floats(-100, 100, allow_nan=False), min_size=3, max_size=3),
              radius_m=st.floats(1e-4, 10, exclude_min=True),
              label=st.text(st.characters(blacklist_categories=("Cc", "Cs")), max_size=20),
              survey_sigma_m=st.none() | st.floats(0, 0.1),
              tilt_sigma_deg=st.none() | st.floats(0, 5)),
    max_size=12, unique_by=lambda l: l.id)


@settings(max_examples=40, deadline=None)
@given(lamp_lists)
def test_csv_round_trip_property(tmp_path_factory, lamps):
    assume(all(np.linalg.norm(a.position_m - b.position_m) >= lampdb.POSITION_TOLERANCE_M
               for i, a in enumerate(lamps) for b in lamps[i + 1:]))
    buf = io.StringIO()
    lampdb.write_csv(lamps, buf)
    with LampDB(tmp_path_factory.mktemp("rt") / "l.db") as d:
        d.import_csv(io.StringIO(buf.getvalue()))
        assert d.all() == sorted(lamps, key=lambda l: l.id)


def test_label_is_one_line():
    assert Lamp(1, [0, 0, 3], 0.1, label="  hall 3 ").label == "hall 3"
    with pytest.raises(ValueError, match="one line"):
        Lamp(1, [0, 0, 3], 0.1, label="hall\n3")


def test_minimal_csv_with_optional_label(db, tmp_path):
    csv_path = write(tmp_path / "l.csv", """
        id,x,y,z,radius,label
        3, 1.0, 2.0, 2.8, 0.0875, north wall

        4,2.0,2.0,2.8,0.0875
    """)
    db.import_csv(csv_path)
    assert [(l.id, l.label, l.provisioned_at) for l in db.all()] == [(3, "north wall", None), (4, "", None)]


def test_provisioned_at_must_be_a_utc_time(db, tmp_path):
    csv_path = write(tmp_path / "t.csv", """
        id,x,y,z,radius,provisioned_at
        1,0,0,3,0.1,2026-12-14T01:50:00Z
        2,1,0,3,0.1,yesterday
        3,2,0,3,0.1,2026-12-14T01:50:00
    """)
    with pytest.raises(CSVError) as info:
        db.import_csv(csv_path)
    assert [line for line, _ in info.value.errors] == [3, 4]
    assert "UTC offset" in info.value.errors[0][1]


def test_bad_rows_are_named_by_line_and_change_nothing(db, tmp_path):
    db.add(Lamp(100, [9, 9, 3], 0.1, label="keep me"))
    csv_path = write(tmp_path / "bad.csv", """
        id,x,y,z,radius
        1,0,0,3,0.1
        2,abc,0,3,0.1
        300,1,0,3,0.1
        4,2,0,3,-0.1
        1,3,0,3,0.1
        5,0.004,0,3,0.1
        6,1,2
        7,4,0,3,0.1
    """)
    with pytest.raises(CSVError) as info:
        db.import_csv(csv_path)
    assert [line for line, _ in info.value.errors] == [3, 4, 5, 6, 7, 8]
    msgs = dict(info.value.errors)
    assert "x 'abc' is not a number" in msgs[3]
    assert "0..255" in msgs[4] and "radius" in msgs[5]
    assert "same ID as line 2" in msgs[6] and "same position" in msgs[7]
    assert "expected 5 fields" in msgs[8]
    assert f"{csv_path}:3:" in str(info.value)
    assert [(l.id, l.label) for l in db.all()] == [(100, "keep me")]


@pytest.mark.parametrize("header, words", [
    ("id,x,y,radius", "missing column(s) z"),
    ("id,x,y,z,radius,colour", "unknown column(s) 'colour'"),
    ("id,x,y,z,radius,x", "repeated column(s) x"),
])
def test_bad_header_is_line_1(db, tmp_path, header, words):
    with pytest.raises(CSVError) as info:
        db.import_csv(write(tmp_path / "h.csv", header + "\n1,0,0,3,0.1\n"))
    assert info.value.errors[0][0] == 1 and words in info.value.errors[0][1]


def test_import_conflicting_with_database_needs_force(db, tmp_path):
    db.add(Lamp(1, [0, 0, 3], 0.1, label="old"))
    csv_path = write(tmp_path / "c.csv", "id,x,y,z,radius\n2,0.005,0,3,0.1\n3,5,0,3,0.1\n")
    with pytest.raises(CSVConflictError) as info:
        db.import_csv(csv_path)
    assert info.value.errors[0][0] == 2 and "lamp 1 is already at" in info.value.errors[0][1]
    assert [l.id for l in db.all()] == [1]
    result = db.import_csv(csv_path, force=True)
    assert [l.id for l in result.replaced] == [1]
    assert [l.id for l in db.all()] == [2, 3]


# -- vlp db ---------------------------------------------------------------------------------

def vlp(capsys, *argv):
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_vlp_db_import_list_export(capsys, tmp_path):
    dbp = str(tmp_path / "site.db")
    good = write(tmp_path / "good.csv", "id,x,y,z,radius,label\n1,0,0,2.5,0.0875,hall\n2,1.5,0,2.5,0.0875,\n")
    code, out, _ = vlp(capsys, "db", "import", str(good), "--db", dbp)
    assert code == 0 and "imported 2 lamp(s)" in out
    code, out, _ = vlp(capsys, "db", "--db", dbp, "list")             # --db before the action too
    assert code == 0 and "hall" in out and "2 lamp(s)" in out
    assert "  1     0.000    0.000    2.500" in out.splitlines()[1]
    code, out, _ = vlp(capsys, "db", "export", "--db", dbp)
    assert code == 0 and out.splitlines()[0] == ",".join(lampdb.CSV_COLUMNS)
    assert out.splitlines()[1] == "1,0.0,0.0,2.5,0.0875,hall,,,,"
    code, _, err = vlp(capsys, "db", "export", str(tmp_path / "o.csv"), "--db", dbp)
    assert code == 0
    code, out, _ = vlp(capsys, "db", "import", str(tmp_path / "o.csv"), "--db", str(tmp_path / "copy.db"))
    assert code == 0
    with LampDB(dbp) as a, LampDB(tmp_path / "copy.db") as b:
        assert a.all() == b.all()


def test_vlp_db_errors_have_meaningful_exit_codes(capsys, tmp_path):
    dbp = str(tmp_path / "site.db")
    bad = write(tmp_path / "bad.csv", "id,x,y,z,radius\n1,0,0,3,0.1\n2,x,0,3,0.1\n")
    code, _, err = vlp(capsys, "db", "import", str(bad), "--db", dbp)
    assert code == 3 and f"{bad}:3: x 'x' is not a number" in err and "nothing imported" in err
    assert not Path(dbp).exists()              # a bad file doesn't even create the database
    code, _, err = vlp(capsys, "db", "import", str(tmp_path / "missing.csv"), "--db", dbp)
    assert code == 3 and "no such CSV file" in err
    good = write(tmp_path / "good.csv", "id,x,y,z,radius\n1,0,0,3,0.1\n")
    assert vlp(capsys, "db", "import", str(good), "--db", dbp)[0] == 0
    code, _, err = vlp(capsys, "db", "import", str(good), "--db", dbp)
    assert code == 7 and "lamp ID 1 is already in the database" in err and "--force" in err
    code, out, _ = vlp(capsys, "db", "import", str(good), "--db", dbp, "--force")
    assert code == 0 and "replaced lamp 1" in out
    code, _, err = vlp(capsys, "db", "list", "--db", str(tmp_path / "nope.db"))
    assert code == 8 and "no lamp database" in err and not (tmp_path / "nope.db").exists()
    with sqlite3.connect(dbp) as c:
        c.execute("PRAGMA user_version = 5")
    code, _, err = vlp(capsys, "db", "list", "--db", dbp)
    assert code == 8 and "schema version 5" in err
    old = tmp_path / "o.csv"
    old.write_text("precious")
    code, _, _ = vlp(capsys, "db", "export", str(old), "--db", dbp)
    assert code == 8 and old.read_text() == "precious"   # a failed export keeps the old file


def test_csv_with_installation_uncertainty(db, tmp_path, capsys):
    csv_path = write(tmp_path / "surveyed.csv", """
        id,x,y,z,radius,survey_sigma_m,tilt_sigma_deg
        3,1.0,2.0,2.8,0.0875,0.0005,0.05
        4,2.0,2.0,2.8,0.0875,,
    """)
    db.import_csv(csv_path)
    assert (db.get(3).survey_sigma_m, db.get(3).tilt_sigma_deg) == (0.0005, 0.05)
    assert (db.get(4).survey_sigma_m, db.get(4).tilt_sigma_deg) == (None, None)
    bad = write(tmp_path / "bad.csv", "id,x,y,z,radius,tilt_sigma_deg\n5,0,0,3,0.1,-1\n")
    with pytest.raises(CSVError, match=r"bad.csv:2: tilt_sigma_deg must be empty or a non-negative"):
        db.import_csv(bad)
    code, out, _ = vlp(capsys, "db", "list", "--db", str(db.path))
    assert code == 0 and "0.50    0.050" in out
