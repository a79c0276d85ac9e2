"""The paper's dynamic-gain differentiators: N1OD (eq. 6-9) and N2OD (eq. 29-31).

N1OD, 1st order, sigma_0 = z_0 - f::

    dz_0/dt = v_0 = -lambda0_hat |sigma_0|^(1/2) sign(sigma_0) - K0 sigma_0 + z_1
    dz_1/dt = v_1 = -lambda1_hat sign(sigma_0)
    d lambda0_hat/dt = |sigma_0|^(1/2) sign(sigma_0) sigma_0 = |sigma_0|^(3/2)
    d lambda1_hat/dt = |sigma_0|

Eq. (9) as printed has lambda_0 where sigma_0 is meant (it would make the gain law depend on
itself); we read it as above, which is also what the proof needs (the gains may only grow).

N2OD, 2nd order, s_0 = z_0 - f, s_1 = z_1 - v_0, w = integral of sign(s_1) dt::

    dz_0/dt = v_0 = -lambda0_hat |s_0|^(2/3) sign(s_0) - K0 s_0 + z_1
    dz_1/dt = v_1 = -lambda1_hat |s_1|^(1/2) sign(s_1) - lambda2_hat w - K1 s_1
    dw/dt = sign(s_1)
    d lambda0_hat/dt = |s_0|^(2/3) sign(s_0) s_0 = |s_0|^(5/3)
    d lambda1_hat/dt = |s_1|^(1/2) sign(s_1) s_1 = |s_1|^(3/2)
    d lambda2_hat/dt = s_1 w

Outputs (default ``output="rate"``, the paper's "z_i = v_{i-1} are the outputs"): N1OD returns
(z_0, v_0), N2OD (z_0, v_0, v_1). The rates are the right estimates here, not the states: with
the dynamic gains near zero only the linear terms act, z_0 then follows f with an error of order
f'''/(K0 K1) (so v_0 = dz_0/dt is a good f'), while z_1 is v_0 low-passed at K1 rad/s (a lag of
1/K1 s: 24 times the paper's Table I error at K1 = 800). N2OD has no z_2 state, so f'' is
v_1 = dz_1/dt in both modes. ``output="state"`` returns (z_0, z_1) and (z_0, z_1, v_1).
A rate is the change of a state over the step divided by dt: it belongs to t_k + dt/2.

Explicit Euler, one step from the state at t_k with f = f(t_k) (the C firmware mirrors it):

    N1OD: sigma_0 = z_0 - f; r = |sigma_0|^(1/2);
          v_0 = -lambda0_hat copysign(r, sigma_0) - K0 sigma_0 + z_1;  v_1 = -lambda1_hat sign(sigma_0)
          z_0 += dt v_0; z_1 += dt v_1
          lambda0_hat += dt r |sigma_0|; lambda1_hat += dt |sigma_0|
    N2OD: s_0 = z_0 - f; a = |s_0|^(2/3)
          v_0 = -lambda0_hat copysign(a, s_0) - K0 s_0 + z_1
          s_1 = z_1 - v_0; r = |s_1|^(1/2)
          v_1 = -lambda1_hat copysign(r, s_1) - lambda2_hat w - K1 s_1
          z_0 += dt v_0; z_1 += dt v_1
          lambda0_hat += dt a |s_0|; lambda1_hat += dt r |s_1|; lambda2_hat += dt s_1 w
          w += dt sign(s_1)          (every right-hand side uses the values at t_k)
    then the gain policy (below), and return (z_0, v_0[, v_1]): z_0 at t_k + dt, rates at t_k + dt/2.

The paper remarks that lambda0_hat and lambda1_hat only grow and must be reset after some time.
Two options implement it: ``reset_period`` (s) puts every dynamic gain back to its initial value
each time that much time has been stepped; ``lambda_max`` clamps each dynamic gain to
[-lambda_max, lambda_max] (lambda2_hat may be negative). Both are off by default, as in the paper.
"""
from __future__ import annotations

import math
from typing import Sequence

from hil.differentiators.base import (Differentiator, DifferentiatorError, check_gain,
                                      check_gain_vector, check_output, initial_vector,
                                      sample_error)

_copysign = math.copysign
_sqrt = math.sqrt


