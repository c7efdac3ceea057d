"""Runner, file snapshots and hypothesis strategies for tests/test_fuzz_cli.py (issue 13).

The runner calls a CLI's ``main(argv)`` in-process with stdout/stderr redirected and an
alarm against hangs; ``check`` asserts the three properties of every run:

1. the exit code is one the command documents in its --help;
2. no Python traceback: neither on stderr nor as an exception escaping ``main``;
3. nothing changed on failure: every file in the working directory is byte-identical
   afterwards and no file appeared; on success only the declared outputs may appear or change,
   and inputs never change.

Sizes: ``VLP_FUZZ_EXAMPLES=N`` runs every fuzz test with N examples (the long run);
``VLP_FUZZ_RANDOM=1`` also drops ``derandomize`` (new inputs each run).
"""
from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import os
import signal
import socket
import sqlite3
import struct
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

from hypothesis import HealthCheck, event, settings, strategies as st
from hypothesis.control import currently_in_test_context

from test_provision import FakeLamp

ROOT = Path(__file__).resolve().parents[1]
TRACEBACK = "Traceback (most recent call last)"


# ---------------------------------------------------------------- settings

def fuzz_settings(default_examples: int):
    """Hypothesis settings for one fuzz test: ``default_examples`` unless VLP_FUZZ_EXAMPLES."""
    n = int(os.environ.get("VLP_FUZZ_EXAMPLES") or default_examples)
    return settings(max_examples=n, deadline=None, database=None,
                    derandomize=not os.environ.get("VLP_FUZZ_RANDOM"),
                    report_multiple_bugs=False, print_blob=False,
                    suppress_health_check=list(HealthCheck))


# ---------------------------------------------------------------- running

class Hang(BaseException):
    """Raised by the alarm in a run that took too long."""


@dataclass
class Run:
    argv: list
    code: int | None
    out: str
    err: str
    exception: str | None      # a traceback that escaped main(), or "hung ..."
    seconds: float


@contextlib.contextmanager
def _alarm(seconds: float):
    def fire(signum, frame):
        raise Hang(f"still running after {seconds:g} s")
    old = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def run_main(main, argv, *, timeout_s: float = 30.0) -> Run:
    """``main(argv)`` in-process; SystemExit (argparse) becomes the exit code."""
    out, err = io.StringIO(), io.StringIO()
    code, exc = None, None
    stdin = sys.stdin
    sys.stdin = io.TextIOWrapper(io.BytesIO(b""), encoding="utf-8")
    t0 = time.monotonic()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), _alarm(timeout_s):
            try:
                code = main(list(argv))
            except SystemExit as e:
                code = e.code
            if code is None:
                code = 0
    except Hang as e:
        exc = f"hung: {e}\n" + traceback.format_exc()
    except Exception:                       # noqa: BLE001 -- exactly what is looked for
        exc = traceback.format_exc()
    finally:
        sys.stdin = stdin
    return Run(list(argv), code, out.getvalue(), err.getvalue(), exc, time.monotonic() - t0)


@contextlib.contextmanager
def workdir():
    """A fresh temporary directory as the working directory (hypothesis examples cannot use
    the function-scoped tmp_path/monkeypatch fixtures)."""
    old = os.getcwd()
    with tempfile.TemporaryDirectory(prefix="vlp-fuzz-") as d:
        os.chdir(d)
        try:
            yield Path(d)
        finally:
            os.chdir(old)


