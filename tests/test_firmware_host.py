"""Host tests of the lamp firmware's pure logic (firmware/src/*.c, built into libvlpfw.so).

The library holds the firmware's own frame builder, CRCs, EEPROM record logic and serial
command processor; firmware/host/vlp_host.c only wires them to an emulated EEPROM in RAM.
The fuzz test runs in a child process with the ASan/UBSan build (libvlpfw_asan.so).

Run as a script (``python tests/test_firmware_host.py fuzz LIB SEED N``) it is that child.
"""
from __future__ import annotations

import binascii
import ctypes
import json
import os
import random
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from receiver.signal import protocol  # noqa: E402

EEPROM_BYTES = 1024
UNLIMITED = -1
LINE_MAX = 40
FUZZ_CASES = 30_000
REPLY_RE = re.compile(rb"^\$([\x20-\x23\x25-\x29\x2B-\x7E]*)\*([0-9A-F]{4})\n$")


# ---------------------------------------------------------------------------------------
# ctypes binding


def load_lib(path: str | os.PathLike) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(path))
    u8p = ctypes.POINTER(ctypes.c_uint8)
    lib.vlp_frame_chips.argtypes = [ctypes.c_uint8, u8p]
    lib.vlp_frame_chips.restype = None
    lib.vlp_idle_chips.argtypes = [u8p]
    lib.vlp_idle_chips.restype = None
    lib.vlp_crc16.argtypes = [ctypes.c_char_p, ctypes.c_size_t]
    lib.vlp_crc16.restype = ctypes.c_uint16
    lib.vlp_crc4.argtypes = [ctypes.c_uint8]
    lib.vlp_crc4.restype = ctypes.c_uint8
    lib.vlp_host_record_load.argtypes = [ctypes.c_char_p, ctypes.POINTER(ctypes.c_int)]
    lib.vlp_host_record_load.restype = ctypes.c_int
    lib.vlp_host_record_store.argtypes = [ctypes.c_char_p, ctypes.c_long, ctypes.c_int,
                                          ctypes.POINTER(ctypes.c_long)]
    lib.vlp_host_record_store.restype = ctypes.c_int
    lib.vlp_host_lamp_new.argtypes = [ctypes.c_char_p]
    lib.vlp_host_lamp_new.restype = ctypes.c_void_p
    lib.vlp_host_lamp_free.argtypes = [ctypes.c_void_p]
    lib.vlp_host_lamp_free.restype = None
    lib.vlp_host_lamp_banner.argtypes = [ctypes.c_void_p, ctypes.c_char_p]
    lib.vlp_host_lamp_banner.restype = ctypes.c_size_t
    lib.vlp_host_lamp_feed.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_size_t,
                                       ctypes.c_char_p, ctypes.c_size_t]
    lib.vlp_host_lamp_feed.restype = ctypes.c_long
    lib.vlp_host_lamp_id.argtypes = [ctypes.c_void_p]
    lib.vlp_host_lamp_id.restype = ctypes.c_int
    lib.vlp_host_lamp_shown_id.argtypes = [ctypes.c_void_p]
    lib.vlp_host_lamp_shown_id.restype = ctypes.c_int
    lib.vlp_host_lamp_set_write_budget.argtypes = [ctypes.c_void_p, ctypes.c_long]
    lib.vlp_host_lamp_set_write_budget.restype = None
    lib.vlp_host_lamp_eeprom.argtypes = [ctypes.c_void_p, ctypes.c_char_p]
    lib.vlp_host_lamp_eeprom.restype = None
    return lib


