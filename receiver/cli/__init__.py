"""vlp: camera-based visible light positioning.

The `vlp` command: each subcommand lives in its own module here with ``add_arguments(parser)``
and ``run(args) -> exit code``. May import every other receiver module; none imports it.

Exit codes: each command's own (see `vlp COMMAND --help`); 2 usage error; 130 interrupted
(Ctrl-C), also while a command is still starting up.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

SUBCOMMANDS = {
    "waveform": ("receiver.cli.waveform", "write a lamp's reference LED waveform as VCD"),
    "decode-waveform": ("receiver.cli.decode_waveform", "decode a VCD through the rolling-shutter model"),
    "db": ("receiver.cli.db", "import, export and list the lamp database"),
    "simulate": ("receiver.cli.simulate", "render a synthetic phone photo of blinking lamps with ground truth"),
    "camera": ("receiver.cli.camera", "make a camera profile: init from EXIF/OpenCV, calibrate-rows, calibrate-focal"),
    "locate": ("receiver.cli.locate", "camera position, attitude and focal length from photos of the lamps"),
    "track": ("receiver.cli.track", "position, attitude and focal length over a video (smoothed or causal)"),
    "simulate-walk": ("receiver.cli.simulate_walk", "render a walk under the lamps as a video with per-frame truth"),
    "eval": ("receiver.cli.eval", "re-run the paper's experiments on simulated frames, both solvers"),
}


EXIT_INTERRUPTED = 130


def main(argv=None) -> int:
    try:
        return _main(argv)
    except KeyboardInterrupt:
        # Ctrl-C while a command's modules load (numpy and OpenCV take a while) or in a
        # command without a handler of its own: the user asked to stop, a traceback would
        # read as a crash.  Commands that catch it keep their own message.
        print("vlp: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def _main(argv) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    # One BLAS thread unless the user asks for more (before numpy loads; inherited by eval's
    # workers): every matrix here is tiny, and a multi-threaded LAPACK call that waits for a
    # busy core costs milliseconds.
    for var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    parser = argparse.ArgumentParser(prog="vlp", description=__doc__.splitlines()[0],
                                     epilog=exit_codes(__doc__))
    parser.add_argument("--version", action="version", version=f"vlp {_version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    # Only the chosen subcommand's module is imported: `vlp db` must not depend on
    # the imaging stack, and a startup stays fast.
    chosen = next((a for a in argv if not a.startswith("-")), None)
    modules = {}
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        subparser = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            modules[name] = importlib.import_module(module_name)
            modules[name].add_arguments(subparser)
            subparser.epilog = subparser.epilog or exit_codes(modules[name].__doc__ or "")
    args = parse_args(parser, argv)
    return modules[args.command].run(args)


def parse_args(parser: argparse.ArgumentParser, argv):
    """parser.parse_args, refusing ``--option=--``: Python 3.11's argparse gives such an
    option an empty list for a value, whatever its type (a usage error, exit 2)."""
    for arg in argv:
        if arg.startswith("--") and arg.endswith("=--"):
            parser.error(f"{arg}: '--' is not a value")
    return parser.parse_args(argv)

def exit_codes(doc: str) -> str | None:
    """The "Exit codes: ..." paragraph of a command module's docstring, for its --help."""
    start = doc.find("Exit codes:")
    if start < 0:
        return None
    end = doc.find("\n\n", start)
    return " ".join(doc[start:end if end >= 0 else None].split())


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("vlp")
    except PackageNotFoundError:        # run from a source tree without installing
        return "unknown (not installed)"


if __name__ == "__main__":
    sys.exit(main())
