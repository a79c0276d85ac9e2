"""Lean bus I/O for the 1 ms path: every pending frame in one system call, a command in one.

python-can's ``bus.recv(0.0)`` costs, per frame, a ``select`` and a ``recvmsg`` (and a last
``select`` that finds nothing), and on the way back a logging call, a filter pass and the
interface's decoding. A control cycle that drains three frames (encoder, pressures, the echo of
its own last command on udp_multicast) therefore makes seven system calls before it can compute,
each one a chance to be preempted on a loaded machine, and runs more interpreter code than the
control law itself (measured in docs/hil.md, "Where the wake-up time goes").

:func:`pending_reader` returns a reader with two operations:

- ``read(handle, now_ns)``: hand every frame queued *now* to ``handle(msg, now_ns)`` and return
  how many; never blocks. On python-can's ``udp_multicast`` it is one ``recvmmsg(MSG_DONTWAIT)``
  (Linux) into preallocated buffers for up to ``slots`` frames, with the kernel receive
  timestamps (``SO_TIMESTAMPNS``) python-can would have given, decoded by
  :func:`hil.rt.datagram.decode` (the common classic frame, without msgpack) or else by
  python-can's own ``unpack_message``; python-can's software filters (``can_filters``) still
  apply.
- ``wait(timeout_ns)``: block until a frame can be read or the timeout passed (one ``ppoll``,
  nanosecond timeout, nothing allocated); True if a frame is there.
- ``recv(timeout_ns)``: the next frame, or None after the timeout: ``bus.recv`` without its
  cost. It first tries a non-blocking read (a frame that is already there costs one system
  call, not python-can's ``select`` and then ``recvmsg``) and waits only when nothing is
  queued. Lockstep uses it: both nodes block on the other's frames every step.

Other interfaces (socketcan, virtual, physical adapters) get :class:`PythonCanReader`, the same
two operations on ``bus.recv`` (unchanged behaviour, no gain).

:class:`CommandSender` sends one reused ``can.Message`` (the valve command): on udp_multicast the
datagram python-can would build is packed once and only its 8 data bytes are rewritten before
each ``sendto`` (python-can rebuilds a dict and re-encodes it per frame); elsewhere it is
``bus.send``. Receivers see identical datagrams except the sender-side ``timestamp`` field,
which python-can's udp_multicast receiver replaces by the kernel receive time anyway.

These rely on python-can internals of ``UdpMulticastBus`` (``_multicast._socket``,
``_send_destination``, ``timestamp_nanosecond``, the msgpack layout); each is checked when the
reader or sender is built, and anything unexpected selects the plain python-can path.
"""
from __future__ import annotations

import ctypes
import os
import socket
import struct
import sys
import time

import can

from hil.rt.datagram import decode
from hil.rt.libc import libc

__all__ = ["pending_reader", "PythonCanReader", "MmsgReader", "CommandSender", "BatchNotifier"]

_MSG_DONTWAIT = 0x40
_MSG_TRUNC = 0x20
_POLLIN = 0x001
_SOL_SOCKET = 1
_SCM_TIMESTAMPNS = 35
_CMSG = struct.Struct("=Qiiqq")   # cmsghdr (len, level, type) + struct timespec (Linux, 64-bit)
_CTL_BYTES = 64                   # >= CMSG_SPACE(sizeof(struct timespec)) = 32
_SO_MEMINFO = 55                  # Linux 4.6+: u32[SK_MEMINFO_VARS]; [0] rmem_alloc, [1] rcvbuf
_MEMINFO = struct.Struct("=9I")


class _Iovec(ctypes.Structure):
    _fields_ = [("iov_base", ctypes.c_void_p), ("iov_len", ctypes.c_size_t)]


class _Msghdr(ctypes.Structure):
    _fields_ = [("msg_name", ctypes.c_void_p), ("msg_namelen", ctypes.c_uint32),
                ("msg_iov", ctypes.c_void_p), ("msg_iovlen", ctypes.c_size_t),
                ("msg_control", ctypes.c_void_p), ("msg_controllen", ctypes.c_size_t),
                ("msg_flags", ctypes.c_int)]


class _Mmsghdr(ctypes.Structure):
    _fields_ = [("msg_hdr", _Msghdr), ("msg_len", ctypes.c_uint)]


