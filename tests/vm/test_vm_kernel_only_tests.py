"""The host tests that need a kernel with SocketCAN, run for real inside the VM on vcan0.

On this host kernel (no AF_CAN) tests/test_buses.py skips its socketcan round trip (kernel
filters, raised receive buffer) and `hil vcan up`; here they run in the guest, as root, and must
pass, not skip. One boot.
"""
from __future__ import annotations

import re
import sys
import time

from vmtools import BOOTS, ROOT, prepare_or_skip, vcan_vm

KERNEL_TESTS = ["tests/test_buses.py::test_socketcan_round_trip_with_kernel_filters_and_receive_buffer",
                "tests/test_buses.py::test_vcan_up_creates_an_interface_where_the_kernel_allows"]


def test_socketcan_only_host_tests_pass_on_the_real_kernel():
    prepare_or_skip()
    t0 = time.monotonic()
    result = vcan_vm.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider",
                          *KERNEL_TESTS], cwd=ROOT, timeout=400)
    BOOTS.append({"script": "pytest (socketcan-only host tests)",
                  "wall_s": round(time.monotonic() - t0, 1), "boot_s": result.boot_s,
                  "command_s": result.command_s})
    assert result.returncode == 0, result.describe()
    summary = re.search(r"(\d+) passed", result.stdout)
    assert summary and int(summary.group(1)) == len(KERNEL_TESTS), result.stdout
    assert "skipped" not in result.stdout, result.stdout
