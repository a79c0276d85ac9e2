"""The bench model: RK4 against solve_ivp, physical sanity, end stops, parameter validation."""
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from bench_sim.model import (Plant, choose_substeps, derivatives, hydraulic_natural_frequency,
                             orifice_flow_function, rest_state, stiffness)
from bench_sim.params import load_bench_params, with_changes
from bench_sim.sensors import Accelerometer, Encoder, PressureSensor
from hil.config import ConfigError

BENCH = load_bench_params()


def reference_solution(params, x0, u_of_t, t_end, external_force=0.0):
    """solve_ivp (Radau, tight tolerances) with the same zero-order-hold input, period by period."""
    period = params.period
    x = np.array(x0, dtype=float)
    out = [x.copy()]
    for k in range(int(round(t_end / period))):
        u = u_of_t(k * period)
        sol = solve_ivp(lambda t, s: derivatives(t, s, u, params, external_force),
                        (0.0, period), x, method="Radau", rtol=1e-10,
                        atol=[1e-12, 1e-10, 1e-3, 1e-3, 1e-9, 1e-6][:len(x)])
        assert sol.success
        x = sol.y[:, -1]
        out.append(x.copy())
    return np.array(out)


def run_plant(params, x0, u_of_t, t_end, external_force=0.0):
    plant = Plant(params, x0)
    plant.external_force = external_force
    out = [plant.state]
    for k in range(int(round(t_end / params.period))):
        plant.step(u_of_t(k * params.period))
        out.append(plant.state)
    return np.array(out), plant


@pytest.mark.parametrize("spool", ["static", "first_order", "second_order"])
def test_rk4_matches_solve_ivp_on_open_loop_valve_inputs(spool):
    params = with_changes(BENCH, spool_model=spool)
    x0 = rest_state(params)
    # Both signs of u, a sign change inside the run, friction reversal: 0.12 s of motion.
    u_of_t = lambda t: 1.5 * math.sin(2 * math.pi * 12.0 * t) + 0.4  # noqa: E731
    ref = reference_solution(params, x0, u_of_t, 0.12)
    got, plant = run_plant(params, x0, u_of_t, 0.12)
    assert plant.pressure_clamps == 0
    err_y = np.max(np.abs(got[:, 0] - ref[:, 0]))
    err_v = np.max(np.abs(got[:, 1] - ref[:, 1]))
    err_p = np.max(np.abs(got[:, 2:4] - ref[:, 2:4]))
    # The motion: ~ mm and ~ 0.1 m/s, pressures ~ 100 bar. Errors are far below sensor resolution.
    assert np.ptp(ref[:, 0]) > 1e-3
    assert err_y < 1e-8, err_y        # m (the encoder resolves 1e-6)
    assert err_v < 1e-5, err_v        # m/s (1 um per 1 ms is 1e-3 m/s)
    assert err_p < 100.0, err_p       # Pa (the transducer resolves 1000)


def test_rk4_error_is_fourth_order_truncation():
    """Halving the substep divides the error against solve_ivp by ~16: no other error source."""
    x0 = rest_state(BENCH)
    u_of_t = lambda t: 1.5 * math.sin(2 * math.pi * 12.0 * t) + 0.4  # noqa: E731
    ref = reference_solution(BENCH, x0, u_of_t, 0.06)
    errors = []
    for n in (choose_substeps(BENCH), 2 * choose_substeps(BENCH)):
        plant = Plant(BENCH, x0, substeps=n)
        out = [plant.state]
        for k in range(60):
            plant.step(u_of_t(k * BENCH.period))
            out.append(plant.state)
        errors.append(np.max(np.abs(np.array(out) - ref), axis=0))
    ratio = errors[0] / errors[1]
    assert np.all(ratio[:2] > 10.0), ratio  # y, v (2^4 = 16 for RK4)


def test_rk4_matches_solve_ivp_into_the_end_stop():
    """The impact is non-smooth (the stop force switches on), so fixed-step RK4 loses its order
    for the period of the impact; the position stays within an encoder count and the pressures
    within 0.2 bar of the 100-bar swing, and after the impact the error is back to tens of Pa."""
    x0 = rest_state(BENCH, y=BENCH.half_stroke - 2e-3)
    ref = reference_solution(BENCH, x0, lambda t: 3.0, 0.05)
    got, plant = run_plant(BENCH, x0, lambda t: 3.0, 0.05)
    assert plant.end_stop_contact == 1
    assert np.ptp(ref[:, 2]) > 90e5
    assert np.max(np.abs(got[:, 0] - ref[:, 0])) < 1e-6      # m: one encoder count
    assert np.max(np.abs(got[:, 2:4] - ref[:, 2:4])) < 2e4   # Pa, during the impact
    assert np.max(np.abs(got[-20:, 2:4] - ref[-20:, 2:4])) < 500.0  # Pa, resting on the stop


