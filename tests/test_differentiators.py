"""Accuracy of every differentiator against analytic derivatives, and how it scales with dt.

Signal: f(t) = cos(w t), w = 0.6 pi (Table I's). Errors are max |estimate - analytic| after the
start-up transient, compared at the instant of the returned state (t_k + lead). The exponent p of
e ~ dt^p is measured from dt = 1 ms and dt = 0.25 ms.

What the theory gives, and what is asserted:
* Explicit Euler is a first-order method: at the sample instants every estimate carries an O(dt)
  time shift, so every derivative's error goes as dt^1 (Levant's dt^(n-i+1) for i = n; for i < n
  the Euler shift dominates).
* Once that half-step shift is removed, 2OD's f' error goes as dt^2 = dt^(n-i+1), Levant's bound.
* A cascade's second block differentiates the first block's chattering estimate, a noise of size
  eps ~ dt; a super-twisting block's error under noise eps is ~ eps^(1/2): dt^(1/2).
* N1OD/N2OD with dynamic gains near 0 are linear filters: their errors tend to the continuous-time
  filter errors (|f''|/K0 for N1OD's f', |f'''|/K1 for N2OD's f''), and the difference goes as dt.
"""
import math

import numpy as np
import pytest

from hil.differentiators import differentiate, make

W = 0.6 * math.pi


def _truth(i, t):
    return [np.cos(W * t), -W * np.sin(W * t), -W ** 2 * np.cos(W * t), W ** 3 * np.sin(W * t),
            W ** 4 * np.cos(W * t), -W ** 5 * np.sin(W * t)][i]


def max_errors(name, dt, duration=6.0, transient=2.5, shift=0.0, **gains):
    """Max error of every derivative estimate, compared at t_k + lead + shift * dt."""
    t = np.arange(int(round(duration / dt))) * dt
    d = make(name, dt, **gains)
    est = differentiate(d, np.cos(W * t))
    at = t + d.lead + shift * dt
    m = t >= transient
    return [float(np.max(np.abs(est[m, i] - _truth(i, at[m])))) for i in range(1, est.shape[1])]


def exponent(e_coarse, e_fine, ratio=4.0):
    return math.log(e_coarse / e_fine) / math.log(ratio)


DT_COARSE, DT_FINE = 1e-3, 2.5e-4

FIRST_ORDER_CASES = [
    ("st", {"C": W ** 2}),
    ("2od", {"C": W ** 3}),
    ("2od", {"C": W ** 3, "output": "rate"}),
    ("levant", {"order": 1, "C": W ** 2}),
    ("levant", {"order": 3, "C": 10 * W ** 4}),
    ("levant", {"order": 4, "C": 10 * W ** 5}),
]


@pytest.mark.parametrize("name,gains", FIRST_ORDER_CASES,
                         ids=[f"{n}-{g.get('order', '')}{g.get('output', '')}"
                              for n, g in FIRST_ORDER_CASES])
def test_levant_family_error_is_first_order_in_dt(name, gains):
    coarse = max_errors(name, DT_COARSE, **gains)
    fine = max_errors(name, DT_FINE, **gains)
    for i, (a, b) in enumerate(zip(coarse, fine), start=1):
        assert b < a, f"derivative {i}: error did not shrink ({a:.3g} -> {b:.3g})"
        assert 0.85 < exponent(a, b) < 1.2, f"derivative {i}: {a:.3g} -> {b:.3g}"


def test_levant_order_5_lower_derivatives_first_order_in_dt():
    coarse = max_errors("levant", DT_COARSE, order=5, C=10 * W ** 6)
    fine = max_errors("levant", DT_FINE, order=5, C=10 * W ** 6)
    for i in range(4):
        assert 0.85 < exponent(coarse[i], fine[i]) < 1.2, (i + 1, coarse[i], fine[i])
    assert fine[4] < coarse[4]  # the 5th derivative still converges, more slowly (p ~ 0.65)


def test_2od_first_derivative_is_second_order_once_the_euler_shift_is_removed():
    # z_1 after the step behaves as f'(t_k + 1.5 dt): half a step past the returned instant.
    coarse = max_errors("2od", DT_COARSE, shift=0.5, C=W ** 3)[0]
    fine = max_errors("2od", DT_FINE, shift=0.5, C=W ** 3)[0]
    assert 1.8 < exponent(coarse, fine) < 2.2
    assert fine < 5e-6


def test_2od_at_dt_1e4_first_derivative_error_is_the_half_step():
    e1, e2 = max_errors("2od", 1e-4, duration=5.0, C=W ** 3)
    assert e1 == pytest.approx(W ** 2 * 1e-4 / 2, rel=0.02)  # |f''|max dt / 2 = 1.78e-4
    assert e2 < 4e-3


def test_st_cascade_second_derivative_goes_as_square_root_of_dt():
    coarse = max_errors("st-cascade", DT_COARSE, C=W ** 2, C2=W ** 3)
    fine = max_errors("st-cascade", DT_FINE, C=W ** 2, C2=W ** 3)
    assert 0.85 < exponent(coarse[0], fine[0]) < 1.2
    assert 0.35 < exponent(coarse[1], fine[1]) < 0.7


