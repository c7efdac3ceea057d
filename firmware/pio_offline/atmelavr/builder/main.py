"""Build script of the offline `atmelavr` platform: compile with avr-gcc, link
$BUILD_DIR/firmware.elf, convert it to firmware.hex, check and print the size, and
`upload` with the system's avrdude.

The flags follow Arduino's platform.txt without -flto, as firmware/Makefile does.
The MCU and clock come from $BOARD_MCU and $BOARD_F_CPU, which PlatformIO fills from the
board's build.mcu and build.f_cpu (or the ini's board_build.* options) before any
extra script runs.
"""
from os.path import join

from SCons.Script import AlwaysBuild, Default, DefaultEnvironment

env = DefaultEnvironment()

env.Replace(
    # The toolchain package's bin/ is already first in $PATH.
    AR="avr-ar",
    AS="avr-gcc",
    CC="avr-gcc",
    CXX="avr-g++",
    OBJCOPY="avr-objcopy",
    RANLIB="avr-ranlib",
    SIZETOOL="avr-size",
    ARFLAGS=["rc"],
    PROGNAME="firmware",
    PROGSUFFIX=".elf",
    # Flash = .text + .data, RAM = .data + .bss + .noinit (what avr-size -C reports).
    SIZECHECKCMD="$SIZETOOL -A -d $SOURCES",
    SIZEPROGREGEXP=r"^(?:\.text|\.data|\.bootloader)\s+(\d+).*",
    SIZEDATAREGEXP=r"^(?:\.data|\.bss|\.noinit)\s+(\d+).*",
    SIZEPRINTCMD="$SIZETOOL -C --mcu=$BOARD_MCU $SOURCES",
)

env.Append(
    CPPDEFINES=[("F_CPU", "$BOARD_F_CPU")],
    CCFLAGS=["-mmcu=$BOARD_MCU", "-Os", "-g", "-ffunction-sections", "-fdata-sections"],
    CFLAGS=["-std=gnu11"],
    CXXFLAGS=[
        "-std=gnu++11",
        "-fpermissive",
        "-fno-exceptions",
        "-fno-threadsafe-statics",
        "-Wno-error=narrowing",
    ],
    # SCons does not pass $CCFLAGS to .S files.
    ASPPFLAGS=["$CCFLAGS", "-x", "assembler-with-cpp"],
    LINKFLAGS=["-mmcu=$BOARD_MCU", "-Os", "-Wl,--gc-sections"],
    LIBS=["m"],
)

# Compiles the project (and the framework, through its script), links firmware.elf.
elf = env.BuildProgram()

# The size, after each link and on `pio run -t size`.
env.AddPostAction(
    elf, env.VerboseAction("$SIZETOOL -C --mcu=$BOARD_MCU $TARGET", "Size of $TARGET")
)
AlwaysBuild(env.Alias("size", elf, env.VerboseAction("$SIZEPRINTCMD", "Size of $SOURCE")))

hex_file = env.Command(
    join("$BUILD_DIR", "${PROGNAME}.hex"),
    elf,
    env.VerboseAction(
        "$OBJCOPY -O ihex -R .eeprom -R .mmcu $SOURCE $TARGET", "Building $TARGET"
    ),
)

# `pio run -t upload`: Debian's avrdude from $PATH (not a registry package).
env.Replace(
    UPLOADER="avrdude",
    UPLOADERFLAGS=[
        "-p", "$BOARD_MCU",
        "-c", "$UPLOAD_PROTOCOL",
        "-b", "$UPLOAD_SPEED",
        "-P", '"$UPLOAD_PORT"',
        "-D",
    ],
    UPLOADCMD="$UPLOADER $UPLOADERFLAGS -U flash:w:$SOURCE:i",
)
upload = env.Alias(
    "upload",
    hex_file,
    [
        env.VerboseAction(env.AutodetectUploadPort, "Looking for upload port..."),
        env.VerboseAction("$UPLOADCMD", "Uploading $SOURCE"),
    ],
)
AlwaysBuild(upload)

Default([hex_file])