def test_steady_velocity_equals_orifice_flow_over_area():
    # Horizontal axis, no friction: at steady velocity the load pressure is zero (p1 = p2) and by
    # symmetry p1 = (pP + pT)/2, so v = k C u G((pP - pT)/2) / S.
    params = with_changes(BENCH, gravity=0.0, static_force=0.0, coulomb_force=0.0, viscous=0.0)
    plant = Plant(params, rest_state(params, y=-0.07))
    u = 3.0
    for _ in range(300):  # the load pressure settles in ~150 ms
        plant.step(u)
    dp_land = 0.5 * (params.supply_pressure - params.tank_pressure)
    expected = params.valve_gain * u * orifice_flow_function(dp_land,
                                                             params.laminar_pressure_drop) / params.area
    assert abs(plant.v - expected) / expected < 1e-3
    assert abs(plant.p1 - plant.p2) < 0.05e5
    # with the same numbers through the rated flow: the valve passes the rated flow at 70 bar
    q_rated = params.valve_gain * params.rated_voltage * orifice_flow_function(
        0.5 * params.rated_pressure_drop, params.laminar_pressure_drop)
    assert abs(q_rated - params.rated_flow) / params.rated_flow < 1e-3


def test_steady_velocity_with_friction_matches_force_balance():
    # With viscous + dry friction, at steady velocity S (p1 - p2) = b v + F_dry(v) + M g.
    plant = Plant(BENCH, rest_state(BENCH, y=-0.07))
    for _ in range(300):
        plant.step(2.0)
    p = BENCH
    v = plant.v
    dry = (p.coulomb_force + (p.static_force - p.coulomb_force)
           * math.exp(-p.stribeck_coefficient * abs(v))) * math.tanh(v / p.tanh_velocity)
    load = p.area * (plant.p1 - plant.p2)
    assert abs(load - (p.viscous * v + dry + p.moving_mass * p.gravity)) < 2.0  # N, of ~170 N
    assert abs(plant.a) < 0.05


def test_pressures_stay_inside_tank_and_supply():
    plant = Plant(BENCH)
    lo, hi = BENCH.tank_pressure, BENCH.supply_pressure
    rng = np.random.default_rng(3)
    worst_low = worst_high = np.inf
    for k in range(1500):
        u = float(rng.uniform(-10, 10)) if k % 50 == 0 else plant.u
        plant.step(u)
        worst_low = min(worst_low, plant.p1 - lo, plant.p2 - lo)
        worst_high = min(worst_high, hi - plant.p1, hi - plant.p2)
    assert worst_low > 0.0 and worst_high > 0.0
    assert plant.pressure_clamps == 0  # the clamp never acted: the integration kept them inside


def test_force_balance_at_rest():
    plant = Plant(BENCH)
    for _ in range(200):
        plant.step(0.0)
    assert abs(plant.y) < 1e-12 and abs(plant.v) < 1e-12 and abs(plant.a) < 1e-9
    assert abs(BENCH.area * (plant.p1 - plant.p2) - BENCH.moving_mass * BENCH.gravity) < 1e-6
    # An external force on a closed valve compresses the oil: the hydraulic spring,
    # stiffness k_h = M omega_h^2 at mid stroke, so y = F / k_h after the oscillation dies out.
    plant.external_force = 500.0
    for _ in range(3000):
        plant.step(0.0)
    k_h = BENCH.moving_mass * hydraulic_natural_frequency(0.0, BENCH) ** 2
    assert abs(plant.y - 500.0 / k_h) / (500.0 / k_h) < 0.02
    assert abs(plant.v) < 1e-6


def test_end_stops_hold_the_load():
    plant = Plant(BENCH)
    for _ in range(400):
        plant.step(10.0)
    assert plant.end_stop_contact == 1
    # stiff stop: full pressure force (p1 ~ supply, p2 ~ tank) over 1e8 N/m is ~0.26 mm
    assert BENCH.half_stroke < plant.y < BENCH.half_stroke + 0.4e-3
    assert abs(plant.v) < 1e-6
    assert BENCH.tank_pressure <= plant.p2 < plant.p1 <= BENCH.supply_pressure
    for _ in range(600):
        plant.step(-10.0)
    assert plant.end_stop_contact == -1
    assert -BENCH.half_stroke - 0.4e-3 < plant.y < -BENCH.half_stroke
    assert all(math.isfinite(x) for x in plant.state)


def test_non_finite_command_centres_the_valve():
    plant = Plant(BENCH)
    plant.step(float("nan"))
    assert plant.u == 0.0 and abs(plant.v) < 1e-12
    plant.step(1e9)
    assert plant.u == BENCH.rated_voltage


