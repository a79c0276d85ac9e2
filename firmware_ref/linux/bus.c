/* bus.c - SocketCAN or python-can's udp_multicast for the controller program; see bus.h. */
#include "bus.h"

#include <arpa/inet.h>
#include <errno.h>
#include <net/if.h>
#include <netinet/in.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include <linux/can/raw.h>

#define UDP_PREFIX "udp_multicast"
#define UDP_DEFAULT_GROUP "239.74.163.2" /* python-can's DEFAULT_GROUP_IPv4, hil's fallback */
#define UDP_DEFAULT_PORT 43113           /* python-can's DEFAULT_PORT */

/* ---- python-can's datagram ----------------------------------------------------------------- */

static uint8_t *put_str(uint8_t *p, const char *s)
{
    const size_t n = strlen(s); /* every key is a fixstr (< 32 bytes) */
    *p++ = (uint8_t)(0xa0u | n);
    memcpy(p, s, n);
    return p + n;
}

static uint8_t *put_false(uint8_t *p, const char *key)
{
    p = put_str(p, key);
    *p++ = 0xc2;
    return p;
}

size_t pycan_udp_pack(uint8_t *out, uint32_t id, int extended, const uint8_t *data,
                      uint8_t dlc, double timestamp)
{
    uint8_t *p = out;
    uint64_t bits;
    int i;
    if (dlc > 8) {
        dlc = 8;
    }
    *p++ = 0x8b; /* map of 11, in pack_message's order */
    p = put_str(p, "timestamp");
    *p++ = 0xcb; /* float 64, big-endian */
    memcpy(&bits, &timestamp, sizeof bits);
    for (i = 7; i >= 0; --i) {
        *p++ = (uint8_t)(bits >> (8 * i));
    }
    p = put_str(p, "arbitration_id"); /* msgpack's shortest unsigned form */
    if (id < 0x80u) {
        *p++ = (uint8_t)id;
    } else if (id <= 0xffu) {
        *p++ = 0xcc;
        *p++ = (uint8_t)id;
    } else if (id <= 0xffffu) {
        *p++ = 0xcd;
        *p++ = (uint8_t)(id >> 8);
        *p++ = (uint8_t)id;
    } else {
        *p++ = 0xce;
        *p++ = (uint8_t)(id >> 24);
        *p++ = (uint8_t)(id >> 16);
        *p++ = (uint8_t)(id >> 8);
        *p++ = (uint8_t)id;
    }
    p = put_str(p, "is_extended_id");
    *p++ = extended ? 0xc3 : 0xc2;
    p = put_false(p, "is_remote_frame");
    p = put_false(p, "is_error_frame");
    p = put_str(p, "channel");
    *p++ = 0xc0; /* None */
    p = put_str(p, "dlc");
    *p++ = dlc;  /* positive fixint */
    p = put_str(p, "data");
    *p++ = 0xc4; /* bin 8 */
    *p++ = dlc;
    memcpy(p, data, dlc);
    p += dlc;
    p = put_false(p, "is_fd");
    p = put_false(p, "bitrate_switch");
    p = put_false(p, "error_state_indicator");
    return (size_t)(p - out);
}

/* Does `in` hold `key` as a fixstr at `at`? Then the offset after it, else 0. */
static size_t key_at(const uint8_t *in, size_t len, size_t at, const char *key)
{
    const size_t n = strlen(key);
    if (at + 1 + n > len || in[at] != (uint8_t)(0xa0u | n) || memcmp(in + at + 1, key, n) != 0) {
        return 0;
    }
    return at + 1 + n;
}

/* `key` then false at `at`: the offset after both, else 0. */
static size_t false_at(const uint8_t *in, size_t len, size_t at, const char *key)
{
    at = key_at(in, len, at, key);
    return (at != 0 && at < len && in[at] == 0xc2) ? at + 1 : 0;
}

