#include "id_record.h"

#include "crc.h"

static uint16_t slot_addr(uint8_t slot)
{
    return slot == 0 ? VLP_RECORD_SLOT_A : VLP_RECORD_SLOT_B;
}

static void encode(uint8_t seq, uint8_t id, uint8_t rec[VLP_RECORD_BYTES])
{
    rec[0] = VLP_RECORD_MAGIC0;
    rec[1] = VLP_RECORD_MAGIC1;
    rec[2] = VLP_RECORD_LAYOUT;
    rec[3] = seq;
    rec[4] = id;
    rec[5] = 0;
    uint16_t crc = vlp_crc16(rec, 6);
    rec[6] = (uint8_t)(crc & 0xFFu);
    rec[7] = (uint8_t)(crc >> 8);
}

/* Reads one slot; returns 1 and fills *id, *seq when it is valid. */
static uint8_t read_slot(const struct vlp_eeprom_io *io, uint8_t slot, int16_t *id, uint8_t *seq)
{
    uint8_t rec[VLP_RECORD_BYTES];
    uint16_t base = slot_addr(slot);
    for (uint8_t i = 0; i < VLP_RECORD_BYTES; i++) {
        rec[i] = io->read(io->ctx, (uint16_t)(base + i));
    }
    if (rec[0] != VLP_RECORD_MAGIC0 || rec[1] != VLP_RECORD_MAGIC1 || rec[2] != VLP_RECORD_LAYOUT) {
        return 0;
    }
    uint16_t crc = (uint16_t)(rec[6] | ((uint16_t)rec[7] << 8));
    if (crc != vlp_crc16(rec, 6)) {
        return 0;
    }
    uint16_t value = (uint16_t)(rec[4] | ((uint16_t)rec[5] << 8));
    if (value > 255u) {
        return 0;
    }
    *id = (int16_t)value;
    *seq = rec[3];
    return 1;
}

void vlp_record_load(const struct vlp_eeprom_io *io, struct vlp_record *out)
{
    int16_t id_a = VLP_ID_NONE, id_b = VLP_ID_NONE;
    uint8_t seq_a = 0, seq_b = 0;
    uint8_t ok_a = read_slot(io, 0, &id_a, &seq_a);
    uint8_t ok_b = read_slot(io, 1, &id_b, &seq_b);
    /* B wins only when strictly newer; a tie (impossible from vlp_record_store) picks A. */
    if (ok_b && (!ok_a || (int8_t)(uint8_t)(seq_b - seq_a) > 0)) {
        out->id = id_b;
        out->seq = seq_b;
        out->slot = 1;
    } else if (ok_a) {
        out->id = id_a;
        out->seq = seq_a;
        out->slot = 0;
    } else {
        out->id = VLP_ID_NONE;
        out->seq = 0;
        out->slot = VLP_SLOT_NONE;
    }
}

/* Like avr-libc eeprom_update_byte: a cell that already holds the value is not worn. */
static void update_byte(const struct vlp_eeprom_io *io, uint16_t addr, uint8_t value)
{
    if (io->read(io->ctx, addr) != value) {
        io->write(io->ctx, addr, value);
    }
}

enum vlp_store_result vlp_record_store(const struct vlp_eeprom_io *io, struct vlp_record *rec,
                                       uint8_t id)
{
    uint8_t target = rec->slot == 0 ? 1 : 0;
    uint8_t seq = (uint8_t)(rec->seq + 1u);
    uint8_t bytes[VLP_RECORD_BYTES];
    encode(seq, id, bytes);
    uint16_t base = slot_addr(target);

    /* Invalidate first so a half-written slot can never pass as valid ... */
    update_byte(io, base, 0x00u);
    for (uint8_t i = 1; i < VLP_RECORD_BYTES; i++) {
        update_byte(io, (uint16_t)(base + i), bytes[i]);
    }
    /* ... and commit with the magic byte once every other byte is in place. */
    update_byte(io, base, VLP_RECORD_MAGIC0);

    struct vlp_record now;
    vlp_record_load(io, &now);
    if (now.slot != target || now.id != (int16_t)id || now.seq != seq) {
        return VLP_STORE_VERIFY_FAILED;
    }
    *rec = now;
    return VLP_STORE_OK;
}
