"""Process-level helpers: the live process tree from Linux /proc (used by the fault matrix and
the test leak check) and the one installer of the stop signal handlers (``hil run``, ``hil bench``,
``hil control``)."""
from __future__ import annotations

import contextlib
import os
import signal
import threading
import time


def _proc_stats():
    """Every live process's /proc/<pid>/stat: yields (pid, command name, the fields after it).

    The fields start at the state (``fields[0]``, ``fields[1]`` the parent PID, ``fields[11]``
    and ``[12]`` utime and stime in clock ticks); nothing if /proc cannot be listed.
    """
    try:
        entries = os.listdir("/proc")
    except OSError:
        return
    for entry in entries:
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", encoding="ascii", errors="replace") as fh:
                # The command name in parentheses may itself hold spaces or ')'.
                head, tail = fh.read().rsplit(")", 1)
        except (OSError, ValueError):
            continue
        yield int(entry), head.split("(", 1)[-1], tail.split()


def parent_pids() -> dict[int, int]:
    """Map of every live (non-zombie) PID to its parent PID, read from /proc/<pid>/stat.

    Returns:
        ``{pid: ppid}``; empty if /proc cannot be listed.
    """
    return {pid: int(fields[1]) for pid, _name, fields in _proc_stats() if fields[0] != "Z"}


def children(pid: int) -> set[int]:
    """PIDs of the live direct children of ``pid``."""
    return {p for p, pp in parent_pids().items() if pp == pid}


def descendants(pid: int) -> list[int]:
    """PIDs of all live descendants of ``pid``, children first, then grandchildren, ..."""
    parents = parent_pids()
    out, frontier = [], [pid]
    while frontier:
        nxt = [p for p, pp in parents.items() if pp in frontier]
        out += nxt
        frontier = nxt
    return out


def cpu_times() -> dict[int, tuple[float, str]]:
    """CPU time used so far by every live process, read from /proc/<pid>/stat.

    Returns:
        ``{pid: (user + system CPU time [s], command name)}``; empty if /proc cannot be listed.
    """
    tick = os.sysconf("SC_CLK_TCK")
    return {pid: ((int(fields[11]) + int(fields[12])) / tick, name)
            for pid, name, fields in _proc_stats()}


def steal_and_total_ticks() -> tuple[int, int]:
    """The machine's CPU ticks stolen by the hypervisor and all ticks so far (/proc/stat).

    Returns (0, 0) where /proc/stat cannot be read.
    """
    try:
        with open("/proc/stat", encoding="ascii") as fh:
            fields = [int(v) for v in fh.readline().split()[1:]]
    except (OSError, ValueError):
        return 0, 0
    return (fields[7] if len(fields) > 7 else 0), sum(fields[:8])


class MachineLoad:
    """What else used the machine while something ran: the processes that lived through the
    whole window and used the CPU (not the window's own children, which come and go), the
    hypervisor's steal and the load average. Start it, run, then :meth:`report`."""

    def __init__(self) -> None:
        self.t0 = 0.0
        self.before: dict[int, tuple[float, str]] = {}
        self.steal0 = self.total0 = 0

    def start(self) -> "MachineLoad":
        self.t0 = time.monotonic()
        self.before = cpu_times()
        self.steal0, self.total0 = steal_and_total_ticks()
        return self

    def report(self, min_cpu_fraction: float = 0.2) -> dict:
        """Returns ``{"window_s", "loadavg", "steal_fraction", "busy": [{"pid", "name",
        "cpu_fraction"}]}``: processes (not this one) that used at least ``min_cpu_fraction`` of
        one core over the window, busiest first."""
        elapsed = max(time.monotonic() - self.t0, 1e-9)
        after = cpu_times()
        steal, total = steal_and_total_ticks()
        own = os.getpid()
        busy = []
        for pid, (cpu, name) in after.items():
            if pid == own or pid not in self.before:
                continue
            fraction = (cpu - self.before[pid][0]) / elapsed
            if fraction >= min_cpu_fraction:
                busy.append({"pid": pid, "name": name, "cpu_fraction": round(fraction, 2)})
        busy.sort(key=lambda b: -b["cpu_fraction"])
        return {"window_s": round(elapsed, 2),
                "loadavg": [round(v, 2) for v in os.getloadavg()],
                "steal_fraction": (round((steal - self.steal0) / (total - self.total0), 3)
                                   if total > self.total0 else None),
                "busy": busy}

    @staticmethod
    def describe(report: dict) -> str:
        """One line for a problem report."""
        busy = ", ".join(f"{b['name']} (pid {b['pid']}) {b['cpu_fraction']:.0%}"
                         for b in report["busy"]) or "none"
        steal = report["steal_fraction"]
        return (f"load average {report['loadavg'][0]:g}, hypervisor steal "
                f"{'?' if steal is None else f'{steal:.1%}'}, other busy processes: {busy}")


