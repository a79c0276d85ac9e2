/*
 * differentiators.c - see hilfw/differentiators.h.
 *
 * Every expression is written in the order Python evaluates the corresponding line of
 * hil/differentiators/, e.g. "-l0 * copysign(x, s) + z1" is ((-l0) * copysign(x, s)) + z1, and
 * "z2 -= dt * l2 * sign" is z2 - ((dt * l2) * sign). Python's x ** p is pow(x, p) (C99 pow, as
 * CPython calls it), math.sqrt is sqrt. Built with -ffp-contract=off so nothing is fused.
 */
#include "hilfw/differentiators.h"

#include <string.h>

/* Python: (1.0 if s > 0.0 else -1.0 if s < 0.0 else 0.0) */
static hilfw_real sign_of(hilfw_real s)
{
    return s > HILFW_R(0.0) ? HILFW_R(1.0) : (s < HILFW_R(0.0) ? HILFW_R(-1.0) : HILFW_R(0.0));
}

static bool finite_nonneg(double g)
{
    return g - g == 0.0 && g >= 0.0;
}

static bool finite_pos(double g)
{
    return g - g == 0.0 && g > 0.0;
}

static void block_clear(hilfw_diff_block *b, hilfw_diff_kind kind, int order, double dt)
{
    memset(b, 0, sizeof *b);
    b->kind = kind;
    b->order = order;
    b->dt = (hilfw_real)dt;
    b->fresh = true;
    b->rates = kind == HILFW_DIFF_N1OD || kind == HILFW_DIFF_N2OD; /* Python's defaults */
}

static void single(hilfw_diff *d, const hilfw_diff_block *b)
{
    memset(d, 0, sizeof *d);
    d->first = *b;
    d->cascade = false;
    d->order = b->order;
}

bool hilfw_diff_init_st(hilfw_diff *d, double dt, double lambda0, double lambda1, bool implicit)
{
    hilfw_diff_block b;
    if (!finite_pos(dt) || !finite_nonneg(lambda0) || !finite_nonneg(lambda1)) {
        return false;
    }
    block_clear(&b, implicit ? HILFW_DIFF_ST_IMPLICIT : HILFW_DIFF_ST, 1, dt);
    b.lambdas[0] = (hilfw_real)lambda0;
    b.lambdas[1] = (hilfw_real)lambda1;
    single(d, &b);
    return true;
}

bool hilfw_diff_init_2od(hilfw_diff *d, double dt, double lambda0, double lambda1, double lambda2)
{
    hilfw_diff_block b;
    if (!finite_pos(dt) || !finite_nonneg(lambda0) || !finite_nonneg(lambda1) ||
        !finite_nonneg(lambda2)) {
        return false;
    }
    block_clear(&b, HILFW_DIFF_2OD, 2, dt);
    b.lambdas[0] = (hilfw_real)lambda0;
    b.lambdas[1] = (hilfw_real)lambda1;
    b.lambdas[2] = (hilfw_real)lambda2;
    single(d, &b);
    return true;
}

bool hilfw_diff_init_levant(hilfw_diff *d, double dt, int order, const double *lambdas)
{
    hilfw_diff_block b;
    int i;
    if (order == 1) {
        return lambdas != NULL && hilfw_diff_init_st(d, dt, lambdas[0], lambdas[1], false);
    }
    if (order == 2) {
        return lambdas != NULL &&
               hilfw_diff_init_2od(d, dt, lambdas[0], lambdas[1], lambdas[2]);
    }
    if (order < 1 || order > HILFW_LEVANT_MAX_ORDER || lambdas == NULL || !finite_pos(dt)) {
        return false;
    }
    for (i = 0; i <= order; ++i) {
        if (!finite_nonneg(lambdas[i])) {
            return false;
        }
    }
    block_clear(&b, HILFW_DIFF_LEVANT, order, dt);
    for (i = 0; i <= order; ++i) {
        b.lambdas[i] = (hilfw_real)lambdas[i];
    }
    single(d, &b);
    return true;
}

/* DynamicGains.__init__: initial gains, reset period (in steps) and caps. */
static bool dynamic_policy(hilfw_diff_block *b, int n, double dt, const double *lambda_init,
                           double reset_period, const double *lambda_max)
{
    int i;
    for (i = 0; i < n; ++i) {
        double l0 = lambda_init != NULL ? lambda_init[i] : 0.0;
        if (!finite_nonneg(l0)) {
            return false;
        }
        b->lambda_init[i] = (hilfw_real)l0;
        if (lambda_max != NULL) {
            if (!finite_pos(lambda_max[i]) || l0 > lambda_max[i]) {
                return false;
            }
            b->lambda_max[i] = (hilfw_real)lambda_max[i];
        }
    }
    b->has_lambda_max = lambda_max != NULL;
    if (reset_period > 0.0) {
        double steps;
        if (!finite_pos(reset_period)) {
            return false;
        }
        steps = rint(reset_period / dt); /* Python round(): half to even */
        if (steps > 2147483647.0) {
            return false;
        }
        b->reset_steps = steps < 1.0 ? 1 : (int32_t)steps;
    } else if (reset_period != 0.0 && !(reset_period < 0.0)) {
        return false; /* NaN */
    }
    return true;
}

