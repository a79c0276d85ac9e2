"""The compiled loops (hil.jit) against their Python forms: the bench plant's RK4 period and the
predictor's nominal model give the same numbers bit for bit; the engine choice (cache, HIL_JIT)
and `hil jit`."""
from __future__ import annotations

import json
import math
import os
import random
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import pytest

from bench_sim.model import Plant, plant_engine
from bench_sim.params import load_bench_params
from hil import jit
from hil.control.predictor import NominalModel, nominal_engine

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BENCH = load_bench_params()
pytestmark = pytest.mark.skipif(not jit.available(), reason="numba is not installed")


def _drive(plant: Plant, seed: int) -> np.ndarray:
    """3 s of a rough command (steps, saturation, NaN), load steps and uneven periods; every
    state after every step."""
    rng = random.Random(seed)
    rows = []
    for k in range(3000):
        u = 14.0 * math.sin(k * 0.01) + rng.uniform(-3.0, 3.0)   # beyond the rated 10 V
        if k % 997 == 0:
            u = math.nan
        plant.external_force = 3000.0 if 1200 <= k < 1800 else 0.0
        dt = None if k % 5 else rng.choice([0.4e-3, 1.0e-3, 2.7e-3])
        plant.step(u, dt)
        rows.append((plant.t, plant.y, plant.v, plant.a, plant.p1, plant.p2, plant.spool,
                     plant.u, plant.end_stop_contact, plant.pressure_clamps))
    return np.array(rows)


@pytest.mark.parametrize("spool", ["static", "first_order", "second_order"])
def test_compiled_plant_equals_the_python_plant_bit_for_bit(spool):
    params = replace(BENCH, spool_model=spool)
    py = _drive(Plant(params, engine="python"), 3)
    nb = Plant(params, engine="numba")
    assert nb.engine == "numba"
    fast = _drive(nb, 3)
    assert np.array_equal(py, fast)
    # the drive reached the interesting places: saturation, the end stops, the clamp
    assert np.max(np.abs(py[:, 7])) == BENCH.rated_voltage
    assert np.max(np.abs(py[:, 1])) > 0.01


def test_compiled_plant_at_an_end_stop_with_the_pressure_clamp():
    # Driven into the upper stop with full valve, then a closed valve pulled by a large force:
    # the end-stop spring and the clamp act in both forms alike.
    runs = []
    for engine in ("python", "numba"):
        p = Plant(BENCH, engine=engine)
        for k in range(4000):
            p.external_force = -60e3 if k >= 2500 else 0.0
            p.step(10.0 if k < 2500 else 0.0)
        runs.append((p.y, p.v, p.p1, p.p2, p.a, p.pressure_clamps, p.end_stop_contact))
    assert runs[0] == runs[1]
    assert runs[0][5] > 0


def test_compiled_nominal_model_equals_python_bit_for_bit():
    py = NominalModel(BENCH, engine="python")
    nb = NominalModel(BENCH, engine="numba")
    assert (py.engine, nb.engine) == ("python", "numba")
    rng = random.Random(5)
    for _ in range(3000):
        args = (rng.uniform(-0.06, 0.06), rng.uniform(-0.2, 0.2), rng.uniform(0.0, 2.2e7),
                rng.uniform(0.0, 2.2e7), rng.uniform(-5e3, 5e3), rng.uniform(-15.0, 15.0),
                rng.choice([2e-4, 5e-4, 1e-3, 1.5e-3]), rng.choice([1, 2, 3, 5]))
        assert py.advance(*args) == nb.advance(*args), args


def test_nominal_model_with_friction_stays_python():
    assert NominalModel(BENCH, friction=True, engine="numba").engine == "python"


def test_engine_choice_follows_hil_jit(monkeypatch):
    monkeypatch.setenv("HIL_JIT", "off")
    assert plant_engine("auto") == "python" and nominal_engine("auto") == "python"
    assert plant_engine("numba") == "numba"          # asked for explicitly
    monkeypatch.setenv("HIL_JIT", "auto")
    assert plant_engine("node") == "python" and nominal_engine("node") == "python"
    # a lockstep bench takes the compiled plant where it is cached, as offline work does
    monkeypatch.setattr(jit, "cached", lambda name: True)
    assert plant_engine("lockstep") == "numba" and plant_engine("auto") == "numba"
    assert plant_engine("node") == "python"
    monkeypatch.setattr(jit, "cached", lambda name: False)
    assert plant_engine("lockstep") == "python" and plant_engine("auto") == "python"
    monkeypatch.setenv("HIL_JIT", "off")
    monkeypatch.setattr(jit, "cached", lambda name: True)
    assert plant_engine("lockstep") == "python"
    monkeypatch.setenv("HIL_JIT", "on")
    assert plant_engine("auto") == "numba" and plant_engine("node") == "numba"
    assert nominal_engine("node") == "numba" and plant_engine("lockstep") == "numba"
    monkeypatch.setenv("HIL_JIT", "fast")
    with pytest.raises(ValueError, match="HIL_JIT='fast'"):
        plant_engine("auto")
    with pytest.raises(ValueError, match="auto, lockstep, node, numba or python"):
        Plant(BENCH, engine="gpu")


