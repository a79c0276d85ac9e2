/* test_e2e.c - CRC-8/SAE-J1850 and the alive-counter receive check. */
#include "hilfw/e2e.h"
#include "hilfw_test.h"
#include "test_suites.h"

/* The bitwise definition, independent of the table in e2e.c. */
static uint8_t crc8_bitwise(const uint8_t *data, size_t n)
{
    uint8_t crc = 0xFFu;
    size_t i;
    int bit;
    for (i = 0; i < n; ++i) {
        crc ^= data[i];
        for (bit = 0; bit < 8; ++bit) {
            crc = (uint8_t)((crc & 0x80u) ? (((unsigned)crc << 1) ^ 0x1Du) : ((unsigned)crc << 1));
        }
    }
    return (uint8_t)(crc ^ 0xFFu);
}

HILFW_TEST(crc_check_value)
{
    const uint8_t msg[9] = {'1', '2', '3', '4', '5', '6', '7', '8', '9'};
    HILFW_CHECK(hilfw_crc8(msg, 9) == 0x4Bu);
    HILFW_CHECK(hilfw_crc8(msg, 0) == 0x00u); /* 0xFF ^ 0xFF */
}

HILFW_TEST(crc_table_matches_bitwise)
{
    uint8_t buf[3];
    unsigned b;
    for (b = 0; b < 256u; ++b) {
        buf[0] = (uint8_t)b;
        buf[1] = (uint8_t)(b * 7u);
        buf[2] = (uint8_t)(255u - b);
        HILFW_CHECK(hilfw_crc8(buf, 1) == crc8_bitwise(buf, 1));
        HILFW_CHECK(hilfw_crc8(buf, 3) == crc8_bitwise(buf, 3));
    }
}

HILFW_TEST(frame_crc_covers_id_little_endian)
{
    uint8_t data[8] = {1, 2, 3, 4, 5, 6, 7, 0};
    uint8_t with_id[9] = {0x01, 0x07, 1, 2, 3, 4, 5, 6, 7};
    HILFW_CHECK(hilfw_frame_crc(0x701u, data) == crc8_bitwise(with_id, 9));
    /* Known vector from tests/test_e2e.py's definition: same bytes, another ID, another CRC. */
    HILFW_CHECK(hilfw_frame_crc(0x702u, data) != hilfw_frame_crc(0x701u, data));
}

HILFW_TEST(seal_then_crc_ok)
{
    uint8_t data[8] = {0x10, 0x27, 1, 0, 0, 0, 0, 0};
    hilfw_seal(0x020u, data, 42u);
    HILFW_CHECK(data[6] == 42u);
    HILFW_CHECK(hilfw_crc_ok(0x020u, data, 8));
    HILFW_CHECK(!hilfw_crc_ok(0x030u, data, 8)); /* copied to another identifier */
    HILFW_CHECK(!hilfw_crc_ok(0x020u, data, 7)); /* short frame */
    data[1] ^= 0x04u;                            /* one bit flipped */
    HILFW_CHECK(!hilfw_crc_ok(0x020u, data, 8));
}

HILFW_TEST(every_single_bit_error_detected)
{
    uint8_t data[8] = {0xA5, 0x5A, 0x00, 0xFF, 0x12, 0x34, 0, 0};
    unsigned byte, bit;
    hilfw_seal(0x031u, data, 7u);
    for (byte = 0; byte < 8u; ++byte) {
        for (bit = 0; bit < 8u; ++bit) {
            data[byte] ^= (uint8_t)(1u << bit);
            HILFW_CHECK(!hilfw_crc_ok(0x031u, data, 8));
            data[byte] ^= (uint8_t)(1u << bit);
        }
    }
    HILFW_CHECK(hilfw_crc_ok(0x031u, data, 8));
}

/* Next receive time of a 1 ms stream (us). */
static uint64_t tick(uint64_t *t)
{
    *t += 1000u;
    return *t;
}

