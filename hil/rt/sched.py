"""The ``--rt`` helper: ask the OS for real-time treatment and report what was granted.

Each request is tried on its own and reported, never assumed: on a container or an unprivileged
account some are refused, and the timing results must be read with that in mind.

- ``SCHED_FIFO`` at a priority (``os.sched_setscheduler``), needs CAP_SYS_NICE or an rtprio limit;
- CPU affinity (``os.sched_setaffinity``);
- locked memory (``mlockall(MCL_CURRENT | MCL_FUTURE)`` through libc), needs CAP_IPC_LOCK or a
  memlock limit;
- the garbage collector frozen (``gc.freeze()`` then ``gc.disable()``: no collection pause in the
  loop; reference counting still frees memory);
- timer slack lowered to 1 us (``prctl(PR_SET_TIMERSLACK)``), which shortens sleep wake-ups.
"""
from __future__ import annotations

import ctypes
import gc
import os

from hil.rt.sleep import reduce_timer_slack
from hil.rt.libc import libc

__all__ = ["apply_realtime", "restore_gc"]

_MCL_CURRENT = 1
_MCL_FUTURE = 2


def _mlockall() -> tuple[bool, str]:
    lib = libc(use_errno=True)
    if lib is None:
        return False, "libc not found"
    if lib.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
        return True, "mlockall(MCL_CURRENT|MCL_FUTURE)"
    return False, os.strerror(ctypes.get_errno())


def apply_realtime(priority: int | None = 80, cpus: set[int] | None = None,
                   lock_memory: bool = True, freeze_gc: bool = True,
                   timer_slack: bool = True) -> dict:
    """Request real-time treatment for the calling process; return what was granted.

    Args:
        priority: SCHED_FIFO priority (1..99), or None to leave the scheduler alone.
        cpus: CPU numbers to pin to, or None to leave the affinity alone.
        lock_memory: call mlockall.
        freeze_gc: move all objects to the permanent generation and disable the collector.
        timer_slack: lower the timer slack to 1 us.

    Returns:
        ``{request: {"granted": bool, "detail": str}}`` for every request made.
    """
    report: dict[str, dict] = {}
    if priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
            report["sched_fifo"] = {"granted": True, "detail": f"SCHED_FIFO priority {priority}"}
        except (OSError, AttributeError) as exc:
            report["sched_fifo"] = {"granted": False, "detail": str(exc)}
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
            got = sorted(os.sched_getaffinity(0))
            report["affinity"] = {"granted": set(got) == set(cpus), "detail": f"CPUs {got}"}
        except (OSError, AttributeError, ValueError) as exc:
            report["affinity"] = {"granted": False, "detail": str(exc)}
    if lock_memory:
        ok, detail = _mlockall()
        report["mlockall"] = {"granted": ok, "detail": detail}
    if freeze_gc:
        gc.collect()
        gc.freeze()
        gc.disable()
        report["gc_frozen"] = {"granted": True, "detail": "gc.freeze() + gc.disable()"}
    if timer_slack:
        ok = reduce_timer_slack(1000)
        report["timer_slack"] = {"granted": ok, "detail": "1 us" if ok else "prctl refused"}
    return report


def restore_gc() -> None:
    """Undo the garbage-collector part of :func:`apply_realtime` (used at the end of a run)."""
    gc.unfreeze()
    gc.enable()
