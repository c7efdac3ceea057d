"""Robustness of tools/provision.py and tools/batch.py (issue 13): strict numbers on the command
line and in the lamp's replies, control characters in labels, no database file from a failed
run, clear messages for a bad banner, and the banner race of pyserial's socket:// open.

The lamp is test_provision.FakeLamp on a local TCP socket, reached through real pyserial.
"""
from __future__ import annotations

import select
import sys
import time
from pathlib import Path

import pytest

from receiver import lampdb
from test_provision import FAST, FakeLamp, run_tool
from tools import provision



def listing(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir())


# -- row 5: strict numbers on the command line ----------------------------------------------

@pytest.mark.parametrize("argv, words", [
    (["set-id", "1_7"], "lamp ID"),
    (["set-id", "+17"], "lamp ID"),
    (["set-id", "\uff11\uff17"], "lamp ID"),                  # full-width 17
    (["set-id", "\u0661\u0667"], "lamp ID"),                  # Arabic-Indic 17
    (["set-id", "1", "--at", "1_0,0,0"], "X,Y,Z"),
    (["set-id", "1", "--at", "\uff11,0,0"], "X,Y,Z"),
    (["set-id", "1", "--at", "1e300,0,0"], "10000"),
    (["set-id", "1", "--at", "0,0,10000.5"], "10000"),
    (["set-id", "1", "--at", "0,0,3", "--radius", "1_0"], "radius"),
    (["set-id", "1", "--at", "0,0,3", "--radius", "10.5"], "radius"),
    (["--baud", "\uff11\uff11\uff15\uff12\uff10\uff10", "info"], "> 0"),
    (["--baud", "115_200", "info"], "> 0"),
    (["--retries", "\u0663", "info"], ">= 0"),
    (["--retries", "1_0", "info"], ">= 0"),
    (["--timeout", "1_0", "info"], "positive"),
    (["--banner-timeout", "1_0", "info"], ">= 0"),
    (["--banner-timeout", "nan", "info"], ">= 0"),
])
def test_numbers_on_the_command_line_are_strict_ascii(capsys, argv, words):
    with FakeLamp() as lamp:
        code, _, err = run_tool(capsys, "--port", lamp.url, *argv)
        assert code == provision.EXIT_USAGE, err
        assert words in err and lamp.requests == []


@pytest.mark.parametrize("argv, want", [
    (["--at", "1,2,3"], [1.0, 2.0, 3.0]),
    (["--at", "-1.5,+2.,.5e1"], [-1.5, 2.0, 5.0]),
    (["--at=-10000,10000,0"], [-10000.0, 10000.0, 0.0]),
])
def test_numbers_that_are_numbers(capsys, tmp_path, argv, want):
    with FakeLamp() as lamp:
        code, _, err = run_tool(capsys, "--port", lamp.url, *FAST, "set-id", "017", *argv,
                                "--db", str(tmp_path / "l.db"))
        assert code == 0, err
    with lampdb.LampDB(tmp_path / "l.db", readonly=True) as d:
        assert d.get(17).position_m.tolist() == want


# -- row 6: replies are range-checked ----------------------------------------------------------

@pytest.mark.parametrize("reply", ["99999", "256", "-5", "4_2", "+42", " 42", "42 ", "", "0x2A"])
def test_get_id_refuses_a_reply_that_is_not_an_id(capsys, reply):
    with FakeLamp(lamp_id=42, id_reply=reply) as lamp:
        code, out, err = run_tool(capsys, "--port", lamp.url, *FAST, "get-id")
    assert code == provision.EXIT_DEVICE_ERROR and out == "", err
    assert f"ID,{reply}" in err and "0..255" in err


def test_a_read_back_that_is_not_an_id_records_nothing(capsys, tmp_path):
    db = tmp_path / "l.db"
    with FakeLamp(lamp_id=None, id_reply="4_2") as lamp:
        code, out, err = run_tool(capsys, "--port", lamp.url, *FAST, "set-id", "42", "--at", "0,0,3",
                                  "--db", str(db))
    assert code == provision.EXIT_DEVICE_ERROR, err
    assert "ID,4_2" in err and "recorded lamp" not in out
    assert listing(tmp_path) == []


@pytest.mark.parametrize("source, body, words", [
    ("READY", "READY,fw=1.0.0,proto=x1,id=none", "bad proto field: 'x1'"),
    ("READY", "READY,fw=1.0.0,proto=1,id=300", "bad id field: '300'"),
    ("READY", "READY,fw=1.0.0,proto=1,id=4_2", "bad id field: '4_2'"),
    ("READY", "READY,fw=1.0.0,proto=+1,id=none", "bad proto field: '+1'"),
    ("READY", "READY,fw=1.0.0,id=none", "has no proto field"),
    ("INFO", "INFO,fw=1.0.0,proto=1,id=-1", "bad id field: '-1'"),
    ("INFO", "INFO,fw=1.0.0,proto=1_0,id=none", "bad proto field: '1_0'"),
])
def test_a_bad_banner_or_info_says_which_field_and_what_it_held(capsys, source, body, words):
    kwargs = dict(banner_body=body) if source == "READY" else dict(banner=False, info_body=body)
    with FakeLamp(**kwargs) as lamp:
        code, _, err = run_tool(capsys, "--port", lamp.url, *FAST[:4], "--banner-timeout", "0.3", "get-id")
    assert code == provision.EXIT_DEVICE_ERROR, err
    assert f"the lamp's {source} line" in err and words in err
    assert "invalid literal" not in err and "lacks a valid" not in err


