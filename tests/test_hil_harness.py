"""lamp_sim itself: EEPROM persistence across power cycles, stop/cut instants, status
lines, exit codes, clear errors."""
from __future__ import annotations

import binascii
import subprocess

import pytest

from hil_sim.lamp import (EXIT_CRASH, EXIT_CUT, EXIT_USAGE, LampError, SimLamp,
                          harness_path)
from hil_sim.serial_link import LampLink, fields

F_CPU = 16_000_000
MAX_INSTRUCTION_CYCLES = 5     # a stop/cut lands on the first instruction boundary after it


def id_records(eeprom: bytes) -> dict[int, tuple[int, int]]:
    """Valid slots per docs/protocol.md §3: slot address -> (sequence, ID)."""
    out = {}
    for slot in (0, 16):
        rec = eeprom[slot:slot + 8]
        crc = int.from_bytes(rec[6:8], "little")
        lamp_id = int.from_bytes(rec[4:6], "little")
        if rec[:3] == b"VL\x01" and crc == binascii.crc_hqx(rec[:6], 0) and lamp_id <= 255:
            out[slot] = (rec[3], lamp_id)
    return out


def test_eeprom_file_persists_across_power_cycles(tmp_path, firmware_build, hil_sim_build):
    lamp = SimLamp(tmp_path)
    assert not lamp.eeprom.exists()
    with lamp:
        with LampLink(lamp.url) as link:
            assert fields(link.wait_for("READY"))["id"] == "none"
    assert lamp.eeprom_bytes() == b"\xff" * 1024, "a fresh lamp's EEPROM is erased"

    with lamp:
        with LampLink(lamp.url) as link:
            link.wait_for("READY")
            link.set_id(99)
    assert lamp.result.eeprom_writes >= 1
    saved = lamp.eeprom_bytes()
    assert [lamp_id for _, lamp_id in id_records(saved).values()] == [99], saved[:32].hex()

    with lamp:
        with LampLink(lamp.url) as link:
            # the new TCP connection reset the MCU: a fresh banner with the stored ID
            assert fields(link.wait_for("READY"))["id"] == "99"
            assert link.get_id() == 99
        assert any(e.startswith("RESET") and "mcusr=0x02" in e for e in lamp.events), lamp.events
        result = lamp.cut_power()
    assert result.kind == "CUT" and result.reason == "signal" and result.returncode == EXIT_CUT
    assert lamp.eeprom_bytes() == saved


def test_stop_and_cut_land_on_the_requested_cycle(tmp_path, firmware_build, hil_sim_build):
    lamp = SimLamp(tmp_path, seconds=0.01, port=None)
    with lamp:
        done = lamp.wait(timeout=60)
    assert done.kind == "DONE" and done.returncode == 0
    assert 0.01 * F_CPU <= done.cycle < 0.01 * F_CPU + MAX_INSTRUCTION_CYCLES

    lamp.seconds, lamp.cut_at_cycle = None, 123_457
    with lamp:
        cut = lamp.wait(timeout=60)
    assert cut.kind == "CUT" and cut.reason == "cycle" and cut.returncode == EXIT_CUT
    assert 123_457 <= cut.cycle < 123_457 + MAX_INSTRUCTION_CYCLES
    assert lamp.eeprom_bytes() == b"\xff" * 1024


def test_realtime_paces_simulated_time_to_the_wall_clock(tmp_path, firmware_build, hil_sim_build):
    lamp = SimLamp(tmp_path, seconds=0.3, port=None, realtime=True)
    with lamp:
        result = lamp.wait(timeout=60)
    assert result.kind == "DONE"
    # never ahead of the wall clock (unpaced it runs several times faster than real time)
    assert result.fields["wall_s"] >= 0.29, result.line


def test_two_lamps_run_at_once_on_their_own_ports(tmp_path, firmware_build, hil_sim_build):
    with SimLamp(tmp_path / "a") as a, SimLamp(tmp_path / "b") as b:
        assert a.port != b.port
        with LampLink(a.url) as la, LampLink(b.url) as lb:
            la.wait_for("READY")
            lb.wait_for("READY")
            la.set_id(1)
            lb.set_id(2)
            assert (la.get_id(), lb.get_id()) == (1, 2)