class _Pollfd(ctypes.Structure):
    _fields_ = [("fd", ctypes.c_int), ("events", ctypes.c_short), ("revents", ctypes.c_short)]


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _libc_functions():
    if not sys.platform.startswith("linux") or struct.calcsize("P") != 8:
        return None, None
    lib = libc()
    try:
        recvmmsg, ppoll = lib.recvmmsg, lib.ppoll
    except AttributeError:   # no libc (None), or one without them
        return None, None
    recvmmsg.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_int,
                         ctypes.c_void_p]
    recvmmsg.restype = ctypes.c_int
    ppoll.argtypes = [ctypes.c_void_p, ctypes.c_ulong, ctypes.c_void_p, ctypes.c_void_p]
    ppoll.restype = ctypes.c_int
    return recvmmsg, ppoll


_RECVMMSG, _PPOLL = _libc_functions()

#: A ``sched_yield`` that returns this much later (ns) handed the CPU to another runnable process
#: for a whole time slice (a few ms): a CPU-bound process shares this CPU, and spinning would
#: cost a slice per wait (beside two CPU-bound processes a lockstep step took 4.0 ms spinning,
#: about 1 ms blocking). Shorter ones are the other lockstep node's turn (its cycle, 0.1-1 ms,
#: when both share a CPU): spinning is right then.
YIELD_SLOW_NS = 1_500_000
#: Two such yields this close together (ns) mean a CPU-bound neighbour (one alone is a burst of
#: some other process: the launcher's status poll, a kernel worker) ...
SLOW_YIELDS_WINDOW_NS = 20_000_000
#: ... and the waits then block (``ppoll``) for this long (ns) before spinning again.
SPIN_BACKOFF_NS = 1_000_000_000


class _Spinner:
    """The busy wait both readers share: ``read_one()`` in a loop with ``sched_yield`` between,
    given up for :data:`SPIN_BACKOFF_NS` when yields show a CPU-bound neighbour (two slow ones
    within :data:`SLOW_YIELDS_WINDOW_NS`).

    Attributes:
        spin_backoffs: how often spinning was given up that way.
    """

    spin_backoffs = 0
    _spin_resume_ns = 0
    _last_slow_ns = -SLOW_YIELDS_WINDOW_NS

    def _spin(self, read_one, spin_ns: int, timeout_ns: int):
        """A frame read within ``min(spin_ns, timeout_ns)``, or None (spun out, or backed off)."""
        monotonic_ns = time.monotonic_ns
        now = monotonic_ns()
        if now < self._spin_resume_ns:
            return None
        spin_end = now + (spin_ns if spin_ns < timeout_ns else timeout_ns)
        sched_yield = os.sched_yield
        while True:
            msg = read_one()
            if msg is not None:
                return msg
            sched_yield()   # a runnable process on this CPU goes first
            before, now = now, monotonic_ns()
            if now - before > YIELD_SLOW_NS:
                if now - self._last_slow_ns < SLOW_YIELDS_WINDOW_NS:
                    self.spin_backoffs += 1
                    self._spin_resume_ns = now + SPIN_BACKOFF_NS
                    return None
                self._last_slow_ns = now
            if now >= spin_end:
                return None


