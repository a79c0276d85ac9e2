/*
 * hilfw/controller.h - differentiator + reference + backstepping law + guards, one step per
 * control period. Mirrors hil/controller.py (Controller.step and step_with_estimates).
 *
 * A non-finite input or a NaN law output never propagates: the step returns 0 V, sets fault and
 * counts it, and (for a non-finite input) does not step the differentiator. What to do about it
 * is the supervisor's call (hilfw/supervisor.h); hilfw_cycle() below composes the two the way the
 * control process does.
 */
#ifndef HILFW_CONTROLLER_H
#define HILFW_CONTROLLER_H

#include <stdbool.h>
#include <stdint.h>

#include "hilfw/backstepping.h"
#include "hilfw/differentiators.h"
#include "hilfw/real.h"
#include "hilfw/supervisor.h"
#include "hilfw/trajectory.h"

typedef struct {
    hilfw_law law;
    hilfw_diff diff;
    hilfw_trajectory trajectory;
    hilfw_real period;             /* s */
    /* outputs of the latest step (Controller attributes of the same names) */
    hilfw_real u, u_unsat;         /* V */
    hilfw_real y_est, v_est, a_est;/* m, m/s, m/s^2 (belong to t + lead) */
    hilfw_real y_ref, v_ref, a_ref, j_ref;
    hilfw_real e1;                 /* m */
    bool fault;
    bool saturated;
    uint32_t fault_count;
} hilfw_controller;

/** Set up from a law, an initialised order >= 2 differentiator and a trajectory; resets. */
bool hilfw_ctl_init(hilfw_controller *c, const hilfw_law *law, const hilfw_diff *diff,
                    const hilfw_trajectory *trajectory, double period);

/** Controller.reset(): differentiator reset, outputs zeroed. */
void hilfw_ctl_reset(hilfw_controller *c);

/** Controller.step(t, y_meas, p1_meas, p2_meas) -> u (V). */
hilfw_real hilfw_ctl_step(hilfw_controller *c, hilfw_real t, hilfw_real y_meas,
                          hilfw_real p1_meas, hilfw_real p2_meas);

/** Controller.step_with_estimates(t, y_meas, v_est, a_est, p1, p2) -> u (V). */
hilfw_real hilfw_ctl_step_with_estimates(hilfw_controller *c, hilfw_real t, hilfw_real y_meas,
                                         hilfw_real v_est, hilfw_real a_est, hilfw_real p1_meas,
                                         hilfw_real p2_meas);

/** Inputs of one control cycle, as the control process has them. */
typedef struct {
    int64_t now_ns;          /* the cycle's wake time */
    int64_t cycle;
    int64_t encoder_rx_ns;   /* wake time of the cycle that first saw the newest valid frame */
    int64_t pressure_rx_ns;
    double t;                /* s, time on the reference */
    double y_meas;           /* m */
    double p1_meas, p2_meas; /* Pa */
    bool late;               /* this cycle woke after its deadline */
} hilfw_cycle_input;

/**
 * One full control cycle: supervisor check, the control step (run every cycle so the
 * differentiator keeps tracking while disarmed), the supervisor's output guard, the deadline
 * count. Returns the voltage to send (V): 0 unless RUN.
 */
hilfw_real hilfw_cycle(hilfw_controller *c, hilfw_supervisor *s, const hilfw_cycle_input *in);

#endif /* HILFW_CONTROLLER_H */
