"""hil.rt: clocks, the jitter logger and the supervisor, with numbers."""
import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from hil.errors import UserInputError
from hil.rt import jitter
from hil.rt.clocks import LockstepClock, RealtimeClock, make_clock
from hil.rt.states import FaultCode, State, Supervisor, WatchdogConfig

MS = 1_000_000


def test_lockstep_clock_is_simulated_time():
    c = make_clock("lockstep", 1e-3)
    assert c.start() == 0
    assert [c.wait() for _ in range(3)] == [MS, 2 * MS, 3 * MS]
    assert c.tick == 3 and c.missed == 0


def test_realtime_clock_absolute_deadlines_do_not_drift():
    c = RealtimeClock(2e-3, spin_s=2e-4)
    t0 = c.start()
    wakes = [c.wait() for _ in range(50)]
    # Every wake is at or after its own absolute deadline t0 + k*period.
    due = [t0 + (c.tick - 50 + k + 1) * c.period_ns for k in range(50)]
    assert all(w >= d for w, d in zip(wakes, due))
    # No accumulated drift: the last planned tick is exactly t0 + tick * period.
    assert c.planned_ns == t0 + c.tick * c.period_ns
    assert c.tick >= 50


def test_realtime_clock_skips_missed_ticks_instead_of_bursting():
    import time
    c = RealtimeClock(1e-3, spin_s=0.0)
    c.start()
    time.sleep(0.0105)  # overrun ~10 periods
    c.wait()
    assert c.tick >= 10 and c.missed >= 9
    w = c.wait()
    assert w >= c.planned_ns and c.planned_ns == c.t0_ns + c.tick * c.period_ns


def test_clock_bad_input():
    with pytest.raises(UserInputError, match="unknown clock 'wall'"):
        make_clock("wall", 1e-3)
    with pytest.raises(UserInputError, match="period"):
        make_clock("realtime", 0.0)
    with pytest.raises(UserInputError, match="spin"):
        RealtimeClock(1e-3, spin_s=2e-3)


def test_jitter_log_roundtrip_summary_and_csv(tmp_path):
    path = tmp_path / "j.npy"
    log = jitter.JitterLog(path, capacity=1000, period_s=1e-3)
    rng = np.random.default_rng(1)
    lat = rng.integers(0, 100_000, 500)
    for i in range(500):
        planned = i * MS
        log.record(i, i, planned, planned + int(lat[i]), 10_000 + i, planned + 50_000, 300_000,
                   i & 0xFF, 0, int(i % 100 == 0), 1)
    log.close()
    r = jitter.load(path)
    assert len(r) == 500 and list(r["cycle"][:3]) == [0, 1, 2]
    s = jitter.summarize(r, 1e-3)
    assert s["wake_latency_us"]["p50"] == pytest.approx(np.percentile(lat, 50) / 1e3)
    assert s["wake_latency_us"]["max"] == pytest.approx(lat.max() / 1e3)
    assert s["compute_us"]["max"] == pytest.approx(10.499)
    assert s["deadline_misses"] == 5
    assert s["period_us"]["n"] == 499
    csv_path = jitter.to_csv(r, tmp_path / "j.csv")
    lines = csv_path.read_text().splitlines()
    assert len(lines) == 501 and lines[0].startswith("cycle,tick,planned_ns")
    assert lines[2].split(",")[:3] == ["1", "1", str(MS)]


def test_jitter_log_ring_wraps_in_cycle_order(tmp_path):
    log = jitter.JitterLog(tmp_path / "r.npy", capacity=100, period_s=1e-3)
    for i in range(250):
        log.record(i, i, i * MS, i * MS, 0, 0, -1, -1, 0, 0, 1)
    log.close()
    r = jitter.load(tmp_path / "r.npy")
    assert list(r["cycle"]) == list(range(150, 250))