bool hilfw_diff_init_n1od(hilfw_diff *d, double dt, double k0, const double *lambda_init,
                          double reset_period, const double *lambda_max)
{
    hilfw_diff_block b;
    if (!finite_pos(dt) || !finite_pos(k0)) {
        return false;
    }
    block_clear(&b, HILFW_DIFF_N1OD, 1, dt);
    if (!dynamic_policy(&b, 2, dt, lambda_init, reset_period, lambda_max)) {
        return false;
    }
    b.k0 = (hilfw_real)k0;
    single(d, &b);
    hilfw_diff_reset(d);
    return true;
}

bool hilfw_diff_init_n2od(hilfw_diff *d, double dt, double k0, double k1,
                          const double *lambda_init, double reset_period,
                          const double *lambda_max)
{
    hilfw_diff_block b;
    if (!finite_pos(dt) || !finite_pos(k0) || !finite_pos(k1)) {
        return false;
    }
    block_clear(&b, HILFW_DIFF_N2OD, 2, dt);
    if (!dynamic_policy(&b, 3, dt, lambda_init, reset_period, lambda_max)) {
        return false;
    }
    b.k0 = (hilfw_real)k0;
    b.k1 = (hilfw_real)k1;
    single(d, &b);
    hilfw_diff_reset(d);
    return true;
}

bool hilfw_diff_init_cascade(hilfw_diff *d, const hilfw_diff *first, const hilfw_diff *second)
{
    if (first->cascade || second->cascade || first->order != 1 || second->order != 1 ||
        first->first.dt != second->first.dt ||
        hilfw_diff_lead_is_dt(first) != hilfw_diff_lead_is_dt(second)) {
        return false;
    }
    memset(d, 0, sizeof *d);
    d->first = first->first;
    d->second = second->first;
    d->cascade = true;
    d->order = 2;
    hilfw_diff_reset(d);
    return true;
}

static void block_reset(hilfw_diff_block *b, const hilfw_real *initial)
{
    int i;
    for (i = 0; i <= HILFW_LEVANT_MAX_ORDER; ++i) {
        b->z[i] = (initial != NULL && i <= b->order) ? initial[i] : HILFW_R(0.0);
    }
    for (i = 0; i <= HILFW_LEVANT_MAX_ORDER; ++i) {
        b->est[i] = b->z[i]; /* Python: self._out = the states (or the given values) */
    }
    b->fresh = initial == NULL;
    b->w = HILFW_R(0.0);
    b->lambda_hat[0] = b->lambda_init[0];
    b->lambda_hat[1] = b->lambda_init[1];
    b->lambda_hat[2] = b->lambda_init[2];
    b->countdown = b->reset_steps;
}

void hilfw_diff_reset(hilfw_diff *d)
{
    hilfw_diff_reset_to(d, NULL);
}

void hilfw_diff_reset_to(hilfw_diff *d, const hilfw_real *initial)
{
    int i;
    if (d->cascade) {
        if (initial != NULL) {
            hilfw_real a[2], b[2];
            a[0] = initial[0];
            a[1] = initial[1];
            b[0] = initial[1];
            b[1] = initial[2];
            block_reset(&d->first, a);
            block_reset(&d->second, b);
        } else {
            block_reset(&d->first, NULL);
            block_reset(&d->second, NULL);
        }
    } else {
        block_reset(&d->first, initial);
    }
    for (i = 0; i <= HILFW_LEVANT_MAX_ORDER; ++i) {
        d->out[i] = (initial != NULL && i <= d->order) ? initial[i] : HILFW_R(0.0);
    }
}

void hilfw_diff_set_output(hilfw_diff *d, bool rates)
{
    d->first.rates = rates;
    d->second.rates = rates;
    hilfw_diff_reset(d);
}

bool hilfw_diff_lead_is_dt(const hilfw_diff *d)
{
    return d->first.kind != HILFW_DIFF_ST_IMPLICIT;
}

/* ---- one step of each algorithm (the state is updated in place, b->z are the outputs) ------ */

