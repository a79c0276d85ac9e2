"""Running a sweep's points: batched tasks, serial or on Dask, resumable.

The points still to do (those without a result file, see below) are grouped by their structure
(:func:`hil.mil.batch.structure_key`) and each group is cut into tasks of ``batch_size`` points;
a task is one :func:`hil.mil.batch.simulate_batch` call (or, for a differentiator without a
batched twin, its points one after another on the scalar path). The cut depends on the spec only,
never on the executor, so serial and distributed runs compute the very same batches and give the
very same numbers. Tasks are large on purpose: a batch of test 1 takes seconds, far above the
~10 ms below which Dask's per-task overhead dominates.

Executors: ``"serial"`` (in this process), ``"local"`` (a ``dask.distributed.LocalCluster`` of
``workers`` processes, one thread each, started and stopped here), or a scheduler address
``tcp://HOST:8786`` (an existing cluster; its workers must be able to import this package).
If a worker dies, Dask runs its task again elsewhere; the results are written by this process as
tasks complete, once per point, so every point appears exactly once.

Resume: each finished point is written to ``<out>/points/<hash>.json`` (atomically); a re-run with
the same spec and folder skips the points whose file exists.

API: ``run_sweep(spec, out, executor="local", workers=2, batch_size=None, progress=True,
on_task_done=None) -> SweepRun`` (``rows`` in point order, ``done_before``, ``ran``, ``tasks``,
``wall_s``).
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path


__all__ = ["run_sweep", "plan_tasks", "run_task", "SweepRun", "auto_batch_size"]

MAX_BATCH = 500


@dataclass
class SweepRun:
    """The outcome of :func:`run_sweep`."""

    rows: list
    done_before: int
    ran: int
    tasks: int
    wall_s: float
    executor: str


def auto_batch_size(group_size: int) -> int:
    """Points per task for a group: a quarter of it, at most ``MAX_BATCH`` (spec-only, so the
    cut is the same whichever executor runs it)."""
    return max(1, min(MAX_BATCH, math.ceil(group_size / 4)))


def plan_tasks(points: list, batch_size: int | None = None) -> list[list]:
    """Cut points (``SweepPoint``) into tasks: same structure within a task, in point order."""
    from hil.mil.batch import structure_key

    groups: dict = {}
    for sp in points:
        key = structure_key(sp.point)
        groups.setdefault(("batched", key) if key is not None else ("scalar",), []).append(sp)
    tasks = []
    for key, group in groups.items():
        size = batch_size or auto_batch_size(len(group))
        for start in range(0, len(group), size):
            tasks.append(group[start:start + size])
    return tasks


def run_hil_task(items: list, folder: str, firmware_node: bool = False) -> list[dict]:
    """Run one ``--mode hil`` task: each ``(hash, Point, controller mapping)`` a lockstep `hil
    run` in ``folder/<hash>/`` (:func:`hil.sweep.hilpoint.run_hil_point`), with the C
    firmware's program as the controller node if ``firmware_node``."""
    from hil.sweep.hilpoint import run_hil_point

    return [run_hil_point(h, p, ctl, str(Path(folder) / h), firmware_node)
            for h, p, ctl in items]


def _on_worker() -> bool:
    """True when running inside a Dask worker."""
    try:
        from distributed import get_worker

        get_worker()
    except (ImportError, ValueError):
        return False
    return True


def run_task(items: list) -> list[dict]:
    """Run one task (a list of ``(hash, Point)``) and return one result dict per point.

    Runs on a Dask worker or in-process; pure: the same items give the same numbers.
    """
    from hil.mil.batch import simulate_batch, simulate_point, structure_key

    points = [p for _, p in items]
    if structure_key(points[0]) is not None:
        # On a Dask worker a task is one of the worker's threads: the batch runs in it alone
        # (numba's default, one thread per core, would oversubscribe the machine's workers).
        res = simulate_batch(points, threads=1 if _on_worker() else None)
        share = res.wall_s / len(points)
        return [{"hash": h, "criteria": c, "info": i, "wall_s": share,
                 "batch_wall_s": res.wall_s, "batch_size": len(points), "batched": True}
                for (h, _), c, i in zip(items, res.criteria, res.info)]
    out = []
    for h, p in items:
        t0 = time.perf_counter()
        r = simulate_point(p)
        crit = r.criteria(p.scenario_object().criteria_start)
        wall = time.perf_counter() - t0
        out.append({"hash": h, "criteria": crit,
                    "info": {"substeps": r.info["substeps"],
                             "pressure_clamps": r.info["pressure_clamps"],
                             "delay_periods": r.info["delay_periods"], "seed": r.info["seed"],
                             "scenario": r.info["scenario"],
                             "differentiator": p.differentiator_name},
                    "wall_s": wall, "batch_wall_s": wall, "batch_size": 1, "batched": False})
    return out


def _point_file(out: Path, h: str) -> Path:
    return out / "points" / f"{h}.json"


