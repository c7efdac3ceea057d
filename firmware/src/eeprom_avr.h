/* The record logic's byte interface on the ATmega328P's own EEPROM (avr-libc). */
#ifndef VLP_EEPROM_AVR_H
#define VLP_EEPROM_AVR_H

#include "id_record.h"

#ifdef __cplusplus
extern "C" {
#endif

extern const struct vlp_eeprom_io vlp_eeprom_avr;

#ifdef __cplusplus
}
#endif

#endif
