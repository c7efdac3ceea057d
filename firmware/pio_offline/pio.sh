#!/bin/sh
# PlatformIO without its registry: the project's .venv pio (PyPI, pinned in pyproject.toml)
# with a dedicated core dir whose packages are Debian's gcc-avr and arduino-core-avr and
# PyPI's SCons, laid out by make_core.py.  What `make pio` and the tests run:
#   firmware/pio_offline/pio.sh run -d firmware -e nano -e uno
# Users with a network run plain `pio` and get PlatformIO's own packages instead.
set -eu
HERE=$(cd "$(dirname "$0")" && pwd)
ROOT=$(cd "$HERE/../.." && pwd)
VENV=${VENV:-$ROOT/.venv}
export PLATFORMIO_CORE_DIR="${PLATFORMIO_CORE_DIR:-$ROOT/build/pio-core}"
export PLATFORMIO_SETTING_ENABLE_TELEMETRY=No
# The upgrade check (every 7 days by default) would wait 61 s for the registry, then fail.
export PLATFORMIO_SETTING_CHECK_PLATFORMIO_INTERVAL=36500
stamp="$PLATFORMIO_CORE_DIR/.made"
if [ ! -f "$stamp" ] || [ -n "$(find "$HERE" -type f -newer "$stamp" | head -n 1)" ]; then
    "$VENV/bin/python" "$HERE/make_core.py" "$PLATFORMIO_CORE_DIR"
    touch "$stamp"
fi
exec "$VENV/bin/pio" "$@"
