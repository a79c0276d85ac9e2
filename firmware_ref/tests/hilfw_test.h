/*
 * hilfw_test.h - a minimal single-header test runner for the firmware's unit tests.
 *
 *   HILFW_TEST(name) { HILFW_CHECK(x == 1); HILFW_CHECK_CLOSE(a, b, 1e-12); }
 *   int main(void) { HILFW_RUN(name); return hilfw_test_summary(); }
 *
 * A check that fails prints file:line and the expression, and marks the running test failed;
 * the test goes on so one run shows every failure. hilfw_test_summary() prints the plain line
 * "N passed, N failed" and returns the process exit status (0 only if nothing failed).
 */
#ifndef HILFW_TEST_H
#define HILFW_TEST_H

#include <math.h>
#include <stdio.h>

/* Defined once, in the file that defines HILFW_TEST_MAIN before including this header. */
extern int hilfw_test_passed;
extern int hilfw_test_failed;
extern int hilfw_test_current_failed;
extern const char *hilfw_test_current_name;
int hilfw_test_summary(void);

#ifdef HILFW_TEST_MAIN
int hilfw_test_passed;
int hilfw_test_failed;
int hilfw_test_current_failed;
const char *hilfw_test_current_name = "";

int hilfw_test_summary(void)
{
    printf("%d passed, %d failed\n", hilfw_test_passed, hilfw_test_failed);
    return hilfw_test_failed == 0 ? 0 : 1;
}
#endif

#define HILFW_TEST(name) static void name(void)

#define HILFW_CHECK(cond)                                                                   \
    do {                                                                                    \
        if (!(cond)) {                                                                      \
            printf("FAIL %s: %s:%d: %s\n", hilfw_test_current_name, __FILE__, __LINE__, #cond); \
            hilfw_test_current_failed = 1;                                                  \
        }                                                                                   \
    } while (0)

/* |a - b| <= tol * max(1, |b|): relative for large values, absolute near zero. */
#define HILFW_CHECK_CLOSE(a, b, tol)                                                        \
    do {                                                                                    \
        double hilfw_a_ = (double)(a), hilfw_b_ = (double)(b);                              \
        double hilfw_scale_ = fabs(hilfw_b_) > 1.0 ? fabs(hilfw_b_) : 1.0;                  \
        if (!(fabs(hilfw_a_ - hilfw_b_) <= (tol) * hilfw_scale_)) {                         \
            printf("FAIL %s: %s:%d: %s = %.17g, expected %s = %.17g (tol %g)\n",            \
                   hilfw_test_current_name, __FILE__, __LINE__, #a, hilfw_a_, #b, hilfw_b_, \
                   (double)(tol));                                                          \
            hilfw_test_current_failed = 1;                                                  \
        }                                                                                   \
    } while (0)

#define HILFW_RUN(name)                                                                     \
    do {                                                                                    \
        hilfw_test_current_name = #name;                                                    \
        hilfw_test_current_failed = 0;                                                      \
        name();                                                                             \
        if (hilfw_test_current_failed) {                                                    \
            hilfw_test_failed++;                                                            \
        } else {                                                                            \
            hilfw_test_passed++;                                                            \
        }                                                                                   \
    } while (0)

#endif /* HILFW_TEST_H */
