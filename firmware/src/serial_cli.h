/* The serial provisioning protocol (docs/protocol.md §2): a line assembler plus the command
 * processor for `$BODY*CCCC` lines. Pure C with no I/O of its own: built for AVR and host.
 * The firmware feeds it bytes from the UART and sends back what it returns. */
#ifndef VLP_SERIAL_CLI_H
#define VLP_SERIAL_CLI_H

#include <stdint.h>

#include "id_record.h"

#ifdef __cplusplus
extern "C" {
#endif

#define VLP_FW_VERSION "1.0.0"
#define VLP_PROTO_VERSION "1"
#define VLP_LINE_MAX 40u     /* request bytes before '\n' (a trailing '\r' not counted) */
#define VLP_REPLY_MAX 96u    /* longest reply incl. "\n" is INFO: 77 bytes */

struct vlp_cli {
    char line[VLP_LINE_MAX + 1];  /* room for a trailing '\r' */
    uint8_t len;
    uint8_t overflow;             /* the line grew past the limit: discard to '\n' */
};

/* What the command processor acts on. `on_new_id` (may be NULL) is called after a SETID was
 * stored and verified, so the firmware can swap in the new frame. */
struct vlp_cli_env {
    const struct vlp_eeprom_io *io;
    struct vlp_record *record;
    void (*on_new_id)(void *ctx, uint8_t id);
    void *ctx;
};

void vlp_cli_init(struct vlp_cli *cli);

/* Feeds one received byte. When it completes a non-empty line, handles the line and writes
 * the reply (framed, ending in "\n", not NUL-terminated) into `reply`; returns its length,
 * otherwise 0. `reply` must hold VLP_REPLY_MAX bytes. */
uint8_t vlp_cli_feed(struct vlp_cli *cli, const struct vlp_cli_env *env, uint8_t byte,
                     char *reply);

/* Writes the boot banner `$READY,...*CCCC\n` for `record` into `reply`; returns its length. */
uint8_t vlp_cli_banner(const struct vlp_record *record, char *reply);

#ifdef __cplusplus
}
#endif

#endif
