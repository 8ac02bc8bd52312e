/* Generated from test_vectors.json and sma_rig.dbc by tools/codegen/firmware_c.py:
 * do not edit. Included once, by check_vectors.c. */

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "sma_rig.h"
#include "sma_rig_e2e.h"

#define VEC_MAX_SIGNALS (10)

static int vec_unpack_pwm_cmd(const uint8_t *data, size_t size, double *values)
{
    struct sma_rig_pwm_cmd_t msg;

    if (sma_rig_pwm_cmd_unpack(&msg, data, size) != 0) {
        return -1;
    }
    values[0] = sma_rig_pwm_cmd_crc_decode(msg.crc);
    values[1] = sma_rig_pwm_cmd_counter_decode(msg.counter);
    values[2] = sma_rig_pwm_cmd_enable_decode(msg.enable);
    values[3] = sma_rig_pwm_cmd_duty_decode(msg.duty);
    values[4] = sma_rig_pwm_cmd_answers_seq_decode(msg.answers_seq);
    return 0;
}

static int vec_pack_pwm_cmd(const double *values, uint8_t *data, size_t size)
{
    struct sma_rig_pwm_cmd_t msg;

    sma_rig_pwm_cmd_init(&msg);
    msg.crc = sma_rig_pwm_cmd_crc_encode(values[0]);
    msg.counter = sma_rig_pwm_cmd_counter_encode(values[1]);
    msg.enable = sma_rig_pwm_cmd_enable_encode(values[2]);
    msg.duty = sma_rig_pwm_cmd_duty_encode(values[3]);
    msg.answers_seq = sma_rig_pwm_cmd_answers_seq_encode(values[4]);
    return sma_rig_pwm_cmd_pack(data, &msg, size);
}

static int vec_unpack_encoder(const uint8_t *data, size_t size, double *values)
{
    struct sma_rig_encoder_t msg;

    if (sma_rig_encoder_unpack(&msg, data, size) != 0) {
        return -1;
    }
    values[0] = sma_rig_encoder_crc_decode(msg.crc);
    values[1] = sma_rig_encoder_counter_decode(msg.counter);
    values[2] = sma_rig_encoder_pwm_active_decode(msg.pwm_active);
    values[3] = sma_rig_encoder_fault_decode(msg.fault);
    values[4] = sma_rig_encoder_lockstep_decode(msg.lockstep);
    values[5] = sma_rig_encoder_counts_decode(msg.counts);
    values[6] = sma_rig_encoder_rig_time_us_decode(msg.rig_time_us);
    return 0;
}

static int vec_pack_encoder(const double *values, uint8_t *data, size_t size)
{
    struct sma_rig_encoder_t msg;

    sma_rig_encoder_init(&msg);
    msg.crc = sma_rig_encoder_crc_encode(values[0]);
    msg.counter = sma_rig_encoder_counter_encode(values[1]);
    msg.pwm_active = sma_rig_encoder_pwm_active_encode(values[2]);
    msg.fault = sma_rig_encoder_fault_encode(values[3]);
    msg.lockstep = sma_rig_encoder_lockstep_encode(values[4]);
    msg.counts = sma_rig_encoder_counts_encode(values[5]);
    msg.rig_time_us = sma_rig_encoder_rig_time_us_encode(values[6]);
    return sma_rig_encoder_pack(data, &msg, size);
}

static int vec_unpack_rig_control(const uint8_t *data, size_t size, double *values)
{
    struct sma_rig_rig_control_t msg;

    if (sma_rig_rig_control_unpack(&msg, data, size) != 0) {
        return -1;
    }
    values[0] = sma_rig_rig_control_crc_decode(msg.crc);
    values[1] = sma_rig_rig_control_counter_decode(msg.counter);
    values[2] = sma_rig_rig_control_command_decode(msg.command);
    values[3] = sma_rig_rig_control_mode_decode(msg.mode);
    return 0;
}

static int vec_pack_rig_control(const double *values, uint8_t *data, size_t size)
{
    struct sma_rig_rig_control_t msg;

    sma_rig_rig_control_init(&msg);
    msg.crc = sma_rig_rig_control_crc_encode(values[0]);
    msg.counter = sma_rig_rig_control_counter_encode(values[1]);
    msg.command = sma_rig_rig_control_command_encode(values[2]);
    msg.mode = sma_rig_rig_control_mode_encode(values[3]);
    return sma_rig_rig_control_pack(data, &msg, size);
}