def snapshot(directory: Path) -> dict:
    """relative path -> sha256 of a regular file, or the kind of anything else."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(directory):
        for name in dirnames + filenames:
            p = Path(dirpath, name)
            rel = str(p.relative_to(directory))
            if p.is_symlink():
                out[rel] = "symlink -> " + os.readlink(p)
            elif p.is_dir():
                out[rel] = "<dir>"
            elif p.is_file():
                out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
            else:
                out[rel] = "<special>"
    return out


def _with_sqlite_siblings(names) -> set:
    return {n + s for n in names for s in ("", "-journal", "-wal", "-shm")}


def check(run: Run, documented, before: dict, after: dict, *, outputs=(), success=(0,),
          partial: dict | None = None) -> None:
    """Assert the three properties (module docstring).

    ``outputs``: paths (relative to the working directory) a successful run may create or
    change; ``success``: exit codes after which they may; ``partial``: exit code -> the outputs
    such a (partly failed) run may still write (e.g. `vlp locate`'s annotations on exit 1).
    """
    where = f"argv={run.argv!r}\nexit={run.code!r}\nstdout={run.out[-2000:]!r}\nstderr={run.err[-3000:]!r}"
    assert run.exception is None, f"exception escaped main():\n{run.exception}\n{where}"
    assert TRACEBACK not in run.err, f"traceback on stderr\n{where}"
    assert run.code in set(documented), \
        f"exit code {run.code!r} not documented ({sorted(documented)})\n{where}"
    if run.code in success:
        allowed = set(outputs)
    else:
        allowed = set((partial or {}).get(run.code, ()))
    allowed = _with_sqlite_siblings(allowed)
    changed = sorted(k for k in set(before) | set(after)
                     if before.get(k) != after.get(k) and k not in allowed)
    # A directory that holds an allowed output may appear with it.
    changed = [k for k in changed
               if not (after.get(k) == "<dir>" and any(a.startswith(k + "/") for a in allowed))]
    assert not changed, (f"files changed or appeared on exit {run.code} (allowed: {sorted(allowed)}): "
                         f"{[(k, before.get(k, 'absent'), after.get(k, 'absent')) for k in changed]}\n{where}")


def run_and_check(main, argv, documented, *, outputs=(), success=(0,), partial=None,
                  timeout_s: float = 30.0) -> Run:
    cwd = Path.cwd()
    before = snapshot(cwd)
    run = run_main(main, argv, timeout_s=timeout_s)
    after = snapshot(cwd)
    if currently_in_test_context():      # --hypothesis-show-statistics shows the spread
        event(f"exit {run.code}")
    check(run, documented, before, after, outputs=outputs, success=success, partial=partial)
    return run


# ---------------------------------------------------------------- strategies: arguments

SPECIAL_NUMBERS = ["nan", "NaN", "-nan", "inf", "-inf", "+inf", "Infinity", "1e309", "-1e309",
                   "0", "-0", "0.0", "1e-320", "5e-324", "1_0", "\uff11", "\u0661", "", " ", " 1",
                   "0x10", "1e5", "-1", "1", "2", "5", "1.5", "2.2", "10", "100", "1e9", "abc",
                   "-", "--", "1,2", "9" * 400, "1e-7", "-1e-7", "255", "256", "65535", "99999999999"]

safe_text = st.text(st.characters(blacklist_categories=("Cs",)), max_size=12)
numbers_text = st.one_of(
    st.sampled_from(SPECIAL_NUMBERS),
    st.integers(-10**6, 10**6).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.floats(-1e4, 1e4).map(lambda x: f"{x:g}"),
    safe_text,
)
# File names that stay inside the working directory.
name_text = st.text(st.sampled_from("abcxyz019._-"), min_size=1, max_size=10).filter(
    lambda s: s not in (".", "..") and not s.startswith("-"))


def option(flag: str, value: str) -> list[str]:
    """``--flag value``, or ``--flag=value`` for values that look like an option."""
    return [f"{flag}={value}"] if value.startswith("-") else [flag, value]


@st.composite
def options(draw, flags: dict, *, max_options: int | None = None) -> list[str]:
    """A random selection of ``flags`` (flag -> strategy of its value text, or a list of
    such strategies for nargs > 1, or None for a switch), in random order."""
    chosen = draw(st.lists(st.sampled_from(sorted(flags)), unique=True,
                           max_size=max_options or len(flags)))
    argv = []
    for flag in chosen:
        spec = flags[flag]
        if spec is None:
            argv.append(flag)
        elif isinstance(spec, list):
            argv += [flag] + [draw(s) for s in spec]
        else:
            argv += option(flag, draw(spec))
    return argv


# ---------------------------------------------------------------- strategies: JSON

json_scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-2**70, 2**70), st.sampled_from([0, 1, -1, 2**63, 10**400]),
    st.floats(allow_nan=True, allow_infinity=True), safe_text)
json_values = st.recursive(json_scalars, lambda kids: st.one_of(
    st.lists(kids, max_size=6), st.dictionaries(safe_text, kids, max_size=5)), max_leaves=12)


def json_bytes(value) -> bytes:
    """Python's json (NaN and Infinity included, as json.loads reads them)."""
    try:
        return json.dumps(value).encode()
    except (ValueError, OverflowError):
        return b"{}"


@st.composite
def mutated_dict(draw, base: dict, keys_extra=()) -> dict:
    """``base`` with a few keys set to junk, deleted or added."""
    d = dict(base)
    keys = sorted(set(base) | set(keys_extra))
    for _ in range(draw(st.integers(0, 4))):
        kind = draw(st.sampled_from(["set", "set", "delete", "add", "number"]))
        key = draw(st.sampled_from(keys))
        if kind == "delete":
            d.pop(key, None)
        elif kind == "add":
            d[draw(safe_text)] = draw(json_values)
        elif kind == "number":
            d[key] = draw(st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                                    st.integers(-10**6, 10**20), st.sampled_from([0, -1, 1e-300, 1e300])))
        else:
            d[key] = draw(json_values)
    return d


