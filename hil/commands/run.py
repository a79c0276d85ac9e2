"""`hil run`: bench + controller on one CAN bus, a real-time run, and its summary."""
from __future__ import annotations

import json
import math
from pathlib import Path

import click

from hil.commands.options import bus_options, config_options, model_options, profile_options


def loop_delay_line(timing: dict, bench: dict) -> str:
    """One line on the loop delay: sample age in steps, the actuation delay the bench applied
    (and its late commands), the predictor's horizon."""
    ld = (timing or {}).get("loop_delay") or {}
    act = (bench or {}).get("actuation") or {}
    parts = []
    st = ld.get("sample_steps")
    if st and st.get("n"):
        parts.append(f"sample age p50 {st['p50']:g} / max {st['max']:g} steps")
    at = (act.get("timing") or {}).get("act_delay_us")
    if at and at.get("n"):
        parts.append(f"sample-to-actuation p50 {at['p50']:.0f} / p99.9 {at['p99.9']:.0f} / max "
                     f"{at['max']:.0f} us (D = {act['delay_s'] * 1e3:g} ms)")
    if act:
        parts.append(f"late commands {act.get('commands_late', 0)} of "
                     f"{act.get('commands_applied', 0)} applied")
    if (bench or {}).get("syncs_stale"):
        parts.append(f"CANopen bench behind its receive queue: {bench['syncs_stale']} SYNCs "
                     f"handled too late to sample (max {bench['sync_lag_max_s'] * 1e3:.1f} ms "
                     f"after arrival; no TPDOs sent for them)")
    hz = ld.get("predictor_horizon_us")
    if hz and hz.get("n"):
        parts.append(f"predictor horizon p50 {hz['p50']:.0f} us, extra "
                     f"{ld['extra_actuation_periods']['max']:g} periods max")
    else:
        parts.append("predictor off")
    return "loop delay: " + "; ".join(parts)


def _fmt(value, scale=1.0, digits=3):
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    return f"{value * scale:.{digits}f}"


def timing_lines(t: dict | None, bench_interval: dict | None, base: dict | None, clock: str,
                 spin_s: float | None, bench: dict | None = None) -> list[str]:
    """The timing part of the run's text summary, each number saying what it is.

    Args:
        t: the controller's timing summary (``control.json`` ``timing``), or None.
        bench_interval: the bench's send-interval percentiles (us), or None.
        base: the cyclictest baseline (:func:`hil.run.baseline.baseline_result`), or None.
        clock: ``"realtime"`` or ``"lockstep"``.
        spin_s: the controller's busy-wait before each deadline (s; run.toml ``spin_s``).
        bench: the bench's summary (``bench.json``: its ``actuation`` part), or None.
    """
    lines = []
    spin = clock == "realtime" and bool(spin_s)
    if t:
        for key, label in (("wake_latency_us", "wake latency"), ("period_us", "period"),
                           ("compute_us", "compute"), ("sample_age_us", "sample age")):
            p = t[key]
            lines.append(f"{label:>13} [us]: p50 {_fmt(p['p50'], 1, 1)}  p99 "
                         f"{_fmt(p['p99'], 1, 1)}  p99.9 {_fmt(p['p99.9'], 1, 1)}  max "
                         f"{_fmt(p['max'], 1, 1)}")
        if spin:
            lines.append(f"  (wake latency: the loop busy-waits the last {spin_s * 1e6:.0f} us "
                         "before each deadline, so this is the latency after that busy-wait, not "
                         "the scheduler's wake-up; run.toml [control] spin_s = 0 measures that)")
        elif t.get("clock") == "lockstep" or clock == "lockstep":
            lines.append("  (lockstep clock: wake latency and period are of simulated time)")
        if bench_interval:
            lines.append(f"bench send interval [us]: p50 {_fmt(bench_interval['p50'], 1, 1)}  "
                         f"p99 {_fmt(bench_interval['p99'], 1, 1)}  p99.9 "
                         f"{_fmt(bench_interval['p99.9'], 1, 1)}  max "
                         f"{_fmt(bench_interval['max'], 1, 1)}")
        lines.append(f"deadline misses {t['deadline_misses']}, skipped ticks "
                     f"{t['skipped_ticks']} of {t['cycles']} cycles ({t['clock']})")
    if t or bench:
        lines.append(loop_delay_line(t, bench))
    if clock != "realtime":
        lines.append("machine baseline: n/a (lockstep)")
    elif base and "max_us" in base:
        lines.append(f"machine baseline ({base['tool']}, same time) [us]: p50 "
                     f"{_fmt(base['p50_us'], 1, 1)}  p99 {_fmt(base['p99_us'], 1, 1)}  p99.9 "
                     f"{_fmt(base['p99.9_us'], 1, 1)}  max {_fmt(base['max_us'], 1, 1)}")
        if t and spin:
            lines.append("loop wake latency vs cyclictest: not compared (the loop's is the "
                         "busy-wait's, see above; cyclictest's is the scheduler's)")
        elif t:
            ratio = t["wake_latency_us"]["p99"] / max(base["p99_us"], 1.0)
            lines.append(f"loop wake latency p99 / cyclictest p99 = {ratio:.2f} (both the "
                         "scheduler's wake-up)")
    elif base and base.get("error"):
        lines.append(f"machine baseline: cyclictest ran but gave no histogram "
                     f"({base['error'][:120]}); no comparison")
    else:
        lines.append("machine baseline: missing, cyclictest not installed (apt-get install "
                     "rt-tests); no comparison")
    return lines


