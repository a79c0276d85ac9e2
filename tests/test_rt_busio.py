"""hil.rt.busio: every pending frame in one recvmmsg, the command in one sendto, with numbers.

The udp_multicast cases run in a private network namespace this test creates (loopback only;
needs root, skipped otherwise). The python-can fallback is exercised on the virtual interface.
"""
import json
import os
import subprocess
import sys
import textwrap
import time

import can
import pytest

from hil.can.buses import netns_available, netns_command
from hil.can.frames import load_codecs
from hil.rt.busio import CommandSender, PythonCanReader, pending_reader

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

_CHILD = textwrap.dedent("""
    import json, socket, sys, time
    import can
    from hil.can.frames import load_codecs
    from hil.rt.busio import CommandSender, pending_reader
    codecs = load_codecs()
    ch = "239.74.163.2"
    tx = can.Bus(interface="udp_multicast", channel=ch, fd=True)
    rx = can.Bus(interface="udp_multicast", channel=ch, fd=False)
    ref = can.Bus(interface="udp_multicast", channel=ch, fd=False)   # python-can's own recv
    flt = can.Bus(interface="udp_multicast", channel=ch, fd=False,
                  can_filters=[{"can_id": codecs.chamber_pressures.frame_id, "can_mask": 0x7FF}])
    reader, freader = pending_reader(rx), pending_reader(flt)
    out = {"kind": reader.kind, "filtered_kind": freader.kind}
    got, fgot = [], []
    handle = lambda m, now: got.append((m, now))

    def drain_ref():
        msgs = []
        while True:
            m = ref.recv(0.05)
            if m is None:
                return msgs
            msgs.append(m)

    # Seen here (2 runs in 30): the first frames after the sockets were made carried receive
    # timestamps about 1 ms apart on two sockets, as when the kernel's deferred switch to
    # stamping on arrival had not run yet and each socket stamped when it read. A first frame,
    # read by both, after a pause, keeps that out of the comparison below.
    time.sleep(0.1)
    tx.send(can.Message(arbitration_id=0x7F0, data=b"warm-up", is_extended_id=False))
    time.sleep(0.05)
    reader.read(lambda m, now: None, 0); freader.read(lambda m, now: None, 0); drain_ref()

    # 1. an empty read, then 40 frames (more than the 16 slots) read by one read()
    out["empty"] = reader.read(handle, 7)
    enc, prs = codecs.encoder_position, codecs.chamber_pressures
    m_enc, m_prs = enc.new_message(), prs.new_message()
    sent = []
    for k in range(20):
        enc.pack_into(m_enc.data, 1e-3 * k, 1, 0, k)
        prs.pack_into(m_prs.data, 60e5, 55e5, 1, k)
        tx.send(m_enc); tx.send(m_prs)
        sent += [(m_enc.arbitration_id, bytes(m_enc.data)), (m_prs.arbitration_id, bytes(m_prs.data))]
    time.sleep(0.05)
    t_wall = time.time()
    out["read40"] = reader.read(handle, 7)
    out["again"] = reader.read(handle, 7)
    theirs = drain_ref()
    out["same_as_sent"] = [(m.arbitration_id, bytes(m.data)) for m, _ in got] == sent
    out["same_as_python_can"] = [(m.arbitration_id, bytes(m.data), m.dlc, m.is_extended_id,
                                  m.is_fd, m.is_remote_frame, m.timestamp) for m, _ in got] == \\
        [(m.arbitration_id, bytes(m.data), m.dlc, m.is_extended_id, m.is_fd, m.is_remote_frame,
          m.timestamp) for m in theirs]
    out["now_passed"] = all(now == 7 for _, now in got)
    out["timestamp_age_s"] = [t_wall - m.timestamp for m, _ in got[:1] + got[-1:]]
    freader.read(lambda m, now: fgot.append(m.arbitration_id), 0)
    out["filtered_ids"] = sorted(set(fgot))
    out["filtered_n"] = len(fgot)

    # 2. wait(): a timeout without frames, then a frame that is already there
    t0 = time.monotonic_ns()
    out["wait_empty"] = reader.wait(3_000_000)
    out["wait_empty_ns"] = time.monotonic_ns() - t0
    tx.send(m_enc)
    time.sleep(0.01)
    t0 = time.monotonic_ns()
    out["wait_ready"] = reader.wait(500_000_000)
    out["wait_ready_ns"] = time.monotonic_ns() - t0
    got.clear(); reader.read(handle, 0); drain_ref()
    out["after_wait"] = len(got)

    # 3. an undecodable datagram and a CAN FD frame are skipped, the next frame still arrives
    # (python-can's own recv raises CanOperationError on the junk: the reference bus is closed)
    ref.shutdown()
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    junk.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
    junk.sendto(b"\\x93not-a-frame", (ch, 43113))
    tx.send(can.Message(arbitration_id=0x123, data=bytes(12), is_fd=True, is_extended_id=False))
    tx.send(m_prs)
    time.sleep(0.05)
    got.clear()
    out["junk_read"] = reader.read(handle, 0)
    out["junk_kept"] = [m.arbitration_id for m, _ in got]
    out["undecodable"] = reader.undecodable
    ref = can.Bus(interface="udp_multicast", channel=ch, fd=False)

    # 4. the prepacked command: python-can decodes exactly what bus.send would have sent
    cmd = codecs.valve_command.new_message()
    sender = CommandSender(tx, cmd)
    out["sender_kind"] = sender.kind
    decoded = []
    for k, u in enumerate((1.5, -2.25, 0.0)):
        codecs.valve_command.pack_into(cmd.data, u, 1, k, k)
        sender.send()
        m = ref.recv(1.0)
        decoded.append([m.arbitration_id, m.dlc, m.is_extended_id, m.is_fd,
                        list(codecs.valve_command.unpack(bytes(m.data)))])
    out["commands"] = decoded
    for b in (tx, rx, ref, flt):
        b.shutdown()
    print(json.dumps(out))
""")