int pycan_udp_unpack(const uint8_t *in, size_t len, struct can_frame *fr)
{
    size_t at;
    uint32_t id;
    int extended;
    uint8_t dlc;
    if (len < 1 || in[0] != 0x8b) {
        return 0;
    }
    at = key_at(in, len, 1, "timestamp");
    if (at == 0 || at + 9 > len || in[at] != 0xcb) {
        return 0;
    }
    at = key_at(in, len, at + 9, "arbitration_id");
    if (at == 0 || at >= len) {
        return 0;
    }
    if (in[at] < 0x80u) {
        id = in[at];
        at += 1;
    } else if (in[at] == 0xcc && at + 2 <= len) {
        id = in[at + 1];
        at += 2;
    } else if (in[at] == 0xcd && at + 3 <= len) {
        id = ((uint32_t)in[at + 1] << 8) | in[at + 2];
        at += 3;
    } else if (in[at] == 0xce && at + 5 <= len) {
        id = ((uint32_t)in[at + 1] << 24) | ((uint32_t)in[at + 2] << 16) |
             ((uint32_t)in[at + 3] << 8) | in[at + 4];
        at += 5;
    } else {
        return 0;
    }
    at = key_at(in, len, at, "is_extended_id");
    if (at == 0 || at >= len || (in[at] != 0xc2 && in[at] != 0xc3)) {
        return 0;
    }
    extended = in[at] == 0xc3;
    if (id >= (extended ? 0x20000000u : 0x800u)) {
        return 0;
    }
    at = false_at(in, len, at + 1, "is_remote_frame");
    at = at ? false_at(in, len, at, "is_error_frame") : 0;
    at = at ? key_at(in, len, at, "channel") : 0;
    if (at == 0 || at >= len || in[at] != 0xc0) {
        return 0;
    }
    at = key_at(in, len, at + 1, "dlc");
    if (at == 0 || at >= len || in[at] > 8) {
        return 0;
    }
    dlc = in[at];
    at = key_at(in, len, at + 1, "data");
    if (at == 0 || at + 2 + dlc > len || in[at] != 0xc4 || in[at + 1] != dlc) {
        return 0;
    }
    memset(fr, 0, sizeof *fr);
    memcpy(fr->data, in + at + 2, dlc);
    at += 2u + dlc;
    at = false_at(in, len, at, "is_fd");
    at = at ? false_at(in, len, at, "bitrate_switch") : 0;
    at = at ? false_at(in, len, at, "error_state_indicator") : 0;
    if (at != len) {
        return 0;
    }
    fr->can_id = extended ? (id | CAN_EFF_FLAG) : id;
    fr->can_dlc = dlc;
    return 1;
}

/* ---- opening --------------------------------------------------------------------------------- */

static int only_loopback(void)
{
    struct if_nameindex *names = if_nameindex(), *i;
    int ok = names != NULL;
    if (names == NULL) {
        return 0;
    }
    for (i = names; i->if_index != 0; ++i) {
        if (strcmp(i->if_name, "lo") != 0) {
            ok = 0;
        }
    }
    if_freenameindex(names);
    return ok;
}

