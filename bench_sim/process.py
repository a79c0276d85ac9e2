"""The bench process: the plant in real time (or lockstep) on a CAN bus.

Every period (1 ms by default) the bench node

1. reads every frame waiting on the bus: valve commands go through an E2E :class:`FrameGuard`
   (rejects counted by reason), controller heartbeats and emergencies are noted;
2. applies its valve-command watchdog: no valid command (or ``Enable = 0``) for ``valve_timeout_s``
   (default 5 ms, measured from the cycle that first saw the last valid command) centres the
   spool (u = 0) and sets bit 0 of the heartbeat ``Flags``, as servovalve electronics do; valid
   commands clear it again;
3. samples its sensors (``bench_sim.sensors``, then the fault injector), and sends the encoder
   and pressure frames (and the accelerometer frame when enabled);
4. records the true state in a memory-mapped ``bench.npy`` (see :data:`BENCH_RECORD`);
5. integrates the plant (``bench_sim.model.Plant``) over the next period with the command held
   (zero-order hold).

**Deterministic actuation** (as a SYNC-driven valve, CANopen synchronous RPDO): a command is
never applied when it happens to arrive. At the fixed actuation instant of each period,
t_k + D (``actuation_delay_s``, D in (0, T]; D = T is the next tick), the valve takes the newest
valid command that arrived before that instant, and holds it until the next instant. A command
is due at the instant after the sample it was computed from (its ``EncoderCounterEcho`` names
that sample): one that arrives after t_s + D missed it and is counted ``late`` (the valve holds
the previous one meanwhile and applies the late one at the next instant, unless a newer one
arrived). Each EncoderPosition frame carries ``AppliedEcho``, the echo of the command acting at
its sample instant (Status bit 2: none, spool centred), so the controller sees the loop's
actuation delay. In lockstep a command the bench waits for in step k counts as arrived just
after t_k, so lockstep and realtime share one delay model (one period with D = T). In realtime
arrivals are the frames' receive timestamps.

Heartbeats every 100 ms and on every change of state or flags. In realtime the loop runs on its own
:class:`hil.rt.clocks.RealtimeClock`, free-running like an encoder; ticks lost to an overrun are
integrated anyway so that bench time stays wall time.

Lockstep (see ``docs/hil.md``): the bench first waits for a controller heartbeat, then for each
step k sends the sensor frames of x(t_k) (ChamberPressures-ID frames last: the controller's
trigger), waits for one valve-command frame per ChamberPressures frame it put on the bus (with a
wall-clock timeout, counted as a stall), and advances exactly one period, the command acting
from its actuation instant t_k + D. What does not depend on that command is done before it is
awaited, while the controller computes: the integration up to the instant (the whole period for
D >= T), and for D >= T the step's record (but for the command's fields) and the next step's raw
sensor samples. Fault injection stays deterministic: drops, delays and duplicates change how
many commands are awaited, never the timing.
"""
from __future__ import annotations

import json
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from bench_sim.faults import FaultInjector, Scenario, corrupt_in_place
from bench_sim.model import Plant, bench_plant_request
from bench_sim.params import BenchParams
from bench_sim.sensors import sensors_from_params
from hil.can.e2e import seal
from hil.can.frames import FrameCodecs
from hil.can.guard import ACCEPTED, FrameGuard
from hil.rt.busio import CommandSender, pending_reader
from hil.rt.clocks import Clock
from hil.rt.mapped import MappedRecords
from hil.rt.states import FaultCode, State

__all__ = ["BenchNode", "BenchOptions", "BENCH_RECORD", "FLAG_WATCHDOG", "FLAG_END_STOP",
           "FLAG_FAULT_INJECTION", "FLAG_LOCKSTEP"]

#: Lockstep: busy-wait this long for the other node's frame before blocking (s); see
#: ``BenchOptions.lockstep_spin_s``.
LOCKSTEP_SPIN_S = 2e-3

FLAG_WATCHDOG = 0x01
FLAG_END_STOP = 0x02
FLAG_FAULT_INJECTION = 0x04
FLAG_LOCKSTEP = 0x08

#: One record per bench step: the truth the controller's estimates are judged against.
BENCH_RECORD = np.dtype([
    ("cycle", "<i8"),          # step k
    ("t", "<f8"),              # bench time t_k, s
    ("wall_ns", "<i8"),        # time.monotonic_ns() when the sensor frames were sent
    ("y", "<f8"), ("v", "<f8"), ("a", "<f8"),   # true position m, velocity m/s, accel m/s^2
    ("p1", "<f8"), ("p2", "<f8"),               # true chamber pressures, Pa
    ("y_meas", "<f8"), ("p1_meas", "<f8"), ("p2_meas", "<f8"),  # what was sent
    ("u", "<f8"),              # command applied over [t_k, t_k+1], V (0 when watchdog tripped)
    ("u_cmd", "<f8"),          # newest valid commanded voltage, V
    ("load_n", "<f8"),         # external force, N
    ("encoder_counter", "<i2"),  # alive counter of the encoder frame of this step
    ("command_echo", "<i2"),   # EncoderCounterEcho of the newest valid command (-1 none)
    ("applied_echo", "<i2"),   # echo of the command acting at t_k (sent as AppliedEcho; -1 none)
    ("act_delay_us", "<i4"),   # a command started acting at this step's instant: its sample
                               # to actuation delay, us (-1: none started)
    ("arrival_us", "<i4"),     # the command computed from this step's sample: sample to
                               # arrival, us (realtime; lockstep: 0; -1 none seen)
    ("late", "u1"),            # commands received this step after their actuation instant
    ("flags", "u1"),
    ("state", "u1"),
    ("valid", "u1"),
    ("_pad", "V6"),
])