@st.composite
def bytes_variants(draw, valid: bytes) -> bytes:
    """``valid``, truncated, with flipped/inserted/deleted bytes, or junk with its magic."""
    kind = draw(st.sampled_from(["valid", "truncate", "flip", "insert", "delete", "junk", "empty"]))
    data = bytearray(valid)
    if kind == "valid" or not data:
        return bytes(data)
    if kind == "truncate":
        return bytes(data[:draw(st.integers(0, len(data) - 1))])
    if kind == "empty":
        return b""
    if kind == "junk":
        return bytes(data[:draw(st.integers(0, 16))]) + draw(st.binary(max_size=200))
    for _ in range(draw(st.integers(1, 8))):
        if not data:
            break
        i = draw(st.integers(0, len(data) - 1))
        if kind == "flip":
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif kind == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=8))
        elif len(data) > 1:
            del data[i:i + draw(st.integers(1, 16))]
    return bytes(data)


# ---------------------------------------------------------------- strategies: CSV

CSV_REQUIRED = ["id", "x", "y", "z", "radius"]
CSV_OPTIONAL = ["label", "provisioned_at", "firmware_version", "survey_sigma_m", "tilt_sigma_deg"]
HUGE_FIELD = "7" * 200_000                 # over csv's default field size limit (131072)

csv_cells = st.one_of(
    numbers_text,
    st.integers(-5, 300).map(str),
    st.floats(-20000, 20000).map(repr),
    st.sampled_from(["", "=1+1", "'quoted", "+1", "@x", '"', '""', "a\nb", "\x1b[2J", "\x00",
                     "\r", "2024-01-01T00:00:00Z", "1.0.0", "0.0875", "0.1", "2.5", "17", "42",
                     "\ufeffid", HUGE_FIELD]),
    safe_text,
)


@st.composite
def csv_headers(draw) -> list[str]:
    kind = draw(st.sampled_from(["good", "good", "good", "odd", "junk"]))
    cols = CSV_REQUIRED + draw(st.lists(st.sampled_from(CSV_OPTIONAL), unique=True, max_size=5))
    cols = draw(st.permutations(cols))
    if kind == "odd":      # case, spaces, duplicates, a missing or unknown column
        cols = list(cols)
        for _ in range(draw(st.integers(1, 3))):
            i = draw(st.integers(0, len(cols) - 1))
            cols[i] = draw(st.sampled_from([cols[i].upper(), f" {cols[i]} ", cols[0], "radius_m",
                                            "", "ID", "\ufeffid", "x"]))
        if draw(st.booleans()):
            del cols[draw(st.integers(0, len(cols) - 1))]
    elif kind == "junk":
        cols = draw(st.lists(st.one_of(safe_text, st.sampled_from(CSV_REQUIRED + CSV_OPTIONAL)),
                             max_size=8))
    return list(cols)