def test_a_bench_asks_for_the_compiled_plant_only_in_long_lockstep_runs():
    from bench_sim.model import LOCKSTEP_COMPILED_MIN_S, bench_plant_request

    assert bench_plant_request(True, None) == "lockstep"          # until stopped
    assert bench_plant_request(True, LOCKSTEP_COMPILED_MIN_S) == "lockstep"
    assert bench_plant_request(True, LOCKSTEP_COMPILED_MIN_S - 0.001) == "node"
    assert bench_plant_request(False, None) == "node"             # realtime: HIL_JIT=on only
    assert bench_plant_request(False, 3600.0) == "node"
    # a bench stopped from outside (hil run): the run's length decides, not its own duration
    assert bench_plant_request(True, None, LOCKSTEP_COMPILED_MIN_S - 0.001) == "node"
    assert bench_plant_request(True, None, LOCKSTEP_COMPILED_MIN_S) == "lockstep"


@pytest.mark.slow
def test_auto_takes_the_compiled_plant_only_from_the_cache(tmp_path):
    """A cold cache: auto runs Python (it never compiles); once compiled into the cache, a new
    process's auto loads it; `hil jit --status` says which loops are cached."""
    env = dict(os.environ, HIL_NUMBA_CACHE=str(tmp_path), HIL_JIT="auto",
               PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    probe = ("from bench_sim.model import Plant; from bench_sim.params import load_bench_params;"
             "import sys; p = Plant(load_bench_params(), engine=sys.argv[1]); p.step(1.0);"
             "print(p.engine)")

    def engine(requested):
        res = subprocess.run([sys.executable, "-c", probe, requested], env=env, cwd=ROOT,
                             capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stderr[-2000:]
        return res.stdout.strip()

    status = subprocess.run([sys.executable, "-m", "hil", "jit", "--status"], env=env, cwd=ROOT,
                            capture_output=True, text=True, timeout=120)
    assert status.returncode == 1 and "plant RK4 period (bench): not cached" in status.stdout
    assert engine("auto") == "python"
    assert engine("numba") == "numba"                 # compiles into tmp_path
    assert any(tmp_path.rglob("*._advance_first-*.nbi"))
    assert engine("auto") == "numba"
    status = subprocess.run([sys.executable, "-m", "hil", "jit", "--status"], env=env, cwd=ROOT,
                            capture_output=True, text=True, timeout=120)
    assert "plant RK4 period (bench): cached" in status.stdout
    assert "nominal model (predictor): not cached" in status.stdout
    # Entries of another checkout (same sources, other path: another subfolder) do not count:
    # numba would compile for this one.
    (entry,) = [p for p in tmp_path.rglob("bench_sim_*") if p.is_dir()]
    entry.rename(entry.with_name("bench_sim_" + "0" * 40))
    assert engine("auto") == "python"


@pytest.mark.slow
def test_lockstep_run_with_compiled_nodes_equals_the_python_nodes(tmp_path):
    """HIL_JIT=on in the bench and controller processes: the same lockstep run, record for
    record (the plant's truth and the controller's signals), as with the Python forms."""
    from bench_sim.process import BENCH_RECORD
    from hil.node.control_node import CONTROL_RECORD
    from hil.rt.mapped import load_records

    runs = {}
    for mode in ("off", "on"):
        out = tmp_path / mode
        env = dict(os.environ, HIL_JIT=mode,
                   PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
        res = subprocess.run([sys.executable, "-m", "hil", "run", "--clock", "lockstep",
                              "--test", "1", "--duration", "1.5", "--out", str(out), "--json",
                              "--report-only"], cwd=ROOT, env=env, capture_output=True,
                             text=True, timeout=600)
        assert res.returncode == 0, res.stderr[-3000:]
        summary = json.loads(res.stdout)
        expected = "numba" if mode == "on" else "python"
        assert summary["bench"]["plant_engine"] == expected
        assert summary["control"]["predictor_engine"] == expected
        runs[mode] = (load_records(out / "bench.npy", BENCH_RECORD, "bench"),
                      load_records(out / "control.npy", CONTROL_RECORD, "control"))
    for off, on in zip(runs["off"], runs["on"]):
        assert len(off) == len(on) > 1400
        for name in off.dtype.names:
            if name != "wall_ns":          # the wall clock differs, nothing else may
                nan_ok = off[name].dtype.kind == "f"
                assert np.array_equal(off[name], on[name], equal_nan=nan_ok), name


@pytest.mark.parametrize("other_thread", [False, True])
def test_a_ctrl_c_during_a_load_is_held_until_it_is_done(other_thread):
    """hil.jit.signals_held: SIGINT while numba loads is delivered right after, as the usual
    KeyboardInterrupt, not inside numba's call (where it was seen lost or escaping); also with
    another thread running (the kernel may then deliver the signal through that thread)."""
    import os
    import signal
    import threading

    from hil.jit import signals_held

    done = threading.Event()
    if other_thread:
        threading.Thread(target=done.wait, daemon=True).start()
    # Python's own handler: a handler left by an earlier test would only set some event.
    saved = signal.signal(signal.SIGINT, signal.default_int_handler)
    reached_end = False
    try:
        with pytest.raises(KeyboardInterrupt):
            with signals_held():
                os.kill(os.getpid(), signal.SIGINT)
                for _ in range(1000):      # bytecodes where Python would have raised it
                    pass
                time.sleep(0.05)
                reached_end = True
    finally:
        done.set()
        signal.signal(signal.SIGINT, saved)
    assert reached_end
    assert signal.getsignal(signal.SIGINT) is saved
