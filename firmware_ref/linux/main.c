/*
 * hilfw-controller - the reference firmware as a Linux program on SocketCAN (or udp_multicast).
 *
 * The same controller node as `hil control` (hilfw/node.h mirrors hil/node/control_node.py), on
 * a CAN_RAW socket with kernel filters for the frames it needs, or on python-can's udp_multicast
 * bus (linux/bus.h), woken by clock_nanosleep at absolute 1 ms deadlines (CLOCK_MONOTONIC,
 * TIMER_ABSTIME), optionally SCHED_FIFO with locked memory. --lockstep instead paces the loop
 * by the bench's ChamberPressures frames, like `hil control --clock lockstep`, so it
 * interoperates frame for frame with `hil bench --clock lockstep`. --replay runs the control
 * step offline on a CSV of inputs (no CAN needed).
 *
 * Usage: hilfw-controller --params FILE [-i vcan0 | -i udp_multicast] [--duration S] [--lockstep]
 *        [--fifo PRIO] [--arm | --no-arm] [--replay CSV] [--quiet]  (see --help, docs/firmware.md)
 *
 * SIGINT/SIGTERM stop it cleanly: a last ValveCommand of 0 V with Enable = 0 and a STOPPED
 * heartbeat are sent before it exits. Exit status: 0 ok, 2 bad arguments or settings, 1 a
 * runtime error (socket, interface).
 */
#include <errno.h>
#include <getopt.h>
#include <net/if.h>
#include <poll.h>
#include <sched.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ioctl.h>
#include <sys/mman.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include <linux/can.h>
#include <linux/can/raw.h>

#include "hilfw/e2e.h"
#include "hilfw/frames.h"
#include "hilfw/node.h"
#include "bus.h"
#include "params.h"
#include "records.h"

static volatile sig_atomic_t stop_requested;

static void on_signal(int sig)
{
    (void)sig;
    stop_requested = 1;
}

typedef struct {
    const char *params;
    const char *interface;
    const char *replay;
    double duration_s;   /* of RUN; 0: until stopped */
    double arm_timeout_s;
    int fifo_priority;   /* 0: normal scheduling */
    int lockstep;
    int arm;             /* -1: default (auto on vcan), 0: never, 1: arm */
    int quiet;
    double phase_us;      /* realtime: ticks this long after the bench's early encoder frames; <0 off */
    double fresh_wait_us; /* realtime: wait this long after the tick for this period's frames */
    double lockstep_spin_us; /* lockstep: busy-wait this long for the bench's frame, then poll */
    int verbose;          /* a status line per second of wall time, and every state change */
    const char *signals;  /* control.npy (hil control's --signals), or NULL */
    const char *jitter;   /* jitter.npy (hil control's --jitter), or NULL */
    const char *summary;  /* the node's summary as JSON (hil control's --summary), or NULL */
} options_t;

static void usage(FILE *out)
{
    fprintf(out,
            "Usage: hilfw-controller --params FILE [options]\n"
            "The C reference firmware's controller on a raw SocketCAN socket (1 ms loop), or\n"
            "on python-can's udp_multicast bus (the fallback bus of `hil run` without CAN).\n\n"
            "  -p, --params FILE     settings file (write it with hil.firmware.write_params)\n"
            "  -i, --interface NAME  CAN interface (default vcan0), or\n"
            "                        udp_multicast[:GROUP[:PORT]] (default group 239.74.163.2,\n"
            "                        port 43113: `hil run`'s fallback bus; only\n"
            "                        inside a private network namespace: `hil run --bus-only`,\n"
            "                        then `hil attach RUN -- hilfw-controller ...`)\n"
            "  -d, --duration S      stop after S seconds in RUN (default: until SIGINT)\n"
            "      --arm-timeout S   give up if not armed after S seconds (default 10)\n"
            "      --lockstep        paced by the bench's ChamberPressures frames (simulator)\n"
            "      --lockstep-spin-us US  lockstep: busy-wait up to US for the bench's frame\n"
            "                        before blocking in poll (default 2000; 0: always poll)\n"
            "      --fifo PRIO       SCHED_FIFO priority 1..99 and mlockall (needs privileges)\n"
            "      --arm             arm once the sensor frames are plausible (default)\n"
            "      --no-arm          stay disarmed (INIT, 0 V) and only report\n"
            "      --phase-us US     realtime: put the 1 ms ticks US after the bench's encoder\n"
            "                        frames (default 50; -1: no phase lock)\n"
            "      --fresh-wait-us US  realtime: wait up to US after a tick for that period's\n"
            "                        frames before computing on older ones (default 400; 0: off)\n"
            "      --signals FILE    per-cycle controller records, the .npy of `hil control\n"
            "                        --signals` (memory-mapped: complete up to a kill)\n"
            "      --jitter FILE     per-cycle timing records, the .npy of `hil control --jitter`\n"
            "      --summary FILE    at the end: counters, state events, error, as JSON\n"
            "      --replay CSV      offline: rows t,y,p1,p2 -> u per row on stdout; no CAN\n"
            "  -q, --quiet           no summary on stderr\n"
            "  -v, --verbose         state changes and a status line every second on stderr\n"
            "  -h, --help            this help\n");
}

