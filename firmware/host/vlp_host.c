#include "vlp_host.h"

#include <stdlib.h>
#include <string.h>

#include "crc.h"
#include "id_record.h"
#include "ook_frame.h"
#include "serial_cli.h"

/* An EEPROM in RAM whose power goes off after `budget` byte writes. */
struct ram_eeprom {
    uint8_t *mem;
    long budget;   /* writes still taking effect; negative = unlimited */
    long writes;   /* writes attempted */
};

static uint8_t ram_read(void *ctx, uint16_t addr)
{
    struct ram_eeprom *ee = ctx;
    /* The record logic only touches addresses 0..23 of the 1024-byte image. */
    return ee->mem[addr];
}

static void ram_write(void *ctx, uint16_t addr, uint8_t value)
{
    struct ram_eeprom *ee = ctx;
    ee->writes++;
    if (ee->budget == 0) {
        return;
    }
    if (ee->budget > 0) {
        ee->budget--;
    }
    ee->mem[addr] = value;
}

int vlp_host_record_load(const uint8_t *image, int *seq)
{
    /* Budget 0: loading never writes, and if it tried, nothing would change. */
    struct ram_eeprom ee = {(uint8_t *)image, 0, 0};
    struct vlp_eeprom_io io = {ram_read, ram_write, &ee};
    struct vlp_record rec;
    vlp_record_load(&io, &rec);
    if (seq) {
        *seq = rec.seq;
    }
    return rec.id;
}

int vlp_host_record_store(uint8_t *image, long write_budget, int id, long *writes)
{
    struct ram_eeprom ee = {image, write_budget, 0};
    struct vlp_eeprom_io io = {ram_read, ram_write, &ee};
    struct vlp_record rec;
    vlp_record_load(&io, &rec);
    int result = (int)vlp_record_store(&io, &rec, (uint8_t)id);
    if (writes) {
        *writes = ee.writes;
    }
    return result;
}

struct vlp_host_lamp {
    uint8_t mem[VLP_HOST_EEPROM_BYTES];
    struct ram_eeprom ee;
    struct vlp_eeprom_io io;
    struct vlp_record record;
    struct vlp_cli cli;
    struct vlp_cli_env env;
    int shown_id;
};

static void show_id(void *ctx, uint8_t id)
{
    struct vlp_host_lamp *lamp = ctx;
    /* Build the frame as the firmware does, so a bad ID would trip ASan/UBSan here too. */
    uint8_t chips[VLP_FRAME_CHIPS];
    vlp_frame_chips(id, chips);
    lamp->shown_id = id;
}

struct vlp_host_lamp *vlp_host_lamp_new(const uint8_t *image)
{
    struct vlp_host_lamp *lamp = calloc(1, sizeof *lamp);
    if (!lamp) {
        return NULL;
    }
    if (image) {
        memcpy(lamp->mem, image, sizeof lamp->mem);
    } else {
        memset(lamp->mem, 0xFF, sizeof lamp->mem);
    }
    lamp->ee = (struct ram_eeprom){lamp->mem, VLP_HOST_UNLIMITED, 0};
    lamp->io = (struct vlp_eeprom_io){ram_read, ram_write, &lamp->ee};
    lamp->env = (struct vlp_cli_env){&lamp->io, &lamp->record, show_id, lamp};
    lamp->shown_id = -1;
    /* The same boot order as setup() in src/lamp.cpp. */
    vlp_record_load(&lamp->io, &lamp->record);
    if (lamp->record.id != VLP_ID_NONE) {
        show_id(lamp, (uint8_t)lamp->record.id);
    }
    vlp_cli_init(&lamp->cli);
    return lamp;
}

void vlp_host_lamp_free(struct vlp_host_lamp *lamp)
{
    free(lamp);
}

size_t vlp_host_lamp_banner(struct vlp_host_lamp *lamp, uint8_t *out)
{
    return vlp_cli_banner(&lamp->record, (char *)out);
}

long vlp_host_lamp_feed(struct vlp_host_lamp *lamp, const uint8_t *in, size_t n,
                        uint8_t *out, size_t cap)
{
    size_t total = 0;
    char reply[VLP_REPLY_MAX];
    for (size_t i = 0; i < n; i++) {
        uint8_t len = vlp_cli_feed(&lamp->cli, &lamp->env, in[i], reply);
        if (total + len > cap) {
            return -1;
        }
        memcpy(out + total, reply, len);
        total += len;
    }
    return (long)total;
}

int vlp_host_lamp_id(const struct vlp_host_lamp *lamp)
{
    return lamp->record.id;
}

int vlp_host_lamp_shown_id(const struct vlp_host_lamp *lamp)
{
    return lamp->shown_id;
}

void vlp_host_lamp_set_write_budget(struct vlp_host_lamp *lamp, long budget)
{
    lamp->ee.budget = budget;
}

void vlp_host_lamp_eeprom(const struct vlp_host_lamp *lamp, uint8_t *out)
{
    memcpy(out, lamp->mem, sizeof lamp->mem);
}
