"""Property-based fuzz of every command line and every file format the project reads (issue 13).

For every run of `vlp ...`, `tools/provision.py ...` and `python -m hil_sim serve ...`, on
random arguments and random or damaged input files (lamp CSVs and databases, JPEG/PNG photos
and their EXIF, camera profiles, OpenCV calibrations, VCD recordings, simulate's lamp JSON,
a lamp answering garbled serial lines):

1. the exit code is one of the command's documented exit codes (its --help);
2. no Python traceback (on stderr, or an exception escaping main());
3. no file changed on failure: inputs are byte-identical afterwards and no file appears in
   the working directory, except the declared outputs of a successful run.

Calls are in-process (fast); test_cli_subprocesses runs a few real processes.  The default
sizes keep the file well under a minute; the long run:

    VLP_FUZZ_EXAMPLES=500 .venv/bin/python -m pytest -q tests/test_fuzz_cli.py
    (VLP_FUZZ_RANDOM=1 as well: new inputs on each run instead of the reproducible ones)
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, strategies as st

from receiver import cli as vlp_cli
from tools import provision

from fuzz_helpers import (GarbleLamp, ROOT, banners, bytes_variants, check,
                          csv_files, db_files, encode_image, fuzz_settings, good_csv, image_files,
                          json_bytes, json_values, lamp_replies, make_db_bytes, mutated_dict,
                          name_text, numbers_text, option, options, run_and_check, safe_text, snapshot, vcd_files, workdir)

# ---------------------------------------------------------------- documented exit codes

DB_CODES = {0, 1, 2, 3, 7, 8}
LOCATE_CODES = {0, 1, 2, 3, 5, 8}
CAMERA_CODES = {0, 1, 2, 3, 4}
DECODE_CODES = {0, 1, 2}
WAVEFORM_CODES = {0, 1, 2}
SIMULATE_CODES = {0, 1, 2, 3}
EVAL_CODES = {0, 1, 2, 3}
PROVISION_CODES = {0, 2, 3, 4, 5, 6, 7, 8, 130}
SERVE_CODES = {0, 1, 2}

LAMPS = [(17, 0.0, 0.0, 2.5, 0.0875), (42, 0.6, 0.0, 2.5, 0.0875)]
PROFILE = {"name": "fuzz", "width": 160, "height": 120, "cx": 79.5, "cy": 59.5,
           "row_time_us": 11.0, "exposure_us": 83.0, "focal_px": 400.0}
PROFILE_KEYS = ["width", "height", "cx", "cy", "row_time_us", "exposure_us", "name", "fy_over_fx",
                "distortion", "readout_axis", "readout_reversed", "gamma", "focal_px", "focal_px_prior"]
TONE_HZ = 1 / (8 * 11e-6)            # the stripe image: 8 rows per period at 11 us per row


def vlp(*argv):
    return vlp_cli.main(list(argv))


def write(path, data: bytes | None) -> None:
    """Write ``data`` to ``path`` (None: make sure there is no such file)."""
    if data is not None:
        Path(path).write_bytes(data)


def write_photos_profile_and_db(data, assets, n_images: int) -> list[str]:
    """Random photos img0.jpg.., a random cam.json and lamps.db; the photos' names."""
    images = []
    for k in range(n_images):
        name = f"img{k}.jpg"
        write(name, data.draw(image_files(assets.images), label=name))
        images.append(name)
    write("cam.json", data.draw(profile_files(), label="cam.json"))
    write("lamps.db", data.draw(db_files(LAMPS), label="lamps.db"))
    return images


# ---------------------------------------------------------------- assets, made once

