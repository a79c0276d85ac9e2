"""Helpers shared by several test files (importable because pytest puts tests/ on sys.path)."""
from __future__ import annotations

import threading


def run_bench_and_controller(bench, node, *buses) -> dict:
    """Run ``bench`` in a thread and ``node`` (a ControlNode) here until the node ends.

    The bench is then stopped and joined (20 s at most) and every bus in ``buses`` shut down,
    also when the node raises.

    Returns:
        The node's summary dict.
    """
    th = threading.Thread(target=bench.run)
    th.start()
    try:
        return node.run()
    finally:
        bench.stop_event.set()
        th.join(timeout=20)
        for bus in buses:
            bus.shutdown()