@st.composite
def csv_rows(draw, header: list[str]) -> list[list[str]]:
    rows = []
    for _ in range(draw(st.integers(0, 5))):
        if draw(st.integers(0, 3)) == 0:           # a row of any shape
            rows.append(draw(st.lists(csv_cells, max_size=12)))
            continue
        row = []
        for col in header:
            c = col.strip().lower()
            if c == "id":
                v = draw(st.one_of(st.integers(0, 255).map(str), csv_cells))
            elif c in ("x", "y", "z"):
                v = draw(st.one_of(st.floats(-50, 50).map(lambda x: f"{x:.3f}"), csv_cells))
            elif c == "radius":
                v = draw(st.one_of(st.sampled_from(["0.0875", "0.1", "0.05"]), csv_cells))
            else:
                v = draw(csv_cells)
            row.append(v)
        rows.append(row)
    return rows


@st.composite
def csv_files(draw) -> bytes:
    """A lamp CSV: good or odd headers, random cells, odd encodings, BOMs, damaged bytes."""
    header = draw(csv_headers())
    rows = draw(csv_rows(header))
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator=draw(st.sampled_from(["\n", "\r\n", "\r"])))
    for r in [header] + rows:
        w.writerow(r)
    text = buf.getvalue()
    if draw(st.integers(0, 4)) == 0:
        text = draw(st.sampled_from(["", "\n\n", ",,,\n", "id;x;y;z;radius\n1;0;0;3;0.1\n"])) + text
    encoding = draw(st.sampled_from(["utf-8", "utf-8", "utf-8-sig", "utf-16", "utf-16-le", "utf-32",
                                     "latin-1", "cp1252", "shift_jis"]))
    data = text.encode(encoding, errors="replace")
    if draw(st.integers(0, 5)) == 0:
        data = draw(bytes_variants(data))
    return data


def good_csv(lamps) -> bytes:
    """A valid lamp CSV for (id, x, y, z, radius) tuples."""
    return ("id,x,y,z,radius\n" + "".join(f"{i},{x},{y},{z},{r}\n" for i, x, y, z, r in lamps)).encode()


# ---------------------------------------------------------------- strategies: lamp databases

DB_COLUMNS = ["id", "x", "y", "z", "radius_m", "label", "provisioned_at", "firmware_version",
              "survey_sigma_m", "tilt_sigma_deg"]
sql_values = st.one_of(st.none(), st.integers(-2**63, 2**63 - 1), st.floats(allow_nan=False),
                       st.sampled_from([float("inf"), float("-inf"), 0, -1, 300, "", "abc", "1.5",
                                        b"\x00\xff", "\x1b[2J"]),
                       safe_text, st.binary(max_size=8))


def make_db_bytes(lamps) -> bytes:
    """A lamp database (lampdb.LampDB) with (id, x, y, z, radius) lamps, as bytes."""
    from receiver.lampdb import Lamp, LampDB
    with tempfile.TemporaryDirectory() as d:
        p = Path(d, "l.db")
        with LampDB(p) as db:
            for i, x, y, z, r in lamps:
                db.add(Lamp(i, [x, y, z], r, label=f"lamp {i}"))
        return p.read_bytes()


