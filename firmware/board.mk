# The board and the compiler flags of the lamp firmware: the one source of truth, read by
# firmware/Makefile (include) and by platformio.ini (through pio_board.py).
# Keep it to plain `NAME = value` lines: pio_board.py parses them.
MCU = atmega328p
F_CPU = 16000000L
# Warnings for the firmware's own sources (C and C++), on top of the Arduino defaults.
# The Makefile (CI) adds -Werror; PlatformIO builds with another avr-gcc, so it only warns.
FW_FLAGS = -Wall -Wextra
# Debian's arduino-core-avr 1.8.7+dfsg-1~deb12u1 uses DECIMAL_DIG in WString.cpp, which
# gcc-avr 5.4's <float.h> defines only in C mode.
CORE_FLAGS = -DDECIMAL_DIG=__DECIMAL_DIG__