static int parse_args(int argc, char **argv, options_t *o)
{
    static const struct option longs[] = {
        {"params", required_argument, NULL, 'p'}, {"interface", required_argument, NULL, 'i'},
        {"duration", required_argument, NULL, 'd'}, {"arm-timeout", required_argument, NULL, 'T'},
        {"lockstep", no_argument, NULL, 'L'},      {"fifo", required_argument, NULL, 'F'},
        {"arm", no_argument, NULL, 'A'},           {"no-arm", no_argument, NULL, 'N'},
        {"replay", required_argument, NULL, 'R'},  {"quiet", no_argument, NULL, 'q'},
        {"phase-us", required_argument, NULL, 'P'}, {"fresh-wait-us", required_argument, NULL, 'W'},
        {"verbose", no_argument, NULL, 'v'},
        {"lockstep-spin-us", required_argument, NULL, 'S'},
        {"signals", required_argument, NULL, 'G'}, {"jitter", required_argument, NULL, 'J'},
        {"summary", required_argument, NULL, 'Y'},
        {"help", no_argument, NULL, 'h'},          {NULL, 0, NULL, 0}};
    int ch;
    char *end;
    memset(o, 0, sizeof *o);
    o->interface = "vcan0";
    o->arm = -1;
    o->arm_timeout_s = 10.0;
    o->phase_us = 50.0;
    o->fresh_wait_us = 400.0;
    o->lockstep_spin_us = 2000.0;
    while ((ch = getopt_long(argc, argv, "p:i:d:qvh", longs, NULL)) != -1) {
        switch (ch) {
        case 'p': o->params = optarg; break;
        case 'i': o->interface = optarg; break;
        case 'd':
            o->duration_s = strtod(optarg, &end);
            if (*end != '\0' || !(o->duration_s >= 0.0)) {
                fprintf(stderr, "--duration: expected seconds >= 0, got '%s'\n", optarg);
                return -1;
            }
            break;
        case 'T':
            o->arm_timeout_s = strtod(optarg, &end);
            if (*end != '\0' || !(o->arm_timeout_s > 0.0)) {
                fprintf(stderr, "--arm-timeout: expected seconds > 0, got '%s'\n", optarg);
                return -1;
            }
            break;
        case 'L': o->lockstep = 1; break;
        case 'F':
            o->fifo_priority = (int)strtol(optarg, &end, 10);
            if (*end != '\0' || o->fifo_priority < 1 || o->fifo_priority > 99) {
                fprintf(stderr, "--fifo: expected a priority 1..99, got '%s'\n", optarg);
                return -1;
            }
            break;
        case 'A': o->arm = 1; break;
        case 'N': o->arm = 0; break;
        case 'R': o->replay = optarg; break;
        case 'P':
            o->phase_us = strtod(optarg, &end);
            if (*end != '\0' || !(o->phase_us >= -1.0) || o->phase_us >= 1e6) {
                fprintf(stderr, "--phase-us: expected microseconds >= 0 (or -1), got '%s'\n",
                        optarg);
                return -1;
            }
            break;
        case 'W':
            o->fresh_wait_us = strtod(optarg, &end);
            if (*end != '\0' || !(o->fresh_wait_us >= 0.0) || o->fresh_wait_us >= 1e6) {
                fprintf(stderr, "--fresh-wait-us: expected microseconds >= 0, got '%s'\n",
                        optarg);
                return -1;
            }
            break;
        case 'S':
            o->lockstep_spin_us = strtod(optarg, &end);
            if (*end != '\0' || !(o->lockstep_spin_us >= 0.0) || o->lockstep_spin_us > 1e6) {
                fprintf(stderr, "--lockstep-spin-us: expected microseconds 0..1e6, got '%s'\n",
                        optarg);
                return -1;
            }
            break;
        case 'G': o->signals = optarg; break;
        case 'J': o->jitter = optarg; break;
        case 'Y': o->summary = optarg; break;
        case 'q': o->quiet = 1; break;
        case 'v': o->verbose = 1; break;
        case 'h': usage(stdout); exit(0);
        default: usage(stderr); return -1;
        }
    }
    if (optind < argc) {
        fprintf(stderr, "unexpected argument '%s'\n", argv[optind]);
        return -1;
    }
    if (o->params == NULL) {
        fprintf(stderr, "--params FILE is required (see --help)\n");
        return -1;
    }
    return 0;
}

/* ---- offline replay ------------------------------------------------------------------------ */

static int replay(const options_t *o, hilfw_params *p)
{
    FILE *f = fopen(o->replay, "r");
    char line[512];
    int row = 0;
    if (f == NULL) {
        fprintf(stderr, "%s: cannot open: %s\n", o->replay, strerror(errno));
        return 2;
    }
    while (fgets(line, sizeof line, f) != NULL) {
        double t, y, p1, p2;
        hilfw_real u;
        row++;
        if (line[0] == '#' || line[0] == '\n' || line[0] == 't') {
            continue;
        }
        if (sscanf(line, "%lf,%lf,%lf,%lf", &t, &y, &p1, &p2) != 4) {
            fprintf(stderr, "%s:%d: expected t,y,p1,p2\n", o->replay, row);
            fclose(f);
            return 2;
        }
        u = hilfw_ctl_step(&p->controller, (hilfw_real)t, (hilfw_real)y, (hilfw_real)p1,
                           (hilfw_real)p2);
        printf("%.17g,%.17g,%.17g,%d\n", (double)u, (double)p->controller.v_est,
               (double)p->controller.a_est, p->controller.fault ? 1 : 0);
    }
    fclose(f);
    return 0;
}

/* ---- the loop ------------------------------------------------------------------------------ */

static int64_t mono_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}

/* One supervisor transition, as hil.rt.states.Event. */
typedef struct {
    int64_t t_ns, cycle;
    uint8_t old, new_state, fault;
    uint16_t detail;
} event_t;
#define MAX_EVENTS 4096

typedef struct {
    bus_t bus;
    int64_t spin_ns;         /* lockstep: busy-wait this long for the bench's frame, then poll */
    hilfw_node node;
    hilfw_guard enc, prs, hb, em, acc;
    uint8_t cmd_counter, hb_counter, em_counter;
    int last_hb_state;
    int64_t last_hb_ns;
    uint32_t late_cycles, send_errors, unknown;
    int prs_trigger;         /* lockstep: a pressure frame arrived (1), repeated (2) */
    int last_prs_raw;        /* lockstep: raw counter of the last trigger, -1 none */
    uint32_t stalls, consecutive_stalls; /* lockstep: 2 s waits without a trigger */
    int64_t start_timeout_ns; /* lockstep: wall time to wait for the bench's first frame */
    uint32_t skipped_ticks;   /* realtime: ticks skipped after overruns */
    uint8_t flags;            /* heartbeat flags */
    /* what --signals/--jitter/--summary write */
    npy_ring signals, jitter;
    int64_t enc_rx_ns;        /* CLOCK_MONOTONIC receive time of the newest encoder frame */
    uint32_t commands_sent;
    double last_u;
    uint8_t last_enable;
    event_t events[MAX_EVENTS];
    uint32_t n_events, events_unrecorded, events_seen;
} ctl_t;

