"""The seam every differentiator implements, and the checks they share.

A differentiator is a small state object stepped once per sample: ``step(f)`` takes the newest
sample of the signal and returns the estimates ``(f, f', ..., f^(order))`` as a tuple of floats.
``lead`` says which instant those estimates belong to: an explicit-Euler step that consumes
``f(t_k)`` returns the state ``z(t_k + dt)`` (``lead == dt``), an implicit step returns
``z(t_k)`` (``lead == 0``). Compare estimates with the truth at ``t_k + lead``.
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Sequence

from hil.errors import UserInputError


class DifferentiatorError(UserInputError):
    """Bad differentiator settings: an unknown name or gain, a negative gain, dt <= 0, a bad order."""


class NonFiniteSampleError(UserInputError):
    """A NaN or infinite sample was given to a differentiator (the state is left untouched)."""


def check_dt(dt: float) -> float:
    """Return dt as a float, or raise if it is not a finite positive number of seconds."""
    try:
        value = float(dt)
    except (TypeError, ValueError):
        raise DifferentiatorError(f"dt must be a number of seconds, got {dt!r}") from None
    if not math.isfinite(value) or value <= 0.0:
        raise DifferentiatorError(f"dt must be a finite number of seconds > 0, got {dt!r}")
    return value


def check_gain(name: str, value: float, *, positive: bool = False) -> float:
    """Return a gain as a float, or raise naming it if it is not finite and >= 0 (> 0 if positive)."""
    try:
        gain = float(value)
    except (TypeError, ValueError):
        raise DifferentiatorError(f"gain {name} must be a number, got {value!r}") from None
    if not math.isfinite(gain) or gain < 0.0 or (positive and gain == 0.0):
        bound = "> 0" if positive else ">= 0"
        raise DifferentiatorError(f"gain {name} must be finite and {bound}, got {value!r}")
    return gain


def check_gain_vector(name: str, values: Sequence[float], length: int, *,
                      positive: bool = False) -> tuple[float, ...]:
    """Return a tuple of ``length`` checked gains named ``name[i]``."""
    if isinstance(values, (int, float)):
        raise DifferentiatorError(f"{name} must be a sequence of {length} numbers, got {values!r}")
    values = tuple(values)
    if len(values) != length:
        raise DifferentiatorError(f"{name} must have {length} values, got {len(values)}: {values!r}")
    return tuple(check_gain(f"{name}[{i}]", v, positive=positive) for i, v in enumerate(values))


def sample_error(f: float) -> NonFiniteSampleError:
    """The error raised for a non-finite sample ``f``."""
    return NonFiniteSampleError(f"differentiator sample must be finite, got {f!r}")


class Differentiator(ABC):
    """One online differentiator: ``step(f)`` once per sample, ``reset()`` to start again.

    Attributes:
        name: registry name ("n2od", "2od", ...).
        order: highest derivative estimated (1 or 2 for the paper's algorithms).
        dt: sampling period (s).
        lead: the returned estimates belong to ``t_k + lead`` when ``step`` got ``f(t_k)`` (s).
    """

    name: str = ""
    order: int = 0

    def __init__(self, dt: float):
        self.dt = check_dt(dt)

    @property
    def lead(self) -> float:
        """Time offset (s) of the returned estimate of f (z_0) relative to the sample given to
        ``step``: dt for explicit Euler, 0 for an implicit step."""
        return self.dt


    @abstractmethod
    def step(self, f: float) -> tuple[float, ...]:
        """Consume one sample ``f`` and return the estimates ``(f, f', ..., f^(order))``.

        Args:
            f: newest sample of the signal (its unit U); derivative i is in U/s^i.

        Raises:
            NonFiniteSampleError: ``f`` is NaN or infinite (the state is left untouched).
        """

    @abstractmethod
    def reset(self, *initial: float) -> None:
        """Start again. With no argument, the first sample initialises the estimate of f (the
        paper's z0(0) = f(0)) and the derivative estimates start at 0; ``reset(f0, f0', ...)``
        sets them explicitly. Dynamic gains return to their initial values."""

    @property
    @abstractmethod
    def estimates(self) -> tuple[float, ...]:
        """The latest estimates ``(f, f', ..., f^(order))`` (what ``step`` last returned)."""

    @property
    def gains(self) -> dict[str, float]:
        """The current gains by name; for the dynamic-gain schemes these change as it runs."""
        return {}

    def settings(self) -> dict:
        """What this differentiator was made with (for reports and JSON output)."""
        return {"name": self.name, "order": self.order, "dt": self.dt}

    def __repr__(self) -> str:
        items = ", ".join(f"{k}={v!r}" for k, v in self.settings().items() if k != "name")
        return f"{type(self).__name__}({items})"


OUTPUTS = ("state", "rate")


def check_output(output: str, name: str) -> bool:
    """True if ``output`` asks for the rates v_i, False for the states z_i; raise otherwise."""
    if output not in OUTPUTS:
        raise DifferentiatorError(f"{name}: output must be one of {', '.join(OUTPUTS)}, got {output!r}")
    return output == "rate"


def initial_vector(initial: Sequence[float], order: int, name: str) -> list[float] | None:
    """Check the arguments of ``reset(*initial)``: none, or ``order + 1`` finite numbers."""
    if not initial:
        return None
    if len(initial) != order + 1:
        raise DifferentiatorError(
            f"{name}.reset() takes no value or {order + 1} values (f, ..., f^({order})), "
            f"got {len(initial)}")
    values = [float(v) for v in initial]
    for v in values:
        if not math.isfinite(v):
            raise NonFiniteSampleError(f"{name}.reset(): initial values must be finite, got {values}")
    return values