# -- rows 7 and 9: control characters in --label ------------------------------------------

@pytest.mark.parametrize("label", ["hall\x1b[2J", "two\nlines", "csi\x9bX", "tab\there",
                                   # issue 13, fourth pass: an undecodable byte ($'a\xffb') programmed
                                   # the lamp, then failed to record it (UnicodeEncodeError traceback);
                                   # U+2028 (a line break) and the bidi overrides and isolates (a line
                                   # printed other than stored) were recorded
                                   "a\udcffb", "line\u2028break", "x\u202eevil", "iso\u2066late"])
def test_a_label_with_control_characters_is_a_usage_error(capsys, tmp_path, label):
    with FakeLamp(lamp_id=None) as lamp:
        code, _, err = run_tool(capsys, "--port", lamp.url, *FAST, "set-id", "7", "--at", "0,0,3",
                                "--label", label, "--db", str(tmp_path / "l.db"))
        assert code == provision.EXIT_USAGE, err
        assert "control character" in err and "Traceback" not in err
        assert lamp.requests == [] and lamp.lamp_id is None
    assert listing(tmp_path) == []


# -- row 8: a failed run leaves no new database -----------------------------------------------

def test_set_id_that_cannot_open_the_port_creates_no_database(capsys, tmp_path):
    code, _, err = run_tool(capsys, "--port", "socket://127.0.0.1:1", "set-id", "5", "--at", "0,0,3",
                            "--db", str(tmp_path / "l.db"))
    assert code == provision.EXIT_NO_DEVICE, err
    assert listing(tmp_path) == []


@pytest.mark.parametrize("knobs, code", [
    (dict(error_for={"SETID": "RANGE"}), provision.EXIT_DEVICE_ERROR),
    (dict(getid_lies=True), provision.EXIT_VERIFY),
    (dict(banner=False, silent=True), provision.EXIT_NO_RESPONSE),
])
def test_set_id_refused_by_the_lamp_creates_no_database(capsys, tmp_path, knobs, code):
    # A silent lamp is given up on quickly; the others answer, and get FAST's patience.
    timing = ["--timeout", "0.3", "--retries", "0", "--banner-timeout", "0.3"] if knobs.get("silent") else FAST
    with FakeLamp(lamp_id=1, **knobs) as lamp:
        got, _, err = run_tool(capsys, "--port", lamp.url, *timing, "set-id", "7", "--at", "0,0,3",
                               "--db", str(tmp_path / "l.db"))
    assert got == code, err
    assert listing(tmp_path) == []


def test_set_id_creates_the_database_with_its_row_and_nothing_else(capsys, tmp_path):
    with FakeLamp(lamp_id=None) as lamp:
        code, _, err = run_tool(capsys, "--port", lamp.url, *FAST, "set-id", "7", "--at", "0,0,3",
                                "--db", str(tmp_path / "l.db"))
    assert code == 0, err
    assert listing(tmp_path) == ["l.db"]                    # no temporary file left
    with lampdb.LampDB(tmp_path / "l.db", readonly=True) as d:
        assert [l.id for l in d.all()] == [7]


def test_set_id_without_position_does_not_write_an_empty_file(capsys, tmp_path):
    empty = tmp_path / "l.db"
    empty.touch()
    with FakeLamp(lamp_id=None) as lamp:
        code, _, err = run_tool(capsys, "--port", lamp.url, *FAST, "set-id", "7", "--db", str(empty))
        assert code == provision.EXIT_DB_ERROR and "empty" in err, err
        assert lamp.requests == []
    assert empty.stat().st_size == 0 and listing(tmp_path) == ["l.db"]


def test_batch_without_a_board_creates_no_database(capsys, tmp_path):
    plan = tmp_path / "plan.csv"
    plan.write_text("id,x,y,z,radius\n20,0,0,2.5,0.0875\n")
    code, _, err = run_tool(capsys, "--port", "socket://127.0.0.1:1", "batch", str(plan),
                            "--db", str(tmp_path / "l.db"), "--wait", "0.2")
    assert code == provision.EXIT_NO_DEVICE, err
    assert listing(tmp_path) == ["plan.csv"]


# -- row 12: the banner race of pyserial's socket:// open ------------------------------------

def _late_flush(frame, event, arg):
    """A profile hook that, when pyserial's open() flushes the input, first waits until
    the lamp's banner is in the socket: the moment of a client descheduled right after
    connect(), which a loaded machine produces now and then, made certain."""
    if event == "call" and frame.f_code.co_name == "reset_input_buffer" \
            and frame.f_back is not None and frame.f_back.f_code.co_name == "open":
        sock = frame.f_locals["self"]._socket
        select.select([sock], [], [], 2.0)
        time.sleep(0.1)                                   # the whole banner, not its first bytes


def test_a_banner_sent_right_at_connect_is_not_lost(capsys):
    with FakeLamp(lamp_id=42, banner_delay_s=0) as lamp:
        sys.setprofile(_late_flush)
        try:
            code, out, err = run_tool(capsys, "--port", lamp.url, *FAST, "info")
        finally:
            sys.setprofile(None)
    assert code == 0, err
    assert "banner: firmware 1.0.0, protocol 1, ID 42" in out
    assert "no READY banner" not in err and lamp.commands() == ["INFO"]
