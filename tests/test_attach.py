"""`hil run --bus-only` + `hil attach`: nodes started separately on the fallback bus of a private
network namespace. Needs root (namespaces); skipped otherwise unless HIL_REQUIRE_NETNS=1."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from hil.can.buses import netns_available
from hil.can.frames import load_codecs
from hil.procs import start_time

pytestmark = [pytest.mark.netns, pytest.mark.slow]

_ok, _why = netns_available()
if not _ok:
    if os.environ.get("HIL_REQUIRE_NETNS") == "1":
        raise RuntimeError(f"HIL_REQUIRE_NETNS=1 but no private network namespace: {_why}")
    pytest.skip(f"no private network namespace: {_why}", allow_module_level=True)

ROOT = Path(__file__).resolve().parents[1]
HIL = [sys.executable, "-m", "hil"]
CODECS = load_codecs()


def _env():
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("HIL_NETNS", None)
    for key in ("CAN_INTERFACE", "CAN_CHANNEL"):
        env.pop(key, None)
    return env


def _wait_for(path: Path, proc, timeout=120.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        if path.exists():
            try:
                data = json.loads(path.read_text())
            except ValueError:
                data = None
            if data:
                return data
        time.sleep(0.1)
    raise AssertionError(f"{path} did not appear (bus-only exit code {proc.poll()})")


def test_bench_and_controller_started_separately_in_a_bus_only_namespace(tmp_path):
    out = tmp_path / "bus"
    bus = subprocess.Popen(HIL + ["run", "--bus-only", "--out", str(out)], cwd=ROOT, env=_env(),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    bench = None
    try:
        record = _wait_for(out / "run.json", bus)
        pid = record["netns_pid"]
        assert record["bus_only"] and pid == bus.pid  # the re-executed launcher is the pid
        assert os.readlink(f"/proc/{pid}/ns/net") != os.readlink("/proc/self/ns/net")
        # The nodes, each by hand, through hil attach, with no bus flags (CAN_INTERFACE).
        bench = subprocess.Popen(HIL + ["attach", str(out), "--", *HIL, "bench", "--clock",
                                        "lockstep", "--json"], cwd=ROOT, env=_env(),
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        control = subprocess.run(HIL + ["attach", str(out), "--", *HIL, "control", "--clock",
                                        "lockstep", "--duration", "1.5", "--out",
                                        str(tmp_path / "ctl"), "--json"],
                                 cwd=ROOT, env=_env(), capture_output=True, text=True,
                                 timeout=300)
        assert control.returncode == 0, control.stderr[-3000:]
        result = json.loads(control.stdout)
        assert result["state"] == "STOPPED" and result["verdict"]["result"] == "pass"
        assert result["cycles"] > 1500 and result["last_command_v"] == 0.0
        bench.send_signal(signal.SIGTERM)  # nsenter exec'd it: the pid is the bench's
        b_out, b_err = bench.communicate(timeout=60)
        assert bench.returncode == 0, b_err[-2000:]
        assert json.loads(b_out)["valve_command_frames"]["accepted"] == result["commands_sent"]
    finally:
        if bench is not None and bench.poll() is None:
            bench.kill()
            bench.communicate()
        if bus.poll() is None:
            bus.send_signal(signal.SIGINT)
        _, err = bus.communicate(timeout=60)
    assert bus.returncode == 0, err[-2000:]  # SIGINT is how a bus-only run ends
    assert "Traceback" not in err
    assert start_time(pid) is None  # the namespace's process is gone
    # The bus-only run logged what the two attached nodes said to each other.
    commands = sum(1 for m in can.LogReader(str(out / "frames.log"))
                   if m.arbitration_id == CODECS.valve_command.frame_id)
    assert commands == result["commands_sent"]
    # ... holding its frames while the lockstep nodes ran (their heartbeats' flag), none lost
    ended = json.loads((out / "run.json").read_text())
    assert ended["frame_log_lockstep_holds"] >= 1 and ended["frame_log_late"] == 0
    # Attaching to the ended run is bad input, naming why.
    p = subprocess.run(HIL + ["attach", str(out), "--", "true"], cwd=ROOT, env=_env(),
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "the run is not running any more" in p.stderr


def test_attach_refuses_a_folder_without_a_namespace(tmp_path):
    (tmp_path / "run.json").write_text(json.dumps({"bus": {"interface": "socketcan",
                                                          "channel": "vcan0"},
                                                  "netns_pid": None}))
    p = subprocess.run(HIL + ["attach", str(tmp_path), "--", "true"], cwd=ROOT, env=_env(),
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert "used socketcan:vcan0 without a private network namespace" in p.stderr
    p = subprocess.run(HIL + ["attach", str(tmp_path / "nope"), "--", "true"], cwd=ROOT,
                       env=_env(), capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "not a run folder (no run.json)" in p.stderr
