# Lamp firmware, built offline with Debian's gcc-avr and arduino-core-avr.
#   make                    -> $(BUILD)/lamp.elf, lamp.hex, host/libvlpfw.so, host/libvlpfw_asan.so
#   make BUILD=/some/dir    (the top-level Makefile passes /work/main/build/firmware)
# platformio.ini builds the same sources for users; board.mk is shared by both.
include board.mk

BUILD ?= ../build/firmware
ARDUINO_AVR ?= /usr/share/arduino/hardware/arduino/avr
CORE_DIR := $(ARDUINO_AVR)/cores/arduino
VARIANT_DIR := $(ARDUINO_AVR)/variants/eightanaloginputs

CC_AVR := avr-gcc
CXX_AVR := avr-g++
AR_AVR := avr-ar
OBJCOPY := avr-objcopy
SIZE := avr-size
HOST_CC ?= gcc
# CI is strict about the firmware's own code (board.mk has the warnings).
FW_STRICT := $(FW_FLAGS) -Werror

# Pure logic: no <avr/io.h>, compiled for the AVR and for the host tests.
LOGIC_SRC := src/crc.c src/ook_frame.c src/id_record.c src/serial_cli.c
# Hardware layer and the sketch.
HW_SRC := src/modulator.c src/eeprom_avr.c
SKETCH_SRC := src/lamp.cpp
# The Arduino core, minus the 32u4 USB stack.
CORE_SRC := $(filter-out %/USBCore.cpp %/CDC.cpp %/PluggableUSB.cpp, \
              $(wildcard $(CORE_DIR)/*.c $(CORE_DIR)/*.cpp $(CORE_DIR)/*.S))

AVR_COMMON := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -DARDUINO=10819 -DARDUINO_AVR_NANO \
              -DARDUINO_ARCH_AVR -Os -g -ffunction-sections -fdata-sections -MMD -MP \
              -I$(CORE_DIR) -I$(VARIANT_DIR) -Isrc
AVR_CFLAGS := $(AVR_COMMON) -std=gnu11
AVR_CXXFLAGS := $(AVR_COMMON) -std=gnu++11 -fpermissive -fno-exceptions -fno-threadsafe-statics \
                -Wno-error=narrowing
AVR_LDFLAGS := -mmcu=$(MCU) -Os -Wl,--gc-sections

HOST_FLAGS := -std=c11 -O2 -g -fPIC -shared -Wall -Wextra -Werror -Isrc
HOST_SAN := -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer

OBJ := $(BUILD)/obj
FW_OBJ := $(patsubst src/%,$(OBJ)/fw/%.o,$(LOGIC_SRC) $(HW_SRC) $(SKETCH_SRC))
CORE_OBJ := $(patsubst $(CORE_DIR)/%,$(OBJ)/core/%.o,$(CORE_SRC))
HOST_SRC := $(LOGIC_SRC) host/vlp_host.c
HOST_HDR := $(wildcard src/*.h)

.PHONY: all size clean
all: $(BUILD)/lamp.hex $(BUILD)/host/libvlpfw.so $(BUILD)/host/libvlpfw_asan.so

$(OBJ)/fw/%.c.o: src/%.c board.mk Makefile
	@mkdir -p $(@D)
	$(CC_AVR) $(AVR_CFLAGS) $(FW_STRICT) -c $< -o $@

$(OBJ)/fw/%.cpp.o: src/%.cpp board.mk Makefile
	@mkdir -p $(@D)
	$(CXX_AVR) $(AVR_CXXFLAGS) $(FW_STRICT) -c $< -o $@

$(OBJ)/core/%.c.o: $(CORE_DIR)/%.c board.mk
	@mkdir -p $(@D)
	$(CC_AVR) $(AVR_CFLAGS) $(CORE_FLAGS) -c $< -o $@

$(OBJ)/core/%.cpp.o: $(CORE_DIR)/%.cpp board.mk
	@mkdir -p $(@D)
	$(CXX_AVR) $(AVR_CXXFLAGS) $(CORE_FLAGS) -c $< -o $@

$(OBJ)/core/%.S.o: $(CORE_DIR)/%.S board.mk
	@mkdir -p $(@D)
	$(CC_AVR) $(AVR_COMMON) -x assembler-with-cpp -c $< -o $@

# An archive, so that only the core objects the sketch uses (and their ISRs) are linked.
$(OBJ)/core.a: $(CORE_OBJ)
	@rm -f $@
	$(AR_AVR) rcs $@ $^

$(BUILD)/lamp.elf: $(FW_OBJ) $(OBJ)/core.a
	$(CC_AVR) $(AVR_LDFLAGS) -o $@ $(FW_OBJ) $(OBJ)/core.a -lm
	@$(SIZE) -C --mcu=$(MCU) $@

# No .eeprom (the record is written at run time) and no .mmcu (the harness sets mcu/clock).
$(BUILD)/lamp.hex: $(BUILD)/lamp.elf
	$(OBJCOPY) -O ihex -R .eeprom -R .mmcu $< $@

size: $(BUILD)/lamp.elf
	@$(SIZE) -C --mcu=$(MCU) $<

$(BUILD)/host/libvlpfw.so: $(HOST_SRC) $(HOST_HDR) host/vlp_host.h Makefile
	@mkdir -p $(@D)
	$(HOST_CC) $(HOST_FLAGS) -o $@ $(HOST_SRC)

$(BUILD)/host/libvlpfw_asan.so: $(HOST_SRC) $(HOST_HDR) host/vlp_host.h Makefile
	@mkdir -p $(@D)
	$(HOST_CC) $(HOST_FLAGS) $(HOST_SAN) -o $@ $(HOST_SRC)

clean:
	rm -rf $(BUILD)

-include $(FW_OBJ:.o=.d) $(CORE_OBJ:.o=.d)
