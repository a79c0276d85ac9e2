"""Online sliding-mode differentiators: ST, Levant (n = 1..5), 2OD, N1OD, N2OD, by name.

Online use (one ``step`` per sample, e.g. in the 1 ms loop)::

    from hil.differentiators import make
    d = make("n2od", dt=1e-3, k0=25, k1=35)             # paper's closed-loop N2OD
    d = make("2od", dt=1e-3, lambdas=(18, 15, 8))       # paper's closed-loop 2OD
    x, dx, ddx = d.step(position)                        # estimates at t_k + d.lead
    d.gains["lambda0_hat"]                               # dynamic gains, read as state

Offline use over an array (exactly the numbers of stepping the same object)::

    est = differentiate("n2od", signal, dt=1e-4, k0=500, k1=800)   # shape (N, order + 1)

Names and their gain keywords (all gains >= 0, dt in s):

=============== ================================================================================
``st``          super-twisting (eq. 4): ``lambdas=(l0, l1)`` or ``C`` (bound on |f''|);
                ``discretization="explicit"`` (default) or ``"implicit"``; ``output``
``levant``      Levant's recursive form (eq. 2): ``order`` 1..5 (default 2), ``lambdas`` (order+1
                values, lambda_0 first) or ``C`` (bound on |f^(order+1)|); ``discretization``;
                ``output``
``2od``         Levant with order 2 (eq. 5): ``lambdas=(l0, l1, l2)`` or ``C`` (bound on |f'''|);
                ``discretization``; ``output``
``n1od``        dynamic gains, 1st order (eq. 6-9): ``k0``; ``lambda_init=(l0, l1)``,
                ``reset_period`` (s), ``lambda_max``, ``output``
``n2od``        dynamic gains, 2nd order (eq. 29-31): ``k0``, ``k1``; ``lambda_init=(l0, l1, l2)``,
                ``reset_period`` (s), ``lambda_max``, ``output``
``st-cascade``  two ST blocks in series (Table I's ST row): ``lambdas``/``C`` for the first block,
                ``lambdas2``/``C2`` for the second (default: the same as the first)
``n1od-cascade`` two N1OD blocks in series: ``k0``, ``k0_2`` (default k0), the policy keywords
=============== ================================================================================

``output`` picks what is returned beside the estimate z_0 of f: ``"state"`` the states z_i, or
``"rate"`` the rates v_{i-1} = (change of z_{i-1} over the step) / dt, which belong to the middle of
the step. Defaults: ``"state"`` for the Levant family (st, levant, 2od), ``"rate"`` for n1od/n2od,
whose z_1 is only v_0 low-passed at K1 (see :mod:`hil.differentiators.dynamic`). ``lead`` is the
instant of the returned z_0 relative to the sample consumed (dt explicit, 0 implicit); the
derivative estimates of explicit Euler behave as if centred half a step away from it (the states
z_i half a step later, the rates v_i half a step earlier: see the delays ``hil reproduce table1``
measures).
Always use what ``step`` returns (or ``estimates``), not internal attributes.

``C`` uses rule (3) with Levant's recursive-form constants 1.1, 1.5, 2, 3, 5, 8 (lambda_n down to
lambda_0); see :mod:`hil.differentiators.levant`. The explicit-Euler update order of every scheme
is spelled out in :mod:`~hil.differentiators.levant` and :mod:`~hil.differentiators.dynamic`.
"""
from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from hil.differentiators.base import (Differentiator, DifferentiatorError, NonFiniteSampleError,
                                      check_dt)
from hil.differentiators.cascade import Cascade
from hil.differentiators.dynamic import N1OD, N2OD
from hil.differentiators.levant import (LEVANT_RECURSIVE_CONSTANTS, MAX_ORDER,
                                        ImplicitLevant, ImplicitSuperTwisting, Levant,
                                        SecondOrder,
                                        SuperTwisting, check_order, levant_gains)

__all__ = ["Differentiator", "DifferentiatorError", "NonFiniteSampleError", "REGISTRY",
           "LEVANT_RECURSIVE_CONSTANTS", "available", "make", "differentiate", "levant_gains"]

DISCRETIZATIONS = ("explicit", "implicit")


