"""`python -m hil_sim record`: two blank lamps at once, provisioned through
tools/provision.py into a database, power-cycled, recorded to VCD."""
from __future__ import annotations

import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np

from receiver.signal import protocol
from receiver.cli import main as vlp_main
from receiver.signal.vcd import read_vcd

ROOT = Path(__file__).resolve().parents[1]


def chips_of(trace, seconds: float) -> np.ndarray:
    """Chip values sampled mid-chip from the trace's first edge on."""
    t0 = trace.times_s[1]      # times_s[0] is the $dumpvars initial value at t = 0
    mids = t0 + protocol.CHIP_S * (np.arange(int((seconds - t0) / protocol.CHIP_S) - 1) + 0.5)
    idx = np.searchsorted(trace.times_s, mids, side="right") - 1
    return trace.levels[idx]


def test_record_two_lamps_at_once(tmp_path, firmware_build, hil_sim_build):
    seconds = 0.1
    proc = subprocess.run(
        [sys.executable, "-m", "hil_sim", "record", "--id", "5", "--id", "250",
         "--seconds", str(seconds), "--vcd", str(tmp_path / "lamp{id}.vcd"),
         "--db", str(tmp_path / "lamps.db"), "--at", "1,2,3", "--at", "4,5,3"],
        capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "2 of 2 lamps recorded" in proc.stdout

    for lamp_id in (5, 250):
        trace = read_vcd(tmp_path / f"lamp{lamp_id}.vcd")
        assert abs(trace.end_s - seconds) < 1e-6
        # edges on the 50 us chip grid, to the nanosecond
        steps_ns = np.rint(np.diff(trace.times_s[1:]) * 1e9).astype(np.int64)
        assert np.all(steps_ns % 50_000 == 0), steps_ns[steps_ns % 50_000 != 0][:5]
        chips = chips_of(trace, seconds)
        found = {protocol.parse_frame(chips[i:i + 30]) for i in range(len(chips) - 30)}
        assert found - {None} == {lamp_id}

    with sqlite3.connect(tmp_path / "lamps.db") as db:
        rows = db.execute("SELECT id, x, y, z FROM lamps ORDER BY id").fetchall()
    assert rows == [(5, 1.0, 2.0, 3.0), (250, 4.0, 5.0, 3.0)]

    # The camera sees each recording as its ID at every phone row time: a lamp 2 m away
    # (260 rows), 83 us exposure, random phases, the row time known only to 20 %.
    for lamp_id in (5, 250):
        for row_time_us in (8, 11, 18, 22):
            rc = vlp_main(["decode-waveform", str(tmp_path / f"lamp{lamp_id}.vcd"),
                           "--row-time-us", str(row_time_us), "--exposure-us", "83",
                           "--rows", "260", "--trials", "10", "--prior-error", "0.2",
                           "--start-us", "1000", "--seed", str(row_time_us),
                           "--expect", str(lamp_id), "--min-rate", "1.0"])
            assert rc == 0, (lamp_id, row_time_us)


def test_record_refuses_bad_arguments(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "hil_sim", "record", "--id", "5", "--id", "6", "--seconds", "1",
         "--vcd", str(tmp_path / "one.vcd")],
        capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 2 and "must contain {id}" in proc.stderr
    proc = subprocess.run(
        [sys.executable, "-m", "hil_sim", "record", "--id", "256", "--seconds", "1",
         "--vcd", str(tmp_path / "x.vcd")],
        capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 2 and "lamp ID must be 0..255" in proc.stderr
