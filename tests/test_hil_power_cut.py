"""Power cut after every EEPROM byte write of an ID update made with the real serial SETID:
after the next power-on the lamp has the old ID or the new one, in its banner and in its
light, never none and never garbage."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from hil_sim import edges
from hil_sim.lamp import SimLamp, provision_eeprom
from hil_sim.serial_link import LampLink, fields, frame, parse
from receiver.signal import protocol


def update(workdir, eeprom, new_id, cut_after=None):
    """Send SETID new_id to a lamp booted from `eeprom`; returns its LampExit."""
    lamp = SimLamp(workdir, eeprom=eeprom, reset_on_connect=False,
                   cut_after_eeprom_writes=cut_after)
    with lamp:
        with LampLink(lamp.url) as link:
            link.write(frame(f"SETID,{new_id}"))
            if cut_after is None:
                assert link.wait_for("OK") == f"OK,SETID,{new_id}"
                return lamp.stop()
        return lamp.wait(timeout=30)


def waveform_id(cycles, levels, end):
    """The ID every whole frame of the light carries; None for the idle square wave.
    Fails on anything else (mixed IDs, no valid frame)."""
    assert edges.off_grid_intervals(cycles).size == 0
    chips = edges.chips_between(cycles, levels, int(cycles[0]), end)
    if np.array_equal(chips, np.resize(protocol.IDLE_CHIPS, len(chips))):
        return None
    n = protocol.FRAME_CHIPS
    offset = next((i for i in range(len(chips) - n + 1)
                   if protocol.parse_frame(chips[i:i + n]) is not None), None)
    assert offset is not None, "the light carries no valid frame"
    frames = [chips[i:i + n] for i in range(offset, len(chips) - n + 1, n)]
    ids = {protocol.parse_frame(f) for f in frames}
    assert len(ids) == 1, f"frames with different IDs or garbage: {ids}"
    return ids.pop()


def boot(workdir, eeprom):
    """Power on with `eeprom`: (ID in the READY banner, ID in the light)."""
    lamp = SimLamp(workdir, eeprom=eeprom, seconds=0.03, port=None)
    with lamp:
        result = lamp.wait(timeout=60)
    assert result.kind == "DONE"
    banners = [parse(line.encode()) for line in lamp.uart_text().splitlines()
               if line.startswith("$READY")]
    assert len(banners) == 1, lamp.uart_text()
    banner_id = fields(banners[0])["id"]
    cycles, levels = lamp.read_edges()
    return (None if banner_id == "none" else int(banner_id)), waveform_id(cycles, levels, result.cycle)


@pytest.mark.parametrize("second_update", [False, True], ids=["slot A to B", "slot B to A"])
def test_power_cut_at_every_eeprom_write_leaves_old_or_new_id(tmp_path, second_update,
                                                              firmware_build, hil_sim_build):
    old, new = 17, 42
    base = provision_eeprom(tmp_path / "provision", old)
    if second_update:
        # the old record now sits in the other slot, with a higher sequence number
        old, new = 99, 7
        assert update(tmp_path / "pre", base, old).kind == "STOP"
    assert boot(tmp_path / "check", base) == (old, old)

    reference = tmp_path / "reference.bin"
    shutil.copy(base, reference)
    full = update(tmp_path / "reference", reference, new)
    writes = full.eeprom_writes
    # docs/protocol.md §3: clear the magic, write bytes 1..7, write the magic
    assert 2 <= writes <= 9, writes
    assert boot(tmp_path / "reference_boot", reference) == (new, new)

    for k in range(1, writes + 1):
        eeprom = tmp_path / f"cut{k}.bin"
        shutil.copy(base, eeprom)
        result = update(tmp_path / f"cut{k}", eeprom, new, cut_after=k)
        assert result.kind == "CUT" and result.reason == "eeprom", result
        assert result.eeprom_writes == k
        # the magic byte is written last: only the last write commits the new record
        expected = new if k == writes else old
        assert boot(tmp_path / f"boot{k}", eeprom) == (expected, expected), f"cut after write {k}"