@click.command("run")
@click.option("--test", type=str, default=None, help="Scenario: 1 (+-30 mm, 0.5 Hz), 2 (+-50 mm, "
              "1 Hz) or a [scenarios.*] name of controller.toml (default: its choice).")
@click.option("--diff", default=None, help="Differentiator: n2od (default), 2od, st, n1od, ...")
@click.option("--duration", type=float, default=None, help="Run time once armed [s], finite, "
              "at most 3600 (default: the scenario's).")
@bus_options(interface_help="python-can interface (default: socketcan vcan0; falls back to "
             "udp_multicast in a private network namespace, then virtual).",
             channel_help="python-can channel.")
@click.option("--clock", type=click.Choice(["realtime", "lockstep"]), default="realtime",
              show_default=True, help="lockstep: simulated time paced by the bus, not by a "
              "clock: the bench advances one period per valve command (one bench -> "
              "controller -> bench round trip per step), deterministic (bit-identical records "
              "run to run), as fast as the two processes go: on 2 idle cores 2-5x real time "
              "for runs of 15 s or more (medians 2.1-5.4x in benchmarks of one day: the "
              "host's speed varies; the bench's compiled plant, 1 s more start-up), 2-2.5x "
              "for shorter ones; beside two CPU-bound processes 1.1-1.8x. With --firmware-node "
              "(the controller's loop in C) 6.5-6.8x quietly, 2.5x beside two CPU-bound processes "
              "(python -m benchmarks lockstep; docs/hil.md). The frame log is written in bulk "
              "during a lockstep run.")
@click.option("--scenario", multiple=True, help="Fault scenario for the bench (repeatable).")
@click.option("--fault", multiple=True, help="One fault for the bench (repeatable), e.g. "
              '"drop,frame=EncoderPosition,start_s=2,duration_s=0.01".')
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Run folder (default runs/<timestamp>/, numbered -2, -3 ... when that "
              "exists). An existing folder that is not empty is refused unless --force.")
@click.option("--force", is_flag=True, help="Write into an existing --out folder (files of the "
              "same name are replaced).")
@click.option("--log-format", "--frames-log-format", "log_format",
              type=click.Choice(["log", "asc", "blf", "mf4"]), default="log",
              show_default=True, help="Frame log format (python-can's writers; log = candump, "
              "mf4 = ASAM MDF 4 through asammdf).")
@click.option("--csv", is_flag=True, help="Also write the jitter log as CSV.")
@click.option("--rt", is_flag=True, help="Ask for SCHED_FIFO, locked memory, frozen GC.")
@config_options("run", "controller", "bench")
@click.option("--seed", type=click.IntRange(min=0), default=None,
              help="Draw the bench from its file's distributions with this seed (the bench node "
                   "draws the same one) and seed its sensors (default: the bench at its values).")
@model_options
@click.option("--firmware", is_flag=True, help="Controller node with the C firmware's control "
              "step (hil.firmware.FirmwareController, built with make -C firmware_ref shared "
              "when missing); exit 2 before anything starts if it cannot be built.")
@click.option("--firmware-node", is_flag=True, help="The controller node is the C firmware's "
              "Linux program (firmware_ref/build/hilfw-controller, built when missing or stale) "
              "instead of `hil control`: the same node, supervisor and law (bit-identical "
              "commands in lockstep), writing the same control.npy, jitter.npy and "
              "control.json; its loop out of Python. Native profile, on udp_multicast or "
              "SocketCAN (docs/firmware.md).")
@profile_options
@click.option("--max-error", "max_error_mm", type=click.FloatRange(min=0.0, min_open=True,
              max=10.0), default=None, metavar="MM", help="Pass criterion: max tracking error "
              "[mm] (default: the scenario's pass_max_error_m in controller.toml).")
@click.option("--allow-faults", is_flag=True, help="Pass even with FAULT transitions (the other "
              "criteria still hold: run.toml [verdict]).")
@click.option("--report-only", is_flag=True, help="No pass criteria: exit 1 only when the run "
              "itself failed (a node crashed or never armed); for fault-injection campaigns "
              "that judge the run themselves.")