static void send_frame(ctl_t *c, uint32_t id, const uint8_t data[8])
{
    if (bus_write(&c->bus, id, data) != 0) {
        c->send_errors++;
    }
}

/* The supervisor's transitions since the last look, into the event list (the supervisor keeps
 * only the count and the latest; a call per frame handled and per cycle sees each one, as no
 * single call makes two). */
static void note_events(ctl_t *c)
{
    const hilfw_supervisor *s = &c->node.sup;
    if (s->n_events == c->events_seen) {
        return;
    }
    if (s->n_events - c->events_seen > 1) {
        c->events_unrecorded += s->n_events - c->events_seen - 1;
    }
    c->events_seen = s->n_events;
    if (c->n_events < MAX_EVENTS) {
        event_t *e = &c->events[c->n_events++];
        e->t_ns = s->last_event_ns;
        e->cycle = s->last_event_cycle;
        e->old = (uint8_t)s->last_old;
        e->new_state = (uint8_t)s->last_new;
        e->fault = s->last_new == HILFW_STATE_FAULT ? (uint8_t)s->fault : 0u;
        e->detail = s->last_new == HILFW_STATE_FAULT ? s->detail : 0u;
    } else {
        c->events_unrecorded++;
    }
}

static void send_command(ctl_t *c, hilfw_real u, uint8_t enable, uint8_t echo)
{
    hilfw_valve_command m;
    uint8_t d[8];
    c->commands_sent++;
    c->last_u = (double)u;
    c->last_enable = enable;
    m.voltage = u;
    m.enable = enable;
    m.encoder_counter_echo = echo;
    hilfw_pack_valve_command(&m, c->cmd_counter++, d);
    send_frame(c, HILFW_ID_VALVE_COMMAND, d);
}

static void heartbeat(ctl_t *c, int64_t now_ns, int force, uint8_t flags)
{
    const hilfw_supervisor *s = &c->node.sup;
    hilfw_heartbeat hb;
    uint8_t d[8];
    const int state = (int)s->state;
    if (!force && state == c->last_hb_state && now_ns - c->last_hb_ns < 100000000) {
        return;
    }
    if (state == HILFW_STATE_FAULT && c->last_hb_state != HILFW_STATE_FAULT) {
        hilfw_emergency em;
        em.fault_code = (uint8_t)s->fault;
        em.state = (uint8_t)state;
        em.detail = s->detail;
        hilfw_pack_emergency(HILFW_ID_CONTROLLER_EMERGENCY, &em, c->em_counter++, d);
        send_frame(c, HILFW_ID_CONTROLLER_EMERGENCY, d);
    }
    c->last_hb_state = state;
    c->last_hb_ns = now_ns;
    hb.state = (uint8_t)state;
    hb.fault_code = state == HILFW_STATE_FAULT ? (uint8_t)s->fault : 0u;
    hb.flags = (uint8_t)(flags | (s->active ? HILFW_CTRL_FLAG_ARMED : 0u));
    hb.late_cycles = (uint16_t)(c->skipped_ticks > 0xFFFFu ? 0xFFFFu : c->skipped_ticks);
    hilfw_pack_heartbeat(HILFW_ID_CONTROLLER_HEARTBEAT, &hb, c->hb_counter++, d);
    send_frame(c, HILFW_ID_CONTROLLER_HEARTBEAT, d);
}

/* Handle one received frame (now_ns: the time base of the node; rx_us: when it was read, on
 * CLOCK_MONOTONIC, for the guards' resync silence). */
static void handle(ctl_t *c, const struct can_frame *fr, int64_t now_ns, int64_t cycle,
                   uint64_t rx_us)
{
    const uint32_t id = fr->can_id & CAN_SFF_MASK;
    const uint32_t flags = ((fr->can_id & CAN_RTR_FLAG) ? HILFW_FRAME_REMOTE : 0u) |
                           ((fr->can_id & CAN_EFF_FLAG) ? HILFW_FRAME_EXTENDED : 0u);
    if (fr->can_id & CAN_ERR_FLAG) {
        return;
    }
    if (id == HILFW_ID_ENCODER_POSITION) {
        if (hilfw_guard_check(&c->enc, fr->data, fr->can_dlc, flags, rx_us) == HILFW_RX_ACCEPTED) {
            hilfw_encoder_position m;
            hilfw_unpack_encoder_position(fr->data, &m);
            hilfw_node_encoder_timed(&c->node, (double)m.position, fr->data[6],
                                     (m.status & HILFW_STATUS_NO_COMMAND) ? -1
                                                                          : (int)m.applied_echo,
                                     (int64_t)rx_us * 1000);
            c->enc_rx_ns = (int64_t)rx_us * 1000;
        }
    } else if (id == HILFW_ID_CHAMBER_PRESSURES) {
        const hilfw_rx_reason r = hilfw_guard_check(&c->prs, fr->data, fr->can_dlc, flags, rx_us);
        if (r == HILFW_RX_ACCEPTED) {
            hilfw_chamber_pressures m;
            hilfw_unpack_chamber_pressures(fr->data, &m);
            hilfw_node_pressures_timed(&c->node, (double)m.p1, (double)m.p2, fr->data[6],
                                       (int64_t)rx_us * 1000);
            c->prs_trigger = 1;
        } else if (r == HILFW_RX_REPEATED) {
            c->prs_trigger = 2;
        } else if (c->prs_trigger == 0) {
            c->prs_trigger = 3; /* a rejected trigger still advances one tick (as Python) */
        }
    } else if (id == HILFW_ID_BENCH_HEARTBEAT) {
        if (hilfw_guard_check(&c->hb, fr->data, fr->can_dlc, flags, rx_us) == HILFW_RX_ACCEPTED) {
            hilfw_heartbeat m;
            hilfw_unpack_heartbeat(fr->data, &m);
            hilfw_node_bench_heartbeat(&c->node, now_ns, cycle, m.state, m.fault_code);
        }
    } else if (id == HILFW_ID_BENCH_EMERGENCY) {
        if (hilfw_guard_check(&c->em, fr->data, fr->can_dlc, flags, rx_us) == HILFW_RX_ACCEPTED) {
            hilfw_emergency m;
            hilfw_unpack_emergency(fr->data, &m);
            hilfw_node_bench_emergency(&c->node, now_ns, cycle, m.fault_code);
        }
    } else if (id == HILFW_ID_ACCELEROMETER) {
        (void)hilfw_guard_check(&c->acc, fr->data, fr->can_dlc, flags, rx_us); /* counted, unused */
    } else {
        c->unknown++;
    }
    note_events(c);
}

