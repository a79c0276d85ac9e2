"""The electro-hydraulic bench model of section V (eq. 49-56), and its fixed-step integrator.

State vector ``x = [y, v, p1, p2]`` (m, m/s, Pa, Pa), plus the spool states when a spool dynamic
is chosen in the parameters: ``[xs]`` (first order) or ``[xs, dxs/dt]`` (second order), where the
spool position ``xs`` is expressed in volts of equivalent command (``xs = u`` at steady state).

API:
    ``derivatives(t, x, u, params, external_force=0.0) -> ndarray``: the pure model function
        (python-control order), for ``scipy.integrate.solve_ivp`` and for analysis.
    ``Plant(params, x0=None)``: the stepper the bench process calls once per period:
        ``step(u)`` advances one period ``params.period`` with the valve command ``u`` (V) held
        (zero-order hold) using ``substeps`` RK4 substeps; after it, the plain-float attributes
        ``t, y, v, a, p1, p2`` hold the new state (``a`` is the model's acceleration there),
        ``end_stop_contact`` is -1/0/+1, ``pressure_clamps`` counts clamp events (see below),
        ``external_force`` (N, along +y) can be set at any time (fault injection: a load step).
        ``state`` returns a copy of the full state vector; ``reset(x0=None)`` restarts.
    ``rest_state(params, y=0.0) -> ndarray``: the state at rest at ``y`` with the valve closed.
    ``hydraulic_natural_frequency(y, params) -> float``: omega_h(y), rad/s (linearised, valve
        closed): omega_h^2 = beta S^2 / M * (1 / V1(y) + 1 / V2(y)).
    ``stiffness(params) -> dict``, ``choose_substeps(params) -> int``: the fastest rates of the
        model and the substep count they impose (the rule is in docs/model.md).

Model (all SI):
    M dv/dt = S (p1 - p2) - M g - b v - F_dry(v) + F_stop(y, v) + F_ext            (49)
    F_dry(v) = [F_C + (F_s - F_C) exp(-C1 |v|)] tanh(v / v0)                       (50)
    V1(y) dp1/dt / beta = Q1 - S v,   V2(y) dp2/dt / beta = S v - Q2               (51)
    V1 = V_M1 + S (l/2 + y),  V2 = V_M2 + S (l/2 - y)                              (52)
    u >= 0:  Q1 = k C1* u G(p_P - p1),  Q2 = k C2* u G(p2 - p_T)                   (53-55)
    u <  0:  Q1 = k C1* u G(p1 - p_T),  Q2 = k C2* u G(p_P - p2)
with Q2 the flow out of chamber 2 and G(dp) = dp / (dp^2 + dp_lam^2)^(1/4): sign(dp) sqrt(|dp|)
for |dp| >> dp_lam (the paper's turbulent orifice) and laminar (linear) near dp = 0, so that the
flow has a finite slope where the paper's sqrt has an infinite one. The paper's friction enters
eq. (49) as +h2(v); here it opposes the motion (the paper's sign is a typo).

Pressures stay physical: the signed orifice flow pulls each chamber back towards the pressure it is
connected to, so the exact solution stays inside [p_T, p_P] while the valve is open and the load
does not overrun; the substep is chosen so that RK4 is stable on the stiffest pressure mode
(``choose_substeps``). A chamber can still leave that range physically (a closed valve with an
external force): the stepper then clamps it to [p_T, p_P] after the substep, standing for the
bench's anti-cavitation check valves and relief valves, and counts it in ``pressure_clamps``, so
a test can show the clamp never acts in normal operation.
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from bench_sim.params import BenchParams
from hil.dual import exp, fabs, maximum, minimum, scalar_form, sqrt, tanh, where

__all__ = ["derivatives", "derivatives_array", "ModelConstants", "Plant", "rest_state",
           "hydraulic_natural_frequency", "stiffness", "choose_substeps", "orifice_flow_function"]

_SPOOL_MODE = {"static": 0, "first_order": 1, "second_order": 2}


def orifice_flow_function(dp: float, laminar_pressure_drop: float) -> float:
    """G(dp) = dp / (dp^2 + dp_lam^2)^(1/4), sqrt(Pa): the regularised signed sqrt of eq. (55).

    Args:
        dp: pressure drop across the orifice, Pa.
        laminar_pressure_drop: dp_lam, Pa.
    """
    return dp / math.sqrt(math.sqrt(dp * dp + laminar_pressure_drop * laminar_pressure_drop))


class _Rhs:
    """The right-hand side with every constant unpacked once, for speed (plain floats)."""

    def __init__(self, p: BenchParams):
        self.mode = _SPOOL_MODE[p.spool_model]
        self.S = p.area
        self.M = p.moving_mass
        self.inv_M = 1.0 / p.moving_mass
        self.Mg = p.moving_mass * p.gravity
        self.beta = p.bulk_modulus
        self.pP = p.supply_pressure
        self.pT = p.tank_pressure
        self.kc1 = p.valve_gain * p.c1_star
        self.kc2 = p.valve_gain * p.c2_star
        self.lam2 = p.laminar_pressure_drop ** 2
        self.v01 = p.v01
        self.v02 = p.v02
        # Floor on the volumes: only reached deep inside an end stop, never in the stroke.
        self.v1_min = 0.05 * p.dead_volume_1
        self.v2_min = 0.05 * p.dead_volume_2
        self.Fc = p.coulomb_force
        self.dF = p.static_force - p.coulomb_force
        self.C1 = p.stribeck_coefficient
        self.inv_v0 = 1.0 / p.tanh_velocity
        self.b = p.viscous
        self.half = p.half_stroke
        self.ks = p.end_stop_stiffness
        self.cs = p.end_stop_damping
        self.inv_tau = 1.0 / p.spool_time_constant
        self.wn2 = p.spool_natural_frequency ** 2
        self.two_zeta_wn = 2.0 * p.spool_damping * p.spool_natural_frequency

    # __call__(y, v, p1, p2, s, sd, u, f_ext) -> 6-tuple: the scalar form of _equations (below).


_CONSTANTS = ("S", "M", "inv_M", "Mg", "beta", "pP", "pT", "kc1", "kc2", "lam2", "v01", "v02",
              "v1_min", "v2_min", "Fc", "dF", "C1", "inv_v0", "b", "half", "ks", "cs", "inv_tau",
              "wn2", "two_zeta_wn")


def _equations(c, y, v, p1, p2, s, sd, u, f_ext):
    """Time derivatives of (y, v, p1, p2, xs, dxs/dt): the one source of eq. (49)-(55).

    Dual form (:mod:`hil.dual`): ``c`` is a :class:`_Rhs` (plain floats: the scalar form, which
    :class:`Plant` steps) or a :class:`ModelConstants` (numpy arrays over a batch of points: this
    function itself, which :mod:`hil.mil.batch` steps); the states and ``u``, ``f_ext`` match.
    ``c.mode`` (the spool model) is the same for every point. Returns a 6-tuple.
    """
    mode = c.mode
    if mode == 0:
        x = u
        ds = 0.0
        dsd = 0.0
    elif mode == 1:
        x = s
        ds = (u - s) * c.inv_tau
        dsd = 0.0
    else:
        x = s
        ds = sd
        dsd = c.wn2 * (u - s) - c.two_zeta_wn * sd
    lam2 = c.lam2
    opening = x >= 0.0
    d1 = where(opening, c.pP - p1, p1 - c.pT)
    d2 = where(opening, p2 - c.pT, c.pP - p2)
    q1 = c.kc1 * x * d1 / sqrt(sqrt(d1 * d1 + lam2))
    q2 = c.kc2 * x * d2 / sqrt(sqrt(d2 * d2 + lam2))
    S = c.S
    vol1 = c.v01 + S * y
    vol2 = c.v02 - S * y
    vol1 = where(vol1 < c.v1_min, c.v1_min, vol1)
    vol2 = where(vol2 < c.v2_min, c.v2_min, vol2)
    sv = S * v
    dp1 = c.beta * (q1 - sv) / vol1
    dp2 = c.beta * (sv - q2) / vol2
    force = (S * (p1 - p2) - c.Mg - c.b * v + f_ext
             - (c.Fc + c.dF * exp(-c.C1 * fabs(v))) * tanh(v * c.inv_v0))
    half = c.half
    # End stops: a spring-damper that only pushes (never pulls) the rod back into the stroke
    # (evaluated in the scalar form only while in contact).
    force = where(y > half, force + minimum(-c.ks * (y - half) - c.cs * v, 0.0),
                  where(y < -half, force + maximum(c.ks * (-half - y) - c.cs * v, 0.0), force))
    return v, force * c.inv_M, dp1, dp2, ds, dsd


# The plain-float form of the same source, as the method the scalar Plant calls.
_Rhs.__call__ = scalar_form(_equations, "_equations_scalar")
_eq = _Rhs.__call__


def rk4_advance(c, y, v, p1, p2, s, sd, u, fe, n, h, p_min, p_max):
    """``n`` RK4 substeps of ``h`` s of the model with ``u`` (V) and ``f_ext`` = ``fe`` (N) held,
    the pressures clamped to [p_min, p_max] (Pa) after each substep (see the module docstring).

    Written once, run in two forms: this Python function (``c`` a :class:`_Rhs`) and its compiled
    twin (:func:`compiled_advance`, ``c`` a record of the same constants), which a
    :class:`Plant` with the numba engine steps (:mod:`hil.jit`). :mod:`hil.mil.kernel` keeps its
    own inline copy of this loop (segments, no acceleration per call; tests/test_mil_batch.py
    keeps the two equal).

    Returns:
        (y, v, p1, p2, s, sd, a, clamps): the state after the substeps, the acceleration there
        (m/s^2) and how many substeps needed the pressure clamp.
    """
    h2 = 0.5 * h
    h6 = h / 6.0
    clamps = 0
    for _ in range(n):
        a1, b1, c1, d1, e1, g1 = _eq(c, y, v, p1, p2, s, sd, u, fe)
        a2, b2, c2, d2, e2, g2 = _eq(c, y + h2 * a1, v + h2 * b1, p1 + h2 * c1, p2 + h2 * d1,
                                     s + h2 * e1, sd + h2 * g1, u, fe)
        a3, b3, c3, d3, e3, g3 = _eq(c, y + h2 * a2, v + h2 * b2, p1 + h2 * c2, p2 + h2 * d2,
                                     s + h2 * e2, sd + h2 * g2, u, fe)
        a4, b4, c4, d4, e4, g4 = _eq(c, y + h * a3, v + h * b3, p1 + h * c3, p2 + h * d3,
                                     s + h * e3, sd + h * g3, u, fe)
        y += h6 * (a1 + 2.0 * (a2 + a3) + a4)
        v += h6 * (b1 + 2.0 * (b2 + b3) + b4)
        p1 += h6 * (c1 + 2.0 * (c2 + c3) + c4)
        p2 += h6 * (d1 + 2.0 * (d2 + d3) + d4)
        s += h6 * (e1 + 2.0 * (e2 + e3) + e4)
        sd += h6 * (g1 + 2.0 * (g2 + g3) + g4)
        if p1 < p_min or p1 > p_max or p2 < p_min or p2 > p_max:
            clamps += 1
            p1 = p_min if p1 < p_min else (p_max if p1 > p_max else p1)
            p2 = p_min if p2 < p_min else (p_max if p2 > p_max else p2)
    return y, v, p1, p2, s, sd, _eq(c, y, v, p1, p2, s, sd, u, fe)[1], clamps


#: the record dtype of the compiled form's constants (the attributes of :class:`_Rhs`)
CONSTANTS_DTYPE = np.dtype([("mode", np.int64)] + [(name, np.float64) for name in _CONSTANTS])


def constants_array(params: BenchParams) -> np.ndarray:
    """The constants of :class:`_Rhs` for ``params``: a structured array of one record (what the
    compiled form takes; an array, not the record itself, because numba unboxes a record
    argument ten times slower, ~9 us a call)."""
    rhs = _rhs_for(params)
    rec = np.zeros(1, dtype=CONSTANTS_DTYPE)
    for name in CONSTANTS_DTYPE.names:
        rec[name] = getattr(rhs, name)
    return rec


def _advance_first(ca, y, v, p1, p2, s, sd, u, fe, n, h, p_min, p_max):
    """:func:`rk4_advance` on the first record of ``ca`` (compiled only)."""
    return _rk4_compiled(ca[0], y, v, p1, p2, s, sd, u, fe, n, h, p_min, p_max)


@lru_cache(maxsize=1)
def compiled_equations():
    """The model's scalar form compiled (numba): what the compiled loops call."""
    from hil import jit

    return jit.njit(_eq)


