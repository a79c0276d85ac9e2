"""``hil firmware``: build the C reference firmware and write the settings of its Linux program."""
from __future__ import annotations

import json
import sys

import click

from hil.commands.options import config_options, model_options

@click.group("firmware")
def command() -> None:
    """The C reference firmware (firmware_ref/): build it, write hilfw-controller's settings.

    The same controller as `hil control`, in C99: run it in the loop from Python with
    `hil control --firmware`, or on SocketCAN with firmware_ref/build/hilfw-controller
    (see docs/firmware.md).
    """


@command.command("build")
@click.option("--json", "as_json", is_flag=True, help="Print the built paths as JSON.")
def build_cmd(as_json: bool) -> None:
    """Build libhilfw.so, libhilfw_f32.so and hilfw-controller (make -C firmware_ref)."""
    from hil.firmware import build
    from hil.firmware.library import build_program

    paths = {p: str(build(p, force=False)) for p in ("double", "single")}
    paths["linux"] = str(build_program())
    if as_json:
        click.echo(json.dumps(paths, indent=2))
    else:
        for name, path in paths.items():
            click.echo(f"{name:7s} {path}")


@command.command("params")
@click.option("--out", "out", type=click.Path(dir_okay=False, writable=True), default="-",
              show_default=True, help="Settings file to write ('-': standard output).")
@click.option("--test", default=None, help="Scenario: 1, 2 or a [scenarios.*] name of "
              "controller.toml (default: its choice).")
@click.option("--diff", default=None, help="Differentiator: n2od (default), 2od or levant.")
@config_options("controller", "bench", "run", exists=True)
@model_options
@click.option("--recovery", type=click.Choice(["latched", "auto"]), default=None,
              help="How FAULT is left (default from the run config).")
def params_cmd(out, test, diff, controller_config, bench_config, run_config, model_pairs,
               model_bench, recovery) -> None:
    """Write the settings file of hilfw-controller from the Python configs.

    Example: hil firmware params --test 2 --out params.txt, then
    firmware_ref/build/hilfw-controller --params params.txt -i can0 --arm

    The law's constants come from the nominal model: the bench file's nominal values (--bench or
    --model-bench), changed by controller.toml's [model] and --model; a comment line of the file
    says which.
    """
    from bench_sim.params import bench_path
    from bench_sim.uncertainty import load_bench_spec
    from hil.control.model import describe_model
    from hil.firmware import params_text
    from hil.run.nodes import build_controller, control_options
    from hil.run.settings import RunSettings

    base = load_bench_spec(bench_path(model_bench or bench_config)).nominal
    settings = RunSettings.load(run_config)
    controller, _scenario, _ = build_controller(
        test, diff, controller_config, base, model_pairs=model_pairs,
        actuation_delay=settings.bench.actuation_delay_s)
    text = params_text(controller, settings.watchdog_with(recovery), control_options(settings))
    head, _, rest = text.partition("\n")
    text = f"{head}\n# {describe_model(controller.model, base)}\n{rest}"
    if out == "-":
        sys.stdout.write(text)
    else:
        with open(out, "w", encoding="ascii") as fh:
            fh.write(text)
        click.echo(f"wrote {out}", err=True)
