/* supervisor.c - see hilfw/supervisor.h; mirrors hil/rt/states.py (Supervisor). */
#include "hilfw/supervisor.h"

#include <string.h>

void hilfw_sup_default_config(hilfw_sup_config *c)
{
    c->encoder_timeout_s = 3e-3;
    c->pressure_timeout_s = 5e-3;
    c->position_min_m = -0.090;
    c->position_max_m = 0.090;
    c->pressure_min_pa = -1e5;
    c->pressure_max_pa = 300e5;
    c->max_consecutive_misses = 10;
    c->max_tracking_error_m = 0.0;
    c->auto_recovery = false;
    c->auto_rearm_s = 0.2;
}

void hilfw_sup_init(hilfw_supervisor *s, const hilfw_sup_config *config)
{
    memset(s, 0, sizeof *s);
    s->config = *config;
    /* Python int(x * 1e9): truncation toward zero */
    s->enc_timeout_ns = (int64_t)(config->encoder_timeout_s * 1e9);
    s->prs_timeout_ns = (int64_t)(config->pressure_timeout_s * 1e9);
    s->rearm_ns = (int64_t)(config->auto_rearm_s * 1e9);
    s->state = HILFW_STATE_INIT;
    s->fault = HILFW_FAULT_NONE;
    s->active = false;
    s->healthy_since_ns = -1;
    s->last_old = s->last_new = HILFW_STATE_INIT;
}

static void go(hilfw_supervisor *s, hilfw_state next, int64_t now_ns, int64_t cycle)
{
    s->n_events++;
    s->last_old = s->state;
    s->last_new = next;
    s->last_event_ns = now_ns;
    s->last_event_cycle = cycle;
    s->state = next;
    s->active = next == HILFW_STATE_RUN;
}

bool hilfw_sup_arm(hilfw_supervisor *s, int64_t now_ns, int64_t cycle)
{
    if (s->state != HILFW_STATE_INIT) {
        return false;
    }
    go(s, HILFW_STATE_RUN, now_ns, cycle);
    return true;
}

bool hilfw_sup_rearm(hilfw_supervisor *s, int64_t now_ns, int64_t cycle)
{
    if (s->state != HILFW_STATE_FAULT) {
        return false;
    }
    s->consecutive_misses = 0;
    go(s, HILFW_STATE_RUN, now_ns, cycle);
    return true;
}

bool hilfw_sup_trip(hilfw_supervisor *s, hilfw_fault code, int64_t now_ns, int64_t cycle,
                    int64_t detail)
{
    if (s->state == HILFW_STATE_FAULT || s->state == HILFW_STATE_STOPPED) {
        s->healthy_since_ns = -1;
        return false;
    }
    s->fault = code;
    s->detail = (uint16_t)((uint64_t)detail & 0xFFFFu); /* Python int(detail) & 0xFFFF */
    s->healthy_since_ns = -1;
    go(s, HILFW_STATE_FAULT, now_ns, cycle);
    return true;
}

void hilfw_sup_stop(hilfw_supervisor *s, int64_t now_ns, int64_t cycle)
{
    if (s->state != HILFW_STATE_STOPPED) {
        go(s, HILFW_STATE_STOPPED, now_ns, cycle);
    }
}

static bool in_range(double lo, double x, double hi)
{
    return lo <= x && x <= hi; /* false for NaN, like Python's chained comparison */
}

bool hilfw_sup_check(hilfw_supervisor *s, int64_t now_ns, int64_t cycle, int64_t encoder_rx_ns,
                     int64_t pressure_rx_ns, double position, double p1, double p2)
{
    const hilfw_sup_config *c = &s->config;
    hilfw_fault code = HILFW_FAULT_NONE;
    int64_t detail = 0;
    if (encoder_rx_ns < 0 || now_ns - encoder_rx_ns >= s->enc_timeout_ns) {
        code = HILFW_FAULT_ENCODER_TIMEOUT;
        detail = encoder_rx_ns >= 0 ? (now_ns - encoder_rx_ns) / 1000 : 0xFFFF;
    } else if (pressure_rx_ns < 0 || now_ns - pressure_rx_ns >= s->prs_timeout_ns) {
        code = HILFW_FAULT_PRESSURE_TIMEOUT;
        detail = pressure_rx_ns >= 0 ? (now_ns - pressure_rx_ns) / 1000 : 0xFFFF;
    } else if (!in_range(c->position_min_m, position, c->position_max_m)) {
        code = HILFW_FAULT_POSITION_IMPLAUSIBLE;
        if (position - position == 0.0) {
            double m = fabs(position);
            if (m > 6.5535) {
                m = 6.5535;
            }
            detail = (int64_t)(m * 1e4);
        } else {
            detail = 0xFFFF;
        }
    } else if (!(in_range(c->pressure_min_pa, p1, c->pressure_max_pa) &&
                 in_range(c->pressure_min_pa, p2, c->pressure_max_pa))) {
        code = HILFW_FAULT_PRESSURE_IMPLAUSIBLE;
        detail = !in_range(c->pressure_min_pa, p1, c->pressure_max_pa) ? 1 : 2;
    }
    if (code != HILFW_FAULT_NONE) {
        if (s->state == HILFW_STATE_RUN) {
            hilfw_sup_trip(s, code, now_ns, cycle, detail < 0xFFFF ? detail : 0xFFFF);
        }
        s->healthy_since_ns = -1;
        return false;
    }
    if (s->state == HILFW_STATE_FAULT && c->auto_recovery) {
        if (s->healthy_since_ns < 0) {
            s->healthy_since_ns = now_ns;
        } else if (now_ns - s->healthy_since_ns >= s->rearm_ns) {
            hilfw_sup_rearm(s, now_ns, cycle);
        }
    }
    return s->active;
}

void hilfw_sup_deadline(hilfw_supervisor *s, int64_t now_ns, int64_t cycle, bool late)
{
    if (late) {
        s->consecutive_misses += 1;
        if (s->consecutive_misses >= s->config.max_consecutive_misses) {
            hilfw_sup_trip(s, HILFW_FAULT_DEADLINE_MISSES, now_ns, cycle, s->consecutive_misses);
        }
    } else {
        s->consecutive_misses = 0;
    }
}

bool hilfw_sup_tracking(hilfw_supervisor *s, double error_m, int64_t now_ns, int64_t cycle)
{
    const double limit = s->config.max_tracking_error_m;
    if (s->active && limit > 0.0 && (error_m > limit || error_m < -limit)) {
        double m = fabs(error_m);
        if (m > 6.5535) {
            m = 6.5535;
        }
        hilfw_sup_trip(s, HILFW_FAULT_TRACKING_ERROR, now_ns, cycle, (int64_t)(m * 1e4));
    }
    return s->active;
}

hilfw_real hilfw_sup_output(hilfw_supervisor *s, hilfw_real u, int64_t now_ns, int64_t cycle)
{
    if (!s->active) {
        return HILFW_R(0.0);
    }
    if (!(u - u == HILFW_R(0.0))) {
        hilfw_sup_trip(s, HILFW_FAULT_NONFINITE_OUTPUT, now_ns, cycle, 0);
        return HILFW_R(0.0);
    }
    return u;
}
