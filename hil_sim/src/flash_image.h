/* Program images into the simulated flash: ELF, Intel HEX, a bootloader, a flash file. */
#ifndef FLASH_IMAGE_H
#define FLASH_IMAGE_H
#include <stdint.h>
#include <simavr/sim_avr.h>

/* Loads an application image (.elf, or Intel HEX otherwise) into flash.  Returns 0 or -1. */
int flash_load_application(avr_t *avr, const char *path);
/* Loads a bootloader HEX and emulates BOOTRST: the reset vector becomes its lowest
 * address.  *boot_start receives that byte address.  Returns 0 or -1. */
int flash_load_bootloader(avr_t *avr, const char *path, uint32_t *boot_start);
/* Whole-flash file (flashend + 1 bytes): load if present (returns 1), 0 if absent, -1 on error. */
int flash_file_load(avr_t *avr, const char *path);
int flash_file_save(avr_t *avr, const char *path);
#endif
