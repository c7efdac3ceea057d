/* VLP lamp firmware: blinks the lamp's ID on the LED (Timer1/OC1A, D9) and takes a new ID
 * over serial (docs/protocol.md). The logic lives in the pure C modules; this file wires them
 * to the hardware: modulator.c (Timer1), eeprom_avr.c (EEPROM), Arduino Serial (UART). */
#include <Arduino.h>
#include <avr/wdt.h>

#include "board.h"
#include "eeprom_avr.h"
#include "id_record.h"
#include "modulator.h"
#include "ook_frame.h"
#include "serial_cli.h"

/* Runs before main() and Arduino's init(): after a watchdog reset WDE stays set at the
 * shortest period, which would reset the lamp again before setup() gets to run. */
extern "C" void vlp_wdt_off(void) __attribute__((naked, used, section(".init3")));
extern "C" void vlp_wdt_off(void)
{
    MCUSR = 0;
    wdt_disable();
}

static struct vlp_record record;
static struct vlp_cli cli;
static char reply[VLP_REPLY_MAX];

static void show_id(void *ctx, uint8_t id)
{
    (void)ctx;
    uint8_t chips[VLP_FRAME_CHIPS];
    vlp_frame_chips(id, chips);
    modulator_queue(chips, VLP_FRAME_CHIPS);
}

static const struct vlp_cli_env cli_env = {&vlp_eeprom_avr, &record, show_id, 0};

void setup()
{
    /* A lamp first: the light starts before anything that could take time. */
    modulator_start();
    vlp_record_load(&vlp_eeprom_avr, &record);
    if (record.id != VLP_ID_NONE) {
        show_id(0, (uint8_t)record.id);
    }
    vlp_cli_init(&cli);
    Serial.begin(VLP_SERIAL_BAUD);
    Serial.write((const uint8_t *)reply, vlp_cli_banner(&record, reply));
    wdt_enable(VLP_WDT_TIMEOUT);
}

void loop()
{
    wdt_reset();
    while (Serial.available() > 0) {
        uint8_t n = vlp_cli_feed(&cli, &cli_env, (uint8_t)Serial.read(), reply);
        if (n) {
            Serial.write((const uint8_t *)reply, n);
        }
        wdt_reset();
    }
}
