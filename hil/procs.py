"""Live process tree from Linux /proc (used by the fault matrix and the test leak check)."""
from __future__ import annotations

import os


def parent_pids() -> dict[int, int]:
    """Map of every live (non-zombie) PID to its parent PID, read from /proc/<pid>/stat.

    Returns:
        ``{pid: ppid}``; empty if /proc cannot be listed.
    """
    parents: dict[int, int] = {}
    try:
        entries = os.listdir("/proc")
    except OSError:
        return parents
    for entry in entries:
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", encoding="ascii", errors="replace") as fh:
                # The command name in parentheses may itself hold spaces or ')'.
                fields = fh.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != "Z":
            parents[int(entry)] = int(fields[1])
    return parents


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
