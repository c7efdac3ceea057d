"""VLP-OOK v1: the lamp's on-off keyed ID frame (the spec is docs/protocol.md).

A frame is 30 chips of 50 us, sent back to back forever:

    SYNC (6 chips: 1 1 1 0 0 0) + Manchester(ID[7..0], CRC4[3..0])

Manchester: bit 1 -> chips 1 0, bit 0 -> chips 0 1.  CRC-4 is polynomial
x^4 + x + 1 (0x3), initial value 0, no reflection, over the 8 ID bits MSB first.
Every frame holds exactly 15 "on" chips, so the mean light output is constant.

Chip value 1 means LED on.  The firmware's host-compiled frame builder and this
module both pass tests/vectors/ook_v1.json.
"""
from __future__ import annotations

import numpy as np

PROTOCOL_VERSION = 1
F_CPU_HZ = 16_000_000
CHIP_CYCLES = 800                      # Timer1 CTC period at clk/1
CHIP_S = CHIP_CYCLES / F_CPU_HZ        # 50 us
SYNC = (1, 1, 1, 0, 0, 0)
ID_BITS = 8
CRC_BITS = 4
FRAME_CHIPS = len(SYNC) + 2 * (ID_BITS + CRC_BITS)   # 30
FRAME_S = FRAME_CHIPS * CHIP_S                       # 1.5 ms
N_IDS = 1 << ID_BITS
# Unprovisioned lamps send this instead of a frame: same mean light, no sync.
IDLE_CHIPS = (1, 0)


def crc4(value: int, nbits: int = ID_BITS) -> int:
    """CRC-4 (poly x^4+x+1, init 0) of the low ``nbits`` of ``value``, MSB first."""
    crc = 0
    for i in range(nbits - 1, -1, -1):
        feedback = ((crc >> 3) & 1) ^ ((value >> i) & 1)
        crc = (crc << 1) & 0xF
        if feedback:
            crc ^= 0x3
    return crc


def frame_chips(lamp_id: int) -> np.ndarray:
    """The 30 chips of one frame for ``lamp_id`` (0..255), as uint8 0/1."""
    if not 0 <= lamp_id < N_IDS:
        raise ValueError(f"lamp ID must be 0..{N_IDS - 1}, got {lamp_id}")
    word = (lamp_id << CRC_BITS) | crc4(lamp_id)
    chips = list(SYNC)
    for i in range(ID_BITS + CRC_BITS - 1, -1, -1):
        chips += (1, 0) if (word >> i) & 1 else (0, 1)
    return np.array(chips, dtype=np.uint8)


def parse_frame(chips) -> int | None:
    """The ID of a frame starting at its sync, or None if ``chips`` is not a valid frame."""
    chips = np.asarray(chips, dtype=np.uint8)
    if chips.shape != (FRAME_CHIPS,) or tuple(chips[: len(SYNC)]) != SYNC:
        return None
    word = 0
    for pair in chips[len(SYNC):].reshape(-1, 2):
        if pair[0] == pair[1]:
            return None
        word = (word << 1) | int(pair[0])
    lamp_id, crc = word >> CRC_BITS, word & 0xF
    return lamp_id if crc4(lamp_id) == crc else None


def decode_cyclic(chips) -> tuple[int, int] | None:
    """(ID, rotation) if some cyclic rotation of one frame's chips is a valid frame.

    ``rotation`` r means chips[r] is the first sync chip.  The frame design makes
    the rotation unique (tests check all IDs), so the first match is the only one.
    """
    chips = np.asarray(chips, dtype=np.uint8)
    for r in range(FRAME_CHIPS):
        lamp_id = parse_frame(np.roll(chips, -r))
        if lamp_id is not None:
            return lamp_id, r
    return None


def waveform_edges(lamp_id: int | None, seconds: float, chip_s: float = CHIP_S):
    """Edges of the LED drive from t=0 (start of a frame) for ``seconds``.

    Returns (times_s, levels): the drive takes ``levels[k]`` from ``times_s[k]`` on;
    the first entry is t=0 and consecutive levels differ.  ``lamp_id=None`` gives
    the unprovisioned idle pattern.  ``chip_s`` lets callers model a lamp whose
    oscillator is off by a few tenths of a percent.
    """
    pattern = np.array(IDLE_CHIPS if lamp_id is None else frame_chips(lamp_id), dtype=np.uint8)
    n = int(np.ceil(seconds / chip_s))
    chips = np.resize(pattern, n)
    change = np.flatnonzero(np.diff(chips)) + 1
    starts = np.concatenate(([0], change))
    return starts * chip_s, chips[starts]
