/* The lamp-ID record in EEPROM (docs/protocol.md §3): two 8-byte slots at addresses 0 and 16,
 * sequence-numbered and CRC-checked, updated so that a power cut after any byte write leaves
 * the old or the new record. Pure C over an abstract byte interface: built for AVR and host. */
#ifndef VLP_ID_RECORD_H
#define VLP_ID_RECORD_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define VLP_RECORD_SLOT_A 0u      /* EEPROM byte address of slot A */
#define VLP_RECORD_SLOT_B 16u     /* EEPROM byte address of slot B */
#define VLP_RECORD_BYTES 8u
#define VLP_RECORD_MAGIC0 0x56u   /* 'V', written last: commits the slot */
#define VLP_RECORD_MAGIC1 0x4Cu   /* 'L' */
#define VLP_RECORD_LAYOUT 1u
#define VLP_ID_NONE (-1)
#define VLP_SLOT_NONE 0xFFu

/* Byte access to the EEPROM. `write` may be a no-op (a power cut or a worn cell): the record
 * logic always reads back what it wrote. Both get the caller's `ctx`. Addresses are bytes. */
struct vlp_eeprom_io {
    uint8_t (*read)(void *ctx, uint16_t addr);
    void (*write)(void *ctx, uint16_t addr, uint8_t value);
    void *ctx;
};

/* The current record as the lamp knows it. */
struct vlp_record {
    int16_t id;      /* 0..255, or VLP_ID_NONE when no slot is valid (unprovisioned) */
    uint8_t seq;     /* sequence number of the current slot (0 when unprovisioned) */
    uint8_t slot;    /* 0 = A, 1 = B, VLP_SLOT_NONE */
};

enum vlp_store_result {
    VLP_STORE_OK = 0,
    VLP_STORE_VERIFY_FAILED = 1   /* the new slot did not read back: the old record is kept */
};

/* Finds the current record: the valid slot with the newer sequence number. */
void vlp_record_load(const struct vlp_eeprom_io *io, struct vlp_record *out);

/* Writes `id` with sequence number rec->seq + 1 into the slot that is not current, in the
 * power-cut-safe order (byte 0 cleared, bytes 1..7, byte 0 = 'V'), skipping bytes that already
 * hold the right value, then reloads. On VLP_STORE_OK *rec is the new record; otherwise *rec is
 * unchanged. */
enum vlp_store_result vlp_record_store(const struct vlp_eeprom_io *io, struct vlp_record *rec,
                                       uint8_t id);

#ifdef __cplusplus
}
#endif

#endif
