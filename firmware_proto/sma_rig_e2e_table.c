/* Generated from sma_rig.dbc by tools/codegen/firmware_c.py: do not edit. */

#include "sma_rig_e2e.h"

const struct sma_rig_e2e_message sma_rig_e2e_messages[] = {
    {0x010u, 8u, 0x5310u, 0u, 8, 4u},  /* PWM_CMD */
    {0x011u, 8u, 0x5311u, 0u, 8, 4u},  /* ENCODER */
    {0x020u, 8u, 0x5320u, 0u, 8, 4u},  /* RIG_CONTROL */
    {0x021u, 8u, 0x5321u, 0u, 8, 4u},  /* RIG_STATUS */
    {0x700u, 8u, 0x5370u, 0u, -1, 0u},  /* EMU_TRUTH_A */
    {0x701u, 8u, 0x5371u, 0u, -1, 0u},  /* EMU_TRUTH_B */
};

const size_t sma_rig_e2e_message_count =
    sizeof(sma_rig_e2e_messages) / sizeof(sma_rig_e2e_messages[0]);