static int open_udp(bus_t *b, const char *spec)
{
    char group[64] = UDP_DEFAULT_GROUP;
    long port = UDP_DEFAULT_PORT;
    struct in_addr addr;
    struct sockaddr_in local;
    struct ip_mreq mreq;
    const int one = 1;
    const unsigned char ttl = 1, loop = 1;
    int s;
    if (*spec == ':') { /* :GROUP[:PORT] */
        const char *colon = strchr(spec + 1, ':');
        size_t n = colon ? (size_t)(colon - spec - 1) : strlen(spec + 1);
        if (n == 0 || n >= sizeof group) {
            fprintf(stderr, "-i %s%s: expected udp_multicast[:GROUP[:PORT]]\n", UDP_PREFIX, spec);
            return -2;
        }
        memcpy(group, spec + 1, n);
        group[n] = '\0';
        if (colon) {
            char *end;
            port = strtol(colon + 1, &end, 10);
            if (*end != '\0' || port < 1 || port > 65535) {
                fprintf(stderr, "-i %s%s: port must be 1..65535\n", UDP_PREFIX, spec);
                return -2;
            }
        }
    } else if (*spec != '\0') {
        fprintf(stderr, "-i %s%s: expected udp_multicast[:GROUP[:PORT]]\n", UDP_PREFIX, spec);
        return -2;
    }
    if (inet_pton(AF_INET, group, &addr) != 1 || (ntohl(addr.s_addr) >> 28) != 0xE) {
        fprintf(stderr, "-i %s%s: %s is not an IPv4 multicast group (224.0.0.0/4)\n",
                UDP_PREFIX, spec, group);
        return -2;
    }
    if (!only_loopback()) {
        fprintf(stderr, "udp_multicast refused: this network namespace has interfaces besides "
                        "loopback (multicast must not leave the machine); run inside `hil run "
                        "--bus-only` with `hil attach RUN -- %s ...`\n", "hilfw-controller");
        return -1;
    }
    s = socket(AF_INET, SOCK_DGRAM, 0);
    if (s < 0) {
        fprintf(stderr, "socket(AF_INET, SOCK_DGRAM): %s\n", strerror(errno));
        return -1;
    }
    /* as python-can's GeneralPurposeUdpMulticastBus: TTL 1, loop on, address and port reused,
     * bound to the port on every address, member of the group */
    setsockopt(s, IPPROTO_IP, IP_MULTICAST_TTL, &ttl, sizeof ttl);
    setsockopt(s, IPPROTO_IP, IP_MULTICAST_LOOP, &loop, sizeof loop);
    setsockopt(s, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
    setsockopt(s, SOL_SOCKET, SO_REUSEPORT, &one, sizeof one);
    memset(&local, 0, sizeof local);
    local.sin_family = AF_INET;
    local.sin_port = htons((uint16_t)port);
    local.sin_addr.s_addr = htonl(INADDR_ANY);
    if (bind(s, (struct sockaddr *)&local, sizeof local) < 0) {
        fprintf(stderr, "bind UDP port %ld: %s\n", port, strerror(errno));
        close(s);
        return -1;
    }
    mreq.imr_multiaddr = addr;
    mreq.imr_interface.s_addr = htonl(INADDR_ANY);
    if (setsockopt(s, IPPROTO_IP, IP_ADD_MEMBERSHIP, &mreq, sizeof mreq) < 0) {
        fprintf(stderr, "joining %s: %s (is multicast routed to lo? `hil run --bus-only` sets "
                        "that up)\n", group, strerror(errno));
        close(s);
        return -1;
    }
    b->fd = s;
    b->udp = 1;
    b->group_be = addr.s_addr;
    b->port_be = htons((uint16_t)port);
    return 0;
}

static int open_socketcan(bus_t *b, const char *ifname, const uint32_t *ids, size_t n_ids)
{
    struct sockaddr_can addr;
    struct ifreq ifr;
    struct can_filter filters[16];
    int s, rcvbuf = 1 << 20;
    size_t i;
    s = socket(PF_CAN, SOCK_RAW, CAN_RAW);
    if (s < 0) {
        fprintf(stderr, "socket(PF_CAN, SOCK_RAW, CAN_RAW): %s%s\n", strerror(errno),
                errno == EAFNOSUPPORT ? " (this kernel has no CAN support: run it in the VM "
                                        "of tools/vcan_vm.py, or on -i udp_multicast)" : "");
        return -1;
    }
    memset(&ifr, 0, sizeof ifr);
    if (strlen(ifname) >= sizeof ifr.ifr_name) {
        fprintf(stderr, "interface name too long: %s\n", ifname);
        close(s);
        return -1;
    }
    strcpy(ifr.ifr_name, ifname);
    if (ioctl(s, SIOCGIFINDEX, &ifr) < 0) {
        fprintf(stderr, "interface %s: %s\n", ifname, strerror(errno));
        close(s);
        return -1;
    }
    /* Only the frames the controller needs, standard IDs only (filtering in the kernel). */
    if (n_ids > sizeof filters / sizeof filters[0]) {
        n_ids = sizeof filters / sizeof filters[0];
    }
    for (i = 0; i < n_ids; ++i) {
        filters[i].can_id = ids[i];
        filters[i].can_mask = CAN_SFF_MASK | CAN_EFF_FLAG;
    }
    setsockopt(s, SOL_CAN_RAW, CAN_RAW_FILTER, filters, (socklen_t)(n_ids * sizeof filters[0]));
    setsockopt(s, SOL_SOCKET, SO_RCVBUF, &rcvbuf, sizeof rcvbuf);
    memset(&addr, 0, sizeof addr);
    addr.can_family = AF_CAN;
    addr.can_ifindex = ifr.ifr_ifindex;
    if (bind(s, (struct sockaddr *)&addr, sizeof addr) < 0) {
        fprintf(stderr, "bind %s: %s\n", ifname, strerror(errno));
        close(s);
        return -1;
    }
    b->fd = s;
    b->udp = 0;
    return 0;
}

int bus_open(bus_t *b, const char *name, const uint32_t *ids, size_t n_ids)
{
    const size_t n = strlen(UDP_PREFIX);
    memset(b, 0, sizeof *b);
    b->fd = -1;
    b->ids = ids;
    b->n_ids = n_ids;
    if (strncmp(name, UDP_PREFIX, n) == 0) {
        return open_udp(b, name + n);
    }
    return open_socketcan(b, name, ids, n_ids);
}

/* ---- frames -------------------------------------------------------------------------------- */

static int wanted(const bus_t *b, const struct can_frame *fr)
{
    size_t i;
    if (fr->can_id & CAN_EFF_FLAG) {
        return 0; /* the kernel filter passes standard identifiers only */
    }
    for (i = 0; i < b->n_ids; ++i) {
        if ((fr->can_id & CAN_SFF_MASK) == b->ids[i]) {
            return 1;
        }
    }
    return 0;
}

int bus_read(bus_t *b, struct can_frame *fr)
{
    if (!b->udp) {
        return recv(b->fd, fr, sizeof *fr, MSG_DONTWAIT) == (ssize_t)sizeof *fr;
    }
    for (;;) {
        uint8_t buf[PYCAN_UDP_MAX + 64];
        const ssize_t n = recv(b->fd, buf, sizeof buf, MSG_DONTWAIT | MSG_TRUNC);
        if (n < 0) {
            return 0;
        }
        if ((size_t)n > sizeof buf || !pycan_udp_unpack(buf, (size_t)n, fr)) {
            b->undecodable++;
            continue;
        }
        if (!wanted(b, fr)) {
            b->other_ids++; /* this program's own frames among them (multicast loops back) */
            continue;
        }
        return 1;
    }
}

int bus_write(bus_t *b, uint32_t id, const uint8_t data[8])
{
    if (!b->udp) {
        struct can_frame fr;
        memset(&fr, 0, sizeof fr);
        fr.can_id = id;
        fr.can_dlc = 8;
        memcpy(fr.data, data, 8);
        return write(b->fd, &fr, sizeof fr) == (ssize_t)sizeof fr ? 0 : -1;
    } else {
        uint8_t buf[PYCAN_UDP_MAX];
        struct sockaddr_in to;
        struct timespec now;
        size_t n;
        clock_gettime(CLOCK_REALTIME, &now); /* python-can stamps a new Message with time.time() */
        n = pycan_udp_pack(buf, id, 0, data, 8, (double)now.tv_sec + (double)now.tv_nsec * 1e-9);
        memset(&to, 0, sizeof to);
        to.sin_family = AF_INET;
        to.sin_port = b->port_be;
        to.sin_addr.s_addr = b->group_be;
        return sendto(b->fd, buf, n, 0, (struct sockaddr *)&to, sizeof to) == (ssize_t)n ? 0 : -1;
    }
}

void bus_count_rest(bus_t *b)
{
    struct can_frame fr;
    if (!b->udp) {
        return;
    }
    while (bus_read(b, &fr)) {
        b->left_at_stop++;
    }
}

void bus_close(bus_t *b)
{
    if (b->fd >= 0) {
        close(b->fd);
        b->fd = -1;
    }
}
