#include "serial_cli.h"

#include "crc.h"

/* A reply under construction: the body goes in after the '$'. */
struct reply {
    char *buf;
    uint8_t len;
};

static void put_char(struct reply *r, char c)
{
    /* VLP_REPLY_MAX leaves room for the longest reply; the guard keeps a future longer
     * reply from overrunning the buffer instead of corrupting RAM. */
    if (r->len < VLP_REPLY_MAX) {
        r->buf[r->len++] = c;
    }
}

static void put_str(struct reply *r, const char *s)
{
    while (*s) {
        put_char(r, *s++);
    }
}

static void put_uint(struct reply *r, uint16_t v)
{
    char digits[5];
    uint8_t n = 0;
    do {
        digits[n++] = (char)('0' + v % 10u);
        v /= 10u;
    } while (v);
    while (n) {
        put_char(r, digits[--n]);
    }
}

static void put_id(struct reply *r, int16_t id)
{
    if (id == VLP_ID_NONE) {
        put_str(r, "none");
    } else {
        put_uint(r, (uint16_t)id);
    }
}

static void begin(struct reply *r, char *buf)
{
    r->buf = buf;
    r->len = 0;
    put_char(r, '$');
}

/* Appends "*CCCC\n" over the body written since begin(); returns the total length. */
static uint8_t finish(struct reply *r)
{
    static const char HEX[] = "0123456789ABCDEF";
    uint16_t crc = vlp_crc16((const uint8_t *)r->buf + 1, (uint8_t)(r->len - 1u));
    put_char(r, '*');
    for (int8_t shift = 12; shift >= 0; shift -= 4) {
        put_char(r, HEX[(crc >> shift) & 0xFu]);
    }
    put_char(r, '\n');
    return r->len;
}

static uint8_t error_reply(char *buf, const char *code)
{
    struct reply r;
    begin(&r, buf);
    put_str(&r, "ERR,");
    put_str(&r, code);
    return finish(&r);
}

uint8_t vlp_cli_banner(const struct vlp_record *record, char *reply)
{
    struct reply r;
    begin(&r, reply);
    put_str(&r, "READY,fw=" VLP_FW_VERSION ",proto=" VLP_PROTO_VERSION ",id=");
    put_id(&r, record->id);
    return finish(&r);
}

void vlp_cli_init(struct vlp_cli *cli)
{
    cli->len = 0;
    cli->overflow = 0;
}

static int8_t hex_value(char c)
{
    if (c >= '0' && c <= '9') return (int8_t)(c - '0');
    /* Uppercase only, as the spec writes the CRC and tools/framing.py parses it. */
    if (c >= 'A' && c <= 'F') return (int8_t)(c - 'A' + 10);
    return -1;
}

/* Compares the n-byte field at s with the NUL-terminated word. */
static uint8_t field_is(const char *s, uint8_t n, const char *word)
{
    uint8_t i = 0;
    for (; i < n; i++) {
        if (word[i] != s[i]) {
            return 0;
        }
    }
    return word[i] == '\0';
}

static uint8_t info_reply(const struct vlp_record *rec, char *buf)
{
    struct reply r;
    begin(&r, buf);
    put_str(&r, "INFO,fw=" VLP_FW_VERSION ",proto=" VLP_PROTO_VERSION ",id=");
    put_id(&r, rec->id);
    put_str(&r, ",seq=");
    put_uint(&r, rec->seq);
    put_str(&r, ",chip_cycles=800,frame_chips=30");
    return finish(&r);
}

static uint8_t id_reply(const struct vlp_record *rec, char *buf)
{
    struct reply r;
    begin(&r, buf);
    put_str(&r, "ID,");
    put_id(&r, rec->id);
    return finish(&r);
}

/* SETID with its argument at arg (n bytes, may contain further commas). */
static uint8_t setid(const struct vlp_cli_env *env, const char *arg, uint8_t n, char *buf)
{
    if (n < 1 || n > 3) {
        return error_reply(buf, "ARGS");
    }
    uint16_t value = 0;
    for (uint8_t i = 0; i < n; i++) {
        if (arg[i] < '0' || arg[i] > '9') {
            return error_reply(buf, "ARGS");
        }
        value = (uint16_t)(value * 10u + (uint16_t)(arg[i] - '0'));
    }
    if (value > 255u) {
        return error_reply(buf, "RANGE");
    }
    if (vlp_record_store(env->io, env->record, (uint8_t)value) != VLP_STORE_OK) {
        return error_reply(buf, "EEPROM");
    }
    if (env->on_new_id) {
        env->on_new_id(env->ctx, (uint8_t)value);
    }
    struct reply r;
    begin(&r, buf);
    put_str(&r, "OK,SETID,");
    put_uint(&r, value);
    return finish(&r);
}

/* Handles one complete line of n bytes (no '\n', no trailing '\r'). */
static uint8_t handle_line(const struct vlp_cli_env *env, const char *line, uint8_t n, char *buf)
{
    /* Framing: '$' BODY '*' 4 hex digits, BODY printable without '$' and '*'. */
    if (n < 6 || line[0] != '$' || line[n - 5] != '*') {
        return error_reply(buf, "FRAMING");
    }
    uint8_t body_len = (uint8_t)(n - 6);
    const char *body = line + 1;
    for (uint8_t i = 0; i < body_len; i++) {
        char c = body[i];
        if (c < 0x20 || c > 0x7E || c == '$' || c == '*') {
            return error_reply(buf, "FRAMING");
        }
    }
    uint16_t sent = 0;
    for (uint8_t i = 0; i < 4; i++) {
        int8_t h = hex_value(line[n - 4 + i]);
        if (h < 0) {
            return error_reply(buf, "FRAMING");
        }
        sent = (uint16_t)((sent << 4) | (uint8_t)h);
    }
    if (vlp_crc16((const uint8_t *)body, body_len) != sent) {
        return error_reply(buf, "CHECKSUM");
    }

    uint8_t cmd_len = 0;
    while (cmd_len < body_len && body[cmd_len] != ',') {
        cmd_len++;
    }
    uint8_t has_args = cmd_len < body_len;
    const char *args = body + cmd_len + 1;
    uint8_t args_len = has_args ? (uint8_t)(body_len - cmd_len - 1) : 0;

    if (field_is(body, cmd_len, "INFO")) {
        return has_args ? error_reply(buf, "ARGS") : info_reply(env->record, buf);
    }
    if (field_is(body, cmd_len, "GETID")) {
        return has_args ? error_reply(buf, "ARGS") : id_reply(env->record, buf);
    }
    if (field_is(body, cmd_len, "SETID")) {
        return has_args ? setid(env, args, args_len, buf) : error_reply(buf, "ARGS");
    }
    return error_reply(buf, "UNKNOWN");
}

uint8_t vlp_cli_feed(struct vlp_cli *cli, const struct vlp_cli_env *env, uint8_t byte,
                     char *reply)
{
    if (byte != '\n') {
        if (cli->len < sizeof cli->line) {
            cli->line[cli->len++] = (char)byte;
        } else {
            cli->overflow = 1;
        }
        return 0;
    }
    uint8_t n = cli->len;
    uint8_t overflow = cli->overflow;
    vlp_cli_init(cli);
    if (!overflow && n > 0 && cli->line[n - 1] == '\r') {
        n--;
    }
    if (overflow || n > VLP_LINE_MAX) {
        return error_reply(reply, "TOOLONG");
    }
    if (n == 0) {
        return 0;
    }
    return handle_line(env, cli->line, n, reply);
}
