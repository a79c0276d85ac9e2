"""Cost of the differentiators: microseconds per online ``step`` and offline samples per second.

Baseline, measured in the same run: a backward finite difference written as the same kind of
object (``step(f) -> (f, df)``, two attribute reads and writes), stepped by the same loops (a
plain loop online; offline the ``np.fromiter(map(step, samples))`` that ``differentiate`` runs).
It is the cheapest differentiator one can write in CPython, so ``ratio_to_baseline`` says how many
finite-difference steps one step costs (online) or what fraction of its throughput (offline).
The aim is under 2 us per N2OD step.
"""
from __future__ import annotations

import math
import time

import numpy as np

from hil.differentiators import differentiate, make

ALGORITHMS = {
    "st": {"lambdas": (10.0, 8.0)},
    "st_implicit": {"lambdas": (10.0, 8.0), "discretization": "implicit"},
    "levant3": {"order": 3, "C": 10.0},
    "2od": {"lambdas": (18.0, 15.0, 8.0)},
    "2od_implicit": {"lambdas": (18.0, 15.0, 8.0), "discretization": "implicit"},
    "n1od": {"k0": 8.0},
    "n2od": {"k0": 25.0, "k1": 35.0},
    "n2od_with_policy": {"k0": 25.0, "k1": 35.0, "reset_period": 10.0, "lambda_max": 1e3},
    "st-cascade": {"lambdas": (10.0, 8.0)},
    "n1od-cascade": {"k0": 8.0},
}
OFFLINE = ("2od", "n2od", "st")


class FiniteDifference:
    """Baseline: backward difference, the same call shape as a differentiator."""

    order = 1

    def __init__(self, dt: float):
        self.dt = dt
        self.prev = None

    def reset(self) -> None:
        self.prev = None

    def step(self, f: float) -> tuple[float, float]:
        prev = self.prev
        self.prev = f
        return (f, 0.0 if prev is None else (f - prev) / self.dt)


def _registry_name(key: str) -> str:
    return {"st_implicit": "st", "levant3": "levant", "n2od_with_policy": "n2od",
            "2od_implicit": "2od"}.get(key, key)


def _step_us(diff, samples: list[float], repeats: int) -> float:
    best = math.inf
    for _ in range(repeats):
        diff.reset()
        step = diff.step
        t0 = time.perf_counter()
        for f in samples:
            step(f)
        best = min(best, time.perf_counter() - t0)
    return best / len(samples) * 1e6


def run(quick: bool = False) -> dict:
    dt = 1e-3
    n_online = 20_000 if quick else 200_000
    n_offline = 100_000 if quick else 1_000_000
    repeats = 3 if quick else 5
    t = np.arange(n_online) * dt
    samples = (0.03 * np.sin(math.pi * t)).tolist()
    base_us = _step_us(FiniteDifference(dt), samples, repeats)
    online = {}
    for key, gains in ALGORITHMS.items():
        us = _step_us(make(_registry_name(key), dt, **gains), samples, repeats)
        online[key] = {"us_per_step": round(us, 4), "ratio_to_baseline": round(us / base_us, 3)}

    signal = 0.03 * np.sin(math.pi * np.arange(n_offline) * dt)
    fd = FiniteDifference(dt)  # the same fromiter loop differentiate() runs
    t0 = time.perf_counter()
    np.fromiter(map(fd.step, signal.tolist()), dtype=np.dtype((float, 2)), count=n_offline)
    base_rate = n_offline / (time.perf_counter() - t0)
    offline = {}
    for key in OFFLINE:
        t0 = time.perf_counter()
        differentiate(key, signal, dt, **ALGORITHMS[key])
        rate = n_offline / (time.perf_counter() - t0)
        offline[key] = {"samples_per_s": round(rate), "ratio_to_baseline": round(rate / base_rate, 3)}
    return {
        "baseline": "backward finite difference object, step(f) -> (f, df), same loop "
                    f"({base_us:.4f} us/step online, {base_rate:.0f} samples/s offline)",
        "baseline_us_per_step": round(base_us, 4),
        "baseline_offline_samples_per_s": round(base_rate),
        "online_samples": n_online,
        "offline_samples": n_offline,
        "dt_s": dt,
        "online": online,
        "offline": offline,
        "n2od_under_2us_per_step": online["n2od"]["us_per_step"] < 2.0,
    }
