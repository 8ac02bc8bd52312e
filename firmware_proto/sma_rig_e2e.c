/**
 * @file sma_rig_e2e.c
 *
 * End-to-end protection of the sma_rig protocol; see sma_rig_e2e.h and PROTOCOL.md.
 */

#include "sma_rig_e2e.h"

#define SMA_RIG_CRC8_POLY (0x1Du)
#define SMA_RIG_CRC8_INIT (0xFFu)
#define SMA_RIG_CRC8_XOR_OUT (0xFFu)

uint8_t sma_rig_crc8_update(uint8_t crc, const uint8_t *data, size_t size)
{
    for (size_t i = 0u; i < size; i++) {
        crc ^= data[i];
        for (int bit = 0; bit < 8; bit++) {
            unsigned shifted = (unsigned)crc << 1;

            crc = (uint8_t)((crc & 0x80u) ? (shifted ^ SMA_RIG_CRC8_POLY) : shifted);
        }
    }
    return crc;
}

uint8_t sma_rig_e2e_crc(uint16_t data_id, const uint8_t *data, size_t size, size_t crc_byte)
{
    const uint8_t id[2] = {(uint8_t)(data_id & 0xFFu), (uint8_t)(data_id >> 8)};
    uint8_t crc = sma_rig_crc8_update(SMA_RIG_CRC8_INIT, id, 2u);

    crc = sma_rig_crc8_update(crc, data, crc_byte);
    if (crc_byte + 1u < size) {
        crc = sma_rig_crc8_update(crc, &data[crc_byte + 1u], size - crc_byte - 1u);
    }
    return (uint8_t)(crc ^ SMA_RIG_CRC8_XOR_OUT);
}

const struct sma_rig_e2e_message *sma_rig_e2e_find(uint32_t frame_id)
{
    for (size_t i = 0u; i < sma_rig_e2e_message_count; i++) {
        if (sma_rig_e2e_messages[i].frame_id == frame_id) {
            return &sma_rig_e2e_messages[i];
        }
    }
    return NULL;
}

enum sma_rig_check sma_rig_e2e_check(uint32_t frame_id, const uint8_t *data, size_t size)
{
    const struct sma_rig_e2e_message *msg_p = sma_rig_e2e_find(frame_id);

    if (msg_p == NULL) {
        return SMA_RIG_CHECK_UNKNOWN_ID;
    }
    if (size != msg_p->length) {
        return SMA_RIG_CHECK_BAD_LENGTH;
    }
    if (sma_rig_e2e_crc(msg_p->data_id, data, size, msg_p->crc_byte) != data[msg_p->crc_byte]) {
        return SMA_RIG_CHECK_BAD_CRC;
    }
    return SMA_RIG_CHECK_OK;
}

uint8_t sma_rig_e2e_counter(const struct sma_rig_e2e_message *msg_p, const uint8_t *data)
{
    unsigned start = (unsigned)msg_p->counter_start;
    unsigned mask = (1u << msg_p->counter_bits) - 1u;

    return (uint8_t)((data[start / 8u] >> (start % 8u)) & mask);
}

void sma_rig_e2e_protect(const struct sma_rig_e2e_message *msg_p, uint8_t *data,
                         uint8_t counter)
{
    if (msg_p->counter_start >= 0) {
        unsigned start = (unsigned)msg_p->counter_start;
        unsigned mask = ((1u << msg_p->counter_bits) - 1u) << (start % 8u);
        uint8_t *byte_p = &data[start / 8u];

        *byte_p = (uint8_t)((*byte_p & ~mask) | (((unsigned)counter << (start % 8u)) & mask));
    }
    data[msg_p->crc_byte] = sma_rig_e2e_crc(msg_p->data_id, data, msg_p->length,
                                            msg_p->crc_byte);
}

void sma_rig_counter_init(struct sma_rig_counter_tracker *tracker_p, uint8_t counter_bits)
{
    tracker_p->modulus = (uint8_t)(1u << counter_bits);
    tracker_p->has_last = false;
    tracker_p->last = 0u;
    tracker_p->lost = 0u;
}

enum sma_rig_counter_class sma_rig_counter_classify(struct sma_rig_counter_tracker *tracker_p,
                                                    uint8_t counter)
{
    unsigned delta;

    if (!tracker_p->has_last) {
        tracker_p->has_last = true;
        tracker_p->last = counter;
        return SMA_RIG_COUNTER_FIRST;
    }
    delta = ((unsigned)counter + tracker_p->modulus - tracker_p->last) % tracker_p->modulus;
    if (delta == 1u) {
        tracker_p->last = counter;
        return SMA_RIG_COUNTER_IN_ORDER;
    }
    if (delta == 0u) {
        return SMA_RIG_COUNTER_REPEATED;
    }
    if (delta < tracker_p->modulus / 2u) {
        tracker_p->last = counter;
        tracker_p->lost += delta - 1u;
        return SMA_RIG_COUNTER_SKIPPED;
    }
    return SMA_RIG_COUNTER_STALE;
}

bool sma_rig_seq_is_stale(uint32_t answers_seq, bool has_last, uint32_t last_applied,
                          unsigned bits)
{
    uint32_t mask = (bits >= 32u) ? 0xFFFFFFFFu : ((1u << bits) - 1u);
    uint32_t half = 1u << (bits - 1u);

    if (!has_last) {
        return false;
    }
    return ((answers_seq - last_applied) & mask) >= half;
}
