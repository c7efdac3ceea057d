#include "eeprom_avr.h"

#include <avr/eeprom.h>
#include <avr/wdt.h>

static uint8_t avr_read(void *ctx, uint16_t addr)
{
    (void)ctx;
    return eeprom_read_byte((const uint8_t *)(uintptr_t)addr);
}

static void avr_write(void *ctx, uint16_t addr, uint8_t value)
{
    (void)ctx;
    eeprom_write_byte((uint8_t *)(uintptr_t)addr, value);
    eeprom_busy_wait();
    /* A byte takes 3.4 ms on hardware: keep the watchdog fed across a whole record update. */
    wdt_reset();
}

const struct vlp_eeprom_io vlp_eeprom_avr = {avr_read, avr_write, 0};
