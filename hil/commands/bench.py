"""`hil bench`: the bench simulator as its own process on a CAN bus."""
from __future__ import annotations

import json
from pathlib import Path

import click

from hil.commands.options import bus_options, config_options, profile_options


@click.command("bench")
@bus_options()
@click.option("--clock", type=click.Choice(["realtime", "lockstep"]), default="realtime",
              show_default=True, help="realtime: free-running 1 ms; lockstep: one period per "
              "valve command (see docs/hil.md).")
@click.option("--duration", type=float, default=None, help="Stop after this bench time [s], "
              "finite, at most 3600 (default: until SIGINT/SIGTERM).")
@click.option("--scenario", multiple=True, help="Fault scenario file or name in "
              "configs/scenarios/ (repeatable: they compose).")
@click.option("--fault", multiple=True, help='One fault, e.g. "drop,frame=EncoderPosition,'
              'start_s=1,duration_s=0.02" (repeatable; keys of bench_sim/faults.py).')
@config_options("bench", "run")
@click.option("--seed", type=click.IntRange(min=0), default=None,
              help="Draw the bench from its file's distributions with this seed and seed the "
                   "sensors with it (default: the bench at its values, the file's sensor seed).")
@click.option("--valve-timeout", type=float, default=None,
              help="Valve-command watchdog [s] (default from run.toml: 0.005).")
@click.option("--record", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the true state of every step here (.npy).")
@click.option("--summary", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the bench's summary here (.json) at the end.")
@click.option("--record-seconds", type=click.FloatRange(min=1.0), default=600.0,
              show_default=True, help="Length of the --record ring [s of bench time].")
@click.option("--rt", is_flag=True, help="Ask for SCHED_FIFO, locked memory, frozen GC.")
@click.option("--cpu", type=click.IntRange(min=0), default=None,
              help="With --rt: pin the process to this CPU.")
@profile_options
@click.option("--run-duration", type=float, default=None, hidden=True,
              help="(hil run) the run's length [s] when the launcher stops the bench: a "
                   "lockstep bench of 15 s or more takes the compiled plant where cached.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def command(bus, clock, duration, scenario, fault, bench_config, run_config, seed, valve_timeout,
            record, summary, record_seconds, rt, cpu, profile, network, run_duration, as_json):
    """Run the simulated bench (cylinder, servovalve, sensors) on a CAN bus.

    Every period it sends EncoderPosition and ChamberPressures frames, applies the newest valid
    ValveCommand (zero-order hold) and centres the spool when no valid command came for the
    valve timeout (heartbeat Flags bit 0). Faults (drop, delay, duplicate, corrupt frames;
    frozen encoder; sensor noise; load step) come from --scenario files and --fault flags.
    Stops cleanly on SIGINT/SIGTERM.

    With --profile canopen the bench is three CANopen devices instead (docs/canopen.md): a CiA
    408 servovalve, a CiA 406 encoder and CiA 404 pressure transducers with their EDS files
    (configs/canopen/), NMT, heartbeats, EMCY, SDO over the whole object dictionary and PDOs on
    SYNC; any CANopen master can drive them.
    """
    from bench_sim.params import bench_path
    from bench_sim.uncertainty import load_bench_spec
    from hil.can import buses
    from hil.can.frames import load_codecs
    from hil.commands import run_node
    from hil.procs import install_stop_handlers
    from hil.rt.sched import apply_realtime
    from hil.run.nodes import bench_node_from_settings, compose_scenario
    from hil.run.settings import RunSettings

    from hil.commands.control import NETNS_HINT
    from hil.errors import UserInputError
    from hil.procs import signal_imported
    from hil.run.meaning import check_run_meaning
    from hil.run.orchestrate import check_duration

    if duration is not None:
        check_duration(duration)
    settings = RunSettings.load(run_config)
    params = load_bench_spec(bench_path(bench_config)).plant(seed)
    check_run_meaning(settings, run_config, params.period, params)
    scen = compose_scenario(scenario, fault)
    if profile != "canopen":
        from bench_sim.faults import check_native

        check_native(scen)     # (the CANopen bench checks its own faults)
    codecs = load_codecs()
    plan = bus.select(fallback=False)
    if plan.single_process:
        raise click.UsageError("the virtual bus connects one process only: use `hil run`, "
                               "which runs both nodes in one process on it")
    if plan.needs_netns:
        raise UserInputError(NETNS_HINT.format(node="bench"))
    can_bus = buses.open_bus(plan, receive_buffer_bytes=1 << 20)
    granted = apply_realtime(cpus={cpu} if cpu is not None else None) if rt else None
    if profile == "canopen":
        from hil.canopen.nodes import canopen_bench_node

        node = canopen_bench_node(can_bus, params, clock, scen, duration_s=duration,
                                  record_path=record, summary_path=summary,
                                  capacity=int(record_seconds / params.period) + 16,
                                  network_path=network, run_duration_s=run_duration)
    else:
        node = bench_node_from_settings(can_bus, codecs, params, settings, clock, scen,
                                        record_path=record, summary_path=summary,
                                        record_seconds=record_seconds, duration=duration,
                                        valve_timeout=valve_timeout, run_duration=run_duration)
    node.realtime_granted = granted
    install_stop_handlers(node.stop_event)
    signal_imported()
    result = run_node(node, can_bus, granted)
    if as_json:
        click.echo(json.dumps(result, indent=2, default=str))
    elif profile == "canopen":
        emcy = sum(len(d["emcy"]) for d in result["devices"].values())
        click.echo(f"bench (CANopen): {result['steps']} steps ({result['bench_time_s']:.3f} s), "
                   f"{result['syncs']} SYNCs, valve {result['valve_state_at_end']} at the end, "
                   f"{emcy} EMCY, {result['lockstep_stalls']} lockstep stalls")
    else:
        click.echo(f"bench: {result['steps']} steps ({result['bench_time_s']:.3f} s), "
                   f"commands {result['valve_command_frames']['accepted']} accepted, "
                   f"{sum(v for k, v in result['valve_command_frames'].items() if k not in ('accepted', 'lost', 'skips', 'resyncs'))} rejected, "
                   f"{len(result['watchdog_events'])} watchdog events")
        rec = result.get("record")
        if rec and not rec["mapped"]:
            click.echo(f"bench record: {rec['note']} (a crash loses the unwritten records)")
    if result.get("error"):
        raise click.ClickException(result["error"])
