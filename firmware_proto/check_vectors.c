/**
 * @file check_vectors.c
 *
 * Checks every test vector of test_vectors.json (compiled in through the generated
 * test_vectors.h) with the firmware's C: the frame check of sma_rig_e2e.c, unpack and decode
 * of the cantools-generated sma_rig.c against the vector's values, pack and protect back to
 * the vector's bytes, the counter classification and the answers_seq staleness test.
 *
 * Prints one line per classification ("frame I CHECK", "counter I J CLASS", "stale I 0|1"),
 * a line per failure ("FAIL ..."), and last "N passed, M failed"; exits 1 on any failure.
 *
 *     cc -std=c99 -Wall -Wextra -O2 -o check_vectors check_vectors.c sma_rig.c \
 *        sma_rig_e2e.c sma_rig_e2e_table.c -lm && ./check_vectors
 */

#include <math.h>
#include <stdio.h>
#include <string.h>

#include "test_vectors.h"

#define COUNT(a) (sizeof(a) / sizeof((a)[0]))

static const char *const check_names[] = {"ok", "bad_length", "unknown_id", "bad_crc"};
static const char *const class_names[] = {"first", "in_order", "repeated", "skipped", "stale"};

static int passed;
static int failed;

static void verdict(int ok, const char *what, const char *name)
{
    if (ok) {
        passed++;
    } else {
        failed++;
        printf("FAIL %s: %s\n", what, name);
    }
}

static int close_to(double got, double expected)
{
    return fabs(got - expected) <= 1e-9 * fmax(1.0, fabs(expected));
}

static void check_frame(size_t i, const struct vec_frame *v)
{
    enum sma_rig_check check = sma_rig_e2e_check(v->frame_id, v->data, v->size);
    const struct vec_message *msg_p;
    const struct sma_rig_e2e_message *e2e_p;
    double values[VEC_MAX_SIGNALS];
    uint8_t packed[8];
    int ok;

    printf("frame %zu %s\n", i, check_names[check]);
    verdict(check == v->check, "frame check", v->name);
    if (v->check != SMA_RIG_CHECK_OK) {
        return;
    }
    msg_p = &vec_messages[v->message];
    ok = msg_p->unpack(v->data, v->size, values) == 0;
    for (size_t s = 0u; ok && s < msg_p->signal_count; s++) {
        if (!close_to(values[s], v->values[s])) {
            printf("  %s.%s: decoded %.17g, expected %.17g\n", msg_p->name, msg_p->signals[s],
                   values[s], v->values[s]);
            ok = 0;
        }
    }
    verdict(ok, "unpack and decode", v->name);

    ok = msg_p->pack(v->values, packed, sizeof(packed)) == (int)v->size
         && memcmp(packed, v->data, v->size) == 0;
    verdict(ok, "encode and pack", v->name);

    e2e_p = sma_rig_e2e_find(v->frame_id);
    memcpy(packed, v->data, v->size);
    packed[e2e_p->crc_byte] = 0u;
    if (e2e_p->counter_start >= 0) {
        uint8_t counter = sma_rig_e2e_counter(e2e_p, v->data);
        packed[e2e_p->counter_start / 8] &= (uint8_t)~(((1u << e2e_p->counter_bits) - 1u)
                                                      << (e2e_p->counter_start % 8));
        sma_rig_e2e_protect(e2e_p, packed, counter);
    } else {
        sma_rig_e2e_protect(e2e_p, packed, 0u);
    }
    verdict(memcmp(packed, v->data, v->size) == 0, "protect", v->name);
}

static void check_counters(size_t i, const struct vec_counters *v)
{
    struct sma_rig_counter_tracker tracker;
    int ok = 1;

    sma_rig_counter_init(&tracker, v->bits);
    for (size_t j = 0u; j < v->count; j++) {
        enum sma_rig_counter_class c = sma_rig_counter_classify(&tracker, v->counters[j]);

        printf("counter %zu %zu %s\n", i, j, class_names[c]);
        if (c != v->expected[j]) {
            printf("  counter %u: %s, expected %s\n", v->counters[j], class_names[c],
                   class_names[v->expected[j]]);
            ok = 0;
        }
    }
    if (tracker.lost != v->lost) {
        printf("  lost %u, expected %u\n", (unsigned)tracker.lost, (unsigned)v->lost);
        ok = 0;
    }
    verdict(ok, "counter sequence", v->name);
}

int main(void)
{
    unsigned crc = sma_rig_crc8_update(0xFFu, vec_crc_check_data, sizeof(vec_crc_check_data));

    verdict((crc ^ 0xFFu) == vec_crc_check_value, "crc check value", "123456789");
    for (size_t i = 0u; i < COUNT(vec_frames); i++) {
        check_frame(i, &vec_frames[i]);
    }
    for (size_t i = 0u; i < COUNT(vec_counter_sequences); i++) {
        check_counters(i, &vec_counter_sequences[i]);
    }
    for (size_t i = 0u; i < COUNT(vec_staleness); i++) {
        const struct vec_staleness *v = &vec_staleness[i];
        bool stale = sma_rig_seq_is_stale(v->answers_seq, v->has_last, v->last_applied, v->bits);

        printf("stale %zu %d\n", i, stale ? 1 : 0);
        verdict(stale == v->stale, "answers_seq staleness", "case");
    }
    printf("%d passed, %d failed\n", passed, failed);
    return failed == 0 ? 0 : 1;
}