class Lamp:
    """A host-emulated lamp: the firmware's line assembler, commands and EEPROM record."""

    def __init__(self, lib: ctypes.CDLL, image: bytes | None = None):
        if image is not None and len(image) != EEPROM_BYTES:
            raise ValueError(f"EEPROM image must be {EEPROM_BYTES} bytes, got {len(image)}")
        self.lib = lib
        self.ptr = lib.vlp_host_lamp_new(image)
        if not self.ptr:
            raise MemoryError("vlp_host_lamp_new failed")

    def close(self) -> None:
        if self.ptr:
            self.lib.vlp_host_lamp_free(self.ptr)
            self.ptr = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def banner(self) -> bytes:
        out = ctypes.create_string_buffer(128)
        n = self.lib.vlp_host_lamp_banner(self.ptr, out)
        return out.raw[:n]

    def feed(self, data: bytes) -> bytes:
        # Every reply is < 96 bytes and needs at least one input byte ('\n').
        cap = 96 * (data.count(b"\n") + 1)
        out = ctypes.create_string_buffer(cap)
        n = self.lib.vlp_host_lamp_feed(self.ptr, data, len(data), out, cap)
        if n < 0:
            raise AssertionError("reply buffer overflow")
        return out.raw[:n]

    @property
    def id(self) -> int | None:
        v = self.lib.vlp_host_lamp_id(self.ptr)
        return None if v < 0 else v

    @property
    def shown_id(self) -> int | None:
        v = self.lib.vlp_host_lamp_shown_id(self.ptr)
        return None if v < 0 else v

    def set_write_budget(self, budget: int) -> None:
        self.lib.vlp_host_lamp_set_write_budget(self.ptr, budget)

    def eeprom(self) -> bytes:
        out = ctypes.create_string_buffer(EEPROM_BYTES)
        self.lib.vlp_host_lamp_eeprom(self.ptr, out)
        return out.raw


def frame(body: bytes) -> bytes:
    return b"$" + body + b"*" + b"%04X" % binascii.crc_hqx(body, 0) + b"\n"


def bodies(replies: bytes) -> list[bytes]:
    """The bodies of a stream of replies, each checked to be `$BODY*CCCC\\n` with a good CRC."""
    out = []
    for line in replies.splitlines(keepends=True):
        m = REPLY_RE.match(line)
        assert m, f"malformed reply {line!r}"
        body, crc = m.group(1), int(m.group(2), 16)
        assert crc == binascii.crc_hqx(body, 0), f"bad reply CRC {line!r}"
        out.append(body)
    return out


def record_bytes(seq: int, lamp_id: int) -> bytes:
    """Slot bytes as docs/protocol.md §3 lays them out, computed independently here."""
    head = bytes([0x56, 0x4C, 1, seq & 0xFF]) + lamp_id.to_bytes(2, "little")
    return head + binascii.crc_hqx(head, 0).to_bytes(2, "little")


# ---------------------------------------------------------------------------------------
# A reference model of docs/protocol.md §2, written from the spec, used as the fuzz oracle


def expected_reply(line: bytes, lamp_id: int | None, seq: int) -> tuple[bytes | None, int | None]:
    """(reply body or None for an ignored line, ID after the line) for one complete line."""
    if line.endswith(b"\r"):
        line = line[:-1]
    if len(line) > LINE_MAX:
        return b"ERR,TOOLONG", lamp_id
    if not line:
        return None, lamp_id
    if len(line) < 6 or line[:1] != b"$" or line[-5:-4] != b"*":
        return b"ERR,FRAMING", lamp_id
    body, crc = line[1:-5], line[-4:]
    if any(not 0x20 <= b <= 0x7E or b in b"$*" for b in body):
        return b"ERR,FRAMING", lamp_id
    if any(c not in b"0123456789ABCDEF" for c in crc):
        return b"ERR,FRAMING", lamp_id
    if int(crc, 16) != binascii.crc_hqx(body, 0):
        return b"ERR,CHECKSUM", lamp_id
    cmd, _, args = body.partition(b",")
    has_args = b"," in body
    id_text = b"none" if lamp_id is None else str(lamp_id).encode()
    if cmd == b"INFO":
        if has_args:
            return b"ERR,ARGS", lamp_id
        return (b"INFO,fw=1.0.0,proto=1,id=" + id_text + b",seq=%d" % seq
                + b",chip_cycles=800,frame_chips=30"), lamp_id
    if cmd == b"GETID":
        return (b"ERR,ARGS" if has_args else b"ID," + id_text), lamp_id
    if cmd == b"SETID":
        if not has_args or not re.fullmatch(rb"[0-9]{1,3}", args):
            return b"ERR,ARGS", lamp_id
        value = int(args)
        if value > 255:
            return b"ERR,RANGE", lamp_id
        return b"OK,SETID,%d" % value, value
    return b"ERR,UNKNOWN", lamp_id


