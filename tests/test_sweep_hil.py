"""`hil sweep --mode hil`: each point a lockstep `hil run` through the real CAN path, its row in
the MIL's format and close to the MIL's numbers for the same point.

Why the rows are not equal (measured, ideal bench, test 1, N2OD, 2 s, no pressure noise): the
frames carry the pressures and the encoder exactly as the sensors quantise them (0 Pa difference
between what the bench sent and what the controller used), and the bench applies a command in the
step the controller computed it for (no extra period: lag 0 matches to 0.5 mV, lag 1 is off by
0.16 V). What differs is the valve command's frame quantisation, at most 0.5 mV. The 1 um encoder
quantisation makes the loop's small-signal motion chaotic, so that perturbation grows: the run's
largest position error is 23.3 um lockstep against 21.0 um MIL at c = 400 (+11 %), while the max
command agrees within 0.4 % and the noise RMS within 2 %; at c = 500: -7.5 % position error, max
command 0.0 %, noise RMS -4 %, max velocity estimation error -10 %. (Near the stability edge, c = 300, the
same perturbation gave +72 %: the test keeps away from it.) With pressure noise the two would also
see different realisations: the bench's noise sequence starts at its first step, about 20 steps
before the controller arms.

The bounds below are about 3x the measured differences; a real regression breaks them by far:
one period of delay between the law and the valve turns the 21 um into 9.6 mm (MIL with
mil.delay_periods = 1), and a law built from the wrong model or gains moves the command peak and
the noise by more than these bounds at c = 400 .. 500 (c x 0.9: +63 % position error).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from hil.can import buses

ROOT = Path(__file__).resolve().parents[1]

SPEC = """\
[sweep]
bench = "{configs}/benches/ideal.toml"
controller = "{configs}/controller.toml"
test = "test1"
differentiator = "n2od"
duration = 2.0
seed = 5

[verdict]
max_position_error = 0.2e-3

[[axis]]
param = "bench.sensors.pressure.noise_std"
values = [0.0]

