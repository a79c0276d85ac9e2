"""Preallocated per-cycle records in a memory-mapped ``.npy`` file (crash-safe, no writer thread).

The loop stores fields straight into a shared file mapping, preallocated and pre-touched at
start-up: no system call, allocation or lock per cycle. Records completed before a crash (even a
SIGKILL) are in the file, because the kernel owns the dirty pages. Each record has a ``valid``
byte written last and a ``cycle`` number; when more cycles than ``capacity`` are written the file
is a ring (slot = cycle % capacity). :func:`load_records` returns the valid records in cycle order.

Some file systems cannot be memory-mapped (a 9p share such as a VM's host folder: ``mmap`` fails
with EINVAL). Then the records live in a plain preallocated array, written to the same ``.npy``
file by :meth:`MappedRecords.close` (and :meth:`MappedRecords.flush`); ``mapped`` is False and
``fallback_reason`` says why. The loop's stores are the same; only the crash safety is lost (a
SIGKILL loses what was not yet written).
"""
from __future__ import annotations

import errno
from pathlib import Path

import numpy as np

from hil.errors import UserInputError

__all__ = ["MappedRecords", "load_records"]

#: errno values of a file system that cannot memory-map files (9p without cache, some FUSE).
_NO_MMAP = (errno.EINVAL, errno.ENODEV, errno.EOPNOTSUPP)


class MappedRecords:
    """A preallocated ring of records backed by a ``.npy`` file.

    Args:
        path: file to create (overwritten).
        dtype: structured dtype; must have ``cycle`` (int) and ``valid`` (u1) fields.
        capacity: number of slots.

    Attributes:
        views: field name -> 1-D view, for fast scalar stores in the loop.
        mapped: True when backed by a file mapping; False after the in-memory fallback.
        fallback_reason: why the file could not be mapped (None when mapped).
    """

    def __init__(self, path: str | Path, dtype: np.dtype, capacity: int):
        if capacity < 1:
            raise UserInputError(f"record capacity must be >= 1, got {capacity}")
        if "cycle" not in dtype.names or "valid" not in dtype.names:
            raise ValueError("dtype needs 'cycle' and 'valid' fields")
        self.path = Path(path)
        self.dtype = dtype
        self.capacity = int(capacity)
        self.mapped = True
        self.fallback_reason: str | None = None
        try:
            self._array = np.lib.format.open_memmap(self.path, mode="w+", dtype=dtype,
                                                    shape=(self.capacity,))
        except OSError as exc:
            if exc.errno not in _NO_MMAP:
                raise UserInputError(f"{self.path}: cannot create the record file: {exc}") \
                    from None
            # The file system cannot map files (9p without cache, some FUSE mounts).
            self.mapped = False
            self.fallback_reason = (f"memory map of {self.path} failed ({exc.strerror or exc}); "
                                    "records kept in memory and written at the end")
            self._array = np.zeros(self.capacity, dtype=dtype)  # allocated and touched now
            try:
                self._write()  # the file exists (all slots invalid) from the start
            except OSError as exc2:
                raise UserInputError(f"{self.path}: cannot write the record file: {exc2}") \
                    from None
        else:
            self._array[:] = np.zeros(1, dtype=dtype)  # pre-touch every page now, not in the loop
            self._array.flush()
        self.views = {name: self._array[name] for name in dtype.names}

    def _write(self) -> None:
        """Fallback: write the whole array as a .npy file (atomically replaced)."""
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "wb") as f:
            np.lib.format.write_array(f, self._array, allow_pickle=False)
        tmp.replace(self.path)

    def flush(self) -> None:
        """msync the mapping, or write the in-memory fallback out (not for the 1 ms path)."""
        if self._array is not None:
            if self.mapped:
                self._array.flush()
            else:
                self._write()

    def close(self) -> None:
        """Flush and release the mapping (views held elsewhere keep it alive until dropped)."""
        if self._array is not None and not self.mapped:
            self._write()
            self.views = {}
            self._array = None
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

    def describe(self) -> dict:
        """For summaries: the file, whether it was memory-mapped, and why not."""
        return {"path": str(self.path), "mapped": self.mapped, "note": self.fallback_reason}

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
        try:
            array = np.load(path, mmap_mode="r")
        except OSError as exc:
            if isinstance(exc, FileNotFoundError) or exc.errno not in _NO_MMAP:
                raise
            array = np.load(path)  # a file system that cannot map files: read it whole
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