class PythonCanReader(_Spinner):
    """``read``/``wait`` on ``bus.recv`` (any python-can interface).

    A frame that ends a :meth:`wait` is held and handed out first by the next :meth:`read`.
    """

    kind = "python-can"

    @staticmethod
    def queue() -> None:
        """The receive queue's fill is not known through python-can: None."""
        return None

    def __init__(self, bus: can.BusABC):
        self._recv = bus.recv
        self._held: can.Message | None = None
        self.undecodable = 0

    def read(self, handle, now_ns: int) -> int:
        """Hand every frame queued now to ``handle(msg, now_ns)``; return how many."""
        n = 0
        msg = self._held
        if msg is not None:
            self._held = None
            handle(msg, now_ns)
            n = 1
        recv = self._recv
        while True:
            msg = recv(0.0)
            if msg is None:
                return n
            handle(msg, now_ns)
            n += 1

    def recv(self, timeout_ns: int, spin_ns: int = 0) -> can.Message | None:
        """The next frame, or None once ``timeout_ns`` passed (``bus.recv``; for up to
        ``spin_ns`` first as ``bus.recv(0)`` in a loop, a busy wait, as :class:`MmsgReader`)."""
        msg = self._held
        if msg is not None:
            self._held = None
            return msg
        if spin_ns > 0 and timeout_ns > 0:
            start = time.monotonic_ns()
            recv = self._recv
            msg = self._spin(lambda: recv(0.0), spin_ns, timeout_ns)
            if msg is not None:
                return msg
            timeout_ns -= time.monotonic_ns() - start
        return self._recv(timeout_ns * 1e-9 if timeout_ns > 0 else 0.0)

    def wait(self, timeout_ns: int) -> bool:
        """Block until a frame is there (True) or ``timeout_ns`` passed (False)."""
        if self._held is not None:
            return True
        if timeout_ns <= 0:
            return False
        msg = self._recv(timeout_ns * 1e-9)
        if msg is None:
            return False
        self._held = msg
        return True