def valid_lines(rng: random.Random) -> list[bytes]:
    return [frame(b"INFO"), frame(b"GETID"), frame(b"SETID,%d" % rng.randrange(256)),
            frame(b"SETID,%03d" % rng.randrange(256)), frame(b"SETID,%d" % rng.choice((256, 999, rng.randrange(256, 1000))))]


def fuzz_input(rng: random.Random) -> bytes:
    """One malformed or random input chunk (may hold several lines or a partial one)."""
    kind = rng.randrange(8)
    line = rng.choice(valid_lines(rng))
    if kind == 0:  # random bytes with some newlines
        return bytes(rng.choice((10, 13, 36, 42, rng.randrange(256))) for _ in range(rng.randrange(1, 60)))
    if kind == 1:  # truncation of a valid line, then a newline
        return line[:rng.randrange(len(line))] + b"\n"
    if kind == 2:  # bit flips of a valid SETID line (newline kept so the line completes)
        raw = bytearray(frame(b"SETID,%d" % rng.randrange(256))[:-1])
        for _ in range(rng.randrange(1, 4)):
            raw[rng.randrange(len(raw))] ^= 1 << rng.randrange(8)
        return bytes(raw) + b"\n"
    if kind == 3:  # overlong line, sometimes a valid-looking one
        n = rng.choice((LINE_MAX, LINE_MAX + 1, LINE_MAX + 2, rng.randrange(41, 300)))
        raw = (b"$SETID," + b"1" * n)[:n] if rng.random() < 0.5 else bytes(
            rng.randrange(32, 127) for _ in range(n))
        return raw.replace(b"\n", b"") + rng.choice((b"\n", b"\r\n"))
    if kind == 4:  # wrong CRC
        body = line[1:-6]
        crc = (binascii.crc_hqx(body, 0) ^ (1 + rng.randrange(0xFFFF))) & 0xFFFF
        return b"$" + body + b"*%04X\n" % crc
    if kind == 5:  # valid commands, CRLF, empty lines
        return b"".join(rng.choice((line, line[:-1] + b"\r\n", b"\n", b"\r\n")) for _ in range(3))
    if kind == 6:  # lowercase CRC or garbage around '$'/'*'
        return rng.choice((line.lower(), b"$" + line, line[:-1] + b"*\n", b"**" + line, line[1:]))
    # A fragment without newline: it joins the next chunk.
    return line[:rng.randrange(1, len(line))]


def run_fuzz(lib_path: str, seed: int, cases: int) -> dict:
    """Feeds `cases` inputs to lamps and compares every reply with the reference model."""
    lib = load_lib(lib_path)
    rng = random.Random(seed)
    failures: list[str] = []
    lines = setids = 0
    lamp = None
    pending = b""
    for case in range(cases):
        if case % 500 == 0:  # a fresh lamp now and then: exercise the unprovisioned path too
            if lamp:
                lamp.close()
            lamp = Lamp(lib)
            pending, lamp_id, seq = b"", None, 0
        chunk = fuzz_input(rng)
        replies = lamp.feed(chunk)
        try:
            got = bodies(replies)
        except AssertionError as e:
            failures.append(f"case {case}: {e}")
            continue
        stream = pending + chunk
        *complete, pending = stream.split(b"\n")
        want = []
        for line in complete:
            reply, new_id = expected_reply(line, lamp_id, seq)
            if reply is not None:
                want.append(reply)
                lines += 1
            if reply is not None and reply.startswith(b"OK,SETID"):
                setids += 1
                seq = (seq + 1) & 0xFF
            lamp_id = new_id
        if got != want:
            failures.append(f"case {case}: input {chunk!r}: got {got!r}, want {want!r}")
        if lamp.id != lamp_id or lamp.shown_id != lamp_id:
            failures.append(f"case {case}: input {chunk!r}: ID {lamp.id}/{lamp.shown_id}, want {lamp_id}")
        if len(failures) > 20:
            break
    lamp.close()
    return {"cases": cases, "lines": lines, "setids": setids, "failures": failures}


# ---------------------------------------------------------------------------------------
# Tests

import pytest  # noqa: E402


@pytest.fixture(scope="module")
def lib(firmware_build):
    return load_lib(firmware_build / "host" / "libvlpfw.so")


def chips_of(lib, lamp_id: int) -> list[int]:
    buf = (ctypes.c_uint8 * 30)()
    lib.vlp_frame_chips(lamp_id, buf)
    return list(buf)


