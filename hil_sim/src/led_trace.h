/* LED pin trace: every level change of the lamp's LED drive pin (PB1 = OC1A), at its
 * exact cycle. */
#ifndef LED_TRACE_H
#define LED_TRACE_H
#include <stdint.h>
#include <stdio.h>
#include <simavr/sim_avr.h>

typedef struct led_trace_t {
	FILE *vcd;            /* VCD, timescale 1 ns, one wire `led`; NULL = none */
	FILE *edges;          /* exact log, one "cycle level" line per edge; NULL = none */
	uint32_t f_cpu_hz;
	int level;            /* last recorded level: 0 = LED off, 1 = on */
	uint64_t count;       /* edges recorded */
	uint64_t last_cycle;  /* cycle of the last recorded edge */
	avr_t *avr;
	avr_irq_t *pin_irq;
	struct avr_timer_t *timer;  /* Timer1: its compare unit A owns the pin when COM1A != 0 */
	uint64_t snapped;           /* edges time-stamped at the compare instant (see led_trace.c) */
	const uint64_t *cycle_base; /* added to avr->cycle: total cycles across MCU resets */
} led_trace_t;

/* Opens the outputs (either path may be NULL) and hooks PORT`port` pin `pin`.  Returns 0 or -1. */
int led_trace_open(led_trace_t *t, avr_t *avr, char port, int pin,
		const char *vcd_path, const char *edges_path, const uint64_t *cycle_base);
/* The MCU is being reset: its pins become inputs, so the LED goes dark. */
void led_trace_mcu_reset(led_trace_t *t, uint64_t total_cycle);
/* Pushes buffered edges to the files (lets readers follow a live run). */
void led_trace_flush(led_trace_t *t);
/* Writes the end time stamp and closes the files.  Returns 0, or -1 if a write failed. */
int led_trace_close(led_trace_t *t, uint64_t total_cycle);
#endif
