"""Fault injection: scenario validation, composition, and what each kind does on the bus."""
import math

import numpy as np
import pytest

from bench_sim.faults import (FaultInjector, Scenario, load_scenario, parse_fault_flag)
from hil.config import ConfigError
from hil.paths import SCENARIOS
from hil.rt.states import State

from test_hil_virtual import PARAMS, run_lockstep


def write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_every_shipped_scenario_loads():
    names = sorted(p.stem for p in SCENARIOS.glob("*.toml"))
    assert {"encoder_dropout", "valve_command_loss", "corrupt_frames", "load_step"} <= set(names)
    for name in names:
        assert load_scenario(name).faults


@pytest.mark.parametrize("text, key, line, words", [
    ('[[fault]]\nkind = "drop"\nframe = "Nope"\n', "fault[0].frame", 1, "one of"),
    ('[[fault]]\nkind = "explode"\n', "fault[0].kind", 1, "one of"),
    ('x = 1\n', "x", None, "unknown key"),
    ('[[fault]]\nkind = "drop"\n', "fault[0].frame", 1, "needs a frame"),
    ('description = "a"\n\n[[fault]]\nkind = "delay"\nframe = "EncoderPosition"\n',
     "fault[0].delay_s", 3, "delay_s > 0"),
    ('[[fault]]\nkind = "noise"\nstd = -1.0\n', "fault[0].std", 1, "out of range"),
    ('[[fault]]\nkind = "load_step"\n', "fault[0].force_n", 1, "needs force_n"),
    ('[[fault]]\nkind = "drop"\nframe = "EncoderPosition"\ncolour = 1\n', "fault[0].colour", 1,
     "unknown key"),
])
def test_bad_scenarios_name_file_line_and_key(tmp_path, text, key, line, words):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    err = info.value
    assert err.key == key and words in str(err) and str(path) in str(err)
    if line is not None:
        assert err.line == line


def test_includes_compose_and_cycles_are_refused(tmp_path):
    write(tmp_path, '[[fault]]\nkind = "load_step"\nforce_n = 10.0\n', "a.toml")
    b = write(tmp_path, 'include = ["a.toml"]\n[[fault]]\nkind = "freeze_encoder"\n', "b.toml")
    s = load_scenario(b) + Scenario((parse_fault_flag("noise,std=1e-6"),))
    assert [f.kind for f in s.faults] == ["load_step", "freeze_encoder", "noise"]
    write(tmp_path, 'include = ["d.toml"]\n', "c.toml")
    d = write(tmp_path, 'include = ["c.toml"]\n', "d.toml")
    with pytest.raises(ConfigError, match="include cycle"):
        load_scenario(d)
    with pytest.raises(ConfigError, match="built-in scenarios: .*encoder_dropout"):
        load_scenario("no_such_scenario")


def test_a_scenario_that_is_not_toml_is_refused_with_its_line(tmp_path):
    bad = write(tmp_path, 'description = "x"\n[[fault]\n', "bad.toml")
    with pytest.raises(ConfigError, match=r"bad\.toml:2: not valid TOML") as info:
        load_scenario(bad)
    assert info.value.line == 2


def test_fault_flags():
    f = parse_fault_flag("drop,frame=EncoderPosition,start_s=1,duration_s=0.02,every=2")
    assert (f.kind, f.frame, f.start_s, f.end_s, f.every) == ("drop", "EncoderPosition", 1.0,
                                                              1.02, 2)
    with pytest.raises(ConfigError, match="--fault #3.*key=value"):
        parse_fault_flag("drop,frame", 3)
    with pytest.raises(ConfigError, match="kind"):
        parse_fault_flag("", 1)


def test_injector_windows_every_and_delay_steps():
    inj = FaultInjector(Scenario((parse_fault_flag(
        "drop,frame=EncoderPosition,start_s=0.010,duration_s=0.010,every=2"),
        parse_fault_flag("delay,frame=ChamberPressures,delay_s=0.0032,start_s=0.0"))), 1e-3)
    dropped = []
    for k in range(30):
        inj.begin_step(k * 1e-3)
        dropped.append(inj.tx_plan("EncoderPosition").drop)
        assert inj.tx_plan("ChamberPressures").delay_steps == 3
    assert [k for k, d in enumerate(dropped) if d] == [10, 12, 14, 16, 18]
    assert inj.hits()["drop EncoderPosition every 2th from 0.01 s to 0.02 s"] == 5


