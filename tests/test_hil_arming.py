"""Arming timeout of the control node: a FAULT before the first arming must not run forever.

Lockstep over python-can's virtual bus (deterministic), with the real BenchNode and ControlNode.
"""
import threading

import can
import numpy as np

from bench_sim.faults import Scenario, parse_fault_flag
from bench_sim.params import load_bench_params
from bench_sim.process import BenchNode, BenchOptions
from hil.node.control_node import CONTROL_RECORD, ControlNode, ControlOptions
from hil.control.config import load_controller_config
from hil.control.controller import Controller
from hil.can.frames import load_codecs
from hil.rt.clocks import make_clock
from hil.rt.mapped import load_records
from hil.rt.states import State, Supervisor, WatchdogConfig

CODECS = load_codecs()
PARAMS = load_bench_params()
CFG = load_controller_config()


def run_node(tmp_path, faults, wall_limit_s=60.0, **options):
    """A lockstep run; the node is stopped from outside after ``wall_limit_s`` (a hang guard)."""
    ctrl = Controller.from_config(CFG, PARAMS)
    scen = Scenario(tuple(parse_fault_flag(f, i) for i, f in enumerate(faults, 1)))
    bus_b = can.Bus(interface="virtual", channel="arm" + str(tmp_path))
    bus_c = can.Bus(interface="virtual", channel="arm" + str(tmp_path))
    bench = BenchNode(bus_b, CODECS, PARAMS, make_clock("lockstep", PARAMS.period), scen,
                      BenchOptions(record_path=tmp_path / "bench.npy", lockstep_timeout_s=2.0))
    node = ControlNode(bus_c, CODECS, ctrl, make_clock("lockstep", 1e-3),
                       Supervisor(WatchdogConfig()),
                       ControlOptions(signals_path=tmp_path / "control.npy", **options))
    guard = threading.Timer(wall_limit_s, node.stop_event.set)
    guard.start()
    th = threading.Thread(target=bench.run)
    th.start()
    try:
        summary = node.run()
    finally:
        guard.cancel()
        bench.stop_event.set()
        th.join(timeout=20)
        bus_b.shutdown()
        bus_c.shutdown()
    return summary, load_records(tmp_path / "control.npy", CONTROL_RECORD)


def test_fault_before_arming_ends_at_the_arm_timeout(tmp_path):
    """A bench FAULT from t = 0 trips BENCH_FAULT in INIT (latched); the node must stop with an
    error naming the FAULT once the arming timeout has passed, not run until stopped."""
    summary, control = run_node(tmp_path, ["bench_fault,start_s=0.0,duration_s=100"],
                                duration_s=1.0, arm_after=20, arm_timeout_s=0.3)
    events = summary["supervisor"]["events"]
    assert events[0]["from"] == "INIT" and events[0]["to"] == "FAULT"
    assert events[0]["fault"] == "BENCH_FAULT"
    assert not any(e["to"] == "RUN" for e in events)
    err = summary["error"] or ""
    assert "not armed within the arming timeout" in err and "FAULT before arming" in err
    assert "BENCH_FAULT at 0.001 s: bench emergency frame (code 5)" in err
    # what held the FAULT: the bench heartbeat, still reporting FAULT (every 0.1 s)
    assert summary["supervisor"]["held_by"] == "BENCH_FAULT"
    assert 0.19 < summary["supervisor"]["held_s"] <= 0.301
    assert "still FAULT, BENCH_FAULT last at" in err
    # Stopped by the timeout (simulated time just past 0.3 s), not by the hang guard.
    assert summary["state"] == "STOPPED"
    t_last = control["t"][-1]
    assert 0.3 < t_last <= 0.302
    assert np.all(control["u"] == 0.0) and np.all(control["state"] != State.RUN)
    assert summary["last_command_v"] == 0.0 and summary["last_enable"] == 0


def test_never_plausible_still_ends_at_the_arm_timeout(tmp_path):
    """INIT without arming (arm=False): the same timeout, with its own reason."""
    summary, control = run_node(tmp_path, [], duration_s=1.0, arm=False, arm_timeout_s=0.2)
    assert "arming not requested" in (summary["error"] or "")
    assert 0.2 < control["t"][-1] <= 0.202
    assert np.all(control["state"] == State.INIT)


def test_armed_run_is_not_ended_by_the_arm_timeout(tmp_path):
    """Once armed, a later FAULT is the watchdog's business, not the arming timeout's."""
    summary, control = run_node(tmp_path, ["bench_fault,start_s=0.25,duration_s=100"],
                                duration_s=0.5, arm_after=20, arm_timeout_s=0.1)
    assert summary["error"] is None
    assert summary["supervisor"]["fault"] == "BENCH_FAULT"
    # Ran for the full 0.5 s after arming (about 20 cycles in), past the 0.1 s arming timeout.
    assert control["t"][-1] > 0.5