@click.option("--live", "live_url", default=None, metavar="udp://HOST:PORT",
              help="Stream the controller's signals as JSON datagrams (one per cycle, SI units, "
              "a 'timestamp' field in s) to PlotJuggler's UDP server, e.g. "
              "udp://127.0.0.1:9870. Loopback only unless --live-allow-remote.")
@click.option("--live-allow-remote", is_flag=True, help="Allow a --live host that is not a "
              "loopback address.")
@click.option("--bus-only", is_flag=True, help="Start no nodes: keep the bus (the fallback's "
              "private network namespace) with its frame log until SIGINT, so `hil bench` and "
              "`hil control` can be started in it separately: hil attach RUN -- hil bench ...")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON (with the "
              "verdict).")
def command(test, diff, duration, bus, clock, scenario, fault, out, force, log_format, csv, rt,
            run_config, controller_config, bench_config, seed, model_pairs, model_bench,
            firmware, firmware_node, profile, network, max_error_mm, allow_faults, report_only,
            live_url, live_allow_remote, bus_only, as_json):
    """Run the bench simulator and the 1 ms controller as two processes on a CAN bus.

    Starts both, waits for both heartbeats (run.toml [run] heartbeat_wait_s after both nodes
    finished importing; while a node is still importing, e.g. on a slow machine, it waits on),
    runs the test trajectory with a status line on stderr (state, time, tracking error, late
    cycles, faults), stops both cleanly and prints the tracking errors, the estimation errors,
    the loop's timing (with cyclictest as the machine's baseline when installed), watchdog
    events, the paths of the logs and plots, and the verdict. The bench node simulates the
    bench's actual values (or a --seed draw); the controller's law uses the nominal model
    (--model, controller.toml's [model]); the summary says where they differ. With --profile
    canopen the bench is CANopen devices and the controller their CANopen manager
    (docs/canopen.md).

    Verdict: PASS or FAIL naming each failed criterion (max tracking error from the scenario,
    FAULT transitions, rejected and lost frames, deadline misses from run.toml [verdict]; flags
    override). Exit code 0 pass, 1 fail, 2 bad input (nothing run), 130 interrupted by
    SIGINT/SIGTERM (the logs are complete). Every run writes a folder with the frame log, the
    jitter log, the signals, a PNG summary, the configs used and summary.json.
    """
    from hil.can import buses
    from hil.run import folders
    from hil.run.live import LiveStream, parse_live_url
    from hil.run.nodes import validate_inputs
    from hil.run.orchestrate import RunError, RunInterrupted, check_duration, run_hil
    from hil.verdict import EXIT_INTERRUPTED

    if duration is not None:
        check_duration(duration)
    if bus_only:
        from hil.run.busonly import keep_bus

        raise SystemExit(keep_bus(bus, out, force, log_format))
    inputs = validate_inputs(test=test, diff=diff, scenarios=scenario, faults=fault,
                             run_config=run_config, controller_config=controller_config,
                             bench_config=bench_config, firmware=firmware, seed=seed,
                             model_pairs=model_pairs, model_bench=model_bench, profile=profile,
                             network=network)
    folders.choose(out, force)  # an unusable --out is bad input before anything starts
    live = LiveStream.inherited()
    if live is None and live_url is not None:
        live = LiveStream(*parse_live_url(live_url, live_allow_remote))
    plan = bus.select()
    if plan.needs_netns:
        click.echo(plan.message, err=True)
        # If it has to re-execute, the live socket (the host's loopback) goes along.
        buses.move_into_private_netns(live.inherit if live is not None else None)
        plan = bus.select()   # inside it now
    echo = (lambda m: click.echo(m, err=True)) if as_json else click.echo
    try:
        result = run_hil(test=test, diff=diff, duration=duration, interface=bus.interface,
                         channel=bus.channel, clock=clock, scenarios=scenario, faults=fault,
                         out_dir=out, log_format=log_format, csv=csv, rt=rt,
                         run_config=run_config, controller_config=controller_config,
                         bench_config=bench_config, plan=plan, echo=echo, firmware=firmware,
                         bus_kwargs=bus.can_kwargs(), seed=seed, model_pairs=model_pairs,
                         model_bench=model_bench, profile=profile, network=network, force=force,
                         max_error_mm=max_error_mm, allow_faults=allow_faults,
                         report_only=report_only, live=live, firmware_node=firmware_node,
                         inputs=inputs)
    except RunInterrupted as exc:
        click.echo(f"INTERRUPTED: {exc}", err=True)
        raise SystemExit(EXIT_INTERRUPTED) from None
    except RunError as exc:
        raise click.ClickException(str(exc)) from None
    finally:
        if live is not None:
            live.close()
    _print(result, as_json)
    raise SystemExit(result.verdict.exit_code)


