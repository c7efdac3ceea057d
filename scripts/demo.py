"""End-to-end demo on simulated hardware: flash, provision, record, decode, locate.

    make demo            # or: .venv/bin/python scripts/demo.py --out out/demo

1. The firmware as built for the ATmega328P (flash and RAM use).
2. Two blank simulated boards that hold only Optiboot; real avrdude flashes the firmware
   into each over the simulated serial port.
3. tools/provision.py gives each lamp its ID over serial and records it in the lamp
   database; `vlp db list` shows the rows.
4. Each lamp is power-cycled and its LED pin recorded to VCD; `vlp decode-waveform`
   decodes each recording through the rolling-shutter camera model at several row times.
5. `vlp simulate` renders a phone photo of the two lamps from the recorded waveforms and
   `vlp locate` computes the camera's pose and focal length from it, with an annotated image.
6. `vlp camera calibrate-focal` fits the phone's focal length once to a few more photos and
   writes it into the profile; `vlp locate` then uses it.

Every step prints the command a user would type.  Exit status 0 when every step worked.
"""
from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from hil_sim.lamp import SimLamp, build

ROOT = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent
LAMPS = [(17, (0.0, 0.0, 2.5)), (42, (0.6, 0.0, 2.5))]    # the paper's pair, metres
ROW_TIMES_US = (8, 11, 18, 22)
EXPOSURE_US = 83
# A Ø175 mm lamp seen from 2 m below at f = 3000 px spans about 260 rows.
LAMP_ROWS = 260
CAMERA = {"width": 4032, "height": 3024, "cx": 2015.5, "cy": 1511.5,
          "row_time_us": 11.0, "exposure_us": EXPOSURE_US, "readout_axis": "rows",
          "focal_px_prior": 3000.0}
POSE = {"position": (0.45, 0.3, 0.5), "pitch": -12.0, "roll": -6.0, "azimuth": 30.0}
FOCAL_PX = 3150.0
# Calibration photos of the same phone, aimed at the lamps from around the room:
# (position m, pitch, roll, azimuth deg).
CALIBRATION_POSES = [((-0.6, -0.5, 0.5), 14.0, -24.7, 0.0), ((1.2, 0.6, 0.6), -16.1, 24.5, 60.0),
                     ((-0.4, 0.8, 0.4), -20.9, -17.3, -40.0), ((1.1, -0.7, 0.5), 19.3, 20.7, 120.0),
                     ((0.3, -0.9, 0.7), 26.6, 0.0, 200.0)]


class StepFailed(RuntimeError):
    pass


def banner(text: str) -> None:
    print(f"\n=== {text} " + "=" * max(0, 70 - len(text)), flush=True)


