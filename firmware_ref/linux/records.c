/*
 * linux/records.c - .npy record rings (see records.h).
 *
 * Fields are stored with memcpy at their numpy offsets (jitter.npy's int32 horizon_us sits at
 * offset 66: numpy packs fields without alignment), little-endian as the dtypes say; the
 * program refuses a big-endian host rather than write wrong files.
 */
#include "records.h"

#include <errno.h>
#include <fcntl.h>
#include <stdio.h>
#include <string.h>
#include <sys/mman.h>
#include <unistd.h>

/* numpy's dtype_to_descr of the two layouts, character for character. */
static const char CONTROL_DESCR[] =
    "[('cycle', '<i8'), ('t', '<f8'), ('t_ref', '<f8'), ('wall_ns', '<i8'), ('y_meas', '<f8'), "
    "('p1', '<f8'), ('p2', '<f8'), ('y_est', '<f8'), ('v_est', '<f8'), ('a_est', '<f8'), "
    "('y_ref', '<f8'), ('v_ref', '<f8'), ('a_ref', '<f8'), ('u', '<f8'), "
    "('encoder_counter', '<i2'), ('fresh', '|u1'), ('state', '|u1'), ('valid', '|u1'), "
    "('_pad', '|V3')]";
static const char JITTER_DESCR[] =
    "[('cycle', '<i8'), ('tick', '<i8'), ('planned_ns', '<i8'), ('wake_ns', '<i8'), "
    "('compute_ns', '<i8'), ('send_ns', '<i8'), ('sample_age_ns', '<i8'), "
    "('encoder_counter', '<i2'), ('skipped', '<u2'), ('overrun', '|u1'), ('state', '|u1'), "
    "('valid', '|u1'), ('extra_periods', '|u1'), ('sample_steps', '<i2'), "
    "('horizon_us', '<i4')]";
#define CONTROL_SIZE 120u
#define CONTROL_VALID 116u
#define JITTER_SIZE 70u
#define JITTER_VALID 62u

static int little_endian(void)
{
    const uint16_t one = 1;
    uint8_t b;
    memcpy(&b, &one, 1);
    return b == 1;
}

int npy_ring_open(npy_ring *r, const char *path, const char *layout, int64_t capacity)
{
    char header[1024];
    const int control = strcmp(layout, "control") == 0;
    const char *descr = control ? CONTROL_DESCR : JITTER_DESCR;
    int n, fd;
    size_t total, hlen;
    memset(r, 0, sizeof *r);
    if (!little_endian()) {
        fprintf(stderr, "%s: the .npy records are little-endian; this host is not\n", path);
        return -1;
    }
    r->record_size = control ? CONTROL_SIZE : JITTER_SIZE;
    r->capacity = capacity;
    /* magic, version 1.0, header length (uint16), then the dict padded with spaces and a
     * newline so that the data starts at a multiple of 64 bytes */
    n = snprintf(header + 10, sizeof header - 10,
                 "{'descr': %s, 'fortran_order': False, 'shape': (%lld,), }", descr,
                 (long long)capacity);
    if (n < 0 || (size_t)n + 10 + 64 >= sizeof header) {
        fprintf(stderr, "%s: .npy header too long\n", path);
        return -1;
    }
    hlen = (size_t)n;
    while ((10 + hlen + 1) % 64 != 0) {
        header[10 + hlen++] = ' ';
    }
    header[10 + hlen++] = '\n';
    memcpy(header, "\x93NUMPY\x01\x00", 8);
    header[8] = (char)(hlen & 0xFF);
    header[9] = (char)(hlen >> 8);
    r->data_offset = 10 + hlen;
    total = r->data_offset + (size_t)capacity * r->record_size;
    fd = open(path, O_RDWR | O_CREAT | O_TRUNC, 0644);
    if (fd < 0) {
        fprintf(stderr, "%s: cannot create the record file: %s\n", path, strerror(errno));
        return -1;
    }
    if (ftruncate(fd, (off_t)total) != 0 ||
        pwrite(fd, header, r->data_offset, 0) != (ssize_t)r->data_offset) {
        fprintf(stderr, "%s: cannot write the record file: %s\n", path, strerror(errno));
        close(fd);
        return -1;
    }
    r->map = mmap(NULL, total, PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0);
    close(fd);
    if (r->map == MAP_FAILED) {
        fprintf(stderr, "%s: cannot memory-map the record file: %s\n", path, strerror(errno));
        r->map = NULL;
        return -1;
    }
    r->map_size = total;
    /* pre-touch every page now (zeros: every record invalid), not in the loop */
    memset(r->map + r->data_offset, 0, total - r->data_offset);
    return 0;
}

static uint8_t *slot(npy_ring *r, int64_t cycle)
{
    return r->map + r->data_offset + (size_t)(cycle % r->capacity) * r->record_size;
}


void npy_ring_put_control(npy_ring *r, const control_record *c)
{
    uint8_t *s;
    if (r->map == NULL) {
        return;
    }
    s = slot(r, c->cycle);
    s[CONTROL_VALID] = 0;
    memcpy(s + 0, &c->cycle, 8);
    memcpy(s + 8, &c->t, 8);
    memcpy(s + 16, &c->t_ref, 8);
    memcpy(s + 24, &c->wall_ns, 8);
    memcpy(s + 32, &c->y_meas, 8);
    memcpy(s + 40, &c->p1, 8);
    memcpy(s + 48, &c->p2, 8);
    memcpy(s + 56, &c->y_est, 8);
    memcpy(s + 64, &c->v_est, 8);
    memcpy(s + 72, &c->a_est, 8);
    memcpy(s + 80, &c->y_ref, 8);
    memcpy(s + 88, &c->v_ref, 8);
    memcpy(s + 96, &c->a_ref, 8);
    memcpy(s + 104, &c->u, 8);
    memcpy(s + 112, &c->encoder_counter, 2);
    s[114] = c->fresh;
    s[115] = c->state;
    __atomic_store_n(&s[CONTROL_VALID], (uint8_t)1, __ATOMIC_RELEASE);
}

void npy_ring_put_jitter(npy_ring *r, const jitter_record *j)
{
    uint8_t *s;
    if (r->map == NULL) {
        return;
    }
    s = slot(r, j->cycle);
    s[JITTER_VALID] = 0;
    memcpy(s + 0, &j->cycle, 8);
    memcpy(s + 8, &j->tick, 8);
    memcpy(s + 16, &j->planned_ns, 8);
    memcpy(s + 24, &j->wake_ns, 8);
    memcpy(s + 32, &j->compute_ns, 8);
    memcpy(s + 40, &j->send_ns, 8);
    memcpy(s + 48, &j->sample_age_ns, 8);
    memcpy(s + 56, &j->encoder_counter, 2);
    memcpy(s + 58, &j->skipped, 2);
    s[60] = j->overrun;
    s[61] = j->state;
    s[63] = j->extra_periods;
    memcpy(s + 64, &j->sample_steps, 2);
    memcpy(s + 66, &j->horizon_us, 4);
    __atomic_store_n(&s[JITTER_VALID], (uint8_t)1, __ATOMIC_RELEASE);
}

void npy_ring_close(npy_ring *r)
{
    if (r->map != NULL) {
        msync(r->map, r->map_size, MS_SYNC);
        munmap(r->map, r->map_size);
        r->map = NULL;
    }
}
