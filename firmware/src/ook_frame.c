#include "ook_frame.h"

#include "crc.h"

static const uint8_t SYNC[6] = {1, 1, 1, 0, 0, 0};

void vlp_frame_chips(uint8_t id, uint8_t out[VLP_FRAME_CHIPS])
{
    uint8_t n = 0;
    for (uint8_t i = 0; i < sizeof SYNC; i++) {
        out[n++] = SYNC[i];
    }
    uint16_t word = (uint16_t)(((uint16_t)id << 4) | vlp_crc4(id));
    for (int8_t bit = 11; bit >= 0; bit--) {
        /* Manchester: 1 -> on,off and 0 -> off,on keeps every frame at 15 on-chips. */
        uint8_t one = (uint8_t)((word >> bit) & 1u);
        out[n++] = one;
        out[n++] = (uint8_t)!one;
    }
}

void vlp_idle_chips(uint8_t out[VLP_IDLE_CHIPS])
{
    out[0] = 1;
    out[1] = 0;
}
