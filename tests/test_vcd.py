"""VCD writer and reader: round trip, other writers' dialects, malformed files."""
from __future__ import annotations

import numpy as np
import pytest

from receiver.signal import protocol as P
from receiver.signal.vcd import VcdError, parse_vcd, read_vcd, write_vcd

HARNESS_STYLE = """$comment lamp_sim: LED drive pin PB1 of an atmega328p at 16000000 Hz $end
$timescale 1ns $end
$scope module lamp $end
$var wire 1 ! led $end
$upscope $end
$enddefinitions $end
#0
$dumpvars
0!
$end
#1000000
1!
#1150000
0!
#1300000
"""


def test_round_trip_of_a_lamp_waveform(tmp_path):
    times, levels = P.waveform_edges(200, 0.02, P.CHIP_S * 1.003)
    path = tmp_path / "w.vcd"
    write_vcd(path, times, levels, end_s=0.02)
    text = path.read_text()
    for keyword in ("$date", "$version", "$timescale 1 ns $end", "$scope", "$var wire 1 ! led $end",
                    "$enddefinitions"):
        assert keyword in text
    tr = read_vcd(path)
    assert np.array_equal(tr.levels, levels)
    assert np.max(np.abs(tr.times_s - times)) <= 0.5e-9      # rounded to the ns
    assert tr.end_s == pytest.approx(0.02, abs=1e-12)
    assert tr.name == "led"


def test_writer_merges_repeated_levels_and_reader_agrees(tmp_path):
    path = tmp_path / "r.vcd"
    write_vcd(path, [0.0, 1e-6, 2e-6, 3e-6], [1, 1, 0, 0], end_s=5e-6)
    tr = read_vcd(path)
    assert tr.levels.tolist() == [1, 0]
    assert tr.times_s == pytest.approx([0.0, 2e-6])
    changes = [line for line in path.read_text().splitlines() if line in ("0!", "1!")]
    assert changes == ["1!", "0!"]


def test_reads_the_harness_dialect():
    tr = parse_vcd(HARNESS_STYLE)
    assert tr.levels.tolist() == [0, 1, 0]
    assert tr.times_s == pytest.approx([0.0, 1e-3, 1.15e-3])
    assert tr.end_s == pytest.approx(1.3e-3)


@pytest.mark.parametrize("scale, factor", [("1 ns", 1e-9), ("10us", 1e-5), ("100 ps", 1e-10),
                                           ("1 s", 1.0), ("1ms", 1e-3), ("10 fs", 1e-14)])
def test_timescales(scale, factor):
    text = f"$timescale {scale} $end $var wire 1 ! led $end $enddefinitions $end #5 1! #7 0! #9"
    tr = parse_vcd(text)
    assert tr.times_s == pytest.approx([5 * factor, 7 * factor])
    assert tr.end_s == pytest.approx(9 * factor)


def test_picks_the_wire_by_name_among_others():
    text = """$timescale 1 us $end
$scope module top $end
$var wire 1 n1 clk $end
$var reg 8 %% bus $end
$var wire 1 #a top.lamp.led $end
$upscope $end
$enddefinitions $end
$comment a note $end
#0
$dumpvars
0n1
b00000000 %%
x#a
$end
#3
1n1
b1 #a
b10101010 %%
r1.5 n1
#4
0#a
1#a
#6
z#a
#10
"""
    tr = parse_vcd(text, "led")
    # x -> 0 at 0, 1 at 3, the two changes at 4 leave 1 (no edge), z -> 0 at 6.
    assert tr.levels.tolist() == [0, 1, 0]
    assert tr.times_s == pytest.approx([0.0, 3e-6, 6e-6])
    assert parse_vcd(text, "clk").levels.tolist() == [0, 1]


@pytest.mark.parametrize("text, message", [
    ("", "no \\$enddefinitions"),
    ("$timescale 1 ns $end $var wire 1 ! led $end", "no \\$enddefinitions"),
    ("$var wire 1 ! led $end $enddefinitions $end #0 1!", "no \\$timescale"),
    ("$timescale 3 ns $end $var wire 1 ! led $end $enddefinitions $end", "bad timescale"),
    ("$timescale 1 ns $end $var wire 1 ! pin $end $enddefinitions $end #0 1!",
     "no wire named 'led'.*pin"),
    ("$timescale 1 ns $end $var wire 4 ! led $end $enddefinitions $end #0 b1 !", "4 bits wide"),
    ("$timescale 1 ns $end $var wire 1 ! led $end $var wire 1 # led $end $enddefinitions $end",
     "several wires"),
    ("$timescale 1 ns $end $var wire 1 ! led $end $enddefinitions $end 1! #0", "before the first"),
    ("$timescale 1 ns $end $var wire 1 ! led $end $enddefinitions $end #5 1! #3 0!", "goes back"),
    ("$timescale 1 ns $end $var wire 1 ! led $end $enddefinitions $end #0 1?", "undeclared"),
    ("$timescale 1 ns $end $var wire 1 ! led $end $enddefinitions $end #0 hello", "bad value"),
    ("$timescale 1 ns $end $var wire 1 ! led $end $enddefinitions $end #x 1!", "bad timestamp"),
    ("$timescale 1 ns $end $var wire 1 ! led $end $enddefinitions $end #0 b11 !", "multi-bit"),
    ("$timescale 1 ns $end $var wire 1 ! led $end $enddefinitions $end #0", "never has a value"),
    ("$timescale 1 ns $end $var wire 1 ! led", "without \\$end"),
    ("junk $timescale 1 ns $end", "unexpected token"),
])
def test_malformed(text, message):
    with pytest.raises(VcdError, match=message):
        parse_vcd(text)


def test_read_vcd_names_the_file_and_rejects_binary(tmp_path):
    bad = tmp_path / "bad.vcd"
    bad.write_bytes(b"\xff\xfe\x00binary")
    with pytest.raises(VcdError, match="bad.vcd"):
        read_vcd(bad)
    empty = tmp_path / "empty.vcd"
    empty.write_text("")
    with pytest.raises(VcdError, match="empty.vcd: no \\$enddefinitions"):
        read_vcd(empty)


@pytest.mark.parametrize("times, levels, kw, message", [
    ([0.0, 1e-6], [0, 2], {}, "0 or 1"),
    ([1e-6, 0.0], [0, 1], {}, "non-decreasing"),
    ([], [], {}, "non-empty"),
    ([0.0], [1], {"wire": "le d"}, "identifier"),
    ([0.0, 1e-6], [0, 1], {"end_s": 0.5e-6}, "before the last edge"),
])
def test_write_rejects_bad_input(tmp_path, times, levels, kw, message):
    with pytest.raises(ValueError, match=message):
        write_vcd(tmp_path / "x.vcd", times, levels, **kw)


@pytest.mark.parametrize("stamp, words", [("#99999999999999999999999999", "exceeds 64 bits"),
                                          ("#1_0", "bad timestamp"), ("#\u0661\u0662", "bad timestamp")])
def test_timestamps_are_ascii_int64(tmp_path, stamp, words):
    path = tmp_path / "t.vcd"
    path.write_text("$timescale 1ns $end\n$var wire 1 ! led $end\n$enddefinitions $end\n"
                    f"#0\n0!\n{stamp}\n1!\n")
    with pytest.raises(VcdError, match=words):
        read_vcd(path)