static int vec_unpack_rig_status(const uint8_t *data, size_t size, double *values)
{
    struct sma_rig_rig_status_t msg;

    if (sma_rig_rig_status_unpack(&msg, data, size) != 0) {
        return -1;
    }
    values[0] = sma_rig_rig_status_crc_decode(msg.crc);
    values[1] = sma_rig_rig_status_counter_decode(msg.counter);
    values[2] = sma_rig_rig_status_state_decode(msg.state);
    values[3] = sma_rig_rig_status_fault_watchdog_decode(msg.fault_watchdog);
    values[4] = sma_rig_rig_status_fault_overcurrent_decode(msg.fault_overcurrent);
    values[5] = sma_rig_rig_status_fault_supply_low_decode(msg.fault_supply_low);
    values[6] = sma_rig_rig_status_control_counter_decode(msg.control_counter);
    values[7] = sma_rig_rig_status_supply_v_decode(msg.supply_v);
    values[8] = sma_rig_rig_status_sample_period_us_decode(msg.sample_period_us);
    values[9] = sma_rig_rig_status_rejected_frames_decode(msg.rejected_frames);
    return 0;
}

static int vec_pack_rig_status(const double *values, uint8_t *data, size_t size)
{
    struct sma_rig_rig_status_t msg;

    sma_rig_rig_status_init(&msg);
    msg.crc = sma_rig_rig_status_crc_encode(values[0]);
    msg.counter = sma_rig_rig_status_counter_encode(values[1]);
    msg.state = sma_rig_rig_status_state_encode(values[2]);
    msg.fault_watchdog = sma_rig_rig_status_fault_watchdog_encode(values[3]);
    msg.fault_overcurrent = sma_rig_rig_status_fault_overcurrent_encode(values[4]);
    msg.fault_supply_low = sma_rig_rig_status_fault_supply_low_encode(values[5]);
    msg.control_counter = sma_rig_rig_status_control_counter_encode(values[6]);
    msg.supply_v = sma_rig_rig_status_supply_v_encode(values[7]);
    msg.sample_period_us = sma_rig_rig_status_sample_period_us_encode(values[8]);
    msg.rejected_frames = sma_rig_rig_status_rejected_frames_encode(values[9]);
    return sma_rig_rig_status_pack(data, &msg, size);
}

static int vec_unpack_emu_truth_a(const uint8_t *data, size_t size, double *values)
{
    struct sma_rig_emu_truth_a_t msg;

    if (sma_rig_emu_truth_a_unpack(&msg, data, size) != 0) {
        return -1;
    }
    values[0] = sma_rig_emu_truth_a_crc_decode(msg.crc);
    values[1] = sma_rig_emu_truth_a_seq8_decode(msg.seq8);
    values[2] = sma_rig_emu_truth_a_theta_rad_decode(msg.theta_rad);
    values[3] = sma_rig_emu_truth_a_omega_rad_s_decode(msg.omega_rad_s);
    return 0;
}

static int vec_pack_emu_truth_a(const double *values, uint8_t *data, size_t size)
{
    struct sma_rig_emu_truth_a_t msg;

    sma_rig_emu_truth_a_init(&msg);
    msg.crc = sma_rig_emu_truth_a_crc_encode(values[0]);
    msg.seq8 = sma_rig_emu_truth_a_seq8_encode(values[1]);
    msg.theta_rad = sma_rig_emu_truth_a_theta_rad_encode(values[2]);
    msg.omega_rad_s = sma_rig_emu_truth_a_omega_rad_s_encode(values[3]);
    return sma_rig_emu_truth_a_pack(data, &msg, size);
}

static int vec_unpack_emu_truth_b(const uint8_t *data, size_t size, double *values)
{
    struct sma_rig_emu_truth_b_t msg;

    if (sma_rig_emu_truth_b_unpack(&msg, data, size) != 0) {
        return -1;
    }
    values[0] = sma_rig_emu_truth_b_crc_decode(msg.crc);
    values[1] = sma_rig_emu_truth_b_seq8_decode(msg.seq8);
    values[2] = sma_rig_emu_truth_b_sigma_m_pa_decode(msg.sigma_m_pa);
    values[3] = sma_rig_emu_truth_b_temp_c_decode(msg.temp_c);
    values[4] = sma_rig_emu_truth_b_xi_decode(msg.xi);
    return 0;
}

static int vec_pack_emu_truth_b(const double *values, uint8_t *data, size_t size)
{
    struct sma_rig_emu_truth_b_t msg;

    sma_rig_emu_truth_b_init(&msg);
    msg.crc = sma_rig_emu_truth_b_crc_encode(values[0]);
    msg.seq8 = sma_rig_emu_truth_b_seq8_encode(values[1]);
    msg.sigma_m_pa = sma_rig_emu_truth_b_sigma_m_pa_encode(values[2]);
    msg.temp_c = sma_rig_emu_truth_b_temp_c_encode(values[3]);
    msg.xi = sma_rig_emu_truth_b_xi_encode(values[4]);
    return sma_rig_emu_truth_b_pack(data, &msg, size);
}