@lru_cache(maxsize=1)
def compiled_advance():
    """The compiled twin of :func:`rk4_advance` (numba; compiled on the first call or loaded
    from :mod:`hil.jit`'s cache)."""
    from hil import jit

    rk4 = jit.compile_like(rk4_advance, _eq=compiled_equations())
    return jit.compile_like(_advance_first, _rk4_compiled=rk4)


def plant_engine(requested: str = "auto") -> str:
    """The engine a :class:`Plant` runs: "numba" or "python", for ``requested`` "auto"
    (offline work: numba when its machine code is already in the cache; compiling takes
    seconds), "lockstep" (a lockstep bench: the same), "node" (a realtime 1 ms process: numba
    only with ``HIL_JIT=on``), "numba" or "python" (:func:`hil.jit.choose_engine`; ``hil jit``
    fills the cache)."""
    from hil import jit

    return jit.choose_engine(requested, "_advance_first")


#: A lockstep bench of at least this many simulated seconds (or without end) asks for the
#: compiled plant ("lockstep": where cached). Measured on 2 cores, 10 s of test 1 interleaved
#: (docs/hil.md, "Compiled loops"): 2.55x -> 3.15x real time once running for 0.95 s more
#: start-up (numba's import and cache load), repaid from about 13 s on (9 s in another
#: series); shorter runs (tests, fault matrix cases) keep the Python plant.
LOCKSTEP_COMPILED_MIN_S = 15.0