class MmsgReader(_Spinner):
    """``read`` with one ``recvmmsg`` per call on python-can's udp_multicast (Linux).

    Args:
        bus: a python-can ``UdpMulticastBus`` (checked by :func:`pending_reader`).
        slots: frames read per system call (more are read by further calls in the same
            :meth:`read`).

    Attributes:
        undecodable: datagrams python-can's decoder refused (or truncated ones); skipped.
    """

    kind = "recvmmsg"

    def __init__(self, bus: can.BusABC, slots: int = 16):
        from can.interfaces.udp_multicast.utils import unpack_message

        mc = bus._multicast
        self._sock = mc._socket
        self._fd = mc._socket.fileno()
        self._size = size = int(mc.max_buffer)
        self._slots = slots
        self._unpack = unpack_message
        self._accept_fd = bus.protocol == can.CanProtocol.CAN_FD
        self._filters = bus._matches_filters if bus.filters else None
        self._data = bytearray(slots * size)
        self._ctl = bytearray(slots * _CTL_BYTES)
        self._dview = memoryview(self._data)
        data_addr = ctypes.addressof((ctypes.c_char * len(self._data)).from_buffer(self._data))
        ctl_addr = ctypes.addressof((ctypes.c_char * len(self._ctl)).from_buffer(self._ctl))
        self._iov = (_Iovec * slots)()
        self._hdr = (_Mmsghdr * slots)()
        iov_addr = ctypes.addressof(self._iov)
        for i in range(slots):
            self._iov[i].iov_base = data_addr + i * size
            self._iov[i].iov_len = size
            h = self._hdr[i].msg_hdr
            h.msg_iov = iov_addr + i * ctypes.sizeof(_Iovec)
            h.msg_iovlen = 1
            h.msg_control = ctl_addr + i * _CTL_BYTES
            h.msg_controllen = _CTL_BYTES
        self._vec = ctypes.addressof(self._hdr)
        self._pollfd = _Pollfd(self._fd, _POLLIN, 0)
        self._pollfd_addr = ctypes.addressof(self._pollfd)
        self._ts = _Timespec(0, 0)
        self._ts_addr = ctypes.addressof(self._ts)
        self.undecodable = 0

    def read(self, handle, now_ns: int) -> int:
        """Hand every frame queued now to ``handle(msg, now_ns)``; return how many."""
        recvmmsg = _RECVMMSG
        fd, vec, slots, size = self._fd, self._vec, self._slots, self._size
        hdr, ctl, dview = self._hdr, self._ctl, self._dview
        unpack, unpack_ctl = self._unpack, _CMSG.unpack_from
        accept_fd, filters = self._accept_fd, self._filters
        total = 0
        while True:
            n = recvmmsg(fd, vec, slots, _MSG_DONTWAIT, None)
            if n <= 0:
                return total   # -1: EAGAIN (nothing queued), or an error python-can reports
            for i in range(n):
                m = hdr[i]
                h = m.msg_hdr
                length = m.msg_len
                flags = h.msg_flags
                timestamp = 0.0
                if h.msg_controllen >= _CMSG.size:
                    _clen, level, kind, sec, nsec = unpack_ctl(ctl, i * _CTL_BYTES)
                    if level == _SOL_SOCKET and kind == _SCM_TIMESTAMPNS:
                        timestamp = sec + nsec * 1.0e-9
                h.msg_controllen = _CTL_BYTES   # the kernel wrote back what it used
                if flags & _MSG_TRUNC:
                    self.undecodable += 1
                    continue
                raw = bytes(dview[i * size:i * size + length])
                msg = decode(raw, timestamp)
                if msg is None:
                    try:
                        msg = unpack(raw, {"timestamp": timestamp}, True)
                    except Exception:   # noqa: BLE001 - whatever msgpack/can.Message refuse
                        self.undecodable += 1
                        continue
                if msg.is_fd and not accept_fd:
                    continue   # python-can's udp_multicast drops FD frames on a CAN 2.0 bus
                if filters is not None and not filters(msg):
                    continue
                handle(msg, now_ns)
            total += n
            if n < slots:
                return total

    def _recv_one(self) -> can.Message | None:
        """One queued frame that passes python-can's checks, or None when none is queued
        (never blocks; frames that python-can would drop are skipped)."""
        hdr = self._hdr[0]
        h = hdr.msg_hdr
        while True:
            if _RECVMMSG(self._fd, self._vec, 1, _MSG_DONTWAIT, None) <= 0:
                return None
            length = hdr.msg_len
            timestamp = 0.0
            if h.msg_controllen >= _CMSG.size:
                _clen, level, kind, sec, nsec = _CMSG.unpack_from(self._ctl, 0)
                if level == _SOL_SOCKET and kind == _SCM_TIMESTAMPNS:
                    timestamp = sec + nsec * 1.0e-9
            h.msg_controllen = _CTL_BYTES
            if h.msg_flags & _MSG_TRUNC:
                self.undecodable += 1
                continue
            raw = bytes(self._dview[:length])
            msg = decode(raw, timestamp)
            if msg is None:
                try:
                    msg = self._unpack(raw, {"timestamp": timestamp}, True)
                except Exception:   # noqa: BLE001 - whatever msgpack/can.Message refuse
                    self.undecodable += 1
                    continue
            if msg.is_fd and not self._accept_fd:
                continue
            if self._filters is not None and not self._filters(msg):
                continue
            return msg

    def recv(self, timeout_ns: int, spin_ns: int = 0) -> can.Message | None:
        """The next frame, or None once ``timeout_ns`` passed: a non-blocking read first; then,
        for up to ``spin_ns``, non-blocking reads in a loop (a busy wait: no sleep, so no
        wake-up latency, which on a virtual machine's idle CPU is hundreds of microseconds;
        ``sched_yield`` between reads, so that a process waiting for this CPU is not held up;
        given up for a second when a yield shows the machine is loaded, since then each yield
        costs another process's whole time slice: :class:`_Spinner`); then ``ppoll`` and a read
        as long as time is left (a frame python-can would drop, or EINTR, does not end the wait
        early)."""
        msg = self._recv_one()
        if msg is not None or timeout_ns <= 0:
            return msg
        monotonic_ns = time.monotonic_ns
        deadline = monotonic_ns() + timeout_ns
        if spin_ns > 0:
            msg = self._spin(self._recv_one, spin_ns, timeout_ns)
            if msg is not None:
                return msg
        while True:
            remaining = deadline - monotonic_ns()
            if remaining <= 0:
                return None
            if self.wait(remaining):
                msg = self._recv_one()
                if msg is not None:
                    return msg

    def queue(self) -> tuple[int, int] | None:
        """(bytes the socket's receive queue holds now, the buffer's size), from
        ``SO_MEMINFO`` (kernel memory, datagram overhead included); None if unknown."""
        try:
            info = self._sock.getsockopt(socket.SOL_SOCKET, _SO_MEMINFO, _MEMINFO.size)
        except OSError:
            return None
        rmem, rcvbuf = _MEMINFO.unpack(info)[:2]
        return rmem, rcvbuf

    def wait(self, timeout_ns: int) -> bool:
        """Block until a frame is there (True) or ``timeout_ns`` passed (False; also EINTR)."""
        if timeout_ns < 0:
            timeout_ns = 0
        ts = self._ts
        ts.tv_sec = timeout_ns // 1_000_000_000
        ts.tv_nsec = timeout_ns % 1_000_000_000
        return _PPOLL(self._pollfd_addr, 1, self._ts_addr, None) > 0


