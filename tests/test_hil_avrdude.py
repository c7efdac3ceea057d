"""Real avrdude flashes build/firmware/lamp.hex through the simulated Optiboot, and the
flashed lamp boots and says READY."""
from __future__ import annotations

import shutil
import subprocess

import pytest

from hil_sim.lamp import SimLamp, optiboot_path
from hil_sim.serial_link import LampLink, fields


def hex_bytes(path) -> dict[int, int]:
    """address -> byte of an Intel HEX file's data records (types 00, 02, 04)."""
    data, base = {}, 0
    for line in path.read_text().split():
        raw = bytes.fromhex(line[1:])
        n, addr, kind = raw[0], int.from_bytes(raw[1:3], "big"), raw[3]
        if kind == 0:
            for i in range(n):
                data[base + addr + i] = raw[4 + i]
        elif kind == 2:
            base = int.from_bytes(raw[4:6], "big") << 4
        elif kind == 4:
            base = int.from_bytes(raw[4:6], "big") << 16
    return data


def test_avrdude_flashes_the_firmware_through_optiboot(tmp_path, firmware_build, hil_sim_build):
    avrdude = shutil.which("avrdude")
    assert avrdude, "avrdude missing: bash scripts/setup.sh installs it"
    image = firmware_build / "lamp.hex"
    flash = tmp_path / "flash.bin"
    # a board with only the bootloader: the application flash is erased
    lamp = SimLamp(tmp_path, firmware=False, bootloader=True, flash=flash)
    with lamp:
        with pytest.raises(TimeoutError):
            with LampLink(lamp.url) as link:         # reset: Optiboot, then an empty app
                link.wait_for("READY", timeout=2.0)

        proc = subprocess.run(
            [avrdude, "-c", "arduino", "-p", "atmega328p", "-P", f"net:127.0.0.1:{lamp.port}",
             "-U", f"flash:w:{image}:i"],
            capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        assert "device signature = 0x1e950f" in proc.stderr
        assert "bytes of flash verified" in proc.stderr

        # opening the port resets the board; Optiboot waits ~1 s, then starts the app
        with LampLink(lamp.url) as link:
            banner = fields(link.wait_for("READY", timeout=6.0))
        assert banner["proto"] == "1" and banner["id"] == "none", banner
    assert lamp.result.kind == "STOP"
    assert any("mcusr=0x08" in e for e in lamp.events), "Optiboot never left via the watchdog"

    # the saved flash holds the image where avrdude put it, and Optiboot where it was
    saved = flash.read_bytes()
    assert len(saved) == 32768
    for addr, value in hex_bytes(image).items():
        assert saved[addr] == value, f"flash[0x{addr:04x}]"
    for addr, value in hex_bytes(optiboot_path()).items():
        assert saved[addr] == value, f"bootloader byte 0x{addr:04x} overwritten"

    # power off and on: the flashed application survives in the flash file
    with lamp:
        with LampLink(lamp.url) as link:
            assert fields(link.wait_for("READY", timeout=6.0))["proto"] == "1"
