"""`pio run` on firmware/platformio.ini, offline (firmware/pio_offline/): the users' build.

What this proves: PlatformIO's configuration and build logic (platformio.ini, pio_board.py,
board.mk as the one source of MCU and clock) with Debian's avr-gcc 5.4 and Arduino core
1.8.7; what it builds runs in the simulator and blinks like the Makefile's image.  Every run
is under ``unshare -n``: with no network at all, a registry lookup would fail the build.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from hil_sim import edges
from hil_sim.lamp import SimLamp, firmware_path
from hil_sim.serial_link import LampLink
from receiver.signal import protocol

ROOT = Path(__file__).resolve().parents[1]
PIO = ROOT / "firmware" / "pio_offline" / "pio.sh"
FIRMWARE_FILES = ("src", "platformio.ini", "board.mk", "pio_board.py")


def board_mk(path: Path) -> dict[str, str]:
    return dict(re.findall(r"^([A-Z_]+)\s*=\s*(.*?)\s*$", path.read_text(), re.M))


def pio_run(project: Path, env: str) -> str:
    """`pio run -v -e ENV` on a project folder with no network; its output."""
    cmd = ["unshare", "-n", str(PIO), "run", "-v", "-d", str(project), "-e", env]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600,
                         env={**os.environ, "PLATFORMIO_WORKSPACE_DIR": str(project / ".pio")})
    text = out.stdout + out.stderr
    assert out.returncode == 0, text[-4000:]
    assert "Installing" not in text and "HTTPClientError" not in text
    return text


def compile_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if re.match(r"avr-g(cc|\+\+) .* -c ", line)]


def copy_firmware(dst: Path) -> Path:
    for name in FIRMWARE_FILES:
        src = ROOT / "firmware" / name
        (shutil.copytree if src.is_dir() else shutil.copy)(src, dst / name)
    return dst


@pytest.fixture(scope="module")
def builds(tmp_path_factory):
    """{env: (project dir, pio -v output)} for both boards of the unchanged platformio.ini."""
    project = copy_firmware(tmp_path_factory.mktemp("pio"))
    return {env: (project, pio_run(project, env)) for env in ("nano", "uno")}


@pytest.mark.parametrize("env", ["nano", "uno"])
def test_pio_compiles_with_the_mcu_and_clock_board_mk_says(builds, env):
    values = board_mk(ROOT / "firmware" / "board.mk")
    project, text = builds[env]
    lines = compile_lines(text)
    assert len(lines) > 20                                  # the firmware and the Arduino core
    for line in lines:
        assert f"-mmcu={values['MCU']}" in line.split() and f"-DF_CPU={values['F_CPU']}" in line.split()
    assert (project / ".pio" / "build" / env / "firmware.hex").stat().st_size > 0


def test_board_mk_decides_the_mcu_not_the_board_manifest(tmp_path):
    project = copy_firmware(tmp_path)
    mk = project / "board.mk"
    mk.write_text(re.sub(r"^MCU = .*$", "MCU = atmega168", mk.read_text(), flags=re.M))
    lines = compile_lines(pio_run(project, "nano"))
    assert lines and all("-mmcu=atmega168" in line.split() for line in lines)


def section_sizes(elf: Path) -> tuple[int, int, int]:
    out = subprocess.run(["avr-size", str(elf)], capture_output=True, text=True, check=True).stdout
    text, data, bss = out.splitlines()[1].split()[:3]
    return int(text), int(data), int(bss)


def test_pio_and_make_images_have_the_same_sections(builds):
    # Neither build uses LTO (platformio.ini and firmware/Makefile agree): same code, same
    # sizes; only the link order differs.
    project, _ = builds["nano"]
    assert section_sizes(project / ".pio" / "build" / "nano" / "firmware.elf") == \
        section_sizes(firmware_path("elf"))


def first_frame_chips(tmp_path: Path, image: Path, lamp_id: int) -> np.ndarray:
    """Provision ``lamp_id`` into a blank simulated lamp running ``image``, power-cycle it,
    and return the chips of the first whole frame its LED sends."""
    lamp = SimLamp(tmp_path, firmware=image)
    with lamp:
        with LampLink(lamp.url) as link:
            link.wait_for("READY")
            link.set_id(lamp_id)
    lamp.power_cycle(port=None, seconds=0.03)
    result = lamp.wait(timeout=120)
    assert result.kind == "DONE"
    cycles, levels = lamp.read_edges()
    start = edges.find_sync(cycles, levels, lamp_id)
    return edges.chips_between(cycles, levels, start, start + protocol.FRAME_CHIPS * protocol.CHIP_CYCLES)


def test_the_pio_image_runs_in_the_simulator_and_blinks_like_the_make_image(builds, tmp_path):
    project, _ = builds["nano"]
    pio_chips = first_frame_chips(tmp_path / "pio", project / ".pio" / "build" / "nano" / "firmware.hex", 77)
    make_chips = first_frame_chips(tmp_path / "make", firmware_path("hex"), 77)
    assert protocol.parse_frame(pio_chips) == 77
    assert np.array_equal(pio_chips, make_chips)
