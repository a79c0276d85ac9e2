"""Machine code for the model's hot loops (numba), cached on disk, never a second copy of the maths.

Three loops are compiled: the batched closed loop (:mod:`hil.mil.kernel`), the bench plant's RK4
period (:func:`bench_sim.model.rk4_advance`, what the bench process steps every 1 ms) and the
controller's nominal-model integration (:func:`hil.control.predictor.nominal_advance`, three times
per cycle in the predictor). Each is written once in plain Python; numba compiles that very
function (its globals rebound to compiled callees by :func:`compile_like`), and the Python form
stays the reference the tests compare against (bit for bit: same operations, same libm).

The cache: numba compiles on first use (seconds to tens of seconds) and keeps the machine code
in ``$HIL_NUMBA_CACHE`` (default ``~/.cache/hil/numba``), in a folder named by a hash of the
sources it compiles and of numba's version: numba's own cache only watches the file of the
function it caches, so without that an edit of the model could meet stale machine code.

Nothing compiles on its own by default (seconds of pause): offline work (`hil simulate`, the
sweeps) takes the compiled form when it is already in the cache (:func:`cached`) and runs the
Python form otherwise; the 1 ms bench and controller processes run the Python form unless
``HIL_JIT=on`` (numba's import and cache load cost them about 3.5 s of start-up for little
gain: :func:`choose_engine`); each says which it ran (``plant_engine`` in bench.json,
``predictor_engine`` in the controller's summary, ``plant_engine`` in a simulation's info).
``hil jit`` compiles everything into the cache (``make`` runs it). ``HIL_JIT=off`` runs every
loop in its Python form; ``HIL_JIT=on`` compiles where the cache is cold.
"""
from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib.metadata
import importlib.util
import os
import signal
import threading
import types
from pathlib import Path

__all__ = ["available", "cache_dir", "cached", "choose_engine", "compile_like", "njit",
           "SOURCES"]

#: the modules whose text names the cache folder: every source numba compiles
SOURCES = ("bench_sim/model.py", "hil/control/backstepping.py", "hil/control/predictor.py",
           "hil/dual.py", "hil/mil/kernel.py", "hil/jit.py")
_ROOT = Path(__file__).resolve().parent.parent


def available() -> bool:
    """True if numba is importable (without importing it: that takes ~0.5 s)."""
    return importlib.util.find_spec("numba") is not None


def _numba_version() -> str:
    try:
        return importlib.metadata.version("numba")
    except importlib.metadata.PackageNotFoundError:
        return "none"


def cache_dir() -> Path:
    """The on-disk cache folder for the current sources and numba version (importing numba is
    not needed to name it, so :func:`cached` is cheap)."""
    digest = hashlib.sha256(_numba_version().encode())
    for rel in SOURCES:
        digest.update((_ROOT / rel).read_bytes())
    root = Path(os.environ.get("HIL_NUMBA_CACHE") or Path.home() / ".cache" / "hil" / "numba")
    return root / digest.hexdigest()[:16]


@functools.lru_cache(maxsize=1)
def _numba():
    """numba, imported on first need, its cache pointed at :func:`cache_dir`; and whether the
    cache folder could be made (else compiled code lives in this process only)."""
    import numba

    try:
        folder = cache_dir()
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return numba, False
    numba.config.CACHE_DIR = str(folder)
    return numba, True


