/* UART bridge.  Bytes go into the simulated UART only while it signals XON (its 64-entry
 * input FIFO has room and the receiver is on), so nothing is lost or dropped by simavr;
 * simavr then hands them to the firmware at the programmed baud rate. */
#include "uart_bridge.h"
#include <simavr/avr_uart.h>
#include <simavr/sim_io.h>
#include <arpa/inet.h>
#include <errno.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <string.h>
#include <sys/socket.h>
#include <unistd.h>

static int queue_put(byte_queue_t *q, uint8_t c)
{
	if (q->len == UART_QUEUE_BYTES)
		return -1;
	q->buf[(q->head + q->len) % UART_QUEUE_BYTES] = c;
	q->len++;
	return 0;
}

static uint8_t queue_take(byte_queue_t *q)
{
	uint8_t c = q->buf[q->head];
	q->head = (q->head + 1) % UART_QUEUE_BYTES;
	q->len--;
	return c;
}

static void feed(uart_bridge_t *b)
{
	/* raising a byte can synchronously raise XOFF, which clears b->xon */
	while (b->xon && b->to_mcu.len) {
		b->bytes_in++;
		avr_raise_irq(b->input_irq, queue_take(&b->to_mcu));
	}
}

static void on_xon(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq; (void)value;
	uart_bridge_t *b = param;
	b->xon = 1;
	feed(b);
}

static void on_xoff(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq; (void)value;
	((uart_bridge_t *)param)->xon = 0;
}

static void on_output(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq;
	uart_bridge_t *b = param;
	uint8_t c = value & 0xff;
	b->bytes_out++;
	if (b->log)
		fputc(c, b->log);
	if (b->client_fd >= 0 && queue_put(&b->to_client, c))
		b->dropped_out++;
}

static int set_nonblocking(int fd)
{
	int fl = fcntl(fd, F_GETFL);
	return fl < 0 ? -1 : fcntl(fd, F_SETFL, fl | O_NONBLOCK);
}

int uart_bridge_open(uart_bridge_t *b, avr_t *avr, int port, const char *log_path)
{
	memset(b, 0, sizeof(*b));
	b->avr = avr;
	b->listen_fd = b->client_fd = -1;
	uint32_t flags = 0;   /* no STDIO echo, no usleep on every empty UCSR0A poll */
	avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
	b->input_irq = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), on_output, b);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), on_xon, b);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF), on_xoff, b);
	if (log_path && !(b->log = fopen(log_path, "wb"))) {
		perror(log_path);
		return -1;
	}
	if (port < 0)
		return 0;
	struct sockaddr_in a = { .sin_family = AF_INET, .sin_port = htons(port),
		.sin_addr.s_addr = htonl(INADDR_LOOPBACK) };
	int one = 1;
	b->listen_fd = socket(AF_INET, SOCK_STREAM, 0);
	if (b->listen_fd < 0 ||
	    setsockopt(b->listen_fd, SOL_SOCKET, SO_REUSEADDR, &one, sizeof(one)) ||
	    bind(b->listen_fd, (struct sockaddr *)&a, sizeof(a)) ||
	    listen(b->listen_fd, 4) || set_nonblocking(b->listen_fd)) {
		fprintf(stderr, "lamp_sim: cannot listen on 127.0.0.1:%d: %s\n", port, strerror(errno));
		return -1;
	}
	socklen_t len = sizeof(a);
	getsockname(b->listen_fd, (struct sockaddr *)&a, &len);
	b->port = ntohs(a.sin_port);
	return 0;
}

static void drop_client(uart_bridge_t *b)
{
	close(b->client_fd);
	b->client_fd = -1;
	b->to_client.len = 0;
}

static void flush_output(uart_bridge_t *b)
{
	while (b->client_fd >= 0 && b->to_client.len) {
		size_t chunk = b->to_client.len;
		if (b->to_client.head + chunk > UART_QUEUE_BYTES)
			chunk = UART_QUEUE_BYTES - b->to_client.head;
		ssize_t n = send(b->client_fd, b->to_client.buf + b->to_client.head, chunk, MSG_NOSIGNAL);
		if (n < 0) {
			if (errno != EAGAIN && errno != EWOULDBLOCK)
				drop_client(b);
			return;
		}
		b->to_client.head = (b->to_client.head + n) % UART_QUEUE_BYTES;
		b->to_client.len -= n;
	}
}

int uart_bridge_service(uart_bridge_t *b)
{
	int connected = 0;
	if (b->listen_fd >= 0) {
		int fd = accept(b->listen_fd, NULL, NULL);
		if (fd >= 0) {
			/* a new session replaces an old one that may not have noticed its close yet */
			if (b->client_fd >= 0)
				drop_client(b);
			int one = 1;
			setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof(one));
			set_nonblocking(fd);
			b->client_fd = fd;
			/* a new session: what the last client sent and the MCU did not take yet
			 * is dropped, like a serial adapter unplugged with bytes in its buffer */
			b->to_mcu.len = 0;
			connected = 1;
		}
	}
	size_t room = UART_QUEUE_BYTES - b->to_mcu.len;
	/* with our queue full, bytes wait in the kernel buffer: TCP flow control */
	if (b->client_fd >= 0 && room) {
		uint8_t buf[4096];
		ssize_t n = recv(b->client_fd, buf, room < sizeof(buf) ? room : sizeof(buf), 0);
		if (n == 0)
			drop_client(b);
		else if (n < 0 && errno != EAGAIN && errno != EWOULDBLOCK)
			drop_client(b);
		for (ssize_t i = 0; i < n; i++)
			queue_put(&b->to_mcu, buf[i]);
	}
	flush_output(b);
	feed(b);
	if (b->log)
		fflush(b->log);   /* lets a reader follow a live run */
	return connected;
}

void uart_bridge_mcu_reset(uart_bridge_t *b)
{
	b->xon = 0;
}

void uart_bridge_close(uart_bridge_t *b)
{
	if (b->client_fd >= 0) {
		flush_output(b);
		drop_client(b);
	}
	if (b->listen_fd >= 0)
		close(b->listen_fd);
	b->listen_fd = -1;
	if (b->log)
		fclose(b->log);
	b->log = NULL;
}