struct vec_message {
    const char *name;
    size_t signal_count;
    const char *signals[VEC_MAX_SIGNALS];
    int (*unpack)(const uint8_t *data, size_t size, double *values);
    int (*pack)(const double *values, uint8_t *data, size_t size);
};

static const struct vec_message vec_messages[] = {
    {"PWM_CMD", 5u, {"crc", "counter", "enable", "duty", "answers_seq"}, vec_unpack_pwm_cmd, vec_pack_pwm_cmd},
    {"ENCODER", 7u, {"crc", "counter", "pwm_active", "fault", "lockstep", "counts", "rig_time_us"}, vec_unpack_encoder, vec_pack_encoder},
    {"RIG_CONTROL", 4u, {"crc", "counter", "command", "mode"}, vec_unpack_rig_control, vec_pack_rig_control},
    {"RIG_STATUS", 10u, {"crc", "counter", "state", "fault_watchdog", "fault_overcurrent", "fault_supply_low", "control_counter", "supply_V", "sample_period_us", "rejected_frames"}, vec_unpack_rig_status, vec_pack_rig_status},
    {"EMU_TRUTH_A", 4u, {"crc", "seq8", "theta_rad", "omega_rad_s"}, vec_unpack_emu_truth_a, vec_pack_emu_truth_a},
    {"EMU_TRUTH_B", 5u, {"crc", "seq8", "sigma_MPa", "temp_C", "xi"}, vec_unpack_emu_truth_b, vec_pack_emu_truth_b},
};

struct vec_frame {
    const char *name;
    uint32_t frame_id;
    size_t size;
    uint8_t data[8];
    enum sma_rig_check check;
    int message;  /* index into vec_messages for valid frames, else -1 */
    double values[VEC_MAX_SIGNALS];
};

