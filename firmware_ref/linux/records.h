/*
 * linux/records.h - the controller's per-cycle records as NumPy .npy files, memory-mapped.
 *
 * The same files `hil control` writes (hil/rt/mapped.py): a .npy array of fixed-size records,
 * preallocated and pre-touched at start, written as a ring (slot = cycle % capacity), each
 * record's `valid` byte written last, so a reader (hil run's status line, or numpy after a
 * SIGKILL) sees only complete records. The layouts are hil.node.control_node.CONTROL_RECORD
 * (control.npy, 120 bytes) and hil.rt.jitter.RECORD (jitter.npy, 70 bytes); tests/
 * test_firmware_udp.py checks that numpy reads them as exactly those dtypes.
 */
#ifndef HILFW_LINUX_RECORDS_H
#define HILFW_LINUX_RECORDS_H

#include <stddef.h>
#include <stdint.h>

typedef struct {
    uint8_t *map;          /* the whole file */
    size_t map_size;
    size_t data_offset;    /* header length */
    size_t record_size;
    int64_t capacity;
} npy_ring;

/* One control.npy record (CONTROL_RECORD), in SI units. */
typedef struct {
    int64_t cycle;
    double t, t_ref;       /* s since the loop's start; trajectory time (NaN unless RUN) */
    int64_t wall_ns;       /* CLOCK_MONOTONIC at the cycle's start */
    double y_meas, p1, p2, y_est, v_est, a_est, y_ref, v_ref, a_ref, u; /* m, Pa, m/s, V ... */
    int16_t encoder_counter;
    uint8_t fresh, state;
} control_record;

/* One jitter.npy record (hil.rt.jitter.RECORD); times in ns. */
typedef struct {
    int64_t cycle, tick, planned_ns, wake_ns, compute_ns, send_ns, sample_age_ns;
    int16_t encoder_counter;
    uint16_t skipped;
    uint8_t overrun, state, extra_periods;
    int16_t sample_steps;
    int32_t horizon_us;
} jitter_record;

/* Create (overwrite) path as a .npy of `capacity` invalid records of one of the two layouts
 * ("control" or "jitter"); 0 on success, -1 with a message on stderr naming the file. */
int npy_ring_open(npy_ring *r, const char *path, const char *layout, int64_t capacity);
void npy_ring_put_control(npy_ring *r, const control_record *rec);
void npy_ring_put_jitter(npy_ring *r, const jitter_record *rec);
/* msync and unmap (NULL map: nothing). */
void npy_ring_close(npy_ring *r);

#endif /* HILFW_LINUX_RECORDS_H */
