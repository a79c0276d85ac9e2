"""``hil run --bus-only``: a bus without nodes, kept until SIGINT, to start the nodes by hand.

On a machine without vcan the fallback bus (python-can's udp_multicast) lives in a private
network namespace that only ``hil run``'s processes share, so ``hil bench`` and ``hil control``
cannot be started separately, nor ``candump``-like tools attached. ``--bus-only`` moves
itself into such a namespace like a normal run, writes a run folder (``run.json`` with the bus and
the namespace's pid, the frame log of everything on the bus) and waits; ``hil attach RUN --
CMD`` then runs any command inside that namespace, on that bus::

    hil run --bus-only --out runs/bus &
    hil attach runs/bus -- hil bench --clock lockstep
    hil attach runs/bus -- hil control --clock lockstep --duration 5
    hil attach runs/bus -- python -m can.viewer

SIGINT/SIGTERM end it (exit 0: that is how it ends); the namespace ends with its last process.
On a bus every process of the host already shares (socketcan vcan0, a physical interface) there
is nothing to keep: start the nodes directly.

The frame logger reads in 2 ms batches (:class:`hil.rt.busio.BatchNotifier`: no sender waits on
its wake-up) and, while the nodes' heartbeats say lockstep, holds its frames in its socket and
reads them in bulk when the run pauses or ends (:class:`LockstepHold`): both lockstep nodes keep
a core busy, and on two cores every batch it takes stalls one of them, as in a lockstep
``hil run`` (the C firmware's program as the controller, 20 s of test 1, ``HIL_JIT=on``, one run
each: 4.2x real time with a batch every second, 6.7x held until the run ended).
"""
from __future__ import annotations

import json
import time

import click
import can

from hil.errors import UserInputError

__all__ = ["keep_bus", "LockstepHold", "LOCKSTEP_HOLD_S", "LOCKSTEP_IDLE_S"]

#: While lockstep nodes run, the bus-only logger reads its held frames at least this often (s),
#: and once the bus was quiet for LOCKSTEP_IDLE_S (the nodes stopped).
LOCKSTEP_HOLD_S = 10.0
LOCKSTEP_IDLE_S = 0.5


class LockstepHold(can.Listener):
    """Holds a :class:`hil.rt.busio.BatchNotifier` while the nodes on the bus run in lockstep.

    A bench or controller heartbeat with its node's lockstep flag (``bench_sim.process.
    FLAG_LOCKSTEP``, ``hil.node.control_node.FLAG_LOCKSTEP``) holds it: a batch when its queue
    is half full, once the bus was quiet for :data:`LOCKSTEP_IDLE_S` (the run ended) or at least
    every :data:`LOCKSTEP_HOLD_S` (so that this listener still sees the heartbeats); a heartbeat
    without the flag (a node in real time) releases it. Heartbeats are not E2E-checked here: a
    corrupted one only changes when the log is written, never what.

    Attributes:
        holds: how often it started holding.
    """

    def __init__(self, codecs, notifier=None):
        from bench_sim.process import FLAG_LOCKSTEP as BENCH_LOCKSTEP
        from hil.node.control_node import FLAG_LOCKSTEP as CONTROLLER_LOCKSTEP

        self.flags = {codecs.bench_heartbeat.frame_id: BENCH_LOCKSTEP,
                      codecs.controller_heartbeat.frame_id: CONTROLLER_LOCKSTEP}
        self.flags_byte = next(s.start_bit for s in codecs.bench_heartbeat.signals
                               if s.name == "Flags") // 8
        self.notifier = notifier
        self.holding = False
        self.holds = 0

    def on_message_received(self, msg: can.Message) -> None:
        flag = self.flags.get(msg.arbitration_id)
        if flag is None or len(msg.data) != 8 or self.notifier is None:
            return
        if msg.data[self.flags_byte] & flag:
            if not self.holding:
                self.holding = self.notifier.hold(LOCKSTEP_HOLD_S, LOCKSTEP_IDLE_S)
                self.holds += 1 if self.holding else 0
        elif self.holding:
            self.notifier.release()
            self.holding = False


