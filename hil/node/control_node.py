"""The 1 ms control process: E2E-checked sensor frames in, backstepping command out, on any bus.

One cycle (realtime clock: woken at an absolute deadline; lockstep: woken by the bench's
ChamberPressures frame of the step)::

    drain the bus (Dispatcher + FrameGuards: rejects counted by reason)
    -> supervisor.check (encoder/pressure timeouts, plausibility, soft limits, bench faults)
    -> controller.step(t, y, p1, p2)   (differentiator + law; N2OD by default) if RUN, else 0 V
    -> supervisor.output (non-finite -> FAULT) -> pack ValveCommand -> bus.send
    -> jitter record, signal record (memory-mapped .npy files), heartbeat when due

States INIT -> RUN -> FAULT -> STOPPED (:mod:`hil.rt.states`). In every state but RUN the command
is 0 V with ``Enable = 0`` (spool centred). Arming: after ``arm_after`` consecutive cycles with
fresh, plausible sensor frames the controller arms by itself on a simulator bus; on a physical
interface it needs ``arm=True`` (``hil control --arm``). When armed away from the reference's
start position it ramps in (a smooth step over ``ramp_in_s``) before the trajectory starts.
Soft stroke limits (``soft_limit_m``) trip ``SOFT_LIMIT`` before the end stops; a tracking error
beyond ``max_tracking_error_m`` ([watchdog]) trips ``TRACKING_ERROR``.

The loop never allocates what it can preallocate: the outgoing ``can.Message`` objects are
reused, records are stores into preallocated memory maps, there is no ``logging`` and no lock.
What python-can allocates per received frame (a ``can.Message``) cannot be avoided from Python.
"""
from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from hil.can.frames import FrameCodecs
from hil.can.guard import Dispatcher, FrameGuard
from hil.rt.busio import CommandSender, pending_reader
from hil.rt.clocks import Clock
from hil.rt.jitter import JitterLog, summarize
from hil.rt.mapped import MappedRecords
from hil.rt.states import FaultCode, State, Supervisor

__all__ = ["ControlNode", "ControlOptions", "CONTROL_RECORD", "RampIn", "FLAG_ARMED",
           "FLAG_FIRMWARE", "FLAG_LOCKSTEP", "FLAG_PHYSICAL"]

#: Realtime: a command sent later than this before the bench's actuation instant is taken as
#: late (the bus and the bench's receive path), s.
LATE_MARGIN_S = 50e-6

FLAG_ARMED = 0x01
FLAG_FIRMWARE = 0x02
FLAG_LOCKSTEP = 0x04
FLAG_PHYSICAL = 0x08

#: One record per control cycle: what the controller measured, estimated and commanded.
CONTROL_RECORD = np.dtype([
    ("cycle", "<i8"),
    ("t", "<f8"),              # clock time of the cycle, s since start
    ("t_ref", "<f8"),          # trajectory time, s (NaN when not RUN)
    ("wall_ns", "<i8"),        # time.monotonic_ns() at the cycle's start (to match bench steps)
    ("y_meas", "<f8"), ("p1", "<f8"), ("p2", "<f8"),      # m, Pa, Pa
    ("y_est", "<f8"), ("v_est", "<f8"), ("a_est", "<f8"),  # m, m/s, m/s^2
    ("y_ref", "<f8"), ("v_ref", "<f8"), ("a_ref", "<f8"),  # m, m/s, m/s^2
    ("u", "<f8"),              # command sent, V
    ("encoder_counter", "<i2"),  # alive counter of the encoder frame used (-1 none)
    ("fresh", "u1"),           # 1 if a new encoder frame was used this cycle
    ("state", "u1"),
    ("valid", "u1"),
    ("_pad", "V3"),
])


class RampIn:
    """A smooth step from the armed position to the reference's start, then the reference.

    Args:
        trajectory: the reference (``evaluate(t) -> (y, v, a, jerk)``).
        start_position: measured position at arming (m).
        ramp_s: duration of the ramp (s); the reference starts after it.
    """

    def __init__(self, trajectory, start_position: float, ramp_s: float):
        from hil.control.trajectory import make_trajectory

        self.trajectory = trajectory
        self.ramp_s = ramp_s
        target = trajectory.evaluate(0.0)[0]
        self._step = make_trajectory("step", initial=start_position, final=target,
                                     start_time=0.0, rise_time=ramp_s)

    def evaluate(self, t: float):
        if t < self.ramp_s:
            return self._step.evaluate(t)
        return self.trajectory.evaluate(t - self.ramp_s)

    def max_abs_position(self) -> float:
        return max(self.trajectory.max_abs_position(), self._step.max_abs_position())


