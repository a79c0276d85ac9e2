"""Preallocated per-cycle records in a memory-mapped ``.npy`` file (crash-safe, no writer thread).

The loop stores fields straight into a shared file mapping, preallocated and pre-touched at
start-up: no system call, allocation or lock per cycle. Records completed before a crash (even a
SIGKILL) are in the file, because the kernel owns the dirty pages. Each record has a ``valid``
byte written last and a ``cycle`` number; when more cycles than ``capacity`` are written the file
is a ring (slot = cycle % capacity). :func:`load_records` returns the valid records in cycle order.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hil.errors import UserInputError

__all__ = ["MappedRecords", "load_records"]


class MappedRecords:
    """A preallocated ring of records backed by a ``.npy`` file.

    Args:
        path: file to create (overwritten).
        dtype: structured dtype; must have ``cycle`` (int) and ``valid`` (u1) fields.
        capacity: number of slots.

    Attributes:
        views: field name -> 1-D view, for fast scalar stores in the loop.
    """

    def __init__(self, path: str | Path, dtype: np.dtype, capacity: int):
        if capacity < 1:
            raise UserInputError(f"record capacity must be >= 1, got {capacity}")
        if "cycle" not in dtype.names or "valid" not in dtype.names:
            raise ValueError("dtype needs 'cycle' and 'valid' fields")
        self.path = Path(path)
        self.dtype = dtype
        self.capacity = int(capacity)
        self._array = np.lib.format.open_memmap(self.path, mode="w+", dtype=dtype,
                                                shape=(self.capacity,))
        self._array[:] = np.zeros(1, dtype=dtype)  # pre-touch every page now, not in the loop
        self._array.flush()
        self.views = {name: self._array[name] for name in dtype.names}

    def flush(self) -> None:
        """msync the mapping (not for the 1 ms path)."""
        if self._array is not None:
            self._array.flush()

    def close(self) -> None:
        """Flush and release the mapping (views held elsewhere keep it alive until dropped)."""
        if self._array is not None:
            self._array.flush()
            self.views = {}
            mm = getattr(self._array, "_mmap", None)
            self._array = None
            if mm is not None:
                try:
                    mm.close()
                except BufferError:
                    pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def load_records(path: str | Path, dtype: np.dtype | None = None, what: str = "record log"
                 ) -> np.ndarray:
    """The valid records of a :class:`MappedRecords` file, sorted by cycle.

    Raises:
        UserInputError: missing file, not a .npy file, or (if ``dtype`` is given) another layout.
    """
    path = Path(path)
    try:
        array = np.load(path, mmap_mode="r")
    except FileNotFoundError:
        raise UserInputError(f"{path}: {what} not found") from None
    except (ValueError, OSError) as exc:
        raise UserInputError(f"{path}: not a .npy {what} ({exc})") from None
    if dtype is not None and array.dtype != dtype:
        raise UserInputError(f"{path}: unexpected record layout {array.dtype}; expected {dtype}")
    if array.dtype.names is None or "valid" not in array.dtype.names:
        raise UserInputError(f"{path}: not a {what} (no 'valid' field)")
    valid = np.array(array[array["valid"] == 1])
    return valid[np.argsort(valid["cycle"], kind="stable")]