@dataclass
class BenchOptions:
    """Run options of the bench node.

    Attributes:
        valve_timeout_s: valve-command watchdog (s).
        heartbeat_period_s: heartbeat period (s).
        duration_s: stop after this much bench time (s); None = until stopped.
        run_duration_s: the length (s) of the run this bench serves when it is stopped from
            outside (``hil run``); None: ``duration_s``. A lockstep bench of 15 s or more takes
            the compiled plant where cached (:func:`bench_sim.model.bench_plant_request`).
        lockstep_timeout_s: in lockstep, how long to wait (wall time) for a command before
            advancing anyway (counted as a stall).
        lockstep_start_timeout_s: in lockstep, how long to wait for the controller's heartbeat.
        lockstep_spin_s: in lockstep, how long to busy-wait for a command before blocking (s):
            the reply usually comes within it, and a process that slept is woken up late (on a
            virtual machine an idle CPU's wake-up costs hundreds of microseconds); 0: block.
        actuation_delay_s: D, s: a command arriving in step n acts from t_n + D (D in
            (0, 2 periods]; None: one period, the next tick). Up to one period: the valve takes
            the newest command at t_k + D; beyond: it latches the newest at each tick and
            applies it D - T later (a whole period for the command to arrive).
        listen_guard_s: realtime: stop listening for commands this long before the next tick
            (the rest are read at the tick, with their receive timestamps).
        record_path: where to write ``bench.npy``; None = no record.
        summary_path: where to write the JSON summary at the end; None = none.
        capacity: record slots (default: duration / period + 10 s worth, or 10 minutes).
    """

    valve_timeout_s: float = 5e-3
    heartbeat_period_s: float = 0.1
    duration_s: float | None = None
    run_duration_s: float | None = None
    lockstep_timeout_s: float = 2.0
    lockstep_start_timeout_s: float = 30.0
    lockstep_spin_s: float = LOCKSTEP_SPIN_S
    actuation_delay_s: float | None = None
    listen_guard_s: float = 0.2e-3
    record_path: Path | None = None
    summary_path: Path | None = None
    capacity: int | None = None


