/* The light modulator: Timer1 in CTC mode, one compare every VLP_CHIP_CYCLES cycles, with the
 * hardware compare output OC1A (PB1) switching the LED so edges are exact to the cycle. */
#ifndef VLP_MODULATOR_H
#define VLP_MODULATOR_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* Starts the idle pattern (1 0 1 0 ...). Call first thing in setup(): the lamp must shine
 * within 100 ms of reset. Overrides whatever Arduino's init() did to Timer1. */
void modulator_start(void);

/* Queues `n` chips (0/1, n <= 30) to replace the current pattern at its next boundary.
 * Waits (at most one frame, 1.5 ms) until a previously queued pattern has been taken. */
void modulator_queue(const uint8_t *chips, uint8_t n);

#ifdef __cplusplus
}
#endif

#endif