static void drain(ctl_t *c, int64_t now_ns, int64_t cycle)
{
    struct can_frame fr;
    while (bus_read(&c->bus, &fr)) {
        handle(c, &fr, now_ns, cycle, (uint64_t)(mono_ns() / 1000));
    }
}

/* Lockstep: one frame read while waiting; the ticks to advance if it ended the wait (see
 * wait_lockstep), else -2. */
static int lockstep_frame(ctl_t *c, const struct can_frame *fr, int64_t next_ns, int64_t cycle)
{
    int advance = 1;
    handle(c, fr, next_ns, cycle, (uint64_t)(mono_ns() / 1000));
    if (c->prs_trigger == 0) {
        return -2;
    }
    c->consecutive_stalls = 0;
    if (c->prs_trigger == 2) {
        return 0;
    }
    if (c->prs_trigger == 1) {
        const int raw = fr->data[HILFW_COUNTER_BYTE];
        if (c->last_prs_raw >= 0) {
            advance = (raw - c->last_prs_raw) & 0xFF;
            if (advance > 15) {
                advance = 1;
            }
        }
        c->last_prs_raw = raw;
    }
    return advance;
}

/* A short pause between two looks at the socket while busy-waiting (about a microsecond): the
 * x86 PAUSE instruction leaves the core's execution units to the other hardware thread (on a
 * virtual machine often the other node's CPU). */
static void spin_pause(void)
{
    int i;
    for (i = 0; i < 16; ++i) {
#if defined(__x86_64__) || defined(__i386__)
        __asm__ __volatile__("pause");
#elif defined(__aarch64__)
        __asm__ __volatile__("yield");
#endif
    }
}

/* Lockstep: wait for the next pressure trigger frame; returns the ticks to advance (0: a
 * repeated trigger, answer without advancing), 1 after 2 s without one (a stall), -1 after
 * MAX_STALLS stalls in a row (the bench is gone: give up). Once the bench has started, the
 * first spin_ns of each wait read the socket without blocking in a loop (no wake-up latency:
 * on a virtual machine waking a sleeping CPU costs tens to hundreds of microseconds), then
 * poll(2). */
#define MAX_STALLS 5
static int wait_lockstep(ctl_t *c, int64_t next_ns, int64_t cycle)
{
    /* Before the bench's first frame: a heartbeat every 100 ms of wall time (the lockstep bench
     * starts when it sees one) for up to start_timeout_ns; afterwards 2 s stalls. */
    const int starting = c->last_prs_raw < 0;
    const int64_t begin = mono_ns();
    const int64_t deadline = begin + (starting ? c->start_timeout_ns : 2000000000);
    const int64_t spin_until = starting ? 0 : begin + c->spin_ns;
    int64_t next_hb = 0;
    struct pollfd pfd;
    pfd.fd = c->bus.fd;
    pfd.events = POLLIN;
    c->prs_trigger = 0;
    while (!stop_requested) {
        struct can_frame fr;
        const int64_t now = mono_ns();
        int64_t left = deadline - now;
        int advance;
        if (now < spin_until) {
            if (!bus_read(&c->bus, &fr)) {
                spin_pause();
                continue;
            }
            advance = lockstep_frame(c, &fr, next_ns, cycle);
            if (advance != -2) {
                return advance;
            }
            continue;
        }
        if (starting && left > 0) {
            if (now >= next_hb) {
                heartbeat(c, next_ns - 1000000, 1, c->flags);
                next_hb = now + 100000000;
            }
            left = next_hb - now < left ? next_hb - now : left;
            if (left <= 0) {
                left = 1;
            }
        }
        if (deadline - now <= 0) {
            if (starting) {
                return -1;
            }
            c->stalls++;
            return ++c->consecutive_stalls >= MAX_STALLS ? -1 : 1;
        }
        if (poll(&pfd, 1, (int)(left / 1000000) + 1) <= 0) {
            continue;
        }
        while (bus_read(&c->bus, &fr)) {
            advance = lockstep_frame(c, &fr, next_ns, cycle);
            if (advance != -2) {
                return advance;
            }
        }
    }
    return 1;
}

static int64_t ts_ns(const struct timespec *ts)
{
    return (int64_t)ts->tv_sec * 1000000000 + ts->tv_nsec;
}

static struct timespec ns_ts(int64_t ns)
{
    struct timespec ts;
    ts.tv_sec = (time_t)(ns / 1000000000);
    ts.tv_nsec = (long)(ns % 1000000000);
    return ts;
}

/* Realtime: after the tick, wait (bounded, until until_ns) for this period's encoder and
 * pressure frames (ControlNode._wait_fresh). */
static void wait_fresh(ctl_t *c, int64_t until_ns, int64_t cycle)
{
    struct pollfd pfd;
    pfd.fd = c->bus.fd;
    pfd.events = POLLIN;
    while (!(c->node.enc_new && c->node.prs_new)) {
        const int64_t left = until_ns - mono_ns();
        struct timespec tmo;
        if (left <= 0) {
            return;
        }
        tmo = ns_ts(left);
        if (ppoll(&pfd, 1, &tmo, NULL) <= 0) {
            return;
        }
        drain(c, until_ns, cycle);
    }
}