class DynamicGains(Differentiator):
    """Shared part of N1OD and N2OD: the dynamic gains, their initial values and reset policy."""

    n_dynamic = 0

    def __init__(self, dt: float, lambda_init: Sequence[float] | None,
                 reset_period: float | None, lambda_max: float | Sequence[float] | None,
                 output: str):
        super().__init__(dt)
        self.output = output
        self._rates = check_output(output, self.name)
        n = self.n_dynamic
        self.lambda_init = (check_gain_vector("lambda_init", lambda_init, n)
                            if lambda_init is not None else (0.0,) * n)
        if reset_period is None:
            self.reset_period = None
            self._reset_steps = 0
        else:
            self.reset_period = check_gain("reset_period", reset_period, positive=True)
            self._reset_steps = max(1, round(self.reset_period / self.dt))
        if lambda_max is None:
            self.lambda_max = None
        elif isinstance(lambda_max, (int, float)):
            self.lambda_max = (check_gain("lambda_max", lambda_max, positive=True),) * n
        else:
            self.lambda_max = check_gain_vector("lambda_max", lambda_max, n, positive=True)
        for i, (l0, cap) in enumerate(zip(self.lambda_init, self.lambda_max or ())):
            if l0 > cap:
                raise DifferentiatorError(
                    f"lambda_init[{i}] = {l0} is above lambda_max[{i}] = {cap}")
        self._guarded = self.reset_period is not None or self.lambda_max is not None
        self.n_gain_resets = 0

    @property
    def estimates(self) -> tuple[float, ...]:
        return self._out


    def _policy_settings(self) -> dict:
        return {"output": self.output, "lambda_init": list(self.lambda_init),
                "reset_period": self.reset_period,
                "lambda_max": None if self.lambda_max is None else list(self.lambda_max)}


class N1OD(DynamicGains):
    """New 1st-order differentiator with dynamic gains (eq. 6-9, typo of eq. 9 corrected).

    Args:
        dt: sampling period (s).
        k0: linear gain K0 (1/s), > 0.
        lambda_init: initial dynamic gains (lambda0_hat(0), lambda1_hat(0)), >= 0; default (0, 0).
        reset_period: if set, every dynamic gain returns to its initial value every that many s.
        lambda_max: if set, a cap on every dynamic gain (one number or one per gain).
        output: "rate" ((z_0, v_0), default) or "state" ((z_0, z_1)).
    """

    name = "n1od"
    order = 1
    n_dynamic = 2

    def __init__(self, dt: float, k0: float, lambda_init: Sequence[float] | None = None,
                 reset_period: float | None = None,
                 lambda_max: float | Sequence[float] | None = None, output: str = "rate"):
        super().__init__(dt, lambda_init, reset_period, lambda_max, output)
        self.k0 = check_gain("k0", k0, positive=True)
        self.reset()

    def reset(self, *initial: float) -> None:
        values = initial_vector(initial, 1, self.name)
        self._fresh = values is None
        self.z0, self.z1 = values if values is not None else (0.0, 0.0)
        self.lambda0, self.lambda1 = self.lambda_init
        self._countdown = self._reset_steps
        self._out = (self.z0, self.z1)

    @property
    def gains(self) -> dict[str, float]:
        return {"k0": self.k0, "lambda0_hat": self.lambda0, "lambda1_hat": self.lambda1}

    def settings(self) -> dict:
        return {"name": self.name, "order": 1, "dt": self.dt, "k0": self.k0,
                **self._policy_settings()}

    def _apply_policy(self) -> None:
        if self._reset_steps:
            self._countdown -= 1
            if not self._countdown:
                self._countdown = self._reset_steps
                self.lambda0, self.lambda1 = self.lambda_init
                self.n_gain_resets += 1
        caps = self.lambda_max
        if caps is not None:
            if self.lambda0 > caps[0]:
                self.lambda0 = caps[0]
            if self.lambda1 > caps[1]:
                self.lambda1 = caps[1]

    def step(self, f: float) -> tuple[float, float]:
        if f - f != 0.0:
            raise sample_error(f)
        if self._fresh:
            self.z0 = f
            self._fresh = False
        dt = self.dt
        z1 = self.z1
        s0 = self.z0 - f
        a0 = abs(s0)
        r = _sqrt(a0)
        v0 = -self.lambda0 * _copysign(r, s0) - self.k0 * s0 + z1
        z0 = self.z0 + dt * v0
        z1 -= dt * self.lambda1 * (1.0 if s0 > 0.0 else -1.0 if s0 < 0.0 else 0.0)
        self.lambda0 += dt * r * a0
        self.lambda1 += dt * a0
        self.z0 = z0
        self.z1 = z1
        if self._guarded:
            self._apply_policy()
        self._out = out = (z0, v0) if self._rates else (z0, z1)
        return out


