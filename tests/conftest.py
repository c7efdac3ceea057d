"""Shared fixtures: build what the tests need through the project's own Makefiles."""
from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BUILD = ROOT / "build"


def _make(subdir: str) -> Path:
    out = BUILD / subdir
    subprocess.run(["make", "--no-print-directory", "-C", str(ROOT / subdir), f"BUILD={out}"],
                   check=True)
    return out


@pytest.fixture(scope="session")
def firmware_build() -> Path:
    """Directory with lamp.elf, lamp.hex and the host build of the firmware logic."""
    return _make("firmware")


@pytest.fixture(scope="session")
def hil_sim_build() -> Path:
    """Directory with the libsimavr harness binary."""
    return _make("hil_sim")
