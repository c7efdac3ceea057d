"""`framework = arduino` of the offline `atmelavr` platform: the Arduino AVR core of
Debian's arduino-core-avr (linked into the framework-arduino-avr package by
make_core.py), built as a static library and linked after the project's objects.
"""
from os.path import join

from SCons.Script import DefaultEnvironment

env = DefaultEnvironment()
board = env.BoardConfig()

FRAMEWORK_DIR = env.PioPlatform().get_package_dir("framework-arduino-avr")
CORE_DIR = join(FRAMEWORK_DIR, "cores", board.get("build.core"))
VARIANT_DIR = join(FRAMEWORK_DIR, "variants", board.get("build.variant"))

env.Append(
    CPPDEFINES=[
        ("ARDUINO", 10819),  # IDE 1.8.19, Debian's; firmware/Makefile uses the same
        "ARDUINO_" + board.get("build.board"),
        "ARDUINO_ARCH_AVR",
    ],
    CPPPATH=[CORE_DIR, VARIANT_DIR],
)

core_env = env.Clone()
# Debian's core (1.8.7+dfsg-1~deb12u1) uses DECIMAL_DIG in WString.cpp, and gcc-avr 5.4's
# <float.h> defines it only for C. AppendUnique: board.mk's CORE_FLAGS may pass it too.
core_env.AppendUnique(CPPDEFINES=[("DECIMAL_DIG", "__DECIMAL_DIG__")])
core = core_env.BuildLibrary(
    join("$BUILD_DIR", "FrameworkArduino"),
    CORE_DIR,
    # The 32u4 USB stack compiles to nothing on the 328P; skip it as the Makefile does.
    "+<*> -<USBCore.cpp> -<CDC.cpp> -<PluggableUSB.cpp>",
)
env.Prepend(LIBS=[core])
