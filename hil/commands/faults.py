"""`hil faults`: run the fault and abuse matrix and print what happened, case by case."""
from __future__ import annotations

import datetime as _dt
import json
import sys
from pathlib import Path

import click

from hil.commands.options import bus_options


@click.command("faults")
@click.option("--only", "only", multiple=True, metavar="CASE",
              help="Run only this case (repeatable); see --list.")
@click.option("--list", "list_cases", is_flag=True, help="List the cases and exit.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Folder for the runs and faults.json (default runs/faults-<timestamp>/).")
@bus_options(interface_help="python-can interface for every run (default: what `hil run` "
             "chooses).", channel_help="python-can channel.")
@click.option("--markdown", is_flag=True, help="Print the table as Markdown (for docs/faults.md).")
@click.option("--write-doc", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Replace the table between the faults-table markers of this Markdown file "
                   "(docs/faults.md) with the table of this run.")
@click.option("--json", "as_json", is_flag=True, help="Print the rows as JSON.")
@click.option("--scheduler", default=None, metavar="tcp://HOST:8786",
              help="Run the cases on an existing Dask cluster (`dask scheduler`, `dask worker "
                   "tcp://HOST:8786`; each worker runs its cases on the bus `hil run` chooses "
                   "there) [default: no Dask, the cases one after another in this process].")
@click.option("--workers", type=click.IntRange(1, 64), default=None,
              help="Run the cases on a Dask LocalCluster of this many worker processes: lockstep "
                   "cases run up to this many at a time (each in a network namespace of its own "
                   "on udp_multicast; on vcan0 only 1); realtime cases always run alone.")
@click.option("--serial", is_flag=True, help="No Dask: run the cases one after another in this "
              "process (the default without --workers or --scheduler).")
@click.option("--part", is_flag=True, hidden=True,
              help="Internal: one task of a Dask-run matrix (implies --serial --json; writes no "
                   "faults.json; exit 0 once every case has a row).")
def command(only, list_cases, out, bus, markdown, write_doc, as_json, scheduler, workers, serial,
            part):
    """Inject every fault of the matrix into a real `hil run` and measure the reaction.

    Each case is one run of the bench and the controller as two processes on the CAN bus `hil
    run` would use (vcan0 where the kernel has SocketCAN, else udp_multicast in a private network
    namespace): frames stopped, frozen, late, duplicated, replayed, corrupted (CRC, length), valve
    commands lost or corrupted, a rogue node flooding the bus or forging valve commands, either
    process killed with SIGKILL. For each it prints the injected fault, the expected reaction,
    the measured reaction time, the commands out of range (must be 0) and the frames lost from
    the logs (must be 0). Ends with a PASS line, or FAIL naming each case that failed and why;
    exit 0 pass, 1 a case failed, 2 bad input, 130 interrupted.

    By default the cases run one after another in this process. With --workers N (a
    LocalCluster of N processes on this machine) or --scheduler (an existing cluster) they run
    as tasks on Dask, the engine of `hil sweep`: each task a `hil faults --serial` of its own on
    the worker (in its own network namespace on udp_multicast); realtime cases (rogue-forge,
    rogue-flood, the kills) run after the lockstep ones, one at a time with nothing else
    running, so no two realtime cases share the cores.
    """
    from hil.can import buses
    from hil.fault_matrix import CASES, run_matrix

    if list_cases:
        for case in CASES:
            click.echo(f"{case.name:22} {case.injected} -> {case.expected}")
        return
    from hil.errors import UserInputError
    from hil.fault_matrix import DOC_START, case_names

    unknown = [n for n in only if n not in case_names()]
    if unknown:  # before anything starts (and before re-executing in a namespace)
        raise UserInputError(f"--only: unknown case(s) {', '.join(unknown)}; cases: "
                             + ", ".join(case_names()))
    if write_doc is not None and DOC_START not in Path(write_doc).read_text(errors="replace"):
        raise UserInputError(f"{write_doc}: no '{DOC_START}' marker to put the table after")
    if bus.can_kwargs():
        # The matrix starts its runs with --interface/--channel only (run_matrix takes no more).
        raise click.UsageError("--bitrate/--bus-kwargs: the fault matrix does not pass them on "
                               "to its runs; it runs on vcan0 or udp_multicast, which need none")
    import re

    if serial and scheduler:
        raise click.UsageError("--serial and --scheduler exclude each other")
    if scheduler is not None and not re.match(r"^(tcp|tls|inproc|ucx|ws|wss)://\S+$", scheduler):
        raise UserInputError(f"--scheduler {scheduler!r}: expected an address such as "
                             "tcp://HOST:8786")
    plan = bus.select()
    if part:
        serial = as_json = True
    if scheduler is None and workers is None:
        serial = True
    if not serial:
        workers = workers or 1
        _check_local_bus(plan, scheduler, workers)
        return _dask_matrix(only, out, bus, plan, markdown, write_doc, as_json,
                            scheduler or "local", workers)
    if plan.needs_netns:
        # Rogue nodes run in this process: it must share the namespace with the runs.
        click.echo(plan.message, err=True)
        buses.move_into_private_netns()
        plan = bus.select()   # inside it now
    if plan.single_process:
        raise click.UsageError(f"{plan.describe()}: the matrix needs a bus shared between "
                               "processes (vcan0, or udp_multicast in a network namespace)")
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    from hil.paths import runs_dir
    out = out or runs_dir() / f"faults-{stamp}"
    if part:  # one task of a Dask-run matrix: rows on stdout, the client judges and writes
        rows = run_matrix(out, only or None, interface=bus.interface, channel=bus.channel,
                          write_json=False)
        click.echo(json.dumps({"bus": plan.as_dict(), "out": str(out), "rows": rows},
                              indent=2, default=str))
        return
    selected = [c for c in CASES if not only or c.name in only]
    bar = click.progressbar(length=len(selected), label="fault matrix", file=sys.stderr,
                            item_show_func=lambda c: c.name if c else "")
    with bar:
        def progress(case):
            bar.update(1, case)
        rows = run_matrix(out, only or None, interface=bus.interface, channel=bus.channel,
                          progress=progress)
    _report(rows, out, plan.describe(), plan.as_dict(), "serial", markdown, write_doc, as_json)


