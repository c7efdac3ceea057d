#include "modulator.h"

#include <avr/interrupt.h>
#include <avr/io.h>

#include "board.h"
#include "ook_frame.h"

/* Compare Output Mode values for the *next* compare match: set OC1A or clear OC1A. */
#define COM_SET (_BV(COM1A1) | _BV(COM1A0))
#define COM_CLEAR _BV(COM1A1)

/* Double buffer of TCCR1A values, one per chip. The ISR reads buffer `active`; the main
 * program writes the other one and raises `swap_pending`; the ISR swaps at the boundary. */
static uint8_t pattern[2][VLP_FRAME_CHIPS];
static uint8_t pattern_len[2];
static volatile uint8_t active;
static volatile uint8_t swap_pending;
static uint8_t next_chip;  /* ISR-only: index in the active pattern of the chip to program */
static uint8_t com_now;    /* ISR-only: the COM mode currently in TCCR1A */

static void fill(uint8_t buf, const uint8_t *chips, uint8_t n)
{
    for (uint8_t i = 0; i < n; i++) {
        pattern[buf][i] = chips[i] ? COM_SET : COM_CLEAR;
    }
    pattern_len[buf] = n;
}

void modulator_start(void)
{
    uint8_t idle[VLP_IDLE_CHIPS];
    vlp_idle_chips(idle);
    fill(0, idle, VLP_IDLE_CHIPS);
    active = 0;
    swap_pending = 0;

    /* Arduino init() left Timer1 in 8-bit phase-correct PWM at clk/64: assign, don't OR. */
    TCCR1B = 0;                        /* clock stopped */
    TCCR1A = 0;
    TIMSK1 = 0;
    TCNT1 = 0;
    TCCR1B = _BV(WGM12);               /* CTC, TOP = OCR1A, still stopped */
    OCR1A = VLP_CHIP_CYCLES - 1u;      /* before the clock runs: never shrink TOP while running */
    /* The first compare (800 cycles from now) applies chip 0; the ISR then programs chip 1. */
    com_now = pattern[0][0];
    next_chip = 1;
    TCCR1A = com_now;
    VLP_LED_DDR |= _BV(VLP_LED_BIT);   /* OC1A drives the pin only when it is an output */
    TIFR1 = _BV(OCF1A);                /* write-one-to-clear a stale flag */
    TIMSK1 = _BV(OCIE1A);
    TCCR1B = _BV(WGM12) | _BV(CS10);   /* clk/1: one compare per 50 us chip */
}

void modulator_queue(const uint8_t *chips, uint8_t n)
{
    if (n == 0 || n > VLP_FRAME_CHIPS) {
        return;
    }
    while (swap_pending) {
        /* the ISR takes it at the current pattern's end, within one frame */
    }
    uint8_t spare = (uint8_t)(active ^ 1u);
    fill(spare, chips, n);
    swap_pending = 1;  /* single-byte store: atomic with respect to the ISR */
}

/* Runs just after a compare match: the pin has just taken chip (next_chip - 1); program the
 * COM mode for the following match. ISR latency only has to stay below one chip (800 cycles). */
ISR(TIMER1_COMPA_vect)
{
    uint8_t buf = active;
    uint8_t com = pattern[buf][next_chip];
    if (com != com_now) {
        /* Rewriting TCCR1A only on a level change keeps the timer untouched otherwise. */
        TCCR1A = com;
        com_now = com;
    }
    if (++next_chip >= pattern_len[buf]) {
        next_chip = 0;
        if (swap_pending) {
            active = (uint8_t)(buf ^ 1u);
            swap_pending = 0;
        }
    }
}