def _is_udp_multicast(bus) -> bool:
    try:
        from can.interfaces.udp_multicast import UdpMulticastBus
    except ImportError:
        return False
    if not isinstance(bus, UdpMulticastBus):
        return False
    mc = getattr(bus, "_multicast", None)
    return (mc is not None and isinstance(getattr(mc, "_socket", None), socket.socket)
            and getattr(mc, "timestamp_nanosecond", False) is True
            and isinstance(getattr(mc, "max_buffer", None), int)
            and isinstance(getattr(mc, "_send_destination", None), tuple)
            and hasattr(bus, "_matches_filters") and hasattr(bus, "protocol"))


def pending_reader(bus: can.BusABC, slots: int = 16):
    """The leanest reader for ``bus``: :class:`MmsgReader` or :class:`PythonCanReader`."""
    if _RECVMMSG is not None and _is_udp_multicast(bus):
        return MmsgReader(bus, slots)
    return PythonCanReader(bus)


class CommandSender:
    """Sends one reused ``can.Message`` (same ID and length each time, new data bytes).

    Args:
        bus: the bus to send on.
        msg: the message object the caller rewrites in place (``msg.data``) before each
            :meth:`send`.

    Attributes:
        kind: ``"prepacked"`` (udp_multicast: one ``sendto`` of a datagram packed once) or
            ``"python-can"`` (``bus.send``).
    """

    def __init__(self, bus: can.BusABC, msg: can.Message):
        self.msg = msg
        self._bus_send = bus.send
        self.kind = "python-can"
        if _is_udp_multicast(bus) and len(msg.data) == 8 and not msg.is_fd:
            self._prepack(bus, msg)

    def _prepack(self, bus, msg: can.Message) -> None:
        from can.interfaces.udp_multicast.utils import pack_message, unpack_message

        template = bytearray(pack_message(msg))
        key = b"\xa4data\xc4\x08"   # msgpack: fixstr "data", then bin8 of length 8
        at = template.find(key)
        if at < 0 or template.find(key, at + 1) >= 0:
            return
        offset = at + len(key)
        # Check the layout with python-can's own decoder before trusting it.
        probe = bytearray(template)
        probe[offset:offset + 8] = b"\x01\x23\x45\x67\x89\xab\xcd\xef"
        try:
            back = unpack_message(bytes(probe), check=True)
        except Exception:   # noqa: BLE001
            return
        if (back.arbitration_id != msg.arbitration_id or back.dlc != msg.dlc
                or bytes(back.data) != b"\x01\x23\x45\x67\x89\xab\xcd\xef"
                or back.is_extended_id != msg.is_extended_id):
            return
        self._template = template
        self._offset = offset
        self._sendto = bus._multicast._socket.sendto
        self._dest = bus._multicast._send_destination
        self.kind = "prepacked"

    def send(self) -> None:
        """Send ``msg`` as it is now.

        Raises:
            can.CanOperationError: the socket refused it (as python-can's ``send`` would).
        """
        if self.kind != "prepacked":
            self._bus_send(self.msg)
            return
        template = self._template
        offset = self._offset
        template[offset:offset + 8] = self.msg.data
        try:
            sent = self._sendto(template, self._dest)
        except OSError as error:
            raise can.CanOperationError(f"failed to send via socket: {error}") from error
        if sent < len(template):
            raise can.CanOperationError("datagram sent only in part")