def test_frame_builder_matches_vectors_and_python_encoder(lib):
    vectors = json.loads((ROOT / "tests" / "vectors" / "ook_v1.json").read_text())["vectors"]
    assert vectors, "no test vectors"
    for v in vectors:
        assert "".join(map(str, chips_of(lib, v["id"]))) == v["chips"], v["id"]
        assert lib.vlp_crc4(v["id"]) == v["crc4"]
    for lamp_id in range(256):
        chips = chips_of(lib, lamp_id)
        assert chips == protocol.frame_chips(lamp_id).tolist(), lamp_id
        assert sum(chips) == 15 and protocol.decode_cyclic(chips) == (lamp_id, 0)


def test_idle_pattern_is_square_wave(lib):
    buf = (ctypes.c_uint8 * 2)()
    lib.vlp_idle_chips(buf)
    assert tuple(buf) == protocol.IDLE_CHIPS == (1, 0)


def test_crc16_matches_binascii(lib):
    rng = random.Random(1)
    assert lib.vlp_crc16(b"123456789", 9) == 0x31C3
    for n in range(0, 64):
        data = bytes(rng.randrange(256) for _ in range(n))
        assert lib.vlp_crc16(data, n) == binascii.crc_hqx(data, 0)


def test_banner_and_queries_when_unprovisioned(lib):
    with Lamp(lib) as lamp:
        assert lamp.banner() == frame(b"READY,fw=1.0.0,proto=1,id=none")
        assert lamp.feed(frame(b"GETID")) == frame(b"ID,none")
        assert lamp.feed(frame(b"INFO")) == frame(
            b"INFO,fw=1.0.0,proto=1,id=none,seq=0,chip_cycles=800,frame_chips=30")
        assert lamp.id is None and lamp.shown_id is None


def test_setid_stores_verifies_and_survives_reboot(lib):
    with Lamp(lib) as lamp:
        assert lamp.feed(frame(b"SETID,42")) == frame(b"OK,SETID,42")
        assert lamp.id == 42 and lamp.shown_id == 42
        assert lamp.feed(frame(b"GETID")) == frame(b"ID,42")
        assert lamp.feed(frame(b"SETID,007")) == frame(b"OK,SETID,7")
        assert lamp.feed(frame(b"INFO")) == frame(
            b"INFO,fw=1.0.0,proto=1,id=7,seq=2,chip_cycles=800,frame_chips=30")
        image = lamp.eeprom()
    # The first record went to slot A with seq 1, the second to slot B with seq 2.
    assert image[0:8] == record_bytes(1, 42)
    assert image[16:24] == record_bytes(2, 7)
    assert image[8:16] == b"\xff" * 8 and image[24:] == b"\xff" * (EEPROM_BYTES - 24)
    with Lamp(lib, image) as rebooted:
        assert rebooted.banner() == frame(b"READY,fw=1.0.0,proto=1,id=7")
        assert rebooted.id == 7 and rebooted.shown_id == 7


@pytest.mark.parametrize("request_line, code", [
    (b"GETID*997F\n", b"FRAMING"),               # no leading '$'
    (b"$GETID\n", b"FRAMING"),                   # no '*'
    (b"$GETID*997\n", b"FRAMING"),               # 3 hex digits
    (b"$GETID*997F0\n", b"FRAMING"),             # 5 hex digits
    (b"$GETID*997f\n", b"FRAMING"),              # lowercase is not the spec's CRC
    (b"$GETID*99G F\n", b"FRAMING"),
    (b"$GET\x01ID*0000\n", b"FRAMING"),          # unprintable body
    (b"$$GETID*997F\n", b"FRAMING"),
    (b"$GETID*997E\n", b"CHECKSUM"),
    (frame(b"SETID,42")[:-6] + b"*0000\n", b"CHECKSUM"),
    (frame(b"HELLO"), b"UNKNOWN"),
    (frame(b"getid"), b"UNKNOWN"),
    (frame(b""), b"UNKNOWN"),
    (frame(b"INFO,1"), b"ARGS"),
    (frame(b"GETID,"), b"ARGS"),
    (frame(b"SETID"), b"ARGS"),
    (frame(b"SETID,"), b"ARGS"),
    (frame(b"SETID,1,2"), b"ARGS"),
    (frame(b"SETID,-1"), b"ARGS"),
    (frame(b"SETID,4a"), b"ARGS"),
    (frame(b"SETID,0042"), b"ARGS"),
    (frame(b"SETID, 42"), b"ARGS"),
    (frame(b"SETID,256"), b"RANGE"),
    (frame(b"SETID,999"), b"RANGE"),
    (b"$SETID," + b"1" * 34 + b"\n", b"TOOLONG"),  # 41 bytes
])
def test_each_error_code(lib, request_line, code):
    with Lamp(lib) as lamp:
        lamp.feed(frame(b"SETID,5"))
        assert lamp.feed(request_line) == frame(b"ERR," + code)
        assert lamp.id == 5 and lamp.shown_id == 5


