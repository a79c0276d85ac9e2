"""The C library, loaded once per process for the few calls Python's ``os`` module lacks.

``ctypes.util.find_library("c")`` runs ``/sbin/ldconfig -p`` in a subprocess on every call
(0.1-0.2 s here, three times per node process at import); on Linux the C library's soname is
``libc.so.6`` (glibc and musl's compatibility name alike), so that is tried first and
``find_library`` only if it fails (another platform, an odd libc).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import sys
from functools import lru_cache

__all__ = ["libc"]


@lru_cache(maxsize=2)
def libc(use_errno: bool = False) -> ctypes.CDLL | None:
    """The C library (``ctypes.CDLL``), or None when there is none to load.

    Args:
        use_errno: load it with ``use_errno=True`` (``ctypes.get_errno()`` after a call); a
            separate handle, so that the 1 ms path's calls do not pay for errno swapping.
    """
    if sys.platform.startswith("linux"):
        try:
            return ctypes.CDLL("libc.so.6", use_errno=use_errno)
        except OSError:
            pass
    name = ctypes.util.find_library("c")   # runs ldconfig: only when the soname failed
    if name is None:
        return None
    try:
        return ctypes.CDLL(name, use_errno=use_errno)
    except OSError:
        return None
