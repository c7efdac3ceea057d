"""A few hundred random and malformed serial lines through the simulated MCU: no reset, no
ID change, no EEPROM write, and the light never stops or changes (docs/protocol.md §2:
"A bad line never changes the ID, never resets the lamp and never disturbs the light")."""
from __future__ import annotations

import binascii
import random
import re

import numpy as np

from hil_sim import edges
from hil_sim.lamp import SimLamp, provision_eeprom
from hil_sim.serial_link import LampLink, ProtocolError, fields, frame, parse
from receiver.signal import protocol

LAMP_ID = 77
ERROR_CODES = {"FRAMING", "CHECKSUM", "TOOLONG", "UNKNOWN", "ARGS", "RANGE", "EEPROM"}
VALID_SETID = re.compile(rb"\$SETID,([0-9]{1,3})\*([0-9A-F]{4})\r?")


def is_valid_setid(line: bytes) -> bool:
    """Would the spec accept this line as a SETID with an ID in range?"""
    m = VALID_SETID.fullmatch(line)
    return bool(m and len(line.rstrip(b"\r")) <= 40 and int(m[1]) <= 255
                and binascii.crc_hqx(line[1:line.index(b"*")], 0) == int(m[2], 16))


def good_crc(body: bytes) -> bytes:
    """``body`` framed with its right CRC, even where the spec forbids such a body
    (tools.framing.frame refuses those)."""
    return b"$" + body + b"*" + b"%04X" % binascii.crc_hqx(body, 0) + b"\n"


def bad_crc(body: bytes, rng) -> bytes:
    good = binascii.crc_hqx(body, 0)
    return b"$" + body + b"*" + b"%04X" % (good ^ rng.randrange(1, 0x10000)) + b"\n"


def malformed_inputs(rng: random.Random, count: int) -> list[bytes]:
    """`count` inputs, each ending in \\n, none of which is a valid SETID."""
    bad_args = [b"SETID", b"SETID,", b"SETID,256", b"SETID,-1", b"SETID,1000", b"SETID,abc",
                b"SETID,1,2", b"SETID, 5", b"SETID,5 ", b"SETID,+5", b"SETID,0x10", b"SETID,1.0",
                b"SETID,0005", b"setid,5", b"SETIDX,5", b"GETID,1", b"INFO,2", b"FOO", b"",
                b"SET ID,5", b"SETID,\x7f"]
    makers = [
        lambda: bytes(rng.choices(b"abcXYZ019 ,=", k=rng.randrange(1, 30))) + b"\n",  # no $
        lambda: bad_crc(b"SETID,%d" % rng.randrange(256), rng),                      # CRC off
        lambda: bad_crc(rng.choice([b"GETID", b"INFO"]), rng),
        lambda: b"$SETID,%d\n" % rng.randrange(256),                                  # no *
        lambda: b"$SETID,%d*%s\n" % (rng.randrange(256), rng.choice([b"12G4", b"123", b"12345", b"", b"zzzz"])),
        lambda: good_crc(rng.choice(bad_args)),                                          # CRC fine, args not
        lambda: b"$" + bytes(rng.choices(b"SETID,0123456789", k=rng.randrange(41, 120))) + b"*0000\n",
        lambda: frame(b"SETID,%d" % rng.randrange(256))[:-1] + b"x" * rng.randrange(30, 60) + b"\n",
        lambda: bytes(rng.randrange(256) for _ in range(rng.randrange(1, 60))) + b"\n",  # binary
        lambda: b"\r\r$\x00GETID*" + b"\xff" * rng.randrange(1, 5) + b"\n",
        lambda: b"$*$**\r\n",
    ]
    out = []
    while len(out) < count:
        data = rng.choice(makers)()
        if not any(is_valid_setid(seg) for seg in data.split(b"\n")):
            out.append(data)
    return out


def test_malformed_serial_input_never_resets_changes_or_dims_the_lamp(tmp_path, firmware_build,
                                                                       hil_sim_build):
    eeprom = provision_eeprom(tmp_path / "provision", LAMP_ID)
    inputs = malformed_inputs(random.Random(20261214), 300)
    lamp = SimLamp(tmp_path / "run", eeprom=eeprom, reset_on_connect=False)
    replies = []
    sent = 0
    with lamp:
        with LampLink(lamp.url, timeout=5) as link:
            seq_before = fields(link.request("INFO"))["seq"]
            sent += len(frame("INFO"))
            for data in inputs:
                link.write(data)
                sent += len(data)
            # collect what comes back until the lamp falls silent
            while (line := link.read_line(timeout=0.5)) is not None:
                replies.append(line)
            info = fields(link.request("INFO"))
            sent += len(frame("INFO"))
    result = lamp.result
    assert result.fields["uart_in"] == sent, "the harness lost or invented serial bytes"

    bodies = []
    for line in replies:
        try:
            bodies.append(parse(line))
        except ProtocolError:
            raise AssertionError(f"the lamp sent a corrupt line {line!r}")
    errors = [b for b in bodies if b.startswith("ERR,")]
    assert len(errors) >= 200, f"only {len(errors)} error replies to {len(inputs)} bad lines"
    codes = {b.split(",", 1)[1] for b in errors}
    assert codes <= ERROR_CODES
    # every kind of damage the generator makes reached the firmware intact enough to be named
    assert codes >= {"FRAMING", "CHECKSUM", "TOOLONG", "ARGS", "UNKNOWN", "RANGE"}, codes
    assert not [b for b in bodies if not b.startswith("ERR,")], "a bad line was accepted"

    # no reset: one power-on banner, no RESET event; no ID change, no EEPROM write
    assert lamp.uart_text().count("$READY") == 1
    assert not [e for e in lamp.events if e.startswith("RESET")], lamp.events
    assert info["id"] == str(LAMP_ID) and info["seq"] == seq_before
    assert result.eeprom_writes == 0

    # the light: on the chip grid, never stalled, the same frames from start to end
    cycles, levels = lamp.read_edges()
    assert edges.off_grid_intervals(cycles).size == 0
    assert np.diff(cycles).max() <= 4 * protocol.CHIP_CYCLES
    assert result.cycle - cycles[-1] <= 4 * protocol.CHIP_CYCLES
    start = edges.find_sync(cycles, levels, LAMP_ID, result.cycle)
    stop = start + (result.cycle - start) // protocol.CHIP_CYCLES * protocol.CHIP_CYCLES
    got = edges.window(cycles, levels, start, stop)
    want = edges.reference_edges(LAMP_ID, start, stop)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
    # the fuzz really overlapped the light: about 9 kB at 115200 baud is ~0.8 s
    assert (stop - start) / protocol.F_CPU_HZ > 0.5
