"""Node states, fault codes and the controller's supervisor (watchdog + state machine).

States (the ``State`` signal of the heartbeats in ``configs/hil.dbc``)::

    INIT ──arm()──▶ RUN ──trip(code)──▶ FAULT ──rearm() or auto──▶ RUN
      │              │                    │
      └──────────────┴──── stop() ────────┴──▶ STOPPED

In INIT, FAULT and STOPPED the controller's output is 0 V (spool centred): the supervisor says
whether the loop may apply the control law (:attr:`Supervisor.active`).

Leaving FAULT (``recovery`` option):

``latched`` (default, the safe choice for a physical bench)
    FAULT stays until :meth:`Supervisor.rearm` is called (operator action, ``hil control`` re-arm).
``auto``
    FAULT is left by itself once every trigger has been healthy for ``auto_rearm_s`` seconds
    (convenient with the simulator and in fault-injection campaigns). The trajectory restarts from
    the measured position (the loop's job).

Triggers, checked every cycle by :meth:`Supervisor.check` (a handful of comparisons, no allocation):
encoder timeout, pressure timeout, implausible position (outside ``position_limits``), implausible
pressure (outside ``pressure_limits``), too many consecutive missed deadlines, a fault/emergency
frame from the bench (:meth:`Supervisor.trip` with ``BENCH_FAULT``), a non-finite control output,
and (:meth:`Supervisor.tracking`, after the control step) a tracking error beyond a bound.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

from hil.config import Field, schema_of, setting

__all__ = ["State", "FaultCode", "WatchdogConfig", "WATCHDOG_SCHEMA", "Supervisor", "Event"]


class State(IntEnum):
    """Heartbeat ``State`` values (configs/hil.dbc)."""

    INIT = 0
    RUN = 1
    FAULT = 2
    STOPPED = 3


class FaultCode(IntEnum):
    """Heartbeat/emergency ``FaultCode`` values (configs/hil.dbc ``VAL_``)."""

    NONE = 0
    ENCODER_TIMEOUT = 1
    POSITION_IMPLAUSIBLE = 2
    PRESSURE_IMPLAUSIBLE = 3
    DEADLINE_MISSES = 4
    BENCH_FAULT = 5
    NONFINITE_OUTPUT = 6
    PRESSURE_TIMEOUT = 7
    VALVE_COMMAND_TIMEOUT = 8
    SOFT_LIMIT = 9
    OPERATOR_STOP = 10
    HEARTBEAT_LOST = 11
    TRACKING_ERROR = 12


@dataclass
class WatchdogConfig:
    """Watchdog thresholds: the ``[watchdog]`` table of configs/run.toml (SI units).

    Each field is declared by its schema :class:`~hil.config.Field` (meaning, unit, range and
    default in one place); :data:`WATCHDOG_SCHEMA` is derived from them.
    """

    encoder_timeout_s: float = setting(Field(
        float, unit="s", min=0.0, min_exclusive=True, default=3e-3,
        doc="no valid encoder frame for this long trips ENCODER_TIMEOUT"))
    pressure_timeout_s: float = setting(Field(
        float, unit="s", min=0.0, min_exclusive=True, default=5e-3,
        doc="no valid pressure frame for this long trips PRESSURE_TIMEOUT"))
    position_min_m: float = setting(Field(
        float, unit="m", default=-0.090, doc="positions below this are implausible (encoder fault)"))
    position_max_m: float = setting(Field(
        float, unit="m", default=0.090, doc="positions above this are implausible (encoder fault)"))
    pressure_min_pa: float = setting(Field(
        float, unit="Pa", default=-1e5,
        doc="pressures below this are implausible (transducer fault)"))
    pressure_max_pa: float = setting(Field(
        float, unit="Pa", default=300e5,
        doc="pressures above this are implausible (transducer fault)"))
    max_consecutive_misses: int = setting(Field(
        int, min=1, default=10, doc="this many late cycles in a row trips DEADLINE_MISSES"))
    max_tracking_error_m: float = setting(Field(
        float, unit="m", min=0.0, default=0.0,
        doc="while RUN, |measured - reference position| beyond this trips TRACKING_ERROR; "
            "0 = off"))
    recovery: str = setting(Field(
        str, choices=("latched", "auto"), default="latched",
        doc="how FAULT is left: latched until re-armed, or automatic"))
    auto_rearm_s: float = setting(Field(
        float, unit="s", min=0.0, default=0.2,
        doc="with recovery = auto: healthy this long before leaving FAULT"))


#: Schema of the ``[watchdog]`` table of configs/run.toml (validated with hil.config).
WATCHDOG_SCHEMA = schema_of(WatchdogConfig)


@dataclass(frozen=True)
class Event:
    """One state transition.

    Attributes:
        time_s: clock time of the transition (s; simulated in lockstep).
        cycle: loop cycle number.
        old, new: states.
        fault: fault code (NONE for non-fault transitions).
        detail: free integer detail sent in the emergency frame (e.g. age in us).
        reason: human-readable reason.
    """

    time_s: float
    cycle: int
    old: State
    new: State
    fault: FaultCode
    detail: int
    reason: str

    def as_dict(self) -> dict:
        return {"time_s": self.time_s, "cycle": self.cycle, "from": self.old.name,
                "to": self.new.name, "fault": self.fault.name, "detail": self.detail,
                "reason": self.reason}


class Supervisor:
    """The controller's watchdog and state machine.

    Args:
        config: thresholds and recovery mode.

    Attributes:
        state: current :class:`State` (an int-valued enum).
        fault: the latest :class:`FaultCode` (NONE when never faulted).
        events: list of :class:`Event` (appended on transitions only).
        active: True while RUN (the control law's output may be applied).
        held_by, held_ns: in FAULT, the last trigger that was unhealthy (and so restarted the
            ``auto_rearm_s`` wait) and its cycle's time (ns); NONE / -1 when none since the
            FAULT. Says why a FAULT did not recover (the first event says why it began).
    """

    def __init__(self, config: WatchdogConfig | None = None):
        self.config = config or WatchdogConfig()
        c = self.config
        self._enc_timeout_ns = int(c.encoder_timeout_s * 1e9)
        self._prs_timeout_ns = int(c.pressure_timeout_s * 1e9)
        self._rearm_ns = int(c.auto_rearm_s * 1e9)
        self._auto = c.recovery == "auto"
        self._max_tracking_m = float(c.max_tracking_error_m)
        self.state = State.INIT
        self.fault = FaultCode.NONE
        self.detail = 0
        self.events: list[Event] = []
        self.active = False
        self._healthy_since_ns = -1
        self.consecutive_misses = 0
        self.held_by = FaultCode.NONE
        self.held_ns = -1

    # -- transitions ------------------------------------------------------------------------
    def _go(self, new: State, now_ns: int, cycle: int, fault: FaultCode, detail: int,
            reason: str) -> None:
        self.events.append(Event(now_ns * 1e-9, cycle, self.state, new, fault, detail, reason))
        self.state = new
        self.active = new == State.RUN

    def arm(self, now_ns: int, cycle: int = 0, reason: str = "armed") -> bool:
        """INIT to RUN. Returns False (and stays) in any other state."""
        if self.state != State.INIT:
            return False
        self._go(State.RUN, now_ns, cycle, FaultCode.NONE, 0, reason)
        return True

    def rearm(self, now_ns: int, cycle: int = 0, reason: str = "re-armed") -> bool:
        """FAULT to RUN (operator action in latched mode). Returns False in any other state."""
        if self.state != State.FAULT:
            return False
        self.consecutive_misses = 0
        self._go(State.RUN, now_ns, cycle, FaultCode.NONE, 0, reason)
        return True

    def trip(self, code: FaultCode, now_ns: int, cycle: int = 0, detail: int = 0,
             reason: str = "") -> bool:
        """Enter FAULT with ``code`` (from INIT or RUN). True if this call changed the state."""
        if self.state in (State.FAULT, State.STOPPED):
            self._healthy_since_ns = -1
            self.held_by = code
            self.held_ns = now_ns
            return False
        self.held_by = FaultCode.NONE
        self.held_ns = -1
        self.fault = code
        self.detail = int(detail) & 0xFFFF
        self._healthy_since_ns = -1
        self._go(State.FAULT, now_ns, cycle, code, self.detail, reason or code.name)
        return True

    def stop(self, now_ns: int, cycle: int = 0, reason: str = "stopped") -> None:
        """Enter STOPPED (final)."""
        if self.state != State.STOPPED:
            self._go(State.STOPPED, now_ns, cycle, FaultCode.NONE, 0, reason)

    # -- the per-cycle check ----------------------------------------------------------------
    def check(self, now_ns: int, cycle: int, encoder_rx_ns: int, pressure_rx_ns: int,
              position: float, p1: float, p2: float) -> bool:
        """Check the sensor-side triggers at the start of a cycle.

        Args:
            now_ns: the cycle's planned tick (ns, clock time base).
            cycle: cycle number.
            encoder_rx_ns / pressure_rx_ns: planned tick of the cycle that first saw the newest
                valid encoder / pressure frame (ns, same base); -1 if never. Ages are measured
                from there, not from the frame's arrival, so the trip is exactly ``timeout`` after
                the cycle that used the last frame (3 periods for 3 ms at 1 ms), whatever the
                phase of the sender's clock; skipped ticks still count as time.
            position: newest position (m). p1, p2: newest chamber pressures (Pa).

        Returns:
            True if the control law may run this cycle (state RUN after the check).
        """
        c = self.config
        code = FaultCode.NONE
        detail = 0
        if encoder_rx_ns < 0 or now_ns - encoder_rx_ns >= self._enc_timeout_ns:
            code = FaultCode.ENCODER_TIMEOUT
            detail = (now_ns - encoder_rx_ns) // 1000 if encoder_rx_ns >= 0 else 0xFFFF
        elif pressure_rx_ns < 0 or now_ns - pressure_rx_ns >= self._prs_timeout_ns:
            code = FaultCode.PRESSURE_TIMEOUT
            detail = (now_ns - pressure_rx_ns) // 1000 if pressure_rx_ns >= 0 else 0xFFFF
        elif not (c.position_min_m <= position <= c.position_max_m):
            code = FaultCode.POSITION_IMPLAUSIBLE
            detail = int(min(abs(position), 6.5535) * 1e4) if math.isfinite(position) else 0xFFFF
        elif not (c.pressure_min_pa <= p1 <= c.pressure_max_pa
                  and c.pressure_min_pa <= p2 <= c.pressure_max_pa):
            code = FaultCode.PRESSURE_IMPLAUSIBLE
            detail = 1 if not (c.pressure_min_pa <= p1 <= c.pressure_max_pa) else 2
        if code:
            if self.state == State.RUN:
                self.trip(code, now_ns, cycle, min(detail, 0xFFFF), _REASONS[code])
            elif self.state == State.FAULT:
                self.held_by = code
                self.held_ns = now_ns
            self._healthy_since_ns = -1
            return False
        if self.state == State.FAULT and self._auto:
            if self._healthy_since_ns < 0:
                self._healthy_since_ns = now_ns
            elif now_ns - self._healthy_since_ns >= self._rearm_ns:
                self.rearm(now_ns, cycle, "automatic re-arm: all triggers healthy for "
                           f"{c.auto_rearm_s:g} s")
        return self.active

    def deadline(self, now_ns: int, cycle: int, late: bool) -> None:
        """Count a late (or on-time) cycle; trips DEADLINE_MISSES after too many in a row."""
        if late:
            self.consecutive_misses += 1
            if self.consecutive_misses >= self.config.max_consecutive_misses:
                self.trip(FaultCode.DEADLINE_MISSES, now_ns, cycle, self.consecutive_misses,
                          f"{self.consecutive_misses} consecutive missed deadlines")
        else:
            self.consecutive_misses = 0

    def tracking(self, error_m: float, now_ns: int, cycle: int) -> bool:
        """While RUN: a tracking error beyond ``max_tracking_error_m`` trips TRACKING_ERROR.

        Catches what no sensor trigger sees: a loop that stays inside the stroke but no longer
        follows its reference (e.g. a limit cycle at the valve's saturation).

        Args:
            error_m: measured position minus the reference (ramp-in included) of this cycle (m).
            now_ns: the cycle's planned tick (ns). cycle: cycle number.

        Returns:
            True if still RUN (the command may be applied).
        """
        limit = self._max_tracking_m
        if self.active and limit > 0.0 and (error_m > limit or error_m < -limit):
            self.trip(FaultCode.TRACKING_ERROR, now_ns, cycle,
                      int(min(abs(error_m), 6.5535) * 1e4),
                      f"tracking error {error_m * 1e3:.2f} mm beyond {limit * 1e3:g} mm")
        return self.active

    def output(self, u: float, now_ns: int, cycle: int) -> float:
        """Guard the control output: a non-finite value trips NONFINITE_OUTPUT; 0 V unless RUN."""
        if not self.active:
            return 0.0
        if u - u != 0.0:  # NaN or inf, without a function call
            self.trip(FaultCode.NONFINITE_OUTPUT, now_ns, cycle, 0, "non-finite control output")
            return 0.0
        return u

    def summary(self, origin_ns: int = 0) -> dict:
        """State, last fault and the event list, for reports.

        Args:
            origin_ns: the loop's start on the same clock (ns): event times are given from it
                (``time_s``, as the plots and the bench's events), and as read on the clock
                (``clock_s``: seconds since boot on the realtime clock).
        """
        events = []
        for e in self.events:
            d = e.as_dict()
            d["clock_s"] = e.time_s
            d["time_s"] = e.time_s - origin_ns * 1e-9
            events.append(d)
        held = {"held_by": self.held_by.name,
                "held_s": (self.held_ns - origin_ns) * 1e-9 if self.held_ns >= 0 else None}
        return {"state": self.state.name, "fault": self.fault.name, "events": events, **held}


_REASONS = {
    FaultCode.ENCODER_TIMEOUT: "no valid encoder frame within the timeout",
    FaultCode.PRESSURE_TIMEOUT: "no valid pressure frame within the timeout",
    FaultCode.POSITION_IMPLAUSIBLE: "position outside the plausible range",
    FaultCode.PRESSURE_IMPLAUSIBLE: "pressure outside the plausible range",
}
