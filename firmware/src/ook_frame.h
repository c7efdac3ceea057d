/* The VLP-OOK v1 light frame (docs/protocol.md §1). Pure C: built for the AVR and the host. */
#ifndef VLP_OOK_FRAME_H
#define VLP_OOK_FRAME_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define VLP_CHIP_CYCLES 800u   /* one chip = 800 CPU cycles = 50 us at 16 MHz */
#define VLP_FRAME_CHIPS 30u    /* 6 sync chips + Manchester of 8 ID bits and 4 CRC bits */
#define VLP_IDLE_CHIPS 2u      /* unprovisioned: 1 0 1 0 ..., same mean light, no sync */

/* Writes the 30 chips (0 = LED off, 1 = LED on) of the frame for `id`, starting at the sync. */
void vlp_frame_chips(uint8_t id, uint8_t out[VLP_FRAME_CHIPS]);

/* Writes the 2-chip idle pattern (1, 0) sent while the lamp has no ID. */
void vlp_idle_chips(uint8_t out[VLP_IDLE_CHIPS]);

#ifdef __cplusplus
}
#endif

#endif