def test_injector_noise_freeze_and_load():
    inj = FaultInjector(Scenario((parse_fault_flag("noise,signal=position,std=1e-3,seed=3"),
                                  parse_fault_flag("load_step,force_n=250,start_s=0.5"))), 1e-3)
    inj.begin_step(0.0)
    noise = np.array([inj.position(0.0) for _ in range(20000)])
    assert abs(noise.std() - 1e-3) < 3e-5 and abs(noise.mean()) < 3e-5
    assert inj.load_force() == 0.0
    inj.begin_step(0.6)
    assert inj.load_force() == 250.0
    frz = FaultInjector(Scenario((parse_fault_flag("freeze_encoder,start_s=0.1,duration_s=0.1"),)),
                        1e-3)
    frz.begin_step(0.1)
    assert frz.position(0.01) == 0.01
    frz.begin_step(0.15)
    assert frz.position(0.02) == 0.01
    frz.begin_step(0.2)
    assert frz.position(0.03) == 0.03


def test_frozen_encoder_reaches_the_controller_as_a_constant(tmp_path):
    summary, bench, control, truth, _ = run_lockstep(
        tmp_path, 1.2, ["freeze_encoder,start_s=0.5,duration_s=0.1"])
    k = (truth["t"] >= 0.5) & (truth["t"] < 0.6)
    assert np.ptp(truth["y_meas"][k]) == 0.0 and np.ptp(truth["y"][k]) > 1e-4
    used = control[(control["t"] > 0.5 + 0.02) & (control["t"] < 0.6)]
    assert np.ptp(used["y_meas"]) == 0.0 and np.all(used["fresh"] == 1)


def test_load_step_disturbs_then_the_loop_recovers(tmp_path):
    # 500 N (a quarter of the friction-free force at 5 bar): the law has no integral action, so
    # the step shows as a transient. (3 kN drives this loop into saturation and a limit cycle:
    # docs/hil.md records it.)
    summary, bench, control, truth, _ = run_lockstep(
        tmp_path, 1.6, ["load_step,force_n=500,start_s=0.8,duration_s=0.4"])
    assert np.all(truth["load_n"][(truth["t"] >= 0.8) & (truth["t"] < 1.2)] == 500.0)
    assert np.all(truth["load_n"][truth["t"] >= 1.2] == 0.0)
    run = control[control["state"] == State.RUN]
    e = np.abs(run["y_meas"] - run["y_ref"])
    window = lambda t0, t1: e[(run["t"] >= t0) & (run["t"] < t1)].max()  # noqa: E731
    before = window(0.6, 0.8)
    on = window(0.8, 0.9)
    off = window(1.2, 1.3)
    settled = window(1.5, 1.6)
    assert on > 5 * before and off > 5 * before  # both edges of the step are felt ...
    assert settled < off / 3 and settled < 0.05e-3  # ... and the transient decays
    assert summary["state"] == "STOPPED"
    assert all(ev["fault"] == "NONE" for ev in summary["supervisor"]["events"])


def test_delayed_encoder_frames_are_older_samples(tmp_path):
    summary, bench, control, truth, _ = run_lockstep(
        tmp_path, 1.0, ["delay,frame=EncoderPosition,delay_s=0.002,start_s=0.5,duration_s=0.1"],
        encoder_timeout_s=0.01)
    # While delayed, the controller's newest encoder sample is 2 steps old: the alive counter
    # it used trails the pressure frames' step by 2.
    mid = control[(control["t"] > 0.51) & (control["t"] < 0.59)]
    step = np.round(mid["t"] / PARAMS.period).astype(int) - 1
    lag = (step - mid["encoder_counter"]) & 0xFF
    assert np.all(lag == 2)
    # When the window closes, the on-time frame overtakes the last delayed one: one frame looks
    # lost, and the late one is rejected as stale, never used.
    enc = summary["frames"]["EncoderPosition"]
    assert enc["lost"] == 1 and enc["stale"] + enc["repeated"] == 1