@dataclass
class ControlOptions:
    """Run options of the control node.

    Attributes:
        duration_s: stop after this long in RUN (trajectory time, s); None = until stopped.
        arm: arm by itself once the sensor frames are plausible (False: stay disarmed in INIT).
        arm_after: consecutive cycles with fresh plausible frames needed before arming.
        arm_timeout_s: give up (STOPPED, error) if not armed after this long (s); None = never.
        ramp_in_s: ramp duration when armed more than ``ramp_in_threshold_m`` away from the
            reference's start (s).
        ramp_in_threshold_m: see above (m).
        soft_limit_m: |position| beyond this trips SOFT_LIMIT (m); None = off.
        heartbeat_period_s: heartbeat period (s).
        bench_heartbeat_timeout_s: no bench heartbeat for this long trips HEARTBEAT_LOST (s);
            None = off.
        phase_s: realtime: start the clock this long after the first encoder frame (s); None =
            start at once.
        fresh_wait_s: realtime: how long after the wake to wait for this period's sensor frames
            before computing on the previous ones (s); 0 = never wait.
        lockstep_spin_s: lockstep: how long to busy-wait for the bench's frame before blocking
            (s; 0: block at once): a process that slept is woken up late, on a virtual
            machine by hundreds of microseconds (``bench_sim.process.LOCKSTEP_SPIN_S``).
        lockstep_timeout_s: lockstep: wall time to wait for the bench's frames before advancing
            one tick anyway (a stall; lets the timeouts trip).
        jitter_path, signals_path, summary_path: output files (None = not written).
        capacity: record slots (default from duration, or 10 minutes).
        physical: the bus is a physical interface (heartbeat flag, and no automatic arming
            unless ``arm`` is given explicitly: the caller decides).
        firmware: the control step is the C firmware's (heartbeat flag).
    """

    duration_s: float | None = None
    arm: bool = True
    arm_after: int = 20
    arm_timeout_s: float | None = 10.0
    ramp_in_s: float = 1.0
    ramp_in_threshold_m: float = 0.5e-3
    soft_limit_m: float | None = None
    heartbeat_period_s: float = 0.1
    bench_heartbeat_timeout_s: float | None = 0.5
    lockstep_timeout_s: float = 2.0
    lockstep_spin_s: float = 2e-3
    phase_s: float | None = 0.05e-3
    fresh_wait_s: float = 0.4e-3
    jitter_path: Path | None = None
    signals_path: Path | None = None
    summary_path: Path | None = None
    capacity: int | None = None
    physical: bool = False
    firmware: bool = False