@st.composite
def db_files(draw, lamps) -> bytes | None:
    """A --db file: None (missing), valid, damaged, another schema, or with hand-edited rows."""
    kind = draw(st.sampled_from(["missing", "valid", "valid", "damaged", "edited", "edited",
                                 "schema", "junk"]))
    if kind == "missing":
        return None
    valid = make_db_bytes(lamps)
    if kind == "valid":
        return valid
    if kind == "damaged":
        return draw(bytes_variants(valid))
    if kind == "junk":
        return draw(st.one_of(st.binary(max_size=300),
                              st.binary(max_size=300).map(lambda b: b"SQLite format 3\x00" + b)))
    with tempfile.TemporaryDirectory() as d:
        p = Path(d, "l.db")
        if kind == "edited":
            p.write_bytes(valid)
            c = sqlite3.connect(p)
            try:
                for _ in range(draw(st.integers(1, 3))):
                    col = draw(st.sampled_from(DB_COLUMNS))
                    # PRAGMA ignore_check_constraints: a file edited by another tool
                    c.execute("PRAGMA ignore_check_constraints = 1")
                    try:
                        c.execute(f"UPDATE lamps SET {col} = ? WHERE rowid = "
                                  f"(SELECT min(rowid) FROM lamps)", (draw(sql_values),))
                    except sqlite3.Error:
                        pass
                if draw(st.integers(0, 3)) == 0:     # text that is not UTF-8
                    try:
                        c.execute(f"UPDATE lamps SET {draw(st.sampled_from(DB_COLUMNS))} = "
                                  f"CAST(X'80FF41' AS TEXT)")
                    except sqlite3.Error:
                        pass
                if draw(st.booleans()):
                    c.execute(f"PRAGMA user_version = {draw(st.sampled_from([0, 1, 3, -1, 2**31 - 1]))}")
                c.commit()
            finally:
                c.close()
        else:
            c = sqlite3.connect(p)
            cols = draw(st.lists(st.sampled_from(DB_COLUMNS + ["a", "b"]), unique=True, max_size=6))
            if cols:
                table = draw(st.sampled_from(["lamps", "lamps", "other"]))
                c.execute(f"CREATE TABLE {table} ({', '.join(cols)})")
                for _ in range(draw(st.integers(0, 2))):
                    c.execute(f"INSERT INTO {table} VALUES ({', '.join('?' * len(cols))})",
                              [draw(sql_values) for _ in cols])
            c.execute(f"PRAGMA user_version = {draw(st.sampled_from([0, 1, 2, 3]))}")
            c.commit()
            c.close()
        return p.read_bytes()


# ---------------------------------------------------------------- strategies: images

def encode_image(array, ext: str, **params) -> bytes:
    import cv2
    flags = []
    if ext == ".jpg" and "quality" in params:
        flags = [cv2.IMWRITE_JPEG_QUALITY, params["quality"]]
    ok, buf = cv2.imencode(ext, array, flags)
    assert ok
    return buf.tobytes()


@st.composite
def small_images(draw) -> bytes:
    """A tiny valid PNG or JPEG of random pixels (gray or colour)."""
    import numpy as np
    h, w = draw(st.integers(1, 48)), draw(st.integers(1, 48))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    shape = (h, w) if draw(st.booleans()) else (h, w, 3)
    kind = draw(st.sampled_from(["noise", "flat", "disc"]))
    if kind == "noise":
        a = rng.integers(0, 256, shape, dtype=np.uint8)
    else:
        a = np.full(shape, draw(st.integers(0, 255)), np.uint8)
        if kind == "disc":
            yy, xx = np.mgrid[:h, :w]
            a[(yy - h / 2) ** 2 + (xx - w / 2) ** 2 < (min(h, w) / 3) ** 2] = 255
    return encode_image(a, draw(st.sampled_from([".png", ".jpg"])))


def _ifd(bo: str, entries, next_offset=0) -> bytes:
    out = struct.pack(bo + "H", len(entries))
    for tag, typ, count, value in entries:
        out += struct.pack(bo + "HHI", tag, typ, count) + value[:4].ljust(4, b"\0")
    return out + struct.pack(bo + "I", next_offset)


@st.composite
def exif_blocks(draw) -> bytes:
    """A TIFF structure for an APP1 Exif segment: plausible tags with random types, counts,
    offsets and values (and sometimes a sub-IFD pointer anywhere)."""
    bo_mark = draw(st.sampled_from([b"II", b"MM", b"IM", b"\0\0"]))
    bo = ">" if bo_mark == b"MM" else "<"
    tags = [0x010F, 0x0110, 0x0112, 0x829A, 0x920A, 0xA002, 0xA003, 0xA20E, 0xA20F, 0xA210,
            0xA405, 0x8769, 0x829D, 0x8827]
    entries = []
    for _ in range(draw(st.integers(0, 8))):
        entries.append((draw(st.one_of(st.sampled_from(tags), st.integers(0, 0xFFFF))),
                        draw(st.one_of(st.integers(0, 12), st.integers(0, 0xFFFF))),
                        draw(st.one_of(st.integers(0, 8), st.integers(0, 2**32 - 1))),
                        draw(st.binary(min_size=4, max_size=4))))
    ifd_offset = draw(st.one_of(st.just(8), st.integers(0, 2**32 - 1)))
    head = bo_mark + struct.pack(bo + "HI", draw(st.sampled_from([42, 43, 0])), ifd_offset)
    tail = draw(st.binary(max_size=64))
    return head + _ifd(bo, entries, draw(st.sampled_from([0, 8, 2**32 - 1]))) + tail


