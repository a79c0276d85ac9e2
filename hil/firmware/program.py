"""The C firmware's Linux program as the controller node of ``hil run`` (``--firmware-node``).

``hilfw-controller`` is the whole controller node out of Python: the same node decisions,
supervisor, control law and frames as ``hil control`` (bit-identical commands in lockstep,
tests/test_firmware_udp.py), its loop in C. The run starts it where it would start
``python -m hil control``, with the run's settings written as its parameter file
(:func:`hil.firmware.params_text`), and the program writes the controller's files of the run
folder itself: ``control.npy`` and ``jitter.npy`` (the same layouts, memory-mapped as the
cycles go, so the status line and the live view read them during the run) and ``control.json``.
:func:`complete_summary` adds to ``control.json`` what Python computes from the records (the
timing statistics of ``jitter.npy``), so the run's analysis, report and verdict read it as a
``hil control`` summary.

What the program has not (said in the summary's ``program_notes``): no ``--cpu`` pinning, no
per-event reason text beyond the fault's name, no re-arm from the launcher, the native profile
only.
"""
from __future__ import annotations

import json
from pathlib import Path

from hil.errors import UserInputError

__all__ = ["PROGRAM_INTERFACES", "program_interface", "program_argv", "complete_summary"]

#: python-can interfaces the program speaks.
PROGRAM_INTERFACES = ("udp_multicast", "socketcan")

#: python-can's UdpMulticastBus default port (the program's too).
UDP_DEFAULT_PORT = 43113

#: What the program does not do that ``hil control`` does (in the summary).
PROGRAM_NOTES = ("event reasons are the fault's name", "no CPU pinning (--cpu)",
                 "no re-arm request from the launcher")


def program_interface(plan) -> str:
    """The program's ``-i`` for a bus plan: ``udp_multicast:GROUP:PORT`` or the SocketCAN
    interface name.

    Raises:
        UserInputError: an interface the program does not speak (python-can's ``virtual``
            connects only buses of one Python process; pcan, kvaser, ...: use ``hil control``).
    """
    if plan.interface == "udp_multicast":
        port = int(plan.kwargs.get("port", UDP_DEFAULT_PORT))
        return f"udp_multicast:{plan.channel}:{port}"
    if plan.interface == "socketcan":
        return str(plan.channel)
    raise UserInputError(
        f"--firmware-node: hilfw-controller speaks {' and '.join(PROGRAM_INTERFACES)}, not "
        f"{plan.interface!r} (python-can's virtual bus connects only the buses of one Python "
        "process; as root `hil run` falls back to udp_multicast in a private namespace)")


def program_argv(binary: Path, params: Path, plan, clock: str, duration: float, run_dir: Path,
                 options, rt: bool = False) -> list[str]:
    """The program's command line for one run.

    Args:
        binary: ``hilfw-controller``; params: its settings file.
        plan: the run's :class:`hil.can.buses.BusPlan`; clock: ``"lockstep"``/``"realtime"``.
        duration: seconds of RUN (s); run_dir: where control.npy, jitter.npy, control.json go.
        options: :class:`hil.node.control_node.ControlOptions` (arming timeout, phase lock and
            fresh wait of run.toml's ``[control]``).
        rt: ask for SCHED_FIFO 80 and locked memory (``--rt``; refused without privileges, said).
    """
    argv = [str(binary), "--params", str(params), "-i", program_interface(plan),
            "--duration", repr(float(duration)), "--arm",
            "--arm-timeout", repr(float(options.arm_timeout_s or 10.0)),
            "--signals", str(run_dir / "control.npy"), "--jitter", str(run_dir / "jitter.npy"),
            "--summary", str(run_dir / "control.json")]
    if clock == "lockstep":
        argv.append("--lockstep")
    else:
        argv += ["--phase-us", repr(-1.0 if options.phase_s is None else options.phase_s * 1e6),
                 "--fresh-wait-us", repr((options.fresh_wait_s or 0.0) * 1e6)]
    if rt:
        argv += ["--fifo", "80"]
    return argv


def complete_summary(run_dir: Path, period_s: float) -> dict | None:
    """Add the timing statistics of ``jitter.npy`` to the program's ``control.json`` (rewritten);
    returns the summary, or None when the program wrote none (it did not finish: the run says
    so as for ``hil control``).

    Raises:
        UserInputError: a ``control.json`` that is not the program's JSON (names the file).
    """
    from hil.rt import jitter

    path = Path(run_dir) / "control.json"
    if not path.exists():
        return None
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise UserInputError(f"{path}: not the controller program's summary ({exc})") from None
    log = Path(run_dir) / "jitter.npy"
    summary["timing"] = (jitter.summarize(jitter.load(log), period_s,
                                          summary.get("clock") == "lockstep")
                         if log.exists() else None)
    summary["program_notes"] = list(PROGRAM_NOTES)
    path.write_text(json.dumps(summary, indent=2) + "\n")
    return summary
