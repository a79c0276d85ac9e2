/*
 * hilfw/differentiators.h - the online sliding-mode differentiators of hil/differentiators/, in C.
 *
 * Same algorithms, same explicit-Euler update order, same pow/sqrt/copysign choices as the
 * Python, so that in double precision the outputs agree to the last bit or so (the back-to-back
 * tests ask 1e-12 relative). See hil/differentiators/levant.py and dynamic.py for the equations
 * and the step order; each step function below names the Python method it mirrors.
 *
 *   ST        super-twisting, Levant n = 1 (eq. 4); explicit or implicit Euler
 *   LEVANT    Levant's recursive form, order 1..5 (eq. 2); 1 -> ST code, 2 -> 2OD code
 *   2OD       Levant n = 2 (eq. 5)
 *   N1OD      dynamic gains, 1st order (eq. 6-9, eq. 9 corrected)
 *   N2OD      dynamic gains, 2nd order (eq. 29-31)
 *   cascades  two ST or two N1OD blocks in series (Table I)
 *
 * Output modes (the Python ``output`` keyword): "state" returns (z_0, z_1, ...), "rate" returns
 * (z_0, v_0, v_1, ...), the right-hand sides of the step (implicit ST: (z_0 - z_0,old) / dt).
 * The init functions set Python's default of each algorithm (rate for N1OD/N2OD, state for the
 * Levant family); hilfw_diff_set_output() changes it.
 *
 * No allocation: a hilfw_diff is a plain struct, initialised by one of the init functions
 * (settings as doubles, checked: false on a bad setting).
 */
#ifndef HILFW_DIFFERENTIATORS_H
#define HILFW_DIFFERENTIATORS_H

#include <stdbool.h>
#include <stdint.h>

#include "hilfw/real.h"

#define HILFW_LEVANT_MAX_ORDER 5

typedef enum {
    HILFW_DIFF_ST = 0,
    HILFW_DIFF_ST_IMPLICIT = 1,
    HILFW_DIFF_LEVANT = 2, /* order 3..5: the generic loop */
    HILFW_DIFF_2OD = 3,
    HILFW_DIFF_N1OD = 4,
    HILFW_DIFF_N2OD = 5
} hilfw_diff_kind;

/** One differentiator block (what a Python Differentiator object holds). */
typedef struct {
    hilfw_diff_kind kind;
    int order;
    bool fresh;             /* the next sample initialises z[0] (the paper's z0(0) = f(0)) */
    hilfw_real dt;          /* s */
    hilfw_real z[HILFW_LEVANT_MAX_ORDER + 1]; /* states z_0..z_n (N2OD: z_0, z_1 only) */
    bool rates;             /* output = (z_0, v_0, ...) rates; false: the states */
    hilfw_real est[HILFW_LEVANT_MAX_ORDER + 1]; /* what the block's step returned (estimates) */
    /* Levant family */
    hilfw_real lambdas[HILFW_LEVANT_MAX_ORDER + 1];
    /* dynamic gains (N1OD: 2, N2OD: 3) */
    hilfw_real k0, k1;      /* 1/s */
    hilfw_real w;           /* N2OD: integral of sign(s1) */
    hilfw_real lambda_hat[3];
    hilfw_real lambda_init[3];
    hilfw_real lambda_max[3];
    bool has_lambda_max;
    int32_t reset_steps;    /* 0: no periodic reset */
    int32_t countdown;
    uint32_t n_gain_resets;
} hilfw_diff_block;

/** A differentiator: one block, or two in cascade (order 2 from two order-1 blocks). */
typedef struct {
    hilfw_diff_block first;
    hilfw_diff_block second;
    bool cascade;
    int order;                            /* highest derivative estimated */
    hilfw_real out[HILFW_LEVANT_MAX_ORDER + 1]; /* latest estimates (what step returned) */
} hilfw_diff;

/* Initialisation. Gains >= 0 and finite, dt > 0; false on a bad setting. */
bool hilfw_diff_init_st(hilfw_diff *d, double dt, double lambda0, double lambda1, bool implicit);
bool hilfw_diff_init_levant(hilfw_diff *d, double dt, int order, const double *lambdas);
bool hilfw_diff_init_2od(hilfw_diff *d, double dt, double lambda0, double lambda1, double lambda2);
/* lambda_init: NULL for zeros; reset_period <= 0: off; lambda_max: NULL for no cap. */
bool hilfw_diff_init_n1od(hilfw_diff *d, double dt, double k0, const double *lambda_init,
                          double reset_period, const double *lambda_max);
bool hilfw_diff_init_n2od(hilfw_diff *d, double dt, double k0, double k1,
                          const double *lambda_init, double reset_period,
                          const double *lambda_max);
/* A cascade of two initialised order-1 differentiators (same dt and lead). */
bool hilfw_diff_init_cascade(hilfw_diff *d, const hilfw_diff *first, const hilfw_diff *second);

/** Output mode: rates (true) or states (false); resets the differentiator. */
void hilfw_diff_set_output(hilfw_diff *d, bool rates);

/** Start again (Differentiator.reset() without arguments). */
void hilfw_diff_reset(hilfw_diff *d);

/** Start again from given estimates (f, f', ..., f^(order)): order + 1 values. */
void hilfw_diff_reset_to(hilfw_diff *d, const hilfw_real *initial);

/**
 * Consume one sample f and write the estimates (f, ..., f^(order)) to d->out.
 * Returns false, with the state untouched, if f is not finite (Python raises
 * NonFiniteSampleError there).
 */
bool hilfw_diff_step(hilfw_diff *d, hilfw_real f);

/** True if the estimates belong to t_k + dt (explicit Euler), false for t_k (implicit). */
bool hilfw_diff_lead_is_dt(const hilfw_diff *d);

#endif /* HILFW_DIFFERENTIATORS_H */
