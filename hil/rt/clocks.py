"""Clocks that pace a periodic loop.

Two implementations behind one interface (:class:`Clock`), chosen by name with
:func:`make_clock`:

``realtime``
    Absolute deadlines on ``time.monotonic_ns()``: tick k is due at ``t0 + k * period``, never at
    "previous wake + period", so lateness does not accumulate. The wait sleeps until
    ``spin`` seconds before the deadline, then busy-waits: ``time.sleep`` alone wakes 50-100 us late
    on Linux (timer slack plus scheduler), the spin removes that at the price of ``spin`` of CPU per
    period. :func:`reduce_timer_slack` lowers the thread's timer slack to 1 us where allowed.
    When the loop overran one or more whole periods the missed ticks are skipped (not replayed
    in a burst) and counted in :attr:`Clock.missed`.

``lockstep``
    No waiting: tick k is at simulated time ``k * period``. The loop is paced by the bus instead
    (the bench advances one period per valve command, see ``docs/hil.md``). Deterministic.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import time
from abc import ABC, abstractmethod

from hil.errors import UserInputError

__all__ = ["Clock", "RealtimeClock", "LockstepClock", "CLOCKS", "make_clock", "reduce_timer_slack"]

_PR_SET_TIMERSLACK = 29


def reduce_timer_slack(slack_ns: int = 1000) -> bool:
    """Lower this thread's timer slack (Linux ``prctl(PR_SET_TIMERSLACK)``); True if it worked."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(slack_ns), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


class Clock(ABC):
    """Paces a loop at a fixed period.

    Attributes:
        period_ns: the period in nanoseconds.
        tick: index of the current tick (0 after :meth:`start`).
        planned_ns: due time of the current tick (clock's own time base, ns).
        missed: number of ticks skipped because the loop overran.
    """

    name = "abstract"
    simulated = False

    def __init__(self, period_s: float):
        if not (period_s > 0.0):
            raise UserInputError(f"clock period must be > 0 s, got {period_s!r}")
        self.period_ns = int(round(period_s * 1e9))
        self.tick = 0
        self.planned_ns = 0
        self.missed = 0

    @property
    def period_s(self) -> float:
        """The period in seconds."""
        return self.period_ns * 1e-9

    @abstractmethod
    def start(self, t0_ns: int | None = None) -> int:
        """Set tick 0 to now (or to 0 s simulated) and return its time in ns."""

    @abstractmethod
    def wait(self) -> int:
        """Advance to the next tick, block until it is due, return the wake time in ns.

        After it returns, :attr:`tick` and :attr:`planned_ns` describe the tick being served.
        """

    @abstractmethod
    def now_ns(self) -> int:
        """The current time in the clock's time base (ns)."""


class RealtimeClock(Clock):
    """Absolute deadlines on the monotonic clock, sleep then spin.

    Args:
        period_s: loop period (s).
        spin_s: how long before each deadline to stop sleeping and busy-wait (s). 0 disables the
            spin (lowest CPU, ~50-100 us later wake-ups).
    """

    name = "realtime"

    def __init__(self, period_s: float, spin_s: float = 150e-6):
        super().__init__(period_s)
        if spin_s < 0.0 or spin_s >= period_s:
            raise UserInputError(f"spin must be in [0, period) s, got {spin_s!r}")
        self.spin_ns = int(spin_s * 1e9)
        self.t0_ns = 0

    def start(self, t0_ns: int | None = None) -> int:
        """Tick 0 at ``t0_ns`` (``time.monotonic_ns`` base; default now): ticks are t0 + k T."""
        self.t0_ns = time.monotonic_ns() if t0_ns is None else int(t0_ns)
        self.tick = 0
        self.missed = 0
        self.planned_ns = self.t0_ns
        return self.t0_ns

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def wait(self) -> int:
        monotonic_ns = time.monotonic_ns
        period = self.period_ns
        tick = self.tick + 1
        due = self.t0_ns + tick * period
        now = monotonic_ns()
        if now >= due + period:
            # Overran at least one whole period: skip to the latest tick already due.
            skipped = (now - due) // period
            tick += skipped
            due += skipped * period
            self.missed += skipped
        self.tick = tick
        self.planned_ns = due
        sleep_ns = due - self.spin_ns - now
        if sleep_ns > 0:
            time.sleep(sleep_ns * 1e-9)
        now = monotonic_ns()
        while now < due:
            now = monotonic_ns()
        return now


class LockstepClock(Clock):
    """Simulated time: tick k is at ``k * period``; :meth:`wait` never blocks.

    The loop using it is paced by its input (in the HIL: the bench's sensor frames of step k).
    """

    name = "lockstep"
    simulated = True

    def start(self, t0_ns: int | None = None) -> int:
        self.tick = 0
        self.missed = 0
        self.planned_ns = 0
        return 0

    def now_ns(self) -> int:
        return self.planned_ns

    def wait(self) -> int:
        self.tick += 1
        self.planned_ns = self.tick * self.period_ns
        return self.planned_ns


CLOCKS: dict[str, type[Clock]] = {"realtime": RealtimeClock, "lockstep": LockstepClock}


def make_clock(name: str, period_s: float, **options) -> Clock:
    """Build a clock by name (``realtime`` or ``lockstep``).

    Raises:
        UserInputError: unknown clock name or bad period.
    """
    try:
        cls = CLOCKS[name]
    except KeyError:
        raise UserInputError(
            f"unknown clock {name!r}; choose one of {', '.join(sorted(CLOCKS))}") from None
    return cls(period_s, **options)
