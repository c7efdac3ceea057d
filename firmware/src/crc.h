/* CRCs of the VLP protocol (docs/protocol.md). Pure C: built for the AVR and the host. */
#ifndef VLP_CRC_H
#define VLP_CRC_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* One byte of CRC-16/XMODEM (poly 0x1021, MSB first): same as avr-libc _crc_xmodem_update. */
uint16_t vlp_crc16_update(uint16_t crc, uint8_t byte);

/* CRC-16/XMODEM, init 0, of n bytes: equals Python binascii.crc_hqx(data, 0). */
uint16_t vlp_crc16(const uint8_t *data, size_t n);

/* CRC-4 (poly x^4+x+1, init 0, MSB first) of the 8 bits of an ID: the frame's check nibble. */
uint8_t vlp_crc4(uint8_t id);

#ifdef __cplusplus
}
#endif

#endif
