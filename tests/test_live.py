"""Live view: the status line and the UDP stream, read from the controller's mapped records."""
import io
import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

from hil.errors import UserInputError
from hil.node.control_node import CONTROL_RECORD
from hil.rt.jitter import RECORD as JITTER_RECORD
from hil.rt.mapped import MappedRecords
from hil.run.live import (LIVE_FD_ENV, LiveStream, RecordTail, RunMonitor, StatusLine,
                          parse_live_url)


def _write(views, i, state, y, y_ref, t_ref):
    views["valid"][i] = 0
    views["cycle"][i] = i
    views["t"][i] = i * 1e-3
    views["t_ref"][i] = t_ref
    views["state"][i] = state
    views["y_meas"][i] = y
    views["y_ref"][i] = y_ref
    views["valid"][i] = 1


def test_record_tail_returns_each_complete_record_once_in_order(tmp_path):
    tail = RecordTail(tmp_path / "control.npy")
    assert tail.poll() is None  # no file yet
    (tmp_path / "control.npy").write_bytes(b"")
    assert tail.poll() is None  # created, its header not written yet (numpy: EOFError)
    (tmp_path / "control.npy").write_bytes(b"\x93NUMPY\x01\x00")
    assert tail.poll() is None  # half a header (numpy: ValueError)
    (tmp_path / "control.npy").unlink()
    with MappedRecords(tmp_path / "control.npy", CONTROL_RECORD, 50) as rec:
        v = rec.views
        assert len(tail.poll()) == 0
        for i in range(10):
            _write(v, i, 1, 0.0, 0.0, 0.0)
        v["cycle"][10] = 10  # cycle 10 being written: not valid yet
        got = tail.poll()
        assert got["cycle"].tolist() == list(range(10))
        _write(v, 10, 1, 0.0, 0.0, 0.0)
        assert tail.poll()["cycle"].tolist() == [10]
        assert len(tail.poll()) == 0
        # The ring wraps: slot 0 now holds cycle 50, found by its cycle number.
        for i in range(11, 60):
            v["valid"][i % 50] = 0
            v["cycle"][i % 50] = i
            v["valid"][i % 50] = 1
        assert tail.poll()["cycle"].tolist() == list(range(11, 60))
    tail.close()


def test_monitor_counts_faults_late_cycles_and_the_error(tmp_path):
    with MappedRecords(tmp_path / "control.npy", CONTROL_RECORD, 100) as rec, \
            MappedRecords(tmp_path / "jitter.npy", JITTER_RECORD, 100) as jit:
        mon = RunMonitor(tmp_path, criteria_start=1.0)
        assert mon.poll() is not None and mon.line() == "waiting for the controller's first cycle"
        states = [0] * 5 + [1] * 20 + [2] * 5 + [1] * 10 + [2] * 3 + [1] * 7
        for i, st in enumerate(states):
            t_ref = (i - 5) * 0.1 if st == 1 else np.nan
            err = 0.4e-3 if i == 30 else 0.1e-3  # 0.4 mm at t_ref 2.5 s: the max
            _write(rec.views, i, st, err if st == 1 else 0.0, 0.0, t_ref)
            j = jit.views
            j["cycle"][i], j["overrun"][i], j["valid"][i] = i, 1 if i % 10 == 3 else 0, 1
        mon.poll()
        assert mon.faults == 2 and mon.late == 5 and mon.cycles == 50
        assert mon.state == "RUN" and mon.t == pytest.approx(0.049)
        assert mon.max_error_m == pytest.approx(0.4e-3)
        assert mon.line() == "RUN     t    0.05 s  |e| 0.100 mm (max 0.400)  late 5  faults 2"
        mon.close()


def test_status_line_rewrites_itself_on_a_terminal_and_prints_seldom_elsewhere():
    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty = Tty()
    line = StatusLine(tty)
    line.show("RUN t 1")
    line.show("RUN")
    line.end()
    assert tty.getvalue() == "\rRUN t 1\rRUN    \n"
    log = io.StringIO()
    line = StatusLine(log, interval_s=60.0)
    for i in range(50):
        line.show(f"RUN t {i}")
    line.show("STOPPED", force=True)
    assert log.getvalue() == "RUN t 0\nSTOPPED\n"


