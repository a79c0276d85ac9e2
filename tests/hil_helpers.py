"""Helpers shared by several test files (importable because pytest puts tests/ on sys.path)."""
from __future__ import annotations

import os
import subprocess
import sys
import threading

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_hil_command(*args, timeout=600) -> subprocess.CompletedProcess:
    """``python -m hil ARGS`` from the checkout, output captured, outside any namespace the test
    runner is in (``HIL_NETNS`` dropped: the command makes its own)."""
    env = dict(os.environ)
    env.pop("HIL_NETNS", None)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=env)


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


class DaskProcesses:
    """A Dask scheduler and ``n_workers`` workers (no nanny, one thread each), each a process of
    its own started with ``python -m distributed.cli.dask_{scheduler,worker}`` (what the `dask
    scheduler` / `dask worker` commands run), on loopback only. ``address``; ``procs`` (the
    scheduler first); ``stop()`` ends those still alive (by their pid, terminate then kill)."""

    def __init__(self, folder, n_workers: int, root):
        import os
        import socket
        import subprocess
        import sys
        import time

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        env = dict(os.environ, PYTHONPATH=str(root))
        self.procs, self._logs = [], []
        self.address = f"tcp://127.0.0.1:{port}"

        def start(args):
            log = open(folder / f"dask{len(self.procs)}.log", "w")
            self._logs.append(log)
            self.procs.append(subprocess.Popen([sys.executable, "-m", *args], cwd=root, env=env,
                                               stdout=log, stderr=subprocess.STDOUT))

        start(["distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", str(port),
               "--dashboard-address", ":0"])
        deadline = time.monotonic() + 60
        while True:  # the scheduler listens
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                if time.monotonic() > deadline:
                    self.stop()
                    raise RuntimeError("the Dask scheduler did not start")
                time.sleep(0.2)
        for _ in range(n_workers):
            start(["distributed.cli.dask_worker", self.address, "--nthreads", "1",
                   "--no-nanny", "--host", "127.0.0.1", "--dashboard-address", ":0"])

    def stop(self) -> None:
        import subprocess

        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for log in self._logs:
            log.close()