def run(cmd: list, *, check: bool = True, quiet: bool = False) -> subprocess.CompletedProcess:
    """Run a command as a user would, echoing it; raises StepFailed on a non-zero exit."""
    shown = [Path(c).name if i == 0 else str(c) for i, c in enumerate(cmd)]
    print("$ " + shlex.join(shown), flush=True)
    proc = subprocess.run([str(c) for c in cmd], cwd=ROOT, text=True,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    if not quiet or proc.returncode != 0:
        sys.stdout.write(proc.stdout)
        sys.stdout.flush()
    if check and proc.returncode != 0:
        raise StepFailed(f"{shown[0]} exited {proc.returncode}")
    return proc


def step_firmware() -> Path:
    banner("1. firmware for the ATmega328P (Arduino Nano/Uno)")
    fw = build("firmware")
    run(["avr-size", "--format=berkeley", fw / "lamp.elf"])
    return fw


def step_flash(fw: Path, work: Path) -> list[SimLamp]:
    banner("2. flash two blank boards through Optiboot with avrdude")
    lamps = []
    for lamp_id, _ in LAMPS:
        board = work / f"lamp{lamp_id}"
        board.mkdir(parents=True, exist_ok=True)
        for stale in ("eeprom.bin", "flash.bin"):
            (board / stale).unlink(missing_ok=True)
        lamp = SimLamp(board, firmware=False, bootloader=True, flash=board / "flash.bin").start()
        print(f"board for lamp {lamp_id}: simulated ATmega328P with Optiboot on {lamp.url}")
        run(["avrdude", "-q", "-c", "arduino", "-p", "atmega328p",
             "-P", f"net:127.0.0.1:{lamp.port}", "-U", f"flash:w:{fw / 'lamp.hex'}:i"],
            quiet=True)
        lamps.append(lamp)
    return lamps


def step_provision(lamps: list[SimLamp], db: Path) -> None:
    banner("3. provision the IDs over serial and record the lamps in the database")
    db.unlink(missing_ok=True)
    for lamp, (lamp_id, at) in zip(lamps, LAMPS):
        run([sys.executable, ROOT / "tools" / "provision.py", "--port", lamp.url,
             "set-id", str(lamp_id), "--at", ",".join(map(str, at)), "--db", db])
    run([VENV_BIN / "vlp", "db", "list", "--db", db])


def step_record(lamps: list[SimLamp], work: Path, seconds: float) -> dict[int, Path]:
    banner("4. power-cycle each lamp, record its LED, decode it through the camera model")
    vcds = {}
    for lamp, (lamp_id, _) in zip(lamps, LAMPS):
        vcd = work / f"lamp{lamp_id}.vcd"
        lamp.stop()
        lamp.power_cycle(vcd=vcd, port=None, seconds=seconds)
        result = lamp.wait(timeout=60 + 20 * seconds)
        if result.kind != "DONE":
            raise StepFailed(f"recording lamp {lamp_id} ended with {result.line}")
        print(f"lamp {lamp_id}: {seconds:g} s of its LED pin recorded -> {vcd.relative_to(ROOT)}")
        vcds[lamp_id] = vcd
    for lamp_id, vcd in vcds.items():
        for row_time_us in ROW_TIMES_US:
            run([VENV_BIN / "vlp", "decode-waveform", vcd, "--row-time-us", str(row_time_us),
                 "--exposure-us", str(EXPOSURE_US), "--rows", str(LAMP_ROWS),
                 "--trials", "50", "--seed", "1"])
    return vcds


def simulate_photo(image: Path, camera: Path, db: Path, vcds: dict[int, Path], position, pitch, roll,
                   azimuth, seed: int, quiet: bool = False) -> None:
    cmd = [VENV_BIN / "vlp", "simulate", image, "--profile", camera, "--db", db,
           "--focal-px", str(FOCAL_PX), "--position", *map(str, position),
           "--pitch", str(pitch), "--roll", str(roll), "--azimuth", str(azimuth), "--seed", str(seed)]
    for lamp_id, vcd in vcds.items():
        cmd += ["--vcd", f"{lamp_id}={vcd}"]
    run(cmd, quiet=quiet)


def locate_and_report(image: Path, db: Path, camera: Path, solver: str, name: str, work: Path) -> None:
    annotated = work / f"{name}.png"
    proc = run([VENV_BIN / "vlp", "locate", image, "--db", db, "--camera", camera,
                "--solver", solver, "--annotate", annotated], quiet=True, check=False)
    fix = json.loads(proc.stdout)
    (work / f"{name}.json").write_text(json.dumps(fix, indent=2) + "\n")
    if fix["status"] != "ok":
        raise StepFailed(f"vlp locate --solver {solver}: {fix['status']}: {fix['message']}")
    angles = fix["euler_deg"]
    err_cm = 100 * np.linalg.norm(np.array(fix["position_m"]) - np.array(POSE["position"]))
    print(f"  {solver:7s} solver: {fix['status']}, position {fix['position_m']} m "
          f"(error {err_cm:.2f} cm), pitch {angles['pitch']:.2f} roll {angles['roll']:.2f} "
          f"azimuth {angles['azimuth']:.2f} deg, focal {fix['focal_px']:.1f} px "
          f"({fix['focal_source']}), lamps {[lamp['id'] for lamp in fix['lamps']]}")
    print(f"  full JSON: {(work / f'{name}.json').relative_to(ROOT)}, "
          f"annotated image: {annotated.relative_to(ROOT)}")


def step_locate(db: Path, vcds: dict[int, Path], work: Path) -> Path:
    banner("5. a phone photo of both lamps -> 6-DoF pose and focal length")
    camera = work / "camera.json"
    camera.write_text(json.dumps(CAMERA, indent=2) + "\n")
    image = work / "ceiling.jpg"
    simulate_photo(image, camera, db, vcds, POSE["position"], POSE["pitch"], POSE["roll"], POSE["azimuth"], 7)
    print(f"truth: position {POSE['position']} m, pitch {POSE['pitch']} roll {POSE['roll']} "
          f"azimuth {POSE['azimuth']} deg, focal {FOCAL_PX} px (unknown to the solver)")
    for solver in ("paper", "default"):
        locate_and_report(image, db, camera, solver, f"ceiling_{solver}", work)
    return image


def step_calibrate_focal(db: Path, vcds: dict[int, Path], work: Path, image: Path) -> None:
    banner("6. the phone's focal length, once, from a few photos -> every fix uses it")
    camera = work / "camera.json"
    calibrated = work / "camera_calibrated.json"
    calibrated.write_text(camera.read_text())
    photos = []
    for k, (position, pitch, roll, azimuth) in enumerate(CALIBRATION_POSES):
        photos.append(work / f"calibration_{k}.jpg")
        simulate_photo(photos[-1], camera, db, vcds, position, pitch, roll, azimuth, 20 + k, quiet=True)
    print(f"rendered {len(photos)} calibration photos (out/demo/calibration_*.jpg), focal {FOCAL_PX} px")
    run([VENV_BIN / "vlp", "camera", "calibrate-focal", *photos, "--camera", calibrated, "--db", db, "--write"])
    locate_and_report(image, db, calibrated, "default", "ceiling_calibrated", work)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/demo", help="output directory (default: %(default)s)")
    parser.add_argument("--seconds", type=float, default=0.2,
                        help="simulated seconds of LED to record per lamp (default: %(default)s)")
    args = parser.parse_args(argv)
    work = (ROOT / args.out).resolve()
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    lamps: list[SimLamp] = []
    try:
        fw = step_firmware()
        lamps = step_flash(fw, work)
        step_provision(lamps, work / "lamps.db")
        vcds = step_record(lamps, work, args.seconds)
        image = step_locate(work / "lamps.db", vcds, work)
        step_calibrate_focal(work / "lamps.db", vcds, work, image)
    except StepFailed as exc:
        print(f"\ndemo FAILED: {exc}", file=sys.stderr)
        return 1
    finally:
        for lamp in lamps:
            if lamp.running:
                lamp.stop()
    print(f"\ndemo finished in {time.monotonic() - t0:.0f} s; outputs in {work.relative_to(ROOT)}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