def bench_plant_request(lockstep: bool, duration_s: float | None,
                        run_duration_s: float | None = None) -> str:
    """The engine a bench node asks :class:`Plant` for: "lockstep" for a lockstep run of at
    least :data:`LOCKSTEP_COMPILED_MIN_S` s, else "node" (:func:`hil.jit.choose_engine`). The
    run's length is ``run_duration_s`` (a bench stopped from outside, as by ``hil run``) or
    else ``duration_s`` (None: until stopped)."""
    length = run_duration_s if run_duration_s is not None else duration_s
    if lockstep and (length is None or length >= LOCKSTEP_COMPILED_MIN_S):
        return "lockstep"
    return "node"


class ModelConstants:
    """The constants of :class:`_Rhs` for a batch of points, each a numpy array of shape (n,).

    Args:
        params: the points' bench parameters; they must share the spool model (``mode``).

    Attributes: those of :class:`_Rhs` (``S``, ``beta``, ``pP``, ...), as arrays; ``mode`` (int).
    """

    def __init__(self, params):
        rhs = [_Rhs(p) for p in params]
        if not rhs:
            raise ValueError("ModelConstants needs at least one point")
        modes = {r.mode for r in rhs}
        if len(modes) != 1:
            raise ValueError(f"a batch needs one spool model, got modes {sorted(modes)}")
        self.mode = rhs[0].mode
        for name in _CONSTANTS:
            setattr(self, name, np.array([getattr(r, name) for r in rhs], dtype=float))

    def __len__(self) -> int:
        return len(self.S)