def _discretization(value: str, name: str) -> bool:
    """True for implicit; raise for anything that is not a known discretization."""
    if value not in DISCRETIZATIONS:
        raise DifferentiatorError(
            f"{name}: discretization must be one of {', '.join(DISCRETIZATIONS)}, got {value!r}")
    return value == "implicit"


def _make_st(dt, lambdas=None, C=None, discretization="explicit", output="state"):
    cls = ImplicitSuperTwisting if _discretization(discretization, "st") else SuperTwisting
    return cls(dt, lambdas=lambdas, C=C, output=output)


def _make_levant(dt, order=2, lambdas=None, C=None, discretization="explicit", output="state"):
    order = check_order(order)
    implicit = _discretization(discretization, "levant")
    if order == 1:
        cls = ImplicitSuperTwisting if implicit else SuperTwisting
        d = cls(dt, lambdas=lambdas, C=C, output=output)
    elif implicit:
        d = ImplicitLevant(dt, order=order, lambdas=lambdas, C=C, output=output)
    elif order == 2:
        d = SecondOrder(dt, lambdas=lambdas, C=C, output=output)
    else:
        d = Levant(dt, order=order, lambdas=lambdas, C=C, output=output)
    d.name = "levant"
    return d


def _make_2od(dt, lambdas=None, C=None, discretization="explicit", output="state"):
    if _discretization(discretization, "2od"):
        d = ImplicitLevant(dt, order=2, lambdas=lambdas, C=C, output=output)
        d.name = "2od"
        return d
    return SecondOrder(dt, lambdas=lambdas, C=C, output=output)


def _make_n1od(dt, k0, lambda_init=None, reset_period=None, lambda_max=None, output="rate"):
    return N1OD(dt, k0, lambda_init=lambda_init, reset_period=reset_period,
                lambda_max=lambda_max, output=output)


def _make_n2od(dt, k0, k1, lambda_init=None, reset_period=None, lambda_max=None, output="rate"):
    return N2OD(dt, k0, k1, lambda_init=lambda_init, reset_period=reset_period,
                lambda_max=lambda_max, output=output)


def _make_st_cascade(dt, lambdas=None, C=None, lambdas2=None, C2=None, discretization="explicit",
                     output="state"):
    if lambdas2 is None and C2 is None:
        lambdas2, C2 = lambdas, C
    first = _make_st(dt, lambdas=lambdas, C=C, discretization=discretization, output=output)
    second = _make_st(dt, lambdas=lambdas2, C=C2, discretization=discretization, output=output)
    return Cascade(first, second, "st-cascade")


def _make_n1od_cascade(dt, k0, k0_2=None, lambda_init=None, reset_period=None, lambda_max=None,
                       output="rate"):
    first = _make_n1od(dt, k0, lambda_init, reset_period, lambda_max, output)
    second = _make_n1od(dt, k0 if k0_2 is None else k0_2, lambda_init, reset_period, lambda_max,
                        output)
    return Cascade(first, second, "n1od-cascade")


@dataclass(frozen=True)
class Entry:
    """One registered algorithm: its factory, its fixed order (None: chosen by ``order``) and a
    one-line description."""

    factory: Callable[..., Differentiator]
    order: int | None
    description: str


REGISTRY: dict[str, Entry] = {
    "st": Entry(_make_st, 1, "super-twisting (Levant n = 1, eq. 4)"),
    "levant": Entry(_make_levant, None, f"Levant's recursive differentiator, order 1..{MAX_ORDER} (eq. 2)"),
    "2od": Entry(_make_2od, 2, "Levant's 2nd-order differentiator (eq. 5)"),
    "n1od": Entry(_make_n1od, 1, "1st order with dynamic gains (eq. 6-9)"),
    "n2od": Entry(_make_n2od, 2, "2nd order with dynamic gains (eq. 29-31)"),
    "st-cascade": Entry(_make_st_cascade, 2, "two super-twisting blocks in series (Table I)"),
    "n1od-cascade": Entry(_make_n1od_cascade, 2, "two N1OD blocks in series (Table I)"),
}


def available() -> list[str]:
    """Registered algorithm names."""
    return list(REGISTRY)


def gain_keywords(name: str) -> list[str]:
    """The keyword arguments ``make(name, dt, ...)`` accepts for that algorithm."""
    entry = _entry(name)
    params = [p for p in inspect.signature(entry.factory).parameters if p != "dt"]
    if entry.order is not None:
        params.append("order")
    return params


