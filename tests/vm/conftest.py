"""Fixtures for the tests that boot a real Linux kernel with vcan under QEMU (tools/vcan_vm.py).

Each test module runs one guest script (``tests/vm/guest/``) in one boot (a boot costs ~7 s of
wall time, and every Python start-up in the guest several seconds under TCG); the script writes a
JSON of measurements to a shared folder and the module's tests assert on it.

When the VM cannot be booted here (no QEMU and no apt, not root) the tests skip with the reason;
with ``HIL_REQUIRE_VM=1`` (set by ``.ci/run``) they fail instead. The time the VM tests took is
printed at the end of the session.
"""
from __future__ import annotations

import pytest

import vmtools

_durations: dict[str, float] = {}


def pytest_collection_modifyitems(items):
    for item in items:
        if "tests/vm/" in item.nodeid.replace("\\", "/"):
            item.add_marker(pytest.mark.vm)
            item.add_marker(pytest.mark.slow)


def pytest_runtest_logreport(report):
    if "tests/vm/" in report.nodeid.replace("\\", "/"):
        _durations[report.nodeid] = _durations.get(report.nodeid, 0.0) + report.duration


def pytest_terminal_summary(terminalreporter):
    if not _durations:
        return
    total = sum(_durations.values())
    terminalreporter.write_sep("-", f"VM tests: {len(_durations)} tests, {total:.1f} s, "
                                    f"{len(vmtools.BOOTS)} guest-script boots")
    for boot in vmtools.BOOTS:
        terminalreporter.write_line(
            f"  {boot['script']}: wall {boot['wall_s']} s, guest boot {boot['boot_s']} s, "
            f"guest script {boot['command_s']} s")
