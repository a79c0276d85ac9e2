"""Sleeping until an absolute deadline on the monotonic clock, and the timer slack.

``time.sleep(seconds)`` takes a duration. A periodic loop computes ``due - now`` first, and any
time the thread loses between that subtraction and the system call (a preemption, a hypervisor
stall) is slept again on top of it: the wake is late by exactly the time lost. Linux's
``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, deadline)`` sleeps until the deadline itself:
a late call returns at once, and the kernel alone decides when the deadline is reached.
:class:`DeadlineSleeper` calls it through ctypes with a preallocated ``struct timespec``: per
sleep two integer stores and one foreign call (no buffer or object is created besides the two
small ints). ``CLOCK_MONOTONIC`` is the clock of :func:`time.monotonic_ns` on Linux, so deadlines
are plain ``time.monotonic_ns()`` values.

Timer slack: Linux lets a timer of a normal (``SCHED_OTHER``) thread fire up to the thread's
timer slack late, 50 us by default, so that wake-ups can be merged. Measured on the 2-core
development machine (docs/hil.md): a 1 kHz loop at normal priority woke 85 us late at the median
with the default slack and 43 us with 1 us. :func:`reduce_timer_slack` lowers it for the calling
thread (no privilege needed); real-time threads (``SCHED_FIFO``) have no slack at all.

On systems without ``clock_nanosleep`` (not Linux) :class:`DeadlineSleeper` falls back to a
relative ``time.sleep`` and says so in :attr:`DeadlineSleeper.absolute`.
"""
from __future__ import annotations

import ctypes
import os
import sys
import time

from hil.rt.libc import libc

__all__ = ["DeadlineSleeper", "sleep_until", "reduce_timer_slack", "timer_slack_ns",
           "CLOCK_MONOTONIC", "TIMER_ABSTIME"]

CLOCK_MONOTONIC = 1      # <time.h> on Linux
TIMER_ABSTIME = 1
_EINTR = 4
_PR_SET_TIMERSLACK = 29  # <linux/prctl.h>
_PR_GET_TIMERSLACK = 30
_NS_PER_S = 1_000_000_000


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


_LIBC = libc() if sys.platform.startswith("linux") else None


def _clock_nanosleep():
    fn = getattr(_LIBC, "clock_nanosleep", None) if _LIBC is not None else None
    if fn is None:
        return None
    # No argtypes: the call passes two Python ints (C ints), a byref() to the preallocated
    # timespec and None (NULL), which ctypes converts without creating objects (1 us less per
    # call than with argtypes, measured). restype: the error number itself (0 on success).
    fn.restype = ctypes.c_int
    return fn


_CLOCK_NANOSLEEP = _clock_nanosleep()


class DeadlineSleeper:
    """Sleeps until an absolute ``time.monotonic_ns()`` deadline (``clock_nanosleep``, ABSTIME).

    One instance per thread that sleeps (the ``struct timespec`` is the instance's own: two
    threads sharing one could swap deadlines between the store and the call).

    Attributes:
        absolute: True when the kernel's absolute sleep is used; False on the ``time.sleep``
            fallback (no ``clock_nanosleep`` in this C library).
    """

    __slots__ = ("_ts", "_ref", "_fn", "absolute")

    def __init__(self):
        self._ts = _Timespec(0, 0)
        self._ref = ctypes.byref(self._ts)
        self._fn = _CLOCK_NANOSLEEP
        self.absolute = self._fn is not None

    def sleep_until(self, deadline_ns: int) -> None:
        """Block until ``time.monotonic_ns() >= deadline_ns``; a past deadline returns at once.

        A signal that interrupts the sleep has its Python handler run (an exception it raises
        propagates) and the sleep goes on to the same deadline.

        Args:
            deadline_ns: absolute deadline on the ``time.monotonic_ns()`` clock (ns).

        Raises:
            OSError: the kernel refused the call (not expected for a valid deadline).
        """
        fn = self._fn
        if fn is None:
            remaining = deadline_ns - time.monotonic_ns()
            if remaining > 0:
                time.sleep(remaining * 1e-9)
            return
        if deadline_ns <= 0:
            return  # in the past for any monotonic clock (and a negative tv_sec is EINVAL)
        ts = self._ts
        ts.tv_sec = deadline_ns // _NS_PER_S
        ts.tv_nsec = deadline_ns % _NS_PER_S
        rc = fn(CLOCK_MONOTONIC, TIMER_ABSTIME, self._ref, None)
        while rc == _EINTR:  # the loop's back edge lets the interpreter run the handler
            rc = fn(CLOCK_MONOTONIC, TIMER_ABSTIME, self._ref, None)
        if rc:
            raise OSError(rc, f"clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, "
                              f"{deadline_ns} ns): {os.strerror(rc)}")


def sleep_until(deadline_ns: int) -> None:
    """Block until ``time.monotonic_ns() >= deadline_ns`` (a new :class:`DeadlineSleeper`).

    Convenient outside a loop; a periodic loop keeps its own :class:`DeadlineSleeper`.
    """
    DeadlineSleeper().sleep_until(deadline_ns)


def reduce_timer_slack(slack_ns: int = 1000) -> bool:
    """Lower the calling thread's timer slack (Linux ``prctl(PR_SET_TIMERSLACK)``).

    Args:
        slack_ns: the new slack (ns, > 0; 0 would mean "back to the default").

    Returns:
        True if it was set.
    """
    if _LIBC is None or slack_ns <= 0:
        return False
    try:
        return _LIBC.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(slack_ns), ctypes.c_ulong(0),
                           ctypes.c_ulong(0), ctypes.c_ulong(0)) == 0
    except AttributeError:
        return False


def timer_slack_ns() -> int | None:
    """The calling thread's timer slack (ns), or None where it cannot be read."""
    if _LIBC is None:
        return None
    try:
        value = _LIBC.prctl(_PR_GET_TIMERSLACK, ctypes.c_ulong(0), ctypes.c_ulong(0),
                            ctypes.c_ulong(0), ctypes.c_ulong(0))
    except AttributeError:
        return None
    return value if value >= 0 else None
