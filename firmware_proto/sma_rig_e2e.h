/**
 * @file sma_rig_e2e.h
 *
 * End-to-end protection of the sma_rig protocol (see PROTOCOL.md): the CRC-8 SAE J1850 of
 * AUTOSAR E2E profile 1 with a per-message data id, the frame check every receiver runs
 * before acting on a frame, the 4-bit rolling counter classification and the staleness test
 * of PWM_CMD.answers_seq. Hand-written; the per-message table it reads
 * (sma_rig_e2e_table.c) is generated from sma_rig.dbc by tools/codegen/firmware_c.py.
 */

#ifndef SMA_RIG_E2E_H
#define SMA_RIG_E2E_H

#ifdef __cplusplus
extern "C" {
#endif

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

/** Outcome of sma_rig_e2e_check(); only SMA_RIG_CHECK_OK frames may be acted on. */
enum sma_rig_check {
    SMA_RIG_CHECK_OK = 0,
    SMA_RIG_CHECK_BAD_LENGTH,
    SMA_RIG_CHECK_UNKNOWN_ID,
    SMA_RIG_CHECK_BAD_CRC
};

/** Counter classes; FIRST, IN_ORDER and SKIPPED are accepted, the others rejected. */
enum sma_rig_counter_class {
    SMA_RIG_COUNTER_FIRST = 0,
    SMA_RIG_COUNTER_IN_ORDER,
    SMA_RIG_COUNTER_REPEATED,
    SMA_RIG_COUNTER_SKIPPED,
    SMA_RIG_COUNTER_STALE
};

/** The protection layout of one message, as the DBC defines it. */
struct sma_rig_e2e_message {
    uint32_t frame_id;     /* standard 11-bit id */
    uint8_t length;        /* payload bytes */
    uint16_t data_id;      /* E2E_DataID attribute */
    uint8_t crc_byte;      /* index of the crc byte in the payload */
    int8_t counter_start;  /* bit of the counter's LSB within the payload, -1 without one */
    uint8_t counter_bits;  /* width of the counter (0 without one) */
};

extern const struct sma_rig_e2e_message sma_rig_e2e_messages[];
extern const size_t sma_rig_e2e_message_count;

/** Rolling-counter state of one received message stream. */
struct sma_rig_counter_tracker {
    uint8_t modulus;  /* 2^counter_bits */
    bool has_last;    /* false until the first frame (power-up, RIG_CONTROL start) */
    uint8_t last;     /* last accepted counter */
    uint32_t lost;    /* frames lost in skips */
};

/** CRC-8 SAE J1850 register update over data (no initial value or final xor applied). */
uint8_t sma_rig_crc8_update(uint8_t crc, const uint8_t *data, size_t size);

/** The E2E profile 1 crc of a payload: over data_id low byte, high byte, then every byte
 *  of the payload except the one at crc_byte. */
uint8_t sma_rig_e2e_crc(uint16_t data_id, const uint8_t *data, size_t size, size_t crc_byte);

/** The table entry of a standard frame id, NULL for an id the protocol does not define. */
const struct sma_rig_e2e_message *sma_rig_e2e_find(uint32_t frame_id);

/** Check a received frame: id known, length right, crc right. */
enum sma_rig_check sma_rig_e2e_check(uint32_t frame_id, const uint8_t *data, size_t size);

/** The counter carried by a payload of message msg_p (which must have one). */
uint8_t sma_rig_e2e_counter(const struct sma_rig_e2e_message *msg_p, const uint8_t *data);

/** Fill in the counter (when the message has one) and the crc of a packed payload. */
void sma_rig_e2e_protect(const struct sma_rig_e2e_message *msg_p, uint8_t *data,
                         uint8_t counter);

/** Reset a tracker for a counter of counter_bits bits: the next frame is FIRST. */
void sma_rig_counter_init(struct sma_rig_counter_tracker *tracker_p, uint8_t counter_bits);

/** Classify a received counter against the last accepted one; accepted ones become the
 *  reference, and skipped frames are added to lost. */
enum sma_rig_counter_class sma_rig_counter_classify(struct sma_rig_counter_tracker *tracker_p,
                                                    uint8_t counter);

/** Whether a PWM_CMD answering answers_seq (the low bits bits of a sample index) is older
 *  than the last applied one; never stale before any command was applied. */
bool sma_rig_seq_is_stale(uint32_t answers_seq, bool has_last, uint32_t last_applied,
                          unsigned bits);

#ifdef __cplusplus
}
#endif

#endif