@pytest.fixture(scope="module")
def netns_result():
    ok, why = netns_available()
    if not ok:
        pytest.skip(f"no private network namespace: {why}")
    env = dict(os.environ, PYTHONPATH=ROOT)
    env.pop("HIL_NETNS", None)
    proc = subprocess.run(netns_command([sys.executable, "-c", _CHILD]), capture_output=True,
                          text=True, timeout=120, env=env, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="recvmmsg: Linux")
def test_udp_multicast_gets_the_recvmmsg_reader_and_the_prepacked_sender(netns_result):
    assert netns_result["kind"] == "recvmmsg"
    assert netns_result["filtered_kind"] == "recvmmsg"
    assert netns_result["sender_kind"] == "prepacked"


def test_one_read_takes_every_queued_frame_as_python_can_would(netns_result):
    r = netns_result
    assert r["empty"] == 0
    assert r["read40"] == 40 and r["again"] == 0    # 40 frames > 16 slots: all in one read()
    assert r["same_as_sent"] is True
    assert r["same_as_python_can"] is True          # IDs, data, flags and kernel timestamps
    assert r["now_passed"] is True
    assert all(0.0 <= age < 1.0 for age in r["timestamp_age_s"])


def test_software_filters_still_apply(netns_result):
    prs_id = load_codecs().chamber_pressures.frame_id
    assert netns_result["filtered_ids"] == [prs_id]
    assert netns_result["filtered_n"] == 20


def test_wait_times_out_without_frames_and_returns_at_once_with_one(netns_result):
    r = netns_result
    assert r["wait_empty"] is False
    assert 3_000_000 <= r["wait_empty_ns"] < 100_000_000
    assert r["wait_ready"] is True
    assert r["wait_ready_ns"] < 100_000_000     # not the 500 ms timeout
    assert r["after_wait"] == 1


def test_an_undecodable_datagram_and_an_fd_frame_are_skipped(netns_result):
    r = netns_result
    assert r["junk_kept"] == [load_codecs().chamber_pressures.frame_id]
    assert r["undecodable"] == 1
    assert r["junk_read"] == 3   # datagrams taken off the socket: junk, FD frame, pressures


def test_prepacked_command_decodes_like_bus_send(netns_result):
    cmd_id = load_codecs().valve_command.frame_id
    rows = netns_result["commands"]
    assert [row[:4] for row in rows] == [[cmd_id, 8, False, False]] * 3
    volts = [row[4][0] for row in rows]
    assert volts == pytest.approx([1.5, -2.25, 0.0], abs=1e-3)
    assert [row[4][1:3] for row in rows] == [[1, 0], [1, 1], [1, 2]]   # enable, echo