def with_app1(jpeg: bytes, payload: bytes) -> bytes:
    """``jpeg`` with an APP1 segment right after SOI."""
    seg = b"Exif\0\0" + payload
    seg = seg[:65533 - 2]
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(seg) + 2) + seg + jpeg[2:]


@st.composite
def image_files(draw, valid_images: list[bytes]) -> bytes:
    """Image bytes: a real frame (a simulated photo), a tiny valid image, one of them damaged,
    a JPEG with junk EXIF, or junk."""
    kind = draw(st.sampled_from(["real", "small", "damaged", "damaged", "exif", "exif", "junk"]))
    if kind == "real":
        return draw(st.sampled_from(valid_images))
    if kind == "small":
        return draw(small_images())
    if kind == "damaged":
        return draw(bytes_variants(draw(st.one_of(st.sampled_from(valid_images), small_images()))))
    if kind == "exif":
        jpeg = draw(st.sampled_from([v for v in valid_images if v[:2] == b"\xff\xd8"]))
        payload = draw(st.one_of(exif_blocks(), st.binary(max_size=64)))
        return with_app1(jpeg, payload)
    return draw(st.one_of(st.binary(max_size=200),
                          st.binary(max_size=200).map(lambda b: b"\xff\xd8\xff" + b + b"\xff\xd9"),
                          st.binary(max_size=200).map(lambda b: b"\x89PNG\r\n\x1a\n" + b + b"IEND\xaeB`\x82")))


# ---------------------------------------------------------------- strategies: VCD

@st.composite
def vcd_files(draw, valid: bytes) -> bytes:
    """A VCD: the real one, damaged, or a random one built from VCD-ish lines."""
    kind = draw(st.sampled_from(["valid", "damaged", "built", "built", "built"]))
    if kind == "valid":
        return valid
    if kind == "damaged":
        return draw(bytes_variants(valid))
    wire_id = draw(st.sampled_from(["!", "#", "a", "!!", " ", "$", "led"]))
    name = draw(st.sampled_from(["led", "led", "LED", "other", "led[0]", ""]))
    width = draw(st.sampled_from(["1", "1", "2", "8", "0", "-1", "x"]))
    scale = draw(st.sampled_from(["1 ns", "1ns", "10 us", "100 ps", "1 s", "1 fs", "2 ns", "1 ks",
                                  "", "1 ns 1 ns", "1e3 ns"]))
    lines = draw(st.lists(st.sampled_from(["$date today $end", "$version x $end", "$comment c $end",
                                           "$scope module lamp $end", "$upscope $end", "$dumpvars",
                                           "$end", "$dumpoff", "$var", "$timescale"]), max_size=3))
    lines += [f"$timescale {scale} $end", f"$var wire {width} {wire_id} {name} $end"]
    if draw(st.integers(0, 5)):
        lines.append("$enddefinitions $end")
    t = 0
    for _ in range(draw(st.integers(0, 40))):
        step = draw(st.one_of(st.integers(0, 300_000), st.integers(-10, 10),
                              st.sampled_from([2**63, 2**64, 10**30, -2**63])))
        t = t + step if draw(st.integers(0, 8)) else step
        stamp = draw(st.one_of(st.just(str(t)), st.just(str(t)), st.sampled_from(["", "x", "1.5", "-3", "1e3"])))
        lines.append(f"#{stamp}")
        val = draw(st.sampled_from(["0", "1", "x", "z", "X", "b0 ", "b1 ", "b10 ", "r1.5 ", "2", ""]))
        lines.append(f"{val}{wire_id}")
    if draw(st.booleans()):
        lines.append(f"#{t + draw(st.integers(0, 10**7))}")
    text = draw(st.sampled_from(["\n", "\r\n", " "])).join(lines)
    return text.encode("utf-8", errors="replace")


# ---------------------------------------------------------------- a garbled lamp on TCP

def framed(body: str) -> bytes:
    from tools.framing import frame
    return frame(body)