class BatchNotifier:
    """``can.Notifier``'s job for loggers and listeners outside the 1 ms path, in batches.

    python-can's notifier blocks in ``bus.recv`` for each frame, so every frame any node sends
    has to wake its thread up: the sender pays that wake-up inside its ``sendto`` (on a virtual
    machine an inter-processor interrupt, tens of microseconds), for every frame. This one
    sleeps ``interval_s`` between reads and then hands every queued frame to the listeners
    (:func:`pending_reader`: one ``recvmmsg`` per batch on udp_multicast), so no sender ever
    waits on it. The frames keep their kernel receive timestamps; the socket's receive buffer
    must hold ``interval_s`` of frames (the run's frame logger has 64 MiB).

    :meth:`hold` (a lockstep run, once both nodes are up): on a 2-core machine both lockstep
    nodes keep a core busy, so every batch the listeners take stalls one of them; held, the
    frames stay queued in the socket (kernel memory, nothing copied) and are handed over only
    when the queue is half full (checked every ``held_check_s``: the check's own wake-ups
    preempt a node too, 500 a second at ``interval_s``), at :meth:`release` or at
    :meth:`stop`; with ``idle_s`` also once nothing new came for that long (the nodes
    stopped), with ``max_hold_s`` once that long passed since the last batch. Their kernel
    receive timestamps are kept either way. Where the queue's fill is not known (not
    udp_multicast), :meth:`hold` does nothing.

    Args:
        bus: the listeners' own bus connection.
        listeners: ``can.Listener`` objects (``on_message_received``, ``on_error``, ``stop``).
        interval_s: sleep between batches (s).

    Attributes:
        held_batches: batches read while held (the queue half full, idle, or ``max_hold_s``
            passed).
    """

    def __init__(self, bus: can.BusABC, listeners, interval_s: float = 2e-3):
        import threading

        self._reader = pending_reader(bus, slots=64)
        self.listeners = list(listeners)
        self.interval_s = interval_s
        self.exception: BaseException | None = None
        self.held_batches = 0
        self._held = False
        self._held_check_s = interval_s
        self._max_hold_ns = 0           # 0: no limit
        self._idle_ns = 0               # 0: not read when idle
        self._last_batch_ns = 0
        self._last_fill = -1
        self._fill_changed_ns = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="batch-notifier", daemon=True)
        self._thread.start()

    def _handle(self, msg: can.Message, _now_ns: int) -> None:
        for listener in self.listeners:
            listener.on_message_received(msg)

    def hold(self, max_hold_s: float | None = None, idle_s: float | None = None,
             held_check_s: float = 0.1) -> bool:
        """Leave frames queued until the socket's queue is half full, or (``idle_s``, s) nothing
        new came for that long, or (``max_hold_s``, s) that long after the last batch (see
        above), looking every ``held_check_s`` (s; half of a 64 MiB buffer is about 80,000
        frames, 4 s of a lockstep run at 7x real time); True if the queue's fill is known, so
        that it holds."""
        self._held_check_s = max(float(held_check_s), self.interval_s)
        self._max_hold_ns = int(max_hold_s * 1e9) if max_hold_s else 0
        self._idle_ns = int(idle_s * 1e9) if idle_s else 0
        self._held = self._reader.queue() is not None
        return self._held

    def release(self) -> None:
        """Back to a batch every ``interval_s`` (the held frames go out with the next one)."""
        self._held = False

    def _due(self) -> bool:
        """Whether this interval's batch is read (always, unless held and under half full)."""
        if not self._held:
            return True
        fill = self._reader.queue()
        if fill is None or 2 * fill[0] >= fill[1]:
            self.held_batches += 1
            return True
        now = time.monotonic_ns()
        if fill[0] != self._last_fill:
            self._last_fill = fill[0]
            self._fill_changed_ns = now
        if (self._max_hold_ns and now - self._last_batch_ns >= self._max_hold_ns) or (
                self._idle_ns and fill[0] > 0 and now - self._fill_changed_ns >= self._idle_ns):
            self.held_batches += 1
            return True
        return False

    def _run(self) -> None:
        read, handle, interval = self._reader.read, self._handle, self.interval_s
        stopped = self._stop.is_set
        try:
            while not stopped():
                if self._due():
                    self._last_batch_ns = time.monotonic_ns()
                    read(handle, 0)
                time.sleep(self._held_check_s if self._held else interval)
            read(handle, 0)   # what came until the stop
        except Exception as exc:  # noqa: BLE001 - handed to the listeners, as can.Notifier does
            self.exception = exc
            for listener in self.listeners:
                listener.on_error(exc)

    def stop(self, timeout: float = 5.0) -> None:
        """Read what is queued, end the thread, then stop (flush, close) every listener."""
        self._stop.set()
        self._thread.join(timeout)
        for listener in self.listeners:
            listener.stop()