def test_python_can_reader_on_the_virtual_bus_holds_the_frame_that_ends_a_wait():
    a = can.Bus(interface="virtual", channel="busio-test")
    b = can.Bus(interface="virtual", channel="busio-test")
    try:
        reader = pending_reader(b)
        assert isinstance(reader, PythonCanReader) and reader.kind == "python-can"
        got = []
        t0 = time.monotonic_ns()
        assert reader.wait(5_000_000) is False
        assert time.monotonic_ns() - t0 >= 4_000_000
        for k in range(3):
            a.send(can.Message(arbitration_id=0x100 + k, data=bytes([k] * 8), is_extended_id=False))
        assert reader.wait(1_000_000_000) is True
        assert reader.wait(0) is True                  # the held frame is still there
        assert reader.read(lambda m, now: got.append((m.arbitration_id, now)), 42) == 3
        assert got == [(0x100, 42), (0x101, 42), (0x102, 42)]
        assert reader.read(lambda m, now: got.append(m), 0) == 0
        assert reader.wait(0) is False
    finally:
        a.shutdown()
        b.shutdown()


def test_command_sender_falls_back_to_bus_send_elsewhere():
    a = can.Bus(interface="virtual", channel="busio-send")
    b = can.Bus(interface="virtual", channel="busio-send")
    try:
        codecs = load_codecs()
        cmd = codecs.valve_command.new_message()
        sender = CommandSender(a, cmd)
        assert sender.kind == "python-can"
        codecs.valve_command.pack_into(cmd.data, 3.0, 1, 9, 4)
        sender.send()
        m = b.recv(1.0)
        assert m.arbitration_id == codecs.valve_command.frame_id
        assert codecs.valve_command.unpack(bytes(m.data))[:3] == pytest.approx((3.0, 1, 9),
                                                                              abs=1e-3)
    finally:
        a.shutdown()
        b.shutdown()


_HOLD_CHILD = textwrap.dedent("""
    import json, socket, time
    import can
    from hil.rt.busio import BatchNotifier
    ch = "239.74.163.2"
    tx = can.Bus(interface="udp_multicast", channel=ch, fd=False)
    out = {}
    for name, rcvbuf in (("big", 1 << 24), ("small", 1 << 16)):
        rx = can.Bus(interface="udp_multicast", channel=ch, fd=False)
        rx._multicast._socket.setsockopt(socket.SOL_SOCKET, 33, rcvbuf)  # SO_RCVBUFFORCE (root)
        got = []
        class Keep(can.Listener):
            def on_message_received(self, msg):
                got.append((msg.arbitration_id, bytes(msg.data), msg.timestamp))
        notifier = BatchNotifier(rx, [Keep()])
        time.sleep(0.05)
        held = notifier.hold()
        n = 400 if name == "big" else 1000
        for k in range(n):
            tx.send(can.Message(arbitration_id=0x100 + (k % 7), data=k.to_bytes(2, "big") * 4,
                                is_extended_id=False))
            if k % 25 == 24:   # bursts well under the small buffer; the notifier's intervals
                time.sleep(0.02)
        time.sleep(0.05)
        before_release = len(got)
        notifier.release()
        deadline = time.monotonic() + 5.0     # the next batches hand the held frames over
        while len(got) < n and time.monotonic() < deadline:
            time.sleep(0.005)
        notifier.stop()
        rx.shutdown()
        out[name] = {"held": held, "before_release": before_release, "n": n,
                     "got": [g[1][:2].hex() for g in got], "held_batches": notifier.held_batches,
                     "ts_sorted": all(a[2] <= b[2] for a, b in zip(got, got[1:]))}
    tx.shutdown()
    print(json.dumps(out))
""")