@contextlib.contextmanager
def signals_held():
    """SIGINT and SIGTERM held back while numba compiles or loads machine code, and delivered
    as soon as it is done.

    A Ctrl-C that landed inside numba's first call was seen lost (the run went on) or escaping
    the command's handler (exit by the signal, not 130) about once in eight tries of `hil
    simulate`; held, it becomes the usual KeyboardInterrupt (or the handler's action) right
    after the load (a few tenths of a second later). Held by a Python handler that only notes
    the signal, not by blocking it: a process-directed signal blocked in the main thread is
    delivered through any other thread, and Python then runs the handler in the main thread all
    the same. Outside the main thread (where Python handles no signals) it does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    from hil.procs import handlers_restored

    pending: list[int] = []

    def note(signum, _frame):
        pending.append(signum)

    try:
        with handlers_restored((signal.SIGINT, signal.SIGTERM)):
            signal.signal(signal.SIGINT, note)
            signal.signal(signal.SIGTERM, note)
            yield
    finally:
        for sig in dict.fromkeys(pending):   # under the handlers put back
            signal.raise_signal(sig)


def njit(fn=None, **options):
    """``numba.njit`` with this project's cache and ``error_model="numpy"`` (a division by zero
    gives inf/nan as in numpy, no exception: the same as the array form)."""
    numba, can_cache = _numba()
    options.setdefault("cache", can_cache)
    options.setdefault("error_model", "numpy")
    if fn is None:
        return lambda f: numba.njit(**options)(f)
    return numba.njit(**options)(fn)


def compile_like(fn: types.FunctionType, **callees):
    """Compile ``fn`` with some of its global names bound to other (compiled) functions.

    The plain-Python ``fn`` calls e.g. ``_eq`` (the model's scalar form); its compiled twin is
    the same code object with ``_eq`` bound to ``njit(_eq)``, so the loop is written once.
    """
    glb = dict(fn.__globals__)
    glb.update(callees)
    twin = types.FunctionType(fn.__code__, glb, fn.__name__, fn.__defaults__, fn.__closure__)
    twin.__module__ = fn.__module__
    twin.__qualname__ = fn.__qualname__
    return njit(twin)


def _numba_subfolder(py_file: Path) -> str:
    """The subfolder numba's user-provided cache locator keeps a source file's entries in:
    ``<parent dir name>_<sha1 of the dir>`` (numba.core.caching, ``get_suitable_cache_subpath``):
    two checkouts of the same sources share the hashed folder but not their entries."""
    folder = os.path.dirname(os.path.abspath(py_file))
    return "_".join([os.path.split(folder)[-1], hashlib.sha1(folder.encode()).hexdigest()])


#: compiled function -> the source file that defines it (where numba's index lives)
_DEFINED_IN = {"_advance_first": "bench_sim/model.py", "_nominal_first": "hil/control/predictor.py",
               "_kernel": "hil/mil/kernel.py"}


def cached(name: str) -> bool:
    """True if the compiled form of function ``name`` (a key of :data:`_DEFINED_IN`) is in the
    cache for the current sources and this checkout (numba's index file
    ``<module>.<name>-<line>.py3X.nbi``), so that loading it costs milliseconds, not a
    compilation. Never imports numba."""
    if not available():
        return False
    try:
        folder = cache_dir() / _numba_subfolder(_ROOT / _DEFINED_IN[name])
    except OSError:
        return False
    return folder.is_dir() and any(folder.glob(f"*.{name}-*.nbi"))


def choose_engine(requested: str, name: str) -> str:
    """The engine ("numba" or "python") a loop whose compiled function is ``name`` runs.

    ``requested``: "python"; "numba" (compiles if it must); or one that ``$HIL_JIT`` decides
    ("off": python, "on": numba, "auto", the default, as follows): "auto" (offline work: `hil
    simulate`, sweeps) and "lockstep" (the bench of a lockstep run of 15 s or more:
    :func:`bench_sim.model.bench_plant_request`) numba where cached, "node" (the realtime bench
    and controller, the lockstep controller, short lockstep benches) python. A lockstep bench
    integrates the plant while the controller computes, and in Python (~140 us a period here)
    that is the longer of the two: compiled, lockstep ran 2.55x -> 3.15x real time for 0.95 s
    more start-up (numba's import and cache load; docs/hil.md, "Compiled loops"). The realtime
    nodes have the whole period and would only pay the start-up; the controller's compiled
    predictor gained another 10% for 1.8 s more.

    Raises:
        ValueError: an unknown value (naming ``HIL_JIT`` if it came from there), or numba asked
        for and not installed.
    """
    if requested not in ("auto", "lockstep", "node", "numba", "python"):
        raise ValueError(f"engine must be auto, lockstep, node, numba or python, got "
                         f"{requested!r}")
    if requested in ("auto", "lockstep", "node"):
        policy = os.environ.get("HIL_JIT", "auto").strip().lower() or "auto"
        if policy not in ("auto", "on", "off"):
            raise ValueError(f"HIL_JIT={policy!r}: expected auto, on or off")
        if policy == "off" or not available():
            return "python"
        if policy == "auto":
            return "numba" if requested != "node" and cached(name) else "python"
        requested = "numba"
    if not available():
        raise ValueError("engine numba: numba is not installed")
    return requested
