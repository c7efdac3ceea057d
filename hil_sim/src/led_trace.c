/* LED pin trace.
 *
 * simavr pin IRQs carry the AVR_IOPORT_OUTPUT flag (0x100) and notify the same level
 * twice when a timer compare drives the pin, and the first notify after the DDR write is
 * not an edge: so mask, and record only level changes.
 *
 * Time stamps.  On the chip the OC1A pin changes at the compare match itself, whatever
 * instruction the CPU is executing.  simavr runs its timers between instructions, so it
 * changes the pin up to one instruction (or interrupt entry) late: 0..5 cycles.  While
 * Timer1's compare unit A owns the pin (COM1A1:0 != 0), an edge comes from a timer event,
 * and simavr knows when that was due: in CTC mode it has just set the timer's tov_base to
 * the match's cycle (avr_timer_tov sets tov_base = when, then dispatches compare A).  So
 * the edge gets that cycle.  Edges the firmware writes through PORTB, and edges of a
 * reset, keep the instruction's cycle (a FOC1A strobe within MAX_TIMER_LAG cycles after a
 * match would be mis-stamped; the firmware uses none).  The edge log's third column is
 * simavr's own cycle. */
#include "led_trace.h"
#include <simavr/avr_ioport.h>
#include <simavr/avr_timer.h>
#include <errno.h>
#include <stdio.h>
#include <string.h>

#define TCCR1A_ADDR 0x80
#define COM1A_MASK 0xC0
/* a compare processed more than this many cycles late is not the one in tov_base */
#define MAX_TIMER_LAG 16

/* ns from cycles in integer arithmetic.  At 16 MHz a cycle is 62.5 ns, so odd cycles are
 * floored; intervals between edges an even number of cycles apart stay exact. */
static uint64_t cycle_to_ns(const led_trace_t *t, uint64_t cycle)
{
	return cycle * 1000000000ull / t->f_cpu_hz;
}

static void record(led_trace_t *t, uint64_t cycle, uint64_t sim_cycle, int level)
{
	if (level == t->level)
		return;
	t->level = level;
	t->count++;
	t->last_cycle = cycle;
	if (t->vcd)
		fprintf(t->vcd, "#%llu\n%d!\n", (unsigned long long)cycle_to_ns(t, cycle), level);
	if (t->edges)
		fprintf(t->edges, "%llu %d %llu\n", (unsigned long long)cycle, level,
			(unsigned long long)sim_cycle);
}

static int just_due(uint64_t due, uint64_t now)
{
	return due <= now && now - due <= MAX_TIMER_LAG;
}

/* The cycle of the timer event that drives the pin now, or `now` if it isn't one: the
 * compare match (at tov_base + comp_cycles, which is tov_base itself in CTC mode where
 * TOP is OCR1A), or the overflow that sets/clears OC1A in the PWM modes (tov_base). */
static uint64_t compare_cycle(led_trace_t *t, uint64_t now)
{
	const avr_timer_t *tm = t->timer;
	if (!tm || !(t->avr->data[TCCR1A_ADDR] & COM1A_MASK) || !tm->tov_cycles)
		return now;
	uint64_t comp = tm->comp[AVR_TIMER_COMPA].comp_cycles;
	uint64_t due;
	if (comp && comp < tm->tov_cycles && just_due(tm->tov_base + comp, now))
		due = tm->tov_base + comp;
	else if (just_due(tm->tov_base, now))
		due = tm->tov_base;
	else
		return now;
	t->snapped++;
	return due;
}

static void on_pin(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq;
	led_trace_t *t = param;
	int level = (value & 0xff) ? 1 : 0;
	if (level == t->level)
		return;
	uint64_t now = t->avr->cycle;
	record(t, *t->cycle_base + compare_cycle(t, now), *t->cycle_base + now, level);
}

static struct avr_timer_t *find_timer(avr_t *avr, char name)
{
	for (avr_io_t *io = avr->io_port; io; io = io->next)
		if (io->kind && !strcmp(io->kind, "timer") && ((avr_timer_t *)io)->name == name)
			return (avr_timer_t *)io;
	return NULL;
}

int led_trace_open(led_trace_t *t, avr_t *avr, char port, int pin,
		const char *vcd_path, const char *edges_path, const uint64_t *cycle_base)
{
	t->avr = avr;
	t->f_cpu_hz = avr->frequency;
	t->level = 0;         /* an undriven pin leaves the LED off */
	t->count = 0;
	t->last_cycle = 0;
	t->cycle_base = cycle_base;
	t->vcd = t->edges = NULL;
	if (vcd_path && !(t->vcd = fopen(vcd_path, "w"))) {
		perror(vcd_path);
		return -1;
	}
	if (edges_path && !(t->edges = fopen(edges_path, "w"))) {
		perror(edges_path);
		return -1;
	}
	if (t->vcd)
		fprintf(t->vcd,
			"$comment lamp_sim: LED drive pin P%c%d of an atmega328p at %u Hz $end\n"
			"$timescale 1ns $end\n"
			"$scope module lamp $end\n"
			"$var wire 1 ! led $end\n"
			"$upscope $end\n"
			"$enddefinitions $end\n"
			"#0\n$dumpvars\n0!\n$end\n", port, pin, t->f_cpu_hz);
	if (t->edges)
		fprintf(t->edges, "# lamp_sim LED edges: <cycle> <level> <simavr_cycle>, f_cpu_hz=%u, level 0 from cycle 0\n",
			t->f_cpu_hz);
	t->snapped = 0;
	t->timer = find_timer(avr, '1');
	if (!t->timer) {
		fprintf(stderr, "lamp_sim: libsimavr has no Timer1 on this MCU\n");
		return -1;
	}
	t->pin_irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(port), pin);
	if (!t->pin_irq) {
		fprintf(stderr, "lamp_sim: no IRQ for pin P%c%d\n", port, pin);
		return -1;
	}
	avr_irq_register_notify(t->pin_irq, on_pin, t);
	return 0;
}

void led_trace_mcu_reset(led_trace_t *t, uint64_t total_cycle)
{
	record(t, total_cycle, total_cycle, 0);
	/* The pin IRQ is filtered on its last value; forget it so the first level the
	 * restarted firmware drives is notified even if it equals the pre-reset one. */
	if (t->pin_irq)
		t->pin_irq->value = 0;
}

/* Closes f; -1 (with a message naming `what`) if any write to it failed: a full disk or
 * /dev/full shows only here, when the buffer is written out. */
static int close_checked(FILE *f, const char *what)
{
	int failed = ferror(f);
	if (fclose(f))
		failed = 1;
	if (failed)
		fprintf(stderr, "lamp_sim: cannot write the %s: %s\n", what, strerror(errno));
	return failed ? -1 : 0;
}

int led_trace_close(led_trace_t *t, uint64_t total_cycle)
{
	int bad = 0;
	if (t->vcd) {
		fprintf(t->vcd, "#%llu\n", (unsigned long long)cycle_to_ns(t, total_cycle));
		bad |= close_checked(t->vcd, "VCD");
		t->vcd = NULL;
	}
	if (t->edges) {
		fprintf(t->edges, "# end %llu\n", (unsigned long long)total_cycle);
		bad |= close_checked(t->edges, "edge list");
		t->edges = NULL;
	}
	return bad;
}

void led_trace_flush(led_trace_t *t)
{
	if (t->vcd)
		fflush(t->vcd);
	if (t->edges)
		fflush(t->edges);
}
