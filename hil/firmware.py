"""The C reference firmware (``firmware_ref/``) from Python, through ctypes.

Software in the loop: the same control step that would be flashed on a target, called from the
Python control process. :func:`load` finds ``firmware_ref/build/libhilfw.so`` (or
``libhilfw_f32.so`` for the single-precision build), building it with ``make -C firmware_ref
shared`` when it is missing or older than its sources and a C compiler is there; otherwise it
raises :class:`hil.errors.UserInputError` saying what to install.

Everything crosses the boundary as C ``double`` (the library converts to its own real type
inside), so the same Python code drives both precisions.
"""
from __future__ import annotations

import ctypes
import fcntl
import os
import shutil
import subprocess
from pathlib import Path

from hil.errors import UserInputError
from hil.paths import FIRMWARE

__all__ = ["PRECISIONS", "library_path", "build", "load", "FirmwareFrames", "FirmwareGuard"]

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
    return FIRMWARE / "build" / name


def _sources() -> list[Path]:
    return [p for sub in ("src", "include") for p in (FIRMWARE / sub).rglob("*")
            if p.suffix in (".c", ".h")] + [FIRMWARE / "Makefile"]


def _stale(lib: Path) -> bool:
    if not lib.exists():
        return True
    built = lib.stat().st_mtime
    return any(p.stat().st_mtime > built for p in _sources() if p.exists())


