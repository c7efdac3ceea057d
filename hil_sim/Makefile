# Builds the libsimavr lamp harness and the Optiboot image it boots:
#   $(BUILD)/lamp_sim                   the harness (see README.md)
#   $(BUILD)/optiboot_atmega328.hex     Optiboot 4.4 from Debian's arduino-core-avr source,
#                                       linked for a 1 KiB boot section (0x7C00, BOOTSZ=10,
#                                       high fuse 0xDC).  Debian's prebuilt 512-byte hex is
#                                       unusable: gcc-avr 5.4 makes the code 532 bytes, so it
#                                       runs past the end of flash and its version word
#                                       overwrites the last instruction.
# Needs libsimavr-dev and libelf-dev (simavr.pc lists libelf as Requires.private), gcc-avr.
BUILD ?= $(CURDIR)/../build/hil_sim
CC ?= cc
CFLAGS ?= -O2 -g
CFLAGS += -std=gnu11 -Wall -Wextra -Werror=implicit-function-declaration

SIMAVR_CFLAGS := $(shell pkg-config --cflags simavr 2>/dev/null)
SIMAVR_LIBS := $(shell pkg-config --libs simavr 2>/dev/null)
SRCS := $(wildcard src/*.c)
HDRS := $(wildcard src/*.h)

OPTIBOOT_SRC := /usr/share/arduino/hardware/arduino/avr/bootloaders/optiboot
# the flags of that directory's Makefile, target atmega328 (-mshort-calls is gone in gcc 5)
OPTIBOOT_CFLAGS := -g -Wall -Os -fno-inline-small-functions -fno-split-wide-types \
	-mmcu=atmega328p -DF_CPU=16000000L -DLED_START_FLASHES=3 -DBAUD_RATE=115200
OPTIBOOT_LDFLAGS := -Wl,--section-start=.text=0x7c00 -Wl,--section-start=.version=0x7ffe \
	-Wl,--relax -Wl,--gc-sections -nostartfiles -nostdlib

.PHONY: all clean
all: $(BUILD)/lamp_sim $(BUILD)/optiboot_atmega328.hex

$(BUILD)/lamp_sim: $(SRCS) $(HDRS) Makefile
	@pkg-config --exists simavr || { echo "hil_sim: pkg-config cannot find simavr: install libsimavr-dev and libelf-dev (bash scripts/setup.sh)" >&2; exit 1; }
	@mkdir -p $(BUILD)
	$(CC) $(CFLAGS) $(SIMAVR_CFLAGS) -o $@ $(SRCS) $(SIMAVR_LIBS)

$(BUILD)/optiboot_atmega328.elf: $(OPTIBOOT_SRC)/optiboot.c Makefile
	@test -f $< || { echo "hil_sim: $< missing: install arduino-core-avr" >&2; exit 1; }
	@mkdir -p $(BUILD)
	avr-gcc $(OPTIBOOT_CFLAGS) -I$(OPTIBOOT_SRC) $(OPTIBOOT_LDFLAGS) -o $@ $<
	@size=$$(avr-size -A $@ | awk '$$1 == ".text" {print $$2}'); \
	  test "$$size" -le 1022 || { echo "hil_sim: Optiboot is $$size bytes, over its 1 KiB section" >&2; rm -f $@; exit 1; }

$(BUILD)/optiboot_atmega328.hex: $(BUILD)/optiboot_atmega328.elf
	avr-objcopy -j .text -j .data -j .version -O ihex $< $@

clean:
	rm -f $(BUILD)/lamp_sim $(BUILD)/optiboot_atmega328.elf $(BUILD)/optiboot_atmega328.hex
