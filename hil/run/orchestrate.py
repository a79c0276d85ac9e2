"""``run_hil``: bench + controller on one bus, a run folder, a summary.

1. reads and checks every input (:func:`hil.run.nodes.validate_inputs`) and chooses the bus with
   :func:`hil.can.buses.select_bus` (socketcan vcan0 by default; else udp_multicast inside a
   private network namespace, which the ``run`` command moves itself into; else a
   single-process ``virtual`` bus, said loudly);
2. creates the run folder ``runs/<timestamp>/`` with the configs used (``bench.toml``,
   ``controller.toml``, ``run.toml``, ``run.json`` with the arguments and the bus plan);
3. starts the frame logger (python-can's :class:`can.Logger` on its own bus connection, in the
   launcher, so it is never in the controller's 1 ms path), then the bench and the controller:
   two OS processes (``python -m hil bench`` / ``python -m hil control``) or, on a virtual bus,
   two threads of this process (:class:`Nodes`);
4. waits for both heartbeats (:class:`HeartbeatListener`), lets the controller run its
   ``duration`` (it stops itself: STOPPED, last command 0 V) with a progress bar, then stops the
   bench with SIGTERM; SIGINT/SIGTERM to the launcher end the run early but cleanly;
5. writes ``summary.json`` (:func:`hil.run.summary.summarize_run`: analysis, plot, baseline).

Run folder contents: ``frames.log`` (candump format; ``.asc``/``.blf`` by choice; ``.mf4`` is
converted from the candump log at the end with python-can's MF4Writer, both kept), ``jitter.npy``
(+ ``jitter.csv`` on request), ``control.npy`` (controller signals), ``bench.npy`` (the bench's true
state), ``control.json``/``bench.json`` (each node's own summary), ``summary.json``,
``summary.png``, the nodes' output ``bench.out``/``control.out``, and the configs.
"""
from __future__ import annotations

import datetime as _dt
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import can

from hil.errors import UserInputError
from hil.paths import CONFIGS, child_process, runs_dir
from hil.procs import stop_handlers
from hil.rt.busio import BatchNotifier
from hil.run.baseline import start_baseline
from hil.run.framelog import TimestampOrderedWriter
from hil.run.nodes import BENCH_RECORD_MARGIN_S, in_process_nodes, validate_inputs
from hil.run.settings import DEFAULT_RUN_CONFIG
from hil.run.summary import summarize_run

__all__ = ["RunError", "RunInterrupted", "RunResult", "run_hil", "check_duration", "netns_record", "HeartbeatListener", "Nodes",
           "LOG_RECEIVE_BUFFER_BYTES"]

LOG_RECEIVE_BUFFER_BYTES = 1 << 26  # frame logger socket (granted beyond rmem_max only as root)
#: Longest wait for the nodes to finish importing their modules (s): beyond it a node is taken
#: as hung. The heartbeat wait itself (run.toml ``[run] heartbeat_wait_s``) starts once both
#: have imported.
IMPORT_WAIT_LIMIT_S = 600.0


class RunError(RuntimeError):
    """The run could not be carried out (a node did not start); not a user-input problem."""


class RunInterrupted(RunError):
    """SIGINT/SIGTERM before both nodes were up (the command exits 130)."""


@dataclass
class RunResult:
    """What ``hil run`` prints."""

    run_dir: Path
    summary: dict = field(default_factory=dict)
    verdict: object = None  # hil.verdict.Verdict


