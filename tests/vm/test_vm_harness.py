"""tools/vcan_vm.py itself: exit codes, output capture, cwd/env passing, timeout, skip-vs-fail."""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

import vmtools
from vmtools import vcan_vm


def test_static_busybox_is_recognised_and_python_is_not():
    busybox = vcan_vm._busybox()
    if busybox is None:
        pytest.skip("no static busybox on this host")
    assert vcan_vm._is_static_elf(busybox)
    assert not vcan_vm._is_static_elf(Path(sys.executable).resolve())
    assert not vcan_vm._is_static_elf(Path(__file__))


def test_guest_env_forwards_hil_variables_and_rejects_bad_names(monkeypatch):
    monkeypatch.setenv("HIL_SOMETHING", "a b 'c'")
    monkeypatch.setenv("UNRELATED_SECRETISH", "x")
    env = vcan_vm._guest_env({"EXTRA": "1"})
    assert env["HIL_SOMETHING"] == "a b 'c'"
    assert env["EXTRA"] == "1"
    assert "UNRELATED_SECRETISH" not in env
    with pytest.raises(ValueError, match="not valid"):
        vcan_vm._guest_env({"BAD-NAME": "1"})


def test_unavailable_vm_skips_normally_and_fails_under_hil_require_vm(monkeypatch):
    def broken(**_):
        raise vcan_vm.VMUnavailable("no qemu (test)")

    monkeypatch.setattr(vcan_vm, "prepare", broken)
    monkeypatch.delenv("HIL_REQUIRE_VM", raising=False)
    with pytest.raises(pytest.skip.Exception, match="no qemu"):
        vmtools.prepare_or_skip()
    monkeypatch.setenv("HIL_REQUIRE_VM", "1")
    with pytest.raises(pytest.fail.Exception, match="HIL_REQUIRE_VM=1.*no qemu"):
        vmtools.prepare_or_skip()


def test_bad_kernel_package_override_is_reported(monkeypatch, tmp_path):
    if shutil.which("apt-cache") is None:
        pytest.skip("no apt-cache")
    monkeypatch.setenv("HIL_VM_CACHE", str(tmp_path))
    monkeypatch.setenv("HIL_VM_KERNEL_PACKAGE", "linux-image-everything")
    with pytest.raises(vcan_vm.VMUnavailable, match="HIL_VM_KERNEL_PACKAGE"):
        vcan_vm._ensure_kernel(tmp_path)


def test_command_output_exit_code_cwd_and_env_cross_the_vm(tmp_path):
    vmtools.prepare_or_skip()
    (tmp_path / "marker").write_text("from the host\n")
    result = vcan_vm.run("pwd; cat marker; echo \"$HIL_PROBE\"; echo to-stderr >&2; "
                         "echo written-in-guest > out.txt; exit 3",
                         cwd=tmp_path, env={"HIL_PROBE": "it's here"}, timeout=120)
    assert result.returncode == 3, result.describe()
    assert not result.timed_out
    assert result.stdout.splitlines() == [str(tmp_path), "from the host", "it's here"]
    assert result.stderr.strip() == "to-stderr"
    assert (tmp_path / "out.txt").read_text() == "written-in-guest\n"
    assert 0.5 < result.boot_s < 60
    assert "Power down" in result.console


def test_overrunning_guest_is_killed_at_the_timeout():
    vmtools.prepare_or_skip()
    result = vcan_vm.run("sleep 600", timeout=3.0)
    assert result.timed_out
    assert result.returncode is None
    assert 3.0 <= result.wall_s < 10.0