class GarbleLamp(FakeLamp):
    """A lamp on 127.0.0.1 that answers each request with the next scripted reply.

    A reply is ("frame", body): a well-framed line; ("badcrc", body); ("raw", bytes): any bytes;
    ("silent", ""): no answer; ("hangup", ""): close the connection; ("proper", ""): what the
    real firmware answers.  After the script: proper answers.  ``banner``: bytes sent at
    connect (after a short delay), or None.
    """

    def __init__(self, banner: bytes | None, script: list):
        super().__init__()                  # the socket and thread of test_provision's FakeLamp
        self.banner = banner
        self.script = list(script)
        self.lamp_id = None

    def _session(self, conn):
        try:
            self._scripted(conn)
        except OSError:                     # the tool hung up mid-reply: wait for the next one
            pass

    def _scripted(self, conn):
        conn.settimeout(0.05)
        if self.banner is not None:
            time.sleep(0.02)
            conn.sendall(self.banner)
        buf = b""
        while not self._stop.is_set():
            try:
                chunk = conn.recv(256)
            except socket.timeout:
                continue
            if not chunk:
                return
            buf += chunk
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                kind, payload = self.script.pop(0) if self.script else ("proper", "")
                if kind == "hangup":
                    return
                if kind == "silent":
                    continue
                if kind == "frame":
                    conn.sendall(framed(payload))
                elif kind == "badcrc":
                    f = framed(payload)
                    conn.sendall(f[:-5] + (b"0000" if f[-5:-1] != b"0000" else b"FFFF") + b"\n")
                elif kind == "raw":
                    conn.sendall(payload)
                else:
                    conn.sendall(self._proper(line))

    def _proper(self, line: bytes) -> bytes:
        from tools.framing import FrameError, parse_line
        try:
            body = parse_line(line)
        except FrameError:
            return framed("ERR,FRAMING")
        cmd, *args = body.split(",")
        ident = "none" if self.lamp_id is None else str(self.lamp_id)
        if cmd == "INFO":
            return framed(f"INFO,fw=1.0.0,proto=1,id={ident},seq=0")
        if cmd == "GETID":
            return framed(f"ID,{ident}")
        if cmd == "SETID" and len(args) == 1 and args[0].isdigit() and int(args[0]) < 256:
            self.lamp_id = int(args[0])
            return framed(f"OK,SETID,{self.lamp_id}")
        return framed("ERR,UNKNOWN")


body_text = st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7E, blacklist_characters="$*"),
                    max_size=30)
reply_fields = st.one_of(
    st.sampled_from(["none", "0", "7", "17", "255", "256", "-1", "4_2", "+1", " 1", "", "1.0.0", "1", "2",
                     "99999", "CHECKSUM", "FRAMING", "TOOLONG", "RANGE", "ARGS", "UNKNOWN", "EEPROM",
                     "SETID", "fw=1.0.0", "proto=1", "proto=2", "proto=x", "id=none", "id=300", "id=",
                     "=", "==", "seq=0", "fw="]),
    body_text.filter(lambda s: "," not in s))


@st.composite
def reply_bodies(draw) -> str:
    kind = draw(st.sampled_from(["OK", "ID", "INFO", "ERR", "READY", "OK,SETID"])) \
        if draw(st.integers(0, 4)) else draw(body_text.filter(lambda s: "," not in s))
    return ",".join([kind] + draw(st.lists(reply_fields, max_size=5)))[:60]


lamp_replies = st.one_of(
    st.tuples(st.just("frame"), reply_bodies()),
    st.tuples(st.just("badcrc"), reply_bodies()),
    st.tuples(st.just("raw"), st.one_of(st.binary(max_size=40),
                                        st.binary(max_size=300).map(lambda b: b + b"\n"),
                                        reply_bodies().map(lambda s: ("$" + s + "*\n").encode()))),
    st.tuples(st.sampled_from(["silent", "hangup", "proper", "proper"]), st.just("")),
)
banners = st.one_of(
    st.none(),
    st.just(framed("READY,fw=1.0.0,proto=1,id=none")),
    reply_bodies().map(lambda s: framed("READY," + s.split(",", 1)[-1])),
    st.binary(max_size=60),
    st.binary(max_size=300).map(lambda b: b + b"\n"),
)
