"""Live view of a running run: a status line, and a UDP stream of the signals (PlotJuggler).

Everything here runs in the launcher (``hil run``), never in the controller's 1 ms path: the
controller writes its per-cycle records into memory-mapped ``control.npy`` and ``jitter.npy``
(:mod:`hil.rt.mapped`) anyway, and :class:`RecordTail` reads the records completed since its last
poll from the same files (a record counts once its ``valid`` byte is 1 and its ``cycle`` is the
one expected in its slot).

- :class:`StatusLine`: ``RUN  t 2.31 s  |e| 0.12 mm (max 0.15)  late 3  faults 0`` on stderr,
  rewritten in place on a terminal (4 times a second), one line every 10 s otherwise (CI logs);
- :class:`LiveStream`: ``--live udp://127.0.0.1:9870`` sends one JSON datagram per controller
  cycle (``{"timestamp": t, "y_meas": ..., ...}``, SI units), what PlotJuggler's "UDP server"
  streamer with the JSON protocol reads (tell it to use the ``timestamp`` field as time).
  Loopback addresses only unless ``allow_remote``. On the udp_multicast fallback the launcher
  lives in a private network namespace, whose loopback is not the host's: the socket is opened
  before the launcher moves into it (a socket stays in the namespace it was made in; if the
  launcher has to re-execute itself there, :meth:`LiveStream.inherit` hands it over as a file
  descriptor), so the datagrams still reach a tool on the host's 127.0.0.1.
"""
from __future__ import annotations

import ipaddress
import json
import math
import os
import socket
import sys
import time
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np

from hil.errors import UserInputError

__all__ = ["RecordTail", "RunMonitor", "StatusLine", "LiveStream", "parse_live_url",
           "LIVE_FD_ENV"]

#: Environment variable carrying the live socket's fd into the re-executed launcher.
LIVE_FD_ENV = "HIL_LIVE_FD"
_STATES = {0: "INIT", 1: "RUN", 2: "FAULT", 3: "STOPPED"}
#: Slots a :class:`RecordTail` checks at a time.
CHUNK = 256
#: Signals of control.npy sent in each datagram (all SI: m, m/s, m/s^2, V, Pa).
STREAM_FIELDS = ("y_meas", "y_ref", "y_est", "v_est", "v_ref", "a_est", "a_ref", "u", "p1", "p2")


class RecordTail:
    """The records a node completed since the last :meth:`poll`, read from its mapped ``.npy``.

    Args:
        path: the record file (``control.npy`` or ``jitter.npy``); may not exist yet.
        max_block: most records returned by one poll.
    """

    def __init__(self, path: str | Path, max_block: int = 20000):
        self.path = Path(path)
        self.max_block = max_block
        self.next_cycle = 0
        self._array = None

    def _open(self) -> bool:
        if self._array is not None:
            return True
        try:
            array = np.load(self.path, mmap_mode="r")
        except (OSError, ValueError, EOFError):
            # not there yet, or its header is being written (EOFError: created, still empty)
            return False
        if array.dtype.names is None or "cycle" not in array.dtype.names or len(array) == 0:
            return False
        self._array = array
        return True

    def poll(self) -> np.ndarray | None:
        """The new complete records in cycle order (None before the file exists).

        Reads chunks of :data:`CHUNK` slots from the next expected cycle on, while each is
        complete: an idle poll costs one small chunk (tens of us), not the whole file.
        """
        if not self._open():
            return None
        a = self._array
        cycles, valid = a["cycle"], a["valid"]
        taken = []
        n_total = 0
        while n_total < self.max_block:
            want = self.next_cycle + np.arange(CHUNK, dtype=np.int64)
            slots = want % len(a)
            ok = (cycles[slots] == want) & (valid[slots] == 1)
            n = CHUNK if ok.all() else int(np.argmin(ok))
            if n:
                taken.append(np.array(a[slots[:n]]))
                self.next_cycle += n
                n_total += n
            if n < CHUNK:
                break
        if not taken:
            return a[:0].copy()
        return taken[0] if len(taken) == 1 else np.concatenate(taken)

    def close(self) -> None:
        mm = getattr(self._array, "_mmap", None)
        self._array = None
        if mm is not None:
            try:
                mm.close()
            except (BufferError, ValueError):
                pass


