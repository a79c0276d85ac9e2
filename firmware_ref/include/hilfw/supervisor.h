/*
 * hilfw/supervisor.h - the controller's watchdog and state machine.
 *
 * Mirrors hil/rt/states.py (Supervisor) transition for transition:
 *
 *     INIT --arm--> RUN --trip(code)--> FAULT --rearm or auto--> RUN
 *       any state --stop--> STOPPED (final)
 *
 * Triggers checked every cycle (hilfw_sup_check), first that applies wins: encoder timeout,
 * pressure timeout, implausible position, implausible pressure; then hilfw_sup_deadline counts
 * consecutive late cycles, hilfw_sup_output guards the control output (non-finite -> FAULT),
 * hilfw_sup_tracking bounds the tracking error after the control step (-> TRACKING_ERROR),
 * hilfw_sup_trip takes external faults (a bench emergency -> BENCH_FAULT). Outside RUN the
 * output is 0 V. Times are integer nanoseconds of the loop's clock.
 *
 * Python keeps a list of transition events; the firmware keeps the count and the last one.
 */
#ifndef HILFW_SUPERVISOR_H
#define HILFW_SUPERVISOR_H

#include <stdbool.h>
#include <stdint.h>

#include "hilfw/real.h"

typedef enum {
    HILFW_STATE_INIT = 0,
    HILFW_STATE_RUN = 1,
    HILFW_STATE_FAULT = 2,
    HILFW_STATE_STOPPED = 3
} hilfw_state;

/* Fault codes of the DBC (VAL_ of FaultCode). */
typedef enum {
    HILFW_FAULT_NONE = 0,
    HILFW_FAULT_ENCODER_TIMEOUT = 1,
    HILFW_FAULT_POSITION_IMPLAUSIBLE = 2,
    HILFW_FAULT_PRESSURE_IMPLAUSIBLE = 3,
    HILFW_FAULT_DEADLINE_MISSES = 4,
    HILFW_FAULT_BENCH_FAULT = 5,
    HILFW_FAULT_NONFINITE_OUTPUT = 6,
    HILFW_FAULT_PRESSURE_TIMEOUT = 7,
    HILFW_FAULT_VALVE_COMMAND_TIMEOUT = 8,
    HILFW_FAULT_SOFT_LIMIT = 9,
    HILFW_FAULT_OPERATOR_STOP = 10,
    HILFW_FAULT_HEARTBEAT_LOST = 11,
    HILFW_FAULT_TRACKING_ERROR = 12
} hilfw_fault;

/** Thresholds (hil.rt.states.WatchdogConfig; defaults by hilfw_sup_default_config). */
typedef struct {
    double encoder_timeout_s;   /* no valid encoder frame this long: ENCODER_TIMEOUT */
    double pressure_timeout_s;  /* no valid pressure frame this long: PRESSURE_TIMEOUT */
    double position_min_m, position_max_m;
    double pressure_min_pa, pressure_max_pa;
    int32_t max_consecutive_misses;
    double max_tracking_error_m; /* |y_meas - y_ref| beyond this while RUN: TRACKING_ERROR; <= 0 off */
    bool auto_recovery;         /* recovery = "auto" (else "latched") */
    double auto_rearm_s;
} hilfw_sup_config;

typedef struct {
    hilfw_sup_config config;
    int64_t enc_timeout_ns, prs_timeout_ns, rearm_ns;
    hilfw_state state;
    hilfw_fault fault;          /* latest fault code (NONE if never faulted) */
    uint16_t detail;            /* its detail (sent in the emergency frame) */
    bool active;                /* RUN: the control output may be applied */
    int64_t healthy_since_ns;   /* -1: not counting */
    int32_t consecutive_misses;
    uint32_t n_events;          /* transitions so far */
    hilfw_state last_old, last_new; /* the latest transition */
    int64_t last_event_ns;
    int64_t last_event_cycle;
} hilfw_supervisor;

void hilfw_sup_default_config(hilfw_sup_config *c);
void hilfw_sup_init(hilfw_supervisor *s, const hilfw_sup_config *config);

bool hilfw_sup_arm(hilfw_supervisor *s, int64_t now_ns, int64_t cycle);
bool hilfw_sup_rearm(hilfw_supervisor *s, int64_t now_ns, int64_t cycle);
bool hilfw_sup_trip(hilfw_supervisor *s, hilfw_fault code, int64_t now_ns, int64_t cycle,
                    int64_t detail);
void hilfw_sup_stop(hilfw_supervisor *s, int64_t now_ns, int64_t cycle);

/**
 * The per-cycle sensor check (Supervisor.check). encoder_rx_ns / pressure_rx_ns: wake time of
 * the cycle that first saw the newest valid frame, -1 if never. Returns true if the control law
 * may run this cycle.
 */
bool hilfw_sup_check(hilfw_supervisor *s, int64_t now_ns, int64_t cycle, int64_t encoder_rx_ns,
                     int64_t pressure_rx_ns, double position, double p1, double p2);

/** Count a late (or on-time) cycle (Supervisor.deadline). */
void hilfw_sup_deadline(hilfw_supervisor *s, int64_t now_ns, int64_t cycle, bool late);

/**
 * Tracking check after the control step (Supervisor.tracking): while RUN, |error_m| (measured
 * minus reference position, m) beyond max_tracking_error_m trips TRACKING_ERROR (detail: |error|
 * in 0.1 mm). Returns true if still RUN.
 */
bool hilfw_sup_tracking(hilfw_supervisor *s, double error_m, int64_t now_ns, int64_t cycle);

/** Guard the output (Supervisor.output): 0 V unless RUN; a non-finite u trips. */
hilfw_real hilfw_sup_output(hilfw_supervisor *s, hilfw_real u, int64_t now_ns, int64_t cycle);

#endif /* HILFW_SUPERVISOR_H */
