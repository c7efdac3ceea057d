/* Flash images.  Loading an ELF also sets the MCU's clock if the ELF carries a .mmcu
 * section, so the caller sets the frequency after loading. */
#include "flash_image.h"
#include <simavr/sim_elf.h>
#include <errno.h>
#include <stdlib.h>
#include <stdio.h>
#include <string.h>
#include <unistd.h>

static int ends_with(const char *s, const char *suffix)
{
	size_t n = strlen(s), m = strlen(suffix);
	return n >= m && !strcmp(s + n - m, suffix);
}

static int hex_byte(const char *s)
{
	int v = 0;
	for (int i = 0; i < 2; i++) {
		char c = s[i];
		v <<= 4;
		if (c >= '0' && c <= '9') v |= c - '0';
		else if (c >= 'A' && c <= 'F') v |= c - 'A' + 10;
		else if (c >= 'a' && c <= 'f') v |= c - 'a' + 10;
		else return -1;
	}
	return v;
}

/* Intel HEX into flash; *lowest gets the lowest data address.  Our own parser: simavr
 * 1.6's read_ihex_chunks rejects record type 03 (start segment address), which the
 * Optiboot hex that Debian ships ends with, and then mis-sizes the chunk. */
static int load_hex(avr_t *avr, const char *path, uint32_t *lowest)
{
	FILE *f = fopen(path, "r");
	if (!f) {
		perror(path);
		return -1;
	}
	char line[600];
	uint32_t base = 0, low = UINT32_MAX;
	int lineno = 0, ended = 0, bad = 0;
	while (!ended && fgets(line, sizeof(line), f)) {
		lineno++;
		size_t n = strcspn(line, "\r\n");
		line[n] = 0;
		if (n == 0)
			continue;
		uint8_t rec[256 + 5];
		int len = (int)(n - 1) / 2;
		if (line[0] != ':' || n % 2 == 0 || len < 5 || len > (int)sizeof(rec)) {
			bad = 1;
			break;
		}
		uint8_t sum = 0;
		for (int i = 0; i < len; i++) {
			int v = hex_byte(line + 1 + 2 * i);
			if (v < 0) { bad = 1; break; }
			rec[i] = (uint8_t)v;
			sum += (uint8_t)v;
		}
		if (bad || sum != 0 || rec[0] + 5 != len) {
			bad = 1;
			break;
		}
		uint32_t addr = (rec[1] << 8) | rec[2];
		switch (rec[3]) {
		case 0x00:
			addr += base;
			if (addr + rec[0] > avr->flashend + 1) {
				fprintf(stderr, "lamp_sim: %s:%d: data at 0x%x is outside the %u-byte flash\n",
					path, lineno, addr, avr->flashend + 1);
				fclose(f);
				return -1;
			}
			memcpy(avr->flash + addr, rec + 4, rec[0]);
			if (rec[0] && addr < low)
				low = addr;
			break;
		case 0x01: ended = 1; break;
		case 0x02: base = ((rec[4] << 8) | rec[5]) << 4; break;
		case 0x04: base = ((rec[4] << 8) | rec[5]) << 16; break;
		case 0x03: case 0x05: break;   /* start addresses: the reset vector decides */
		default: bad = 1; break;
		}
		if (bad)
			break;
	}
	fclose(f);
	if (bad || !ended || low == UINT32_MAX) {
		fprintf(stderr, "lamp_sim: %s:%d: not a valid Intel HEX file (%s)\n", path, lineno,
			bad ? "bad record" : !ended ? "no end record" : "no data");
		return -1;
	}
	/* code may run anywhere in flash: the bootloader writes the application itself */
	avr->codeend = avr->flashend;
	*lowest = low;
	return 0;
}

int flash_load_application(avr_t *avr, const char *path)
{
	if (ends_with(path, ".elf")) {
		elf_firmware_t fw;
		memset(&fw, 0, sizeof(fw));
		if (access(path, R_OK) || elf_read_firmware(path, &fw)) {
			fprintf(stderr, "lamp_sim: cannot read the ELF %s\n", path);
			return -1;
		}
		if (fw.mmcu[0] && strcmp(fw.mmcu, "atmega328p")) {
			fprintf(stderr, "lamp_sim: %s is built for %s, not atmega328p\n", path, fw.mmcu);
			return -1;
		}
		/* the EEPROM comes from the EEPROM file, as on a part flashed from a .hex */
		free(fw.eeprom);
		fw.eeprom = NULL;
		fw.eesize = 0;
		avr_load_firmware(avr, &fw);
		avr->codeend = avr->flashend;
		return 0;
	}
	uint32_t low;
	return load_hex(avr, path, &low);
}

int flash_load_bootloader(avr_t *avr, const char *path, uint32_t *boot_start)
{
	if (load_hex(avr, path, boot_start))
		return -1;
	avr->reset_pc = *boot_start;
	avr->pc = *boot_start;
	return 0;
}

int flash_file_load(avr_t *avr, const char *path)
{
	FILE *f = fopen(path, "rb");
	if (!f)
		return errno == ENOENT ? 0 : (perror(path), -1);
	size_t n = fread(avr->flash, 1, avr->flashend + 1, f);
	fclose(f);
	if (n != avr->flashend + 1) {
		fprintf(stderr, "lamp_sim: flash file %s must hold exactly %u bytes\n", path, avr->flashend + 1);
		return -1;
	}
	avr->codeend = avr->flashend;
	return 1;
}

int flash_file_save(avr_t *avr, const char *path)
{
	char tmp[4096];
	snprintf(tmp, sizeof(tmp), "%s.tmp%d", path, (int)getpid());
	FILE *f = fopen(tmp, "wb");
	if (!f || fwrite(avr->flash, 1, avr->flashend + 1, f) != avr->flashend + 1 || fclose(f)) {
		perror(tmp);
		return -1;
	}
	return rename(tmp, path) ? (perror(path), -1) : 0;
}