/* SuperTwisting.step */
static void step_st(hilfw_diff_block *b, hilfw_real f)
{
    const hilfw_real l0 = b->lambdas[0], l1 = b->lambdas[1], dt = b->dt;
    hilfw_real z1 = b->z[1];
    const hilfw_real s0 = b->z[0] - f;
    const hilfw_real v0 = -l0 * hilfw_copysign(hilfw_sqrt(hilfw_fabs(s0)), s0) + z1;
    const hilfw_real z0 = b->z[0] + dt * v0;
    z1 -= dt * l1 * sign_of(s0);
    b->z[0] = z0;
    b->z[1] = z1;
    b->est[0] = z0;
    b->est[1] = b->rates ? v0 : z1;
}

/* ImplicitSuperTwisting.step */
static void step_st_implicit(hilfw_diff_block *b, hilfw_real f)
{
    const hilfw_real l0 = b->lambdas[0], l1 = b->lambdas[1], dt = b->dt;
    const hilfw_real z0_old = b->z[0];
    const hilfw_real rho = z0_old + dt * b->z[1] - f;
    const hilfw_real band = dt * dt * l1;
    hilfw_real sigma, sgn;
    if (hilfw_fabs(rho) <= band) {
        sigma = HILFW_R(0.0);
        sgn = rho / band;
    } else {
        const hilfw_real bb = dt * l0;
        const hilfw_real x =
            HILFW_R(0.5) * (-bb + hilfw_sqrt(bb * bb + HILFW_R(4.0) * (hilfw_fabs(rho) - band)));
        sigma = hilfw_copysign(x * x, rho);
        sgn = hilfw_copysign(HILFW_R(1.0), rho);
    }
    b->z[1] = b->z[1] - dt * l1 * sgn;
    b->z[0] = f + sigma;
    b->est[0] = b->z[0];
    b->est[1] = b->rates ? (b->z[0] - z0_old) / dt : b->z[1];
}

/* SecondOrder.step (2OD) */
static void step_2od(hilfw_diff_block *b, hilfw_real f)
{
    const hilfw_real l0 = b->lambdas[0], l1 = b->lambdas[1], l2 = b->lambdas[2], dt = b->dt;
    hilfw_real z0 = b->z[0], z1 = b->z[1], z2 = b->z[2];
    const hilfw_real s0 = z0 - f;
    const hilfw_real v0 =
        -l0 * hilfw_copysign(hilfw_pow(hilfw_fabs(s0), HILFW_R(0.6666666666666666)), s0) + z1;
    const hilfw_real s1 = z1 - v0;
    const hilfw_real v1 = -l1 * hilfw_copysign(hilfw_sqrt(hilfw_fabs(s1)), s1) + z2;
    z0 += dt * v0;
    z1 += dt * v1;
    z2 -= dt * l2 * sign_of(s1);
    b->z[0] = z0;
    b->z[1] = z1;
    b->z[2] = z2;
    b->est[0] = z0;
    b->est[1] = b->rates ? v0 : z1;
    b->est[2] = b->rates ? v1 : z2;
}

/* Levant.step, the generic loop (orders 3..5) */
static void step_levant(hilfw_diff_block *b, hilfw_real f)
{
    const int n = b->order;
    const hilfw_real dt = b->dt;
    hilfw_real rates[HILFW_LEVANT_MAX_ORDER + 1];
    hilfw_real s = b->z[0] - f;
    int i;
    for (i = 0; i < n; ++i) {
        /* Python: (n - i) / (n - i + 1), true division of two ints, rounded once */
        const hilfw_real p = (hilfw_real)((double)(n - i) / (double)(n - i + 1));
        const hilfw_real v = -b->lambdas[i] * hilfw_copysign(hilfw_pow(hilfw_fabs(s), p), s) +
                             b->z[i + 1];
        rates[i] = v;
        if (i < n - 1) {
            s = b->z[i + 1] - v;
        }
    }
    rates[n] = -b->lambdas[n] * sign_of(s);
    for (i = 0; i <= n; ++i) {
        b->z[i] += dt * rates[i];
    }
    b->est[0] = b->z[0];
    for (i = 1; i <= n; ++i) {
        b->est[i] = b->rates ? rates[i - 1] : b->z[i];
    }
}

/* N1OD._apply_policy / N2OD._apply_policy: periodic gain reset, then the caps. */
static void apply_policy(hilfw_diff_block *b, int n)
{
    if (b->reset_steps != 0) {
        b->countdown -= 1;
        if (b->countdown <= 0) {
            b->countdown = b->reset_steps;
            b->lambda_hat[0] = b->lambda_init[0];
            b->lambda_hat[1] = b->lambda_init[1];
            b->lambda_hat[2] = b->lambda_init[2];
            b->n_gain_resets++;
        }
    }
    if (b->has_lambda_max) {
        /* Python min(x, c): c if c < x else x; max(x, c): c if c > x else x */
        if (b->lambda_max[0] < b->lambda_hat[0]) {
            b->lambda_hat[0] = b->lambda_max[0];
        }
        if (b->lambda_max[1] < b->lambda_hat[1]) {
            b->lambda_hat[1] = b->lambda_max[1];
        }
        if (n == 3) {
            hilfw_real l2 = b->lambda_hat[2];
            if (-b->lambda_max[2] > l2) {
                l2 = -b->lambda_max[2];
            }
            if (b->lambda_max[2] < l2) {
                l2 = b->lambda_max[2];
            }
            b->lambda_hat[2] = l2;
        }
    }
}

