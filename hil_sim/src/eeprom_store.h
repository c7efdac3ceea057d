/* EEPROM kept in a file across simulated power cycles, and a count of byte writes. */
#ifndef EEPROM_STORE_H
#define EEPROM_STORE_H
#include <stdint.h>
#include <simavr/sim_avr.h>

#define EEPROM_BYTES 1024   /* atmega328p */

typedef struct eeprom_store_t {
	avr_t *avr;
	const char *path;        /* NULL = no file: fresh at start, discarded at exit */
	uint64_t writes;         /* byte writes the firmware programmed (EEMPE then EEPE) */
	uint64_t armed_cycle;    /* cycle of the last EEMPE write; EEPE must follow within 4 */
	int armed;
	int write_done;          /* set by a write; the main loop clears it after acting */
	const uint64_t *cycle_base;
} eeprom_store_t;

/* Loads `path` into the MCU's EEPROM if it exists (it must then hold exactly 1024
 * bytes), else fills it with 0xFF like an erased part.  Hooks EECR to count writes.
 * Returns 0, or -1 after printing why. */
int eeprom_store_open(eeprom_store_t *s, avr_t *avr, const char *path, const uint64_t *cycle_base);
/* Writes the MCU's EEPROM as it is now to the file (atomically: temp file + rename). */
int eeprom_store_save(eeprom_store_t *s);
#endif