class RunMonitor:
    """What the status line shows, gathered from a run folder's ``control.npy`` and
    ``jitter.npy`` as the controller writes them.

    Attributes:
        state: the controller's state name of the newest cycle ("" before the first).
        t: clock time of the newest cycle (s since the loop's start).
        error_m: |measured - reference| of the newest RUN cycle (m), NaN otherwise.
        max_error_m: the largest such error seen after ``criteria_start`` (m).
        late: cycles sent after their deadline so far; faults: FAULT transitions so far.
    """

    def __init__(self, run_dir: str | Path, criteria_start: float = 1.0):
        run_dir = Path(run_dir)
        self.signals = RecordTail(run_dir / "control.npy")
        self.timing = RecordTail(run_dir / "jitter.npy")
        self.criteria_start = criteria_start
        self.state = ""
        self.t = 0.0
        self.error_m = math.nan
        self.max_error_m = math.nan
        self.late = 0
        self.faults = 0
        self.cycles = 0
        self._last_state = -1

    def poll(self) -> np.ndarray | None:
        """Read what is new; returns the new controller records (None before there are any)."""
        new = self.signals.poll()
        if new is not None and len(new):
            st = new["state"].astype(np.int16)
            prev = np.concatenate(([self._last_state], st[:-1]))
            self.faults += int(np.sum((st == 2) & (prev != 2)))
            self._last_state = int(st[-1])
            last = new[-1]
            self.state = _STATES.get(int(last["state"]), str(int(last["state"])))
            self.t = float(last["t"])
            self.cycles = int(last["cycle"]) + 1
            run = new[(new["state"] == 1) & np.isfinite(new["t_ref"])]
            self.error_m = float(abs(last["y_meas"] - last["y_ref"])) if last["state"] == 1 \
                else math.nan
            judged = run[run["t_ref"] >= self.criteria_start]
            if len(judged):
                e = float(np.max(np.abs(judged["y_meas"] - judged["y_ref"])))
                self.max_error_m = e if math.isnan(self.max_error_m) else max(self.max_error_m, e)
        timing = self.timing.poll()
        if timing is not None and len(timing):
            self.late += int(np.sum(timing["overrun"]))
        return new

    def line(self) -> str:
        """``RUN  t 2.31 s  |e| 0.12 mm (max 0.15)  late 3  faults 0``."""
        if not self.state:
            return "waiting for the controller's first cycle"
        err = "-" if math.isnan(self.error_m) else f"{self.error_m * 1e3:.3f} mm"
        top = "" if math.isnan(self.max_error_m) else f" (max {self.max_error_m * 1e3:.3f})"
        return (f"{self.state:<7} t {self.t:7.2f} s  |e| {err}{top}  late {self.late}  "
                f"faults {self.faults}")

    def close(self) -> None:
        self.signals.close()
        self.timing.close()


class StatusLine:
    """One status line on a stream: rewritten in place on a terminal, else printed now and then.

    Args:
        stream: where it goes (stderr by default).
        interval_s: lines on a non-terminal are at least this far apart (s).
    """

    def __init__(self, stream=None, interval_s: float = 10.0):
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.interval_s = interval_s
        self._last = -math.inf
        self._width = 0

    def show(self, text: str, force: bool = False) -> None:
        now = time.monotonic()
        if self.tty:
            pad = max(0, self._width - len(text))
            self.stream.write("\r" + text + " " * pad)
            self._width = len(text)
            self.stream.flush()
        elif force or now - self._last >= self.interval_s:
            self.stream.write(text + "\n")
            self.stream.flush()
            self._last = now

    def end(self) -> None:
        if self.tty and self._width:
            self.stream.write("\n")
            self.stream.flush()
            self._width = 0


def parse_live_url(url: str, allow_remote: bool = False) -> tuple[str, int]:
    """``udp://HOST:PORT`` to ``(host, port)``; a non-loopback HOST needs ``allow_remote``.

    Raises:
        UserInputError: naming ``--live`` and what is wrong.
    """
    parts = urlsplit(url)
    if parts.scheme != "udp" or not parts.hostname:
        raise UserInputError(f"--live {url!r}: expected udp://HOST:PORT, e.g. "
                             "udp://127.0.0.1:9870 (PlotJuggler's UDP server default port)")
    try:
        port = parts.port
    except ValueError:
        port = None
    if port is None or not 0 < port < 65536:
        raise UserInputError(f"--live {url!r}: the port must be in 1..65535")
    host = parts.hostname
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    except socket.gaierror as exc:
        raise UserInputError(f"--live {url!r}: cannot resolve {host!r} ({exc.strerror})") \
            from None
    addresses = {info[4][0] for info in infos}
    if not allow_remote and not all(ipaddress.ip_address(a.split("%")[0]).is_loopback
                                    for a in addresses):
        raise UserInputError(f"--live {url!r}: {host} is not a loopback address; the signals "
                             "stream to this machine only unless --live-allow-remote is given")
    return host, port


class LiveStream:
    """JSON datagrams of the controller's records to a UDP address (see the module docstring).

    Args:
        host, port: from :func:`parse_live_url`.
        sock: an already connected UDP socket (the inherited one), or None to open one.
    """

    def __init__(self, host: str, port: int, sock: socket.socket | None = None):
        self.address = (host, port)
        if sock is None:
            family = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0][0]
            sock = socket.socket(family, socket.SOCK_DGRAM)
            sock.connect(self.address)
        self.sock = sock
        self.sent = 0
        self.errors = 0

    def inherit(self) -> None:
        """Let the socket survive an exec (the re-execution into a namespace): its fd goes to
        the environment variable :data:`LIVE_FD_ENV`."""
        os.set_inheritable(self.sock.fileno(), True)
        os.environ[LIVE_FD_ENV] = f"{self.sock.fileno()}:{self.address[0]}:{self.address[1]}"

    @classmethod
    def inherited(cls) -> "LiveStream | None":
        """The stream whose socket a parent process handed over (None if there is none)."""
        text = os.environ.pop(LIVE_FD_ENV, None)
        if not text:
            return None
        fd, host, port = text.split(":", 2)
        sock = socket.socket(fileno=int(fd))
        os.set_inheritable(sock.fileno(), False)
        return cls(host, int(port), sock)

    def send(self, records: np.ndarray | None) -> None:
        """One datagram per record: ``timestamp`` (s, the controller's clock from its start),
        ``cycle``, ``state``, ``error`` (m) and :data:`STREAM_FIELDS`."""
        if records is None:
            return
        for r in records:
            msg = {"timestamp": float(r["t"]), "cycle": int(r["cycle"]),
                   "state": int(r["state"]), "error": _num(r["y_meas"] - r["y_ref"])}
            for name in STREAM_FIELDS:
                msg[name] = _num(r[name])
            try:
                self.sock.send(json.dumps(msg).encode())
                self.sent += 1
            except OSError:
                self.errors += 1  # nobody listening (ECONNREFUSED) must not stop the run

    def close(self) -> None:
        self.sock.close()


def _num(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None