/* N1OD.step */
static void step_n1od(hilfw_diff_block *b, hilfw_real f)
{
    const hilfw_real dt = b->dt;
    hilfw_real z1 = b->z[1];
    const hilfw_real s0 = b->z[0] - f;
    const hilfw_real a0 = hilfw_fabs(s0);
    const hilfw_real r = hilfw_sqrt(a0);
    const hilfw_real v0 = -b->lambda_hat[0] * hilfw_copysign(r, s0) - b->k0 * s0 + z1;
    const hilfw_real z0 = b->z[0] + dt * v0;
    z1 -= dt * b->lambda_hat[1] * sign_of(s0);
    b->lambda_hat[0] += dt * r * a0;
    b->lambda_hat[1] += dt * a0;
    b->z[0] = z0;
    b->z[1] = z1;
    if (b->reset_steps != 0 || b->has_lambda_max) {
        apply_policy(b, 2);
    }
    b->est[0] = z0;
    b->est[1] = b->rates ? v0 : z1;
}

/* N2OD.step */
static void step_n2od(hilfw_diff_block *b, hilfw_real f)
{
    const hilfw_real dt = b->dt;
    hilfw_real z0 = b->z[0], z1 = b->z[1];
    const hilfw_real w = b->w;
    const hilfw_real s0 = z0 - f;
    const hilfw_real a0 = hilfw_fabs(s0);
    const hilfw_real p0 = hilfw_pow(a0, HILFW_R(0.6666666666666666));
    const hilfw_real v0 = -b->lambda_hat[0] * hilfw_copysign(p0, s0) - b->k0 * s0 + z1;
    const hilfw_real s1 = z1 - v0;
    const hilfw_real a1 = hilfw_fabs(s1);
    const hilfw_real r1 = hilfw_sqrt(a1);
    const hilfw_real v1 =
        -b->lambda_hat[1] * hilfw_copysign(r1, s1) - b->lambda_hat[2] * w - b->k1 * s1;
    z0 += dt * v0;
    z1 += dt * v1;
    b->lambda_hat[0] += dt * p0 * a0;
    b->lambda_hat[1] += dt * r1 * a1;
    b->lambda_hat[2] += dt * s1 * w;
    b->w = w + dt * sign_of(s1);
    b->z[0] = z0;
    b->z[1] = z1;
    if (b->reset_steps != 0 || b->has_lambda_max) {
        apply_policy(b, 3);
    }
    b->est[0] = z0;
    b->est[1] = b->rates ? v0 : z1;
    b->est[2] = v1;
}

/* One block: the "f - f != 0.0" check and the first-sample initialisation of step(). */
static bool block_step(hilfw_diff_block *b, hilfw_real f)
{
    if (!(f - f == HILFW_R(0.0))) {
        return false;
    }
    if (b->fresh) {
        b->z[0] = f;
        b->fresh = false;
    }
    switch (b->kind) {
    case HILFW_DIFF_ST:
        step_st(b, f);
        break;
    case HILFW_DIFF_ST_IMPLICIT:
        step_st_implicit(b, f);
        break;
    case HILFW_DIFF_LEVANT:
        step_levant(b, f);
        break;
    case HILFW_DIFF_2OD:
        step_2od(b, f);
        break;
    case HILFW_DIFF_N1OD:
        step_n1od(b, f);
        break;
    case HILFW_DIFF_N2OD:
        step_n2od(b, f);
        break;
    default:
        return false;
    }
    return true;
}

bool hilfw_diff_step(hilfw_diff *d, hilfw_real f)
{
    int i;
    if (d->cascade) {
        /* Cascade.step: the second block differentiates the first block's f' estimate for the
         * instant of this sample (its state before the step with explicit Euler). */
        hilfw_real d1_now;
        if (hilfw_diff_lead_is_dt(d)) {
            d1_now = d->first.est[1];
            if (!block_step(&d->first, f)) {
                return false;
            }
        } else {
            if (!block_step(&d->first, f)) {
                return false;
            }
            d1_now = d->first.est[1];
        }
        if (!block_step(&d->second, d1_now)) {
            return false;
        }
        d->out[0] = d->first.est[0];
        d->out[1] = d->first.est[1];
        d->out[2] = d->second.est[1];
        return true;
    }
    if (!block_step(&d->first, f)) {
        return false;
    }
    for (i = 0; i <= d->order; ++i) {
        d->out[i] = d->first.est[i];
    }
    return true;
}
