"""One sweep point as a lockstep `hil run` through the real CAN path (`hil sweep --mode hil`).

The point's settings are written as two config files into its run folder: ``bench.toml`` (the
plant: the point's :class:`bench_sim.params.BenchParams` as plain values, its sensor seed in
``[sensors] seed``) and ``controller.toml`` (the sweep's controller config with the point's
changes, its differentiator, and a ``[model]`` table giving every parameter of the law's nominal
model absolutely, so the law is the point's :attr:`hil.mil.batch.Point.law_model` whatever the
bench file's nominal values were). Both are read back with :func:`hil.control.model.load_setup`
(what `hil run` loads) and compared with the point before the run: a difference is an error, not
a silently different point. Then ``python -m hil run --clock lockstep --report-only --json`` runs
the bench and the controller as two processes on the bus `hil run` chooses (vcan0, or
udp_multicast in a private network namespace of its own), and the criteria are computed from
its records (``control.npy``, ``bench.npy``) with the MIL's own
:meth:`hil.mil.simulation.SimulationResult.criteria` on the RUN cycles, so a HIL row has the
same columns as a MIL row. ``faults`` counts the cycles after arming that were not RUN (MIL: the
periods where the law's guard tripped); ``end_stop_samples`` the bench steps in end-stop
contact.

The transport delay ``mil.delay_periods`` is a MIL model of a delay; a HIL point has the real
one, so it must be 0 (checked by :func:`check_hil_point`).

API: ``check_hil_point(sweep_point)``; ``run_hil_point(hash, point, controller_data, folder)
-> dict`` (the result dict of :func:`hil.sweep.engine.run_task`).
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from dataclasses import fields
from pathlib import Path

import numpy as np

from hil.config import ConfigError

__all__ = ["check_hil_point", "check_firmware_node", "run_hil_point", "bench_mapping",
           "toml_text", "hil_criteria"]

#: Longest a lockstep point may take (start-up of three processes on a loaded machine included).
HIL_POINT_TIMEOUT_S = 600.0


def check_hil_point(sweep_point, src: str) -> None:
    """What a lockstep HIL point cannot be. Raises ConfigError naming the key."""
    if int(sweep_point.point.delay_periods) != 0:
        raise ConfigError(src, "mil.delay_periods", f"point {sweep_point.index}: a HIL point has "
                          "the real transport delay of its bus; the MIL delay model must be 0 "
                          "in --mode hil")


def _leaf_attr(dotted: str) -> str:
    parts = dotted.split(".")
    if parts[0] == "sensors":
        return "seed" if parts[1:] == ["seed"] else "_".join(parts[1:])
    return parts[-1]


def bench_mapping(bench, seed: int) -> dict:
    """A bench file's mapping (TOML layout) of ``bench``, sensors seeded with ``seed``."""
    from bench_sim.params import SCHEMA
    from hil.sweep.spec import _leaves

    out: dict = {}
    attrs = {f.name for f in fields(bench)}
    for dotted, _ in _leaves(SCHEMA):
        leaf = _leaf_attr(dotted)
        parts = dotted.split(".")
        owner = bench.sensors if parts[0] == "sensors" else bench
        if parts[0] != "sensors" and leaf not in attrs:
            leaf = f"{parts[-2]}_{parts[-1]}"  # end_stop.stiffness -> end_stop_stiffness
        value = getattr(owner, leaf)
        if parts == ["sensors", "seed"]:
            value = int(seed)
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = list(value) if isinstance(value, tuple) else value
    return out


