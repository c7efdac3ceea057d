/* lamp_sim: runs the lamp firmware image on a simulated atmega328p at 16 MHz.
 *
 * Records the LED pin (PB1) to VCD and/or an exact cycle log, bridges UART0 to a TCP
 * socket on 127.0.0.1, keeps the EEPROM (and optionally the flash) in files, and can cut
 * the power at a chosen EEPROM write or cycle.  Status lines on stdout, one per event:
 *   PORT <n>                         listening (only with --port)
 *   CONNECT cycle=<c> / DISCONNECT cycle=<c>
 *   RESET cycle=<c> mcusr=0x<hh>     the MCU restarted (watchdog, connect reset)
 *   CRASH cycle=<c> pc=0x<hhhh> / HALT cycle=<c> pc=0x<hhhh>
 *   TIME cycle=<c>                   every simulated second, with --progress
 * and one final line, <word> [reason=<r>] eeprom_writes=<n> cycle=<c> edges=<n>
 * snapped=<n> uart_in=<n> uart_out=<n> wall_s=<s>, where <word> [reason] and exit code are
 *   DONE (time limit) or STOP (SIGTERM/SIGINT)                 exit 0
 *   CUT reason=eeprom|cycle|signal (power cut, SIGUSR1)         exit 3
 *   END reason=crash / END reason=halt                          exit 4 / 5
 *   END reason=eeprom_file (the EEPROM file could not be written) exit 1
 * Usage errors exit 2, runtime errors (files, socket) exit 1.  Cycles count from power-on
 * and keep counting across MCU resets.
 */
#define _GNU_SOURCE
#include "eeprom_store.h"
#include "flash_image.h"
#include "led_trace.h"
#include "uart_bridge.h"

#include <simavr/sim_avr.h>
#include <simavr/sim_regbit.h>
#include <errno.h>
#include <getopt.h>
#include <inttypes.h>
#include <poll.h>
#include <signal.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/prctl.h>
#include <time.h>
#include <unistd.h>

#define F_CPU_HZ 16000000u
#define MCUSR_ADDR 0x54
#define EXIT_ERROR 1
#define EXIT_CUT 3
#define EXIT_CRASH 4
#define EXIT_HALT 5
/* socket service and pacing every 1 ms of simulated time: 11 UART bytes at 115200 */
#define SERVICE_CYCLES (F_CPU_HZ / 1000)

typedef struct options_t {
	const char *firmware, *bootloader, *flash_file, *eeprom, *vcd, *edges, *uart_log;
	int port;                    /* -1 = no socket */
	int reset_on_connect;
	int realtime;
	int exit_with_parent;
	int progress;                /* print TIME lines every simulated second */
	uint64_t stop_cycle;         /* 0 = run until a signal */
	uint64_t cut_after_writes;   /* 0 = never */
	uint64_t cut_at_cycle;       /* 0 = never */
} options_t;

static avr_t *avr;
static uint64_t cycle_base;      /* cycles before the last MCU reset that zeroed avr->cycle */
static led_trace_t led;
static eeprom_store_t eeprom;
static uart_bridge_t uart;
static void (*core_reset)(avr_t *);
static int reset_seen;
static volatile sig_atomic_t signal_seen;   /* 0, SIGTERM/SIGINT (stop) or SIGUSR1 (cut) */

static uint64_t total_cycle(void)
{
	return cycle_base + avr->cycle;
}

static double wall_seconds(void)
{
	struct timespec ts;
	clock_gettime(CLOCK_MONOTONIC, &ts);
	return ts.tv_sec + ts.tv_nsec * 1e-9;
}

/* Chained in front of the core's reset: a reset makes every pin an input (LED dark)
 * and turns the UART receiver off.  simavr HEAD zeroes avr->cycle in avr_reset, 1.6
 * does not; keep a running total either way. */
static void on_mcu_reset(avr_t *a)
{
	led_trace_mcu_reset(&led, cycle_base + a->cycle);
	uart_bridge_mcu_reset(&uart);
	if (core_reset)
		core_reset(a);
	/* avr_reset may zero a->cycle after this hook returns: the main loop compares */
	reset_seen = 1;
	eeprom.armed = 0;
}

/* The firmware's sleep instruction: no wall-clock sleeping here, pacing does that. */
static void no_sleep(avr_t *a, avr_cycle_count_t how_long)
{
	(void)a; (void)how_long;
}

/* simavr logs below LOG_ERROR to stdout; stdout carries only our status lines. */
static void log_to_stderr(avr_t *a, const int level, const char *format, va_list ap)
{
	if (!a || a->log >= level)
		vfprintf(stderr, format, ap);
}