def test_a_held_notifier_leaves_frames_queued_and_loses_none():
    """hold(): nothing handed over while the queue is under half full (a big buffer), a batch as
    soon as it is (a small one); every frame arrives once, in order, at the release."""
    ok, why = netns_available()
    if not ok:
        pytest.skip(f"no private network namespace: {why}")
    env = dict(os.environ, PYTHONPATH=ROOT)
    env.pop("HIL_NETNS", None)
    proc = subprocess.run(netns_command([sys.executable, "-c", _HOLD_CHILD]),
                          capture_output=True, text=True, timeout=120, env=env, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    for name in ("big", "small"):
        case = r[name]
        assert case["held"] is True
        assert case["got"] == [k.to_bytes(2, "big").hex() for k in range(case["n"])], name
        assert case["ts_sorted"]
    assert r["big"]["before_release"] == 0 and r["big"]["held_batches"] == 0
    # 1000 datagrams of about 1 KiB kernel memory each fill half of the small buffer
    # (128 KiB granted for 64 KiB asked) many times over.
    assert r["small"]["held_batches"] >= 1 and r["small"]["before_release"] > 0


_HOLD_LIMITS_CHILD = textwrap.dedent("""
    import json, socket, time
    import can
    from hil.rt.busio import BatchNotifier
    ch = "239.74.163.2"
    tx = can.Bus(interface="udp_multicast", channel=ch, fd=False)
    out = {}
    for name, kwargs in (("idle", {"idle_s": 0.3}), ("max_hold", {"max_hold_s": 0.3})):
        rx = can.Bus(interface="udp_multicast", channel=ch, fd=False)
        rx._multicast._socket.setsockopt(socket.SOL_SOCKET, 33, 1 << 24)  # far from half full
        got = []
        class Keep(can.Listener):
            def on_message_received(self, msg):
                got.append(bytes(msg.data))
        notifier = BatchNotifier(rx, [Keep()])
        time.sleep(0.05)
        held = notifier.hold(**kwargs)
        if name == "idle":        # one burst, then a quiet bus
            n = 300
            for k in range(n):
                tx.send(can.Message(arbitration_id=0x100, data=k.to_bytes(2, "big") * 4,
                                    is_extended_id=False))
        else:                     # traffic that never pauses for long
            n = 150
            for k in range(n):
                tx.send(can.Message(arbitration_id=0x100, data=k.to_bytes(2, "big") * 4,
                                    is_extended_id=False))
                time.sleep(0.01)
        deadline = time.monotonic() + 10.0    # handed over while still held
        while len(got) < n and time.monotonic() < deadline:
            time.sleep(0.01)
        out[name] = {"held": held, "n": n, "got": [g[:2].hex() for g in got],
                     "held_batches": notifier.held_batches}
        notifier.stop()
        rx.shutdown()
    tx.shutdown()
    print(json.dumps(out))
""")


def test_a_held_notifier_reads_when_the_bus_is_idle_or_after_its_longest_hold():
    """hold(idle_s=...): a quiet bus (the nodes stopped) hands the held frames over without a
    release; hold(max_hold_s=...): a batch at least that often under steady traffic."""
    ok, why = netns_available()
    if not ok:
        pytest.skip(f"no private network namespace: {why}")
    env = dict(os.environ, PYTHONPATH=ROOT)
    env.pop("HIL_NETNS", None)
    proc = subprocess.run(netns_command([sys.executable, "-c", _HOLD_LIMITS_CHILD]),
                          capture_output=True, text=True, timeout=120, env=env, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    for name in ("idle", "max_hold"):
        case = r[name]
        assert case["held"] is True
        assert case["got"] == [k.to_bytes(2, "big").hex() for k in range(case["n"])], name
    assert r["idle"]["held_batches"] >= 1
    # 1.5 s of traffic with a batch at least every 0.3 s
    assert r["max_hold"]["held_batches"] >= 3


def test_bus_only_logger_is_held_while_heartbeats_say_lockstep():
    from bench_sim.process import FLAG_LOCKSTEP as BENCH_LOCKSTEP
    from hil.can.frames import load_codecs
    from hil.node.control_node import FLAG_LOCKSTEP as CONTROLLER_LOCKSTEP
    from hil.run.busonly import LOCKSTEP_HOLD_S, LOCKSTEP_IDLE_S, LockstepHold

    calls = []

    class Notifier:
        def hold(self, max_hold_s=None, idle_s=None):
            calls.append(("hold", max_hold_s, idle_s))
            return True

        def release(self):
            calls.append(("release",))

    codecs = load_codecs()

    def heartbeat(codec, flags, counter=0):
        return can.Message(arbitration_id=codec.frame_id, data=codec.pack(1, 0, flags, 0, counter),
                           is_extended_id=False)

    watch = LockstepHold(codecs, Notifier())
    watch.on_message_received(heartbeat(codecs.bench_heartbeat, 0x01))       # realtime: nothing
    assert calls == []
    watch.on_message_received(heartbeat(codecs.bench_heartbeat, BENCH_LOCKSTEP | 0x01))
    watch.on_message_received(heartbeat(codecs.controller_heartbeat, CONTROLLER_LOCKSTEP))
    assert calls == [("hold", LOCKSTEP_HOLD_S, LOCKSTEP_IDLE_S)] and watch.holding
    # other frames, a short heartbeat, the bench's flag in the controller's heartbeat: ignored
    watch.on_message_received(can.Message(arbitration_id=codecs.valve_command.frame_id,
                                          data=bytes(8), is_extended_id=False))
    watch.on_message_received(can.Message(arbitration_id=codecs.bench_heartbeat.frame_id,
                                          data=b"\x00\x00\x00", is_extended_id=False))
    assert len(calls) == 1
    watch.on_message_received(heartbeat(codecs.controller_heartbeat,
                                        BENCH_LOCKSTEP & ~CONTROLLER_LOCKSTEP))
    assert calls[-1] == ("release",) and not watch.holding
    watch.on_message_received(heartbeat(codecs.bench_heartbeat, BENCH_LOCKSTEP))
    assert calls[-1][0] == "hold" and watch.holds == 2


def test_hold_does_nothing_where_the_queue_is_unknown():
    bus = can.Bus(interface="virtual", channel="hold-test")
    from hil.rt.busio import BatchNotifier

    got = []

    class Keep(can.Listener):
        def on_message_received(self, msg):
            got.append(msg)

    notifier = BatchNotifier(bus, [Keep()])
    try:
        assert notifier.hold() is False
        other = can.Bus(interface="virtual", channel="hold-test")
        other.send(can.Message(arbitration_id=1, data=b"\x01", is_extended_id=False))
        deadline = time.monotonic() + 2.0
        while not got and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(got) == 1          # handed over at once: not held
        other.shutdown()
    finally:
        notifier.stop()
        bus.shutdown()


class _FakeClock:
    """time.monotonic_ns for hil.rt.busio, advanced by the fake sched_yield."""

    def __init__(self):
        self.now = 10 ** 12

    def monotonic_ns(self):
        return self.now


def _spinner_with(monkeypatch, yield_ns):
    """A reader's busy wait on a fake clock: each sched_yield takes yield_ns() ns."""
    import types

    from hil.rt import busio

    clock = _FakeClock()
    monkeypatch.setattr(busio, "time", types.SimpleNamespace(monotonic_ns=clock.monotonic_ns))
    yields = []

    def fake_yield():
        step = yield_ns(len(yields))
        yields.append(step)
        clock.now += step

    monkeypatch.setattr(busio.os, "sched_yield", fake_yield)
    return busio._Spinner(), clock, yields


def test_spinning_goes_on_through_the_other_nodes_turns(monkeypatch):
    """Yields of 10 us, and one of 1.6 ms (a burst elsewhere): spin to the end, no back-off."""
    from hil.rt import busio

    spinner, clock, yields = _spinner_with(
        monkeypatch, lambda i: 1_600_000 if i == 3 else 10_000)
    reads = []
    assert spinner._spin(lambda: reads.append(1), 2_000_000, 10 ** 9) is None
    assert spinner.spin_backoffs == 0
    assert sum(yields) >= 2_000_000 and len(reads) == len(yields)
    # a frame there on the 5th read is returned at once
    n = []
    assert spinner._spin(lambda: (n.append(1), "frame" if len(n) == 5 else None)[1],
                         2_000_000, 10 ** 9) == "frame"
    assert busio.YIELD_SLOW_NS < 4_000_000   # below the 4 ms a CPU hog's slice took here


def test_two_slow_yields_back_off_to_blocking_for_a_second(monkeypatch):
    """Each yield costs a 4 ms slice (a CPU-bound neighbour): the second one ends the spin, and
    the waits of the next second do not spin at all; then spinning is tried again."""
    from hil.rt import busio

    spinner, clock, yields = _spinner_with(monkeypatch, lambda i: 4_000_000)
    reads = []
    read = lambda: reads.append(1)   # noqa: E731 - nothing ever arrives
    assert spinner._spin(read, 20_000_000, 10 ** 9) is None
    assert spinner.spin_backoffs == 1 and len(yields) == 2
    before = len(reads)
    clock.now += busio.SPIN_BACKOFF_NS - 10_000_000
    assert spinner._spin(read, 20_000_000, 10 ** 9) is None
    assert len(reads) == before            # backed off: not even one read, no yield
    clock.now += 20_000_000                # the second is over
    assert spinner._spin(read, 20_000_000, 10 ** 9) is None
    assert len(reads) > before and spinner.spin_backoffs == 2
