"""The simulated lamp's LED equals the Python encoder's waveform, edge for edge and to the
cycle, while serial requests keep arriving; and the light keeps going to the end."""
from __future__ import annotations

import numpy as np
import pytest

from hil_sim import edges
from hil_sim.lamp import SimLamp, provision_eeprom
from hil_sim.serial_link import LampLink, fields
from receiver.signal import protocol

CHIP = protocol.CHIP_CYCLES
LONGEST_RUN = 4 * CHIP      # docs/protocol.md: the longest constant run is 4 chips


def assert_exact_and_continuous(cycles: np.ndarray, end: int) -> None:
    assert len(cycles) > 100, "the LED hardly toggled"
    off = edges.off_grid_intervals(cycles)
    assert off.size == 0, f"edge intervals not a multiple of {CHIP} cycles: {off[:10]}"
    gaps = np.diff(cycles)
    assert gaps.max() <= LONGEST_RUN, f"the LED stalled for {gaps.max()} cycles"
    assert end - cycles[-1] <= LONGEST_RUN, (
        f"no edge in the last {end - cycles[-1]} cycles: the light stopped")


def assert_matches_encoder(cycles, levels, lamp_id, start, end) -> None:
    stop = start + (end - start) // CHIP * CHIP
    got = edges.window(cycles, levels, start, stop)
    want = edges.reference_edges(lamp_id, start, stop)
    assert len(got[0]) == len(want[0]), (len(got[0]), len(want[0]))
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])


@pytest.mark.parametrize("lamp_id", [0, 165, 255])
def test_waveform_equals_encoder_while_serial_traffic_arrives(tmp_path, lamp_id, firmware_build,
                                                              hil_sim_build):
    eeprom = provision_eeprom(tmp_path / "provision", lamp_id)
    # no reset on connect: one continuous waveform from power-on, the banner already sent
    lamp = SimLamp(tmp_path / "run", eeprom=eeprom, reset_on_connect=False)
    sent = 0
    with lamp:
        with LampLink(lamp.url) as link:
            for i in range(30):
                request = "INFO" if i % 2 else "GETID"
                reply = link.request(request)
                sent += len(b"$*XXXX\n") + len(request)
                if request == "GETID":
                    assert reply == f"ID,{lamp_id}"
                else:
                    assert fields(reply)["id"] == str(lamp_id)
    result = lamp.result
    assert result.kind == "STOP"
    assert result.fields["uart_in"] == sent, "the harness lost or invented serial bytes"
    assert not [e for e in lamp.events if e.startswith("RESET")], lamp.events

    cycles, levels = lamp.read_edges()
    assert_exact_and_continuous(cycles, result.cycle)
    start = edges.find_sync(cycles, levels, lamp_id, result.cycle)
    # the light carries the frame from power-on within a few chips, and from there on
    # the encoder's waveform exactly: traffic neither shifted nor changed a single edge
    assert start - cycles[0] <= protocol.FRAME_CHIPS * CHIP
    assert result.cycle - start > 40 * protocol.FRAME_CHIPS * CHIP, "too short a recording"
    assert_matches_encoder(cycles, levels, lamp_id, start, result.cycle)


def test_unprovisioned_lamp_sends_the_idle_square_wave(tmp_path, firmware_build, hil_sim_build):
    lamp = SimLamp(tmp_path, seconds=0.05, port=None)   # erased EEPROM, no client: free run
    with lamp:
        result = lamp.wait(timeout=60)
    assert result.kind == "DONE" and result.cycle >= 0.05 * protocol.F_CPU_HZ
    assert "id=none" in lamp.uart_text()
    cycles, levels = lamp.read_edges()
    assert_exact_and_continuous(cycles, result.cycle)
    # 1 0 1 0 ... from the first edge on: every chip boundary is an edge
    assert set(np.diff(cycles)) == {CHIP}
    start = int(cycles[0])
    assert_matches_encoder(cycles, levels, None, start, result.cycle)


def test_vcd_time_stamps_are_the_edge_cycles_in_ns(tmp_path, firmware_build, hil_sim_build):
    eeprom = provision_eeprom(tmp_path / "provision", 42)
    lamp = SimLamp(tmp_path / "run", eeprom=eeprom, vcd=tmp_path / "led.vcd", seconds=0.02,
                   port=None)
    with lamp:
        result = lamp.wait(timeout=60)
    assert result.kind == "DONE"
    text = (tmp_path / "led.vcd").read_text()
    assert "$timescale 1ns $end" in text and "$var wire 1 ! led $end" in text
    body = text.split("$enddefinitions $end", 1)[1].split()
    stamps, values, now = [], [], None
    for tok in body:
        if tok.startswith("#"):
            now = int(tok[1:])
        elif tok in ("0!", "1!"):
            stamps.append(now)
            values.append(int(tok[0]))
    cycles, levels = lamp.read_edges()
    # the first value is the $dumpvars initial 0 at #0, then one entry per edge
    assert stamps[0] == 0 and values[0] == 0
    assert stamps[1:] == [c * 1000 // 16 for c in cycles.tolist()]
    assert values[1:] == levels.tolist()
    assert body[-1] == f"#{result.cycle * 1000 // 16}"
