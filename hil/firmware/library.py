"""The firmware's shared library: where it is, building it, loading it, calling into it.

:func:`load` finds ``firmware_ref/build/libhilfw.so`` (or ``libhilfw_f32.so`` for the
single-precision build), building it with ``make -C firmware_ref shared`` when it is missing or
older than its sources and a C compiler is there; otherwise it raises
:class:`hil.errors.UserInputError` saying what to install. :data:`SIGNATURES` declares every
exported function (a wrong call then fails loudly); :func:`c_call` calls one with Python values,
as the registries' firmware hooks describe them.

Everything crosses the boundary as C ``double`` (the library converts to its own real type
inside), so the same Python code drives both precisions.
"""
from __future__ import annotations

import ctypes
import fcntl
import numbers
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any, Callable, Sequence

from hil.errors import UserInputError
from hil.paths import FIRMWARE, SOURCE_ROOT, firmware_build_dir

__all__ = ["PRECISIONS", "SIGNATURES", "library_path", "build", "build_program", "load",
           "c_call"]

#: precision name -> shared library file name under firmware_ref/build/
PRECISIONS = {"double": "libhilfw.so", "single": "libhilfw_f32.so"}

_c_double_p = ctypes.POINTER(ctypes.c_double)
_c_uint8_p = ctypes.POINTER(ctypes.c_uint8)

_loaded: dict[str, ctypes.CDLL] = {}


def library_path(precision: str = "double") -> Path:
    """Path of the shared library of one precision ("double" or "single")."""
    try:
        name = PRECISIONS[precision]
    except KeyError:
        raise UserInputError(f"firmware precision must be one of {', '.join(PRECISIONS)}, "
                             f"got {precision!r}") from None
    return build_dir() / name


def build_dir() -> Path:
    """The build folder: ``<FIRMWARE>/build`` for sources in a checkout (or a copy of them),
    a user cache for the sources an installed package ships (:func:`hil.paths.firmware_build_dir`)."""
    if SOURCE_ROOT is None and FIRMWARE.resolve() == _SHIPPED:
        return firmware_build_dir()
    return FIRMWARE / "build"


_SHIPPED = FIRMWARE.resolve()


def _sources(program: bool = False) -> list[Path]:
    subs = ("src", "include", "linux") if program else ("src", "include")
    return [p for sub in subs for p in (FIRMWARE / sub).rglob("*")
            if p.suffix in (".c", ".h")] + [FIRMWARE / "Makefile"]


def _stale(artifact: Path, program: bool = False) -> bool:
    if not artifact.exists():
        return True
    built = artifact.stat().st_mtime
    return any(p.stat().st_mtime > built for p in _sources(program) if p.exists())


def build(precision: str = "double", force: bool = False) -> Path:
    """Build the shared library of ``precision`` if it is missing or stale; return its path.

    Holds an exclusive lock on ``firmware_ref/build/.lock`` while ``make`` runs, so parallel
    test processes do not build over each other.

    Raises:
        UserInputError: no ``make`` or C compiler, or the build failed (its output is included).
    """
    return _make("shared", library_path(precision), force)


def build_program(force: bool = False) -> Path:
    """Build ``hilfw-controller`` (``make -C firmware_ref linux``) if it is missing or older than
    its sources (the Linux program's included); return its path. Same lock and errors as
    :func:`build`."""
    return _make("linux", build_dir() / "hilfw-controller", force)


