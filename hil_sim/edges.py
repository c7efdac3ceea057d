"""LED edge logs from lamp_sim, and their comparison with the protocol's chip stream.

An edge log holds lines ``<cycle> <level> <simavr_cycle>`` (comments start with ``#``):
the LED drive takes ``level`` from ``cycle`` on (16 MHz cycles since power-on), and is 0
before the first edge.  ``simavr_cycle`` is when simavr changed the pin (up to a few
cycles late, see hil_sim/src/led_trace.c); ``cycle`` is the hardware instant.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from receiver.signal import protocol


def read_edges(path) -> tuple[np.ndarray, np.ndarray]:
    """(cycles int64, levels uint8) of an edge log, in order."""
    rows = [line.split() for line in Path(path).read_text().splitlines()
            if line.strip() and not line.startswith("#")]
    if not rows:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.uint8)
    try:
        cycles = np.array([int(r[0]) for r in rows], dtype=np.int64)
        levels = np.array([int(r[1]) for r in rows], dtype=np.uint8)
    except (ValueError, IndexError) as exc:
        raise ValueError(f"{path}: not a lamp_sim edge log ({exc})") from None
    return cycles, levels


def edge_end_cycle(path) -> int | None:
    """The run's last cycle from the ``# end <cycle>`` trailer, or None if still running."""
    for line in reversed(Path(path).read_text().splitlines()):
        if line.startswith("# end "):
            return int(line.split()[2])
    return None


def chips_between(cycles: np.ndarray, levels: np.ndarray, start: int, stop: int,
                  chip_cycles: int = protocol.CHIP_CYCLES) -> np.ndarray:
    """Chip values of the waveform sampled in the middle of each chip from ``start`` on.

    ``start`` must be a chip boundary (an edge); chips up to ``stop`` are returned.
    """
    n = (stop - start) // chip_cycles
    mids = start + chip_cycles // 2 + chip_cycles * np.arange(n, dtype=np.int64)
    idx = np.searchsorted(cycles, mids, side="right") - 1
    return np.where(idx >= 0, levels[np.maximum(idx, 0)], 0).astype(np.uint8)


def off_grid_intervals(cycles: np.ndarray, chip_cycles: int = protocol.CHIP_CYCLES) -> np.ndarray:
    """Intervals between consecutive edges that are not a whole number of chips (cycles)."""
    d = np.diff(cycles)
    return d[d % chip_cycles != 0]


def find_sync(cycles: np.ndarray, levels: np.ndarray, lamp_id: int, stop: int | None = None,
              chip_cycles: int = protocol.CHIP_CYCLES) -> int:
    """Cycle where the first whole frame of ``lamp_id`` starts.

    The chip grid is anchored at the first edge (so the edges must lie on it, see
    ``off_grid_intervals``); the frame may start with or without an edge.  Raises
    ValueError if no whole frame of ``lamp_id`` is in the waveform up to ``stop``.
    """
    if len(cycles) == 0:
        raise ValueError("the waveform has no edges")
    first = int(cycles[0])
    stop = int(cycles[-1]) + chip_cycles if stop is None else stop
    chips = chips_between(cycles, levels, first, stop, chip_cycles)
    frame = protocol.frame_chips(lamp_id)
    n = len(frame)
    for i in range(len(chips) - n + 1):
        if np.array_equal(chips[i:i + n], frame):
            return first + i * chip_cycles
    raise ValueError(f"no whole frame of ID {lamp_id} in the waveform")


def window(cycles: np.ndarray, levels: np.ndarray, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
    """The waveform on [start, stop) in ``waveform_edges`` form: the first entry is
    (start, level at start), then every edge strictly inside."""
    idx = np.searchsorted(cycles, start, side="right") - 1
    level0 = levels[idx] if idx >= 0 else 0
    inside = (cycles > start) & (cycles < stop)
    return (np.concatenate(([start], cycles[inside])).astype(np.int64),
            np.concatenate(([level0], levels[inside])).astype(np.uint8))


def reference_edges(lamp_id: int | None, start: int, stop: int,
                    chip_cycles: int = protocol.CHIP_CYCLES) -> tuple[np.ndarray, np.ndarray]:
    """The Python encoder's waveform (receiver.signal.protocol.waveform_edges) placed at ``start``,
    as exact cycles, up to (not including) ``stop``; same form as ``window``."""
    seconds = (stop - start) / protocol.F_CPU_HZ
    times, levels = protocol.waveform_edges(lamp_id, seconds)
    cyc = start + np.rint(times * protocol.F_CPU_HZ).astype(np.int64)
    keep = cyc < stop
    return cyc[keep], levels[keep].astype(np.uint8)
