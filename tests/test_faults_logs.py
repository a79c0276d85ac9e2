"""A run stopped by SIGINT, SIGTERM or an exception leaves logs that parse to the last frame sent.

How the logs are written so that this holds (hil/run/orchestrate.py, hil/rt/jitter.py, hil/rt/mapped.py):

* the jitter log and the signal/bench records are memory-mapped ``.npy`` files, preallocated;
  each record's ``valid`` byte is written last, and the kernel owns the dirty pages, so every
  completed record survives even a SIGKILL of the node (see tests of the kill cases in
  tests/test_faults_matrix.py);
* the frame log (candump format) is written by python-can's ``can.Logger`` in the launcher, on
  its own bus connection; SIGINT/SIGTERM set a flag, the nodes are stopped (controller first: its
  last command is 0 V), and the logger is stopped (flushed, closed) in a ``finally``, so the file
  ends with the last frame on the bus, on a complete line.

Each test checks: the frame log parses with no bad or truncated line; it holds every valve
command the controller counted as sent, and every frame the bench counted; its last valve
command is the controller's final 0 V / Enable 0; the jitter log holds every cycle.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil.can import buses

ROOT = Path(__file__).resolve().parents[1]


def _running(run_dir: Path, cycles: int) -> bool:
    path = run_dir / "control.npy"
    if not path.exists():
        return False
    try:
        a = np.load(path, mmap_mode="r")
        return int(np.count_nonzero((a["valid"] == 1) & (a["state"] == 1))) >= cycles
    except (ValueError, OSError, EOFError):   # EOFError: the file exists, its header not yet
        return False


def check_logs_complete(run_dir: Path, *, with_summaries: bool = True) -> dict:
    """Assert the run folder's logs are complete; returns the controller's summary (or {})."""
    from hil.can.frames import load_codecs
    from hil.report.logs import read_log
    from hil.rt import jitter

    codecs = load_codecs()
    log = read_log(run_dir / "frames.log")
    bad = {k: v for k, v in log.issue_counts.items() if v and k != "backwards"}
    assert bad == {}, f"frame log has bad lines: {log.issues[:5]}"
    cmd = np.flatnonzero(log.can_id == codecs.valve_command.frame_id)
    last = bytes(log.data[cmd[-1]].tolist())
    voltage, enable, _echo, _counter = codecs.valve_command.unpack(last)
    assert (voltage, enable) == (0.0, 0), "the last command in the log is not the final 0 V"
    records = jitter.load(run_dir / "jitter.npy")
    assert np.array_equal(records["cycle"], np.arange(len(records)))
    # One command per cycle, plus the final 0 V one sent when the node stops.
    assert len(cmd) == len(records) + 1, (len(cmd), len(records))
    if not with_summaries:
        return {}
    control = json.loads((run_dir / "control.json").read_text())
    assert len(cmd) == control["commands_sent"], (len(cmd), control["commands_sent"])
    assert (control["last_command_v"], control["last_enable"]) == (0.0, 0)
    assert len(records) == control["cycles"]
    bench = json.loads((run_dir / "bench.json").read_text())
    for name, sent in bench["frames_sent"].items():
        frame_id = getattr(codecs, "".join("_" + c.lower() if c.isupper() else c
                                           for c in name).lstrip("_")).frame_id
        assert int(np.count_nonzero(log.can_id == frame_id)) == sent, name
    return control


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_mid_run_leaves_complete_logs(tmp_path, sig):
    ok, reason = buses.netns_available()
    plan = buses.select_bus()
    if plan.needs_netns and not ok:
        pytest.skip(f"no bus shared between processes here: {reason}")
    run_dir = tmp_path / "run"
    # --rt (SCHED_FIFO where granted): the test is about the logs a signal leaves, and a loaded
    # machine must not keep the controller from arming (without --rt it stalls: docs/hil.md).
    proc = subprocess.Popen([sys.executable, "-m", "hil", "run", "--clock", "realtime", "--rt",
                             "--duration", "30", "--out", str(run_dir), "--json"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not _running(run_dir, 300) and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.02)
        assert _running(run_dir, 300), "the run never got going"
        # The launcher re-executed itself in a namespace with exec: same pid.
        os.kill(proc.pid, sig)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err[-2000:]  # interrupted: exit 130, no verdict
    summary = json.loads(out)
    assert summary["run"].get("stopped_by_signal") is True
    assert summary["verdict"]["result"] == "interrupted"
    control = check_logs_complete(run_dir)
    assert control["state"] == "STOPPED"
    assert 300 <= control["cycles"] < 30_000  # stopped early, well before the 30 s


class _Boom(RuntimeError):
    pass


@pytest.mark.slow
def test_exception_in_the_controller_leaves_complete_logs(tmp_path, monkeypatch):
    """The control step raises mid-run (a bug in a user's controller): logs still complete.

    In one process on python-can's virtual bus (the launcher runs both nodes as threads there),
    so the exception can be injected into the real controller object.
    """
    from hil.control import controller as controller_module
    from hil.run import run_hil

    real_step = controller_module.Controller.step
    calls = {"n": 0}

    def failing_step(self, *args):
        calls["n"] += 1
        if calls["n"] == 400:
            raise _Boom("injected failure in the control step")
        return real_step(self, *args)

    monkeypatch.setattr(controller_module.Controller, "step", failing_step)
    plan = buses.select_bus("virtual", "faults-exception-test")
    thread_errors = []
    monkeypatch.setattr("threading.excepthook", lambda args: thread_errors.append(args.exc_type))
    result = run_hil(clock="lockstep", duration=1.0, out_dir=tmp_path / "run", plan=plan,
                     echo=lambda *_: None)
    assert thread_errors == [_Boom], thread_errors
    run_dir = result.run_dir
    check_logs_complete(run_dir, with_summaries=False)
    assert calls["n"] == 400
    # The node's JSON summary is written too, with the reason, before the exception goes on.
    summary = json.loads((run_dir / "control.json").read_text())
    assert summary["state"] == "STOPPED"
    assert "_Boom: injected failure in the control step" in summary["error"]
    assert summary["last_command_v"] == 0.0 and summary["last_enable"] == 0