static int cmp_i64(const void *a, const void *b)
{
    const int64_t x = *(const int64_t *)a, y = *(const int64_t *)b;
    return x < y ? -1 : (x > y ? 1 : 0);
}

/* Realtime: the tick-0 time phase_ns after the bench's early encoder-frame arrivals
 * (ControlNode._phase_lock): the arrival times of 40 frames modulo the period, their 10th
 * percentile, plus phase_ns; the latest grid point not in the future. -1 if no frames came. */
static int64_t phase_lock(ctl_t *c, int64_t period_ns, int64_t phase_ns, int64_t timeout_ns)
{
    int64_t arrivals[40];
    int n = 0, i;
    const int64_t deadline = mono_ns() + timeout_ns;
    int64_t ref, t0, now;
    struct pollfd pfd;
    pfd.fd = c->bus.fd;
    pfd.events = POLLIN;
    drain(c, mono_ns(), 0); /* queued frames say nothing about the phase */
    c->node.enc_new = false;
    while (!stop_requested && n < 40 && mono_ns() < deadline) {
        struct can_frame fr;
        if (poll(&pfd, 1, 50) <= 0) {
            continue;
        }
        now = mono_ns();
        while (bus_read(&c->bus, &fr)) {
            handle(c, &fr, now, 0, (uint64_t)(now / 1000));
        }
        if (c->node.enc_new) {
            arrivals[n++] = now; /* the socket was empty: this frame just arrived */
        }
        c->node.enc_new = false;
    }
    if (n == 0) {
        return -1;
    }
    ref = arrivals[0];
    for (i = 0; i < n; ++i) {
        int64_t off = (arrivals[i] - ref + period_ns / 2) % period_ns;
        if (off < 0) {
            off += period_ns;
        }
        arrivals[i] = off - period_ns / 2;
    }
    qsort(arrivals, (size_t)n, sizeof arrivals[0], cmp_i64);
    t0 = ref + arrivals[n / 10] + phase_ns;
    now = mono_ns();
    return now >= t0 ? t0 + ((now - t0) / period_ns) * period_ns
                     : t0 - ((t0 - now + period_ns - 1) / period_ns) * period_ns;
}

/* One cycle's records (ControlNode._loop's rec and jitter.record; lockstep times are the
 * simulated clock's, as in Python). */
static void record_cycle(ctl_t *c, int64_t cycle, int64_t tick, int64_t planned_ns,
                         int64_t woke_ns, int64_t rx_done_ns, int64_t compute_ns, int64_t send_ns,
                         uint8_t fresh, int64_t skipped, int late, int64_t t0_ns, int lockstep)
{
    const hilfw_node *n = &c->node;
    const hilfw_controller *k = &n->ctl;
    const int16_t counter = c->enc.synced ? (int16_t)c->enc.last : (int16_t)-1;
    if (c->signals.map != NULL) {
        control_record r;
        r.cycle = cycle;
        r.t = (double)(planned_ns - t0_ns) * 1e-9;
        r.t_ref = n->t_ref;
        r.wall_ns = rx_done_ns; /* CLOCK_MONOTONIC: the analysis matches it to the bench's */
        r.y_meas = n->y;
        r.p1 = n->p1;
        r.p2 = n->p2;
        r.y_est = (double)k->y_est;
        r.v_est = (double)k->v_est;
        r.a_est = (double)k->a_est;
        r.y_ref = (double)k->y_ref;
        r.v_ref = (double)k->v_ref;
        r.a_ref = (double)k->a_ref;
        r.u = (double)n->u;
        r.encoder_counter = counter;
        r.fresh = fresh;
        r.state = (uint8_t)n->sup.state;
        npy_ring_put_control(&c->signals, &r);
    }
    if (c->jitter.map != NULL) {
        jitter_record j;
        const int64_t steps = n->enc_step >= 0 ? n->now_step - n->enc_step : -1;
        j.cycle = cycle;
        j.tick = tick;
        j.planned_ns = planned_ns;
        j.wake_ns = woke_ns;
        j.compute_ns = compute_ns;
        j.send_ns = send_ns;
        j.sample_age_ns = lockstep ? 0 : (c->enc_rx_ns >= 0 ? rx_done_ns - c->enc_rx_ns : -1);
        j.encoder_counter = counter;
        j.skipped = (uint16_t)(skipped < 65535 ? skipped : 65535);
        j.overrun = late ? 1u : 0u;
        j.state = (uint8_t)n->sup.state;
        j.extra_periods = (uint8_t)(k->has_pred && k->pred.extra_periods >= 0 &&
                                            k->pred.extra_periods < 256
                                        ? k->pred.extra_periods : (k->has_pred ? 255 : 0));
        j.sample_steps = (int16_t)(steps >= -32768 && steps <= 32767 ? steps : -1);
        /* the law ran this cycle (t_ref not NaN), as ControlNode's `active` */
        j.horizon_us = k->has_pred && n->t_ref == n->t_ref ? (int32_t)((double)k->horizon * 1e6)
                                                           : -1;
        npy_ring_put_jitter(&c->jitter, &j);
    }
}

/* ---- the summary (--summary) ---------------------------------------------------------------- */

static const char *const STATE_NAMES[] = {"INIT", "RUN", "FAULT", "STOPPED"};
/* hil.rt.states.FaultCode names, by code */
static const char *const FAULT_NAMES[] = {
    "NONE", "ENCODER_TIMEOUT", "POSITION_IMPLAUSIBLE", "PRESSURE_IMPLAUSIBLE", "DEADLINE_MISSES",
    "BENCH_FAULT", "NONFINITE_OUTPUT", "PRESSURE_TIMEOUT", "VALVE_COMMAND_TIMEOUT", "SOFT_LIMIT",
    "OPERATOR_STOP", "HEARTBEAT_LOST", "TRACKING_ERROR"};
/* hil.can.guard.REASONS */
static const char *const REASON_NAMES[HILFW_RX_N_REASONS] = {
    "accepted", "wrong_length", "bad_crc", "repeated", "stale", "late", "remote", "fd",
    "extended_id"};

static const char *state_name(unsigned s)
{
    return s < 4 ? STATE_NAMES[s] : "?";
}