def test_line_limit_crlf_and_empty_lines(lib):
    with Lamp(lib) as lamp:
        # A 40-byte line is accepted (here: a well-framed unknown command of exactly 40 bytes).
        body = b"X" * (LINE_MAX - 6)
        assert len(frame(body)) - 1 == LINE_MAX
        assert lamp.feed(frame(body)) == frame(b"ERR,UNKNOWN")
        # ... also with a '\r' before the '\n', which does not count.
        assert lamp.feed(frame(body)[:-1] + b"\r\n") == frame(b"ERR,UNKNOWN")
        # Overlong: one TOOLONG for the whole line, then the next line works.
        assert lamp.feed(b"$" + b"A" * 500 + b"\n" + frame(b"GETID")) == (
            frame(b"ERR,TOOLONG") + frame(b"ID,none"))
        # Empty lines (with or without '\r') are ignored; a line split over feeds still works.
        assert lamp.feed(b"\n\r\n\n") == b""
        line = frame(b"SETID,200")
        assert lamp.feed(line[:5]) == b"" and lamp.feed(line[5:]) == frame(b"OK,SETID,200")


def test_eeprom_write_failure_keeps_old_id(lib):
    with Lamp(lib) as lamp:
        assert lamp.feed(frame(b"SETID,10")) == frame(b"OK,SETID,10")
        before = lamp.eeprom()
    for budget in range(0, 9):  # writing the erased slot B takes 9 byte writes
        with Lamp(lib, before) as lamp:
            lamp.set_write_budget(budget)
            assert lamp.feed(frame(b"SETID,20")) == frame(b"ERR,EEPROM"), budget
            assert lamp.id == 10 and lamp.shown_id == 10
            assert lamp.feed(frame(b"INFO")).startswith(b"$INFO,fw=1.0.0,proto=1,id=10,seq=1,")
            after = lamp.eeprom()
            assert after[0:8] == before[0:8]  # slot A (the old record) untouched
            with Lamp(lib, after) as rebooted:
                assert rebooted.id == 10
            lamp.set_write_budget(UNLIMITED)
            assert lamp.feed(frame(b"SETID,20")) == frame(b"OK,SETID,20")
            assert lamp.id == 20 and lamp.shown_id == 20


