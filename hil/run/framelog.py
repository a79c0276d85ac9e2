"""The run's frame log written in receive-timestamp order.

The kernel stamps a datagram on the sending CPU (``netif_rx`` on loopback) and queues it to
the receiving socket a moment later, so two nodes sending on two CPUs within microseconds of
each other can reach the logger's socket in the other order than their stamps: seen here about
once in a dozen lockstep runs under load (a heartbeat stamped 1 us before an encoder frame,
queued after it). candump and every log reader expect time order (``hil report`` flags
timestamps that go backwards), and on a real CAN bus the frames are serialised by the bus
itself, so :class:`TimestampOrderedWriter` writes each frame only once ``window_s`` of newer
frames have been seen (or at stop), in timestamp order; frames with equal timestamps keep their
arrival order.

A frame that arrives more than ``window_s`` after newer ones were written cannot be put back;
it is written where it arrives (a log reader then sees the timestamp go backwards) and counted
in :attr:`TimestampOrderedWriter.late`.
"""
from __future__ import annotations

import heapq
import itertools

import can

__all__ = ["TimestampOrderedWriter", "REORDER_WINDOW_S"]

#: How far (in receive timestamps) a frame may arrive behind a newer one and still be put back
#: in order (s). Stamp-to-queue races last microseconds; a batch boundary of the logger's reader
#: can fall between the two frames, hence more than one batch interval (2 ms).
REORDER_WINDOW_S = 0.010


class TimestampOrderedWriter(can.Listener):
    """A python-can listener that hands frames to ``writer`` in timestamp order.

    Args:
        writer: the listener that writes the log (e.g. ``can.Logger(path)``); stopped by
            :meth:`stop` after the last frames are handed to it.
        window_s: how long (s, in frame timestamps) a frame is kept back waiting for older
            frames that arrive behind it.

    Attributes:
        reordered: frames written before a frame that had arrived ahead of them.
        late: frames that arrived after newer frames had already been written (by more than
            ``window_s``), written out of order.
    """

    def __init__(self, writer: can.Listener, window_s: float = REORDER_WINDOW_S):
        self.writer = writer
        self.window_s = float(window_s)
        self.reordered = 0
        self.late = 0
        self._heap: list[tuple[float, int, can.Message]] = []
        self._arrival = itertools.count()
        self._newest = float("-inf")
        self._written = float("-inf")

    def on_message_received(self, msg: can.Message) -> None:
        ts = msg.timestamp
        if ts < self._written:
            self.late += 1
            self.writer.on_message_received(msg)
            return
        if ts < self._newest:
            self.reordered += 1
        else:
            self._newest = ts
        heapq.heappush(self._heap, (ts, next(self._arrival), msg))
        horizon = self._newest - self.window_s
        heap = self._heap
        while heap and heap[0][0] <= horizon:
            self._write(heapq.heappop(heap))

    def _write(self, entry) -> None:
        ts, _, msg = entry
        self._written = ts
        self.writer.on_message_received(msg)

    def flush(self) -> None:
        """Write every frame kept back (in order)."""
        while self._heap:
            self._write(heapq.heappop(self._heap))

    def on_error(self, exc: Exception) -> None:
        """The reader failed: write what is kept back (nothing received is lost), then tell
        the writer (python-can's writers do not handle errors: then nothing more)."""
        self.flush()
        try:
            self.writer.on_error(exc)
        except NotImplementedError:
            pass

    def stop(self) -> None:
        """Write what is kept back, then stop (flush and close) the writer."""
        self.flush()
        self.writer.stop()
