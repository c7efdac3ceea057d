"""Numbers on every command line are ASCII decimal and in range, or refused (issue 13, row 5).

Python's float() and int() take "1_0", full-width "１０" and Arabic-Indic "١٠" as ten, and
float() takes nan and inf.  For every numeric argument of `vlp locate`, `simulate`, `camera
init/calibrate-rows/calibrate-focal`, `track`, `simulate-walk`, `eval`, the times CSV of
`vlp track` and `python -m hil_sim record --at`: such text is a usage error (exit 2), a value
outside its range the command's documented bad-input code, the message names the argument,
and no file in the working directory is created or changed.  Also: a failed `hil_sim record`
leaves an existing VCD byte for byte as it was.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from receiver.camera.profile import default_profile, profile_to_dict
from receiver.cli import main
from receiver.lampdb import Lamp, LampDB
from receiver.track.source import SourceError, read_times

from fuzz_helpers import snapshot

ROOT = Path(__file__).resolve().parents[1]

# Text that float()/int() read as ten but that is not ASCII decimal.
NOT_ASCII = ["1_0", "\uff11\uff10", "\u0661\u0660", "\u06f1\u06f0", " 10", "10\u00a0"]
NOT_FINITE = ["nan", "NaN", "inf", "Infinity", "1e999"]


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """A directory with a photo, a camera profile, a lamp database and an existing output
    of each command (so that "changed" as well as "created" is checked)."""
    d = tmp_path_factory.mktemp("numbers")
    cv2.imwrite(str(d / "img.jpg"), np.full((48, 64), 40, np.uint8))
    (d / "cam.json").write_text(json.dumps(profile_to_dict(default_profile(64, 48))))
    with LampDB(d / "lamps.db") as db:
        db.add(Lamp(17, (0.0, 0.0, 2.5), 0.0875))
    for name in ("out.png", "out.avi", "new.json"):
        (d / name).write_bytes(b"old " + name.encode())
    return d


def run_vlp(work: Path, argv: list[str], capsys) -> tuple[int, str]:
    """``vlp ARGV`` in-process in ``work``; (exit code, stderr).  Fails if any file changed."""
    before = snapshot(work)
    cwd = os.getcwd()
    os.chdir(work)
    try:
        code = main(argv)
    except SystemExit as e:                 # argparse's usage error
        code = e.code
    finally:
        os.chdir(cwd)
    err = capsys.readouterr().err
    assert snapshot(work) == before, f"{argv}: files changed on failure (exit {code}): {err}"
    return code, err


# (command argv, flag, how many values it takes, a value out of its range, the command's
# documented code for a value out of range, whether the flag takes an integer)
LOCATE = ["locate", "img.jpg", "--db", "lamps.db", "--camera", "cam.json"]
SIMULATE = ["simulate", "out.png"]
INIT = ["camera", "init", "new.json", "--from-image", "img.jpg", "--force"]
ROWS = ["camera", "calibrate-rows", "img.jpg", "--camera", "cam.json"]
FOCAL = ["camera", "calibrate-focal", "img.jpg", "img.jpg", "img.jpg", "--camera", "cam.json", "--db", "lamps.db"]
TRACK = ["track", "img.jpg", "--db", "lamps.db", "--camera", "cam.json"]
WALK = ["simulate-walk", "out.avi"]
EVAL = ["eval", "static", "--out", "evalout", "--quick"]
FLAGS = [
    (LOCATE, "--focal-px", 1, "0", 2, False), (LOCATE, "--gamma", 1, "-1", 2, False),
    (SIMULATE, "--focal-px", 1, "0", 3, False), (SIMULATE, "--radius", 1, "11", 3, False),
    (SIMULATE, "--position", 3, "1e5", 3, False), (SIMULATE, "--pitch", 1, "400", 3, False),
    (SIMULATE, "--roll", 1, "-400", 3, False), (SIMULATE, "--azimuth", 1, "400", 3, False),
    (SIMULATE, "--seed", 1, "-1", 3, True), (SIMULATE, "--quality", 1, "101", 3, True),
    (SIMULATE, "--gamma", 1, "0", 3, False),
    (INIT, "--row-time-us", 1, "0", 3, False), (INIT, "--exposure-us", 1, "-5", 3, False),
    (INIT, "--gamma", 1, "0", 3, False), (INIT, "--focal-px", 1, "0", 3, False),
    (ROWS, "--search-us", 2, "0", 3, False), (ROWS, "--gamma", 1, "0", 3, False),
    (ROWS, "--tone-hz", 1, "0", 3, False), (ROWS, "--clock-tolerance", 1, "0.5", 3, False),
    (FOCAL, "--gamma", 1, "0", 3, False),
    (TRACK, "--fps", 1, "0", 2, False),
    (WALK, "--fps", 1, "0", 2, False), (WALK, "--focal-px", 1, "0", 2, False),
    (WALK, "--frames", 1, "0", 2, True), (WALK, "--seed", 1, "-1", 2, True),
    (EVAL, "--workers", 1, "0", 3, True), (EVAL, "--installations", 1, "0", 3, True),
    (EVAL, "--seed", 1, "-1", 3, True),
]
IDS = [f"{argv[0]}{'-' + argv[1] if argv[0] == 'camera' else ''}{flag}" for argv, flag, *_ in FLAGS]


def with_value(argv, flag, nargs, value):
    """ARGV plus FLAG with ``value`` in its first slot (valid numbers in the others:
    --search-us LO HI wants LO < HI); ``--flag=-1`` where argparse would take -1 for an option."""
    rest = {2: ["40"], 3: ["0", "0"]}.get(nargs, [])
    return argv + [flag, value, *rest] if not value.startswith("-") or nargs > 1 else argv + [f"{flag}={value}", *rest]


@pytest.mark.parametrize("argv, flag, nargs, out_of_range, code, integer", FLAGS, ids=IDS)
@pytest.mark.parametrize("text", NOT_ASCII)
def test_numbers_not_in_ascii_are_usage_errors(work, capsys, argv, flag, nargs, out_of_range, code, integer, text):
    got, err = run_vlp(work, with_value(argv, flag, nargs, text), capsys)
    assert got == 2 and flag in err and "ASCII" in err, err


@pytest.mark.parametrize("argv, flag, nargs, out_of_range, code, integer", FLAGS, ids=IDS)
@pytest.mark.parametrize("text", NOT_FINITE)
def test_nan_and_inf_are_refused(work, capsys, argv, flag, nargs, out_of_range, code, integer, text):
    got, err = run_vlp(work, with_value(argv, flag, nargs, text), capsys)
    # An integer flag does not read "nan" at all (usage); a float flag's range check refuses it.
    assert got == (2 if integer else code) and flag in err, err


@pytest.mark.parametrize("argv, flag, nargs, out_of_range, code, integer", FLAGS, ids=IDS)
def test_values_out_of_range_are_refused(work, capsys, argv, flag, nargs, out_of_range, code, integer):
    got, err = run_vlp(work, with_value(argv, flag, nargs, out_of_range), capsys)
    assert got == code and flag in err, err


@pytest.mark.parametrize("spec", [["1_7", "0", "0", "2.5"], ["\uff11\uff17", "0", "0", "2.5"], ["256", "0", "0", "2.5"],
                                  ["17", "\u0661", "0", "2.5"], ["17", "0", "0", "2_5"], ["17", "nan", "0", "2.5"],
                                  ["17", "0", "0", "1e999"], ["17", "0", "0", "1e300"]])
def test_simulate_lamp_wants_an_ascii_id_and_coordinates(work, capsys, spec):
    got, err = run_vlp(work, SIMULATE + ["--lamp", *spec], capsys)
    assert got == 3 and "--lamp" in err, err


@pytest.mark.parametrize("centre", [["1_0", 0, 2.5], [0, "10", 2.5], [0, 0, True], [0, 0, 1e999]])
def test_simulate_lamps_json_wants_numbers_not_text(work, tmp_path, capsys, centre):
    lamps = tmp_path / "lamps.json"
    lamps.write_text(json.dumps([{"id": 17, "centre_m": centre}]).replace("Infinity", "1e999"))
    got, err = run_vlp(work, SIMULATE + ["--lamps", str(lamps)], capsys)
    assert got == 3 and "finite numbers" in err, err


@pytest.mark.parametrize("lamp_id", ["\u0661\u0667", "\uff11\uff17", "1_7", "+17", "256", " 17"])
def test_simulate_vcd_wants_an_ascii_id(work, capsys, lamp_id):
    got, err = run_vlp(work, SIMULATE + ["--vcd", f"{lamp_id}=missing.vcd"], capsys)
    assert got == 3 and "--vcd" in err and "0..255" in err, err


@pytest.mark.parametrize("cell", [t for t in NOT_ASCII if t != " 10"] + NOT_FINITE + ["-1e999"])
def test_track_times_csv_wants_ascii_finite_seconds(work, tmp_path, capsys, cell):
    times = tmp_path / "times.csv"          # outside the checked directory
    times.write_text(f"file,t_s\nimg.jpg,{cell}\n")
    with pytest.raises(SourceError, match="line 2"):
        read_times(times)
    got, err = run_vlp(work, TRACK + ["--times", str(times)], capsys)
    assert got == 3 and "line 2" in err and "t_s" in err, err


def test_track_times_csv_takes_ascii_decimals_with_csv_spaces(tmp_path):
    """The strict reader still takes what it should: spaces around a cell, exponents, signs."""
    times = tmp_path / "t.csv"
    times.write_text("file,t_s\na.jpg, 0.5\nb.jpg,1e-1\nc.jpg,+2.\n")
    assert read_times(times) == {"a.jpg": 0.5, "b.jpg": 0.1, "c.jpg": 2.0}


@pytest.mark.parametrize("at", ["1_0,0,0", "\uff11,0,0", "0,\u0661,0", "nan,0,0", "0,0,inf", "0,0,1e300", "1,2"])
def test_hil_sim_record_checks_at_before_anything_runs(tmp_path, at):
    vcd = tmp_path / "x.vcd"
    proc = subprocess.run([sys.executable, "-m", "hil_sim", "record", "--id", "17", "--seconds", "1",
                           "--vcd", str(vcd), "--db", str(tmp_path / "l.db"), f"--at={at}"],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 2 and "--at" in proc.stderr, proc.stderr
    assert list(tmp_path.iterdir()) == []


def test_hil_sim_record_failure_keeps_an_existing_vcd(tmp_path, firmware_build, hil_sim_build):
    """0.5 ms is a third of a frame: the recording cannot carry the ID and fails (exit 1);
    the VCD already there survives byte for byte and no temporary file is left.  The same
    command with a long enough recording then replaces it, keeping its permissions."""
    vcd = tmp_path / "lamp17.vcd"
    old = b"$comment an earlier recording $end\n" * 50
    vcd.write_bytes(old)
    vcd.chmod(0o640)
    argv = [sys.executable, "-m", "hil_sim", "record", "--id", "17", "--vcd", str(vcd),
            "--workdir", str(tmp_path / "work")]
    proc = subprocess.run(argv + ["--seconds", "0.0005"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 1 and "carries no frame of ID 17" in proc.stdout, proc.stdout + proc.stderr
    assert vcd.read_bytes() == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lamp17.vcd", "work"]
    proc = subprocess.run(argv + ["--seconds", "0.005"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert vcd.read_bytes() != old and b"$timescale" in vcd.read_bytes()
    assert vcd.stat().st_mode & 0o777 == 0o640
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lamp17.vcd", "work"]
