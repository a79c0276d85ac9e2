/* test_main.c - runs every unit test of the firmware and prints "N passed, N failed". */
#include <stdio.h>

#define HILFW_TEST_MAIN
#include "hilfw/real.h"
#include "hilfw_test.h"
#include "test_suites.h"

int main(void)
{
    printf("hilfw unit tests (%s precision)\n", HILFW_PRECISION_NAME);
    run_e2e_tests();
    run_frames_tests();
    run_control_tests();
    return hilfw_test_summary();
}