def test_natural_frequency_and_substeps():
    w_mid = hydraulic_natural_frequency(0.0, BENCH)
    expected = math.sqrt(2 * BENCH.bulk_modulus * BENCH.area ** 2 / (BENCH.moving_mass * BENCH.v01))
    assert abs(w_mid - expected) < 1e-9 * expected
    assert hydraulic_natural_frequency(0.07, BENCH) > w_mid  # lowest at mid stroke
    n = choose_substeps(BENCH)
    h = BENCH.period / n
    rates = stiffness(BENCH)
    assert h * max(rates["oscillatory"].values()) <= 0.5
    assert h * max(rates["real"].values()) <= 1.5
    # The linearised frequency matches the model's own small oscillation (valve closed, load step).
    plant = Plant(with_changes(BENCH, static_force=0.0, coulomb_force=0.0, viscous=0.0))
    plant.external_force = 50.0
    ys = []
    for _ in range(30):
        plant.step(0.0, dt=1e-4)
        ys.append(plant.y)
    ys = np.array(ys) - np.mean(ys)
    crossings = np.nonzero(np.diff(np.sign(ys)))[0]
    period = 2 * np.mean(np.diff(crossings)) * 1e-4
    assert abs(2 * math.pi / period - w_mid) / w_mid < 0.05


def test_derivatives_is_the_stepper_rhs():
    x = np.array([0.01, 0.05, 120e5, 80e5])
    d = derivatives(0.0, x, 2.0, BENCH)
    assert d.shape == (4,)
    assert d[0] == 0.05
    vol1, vol2 = BENCH.chamber_volumes(0.01)
    q1 = BENCH.valve_gain * 2.0 * orifice_flow_function(BENCH.supply_pressure - 120e5,
                                                        BENCH.laminar_pressure_drop)
    assert abs(d[2] - BENCH.bulk_modulus * (q1 - BENCH.area * 0.05) / vol1) < 1e-6 * abs(d[2])


def write_variant(tmp_path, old, new):
    text = (load_bench_params.__globals__["DEFAULT_PATH"]).read_text()
    assert old in text
    path = tmp_path / "bench.toml"
    path.write_text(text.replace(old, new))
    return path


@pytest.mark.parametrize("old, new, key", [
    ("moving_mass = 5.9", "moving_mass = -5.9", "cylinder.moving_mass"),
    ("dead_volume_1 = 5.0e-5", "dead_volume_1 = 0.0", "cylinder.dead_volume_1"),
    ("dead_volume_2 = 5.0e-5", "dead_volume_2 = -1.0e-5", "cylinder.dead_volume_2"),
    ("tank_pressure = 1.0e5", "tank_pressure = 250.0e5", "hydraulics.supply_pressure"),
    ("rod_diameter = 0.030", "rod_diameter = 0.060", "cylinder.rod_diameter"),
    ("spool_model = \"static\"", "spool_model = \"magic\"", "valve.spool_model"),
])
def test_bad_bench_config_names_the_key(tmp_path, old, new, key):
    path = write_variant(tmp_path, old, new)
    with pytest.raises(ConfigError) as info:
        load_bench_params(path)
    assert info.value.key == key
    assert str(path) in str(info.value) and key in str(info.value)
    assert info.value.line is not None


def test_sensors():
    enc = Encoder(1e-6)
    assert enc.sample(1.23456789e-3) == pytest.approx(1.235e-3, abs=1e-12)
    ps = PressureSensor(0.0, 250e5, 1000.0, noise_std=0.0)
    assert ps.sample(123456.0) == 123000.0 and ps.sample(300e5) == 250e5 and ps.sample(-5.0) == 0.0
    noisy = PressureSensor(0.0, 250e5, 1000.0, noise_std=1e4, seed=5)
    samples = np.array([noisy.sample(100e5) for _ in range(4000)])
    assert abs(samples.std() - 1e4) < 600 and abs(samples.mean() - 100e5) < 800
    noisy.reset()
    assert noisy.sample(100e5) == samples[0]
    acc = Accelerometer(seed=2)
    errors = np.array([acc.sample(1.0) - 1.0 for _ in range(2000)])
    assert abs(acc.offset) <= 0.02 * 981.0
    assert abs(errors.mean() - acc.offset) < 0.05
    # the paper's point: the accelerometer's error is of the order of the test accelerations
    offsets = [abs(Accelerometer(seed=s).offset) for s in range(50)]
    assert np.median(offsets) > 2.0  # m/s^2; test 2 peaks at 2 m/s^2


def test_long_or_split_steps_keep_the_substep_and_the_solution():
    """A late cycle (dt = 23 ms in one call) must integrate like 23 nominal periods, and a period
    split in pieces like one period: the substep never exceeds the nominal one."""
    a, b, c = Plant(BENCH), Plant(BENCH), Plant(BENCH)
    for _ in range(23):
        a.step(2.0)
    b.step(2.0, dt=0.023)
    for _ in range(23):
        c.step(2.0, dt=0.0004)
        c.step(2.0, dt=0.0006)
    # same substep: the same numbers up to rounding
    assert abs(b.y - a.y) < 1e-12 and abs(b.p1 - a.p1) < 1e-3 and abs(b.t - a.t) < 1e-12
    # other (shorter) substeps: equal within RK4's truncation error (~1e-8 m, see above)
    assert abs(c.y - a.y) < 1e-7 and abs(c.p1 - a.p1) < 100.0 and abs(c.t - a.t) < 1e-12
    t_before, y_before = a.t, a.y
    a.step(2.0, dt=0.0)
    assert a.t == t_before and a.y == y_before  # dt <= 0 does nothing
