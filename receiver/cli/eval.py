"""`vlp eval`: re-run an experiment of the paper on simulated frames, both solvers side by side.

    vlp eval static --out reports/static/            # 10 installations, 1470 frames, tens of minutes
    vlp eval static --out /tmp/s --installations 1   # one installation (and phone), 30 frames per point
    vlp eval prior --out reports/prior/              # ours with its installation prior mismatched
    vlp eval decode --out /tmp/decode --quick        # a handful of frames, seconds
    vlp eval calibrated --out reports/calibrated/    # f calibrated once per phone from photos, then the grid
    vlp eval third_lamp --out reports/third_lamp/    # the grid with a third lamp in view (10 installations)
    vlp eval track --out reports/track/              # vlp track on walks (video), minutes
    vlp eval bound --out reports/bound/              # Cramér–Rao bound vs the measured numbers, minutes
    vlp eval all --out reports/                      # every experiment into reports/NAME/
    vlp eval summary --out reports/                  # rebuild reports/README.md only

Writes report.md, PNG figures, summary.json and records.json into --out, then rebuilds the
headline table README.md in the parent directory (in --out itself for `all` and `summary`),
unless a README.md there was not written by vlp eval (it is never overwritten).
Progress goes to stderr.  Exit codes: 0 done, 2 bad arguments (argparse), 3 bad value,
1 the experiment failed.
"""
from __future__ import annotations

import argparse
import importlib
import sys
import traceback
from pathlib import Path

from ..eval import EXPERIMENTS, MULTI_INSTALLATION as MULTI
from ..eval.installations import DEFAULT_INSTALLATIONS
from .numbers import ascii_int, range_error

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("experiment", choices=EXPERIMENTS + ("all", "summary"),
                        help="which experiment (all: every one; summary: only the headline table)")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output directory (for all/summary: the reports directory)")
    parser.add_argument("--quick", action="store_true", help="a tiny run (a handful of frames), for tests")
    parser.add_argument("--workers", type=ascii_int, default=2, help="worker processes (default: %(default)s)")
    parser.add_argument("--seed", type=ascii_int, default=0, help="seed of poses, noise and installation (default: 0)")
    parser.add_argument("--installations", type=ascii_int, default=None, metavar="N",
                        help="installations (lamp tilts and survey errors, seeds SEED..SEED+N-1) of the experiments "
                             "that take several: " + ", ".join(MULTI) + f" (default: {DEFAULT_INSTALLATIONS})")


def run(args) -> int:
    from ..eval.summary import ForeignReadmeError, write_readme
    if args.workers < 1:
        print(f"vlp eval: --workers must be at least 1, got {args.workers}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.installations is not None and args.installations < 1:
        print(f"vlp eval: --installations must be at least 1, got {args.installations}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if bad := range_error("--seed", args.seed, 0):
        print(f"vlp eval: {bad}", file=sys.stderr)
        return EXIT_BAD_INPUT
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        print(f"vlp eval: --out {out} exists and is not a directory", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.experiment == "summary":
        try:
            print(f"wrote {write_readme(out)}")
        except ForeignReadmeError as e:
            print(f"vlp eval: {e}", file=sys.stderr)
            return EXIT_BAD_INPUT
        return EXIT_OK
    names = EXPERIMENTS if args.experiment == "all" else (args.experiment,)
    for name in names:
        target = out / name if args.experiment == "all" else out
        module = importlib.import_module(f"receiver.eval.{name}")
        try:
            extra = {}
            if name in MULTI:
                extra["installations"] = DEFAULT_INSTALLATIONS if args.installations is None else args.installations
            module.run(target, quick=args.quick, workers=args.workers, seed=args.seed, **extra)
        except KeyboardInterrupt:
            print(f"\nvlp eval: {name} interrupted", file=sys.stderr)
            return EXIT_FAILED
        except Exception as e:      # an experiment bug must not look like success
            traceback.print_exc()
            print(f"vlp eval: {name} failed: {e}", file=sys.stderr)
            return EXIT_FAILED
        print(f"wrote {target / 'report.md'}")
    try:
        print(f"wrote {write_readme(out if args.experiment == 'all' else out.parent)}")
    except ForeignReadmeError as e:
        print(f"vlp eval: headline table not written: {e}", file=sys.stderr)
    return EXIT_OK
