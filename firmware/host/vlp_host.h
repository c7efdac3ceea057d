/* Host-side entry points of libvlpfw.so, for the pytest suite (tests/test_firmware_host.py,
 * through ctypes). They wrap the firmware's own pure modules (src/crc.c, ook_frame.c,
 * id_record.c, serial_cli.c) around an emulated 1 KiB EEPROM in RAM; nothing here
 * re-implements firmware logic. */
#ifndef VLP_HOST_H
#define VLP_HOST_H

#include <stddef.h>
#include <stdint.h>

#define VLP_HOST_EEPROM_BYTES 1024u   /* ATmega328P */
#define VLP_HOST_UNLIMITED (-1L)

/* ---- EEPROM record over a caller-owned 1024-byte image ---- */

/* The current ID in `image` (0..255, or -1 if unprovisioned); its sequence number in *seq. */
int vlp_host_record_load(const uint8_t *image, int *seq);

/* Stores `id` as the firmware's SETID does, starting from the record currently in `image`.
 * The emulated power goes off after `write_budget` byte writes (VLP_HOST_UNLIMITED: never):
 * later writes are lost. Returns the store result (0 ok, 1 verify failed); the number of
 * byte writes attempted goes to *writes. */
int vlp_host_record_store(uint8_t *image, long write_budget, int id, long *writes);

/* ---- A whole lamp: line assembler + command processor + EEPROM + frame ---- */

struct vlp_host_lamp;

/* A lamp booted from `image` (1024 bytes, copied; NULL = erased EEPROM, all 0xFF). */
struct vlp_host_lamp *vlp_host_lamp_new(const uint8_t *image);
void vlp_host_lamp_free(struct vlp_host_lamp *lamp);

/* Writes the boot banner into `out` (VLP_REPLY_MAX bytes); returns its length. */
size_t vlp_host_lamp_banner(struct vlp_host_lamp *lamp, uint8_t *out);

/* Feeds `n` received bytes; appends every reply to `out` (capacity `cap`) and returns the
 * total reply length, or -1 if `out` was too small. */
long vlp_host_lamp_feed(struct vlp_host_lamp *lamp, const uint8_t *in, size_t n,
                        uint8_t *out, size_t cap);

/* The lamp's current ID (-1 if none). */
int vlp_host_lamp_id(const struct vlp_host_lamp *lamp);

/* The ID the modulator was last told to show (-1 if never, i.e. still the idle pattern). */
int vlp_host_lamp_shown_id(const struct vlp_host_lamp *lamp);

/* From now on at most `budget` more EEPROM byte writes take effect (VLP_HOST_UNLIMITED:
 * all). Models a worn or failing EEPROM, for the ERR,EEPROM path. */
void vlp_host_lamp_set_write_budget(struct vlp_host_lamp *lamp, long budget);

/* Copies the lamp's emulated EEPROM into `out` (1024 bytes). */
void vlp_host_lamp_eeprom(const struct vlp_host_lamp *lamp, uint8_t *out);

#endif
