/* trajectory.c - see hilfw/trajectory.h; each function names the Python it mirrors. */
#include "hilfw/trajectory.h"

#include <string.h>

/* math.pi, as a double literal (M_PI is not C99) */
#define HILFW_PI 3.141592653589793

/* smoothstep(x) */
void hilfw_smoothstep(hilfw_real x, hilfw_real out[4])
{
    hilfw_real x2, x3;
    if (x <= HILFW_R(0.0)) {
        out[0] = out[1] = out[2] = out[3] = HILFW_R(0.0);
        return;
    }
    if (x >= HILFW_R(1.0)) {
        out[0] = HILFW_R(1.0);
        out[1] = out[2] = out[3] = HILFW_R(0.0);
        return;
    }
    x2 = x * x;
    x3 = x2 * x;
    out[0] = x3 * x * (HILFW_R(35.0) + x * (HILFW_R(-84.0) + x * (HILFW_R(70.0) - HILFW_R(20.0) * x)));
    out[1] = HILFW_R(140.0) * x3 * hilfw_pow(HILFW_R(1.0) - x, HILFW_R(3.0));
    out[2] = HILFW_R(420.0) * x2 * hilfw_pow(HILFW_R(1.0) - x, HILFW_R(2.0)) *
             (HILFW_R(1.0) - HILFW_R(2.0) * x);
    out[3] = HILFW_R(840.0) * x * (HILFW_R(1.0) - x) *
             (HILFW_R(1.0) - HILFW_R(5.0) * x + HILFW_R(5.0) * x2);
}

static void clear(hilfw_trajectory *tr, hilfw_traj_kind kind)
{
    memset(tr, 0, sizeof *tr);
    tr->kind = kind;
}

static bool is_finite(double x)
{
    return x - x == 0.0;
}

void hilfw_traj_constant(hilfw_trajectory *tr, double position)
{
    clear(tr, HILFW_TRAJ_CONSTANT);
    tr->offset = (hilfw_real)position;
}

bool hilfw_traj_sine(hilfw_trajectory *tr, double amplitude, double frequency, double ramp_time,
                     double offset, double phase)
{
    if (!is_finite(amplitude) || !is_finite(frequency) || !is_finite(ramp_time) || !is_finite(offset) ||
        !is_finite(phase) || ramp_time < 0.0) {
        return false;
    }
    clear(tr, HILFW_TRAJ_SINE);
    tr->n = 1;
    tr->amplitude[0] = (hilfw_real)amplitude;
    tr->omega[0] = (hilfw_real)(2.0 * HILFW_PI * frequency); /* Sine._w */
    tr->phase[0] = (hilfw_real)phase;
    tr->ramp_time = (hilfw_real)ramp_time;
    tr->offset = (hilfw_real)offset;
    return true;
}

bool hilfw_traj_multisine(hilfw_trajectory *tr, int n, const double *amplitudes,
                          const double *frequencies, const double *phases, double ramp_time,
                          double offset)
{
    int i;
    if (n < 1 || n > HILFW_TRAJ_MAX_TERMS || !is_finite(ramp_time) || ramp_time < 0.0 ||
        !is_finite(offset)) {
        return false;
    }
    for (i = 0; i < n; ++i) {
        if (!is_finite(amplitudes[i]) || !is_finite(frequencies[i]) ||
            (phases != NULL && !is_finite(phases[i]))) {
            return false;
        }
    }
    clear(tr, HILFW_TRAJ_MULTISINE);
    tr->n = n;
    for (i = 0; i < n; ++i) {
        tr->amplitude[i] = (hilfw_real)amplitudes[i];
        tr->omega[i] = (hilfw_real)(2.0 * HILFW_PI * frequencies[i]);
        tr->phase[i] = phases != NULL ? (hilfw_real)phases[i] : HILFW_R(0.0);
    }
    tr->ramp_time = (hilfw_real)ramp_time;
    tr->offset = (hilfw_real)offset;
    return true;
}

bool hilfw_traj_step(hilfw_trajectory *tr, double initial, double final, double start_time,
                     double rise_time)
{
    if (!is_finite(initial) || !is_finite(final) || !is_finite(start_time) || !(rise_time > 0.0) ||
        !is_finite(rise_time)) {
        return false;
    }
    clear(tr, HILFW_TRAJ_STEP);
    tr->n = 1;
    tr->initial[0] = (hilfw_real)initial;
    tr->final[0] = (hilfw_real)final;
    tr->start_time[0] = (hilfw_real)start_time;
    tr->rise_time = (hilfw_real)rise_time;
    return true;
}

bool hilfw_traj_steps(hilfw_trajectory *tr, int n_levels, const double *levels,
                      const double *times, double rise_time)
{
    int i;
    if (n_levels < 2 || n_levels - 1 > HILFW_TRAJ_MAX_STEPS || !(rise_time > 0.0) ||
        !is_finite(rise_time)) {
        return false;
    }
    for (i = 0; i < n_levels; ++i) {
        if (!is_finite(levels[i])) {
            return false;
        }
    }
    for (i = 0; i < n_levels - 1; ++i) {
        if (!is_finite(times[i]) || (i > 0 && times[i] - times[i - 1] < rise_time)) {
            return false;
        }
    }
    clear(tr, HILFW_TRAJ_STEPS);
    tr->n = n_levels - 1;
    for (i = 0; i < n_levels - 1; ++i) {
        tr->initial[i] = (hilfw_real)levels[i];
        tr->final[i] = (hilfw_real)levels[i + 1];
        tr->start_time[i] = (hilfw_real)times[i];
    }
    tr->rise_time = (hilfw_real)rise_time;
    return true;
}