def test_n2od_first_order_in_dt_and_second_derivative_at_the_linear_filter_floor():
    coarse = max_errors("n2od", DT_COARSE, k0=500, k1=800)
    fine = max_errors("n2od", DT_FINE, k0=500, k1=800)
    assert 0.9 < exponent(coarse[0], fine[0]) < 1.1
    floor = W ** 3 / math.hypot(W, 800.0)  # |f'''| / K1 of the continuous-time linear part
    assert coarse[1] == pytest.approx(floor, rel=0.05)
    assert fine[1] == pytest.approx(floor, rel=0.05)


def test_n1od_error_tends_to_the_linear_filter_floor_as_dt():
    floor = W ** 2 / math.hypot(W, 500.0)  # |f''| / K0: dynamic gains from 0 barely grow
    coarse = max_errors("n1od", DT_COARSE, k0=500)[0]
    fine = max_errors("n1od", DT_FINE, k0=500)[0]
    assert fine > floor and coarse > fine
    assert 0.85 < exponent(coarse - floor, fine - floor) < 1.2


def test_n1od_with_initial_gains_is_first_order_in_dt():
    gains = {"k0": 50.0, "lambda_init": (1.5 * W, 1.1 * W ** 2)}
    coarse = max_errors("n1od", DT_COARSE, **gains)[0]
    fine = max_errors("n1od", DT_FINE, **gains)[0]
    assert 0.85 < exponent(coarse, fine) < 1.2


def test_implicit_super_twisting_is_more_accurate_than_explicit_at_1ms():
    explicit = max_errors("st", 1e-3, C=W ** 2)[0]
    implicit = max_errors("st", 1e-3, C=W ** 2, discretization="implicit")[0]
    assert implicit < explicit / 5  # measured: 7 times
    # Its remaining error is the half-step of the backward difference: |f''| dt / 2.
    assert implicit == pytest.approx(W ** 2 * 1e-3 / 2, rel=0.02)


def test_implicit_super_twisting_does_not_chatter_on_a_constant():
    d = make("st", 1e-3, lambdas=(5.0, 4.0), discretization="implicit")
    out = [d.step(0.3) for _ in range(2000)]
    assert out[-1][0] == 0.3 and abs(out[-1][1]) < 1e-12
    explicit = make("st", 1e-3, lambdas=(5.0, 4.0))
    d = make("st", 1e-3, lambdas=(5.0, 4.0), discretization="implicit")
    e_tail, i_tail = [], []
    for k in range(3000):
        f = 0.3 + 0.5 * k * 1e-3  # ramp: exact derivative 0.5
        e_tail.append(explicit.step(f)[1])
        i_tail.append(d.step(f)[1])
    assert np.ptp(i_tail[-500:]) < 1e-9  # no numerical chattering
    assert np.ptp(e_tail[-500:]) > 1e-3  # the explicit one chatters around 0.5
    assert i_tail[-1] == pytest.approx(0.5, abs=1e-9)


@pytest.mark.parametrize("order,factor", [(2, 3.0), (3, 10.0)])
def test_implicit_levant_top_derivative_is_more_accurate_than_explicit_at_1ms(order, factor):
    C = (1.0 if order == 2 else 10.0) * W ** (order + 1)
    explicit = max_errors("levant", 1e-3, order=order, C=C)
    implicit = max_errors("levant", 1e-3, order=order, C=C, discretization="implicit")
    assert implicit[-1] < explicit[-1] / factor  # measured: 3.6 (n = 2) and 17 (n = 3) times
    for i in range(order - 1):  # lower derivatives: the same O(dt) half step for both
        assert implicit[i] == pytest.approx(explicit[i], rel=0.1)


def test_implicit_2od_is_exact_without_chattering_on_a_parabola():
    a = 0.8  # f = a t^2 / 2, whose second derivative is a and third is 0
    dt = 1e-3
    implicit = make("2od", dt, lambdas=(6.0, 5.0, 4.0), discretization="implicit")
    explicit = make("2od", dt, lambdas=(6.0, 5.0, 4.0))
    i_tail, e_tail = [], []
    for k in range(6000):
        f = 0.5 * a * (k * dt) ** 2
        i_tail.append(implicit.step(f))
        e_tail.append(explicit.step(f))
    i_tail, e_tail = np.array(i_tail[-1000:]), np.array(e_tail[-1000:])
    t = np.arange(5000, 6000) * dt
    assert np.max(np.abs(i_tail[:, 2] - a)) < 1e-6
    # z1 is the backward difference: exactly f' half a step back, as for implicit ST
    assert np.max(np.abs(i_tail[:, 1] - a * (t - dt / 2))) < 1e-9
    assert np.ptp(e_tail[:, 2]) > 1e-3  # the explicit one chatters
