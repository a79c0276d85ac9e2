"""The floor of a lockstep step on this bus: two processes that exchange a lockstep step's frames
and compute nothing.

Run inside a private network namespace (``benchmarks.bench_lockstep`` wraps it with
:func:`hil.can.buses.netns_command`): ``python -m benchmarks.lockstep_floor STEPS [--listener]``.
The "bench" side sends two 8-byte frames (as EncoderPosition and ChamberPressures) and waits for
one reply; the "controller" side waits for the second frame and answers with one (as
ValveCommand). Both receive with :func:`hil.rt.busio.pending_reader` and the nodes' lockstep spin
(busy-wait with ``sched_yield`` before blocking), and send with
:class:`hil.rt.busio.CommandSender` (one ``sendto`` of a datagram packed once), as the nodes
do. ``--listener``: a third process reads every frame in 2 ms batches, like ``hil run``'s frame
logger. Prints one JSON line: the round trip per step (us), p50/p90/p99.
"""
from __future__ import annotations

import json
import multiprocessing
import sys
import time

import numpy as np

CHANNEL = "239.74.163.9"
SPIN_NS = 2_000_000
IDS = (0x10, 0x11, 0x20)   # encoder-like, pressure-like, command-like


def _bus():
    from hil.can.pycan import import_can_without_mf4

    import_can_without_mf4()
    import can

    return can.Bus(interface="udp_multicast", channel=CHANNEL, receive_own_messages=False)


def _controller(steps: int, ready) -> None:
    import can

    from hil.rt.busio import CommandSender, pending_reader

    bus = _bus()
    recv = pending_reader(bus).recv
    reply = CommandSender(bus, can.Message(arbitration_id=IDS[2], data=bytes(8),
                                           is_extended_id=False))
    ready.set()
    answered = 0
    while answered < steps:
        msg = recv(2_000_000_000, SPIN_NS)
        if msg is not None and msg.arbitration_id == IDS[1]:
            reply.send()
            answered += 1
    bus.shutdown()


def _listener(stop) -> None:
    import can

    from hil.rt.busio import BatchNotifier

    bus = _bus()
    notifier = BatchNotifier(bus, [can.BufferedReader()])
    stop.wait()
    notifier.stop()
    bus.shutdown()


def main(steps: int, listener: bool) -> dict:
    from hil.rt.busio import CommandSender, pending_reader

    ctx = multiprocessing.get_context("spawn")
    ready, stop = ctx.Event(), ctx.Event()
    procs = [ctx.Process(target=_controller, args=(steps, ready))]
    if listener:
        procs.append(ctx.Process(target=_listener, args=(stop,)))
    for p in procs:
        p.start()
    bus = _bus()
    import can

    recv = pending_reader(bus).recv
    frames = [CommandSender(bus, can.Message(arbitration_id=i, data=bytes(8),
                                             is_extended_id=False)) for i in IDS[:2]]
    ready.wait(30)
    time.sleep(0.3)                        # the listener's socket joined too
    rtt = np.empty(steps)
    for k in range(steps):
        t0 = time.perf_counter_ns()
        for f in frames:
            f.send()
        while True:
            msg = recv(2_000_000_000, SPIN_NS)
            if msg is not None and msg.arbitration_id == IDS[2]:
                break
        rtt[k] = (time.perf_counter_ns() - t0) * 1e-3
    stop.set()
    for p in procs:
        p.join(10)
    bus.shutdown()
    body = rtt[steps // 10:]               # the first tenth warms up
    return {"steps": steps, "listener": listener,
            "round_trip_us": {"p50": round(float(np.percentile(body, 50)), 1),
                              "p90": round(float(np.percentile(body, 90)), 1),
                              "p99": round(float(np.percentile(body, 99)), 1)}}


if __name__ == "__main__":
    print(json.dumps(main(int(sys.argv[1]), "--listener" in sys.argv[2:])))