static const struct vec_frame vec_frames[] = {
    {"PWM_CMD all zero", 0x010u, 8u, {0x44, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00}, SMA_RIG_CHECK_OK, 0, {68.0, 0.0, 0.0, 0.0, 0.0}},
    {"PWM_CMD quarter duty", 0x010u, 8u, {0x9A, 0x11, 0x00, 0x40, 0xD2, 0x04, 0x00, 0x00}, SMA_RIG_CHECK_OK, 0, {154.0, 1.0, 1.0, 0.2500038147554742, 1234.0}},
    {"PWM_CMD full duty, last seq", 0x010u, 8u, {0xEF, 0x1F, 0xFF, 0xFF, 0xFF, 0xFF, 0x00, 0x00}, SMA_RIG_CHECK_OK, 0, {239.0, 15.0, 1.0, 1.0, 65535.0}},
    {"ENCODER all zero", 0x011u, 8u, {0x21, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00}, SMA_RIG_CHECK_OK, 1, {33.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0}},
    {"ENCODER rest angle -pi/4 at 8000 counts/rev", 0x011u, 8u, {0xB1, 0x11, 0x0C, 0xFE, 0x47, 0x1F, 0x00, 0x00}, SMA_RIG_CHECK_OK, 1, {177.0, 1.0, 1.0, 0.0, 0.0, -1000.0, 1000.0}},
    {"ENCODER largest values", 0x011u, 8u, {0x51, 0xFF, 0xFF, 0xFF, 0xFB, 0xFF, 0xFF, 0xFF}, SMA_RIG_CHECK_OK, 1, {81.0, 15.0, 1.0, 1.0, 1.0, 524287.0, 536870911.0}},
    {"ENCODER most negative counts", 0x011u, 8u, {0x53, 0x68, 0x00, 0x00, 0xAC, 0x68, 0xDE, 0x3A}, SMA_RIG_CHECK_OK, 1, {83.0, 8.0, 0.0, 1.0, 1.0, -524288.0, 123456789.0}},
    {"RIG_CONTROL none", 0x020u, 8u, {0x66, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00}, SMA_RIG_CHECK_OK, 2, {102.0, 0.0, 0.0, 0.0}},
    {"RIG_CONTROL start lockstep", 0x020u, 8u, {0x5C, 0x51, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00}, SMA_RIG_CHECK_OK, 2, {92.0, 1.0, 1.0, 1.0}},
    {"RIG_CONTROL stop", 0x020u, 8u, {0xB3, 0x22, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00}, SMA_RIG_CHECK_OK, 2, {179.0, 2.0, 2.0, 0.0}},
    {"RIG_CONTROL clear_faults", 0x020u, 8u, {0xE1, 0x79, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00}, SMA_RIG_CHECK_OK, 2, {225.0, 9.0, 3.0, 1.0}},
    {"RIG_STATUS boot", 0x021u, 8u, {0x55, 0x00, 0x00, 0xB0, 0x84, 0x3E, 0x00, 0x00}, SMA_RIG_CHECK_OK, 3, {85.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 12.0, 1000.0, 0.0}},
    {"RIG_STATUS running", 0x021u, 8u, {0x74, 0x25, 0x10, 0xA3, 0x84, 0x38, 0x0D, 0x00}, SMA_RIG_CHECK_OK, 3, {116.0, 5.0, 2.0, 0.0, 0.0, 0.0, 1.0, 11.870000000000001, 5000.0, 3.0}},
    {"RIG_STATUS every fault", 0x021u, 8u, {0xE3, 0xFE, 0xF1, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF}, SMA_RIG_CHECK_OK, 3, {227.0, 14.0, 3.0, 1.0, 1.0, 1.0, 15.0, 40.95, 16383.0, 16383.0}},
    {"EMU_TRUTH_A initial state", 0x700u, 8u, {0xB3, 0x00, 0x0A, 0x04, 0xF4, 0x00, 0x00, 0x00}, SMA_RIG_CHECK_OK, 4, {179.0, 0.0, -0.7853979999999999, 0.0}},
    {"EMU_TRUTH_A largest values", 0x700u, 8u, {0xA6, 0xFF, 0xFF, 0xFF, 0x7F, 0x00, 0x00, 0x80}, SMA_RIG_CHECK_OK, 4, {166.0, 255.0, 8.388607, -83.88608}},
    {"EMU_TRUTH_B initial state", 0x701u, 8u, {0x9B, 0x00, 0x52, 0x26, 0x60, 0x6D, 0x40, 0x9C}, SMA_RIG_CHECK_OK, 5, {155.0, 0.0, 98.10000000000001, 20.0, 1.0}},
    {"EMU_TRUTH_B range ends", 0x701u, 8u, {0x29, 0xC8, 0x00, 0x00, 0xFE, 0xFF, 0x03, 0x00}, SMA_RIG_CHECK_OK, 5, {41.0, 200.0, -1310.72, 605.35, 0.0}},
    {"ENCODER crc off by one bit", 0x011u, 8u, {0xB0, 0x11, 0x0C, 0xFE, 0x47, 0x1F, 0x00, 0x00}, SMA_RIG_CHECK_BAD_CRC, -1, {0.0}},
    {"PWM_CMD one payload bit flipped", 0x010u, 8u, {0x9A, 0x11, 0x01, 0x40, 0xD2, 0x04, 0x00, 0x00}, SMA_RIG_CHECK_BAD_CRC, -1, {0.0}},
    {"RIG_STATUS last payload bit flipped", 0x021u, 8u, {0x74, 0x25, 0x10, 0xA3, 0x84, 0x38, 0x0D, 0x80}, SMA_RIG_CHECK_BAD_CRC, -1, {0.0}},
    {"ENCODER payload on the PWM_CMD id (other data id)", 0x010u, 8u, {0xB1, 0x11, 0x0C, 0xFE, 0x47, 0x1F, 0x00, 0x00}, SMA_RIG_CHECK_BAD_CRC, -1, {0.0}},
    {"PWM_CMD all-zero payload", 0x010u, 8u, {0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00}, SMA_RIG_CHECK_BAD_CRC, -1, {0.0}},
    {"ENCODER all-ones payload", 0x011u, 8u, {0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF}, SMA_RIG_CHECK_BAD_CRC, -1, {0.0}},
    {"PWM_CMD truncated to 7 bytes", 0x010u, 7u, {0x9A, 0x11, 0x00, 0x40, 0xD2, 0x04, 0x00}, SMA_RIG_CHECK_BAD_LENGTH, -1, {0.0}},
    {"ENCODER with no payload", 0x011u, 0u, {0}, SMA_RIG_CHECK_BAD_LENGTH, -1, {0.0}},
    {"RIG_STATUS with 4 bytes", 0x021u, 4u, {0x74, 0x25, 0x10, 0xA3}, SMA_RIG_CHECK_BAD_LENGTH, -1, {0.0}},
    {"valid ENCODER payload on id 0x000", 0x000u, 8u, {0xB1, 0x11, 0x0C, 0xFE, 0x47, 0x1F, 0x00, 0x00}, SMA_RIG_CHECK_UNKNOWN_ID, -1, {0.0}},
    {"valid ENCODER payload on id 0x012", 0x012u, 8u, {0xB1, 0x11, 0x0C, 0xFE, 0x47, 0x1F, 0x00, 0x00}, SMA_RIG_CHECK_UNKNOWN_ID, -1, {0.0}},
    {"valid PWM_CMD payload on id 0x7FF", 0x7FFu, 8u, {0x9A, 0x11, 0x00, 0x40, 0xD2, 0x04, 0x00, 0x00}, SMA_RIG_CHECK_UNKNOWN_ID, -1, {0.0}},
    {"short frame on an unknown id", 0x123u, 3u, {0x9A, 0x11, 0x00}, SMA_RIG_CHECK_UNKNOWN_ID, -1, {0.0}},
};