@pytest.mark.parametrize("url,message", [
    ("udp://8.8.8.8:9870", "8.8.8.8 is not a loopback address"),
    ("tcp://127.0.0.1:9870", "expected udp://HOST:PORT"),
    ("udp://127.0.0.1", "the port must be in 1..65535"),
    ("udp://127.0.0.1:99999", "the port must be in 1..65535"),
])
def test_live_url_checks(url, message):
    with pytest.raises(UserInputError, match="--live") as exc:
        parse_live_url(url)
    assert message in str(exc.value)
    assert parse_live_url("udp://127.0.0.1:9870") == ("127.0.0.1", 9870)
    assert parse_live_url("udp://8.8.8.8:9870", allow_remote=True) == ("8.8.8.8", 9870)


def _listener():
    from hil.can.buses import raise_receive_buffer

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raise_receive_buffer(sock, 1 << 24)  # the test reads after the run: hold all of it
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(5.0)
    return sock


def test_stream_sends_one_json_datagram_per_record(tmp_path):
    rx = _listener()
    stream = LiveStream("127.0.0.1", rx.getsockname()[1])
    rec = np.zeros(3, dtype=CONTROL_RECORD)
    rec["cycle"] = [7, 8, 9]
    rec["t"] = [0.007, 0.008, 0.009]
    rec["y_meas"] = [0.01, 0.011, 0.012]
    rec["y_ref"] = 0.0105
    rec["v_est"] = np.nan  # not finite: sent as null
    rec["state"] = 1
    stream.send(rec)
    got = [json.loads(rx.recv(65536)) for _ in range(3)]
    stream.close()
    rx.close()
    assert [g["cycle"] for g in got] == [7, 8, 9] and got[0]["timestamp"] == 0.007
    assert got[2]["error"] == pytest.approx(0.0015) and got[0]["v_est"] is None
    assert set(got[0]) == {"timestamp", "cycle", "state", "error", "y_meas", "y_ref", "y_est",
                           "v_est", "v_ref", "a_est", "a_ref", "u", "p1", "p2"}


def test_stream_socket_survives_an_exec(tmp_path):
    """The socket goes through exec by its fd (how it reaches the host from a namespace)."""
    rx = _listener()
    stream = LiveStream("127.0.0.1", rx.getsockname()[1])
    stream.inherit()
    try:
        code = ("from hil.run.live import LiveStream; import numpy as np; "
                "from hil.node.control_node import CONTROL_RECORD; s = LiveStream.inherited(); "
                "r = np.zeros(1, dtype=CONTROL_RECORD); r['cycle'] = 42; s.send(r); s.close()")
        fd = stream.sock.fileno()
        subprocess.run([sys.executable, "-c", code], check=True, pass_fds=(fd,), timeout=60,
                       env=dict(os.environ))
        assert json.loads(rx.recv(65536))["cycle"] == 42
    finally:
        os.environ.pop(LIVE_FD_ENV, None)
        stream.close()
        rx.close()


def test_a_run_streams_every_cycle_and_shows_its_status(tmp_path):
    """hil run on the in-process virtual bus: one datagram per controller cycle reaches a plain
    UDP socket, and the status line names the state, the error and the faults."""
    from hil.can import buses
    from hil.rt.mapped import load_records
    from hil.run import run_hil

    rx = _listener()
    stream = LiveStream("127.0.0.1", rx.getsockname()[1])
    log = io.StringIO()
    try:
        result = run_hil(test="1", duration=1.2, clock="lockstep", out_dir=tmp_path / "run",
                         plan=buses.select_bus("virtual", "live-test"), echo=lambda m: None,
                         live=stream, status=StatusLine(log))
        rx.settimeout(0.5)
        got = []
        try:
            while True:
                got.append(json.loads(rx.recv(65536)))
        except socket.timeout:
            pass
    finally:
        stream.close()
        rx.close()
    cycles = load_records(tmp_path / "run" / "control.npy")["cycle"]
    assert [g["cycle"] for g in got] == cycles.tolist()
    assert result.verdict.passed, result.verdict.line()
    last = log.getvalue().strip().splitlines()[-1]
    assert last.startswith("RUN ") and "faults 0" in last and "late 0" in last