def test_fuzzed_input_under_asan_ubsan(firmware_build):
    """>= 10,000 random/malformed inputs: exact replies, ID changes only on a valid SETID."""
    lib_path = firmware_build / "host" / "libvlpfw_asan.so"
    asan = subprocess.run(["gcc", "-print-file-name=libasan.so"], capture_output=True,
                          text=True, check=True).stdout.strip()
    assert os.path.isabs(asan) and os.path.exists(asan), f"no libasan.so from gcc: {asan!r}"
    env = dict(os.environ, LD_PRELOAD=asan, ASAN_OPTIONS="detect_leaks=0:abort_on_error=0",
               UBSAN_OPTIONS="print_stacktrace=1:halt_on_error=1")
    proc = subprocess.run([sys.executable, __file__, "fuzz", str(lib_path), "20261214",
                           str(FUZZ_CASES)], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr[-4000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["failures"] == []
    assert summary["cases"] >= 10_000
    assert summary["lines"] >= 10_000 and summary["setids"] >= 500, summary


def test_asan_build_catches_out_of_bounds(firmware_build):
    """The fuzz test's sanitizer is live: a 29-byte frame buffer makes the child abort."""
    lib_path = firmware_build / "host" / "libvlpfw_asan.so"
    asan = subprocess.run(["gcc", "-print-file-name=libasan.so"], capture_output=True,
                          text=True, check=True).stdout.strip()
    code = ("import ctypes,sys;lib=ctypes.CDLL(sys.argv[1]);"
            "lib.vlp_frame_chips.argtypes=[ctypes.c_uint8,ctypes.c_void_p];"
            "libc=ctypes.CDLL(None);libc.malloc.restype=ctypes.c_void_p;"
            "p=libc.malloc(29);lib.vlp_frame_chips(1,p);print('no error')")
    proc = subprocess.run([sys.executable, "-c", code, str(lib_path)], capture_output=True,
                          text=True, timeout=60,
                          env=dict(os.environ, LD_PRELOAD=asan, ASAN_OPTIONS="detect_leaks=0"))
    assert proc.returncode != 0 and "heap-buffer-overflow" in proc.stderr, proc.stdout + proc.stderr


def erased() -> bytearray:
    return bytearray(b"\xff" * EEPROM_BYTES)


def store(lib, image: bytearray, lamp_id: int, budget: int = UNLIMITED) -> tuple[int, int]:
    buf = ctypes.create_string_buffer(bytes(image), EEPROM_BYTES)
    writes = ctypes.c_long()
    result = lib.vlp_host_record_store(buf, budget, lamp_id, ctypes.byref(writes))
    image[:] = buf.raw[:EEPROM_BYTES]
    return result, writes.value


def load(lib, image: bytes) -> tuple[int | None, int]:
    seq = ctypes.c_int()
    v = lib.vlp_host_record_load(bytes(image), ctypes.byref(seq))
    return (None if v < 0 else v), seq.value


def image_with(lib, ids: list[int]) -> bytearray:
    image = erased()
    for i in ids:
        assert store(lib, image, i)[0] == 0
    return image


@pytest.mark.parametrize("history, new_id", [
    ([], 42),                 # first provisioning: unprovisioned or new, never garbage
    ([42], 43),               # update into slot B
    ([42, 43], 44),           # update back into slot A (over an older record)
    ([42, 43], 43),           # same ID again: only the sequence number and CRC change
    ([1, 2, 3], 255),
])
def test_power_cut_after_every_byte_write(lib, history, new_id):
    before = image_with(lib, history)
    old_id, old_seq = load(lib, before)
    result, n_writes = store(lib, bytearray(before), new_id)
    assert result == 0 and 1 <= n_writes <= 9
    for k in range(n_writes + 1):
        image = bytearray(before)
        result, _ = store(lib, image, new_id, budget=k)
        got_id, got_seq = load(lib, image)
        assert (got_id, got_seq) in ((old_id, old_seq), (new_id, (old_seq + 1) & 0xFF)), k
        if k < n_writes:
            assert result == 1 and (got_id, got_seq) == (old_id, old_seq), k
        else:
            assert result == 0 and (got_id, got_seq) == (new_id, (old_seq + 1) & 0xFF)
        # After the cut, power comes back and the next update still works.
        assert store(lib, image, 77)[0] == 0 and load(lib, image)[0] == 77


EEPROM_READ = ctypes.CFUNCTYPE(ctypes.c_uint8, ctypes.c_void_p, ctypes.c_uint16)
EEPROM_WRITE = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_uint16, ctypes.c_uint8)


class EepromIO(ctypes.Structure):
    """struct vlp_eeprom_io (firmware/src/id_record.h)."""
    _fields_ = [("read", EEPROM_READ), ("write", EEPROM_WRITE), ("ctx", ctypes.c_void_p)]


class Record(ctypes.Structure):
    """struct vlp_record."""
    _fields_ = [("id", ctypes.c_int16), ("seq", ctypes.c_uint8), ("slot", ctypes.c_uint8)]


def store_recording_writes(lib, image: bytearray, lamp_id: int) -> tuple[int, int, list[tuple[int, int]]]:
    """vlp_record_store on ``image`` through an EEPROM io that logs every byte write:
    (result, target slot address, [(address, value), ...] in write order)."""
    writes: list[tuple[int, int]] = []

    def read(_ctx, addr):
        return image[addr]

    def write(_ctx, addr, value):
        writes.append((addr, value))
        image[addr] = value

    io = EepromIO(EEPROM_READ(read), EEPROM_WRITE(write), None)
    lib.vlp_record_load.argtypes = [ctypes.POINTER(EepromIO), ctypes.POINTER(Record)]
    lib.vlp_record_store.argtypes = [ctypes.POINTER(EepromIO), ctypes.POINTER(Record), ctypes.c_uint8]
    lib.vlp_record_store.restype = ctypes.c_int
    rec = Record()
    lib.vlp_record_load(ctypes.byref(io), ctypes.byref(rec))
    target = 16 if rec.slot == 0 else 0          # the slot that is not current
    return lib.vlp_record_store(ctypes.byref(io), ctypes.byref(rec), lamp_id), target, writes


@pytest.mark.parametrize("history, new_id", [([], 42), ([42], 43), ([42, 43], 44), ([42, 43], 43),
                                             ([1, 2, 3], 255)])
def test_commit_byte_is_written_last(lib, history, new_id):
    # docs/protocol.md §3: byte 0 is cleared first and set to 'V' last, so that a power cut
    # after any write leaves the target slot without its magic byte until it is complete.
    before = image_with(lib, history)
    image = bytearray(before)
    result, target, writes = store_recording_writes(lib, image, new_id)
    assert result == 0 and writes
    assert all(target <= addr < target + 8 for addr, _ in writes), writes
    assert writes[-1] == (target, 0x56)
    for k in range(1, len(writes)):                  # a cut after k of the writes
        cut = bytearray(before)
        for addr, value in writes[:k]:
            cut[addr] = value
        assert cut[target] != 0x56, (k, writes)
    assert image[target:target + 8] == record_bytes((load(lib, before)[1] + 1) & 0xFF, new_id)


def test_sequence_wraps_and_newest_wins(lib):
    image = erased()
    for n in range(1, 600):
        lamp_id = (n * 37) % 256
        assert store(lib, image, lamp_id)[0] == 0
        assert load(lib, image) == (lamp_id, n & 0xFF), n
    # Around the wrap the slots hold seq 255 and 0: 0 is newer by (int8_t)(0 - 255) = 1 > 0.
    image = erased()
    image[0:8] = record_bytes(255, 9)
    image[16:24] = record_bytes(0, 10)
    assert load(lib, image) == (10, 0)
    image[0:8], image[16:24] = record_bytes(0, 10), record_bytes(255, 9)
    assert load(lib, image) == (10, 0)


def test_invalid_slots_are_ignored(lib):
    image = erased()
    image[0:8] = record_bytes(5, 1)
    image[16:24] = record_bytes(6, 2)
    assert load(lib, image) == (2, 6)
    for offset in range(16, 24):  # any corrupt byte of the newer slot falls back to the older
        bad = bytearray(image)
        bad[offset] ^= 0x10
        assert load(lib, bad) == (1, 5), offset
    big = bytearray(image)
    head = bytes([0x56, 0x4C, 1, 7]) + (256).to_bytes(2, "little")
    big[16:24] = head + binascii.crc_hqx(head, 0).to_bytes(2, "little")  # ID 256: out of range
    assert load(lib, big) == (1, 5)
    version2 = bytearray(image)
    head = bytes([0x56, 0x4C, 2, 7, 3, 0])
    version2[16:24] = head + binascii.crc_hqx(head, 0).to_bytes(2, "little")
    assert load(lib, version2) == (1, 5)
    assert load(lib, erased()) == (None, 0)


def test_firmware_image_is_clean_and_build_is_incremental(firmware_build):
    hex_text = (firmware_build / "lamp.hex").read_text()
    # A .mmcu or .eeprom section would show up as an extended-address record (type 04).
    assert all(line[7:9] in ("00", "01") for line in hex_text.split()), "unexpected hex record"
    sections = subprocess.run(["avr-objdump", "-h", str(firmware_build / "lamp.elf")],
                              capture_output=True, text=True, check=True).stdout
    assert ".mmcu" not in sections and ".text" in sections
    up_to_date = subprocess.run(["make", "-q", "-C", str(ROOT / "firmware"),
                                 f"BUILD={firmware_build}"], capture_output=True)
    assert up_to_date.returncode == 0, "a second make would rebuild something"


if __name__ == "__main__":
    if len(sys.argv) != 5 or sys.argv[1] != "fuzz":
        sys.exit(f"usage: {sys.argv[0]} fuzz LIB SEED CASES")
    print(json.dumps(run_fuzz(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))))