class Assets(types.SimpleNamespace):
    def __repr__(self):          # hypothesis prints the arguments of a failing example
        return "assets"


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz-assets")
    (d / "cam.json").write_text(json.dumps(PROFILE))
    images = {}
    for ext in (".jpg", ".png"):
        out = d / f"sim{ext}"
        code = vlp("simulate", str(out), "--profile", str(d / "cam.json"), "--seed", "1")
        assert code == 0
        images[ext] = out.read_bytes()
    rows = (np.arange(120) // 4 % 2 * 200 + 20).astype(np.uint8)    # period 8 rows
    stripes = np.repeat(rows[:, None], 160, axis=1)
    code = vlp("waveform", "--id", "17", "--seconds", "0.01", "--vcd", str(d / "w.vcd"))
    assert code == 0
    return Assets(
        jpeg=images[".jpg"], png=images[".png"], stripes=encode_image(stripes, ".png"),
        images=[images[".jpg"], images[".png"], encode_image(stripes, ".png"),
                encode_image(stripes, ".jpg")],
        vcd=(d / "w.vcd").read_bytes(), db=make_db_bytes(LAMPS))


# ---------------------------------------------------------------- file strategies

def mostly(*valid):
    """A valid value half of the time, else any number text."""
    return st.one_of(st.sampled_from(valid), numbers_text)



@st.composite
def profile_files(draw, *, max_side: int | None = None) -> bytes:
    """A camera profile: the good one, mutated, any JSON value, or bytes that are not JSON.
    ``max_side``: keep width/height small or absurd (simulate renders that many pixels)."""
    kind = draw(st.sampled_from(["good", "mutated", "mutated", "mutated", "json", "bytes"]))
    if kind == "good":
        return json.dumps(PROFILE).encode()
    if kind == "mutated":
        d = draw(mutated_dict(PROFILE, PROFILE_KEYS))
        if max_side is not None:
            for k in ("width", "height"):
                v = d.get(k)
                if isinstance(v, (int, float)) and not isinstance(v, bool) and max_side < abs(v) < 1e15:
                    d[k] = PROFILE[k]
        return json_bytes(d)
    if kind == "json":
        return json_bytes(draw(json_values))
    return draw(st.one_of(bytes_variants(json.dumps(PROFILE).encode()),
                          st.sampled_from([b"\xef\xbb\xbf" + json.dumps(PROFILE).encode(),
                                           b"[" * 100_000, b"\xff\xfe{", b""])))


OPENCV_YAML = """%YAML:1.0
---
image_width: {w}
image_height: {h}
camera_matrix: !!opencv-matrix
   rows: {r}
   cols: 3
   dt: d
   data: [ {k} ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: {n}
   dt: d
   data: [ {dist} ]
"""
OPENCV_XML = """<?xml version="1.0"?>
<opencv_storage>
<image_width>{w}</image_width>
<image_height>{h}</image_height>
<camera_matrix type_id="opencv-matrix">
  <rows>{r}</rows><cols>3</cols><dt>d</dt>
  <data>{k}</data></camera_matrix>
<distortion_coefficients type_id="opencv-matrix">
  <rows>1</rows><cols>{n}</cols><dt>d</dt>
  <data>{dist}</data></distortion_coefficients>
</opencv_storage>
"""
GOOD_K = [400.0, 0.0, 79.5, 0.0, 400.0, 59.5, 0.0, 0.0, 1.0]
cv_number = st.one_of(st.sampled_from(["160", "120", "0", "-1", "1e309", ".nan", ".inf", "nan", "x", "",
                                       "1.5", "[", "]", "{", ":", "!!opencv-matrix", "65536"]),
                      st.floats(allow_nan=False, allow_infinity=False).map(repr))


@st.composite
def opencv_files(draw) -> tuple[str, bytes]:
    """(suffix, content) of an OpenCV calibration: YAML/XML/JSON, good or junk."""
    suffix = draw(st.sampled_from([".yml", ".yaml", ".xml", ".json", ".txt"]))
    if suffix == ".json" or (suffix == ".txt" and draw(st.booleans())):
        base = {"camera_matrix": [GOOD_K[0:3], GOOD_K[3:6], GOOD_K[6:9]],
                "distortion_coefficients": [0.0] * 5, "image_width": 160, "image_height": 120}
        if draw(st.booleans()):
            base["camera_matrix"] = {"rows": 3, "cols": 3, "data": GOOD_K}
        return suffix, json_bytes(draw(st.one_of(mutated_dict(base), json_values)))
    k = list(map(repr, GOOD_K))
    dist = ["0.0"] * draw(st.sampled_from([5, 4, 8, 14, 3, 0]))
    for _ in range(draw(st.integers(0, 3))):
        target = draw(st.sampled_from(["k", "dist"]))
        seq = k if target == "k" or not dist else dist
        seq[draw(st.integers(0, len(seq) - 1))] = draw(cv_number)
    fields = dict(w=draw(st.one_of(st.just("160"), cv_number)), h=draw(st.one_of(st.just("120"), cv_number)),
                  r=draw(st.sampled_from(["3", "3", "2", "0", "x"])), n=len(dist), k=", ".join(k),
                  dist=", ".join(dist))
    template = OPENCV_XML if suffix == ".xml" else OPENCV_YAML
    text = template.format(**fields)
    if suffix == ".xml":
        text = text.replace(", ", " ")
    data = text.encode()
    if draw(st.integers(0, 3)) == 0:
        data = draw(bytes_variants(data))
    return suffix, data


@st.composite
def lamps_json_files(draw) -> bytes:
    """simulate --lamps: a JSON list of lamps, mutated, or anything."""
    base = [{"id": i, "position_m": [x, y, z], "radius_m": r} for i, x, y, z, r in LAMPS]
    kind = draw(st.sampled_from(["good", "mutated", "mutated", "json"]))
    if kind == "good":
        return json_bytes(base)
    if kind == "json":
        return draw(st.one_of(json_values.map(json_bytes), st.binary(max_size=40)))
    lamps = [draw(mutated_dict(lamp)) for lamp in base]
    return json_bytes(lamps if draw(st.integers(0, 4)) else lamps[:draw(st.integers(0, 1))])


# ================================================================ vlp db

@given(csv=csv_files(), db=st.data(), force=st.booleans(), db_first=st.booleans(),
       db_name=st.sampled_from(["lamps.db", "new.db", "sub", "missing/x.db", "/dev/null"]))
@fuzz_settings(60)
def test_db_import(assets, csv, db, force, db_first, db_name):
    """vlp db import: random CSVs into a missing, good, damaged or hand-edited database."""
    with workdir() as wd:
        (wd / "sub").mkdir()
        write("in.csv", csv)
        write("lamps.db", db.draw(db_files(LAMPS), label="lamps.db"))
        opts = ["--db", db_name] + (["--force"] if force else [])
        argv = ["db"] + (opts + ["import", "in.csv"] if db_first else ["import", "in.csv"] + opts)
        run_and_check(vlp_cli.main, argv, DB_CODES, outputs=[db_name])


@given(db=st.data(), action=st.sampled_from(["export", "export", "list"]),
       out=st.one_of(st.sampled_from([None, "out.csv", "old.csv", "sub", "missing/x.csv", "/dev/full",
                                      "/dev/null", "link.csv", "-"]), name_text))
@fuzz_settings(40)
def test_db_export_and_list(assets, db, action, out):
    """vlp db export/list of a missing, good, damaged or hand-edited database: the database is
    never changed (read-only), export writes only OUT."""
    with workdir() as wd:
        (wd / "sub").mkdir()
        Path("old.csv").write_text("old\n")
        os.symlink("target.csv", "link.csv")
        write("lamps.db", db.draw(db_files(LAMPS), label="lamps.db"))
        argv = ["db", action] + ([out] if action == "export" and out is not None else [])
        outputs = [out, "target.csv"] if action == "export" and out else []
        run_and_check(vlp_cli.main, argv, DB_CODES, outputs=outputs)


# ================================================================ vlp locate

@given(data=st.data(), n_images=st.integers(1, 2), solver=st.sampled_from([None, "default", "paper", "x"]),
       numbers=options({"--focal-px": mostly("400", "200"), "--gamma": mostly("1", "2.2")}),
       annotate=st.sampled_from([None, None, "ann.png", "ann", "{stem}.ann.png", "img0.jpg", "/dev/full",
                                 "missing/dir/", "sub"]))
@fuzz_settings(50)
def test_locate(assets, data, n_images, solver, numbers, annotate):
    """vlp locate: random/damaged photos, random camera profiles, databases and options."""
    with workdir() as wd:
        (wd / "sub").mkdir()
        images = write_photos_profile_and_db(data, assets, n_images)
        argv = ["locate", *images, "--db", "lamps.db", "--camera", "cam.json", *numbers]
        if solver:
            argv += ["--solver", solver]
        outputs = []
        if annotate:
            argv += ["--annotate", annotate]
            from receiver.cli.locate import annotation_paths
            outputs = [str(p).rstrip("/") for p in annotation_paths(annotate, images)] + [annotate.rstrip("/")]
        run = run_and_check(vlp_cli.main, argv, LOCATE_CODES, outputs=outputs,
                            partial={1: outputs, 5: outputs})
        for line in run.out.splitlines():
            fix = json.loads(line)
            assert fix.get("status") != "internal_error", \
                f"an exception inside locate, reported as JSON: {fix.get('message')}\nargv={argv}"


# ================================================================ vlp camera

@given(data=st.data(), use_image=st.booleans(), use_opencv=st.booleans(),
       numbers=options({"--row-time-us": numbers_text, "--exposure-us": numbers_text,
                        "--gamma": numbers_text, "--focal-px": numbers_text,
                        "--readout-axis": st.sampled_from(["rows", "columns", "diagonal"]),
                        "--name": safe_text, "--force": None}),
       out=st.sampled_from(["new.json", "new.json", "cam.json", "sub", "/dev/full", "missing/p.json"]))
@fuzz_settings(50)
def test_camera_init(assets, data, use_image, use_opencv, numbers, out):
    """vlp camera init --from-image (random/damaged JPEG/PNG, junk EXIF) and --from-opencv
    (junk YAML/XML/JSON), with random numbers."""
    with workdir() as wd:
        (wd / "sub").mkdir()
        Path("cam.json").write_text(json.dumps(PROFILE))
        argv = ["camera", "init", out, *numbers]
        if use_image:
            write("photo.jpg", data.draw(image_files(assets.images), label="photo.jpg"))
            argv += ["--from-image", "photo.jpg"]
        if use_opencv:
            suffix, content = data.draw(opencv_files(), label="calibration")
            write("calib" + suffix, content)
            argv += ["--from-opencv", "calib" + suffix]
        run_and_check(vlp_cli.main, argv, CAMERA_CODES, outputs=[out])


@given(data=st.data(), n_images=st.integers(1, 3), write_back=st.booleans(),
       tone=st.one_of(st.none(), st.just(f"{TONE_HZ:.6g}"), st.sampled_from(["1000", "10000"]), numbers_text),
       numbers=options({"--search-us": [numbers_text, numbers_text], "--gamma": numbers_text,
                        "--clock-tolerance": numbers_text}, max_options=2))
@fuzz_settings(50)
def test_camera_calibrate_rows(assets, data, n_images, write_back, tone, numbers):
    """vlp camera calibrate-rows: random photos (a tone stripe image among them), random
    profiles and numbers (nan, inf, negative) for every option."""
    with workdir():
        images = []
        for k in range(n_images):
            name = f"img{k}.png"
            write(name, data.draw(st.one_of(st.just(assets.stripes), image_files(assets.images)), label=name))
            images.append(name)
        write("cam.json", data.draw(st.one_of(st.just(json.dumps(PROFILE).encode()), profile_files()),
                                    label="cam.json"))
        argv = ["camera", "calibrate-rows", *images, "--camera", "cam.json", *numbers]
        if tone is not None:
            argv += option("--tone-hz", tone)
        if write_back:
            argv.append("--write")
        run_and_check(vlp_cli.main, argv, CAMERA_CODES, outputs=["cam.json"] if write_back else [])


@given(data=st.data(), n_images=st.integers(1, 3), write_back=st.booleans(),
       gamma=st.one_of(st.none(), numbers_text))
@fuzz_settings(25)
def test_camera_calibrate_focal(assets, data, n_images, write_back, gamma):
    """vlp camera calibrate-focal: random photos, profiles and databases."""
    with workdir():
        images = write_photos_profile_and_db(data, assets, n_images)
        argv = ["camera", "calibrate-focal", *images, "--camera", "cam.json", "--db", "lamps.db"]
        if gamma is not None:
            argv += option("--gamma", gamma)
        if write_back:
            argv.append("--write")
        run_and_check(vlp_cli.main, argv, CAMERA_CODES, outputs=["cam.json"] if write_back else [])


# ================================================================ vlp decode-waveform / waveform

@given(data=st.data(),
       rows=st.one_of(st.integers(1, 400).map(str), st.integers(3163, 10**12).map(str),
                      st.sampled_from(["0", "-5", "1.5", "x", "nan", ""])),
       trials=st.one_of(st.integers(1, 3).map(str), st.sampled_from(["0", "-1", "x", "2.0", "nan"])),
       numbers=options({"--exposure-us": mostly("83", "20", "300"), "--columns": mostly("1", "50", "200"),
                        "--seed": mostly("0", "7"), "--prior-error": mostly("0", "0.1"),
                        "--tolerance": mostly("0.2", "0.05"), "--gain-dn": mostly("180", "0", "1000"),
                        "--ambient-dn": mostly("20", "0", "300"), "--read-noise-dn": mostly("2", "0"),
                        "--electrons-per-dn": mostly("4", "0.01"), "--start-us": mostly("0", "1000", "-5"),
                        "--expect": mostly("17", "none", "42"), "--min-rate": mostly("0.9", "0", "1"),
                        "--wire": st.sampled_from(["led", "LED", "other", "", "!"])}, max_options=4),
       row_time=mostly("11", "20", "5"))
@fuzz_settings(60)
def test_decode_waveform(assets, data, rows, trials, numbers, row_time):
    """vlp decode-waveform: random VCD text (timestamps, values, headers) and numbers."""
    with workdir():
        write("w.vcd", data.draw(vcd_files(assets.vcd), label="w.vcd"))
        cols = [] if any(a.startswith("--columns") for a in numbers) else ["--columns", "50"]
        argv = ["decode-waveform", "w.vcd", *option("--row-time-us", row_time), *option("--rows", rows),
                *option("--trials", trials), *cols, *numbers]
        run_and_check(vlp_cli.main, argv, DECODE_CODES, outputs=[])


@given(lamp_id=st.one_of(st.sampled_from(["17", "none", "None", "0", "255"]), numbers_text),
       seconds=st.one_of(st.floats(1e-6, 0.02).map(repr),
                         st.sampled_from(["0", "-1", "nan", "inf", "101", "1e9", "abc", "", "-0"])),
       ppm=st.one_of(st.just(None), numbers_text),
       vcd=st.one_of(st.sampled_from(["w.vcd", "old.vcd", "sub", "/dev/full", "missing/w.vcd"]), name_text))
@fuzz_settings(40)
def test_waveform(lamp_id, seconds, ppm, vcd):
    """vlp waveform: random --id, --seconds, --clock-error-ppm and output paths."""
    with workdir() as wd:
        (wd / "sub").mkdir()
        Path("old.vcd").write_text("old\n")
        argv = ["waveform", *option("--id", lamp_id), *option("--seconds", seconds), "--vcd", vcd]
        if ppm is not None:
            argv += option("--clock-error-ppm", ppm)
        run_and_check(vlp_cli.main, argv, WAVEFORM_CODES, outputs=[vcd])


# ================================================================ vlp simulate

@given(data=st.data(),
       source=st.sampled_from(["default", "lamp", "lamps", "db"]),
       out=st.one_of(st.sampled_from(["s.jpg", "s.jpg", "s.png", "s.bmp", "s", "sub", "/dev/full",
                                      "missing/s.jpg", "t.jpg"]), name_text),
       numbers=options({"--focal-px": mostly("400", "100", "3000"), "--radius": mostly("0.0875", "0.5"),
                        "--position": [mostly("0.3", "0", "-1", "2.5")] * 3, "--pitch": mostly("10", "89", "180"),
                        "--roll": mostly("0", "30"), "--azimuth": mostly("0", "-90", "720"),
                        "--seed": mostly("0", "5"), "--quality": mostly("90", "1", "100"),
                        "--gamma": mostly("1", "2.2"), "--no-clutter": None,
                        "--preset": st.sampled_from(["default", "real-luminaire", "x"])}, max_options=5),
       vcd=st.lists(st.sampled_from(["17=w.vcd", "42=w.vcd", "17=missing.vcd", "x=w.vcd", "17", "=w.vcd",
                                     " 17=w.vcd", "17=sub"]), max_size=2))
@fuzz_settings(50)
def test_simulate(assets, data, source, out, numbers, vcd):
    """vlp simulate: numbers (nan, inf, negative, huge) for every option, random lamp sources
    (--lamp, --lamps JSON, --db), random --vcd recordings; a small --profile keeps it fast."""
    from receiver.simulate import truth_path_for
    with workdir() as wd:
        (wd / "sub").mkdir()
        (wd / "t.truth.json").mkdir()          # t.jpg's ground truth cannot be written
        write("cam.json", data.draw(profile_files(max_side=400), label="cam.json"))
        write("w.vcd", data.draw(vcd_files(assets.vcd), label="w.vcd"))
        argv = ["simulate", out, "--profile", "cam.json", *numbers]
        if source == "lamp":
            for _ in range(data.draw(st.integers(1, 2), label="n --lamp")):
                argv += ["--lamp"] + [data.draw(st.one_of(st.sampled_from(["17", "0", "2.5"]), numbers_text)
                                                .filter(lambda s: not s.startswith("-")), label="--lamp")
                                      for _ in range(4)]
        elif source == "lamps":
            write("lamps.json", data.draw(lamps_json_files(), label="lamps.json"))
            argv += ["--lamps", "lamps.json"]
        elif source == "db":
            write("lamps.db", data.draw(db_files(LAMPS), label="lamps.db"))
            argv += ["--db", "lamps.db"]
        for v in vcd:
            argv += ["--vcd", v]
        outputs = [out, str(truth_path_for(out))]
        run_and_check(vlp_cli.main, argv, SIMULATE_CODES, outputs=outputs, timeout_s=60)


# ================================================================ vlp eval (argument errors only)

EXPERIMENTS = ("static", "posture", "focal", "decode", "dynamic", "latency", "calibrated", "third_lamp",
               "bound", "all", "summary")


@given(data=st.data(), out=st.sampled_from(["out", "file.txt", "missing/dir", ""]))
@fuzz_settings(25)
def test_eval_bad_arguments(data, out):
    """vlp eval with an invalid experiment name or --workers/--seed value: never runs anything."""
    experiment = data.draw(st.one_of(st.sampled_from(EXPERIMENTS), safe_text), label="experiment")
    bad_workers = st.one_of(st.integers(-10**6, 0).map(str), st.sampled_from(["x", "1.5", "", "nan", "1e3"]))
    if experiment in EXPERIMENTS:
        workers = data.draw(bad_workers, label="--workers")
    else:
        workers = data.draw(st.one_of(st.none(), st.integers(1, 4).map(str), bad_workers), label="--workers")
    with workdir():
        Path("file.txt").write_text("x")
        argv = ["eval", experiment, "--out", out, "--quick"]
        if workers is not None:
            argv += option("--workers", workers)
        if data.draw(st.booleans(), label="seed"):
            argv += option("--seed", data.draw(numbers_text, label="--seed"))
        run = run_and_check(vlp_cli.main, argv, EVAL_CODES, outputs=[])
        assert run.code != 0, f"vlp eval ran with {argv}"


# ================================================================ tools/provision.py

REFUSED = "socket://127.0.0.1:1"
FAST = ["--timeout", "0.15", "--retries", "1", "--banner-timeout", "0.2"]
position_text = st.one_of(
    st.tuples(*[st.floats(-20, 20).map(lambda x: f"{x:.3f}")] * 3).map(",".join),
    st.lists(numbers_text, min_size=0, max_size=4).map(",".join),
    safe_text)


@given(data=st.data(),
       command=st.sampled_from(["info", "get-id", "set-id", "set-id", "set-id", "batch"]),
       port=st.sampled_from([REFUSED, REFUSED, REFUSED, "socket://127.0.0.1:notaport", "socket://",
                             "bogus://x", "rfc2217://127.0.0.1:1", "/nonexistent/tty", "", "nofile"]),
       link=options({"--baud": numbers_text, "--timeout": numbers_text, "--retries": numbers_text,
                     "--banner-timeout": numbers_text}, max_options=2),
       db_name=st.sampled_from(["lamps.db", "lamps.db", "new.db", "sub", "missing/x.db"]))
@fuzz_settings(50)
def test_provision_arguments(data, command, port, link, db_name):
    """provision.py with random IDs, --at, --radius, --label, link options and plans, on a
    port that does not connect: a documented code, and no database appears or changes."""
    with workdir() as wd:
        (wd / "sub").mkdir()
        write("lamps.db", data.draw(db_files(LAMPS), label="lamps.db"))
        argv = ["--port", port, *link, command]
        if command == "set-id":
            ident = data.draw(st.one_of(st.none(), st.integers(0, 300).map(str), numbers_text), label="ID")
            if ident is None:
                argv.append("--next-free")
            else:
                argv += ["--", ident] if ident.startswith("-") and data.draw(st.booleans()) else [ident]
            argv += data.draw(options({"--at": position_text, "--radius": numbers_text,
                                       "--label": st.one_of(safe_text, st.sampled_from(["hall\x1b[2J", "a\nb", "\x9b"])),
                                       "--force": None, "--next-free": None}), label="set-id options")
            argv += ["--db", db_name]
        elif command == "batch":
            write("plan.csv", data.draw(st.one_of(csv_files(), st.just(good_csv(LAMPS[:1]))), label="plan.csv"))
            argv += ["plan.csv", "--db", db_name, "--wait", "0.2"]
            if data.draw(st.booleans(), label="--force"):
                argv.append("--force")
        # A port that does not refuse would wait --timeout per attempt: keep those short.
        if port != REFUSED:
            argv = argv[:2 + len(link)] + FAST + argv[2 + len(link):]
        run_and_check(provision.main, argv, PROVISION_CODES, outputs=[], timeout_s=30)


@given(data=st.data(), banner=banners, script=st.lists(lamp_replies, max_size=6),
       command=st.sampled_from(["info", "get-id", "set-id", "set-id-record", "set-id-next-free", "batch"]),
       existing_db=st.booleans())
@fuzz_settings(30)
def test_provision_against_a_garbled_lamp(data, banner, script, command, existing_db):
    """provision.py against a lamp that answers with random, garbled or missing lines."""
    with workdir(), GarbleLamp(banner, script) as lamp:
        if existing_db:
            Path("lamps.db").write_bytes(make_db_bytes(LAMPS))
        argv = ["--port", lamp.url, *FAST]
        outputs = []
        if command in ("info", "get-id"):
            argv.append(command)
        elif command == "set-id":
            argv += ["set-id", "7"]
        elif command == "set-id-record":
            argv += ["set-id", "7", "--at", "1,2,3", "--label", "hall"]
            outputs = ["lamps.db"]
        elif command == "set-id-next-free":
            argv += ["set-id", "--next-free", "--at", "3,2,1"]
            outputs = ["lamps.db"]
        else:
            Path("plan.csv").write_bytes(good_csv([(9, 5.0, 5.0, 3.0, 0.1)]))
            argv += ["batch", "plan.csv", "--wait", "0.3"]
            outputs = ["lamps.db"]
        run_and_check(provision.main, argv, PROVISION_CODES, outputs=outputs, timeout_s=30)


# ================================================================ python -m hil_sim serve (arguments)

@given(args=options({"--lamps": numbers_text, "--port": numbers_text,
                     "--cut-after-eeprom-writes": numbers_text, "--erase": None}),
       junk=st.lists(st.sampled_from(["--bogus", "x", "--lamps", "-1"]), max_size=1))
@fuzz_settings(40)
def test_hil_sim_serve_arguments(monkeypatch, args, junk):
    """python -m hil_sim serve: random numbers for every option.  The bench itself is
    replaced by a stand-in that starts and stops at once (no lamp_sim processes)."""
    import hil_sim.__main__ as hil_main
    from hil_sim import serve

    class Bench:
        def __init__(self, n_lamps, port, eeprom_dir, cut_after):
            pass

        def start(self):
            pass

        def watch(self, stop):
            pass

        def stop(self):
            pass

    monkeypatch.setattr(serve, "Bench", Bench)
    monkeypatch.setattr(serve, "firmware_path", lambda *a: None)
    monkeypatch.setattr(serve, "harness_path", lambda *a: None)
    monkeypatch.setattr(serve, "signal", types.SimpleNamespace(SIGINT=2, SIGTERM=15, signal=lambda *a: None))
    with workdir() as wd:
        (wd / "ee").mkdir()
        (wd / "ee" / "lamp1.eeprom").write_bytes(b"\xff" * 16)
        argv = ["serve", *args, *junk, "--eeprom-dir", "ee"]
        run_and_check(hil_main.main, argv, SERVE_CODES, outputs=["ee", "ee/lamp1.eeprom"])


# ================================================================ real processes

VLP = [sys.executable, "-c", "import sys; from receiver import cli; sys.exit(cli.main())"]
PROVISION = [sys.executable, str(ROOT / "tools" / "provision.py")]
SERVE = [sys.executable, "-m", "hil_sim", "serve"]


def run_process(cmd, documented, *, outputs=(), stdin=b""):
    cwd = Path.cwd()
    before = snapshot(cwd)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run(cmd, cwd=cwd, input=stdin, capture_output=True, timeout=120, env=env)
    after = snapshot(cwd)
    from fuzz_helpers import Run
    err = p.stderr.decode("utf-8", "replace")
    run = Run([os.fsdecode(c) if isinstance(c, bytes) else c for c in cmd], p.returncode,
              p.stdout.decode("utf-8", "replace"), err, None, 0.0)
    check(run, documented, before, after, outputs=outputs)
    return run


@given(data=st.data(), which=st.sampled_from(["db import", "db import -", "locate", "decode-waveform",
                                              "waveform", "provision", "serve"]))
@fuzz_settings(8)
def test_cli_subprocesses(assets, data, which):
    """A few runs as real processes: real stdin/stdout, argv bytes that are not UTF-8."""
    odd_name = st.sampled_from([b"w.vcd", b"\xff.vcd", "é.vcd".encode(), b"a\x1b[2J.vcd"])
    with workdir():
        if which.startswith("db import"):
            csv = data.draw(csv_files(), label="csv")
            if which.endswith("-"):
                run_process(VLP + ["db", "import", "-", "--db", "lamps.db"], DB_CODES,
                            outputs=["lamps.db"], stdin=csv)
            else:
                write("in.csv", csv)
                run_process(VLP + ["db", "import", "in.csv", "--db", "lamps.db"], DB_CODES,
                            outputs=["lamps.db"])
        elif which == "locate":
            write("img.jpg", data.draw(image_files(assets.images), label="img.jpg"))
            write("cam.json", data.draw(profile_files(), label="cam.json"))
            write("lamps.db", assets.db)
            run_process(VLP + ["locate", "img.jpg", "--db", "lamps.db", "--camera", "cam.json"], LOCATE_CODES)
        elif which == "decode-waveform":
            name = data.draw(odd_name, label="vcd name")
            write(os.fsdecode(name), data.draw(vcd_files(assets.vcd), label="vcd"))
            run_process(VLP + ["decode-waveform", name, "--row-time-us", "11", "--rows", "200",
                               "--trials", "2"], DECODE_CODES)
        elif which == "waveform":
            name = data.draw(odd_name, label="vcd name")
            run_process(VLP + ["waveform", "--id", "17", "--seconds", "0.01", "--vcd", name], WAVEFORM_CODES,
                        outputs=[os.fsdecode(name)])
        elif which == "provision":
            ident = data.draw(st.one_of(st.integers(0, 300).map(str), numbers_text.filter(
                lambda s: "\x00" not in s)), label="ID")
            label = data.draw(st.sampled_from([b"hall", b"\xff\xfe", b"caf\xc3\xa9", b"a\x1b[2J"]), label="label")
            run_process(PROVISION + ["--port", REFUSED, "set-id", ident, "--at", "1,2,3", "--label", label],
                        PROVISION_CODES)
        else:
            args = data.draw(options({"--lamps": numbers_text, "--port": numbers_text}), label="args")
            args = [a for a in args if "\x00" not in a]
            # Only argument errors: a valid command line would start a bench.
            run_process(SERVE + args + ["--cut-after-eeprom-writes", "0"], SERVE_CODES)


# ================================================================ inputs the fuzz found

def _yaml(**kw) -> bytes:
    fields = dict(w="160", h="120", r="3", n=5, k=", ".join(map(repr, GOOD_K)), dist=", ".join(["0.0"] * 5))
    fields.update(kw)
    return OPENCV_YAML.format(**fields).encode()


def _schema_not_utf8(assets) -> bytes:
    b = bytearray(assets.db)
    b[b.find(b"CREATE TABLE lamps") + 7] = 0x80
    return bytes(b)


# (files to write, argv, main, documented codes, outputs on success); the minimal inputs of the
# failures hypothesis found, kept so that every run checks them (each one asserts the same
# three properties as the fuzz).
FOUND = {
    "opencv-matrix-rows-mismatch": (lambda a: {"calib.yml": _yaml(r="2")},
                                    ["camera", "init", "new.json", "--from-opencv", "calib.yml"], "vlp", CAMERA_CODES, ["new.json"]),
    "opencv-matrix-nonnumeric": (lambda a: {"calib.yml": _yaml(k="nan, " + ", ".join(map(repr, GOOD_K[1:])))},
                                 ["camera", "init", "new.json", "--from-opencv", "calib.yml"], "vlp", CAMERA_CODES, ["new.json"]),
    "opencv-image-size-inf": (lambda a: {"calib.yml": _yaml(h="1e309")},
                              ["camera", "init", "new.json", "--from-opencv", "calib.yml"], "vlp", CAMERA_CODES, ["new.json"]),
    "init-image-1x1": (lambda a: {"p.png": encode_image(np.zeros((1, 1), np.uint8), ".png")},
                       ["camera", "init", "new.json", "--from-image", "p.png"], "vlp", CAMERA_CODES, ["new.json"]),
    "calibrate-rows-deep-json": (lambda a: {"img.png": a.stripes, "cam.json": b"[" * 100_000},
                                 ["camera", "calibrate-rows", "img.png", "--camera", "cam.json"], "vlp", CAMERA_CODES, []),
    "calibrate-rows-write-with-bad-image": (
        lambda a: {"img.png": a.stripes, "bad.png": b"junk", "cam.json": json.dumps(PROFILE).encode()},
        ["camera", "calibrate-rows", "img.png", "bad.png", "--camera", "cam.json", "--tone-hz", f"{TONE_HZ:.6g}",
         "--write"], "vlp", CAMERA_CODES, ["cam.json"]),
    "profile-huge-int": (lambda a: {"img.jpg": a.jpeg, "lamps.db": a.db,
                                    "cam.json": json.dumps(dict(PROFILE, cx=10**400)).encode()},
                         ["locate", "img.jpg", "--db", "lamps.db", "--camera", "cam.json"], "vlp", LOCATE_CODES, []),
    "locate-annotate-dir-before-checks": (lambda a: {"a.jpg": a.jpeg, "b.jpg": a.jpeg,
                                                     "cam.json": json.dumps(PROFILE).encode()},
                                          ["locate", "a.jpg", "b.jpg", "--db", "missing.db", "--camera", "cam.json",
                                           "--annotate", "ann"], "vlp", LOCATE_CODES, []),
    "option-equals-double-dash": (lambda a: {"img.jpg": a.jpeg, "lamps.db": a.db, "cam.json": json.dumps(PROFILE).encode()},
                                  ["locate", "img.jpg", "--db", "lamps.db", "--camera", "cam.json", "--gamma=--"],
                                  "vlp", LOCATE_CODES, []),
    "provision-option-equals-double-dash": (lambda a: {}, ["--port", REFUSED, "--timeout=--", "get-id"], "provision",
                                            PROVISION_CODES, []),
    "waveform-ppm-nan": (lambda a: {}, ["waveform", "--id", "17", "--seconds", "0.01", "--vcd", "w.vcd",
                                        "--clock-error-ppm", "nan"], "vlp", WAVEFORM_CODES, ["w.vcd"]),
    "simulate-no-extension": (lambda a: {"cam.json": json.dumps(PROFILE).encode()},
                              ["simulate", "s", "--profile", "cam.json"], "vlp", SIMULATE_CODES, ["s", "s.truth.json"]),
    "simulate-missing-db": (lambda a: {"cam.json": json.dumps(PROFILE).encode()},
                            ["simulate", "s.jpg", "--profile", "cam.json", "--db", "lamps.db"], "vlp", SIMULATE_CODES,
                            ["s.jpg", "s.truth.json"]),
    "simulate-gamma-zero": (lambda a: {"cam.json": json.dumps(PROFILE).encode()},
                            ["simulate", "s.jpg", "--profile", "cam.json", "--gamma", "0"], "vlp", SIMULATE_CODES,
                            ["s.jpg", "s.truth.json"]),
    "simulate-truth-unwritable": (lambda a: {"cam.json": json.dumps(PROFILE).encode(), "t.truth.json/": None},
                                  ["simulate", "t.jpg", "--profile", "cam.json"], "vlp", SIMULATE_CODES,
                                  ["t.jpg", "t.truth.json"]),
    "db-schema-not-utf8": (lambda a: {"lamps.db": _schema_not_utf8(a)}, ["db", "list"], "vlp", DB_CODES, []),
}


@pytest.mark.parametrize("name", sorted(FOUND))
def test_found_by_the_fuzz(assets, name):
    files, argv, which, documented, outputs = FOUND[name]
    with workdir():
        for path, content in files(assets).items():
            if path.endswith("/"):
                Path(path).mkdir()
            else:
                Path(path).write_bytes(content)
        main = vlp_cli.main if which == "vlp" else provision.main
        run_and_check(main, argv, documented, outputs=outputs)