def _write_point(out: Path, sp, result: dict, verdict: dict) -> dict:
    from hil.sweep.results import judge

    row = {"hash": sp.hash, "index": sp.index, "inputs": sp.inputs,
           "differentiator": sp.point.differentiator_name,
           "test": sp.point.scenario_object().name, "seed": sp.point.sensor_seed,
           "delay_periods": int(sp.point.delay_periods), **result}
    row.update(judge(row["criteria"], verdict))
    path = _point_file(out, sp.hash)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(row, indent=1, default=float) + "\n")
    os.replace(tmp, path)
    return row


def _read_point(out: Path, sp, verdict: dict) -> dict | None:
    from hil.sweep.results import judge

    path = _point_file(out, sp.hash)
    if not path.exists():
        return None
    try:
        row = json.loads(path.read_text())
    except (OSError, ValueError):
        return None  # a damaged file: run the point again
    if row.get("hash") != sp.hash:
        return None
    row["index"] = sp.index
    row["inputs"] = sp.inputs
    row.update(judge(row["criteria"], verdict))  # the verdict may have changed, not the run
    return row


def run_sweep(spec, out: str | Path, executor: str = "local", workers: int = 2,
              batch_size: int | None = None, progress: bool = True,
              on_task_done=None, firmware_node: bool = False) -> SweepRun:
    """Run the points of ``spec`` not yet in ``out`` and return every point's row.

    Args:
        spec: a :class:`hil.sweep.spec.SweepSpec`.
        out: the results folder (created).
        executor: "serial", "local" (LocalCluster of ``workers`` processes) or a scheduler
            address such as "tcp://127.0.0.1:8786".
        workers: LocalCluster size.
        batch_size: points per task (None: the spec's, else automatic).
        progress: a tqdm progress bar with ETA on stderr.
        on_task_done: optional callable ``(client_or_None, n_tasks_done)`` after each task (tests
            use it to kill a worker mid-sweep).
        firmware_node: ``--mode hil`` runs with ``hil run --firmware-node`` (the same numbers in
            lockstep, faster; :func:`hil.sweep.hilpoint.check_firmware_node` checks the points).

    Returns:
        A :class:`SweepRun`.
    """
    from tqdm import tqdm

    tqdm.monitor_interval = 0  # no monitor thread: the bar is updated from this thread only
    t0 = time.perf_counter()
    out = Path(out)
    (out / "points").mkdir(parents=True, exist_ok=True)
    rows: dict[str, dict] = {}
    pending = []
    for sp in spec.points:
        row = _read_point(out, sp, spec.verdict)
        if row is None:
            pending.append(sp)
        else:
            rows[sp.hash] = row
    done_before = len(rows)
    unique = {}
    for sp in pending:  # two points with equal settings share one run
        unique.setdefault(sp.hash, sp)
    by_hash: dict[str, list] = {}
    for sp in pending:
        by_hash.setdefault(sp.hash, []).append(sp)
    hil = getattr(spec, "mode", "mil") == "hil"
    # --mode hil: one lockstep run per task (seconds each: far above Dask's overhead)
    tasks = [[sp] for sp in unique.values()] if hil else \
        plan_tasks(list(unique.values()), batch_size or spec.batch_size or None)
    fn, args_of = run_task, lambda task: ([(sp.hash, sp.point) for sp in task],)
    if hil:
        fn = run_hil_task
        args_of = lambda task: ([(sp.hash, sp.point, sp.controller_data) for sp in task],  # noqa: E731
                                str((out / "hil").resolve()), firmware_node)
    bar = tqdm(total=len(unique), unit="pt", desc=f"sweep {spec.name}", file=sys.stderr,
               disable=not progress, dynamic_ncols=True)

    def collect(results: list[dict]) -> None:
        for res in results:
            for sp in by_hash.get(res["hash"], []):
                if sp.hash not in rows:
                    rows[sp.hash] = _write_point(out, sp, res, spec.verdict)
            bar.update(1)

    done = 0
    try:
        if executor == "serial" or not tasks:
            for task in tasks:
                collect(fn(*args_of(task)))
                done += 1
                if on_task_done is not None:
                    on_task_done(None, done)
            used = "serial"
        else:
            used = _run_dask(tasks, executor, workers, collect, on_task_done, fn, args_of)
    finally:
        bar.close()
    ordered = [rows[sp.hash] | {"index": sp.index, "inputs": sp.inputs} for sp in spec.points]
    return SweepRun(ordered, done_before, len(unique), len(tasks), time.perf_counter() - t0,
                    executor if executor == "serial" else used)


def _run_dask(tasks, executor: str, workers: int, collect, on_task_done, fn, args_of) -> str:
    from hil.sweep.cluster import dask_client, map_tasks

    def take(_key, result):
        if isinstance(result, BaseException):
            raise result
        collect(result)

    with dask_client(executor, workers) as (client, used):
        map_tasks(client, fn, [(f"hil-sweep-{task[0].hash}-{len(task)}", args_of(task))
                               for task in tasks], take, on_task_done)
    return used
