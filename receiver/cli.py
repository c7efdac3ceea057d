"""The `vlp` command.  Each subcommand lives in its own module with
``add_arguments(parser)`` and ``run(args) -> exit code``."""
from __future__ import annotations

import argparse
import importlib
import sys

SUBCOMMANDS = {
    "waveform": ("receiver.cmd_waveform", "write a lamp's reference LED waveform as VCD"),
    "decode-waveform": ("receiver.cmd_decode_waveform", "decode a VCD through the rolling-shutter model"),
    "db": ("receiver.cmd_db", "import, export and list the lamp database"),
}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="vlp", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    modules = {}
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        module = importlib.import_module(module_name)
        module.add_arguments(sub.add_parser(name, help=help_text, description=help_text))
        modules[name] = module
    args = parser.parse_args(argv)
    return modules[args.command].run(args)


if __name__ == "__main__":
    sys.exit(main())