def _entry(name: str) -> Entry:
    try:
        return REGISTRY[name]
    except (KeyError, TypeError):
        raise DifferentiatorError(
            f"unknown differentiator {name!r}; available: {', '.join(REGISTRY)}") from None


def make(name: str, dt: float, **gains) -> Differentiator:
    """Make an online differentiator by name.

    Args:
        name: one of :func:`available` ("st", "levant", "2od", "n1od", "n2od", ...).
        dt: sampling period (s), > 0.
        **gains: the algorithm's gain keywords (see the module docstring). ``order`` may be given
            to any algorithm; for the fixed-order ones it must equal their order.

    Raises:
        DifferentiatorError: unknown name or keyword, missing or negative gain, dt <= 0, an order
            the algorithm does not have.
    """
    entry = _entry(name)
    check_dt(dt)
    if entry.order is not None and "order" in gains:
        order = gains.pop("order")
        if order != entry.order:
            raise DifferentiatorError(
                f"{name} has order {entry.order} only, got order={order!r}"
                + ("; use levant for other orders" if name in ("st", "2od") else ""))
    accepted = inspect.signature(entry.factory).parameters
    unknown = sorted(k for k in gains if k not in accepted or k == "dt")
    if unknown:
        raise DifferentiatorError(
            f"{name}: unknown keyword(s) {', '.join(unknown)}; accepted: "
            f"{', '.join(gain_keywords(name))}")
    missing = [p.name for p in accepted.values()
               if p.default is inspect.Parameter.empty and p.name != "dt" and p.name not in gains]
    if missing:
        raise DifferentiatorError(f"{name}: missing gain(s) {', '.join(missing)}")
    return entry.factory(dt, **gains)


def differentiate(name_or_differentiator: str | Differentiator, signal: Sequence[float],
                  dt: float | None = None, *, progress: Callable[[int], object] | None = None,
                  **gains) -> np.ndarray:
    """Run a differentiator over a whole signal, offline.

    Exactly the numbers of stepping the same online object sample by sample, from a fresh state:
    row k is what ``step(signal[k])`` returned, the estimates at ``t_k + lead``.

    Args:
        name_or_differentiator: a registry name (then ``dt`` and ``gains`` make it), or a
            differentiator object, which is reset and then stepped.
        signal: 1-D sequence of samples, spaced by ``dt``.
        dt: sampling period (s) when a name is given.
        progress: optional callable, called with the number of samples done since the last call
            (every 65536 samples and at the end), e.g. a progress bar's ``update``.
        **gains: gain keywords when a name is given.

    Returns:
        Array of shape (N, order + 1): f, f', ... estimates per sample.

    Raises:
        NonFiniteSampleError: a NaN or inf sample, naming its index.
        DifferentiatorError: bad name, dt or gains.
    """
    if isinstance(name_or_differentiator, Differentiator):
        if gains or dt is not None:
            raise DifferentiatorError("give either a differentiator object or a name with dt and "
                                      "gains, not both")
        diff = name_or_differentiator
        diff.reset()
    else:
        if dt is None:
            raise DifferentiatorError("differentiate() needs dt (s) with an algorithm name")
        diff = make(name_or_differentiator, dt, **gains)
    values = np.asarray(signal, dtype=float)
    if values.ndim != 1:
        raise DifferentiatorError(f"signal must be 1-D, got shape {values.shape}")
    bad = np.flatnonzero(~np.isfinite(values))
    if bad.size:
        raise NonFiniteSampleError(
            f"signal sample {int(bad[0])} is {float(values[bad[0]])!r}: every sample must be finite "
            f"({bad.size} non-finite sample(s))")
    step = diff.step
    row = np.dtype((float, diff.order + 1))
    samples = values.tolist()  # plain floats: the step is faster on them than on numpy scalars
    if progress is None:
        return np.fromiter(map(step, samples), dtype=row, count=len(samples))
    out = np.empty((len(samples), diff.order + 1))
    chunk = 65536
    for start in range(0, len(samples), chunk):
        part = samples[start:start + chunk]
        out[start:start + len(part)] = np.fromiter(map(step, part), dtype=row, count=len(part))
        progress(len(part))
    return out
