"""Levant's arbitrary-order robust exact differentiator, recursive form (paper eq. 2-5).

Continuous time, order n, input f::

    s_0 = z_0 - f
    v_i = -lambda_i |s_i|^((n-i)/(n-i+1)) sign(s_i) + z_{i+1},   s_i = z_i - v_{i-1}  (0 <= i < n)
    dz_i/dt = v_i                                                  (0 <= i < n)
    dz_n/dt = -lambda_n sign(s_{n-1})

The last line is eq. (2)'s ``-lambda_n sign(z_n - v_{n-1})``: since
``z_n - v_{n-1} = lambda_{n-1} |s_{n-1}|^(1/2) sign(s_{n-1})``, both signs are equal, and the
``s_{n-1}`` form cannot lose the sign to rounding when the square-root term is tiny. (Eq. 4 writes
``sign(z_0 - v_1)`` for n = 1; it means ``sign(z_0 - f)``.)

Gains: explicit ``lambdas=(lambda_0, ..., lambda_n)``, or the Lipschitz constant ``C`` of
f^(n) (a bound on |f^(n+1)|) with rule (3), ``lambda_i = lambda_i0 C^(1/(n-i+1))``, and Levant's
recommended constants for this recursive form, from lambda_n0 down to lambda_00: 1.1, 1.5, 2, 3,
5, 8 (``LEVANT_RECURSIVE_CONSTANTS``). n = 1: (1.5 C^(1/2), 1.1 C); n = 2: (2 C^(1/3), 1.5 C^(1/2),
1.1 C). The non-recursive form's tables (n = 2: 2, 2.12, 1.1) belong to a different equation and
are not used here.

Explicit Euler (the default; the C firmware mirrors it), one step from z(t_k) with f = f(t_k):

    1. s_0 = z_0 - f; then for i = 0 .. n-1 in increasing i: v_i from z_i, s_i and the OLD z_{i+1},
       and s_{i+1} = z_{i+1} - v_i.
    2. z_i += dt * v_i for i < n, and z_n += dt * (-lambda_n sign(s_{n-1})).
    3. return (z_0, ..., z_n): the estimates at t_k + dt (``lead == dt``).

Outputs: ``output="state"`` (default, the textbook choice) returns (z_0, z_1, ..., z_n);
``output="rate"`` returns (z_0, v_0, ..., v_{n-1}), the paper's remark "z_i = v_{i-1} are the
outputs": v_{i-1} is the change of z_{i-1} over the step divided by dt, so it belongs to the middle
of the step (t_k + dt/2). The two agree in the ideal sliding mode; in discrete time the rates are
more accurate on smooth signals and noisier on noisy ones.

Implicit Euler for order 1 (``discretization="implicit"``), after Mojallizadeh, Brogliato and
Acary (2020): with rho = z_0 + dt z_1 - f(t_k) and band = dt^2 lambda_1, the next sliding variable
sigma = z_0(t_k) - f(t_k) solves sigma + (dt lambda_0 |sigma|^(1/2) + dt^2 lambda_1) sign(sigma) = rho
in closed form: sigma = 0 inside the band (|rho| <= band, where sign takes the value rho / band),
otherwise |sigma|^(1/2) is the positive root of x^2 + dt lambda_0 x - (|rho| - band) = 0.
Then z_1 -= dt lambda_1 sign, z_0 = f + sigma, and the estimates belong to t_k (``lead == 0``).
Implicit Euler for any order: :class:`ImplicitLevant`, which reduces the implicit equations of
the recursive form to one polynomial root (see its docstring).
"""
from __future__ import annotations

import math
from typing import Sequence

from hil.differentiators.base import (Differentiator, DifferentiatorError, check_gain,
                                      check_gain_vector, check_output, initial_vector,
                                      sample_error)

# Levant's recommended lambda_i0 for the recursive form (2), listed from lambda_n0 down to lambda_00.
LEVANT_RECURSIVE_CONSTANTS = (1.1, 1.5, 2.0, 3.0, 5.0, 8.0)
MAX_ORDER = len(LEVANT_RECURSIVE_CONSTANTS) - 1

_copysign = math.copysign
_sqrt = math.sqrt


def levant_gains(order: int, C: float) -> tuple[float, ...]:
    """Gains ``(lambda_0, ..., lambda_n)`` from rule (3) with Levant's recursive-form constants.

    Args:
        order: differentiator order n, 1..5.
        C: Lipschitz constant of f^(n), i.e. a bound on |f^(n+1)| (unit of f per s^(n+1)).
    """
    check_order(order)
    C = check_gain("C", C, positive=True)
    return tuple(LEVANT_RECURSIVE_CONSTANTS[order - i] * C ** (1.0 / (order - i + 1))
                 for i in range(order + 1))