/* _windowed(t, ramp, g0, g1, g2, g3, offset) */
static hilfw_ref windowed(hilfw_real t, hilfw_real ramp, hilfw_real g0, hilfw_real g1,
                          hilfw_real g2, hilfw_real g3, hilfw_real offset)
{
    hilfw_real s[4], inv, w1, w2, w3;
    hilfw_ref r;
    hilfw_smoothstep(t / ramp, s);
    inv = HILFW_R(1.0) / ramp;
    w1 = s[1] * inv;
    w2 = s[2] * inv * inv;
    w3 = s[3] * inv * inv * inv;
    r.y = offset + s[0] * g0;
    r.v = w1 * g0 + s[0] * g1;
    r.a = w2 * g0 + HILFW_R(2.0) * w1 * g1 + s[0] * g2;
    r.j = w3 * g0 + HILFW_R(3.0) * w2 * g1 + HILFW_R(3.0) * w1 * g2 + s[0] * g3;
    return r;
}

/* Step.evaluate of step i */
static hilfw_ref eval_step(const hilfw_trajectory *tr, int i, hilfw_real t)
{
    const hilfw_real T = tr->rise_time;
    hilfw_real s[4], dy;
    hilfw_ref r;
    hilfw_smoothstep((t - tr->start_time[i]) / T, s);
    dy = tr->final[i] - tr->initial[i];
    r.y = tr->initial[i] + dy * s[0];
    r.v = dy * s[1] / T;
    r.a = dy * s[2] / (T * T);
    r.j = dy * s[3] / (T * T * T);
    return r;
}

static hilfw_ref eval_base(const hilfw_trajectory *tr, hilfw_real t);

bool hilfw_traj_set_ramp_in(hilfw_trajectory *tr, double start_position, double ramp_s)
{
    if (!is_finite(start_position) || !is_finite(ramp_s)) {
        return false;
    }
    if (ramp_s <= 0.0) {
        tr->ramp_in_s = HILFW_R(0.0);
        return true;
    }
    tr->ramp_in_s = (hilfw_real)ramp_s;
    tr->ramp_from = (hilfw_real)start_position;
    tr->ramp_to = eval_base(tr, HILFW_R(0.0)).y; /* RampIn: target = trajectory.evaluate(0)[0] */
    return true;
}

hilfw_ref hilfw_traj_eval(const hilfw_trajectory *tr, hilfw_real t)
{
    if (tr->ramp_in_s > HILFW_R(0.0)) {
        /* RampIn.evaluate: Step(start_position, target, start_time=0, rise_time=ramp_s) */
        if (t < tr->ramp_in_s) {
            const hilfw_real T = tr->ramp_in_s;
            hilfw_real s[4], dy;
            hilfw_ref r;
            hilfw_smoothstep((t - HILFW_R(0.0)) / T, s);
            dy = tr->ramp_to - tr->ramp_from;
            r.y = tr->ramp_from + dy * s[0];
            r.v = dy * s[1] / T;
            r.a = dy * s[2] / (T * T);
            r.j = dy * s[3] / (T * T * T);
            return r;
        }
        return eval_base(tr, t - tr->ramp_in_s);
    }
    return eval_base(tr, t);
}

static hilfw_ref eval_base(const hilfw_trajectory *tr, hilfw_real t)
{
    hilfw_ref r;
    switch (tr->kind) {
    case HILFW_TRAJ_SINE: { /* Sine.evaluate and Sine._plain */
        const hilfw_real w = tr->omega[0], A = tr->amplitude[0];
        const hilfw_real s = hilfw_sin(w * t + tr->phase[0]);
        const hilfw_real c = hilfw_cos(w * t + tr->phase[0]);
        const hilfw_real g0 = A * s, g1 = A * w * c, g2 = -A * w * w * s, g3 = -A * w * w * w * c;
        if (tr->ramp_time > HILFW_R(0.0) && t < tr->ramp_time) {
            return windowed(t, tr->ramp_time, g0, g1, g2, g3, tr->offset);
        }
        r.y = tr->offset + g0;
        r.v = g1;
        r.a = g2;
        r.j = g3;
        return r;
    }
    case HILFW_TRAJ_MULTISINE: { /* MultiSine.evaluate */
        hilfw_real g0 = HILFW_R(0.0), g1 = HILFW_R(0.0), g2 = HILFW_R(0.0), g3 = HILFW_R(0.0);
        int i;
        for (i = 0; i < tr->n; ++i) {
            const hilfw_real A = tr->amplitude[i], w = tr->omega[i];
            const hilfw_real s = hilfw_sin(w * t + tr->phase[i]);
            const hilfw_real c = hilfw_cos(w * t + tr->phase[i]);
            g0 += A * s;
            g1 += A * w * c;
            g2 -= A * w * w * s;
            g3 -= A * w * w * w * c;
        }
        if (tr->ramp_time > HILFW_R(0.0) && t < tr->ramp_time) {
            return windowed(t, tr->ramp_time, g0, g1, g2, g3, tr->offset);
        }
        r.y = tr->offset + g0;
        r.v = g1;
        r.a = g2;
        r.j = g3;
        return r;
    }
    case HILFW_TRAJ_STEP:
        return eval_step(tr, 0, t);
    case HILFW_TRAJ_STEPS: { /* Steps.evaluate: the last step whose start has passed */
        int current = 0, i;
        for (i = 0; i < tr->n; ++i) {
            if (t >= tr->start_time[i]) {
                current = i;
            } else {
                break;
            }
        }
        return eval_step(tr, current, t);
    }
    case HILFW_TRAJ_CONSTANT:
    default:
        r.y = tr->offset;
        r.v = r.a = r.j = HILFW_R(0.0);
        return r;
    }
}
