"""`hil sweep SPEC.toml`: parameter sweeps and Monte Carlo over the batched MIL, on Dask."""
from __future__ import annotations

import json
import re

import click

from hil.commands import output_folder
from hil.errors import UserInputError

_ADDRESS = re.compile(r"^(tcp|tls|inproc|ucx|ws|wss)://[^\s]+$")


@click.command("sweep")
@click.argument("spec_path", metavar="SPEC.toml", type=click.Path(dir_okay=False))
@click.option("--out", default=None, help="results folder [default: out/sweep/<spec name>]; a "
              "re-run into the same folder skips the points already there")
@click.option("--scheduler", default=None, metavar="tcp://HOST:8786",
              help="run on an existing Dask cluster [default: a LocalCluster on this machine]")
@click.option("--workers", type=click.IntRange(1, 256), default=2, show_default=True,
              help="LocalCluster worker processes")
@click.option("--serial", is_flag=True, help="no Dask: run the tasks one after another here")
@click.option("--batch-size", type=click.IntRange(1, 100000), default=None,
              help="points per task [default: the spec's, else a quarter of each group, at "
                   "most 500]")
@click.option("--mode", type=click.Choice(["mil", "hil"]), default=None,
              help="mil: batched model in the loop; hil: each point a lockstep `hil run` through "
                   "the real CAN path [default: the spec's [sweep] mode, else mil]")
@click.option("--firmware-node", is_flag=True, help="--mode hil: each run's controller node is "
              "the C firmware's program (`hil run --firmware-node`: the same numbers in "
              "lockstep, about 1.5x faster; differentiators n2od, 2od, levant)")
@click.option("--no-plot", is_flag=True, help="skip the PNGs")
@click.option("--no-progress", is_flag=True, help="no progress bar")
@click.option("--max-failed", type=click.IntRange(min=0), default=None, metavar="N",
              help="make the sweep a pass/fail gate: FAIL (exit 1) when more than N points break "
                   "the spec's [verdict] bounds [default: no gate, a sweep maps where they hold]")
@click.option("--json", "as_json", is_flag=True, help="print the summary (with the verdict) as "
              "JSON")
def command(spec_path, out, scheduler, workers, serial, batch_size, mode, firmware_node, no_plot,
            no_progress, max_failed, as_json):
    """Run a sweep: the Cartesian product of the spec's axes, each point a closed-loop MIL run.

    The spec (TOML, docs/sweep.md) names the base configs, the axes (lists, grids, random or
    Latin-hypercube draws over any bench or controller parameter, the differentiator, the test,
    the transport delay `mil.delay_periods`) and the verdict bounds. Every point is checked
    before any work starts (a bad spec exits with code 2 naming file, line and key). Points of
    one structure are simulated together by the batched simulator (hil/mil/batch.py), each equal
    to `hil simulate` with its settings; tasks of many points run on Dask: a LocalCluster of
    --workers processes by default, or --scheduler for a cluster started elsewhere (`dask
    scheduler`, `dask worker tcp://HOST:8786`). Writes results.csv/.json (one row per point:
    inputs, criteria, verdict, wall time), summary.json, and plots (a heatmap for two numeric
    axes, histogram + empirical CDF for Monte Carlo). Resumable: points whose settings-hash
    result exists in --out are skipped.

    --mode hil: each point is a lockstep `hil run` (bench and controller as two processes on
    the bus `hil run` chooses: vcan0, else udp_multicast in a private network namespace per
    run), one point per task, its run folder under --out/hil/<hash>/; the row has the MIL's
    columns, computed from the run's records. mil.delay_periods must be 0 (the bus has the real
    delay). On vcan0 a LocalCluster runs one point at a time (one bus for every run).

    Verdict: with --max-failed N, PASS or FAIL (more than N points broke the bounds); exit 0
    pass, 1 fail, 2 bad spec, 130 interrupted. Without it the sweep is no gate (exit 0).
    """
    from hil.criteria import sweep_verdict
    from hil.sweep.engine import run_sweep
    from hil.sweep.results import write_outputs
    from hil.sweep.spec import load_spec

    if serial and scheduler:
        raise UserInputError("--serial and --scheduler exclude each other")
    if scheduler is not None and not _ADDRESS.match(scheduler):
        raise UserInputError(f"--scheduler {scheduler!r}: expected an address such as "
                             "tcp://HOST:8786")
    spec = load_spec(spec_path, mode)
    if firmware_node:
        if spec.mode != "hil":
            raise UserInputError("--firmware-node is for --mode hil (a MIL point runs no "
                                 "controller node)")
        from hil.sweep.hilpoint import check_firmware_node

        check_firmware_node(spec.points, spec_path)
        from hil.firmware.library import build_program

        build_program()  # once here, not in every point's run
    if spec.mode == "hil" and not serial and scheduler is None and workers > 1:
        from hil.can import buses

        plan = buses.select_bus()
        if plan.single_process:
            raise UserInputError(f"--mode hil: {plan.describe()}: a lockstep hil run needs a bus "
                                 "shared between processes")
        if not plan.needs_netns:  # one kernel bus (vcan0): runs at once would hear each other
            click.echo(f"--mode hil on {plan.describe()}: one point at a time (--workers 1)",
                       err=True)
            workers = 1
    folder = output_folder(out, f"sweep/{spec.name}")
    (folder / "spec.toml").write_text(open(spec_path, encoding="utf-8").read())
    executor = "serial" if serial else (scheduler or "local")
    run = run_sweep(spec, folder, executor, workers, batch_size, progress=not no_progress,
                    firmware_node=firmware_node)
    summary = write_outputs(spec, run, folder, plots=not no_plot)
    verdict = sweep_verdict(summary, max_failed)
    summary["sweep_verdict"] = verdict.to_json()  # "verdict" holds the spec's bounds
    line = verdict.line() if verdict.criteria else (
        f"{summary['failed']} of {summary['points']} points broke the bounds (no gate: "
        "--max-failed N makes one)")
    if as_json:  # the verdict is in the JSON only
        click.echo(json.dumps(summary, indent=2, default=float))
        raise SystemExit(verdict.exit_code)
    crit = summary["criterion"]
    scale, unit = (1e3, "mm") if crit.endswith("position_error") else (1.0, "")
    click.echo(f"{spec.name}: {summary['points']} points ({run.done_before} from earlier runs, "
               f"{run.ran} run now in {run.tasks} tasks on {run.executor}, {run.wall_s:.1f} s); "
               f"{summary['passed']} pass, {summary['failed']} fail "
               f"({', '.join(f'{k} <= {v:g}' for k, v in spec.verdict.items())})")
    if summary.get("model"):
        click.echo(f"law: {summary['model']}")
    click.echo(f"worst by {crit}:")
    for w in summary["worst"][:5]:
        value = w[crit]
        shown = f"{value * scale:.4g} {unit}" if isinstance(value, float) else str(value)
        inputs = ", ".join(f"{k} = {v:.6g}" if isinstance(v, float) else f"{k} = {v}"
                           for k, v in w["inputs"].items())
        click.echo(f"  #{w['index']:<5d} {shown:>12s}  {w['verdict']}  {inputs}")
    for kind, path in summary["files"].items():
        click.echo(f"  wrote {path}")
    click.echo(line)
    raise SystemExit(verdict.exit_code)