def intel_hex(data: bytes) -> str:
    rec = bytes([len(data), 0, 0, 0]) + data
    return f":{rec.hex().upper()}{(-sum(rec)) & 0xFF:02X}\n:00000001FF\n"


def test_a_crashing_image_is_reported_not_hung(tmp_path, hil_sim_build):
    image = tmp_path / "crash.hex"
    image.write_text(intel_hex(bytes([0x0D, 0x94, 0x00, 0x00])))  # jmp 0x10000 words: off flash
    proc = subprocess.run([str(harness_path()), "--firmware", str(image), "--seconds", "1"],
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode == EXIT_CRASH
    assert proc.stdout.splitlines()[0].startswith("CRASH cycle=")
    assert "reason=crash" in proc.stdout.splitlines()[-1]


@pytest.mark.parametrize("args, message", [
    (["--seconds", "-1"], "--seconds wants a positive number"),
    (["--port", "70000"], "--port wants 0..65535"),
    (["--cut-after-eeprom-writes", "0"], "wants K >= 1"),
    (["--bogus"], "unrecognized option"),
])
def test_bad_options_exit_2_with_a_clear_message(tmp_path, args, message, hil_sim_build):
    image = tmp_path / "halt.hex"
    image.write_text(intel_hex(bytes([0xFF, 0xCF])))     # rjmp .-2
    proc = subprocess.run([str(harness_path()), "--firmware", str(image), *args],
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode == EXIT_USAGE
    assert message in proc.stderr


def test_bad_files_are_refused_clearly(tmp_path, firmware_build, hil_sim_build):
    short = tmp_path / "short.bin"
    short.write_bytes(b"\xff" * 100)
    lamp = SimLamp(tmp_path, eeprom=short)
    with pytest.raises(LampError, match="must hold exactly 1024 bytes"):
        lamp.start()
    assert lamp.result.returncode == 1

    debian_optiboot = "/usr/share/arduino/hardware/arduino/avr/bootloaders/optiboot/optiboot_atmega328.hex"
    proc = subprocess.run([str(harness_path()), "--bootloader", debian_optiboot, "--seconds", "0.1"],
                          capture_output=True, text=True, timeout=30)
    # Debian's rebuild of Optiboot is 532 bytes: it runs past the end of the 32 KiB flash
    assert proc.returncode == 1 and "outside the 32768-byte flash" in proc.stderr


HUNG_FIRMWARE = r"""
#include <avr/io.h>
#include <avr/wdt.h>
int main(void) {
    DDRB |= _BV(PB1);          /* LED on */
    PORTB |= _BV(PB1);
    wdt_enable(WDTO_15MS);
    for (;;) { }               /* hung: never resets the watchdog */
}
"""


def test_watchdog_reset_of_a_hung_firmware_is_reported_and_traced(tmp_path, hil_sim_build):
    src = tmp_path / "hang.c"
    src.write_text(HUNG_FIRMWARE)
    elf = tmp_path / "hang.elf"
    subprocess.run(["avr-gcc", "-mmcu=atmega328p", "-Os", "-o", str(elf), str(src)], check=True)
    lamp = SimLamp(tmp_path, firmware=elf, seconds=0.1, port=None)
    with lamp:
        assert lamp.wait(timeout=60).kind == "DONE"
    resets = [e for e in lamp.events if e.startswith("RESET")]
    # a 16 ms watchdog (simavr's 15 ms setting is 2K cycles of the 128 kHz oscillator)
    assert len(resets) == 6 and all("mcusr=0x08" in e for e in resets), lamp.events
    reset_cycles = [int(e.split()[1].split("=")[1]) for e in resets]
    assert all(15 * F_CPU // 1000 <= b - a <= 17 * F_CPU // 1000
               for a, b in zip(reset_cycles, reset_cycles[1:])), reset_cycles
    # the LED goes dark at every reset (pins become inputs) and lights again after it
    cycles, levels = lamp.read_edges()
    assert levels.tolist() == [1] + [0, 1] * len(resets)
    assert cycles[1::2].tolist() == reset_cycles
    assert all(0 < on - off < 100 for off, on in zip(cycles[1::2], cycles[2::2]))