def _make(target: str, artifact: Path, force: bool) -> Path:
    program = target == "linux"
    if not force and not _stale(artifact, program):
        return artifact
    if not (FIRMWARE / "Makefile").exists():
        raise UserInputError(f"{FIRMWARE}: firmware sources not found (no Makefile)")
    make = shutil.which("make")
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if make is None or cc is None:
        raise UserInputError(
            f"{artifact} is missing and cannot be built here: need `make` and a C compiler "
            f"(Debian/Ubuntu: apt-get install build-essential), or build it elsewhere with "
            f"`make -C {FIRMWARE} {target}`")
    artifact.parent.mkdir(parents=True, exist_ok=True)
    with open(artifact.parent / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if force or _stale(artifact, program):
                proc = subprocess.run([make, "-C", str(FIRMWARE), target,
                                       f"B={artifact.parent}"], capture_output=True, text=True)
                if proc.returncode != 0:
                    raise UserInputError(
                        f"building {artifact} failed (make -C {FIRMWARE} {target}, exit "
                        f"{proc.returncode}):\n{proc.stdout[-2000:]}{proc.stderr[-2000:]}")
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return artifact


def load(precision: str = "double", build_if_needed: bool = True) -> ctypes.CDLL:
    """The firmware's shared library of ``precision``, loaded once per process.

    Args:
        precision: "double" (default) or "single" (built with -DHILFW_SINGLE_PRECISION).
        build_if_needed: build with make when missing or stale (default True).

    Raises:
        UserInputError: the library is missing and cannot be built, or cannot be loaded.
    """
    if precision in _loaded:
        return _loaded[precision]
    lib_path = build(precision) if build_if_needed else library_path(precision)
    if not lib_path.exists():
        raise UserInputError(f"{lib_path} not found: build it with `make -C {FIRMWARE} shared`")
    try:
        lib = ctypes.CDLL(str(lib_path))
    except OSError as exc:
        raise UserInputError(f"{lib_path}: cannot be loaded: {exc}") from None
    _declare(lib)
    _loaded[precision] = lib
    return lib


def _signatures() -> dict[str, tuple[Any, list]]:
    u8, u32, i32 = ctypes.c_uint8, ctypes.c_uint32, ctypes.c_int
    vp, dp, i64p = ctypes.c_void_p, _c_double_p, ctypes.POINTER(ctypes.c_int64)
    d, b, size = ctypes.c_double, ctypes.c_bool, ctypes.c_size_t
    return {
        "hilfw_precision": (ctypes.c_char_p, []),
        "hilfw_diff_sizeof": (size, []), "hilfw_traj_sizeof": (size, []),
        "hilfw_ctl_sizeof": (size, []), "hilfw_sup_sizeof": (size, []),
        "hilfw_diff_init_st": (b, [vp, d, d, d, b]),
        "hilfw_diff_init_levant": (b, [vp, d, i32, dp]),
        "hilfw_diff_init_2od": (b, [vp, d, d, d, d]),
        "hilfw_diff_init_n1od": (b, [vp, d, d, dp, d, dp]),
        "hilfw_diff_init_n2od": (b, [vp, d, d, d, dp, d, dp]),
        "hilfw_diff_init_cascade": (b, [vp, vp, vp]),
        "hilfw_diff_reset": (None, [vp]),
        "hilfw_diff_set_output": (None, [vp, b]),
        "hilfw_diff_get_order": (i32, [vp]),
        "hilfw_diff_get_dynamic_gains": (None, [vp, dp]),
        "hilfw_diff_run": (size, [vp, dp, size, dp]),
        "hilfw_traj_constant": (None, [vp, d]),
        "hilfw_traj_sine": (b, [vp, d, d, d, d, d]),
        "hilfw_traj_multisine": (b, [vp, i32, dp, dp, dp, d, d]),
        "hilfw_traj_step": (b, [vp, d, d, d, d]),
        "hilfw_traj_steps": (b, [vp, i32, dp, dp, d]),
        "hilfw_traj_run": (None, [vp, dp, size, dp]),
        "hilfw_traj_set_ramp_in": (b, [vp, d, d]),
        "hilfw_ctl_set_trajectory": (None, [vp, vp]),
        "hilfw_law_run": (None, [dp, dp, size, dp]),
        "hilfw_ctl_init_d": (b, [vp, dp, vp, vp, d]),
        "hilfw_ctl_reset": (None, [vp]),
        "hilfw_ctl_step_d": (d, [vp, d, d, d, d]),
        "hilfw_ctl_outputs": (None, [vp, dp]),
        "hilfw_ctl_fault_count": (u32, [vp]),
        "hilfw_ctl_run": (None, [vp, dp, size, dp]),
        "hilfw_ctl_run_u": (None, [vp, dp, size, dp]),
        "hilfw_pred_sizeof": (size, []),
        "hilfw_pred_init": (b, [vp, dp, dp, dp]),
        "hilfw_ctl_set_predictor": (None, [vp, vp]),
        "hilfw_ctl_timing_d": (None, [vp, ctypes.c_int64, ctypes.c_int64, ctypes.c_int64, i32,
                                      ctypes.c_int64]),
        "hilfw_ctl_mark_late": (None, [vp]),
        "hilfw_ctl_run_timed": (None, [vp, dp, size, dp]),
        "hilfw_sup_init_d": (None, [vp, dp]),
        "hilfw_sup_status": (None, [vp, i64p]),
        "hilfw_sup_arm": (b, [vp, ctypes.c_int64, ctypes.c_int64]),
        "hilfw_sup_rearm": (b, [vp, ctypes.c_int64, ctypes.c_int64]),
        "hilfw_sup_trip": (b, [vp, i32, ctypes.c_int64, ctypes.c_int64, ctypes.c_int64]),
        "hilfw_sup_stop": (None, [vp, ctypes.c_int64, ctypes.c_int64]),
        "hilfw_sup_tracking": (b, [vp, d, ctypes.c_int64, ctypes.c_int64]),
        "hilfw_node_sizeof": (size, []),
        "hilfw_node_init_d": (None, [vp, vp, dp, dp]),
        "hilfw_node_run": (None, [vp, i64p, dp, size, dp]),
        "hilfw_crc8": (u8, [_c_uint8_p, ctypes.c_size_t]),
        "hilfw_frame_crc": (u8, [u32, _c_uint8_p]),
        "hilfw_frame_signal_count": (i32, [u32]),
        "hilfw_frame_pack_values": (i32, [u32, _c_double_p, u8, _c_uint8_p]),
        "hilfw_frame_unpack_values": (i32, [u32, _c_uint8_p, _c_double_p]),
        "hilfw_guard_sizeof": (ctypes.c_size_t, []),
        "hilfw_guard_init": (ctypes.c_bool, [ctypes.c_void_p, u32, u8, u8, u32, ctypes.c_bool]),
        "hilfw_guard_reset": (None, [ctypes.c_void_p]),
        "hilfw_guard_check": (i32, [ctypes.c_void_p, _c_uint8_p, u8, u32, ctypes.c_uint64]),
        "hilfw_guard_counts": (None, [ctypes.c_void_p, ctypes.POINTER(u32)]),
    }


#: name -> (restype, argtypes) of every function the library exports.
SIGNATURES = _signatures()


def _declare(lib: ctypes.CDLL) -> None:
    """argtypes/restype of every exported function (a wrong call then fails loudly)."""
    for name, (restype, argtypes) in SIGNATURES.items():
        fn = getattr(lib, name, None)
        if fn is None:
            continue  # declared when the library has it (older builds of the library)
        fn.restype = restype
        fn.argtypes = argtypes


# --- C values ------------------------------------------------------------------------------------

def _opaque(nbytes: int):
    """An 8-byte aligned, zeroed buffer of at least ``nbytes`` for an opaque C struct."""
    return (ctypes.c_double * ((nbytes + 7) // 8))()


def _doubles(values) -> ctypes.Array:
    values = [float(v) for v in values]
    return (ctypes.c_double * max(1, len(values)))(*values)


def _as_c(array, dtype=None):
    """A C-contiguous numpy array and a ctypes pointer to its data."""
    import numpy as np

    a = np.ascontiguousarray(array, dtype=np.float64 if dtype is None else dtype)
    ptype = _c_double_p if a.dtype == np.float64 else ctypes.POINTER(ctypes.c_int64)
    return a, a.ctypes.data_as(ptype)


def c_call(lib: ctypes.CDLL, function: str, state, args: Sequence[Any],
           other: Callable[[Any], Any] | None = None):
    """Call ``function(state, *args)`` of the library, with Python values as C values.

    A bool becomes a C ``bool``, an integer an ``int``, a real number a ``double``, a sequence
    of numbers a ``const double *`` (to a copy), None a NULL pointer; any other object is given
    to ``other`` (e.g. a differentiator block -> a pointer to its C twin). A function not in
    :data:`SIGNATURES` is called as returning ``bool`` (every init function does).

    Returns:
        What the C function returns (None for a void function).

    Raises:
        UserInputError: the library has no such function (an older build: rebuild it).
    """
    fn = getattr(lib, function, None)
    if fn is None:
        raise UserInputError(f"the firmware library has no function {function} (rebuild it: "
                             f"make -C {FIRMWARE} shared)")
    if function not in SIGNATURES:
        fn.restype = ctypes.c_bool
    values = []
    for a in args:
        if a is None:
            values.append(None)
        elif isinstance(a, bool):
            values.append(ctypes.c_bool(a))
        elif isinstance(a, numbers.Integral):
            values.append(ctypes.c_int(int(a)))
        elif isinstance(a, numbers.Real):
            values.append(ctypes.c_double(float(a)))
        elif isinstance(a, Sequence) and not isinstance(a, str) or hasattr(a, "__array__"):
            values.append(_doubles(a))
        elif other is not None:
            values.append(other(a))
        else:
            raise TypeError(f"{function}: cannot pass {a!r} to C")
    return fn(state, *values)