HILFW_TEST(guard_counts_and_rejects)
{
    hilfw_guard g;
    uint8_t f[8] = {0};
    unsigned k;
    uint64_t t = 1000000u; /* receive time (us), one frame per ms */
    HILFW_CHECK(hilfw_guard_init(&g, 0x030u, 15u, 3u, HILFW_RESYNC_SILENCE_US, true));

    hilfw_seal(0x030u, f, 254u);
    HILFW_CHECK(hilfw_guard_check(&g, f, 8, 0u, tick(&t)) == HILFW_RX_ACCEPTED); /* first frame */
    HILFW_CHECK(hilfw_guard_check(&g, f, 8, 0u, tick(&t)) == HILFW_RX_REPEATED); /* same counter */
    hilfw_seal(0x030u, f, 255u);
    HILFW_CHECK(hilfw_guard_check(&g, f, 8, 0u, tick(&t)) == HILFW_RX_ACCEPTED);
    hilfw_seal(0x030u, f, 0u); /* wraps */
    HILFW_CHECK(hilfw_guard_check(&g, f, 8, 0u, tick(&t)) == HILFW_RX_ACCEPTED);
    hilfw_seal(0x030u, f, 4u); /* 1, 2, 3 lost */
    HILFW_CHECK(hilfw_guard_check(&g, f, 8, 0u, tick(&t)) == HILFW_RX_ACCEPTED);
    HILFW_CHECK(g.lost == 3u && g.skips == 1u);
    f[0] = 9u; /* corrupted after sealing */
    HILFW_CHECK(hilfw_guard_check(&g, f, 8, 0u, tick(&t)) == HILFW_RX_BAD_CRC);
    HILFW_CHECK(hilfw_guard_check(&g, f, 5, 0u, tick(&t)) == HILFW_RX_WRONG_LENGTH);
    HILFW_CHECK(hilfw_guard_check(&g, f, 8, HILFW_FRAME_REMOTE, tick(&t)) == HILFW_RX_REMOTE);
    HILFW_CHECK(hilfw_guard_check(&g, f, 8, HILFW_FRAME_FD, tick(&t)) == HILFW_RX_FD);
    HILFW_CHECK(hilfw_guard_check(&g, f, 8, HILFW_FRAME_EXTENDED, tick(&t)) == HILFW_RX_EXTENDED_ID);
    HILFW_CHECK(g.counts[HILFW_RX_ACCEPTED] == 4u);
    HILFW_CHECK(hilfw_guard_rejected(&g) == 6u);
    HILFW_CHECK(g.last == 4u); /* rejected frames do not move the counter */

    /* A replayed old frame is stale; the guard keeps its sequence. */
    f[0] = 0u;
    hilfw_seal(0x030u, f, 100u);
    HILFW_CHECK(hilfw_guard_check(&g, f, 8, 0u, tick(&t)) == HILFW_RX_STALE);
    hilfw_seal(0x030u, f, 5u);
    HILFW_CHECK(hilfw_guard_check(&g, f, 8, 0u, tick(&t)) == HILFW_RX_ACCEPTED);
    /* A restarted sender (old sequence silent: 200 comes 1 ms after 5, 202 3 ms after): 3
     * consecutive in-sequence stale frames resynchronise. */
    hilfw_seal(0x030u, f, 200u);
    HILFW_CHECK(hilfw_guard_check(&g, f, 8, 0u, tick(&t)) == HILFW_RX_STALE);
    hilfw_seal(0x030u, f, 201u);
    HILFW_CHECK(hilfw_guard_check(&g, f, 8, 0u, tick(&t)) == HILFW_RX_STALE);
    hilfw_seal(0x030u, f, 202u);
    HILFW_CHECK(hilfw_guard_check(&g, f, 8, 0u, tick(&t)) == HILFW_RX_ACCEPTED);
    HILFW_CHECK(g.resyncs == 1u && g.last == 202u);

    for (k = 203u; k < 203u + 600u; ++k) { /* a long clean run across several wraps */
        f[0] = (uint8_t)k;
        hilfw_seal(0x030u, f, (uint8_t)k);
        HILFW_CHECK(hilfw_guard_check(&g, f, 8, 0u, tick(&t)) == HILFW_RX_ACCEPTED);
    }
    HILFW_CHECK(g.counts[HILFW_RX_ACCEPTED] == 4u + 2u + 600u);
    HILFW_CHECK(g.lost == 3u);
    HILFW_CHECK(!hilfw_guard_init(&g, 0x030u, 0u, 3u, 2500u, true));
    HILFW_CHECK(!hilfw_guard_init(&g, 0x030u, 255u, 3u, 2500u, true));
}