class N2OD(DynamicGains):
    """New 2nd-order differentiator with dynamic gains (eq. 29-31).

    Args:
        dt: sampling period (s).
        k0: linear gain K0 (1/s), > 0.
        k1: linear gain K1 (1/s), > 0.
        lambda_init: initial dynamic gains (lambda0_hat(0), lambda1_hat(0), lambda2_hat(0)), >= 0;
            default (0, 0, 0) as in the paper. In closed loop, starting near the 2OD gains helps.
        reset_period: if set, every dynamic gain returns to its initial value every that many s.
        lambda_max: if set, a cap on every dynamic gain (one number or one per gain).
        output: "rate" ((z_0, v_0, v_1), default) or "state" ((z_0, z_1, v_1)).
    """

    name = "n2od"
    order = 2
    n_dynamic = 3

    def __init__(self, dt: float, k0: float, k1: float, lambda_init: Sequence[float] | None = None,
                 reset_period: float | None = None,
                 lambda_max: float | Sequence[float] | None = None, output: str = "rate"):
        super().__init__(dt, lambda_init, reset_period, lambda_max, output)
        self.k0 = check_gain("k0", k0, positive=True)
        self.k1 = check_gain("k1", k1, positive=True)
        self.reset()

    def reset(self, *initial: float) -> None:
        values = initial_vector(initial, 2, self.name)
        self._fresh = values is None
        values = values if values is not None else (0.0, 0.0, 0.0)
        self.z0, self.z1 = values[0], values[1]
        self.w = 0.0
        self.lambda0, self.lambda1, self.lambda2 = self.lambda_init
        self._countdown = self._reset_steps
        self._out = tuple(values)

    @property
    def gains(self) -> dict[str, float]:
        return {"k0": self.k0, "k1": self.k1, "lambda0_hat": self.lambda0,
                "lambda1_hat": self.lambda1, "lambda2_hat": self.lambda2}

    def settings(self) -> dict:
        return {"name": self.name, "order": 2, "dt": self.dt, "k0": self.k0, "k1": self.k1,
                **self._policy_settings()}

    def _apply_policy(self) -> None:
        if self._reset_steps:
            self._countdown -= 1
            if not self._countdown:
                self._countdown = self._reset_steps
                self.lambda0, self.lambda1, self.lambda2 = self.lambda_init
                self.n_gain_resets += 1
        caps = self.lambda_max
        if caps is not None:
            if self.lambda0 > caps[0]:
                self.lambda0 = caps[0]
            if self.lambda1 > caps[1]:
                self.lambda1 = caps[1]
            l2 = self.lambda2
            if l2 > caps[2]:
                self.lambda2 = caps[2]
            elif l2 < -caps[2]:
                self.lambda2 = -caps[2]

    def step(self, f: float) -> tuple[float, float, float]:
        if f - f != 0.0:
            raise sample_error(f)
        if self._fresh:
            self.z0 = f
            self._fresh = False
        dt = self.dt
        z0 = self.z0
        z1 = self.z1
        w = self.w
        s0 = z0 - f
        a0 = abs(s0)
        p0 = a0 ** 0.6666666666666666
        v0 = -self.lambda0 * _copysign(p0, s0) - self.k0 * s0 + z1
        s1 = z1 - v0
        a1 = abs(s1)
        r1 = _sqrt(a1)
        v1 = -self.lambda1 * _copysign(r1, s1) - self.lambda2 * w - self.k1 * s1
        z0 += dt * v0
        z1 += dt * v1
        self.lambda0 += dt * p0 * a0
        self.lambda1 += dt * r1 * a1
        self.lambda2 += dt * s1 * w
        self.w = w + dt * (1.0 if s1 > 0.0 else -1.0 if s1 < 0.0 else 0.0)
        self.z0 = z0
        self.z1 = z1
        if self._guarded:
            self._apply_policy()
        self._out = out = (z0, v0, v1) if self._rates else (z0, z1, v1)
        return out