def test_jitter_log_survives_sigkill(tmp_path):
    """Records written before a SIGKILL are in the file: the kernel owns the mapped pages."""
    path = tmp_path / "k.npy"
    code = textwrap.dedent(f"""
        import os, signal, sys
        from hil.rt.jitter import JitterLog
        log = JitterLog({str(path)!r}, 10000, 1e-3)
        for i in range(1234):
            log.record(i, i, i, i + 7, 1, 2, 3, i & 255, 0, 0, 1)
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", code], timeout=60)
    assert proc.returncode == -signal.SIGKILL
    r = jitter.load(path)
    assert len(r) == 1234 and int(r["wake_ns"][-1]) == 1233 + 7


def test_jitter_load_bad_file(tmp_path):
    with pytest.raises(UserInputError, match="not found"):
        jitter.load(tmp_path / "none.npy")
    bad = tmp_path / "bad.npy"
    np.save(bad, np.zeros(3))
    with pytest.raises(UserInputError, match="unexpected record layout"):
        jitter.load(bad)


def _armed(**kw):
    s = Supervisor(WatchdogConfig(**kw))
    assert s.arm(0)
    return s


def test_supervisor_encoder_timeout_within_three_periods():
    s = _armed()
    last_seen = 11 * MS  # the cycle at tick 11 used the last encoder frame
    trips = []
    for k in range(11, 20):
        trips.append(s.check(k * MS, k, last_seen, k * MS, 0.0, 50e5, 50e5))
    first_fault = 11 + trips.index(False)
    assert s.state == State.FAULT and s.fault == FaultCode.ENCODER_TIMEOUT
    assert first_fault == 14  # the third cycle after the one that used the last frame
    assert s.events[-1].detail == 3000  # age in us


@pytest.mark.parametrize("pos, p1, code", [
    (0.2, 50e5, FaultCode.POSITION_IMPLAUSIBLE),
    (float("nan"), 50e5, FaultCode.POSITION_IMPLAUSIBLE),
    (0.0, 400e5, FaultCode.PRESSURE_IMPLAUSIBLE),
])
def test_supervisor_plausibility(pos, p1, code):
    s = _armed()
    assert not s.check(MS, 1, MS, MS, pos, p1, 50e5)
    assert s.fault == code and s.output(3.0, MS, 1) == 0.0


def test_supervisor_pressure_timeout_and_nonfinite_output():
    s = _armed(pressure_timeout_s=5e-3)
    assert s.check(5 * MS, 5, 5 * MS, 1 * MS, 0.0, 5e6, 5e6)
    assert not s.check(6 * MS, 6, 6 * MS, 1 * MS, 0.0, 5e6, 5e6)
    assert s.fault == FaultCode.PRESSURE_TIMEOUT
    s2 = _armed()
    assert s2.output(1.5, 0, 0) == 1.5
    assert s2.output(float("inf"), 0, 1) == 0.0 and s2.fault == FaultCode.NONFINITE_OUTPUT


def test_supervisor_deadline_misses_in_a_row():
    s = _armed(max_consecutive_misses=3)
    for late in (True, True, False, True, True):
        s.deadline(0, 0, late)
    assert s.state == State.RUN
    s.deadline(0, 0, True)
    assert s.state == State.FAULT and s.fault == FaultCode.DEADLINE_MISSES


def test_latched_fault_needs_rearm_and_auto_rearms_after_healthy_time():
    latched = _armed(recovery="latched")
    latched.trip(FaultCode.BENCH_FAULT, MS, 1)
    for k in range(2, 1000):
        latched.check(k * MS, k, k * MS, k * MS, 0.0, 5e6, 5e6)
    assert latched.state == State.FAULT
    assert latched.rearm(1000 * MS) and latched.state == State.RUN

    auto = _armed(recovery="auto", auto_rearm_s=0.05)
    auto.trip(FaultCode.BENCH_FAULT, MS, 1)
    k = 2
    while auto.state == State.FAULT and k < 1000:
        auto.check(k * MS, k, k * MS, k * MS, 0.0, 5e6, 5e6)
        k += 1
    assert auto.state == State.RUN
    assert (k - 1 - 2) * MS == pytest.approx(50 * MS, abs=MS)
    assert [e.new for e in auto.events] == [State.RUN, State.FAULT, State.RUN]


def test_stop_is_final():
    s = _armed()
    s.stop(MS)
    assert not s.trip(FaultCode.ENCODER_TIMEOUT, 2 * MS)
    assert not s.rearm(3 * MS) and s.state == State.STOPPED and not s.active


def test_realtime_helper_reports_what_was_granted():
    """In a child process (the scheduler change must not leak into the test run)."""
    code = textwrap.dedent("""
        import gc, json, os
        from hil.rt.sched import apply_realtime
        r = apply_realtime(priority=10, cpus={0}, lock_memory=True, freeze_gc=True)
        r["_policy"] = os.sched_getscheduler(0) == os.SCHED_FIFO
        r["_affinity"] = sorted(os.sched_getaffinity(0))
        r["_gc_enabled"] = gc.isenabled()
        print(json.dumps(r))
    """)
    import json
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    r = json.loads(out.stdout)
    assert set(r) >= {"sched_fifo", "affinity", "mlockall", "gc_frozen", "timer_slack"}
    assert r["sched_fifo"]["granted"] == r["_policy"]  # the report tells the truth
    assert r["affinity"]["granted"] == (r["_affinity"] == [0])
    assert r["gc_frozen"]["granted"] and r["_gc_enabled"] is False
    if os.geteuid() == 0:  # root may do all of it (unprivileged: depends on rlimits)
        assert r["sched_fifo"]["granted"] and r["mlockall"]["granted"]