HILFW_TEST(guard_replay_burst_needs_silence)
{
    hilfw_guard g;
    uint8_t f[8] = {0};
    unsigned k, n;
    uint64_t t = 0u;
    hilfw_guard_init(&g, 0x030u, 15u, 3u, HILFW_RESYNC_SILENCE_US, true);
    for (k = 0u; k < 50u; ++k) { /* live 0..49, 1 ms apart; a burst of 10 old frames after 20 */
        hilfw_seal(0x030u, f, (uint8_t)k);
        HILFW_CHECK(hilfw_guard_check(&g, f, 8, 0u, t) == HILFW_RX_ACCEPTED);
        if (k == 20u) {
            for (n = 0u; n < 10u; ++n) { /* back to back, 20 us apart */
                hilfw_seal(0x030u, f, (uint8_t)(150u + n));
                HILFW_CHECK(hilfw_guard_check(&g, f, 8, 0u, t + 20u * (n + 1u)) ==
                            HILFW_RX_STALE);
            }
        }
        t += 1000u;
    }
    HILFW_CHECK(g.resyncs == 0u && g.counts[HILFW_RX_STALE] == 10u && g.last == 49u);
    /* The sender restarts at 7, 1 ms after 49, then silent: its frames come 1, 2, 3 ms after
     * the last accepted one, so the 3rd completes the run with 3 ms >= 2.5 ms of silence. */
    for (k = 0u; k < 3u; ++k) {
        hilfw_seal(0x030u, f, (uint8_t)(7u + k));
        HILFW_CHECK(hilfw_guard_check(&g, f, 8, 0u, t + 1000u * k) ==
                    (k < 2u ? HILFW_RX_STALE : HILFW_RX_ACCEPTED));
    }
    HILFW_CHECK(g.resyncs == 1u && g.last == 9u);
    /* A clock that steps backwards is never silence. */
    hilfw_seal(0x030u, f, 100u);
    HILFW_CHECK(hilfw_guard_check(&g, f, 8, 0u, 5u) == HILFW_RX_STALE);
    hilfw_seal(0x030u, f, 101u);
    HILFW_CHECK(hilfw_guard_check(&g, f, 8, 0u, 6u) == HILFW_RX_STALE);
    hilfw_seal(0x030u, f, 102u);
    HILFW_CHECK(hilfw_guard_check(&g, f, 8, 0u, 7u) == HILFW_RX_STALE);
    HILFW_CHECK(g.resyncs == 1u);
}

HILFW_TEST(guard_event_frames_accept_repeats)
{
    hilfw_guard g;
    uint8_t f[8] = {5, 2, 0, 0, 0, 0, 0, 0};
    hilfw_guard_init(&g, 0x011u, 15u, 3u, 0u, false);
    hilfw_seal(0x011u, f, 0u);
    HILFW_CHECK(hilfw_guard_check(&g, f, 8, 0u, 0u) == HILFW_RX_ACCEPTED);
    HILFW_CHECK(hilfw_guard_check(&g, f, 8, 0u, 0u) == HILFW_RX_ACCEPTED);
    hilfw_seal(0x011u, f, 99u);
    HILFW_CHECK(hilfw_guard_check(&g, f, 8, 0u, 0u) == HILFW_RX_ACCEPTED);
    HILFW_CHECK(g.counts[HILFW_RX_ACCEPTED] == 3u && g.lost == 0u);
}

void run_e2e_tests(void)
{
    HILFW_RUN(crc_check_value);
    HILFW_RUN(crc_table_matches_bitwise);
    HILFW_RUN(frame_crc_covers_id_little_endian);
    HILFW_RUN(seal_then_crc_ok);
    HILFW_RUN(every_single_bit_error_detected);
    HILFW_RUN(guard_counts_and_rejects);
    HILFW_RUN(guard_replay_burst_needs_silence);
    HILFW_RUN(guard_event_frames_accept_repeats);
}