def keep_bus(bus, out, force: bool, log_format: str = "log") -> int:
    """Keep the bus (and its namespace) with a frame logger until SIGINT/SIGTERM; returns 0.

    Args:
        bus: the command's :class:`hil.commands.options.BusOptions`.
        out: ``--out`` (None: ``runs/<timestamp>-bus``).
        force: ``--force`` (an existing non-empty ``out``).
        log_format: suffix of the frame log.

    Raises:
        UserInputError: a bus every process shares already, a single-process bus, an unusable
            folder or interface.
    """
    from hil.can import buses
    from hil.procs import install_stop_handlers
    from hil.run import folders
    from hil.run.orchestrate import (LOG_RECEIVE_BUFFER_BYTES, _frame_logger, _write_record,
                                     netns_record)

    run_dir = folders.choose(out, force, suffix="-bus")
    plan = bus.select()
    if plan.needs_netns:
        click.echo(plan.message, err=True)
        buses.move_into_private_netns()
        plan = bus.select()   # inside it now
    if plan.single_process:
        raise UserInputError(f"--bus-only: {plan.describe()} connects the buses of one process "
                             "only; nodes started separately could not share it")
    if plan.interface != "udp_multicast":
        raise UserInputError(f"--bus-only: {plan.describe()} is shared by every process of this "
                             "machine already; start `hil bench` and `hil control` on it "
                             "directly (no namespace to keep)")
    log_bus = buses.open_bus(plan, receive_buffer_bytes=LOG_RECEIVE_BUFFER_BYTES)
    try:
        folders.create(run_dir)
        record = {"bus_only": True, "bus": plan.as_dict(),
                  "started": time.strftime("%Y%m%d-%H%M%S"), **netns_record(plan)}
        _write_record(run_dir, record)
        log_path = run_dir / f"frames.{log_format}"
        logger = _frame_logger(log_path, plan)
    except BaseException:
        log_bus.shutdown()
        raise
    from hil.can.frames import load_codecs
    from hil.rt.busio import BatchNotifier

    watch = LockstepHold(load_codecs())
    notifier = BatchNotifier(log_bus, [logger, watch])
    watch.notifier = notifier
    stop = install_stop_handlers()
    click.echo(f"{plan.message}\nbus-only: {plan.describe()} kept in the private network "
               f"namespace of pid {record['netns_pid']}; frames logged to {log_path}.\n"
               f"Start the nodes in it, each in its own terminal:\n"
               f"  hil attach {run_dir} -- hil bench --clock lockstep\n"
               f"  hil attach {run_dir} -- hil control --clock lockstep --duration 5\n"
               f"or any CAN tool (python -m can.viewer). Ctrl-C ends the bus.", err=True)
    try:
        while not stop.wait(0.2):
            pass
    finally:
        notifier.stop()
        log_bus.shutdown()
    record["stopped"] = time.strftime("%Y%m%d-%H%M%S")
    record["frame_log_lockstep_holds"] = watch.holds
    record["frame_log_held_batches"] = notifier.held_batches
    record["frame_log_reordered"] = logger.reordered
    record["frame_log_late"] = logger.late
    _write_record(run_dir, record)
    click.echo(f"bus-only: ended; frame log {log_path}", err=True)
    return 0


def attach_argv(run_dir, command: list[str]) -> tuple[list[str], dict]:
    """``nsenter`` argv and environment to run ``command`` in the namespace of a running run.

    The environment names the run's bus for python-can (``CAN_INTERFACE``, ``CAN_CHANNEL``), so
    ``hil bench``, ``hil control`` and python-can's own tools find it without flags, and says
    the process is in the namespace (``HIL_NETNS=1``).

    Raises:
        UserInputError: no run folder, a run without a namespace, a run that ended.
    """
    import os
    import shutil
    from pathlib import Path

    from hil.can.buses import NETNS_ENV
    from hil.procs import start_time

    run_dir = Path(run_dir)
    path = run_dir / "run.json"
    try:
        record = json.loads(path.read_text())
    except FileNotFoundError:
        raise UserInputError(f"{run_dir}: not a run folder (no run.json)") from None
    except (OSError, ValueError) as exc:
        raise UserInputError(f"{path}: cannot be read ({exc})") from None
    pid = record.get("netns_pid")
    bus = record.get("bus") or {}
    if not pid:
        raise UserInputError(f"{run_dir}: the run used {bus.get('interface')}:"
                             f"{bus.get('channel')} without a private network namespace; run "
                             "the command directly, it shares the bus already")
    if record.get("stopped") or start_time(int(pid)) != record.get("netns_pid_start"):
        raise UserInputError(f"{run_dir}: the run is not running any more (its process {pid} "
                             "ended), so its namespace is gone; start `hil run --bus-only`")
    if not command:
        raise UserInputError("hil attach: no command given; e.g. hil attach RUN -- hil bench")
    nsenter = shutil.which("nsenter")
    if nsenter is None:
        raise UserInputError("hil attach needs `nsenter` (util-linux)")
    if os.geteuid() != 0:
        raise UserInputError("hil attach: entering another process's network namespace needs "
                             "root")
    env = dict(os.environ, **{NETNS_ENV: "1", "CAN_INTERFACE": str(bus.get("interface")),
                              "CAN_CHANNEL": str(bus.get("channel"))})
    return [nsenter, f"--net=/proc/{int(pid)}/ns/net", "--", *command], env