def _print(result, as_json: bool) -> None:
    """The run's summary, as text or JSON, ending with the verdict line."""
    s = result.summary
    failures = s.get("failures") or []
    if as_json:
        click.echo(json.dumps(s, indent=2, default=str))
        click.echo(result.verdict.line(), err=True)
        return
    e = s.get("errors", {})
    c = s.get("control", {})
    b = s.get("bench", {})
    t = c.get("timing") or {}
    click.echo("")
    click.echo(f"== run {result.run_dir}")
    model = s.get("run", {}).get("model")
    if model:
        click.echo(f"bench {s['run'].get('bench')}"
                   + (f", seed {s['run']['seed']}" if s["run"].get("seed") is not None else "")
                   + f"; {model['text']}")
    click.echo(f"tracking (RUN, t >= {e.get('criteria_start_s', 'n/a')} s, {e.get('cycles_used', 0)}"
               f" cycles): max |e| {_fmt(e.get('max_position_error_m'), 1e3)} mm measured, "
               f"{_fmt(e.get('max_true_position_error_m'), 1e3)} mm true; RMS "
               f"{_fmt(e.get('rms_position_error_m'), 1e3)} mm")
    click.echo(f"estimation vs reference (the paper's criteria): max |v err| "
               f"{_fmt(e.get('max_velocity_error_vs_reference_m_s'), 1, 4)} m/s, max |a err| "
               f"{_fmt(e.get('max_acceleration_error_vs_reference_m_s2'), 1, 3)} m/s^2")
    click.echo(f"estimation vs bench truth: max |v err| "
               f"{_fmt(e.get('max_velocity_estimation_error_m_s'), 1, 4)} m/s, max |a err| "
               f"{_fmt(e.get('max_acceleration_estimation_error_m_s2'), 1, 3)} m/s^2 (the "
               "model's true acceleration carries friction and pressure ripple)")
    for line in timing_lines(t, b.get("send_interval_us"), s.get("baseline"),
                             s["run"]["clock"], s["run"].get("spin_s"), b):
        click.echo(line)
    for node in ("control", "bench"):
        granted = (s.get(node) or {}).get("realtime_granted")
        if granted:
            click.echo(f"--rt {node}: " + ", ".join(
                f"{k} {'granted' if v['granted'] else 'refused'} ({v['detail']})"
                for k, v in granted.items()))
    if b.get("plant_engine") or c.get("predictor_engine"):
        click.echo(f"model loops: bench plant {b.get('plant_engine') or 'n/a'}, predictor "
                   f"{c.get('predictor_engine') or 'n/a'} (HIL_JIT=on compiles them: hil jit)")
    rej = {k: v for k, v in (c.get("rejects_by_reason") or {}).items() if v}
    click.echo(f"controller frames rejected: {rej or 'none'}; bench valve-command rejects: "
               f"{ {k: v for k, v in (b.get('valve_command_frames') or {}).items() if v and k != 'accepted'} or 'none'}")
    events = (c.get("supervisor") or {}).get("events", [])
    click.echo(f"controller state events ({len(events)}):")
    for ev in events[:12]:
        click.echo(f"  t={ev['time_s']:.3f} s cycle {ev['cycle']}: {ev['from']} -> {ev['to']}"
                   f" {ev['fault'] if ev['fault'] != 'NONE' else ''} ({ev['reason']})")
    if len(events) > 12:
        click.echo(f"  ... {len(events) - 12} more in control.json")
    wev = [w for w in b.get("watchdog_events", []) if "no valid" in (w.get("reason") or "")]
    click.echo(f"bench valve watchdog timeouts: {len(wev)}"
               + (f" (first at t={wev[0]['t']:.3f} s)" if wev else ""))
    faults = [ev for ev in events if ev["to"] == "FAULT"]
    if faults and t and t.get("clock") == "realtime" and not s["run"].get("rt") and \
            t["skipped_ticks"] + t["deadline_misses"] > 0:
        click.echo(f"note: the loop was late {t['deadline_misses']} times and skipped "
                   f"{t['skipped_ticks']} ticks; the {len(faults)} FAULT(s) above are the "
                   "watchdog doing its job on a loaded machine. --rt (SCHED_FIFO, locked memory,"
                   " frozen GC) usually removes them.")
    click.echo(f"last command sent: {_fmt(c.get('last_command_v'), 1, 3)} V, Enable "
               f"{c.get('last_enable')}")
    for k, v in s.get("files", {}).items():
        click.echo(f"{k:>12}: {v}")
    for node in ("control", "bench"):
        if s.get(node, {}).get("error"):
            click.echo(f"{node} error: {s[node]['error']}")
    if failures:
        click.echo("the run did not end cleanly: " + "; ".join(failures))
    click.echo(result.verdict.line())
