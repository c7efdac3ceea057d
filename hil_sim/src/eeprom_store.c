/* EEPROM persistence and write counting.
 * simavr 1.6 returns -1 from the EEPROM ioctls even on success (fixed upstream in PR
 * #524); only -2 means a bad argument, so that is the only failure checked. */
#include "eeprom_store.h"
#include <simavr/avr_eeprom.h>
#include <simavr/sim_io.h>
#include <errno.h>
#include <stdio.h>
#include <string.h>
#include <unistd.h>

#define EECR_ADDR 0x3F      /* data-space address of EECR on the atmega328p */
#define EEPE_BIT  (1 << 1)
#define EEMPE_BIT (1 << 2)

static void on_eecr_write(avr_t *avr, avr_io_addr_t addr, uint8_t v, void *param)
{
	(void)addr;
	eeprom_store_t *s = param;
	uint64_t now = *s->cycle_base + avr->cycle;
	/* Judge by the value the firmware wrote, not by EECR afterwards: the EEPROM
	 * module's own writer, chained on the same register, clears the bits again. */
	if ((v & EEPE_BIT) && (v & EEMPE_BIT) && s->armed && now - s->armed_cycle <= 4) {
		s->writes++;
		s->write_done = 1;
		s->armed = 0;
	} else if ((v & EEMPE_BIT) && !(v & EEPE_BIT)) {
		s->armed = 1;
		s->armed_cycle = now;
	}
}

static int set_contents(avr_t *avr, uint8_t *buf)
{
	avr_eeprom_desc_t d = { .ee = buf, .offset = 0, .size = EEPROM_BYTES };
	return avr_ioctl(avr, AVR_IOCTL_EEPROM_SET, &d) == -2 ? -1 : 0;
}

int eeprom_store_open(eeprom_store_t *s, avr_t *avr, const char *path, const uint64_t *cycle_base)
{
	uint8_t buf[EEPROM_BYTES];
	memset(s, 0, sizeof(*s));
	s->avr = avr;
	s->path = path;
	s->cycle_base = cycle_base;
	memset(buf, 0xFF, sizeof(buf));
	if (path) {
		FILE *f = fopen(path, "rb");
		if (f) {
			size_t n = fread(buf, 1, sizeof(buf), f);
			int extra = fgetc(f) != EOF;
			fclose(f);
			if (n != sizeof(buf) || extra) {
				fprintf(stderr, "lamp_sim: EEPROM file %s must hold exactly %d bytes\n",
					path, EEPROM_BYTES);
				return -1;
			}
		} else if (errno != ENOENT) {
			perror(path);
			return -1;
		}
	}
	if (set_contents(avr, buf)) {
		fprintf(stderr, "lamp_sim: could not load the EEPROM\n");
		return -1;
	}
	avr_register_io_write(avr, EECR_ADDR, on_eecr_write, s);
	return 0;
}

int eeprom_store_save(eeprom_store_t *s)
{
	uint8_t buf[EEPROM_BYTES];
	char tmp[4096];
	if (!s->path)
		return 0;
	avr_eeprom_desc_t d = { .ee = buf, .offset = 0, .size = EEPROM_BYTES };
	if (avr_ioctl(s->avr, AVR_IOCTL_EEPROM_GET, &d) == -2) {
		fprintf(stderr, "lamp_sim: could not read the EEPROM\n");
		return -1;
	}
	/* GET with .ee set may point .ee at live memory instead of copying into it */
	const uint8_t *data = d.ee ? d.ee : buf;
	snprintf(tmp, sizeof(tmp), "%s.tmp%d", s->path, (int)getpid());
	FILE *f = fopen(tmp, "wb");
	if (!f || fwrite(data, 1, EEPROM_BYTES, f) != EEPROM_BYTES || fclose(f) != 0) {
		perror(tmp);
		return -1;
	}
	if (rename(tmp, s->path) != 0) {
		perror(s->path);
		return -1;
	}
	return 0;
}
