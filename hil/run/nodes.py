"""Building the two nodes of a run from their configs (``hil run``, ``hil bench``, ``hil control``).

- :func:`build_controller`: the controller object and its scenario for ``--test``/``--diff``;
- :func:`compose_scenario`: the bench's fault scenario from ``--scenario`` files and ``--fault``
  flags (they compose in order);
- :func:`control_options` / :func:`control_node_from_settings`: the control node from run.toml;
- :func:`bench_node_from_settings`: the bench node from run.toml;
- :func:`validate_inputs`: every input of a run read and checked (the periods included) before
  anything starts;
- :func:`in_process_nodes`: both nodes in this process, for the single-process ``virtual`` bus.
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from hil.errors import UserInputError
from hil.paths import CONFIGS
from hil.run.meaning import check_run_meaning
from hil.run.settings import RunSettings, load_run_settings

__all__ = ["build_controller", "compose_scenario", "control_options", "check_actuation_delay",
           "control_node_from_settings", "bench_node_from_settings", "validate_inputs",
           "in_process_nodes", "BENCH_RECORD_MARGIN_S"]

#: The bench's record ring of a run holds the run's duration plus this much (s).
BENCH_RECORD_MARGIN_S = 30.0


def build_controller(test: str | None, diff: str | None, controller_config=None,
                     bench_params=None, firmware: bool = False, model_pairs=(),
                     actuation_delay: float | None = None):
    """The controller object and its scenario for ``--test`` / ``--diff``.

    Args:
        test: ``"1"``, ``"2"``, a scenario name of controller.toml, or None (the file's choice).
        diff: differentiator registry name, or None (the file's, N2OD by default).
        controller_config: path of controller.toml (None: the default).
        bench_params: :class:`BenchParams`, the bench's nominal values the law's nominal model
            starts from (controller.toml's ``[model]`` and ``model_pairs`` change it: see
            :mod:`hil.control.model`); None: the default bench's (``ideal``).
        firmware: use the C firmware's controller (``hil.firmware.FirmwareController``) instead
            of Python's.
        model_pairs: ``--model KEY=VALUE`` changes of the nominal model.
        actuation_delay: the bench's actuation instant D, s (run.toml ``[bench]
            actuation_delay_s``), for the predictor; None: one period.

    Returns:
        (controller, scenario, bench_params); ``controller.model`` is the resolved model.

    Raises:
        UserInputError: unknown test or differentiator, missing firmware library.
    """
    from bench_sim.params import load_bench_params
    from hil.control.config import load_controller_config
    from hil.control.controller import Controller
    from hil.control.model import ModelSpec

    if bench_params is None:
        bench_params = load_bench_params()
    cfg = load_controller_config(controller_config)
    if model_pairs:
        cfg = cfg.with_model(ModelSpec.parse_pairs(model_pairs))
    name = {"1": "test1", "2": "test2"}.get(str(test), test) if test is not None else None
    try:
        scenario = cfg.scenario(name)
    except (KeyError, ValueError) as exc:
        raise UserInputError(f"--test {test!r}: unknown scenario ({exc}); use 1, 2 or a "
                             f"[scenarios.*] name of {cfg.source}") from None
    if firmware:
        try:
            from hil.firmware import FirmwareController
        except ImportError as exc:
            raise UserInputError(f"--firmware: hil.firmware cannot be imported: {exc}") from None
        controller = FirmwareController.from_config(cfg, bench_params, scenario.trajectory, diff,
                                                    actuation_delay=actuation_delay,
                                                    engine="node")
    else:
        controller = Controller.from_config(cfg, bench_params, scenario.trajectory, diff,
                                            actuation_delay=actuation_delay, engine="node")
    return controller, scenario, bench_params


def compose_scenario(scenarios=(), faults=()):
    """The bench's fault scenario: the ``--scenario`` files, then the ``--fault`` flags, composed.

    Args:
        scenarios: scenario files or names of configs/scenarios/.
        faults: one-fault strings (``"drop,frame=EncoderPosition,start_s=1,duration_s=0.02"``);
            the n-th is named ``--fault #n`` in errors.

    Returns:
        a :class:`bench_sim.faults.Scenario`.

    Raises:
        UserInputError: naming the file and line, or the flag, at fault.
    """
    from bench_sim.faults import Scenario, load_scenario, parse_fault_flag

    scen = Scenario()
    for s in scenarios:
        scen = scen + load_scenario(s)
    return scen + Scenario(tuple(parse_fault_flag(f, i) for i, f in enumerate(faults, 1)))


def _typed(settings) -> RunSettings:
    """Accept the mapping of :func:`load_run_settings` as well as a :class:`RunSettings`."""
    return RunSettings.from_mapping(settings) if isinstance(settings, Mapping) else settings


def control_options(settings, **options):
    """:class:`ControlOptions` with run.toml's ``[control]`` values; ``options`` add the rest.

    Args:
        settings: :class:`RunSettings` (or the mapping of :func:`load_run_settings`).
        **options: further :class:`ControlOptions` fields (duration, paths, flags).
    """
    from hil.node.control_node import ControlOptions

    ctl = _typed(settings).control
    return ControlOptions(arm_after=ctl.arm_after, arm_timeout_s=ctl.arm_timeout_s,
                          ramp_in_s=ctl.ramp_in_s,
                          soft_limit_m=ctl.soft_limit_m,
                          heartbeat_period_s=ctl.heartbeat_period_s,
                          bench_heartbeat_timeout_s=ctl.bench_heartbeat_timeout_s or None,
                          phase_s=ctl.phase_s, fresh_wait_s=ctl.fresh_wait_s, **options)


def control_node_from_settings(bus, codecs, controller, settings, clock_name, period, duration,
                               jitter_path, signals_path, summary_path, recovery,
                               physical: bool, arm: bool, firmware: bool = False):
    """A :class:`ControlNode` configured from run.toml settings (used by run and control).

    Args:
        bus: the python-can bus the node owns.
        codecs: :func:`hil.can.frames.load_codecs`.
        controller: from :func:`build_controller`.
        settings: :class:`RunSettings` (or the mapping of :func:`load_run_settings`).
        clock_name: ``"realtime"`` or ``"lockstep"``.
        period: the control period (s).
        duration: time to run once armed (s).
        jitter_path, signals_path, summary_path: the node's output files.
        recovery: ``"latched"``/``"auto"`` overriding run.toml's ``[watchdog] recovery``, or None.
        physical: the bus is a physical interface.
        arm: arm by itself once the sensor frames are plausible.
        firmware: the control step is the C firmware's (heartbeat flag).
    """
    from hil.node.control_node import ControlNode
    from hil.rt.clocks import make_clock
    from hil.rt.states import Supervisor

    settings = _typed(settings)
    clk = make_clock(clock_name, period, **({"spin_s": settings.control.spin_s}
                                            if clock_name == "realtime" else {}))
    options = control_options(settings, duration_s=duration, arm=arm, jitter_path=jitter_path,
                              signals_path=signals_path, summary_path=summary_path,
                              physical=physical, firmware=firmware)
    return ControlNode(bus, codecs, controller, clk, Supervisor(settings.watchdog_with(recovery)),
                       options)


def bench_node_from_settings(bus, codecs, bench_params, settings, clock_name, scenario, *,
                             record_path=None, summary_path=None, record_seconds: float = 600.0,
                             duration: float | None = None, valve_timeout: float | None = None,
                             run_duration: float | None = None):
    """A :class:`BenchNode` configured from run.toml settings (used by run and bench).

    Args:
        bus: the python-can bus the node owns.
        codecs: :func:`hil.can.frames.load_codecs`.
        bench_params: the simulated bench.
        settings: :class:`RunSettings` (or the mapping of :func:`load_run_settings`).
        clock_name: ``"realtime"`` (free-running, no busy-wait) or ``"lockstep"``.
        scenario: from :func:`compose_scenario`.
        record_path, summary_path: the node's output files (None: not written).
        record_seconds: length of the record ring (s of bench time).
        duration: stop after this much bench time (s); None: until stopped.
        valve_timeout: valve-command watchdog (s) overriding run.toml's (None or 0: the file's).
        run_duration: the run's length (s) when the bench is stopped from outside
            (:attr:`bench_sim.process.BenchOptions.run_duration_s`).
    """
    from bench_sim.process import BenchNode, BenchOptions
    from hil.rt.clocks import make_clock

    bench = _typed(settings).bench
    period = bench_params.period
    opts = BenchOptions(valve_timeout_s=valve_timeout or bench.valve_timeout_s,
                        heartbeat_period_s=bench.heartbeat_period_s, duration_s=duration,
                        run_duration_s=run_duration,
                        actuation_delay_s=bench.actuation_delay_s,
                        record_path=record_path, summary_path=summary_path,
                        capacity=int(record_seconds / period) + 16)
    clk = make_clock(clock_name, period, **({"spin_s": 0.0} if clock_name == "realtime" else {}))
    return BenchNode(bus, codecs, bench_params, clk, scenario, opts)


def check_actuation_delay(settings, period: float, run_config=None) -> None:
    """``[bench] actuation_delay_s`` must lie in (0, 2 periods] (raises ConfigError)."""
    from hil.config import ConfigError

    d = _typed(settings).bench.actuation_delay_s
    if d > 2.0 * period * (1.0 + 1e-9):
        raise ConfigError(str(run_config or CONFIGS / "run.toml"), "bench.actuation_delay_s",
                          f"{d:g} s is more than two periods ({2 * period:g} s): the valve "
                          "applies a command at most one period after the tick it arrived by")


def validate_inputs(*, test=None, diff=None, scenarios=(), faults=(), run_config=None,
                    controller_config=None, bench_config=None, firmware: bool = False,
                    seed: int | None = None, model_pairs=(), model_bench=None,
                    profile: str = "native", network=None):
    """Read and check every input of a run before anything starts (raises UserInputError).

    With ``firmware`` the C library is loaded (built when missing or stale) here, so that a
    missing compiler is reported before any process starts.

    Args:
        bench_config: a bench preset name or file (the plant: its actual values, or with
            ``seed`` a draw from its distributions).
        seed: None, or the seed of the bench draw and of the sensors.
        model_pairs, model_bench: the law's nominal model (see :func:`hil.control.model.
            load_setup`): the bench's nominal values (or ``model_bench``'s), controller.toml's
            ``[model]``, then these pairs.

    Returns:
        (settings, bench_params, controller, scenario): ``settings`` a :class:`RunSettings`,
        ``bench_params`` the plant; ``controller.model`` the nominal model.
    """
    from hil.control.model import load_setup

    settings = RunSettings.from_mapping(load_run_settings(run_config))
    setup = load_setup(bench_config, controller_config, model_pairs, model_bench, seed,
                       check_period=False)
    bench_params = setup.plant
    check_actuation_delay(settings, bench_params.period, run_config)
    base = setup.base
    controller, scenario, _ = build_controller(test, diff, controller_config, base,
                                               firmware=firmware, model_pairs=model_pairs,
                                               actuation_delay=settings.bench.actuation_delay_s)
    bench_params.require_period(controller.period,
                                str(controller_config or CONFIGS / "controller.toml"),
                                "`hil run`")
    check_run_meaning(settings, run_config, controller.period, bench_params,
                      scenario.trajectory.max_abs_position(), scenario.name)
    scen = compose_scenario(scenarios, faults)
    if profile == "canopen":
        from hil.canopen.nodes import check_canopen_inputs

        check_canopen_inputs(network, scen)
    else:
        from bench_sim.faults import check_native

        check_native(scen)
    return settings, bench_params, controller, scenario


def in_process_nodes(plan, codecs, bench_params, controller, settings, clock_name, duration,
                     run_dir: Path, scenarios, faults, recovery, firmware=False,
                     profile: str = "native", network=None):
    """Both nodes of a run in this process, each on its own bus of ``plan`` (``virtual``).

    Args:
        profile: ``"native"`` (configs/hil.dbc) or ``"canopen"`` (docs/canopen.md; ``network``
            is then its network file, None for configs/canopen/network.toml).

    Returns:
        (bench node, control node, (bench bus, control bus))
    """
    from hil.can import buses

    scen = compose_scenario(scenarios, faults)
    bus_b = buses.open_bus(plan)
    bus_c = buses.open_bus(plan)
    record_seconds = duration + BENCH_RECORD_MARGIN_S
    if profile == "canopen":
        from hil.canopen.nodes import canopen_bench_node

        bench = canopen_bench_node(bus_b, bench_params, clock_name, scen,
                                   record_path=run_dir / "bench.npy",
                                   summary_path=run_dir / "bench.json",
                                   capacity=int(record_seconds / bench_params.period) + 16,
                                   network_path=network, run_duration_s=duration)
    else:
        bench = bench_node_from_settings(bus_b, codecs, bench_params, settings, clock_name, scen,
                                         record_path=run_dir / "bench.npy",
                                         summary_path=run_dir / "bench.json",
                                         record_seconds=record_seconds, run_duration=duration)
    node = control_node_from_settings(bus_c, codecs, controller, settings, clock_name,
                                      bench_params.period, duration, run_dir / "jitter.npy",
                                      run_dir / "control.npy", run_dir / "control.json", recovery,
                                      physical=False, arm=True, firmware=firmware)
    if profile == "canopen":
        from hil.canopen.nodes import canopen_control_node

        node = canopen_control_node(node, bench_params.rated_voltage, network)
    return bench, node, (bus_b, bus_c)
