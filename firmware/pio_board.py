"""PlatformIO extra script: take the MCU, clock and flags from board.mk, the file the
Makefile includes too, so both builds share one source of truth.

platformio.ini lists it twice: as `pre:` it sets the build's MCU/F_CPU and the global
(Arduino core) flags; as `post:` it adds the firmware's warning flags to the project's own
sources only (projenv exists only for post scripts).
"""
import re
from os.path import join

Import("env")  # noqa: F821 (SCons injects Import)


def read_board_mk(path):
    """`NAME = value` lines of board.mk as a dict (comments and blank lines skipped)."""
    values = {}
    with open(path) as f:
        for raw in f:
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            m = re.fullmatch(r"([A-Z_][A-Z0-9_]*)\s*:?=\s*(.*)", line)
            if not m:
                raise ValueError(f"{path}: not a 'NAME = value' line: {raw.rstrip()}")
            values[m.group(1)] = m.group(2).strip()
    for name in ("MCU", "F_CPU", "FW_FLAGS", "CORE_FLAGS"):
        if name not in values:
            raise ValueError(f"{path}: {name} is missing")
    return values


board_mk = read_board_mk(join(env.subst("$PROJECT_DIR"), "board.mk"))  # noqa: F821

try:
    Import("projenv")  # noqa: F821
except Exception:  # pre: stage, projenv does not exist yet
    projenv = None

if projenv is None:
    # PlatformIO has copied the board's build.mcu / build.f_cpu into BOARD_MCU / BOARD_F_CPU
    # before any pre: script runs, and the builders read those: setting the board config
    # alone changes nothing.  The board config is kept in agreement for scripts that read it.
    env.Replace(BOARD_MCU=board_mk["MCU"], BOARD_F_CPU=board_mk["F_CPU"])  # noqa: F821
    board = env.BoardConfig()  # noqa: F821
    board.update("build.mcu", board_mk["MCU"])
    board.update("build.f_cpu", board_mk["F_CPU"])
    env.Append(BUILD_FLAGS=board_mk["CORE_FLAGS"].split())  # noqa: F821
else:
    projenv.Append(CCFLAGS=board_mk["FW_FLAGS"].split())
