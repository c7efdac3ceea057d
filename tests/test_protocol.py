"""VLP-OOK v1 frame properties, for every ID (docs/protocol.md section 1)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from receiver.signal import protocol as P

VECTORS = Path(__file__).resolve().parent / "vectors" / "ook_v1.json"
ALL_FRAMES = {i: P.frame_chips(i) for i in range(P.N_IDS)}


def test_vectors_file_matches_encoder():
    data = json.loads(VECTORS.read_text())
    assert data["protocol"] == P.PROTOCOL_VERSION
    assert data["chip_cycles"] == P.CHIP_CYCLES and data["frame_chips"] == P.FRAME_CHIPS
    assert len(data["vectors"]) >= 8
    for v in data["vectors"]:
        chips = "".join(map(str, P.frame_chips(v["id"])))
        assert chips == v["chips"], v["id"]
        assert P.crc4(v["id"]) == v["crc4"], v["id"]


def test_crc4_detects_every_single_and_double_bit_error():
    # x^4+x+1 is primitive (period 15 > 12 bits), so all 1- and 2-bit errors in the 12-bit
    # codeword change the remainder.
    for lamp_id in range(P.N_IDS):
        word = (lamp_id << 4) | P.crc4(lamp_id)
        for i in range(12):
            for j in range(i, 12):
                bad = word ^ (1 << i) ^ ((1 << j) if j != i else 0)
                assert P.crc4(bad >> 4) != (bad & 0xF)


@pytest.mark.parametrize("lamp_id", range(P.N_IDS))
def test_frame_properties(lamp_id):
    chips = ALL_FRAMES[lamp_id]
    assert chips.shape == (30,) and set(np.unique(chips)) <= {0, 1}
    assert tuple(chips[:6]) == P.SYNC
    assert int(chips.sum()) == 15                        # DC balance
    # Longest constant run across frame boundaries: look at three copies back to back.
    rep = np.tile(chips, 3)
    change = np.flatnonzero(np.diff(rep)) + 1
    runs = np.diff(change)
    assert runs.max() <= 4
    # Exactly one rotation parses, and decode_cyclic finds it from every rotation.
    parsing = [r for r in range(30) if P.parse_frame(np.roll(chips, -r)) is not None]
    assert parsing == [0]
    for r in range(30):
        assert P.decode_cyclic(np.roll(chips, r)) == (lamp_id, r)


def test_longest_run_is_reached():
    # 4 happens: the sync's 0 0 0 followed by the 0 of a "0 1" pair, or "0 1" then 1 1 1.
    longest = 0
    for chips in ALL_FRAMES.values():
        rep = np.tile(chips, 3)
        longest = max(longest, np.diff(np.flatnonzero(np.diff(rep)) + 1).max())
    assert longest == 4


def test_rotations_of_different_ids_never_coincide():
    words = {}
    for lamp_id, chips in ALL_FRAMES.items():
        for r in range(30):
            key = np.roll(chips, r).tobytes()
            assert key not in words, (lamp_id, r, words.get(key))
            words[key] = (lamp_id, r)
    assert len(words) == 256 * 30


def test_idle_pattern_never_decodes():
    idle = np.resize(np.array(P.IDLE_CHIPS, dtype=np.uint8), 30)
    assert idle.sum() == 15
    for r in range(30):
        assert P.decode_cyclic(np.roll(idle, r)) is None


def test_single_chip_errors_are_detected():
    # Flipping one chip breaks DC balance or a Manchester pair: never a valid frame.
    for lamp_id, chips in ALL_FRAMES.items():
        for k in range(30):
            bad = chips.copy()
            bad[k] ^= 1
            assert P.decode_cyclic(bad) is None, (lamp_id, k)


def test_frame_chips_rejects_bad_ids():
    for bad in (-1, 256, 1000):
        with pytest.raises(ValueError, match="0..255"):
            P.frame_chips(bad)


@pytest.mark.parametrize("lamp_id", [0, 85, 255, None])
def test_waveform_edges_reproduce_the_chips(lamp_id):
    chip_s = P.CHIP_S * 1.004
    times, levels = P.waveform_edges(lamp_id, 0.01, chip_s)
    assert times[0] == 0 and np.all(np.diff(times) > 0) and np.all(np.diff(levels) != 0)
    # Sample the drive in the middle of every chip.
    t = (np.arange(180) + 0.5) * chip_s
    got = levels[np.searchsorted(times, t, side="right") - 1]
    pattern = P.IDLE_CHIPS if lamp_id is None else P.frame_chips(lamp_id)
    assert np.array_equal(got, np.resize(np.array(pattern), 180))