static const char *fault_name(unsigned f)
{
    return f < sizeof FAULT_NAMES / sizeof FAULT_NAMES[0] ? FAULT_NAMES[f] : "?";
}

/* A JSON number, or null for NaN/inf (JSON has neither). */
static void json_number(FILE *f, double x)
{
    if (x == x && x - x == 0.0) {
        fprintf(f, "%.17g", x);
    } else {
        fputs("null", f);
    }
}

/* A JSON string of plain text (quotes and backslashes escaped, control characters dropped). */
static void json_string(FILE *f, const char *text)
{
    fputc('"', f);
    for (; *text; ++text) {
        if (*text == '"' || *text == '\\') {
            fputc('\\', f);
        }
        if ((unsigned char)*text >= 0x20) {
            fputc(*text, f);
        }
    }
    fputc('"', f);
}

static void json_guard(FILE *f, const char *name, const hilfw_guard *g, int last)
{
    int i;
    fprintf(f, "    \"%s\": {", name);
    for (i = 0; i < HILFW_RX_N_REASONS; ++i) {
        fprintf(f, "\"%s\": %u, ", REASON_NAMES[i], g->counts[i]);
    }
    fprintf(f, "\"lost\": %u}%s\n", g->lost, last ? "" : ",");
}

/* The node's summary in the shape of `hil control --summary` (ControlNode.summary) where the
 * program has the same quantity; "timing" is left to the reader of jitter.npy (hil run adds it:
 * hil.firmware.program). Event times: time_s from the loop's start (t0_ns), clock_s on the
 * loop's clock. */
static int write_summary(const options_t *o, const ctl_t *c, int64_t cycles, int64_t t0_ns,
                         const char *error)
{
    FILE *f = fopen(o->summary, "w");
    uint32_t i;
    int r;
    if (f == NULL) {
        fprintf(stderr, "%s: cannot write the summary: %s\n", o->summary, strerror(errno));
        return -1;
    }
    fprintf(f, "{\n  \"program\": \"hilfw-controller\",\n  \"interface\": ");
    json_string(f, o->interface);
    fprintf(f, ",\n  \"cycles\": %lld,\n  \"clock\": \"%s\",\n  \"state\": \"%s\",\n",
            (long long)cycles, o->lockstep ? "lockstep" : "realtime",
            state_name((unsigned)c->node.sup.state));
    fprintf(f, "  \"supervisor\": {\"state\": \"%s\", \"fault\": \"%s\", "
               "\"events_unrecorded\": %u, \"events\": [",
            state_name((unsigned)c->node.sup.state), fault_name((unsigned)c->node.sup.fault),
            c->events_unrecorded);
    for (i = 0; i < c->n_events; ++i) {
        const event_t *e = &c->events[i];
        const char *reason = e->new_state == HILFW_STATE_FAULT ? fault_name(e->fault)
                             : e->new_state == HILFW_STATE_STOPPED ? "stopped"
                             : e->old == HILFW_STATE_INIT ? "armed after plausible sensor frames"
                             : c->node.sup.config.auto_recovery ? "automatic re-arm"
                                                                : "re-armed by the operator";
        fprintf(f, "%s\n    {\"time_s\": ", i ? "," : "");
        json_number(f, (double)(e->t_ns - t0_ns) * 1e-9);
        fprintf(f, ", \"clock_s\": ");
        json_number(f, (double)e->t_ns * 1e-9);
        fprintf(f, ", \"cycle\": %lld, \"from\": \"%s\", \"to\": \"%s\", \"fault\": \"%s\", "
                   "\"detail\": %u, \"reason\": \"%s\"}",
                (long long)e->cycle, state_name(e->old), state_name(e->new_state),
                fault_name(e->fault), (unsigned)e->detail, reason);
    }
    fprintf(f, "]},\n  \"frames\": {\n");
    json_guard(f, "EncoderPosition", &c->enc, 0);
    json_guard(f, "ChamberPressures", &c->prs, 0);
    json_guard(f, "BenchHeartbeat", &c->hb, 0);
    json_guard(f, "BenchEmergency", &c->em, 0);
    json_guard(f, "Accelerometer", &c->acc, 1);
    fprintf(f, "  },\n  \"rejects_by_reason\": {");
    for (i = 1; i < HILFW_RX_N_REASONS; ++i) {
        fprintf(f, "\"%s\": %u, ", REASON_NAMES[i],
                c->enc.counts[i] + c->prs.counts[i] + c->hb.counts[i] + c->em.counts[i] +
                    c->acc.counts[i]);
    }
    fprintf(f, "\"unknown_id\": %u},\n", c->unknown);
    fprintf(f, "  \"bus_io\": {\"reader\": \"%s\", \"undecodable\": %u, \"other_ids\": %u, "
               "\"left_at_stop\": %u, \"send_errors\": %u},\n",
            c->bus.udp ? "udp_multicast (hilfw-controller)" : "socketcan raw (hilfw-controller)",
            c->bus.undecodable, c->bus.other_ids, c->bus.left_at_stop, c->send_errors);
    fprintf(f, "  \"commands_sent\": %u,\n  \"last_command_v\": ", c->commands_sent);
    json_number(f, c->last_u);
    fprintf(f, ",\n  \"last_enable\": %u,\n  \"bench_heartbeats\": %u,\n"
               "  \"lockstep_stalls\": %u,\n  \"skipped_ticks\": %u,\n  \"late_cycles\": %u,\n"
               "  \"controller_faults\": %u,\n  \"error\": ",
            (unsigned)c->last_enable, c->hb.counts[0], c->stalls, c->skipped_ticks,
            c->late_cycles, c->node.ctl.fault_count);
    if (error != NULL) {
        json_string(f, error);
    } else {
        fputs("null", f);
    }
    fputs("\n}\n", f);
    r = ferror(f);
    if (fclose(f) != 0 || r) {
        fprintf(stderr, "%s: cannot write the summary: %s\n", o->summary, strerror(errno));
        return -1;
    }
    return 0;
}