def derivatives_array(c: ModelConstants, y, v, p1, p2, s, sd, u, f_ext):
    """The array form of the model (:func:`_equations` on numpy arrays over a batch).

    Args:
        c: the batch's constants.
        y, v, p1, p2, s, sd: states, arrays of shape (n,) (m, m/s, Pa, Pa, V, V/s).
        u: valve command (V) and f_ext: external force (N), arrays of shape (n,) or floats.

    Returns:
        The 6-tuple of derivatives (arrays, or 0.0 for the absent spool states).
    """
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        return _equations(c, y, v, p1, p2, s, sd, u, f_ext)


@lru_cache(maxsize=16)
def _rhs_for(params: BenchParams) -> _Rhs:
    return _Rhs(params)


def derivatives(t: float, x, u: float, params: BenchParams,
                external_force: float = 0.0) -> np.ndarray:
    """dx/dt of the bench model (eq. 49-55), the pure function.

    Args:
        t: time, s (the model is autonomous; kept for the (t, x, u, params) convention).
        x: state [y (m), v (m/s), p1 (Pa), p2 (Pa)] plus the spool states if any.
        u: valve command, V (used as given: saturation is the stepper's job).
        params: bench parameters.
        external_force: external load force along +y, N.

    Returns:
        dx/dt as a float array of the same length as ``x``.
    """
    rhs = _rhs_for(params)
    n = len(x)
    s = float(x[4]) if n > 4 else 0.0
    sd = float(x[5]) if n > 5 else 0.0
    d = rhs(float(x[0]), float(x[1]), float(x[2]), float(x[3]), s, sd, float(u),
            float(external_force))
    return np.array(d[:n], dtype=float)


