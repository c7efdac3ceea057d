/* UART0 <-> one TCP client on a 127.0.0.1 listen socket. */
#ifndef UART_BRIDGE_H
#define UART_BRIDGE_H
#include <stdint.h>
#include <stdio.h>
#include <simavr/sim_avr.h>

#define UART_QUEUE_BYTES 65536

typedef struct byte_queue_t {
	uint8_t buf[UART_QUEUE_BYTES];
	size_t head, len;
} byte_queue_t;

typedef struct uart_bridge_t {
	avr_t *avr;
	int listen_fd;          /* -1 = no socket (UART output only logged) */
	int client_fd;          /* -1 = no client */
	int port;
	int xon;                /* the UART can take another byte now */
	byte_queue_t to_mcu;    /* received from the client, not yet raised into the UART */
	byte_queue_t to_client; /* sent by the MCU, not yet written to the socket */
	avr_irq_t *input_irq;
	FILE *log;              /* every byte the MCU sent; NULL = none */
	uint64_t bytes_in, bytes_out, dropped_out;
} uart_bridge_t;

/* Hooks UART0 (clearing the STDIO and POLL_SLEEP flags).  port < 0: no socket; 0: the
 * kernel picks a free port (see ->port).  Returns 0 or -1. */
int uart_bridge_open(uart_bridge_t *b, avr_t *avr, int port, const char *log_path);
/* Non-blocking socket work: accept, read into the MCU queue, write the MCU's output.
 * Returns 1 if a new client connected (the caller may then reset the MCU), else 0. */
int uart_bridge_service(uart_bridge_t *b);
/* The MCU was reset: its UART is off until the firmware enables the receiver. */
void uart_bridge_mcu_reset(uart_bridge_t *b);
/* Tries once to write what is queued for the client; closes everything. */
void uart_bridge_close(uart_bridge_t *b);
#endif
