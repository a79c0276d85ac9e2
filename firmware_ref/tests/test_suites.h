/* test_suites.h - one run_*_tests() per module under test. */
#ifndef HILFW_TEST_SUITES_H
#define HILFW_TEST_SUITES_H

void run_e2e_tests(void);
void run_frames_tests(void);
void run_control_tests(void);

#endif
