/*
 * bus.h - the controller program's bus: a raw SocketCAN socket, or python-can's udp_multicast.
 *
 * SocketCAN (`-i vcan0`, `-i can0`): CAN_RAW with kernel filters for the frames the controller
 * needs. udp_multicast (`-i udp_multicast[:GROUP[:PORT]]`, default 239.74.163.2:43113, the group
 * `hil` uses): python-can's UdpMulticastBus on the wire, so that the program joins a bus of
 * `hil bench` / `hil run` processes on a machine without CAN (inside the private network
 * namespace they use: `hil run --bus-only` and `hil attach`). Each datagram is one frame in
 * python-can's msgpack layout (an 11-field map: timestamp, arbitration_id, is_extended_id,
 * is_remote_frame, is_error_frame, channel, dlc, data, is_fd, bitrate_switch,
 * error_state_indicator); the program writes that layout byte for byte as python-can's
 * pack_message does and reads it back (any other datagram is counted as undecodable and
 * ignored, as are frames with other identifiers, e.g. this program's own, looped back). For
 * safety it refuses udp_multicast unless loopback is the only network interface (a private
 * namespace), as `hil` does.
 */
#ifndef HILFW_LINUX_BUS_H
#define HILFW_LINUX_BUS_H

#include <stddef.h>
#include <stdint.h>

#include <linux/can.h>

typedef struct {
    int fd;
    int udp;                 /* 0: SocketCAN, 1: udp_multicast */
    uint32_t group_be;       /* udp: the group and port (network byte order) */
    uint16_t port_be;
    const uint32_t *ids;     /* the standard identifiers the controller reads */
    size_t n_ids;
    uint32_t undecodable;    /* udp: datagrams not in python-can's layout (ignored) */
    uint32_t other_ids;      /* udp: frames with an identifier the controller does not read */
    uint32_t left_at_stop;   /* udp: frames the controller reads, still queued when it stopped */
} bus_t;

/** Open `name` (see above; `ids`, kept by reference, are the standard identifiers to read): 0;
 *  on failure print why on stderr and return -2 for a malformed
 *  name (a bad argument), -1 otherwise (no such interface, no permission, not a namespace). */
int bus_open(bus_t *b, const char *name, const uint32_t *ids, size_t n_ids);

/** One waiting frame into `fr` without blocking: 1, or 0 when none is queued. */
int bus_read(bus_t *b, struct can_frame *fr);

/** Send an 8-byte classic frame; 0 on success, -1 on error (errno set). */
int bus_write(bus_t *b, uint32_t id, const uint8_t data[8]);

/** At the stop: read what is still queued only to count it (undecodable, other identifiers,
 *  left unread), so that the summary's counts cover every datagram that reached the socket. */
void bus_count_rest(bus_t *b);

void bus_close(bus_t *b);

/** python-can's udp_multicast datagram of a classic data frame (standard or extended id);
 *  returns its length (at most PYCAN_UDP_MAX bytes). */
#define PYCAN_UDP_MAX 192
size_t pycan_udp_pack(uint8_t *out, uint32_t id, int extended, const uint8_t *data,
                      uint8_t dlc, double timestamp);

/** The frame in such a datagram: 1 and `fr` filled, or 0 for anything else (remote, error
 *  or FD frames, a channel, another layout). */
int pycan_udp_unpack(const uint8_t *in, size_t len, struct can_frame *fr);

#endif
