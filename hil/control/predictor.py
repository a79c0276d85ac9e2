"""Delay compensation: a model-based state observer and a predictor over the loop delay.

The loop has a known, deterministic delay (docs/controller.md, "Delay compensation"): the bench
samples at its tick t_s and applies a command at the fixed actuation instant that follows its
arrival, t_n + D (n the bench step in which it arrives, D the configured offset in (0, T]). So
the command computed from sample s acts from t_s + H on, H = (n - s) T + D + e T, e the extra
whole periods of actuation delay the bench's feedback shows (a delayed or late command). The
backstepping law is designed for a command that acts at once; here it acts on the state
*predicted* at the actuation instant:

1. **Observer** (at the sample instants): x = [y, v, p1, p2, d] (m, m/s, Pa, Pa, N; d a lumped
   force disturbance: load, friction mismatch). Each new sample step, the nominal model is
   integrated over the period with the commands the bench reports it applied (``applied_echo``
   of each sensor sample), then corrected with the measured y, p1, p2 by a constant gain L
   (5 x 3, the steady-state Kalman gain of the model linearised at mid stroke, computed once by
   :func:`design_observer_gain`).
2. **Predictor**: the observer state at t_s is integrated with the nominal model to t_s + H,
   with the commands already sent but not yet applied switching in at their actuation instants.
3. The law takes y, v, p1, p2 of the prediction and a from the model's force balance there,
   and the reference at the actuation instant.

Both steps run with plain floats, no allocation beyond small tuples (the 1 ms path); the gain
design uses numpy once, at construction.

``mode = "differentiator"`` predicts from the differentiator's estimate and the measured
pressures instead of the observer's state (the weak variant, kept to measure it).

API:
    ``PredictorSettings`` (``[predictor]`` of controller.toml, :data:`PREDICTOR_SCHEMA`).
    ``NominalModel(bench_params, friction=True)``: ``rhs(...)``, ``advance(...)``.
    ``design_observer_gain(model, period, ...) -> tuple of 15 floats`` (row-major 5 x 3).
    ``Predictor(bench_params, settings, period)``: ``reset()``, ``sample(...)``, ``predict(...)``,
        ``commanded(...)``; after ``predict``: ``y, v, a, p1, p2`` (the state at the actuation
        instant), ``horizon`` (s from the newest sample), ``lead`` (s from the cycle's tick to
        the actuation instant), ``extra_periods``.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from hil.config import Field

__all__ = ["PredictorSettings", "PREDICTOR_SCHEMA", "NominalModel", "design_observer_gain",
           "solve_dare", "Predictor", "MODES", "HISTORY"]

MODES = ("off", "observer", "differentiator")
N_STATES = 6          # observer: y, v, p1, p2, d (N), dd (N/s)
N_GAIN = 3 * N_STATES
HISTORY = 32          # commands and measurements kept (a power of two), in bench steps
_MASK = HISTORY - 1
_NEVER = -(1 << 40)   # a step long before any real one

PREDICTOR_SCHEMA = {
    "mode": Field(str, choices=MODES, default="observer",
                  doc="off: the law acts on the delayed estimate (the paper's loop); observer: "
                      "on the state the observer predicts at the actuation instant; "
                      "differentiator: the same prediction started from the differentiator's "
                      "estimate and the measured pressures"),
    "substeps": Field(int, min=1, max=64, default=2,
                      doc="RK4 substeps per period (observer and prediction)"),
    "hold_fraction": Field(float, min=0.0, max=1.0, default=0.5,
                           doc="predict this fraction of a period into the command's hold (the "
                               "zero-order hold acts as half a period of delay)"),
    "friction": Field(bool, default=False,
                      doc="the nominal model includes the bench's Tustin friction (else the "
                          "disturbance state carries it)"),
    "max_extra_periods": Field(int, min=0, max=8, default=4,
                               doc="largest extra actuation delay (periods) the feedback may set"),
    "extra_window": Field(int, min=1, max=HISTORY, default=8,
                          doc="the extra actuation delay is the lower median over this many "
                              "samples"),
    "position_noise_m": Field(float, unit="m", min=0.0, min_exclusive=True, default=2.9e-7,
                              doc="observer design: position measurement error (std; 1 um "
                                  "quantisation: 1e-6 / sqrt(12))"),
    "pressure_noise_pa": Field(float, unit="Pa", min=0.0, min_exclusive=True, default=1e4,
                               doc="observer design: pressure measurement noise (std)"),
    "force_drift_n": Field(float, unit="N", min=0.0, min_exclusive=True, default=5.0,
                           doc="observer design: random walk of the disturbance force per period"),
    "force_rate_drift_n_s": Field(float, unit="N/s", min=0.0, default=0.0,
                                  doc="observer design: random walk of the disturbance force's "
                                      "rate per period (a ramp model; 0: a constant force, "
                                      "measured better on tests 1 and 2)"),
    "velocity_drift_m_s": Field(float, unit="m/s", min=0.0, default=1e-7,
                                doc="observer design: random walk of the velocity per period"),
    "flow_noise_pa": Field(float, unit="Pa", min=0.0, default=20.0,
                           doc="observer design: random walk of each pressure per period"),
}


@dataclass(frozen=True)
class PredictorSettings:
    """Validated ``[predictor]`` table (see :data:`PREDICTOR_SCHEMA`)."""

    mode: str = "observer"
    substeps: int = 2
    hold_fraction: float = 0.5
    friction: bool = False
    max_extra_periods: int = 4
    extra_window: int = 8
    position_noise_m: float = 2.9e-7
    pressure_noise_pa: float = 1e4
    force_drift_n: float = 5.0
    force_rate_drift_n_s: float = 0.0
    velocity_drift_m_s: float = 1e-7
    flow_noise_pa: float = 20.0

    @property
    def enabled(self) -> bool:
        return self.mode != "off"

    @classmethod
    def from_mapping(cls, mapping) -> "PredictorSettings":
        """From a validated ``[predictor]`` table."""
        return cls(**dict(mapping))


class NominalModel:
    """The controller's model of the bench: eq. (49)-(55) without end stops, plus a force d.

    Args:
        bench: :class:`bench_sim.params.BenchParams` (the nominal parameters).
        friction: include the Tustin friction of the parameters (else viscous only).
        engine: "auto", "numba" or "python" (:func:`nominal_engine`); with friction always
            python (the general path is not compiled).
    """

    def __init__(self, bench, friction: bool = False, engine: str = "python"):
        self.S = bench.area
        self.M = bench.moving_mass
        self.inv_M = 1.0 / bench.moving_mass
        self.Mg = bench.moving_mass * bench.gravity
        self.beta = bench.bulk_modulus
        self.pP = bench.supply_pressure
        self.pT = bench.tank_pressure
        self.k1 = bench.valve_gain * bench.c1_star
        self.k2 = bench.valve_gain * bench.c2_star
        self.lam2 = bench.laminar_pressure_drop ** 2
        self.v01 = bench.v01
        self.v02 = bench.v02
        self.v_min = 0.05 * min(bench.dead_volume_1, bench.dead_volume_2)
        self.b = bench.viscous
        self.friction = bool(friction)
        self.Fc = bench.coulomb_force
        self.dF = bench.static_force - bench.coulomb_force
        self.C1 = bench.stribeck_coefficient
        self.inv_v0 = 1.0 / bench.tanh_velocity
        self.u_max = bench.rated_voltage
        self.engine = "python" if self.friction else nominal_engine(engine)
        if self.engine == "numba":
            from hil.jit import signals_held

            with signals_held():
                self._advance, self._m = compiled_nominal_advance(), nominal_constants(self)
                # the first call loads the machine code (~0.5 s): here, not in the first cycle
                self._advance(self._m, 0.0, 0.0, self.pT, self.pT, 0.0, 0.0, 1e-3, 1)
        else:
            self._advance, self._m = nominal_advance, self

    def force(self, v: float, p1: float, p2: float, d: float) -> float:
        """Net force on the moving mass, N: S (p1 - p2) - M g - b v [- friction] + d."""
        f = self.S * (p1 - p2) - self.Mg - self.b * v + d
        if self.friction:
            f -= (self.Fc + self.dF * math.exp(-self.C1 * abs(v))) * math.tanh(v * self.inv_v0)
        return f

    def rhs(self, y: float, v: float, p1: float, p2: float, u: float, d: float):
        """(dy/dt, dv/dt, dp1/dt, dp2/dt) of the nominal model, SI (``u`` used as given)."""
        lam2 = self.lam2
        if u >= 0.0:
            d1 = self.pP - p1
            d2 = p2 - self.pT
        else:
            d1 = p1 - self.pT
            d2 = self.pP - p2
        q1 = self.k1 * u * d1 / math.sqrt(math.sqrt(d1 * d1 + lam2))
        q2 = self.k2 * u * d2 / math.sqrt(math.sqrt(d2 * d2 + lam2))
        S = self.S
        vol1 = self.v01 + S * y
        vol2 = self.v02 - S * y
        if vol1 < self.v_min:
            vol1 = self.v_min
        if vol2 < self.v_min:
            vol2 = self.v_min
        sv = S * v
        return (v, self.force(v, p1, p2, d) * self.inv_M, self.beta * (q1 - sv) / vol1,
                self.beta * (sv - q2) / vol2)

    def advance(self, y: float, v: float, p1: float, p2: float, d: float, u: float,
                dt: float, n: int):
        """Integrate (y, v, p1, p2) over ``dt`` s with ``u`` (V) held: ``n`` RK4 substeps.

        ``u`` is saturated at the rated voltage as the bench does; after each substep the
        pressures are kept inside [p_T, p_P] (the bench's check and relief valves). Without
        friction: :func:`nominal_advance` (compiled when :attr:`engine` is "numba").

        Returns:
            (y, v, p1, p2) at the end.
        """
        if self.friction:
            return self._advance_general(y, v, p1, p2, d, u, dt, n)
        return self._advance(self._m, y, v, p1, p2, d, u, dt, n)

    def _advance_general(self, y, v, p1, p2, d, u, dt, n):
        """:meth:`advance` through :meth:`rhs` (with friction)."""
        u_max = self.u_max
        if u > u_max:
            u = u_max
        elif u < -u_max:
            u = -u_max
        f = self.rhs
        h = dt / n
        h2 = 0.5 * h
        h6 = h / 6.0
        pT = self.pT
        pP = self.pP
        for _ in range(n):
            a1, b1, c1, e1 = f(y, v, p1, p2, u, d)
            a2, b2, c2, e2 = f(y + h2 * a1, v + h2 * b1, p1 + h2 * c1, p2 + h2 * e1, u, d)
            a3, b3, c3, e3 = f(y + h2 * a2, v + h2 * b2, p1 + h2 * c2, p2 + h2 * e2, u, d)
            a4, b4, c4, e4 = f(y + h * a3, v + h * b3, p1 + h * c3, p2 + h * e3, u, d)
            y += h6 * (a1 + 2.0 * (a2 + a3) + a4)
            v += h6 * (b1 + 2.0 * (b2 + b3) + b4)
            p1 += h6 * (c1 + 2.0 * (c2 + c3) + c4)
            p2 += h6 * (e1 + 2.0 * (e2 + e3) + e4)
            if p1 < pT:
                p1 = pT
            elif p1 > pP:
                p1 = pP
            if p2 < pT:
                p2 = pT
            elif p2 > pP:
                p2 = pP
        return y, v, p1, p2


def nominal_advance(m, y, v, p1, p2, d, u, dt, n):
    """:meth:`NominalModel.advance` without friction, ``m`` the model (or, compiled, a record of
    its constants: :func:`nominal_constants`). The same arithmetic, in the same order, as
    ``hilfw_model_advance`` in firmware_ref (the right-hand side of :meth:`NominalModel.rhs`
    written out here, for speed: this is the 1 ms path). Returns (y, v, p1, p2).
    """
    u_max = m.u_max
    if u > u_max:
        u = u_max
    elif u < -u_max:
        u = -u_max
    h = dt / n
    h2 = 0.5 * h
    h6 = h / 6.0
    pT = m.pT
    pP = m.pP
    S = m.S
    Mg = m.Mg
    b = m.b
    inv_M = m.inv_M
    beta = m.beta
    lam2 = m.lam2
    v01 = m.v01
    v02 = m.v02
    v_min = m.v_min
    ku1 = m.k1 * u
    ku2 = m.k2 * u
    sqrt = math.sqrt
    pos = u >= 0.0
    for _ in range(n):
        # stage 1 at (y, v, p1, p2)
        if pos:
            e1 = pP - p1
            e2 = p2 - pT
        else:
            e1 = p1 - pT
            e2 = pP - p2
        vol1 = v01 + S * y
        vol2 = v02 - S * y
        if vol1 < v_min:
            vol1 = v_min
        if vol2 < v_min:
            vol2 = v_min
        sv = S * v
        a1 = v
        b1 = (S * (p1 - p2) - Mg - b * v + d) * inv_M
        c1 = beta * (ku1 * e1 / sqrt(sqrt(e1 * e1 + lam2)) - sv) / vol1
        f1 = beta * (sv - ku2 * e2 / sqrt(sqrt(e2 * e2 + lam2))) / vol2
        # stage 2
        yy = y + h2 * a1
        vv = v + h2 * b1
        q1 = p1 + h2 * c1
        q2 = p2 + h2 * f1
        if pos:
            e1 = pP - q1
            e2 = q2 - pT
        else:
            e1 = q1 - pT
            e2 = pP - q2
        vol1 = v01 + S * yy
        vol2 = v02 - S * yy
        if vol1 < v_min:
            vol1 = v_min
        if vol2 < v_min:
            vol2 = v_min
        sv = S * vv
        a2 = vv
        b2 = (S * (q1 - q2) - Mg - b * vv + d) * inv_M
        c2 = beta * (ku1 * e1 / sqrt(sqrt(e1 * e1 + lam2)) - sv) / vol1
        f2 = beta * (sv - ku2 * e2 / sqrt(sqrt(e2 * e2 + lam2))) / vol2
        # stage 3
        yy = y + h2 * a2
        vv = v + h2 * b2
        q1 = p1 + h2 * c2
        q2 = p2 + h2 * f2
        if pos:
            e1 = pP - q1
            e2 = q2 - pT
        else:
            e1 = q1 - pT
            e2 = pP - q2
        vol1 = v01 + S * yy
        vol2 = v02 - S * yy
        if vol1 < v_min:
            vol1 = v_min
        if vol2 < v_min:
            vol2 = v_min
        sv = S * vv
        a3 = vv
        b3 = (S * (q1 - q2) - Mg - b * vv + d) * inv_M
        c3 = beta * (ku1 * e1 / sqrt(sqrt(e1 * e1 + lam2)) - sv) / vol1
        f3 = beta * (sv - ku2 * e2 / sqrt(sqrt(e2 * e2 + lam2))) / vol2
        # stage 4
        yy = y + h * a3
        vv = v + h * b3
        q1 = p1 + h * c3
        q2 = p2 + h * f3
        if pos:
            e1 = pP - q1
            e2 = q2 - pT
        else:
            e1 = q1 - pT
            e2 = pP - q2
        vol1 = v01 + S * yy
        vol2 = v02 - S * yy
        if vol1 < v_min:
            vol1 = v_min
        if vol2 < v_min:
            vol2 = v_min
        sv = S * vv
        b4 = (S * (q1 - q2) - Mg - b * vv + d) * inv_M
        c4 = beta * (ku1 * e1 / sqrt(sqrt(e1 * e1 + lam2)) - sv) / vol1
        f4 = beta * (sv - ku2 * e2 / sqrt(sqrt(e2 * e2 + lam2))) / vol2
        y += h6 * (a1 + 2.0 * (a2 + a3) + vv)
        v += h6 * (b1 + 2.0 * (b2 + b3) + b4)
        p1 += h6 * (c1 + 2.0 * (c2 + c3) + c4)
        p2 += h6 * (f1 + 2.0 * (f2 + f3) + f4)
        if p1 < pT:
            p1 = pT
        elif p1 > pP:
            p1 = pP
        if p2 < pT:
            p2 = pT
        elif p2 > pP:
            p2 = pP
    return y, v, p1, p2


#: the fields of a nominal model's constants that :func:`nominal_advance` reads
NOMINAL_FIELDS = ("u_max", "pT", "pP", "S", "Mg", "b", "inv_M", "beta", "lam2", "v01", "v02",
                  "v_min", "k1", "k2")
NOMINAL_DTYPE = np.dtype([(name, np.float64) for name in NOMINAL_FIELDS])


def nominal_constants(model: "NominalModel") -> np.ndarray:
    """The constants :func:`nominal_advance` reads, as a structured array of one record (what
    the compiled form takes: numba unboxes an array much faster than a record)."""
    rec = np.zeros(1, dtype=NOMINAL_DTYPE)
    for name in NOMINAL_FIELDS:
        rec[name] = getattr(model, name)
    return rec


def _nominal_first(ma, y, v, p1, p2, d, u, dt, n):
    """:func:`nominal_advance` on the first record of ``ma`` (compiled only)."""
    return _nominal_compiled(ma[0], y, v, p1, p2, d, u, dt, n)


@functools.lru_cache(maxsize=1)
def compiled_nominal_advance():
    """The compiled twin of :func:`nominal_advance` (numba, :mod:`hil.jit`'s cache)."""
    from hil import jit

    return jit.compile_like(_nominal_first, _nominal_compiled=jit.compile_like(nominal_advance))


def nominal_engine(requested: str = "auto") -> str:
    """"numba" or "python", as :func:`bench_sim.model.plant_engine`
    (:func:`hil.jit.choose_engine`)."""
    from hil import jit

    return jit.choose_engine(requested, "_nominal_first")


def solve_dare(a, b, q, r, tol: float = 1e-12, max_iter: int = 100):
    """The stabilising solution X of the discrete algebraic Riccati equation
    X = A' X A - A' X B (R + B' X B)^-1 B' X A + Q, by the structure-preserving doubling
    algorithm (quadratic convergence; numpy only: scipy's import costs the control process
    about a second at start-up). Same as ``scipy.linalg.solve_discrete_are(a, b, q, r)``
    (tests/test_predictor.py checks it).

    Raises:
        ValueError: no convergence within ``max_iter`` doublings.
    """
    import numpy as np

    n = a.shape[0]
    eye = np.eye(n)
    ak = np.array(a, dtype=float)
    gk = b @ np.linalg.solve(r, b.T)
    hk = np.array(q, dtype=float)
    for _ in range(max_iter):
        w = np.linalg.inv(eye + gk @ hk)
        a_next = ak @ w @ ak
        g_next = gk + ak @ w @ gk @ ak.T
        h_next = hk + ak.T @ hk @ w @ ak
        done = np.linalg.norm(h_next - hk) <= tol * max(1.0, np.linalg.norm(h_next))
        ak, gk, hk = a_next, g_next, h_next
        if done:
            return 0.5 * (hk + hk.T)
    raise ValueError("the Riccati equation of the observer did not converge")


def design_observer_gain(bench, period: float, settings: PredictorSettings,
                         y0: float = 0.0) -> tuple:
    """The observer's constant gain: steady-state Kalman gain of the linearised model.

    The nominal model (friction left out: its slope at v = 0 would dominate) is linearised by
    central differences at rest at ``y0`` (valve closed, the weight carried by the pressures),
    discretised over one period by the observer's own integrator, and the discrete Riccati
    equation is solved with the process noise (velocity, pressure and disturbance-force random
    walks per period) and measurement noise (position, pressures) of ``settings``.

    Args:
        bench: nominal bench parameters.
        period: control period, s.
        settings: predictor settings (substeps and the noise levels).
        y0: linearisation point, m.

    Returns:
        L as 18 floats, row-major 6 x 3 (rows y, v, p1, p2, d, dd; columns the y, p1, p2
        innovations), for x += L (z - h(x)).
    """
    import numpy as np

    model = NominalModel(bench, friction=False)
    mean = 0.5 * (model.pP + model.pT)
    half_dp = 0.5 * model.Mg / model.S
    x0 = np.array([y0, 0.0, mean + half_dp, mean - half_dp, 0.0, 0.0])
    n_sub = settings.substeps

    def step(x):
        # the observer's propagation: d at the period's midpoint, then d += T dd
        y, v, p1, p2 = model.advance(x[0], x[1], x[2], x[3], x[4] + 0.5 * period * x[5], 0.0,
                                     period, n_sub)
        return np.array([y, v, p1, p2, x[4] + period * x[5], x[5]])

    scale = np.array([1e-6, 1e-4, 1e3, 1e3, 1.0, 100.0])
    phi = np.zeros((N_STATES, N_STATES))
    for i in range(N_STATES):
        dx = np.zeros(N_STATES)
        dx[i] = scale[i]
        phi[:, i] = (step(x0 + dx) - step(x0 - dx)) / (2.0 * scale[i])
    q = np.diag([1e-3 * settings.position_noise_m ** 2, settings.velocity_drift_m_s ** 2,
                 settings.flow_noise_pa ** 2, settings.flow_noise_pa ** 2,
                 settings.force_drift_n ** 2, settings.force_rate_drift_n_s ** 2])
    r = np.diag([settings.position_noise_m ** 2, settings.pressure_noise_pa ** 2,
                 settings.pressure_noise_pa ** 2])
    # A constant disturbance (no rate drift): the rate state is left out (its gain row is 0,
    # so it stays at 0).
    n = N_STATES if settings.force_rate_drift_n_s > 0.0 else N_STATES - 1
    h = np.zeros((3, n))
    h[0, 0] = h[1, 2] = h[2, 3] = 1.0
    phi = phi[:n, :n]
    q = q[:n, :n]
    p = solve_dare(phi.T, h.T, q, r)
    k = np.zeros((N_STATES, 3))
    k[:n] = p @ h.T @ np.linalg.inv(h @ p @ h.T + r)
    if not np.all(np.isfinite(k)):
        raise ValueError("observer gain design failed (non-finite gain); check the noise "
                         "settings of [predictor]")
    return tuple(float(x) for x in k.reshape(-1))


class Predictor:
    """Observer at the sample instants + prediction to the actuation instant.

    Args:
        bench: nominal bench parameters.
        settings: :class:`PredictorSettings`.
        period: control period T, s.
        actuation_delay: D, s, in (0, period] (None: one period).
        gain: the observer gain (18 floats); None designs it (:func:`design_observer_gain`).
        engine: the nominal model's engine, "auto" (compiled if in the cache: :mod:`hil.jit`),
            "numba" or "python"; the same numbers either way.

    Per cycle (bench steps are unwrapped integers; the node turns the 8-bit alive counters into
    them):

    1. ``sample(y_step, y, p_step, p1, p2, applied)``: the newest sensor samples, with the step
       each was taken at and the echo the bench says was acting at the position sample
       (-1: none/centred, -2: not reported);
    2. ``predict(now_step, v_est, a_est)``: the state at the instant the command of this cycle
       will act (``self.y, v, a, p1, p2``); the differentiator's estimate is used only in
       ``differentiator`` mode;
    3. ``commanded(echo, u, now_step)``: the command sent (V) and its EncoderCounterEcho
       (``late_last()`` if it missed its instant).

    ``firmware_vectors()`` gives the model, settings and gain as the doubles the C twin
    (``hilfw_pred_init`` in firmware_ref/src/predictor.c) takes.
    """

    def __init__(self, bench, settings: PredictorSettings, period: float,
                 actuation_delay: float | None = None, gain=None, engine: str = "auto"):
        self.settings = settings
        self.period = float(period)
        self.model = NominalModel(bench, settings.friction, engine)
        self.n_sub = int(settings.substeps)
        D = self.period if actuation_delay is None else float(actuation_delay)
        if not 0.0 < D <= 2.0 * self.period * (1.0 + 1e-9):
            raise ValueError(f"the actuation delay must be in (0, {2 * self.period:g}] s (two "
                             f"periods), got {actuation_delay!r}")
        # Beyond one period (the bench latches at the tick and applies D - T later): D - T
        # within the period, and one extra period expected until the feedback says otherwise.
        self.actuation_delay = D
        self.base_extra = 1 if D > self.period * (1.0 + 1e-9) else 0
        self.D = min(D - self.base_extra * self.period, self.period)
        # Substeps of the segments [t_s, t_s + D) and [t_s + D, t_s+1) (0: D = T, one segment).
        self.n_d = max(1, round(self.n_sub * self.D / self.period))
        rest = self.period - self.D
        self.n_rest = 0 if rest <= 1e-12 * self.period else max(1, round(self.n_sub * rest
                                                                         / self.period))
        self.hold_lead = settings.hold_fraction * self.period
        self.n_hold = max(1, round(self.n_sub * settings.hold_fraction))
        self.gain = tuple(gain) if gain is not None else design_observer_gain(
            bench, self.period, settings)
        if len(self.gain) != N_GAIN:
            raise ValueError(f"the observer gain needs {N_GAIN} values ({N_STATES} x 3)")
        self.reset()

    def firmware_vectors(self) -> tuple[tuple, tuple, tuple]:
        """(model, settings, gain) as the doubles of firmware_ref's ``hilfw_pred_init``.

        model (20): S, M, 1/M, M g, beta, p_P, p_T, k1, k2, dp_lam^2, V01, V02, V_min, b,
        friction (0/1), F_C, F_s - F_C, C1, 1/v0, u_max. settings (11): mode (1 observer,
        2 differentiator), T, D (within the period), hold lead (s), substeps per period,
        substeps of the D and T - D segments and of the hold, extra window, max extra
        periods, the extra periods expected before any feedback (1 when D > T).
        """
        m = self.model
        model = (m.S, m.M, m.inv_M, m.Mg, m.beta, m.pP, m.pT, m.k1, m.k2, m.lam2, m.v01, m.v02,
                 m.v_min, m.b, 1.0 if m.friction else 0.0, m.Fc, m.dF, m.C1, m.inv_v0,
                 m.u_max)
        st = self.settings
        settings = (1.0 if st.mode == "observer" else 2.0, self.period, self.D, self.hold_lead,
                    float(self.n_sub), float(self.n_d), float(self.n_rest), float(self.n_hold),
                    float(st.extra_window), float(st.max_extra_periods),
                    float(self.base_extra))
        return model, settings, tuple(self.gain)

    # -- state --------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget everything: the next complete sample initialises the observer."""
        self.initialised = False
        self._cache = None
        self.obs_step = 0
        self.xo = [0.0] * N_STATES              # observer state at t_{obs_step}
        self.u_active = 0.0                     # command acting right after t_{obs_step}
        self.echo_u = [0.0] * 256               # command sent with EncoderCounterEcho e
        self.echo_now = [_NEVER] * 256          # the now-step it was sent in
        self.sent_now = [_NEVER] * HISTORY      # ring of the commands sent, by cycle
        self.sent_u = [0.0] * HISTORY
        self.n_sent = 0
        self.last_echo = 0
        self.meas_ys = [_NEVER] * HISTORY       # measurements by bench step (ring)
        self.meas_y = [0.0] * HISTORY
        self.meas_applied = [-2] * HISTORY      # applied echo reported with each position
        self.meas_ps = [_NEVER] * HISTORY
        self.meas_p1 = [0.0] * HISTORY
        self.meas_p2 = [0.0] * HISTORY
        self.newest_y = _NEVER
        self.newest_p = _NEVER
        self.extra_hist = [0] * HISTORY
        self._extra_counts = [0] * (self.settings.max_extra_periods + 1)
        self.n_extra = 0
        self.extra_periods = self.base_extra
        self.y = self.v = self.a = self.p1 = self.p2 = self.d = 0.0
        self.horizon = 0.0
        self.lead = 0.0
        self.sample_step = 0

    def sample(self, y_step: int, y: float, p_step: int, p1: float, p2: float,
               applied: int = -2) -> None:
        """Store the newest samples with their bench steps.

        Args:
            y_step: bench step of the position sample; y: position, m.
            p_step: bench step of the pressure sample; p1, p2: pressures, Pa.
            applied: EncoderCounterEcho of the command acting at t_{y_step}, as the bench
                reports it; -1 spool centred (0 V), -2 not reported.
        """
        i = y_step & _MASK
        if self.meas_ys[i] != y_step:
            self.meas_ys[i] = y_step
            self.meas_y[i] = y
            self.meas_applied[i] = applied
            if applied >= 0:
                self._note_extra(y_step, applied)
            if y_step > self.newest_y:
                self.newest_y = y_step
        j = p_step & _MASK
        if self.meas_ps[j] != p_step:
            self.meas_ps[j] = p_step
            self.meas_p1[j] = p1
            self.meas_p2[j] = p2
            if p_step > self.newest_p:
                self.newest_p = p_step

    def _note_extra(self, step: int, echo: int) -> None:
        """The extra actuation delay shown by the command acting at t_step.

        A command sent in now-step n is expected to act from the instant t_n + D, so at the
        samples from n + 1 on. Acting at ``step`` it shows e = step - n - 1 periods of extra
        delay at most (exactly, when a command is sent every period). The delay used is the
        lower median over the last ``extra_window`` samples: one late command does not move
        it, a delayed command path does.
        """
        sent = self.echo_now[echo & 0xFF]
        if sent <= step - HISTORY or sent >= step:
            return  # unknown, or an echo not from this arming
        e = step - sent - 1
        cap = self.settings.max_extra_periods
        # Clamped to the cap: the lower median of the clamped values, capped, is that of the
        # values, capped (clamping keeps the order), and the window becomes a histogram of at
        # most cap + 1 bins (no sort per cycle).
        e = 0 if e < 0 else (cap if e > cap else e)
        counts = self._extra_counts
        w = self.settings.extra_window
        if self.n_extra >= w:
            counts[self.extra_hist[(self.n_extra - w) & _MASK]] -= 1  # leaves the window
        self.extra_hist[self.n_extra & _MASK] = e
        counts[e] += 1
        self.n_extra += 1
        n = w if self.n_extra >= w else self.n_extra
        # the lower median of the last n: one late command (too high) or one command the
        # bench took early because it was late itself (too low) does not move it
        rank = (n - 1) // 2
        m = 0
        seen = counts[0]
        while seen <= rank:
            m += 1
            seen += counts[m]
        self.extra_periods = m

    def commanded(self, echo: int, u: float, now_step: int) -> None:
        """Note the command sent this cycle: EncoderCounterEcho, value (V), now-step.

        A caller that knows the command is late (sent after the actuation instant) passes
        ``now_step + 1``: it will act one instant later.
        """
        e = echo & 0xFF
        self.echo_u[e] = u
        self.echo_now[e] = now_step
        self.last_echo = e
        i = self.n_sent & _MASK
        self.sent_now[i] = now_step
        self.sent_u[i] = u
        self.n_sent += 1

    def late_last(self) -> None:
        """The last command noted acts one instant later than its now-step says."""
        if self.n_sent:
            self.sent_now[(self.n_sent - 1) & _MASK] += 1
            self.echo_now[self.last_echo] += 1

    # -- the commands ---------------------------------------------------------------------------
    def _applied_u(self, step: int):
        """The command the bench reported acting at t_step (V), or None if unknown."""
        i = step & _MASK
        if self.meas_ys[i] != step:
            return None
        a = self.meas_applied[i]
        if a == -1:
            return 0.0
        if a < 0:
            return None
        sent = self.echo_now[a]
        if sent <= step - HISTORY or sent >= step:
            return None
        return self.echo_u[a]

    def _expected_u(self, step: int) -> float:
        """The command expected to act from the actuation instant t_step + D on.

        The newest command sent in a now-step n with n + extra <= step (none: the one acting).
        """
        limit = step - self.extra_periods
        n = self.n_sent
        for k in range(n if n < HISTORY else HISTORY):
            i = (n - 1 - k) & _MASK
            if self.sent_now[i] <= limit:
                return self.sent_u[i]
        return self.u_active

    # -- observer -----------------------------------------------------------------------------
    def _init_observer(self, step: int) -> bool:
        """Start the observer at rest on the samples of ``step`` (False if incomplete)."""
        i = step & _MASK
        if self.meas_ys[i] != step or self.meas_ps[i] != step:
            return False
        m = self.model
        y = self.meas_y[i]
        p1 = self.meas_p1[i]
        p2 = self.meas_p2[i]
        d = m.Mg - m.S * (p1 - p2)  # at rest: the disturbance balances the pressure force
        self.xo = [y, 0.0, p1, p2, d, 0.0]
        self.obs_step = step
        applied = self._applied_u(step)
        self.u_active = applied if applied is not None else 0.0
        self.initialised = True
        return True

    def _observe_to(self, target: int) -> None:
        """Advance the observer from ``obs_step`` to ``target``, one period per step.

        Per step: the model over [t_s, t_s + D) with the command acting at t_s, over
        [t_s + D, t_s+1) with the one the bench reports acting at t_s+1 (or the one expected
        there), then the correction by the innovations of that step's samples (a missing
        sample's innovation is 0).
        """
        m = self.model
        T = self.period
        D = self.D
        n_sub = self.n_sub
        n_d = self.n_d
        n_r = self.n_rest
        L = self.gain
        y, v, p1, p2, d, dd = self.xo
        step = self.obs_step
        u_old = self.u_active
        while step < target:
            nxt = step + 1
            u_new = self._applied_u(nxt)
            if u_new is None:
                u_new = self._expected_u(step)
            if n_r == 0:
                c = self._cache
                if c is not None and c[0] == step and c[1] == u_old and c[2] == y and \
                        c[3] == v and c[4] == p1 and c[5] == p2 and c[6] == d + 0.5 * T * dd:
                    # the last prediction integrated this very period from this state
                    y, v, p1, p2 = c[7], c[8], c[9], c[10]
                else:
                    y, v, p1, p2 = m.advance(y, v, p1, p2, d + 0.5 * T * dd, u_old, T, n_sub)
            else:
                y, v, p1, p2 = m.advance(y, v, p1, p2, d + 0.5 * D * dd, u_old, D, n_d)
                y, v, p1, p2 = m.advance(y, v, p1, p2, d + (0.5 * (T + D)) * dd, u_new, T - D,
                                         n_r)
            d += T * dd
            i = nxt & _MASK
            ey = (self.meas_y[i] - y) if self.meas_ys[i] == nxt else 0.0
            if self.meas_ps[i] == nxt:
                e1 = self.meas_p1[i] - p1
                e2 = self.meas_p2[i] - p2
            else:
                e1 = e2 = 0.0
            y += L[0] * ey + L[1] * e1 + L[2] * e2
            v += L[3] * ey + L[4] * e1 + L[5] * e2
            p1 += L[6] * ey + L[7] * e1 + L[8] * e2
            p2 += L[9] * ey + L[10] * e1 + L[11] * e2
            d += L[12] * ey + L[13] * e1 + L[14] * e2
            dd += L[15] * ey + L[16] * e1 + L[17] * e2
            u_old = u_new
            step = nxt
        xo = self.xo
        xo[0] = y
        xo[1] = v
        xo[2] = p1
        xo[3] = p2
        xo[4] = d
        xo[5] = dd
        self.obs_step = step
        self.u_active = u_old

    # -- prediction ---------------------------------------------------------------------------
    def predict(self, now_step: int, v_est: float = 0.0, a_est: float = 0.0) -> bool:
        """The state at the actuation instant of this cycle's command (``y, v, a, p1, p2``).

        Args:
            now_step: the bench step this cycle's command arrives in (it acts from
                t_now + D + extra T, plus ``hold_fraction`` of a period into its hold).
            v_est, a_est: the differentiator's estimate, m/s and m/s^2 (``differentiator``
                mode only).

        Returns:
            False if there is no complete sample yet (nothing predicted).
        """
        T = self.period
        m = self.model
        # The newest step with both samples; a sensor more than 3 steps behind the other no
        # longer holds the observer back (its innovations are then left out).
        ny = self.newest_y
        np_ = self.newest_p
        if ny == _NEVER or np_ == _NEVER:
            return False
        target = ny if ny < np_ else np_
        top = ny if ny > np_ else np_
        if top - target > 3:
            target = top - 3
        if self.settings.mode == "observer":
            if not self.initialised or target - self.obs_step > HISTORY // 2:
                self.initialised = False
                if not self._init_observer(target):
                    return False
            elif target > self.obs_step:
                self._observe_to(target)
            s = self.obs_step
            xo = self.xo
            y = xo[0]
            v = xo[1]
            p1 = xo[2]
            p2 = xo[3]
            d = xo[4]
            dd = xo[5]
            u = self.u_active
        else:
            i = target & _MASK
            if self.meas_ys[i] != target or self.meas_ps[i] != target:
                return False
            s = target
            y = self.meas_y[i]
            p1 = self.meas_p1[i]
            p2 = self.meas_p2[i]
            v = v_est
            d = m.M * a_est - m.force(v, p1, p2, 0.0)  # the model's acceleration = a_est
            dd = 0.0
            applied = self._applied_u(s)
            u = applied if applied is not None else self._expected_u(s - 1)
        self.sample_step = s
        # From t_s: the command acting at t_s until t_s + D, then at each actuation instant
        # t_j + D the one expected there, up to t_now + extra T + D; then into the hold.
        # The disturbance goes on at its estimated rate (at each segment's midpoint).
        D = self.D
        d_mid = d + 0.5 * D * dd
        y0, v0, p10, p20 = y, v, p1, p2
        y, v, p1, p2 = m.advance(y, v, p1, p2, d_mid, u, D, self.n_d)
        if self.n_rest == 0 and self.settings.mode == "observer":
            # D = T: the observer's next period is this same integration (kept, exact)
            self._cache = (s, u, y0, v0, p10, p20, d_mid, y, v, p1, p2)
        d += D * dd
        last = now_step + self.extra_periods
        if last - s > HISTORY:
            last = s + HISTORY
        step = s
        n_sub = self.n_sub
        while step < last:
            u = self._expected_u(step)
            y, v, p1, p2 = m.advance(y, v, p1, p2, d + 0.5 * T * dd, u, T, n_sub)
            d += T * dd
            step += 1
        hold = self.hold_lead
        if hold > 0.0:
            # The previous command stands in for the one being computed.
            u = self._expected_u(last)
            y, v, p1, p2 = m.advance(y, v, p1, p2, d + 0.5 * hold * dd, u, hold, self.n_hold)
            d += hold * dd
        self.horizon = D + (last - s) * T + hold
        self.lead = D + (last - now_step) * T + hold
        self.y = y
        self.v = v
        self.p1 = p1
        self.p2 = p2
        self.d = d
        self.a = m.force(v, p1, p2, d) * m.inv_M
        return True