def _toml_scalar(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        return repr(value) if math.isfinite(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, int):
        return str(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_scalar(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {value!r}")


def _key(k: str) -> str:
    import re

    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def toml_text(data: dict, header: str = "") -> str:
    """A TOML document of nested tables of scalars and lists (what the configs use)."""
    lines = [f"# {header}"] if header else []

    def table(node: dict, name: str) -> None:
        scalars = {k: v for k, v in node.items() if not isinstance(v, dict)}
        if name and scalars:
            lines.append(f"\n[{name}]")
        for k, v in scalars.items():
            lines.append(f"{_key(k)} = {_toml_scalar(v)}")
        for k, v in node.items():
            if isinstance(v, dict):
                table(v, f"{name}.{_key(k)}" if name else _key(k))

    table(data, "")
    return "\n".join(lines) + "\n"


def write_point_configs(point, controller_data: dict, folder: Path) -> tuple[Path, Path]:
    """The point as ``bench.toml`` + ``controller.toml`` in ``folder``, checked by reading them
    back as `hil run` does.

    Raises:
        RuntimeError: the files read back are not the point (a bug, never a silent change).
    """
    import copy

    from hil.control.backstepping import LawParams
    from hil.control.model import MODEL_KEYS, load_setup

    folder.mkdir(parents=True, exist_ok=True)
    bench_file = folder / "bench.toml"
    ctl_file = folder / "controller.toml"
    bench_file.write_text(toml_text(bench_mapping(point.bench, point.sensor_seed),
                                    "one hil sweep point's plant (hil/sweep/hilpoint.py)"))
    ctl = copy.deepcopy(controller_data)
    ctl.setdefault("differentiator", {})["name"] = point.differentiator_name
    model = point.law_model
    ctl["model"] = {k: getattr(model, k) for k in MODEL_KEYS}
    ctl_file.write_text(toml_text(ctl, "one hil sweep point's controller; [model]: the law's "
                                       "nominal model, absolute"))
    setup = load_setup(str(bench_file), str(ctl_file))
    skip = {"source"}
    diff = [f.name for f in fields(point.bench) if f.init and f.name not in skip
            and getattr(point.bench, f.name) != getattr(setup.plant, f.name)
            and f.name != "sensors"]
    if setup.plant.sensors.seed != point.sensor_seed or \
            {k: v for k, v in vars(setup.plant.sensors).items() if k != "seed"} != \
            {k: v for k, v in vars(point.bench.sensors).items() if k != "seed"}:
        diff.append("sensors")
    law = setup.cfg.law
    mine = point.law_params()
    theirs = LawParams.from_bench(setup.model, law.c1, law.c2, law.c3, law.u_max)
    if mine != theirs:
        diff.append("law parameters")
    if setup.cfg.gains_for(point.differentiator_name) != \
            point.controller.gains_for(point.differentiator_name):
        diff.append("differentiator gains")
    if diff:
        raise RuntimeError(f"{folder}: the configs written for the point read back different "
                           f"({', '.join(diff)})")
    return bench_file, ctl_file


def hil_criteria(run_dir: Path, criteria_start: float, lead: float, period: float) -> dict:
    """The MIL criteria (same names, SI) of a `hil run` folder, over its RUN cycles."""
    from bench_sim.process import BENCH_RECORD, FLAG_END_STOP
    from hil.mil.simulation import SimulationResult
    from hil.node.control_node import CONTROL_RECORD
    from hil.rt.mapped import load_records
    from hil.rt.states import State
    from hil.run.analysis import _match_steps

    control = load_records(run_dir / "control.npy", CONTROL_RECORD, "controller signal log")
    bench = load_records(run_dir / "bench.npy", BENCH_RECORD, "bench record")
    run = np.flatnonzero(control["state"] == int(State.RUN))
    if not run.size:
        raise RuntimeError(f"{run_dir}: the controller never was in RUN")
    c = control[run[0]:]
    steps = _match_steps(c, bench)
    row = {int(k): i for i, k in enumerate(bench["cycle"])}
    idx = np.array([row.get(int(s), -1) for s in steps])
    if (idx < 0).any():
        raise RuntimeError(f"{run_dir}: {int((idx < 0).sum())} controller cycles without their "
                           "bench step")
    b = bench[idx]
    in_run = c["state"] == int(State.RUN)
    signals = {"t": np.where(in_run, c["t_ref"], np.nan), "y_meas": c["y_meas"],
               "y_ref": c["y_ref"], "y": b["y"], "v": b["v"], "a": b["a"],
               "v_est": c["v_est"], "a_est": c["a_est"], "v_ref": c["v_ref"], "a_ref": c["a_ref"],
               "u": c["u"], "fault": (~in_run).astype(np.int64),
               "end_stop": (bench["flags"][idx] & FLAG_END_STOP).astype(np.int64)}
    crit = SimulationResult(signals, period, lead).criteria(criteria_start)
    crit["run_cycles"] = int(in_run.sum())
    return crit


def check_firmware_node(points, source) -> None:
    """``--firmware-node``: every point's differentiator must be one the C program's settings
    file takes (the registry entry's ``linux`` hook; n2od, 2od, levant).

    Raises:
        UserInputError: naming the spec file (``source``), the first point whose differentiator
            it does not take, and that differentiator.
    """
    from hil.differentiators import REGISTRY
    from hil.errors import UserInputError

    takes = sorted(n for n, e in REGISTRY.items() if e.linux is not None)
    for sp in points:
        name = sp.point.differentiator_name
        entry = REGISTRY.get(name)
        if entry is None or entry.linux is None:
            raise UserInputError(f"{source}: --firmware-node: point {sp.index} has "
                                 f"differentiator {name!r}, which hilfw-controller does not "
                                 f"take (it takes {', '.join(takes)})")


def run_hil_point(h: str, point, controller_data: dict, folder: str,
                  firmware_node: bool = False) -> dict:
    """Run one point as a lockstep `hil run` (see the module docstring), with
    ``--firmware-node`` if asked; the result dict."""
    t0 = time.perf_counter()
    folder = Path(folder)
    bench_file, ctl_file = write_point_configs(point, controller_data, folder)
    run_dir = folder / "run"
    scen = point.scenario_object()
    argv = [sys.executable, "-m", "hil", "run", "--clock", "lockstep", "--bench", str(bench_file),
            "--controller-config", str(ctl_file), "--diff", point.differentiator_name,
            "--test", scen.name, "--duration", repr(point.run_duration), "--out", str(run_dir),
            "--force", "--json", "--report-only"] + (["--firmware-node"] if firmware_node else [])
    from hil.paths import ROOT

    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run(argv, cwd=str(ROOT), env=env, capture_output=True, text=True,
                          timeout=HIL_POINT_TIMEOUT_S)
    if proc.returncode != 0:
        raise RuntimeError(f"hil run for point {h} exited {proc.returncode}: "
                           f"{proc.stderr.strip()[-800:]}")
    diff = point.make_differentiator()
    period = point.controller.law.period
    crit = hil_criteria(run_dir, scen.criteria_start, float(getattr(diff, "lead", period)),
                        period)
    wall = time.perf_counter() - t0
    info = {"pressure_clamps": None, "seed": point.sensor_seed, "scenario": scen.name,
            "differentiator": point.differentiator_name, "run_dir": str(run_dir),
            "run_cycles": crit.pop("run_cycles")}
    return {"hash": h, "criteria": crit, "info": info, "wall_s": wall, "batch_wall_s": wall,
            "batch_size": 1, "batched": False, "mode": "hil"}