static void on_signal(int sig)
{
	signal_seen = sig;
}

static void usage(FILE *f)
{
	fputs("usage: lamp_sim [options]\n"
	      "  --firmware PATH        application image, .elf or Intel HEX (e.g. lamp.hex)\n"
	      "  --bootloader PATH      bootloader HEX (e.g. optiboot_atmega328.hex); reset vector\n"
	      "                         jumps to its first address (BOOTRST programmed)\n"
	      "  --flash PATH           whole-flash file: loaded first if present, saved at exit\n"
	      "  --eeprom PATH          EEPROM file (1024 bytes): loaded if present, else erased\n"
	      "                         (0xFF); saved at exit and at a power cut\n"
	      "  --vcd PATH             LED waveform as VCD (1 ns, wire `led`)\n"
	      "  --edges PATH           LED edges as exact cycles, lines\n"
	      "                         \"<cycle> <level> <simavr_cycle>\"\n"
	      "  --uart-log PATH        every byte the MCU sent on UART0\n"
	      "  --port N               bridge UART0 to TCP 127.0.0.1:N (0 = any free port)\n"
	      "  --no-reset-on-connect  a new TCP client does not reset the MCU (default: it\n"
	      "                         does, with MCUSR.EXTRF, like the Arduino DTR auto-reset)\n"
	      "  --realtime             always pace simulated time to wall time (default: only\n"
	      "                         while a client is connected or the bootloader runs)\n"
	      "  --seconds S            stop after S simulated seconds\n"
	      "  --cycles N             stop after N cycles\n"
	      "  --cut-after-eeprom-writes K   cut power right after the K-th EEPROM byte write\n"
	      "  --cut-at-cycle C       cut power at cycle C\n"
	      "  --exit-with-parent     stop (as on SIGTERM) when the parent process dies\n"
	      "  --progress             print \"TIME cycle=<c>\" after every simulated second\n"
	      "Signals: SIGTERM/SIGINT stop cleanly (EEPROM saved), SIGUSR1 cuts the power.\n", f);
}

static int parse_u64(const char *s, uint64_t *out)
{
	char *end;
	errno = 0;
	unsigned long long v = strtoull(s, &end, 0);
	if (errno || end == s || *end || s[0] == '-')
		return -1;
	*out = v;
	return 0;
}

static int parse_options(int argc, char **argv, options_t *o)
{
	enum { O_FIRMWARE = 256, O_BOOT, O_FLASH, O_EEPROM, O_VCD, O_EDGES, O_UARTLOG, O_PORT,
	       O_NORESET, O_REALTIME, O_SECONDS, O_CYCLES, O_CUTW, O_CUTC, O_PARENT, O_PROGRESS, O_HELP };
	static const struct option longopts[] = {
		{"firmware", 1, 0, O_FIRMWARE}, {"bootloader", 1, 0, O_BOOT}, {"flash", 1, 0, O_FLASH},
		{"eeprom", 1, 0, O_EEPROM}, {"vcd", 1, 0, O_VCD}, {"edges", 1, 0, O_EDGES},
		{"uart-log", 1, 0, O_UARTLOG}, {"port", 1, 0, O_PORT},
		{"no-reset-on-connect", 0, 0, O_NORESET}, {"realtime", 0, 0, O_REALTIME},
		{"seconds", 1, 0, O_SECONDS}, {"cycles", 1, 0, O_CYCLES},
		{"cut-after-eeprom-writes", 1, 0, O_CUTW}, {"cut-at-cycle", 1, 0, O_CUTC},
		{"exit-with-parent", 0, 0, O_PARENT}, {"progress", 0, 0, O_PROGRESS}, {"help", 0, 0, O_HELP}, {0, 0, 0, 0}};
	memset(o, 0, sizeof(*o));
	o->port = -1;
	o->reset_on_connect = 1;
	int c;
	uint64_t v;
	char *end;
	while ((c = getopt_long(argc, argv, "", longopts, NULL)) != -1) {
		switch (c) {
		case O_FIRMWARE: o->firmware = optarg; break;
		case O_BOOT: o->bootloader = optarg; break;
		case O_FLASH: o->flash_file = optarg; break;
		case O_EEPROM: o->eeprom = optarg; break;
		case O_VCD: o->vcd = optarg; break;
		case O_EDGES: o->edges = optarg; break;
		case O_UARTLOG: o->uart_log = optarg; break;
		case O_PORT:
			if (parse_u64(optarg, &v) || v > 65535) {
				fprintf(stderr, "lamp_sim: --port wants 0..65535, got '%s'\n", optarg);
				return -1;
			}
			o->port = (int)v;
			break;
		case O_NORESET: o->reset_on_connect = 0; break;
		case O_REALTIME: o->realtime = 1; break;
		case O_SECONDS: {
			double s = strtod(optarg, &end);
			if (end == optarg || *end || !(s > 0) || s > 1e6) {
				fprintf(stderr, "lamp_sim: --seconds wants a positive number, got '%s'\n", optarg);
				return -1;
			}
			o->stop_cycle = (uint64_t)(s * F_CPU_HZ + 0.5);
			break;
		}
		case O_CYCLES:
			if (parse_u64(optarg, &o->stop_cycle) || !o->stop_cycle) {
				fprintf(stderr, "lamp_sim: --cycles wants a positive integer, got '%s'\n", optarg);
				return -1;
			}
			break;
		case O_CUTW:
			if (parse_u64(optarg, &o->cut_after_writes) || !o->cut_after_writes) {
				fprintf(stderr, "lamp_sim: --cut-after-eeprom-writes wants K >= 1, got '%s'\n", optarg);
				return -1;
			}
			break;
		case O_CUTC:
			if (parse_u64(optarg, &o->cut_at_cycle) || !o->cut_at_cycle) {
				fprintf(stderr, "lamp_sim: --cut-at-cycle wants C >= 1, got '%s'\n", optarg);
				return -1;
			}
			break;
		case O_PARENT: o->exit_with_parent = 1; break;
		case O_PROGRESS: o->progress = 1; break;
		case O_HELP: usage(stdout); exit(0);
		default: usage(stderr); return -1;
		}
	}
	if (optind < argc) {
		fprintf(stderr, "lamp_sim: unexpected argument '%s'\n", argv[optind]);
		return -1;
	}
	if (!o->firmware && !o->bootloader && !o->flash_file) {
		fprintf(stderr, "lamp_sim: nothing to run: give --firmware, --bootloader and/or --flash\n");
		return -1;
	}
	return 0;
}