def run_hil(*, test: str | None = None, diff: str | None = None, duration: float | None = None,
            interface: str | None = None, channel: str | None = None, clock: str = "realtime",
            scenarios: tuple = (), faults: tuple = (), out_dir: Path | None = None,
            log_format: str = "log", csv: bool = False, rt: bool = False,
            run_config: Path | None = None, controller_config: Path | None = None,
            bench_config: Path | None = None, plan=None, echo=print,
            firmware: bool = False, bus_kwargs: dict | None = None, seed: int | None = None,
            model_pairs=(), model_bench=None, profile: str = "native",
            network: Path | None = None, force: bool = False,
            max_error_mm: float | None = None, allow_faults: bool = False,
            report_only: bool = False, live=None, status=None,
            firmware_node: bool = False, inputs=None) -> RunResult:
    """Run bench + controller on one bus and return the summary (see the module docstring).

    Args:
        bus_kwargs: extra ``can.Bus`` arguments of the user (``--bitrate``, ``--bus-kwargs``):
            used for ``plan`` when it is None, and passed on to both node processes.
        plan: the :class:`~hil.can.buses.BusPlan` (None: chosen here from ``interface``,
            ``channel`` and ``bus_kwargs``).
        echo: where progress messages go.
        seed: the bench draw's and sensors' seed (None: the bench at its values).
        model_pairs, model_bench: the law's nominal model (``--model``, ``--model-bench``).
        profile: ``"native"`` or ``"canopen"`` (docs/canopen.md); ``network``: the CANopen
            network file (None: configs/canopen/network.toml).
        force: write into an existing, non-empty ``out_dir`` (:mod:`hil.run.folders`).
        max_error_mm, allow_faults: the verdict's flags (:func:`hil.criteria.limits`).
        report_only: judge only the run's own health (node failures), not the pass criteria.
        live: a :class:`hil.run.live.LiveStream` the signals go to while the run goes, or None.
        status: a :class:`hil.run.live.StatusLine` (None: one on stderr).
        firmware_node: the controller node is the C firmware's program ``hilfw-controller``
            (:mod:`hil.firmware.program`; built when missing or stale), not ``hil control``.
        inputs: what :func:`hil.run.nodes.validate_inputs` returned for these same arguments
            (the command validated them before anything started), or None: validated here.
        (the others: the flags of ``hil run``.)

    Returns:
        the :class:`RunResult`; ``summary["verdict"]`` is the verdict's JSON and
        ``result.verdict`` the :class:`hil.verdict.Verdict`.

    Raises:
        UserInputError: bad configs, bus not available, a folder that cannot be written.
        RunError: a node that did not start (:class:`RunInterrupted`: a stop request before
            both were up).
    """
    from hil.can import buses
    from hil.can.frames import load_codecs
    from hil.criteria import limits as verdict_limits
    from hil.run import folders

    settings, bench_params, controller, scenario = inputs or validate_inputs(
        test=test, diff=diff, scenarios=scenarios, faults=faults, run_config=run_config,
        controller_config=controller_config, bench_config=bench_config, firmware=firmware,
        seed=seed, model_pairs=model_pairs, model_bench=model_bench,
        profile=profile, network=network)
    from hil.control.model import mismatch_summary

    mismatch = mismatch_summary(controller.model, bench_params, mil=False)
    limits = verdict_limits(scenario, settings.verdict, max_error_mm=max_error_mm,
                            allow_faults=allow_faults)
    codecs = load_codecs()
    if plan is None:
        plan = buses.select_bus(interface, channel, **(bus_kwargs or {}))
    if plan.needs_netns:
        raise UserInputError("internal: the run command must re-execute itself in a namespace")
    duration = scenario.duration if duration is None else check_duration(duration)
    program = _controller_program(plan, profile, firmware) if firmware_node else None
    run_dir = folders.choose(out_dir, force)
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    # The frame logger's bus first: an interface that cannot be opened leaves no run folder.
    # It must not lose frames when it falls behind a burst (a rogue flood on udp_multicast runs
    # far above any real bus's frame rate): a 64 MiB receive buffer.
    log_bus = buses.open_bus(plan, receive_buffer_bytes=LOG_RECEIVE_BUFFER_BYTES)
    try:
        folders.create(run_dir)
        _copy_configs(run_dir, bench_config, controller_config, run_config, scenarios)
    except BaseException:
        log_bus.shutdown()
        raise
    if profile == "canopen":
        from hil.canopen.config import load_network

        net = load_network(network)
        shutil.copytree(net.source.parent, run_dir / "canopen", dirs_exist_ok=True)
    diff_name = diff or getattr(getattr(controller, "differentiator", None), "name", None) \
        or "(config)"
    record = {"test": test, "diff": diff_name, "firmware": firmware,
              "firmware_node": str(program) if program else None, "duration_s": duration,
              "clock": clock, "profile": profile,
              "scenarios": list(scenarios), "faults": list(faults), "rt": rt,
              "bench": bench_params.source, "seed": seed, "model": mismatch,
              "bus": plan.as_dict(), "started": stamp, "python": sys.version.split()[0],
              "spin_s": settings.control.spin_s,
              **netns_record(plan),
              "limits": None if report_only else limits.as_dict()}
    _write_record(run_dir, record)
    _announce(plan, echo)
    echo(mismatch["text"])
    recovery = settings.recovery(plan.physical)
    # MF4: python-can's MF4Writer costs about 0.4 ms a frame here, slower than the bus's three
    # frames a millisecond: the run logs candump and converts the log with it at the end.
    log_path = run_dir / f"frames.{'log' if log_format == 'mf4' else log_format}"
    logger = _frame_logger(log_path, plan)
    hb = HeartbeatListener(codecs, profile, network)
    # In batches (every 2 ms): python-can's Notifier would be woken up by every frame, a cost
    # the nodes pay in each send (hil.rt.busio.BatchNotifier).
    notifier = BatchNotifier(log_bus, [logger, hb])
    baseline = None
    nodes = Nodes()
    t_start = time.monotonic()
    # Restored when the run returns: a run called from Python (a notebook, a test) must not
    # leave Ctrl-C setting a finished run's event.
    with stop_handlers() as stop_requested:
        try:
            if plan.single_process:
                nodes.start_threads(*in_process_nodes(
                    plan, codecs, bench_params, controller, settings, clock, duration, run_dir,
                    scenarios, faults, recovery, firmware, profile, network))
            else:
                bench_args, control_args = _node_args(
                    plan, clock, run_dir, test=test, diff=diff, duration=duration,
                    scenarios=scenarios, faults=faults, rt=rt, recovery=recovery, firmware=firmware,
                    run_config=run_config, controller_config=controller_config,
                    bench_config=bench_config, bus_kwargs=bus_kwargs, seed=seed,
                    model_pairs=model_pairs, model_bench=model_bench)
                if profile != "native":
                    for args in (bench_args, control_args):
                        args.update(profile=profile, network=network)
                control_argv = None
                if program is not None:
                    from hil.firmware import write_params
                    from hil.firmware.program import program_argv
                    from hil.run.nodes import control_options

                    options = control_options(settings)
                    params = write_params(run_dir / "hilfw-params.txt", controller,
                                          settings.watchdog_with(recovery), options)
                    control_argv = program_argv(program, params, plan, clock, duration, run_dir,
                                                options, rt)
                    echo("controller node: " + " ".join(control_argv))
                nodes.start_processes(run_dir, bench_args, control_args, control_argv)
            if not plan.single_process:
                # matplotlib's import (about 1 s) for the run's plot, while the node processes
                # start up (their imports hold the launcher here). Not beside in-process nodes:
                # the import would hold their GIL.
                threading.Thread(target=_import_pyplot, name="import-pyplot",
                                 daemon=True).start()
            _wait_heartbeats(hb, nodes, stop_requested, run_dir, settings.run.heartbeat_wait_s)
            echo(f"both heartbeats seen after {time.monotonic() - t_start:.2f} s: running "
                 f"{duration:g} s ({clock} clock)")
            if clock == "lockstep":
                # Both nodes keep a core busy: the logger's batches would stall one of them. Its
                # frames wait in its socket's queue (64 MiB) and are written in bulk, with their
                # receive timestamps (hil.rt.busio.BatchNotifier.hold).
                record["frame_log_held"] = notifier.hold()
            if clock == "realtime":
                baseline = start_baseline(duration)
            limit = duration * (1.0 if clock == "realtime" else 50.0) + 60.0
            problem = _wait_controller(nodes, limit, run_dir, scenario.criteria_start, echo,
                                       stop_requested, live, status, clock == "lockstep")
            if problem:
                record["problem"] = problem
                # Let the survivor's own watchdog act (and be logged) before it is stopped.
                time.sleep(0.3)
            if stop_requested.is_set():
                echo("stop requested (SIGINT/SIGTERM): stopping the controller, then the bench")
                record["stopped_by_signal"] = True
        finally:
            nodes.stop()
            notifier.release()
            _drain(hb)
            notifier.stop()  # also stops (flushes and closes) its listeners, the logger included
            record["frame_log_held_batches"] = notifier.held_batches
            record["frame_log_reordered"] = logger.reordered
            record["frame_log_late"] = logger.late
            log_bus.shutdown()
        if program is not None:
            from hil.firmware.program import complete_summary

            complete_summary(run_dir, controller.period)
        if log_format == "mf4":
            echo(f"writing {log_path.with_suffix('.mf4').name} (python-can's MF4Writer) from "
                 f"{log_path.name}")
            log_path = log_to_mf4(log_path, log_path.with_suffix(".mf4"))
        summary = summarize_run(run_dir, record, scenario, controller, baseline, log_path, csv,
                                nodes.procs)
        verdict = _verdict(summary, limits, bool(record.get("stopped_by_signal")), report_only)
        summary["verdict"] = verdict.to_json()
        (run_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
        return RunResult(run_dir, summary, verdict)


def _import_pyplot() -> None:
    """Import matplotlib's pyplot on the Agg backend (what :func:`hil.run.plots.plot_run` needs);
    an import that fails is left for the plot to report."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot  # noqa: F401
    except Exception:  # noqa: BLE001 - the plot says what is wrong
        pass


def _controller_program(plan, profile: str, firmware: bool) -> Path:
    """``hilfw-controller``, built if missing or stale, after checking that it can be this run's
    controller node (raises UserInputError naming the flag that excludes it)."""
    from hil.firmware.library import build_program
    from hil.firmware.program import program_interface

    if firmware:
        raise UserInputError("--firmware-node and --firmware: the program is the C firmware "
                             "already; give one of them")
    if profile != "native":
        raise UserInputError(f"--firmware-node: hilfw-controller speaks the native profile, "
                             f"not --profile {profile}")
    program_interface(plan)  # an interface it speaks
    return build_program()


def _verdict(summary: dict, limits, interrupted: bool, report_only: bool):
    """The run's verdict (:mod:`hil.criteria`); with ``report_only`` only its node failures."""
    from hil.criteria import run_verdict
    from hil.verdict import Verdict

    verdict = run_verdict(summary, limits, interrupted)
    if report_only:
        verdict = Verdict([c for c in verdict.criteria if c.name == "node_failures"],
                          interrupted)
    return verdict


#: Longest ``--duration`` of a run (s): the nodes' record rings are sized for it (1 h is about
#: 0.5 GB of records at 1 kHz).
MAX_DURATION_S = 3600.0


def check_duration(duration: float, flag: str = "--duration") -> float:
    """``duration`` (s) if it is a finite number in (0, :data:`MAX_DURATION_S`].

    Raises:
        UserInputError: naming the flag, the value and the allowed range.
    """
    import math

    duration = float(duration)
    if not (math.isfinite(duration) and 0.0 < duration <= MAX_DURATION_S):
        raise UserInputError(f"{flag} {duration:g}: expected a run time in (0, "
                             f"{MAX_DURATION_S:g}] s (the nodes preallocate their records for "
                             "it)")
    return duration


def netns_record(plan) -> dict:
    """``pid`` of this process, and ``netns_pid``/``netns_pid_start`` when it runs in a private
    network namespace (the udp_multicast fallback): ``hil attach`` enters that namespace through
    ``/proc/<netns_pid>/ns/net`` once it checked the process is still this one (its start
    time)."""
    from hil.can.buses import NETNS_ENV, in_private_netns
    from hil.procs import start_time

    out = {"pid": os.getpid(), "netns_pid": None, "netns_pid_start": None}
    if plan.interface == "udp_multicast" and (os.environ.get(NETNS_ENV) == "1"
                                              or in_private_netns()):
        out["netns_pid"] = os.getpid()
        out["netns_pid_start"] = start_time(os.getpid())
    return out


#: The frame logger has caught up once no frame came for this long after the nodes stopped (s).
DRAIN_QUIET_S = 0.3
#: ... or after this long at most (s).
DRAIN_LIMIT_S = 30.0


def _drain(hb: "HeartbeatListener") -> None:
    """Let the frame logger catch up after the nodes stopped: it may be behind a burst, and what
    is still queued on its bus when the notifier stops would be lost."""
    deadline = time.monotonic() + DRAIN_LIMIT_S
    time.sleep(0.2)
    while time.monotonic() < deadline and time.monotonic() - hb.last_rx < DRAIN_QUIET_S:
        time.sleep(0.05)


def log_to_mf4(log_path: Path, mf4_path: Path) -> Path:
    """Write the frames of a candump log to an ASAM MDF 4 bus log with python-can's MF4Writer
    (the DBC attached, so asammdf can decode it by itself); returns ``mf4_path``."""
    from hil.can.pycan import mf4_support
    from hil.paths import DBC_FILE

    mf4_support()
    writer = can.io.MF4Writer(str(mf4_path), database=str(DBC_FILE))
    try:
        for msg in can.LogReader(str(log_path)):
            writer.on_message_received(msg)
    finally:
        writer.stop()
    return mf4_path


def _write_record(run_dir: Path, record: dict) -> None:
    (run_dir / "run.json").write_text(json.dumps(record, indent=2, default=str) + "\n")


def _frame_logger(path: Path, plan) -> TimestampOrderedWriter:
    """python-can's writer for ``path`` (by its suffix), fed in receive-timestamp order
    (:mod:`hil.run.framelog`). A candump ``.log`` names the channel of the run's bus
    (python-can's writer would write ``vcan0`` for a bus without channel names)."""
    if path.suffix == ".log":
        label = str(plan.channel) if plan.interface == "socketcan" else \
            f"{plan.interface}:{plan.channel}".replace(" ", "_")
        return TimestampOrderedWriter(can.Logger(str(path), channel=label))
    return TimestampOrderedWriter(can.Logger(str(path)))


def _announce(plan, echo) -> None:
    """Say which bus the run uses, and loudly when both nodes must share this process."""
    echo(plan.message)
    if plan.single_process:
        echo("WARNING: the virtual bus connects buses of one process only: the bench and the "
             "controller run as two threads of this process (sharing one interpreter lock), not "
             "as two processes. Timing measured this way is pessimistic.")


def _copy_configs(run_dir: Path, bench_config, controller_config, run_config, scenarios) -> None:
    """Create the run folder and copy into it the configs and scenario files the run uses."""
    from bench_sim.faults import find_scenario

    run_dir.mkdir(parents=True, exist_ok=True)
    from bench_sim.params import bench_path

    for src, name in ((bench_path(bench_config), "bench.toml"),
                      (controller_config or CONFIGS / "controller.toml", "controller.toml"),
                      (run_config or DEFAULT_RUN_CONFIG, "run.toml")):
        shutil.copyfile(src, run_dir / name)
    for s in scenarios:
        shutil.copyfile(find_scenario(s), run_dir / f"scenario-{Path(s).stem}.toml")


# ---------------------------------------------------------------------------------------------
# The two nodes: processes or threads
# ---------------------------------------------------------------------------------------------


def _node_args(plan, clock, run_dir: Path, *, test, diff, duration, scenarios, faults, rt,
               recovery, firmware, run_config, controller_config, bench_config,
               bus_kwargs, seed=None, model_pairs=(), model_bench=None) -> tuple[dict, dict]:
    """The flags of ``hil bench`` and ``hil control`` for the two node processes of a run."""
    from hil.can.buses import bus_kwargs_texts

    two_cpus = rt and (os.cpu_count() or 1) >= 2
    user = dict(bus_kwargs or {})  # the user's --bitrate/--bus-kwargs, passed on as given
    common = {"interface": plan.interface, "channel": plan.channel, "clock": clock,
              "bitrate": user.pop("bitrate", None), "bus_kwargs": bus_kwargs_texts(user) or None}
    bench_args = dict(common, record=run_dir / "bench.npy", summary=run_dir / "bench.json",
                      scenario=list(scenarios), fault=list(faults), bench_config=bench_config,
                      run_config=run_config, rt=rt, seed=seed,
                      record_seconds=duration + BENCH_RECORD_MARGIN_S, run_duration=duration,
                      cpu=0 if two_cpus else None)
    control_args = dict(common, test=test, diff=diff, duration=duration,
                        jitter=run_dir / "jitter.npy", signals=run_dir / "control.npy",
                        summary=run_dir / "control.json", controller_config=controller_config,
                        model=list(model_pairs), model_bench=model_bench,
                        bench_config=bench_config, run_config=run_config, recovery=recovery,
                        rt=rt, cpu=1 if two_cpus else None, firmware=firmware,
                        # The run judges; the node's exit code says only whether it failed.
                        report_only=True)
    return bench_args, control_args


def _node_argv(kind: str, args: dict) -> list[str]:
    """``python -m hil <kind>`` with ``args`` as flags (None/False left out, lists repeated)."""
    argv = [sys.executable, "-m", "hil", kind]
    for key, value in args.items():
        if value is None or value is False:
            continue
        flag = "--" + key.replace("_", "-")
        if value is True:
            argv.append(flag)
        elif isinstance(value, (list, tuple)):
            for v in value:
                argv += [flag, str(v)]
        else:
            argv += [flag, str(value)]
    return argv


class Nodes:
    """The bench and the controller of a run: two processes, or two threads of this process."""

    def __init__(self):
        self.procs: list[subprocess.Popen] = []  # bench, control
        self.threads: list[threading.Thread] = []  # bench, controller
        self._nodes: list = []
        self._buses: tuple = ()
        self._ready: list[int] = []  # read ends of the nodes' "imported" pipes
        self.imported: list[bool] = []

    def start_processes(self, run_dir: Path, bench_args: dict, control_args: dict,
                        control_argv: list[str] | None = None) -> None:
        """``python -m hil bench`` and ``python -m hil control`` (or ``control_argv``, a
        program that imports nothing: counted as imported at once); output in ``<kind>.out``.

        Each Python node gets the write end of a pipe (:data:`hil.procs.READY_FD_ENV`) on which
        it says that it finished importing (:func:`hil.procs.signal_imported`).
        """
        from hil.procs import READY_FD_ENV

        cwd, env = child_process()
        for kind, args in (("bench", bench_args), ("control", control_args)):
            if kind == "control" and control_argv:
                with open(run_dir / f"{kind}.out", "w") as out:
                    self.procs.append(subprocess.Popen(control_argv, cwd=cwd, env=env,
                                                       stdout=out, stderr=subprocess.STDOUT))
                self._ready.append(-1)
                self.imported.append(True)
                continue
            r, w = os.pipe()
            os.set_blocking(r, False)
            try:
                with open(run_dir / f"{kind}.out", "w") as out:  # the node's own messages
                    self.procs.append(subprocess.Popen(
                        _node_argv(kind, args), cwd=cwd, env=dict(env, **{READY_FD_ENV: str(w)}),
                        stdout=out, stderr=subprocess.STDOUT, pass_fds=(w,)))
            except BaseException:
                os.close(r)
                raise
            finally:
                os.close(w)
            self._ready.append(r)
            self.imported.append(False)

    def all_imported(self) -> bool:
        """Whether every node process said it finished importing (threads: at once)."""
        for i, r in enumerate(self._ready):
            if self.imported[i] or r < 0:
                continue
            try:
                data = os.read(r, 16)
            except BlockingIOError:
                continue
            # One byte: imported. End of file without it: the node ended (seen elsewhere).
            self.imported[i] = bool(data)
            os.close(r)
            self._ready[i] = -1
        return all(self.imported)

    def _close_pipes(self) -> None:
        for i, r in enumerate(self._ready):
            if r >= 0:
                os.close(r)
                self._ready[i] = -1

    def start_threads(self, bench_node, control_node, node_buses) -> None:
        """Both nodes as threads of this process (their buses are shut down by :meth:`stop`)."""
        self._nodes = [bench_node, control_node]
        self._buses = node_buses
        self.threads = [threading.Thread(target=bench_node.run, name="bench", daemon=True),
                        threading.Thread(target=control_node.run, name="controller",
                                         daemon=True)]
        for th in self.threads:
            th.start()

    def alive(self, kind: str) -> bool:
        """Whether the ``"bench"`` or the ``"controller"`` is still running."""
        i = 0 if kind == "bench" else 1
        if self.procs:
            return self.procs[i].poll() is None
        return self.threads[i].is_alive()

    def exit_codes(self) -> list:
        """Exit codes of the node processes that ended."""
        return [p.returncode for p in self.procs if p.poll() is not None]

    def stop(self) -> None:
        """Stop the controller first (its last command is 0 V), then the bench."""
        self._close_pipes()
        if self.threads:
            for node, th in reversed(list(zip(self._nodes, self.threads))):
                node.stop_event.set()
                th.join(timeout=10)
            for b in self._buses:
                b.shutdown()
            return
        for p in reversed(self.procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


# ---------------------------------------------------------------------------------------------
# Waiting: heartbeats, then the controller's run
# ---------------------------------------------------------------------------------------------


class HeartbeatListener(can.Listener):
    """Notes the nodes' heartbeats seen on the launcher's own bus.

    Attributes:
        seen: heartbeats counted per node (``"bench"``, ``"controller"``).
        frames: every frame the logger's bus delivered (to know when its backlog is drained).
        event: set once both nodes sent one.
        last_rx: when the last frame of any ID came (``time.monotonic``, s).
    """

    def __init__(self, codecs, profile: str = "native", network: Path | None = None):
        if profile == "canopen":   # one-byte CANopen heartbeats: the devices and the manager
            from hil.canopen.nodes import heartbeat_ids

            self.ids = heartbeat_ids(network)
            self.length = 1
        else:
            self.ids = {codecs.bench_heartbeat.frame_id: "bench",
                        codecs.controller_heartbeat.frame_id: "controller"}
            self.length = 8
        self.seen = {"bench": 0, "controller": 0}
        self.frames = 0
        self.event = threading.Event()
        self.last_rx = time.monotonic()  # when the last frame of any ID came (monotonic s)

    def on_message_received(self, msg) -> None:
        self.frames += 1
        self.last_rx = time.monotonic()
        who = self.ids.get(msg.arbitration_id)
        if who is not None and len(msg.data) == self.length:
            self.seen[who] += 1
            if all(self.seen.values()):
                self.event.set()


def _node_errors(run_dir: Path) -> str:
    """The ``Error: ...`` lines a node that ended printed (its .out file), for a RunError."""
    found = []
    for name in ("control", "bench"):
        try:
            lines = (Path(run_dir) / f"{name}.out").read_text(errors="replace").splitlines()
        except OSError:
            continue
        errors = [line for line in lines if line.startswith("Error:")]
        if errors:
            found.append(f"{name}: {errors[-1][len('Error:'):].strip()}")
    return ("; " + "; ".join(found)) if found else ""


def _wait_heartbeats(hb: HeartbeatListener, nodes: Nodes, stop_requested: threading.Event,
                     run_dir: Path, wait_s: float) -> None:
    """Wait until both nodes sent a heartbeat: ``wait_s`` (run.toml ``[run]
    heartbeat_wait_s``) counted from the moment both node processes finished importing; while
    one is still importing (a slow machine), the wait goes on, up to :data:`IMPORT_WAIT_LIMIT_S`.

    Raises:
        RunInterrupted: a stop request.
        RunError: a node process that ended, or no heartbeats in time.
    """
    started = time.monotonic()
    deadline = None
    while not hb.event.wait(0.1):
        dead = nodes.exit_codes()
        if stop_requested.is_set():
            raise RunInterrupted("stopped (SIGINT/SIGTERM) before both nodes were up; the run "
                                 f"folder {run_dir} holds what was logged")
        now = time.monotonic()
        if deadline is None and (not nodes.procs or nodes.all_imported()):
            deadline = now + wait_s
        if deadline is None and now - started > IMPORT_WAIT_LIMIT_S:
            raise RunError(f"the nodes did not finish importing within "
                           f"{IMPORT_WAIT_LIMIT_S:g} s (imported: bench "
                           f"{nodes.imported[0]}, control {nodes.imported[1]}); their output "
                           f"is in {run_dir}/bench.out, control.out")
        if dead or (deadline is not None and now > deadline):
            why = (f"within {wait_s:g} s of importing (run.toml [run] heartbeat_wait_s)"
                   if deadline is not None else "before they finished importing")
            if dead:
                why = "before a node process ended"
            raise RunError(f"the nodes did not both send a heartbeat {why} (seen: "
                           f"{hb.seen}; exit codes of ended nodes: {dead}; their "
                           f"output is in {run_dir}/bench.out, control.out)"
                           + _node_errors(run_dir))


def _wait_controller(nodes: Nodes, limit: float, run_dir: Path, criteria_start: float, echo,
                     stop_requested: threading.Event, live=None, status=None,
                     lockstep: bool = False) -> str | None:
    """Wait for the controller to finish its run (it stops itself), with a status line (state,
    time, tracking error, late cycles, faults) read from its mapped records, which also feed
    the ``--live`` stream.

    Args:
        limit: give up after this long (s, wall time).
        criteria_start: the scenario's (s): the status line's max error is taken from there.
        live: a :class:`hil.run.live.LiveStream`, or None.
        status: a :class:`hil.run.live.StatusLine`, or None for one on stderr.
        lockstep: the nodes run in lockstep (without ``live``, the records are read less often).

    Returns:
        None, or why the wait ended early: a node that died, or the time limit.
    """
    from hil.run.live import RunMonitor, StatusLine

    deadline = time.monotonic() + limit
    problem = None
    monitor = RunMonitor(run_dir, criteria_start)
    status = status or StatusLine()
    next_show = 0.0
    # Lockstep without --live: a look every 0.25 s, as often as the line changes (each look
    # preempts a node that keeps its core busy); otherwise every 50 ms for the live stream.
    nap = 0.25 if live is None and lockstep else 0.05
    try:
        while nodes.alive("controller") and not stop_requested.is_set():
            if not nodes.alive("bench"):
                problem = "the bench node ended before the controller"
                break
            if time.monotonic() > deadline:
                problem = "the controller did not stop in time"
                break
            time.sleep(nap)
            new = monitor.poll()
            if live is not None:
                live.send(new)
            if time.monotonic() >= next_show:
                status.show(monitor.line())
                next_show = time.monotonic() + 0.25
        new = monitor.poll()
        if live is not None:
            live.send(new)
        status.show(monitor.line(), force=True)
        status.end()
    finally:
        monitor.close()
    if problem:
        echo(problem + ": stopping the run")
    return problem
