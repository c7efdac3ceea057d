"""Provisioning a ceiling: ``provision.py batch`` and ``set-id --next-free`` against the real
firmware in simulated lamps (``python -m hil_sim serve`` and hil_sim.lamp.SimLamp), and a
simulated lamp that keeps its EEPROM through SIGKILL."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path


from hil_sim.lamp import SimLamp
from receiver import lampdb
from test_provision import FakeLamp, run_tool
from tools import batch, provision

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
PLAN = "id,x,y,z,radius,label\n" + "".join(f"{20 + k},{0.6 * k:.1f},0,2.5,0.0875,bay {k + 1}\n" for k in range(5))


def free_ports(n: int) -> int:
    """The first of n consecutive TCP ports that are free on 127.0.0.1 now."""
    for base in range(20000 + os.getpid() % 20000, 65000, 97):
        socks = []
        try:
            for k in range(n):
                s = socket.socket()
                s.bind(("127.0.0.1", base + k))
                socks.append(s)
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise AssertionError("no free ports")


def start_serve(n: int, port: int, eeprom_dir: Path, *extra: str) -> subprocess.Popen:
    proc = subprocess.Popen([PY, "-m", "hil_sim", "serve", "--lamps", str(n), "--port", str(port),
                             "--eeprom-dir", str(eeprom_dir), *extra], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if "running; Ctrl-C stops them" in line:
            threading.Thread(target=lambda: [lines.append(l) for l in proc.stdout], daemon=True).start()
            proc.lines = lines
            return proc
    raise AssertionError("hil_sim serve did not start:\n" + "".join(lines))


def get_id(url: str) -> str:
    out = subprocess.run([PY, "tools/provision.py", "--port", url, "--timeout", "3", "get-id"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def batch_cmd(ports, plan: Path, db: Path, *extra: str) -> list[str]:
    argv = [PY, "tools/provision.py", "--timeout", "2"]
    for p in ports:
        argv += ["--port", f"socket://127.0.0.1:{p}"]
    return argv + ["batch", str(plan), "--db", str(db), "--wait", "60", *extra]


def test_serve_and_batch_provision_five_lamps_through_power_cuts_and_a_bench_restart(tmp_path):
    plan = tmp_path / "plan.csv"
    plan.write_text(PLAN)
    db = tmp_path / "lamps.db"
    eeproms = tmp_path / "eeprom"
    base = free_ports(5)
    ports = [base + k for k in range(5)]
    # Every lamp loses power at its 3rd EEPROM byte of the first write (mid-record) and
    # comes back: the batch must write it again.
    serve = start_serve(5, base, eeproms, "--erase", "--cut-after-eeprom-writes", "3")
    run = subprocess.Popen(batch_cmd(ports, plan, db), cwd=ROOT, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True)
    out = []
    try:
        for line in run.stdout:
            out.append(line)
            if sum(l.startswith("recorded lamp") for l in out) == 2:
                break
        # The bench dies (SIGKILL: its lamps go down with it) while the batch runs on.
        serve.send_signal(signal.SIGKILL)
        serve.wait(timeout=10)
        time.sleep(1.0)
        run.send_signal(signal.SIGINT)
        run.wait(timeout=60)
        out.append(run.stdout.read())      # not communicate(): it would skip what readline buffered
    finally:
        if run.poll() is None:
            run.kill()
    text = "".join(out)
    assert run.returncode == provision.EXIT_INTERRUPTED, text
    assert "lost the board during the write" in text          # the 3rd-byte power cuts
    assert "run the same command to go on" in text

    with lampdb.LampDB(db, create=False) as d:
        n_before = len(d)
    assert 2 <= n_before < 5
    serve = start_serve(5, base, eeproms)                      # power back, EEPROMs as left
    try:
        again = subprocess.run(batch_cmd(ports, plan, db), cwd=ROOT, capture_output=True, text=True,
                               timeout=300)
        assert again.returncode == 0, again.stdout + again.stderr
        assert f"{n_before} already recorded, {5 - n_before} to do" in again.stdout, again.stdout
        labels = [line.split()[2] for line in (text + again.stdout).splitlines() if line.startswith("label: LAMP")]
        assert sorted(labels) == [str(20 + k) for k in range(5)]       # each label printed once
        boards = [get_id(f"socket://127.0.0.1:{p}") for p in ports]
    finally:
        serve.send_signal(signal.SIGINT)
        serve.wait(timeout=30)
    with lampdb.LampDB(db, create=False) as d:
        rows = {lamp.id: lamp for lamp in d.all()}
    assert sorted(boards) == sorted(str(i) for i in rows) == [str(20 + k) for k in range(5)]
    for k in range(5):
        assert rows[20 + k].position_m.tolist() == [round(0.6 * k, 1), 0.0, 2.5]
        assert rows[20 + k].label == f"bay {k + 1}" and rows[20 + k].firmware_version == "1.0.0"


def eeprom_writes_of_first_set_id(tmp_path, lamp_id: int) -> int:
    """EEPROM byte writes of SETID lamp_id on an erased lamp (equal bytes are not written)."""
    lamp = SimLamp(tmp_path / "count", eeprom=tmp_path / "count.eeprom")
    with lamp:
        assert run_tool_quiet("--port", lamp.url, "set-id", str(lamp_id)) == 0
    return lamp.result.eeprom_writes


def run_tool_quiet(*argv) -> int:
    return subprocess.run([PY, "tools/provision.py", "--timeout", "2", *argv], cwd=ROOT,
                          capture_output=True, text=True, timeout=120).returncode


def test_one_port_boards_swapped_in_turn_reply_lost_after_commit_and_a_provisioned_board(tmp_path):
    """One USB port: boards are plugged in one after another on the same port.  Board A
    loses power right after the EEPROM commit (its reply is lost, its ID is the new one);
    board B already carries a recorded ID and is skipped; board C takes the last row."""
    all_writes = eeprom_writes_of_first_set_id(tmp_path, 30)
    plan = tmp_path / "plan.csv"
    plan.write_text("id,x,y,z,radius\n30,0,0,2.5,0.0875\n31,0.6,0,2.5,0.0875\n")
    db = tmp_path / "lamps.db"
    port = free_ports(1)
    url = f"socket://127.0.0.1:{port}"
    with lampdb.LampDB(db) as d:
        d.add(lampdb.Lamp(7, [5, 5, 2.5], 0.0875))
    b_eeprom = tmp_path / "b.eeprom"
    pre = SimLamp(tmp_path / "pre", eeprom=b_eeprom)
    with pre:
        assert run_tool_quiet("--port", pre.url, "set-id", "7") == 0

    run = subprocess.Popen([PY, "tools/provision.py", "--timeout", "2", "--port", url, "batch", str(plan),
                            "--db", str(db), "--wait", "60"], cwd=ROOT, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True)
    seen = []

    def wait_for(words, timeout=90):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            line = run.stdout.readline()
            if not line:
                break
            seen.append(line)
            if words in line:
                return
        raise AssertionError(f"no {words!r} in:\n" + "".join(seen))

    lamps = []

    def plug(name, eeprom, **options):
        lamp = SimLamp(tmp_path / name, eeprom=eeprom, port=port, **options)
        lamps.append(lamp)
        return lamp.start()

    try:
        wait_for("waiting for a board")                 # nothing on the port yet
        a = plug("a", tmp_path / "a.eeprom", cut_after_eeprom_writes=all_writes)
        assert a.wait(timeout=60).kind == "CUT"          # cut right after the commit byte
        a.cut_after_eeprom_writes = None
        a.start()                                         # power back on the same port
        wait_for("recorded lamp 30")
        wait_for("unplug the board")
        a.stop()
        b = plug("b", b_eeprom)
        wait_for("skipped: this board already has ID 7")
        b.stop()
        plug("c", tmp_path / "c.eeprom")
        run.wait(timeout=90)
        seen.append(run.stdout.read())
    finally:
        if run.poll() is None:
            run.kill()
        for lamp in lamps:
            if lamp.running:
                lamp.stop()
    text = "".join(seen)
    assert run.returncode == 0, text
    assert "already has ID 30 (a write whose reply was lost); verifying" in text
    assert "label: LAMP 31" in text
    with lampdb.LampDB(db, create=False) as d:
        assert sorted(lamp.id for lamp in d.all()) == [7, 30, 31]
    for name, want in (("a", 30), ("b", 7), ("c", 31)):
        lamp = SimLamp(tmp_path / name, eeprom=(b_eeprom if name == "b" else tmp_path / f"{name}.eeprom"))
        with lamp:
            assert get_id(lamp.url) == str(want)


def test_plan_conflicts_are_listed_before_any_board_is_touched(tmp_path, capsys):
    db = tmp_path / "lamps.db"
    with lampdb.LampDB(db) as d:
        d.add(lampdb.Lamp(10, [0, 0, 2.5], 0.0875))
        d.add(lampdb.Lamp(11, [9, 9, 2.5], 0.0875))
    plan = tmp_path / "plan.csv"
    plan.write_text("id,x,y,z,radius\n12,0.004,0,2.5,0.0875\n11,1,1,2.5,0.0875\n13,3,3,2.5,0.0875\n")
    with FakeLamp() as lamp:
        code, out, err = run_tool(capsys, "--port", lamp.url, "batch", str(plan), "--db", str(db))
        assert lamp.requests == []
    assert code == provision.EXIT_DB_CONFLICT
    assert "lamp 12 of the plan: lamp 10 is already at" in err
    assert "lamp 11 of the plan: lamp ID 11 is already in the database at (9.000" in err
    assert "13 of the plan" not in err

    plan.write_text("id,x,y,z,radius\n12,0,0,2.5,0.0875\n12,1,1,2.5,0.0875\n14,a,0,2.5,0.0875\n")
    code, out, err = run_tool(capsys, "--port", "socket://127.0.0.1:1", "batch", str(plan), "--db", str(db))
    assert code == provision.EXIT_USAGE
    assert "2 bad row(s) in the plan, no board was touched" in err
    assert "plan.csv:3: same ID as line 2" in err and "plan.csv:4: x 'a' is not a number" in err


def test_plan_state_counts_done_todo_and_conflicts(tmp_path):
    with lampdb.LampDB(tmp_path / "l.db") as d:
        d.add(lampdb.Lamp(1, [0, 0, 2.5], 0.1))
        d.add(lampdb.Lamp(2, [1, 0, 2.5], 0.1))
        plan = [lampdb.Lamp(1, [0.005, 0, 2.5], 0.1),      # recorded within 1 cm: done
                lampdb.Lamp(2, [2, 0, 2.5], 0.1),          # ID recorded elsewhere: conflict
                lampdb.Lamp(3, [3, 0, 2.5], 0.1)]
        done, todo, conflicts = batch.plan_state(plan, d)
    assert [l.id for l in done] == [1] and [l.id for l in todo] == [2, 3]
    assert [(l.id, [c.reason for c in found]) for l, found in conflicts] == [(2, ["id"])]


def test_set_id_next_free_takes_the_lowest_free_id(tmp_path, capsys):
    db = tmp_path / "lamps.db"
    with lampdb.LampDB(db) as d:
        for i in (0, 1, 3):
            d.add(lampdb.Lamp(i, [i, 0, 2.5], 0.0875))
    with FakeLamp() as lamp:
        code, out, err = run_tool(capsys, "--port", lamp.url, "--banner-timeout", "0", "set-id", "--next-free",
                                  "--at", "5,5,2.5", "--db", str(db))
        assert code == 0, err
        assert "SETID,2" in lamp.requests
    with lampdb.LampDB(db, create=False) as d:
        assert sorted(l.id for l in d.all()) == [0, 1, 2, 3]
    for argv, words in ((["set-id", "4", "--next-free", "--at", "1,1,1"], "not both"),
                        (["set-id", "--next-free"], "needs --at"),
                        (["set-id"], "give an ID or --next-free")):
        code, _, err = run_tool(capsys, "--port", "socket://127.0.0.1:1", *argv, "--db", str(db))
        assert code == provision.EXIT_USAGE and words in err


def test_one_port_only_except_for_batch(capsys):
    code, _, err = run_tool(capsys, "--port", "loop://", "--port", "loop://", "get-id")
    assert code == provision.EXIT_USAGE and "get-id takes one --port, got 2" in err


def test_simulated_eeprom_is_written_through_and_survives_sigkill(tmp_path):
    eeprom = tmp_path / "lamp.eeprom"
    lamp = SimLamp(tmp_path, eeprom=eeprom)
    lamp.start()
    assert run_tool_quiet("--port", lamp.url, "set-id", "42") == 0
    lamp._proc.kill()                          # no clean stop: the file is all there is
    lamp._proc.wait()
    lamp.wait(timeout=10)
    lamp.start()
    try:
        assert get_id(lamp.url) == "42"
    finally:
        lamp.stop()


def test_a_board_with_an_unknown_id_is_skipped_unless_force(tmp_path, capsys):
    plan = tmp_path / "plan.csv"
    plan.write_text("id,x,y,z,radius\n9,0,0,2.5,0.0875\n")
    db = tmp_path / "lamps.db"
    with FakeLamp(lamp_id=5) as lamp:
        code, out, err = run_tool(capsys, "--port", lamp.url, "batch", str(plan), "--db", str(db), "--wait", "1")
        assert code == provision.EXIT_NO_DEVICE, err
        assert "skipped: this board already has ID 5 (not in" in err and "was not replaced within 1 s" in err
        assert not any(r.startswith("SETID") for r in lamp.requests)
    with FakeLamp(lamp_id=5) as lamp:
        code, out, err = run_tool(capsys, "--port", lamp.url, "batch", str(plan), "--db", str(db), "--force")
        assert code == 0, err
        assert "SETID,9" in lamp.requests and "label: LAMP 9  (0.000, 0.000, 2.500) m" in out
    with lampdb.LampDB(db, create=False) as d:
        assert [l.id for l in d.all()] == [9]


def test_a_board_whose_banner_is_refused_is_set_aside_not_the_end_of_the_batch(tmp_path, capsys):
    plan = tmp_path / "plan.csv"
    plan.write_text("id,x,y,z,radius\n9,0,0,2.5,0.0875\n")
    db = tmp_path / "lamps.db"
    with FakeLamp(banner_body="READY,fw=1.0.0,proto=2,id=none") as lamp:      # another protocol
        code, out, err = run_tool(capsys, "--port", lamp.url, "batch", str(plan), "--db", str(db), "--wait", "1")
    # Set aside (waiting for the next board), not stopped with a device error.
    assert code == provision.EXIT_NO_DEVICE, err
    assert "skipped: the lamp speaks protocol 2" in err and "set this board aside" in err
    assert "was not replaced within 1 s" in err
    assert not any(r.startswith("SETID") for r in lamp.requests)
    assert not db.exists()