/* Saves the device state (EEPROM, flash file) and the traces; prints the final line. */
static int finish(const options_t *o, const char *word, const char *reason, int code, double t0)
{
	uint64_t now = total_cycle();
	int bad = eeprom_store_save(&eeprom);
	if (o->flash_file)
		bad |= flash_file_save(avr, o->flash_file);
	bad |= led_trace_close(&led, now);
	uart_bridge_close(&uart);
	printf("%s%s%s eeprom_writes=%" PRIu64 " cycle=%" PRIu64 " edges=%" PRIu64 " snapped=%" PRIu64
	       " uart_in=%" PRIu64 " uart_out=%" PRIu64 " wall_s=%.3f\n",
	       word, reason ? " reason=" : "", reason ? reason : "", eeprom.writes, now, led.count, led.snapped,
	       uart.bytes_in, uart.bytes_out, wall_seconds() - t0);
	fflush(stdout);
	return bad ? 1 : code;
}

int main(int argc, char **argv)
{
	options_t o;
	uint32_t boot_start = UINT32_MAX;
	setvbuf(stdout, NULL, _IOLBF, 0);
	if (parse_options(argc, argv, &o))
		return 2;

	avr_global_logger_set(log_to_stderr);
	avr = avr_make_mcu_by_name("atmega328p");
	if (!avr) {
		fprintf(stderr, "lamp_sim: libsimavr has no atmega328p\n");
		return 1;
	}
	avr_init(avr);
	avr->log = LOG_WARNING;
	if (o.flash_file && flash_file_load(avr, o.flash_file) < 0)
		return 1;
	if (o.firmware && flash_load_application(avr, o.firmware))
		return 1;
	if (o.bootloader && flash_load_bootloader(avr, o.bootloader, &boot_start))
		return 1;
	avr->frequency = F_CPU_HZ;   /* after loading: an ELF without .mmcu would leave 1 MHz */
	avr->sleep = no_sleep;
	avr->gdb_port = 0;           /* a crash stops with cpu_Crashed instead of waiting for gdb */
	core_reset = avr->reset;
	avr->reset = on_mcu_reset;

	if (led_trace_open(&led, avr, 'B', 1, o.vcd, o.edges, &cycle_base) ||
	    eeprom_store_open(&eeprom, avr, o.eeprom, &cycle_base) ||
	    uart_bridge_open(&uart, avr, o.port, o.uart_log))
		return 1;
	if (o.port >= 0)
		printf("PORT %d\n", uart.port);

	struct sigaction sa;
	memset(&sa, 0, sizeof(sa));
	sa.sa_handler = on_signal;
	sigaction(SIGTERM, &sa, NULL);
	sigaction(SIGINT, &sa, NULL);
	sigaction(SIGUSR1, &sa, NULL);
	signal(SIGPIPE, SIG_IGN);    /* a vanished status reader must not stop the EEPROM save */
	if (o.exit_with_parent) {
		/* a test runner killed hard must not leave harnesses listening forever */
		pid_t parent = getppid();
		prctl(PR_SET_PDEATHSIG, SIGTERM);
		if (getppid() != parent)
			signal_seen = SIGTERM;
	}

	double t0 = wall_seconds();
	int paced = 0;
	double pace_origin = 0;          /* wall time at simulated cycle 0 while paced */
	uint64_t next_service = 0;
	uint64_t next_progress = F_CPU_HZ;
	uint64_t last_cycle = avr->cycle;
	int had_client = 0;

	for (;;) {
		int state = avr_run(avr);
		if (reset_seen) {
			reset_seen = 0;
			if (avr->cycle < last_cycle)
				cycle_base += last_cycle;
			printf("RESET cycle=%" PRIu64 " mcusr=0x%02x\n", total_cycle(), avr->data[MCUSR_ADDR]);
		}
		last_cycle = avr->cycle;
		if (state == cpu_Crashed) {
			printf("CRASH cycle=%" PRIu64 " pc=0x%04x\n", total_cycle(), avr->pc);
			return finish(&o, "END", "crash", EXIT_CRASH, t0);
		}
		if (state == cpu_Done) {
			printf("HALT cycle=%" PRIu64 " pc=0x%04x\n", total_cycle(), avr->pc);
			return finish(&o, "END", "halt", EXIT_HALT, t0);
		}
		if (eeprom.write_done) {
			eeprom.write_done = 0;
			/* Written through like the chip's own cells: a killed harness keeps every byte. */
			if (eeprom_store_save(&eeprom))
				return finish(&o, "END", "eeprom_file", EXIT_ERROR, t0);
			if (o.cut_after_writes && eeprom.writes >= o.cut_after_writes)
				return finish(&o, "CUT", "eeprom", EXIT_CUT, t0);
		}
		uint64_t now = total_cycle();
		if (o.cut_at_cycle && now >= o.cut_at_cycle)
			return finish(&o, "CUT", "cycle", EXIT_CUT, t0);
		if (o.stop_cycle && now >= o.stop_cycle)
			return finish(&o, "DONE", NULL, 0, t0);
		if (now < next_service)
			continue;
		next_service = now + SERVICE_CYCLES;
		if (o.progress && now >= next_progress) {
			printf("TIME cycle=%" PRIu64 "\n", now);
			next_progress += F_CPU_HZ;
		}

		if (signal_seen == SIGUSR1)
			return finish(&o, "CUT", "signal", EXIT_CUT, t0);
		if (signal_seen)
			return finish(&o, "STOP", NULL, 0, t0);
		if (uart_bridge_service(&uart)) {
			printf("CONNECT cycle=%" PRIu64 "\n", now);
			if (o.reset_on_connect) {
				/* like the DTR auto-reset: bytes the client already sent wait in the
				 * queue until the restarted firmware turns its receiver on */
				avr_reset(avr);
				avr_regbit_set(avr, avr->reset_flags.extrf);
			}
		}
		int client = uart.client_fd >= 0;
		if (had_client && !client)
			printf("DISCONNECT cycle=%" PRIu64 "\n", now);
		had_client = client;
		led_trace_flush(&led);

		int want_pace = o.realtime || client || (avr->pc >= boot_start);
		double wall = wall_seconds();
		double sim_s = (double)total_cycle() / F_CPU_HZ;
		if (want_pace && !paced)
			pace_origin = wall - sim_s;
		paced = want_pace;
		if (paced) {
			double ahead = sim_s - (wall - pace_origin);
			if (ahead > 0.0005) {
				/* sleep until wall time catches up, waking early for socket input */
				struct pollfd fds[2];
				int nfds = 0;
				if (uart.client_fd >= 0)
					fds[nfds++] = (struct pollfd){ .fd = uart.client_fd, .events = POLLIN };
				if (uart.listen_fd >= 0)
					fds[nfds++] = (struct pollfd){ .fd = uart.listen_fd, .events = POLLIN };
				struct timespec ts = { .tv_sec = (time_t)ahead,
					.tv_nsec = (long)((ahead - (time_t)ahead) * 1e9) };
				ppoll(fds, nfds, &ts, NULL);
			} else if (ahead < -0.1) {
				/* far behind (host busy): catch up gently, not in one burst */
				pace_origin = wall - sim_s;
			}
		}
	}
}