struct vec_counters {
    const char *name;
    uint8_t bits;
    size_t count;
    uint8_t counters[40];
    enum sma_rig_counter_class expected[40];
    uint32_t lost;
};

static const struct vec_counters vec_counter_sequences[] = {
    {"in order across the wrap", 4u, 5u, {14, 15, 0, 1, 2},
     {SMA_RIG_COUNTER_FIRST, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER}, 0u},
    {"repeats are rejected and keep the reference", 4u, 5u, {3, 3, 4, 4, 5},
     {SMA_RIG_COUNTER_FIRST, SMA_RIG_COUNTER_REPEATED, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_REPEATED, SMA_RIG_COUNTER_IN_ORDER}, 0u},
    {"skip across the wrap", 4u, 3u, {14, 1, 2},
     {SMA_RIG_COUNTER_FIRST, SMA_RIG_COUNTER_SKIPPED, SMA_RIG_COUNTER_IN_ORDER}, 2u},
    {"largest skip", 4u, 3u, {0, 7, 8},
     {SMA_RIG_COUNTER_FIRST, SMA_RIG_COUNTER_SKIPPED, SMA_RIG_COUNTER_IN_ORDER}, 6u},
    {"delta 8 is stale", 4u, 3u, {0, 8, 1},
     {SMA_RIG_COUNTER_FIRST, SMA_RIG_COUNTER_STALE, SMA_RIG_COUNTER_IN_ORDER}, 0u},
    {"one back is stale", 4u, 3u, {5, 4, 6},
     {SMA_RIG_COUNTER_FIRST, SMA_RIG_COUNTER_STALE, SMA_RIG_COUNTER_IN_ORDER}, 0u},
    {"stale across the wrap", 4u, 4u, {1, 15, 9, 2},
     {SMA_RIG_COUNTER_FIRST, SMA_RIG_COUNTER_STALE, SMA_RIG_COUNTER_STALE, SMA_RIG_COUNTER_IN_ORDER}, 0u},
    {"restarted sender ahead of the reference", 4u, 3u, {10, 0, 1},
     {SMA_RIG_COUNTER_FIRST, SMA_RIG_COUNTER_SKIPPED, SMA_RIG_COUNTER_IN_ORDER}, 5u},
    {"restarted sender behind the reference", 4u, 6u, {3, 0, 1, 2, 3, 4},
     {SMA_RIG_COUNTER_FIRST, SMA_RIG_COUNTER_STALE, SMA_RIG_COUNTER_STALE, SMA_RIG_COUNTER_STALE, SMA_RIG_COUNTER_REPEATED, SMA_RIG_COUNTER_IN_ORDER}, 0u},
    {"every counter in order twice round", 4u, 32u, {0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15},
     {SMA_RIG_COUNTER_FIRST, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER, SMA_RIG_COUNTER_IN_ORDER}, 0u},
};

struct vec_staleness {
    unsigned bits;
    bool has_last;
    uint32_t last_applied;
    uint32_t answers_seq;
    bool stale;
};

static const struct vec_staleness vec_staleness[] = {
    {16u, false, 0u, 5u, false},
    {16u, true, 100u, 101u, false},
    {16u, true, 100u, 100u, false},
    {16u, true, 100u, 99u, true},
    {16u, true, 100u, 150u, false},
    {16u, true, 65535u, 0u, false},
    {16u, true, 0u, 65535u, true},
    {16u, true, 0u, 32767u, false},
    {16u, true, 0u, 32768u, true},
    {16u, true, 40000u, 7233u, true},
    {16u, true, 40000u, 7231u, false},
};

static const uint8_t vec_crc_check_data[] = {0x31, 0x32, 0x33, 0x34, 0x35, 0x36, 0x37, 0x38, 0x39};
static const uint8_t vec_crc_check_value = 0x4Bu;