def rest_state(params: BenchParams, y: float = 0.0) -> np.ndarray:
    """The state at rest at position ``y`` (m), valve closed, spool centred.

    The chamber pressures sum to p_P + p_T (a symmetric valve at null) and their difference holds
    the weight: S (p1 - p2) = M g.
    """
    mean = 0.5 * (params.supply_pressure + params.tank_pressure)
    half_dp = 0.5 * params.moving_mass * params.gravity / params.area
    x = np.zeros(params.n_states)
    x[0] = y
    x[2] = mean + half_dp
    x[3] = mean - half_dp
    return x


def hydraulic_natural_frequency(y: float, params: BenchParams) -> float:
    """Linearised hydraulic natural frequency omega_h(y), rad/s, valve closed.

    omega_h^2 = beta S^2 / M * (1/V1(y) + 1/V2(y)): the oil columns of both chambers as springs
    in parallel on the moving mass. Lowest near mid stroke, highest at the ends.

    Args:
        y: rod position, m (inside the stroke).
        params: bench parameters.
    """
    vol1, vol2 = params.chamber_volumes(y)
    return math.sqrt(params.bulk_modulus * params.area ** 2 / params.moving_mass
                     * (1.0 / vol1 + 1.0 / vol2))


def stiffness(params: BenchParams) -> dict:
    """The fastest rates of the model, 1/s (or rad/s for oscillatory modes).

    Returns:
        A dict with ``oscillatory`` (rad/s: the hydraulic mode at the worst end, stiffened by the
        end stop when in contact; and the second-order spool) and ``real`` (1/s: the laminar
        orifice around dp = 0 at full opening in the smallest volume, the dry-friction slope at
        v = 0, the end-stop damping, the first-order spool), each with its parts.
    """
    p = params
    half = p.half_stroke
    w_h = max(hydraulic_natural_frequency(-half, p), hydraulic_natural_frequency(half, p))
    w_stop = math.sqrt(w_h ** 2 + p.end_stop_stiffness / p.moving_mass)
    osc = {"hydraulic_end_of_stroke": w_h, "hydraulic_in_end_stop": w_stop}
    if p.spool_model == "second_order":
        osc["spool"] = p.spool_natural_frequency
    v_min = min(p.dead_volume_1, p.dead_volume_2)
    k_max = p.valve_gain * max(p.c1_star, p.c2_star) * p.rated_voltage
    real = {
        "laminar_orifice": p.bulk_modulus * k_max / math.sqrt(p.laminar_pressure_drop) / v_min,
        "dry_friction": (p.static_force / p.tanh_velocity + p.viscous) / p.moving_mass,
        "end_stop_damping": p.end_stop_damping / p.moving_mass,
    }
    if p.spool_model == "first_order":
        real["spool"] = 1.0 / p.spool_time_constant
    return {"oscillatory": osc, "real": real}


# RK4 limits used by choose_substeps: h*omega <= 0.5 keeps the amplitude error of an undamped
# mode below 3e-4 per step (RK4's is (h w)^6 / 144); h*lambda <= 1.5 keeps real modes well inside
# RK4's stability interval (-2.785, 0).
OSCILLATORY_LIMIT = 0.5
REAL_LIMIT = 1.5


def choose_substeps(params: BenchParams) -> int:
    """RK4 substeps per control period: ``params.substeps`` if set (> 0), else from the rates.

    n = max(ceil(T w_max / 0.5), ceil(T lambda_max / 1.5)) with T the period and w_max, lambda_max
    the fastest oscillatory and real rates of :func:`stiffness`.
    """
    if params.substeps > 0:
        return params.substeps
    rates = stiffness(params)
    w = max(rates["oscillatory"].values())
    lam = max(rates["real"].values())
    period = params.period
    return max(1, math.ceil(period * w / OSCILLATORY_LIMIT), math.ceil(period * lam / REAL_LIMIT))