def check_order(order: int) -> int:
    """Return ``order`` if it is an int 1..5, else raise naming the allowed range."""
    if isinstance(order, bool) or not isinstance(order, int) or not 1 <= order <= MAX_ORDER:
        raise DifferentiatorError(f"levant order must be an integer 1..{MAX_ORDER}, got {order!r}")
    return order


def _resolve_gains(order: int, lambdas: Sequence[float] | None, C: float | None) -> tuple[float, ...]:
    if (lambdas is None) == (C is None):
        raise DifferentiatorError(
            f"give exactly one of lambdas=({', '.join(f'lambda_{i}' for i in range(order + 1))}) "
            f"or C=<Lipschitz constant of f^({order})>")
    if C is not None:
        return levant_gains(order, C)
    return check_gain_vector("lambdas", lambdas, order + 1)


class Levant(Differentiator):
    """Levant's differentiator of order n (1..5), explicit Euler, generic loop over the levels.

    Args:
        dt: sampling period (s).
        order: n, the highest derivative estimated.
        lambdas: ``(lambda_0, ..., lambda_n)``, all >= 0.
        C: instead of ``lambdas``, the Lipschitz constant of f^(n) for rule (3).
        output: "state" (z_0..z_n, default) or "rate" (z_0, v_0..v_{n-1}).
    """

    name = "levant"

    def __init__(self, dt: float, order: int = 2, lambdas: Sequence[float] | None = None,
                 C: float | None = None, output: str = "state"):
        super().__init__(dt)
        self.order = check_order(order)
        self.lambdas = _resolve_gains(self.order, lambdas, C)
        self.C = None if C is None else float(C)
        self.output = output
        self._rates = check_output(output, self.name)
        n = self.order
        self._powers = tuple((n - i) / (n - i + 1) for i in range(n))  # of |s_i| at level i
        self.reset()

    def reset(self, *initial: float) -> None:
        values = initial_vector(initial, self.order, self.name)
        self._fresh = values is None
        self.z = values if values is not None else [0.0] * (self.order + 1)
        self._out = tuple(self.z)

    @property
    def estimates(self) -> tuple[float, ...]:
        return self._out


    @property
    def gains(self) -> dict[str, float]:
        return {f"lambda_{i}": g for i, g in enumerate(self.lambdas)}

    def settings(self) -> dict:
        out = {"name": self.name, "order": self.order, "dt": self.dt,
               "lambdas": list(self.lambdas), "output": self.output,
               "discretization": "implicit" if self.lead == 0.0 else "explicit"}
        if self.C is not None:
            out["C"] = self.C
        return out

    def step(self, f: float) -> tuple[float, ...]:
        if f - f != 0.0:
            raise sample_error(f)
        z = self.z
        if self._fresh:
            z[0] = f
            self._fresh = False
        n = self.order
        lam = self.lambdas
        dt = self.dt
        powers = self._powers
        s = z[0] - f
        rates = [0.0] * (n + 1)
        for i in range(n):
            v = -lam[i] * _copysign(abs(s) ** powers[i], s) + z[i + 1]
            rates[i] = v
            if i < n - 1:
                s = z[i + 1] - v
        rates[n] = -lam[n] * (1.0 if s > 0.0 else -1.0 if s < 0.0 else 0.0)
        for i in range(n + 1):
            z[i] += dt * rates[i]
        self._out = out = (z[0], *rates[:n]) if self._rates else tuple(z)
        return out