static int run_can(const options_t *o, hilfw_params *p)
{
    static ctl_t c; /* one instance; static keeps it off the stack and zeroed */
    const int64_t period_ns = (int64_t)(p->period * 1e9 + 0.5);
    const int64_t duration_ns = (int64_t)(o->duration_s * 1e9);
    const int64_t arm_timeout_ns = (int64_t)(o->arm_timeout_s * 1e9);
    const uint8_t flags = (uint8_t)(HILFW_CTRL_FLAG_FIRMWARE | (o->lockstep ? HILFW_CTRL_FLAG_LOCKSTEP : 0));
    struct timespec next;
    int64_t t0, wake = 0, cycle = 0, tick = 0, first_arm_ns = -1;
    const int64_t start_wall_ns = mono_ns();
    int64_t last_status_ns = 0;
    int last_state = -1;
    const int64_t fresh_wait_ns = (int64_t)(o->fresh_wait_us * 1e3);
    int status = 0;
    uint8_t enc_echo = 0;
    char error[256] = "";
    /* the record rings' capacity, as ControlNode._capacity: the run, the arming and 10 s (600 s
     * without a duration) */
    const int64_t capacity = (int64_t)((o->duration_s > 0.0
                                            ? o->duration_s + o->arm_timeout_s + 10.0
                                            : 600.0) / p->period) + 16;
    c.enc_rx_ns = -1;
    if ((o->signals != NULL && npy_ring_open(&c.signals, o->signals, "control", capacity) != 0) ||
        (o->jitter != NULL && npy_ring_open(&c.jitter, o->jitter, "jitter", capacity) != 0)) {
        npy_ring_close(&c.signals);
        return 1;
    }
    {
        /* the frames the controller reads (the kernel filter on SocketCAN) */
        static const uint32_t ids[] = {HILFW_ID_ENCODER_POSITION, HILFW_ID_CHAMBER_PRESSURES,
                                       HILFW_ID_BENCH_HEARTBEAT, HILFW_ID_BENCH_EMERGENCY,
                                       HILFW_ID_ACCELEROMETER};
        const int opened = bus_open(&c.bus, o->interface, ids, sizeof ids / sizeof ids[0]);
        if (opened != 0) {
            npy_ring_close(&c.signals);
            npy_ring_close(&c.jitter);
            return opened == -2 ? 2 : 1;
        }
    }
    c.spin_ns = (int64_t)(o->lockstep_spin_us * 1e3);
    p->node.lockstep = o->lockstep != 0;
    p->node.auto_arm = o->arm != 0;
    hilfw_node_init(&c.node, &p->controller, &p->watchdog, &p->node);
    /* resync silence: 2.5 DBC cycle times (1 ms sensor frames, 100 ms heartbeat) */
    hilfw_guard_init(&c.enc, HILFW_ID_ENCODER_POSITION, 15u, 3u, HILFW_RESYNC_SILENCE_US, true);
    hilfw_guard_init(&c.prs, HILFW_ID_CHAMBER_PRESSURES, 15u, 3u, HILFW_RESYNC_SILENCE_US, true);
    hilfw_guard_init(&c.hb, HILFW_ID_BENCH_HEARTBEAT, 15u, 3u, 100u * HILFW_RESYNC_SILENCE_US,
                     true);
    hilfw_guard_init(&c.em, HILFW_ID_BENCH_EMERGENCY, 15u, 3u, 0u, false);
    hilfw_guard_init(&c.acc, HILFW_ID_ACCELEROMETER, 15u, 3u, HILFW_RESYNC_SILENCE_US, true);
    c.last_hb_state = -1;
    c.last_prs_raw = -1;
    c.last_hb_ns = -1000000000000LL;
    c.start_timeout_ns = arm_timeout_ns;
    c.flags = flags;
    if (o->fifo_priority > 0) {
        struct sched_param sp;
        sp.sched_priority = o->fifo_priority;
        if (sched_setscheduler(0, SCHED_FIFO, &sp) != 0) {
            fprintf(stderr, "warning: SCHED_FIFO %d not granted: %s (running without)\n",
                    o->fifo_priority, strerror(errno));
        }
        if (mlockall(MCL_CURRENT | MCL_FUTURE) != 0) {
            fprintf(stderr, "warning: mlockall: %s\n", strerror(errno));
        }
    }
    t0 = o->lockstep ? 0 : mono_ns();
    if (o->verbose) {
        fprintf(stderr, "[0.000 s] %s on %s, period %.6g s\n",
                o->lockstep ? "lockstep" : "realtime", o->interface, p->period);
    }
    if (!o->lockstep && o->phase_us >= 0.0) {
        const int64_t grid = phase_lock(&c, period_ns, (int64_t)(o->phase_us * 1e3),
                                        arm_timeout_ns);
        t0 = grid >= 0 ? grid : mono_ns(); /* the phase lock may have waited */
        if (o->verbose) {
            fprintf(stderr, "[%.3f s] phase lock: %s\n", (double)(mono_ns() - start_wall_ns) * 1e-9,
                    grid >= 0 ? "on the bench's encoder frames" : "no encoder frames (free running)");
        }
    }
    heartbeat(&c, t0, 1, flags);
    next = ns_ts(t0);
    while (!stop_requested) {
        int64_t sent, woke, c0, rx_done;
        int64_t skipped = 0;
        uint8_t fresh;
        if (o->lockstep) {
            const int advance = wait_lockstep(&c, (tick + 1) * period_ns, cycle);
            if (stop_requested) {
                break;
            }
            if (advance < 0) {
                if (c.last_prs_raw < 0) {
                    snprintf(error, sizeof error, "lockstep: no ChamberPressures frame within "
                             "%.3g s of start: is `hil bench --clock lockstep` running?",
                             o->arm_timeout_s);
                } else {
                    snprintf(error, sizeof error, "lockstep: no ChamberPressures frame for %d s: "
                             "the bench stopped", 2 * MAX_STALLS);
                }
                fprintf(stderr, "%s (stopping)\n", error);
                status = 1;
                break;
            }
            if (advance == 0) {
                send_command(&c, c.node.u, c.node.enable, enc_echo);
                continue;
            }
            tick += advance;
            skipped = advance - 1;
            wake = tick * period_ns;
            woke = wake;
        } else {
            /* next tick; after an overrun of a whole period or more, skip to the latest tick
             * already due (RealtimeClock.wait): no burst of catch-up cycles */
            int64_t due = ts_ns(&next) + period_ns;
            const int64_t now = mono_ns();
            if (now >= due + period_ns) {
                skipped = (now - due) / period_ns;
                due += skipped * period_ns;
                c.skipped_ticks += (uint32_t)skipped;
            }
            tick += 1 + skipped;
            next = ns_ts(due);
            while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL) == EINTR &&
                   !stop_requested) {
            }
            woke = mono_ns();
            /* decisions on the planned tick, as ControlNode: a late wake-up must not stretch a
             * timeout */
            wake = ts_ns(&next);
            drain(&c, wake, cycle);
            if (fresh_wait_ns > 0 && !(c.node.enc_new && c.node.prs_new)) {
                wait_fresh(&c, wake + fresh_wait_ns, cycle);
            }
        }
        if (c.enc.synced) {
            enc_echo = c.enc.last;
        }
        fresh = c.node.enc_new ? 1u : 0u;
        rx_done = mono_ns();
        c0 = rx_done;
        if (!o->lockstep) {
            hilfw_node_set_wall(&c.node, c0);
        }
        hilfw_node_cycle(&c.node, wake, cycle);
        send_command(&c, c.node.u, c.node.enable, enc_echo);
        sent = mono_ns();
        if (first_arm_ns < 0 && c.node.arm_ns >= 0) {
            first_arm_ns = c.node.arm_ns;
        }
        {
            const int late = !o->lockstep && sent > wake + period_ns;
            if (!o->lockstep) {
                c.late_cycles += late ? 1u : 0u;
                hilfw_node_deadline(&c.node, wake, cycle, late != 0);
            }
            note_events(&c);
            heartbeat(&c, wake, 0, flags);
            record_cycle(&c, cycle, tick, wake, woke, rx_done, sent - c0,
                         o->lockstep ? woke : sent, fresh, skipped, late, t0, o->lockstep);
        }
        if (o->verbose) {
            const int64_t wall = mono_ns();
            if ((int)c.node.sup.state != last_state || wall - last_status_ns >= 1000000000) {
                fprintf(stderr, "[%.3f s] cycle %lld state %d fault %d u %.4f V, encoder %u "
                                "pressure %u accepted, skipped ticks %u\n",
                        (double)(wall - start_wall_ns) * 1e-9, (long long)cycle,
                        (int)c.node.sup.state, (int)c.node.sup.fault, (double)c.node.u,
                        c.enc.counts[0], c.prs.counts[0], c.skipped_ticks);
                last_state = (int)c.node.sup.state;
                last_status_ns = wall;
            }
        }
        cycle++;
        if (first_arm_ns < 0 && wake - t0 > arm_timeout_ns) {
            /* never armed: still in INIT, or in FAULT from INIT (e.g. deadline misses) */
            if (c.node.sup.state == HILFW_STATE_FAULT && o->arm != 0) {
                snprintf(error, sizeof error, "not armed within the arming timeout (%g s): FAULT "
                         "before arming (%s)", o->arm_timeout_s,
                         fault_name((unsigned)c.node.sup.fault));
            } else {
                snprintf(error, sizeof error, "not armed within the arming timeout (%g s): %s",
                         o->arm_timeout_s, o->arm == 0 ? "arming not requested"
                                                       : "no plausible sensor frames");
            }
            fprintf(stderr, "%s\n", error);
            status = o->arm == 0 ? 0 : 1;
            break;
        }
        if (duration_ns > 0 && first_arm_ns >= 0 &&
            wake - first_arm_ns >= duration_ns - period_ns / 2) {
            break;
        }
    }
    hilfw_sup_stop(&c.node.sup, wake, cycle);
    note_events(&c);
    send_command(&c, HILFW_R(0.0), 0u, enc_echo);
    heartbeat(&c, wake, 1, flags);
    npy_ring_close(&c.signals);
    npy_ring_close(&c.jitter);
    if (!o->quiet) {
        fprintf(stderr,
                "cycles %lld, state %d, last fault %d (detail %u), faults %u, late cycles %u, "
                "send errors %u, lockstep stalls %u, skipped ticks %u\n"
                "encoder frames accepted %u rejected %u lost %u; pressure accepted %u "
                "rejected %u; bench heartbeats %u; unknown %u\n",
                (long long)cycle, (int)c.node.sup.state, (int)c.node.sup.fault,
                (unsigned)c.node.sup.detail, c.node.ctl.fault_count, c.late_cycles,
                c.send_errors, c.stalls, c.skipped_ticks, c.enc.counts[0], hilfw_guard_rejected(&c.enc),
                c.enc.lost, c.prs.counts[0], hilfw_guard_rejected(&c.prs), c.hb.counts[0],
                c.unknown);
    }
    bus_count_rest(&c.bus);
    if (!o->quiet && c.bus.udp) {
        fprintf(stderr, "udp_multicast: undecodable datagrams %u, frames of other identifiers %u "
                        "(this program's own among them), frames left unread at the stop %u\n",
                c.bus.undecodable, c.bus.other_ids, c.bus.left_at_stop);
    }
    bus_close(&c.bus);
    if (o->summary != NULL && write_summary(o, &c, cycle, t0, error[0] ? error : NULL) != 0) {
        status = 1;
    }
    return status;
}

int main(int argc, char **argv)
{
    options_t o;
    static hilfw_params p;
    struct sigaction sa;
    if (parse_args(argc, argv, &o) != 0) {
        return 2;
    }
    if (hilfw_params_load(o.params, &p) != 0) {
        return 2;
    }
    if (o.replay != NULL) {
        return replay(&o, &p);
    }
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigaction(SIGINT, &sa, NULL);
    sigaction(SIGTERM, &sa, NULL);
    return run_can(&o, &p);
}