def install_stop_handlers(stop: threading.Event | None = None,
                          rearm: threading.Event | None = None) -> threading.Event:
    """SIGINT and SIGTERM set ``stop`` (the loop polling it then ends cleanly, logs flushed).

    Signal handlers can only be installed from the main thread: called from another thread,
    this installs nothing and the event is only set by whoever else holds it.

    Args:
        stop: the event to set (None: a new one).
        rearm: if given, an event that SIGUSR1 sets (``hil control``'s re-arm).

    Returns:
        ``stop`` (or the new event).
    """
    stop = threading.Event() if stop is None else stop
    if threading.current_thread() is not threading.main_thread():
        return stop

    def on_stop(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, on_stop)
    signal.signal(signal.SIGTERM, on_stop)
    if rearm is not None:
        def on_rearm(signum, frame):
            rearm.set()

        signal.signal(signal.SIGUSR1, on_rearm)
    return stop


@contextlib.contextmanager
def handlers_restored(signals=(signal.SIGINT, signal.SIGTERM)):
    """The handlers of ``signals`` as they are now, put back when the ``with`` block ends
    (in the main thread, the only one that can set them; elsewhere nothing to put back)."""
    saved = {sig: signal.getsignal(sig) for sig in signals}
    try:
        yield
    finally:
        if threading.current_thread() is threading.main_thread():
            for sig, handler in saved.items():
                signal.signal(sig, handler if handler is not None else signal.SIG_DFL)


@contextlib.contextmanager
def stop_handlers(stop: threading.Event | None = None):
    """:func:`install_stop_handlers` for the ``with`` block only: the SIGINT and SIGTERM
    handlers there before are put back when it ends (a run called from Python, e.g. a notebook,
    leaves Ctrl-C as it found it). Yields the stop event."""
    with handlers_restored():
        yield install_stop_handlers(stop)


#: Environment variable of a node process started by ``hil run``: the fd of a pipe on which the
#: node says it finished importing (so the launcher's heartbeat wait starts only then).
READY_FD_ENV = "HIL_READY_FD"


def signal_imported() -> None:
    """Tell the launcher (if any) that this node finished importing: one byte on the pipe named
    by :data:`READY_FD_ENV`, which is then closed and forgotten. Does nothing without it."""
    text = os.environ.pop(READY_FD_ENV, None)
    if not text:
        return
    try:
        fd = int(text)
        os.write(fd, b"1")
        os.close(fd)
    except (ValueError, OSError):
        pass  # no launcher listening: nothing to tell


def start_time(pid: int) -> int | None:
    """Start time of ``pid`` in clock ticks since boot (``/proc/<pid>/stat`` field 22), or None
    if there is no such process: with the pid it names one process, even after pid reuse."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as fh:
            return int(fh.read().rsplit(")", 1)[1].split()[19])
    except (OSError, IndexError, ValueError):
        return None