class SuperTwisting(Levant):
    """Super-twisting differentiator (Levant, n = 1; eq. 4), explicit Euler, unrolled.

    Args:
        dt: sampling period (s).
        lambdas: ``(lambda_0, lambda_1)``.
        C: instead of ``lambdas``, a bound on |f''| for rule (3): (1.5 C^(1/2), 1.1 C).
        output: "state" ((z_0, z_1), default) or "rate" ((z_0, v_0)).
    """

    name = "st"

    def __init__(self, dt: float, lambdas: Sequence[float] | None = None, C: float | None = None,
                 output: str = "state"):
        super().__init__(dt, order=1, lambdas=lambdas, C=C, output=output)

    def reset(self, *initial: float) -> None:
        values = initial_vector(initial, 1, self.name)
        self._fresh = values is None
        self.z0, self.z1 = values if values is not None else (0.0, 0.0)
        self._out = (self.z0, self.z1)

    @property
    def z(self) -> list[float]:
        return [self.z0, self.z1]

    def step(self, f: float) -> tuple[float, float]:
        if f - f != 0.0:
            raise sample_error(f)
        if self._fresh:
            self.z0 = f
            self._fresh = False
        l0, l1 = self.lambdas
        dt = self.dt
        z1 = self.z1
        s0 = self.z0 - f
        v0 = -l0 * _copysign(_sqrt(abs(s0)), s0) + z1
        z0 = self.z0 + dt * v0
        z1 -= dt * l1 * (1.0 if s0 > 0.0 else -1.0 if s0 < 0.0 else 0.0)
        self.z0 = z0
        self.z1 = z1
        self._out = out = (z0, v0) if self._rates else (z0, z1)
        return out


class ImplicitSuperTwisting(SuperTwisting):
    """Super-twisting with the implicit (chattering-free) Euler step; estimates at t_k (lead 0).

    With ``output="rate"`` the f' estimate is (z_0(t_k) - z_0(t_{k-1})) / dt, at t_k - dt/2.
    """

    name = "st"

    @property
    def lead(self) -> float:
        return 0.0

    def step(self, f: float) -> tuple[float, float]:
        if f - f != 0.0:
            raise sample_error(f)
        if self._fresh:
            self.z0 = f
            self._fresh = False
        l0, l1 = self.lambdas
        dt = self.dt
        z0_old = self.z0
        rho = z0_old + dt * self.z1 - f
        band = dt * dt * l1
        if abs(rho) <= band:
            sigma = 0.0
            sgn = rho / band if band > 0.0 else 0.0
        else:
            b = dt * l0
            x = 0.5 * (-b + _sqrt(b * b + 4.0 * (abs(rho) - band)))
            sigma = _copysign(x * x, rho)
            sgn = _copysign(1.0, rho)
        z1 = self.z1 - dt * l1 * sgn
        z0 = f + sigma
        self.z0 = z0
        self.z1 = z1
        self._out = out = (z0, (z0 - z0_old) / dt) if self._rates else (z0, z1)
        return out


class SecondOrder(Levant):
    """Levant's 2nd-order differentiator 2OD (n = 2; eq. 5), explicit Euler, unrolled.

    Args:
        dt: sampling period (s).
        lambdas: ``(lambda_0, lambda_1, lambda_2)``, e.g. the paper's (18, 15, 8) in closed loop.
        C: instead of ``lambdas``, a bound on |f'''| for rule (3): (2 C^(1/3), 1.5 C^(1/2), 1.1 C).
        output: "state" ((z_0, z_1, z_2), default) or "rate" ((z_0, v_0, v_1)).
    """

    name = "2od"

    def __init__(self, dt: float, lambdas: Sequence[float] | None = None, C: float | None = None,
                 output: str = "state"):
        super().__init__(dt, order=2, lambdas=lambdas, C=C, output=output)

    def reset(self, *initial: float) -> None:
        values = initial_vector(initial, 2, self.name)
        self._fresh = values is None
        self.z0, self.z1, self.z2 = values if values is not None else (0.0, 0.0, 0.0)
        self._out = (self.z0, self.z1, self.z2)

    @property
    def z(self) -> list[float]:
        return [self.z0, self.z1, self.z2]

    def step(self, f: float) -> tuple[float, float, float]:
        if f - f != 0.0:
            raise sample_error(f)
        if self._fresh:
            self.z0 = f
            self._fresh = False
        l0, l1, l2 = self.lambdas
        dt = self.dt
        z0 = self.z0
        z1 = self.z1
        z2 = self.z2
        s0 = z0 - f
        v0 = -l0 * _copysign(abs(s0) ** 0.6666666666666666, s0) + z1
        s1 = z1 - v0
        v1 = -l1 * _copysign(_sqrt(abs(s1)), s1) + z2
        z0 += dt * v0
        z1 += dt * v1
        z2 -= dt * l2 * (1.0 if s1 > 0.0 else -1.0 if s1 < 0.0 else 0.0)
        self.z0 = z0
        self.z1 = z1
        self.z2 = z2
        self._out = out = (z0, v0, v1) if self._rates else (z0, z1, z2)
        return out


