"""The registry, the online/offline API, the gain tables, the gain policies and bad input."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.differentiators import (LEVANT_RECURSIVE_CONSTANTS, REGISTRY, DifferentiatorError,
                                 NonFiniteSampleError, available, differentiate, levant_gains,
                                 make)
from hil.differentiators.cascade import Cascade
from hil.errors import UserInputError

EXAMPLES = {
    "st": {"lambdas": (3.0, 4.0)},
    "levant": {"order": 3, "C": 5.0},
    "2od": {"lambdas": (18.0, 15.0, 8.0)},
    "n1od": {"k0": 50.0},
    "n2od": {"k0": 25.0, "k1": 35.0},
    "st-cascade": {"C": 2.0},
    "n1od-cascade": {"k0": 40.0},
}


def test_registry_lists_every_algorithm():
    assert set(available()) == set(EXAMPLES) == set(REGISTRY)


# --- gain tables, pinned -------------------------------------------------------------------

def test_levant_recursive_constants_are_pinned():
    assert LEVANT_RECURSIVE_CONSTANTS == (1.1, 1.5, 2.0, 3.0, 5.0, 8.0)


def test_rule_3_gains_for_orders_1_and_2():
    C = 9.0
    assert levant_gains(1, C) == pytest.approx((1.5 * 3.0, 1.1 * 9.0))
    assert levant_gains(2, C) == pytest.approx((2.0 * 9.0 ** (1 / 3), 1.5 * 3.0, 1.1 * 9.0))
    # The non-recursive form's table (n = 2: 2, 2.12, 1.1) is NOT what the recursive form uses.
    assert levant_gains(2, 1.0) != pytest.approx((2.0, 2.12, 1.1))
    assert levant_gains(5, 1.0) == pytest.approx((8.0, 5.0, 3.0, 2.0, 1.5, 1.1))


def test_make_with_C_uses_rule_3():
    d = make("2od", 1e-3, C=8.0)
    assert d.lambdas == pytest.approx((2.0 * 2.0, 1.5 * math.sqrt(8.0), 8.8))
    assert make("st", 1e-3, C=4.0).lambdas == pytest.approx((3.0, 4.4))
    assert make("levant", 1e-3, order=4, C=1.0).lambdas == pytest.approx((5.0, 3.0, 2.0, 1.5, 1.1))


def test_explicit_gains_are_kept():
    d = make("2od", 1e-3, lambdas=(18, 15, 8))
    assert d.gains == {"lambda_0": 18.0, "lambda_1": 15.0, "lambda_2": 8.0}
    n = make("n2od", 1e-3, k0=25, k1=35, lambda_init=(1.0, 2.0, 3.0))
    assert n.gains == {"k0": 25.0, "k1": 35.0, "lambda0_hat": 1.0, "lambda1_hat": 2.0,
                       "lambda2_hat": 3.0}


# --- online == offline -----------------------------------------------------------------------

@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_differentiate_equals_stepping_bitwise(name):
    dt = 1e-3
    t = np.arange(3000) * dt
    signal = np.sin(2.0 * t) + 0.01 * np.random.default_rng(1).normal(size=t.size)
    offline = differentiate(name, signal, dt, **EXAMPLES[name])
    d = make(name, dt, **EXAMPLES[name])
    online = np.array([d.step(float(f)) for f in signal])
    assert offline.shape == (t.size, d.order + 1)
    assert np.array_equal(offline, online)
    # With a progress callback, the numbers are the same and every sample is counted.
    counted = []
    again = differentiate(make(name, dt, **EXAMPLES[name]), signal, progress=counted.append)
    assert np.array_equal(again, offline) and sum(counted) == t.size


@settings(max_examples=25, deadline=None)
@given(samples=st.lists(st.floats(-1e3, 1e3), min_size=1, max_size=200),
       k0=st.floats(0.1, 1e3), k1=st.floats(0.1, 1e3),
       l0=st.floats(0.0, 50.0), l1=st.floats(0.0, 50.0), l2=st.floats(0.0, 50.0))
def test_differentiate_equals_stepping_for_any_signal_and_gains(samples, k0, k1, l0, l1, l2):
    for name, gains in (("n2od", {"k0": k0, "k1": k1, "lambda_init": (l0, l1, l2)}),
                        ("2od", {"lambdas": (l0, l1, l2)})):
        d = make(name, 1e-3, **gains)
        online = np.array([d.step(f) for f in samples])
        offline = differentiate(name, samples, 1e-3, **gains)
        assert np.array_equal(online, offline, equal_nan=True)


def test_step_accepts_numpy_floats_with_the_same_numbers():
    a = make("n2od", 1e-3, k0=25, k1=35)
    b = make("n2od", 1e-3, k0=25, k1=35)
    for f in np.linspace(0.0, 1.0, 50):
        assert a.step(f) == b.step(float(f))


def test_reset_starts_again_and_accepts_initial_estimates():
    d = make("n2od", 1e-3, k0=25, k1=35, lambda_init=(1.0, 2.0, 0.5))
    first = [d.step(math.sin(k * 1e-3)) for k in range(500)]
    assert d.gains["lambda1_hat"] != 2.0
    d.reset()
    assert d.gains["lambda0_hat"] == 1.0 and d.gains["lambda1_hat"] == 2.0
    again = [d.step(math.sin(k * 1e-3)) for k in range(500)]
    assert again == first
    d.reset(0.5, 1.0, 0.0)
    assert d.estimates == (0.5, 1.0, 0.0)
    with pytest.raises(DifferentiatorError, match="no value or 3 values"):
        d.reset(1.0)


def test_first_sample_initialises_the_signal_estimate():
    for name, gains in EXAMPLES.items():
        d = make(name, 1e-3, **gains)
        out = d.step(2.5)
        assert out[0] == 2.5, name  # z0(0) = f(0): no step at all on the first sample
        assert all(x == 0.0 for x in out[1:]), name


def test_output_choice_of_n2od():
    rate = make("n2od", 1e-3, k0=25, k1=35)
    state = make("n2od", 1e-3, k0=25, k1=35, output="state")
    for k in range(200):
        f = math.sin(k * 1e-3)
        z0_before, z1_before = state.z0, state.z1
        a, b = rate.step(f), state.step(f)
        assert a[0] == b[0] and a[2] == b[2]
        assert b[1] == state.z1
        assert a[1] == pytest.approx((state.z0 - z0_before) / 1e-3, rel=1e-9, abs=1e-12)
        assert a[2] == pytest.approx((state.z1 - z1_before) / 1e-3, rel=1e-6, abs=1e-9)


def test_levant_generic_loop_matches_unrolled_orders_1_and_2():
    from hil.differentiators.levant import Levant
    for order, gains in ((1, (3.0, 4.0)), (2, (18.0, 15.0, 8.0))):
        for output in ("state", "rate"):
            generic = Levant(1e-3, order=order, lambdas=gains, output=output)
            fast = make("levant", 1e-3, order=order, lambdas=gains, output=output)
            assert type(fast) is not Levant
            for k in range(1000):
                f = math.cos(3.0 * k * 1e-3)
                assert generic.step(f) == pytest.approx(fast.step(f), rel=1e-12, abs=1e-12)


def test_implicit_step_solves_the_implicit_euler_equations():
    dt, l0, l1 = 1e-3, 5.0, 4.0
    d = make("st", dt, lambdas=(l0, l1), discretization="implicit")
    assert d.lead == 0.0
    d.step(0.0)
    for k in range(1, 400):
        z0, z1 = d.z0, d.z1
        f = math.sin(5.0 * k * dt) + 0.3 * (k % 7 == 0)
        new0, new1 = d.step(f)
        sigma = new0 - f
        if sigma != 0.0:
            sgn = math.copysign(1.0, sigma)
            assert new1 == pytest.approx(z1 - dt * l1 * sgn, abs=1e-12)
        else:  # inside the band: the set-valued sign takes a value in [-1, 1]
            sgn = (z1 - new1) / (dt * l1)
            assert -1.0 - 1e-12 <= sgn <= 1.0 + 1e-12
        rhs = z0 + dt * (-l0 * math.sqrt(abs(sigma)) * sgn + new1)
        assert new0 == pytest.approx(rhs, abs=1e-12)


@pytest.mark.parametrize("order", [2, 3, 4, 5])
def test_implicit_levant_solves_the_implicit_euler_equations(order):
    rng = np.random.default_rng(order)
    dt = 1e-2  # large steps and a jumpy signal: sliding variables far from rounding level
    lambdas = tuple(rng.uniform(1.0, 10.0, order + 1))
    d = make("levant", dt, order=order, lambdas=lambdas, discretization="implicit")
    assert d.lead == 0.0
    d.step(0.0)
    for k in range(600):
        old = list(d.z)
        if k % 3:
            f = float(rng.uniform(-1.0, 1.0))
        else:  # the sample the state predicts (rho = 0): inside the band, every s_i = 0
            f = sum(dt ** i * z for i, z in enumerate(old))
        d.step(f)
        new = d.z
        if k % 3 == 0:
            assert new[0] == pytest.approx(f, abs=1e-15)
            for i in range(order):  # s_i = 0, so v_i = z_{i+1}(new)
                assert new[i] == pytest.approx(old[i] + dt * new[i + 1], abs=1e-12)
            sgn = (old[order] - new[order]) / (dt * lambdas[order])
            assert -1.0 <= sgn <= 1.0
            continue
        s = new[0] - f
        assert abs(s) > 1e-6  # far from the band: the check below is well conditioned
        for i in range(order):  # z_i(new) = z_i + dt v_i(new), level by level
            v = -lambdas[i] * math.copysign(abs(s) ** ((order - i) / (order - i + 1)), s) \
                + new[i + 1]
            assert new[i] == pytest.approx(old[i] + dt * v, abs=1e-12)
            s = new[i + 1] - v
        sgn = (old[order] - new[order]) / (dt * lambdas[order])
        assert sgn == pytest.approx(math.copysign(1.0, s), abs=1e-12)


def test_cascade_feeds_the_previous_first_derivative_estimate():
    c = make("st-cascade", 1e-3, lambdas=(3.0, 4.0), lambdas2=(5.0, 6.0))
    assert isinstance(c, Cascade)
    assert c.second.lambdas == (5.0, 6.0)
    first = make("st", 1e-3, lambdas=(3.0, 4.0))
    second = make("st", 1e-3, lambdas=(5.0, 6.0))
    previous = 0.0
    for k in range(300):
        f = math.sin(k * 1e-3)
        out = c.step(f)
        z0, z1 = first.step(f)
        d2 = second.step(previous)[1]
        previous = z1
        assert out == (z0, z1, d2)


# --- dynamic-gain policies ---------------------------------------------------------------------

def test_n1od_dynamic_gain_laws_follow_eq_9_as_corrected():
    dt = 1e-3
    d = make("n1od", dt, k0=5.0)
    d.step(0.0)
    l0, l1 = d.gains["lambda0_hat"], d.gains["lambda1_hat"]
    z0 = d.z0
    d.step(0.2)
    s0 = z0 - 0.2
    assert d.gains["lambda0_hat"] == pytest.approx(l0 + dt * abs(s0) ** 1.5)
    assert d.gains["lambda1_hat"] == pytest.approx(l1 + dt * abs(s0))


def test_n2od_dynamic_gain_laws_follow_eq_31():
    dt = 1e-3
    d = make("n2od", dt, k0=5.0, k1=7.0, lambda_init=(0.5, 0.25, 0.125))
    for k in range(50):
        d.step(math.sin(20 * k * dt))
    z0, z1, w = d.z0, d.z1, d.w
    g = d.gains
    f = 0.7
    s0 = z0 - f
    v0 = -g["lambda0_hat"] * math.copysign(abs(s0) ** (2 / 3), s0) - 5.0 * s0 + z1
    s1 = z1 - v0
    v1 = -g["lambda1_hat"] * math.copysign(abs(s1) ** 0.5, s1) - g["lambda2_hat"] * w - 7.0 * s1
    out = d.step(f)
    assert out == pytest.approx((z0 + dt * v0, v0, v1), rel=1e-12)
    assert d.z1 == pytest.approx(z1 + dt * v1, rel=1e-12)
    assert d.gains["lambda0_hat"] == pytest.approx(g["lambda0_hat"] + dt * abs(s0) ** (5 / 3))
    assert d.gains["lambda1_hat"] == pytest.approx(g["lambda1_hat"] + dt * abs(s1) ** 1.5)
    assert d.gains["lambda2_hat"] == pytest.approx(g["lambda2_hat"] + dt * s1 * w)
    assert d.w == pytest.approx(w + dt * math.copysign(1.0, s1))


def test_reset_period_puts_the_dynamic_gains_back():
    d = make("n2od", 1e-3, k0=5.0, k1=4.0, lambda_init=(0.1, 0.2, 0.0), reset_period=0.1)
    seen = []
    for k in range(350):
        d.step(math.sin(30 * k * 1e-3))
        seen.append(d.gains["lambda1_hat"])
    assert d.n_gain_resets == 3
    assert seen[99] == 0.2 and seen[199] == 0.2 and seen[299] == 0.2
    assert seen[98] > 0.2


def test_lambda_max_caps_the_dynamic_gains():
    d = make("n1od", 1e-3, k0=1.0, lambda_max=0.05)
    for k in range(3000):
        d.step(math.sin(20 * k * 1e-3))
    assert d.gains["lambda1_hat"] == 0.05
    free = make("n1od", 1e-3, k0=1.0)
    for k in range(3000):
        free.step(math.sin(20 * k * 1e-3))
    assert free.gains["lambda1_hat"] > 0.05
    with pytest.raises(DifferentiatorError, match="above lambda_max"):
        make("n1od", 1e-3, k0=1.0, lambda_init=(0.1, 0.0), lambda_max=0.05)


# --- bad input ---------------------------------------------------------------------------------

@pytest.mark.parametrize("name,kwargs,message", [
    ("nope", {}, "unknown differentiator 'nope'; available: st, levant"),
    ("2od", {"lambdas": (1, 2, 3), "order": 3}, "2od has order 2 only, got order=3"),
    ("n2od", {"k0": 1.0, "k1": 1.0, "order": 1}, "n2od has order 2 only"),
    ("levant", {"order": 6, "C": 1.0}, "order must be an integer 1..5, got 6"),
    ("levant", {"order": 0, "C": 1.0}, "order must be an integer 1..5, got 0"),
    ("2od", {"lambdas": (1.0, -2.0, 3.0)}, r"gain lambdas\[1\] must be finite and >= 0"),
    ("2od", {"lambdas": (1.0, 2.0)}, "lambdas must have 3 values"),
    ("2od", {}, "give exactly one of lambdas"),
    ("2od", {"lambdas": (1, 2, 3), "C": 1.0}, "give exactly one of lambdas"),
    ("st", {"C": -1.0}, "gain C must be finite and > 0"),
    ("n2od", {"k0": -1.0, "k1": 1.0}, "gain k0 must be finite and > 0"),
    ("n2od", {"k0": 1.0}, "missing gain"),
    ("n2od", {"k0": 1.0, "k1": float("nan")}, "gain k1 must be finite"),
    ("n2od", {"k0": 1.0, "k1": 1.0, "lambda_init": (0, -1, 0)}, r"lambda_init\[1\]"),
    ("n2od", {"k0": 1.0, "k1": 1.0, "reset_period": 0.0}, "reset_period must be finite and > 0"),
    ("n1od", {"k0": 1.0, "lambdas": (1, 2)}, "unknown keyword.*lambdas.*accepted: k0"),
    ("n2od", {"k0": 1.0, "k1": 1.0, "discretization": "implicit"}, "unknown keyword"),
    ("st", {"C": 1.0, "discretization": "magic"}, "discretization must be one of"),
    ("st", {"C": 1.0, "output": "both"}, "output must be one of state, rate"),
])
def test_bad_settings_are_rejected_with_a_clear_message(name, kwargs, message):
    with pytest.raises(DifferentiatorError, match=message):
        make(name, 1e-3, **kwargs)


@pytest.mark.parametrize("dt", [0.0, -1e-3, float("nan"), float("inf"), "fast"])
def test_bad_dt_is_rejected(dt):
    with pytest.raises(DifferentiatorError, match="dt must be"):
        make("n2od", dt, k0=1.0, k1=1.0)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_samples_are_rejected_and_leave_the_state_alone(bad):
    for name, gains in EXAMPLES.items():
        d = make(name, 1e-3, **gains)
        d.step(1.0)
        before = d.estimates
        with pytest.raises(NonFiniteSampleError, match="must be finite"):
            d.step(bad)
        assert d.estimates == before, name


def test_differentiate_names_the_bad_sample():
    signal = [0.0, 1.0, 2.0, float("nan"), 4.0]
    with pytest.raises(NonFiniteSampleError, match="signal sample 3 is nan"):
        differentiate("2od", signal, 1e-3, C=1.0)
    with pytest.raises(DifferentiatorError, match="needs dt"):
        differentiate("2od", [1.0, 2.0], C=1.0)
    with pytest.raises(DifferentiatorError, match="1-D"):
        differentiate("2od", np.zeros((3, 2)), 1e-3, C=1.0)


def test_errors_are_user_input_errors_for_the_cli():
    assert issubclass(DifferentiatorError, UserInputError)
    assert issubclass(NonFiniteSampleError, UserInputError)
