/* The board: one place for the pins and the clock the firmware depends on.
 * Arduino Nano / Uno, ATmega328P at 16 MHz. The MCU and F_CPU themselves come from
 * firmware/board.mk, which both the Makefile and platformio.ini (via pio_board.py) read. */
#ifndef VLP_BOARD_H
#define VLP_BOARD_H

#include "ook_frame.h"

#ifndef F_CPU
#error "F_CPU must come from firmware/board.mk"
#endif
/* A chip is VLP_CHIP_CYCLES timer ticks at clk/1: that is 50 us only at 16 MHz. */
#if F_CPU != 16000000L
#error "the chip timing (VLP_CHIP_CYCLES = 800 = 50 us) assumes a 16 MHz clock"
#endif

/* LED amplifier input: OC1A = PB1 = Arduino D9, driven by the Timer1 compare unit. */
#define VLP_LED_DDR DDRB
#define VLP_LED_BIT PB1
#define VLP_LED_ARDUINO_PIN 9

#define VLP_SERIAL_BAUD 115200UL

/* Watchdog period: long enough for a 9-byte EEPROM update (~31 ms), which also kicks it. */
#define VLP_WDT_TIMEOUT WDTO_60MS

#endif
