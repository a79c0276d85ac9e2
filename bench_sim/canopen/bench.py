"""The bench as CANopen devices: the plant behind a CiA 408 valve, a CiA 406 encoder and CiA 404
pressure transducers, on one python-can bus (``hil bench --profile canopen``).

All three devices share the plant and one receive loop. Every SYNC is a sampling instant::

    SYNC k arrives  ->  devices apply the synchronous RPDO data received since SYNC k-1
                        (the valve's setpoint, control word: its state machine runs)
                    ->  the sensors sample the plant at this instant (bench_sim.sensors, faults)
                    ->  synchronous TPDOs go out, in COB-ID order (as arbitration would send them)
                    ->  an event-driven RPDO (transmission type 255) acts when it arrives

Lockstep (``--clock lockstep``): the bench advances exactly one period per SYNC; SYNC k is at
bench time ``k * period``; with an event-driven valve RPDO it waits (wall-clock timeout, counted
as a stall) for that RPDO before it integrates ``[t_k, t_k+1]``, so the command computed from the
sample of SYNC k acts over that period, as in the native profile's lockstep; with a synchronous
RPDO (type 1) it acts from SYNC k+1 on. While no SYNC comes, bench time stands still and the
devices send their heartbeats on wall time; after ``lockstep_timeout_s`` without SYNC (once SYNCs
have started) the bench advances one period anyway (a stall: the valve's own SYNC and RPDO
monitoring then see the silence).

Realtime: the plant is integrated in wall time (``time.monotonic_ns``) up to each received frame
and each 1 ms housekeeping tick; a SYNC samples at its arrival; once the period's command is in,
the plant is integrated ahead to just before the next SYNC is due (so a SYNC's TPDOs do not wait
for a whole period of integration; a SYNC that comes more than ``ahead_margin_s`` early samples
the state at most that far ahead); device timers (heartbeats, event timers, deadline monitoring)
run on bench time = wall time since start.

One record row (``bench_sim.process.BENCH_RECORD``, the same as the native bench's) per SYNC: the
truth at the sampling instant, what was sent, the spool voltage applied from that instant on;
``encoder_counter`` is the SYNC count modulo 256 (the controller records its own SYNC count, so
``hil run``'s analysis pairs them like alive counters). In realtime a housekeeping tick without
SYNC for 1.5 periods adds a row with ``encoder_counter = -1`` (the bench truth while SYNC is lost).
The row's ``FLAG_WATCHDOG`` bit says the spool is centred because the valve does not follow its
setpoint (not ACTIVE in OPERATIONAL, spool at 0), as the native bench's watchdog flag does.

Fault injection (``bench_sim.faults``): sensor-value faults (freeze_encoder, noise), load_step and
bench_fault (the valve faults with EMCY 0xFF00 + code) apply as in the native profile; frame faults
map to the CANopen frames (EncoderPosition -> the encoder's TPDO1, ChamberPressures -> the
pressures' TPDO1, ValveCommand -> the valve's RPDO1, BenchHeartbeat -> every device heartbeat)
for drop, delay and duplicate, and corrupt with mode ``length`` (one byte short); other corrupt
modes act on E2E bytes that CANopen frames do not have and are refused. The profile's own faults:
``drop`` of frame ``Sync`` (the devices miss the manager's SYNC: no RPDO applied, no sample, no
TPDO; in lockstep the bench still advances one period per SYNC on the wire and records the row
with ``encoder_counter = -1``), ``nmt`` (a device goes to PRE-OPERATIONAL or STOPPED on its own)
and ``sdo_abort`` (a device answers SDO requests to one object with an abort code).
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

from bench_sim.canopen.profiles import EncoderDevice, PressureDevice, ValveDevice
from bench_sim.faults import CANOPEN_FRAMES, FaultInjector, Scenario
from bench_sim.model import Plant, bench_plant_request
from bench_sim.params import BenchParams
from bench_sim.process import BENCH_RECORD, FLAG_END_STOP, FLAG_FAULT_INJECTION, FLAG_LOCKSTEP, \
    FLAG_WATCHDOG
from bench_sim.sensors import sensors_from_params
from hil.canopen.config import CanopenNetwork
from hil.canopen.protocol import DSM, OPERATIONAL, SYNC_COUNTER_MAX, SYNC_ID
from hil.errors import UserInputError
from hil.rt.clocks import Clock
from hil.rt.busio import pending_reader
from hil.rt.mapped import MappedRecords
from hil.rt.states import State

__all__ = ["CanopenBenchNode", "CanopenBenchOptions", "FRAME_FAULT_TARGETS", "check_faults"]

#: native frame names of bench_sim.faults -> the CANopen frame they act on here
FRAME_FAULT_TARGETS = {"EncoderPosition": "encoder:TPDO1", "ChamberPressures": "pressures:TPDO1",
                       "ValveCommand": "valve:RPDO1", "BenchHeartbeat": ":HEARTBEAT"}


def check_faults(scenario: Scenario) -> None:
    """Raise UserInputError for a fault the CANopen profile cannot apply (module docstring)."""
    for f in scenario.faults:
        if f.kind == "corrupt" and f.mode != "length":
            raise UserInputError(
                f"fault {f.describe()} ({f.origin or 'flag'}): corrupt mode '{f.mode}' acts on "
                "the native profile's alive counter and CRC; CANopen PDOs have neither (use "
                "mode=length)")
        if f.kind in ("drop", "delay", "duplicate", "corrupt") and \
                f.frame not in FRAME_FAULT_TARGETS and f.frame not in CANOPEN_FRAMES:
            raise UserInputError(f"fault {f.describe()} ({f.origin or 'flag'}): frame {f.frame} "
                                 f"has no CANopen counterpart (one of "
                                 f"{', '.join(tuple(FRAME_FAULT_TARGETS) + CANOPEN_FRAMES)})")


@dataclass
class CanopenBenchOptions:
    """Run options of the CANopen bench.

    Attributes:
        duration_s: stop after this much bench time (s); None = until stopped.
        run_duration_s: the length (s) of the run this bench serves when it is stopped from
            outside (``hil run``); None: ``duration_s``. A lockstep bench of 15 s or more takes
            the compiled plant where cached (:func:`bench_sim.model.bench_plant_request`).
        lockstep_timeout_s: lockstep: wall time without SYNC (after the first) before a stall
            step, and the wait for an event-driven RPDO.
        heartbeat_wait_s: lockstep: heartbeat interval while bench time stands still (wall, s).
        record_path, summary_path: ``bench.npy`` and the JSON summary (None = not written).
        capacity: record slots (default: duration + 30 s, or 10 minutes).
    """

    duration_s: float | None = None
    run_duration_s: float | None = None
    lockstep_timeout_s: float = 2.0
    heartbeat_wait_s: float = 0.1
    record_path: Path | None = None
    summary_path: Path | None = None
    capacity: int | None = None


class CanopenBenchNode:
    """The simulated bench as three CANopen devices on a python-can bus.

    Args:
        bus: an open python-can bus (not closed by the node).
        network: :func:`hil.canopen.config.load_network` (node IDs, EDS files, encoder zero).
        params: bench parameters.
        clock: realtime or lockstep clock at the plant period (realtime: housekeeping ticks).
        scenario: faults to inject.
        options: :class:`CanopenBenchOptions`.
        x0: initial plant state.

    Raises:
        UserInputError: a fault the CANopen profile cannot apply (see the module docstring).
    """

    #: realtime: integrate ahead up to this long before the next SYNC is due (s)
    ahead_margin_s = 0.15e-3
    #: realtime: a SYNC handled more than this long after its kernel receive time is stale (s)
    stale_sync_s = 0.5e-3

    def __init__(self, bus: can.BusABC, network: CanopenNetwork, params: BenchParams,
                 clock: Clock, scenario: Scenario | None = None,
                 options: CanopenBenchOptions | None = None, x0=None):
        self.bus = bus
        self.network = network
        self.params = params
        self.clock = clock
        self.options = options or CanopenBenchOptions()
        self.period = params.period
        self.period_ns = int(round(self.period * 1e9))
        if abs(clock.period_s - self.period) > 1e-12:
            raise ValueError(f"clock period {clock.period_s} s differs from the plant period "
                             f"{self.period} s")
        self.lockstep = clock.simulated
        scenario = scenario or Scenario()
        check_faults(scenario)
        self.injector = FaultInjector(scenario, self.period)
        self._fault_frames = {v: k for k, v in FRAME_FAULT_TARGETS.items() if v[0] != ":"}
        self._has_frame_faults = any(f.kind in ("drop", "delay", "duplicate", "corrupt")
                                     for f in scenario.faults)
        self._has_sync_faults = any(f.frame == "Sync" for f in scenario.faults)
        self._has_nmt_faults = any(f.kind == "nmt" for f in scenario.faults)
        self._has_sdo_aborts = any(f.kind == "sdo_abort" for f in scenario.faults)
        self.syncs_hidden = 0           # SYNCs on the wire the fault injection kept from devices
        self.sdo_aborts_sent: list[dict] = []
        self._sync_hidden = False
        # Compiled where cached in long lockstep runs, with HIL_JIT=on (hil.jit.choose_engine)
        opts = self.options
        self.plant = Plant(params, x0, engine=bench_plant_request(clock.simulated, opts.duration_s,
                                                                  opts.run_duration_s))
        self.sensors = sensors_from_params(params)
        self.sent: dict[str, int] = {}
        self._delayed: deque = deque()          # (due step, frame name, can.Message copy)
        self._rx_delayed: deque = deque()       # (due step, arbitration id, data)
        net = network
        self.valve = ValveDevice(net.valve.node_id, net.valve.eds, self._send,
                                 rated_voltage_v=params.rated_voltage)
        self.encoder = EncoderDevice(net.encoder.node_id, net.encoder.eds, self._send,
                                     zero_steps=net.encoder.settings["zero_steps"])
        prs = self.sensors.pressure_1
        self.pressures = PressureDevice(net.pressures.node_id, net.pressures.eds, self._send,
                                        range_min_pa=getattr(prs, "range_min", 0.0),
                                        range_max_pa=getattr(prs, "range_max", 250e5))
        #: transmission order at a SYNC: by node ID, i.e. by TPDO COB-ID, as arbitration sends
        self.devices = tuple(sorted((self.valve, self.encoder, self.pressures),
                                    key=lambda d: d.node_id))
        self._own_ids = set()
        for d in self.devices:
            self._own_ids |= {0x80 + d.node_id, 0x700 + d.node_id, 0x580 + d.node_id}
            self._own_ids |= {base + d.node_id for base in (0x180, 0x280, 0x380, 0x480)}
        self.stop_event = threading.Event()
        self.step = 0
        self.syncs = 0
        self.syncs_missed = 0           # SYNCs never seen, from gaps in the SYNC counter
        self.sync_counter_seen = -1
        self.stalls = 0
        self.rpdo_arrivals = 0
        self.late_ticks = 0
        self.syncs_stale = 0            # realtime: SYNCs handled too late to sample (see below)
        self.sync_lag_max_ns = 0        # realtime: longest SYNC arrival -> handling, ns
        self.free_rows = 0
        self.own_echo = 0
        self.unknown_id = 0
        self.state = State.INIT
        self.records: MappedRecords | None = None
        self.error: str | None = None
        self.realtime_granted: dict | None = None
        self.u_applied = 0.0
        self._y_meas = 0.0
        self._p1_meas = 0.0
        self._p2_meas = 0.0
        self._wall = 0
        self._t0_wall_ns = 0
        self._bench_fault = 0

    # -- sending -----------------------------------------------------------------------------
    def _send(self, name: str, msg: can.Message) -> None:
        """Every device frame goes out here: fault-injection plan, counters."""
        copies = 1
        if self._has_frame_faults:
            native = self._fault_frames.get(name)
            if native is None and name.endswith(":HEARTBEAT"):
                native = "BenchHeartbeat"
            if native is not None:
                plan = self.injector.tx_plan(native)
                if plan.drop:
                    return
                if plan.delay_steps:
                    self._delayed.append((self.step + plan.delay_steps, name,
                                          can.Message(arbitration_id=msg.arbitration_id,
                                                      data=bytes(msg.data),
                                                      is_extended_id=False)))
                    return
                if plan.corrupt:
                    msg = can.Message(arbitration_id=msg.arbitration_id,
                                      data=bytes(msg.data[:-1]), is_extended_id=False)
                copies += plan.copies
        for _ in range(copies):
            self.bus.send(msg)
        self.sent[name] = self.sent.get(name, 0) + copies

    def _release_delayed(self) -> None:
        while self._delayed and self._delayed[0][0] <= self.step:
            _due, name, msg = self._delayed.popleft()
            self.bus.send(msg)
            self.sent[name] = self.sent.get(name, 0) + 1

    # -- receiving ---------------------------------------------------------------------------
    def _now_ns(self) -> int:
        """Bench time (ns): the step's time in lockstep, wall time since start in realtime."""
        if self.lockstep:
            return self.step * self.period_ns
        return time.monotonic_ns() - self._t0_wall_ns

    def _dispatch(self, msg: can.Message, now_ns: int) -> bool:
        """Route one frame to the devices; returns True for a SYNC (the caller samples)."""
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            self.unknown_id += 1
            return False
        arb = msg.arbitration_id
        if arb == self.valve.sync_id or arb == SYNC_ID:
            self._sync_hidden = False
            if self._has_sync_faults:
                self.injector.begin_step(self.step * self.period if self.lockstep
                                         else now_ns * 1e-9)
                if self.injector.tx_plan("Sync").drop:
                    self._sync_hidden = True
                    self.syncs_hidden += 1
            return True
        if arb in self._own_ids:
            self.own_echo += 1     # udp_multicast delivers a node's own frames back to it
            return False
        data = msg.data
        if self._has_sdo_aborts and self._sdo_abort(arb, data, now_ns):
            return False
        if arb == self._valve_rpdo_id():
            self.rpdo_arrivals += 1       # on the wire, whatever the fault injection does
        if self._has_frame_faults and arb == self._valve_rpdo_id():
            plan = self.injector.tx_plan("ValveCommand")
            if plan.drop:
                return False
            if plan.delay_steps:
                self._rx_delayed.append((self.step + plan.delay_steps, arb, bytes(data)))
                return False
            if plan.corrupt:
                data = bytes(data[:-1])
        handled = False
        for dev in self.devices:
            handled |= dev.receive(arb, data, now_ns)
        if not handled:
            self.unknown_id += 1
        return False

    def _sdo_abort(self, arb: int, data, now_ns: int) -> bool:
        """Fault injection ``sdo_abort``: answer an SDO request with the abort code. True if
        the request was answered so (the device's SDO server never sees it)."""
        if len(data) != 8 or (data[0] >> 5) not in (1, 2):   # initiate download / upload
            return False
        for dev in self.devices:
            if arb != dev.sdo_rx_id:
                continue
            index, sub = data[1] | (data[2] << 8), data[3]
            self.injector.begin_step(self.step * self.period if self.lockstep else now_ns * 1e-9)
            code = self.injector.sdo_abort(dev.name, index, sub)
            if not code:
                return False
            dev.send_sdo_abort(index, sub, code)
            self.sdo_aborts_sent.append({"t": now_ns * 1e-9, "node": dev.name,
                                         "node_id": dev.node_id, "index": index,
                                         "subindex": sub, "abort_code": code})
            return True
        return False

    def _note_sync_counter(self, msg: can.Message) -> None:
        """Keep the SYNC's counter byte and count the SYNCs a gap in it says were never seen
        (lost on the bus or in a full receive queue: udp_multicast drops silently)."""
        counter = msg.data[0] if len(msg.data) else -1
        last = self.sync_counter_seen
        if counter >= 1 and last >= 1:
            self.syncs_missed += (counter - last - 1) % SYNC_COUNTER_MAX
        self.sync_counter_seen = counter

    def _valve_rpdo_id(self) -> int:
        rpdos = self.valve.rpdos
        return rpdos[0].cob_id if rpdos else -1

    def _release_rx_delayed(self, now_ns: int) -> None:
        while self._rx_delayed and self._rx_delayed[0][0] <= self.step:
            _due, arb, data = self._rx_delayed.popleft()
            for dev in self.devices:
                dev.receive(arb, data, now_ns)

    def _apply_sync(self, now_ns: int) -> None:
        """A SYNC reached the devices: each applies its synchronous RPDO data; counted."""
        for dev in self.devices:
            dev.sync_apply(now_ns)
        self.syncs += 1

    # -- one sampling instant ------------------------------------------------------------------
    def _sample_instant(self, now_ns: int, sync: bool, sync_counter: int) -> None:
        """Apply synchronous RPDOs, sample, send the synchronous TPDOs, run the device timers,
        record (no integration)."""
        t = now_ns * 1e-9
        injector = self.injector
        injector.begin_step(self.step * self.period if self.lockstep else t)
        if self._has_nmt_faults:
            self._nmt_faults(now_ns)
        code = injector.bench_fault_code()
        if code != self._bench_fault:
            self._bench_fault = code
            self.state = State.FAULT if code else State.RUN
        self.valve.set_bench_fault(code)
        self._release_rx_delayed(now_ns)
        if sync:
            self._apply_sync(now_ns)
        plant = self.plant
        sensors = self.sensors
        y_meas = injector.position(sensors.encoder.sample(plant.y))
        p1_meas, p2_meas = injector.pressures(sensors.pressure_1.sample(plant.p1),
                                              sensors.pressure_2.sample(plant.p2))
        self.encoder.sample(y_meas, t)
        self.pressures.sample(p1_meas, p2_meas, plant.p1, plant.p2)
        self._y_meas, self._p1_meas, self._p2_meas = y_meas, p1_meas, p2_meas
        self._wall = time.monotonic_ns()
        if sync:
            for dev in self.devices:
                dev.sync_transmit()
        # Timers after the TPDOs: they are not part of the sample, and the TPDOs go out sooner.
        self._release_delayed()
        for dev in self.devices:
            dev.tick(now_ns)
        if sync and self.lockstep and self.valve.expects_async_rpdo():
            self._await_rpdo(now_ns)
        self.u_applied = self.valve.voltage()
        self._record(t, self.syncs & 0xFF if sync else -1)

    def _nmt_faults(self, now_ns: int) -> None:
        """Fault injection ``nmt``: a device goes to PRE-OPERATIONAL or STOPPED on its own (its
        heartbeat reports the new state at once)."""
        from hil.canopen.protocol import NMT_PRE_OPERATIONAL, NMT_STOP

        by_name = {d.name: d for d in self.devices}
        for f in self.injector.nmt_faults_starting():
            command = NMT_STOP if f.nmt_state == "stopped" else NMT_PRE_OPERATIONAL
            by_name[f.node].local_nmt(command, now_ns)

    def _await_rpdo(self, now_ns: int) -> None:
        """Lockstep, event-driven valve RPDO: block until it arrives (or the timeout: a stall).

        An RPDO the fault injection drops or delays has still arrived on the wire: the wait ends.
        """
        before = self.rpdo_arrivals
        deadline = time.monotonic() + self.options.lockstep_timeout_s
        recv = self.bus.recv
        while self.rpdo_arrivals == before and not self.stop_event.is_set():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self.stalls += 1
                return
            msg = recv(min(remaining, 0.05))
            if msg is not None and self._dispatch(msg, now_ns):
                self.stalls += 1          # a SYNC before the RPDO: the manager moved on
                self._pending_sync = msg
                return

    def _flags(self) -> int:
        contact = self.plant.end_stop_contact != 0
        valve = self.valve
        centred = valve.fraction == 0.0 and not (valve.state == DSM.ACTIVE
                                                 and valve.nmt_state == OPERATIONAL)
        return ((FLAG_WATCHDOG if centred else 0)
                | (FLAG_END_STOP if contact else 0)
                | (FLAG_FAULT_INJECTION if self.injector.active else 0)
                | (FLAG_LOCKSTEP if self.lockstep else 0))

    def _record(self, t: float, counter: int) -> None:
        if self.records is None:
            return
        rec = self.records.views
        plant = self.plant
        k = self.step if self.lockstep else self._row
        i = k % self.records.capacity
        rec["valid"][i] = 0
        rec["cycle"][i] = k
        rec["t"][i] = t
        rec["wall_ns"][i] = self._wall
        rec["y"][i] = plant.y
        rec["v"][i] = plant.v
        rec["a"][i] = plant.a
        rec["p1"][i] = plant.p1
        rec["p2"][i] = plant.p2
        rec["y_meas"][i] = self._y_meas
        rec["p1_meas"][i] = self._p1_meas
        rec["p2_meas"][i] = self._p2_meas
        rec["u"][i] = self.u_applied
        rec["u_cmd"][i] = self.valve.image[(0x6300, 1)] / 16384 * self.valve.rated_voltage_v
        rec["load_n"][i] = self.injector.load_force()
        rec["encoder_counter"][i] = counter
        rec["command_echo"][i] = -1
        rec["applied_echo"][i] = -1     # the CANopen profile has no AppliedEcho
        rec["act_delay_us"][i] = -1
        rec["arrival_us"][i] = -1
        rec["late"][i] = 0
        rec["flags"][i] = self._flags()
        rec["state"][i] = int(self.state)
        rec["valid"][i] = 1
        self._row += 1

    # -- the loops ---------------------------------------------------------------------------
    def _capacity(self) -> int:
        if self.options.capacity:
            return self.options.capacity
        seconds = (self.options.duration_s + 30.0) if self.options.duration_s else 600.0
        return int(seconds / self.period) + 16

    def run(self) -> dict:
        """Boot the devices and run until stopped (``stop_event``) or ``duration_s``.

        Returns:
            The summary (also written to ``options.summary_path``).
        """
        opts = self.options
        if opts.record_path is not None:
            self.records = MappedRecords(opts.record_path, BENCH_RECORD, self._capacity())
        self._row = 0
        self._pending_sync = None
        self.clock.start()
        self._t0_wall_ns = time.monotonic_ns()
        self.state = State.RUN
        try:
            for dev in self.devices:
                dev.boot(0)
            if self.lockstep:
                self._run_lockstep()
            else:
                self._run_realtime()
        finally:
            self.state = State.STOPPED
            if self.records is not None:
                self.records.close()
        summary = self.summary()
        if opts.summary_path is not None:
            Path(opts.summary_path).write_text(json.dumps(summary, indent=2, default=str) + "\n")
        return summary

    def _run_lockstep(self) -> None:
        opts = self.options
        stop = self.stop_event
        recv = self.bus.recv
        max_steps = int(round(opts.duration_s / self.period)) if opts.duration_s else None
        next_hb = time.monotonic() + opts.heartbeat_wait_s
        last_event = time.monotonic()
        started = False
        plant = self.plant
        while not stop.is_set():
            if max_steps is not None and self.step >= max_steps:
                break
            msg = self._pending_sync
            self._pending_sync = None
            if msg is None:
                msg = recv(0.02)
            wall = time.monotonic()
            now_ns = self.step * self.period_ns
            sync = msg is not None and self._dispatch(msg, now_ns)
            if not sync:
                if wall >= next_hb:
                    for dev in self.devices:
                        dev.heartbeat_now(now_ns)
                    next_hb = wall + opts.heartbeat_wait_s
                if started and wall - last_event > opts.lockstep_timeout_s:
                    self.stalls += 1
                    self._sample_instant(now_ns, False, 0)
                    plant.external_force = self.injector.load_force()
                    plant.step(self.u_applied)
                    self.step += 1
                    last_event = wall
                continue
            started = True
            last_event = wall
            next_hb = wall + opts.heartbeat_wait_s
            self._note_sync_counter(msg)
            self._sample_instant(now_ns, not self._sync_hidden, self.sync_counter_seen)
            plant.external_force = self.injector.load_force()
            plant.step(self.u_applied)
            self.step += 1

    def _run_realtime(self) -> None:
        """Realtime: the plant in wall time, sampled at each SYNC's arrival.

        The plant is integrated up to every frame's arrival and every 1 ms housekeeping tick.
        Once the period's command is in (the SYNC itself with a synchronous valve RPDO, else the
        event-driven RPDO after it), nothing changes the spool before the next SYNC, so the plant
        is integrated ahead right away, up to ``ahead_margin`` before the next SYNC is due: the
        SYNC then finds the plant (almost) there and its TPDOs go out after a short remainder,
        instead of after a whole period of integration (the SYNC -> TPDO latency).
        """
        opts = self.options
        stop = self.stop_event
        recv = pending_reader(self.bus).recv      # one system call a frame (hil.rt.busio)
        monotonic_ns = time.monotonic_ns
        period = self.period_ns
        margin = int(self.ahead_margin_s * 1e9)
        stale_ns = int(self.stale_sync_s * 1e9)
        # The frames' receive timestamps are CLOCK_REALTIME (s); the bench runs on MONOTONIC.
        realtime_minus_t0 = time.time_ns() - monotonic_ns() + self._t0_wall_ns
        t0 = self._t0_wall_ns
        duration_ns = int(opts.duration_s * 1e9) if opts.duration_s else None
        plant = self.plant
        valve_rpdo = self.valve.rpdos[0] if self.valve.rpdos else None
        self._plant_ns = 0               # bench time the plant has been integrated to
        next_house = period
        last_sync = -1
        grid = 0
        last_row = 0
        rpdo_seen = 0
        while not stop.is_set():
            now = monotonic_ns() - t0
            if duration_ns is not None and now >= duration_ns:
                break
            timeout = next_house - now
            msg = recv(timeout) if timeout > 0 else None
            now = monotonic_ns() - t0
            self._integrate_to(now)
            if msg is not None:
                self.step = now // period
                if self._dispatch(msg, now) and not self._sync_hidden:
                    self._note_sync_counter(msg)
                    if self._stale_sync(msg, now, realtime_minus_t0, stale_ns):
                        # The bench fell behind its receive queue (a CPU-starved process):
                        # sampling now would send TPDOs the manager takes for this SYNC's
                        # although the SYNC is long past, a hidden delay in the loop. A real
                        # device answers in microseconds; this one applies the RPDOs the SYNC
                        # releases and sends nothing (the manager sees the samples missing).
                        self._apply_sync(max(now, self._plant_ns))
                        self.u_applied = self.valve.voltage()
                    else:
                        self._sample_instant(max(now, self._plant_ns), True,
                                             self.sync_counter_seen)
                        # The SYNC grid's earliest phase: late SYNCs do not move it, an early
                        # one does, and it creeps 1 us per period towards later arrivals.
                        grid = now if last_sync < 0 else min(grid + period + 1000, now)
                        last_sync = last_row = now
                        rpdo_seen = valve_rpdo.received if valve_rpdo is not None else 0
                else:
                    self.u_applied = self.valve.voltage()
                if last_sync >= 0 and valve_rpdo is not None and (
                        valve_rpdo.synchronous or valve_rpdo.received != rpdo_seen):
                    self._integrate_to(grid + period - margin)   # ahead: the spool is fixed now
            if now >= next_house:
                self.step = now // period
                if now - last_row >= period:      # (a SYNC in this period ticked them already)
                    for dev in self.devices:
                        dev.tick(now)
                    self.u_applied = self.valve.voltage()
                if last_sync >= 0 and now - last_row > period * 3 // 2:
                    self.free_rows += 1
                    self._sample_instant(max(now, self._plant_ns), False, 0)
                    last_row = now
                late = (now - next_house) // period
                if late > 0:
                    self.late_ticks += late
                next_house += (late + 1) * period
        self.step = (monotonic_ns() - t0) // period

    def _stale_sync(self, msg: can.Message, now_ns: int, realtime_minus_t0: int,
                    stale_ns: int) -> bool:
        """Realtime: True if this SYNC is handled more than ``stale_ns`` after the kernel
        received it (counted in ``syncs_stale``; the longest such lag in ``sync_lag_max_ns``).

        A frame without a plausible receive timestamp (0, or more than 1 s away: a device clock
        of a physical interface) is never stale.
        """
        ts = msg.timestamp
        if ts <= 0.0:
            return False
        lag = now_ns - (int(ts * 1e9) - realtime_minus_t0)
        if lag > 1_000_000_000 or lag < -1_000_000_000:
            return False
        if lag > self.sync_lag_max_ns:
            self.sync_lag_max_ns = lag
        if lag > stale_ns:
            self.syncs_stale += 1
            return True
        return False

    def _integrate_to(self, t_ns: int) -> None:
        """Advance the plant to bench time ``t_ns`` with the spool held (no-op if there)."""
        if t_ns > self._plant_ns:
            self.plant.external_force = self.injector.load_force()
            self.plant.step(self.u_applied, (t_ns - self._plant_ns) * 1e-9)
            self._plant_ns = t_ns

    def summary(self) -> dict:
        """What the bench saw and did (bench.json)."""
        return {
            "profile": "canopen",
            "realtime_granted": self.realtime_granted,
            "plant_engine": self.plant.engine,
            "steps": self.step,
            "bench_time_s": self.step * self.period,
            "clock": self.clock.name,
            "syncs": self.syncs,
            "syncs_missed": self.syncs_missed,
            "syncs_hidden_by_fault": self.syncs_hidden,
            "sdo_aborts_injected": self.sdo_aborts_sent,
            "last_sync_counter": self.sync_counter_seen,
            "late_ticks": self.late_ticks,
            "syncs_stale": self.syncs_stale,
            "sync_lag_max_s": self.sync_lag_max_ns * 1e-9,
            "lockstep_stalls": self.stalls,
            "rows_without_sync": self.free_rows,
            "frames_sent": dict(self.sent),
            "own_echo": self.own_echo,
            "unknown_id": self.unknown_id,
            "devices": {d.name: d.summary() for d in self.devices},
            "valve_state_at_end": DSM.NAMES[self.valve.state],
            "watchdog_events": [{"t": e["t"], "event": f"valve {e['from']} -> {e['to']}",
                                 "reason": e["why"]} for e in self.valve.transitions],
            "faults": self.injector.scenario.describe(),
            "fault_hits": self.injector.hits(),
            "last_command_v": self.valve.voltage(),
            "pressure_clamps": getattr(self.plant, "pressure_clamps", 0),
            "record": self.records.describe() if self.records is not None else None,
            "error": self.error,
        }