class ControlNode:
    """The controller on a python-can bus.

    Args:
        bus: an open python-can bus (not closed by the node).
        codecs: from :func:`hil.can.frames.load_codecs`.
        controller: an object with ``step(t, y, p1, p2) -> u`` (V), ``reset()``, and the
            attributes ``y_est, v_est, a_est, y_ref, v_ref, a_ref`` (``hil.control.controller.Controller``
            or the firmware's equivalent).
        clock: realtime or lockstep clock at the control period.
        supervisor: watchdog / state machine.
        options: :class:`ControlOptions`.
    """

    def __init__(self, bus: can.BusABC, codecs: FrameCodecs, controller, clock: Clock,
                 supervisor: Supervisor | None = None, options: ControlOptions | None = None):
        self.bus = bus
        self.codecs = codecs
        self.controller = controller
        self.clock = clock
        self.supervisor = supervisor or Supervisor()
        self.options = options or ControlOptions()
        self.lockstep = clock.simulated
        self.period_s = clock.period_s
        # Lockstep: the guards measure silence (their resync rule) in simulated time, on this
        # clock; a wall-clock gap of a loaded machine is not silence on the bus.
        sim = clock if clock.simulated else None
        self.enc_guard = FrameGuard(codecs.encoder_position, clock=sim)
        self.prs_guard = FrameGuard(codecs.chamber_pressures, clock=sim)
        self.bench_hb_guard = FrameGuard(codecs.bench_heartbeat, clock=sim)
        self.bench_em_guard = FrameGuard(codecs.bench_emergency, clock=sim)
        self.dispatcher = Dispatcher([self.enc_guard, self.prs_guard, self.bench_hb_guard,
                                      self.bench_em_guard,
                                      FrameGuard(codecs.accelerometer, clock=sim)])
        self._own_ids = {codecs.valve_command.frame_id, codecs.controller_heartbeat.frame_id,
                         codecs.controller_emergency.frame_id}
        self.own_echo = 0
        self._msg_cmd = codecs.valve_command.new_message()
        # The realtime cycle's I/O: every queued frame in one system call where the interface
        # allows it, the command in one sendto (hil.rt.busio).
        self._reader = pending_reader(bus)
        self._cmd_sender = CommandSender(bus, self._msg_cmd)
        self._msg_hb = codecs.controller_heartbeat.new_message()
        self._msg_em = codecs.controller_emergency.new_message()
        self.stop_event = threading.Event()
        self.rearm_event = threading.Event()
        # Newest valid sensor values and when a cycle first saw them (clock ns).
        self.y = math.nan
        self.p1 = math.nan
        self.p2 = math.nan
        self.enc_counter = -1
        self.enc_status = 0
        self.applied_echo = -2        # AppliedEcho of the newest encoder frame (-1 none acting)
        # Bench steps of the newest samples, unwrapped from the 8-bit alive counters (both
        # frames of a bench step carry the step's counter), and the step "now" (the bench step
        # this cycle's command arrives in): lockstep the newest step seen, realtime the newest
        # step plus the whole periods since its frame arrived.
        self.enc_step = -1
        self.prs_step = -1
        self.newest_step = -1
        self.newest_ts = 0.0          # receive timestamp (time.time base) of the newest step's frame
        self.now_step = -1
        self.arm_step = -1            # now_step at the last (re)arming
        self._timed = hasattr(controller, "timing")
        self.enc_timestamp = 0.0
        self.enc_seen_ns = -1
        self.prs_seen_ns = -1
        self._enc_new = False
        self._prs_new = False
        self._lock_marker = 0          # lockstep: ticks the last trigger frame asks to advance
        self._last_prs_raw_counter = -1
        self.bench_state = -1
        self.bench_fault = 0
        self.bench_flags = 0
        self.bench_hb_seen_ns = -1
        self.bench_heartbeats = 0
        self.bench_emergencies: list[dict] = []
        self.stalls = 0
        self.u_sent = 0.0
        self.enable_sent = 0
        self.commands_sent = 0
        self.last_command = (0.0, 0)
        self.arm_ns = -1
        self.first_arm_ns = -1
        self.arm_notes: list[dict] = []
        self.trajectory = getattr(controller, "trajectory", None)
        self.error: str | None = None
        self.realtime_granted: dict | None = None
        self._hb_counter = 0
        self._cmd_counter = 0
        self._em_counter = 0
        self._last_hb_ns = -10 ** 18
        self._last_hb_state = -1
        self._plausible_run = 0
        self.cycles = 0
        self.t0_ns = 0  # the loop's tick 0 (ns, clock base), set when it starts
        self.phase_adjustments = 0
        self.commands_marked_late = 0
        self.phase_shift_ns = 0
        self.jitter: JitterLog | None = None
        self.records: MappedRecords | None = None

    # -- receiving ----------------------------------------------------------------------------
    def _handle(self, msg: can.Message, now_ns: int) -> None:
        arb = msg.arbitration_id
        if arb in self._own_ids:
            self.own_echo += 1  # udp_multicast delivers a node's own frames back to it
            return
        guard = self.dispatcher.dispatch(msg)
        if guard is self.enc_guard:
            self.y, status, applied, self.enc_counter = \
                self.codecs.encoder_position.unpack(guard.data)
            self.enc_status = status
            self.applied_echo = -1 if status & 0x04 else applied
            self.enc_step = self._unwrap(self.enc_counter, msg.timestamp)
            self.enc_timestamp = msg.timestamp
            self._enc_new = True
        elif guard is self.prs_guard:
            self.p1, self.p2, _status, counter = self.codecs.chamber_pressures.unpack(guard.data)
            self.prs_step = self._unwrap(counter, msg.timestamp)
            self._prs_new = True
        elif guard is self.bench_hb_guard:
            state, fault, flags, _late, _c = self.codecs.bench_heartbeat.unpack(guard.data)
            self.bench_state = state
            self.bench_fault = fault
            self.bench_flags = flags
            self.bench_hb_seen_ns = now_ns
            self.bench_heartbeats += 1
            if state == State.FAULT:
                self.supervisor.trip(FaultCode.BENCH_FAULT, now_ns, self.cycles, fault,
                                     f"bench heartbeat reports FAULT (code {fault})")
        elif guard is self.bench_em_guard:
            fault, state, detail, _c = self.codecs.bench_emergency.unpack(guard.data)
            self.bench_emergencies.append({"t": now_ns * 1e-9, "fault": fault, "detail": detail})
            self.supervisor.trip(FaultCode.BENCH_FAULT, now_ns, self.cycles, fault,
                                 f"bench emergency frame (code {fault})")

    def _unwrap(self, counter: int, timestamp: float) -> int:
        """The bench step of an 8-bit alive counter: the one nearest the newest step seen."""
        ref = self.newest_step
        if ref < 0:
            step = counter
        else:
            step = ref + ((counter - ref + 128) & 0xFF) - 128
        if step > ref:
            self.newest_step = step
            self.newest_ts = timestamp
        return step

    def _drain(self, now_ns: int) -> None:
        self._reader.read(self._handle, now_ns)

    def _poll_fresh(self) -> bool:
        """Realtime clock's spin: read what arrived; True once this period's frames are in."""
        self._reader.read(self._handle, self.clock.planned_ns)
        return self._enc_new and self._prs_new

    def _wait_fresh(self, until_ns: int) -> None:
        """Realtime: after the wake, wait (bounded) for this period's encoder and pressure frames.

        The deadline stays absolute (the wake is on the 1 ms grid); this only avoids computing on
        a sample one period old when the bench's frame is a few tens of microseconds late: one
        period of delay is more than the paper's gains tolerate (docs/hil.md, "delay margin").
        """
        reader = self._reader
        monotonic_ns = time.monotonic_ns
        while not (self._enc_new and self._prs_new):
            remaining = until_ns - monotonic_ns()
            if remaining <= 0 or not reader.wait(remaining):
                return
            reader.read(self._handle, until_ns)

    def _wait_lockstep(self) -> int:
        """Block until the bench's ChamberPressures-ID frame of the next step; ticks to advance.

        Returns 0 for a repeated trigger (a duplicate: answer without advancing), the counter
        increment for a valid frame (> 1 when steps were lost), 1 otherwise, and 1 after a
        wall-clock timeout (a stall).
        """
        prs_id = self.prs_guard.frame_id
        start = time.monotonic()
        deadline = start + self.options.lockstep_timeout_s
        next_hb = start + self.options.heartbeat_period_s
        # One system call when the frame is already there (hil.rt.busio), not python-can's
        # select + recvmsg + its per-frame Python.
        recv = self._reader.recv
        spin = int(self.options.lockstep_spin_s * 1e9)
        while not self.stop_event.is_set():
            now = time.monotonic()
            if now >= next_hb:
                # Simulated time stands still while waiting: keep the heartbeat going in wall
                # time, so that a bench waiting for it (lockstep start) sees it.
                self._heartbeat(self.clock.planned_ns, force=True)
                next_hb = now + self.options.heartbeat_period_s
            remaining = deadline - now
            if remaining <= 0:
                if self.bench_heartbeats == 0 and self.cycles == 0 and \
                        now - start < (self.options.arm_timeout_s or 10.0):
                    deadline = now + self.options.lockstep_timeout_s
                    continue  # the bench has not started yet: not a stall
                self.stalls += 1
                return 1
            msg = recv(int(remaining * 1e9) if remaining < 0.05 else 50_000_000, spin)
            if msg is None:
                continue
            now = self.clock.planned_ns + self.clock.period_ns
            self._handle(msg, now)
            if msg.arbitration_id == prs_id:
                data = msg.data
                if self._prs_new or (len(data) == 8 and self.prs_guard.counter == data[6]
                                     and self._last_prs_raw_counter >= 0):
                    raw = data[6]
                    if self._last_prs_raw_counter < 0:
                        advance = 1
                    else:
                        advance = (raw - self._last_prs_raw_counter) & 0xFF
                        if advance > 15:
                            advance = 1
                    self._last_prs_raw_counter = raw
                    return advance
                return 1
        return 1

    # -- sending ------------------------------------------------------------------------------
    def _send_command(self, u: float, enable: int) -> None:
        self.codecs.valve_command.pack_into(self._msg_cmd.data, u, enable,
                                            self.enc_counter & 0xFF, self._cmd_counter)
        self._cmd_counter = (self._cmd_counter + 1) & 0xFF
        self._cmd_sender.send()
        self.u_sent = u
        self.enable_sent = enable
        self.commands_sent += 1

    def _flags(self) -> int:
        return ((FLAG_ARMED if self.supervisor.active else 0)
                | (FLAG_FIRMWARE if self.options.firmware else 0)
                | (FLAG_LOCKSTEP if self.lockstep else 0)
                | (FLAG_PHYSICAL if self.options.physical else 0))

    def _heartbeat(self, now_ns: int, force: bool = False) -> None:
        sup = self.supervisor
        state = int(sup.state)
        if not force and state == self._last_hb_state and \
                now_ns - self._last_hb_ns < self.options.heartbeat_period_s * 1e9:
            return
        if state == State.FAULT and self._last_hb_state != State.FAULT:
            self.codecs.controller_emergency.pack_into(self._msg_em.data, int(sup.fault), state,
                                                       sup.detail, self._em_counter)
            self._em_counter = (self._em_counter + 1) & 0xFF
            self.bus.send(self._msg_em)
        self._last_hb_state = state
        self._last_hb_ns = now_ns
        fault = int(sup.fault) if state == State.FAULT else 0
        self.codecs.controller_heartbeat.pack_into(self._msg_hb.data, state, fault, self._flags(),
                                                   min(self.clock.missed, 0xFFFF),
                                                   self._hb_counter)
        self._hb_counter = (self._hb_counter + 1) & 0xFF
        self.bus.send(self._msg_hb)

    # -- arming -------------------------------------------------------------------------------
    def _arm(self, now_ns: int, reason: str) -> None:
        """(Re)start the reference at ``now_ns`` from the measured position (ramp-in if away)."""
        ctrl = self.controller
        ctrl.reset()
        traj = self.trajectory
        if traj is not None:
            start = traj.evaluate(0.0)[0]
            if abs(self.y - start) > self.options.ramp_in_threshold_m:
                ctrl.trajectory = RampIn(traj, self.y, self.options.ramp_in_s)
                reason += (f": ramping in from {self.y * 1e3:.2f} mm to {start * 1e3:.2f} mm "
                           f"over {self.options.ramp_in_s:g} s")
            else:
                ctrl.trajectory = traj
        self.arm_ns = now_ns
        self.arm_step = self.now_step
        if self.first_arm_ns < 0:
            self.first_arm_ns = now_ns
        self.arm_notes.append({"t": now_ns * 1e-9, "note": reason})

    def _phase_lock(self, samples: int = 40) -> int | None:
        """Realtime: a tick-0 time ``phase_s`` after the bench's early encoder-frame arrivals.

        Both nodes run free on 1 ms clocks. The arrival times of ``samples`` encoder frames,
        taken modulo the period, give the bench's phase; its 10th percentile (the early side of
        the bench's own wake-up jitter) plus ``phase_s`` is where the controller's ticks go, and
        the bounded wait for fresh frames covers the later arrivals. This keeps the sample age
        near ``phase_s`` instead of up to a period (the CAN equivalent of a SYNC-driven loop).
        On one machine the two clocks do not drift; against a physical bench the phase slides
        slowly with the oscillators' difference.

        Returns:
            tick-0 time (``time.monotonic_ns``), or None if no frames came.
        """
        period = self.clock.period_ns
        deadline = time.monotonic() + (self.options.arm_timeout_s or 10.0)
        arrivals: list[int] = []
        while not self.stop_event.is_set() and time.monotonic() < deadline \
                and len(arrivals) < samples:
            msg = self.bus.recv(0.05)
            if msg is None:
                continue
            now = time.monotonic_ns()
            age = time.time_ns() - int(msg.timestamp * 1e9)
            self._handle(msg, now)
            # The arrival is the kernel's receive time (msg.timestamp, wall clock) moved to the
            # monotonic clock: the time this process took to handle the frame (tens to hundreds
            # of microseconds on a loaded machine) must not shift the ticks. Frames that waited
            # longer than half a period, or without a wall-clock timestamp, are not used.
            if self._enc_new and 0 <= age < period // 2:
                arrivals.append(now - age)
            self._enc_new = False
        if not arrivals:
            return None
        ref = arrivals[0]
        offsets = sorted(((a - ref + period // 2) % period) - period // 2 for a in arrivals)
        early = offsets[len(offsets) // 10]
        t0 = ref + early + int(self.options.phase_s * 1e9)
        now = time.monotonic_ns()
        return t0 + ((now - t0) // period) * period  # the latest grid point not in the future

    def _track_phase(self, leads: list, expired: int = 0) -> None:
        """Realtime: keep the ticks ``phase_s`` after the bench's frames (every 128 fresh cycles).

        The phase lock places the ticks once, at start-up; if the bench's frames then come
        earlier (its wake-up latency changed), they wait for the controller's tick and the
        command leaves later than it could (the deterministic actuation instant does not move).
        When even the first quartile of those waits is more than 150 us above ``phase_s``, the
        ticks move earlier by half the difference, at most 200 us (``clock.t0_ns``); frames that
        then come after the tick are caught by the bounded fresh wait (a cycle that had to wait
        counts as no wait). When more than 8 of 128 such waits expired before both frames were
        in, the ticks are too early: they move 100 us later. Counted in ``phase_adjustments``.
        """
        target = int(self.options.phase_s * 1e9)
        if expired > 8:
            # the frames often came after the bounded wait: the ticks are too early
            self.clock.t0_ns += 100_000
            self.phase_adjustments += 1
            self.phase_shift_ns -= 100_000
            return
        ordered = sorted(leads)
        q1 = ordered[32]
        if q1 > target + 150_000:
            # half the difference, at most 200 us at a time: a bimodal spread of waits (frames
            # sometimes after the fresh wait) must not run the ticks away
            shift = (q1 - target) // 2
            if shift > 200_000:
                shift = 200_000
            self.clock.t0_ns -= shift
            self.phase_adjustments += 1
            self.phase_shift_ns += shift

    def _never_armed_reason(self) -> str:
        sup = self.supervisor
        if sup.state == State.FAULT:
            began = sup.events[-1]
            text = (f"FAULT before arming ({sup.fault.name} at "
                    f"{began.time_s - self.t0_ns * 1e-9:.3f} s: {began.reason})")
            if sup.held_by != FaultCode.NONE:
                text += (f"; still FAULT, {sup.held_by.name} last at "
                         f"{(sup.held_ns - self.t0_ns) * 1e-9:.3f} s")
                if sup.config.recovery == "auto":
                    text += f" (recovery auto needs {sup.config.auto_rearm_s:g} s all healthy)"
            return text
        return "no plausible sensor frames" if self.options.arm else "arming not requested (--arm)"

    def _plausible(self, y: float, p1: float, p2: float) -> bool:
        c = self.supervisor.config
        soft = self.options.soft_limit_m
        return (c.position_min_m <= y <= c.position_max_m
                and c.pressure_min_pa <= p1 <= c.pressure_max_pa
                and c.pressure_min_pa <= p2 <= c.pressure_max_pa
                and (soft is None or -soft < y < soft))

    # -- the loop -----------------------------------------------------------------------------
    def _capacity(self) -> int:
        if self.options.capacity:
            return self.options.capacity
        extra = (self.options.arm_timeout_s or 10.0) + 10.0
        seconds = (self.options.duration_s + extra) if self.options.duration_s else 600.0
        return int(seconds / self.period_s) + 16

    def run(self) -> dict:
        """Run until stopped (``stop_event``), ``duration_s`` of RUN, or an arming timeout.

        The last command sent is always 0 V with ``Enable = 0``; the logs are closed (flushed)
        and the summary returned (and written to ``options.summary_path``).
        """
        opts = self.options
        cap = self._capacity()
        if opts.jitter_path is not None:
            self.jitter = JitterLog(opts.jitter_path, cap, self.period_s)
        if opts.signals_path is not None:
            self.records = MappedRecords(opts.signals_path, CONTROL_RECORD, cap)
        try:
            self._loop()
        except BaseException as exc:
            # The summary is still written (with the reason) before the exception goes on.
            self.error = (self.error + "; " if self.error else "") + \
                f"control loop raised {type(exc).__name__}: {exc}"
            self._finish()
            self._write_summary()
            raise
        self._finish()
        return self._write_summary()

    def _write_summary(self) -> dict:
        summary = self.summary()
        if self.options.summary_path is not None:
            Path(self.options.summary_path).write_text(
                json.dumps(summary, indent=2, default=str) + "\n")
        return summary

    def _loop(self) -> None:
        opts = self.options
        sup = self.supervisor
        ctrl = self.controller
        clock = self.clock
        jitter = self.jitter
        rec = self.records.views if self.records is not None else None
        cap = self.records.capacity if self.records is not None else 1
        lockstep = self.lockstep
        period_ns = clock.period_ns
        monotonic_ns = time.monotonic_ns
        perf_ns = time.perf_counter_ns
        time_ns = time.time_ns
        stop = self.stop_event
        soft = opts.soft_limit_m
        duration_ns = int(opts.duration_s * 1e9) if opts.duration_s else None
        fresh_wait_ns = int(opts.fresh_wait_s * 1e9) if opts.fresh_wait_s else 0
        arm_timeout_ns = int(opts.arm_timeout_s * 1e9) if opts.arm_timeout_s else None
        hb_timeout_ns = (int(opts.bench_heartbeat_timeout_s * 1e9)
                         if opts.bench_heartbeat_timeout_s else None)
        t0_grid = self._phase_lock() if not lockstep and opts.phase_s is not None else None
        track_phase = t0_grid is not None and hasattr(clock, "t0_ns")
        pred = getattr(ctrl, "predictor", None)
        act_delay_ns = int(pred.D * 1e9) if pred is not None and hasattr(pred, "D") else 0
        leads = [0] * 128
        n_leads = 0
        expired = 0
        waited = False
        t0 = clock.start(t0_grid) if t0_grid is not None else clock.start()
        self.t0_ns = t0  # event times in the summary count from here, as the records' ``t``
        # During the clock's spin the frames are read as they arrive, and the cycle starts as
        # soon as both of this period's are in (docs/hil.md, "Where the wake-up time goes").
        poll_fresh = self._poll_fresh if fresh_wait_ns else None
        self._heartbeat(t0, force=True)
        last_tick = 0
        cycle = 0
        while not stop.is_set():
            if lockstep:
                advance = self._wait_lockstep()
                if stop.is_set():
                    break
                if advance == 0:
                    # A repeated trigger frame: answer it (the bench counts its frames) without
                    # stepping the differentiator twice at the same instant.
                    self._send_command(self.u_sent, self.enable_sent)
                    continue
                for _ in range(advance - 1):
                    clock.wait()
                wake = clock.wait()
                skipped = advance - 1
                rx_done = monotonic_ns()
            else:
                wake = clock.wait(poll_fresh)
                skipped = clock.tick - last_tick - 1
                last_tick = clock.tick
                self._drain(wake)
                waited = fresh_wait_ns and not (self._enc_new and self._prs_new)
                if waited:
                    self._wait_fresh(wake + fresh_wait_ns)
                    if not (self._enc_new and self._prs_new):
                        expired += 1  # the frames came after the wait: ticks too early
                rx_done = monotonic_ns()
            c0 = perf_ns()
            # The cycle's time for the watchdog is its planned tick, not the actual wake-up:
            # a late wake must not stretch a timeout (3 ms trips in exactly the third tick).
            now = clock.planned_ns
            if self._enc_new:
                self._enc_new = False
                self.enc_seen_ns = now
                fresh = 1
                age = (time_ns() - int(self.enc_timestamp * 1e9)) if not lockstep else 0
                if track_phase:
                    # How long the frame waited for this cycle (0 when the cycle had to wait
                    # for it): the tick follows the bench's phase (see _track_phase).
                    leads[n_leads & 127] = 0 if waited else age
                    n_leads += 1
                    if n_leads & 127 == 0:
                        self._track_phase(leads, expired)
                        expired = 0
            else:
                fresh = 0
                age = now - self.enc_seen_ns if self.enc_seen_ns >= 0 else -1
            if self._prs_new:
                self._prs_new = False
                self.prs_seen_ns = now
            # The bench step this cycle's command arrives in: lockstep the newest step seen;
            # realtime the newest frame's step plus the whole periods since it arrived (its
            # receive timestamp against the wall clock now: a late wake counts too).
            if lockstep or self.newest_ts <= 0.0:
                self.now_step = self.newest_step
            else:
                since = time_ns() * 1e-9 - self.newest_ts
                self.now_step = self.newest_step + (int(since / self.period_s) if since > 0.0
                                                    else 0)
            y, p1, p2 = self.y, self.p1, self.p2
            prev = sup.state
            if prev == State.INIT:
                self._plausible_run = (self._plausible_run + 1
                                       if fresh and self.prs_seen_ns == now
                                       and self._plausible(y, p1, p2) else 0)
                if opts.arm and self._plausible_run >= opts.arm_after:
                    sup.arm(now, cycle, "armed after plausible sensor frames")
            elif prev == State.FAULT and self.rearm_event.is_set():
                self.rearm_event.clear()
                sup.rearm(now, cycle, "re-armed by the operator")
            active = (sup.check(now, cycle, self.enc_seen_ns, self.prs_seen_ns, y, p1, p2)
                      if sup.state != State.INIT else False)
            if active and prev != State.RUN:
                self._arm(now, "armed")  # armed, re-armed or auto-recovered: (re)start reference
            if active and soft is not None and (y > soft or y < -soft):
                sup.trip(FaultCode.SOFT_LIMIT, now, cycle, int(min(abs(y), 6.5) * 1e4),
                         f"position {y * 1e3:.2f} mm beyond the soft limit {soft * 1e3:.1f} mm")
                active = False
            if active and hb_timeout_ns is not None and self.bench_hb_seen_ns >= 0 and \
                    now - self.bench_hb_seen_ns > hb_timeout_ns:
                sup.trip(FaultCode.HEARTBEAT_LOST, now, cycle,
                         (now - self.bench_hb_seen_ns) // 1_000_000, "bench heartbeat lost")
                active = False
            if not active:
                t_ref = math.nan
            elif self._timed and not lockstep and self.arm_step >= 0:
                # Realtime with bench steps known: the reference runs on the bench's time (the
                # step the command arrives in), consistent with the predictor's now_step even
                # when this wake was late.
                t_ref = (self.now_step - self.arm_step) * self.period_s
            else:
                t_ref = (now - self.arm_ns) * 1e-9
            if active:
                if self._timed:
                    # Lockstep: the clock (t_ref) follows the trigger frame's step; realtime:
                    # the clock's tick is the step now.
                    ctrl.timing(self.now_step, self.enc_step, self.prs_step, self.applied_echo,
                                self.prs_step if lockstep else self.now_step)
                u = sup.output(ctrl.step(t_ref, y, p1, p2), now, cycle)
                sup.tracking(y - ctrl.y_ref, now, cycle)  # a trip here sends 0 V this cycle
            else:
                u = 0.0
            enable = 1 if sup.active else 0
            if not enable:
                u = 0.0
            self._send_command(u, enable)
            send = monotonic_ns()
            c1 = perf_ns()
            late = (not lockstep) and send > clock.planned_ns + period_ns
            if not lockstep:
                sup.deadline(now, cycle, late)
                if active and self._timed and act_delay_ns and self.newest_ts > 0.0:
                    # The bench's actuation instant for this command, on the frames' clock:
                    # the newest frame's arrival (its tick, plus the bench's own send latency,
                    # which delays its next instant alike) + the periods since + D. Sent after
                    # it (with a margin for the bus), the command acts one instant later than
                    # predicted: the predictor is told.
                    instant = self.newest_ts + (self.now_step - self.newest_step) * \
                        self.period_s + act_delay_ns * 1e-9
                    if time_ns() * 1e-9 > instant - LATE_MARGIN_S:
                        ctrl.mark_late()
                        self.commands_marked_late += 1
            self._heartbeat(now)
            if jitter is not None:
                pred = getattr(ctrl, "predictor", None)
                jitter.record(cycle, clock.tick, clock.planned_ns, wake, c1 - c0,
                              send if not lockstep else wake, age, self.enc_counter, skipped,
                              1 if late else 0, int(sup.state),
                              self.now_step - self.enc_step if self.enc_step >= 0 else -1,
                              pred.extra_periods if pred is not None else 0,
                              int(ctrl.horizon * 1e6) if pred is not None and active else -1)
            if rec is not None:
                i = cycle % cap
                rec["valid"][i] = 0
                rec["cycle"][i] = cycle
                rec["t"][i] = (now - t0) * 1e-9
                rec["t_ref"][i] = t_ref
                rec["wall_ns"][i] = rx_done
                rec["y_meas"][i] = y
                rec["p1"][i] = p1
                rec["p2"][i] = p2
                rec["y_est"][i] = ctrl.y_est
                rec["v_est"][i] = ctrl.v_est
                rec["a_est"][i] = ctrl.a_est
                rec["y_ref"][i] = ctrl.y_ref
                rec["v_ref"][i] = ctrl.v_ref
                rec["a_ref"][i] = ctrl.a_ref
                rec["u"][i] = u
                rec["encoder_counter"][i] = self.enc_counter
                rec["fresh"][i] = fresh
                rec["state"][i] = int(sup.state)
                rec["valid"][i] = 1
            cycle += 1
            self.cycles = cycle
            if arm_timeout_ns is not None and self.first_arm_ns < 0 and \
                    now - t0 > arm_timeout_ns:
                # Never armed: still in INIT, or in FAULT entered from INIT (deadline misses, a
                # bench fault): a latched FAULT would otherwise run forever. Checked after the
                # cycle, as firmware_ref/linux/main.c does.
                self.error = ("not armed within the arming timeout "
                              f"({opts.arm_timeout_s:g} s): " + self._never_armed_reason())
                break
            if duration_ns is not None and self.first_arm_ns >= 0 and \
                    now - self.first_arm_ns >= duration_ns - period_ns // 2:
                break

    def _finish(self) -> None:
        """STOPPED: a last 0 V / Enable = 0 command, a STOPPED heartbeat, logs closed."""
        now = self.clock.now_ns()
        self.supervisor.stop(now, self.cycles, "stopped" if not self.error else self.error)
        try:
            self._send_command(0.0, 0)
            self._heartbeat(now, force=True)
        except can.CanError as exc:
            self.error = (self.error or "") + f" (final 0 V command not sent: {exc})"
        self.last_command = (self.u_sent, self.enable_sent)
        if self.jitter is not None:
            self.jitter.close()
        if self.records is not None:
            self.records.close()

    def summary(self) -> dict:
        """Timing summary, rejects by reason, watchdog events, last command (for the report)."""
        from hil.rt.jitter import load

        timing = None
        if self.options.jitter_path is not None and Path(self.options.jitter_path).exists():
            timing = summarize(load(self.options.jitter_path), self.period_s, self.lockstep)
        model = getattr(getattr(self.controller, "predictor", None), "model", None)
        predictor_engine = getattr(model, "engine", None)   # numba or python (hil.jit)
        return {
            "cycles": self.cycles,
            "realtime_granted": self.realtime_granted,
            "predictor_engine": predictor_engine,
            "clock": self.clock.name,
            "state": self.supervisor.state.name,
            "supervisor": self.supervisor.summary(self.t0_ns),
            "timing": timing,
            "frames": self.dispatcher.counts(),
            "rejects_by_reason": self.dispatcher.rejects_by_reason(),
            "own_echo": self.own_echo,
            "bus_io": {"reader": self._reader.kind, "undecodable": self._reader.undecodable,
                       "command_sender": self._cmd_sender.kind},
            "commands_sent": self.commands_sent,
            "last_command_v": self.last_command[0],
            "last_enable": self.last_command[1],
            "bench_heartbeats": self.bench_heartbeats,
            "bench_emergencies": self.bench_emergencies,
            "lockstep_stalls": self.stalls,
            "lockstep_spin_backoffs": self._reader.spin_backoffs,
            "arming": self.arm_notes,
            "skipped_ticks": self.clock.missed,
            "commands_marked_late": self.commands_marked_late,
            "phase_adjustments": {"count": self.phase_adjustments,
                                  "ticks_moved_earlier_us": self.phase_shift_ns / 1000.0},
            "records": [r.describe() for r in (self.records, getattr(self.jitter, "_records", None))
                        if r is not None],
            "error": self.error,
        }
