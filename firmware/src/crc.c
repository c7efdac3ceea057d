#include "crc.h"

uint16_t vlp_crc16_update(uint16_t crc, uint8_t byte)
{
    crc ^= (uint16_t)byte << 8;
    for (uint8_t i = 0; i < 8; i++) {
        crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
    }
    return crc;
}

uint16_t vlp_crc16(const uint8_t *data, size_t n)
{
    uint16_t crc = 0;
    for (size_t i = 0; i < n; i++) {
        crc = vlp_crc16_update(crc, data[i]);
    }
    return crc;
}

uint8_t vlp_crc4(uint8_t id)
{
    uint8_t crc = 0;
    for (int8_t i = 7; i >= 0; i--) {
        uint8_t feedback = (uint8_t)(((crc >> 3) ^ (id >> i)) & 1u);
        crc = (uint8_t)((crc << 1) & 0x0Fu);
        if (feedback) {
            crc ^= 0x3u;
        }
    }
    return crc;
}