def _check_local_bus(plan, scheduler, workers) -> None:
    """What the LocalCluster's tasks need of this machine's bus (a scheduler's workers choose
    their own)."""
    from hil.can import buses

    if scheduler is not None:
        return
    if plan.single_process:
        raise click.UsageError(f"{plan.describe()}: the matrix needs a bus shared between "
                               "processes (vcan0, or udp_multicast in a network namespace)")
    if plan.needs_netns:
        ok, reason = buses.netns_available()
        if not ok:
            raise click.UsageError(f"{plan.describe()}: each task runs its cases in a private "
                                   f"network namespace, and none can be made here: {reason}")
    elif workers > 1:
        raise click.UsageError(f"--workers {workers}: {plan.describe()} is one bus for every "
                               "task on this machine, so two cases at a time would see each "
                               "other's frames; use --workers 1")


def _dask_matrix(only, out, bus, plan, markdown, write_doc, as_json, executor, workers):
    from hil.fault_matrix import CASES
    from hil.fault_matrix.runner import run_matrix_dask
    from hil.paths import runs_dir

    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    out = out or runs_dir() / f"faults-{stamp}"
    selected = [c for c in CASES if not only or c.name in only]
    bar = click.progressbar(length=len(selected), label="fault matrix", file=sys.stderr,
                            item_show_func=lambda name: name or "")
    with bar:
        def progress(rows):
            for row in rows:
                bar.update(1, row["case"])
        rows, used = run_matrix_dask(out, only or None, executor=executor, workers=workers,
                                     interface=bus.interface, channel=bus.channel,
                                     progress=progress)
    where = plan.describe() if executor == "local" else \
        f"what `hil run` chooses on the workers of {executor}"
    _report(rows, out, where, plan.as_dict() if executor == "local" else {"workers": where},
            used, markdown, write_doc, as_json)


def _report(rows, out, bus_text, bus_json, executor, markdown, write_doc, as_json):
    """The table, the JSON or the Markdown of the rows, the verdict line, the exit code."""
    from hil.fault_matrix import table_markdown

    if write_doc is not None:
        from hil.fault_matrix import write_doc_table
        write_doc_table(write_doc, rows, bus_text, " ".join(["hil faults", *sys.argv[2:]]))
    from hil.criteria import faults_verdict

    verdict = faults_verdict(rows)
    if as_json:
        click.echo(json.dumps({"bus": bus_json, "out": str(out), "executor": executor,
                               "rows": rows, "verdict": verdict.to_json()}, indent=2,
                              default=str))
    elif markdown:
        click.echo(table_markdown(rows))
    else:
        for r in rows:
            flag = "ok  " if r["ok"] else "FAIL"
            react = "-" if r["reaction_s"] is None else f"{r['reaction_s'] * 1e3:.1f} ms"
            bound = "" if r["bound_s"] is None else f" (bound {r['bound_s'] * 1e3:.1f} ms)"
            click.echo(f"{flag} {r['case']:22} reaction {react}{bound}; commands out of range "
                       f"{r['commands_out_of_range']}; frames lost {r['frames_lost']}")
            click.echo(f"     {r['measured']}")
            for p in r["problems"]:
                click.echo(f"     problem: {p}")
        click.echo(f"bus: {bus_text}; cases on {executor}; runs and faults.json in {out}")
    click.echo(verdict.line() if not verdict.passed else
               f"PASS: all {len(rows)} cases met their expectation", err=as_json or markdown)
    sys.exit(verdict.exit_code)
