"""Two 1st-order differentiators in cascade, acting as a 2nd-order one (the paper's ST and N1OD
rows of Table I).

The first block differentiates f; the second differentiates the first block's estimate of f'.
The second block is fed the first block's f' estimate that is closest to, and not later than, the
sample being consumed: with explicit Euler (lead dt) what the first block returned at the previous
step, with an implicit step (lead 0) what it returns now. Outputs:
``(f from block 1, f' from block 1, f'' = the derivative estimate of block 2)``.
"""
from __future__ import annotations

from hil.differentiators.base import Differentiator, DifferentiatorError, initial_vector


class Cascade(Differentiator):
    """Two order-1 differentiators in series.

    Args:
        first: differentiates the signal.
        second: differentiates ``first``'s derivative estimate; same dt and lead as ``first``.
        name: registry name of the pair ("st-cascade", "n1od-cascade").
    """

    order = 2

    def __init__(self, first: Differentiator, second: Differentiator, name: str):
        super().__init__(first.dt)
        if first.order != 1 or second.order != 1:
            raise DifferentiatorError("a cascade needs two 1st-order differentiators")
        if second.dt != first.dt or second.lead != first.lead:
            raise DifferentiatorError("the two blocks of a cascade need the same dt and lead")
        self.first = first
        self.second = second
        self.name = name
        self._before = first.lead != 0.0
        self._estimates = (0.0, 0.0, 0.0)

    @property
    def lead(self) -> float:
        return self.first.lead


    def reset(self, *initial: float) -> None:
        values = initial_vector(initial, 2, self.name)
        if values is None:
            self.first.reset()
            self.second.reset()
        else:
            self.first.reset(values[0], values[1])
            self.second.reset(values[1], values[2])
        self._estimates = (0.0, 0.0, 0.0) if values is None else tuple(values)

    @property
    def estimates(self) -> tuple[float, float, float]:
        return self._estimates

    @property
    def gains(self) -> dict[str, float]:
        out = {f"first.{k}": v for k, v in self.first.gains.items()}
        out.update({f"second.{k}": v for k, v in self.second.gains.items()})
        return out

    def settings(self) -> dict:
        return {"name": self.name, "order": 2, "dt": self.dt,
                "first": self.first.settings(), "second": self.second.settings()}

    def step(self, f: float) -> tuple[float, float, float]:
        if self._before:
            d1_now = self.first.estimates[1]
            z0, z1 = self.first.step(f)
        else:
            z0, z1 = self.first.step(f)
            d1_now = z1
        d2 = self.second.step(d1_now)[1]
        self._estimates = out = (z0, z1, d2)
        return out