def build(precision: str = "double", force: bool = False) -> Path:
    """Build the shared library of ``precision`` if it is missing or stale; return its path.

    Holds an exclusive lock on ``firmware_ref/build/.lock`` while ``make`` runs, so parallel
    test processes do not build over each other.

    Raises:
        UserInputError: no ``make`` or C compiler, or the build failed (its output is included).
    """
    lib = library_path(precision)
    if not force and not _stale(lib):
        return lib
    if not (FIRMWARE / "Makefile").exists():
        raise UserInputError(f"{FIRMWARE}: firmware sources not found (no Makefile)")
    make = shutil.which("make")
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if make is None or cc is None:
        raise UserInputError(
            f"{lib} is missing and cannot be built here: need `make` and a C compiler "
            f"(Debian/Ubuntu: apt-get install build-essential), or build it elsewhere with "
            f"`make -C {FIRMWARE} shared`")
    lib.parent.mkdir(parents=True, exist_ok=True)
    with open(lib.parent / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if force or _stale(lib):
                proc = subprocess.run([make, "-C", str(FIRMWARE), "shared"], capture_output=True,
                                      text=True)
                if proc.returncode != 0:
                    raise UserInputError(
                        f"building {lib} failed (make -C {FIRMWARE} shared, exit "
                        f"{proc.returncode}):\n{proc.stdout[-2000:]}{proc.stderr[-2000:]}")
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return lib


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


def _declare(lib: ctypes.CDLL) -> None:
    """argtypes/restype of every exported function (a wrong call then fails loudly)."""
    u8, u32, i32 = ctypes.c_uint8, ctypes.c_uint32, ctypes.c_int
    sigs = {
        "hilfw_crc8": (u8, [_c_uint8_p, ctypes.c_size_t]),
        "hilfw_frame_crc": (u8, [u32, _c_uint8_p]),
        "hilfw_frame_signal_count": (i32, [u32]),
        "hilfw_frame_pack_values": (i32, [u32, _c_double_p, u8, _c_uint8_p]),
        "hilfw_frame_unpack_values": (i32, [u32, _c_uint8_p, _c_double_p]),
        "hilfw_guard_sizeof": (ctypes.c_size_t, []),
        "hilfw_guard_init": (ctypes.c_bool, [ctypes.c_void_p, u32, u8, u8, ctypes.c_bool]),
        "hilfw_guard_reset": (None, [ctypes.c_void_p]),
        "hilfw_guard_check": (i32, [ctypes.c_void_p, _c_uint8_p, u8, u32]),
        "hilfw_guard_counts": (None, [ctypes.c_void_p, ctypes.POINTER(u32)]),
    }
    for name, (restype, argtypes) in sigs.items():
        fn = getattr(lib, name, None)
        if fn is None:
            continue  # declared when the library has it (older builds of the library)
        fn.restype = restype
        fn.argtypes = argtypes


class FirmwareFrames:
    """The firmware's frame codec, by identifier, with values in DBC signal order (SI units).

    For tests and tools: ``pack(can_id, values, counter) -> bytes`` and
    ``unpack(can_id, data) -> tuple`` (payload signals only; the counter is ``data[6]``).
    """

    def __init__(self, precision: str = "double"):
        self.lib = load(precision)
        self._values = (ctypes.c_double * 4)()
        self._buf = (ctypes.c_uint8 * 8)()

    def signal_count(self, can_id: int) -> int:
        """Number of payload signals of ``can_id``, or -1 if the firmware does not know it."""
        return self.lib.hilfw_frame_signal_count(can_id)

    def pack(self, can_id: int, values, counter: int) -> bytes:
        """8 bytes packed by the firmware (counter and CRC included)."""
        n = self.signal_count(can_id)
        if n < 0 or len(values) != n:
            raise ValueError(f"frame 0x{can_id:03X}: firmware expects {n} values, got {values!r}")
        for i, v in enumerate(values):
            self._values[i] = float(v)
        self.lib.hilfw_frame_pack_values(can_id, self._values, counter & 0xFF, self._buf)
        return bytes(self._buf)

    def unpack(self, can_id: int, data: bytes) -> tuple[float, ...]:
        """Payload signals of ``data`` decoded by the firmware."""
        if len(data) != 8:
            raise ValueError(f"frame 0x{can_id:03X}: need 8 bytes, got {len(data)}")
        buf = (ctypes.c_uint8 * 8).from_buffer_copy(bytes(data))
        n = self.lib.hilfw_frame_unpack_values(can_id, buf, self._values)
        if n < 0:
            raise ValueError(f"frame 0x{can_id:03X}: unknown to the firmware")
        return tuple(self._values[i] for i in range(n))

    def frame_crc(self, can_id: int, data: bytes) -> int:
        """The firmware's CRC byte for ``data`` (bytes 0..6 used) under ``can_id``."""
        buf = (ctypes.c_uint8 * 8).from_buffer_copy(bytes(data[:8]).ljust(8, b"\0"))
        return self.lib.hilfw_frame_crc(can_id, buf)


#: Frame kind flags of hilfw_guard_check (firmware_ref/include/hilfw/e2e.h).
FRAME_REMOTE, FRAME_FD, FRAME_EXTENDED = 0x1, 0x2, 0x4


class FirmwareGuard:
    """The firmware's E2E receive check (``hilfw_guard``) of one identifier.

    Same rules and reason codes as :class:`hil.frames.FrameGuard` (without the optional age
    check). ``check(data, flags=0) -> reason``; ``counts()`` as a list by reason code plus
    ``lost``, ``skips``, ``resyncs``.
    """

    N_COUNTS = 12  # 9 reasons + lost + skips + resyncs

    def __init__(self, can_id: int, max_delta: int = 15, resync_after: int = 3,
                 check_sequence: bool = True, precision: str = "double"):
        self.lib = load(precision)
        self._state = ctypes.create_string_buffer(self.lib.hilfw_guard_sizeof())
        if not self.lib.hilfw_guard_init(self._state, can_id, max_delta, resync_after,
                                         check_sequence):
            raise ValueError(f"bad guard settings: max_delta {max_delta}, "
                             f"resync_after {resync_after}")
        self._buf = (ctypes.c_uint8 * 64)()
        self._counts = (ctypes.c_uint32 * self.N_COUNTS)()

    def check(self, data: bytes, flags: int = 0) -> int:
        """Classify one frame's data (any length up to 64 bytes); returns the reason code."""
        n = len(data)
        ctypes.memmove(self._buf, bytes(data), n)
        return self.lib.hilfw_guard_check(self._state, self._buf, n, flags)

    def reset(self) -> None:
        """Forget the sequence state (counters are kept)."""
        self.lib.hilfw_guard_reset(self._state)

    def counts(self) -> list[int]:
        """Counters: 9 by reason code (hil.frames.REASONS order), then lost, skips, resyncs."""
        self.lib.hilfw_guard_counts(self._state, self._counts)
        return list(self._counts)