class BenchNode:
    """The simulated bench on a python-can bus.

    Args:
        bus: an open python-can bus (the node does not close it).
        codecs: from :func:`hil.can.frames.load_codecs`.
        params: bench parameters (the plant period is the loop period).
        clock: :class:`hil.rt.clocks.RealtimeClock` or ``LockstepClock`` with that period.
        scenario: faults to inject (None: none).
        options: :class:`BenchOptions`.
        x0: initial plant state (default: at rest at mid-stroke).
    """

    def __init__(self, bus: can.BusABC, codecs: FrameCodecs, params: BenchParams, clock: Clock,
                 scenario: Scenario | None = None, options: BenchOptions | None = None,
                 x0=None):
        self.bus = bus
        self.codecs = codecs
        self.params = params
        self.clock = clock
        self.options = options or BenchOptions()
        self.period = params.period
        if abs(clock.period_s - self.period) > 1e-12:
            raise ValueError(f"clock period {clock.period_s} s differs from the plant period "
                             f"{self.period} s (the bench file's [integration] period)")
        self.lockstep = clock.simulated
        # Compiled where cached in long lockstep runs, with HIL_JIT=on (hil.jit.choose_engine)
        opts = self.options
        self.plant = Plant(params, x0, engine=bench_plant_request(clock.simulated, opts.duration_s,
                                                                  opts.run_duration_s))
        self.sensors = sensors_from_params(params)
        self.injector = FaultInjector(scenario, self.period)
        # Lockstep: the guards measure silence in bench steps (the lockstep clock follows them),
        # not in wall time.
        sim = clock if clock.simulated else None
        self.command_guard = FrameGuard(codecs.valve_command, clock=sim)
        self.heartbeat_guard = FrameGuard(codecs.controller_heartbeat, clock=sim)
        self.emergency_guard = FrameGuard(codecs.controller_emergency, clock=sim)
        self.unknown_id = 0
        self.own_echo = 0
        self._own_ids = {codecs.encoder_position.frame_id, codecs.chamber_pressures.frame_id,
                         codecs.accelerometer.frame_id, codecs.bench_heartbeat.frame_id,
                         codecs.bench_emergency.frame_id}
        self._msg_enc = codecs.encoder_position.new_message()
        self._msg_prs = codecs.chamber_pressures.new_message()
        self._msg_acc = codecs.accelerometer.new_message()
        self._msg_hb = codecs.bench_heartbeat.new_message()
        self._msg_em = codecs.bench_emergency.new_message()
        # Lockstep I/O without python-can's per-frame cost (hil.rt.busio): the commands read
        # with one system call when they are already there, the sensor frames sent prepacked.
        self._reader = pending_reader(bus)
        self._senders = ({"EncoderPosition": CommandSender(bus, self._msg_enc),
                          "ChamberPressures": CommandSender(bus, self._msg_prs),
                          "Accelerometer": CommandSender(bus, self._msg_acc)}
                         if self.lockstep else {})
        self._pending: deque = deque()        # delayed outgoing frames: (due_step, id, bytes)
        self._rx_delayed: deque = deque()     # delayed incoming commands: (due_step, msg)
        self.stop_event = threading.Event()
        # Command state
        self.u_cmd = 0.0
        self.enable = 0
        self.command_echo = -1
        self._cmd_seen_step = -1
        self.watchdog_tripped = True
        self._stale = True
        self.watchdog_events: list[dict] = []
        self.controller_state = -1
        self.controller_fault = 0
        self.controller_heartbeats = 0
        self.controller_emergencies: list[dict] = []
        self.stalls = 0
        self.step = 0
        self.late_ticks = 0
        self.state = State.INIT
        self.fault_code = 0
        self._hb_counter = 0
        self._em_counter = 0
        self._last_hb_step = -10 ** 9
        self._last_hb_key = -1
        self._hb_steps = max(1, int(round(self.options.heartbeat_period_s / self.period)))
        self.sent = {"EncoderPosition": 0, "ChamberPressures": 0, "Accelerometer": 0,
                     "BenchHeartbeat": 0, "BenchEmergency": 0}
        self.records: MappedRecords | None = None
        self.error: str | None = None
        self.realtime_granted: dict | None = None
        self.u_applied = 0.0
        self.send_timing: dict | None = None
        self.actuation_timing: dict | None = None
        self._listen_guard_ns = int(self.options.listen_guard_s * 1e9)
        # Deterministic actuation (see the module docstring).
        period_ns = int(round(self.period * 1e9))
        d = self.options.actuation_delay_s
        d_ns = period_ns if d is None else int(round(d * 1e9))
        if not 0 < d_ns <= 2 * period_ns:
            raise ValueError(f"actuation_delay_s must be in (0, {2 * self.period:g}] s (two "
                             f"periods), got {d!r}")
        # A command is late if it arrives after min(D, T) from its sample: D <= T, it misses
        # its instant; D > T, the tick that latches it for the instant t + D.
        self._late_ns = min(d_ns, period_ns)
        self._latched = (0.0, -1, -1)
        self.period_ns = period_ns
        self.actuation_ns = d_ns
        self.u_active = 0.0           # the command acting now (V, after the watchdog)
        self.applied_echo = -1        # its EncoderCounterEcho (-1: none, spool centred)
        self._cmd_pending = False     # a received command not yet applied
        self._pending_sample = 0      # the sample step it was computed from
        self.commands_applied = 0
        self.commands_late = 0
        self.commands_overtaken = 0
        self._late_step = 0
        self._arrival_us = -1
        self._act_delay_us = -1
        self._rec_arrival = None
        self._rec_cycle = None
        # time.time() base of the frames' receive timestamps -> time.monotonic_ns()
        self._wall_to_mono_ns = time.monotonic_ns() - time.time_ns()

    # -- receiving ----------------------------------------------------------------------------
    def _receive(self, msg: can.Message) -> bool:
        """Handle one received frame; True if it was a valve-command-ID frame."""
        arb = msg.arbitration_id
        if arb == self.command_guard.frame_id and not msg.is_error_frame:
            plan = self.injector.tx_plan("ValveCommand")
            if plan.drop:
                return True
            if plan.delay_steps:
                self._rx_delayed.append((self.step + plan.delay_steps, msg))
                return True
            if plan.corrupt:
                data = bytearray(msg.data)
                arb2, length = corrupt_in_place(data, plan.corrupt, arb, seal)
                msg = can.Message(arbitration_id=arb2, data=data[:length], dlc=length,
                                  is_extended_id=False, timestamp=msg.timestamp)
            self._command(msg)
            for _ in range(plan.copies):
                self._command(msg)
            return True
        if arb == self.heartbeat_guard.frame_id:
            if self.heartbeat_guard.check(msg) == ACCEPTED:
                state, fault, _flags, _late, _c = self.codecs.controller_heartbeat.unpack(msg.data)
                self.controller_state = state
                self.controller_fault = fault
                self.controller_heartbeats += 1
        elif arb == self.emergency_guard.frame_id:
            if self.emergency_guard.check(msg) == ACCEPTED:
                fault, state, detail, _c = self.codecs.controller_emergency.unpack(msg.data)
                self.controller_emergencies.append(
                    {"t": self.step * self.period, "fault": FaultCode(fault).name
                     if fault in FaultCode._value2member_map_ else fault, "detail": detail})
        elif arb in self._own_ids:
            self.own_echo += 1  # udp_multicast delivers a node's own frames back to it
        else:
            self.unknown_id += 1
        return False

    def _command(self, msg: can.Message, arrival_ns: int | None = None) -> None:
        """A valve-command-ID frame: E2E check, then it becomes the newest command.

        Args:
            msg: the frame.
            arrival_ns: realtime: when it arrived (``time.monotonic_ns`` base; None: from the
                frame's receive timestamp, or now). Lockstep: ignored (it arrived in this step).
        """
        if msg.arbitration_id != self.command_guard.frame_id:
            self.unknown_id += 1
            return
        if self.command_guard.check(msg) == ACCEPTED:
            voltage, enable, echo, _c = self.codecs.valve_command.unpack(msg.data)
            self.u_cmd = voltage
            self.enable = enable
            self.command_echo = echo
            k = self.step
            self._cmd_seen_step = k
            # The sample it was computed from: the latest step with that counter.
            sample = k - ((k - echo) & 0xFF)
            if self._cmd_pending:
                self.commands_overtaken += 1  # the previous one never acted
            self._cmd_pending = True
            self._pending_sample = sample
            if self.lockstep:
                late = k > sample          # arrived in a later step than its sample's
                self._arrival_us = 0
            else:
                if arrival_ns is None:
                    ts = msg.timestamp
                    arrival_ns = (int(ts * 1e9) + self._wall_to_mono_ns) if ts > 0.0 \
                        else time.monotonic_ns()
                tick = self.clock.planned_ns - (k - sample) * self.period_ns \
                    if hasattr(self.clock, "t0_ns") else 0
                since = arrival_ns - tick
                late = since > self._late_ns
                us = since // 1000 if since < 2 ** 31 * 1000 else 2 ** 31 - 1
                self._arrival_us = us
                rec = self._rec_arrival
                if rec is not None:  # in the record of the sample's step
                    i = sample % self.records.capacity
                    if self._rec_cycle[i] == sample:
                        rec[i] = us
            if late:
                self.commands_late += 1
                self._late_step += 1

    def _select(self) -> tuple:
        """The command to act at the next instant: the newest valid one now (watchdog applied).

        Returns:
            (voltage V, its echo or -1 when the spool is centred, sample step or -1 if it is
            not a new command).
        """
        u = self._valve_voltage()
        if self.watchdog_tripped:
            sel = (u, -1, -1)
        else:
            sel = (u, self.command_echo, self._pending_sample if self._cmd_pending else -1)
        self._cmd_pending = False
        return sel

    def _apply(self, sel: tuple, instant_ns: int) -> float:
        """An actuation instant: ``sel`` (from :meth:`_select`) acts from ``instant_ns`` (bench
        time, ns) on; returns its voltage, V."""
        u, echo, sample = sel
        self.applied_echo = echo
        if sample >= 0:
            self.commands_applied += 1
            self._act_delay_us = (instant_ns - sample * self.period_ns) // 1000
        self.u_active = u
        return u

    def _actuate(self, instant_ns: int) -> float:
        """An actuation instant (D <= T): the newest valid command acts from now on."""
        return self._apply(self._select(), instant_ns)

    def _drain(self) -> None:
        recv = self.bus.recv
        while True:
            msg = recv(0.0)
            if msg is None:
                break
            self._receive(msg)
        while self._rx_delayed and self._rx_delayed[0][0] <= self.step:
            self._command(self._rx_delayed.popleft()[1], time.monotonic_ns())

    def _await_commands(self, n: int) -> None:
        """Lockstep: block until ``n`` valve-command-ID frames arrived (or the timeout)."""
        got = 0
        monotonic_ns = time.monotonic_ns
        deadline = monotonic_ns() + int(self.options.lockstep_timeout_s * 1e9)
        recv = self._reader.recv
        spin = int(self.options.lockstep_spin_s * 1e9)
        while got < n and not self.stop_event.is_set():
            remaining = deadline - monotonic_ns()
            if remaining <= 0:
                # After the controller's STOPPED heartbeat no command comes: waiting until the
                # launcher stops this node is not a stall (seconds on a slow machine).
                if self.controller_state != State.STOPPED:
                    self.stalls += 1
                break
            msg = recv(remaining if remaining < 50_000_000 else 50_000_000, spin)
            if msg is not None and self._receive(msg):
                got += 1
        while self._rx_delayed and self._rx_delayed[0][0] <= self.step:
            self._command(self._rx_delayed.popleft()[1])

    # -- the valve-command watchdog ---------------------------------------------------------
    def _valve_voltage(self) -> float:
        """The command to apply now: 0 V when the watchdog is tripped (stale or disabled)."""
        age_steps = self.step - self._cmd_seen_step if self._cmd_seen_step >= 0 else 10 ** 9
        stale = age_steps * self.period >= self.options.valve_timeout_s - 1e-12
        if stale != self._stale and self._cmd_seen_step >= 0:
            # Timeouts are events on their own, even while the controller already said
            # Enable = 0: a controller that dies in FAULT is still a lost controller.
            self.watchdog_events.append({
                "t": self.step * self.period,
                "event": "valve-command timeout" if stale else "valid commands again",
                "reason": (f"no valid valve command for {age_steps * self.period * 1e3:.1f} ms"
                           if stale else ""),
                "last_command_t": self._cmd_seen_step * self.period})
        self._stale = stale
        tripped = stale or not self.enable
        if tripped != self.watchdog_tripped and self._cmd_seen_step >= 0 and not stale:
            self.watchdog_events.append({
                "t": self.step * self.period,
                "event": "spool centred" if tripped else "spool released",
                "reason": "Enable = 0" if tripped else "Enable = 1",
                "last_command_t": self._cmd_seen_step * self.period})
        self.watchdog_tripped = tripped
        if tripped:
            return 0.0
        u = self.u_cmd
        limit = self.params.rated_voltage
        return limit if u > limit else -limit if u < -limit else u

    # -- sending ----------------------------------------------------------------------------
    def _send_frame(self, name: str, msg: can.Message) -> int:
        """Send one sensor frame through the fault injector; returns copies put on the bus."""
        plan = self.injector.tx_plan(name)
        if plan.drop:
            return 0
        if plan.delay_steps:
            self._pending.append((self.step + plan.delay_steps, msg.arbitration_id,
                                  bytes(msg.data)))
            return 0
        out = msg
        if plan.corrupt:
            data = bytearray(msg.data)
            arb, length = corrupt_in_place(data, plan.corrupt, msg.arbitration_id, seal)
            out = can.Message(arbitration_id=arb, data=data[:length], dlc=length,
                              is_extended_id=False)
        sender = self._senders.get(name) if out is msg else None
        if sender is not None:   # lockstep: the same datagram, packed once
            sender.send()
            for _ in range(plan.copies):
                sender.send()
        else:
            self.bus.send(out)
            for _ in range(plan.copies):
                self.bus.send(out)
        self.sent[name] += 1 + plan.copies
        return (1 + plan.copies) if out.arbitration_id == msg.arbitration_id else 0

    def _release_delayed(self, pressures: bool) -> int:
        """Send the delayed frames now due: the ChamberPressures-ID ones (``pressures``) or the
        others. Returns how many ChamberPressures-ID frames were sent."""
        if not self._pending or self._pending[0][0] > self.step:
            return 0
        markers = 0
        prs_id = self.codecs.chamber_pressures.frame_id
        keep = deque()
        while self._pending and self._pending[0][0] <= self.step:
            item = self._pending.popleft()
            _due, arb, data = item
            if (arb == prs_id) != pressures:
                keep.append(item)
                continue
            self.bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
            if arb == prs_id:
                markers += 1
        self._pending.extendleft(reversed(keep))
        return markers

    def _listen_until(self, deadline_ns: int) -> None:
        """Realtime: read commands as they arrive (``bus.recv`` with a timeout, no busy wait)
        until ``deadline_ns`` (monotonic). Each becomes the newest command, applied at the next
        actuation instant; its arrival time is its receive timestamp."""
        recv = self.bus.recv
        monotonic_ns = time.monotonic_ns
        while True:
            remaining = deadline_ns - monotonic_ns()
            if remaining <= 0:
                return
            msg = recv(remaining * 1e-9)
            if msg is None:
                return
            self._receive(msg)

    def _heartbeat(self, flags: int, force: bool = False) -> None:
        """Every heartbeat period and on any change of state, fault code or flags."""
        key = (int(self.state) << 16) | (self.fault_code << 8) | flags  # an int: no allocation
        if not force and key == self._last_hb_key and \
                self.step - self._last_hb_step < self._hb_steps:
            return
        plan = self.injector.tx_plan("BenchHeartbeat")
        self._last_hb_key = key
        self._last_hb_step = self.step
        self.codecs.bench_heartbeat.pack_into(self._msg_hb.data, int(self.state),
                                              self.fault_code, flags,
                                              min(self.late_ticks, 0xFFFF), self._hb_counter)
        self._hb_counter = (self._hb_counter + 1) & 0xFF
        if not plan.drop:
            self.bus.send(self._msg_hb)
            self.sent["BenchHeartbeat"] += 1

    def _emergency(self, code: int) -> None:
        self.codecs.bench_emergency.pack_into(self._msg_em.data, code, int(self.state), 0,
                                              self._em_counter)
        self._em_counter = (self._em_counter + 1) & 0xFF
        self.bus.send(self._msg_em)
        self.sent["BenchEmergency"] += 1

    # -- the loop -----------------------------------------------------------------------------
    def _capacity(self) -> int:
        if self.options.capacity:
            return self.options.capacity
        seconds = (self.options.duration_s + 10.0) if self.options.duration_s else 600.0
        return int(seconds / self.period) + 16

    def _wait_for_controller(self) -> bool:
        """Lockstep start: heartbeats every 100 ms (wall) until the controller's is seen."""
        deadline = time.monotonic() + self.options.lockstep_start_timeout_s
        next_hb = 0.0
        while not self.stop_event.is_set() and time.monotonic() < deadline:
            if time.monotonic() >= next_hb:
                self._heartbeat(FLAG_LOCKSTEP | FLAG_WATCHDOG, force=True)
                next_hb = time.monotonic() + self.options.heartbeat_period_s
            msg = self.bus.recv(0.02)
            if msg is not None:
                self._receive(msg)
            if self.controller_heartbeats:
                return True
        return False

    def run(self) -> dict:
        """Run until stopped (``stop_event``, SIGINT/SIGTERM handlers) or ``duration_s``.

        Returns:
            The summary dict (also written to ``options.summary_path``).
        """
        opts = self.options
        period = self.period
        if opts.record_path is not None:
            self.records = MappedRecords(opts.record_path, BENCH_RECORD, self._capacity())
        rec = self.records.views if self.records is not None else None
        self._rec_arrival = rec["arrival_us"] if rec is not None else None
        self._rec_cycle = rec["cycle"] if rec is not None else None
        plant = self.plant
        injector = self.injector
        enc_codec = self.codecs.encoder_position
        prs_codec = self.codecs.chamber_pressures
        acc_codec = self.codecs.accelerometer
        accel = self.sensors.accelerometer
        msg_enc, msg_prs, msg_acc = self._msg_enc, self._msg_prs, self._msg_acc
        clock = self.clock
        stop = self.stop_event
        lockstep = self.lockstep
        monotonic_ns = time.monotonic_ns
        max_steps = (int(round(opts.duration_s / period)) if opts.duration_s else None)
        self.state = State.RUN
        started = not lockstep or self._wait_for_controller()
        if not started and not stop.is_set():
            self.error = "no controller heartbeat within the lockstep start timeout"
        clock.start()
        last_tick = 0
        bench_fault_active = 0
        period_ns = self.period_ns
        d_ns = self.actuation_ns
        # D in (T, 2T]: the command is latched at the tick and acts D - T later (a pipeline
        # stage: the whole period to arrive). The instant within a period: d_apply in (0, T].
        latch = d_ns > period_ns
        d_apply = d_ns - period_ns if latch else d_ns
        at_tick = d_apply == period_ns        # the instant is the tick itself
        d_s = d_apply * 1e-9
        rest_s = (period_ns - d_apply) * 1e-9
        guard_ns = self._listen_guard_ns
        presampled = False    # lockstep: the next step's raw sensor samples are in ``raw``
        try:
            while started and not stop.is_set():
                k = self.step
                if max_steps is not None and k >= max_steps:
                    break
                t = k * period
                t_ns = k * period_ns
                injector.begin_step(t)
                self._late_step = 0
                self._arrival_us = -1
                self._act_delay_us = -1
                if not lockstep:
                    self._drain()  # what arrived before this tick (receive timestamps)
                if at_tick:  # the instant t_(k-1) + d_apply = t_k
                    self._apply(self._latched if latch else self._select(), t_ns)
                if latch:
                    self._latched = self._select()  # for the instant t_k + d_apply
                # Bench-side emergency (fault injection)
                code = injector.bench_fault_code()
                if code != bench_fault_active:
                    if code:
                        self.state = State.FAULT
                        self.fault_code = code
                        self._emergency(code)
                    else:
                        self.state = State.RUN
                        self.fault_code = 0
                    bench_fault_active = code
                # Sample the sensors at t_k and send; the alive counter is the step's (lost
                # ticks show as lost frames), AppliedEcho the command acting at t_k. Lockstep
                # drew the raw samples already, while waiting for the last command.
                if presampled:
                    presampled = False
                else:
                    raw = self._sample_raw()
                y_raw, p1_raw, p2_raw, a_raw = raw
                y_meas = injector.position(y_raw)
                p1_meas, p2_meas = injector.pressures(p1_raw, p2_raw)
                counter = k & 0xFF
                contact = plant.end_stop_contact != 0
                applied = self.applied_echo
                status = (0x03 if contact else 0x01) | (0x04 if applied < 0 else 0)
                enc_codec.pack_into(msg_enc.data, y_meas, status, applied & 0xFF, counter)
                prs_codec.pack_into(msg_prs.data, p1_meas, p2_meas, 0x01, counter)
                wall = monotonic_ns()
                # ChamberPressures-ID frames last (the controller's lockstep trigger), so that
                # the other frames of this step are in when it computes; delayed frames before
                # this step's own of the same kind (alive counters in order).
                markers = 0
                if self._pending:  # delayed frames due now, each kind before this step's own
                    self._release_delayed(False)
                self._send_frame("EncoderPosition", msg_enc)
                if accel is not None:
                    acc_codec.pack_into(msg_acc.data, a_raw, 0x01, counter)
                    self._send_frame("Accelerometer", msg_acc)
                if self._pending:
                    markers = self._release_delayed(True)
                markers += self._send_frame("ChamberPressures", msg_prs)
                u = self.u_active
                stepped = lockstep and markers > 0
                load = injector.load_force()
                plant_y, plant_v, plant_a = plant.y, plant.v, plant.a  # the truth at t_k
                plant_p1, plant_p2 = plant.p1, plant.p2
                plant.external_force = load
                if stepped:
                    # Lockstep: do what does not depend on this step's command while the
                    # controller computes it (the two processes overlap): integrate the whole
                    # period when the instant is the tick (D = T) or latched (D > T), else up
                    # to t_k + D (the same arithmetic in the same order as below); write the
                    # step's record but for the command's fields; then draw the next step's
                    # raw sensor samples (each sensor its own noise stream: the same values as
                    # drawn at the next step's start).
                    if at_tick:
                        plant.step(u)
                    else:
                        plant.step(u, d_s)
                        if latch:
                            self._apply(self._latched, t_ns + d_apply)
                            plant.step(self.u_active, rest_s)
                    if at_tick or latch:   # (D < T: the command's instant is still to come)
                        # (the command awaited below does not change these: it acts at t_k+1)
                        flags = self._flags(contact)
                        if rec is not None:
                            i = k % self.records.capacity
                            rec["valid"][i] = 0
                            self._record_step(rec, i, k, t, wall, plant_y, plant_v, plant_a,
                                              plant_p1, plant_p2, y_meas, p1_meas, p2_meas, u,
                                              load, counter, applied, flags)
                        raw = self._sample_raw()
                        presampled = True
                    self._await_commands(markers)
                    if not at_tick and not latch:
                        self._apply(self._select(), t_ns + d_apply)
                        plant.step(self.u_active, rest_s)
                if not presampled:
                    flags = self._flags(contact)
                self._heartbeat(flags)
                if not stepped:
                    # Advance the physics over [t_k, t_k+1]: the acting command until the
                    # instant t_k + D, the newest one from there (D = T: the next tick).
                    if at_tick:
                        plant.step(u)
                    else:
                        plant.step(u, d_s)
                        if not lockstep and not latch:
                            self._listen_until(clock.planned_ns + d_apply)
                        self._apply(self._latched if latch else self._select(), t_ns + d_apply)
                        plant.step(self.u_active, rest_s)
                if rec is not None:
                    i = k % self.records.capacity
                    if not presampled:   # not written before the command came
                        rec["valid"][i] = 0
                        self._record_step(rec, i, k, t, wall, plant_y, plant_v, plant_a,
                                          plant_p1, plant_p2, y_meas, p1_meas, p2_meas, u,
                                          load, counter, applied, flags)
                    # the command's fields (lockstep: the one just awaited)
                    rec["u_cmd"][i] = self.u_cmd
                    rec["command_echo"][i] = self.command_echo
                    rec["arrival_us"][i] = self._arrival_us if lockstep else -1
                    rec["late"][i] = self._late_step if self._late_step < 255 else 255
                    rec["valid"][i] = 1
                if not lockstep:
                    # Commands of this period, read as they come, until just before the tick
                    # (still in step k: their sample steps and due instants count from it).
                    self._listen_until(clock.planned_ns + period_ns - guard_ns)
                self.step = k + 1
                clock.wait()  # lockstep: no wait, tick = step (the guards' simulated time)
                if not lockstep:
                    skipped = clock.tick - last_tick - 1
                    last_tick = clock.tick
                    if skipped > 0:  # the loop overran: keep bench time = wall time
                        self.late_ticks += skipped
                        for _ in range(skipped):
                            # The valve watchdog and the actuation instants run on bench steps
                            # here too: a stall of the bench must not hold a stale command
                            # longer than its timeout.
                            s_ns = self.step * period_ns
                            if at_tick:
                                self._apply(self._latched if latch else self._select(), s_ns)
                            if latch:
                                self._latched = self._select()
                            if at_tick:
                                plant.step(self.u_active)
                            else:
                                plant.step(self.u_active, d_s)
                                plant.step(self._apply(self._latched if latch
                                                       else self._select(), s_ns + d_apply),
                                           rest_s)
                            self.step += 1
        finally:
            self.state = State.STOPPED
            try:
                self._heartbeat(0, force=True)
            except can.CanError:
                pass
            if self.records is not None:
                self.send_timing = self._send_timing()
                self.actuation_timing = self._actuation_timing()
                self.records.close()
        summary = self.summary()
        if opts.summary_path is not None:
            Path(opts.summary_path).write_text(json.dumps(summary, indent=2) + "\n")
        return summary

    def _sample_raw(self) -> tuple:
        """The sensors' readings of the plant now, before any injected fault: position (m),
        chamber pressures (Pa), acceleration (m/s^2; 0.0 without an accelerometer)."""
        plant, sensors = self.plant, self.sensors
        accel = sensors.accelerometer
        return (sensors.encoder.sample(plant.y), sensors.pressure_1.sample(plant.p1),
                sensors.pressure_2.sample(plant.p2),
                accel.sample(plant.a) if accel is not None else 0.0)

    def _flags(self, contact: bool) -> int:
        """The heartbeat's and the record's ``Flags`` now (``contact``: at an end stop)."""
        return ((FLAG_WATCHDOG if self.watchdog_tripped else 0)
                | (FLAG_END_STOP if contact else 0)
                | (FLAG_FAULT_INJECTION if self.injector.active else 0)
                | (FLAG_LOCKSTEP if self.lockstep else 0))

    def _record_step(self, rec, i, k, t, wall, y, v, a, p1, p2, y_meas, p1_meas, p2_meas, u,
                     load, counter, applied, flags) -> None:
        """Step ``k``'s record in slot ``i``, but for the fields of the command received in it
        (``u_cmd``, ``command_echo``, ``arrival_us``, ``late``) and ``valid``, which the loop
        writes once that command is in. Truth at t_k (m, m/s, m/s^2, Pa), the sensors' values
        as sent, the acting command ``u`` (V), the load (N)."""
        rec["cycle"][i] = k
        rec["t"][i] = t
        rec["wall_ns"][i] = wall
        rec["y"][i] = y
        rec["v"][i] = v
        rec["a"][i] = a
        rec["p1"][i] = p1
        rec["p2"][i] = p2
        rec["y_meas"][i] = y_meas
        rec["p1_meas"][i] = p1_meas
        rec["p2_meas"][i] = p2_meas
        rec["u"][i] = u
        rec["load_n"][i] = load
        rec["encoder_counter"][i] = counter
        rec["applied_echo"][i] = applied
        rec["act_delay_us"][i] = self._act_delay_us
        rec["flags"][i] = flags
        rec["state"][i] = int(self.state)

    def _actuation_timing(self) -> dict | None:
        """Sample-to-actuation delays (us) of the commands that acted, and (realtime) the
        sample-to-arrival latency of every command with the fraction that would miss a few
        candidate actuation delays D (to choose D from measurement)."""
        from hil.rt.jitter import percentiles

        v = self.records.views
        n = min(self.step, self.records.capacity)
        valid = v["valid"][:n] == 1
        act = v["act_delay_us"][:n][valid]
        act = act[act >= 0].astype(np.int64)
        out = {"act_delay_us": percentiles(act, 1.0)}
        if not self.lockstep:
            arr = v["arrival_us"][:n][valid]
            arr = arr[arr >= 0].astype(np.int64)
            out["arrival_us"] = percentiles(arr, 1.0)
            period_us = self.period_ns / 1000.0
            out["late_fraction_if_D"] = {
                f"{f * period_us:g} us": (float(np.mean(arr > f * period_us)) if len(arr)
                                          else None) for f in (0.3, 0.5, 0.7, 0.9, 1.0)}
        return out

    def _send_timing(self) -> dict | None:
        """Intervals between the bench's sensor-frame sends (wall time), in microseconds."""
        if self.lockstep or self.records is None:
            return None
        from hil.rt.jitter import percentiles

        v = self.records.views
        n = min(self.step, self.records.capacity)
        valid = v["valid"][:n] == 1
        order = np.argsort(v["cycle"][:n][valid], kind="stable")
        wall = v["wall_ns"][:n][valid][order]
        return percentiles(np.diff(wall)) if len(wall) > 1 else None

    def summary(self) -> dict:
        """What the bench saw and did (for the launcher's report)."""
        return {
            "send_interval_us": self.send_timing,
            "actuation": {
                "delay_s": self.actuation_ns * 1e-9,
                "rule": "the newest valid command acts from each instant t_k + D; a command "
                        "arriving after t_s + D (s: its sample) is late and acts one instant "
                        "later (the previous one held)",
                "commands_applied": self.commands_applied,
                "commands_late": self.commands_late,
                "commands_overtaken": self.commands_overtaken,
                "timing": self.actuation_timing,
            },
            "realtime_granted": self.realtime_granted,
            "plant_engine": self.plant.engine,
            "steps": self.step,
            "bench_time_s": self.step * self.period,
            "clock": self.clock.name,
            "late_ticks": self.late_ticks,
            "lockstep_stalls": self.stalls,
            "lockstep_spin_backoffs": self._reader.spin_backoffs,
            "frames_sent": dict(self.sent),
            "valve_command_frames": self.command_guard.counts(),
            "controller_heartbeat_frames": self.heartbeat_guard.counts(),
            "unknown_id": self.unknown_id,
            "own_echo": self.own_echo,
            "watchdog_events": list(self.watchdog_events),
            "controller_emergencies": list(self.controller_emergencies),
            "faults": self.injector.scenario.describe(),
            "fault_hits": self.injector.hits(),
            "last_command_v": self.u_cmd,
            "last_enable": self.enable,
            "watchdog_tripped_at_end": self.watchdog_tripped,
            "pressure_clamps": getattr(self.plant, "pressure_clamps", 0),
            "record": self.records.describe() if self.records is not None else None,
            "error": self.error,
        }