class Plant:
    """Fixed-step RK4 stepper of the bench model, one control period per :meth:`step` call.

    Args:
        params: bench parameters (``params.period`` is the step; ``choose_substeps`` the substeps).
        x0: initial state (length 4, or ``params.n_states``); None for :func:`rest_state` at 0.
        substeps: override the number of RK4 substeps per period.

    Attributes (plain floats, read after each step):
        t (s), y (m), v (m/s), a (m/s^2), p1, p2 (Pa), spool (V equivalent; = u when static),
        u (V, the saturated command last applied), external_force (N, writable),
        end_stop_contact (-1 lower stop, 0 none, +1 upper stop), pressure_clamps (count).
    """

    def __init__(self, params: BenchParams, x0=None, substeps: int | None = None,
                 engine: str = "python"):
        self.params = params
        self._rhs = _rhs_for(params)
        self.engine = plant_engine(engine)
        if self.engine == "numba":
            from hil.jit import signals_held

            with signals_held():
                self._advance, self._c = compiled_advance(), constants_array(params)
                # the first call loads the machine code (~0.5 s): here, not in the first period
                self._advance(self._c, 0.0, 0.0, params.tank_pressure, params.tank_pressure,
                              0.0, 0.0, 0.0, 0.0, 0, 1e-4, params.tank_pressure,
                              params.supply_pressure)
        else:
            self._advance, self._c = rk4_advance, self._rhs
        self.substeps = int(substeps) if substeps else choose_substeps(params)
        self.period = params.period
        self._h = self.period / self.substeps
        self._u_max = params.rated_voltage
        self._p_min = params.tank_pressure
        self._p_max = params.supply_pressure
        self._n = params.n_states
        self.external_force = 0.0
        self.reset(x0)

    def reset(self, x0=None) -> None:
        """Restart at ``x0`` (default: at rest at mid stroke), t = 0, counters cleared."""
        x = rest_state(self.params) if x0 is None else np.asarray(x0, dtype=float)
        if x.shape not in ((4,), (self._n,)):
            raise ValueError(f"x0 must have 4 or {self._n} elements, got shape {x.shape}")
        full = [0.0] * 6
        for i, value in enumerate(x):
            full[i] = float(value)
        self.y, self.v, self.p1, self.p2, self.spool, self._spool_rate = full
        self.t = 0.0
        self.u = 0.0
        self.pressure_clamps = 0
        self.a = self._rhs(self.y, self.v, self.p1, self.p2, self.spool, self._spool_rate,
                           self.spool, self.external_force)[1]
        self.end_stop_contact = self._contact(self.y)

    @property
    def state(self) -> np.ndarray:
        """A copy of the state vector (length ``params.n_states``)."""
        return np.array([self.y, self.v, self.p1, self.p2, self.spool,
                         self._spool_rate][:self._n])

    def _contact(self, y: float) -> int:
        half = self.params.half_stroke
        return 1 if y > half else (-1 if y < -half else 0)

    def step(self, u: float, dt: float | None = None) -> None:
        """Advance by one period (or ``dt`` s) with the valve command ``u`` (V) held constant.

        With ``dt``, the substep count is chosen so that no substep is longer than the nominal
        ``period / substeps`` (a 20 ms late cycle is integrated as stably as a 1 ms one); a
        ``dt <= 0`` does nothing. ``u`` is saturated at the rated voltage (the valve amplifier's limit); a non-finite ``u``
        is treated as 0 V (a centred spool), never integrated.
        """
        if not (u == u) or u in (math.inf, -math.inf):  # NaN or inf: centre the spool
            u = 0.0
        elif u > self._u_max:
            u = self._u_max
        elif u < -self._u_max:
            u = -self._u_max
        self.u = u
        if dt is None:
            n = self.substeps
            h = self._h
        else:
            # Any dt (a late or early period): never a substep longer than the nominal one, so
            # RK4 stays inside its stability limits however long the step.
            if not dt > 0.0:
                return
            n = max(1, math.ceil(dt / self._h - 1e-9))
            h = dt / n
        (self.y, self.v, self.p1, self.p2, s, self._spool_rate, self.a,
         clamps) = self._advance(self._c, self.y, self.v, self.p1, self.p2, self.spool,
                                 self._spool_rate, u, self.external_force, n, h, self._p_min,
                                 self._p_max)
        self.pressure_clamps += clamps
        self.spool = u if self._n == 4 else s
        self.t += self.period if dt is None else dt
        y = self.y
        self.end_stop_contact = self._contact(y)