class ImplicitLevant(Levant):
    """Levant's recursive differentiator of any order with the implicit Euler step (lead 0).

    The implicit Euler equations of the recursive form reduce to one scalar equation. With
    u = s_0(t_k) = z_0(t_k) - f(t_k), every later sliding variable is a function of u alone:
    s_{i+1} = lambda_i |s_i|^((n-i)/(n-i+1)) sign(s_i), so |s_i| = c_i |u|^((n+1-i)/(n+1)), and
    the equations collapse to

        u + sum_{i=1..n} dt^i s_i(u) + dt^(n+1) lambda_n Sign(u) = rho,
        rho = z_0 + dt z_1 + ... + dt^n z_n - f            (old z, new f)

    with Sign set-valued at 0. Inside the band |rho| <= dt^(n+1) lambda_n, u = 0 and
    Sign = rho / band. Outside, x = |u|^(1/(n+1)) is the only positive root of the polynomial
    x^(n+1) + sum_i dt^i c_i x^(n+1-i) = |rho| - band (positive coefficients), found by Newton's
    method from an upper bound (the polynomial is convex and increasing for x > 0, so the
    iteration decreases monotonically to the root). Then, from the top level down:
    z_n(new) = z_n - dt lambda_n Sign, v_i = z_{i+1}(new) - s_{i+1}, z_i(new) = z_i + dt v_i
    (so z_0(new) = f + u up to rounding). For n = 1 this is :class:`ImplicitSuperTwisting`.
    ``output="rate"`` returns the v_i, the backward differences of the states (at t_k - dt/2).
    """

    name = "levant"

    def __init__(self, dt: float, order: int = 2, lambdas: Sequence[float] | None = None,
                 C: float | None = None, output: str = "state"):
        super().__init__(dt, order=order, lambdas=lambdas, C=C, output=output)
        n = self.order
        c = [0.0] * (n + 1)  # |s_i| = c_i x^(n+1-i), x = |u|^(1/(n+1)); c_0 = 1
        c[0] = 1.0
        for i in range(n):
            c[i + 1] = self.lambdas[i] * c[i] ** ((n - i) / (n - i + 1))
        self._c = c
        # coefficient of x^(n+1-i) in the polynomial: dt^i c_i
        self._poly = [self.dt ** i * c[i] for i in range(n + 1)]
        self._band = self.dt ** (n + 1) * self.lambdas[n]

    @property
    def lead(self) -> float:
        return 0.0

    def _root(self, rhs: float) -> float:
        """The positive x with sum_i poly[i] x^(n+1-i) = rhs (> 0)."""
        n1 = self.order + 1
        poly = self._poly
        x = rhs ** (1.0 / n1)  # upper bound: the x^(n+1) term alone
        if poly[-1] > 0.0:
            x = min(x, rhs / poly[-1])  # upper bound: the linear term alone
        for _ in range(100):
            value, slope = -rhs, 0.0
            for i, a in enumerate(poly):
                p = n1 - i
                value += a * x ** p
                slope += a * p * x ** (p - 1)
            step = value / slope
            x -= step
            if x <= 0.0:  # cannot happen in exact arithmetic (monotone from above); guard anyway
                x = 0.0
                break
            if abs(step) <= 1e-15 * x:
                break
        return x

    def step(self, f: float) -> tuple[float, ...]:
        if f - f != 0.0:
            raise sample_error(f)
        z = self.z
        if self._fresh:
            z[0] = f
            self._fresh = False
        n = self.order
        dt = self.dt
        rho = -f
        h = 1.0
        for zi in z:
            rho += h * zi
            h *= dt
        band = self._band
        if abs(rho) <= band:
            x = 0.0
            sgn = rho / band if band > 0.0 else 0.0
        else:
            x = self._root(abs(rho) - band)
            sgn = _copysign(1.0, rho)
        # Back-substitution from the top level: each z_i(new) = z_i + dt v_i is well conditioned
        # (differencing the new states level by level would amplify rounding by 1/dt per level).
        c = self._c
        new = [0.0] * (n + 1)
        rates = [0.0] * n
        new[n] = z[n] - dt * self.lambdas[n] * sgn
        for i in range(n - 1, -1, -1):
            # v_i = -lambda_i |s_i|^p sign(s_i) + z_{i+1}(new) = z_{i+1}(new) - s_{i+1}
            rates[i] = v = new[i + 1] - sgn * c[i + 1] * x ** (n - i)
            new[i] = z[i] + dt * v
        self.z = new
        self._out = out = (new[0], *rates) if self._rates else tuple(new)
        return out
