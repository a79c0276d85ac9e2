"""Helpers for the VM tests: run one guest script per boot and collect its JSON result."""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT / "tools") not in sys.path:
    sys.path.insert(0, str(ROOT / "tools"))
import vcan_vm  # noqa: E402

GUEST_DIR = Path(__file__).resolve().parent / "guest"
#: One entry per boot of this session (for the timing summary printed by conftest.py).
BOOTS: list[dict] = []


def require_vm() -> bool:
    """True if a VM that cannot boot must fail the test run (CI) rather than skip."""
    return os.environ.get("HIL_REQUIRE_VM", "") not in ("", "0")


def prepare_or_skip():
    """The prepared kernel + initramfs; skips (or fails under HIL_REQUIRE_VM=1) if unavailable."""
    try:
        return vcan_vm.prepare(log=lambda line: print(line, file=sys.stderr))
    except vcan_vm.VMUnavailable as exc:
        if require_vm():
            pytest.fail(f"HIL_REQUIRE_VM=1 but the VM cannot be booted: {exc}")
        pytest.skip(f"cannot boot the vcan VM here: {exc}")


def run_guest_script(name: str, out_dir: Path, *args: str, timeout: float = 400.0,
                     env: dict | None = None) -> tuple[dict, "vcan_vm.VMResult"]:
    """Boot once, run ``tests/vm/guest/<name>`` with this Python, return its JSON result.

    The script gets the path of its JSON output as its first argument, then ``args``. A boot that
    fails, or a script that writes no JSON, fails the caller with everything the guest printed.
    """
    prepare_or_skip()
    out_dir.mkdir(parents=True, exist_ok=True)
    result_file = out_dir / (Path(name).stem + ".json")
    t0 = time.monotonic()
    result = vcan_vm.run([sys.executable, str(GUEST_DIR / name), str(result_file), *args],
                         cwd=ROOT, timeout=timeout, env=env)
    BOOTS.append({"script": name, "wall_s": round(time.monotonic() - t0, 1),
                  "boot_s": result.boot_s, "command_s": result.command_s})
    if not result_file.is_file():
        pytest.fail(f"guest script {name} wrote no result:\n{result.describe()}")
    data = json.loads(result_file.read_text())
    data["_vm"] = {"returncode": result.returncode, "boot_s": result.boot_s,
                   "command_s": result.command_s, "wall_s": result.wall_s,
                   "stderr": result.stderr[-4000:]}
    return data, result
