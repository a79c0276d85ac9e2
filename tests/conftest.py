"""Shared fixtures. Every test fails if it leaks a thread or a child process."""
from __future__ import annotations

import os
import threading
import time

import pytest

from hil.procs import children


def _children() -> set[int]:
    """PIDs of this process's live children (Linux /proc)."""
    return children(os.getpid())


@pytest.fixture(autouse=True)
def no_leaks():
    """Fail a test that leaves a thread or a child process running after it."""
    threads_before = set(threading.enumerate())
    children_before = _children()
    yield
    deadline = time.monotonic() + 2.0
    while True:
        threads = [t for t in threading.enumerate() if t not in threads_before and t.is_alive()]
        children = _children() - children_before
        if not threads and not children:
            return
        if time.monotonic() > deadline:
            break
        time.sleep(0.02)
    pytest.fail(f"test leaked threads {[t.name for t in threads]} / child processes {sorted(children)}")