[[axis]]
param = "controller.law.c"
values = [400.0, 500.0]
"""

#: relative bound, floor (SI): |hil - mil| <= rel * |mil| + floor
BOUNDS = {"max_position_error": (0.35, 2e-6), "max_true_position_error": (0.35, 2e-6),
          "max_abs_command": (0.02, 0.0), "velocity_noise_rms": (0.10, 0.0),
          "acceleration_noise_rms": (0.10, 0.0), "max_velocity_estimation_error": (0.20, 0.0)}


def _hil(*args, timeout=900):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "hil", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


def test_two_point_hil_sweep_rows_agree_with_mil(tmp_path):
    plan = buses.select_bus()
    if plan.single_process or (plan.needs_netns and not buses.netns_available()[0]):
        pytest.skip(f"a lockstep hil run needs a bus shared between processes: {plan.describe()}")
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC.format(configs=ROOT / "configs"))
    mil = _hil("sweep", str(spec), "--serial", "--no-progress", "--no-plot", "--json", "--out",
               str(tmp_path / "mil"))
    assert mil.returncode == 0, mil.stderr[-3000:]
    hil = _hil("sweep", str(spec), "--mode", "hil", "--workers", "2", "--no-progress",
               "--no-plot", "--json", "--out", str(tmp_path / "hil"))
    assert hil.returncode == 0, hil.stderr[-3000:]
    summary = json.loads(hil.stdout)
    assert summary["points"] == 2 and summary["ran_now"] == 2
    rows_m = json.loads((tmp_path / "mil" / "results.json").read_text())
    rows_h = json.loads((tmp_path / "hil" / "results.json").read_text())
    assert set(rows_h[0]) == set(rows_m[0])  # the same columns
    assert [r["mode"] for r in rows_h] == ["hil", "hil"]
    assert [r["mode"] for r in rows_m] == ["mil", "mil"]
    assert [r["hash"] for r in rows_h] != [r["hash"] for r in rows_m]  # mode is in the hash
    report = []
    for h, m in zip(rows_h, rows_m):
        assert h["controller.law.c"] == m["controller.law.c"]
        assert h["faults"] == m["faults"] == 0 and h["end_stop_samples"] == 0
        assert h["verdict"] == m["verdict"] == "pass"
        assert h["wall_s"] > 0 and h["batched"] is False and h["batch_size"] == 1
        for name, (rel, floor) in BOUNDS.items():
            diff = abs(h[name] - m[name])
            report.append(f"c={h['controller.law.c']} {name}: hil {h[name]:.6g} mil "
                          f"{m[name]:.6g} ({(h[name] - m[name]) / abs(m[name]):+.1%})")
            assert diff <= rel * abs(m[name]) + floor, "\n".join(report)
        run_dir = tmp_path / "hil" / "hil" / h["hash"] / "run"
        assert (run_dir / "frames.log").stat().st_size > 10_000  # it went over the bus
    print("\n".join(report))
    # resume: the HIL points are not run again
    again = _hil("sweep", str(spec), "--mode", "hil", "--serial", "--no-progress", "--no-plot",
                 "--json", "--out", str(tmp_path / "hil"))
    assert again.returncode == 0, again.stderr[-3000:]
    assert json.loads(again.stdout)["done_before"] == 2


def test_hil_mode_refuses_a_mil_delay_before_any_run(tmp_path):
    spec = tmp_path / "d.toml"
    spec.write_text(SPEC.format(configs=ROOT / "configs").replace("seed = 5",
                                                                  "seed = 5\ndelay_periods = 1"))
    res = _hil("sweep", str(spec), "--mode", "hil", "--serial", "--out", str(tmp_path / "o"))
    assert res.returncode == 2, res.stderr
    assert "mil.delay_periods" in res.stderr and str(spec) in res.stderr
    assert not (tmp_path / "o" / "hil").exists()


def test_firmware_node_hil_sweep_gives_the_python_nodes_rows(tmp_path):
    """--firmware-node: the same two points through `hil run --firmware-node`: every criterion
    equal to the Python controller node's rows (bit-identical commands in lockstep)."""
    import shutil

    plan = buses.select_bus()
    if plan.single_process or (plan.needs_netns and not buses.netns_available()[0]):
        pytest.skip(f"a lockstep hil run needs a bus shared between processes: {plan.describe()}")
    if shutil.which("make") is None or shutil.which("cc") is None:
        pytest.skip("needs make and a C compiler")
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC.format(configs=ROOT / "configs"))
    rows = {}
    for tag, extra in (("python", []), ("program", ["--firmware-node"])):
        res = _hil("sweep", str(spec), "--mode", "hil", "--workers", "2", "--no-progress",
                   "--no-plot", "--json", "--out", str(tmp_path / tag), *extra)
        assert res.returncode == 0, res.stderr[-3000:]
        rows[tag] = json.loads((tmp_path / tag / "results.json").read_text())
    assert len(rows["program"]) == 2
    for p, q in zip(rows["program"], rows["python"]):
        assert p["hash"] == q["hash"]       # the node's language is not a setting of the point
        for name in BOUNDS:
            assert p[name] == q[name], name
        run = json.loads((tmp_path / "program" / "hil" / p["hash"] / "run" / "summary.json")
                         .read_text())
        assert run["control"]["program"] == "hilfw-controller"


@pytest.mark.parametrize("change, extra, words", [
    ('differentiator = "st"', ["--mode", "hil"], "differentiator 'st', which hilfw-controller "
                                                "does not take"),
    ('differentiator = "n2od"', [], "--firmware-node is for --mode hil"),
])
def test_firmware_node_refusals_before_any_run(tmp_path, change, extra, words):
    spec = tmp_path / "f.toml"
    spec.write_text(SPEC.format(configs=ROOT / "configs").replace('differentiator = "n2od"',
                                                                  change))
    res = _hil("sweep", str(spec), "--firmware-node", "--serial", "--out", str(tmp_path / "o"),
               *extra)
    assert res.returncode == 2, res.stderr
    assert words in res.stderr
    assert not (tmp_path / "o" / "hil").exists()
