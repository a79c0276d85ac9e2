"""Length on the wire of classic CAN frames, in bits, and the bus load they make.

Three lengths per frame, as can-utils' ``canframelen.c`` (``canbusload``) defines them, from the
start-of-frame bit to the end of the 3-bit interframe space:

* ``nominal``: no stuff bits: 47 + 8 n bits for an 11-bit identifier, 67 + 8 n for a 29-bit one.
* ``worst``: every stuffable run stuffed: 55 + 10 n (11-bit), 80 + 10 n (29-bit) bits.
* ``exact``: the stuff bits this frame really needs. The transmitter inserts a complementary bit
  after every 5 equal bits from the start-of-frame to the end of the CRC-15 (the inserted bit counts
  towards the next run), so the count depends on the identifier, the DLC, the data and the CRC.

The exact count is vectorised: the header bits (SOF, identifier, RTR, IDE, r0/r1, DLC) depend only on
the identifier, flags and DLC, so their CRC-15 state and stuffing state are computed once per
distinct header in Python; the data bytes and the CRC are then run through byte-wide lookup tables
(one table step per byte for all frames at once).

A remote frame carries no data on the wire (its DLC is only a request), so it counts 0 data bytes
(``canframelen.c`` counts the DLC; the standard counts none). CAN FD frames use canframelen's
approximations for ``nominal`` and ``worst`` (all bits at the arbitration bit rate); there is no
exact count for FD here, so their ``exact`` is their ``nominal`` (the report says how many FD frames
there were).
"""
from __future__ import annotations

import numpy as np

__all__ = ["frame_bits", "exact_bits_reference", "load_windows", "FLAG_EXTENDED", "FLAG_REMOTE",
           "FLAG_ERROR", "FLAG_FD", "FLAG_BRS", "FLAG_ESI"]

# Frame flag bits (shared with hil.report.logs).
FLAG_EXTENDED = 1
FLAG_REMOTE = 2
FLAG_ERROR = 4
FLAG_FD = 8
FLAG_BRS = 16
FLAG_ESI = 32

CRC15_POLY = 0x4599
_TRAILER_BITS = 3 + 7 + 3  # CRC delimiter + ACK slot + ACK delimiter, EOF, interframe space


def _crc15_table() -> np.ndarray:
    table = np.zeros(256, dtype=np.uint16)
    for byte in range(256):
        crc = byte << 7
        for _ in range(8):
            crc = ((crc << 1) ^ CRC15_POLY) if crc & 0x4000 else (crc << 1)
            crc &= 0x7FFF
        table[byte] = crc
    return table


CRC15_TABLE = _crc15_table()


def _crc15_bits(bits, crc: int = 0) -> int:
    for bit in bits:
        top = (crc >> 14) & 1
        crc = (crc << 1) & 0x7FFF
        if top ^ bit:
            crc ^= CRC15_POLY
    return crc


# Stuffing state: the value of the last bit on the wire (0/1) and the length of its run (1..4;
# a run of 5 is stuffed at once, and the stuff bit starts a new run of 1). State index = 4*last + run-1.
# Index 8 is the state before the first bit (no run yet).
_N_STATES = 9


def _stuff_step(state: int, bit: int) -> tuple[int, int]:
    """One bit through the stuffing rule: (new state, stuff bits inserted)."""
    if state == 8:
        return 4 * bit, 0
    last, run = divmod(state, 4)
    run += 1
    if bit == last:
        run += 1
        if run == 5:  # 5 equal bits: insert the complement, which starts a run of 1
            return 4 * (1 - bit), 1
        return 4 * bit + run - 1, 0
    return 4 * bit, 0


def _stuff_tables(width: int) -> tuple[np.ndarray, np.ndarray]:
    nxt = np.zeros((_N_STATES, 1 << width), dtype=np.uint8)
    stuffed = np.zeros((_N_STATES, 1 << width), dtype=np.uint8)
    for state in range(_N_STATES):
        for value in range(1 << width):
            s, n = state, 0
            for k in range(width - 1, -1, -1):
                s, add = _stuff_step(s, (value >> k) & 1)
                n += add
            nxt[state, value] = s
            stuffed[state, value] = n
    return nxt, stuffed


_STUFF8_NEXT, _STUFF8_COUNT = _stuff_tables(8)
_STUFF7_NEXT, _STUFF7_COUNT = _stuff_tables(7)


def _two_byte_tables() -> tuple[np.ndarray, np.ndarray]:
    """Tables that take 16 bits (two data bytes, big-endian) per step.

    CRC: the 15-bit register after 16 more bits is ``T[(crc << 1) ^ word]`` (for a register
    narrower than the chunk, the register's bits are XORed into the chunk's top bits).
    Stuffing: index ``state << 16 | word`` -> next state << 3 | stuff bits (at most 4 in 16 bits).
    """
    crc = np.arange(1 << 16, dtype=np.uint32)
    for _ in range(16):
        top = (crc >> 15) & 1
        crc = ((crc << 1) & 0xFFFF) ^ np.where(top == 1, CRC15_POLY << 1, 0)
    crc16 = (crc >> 1).astype(np.uint16)  # 15-bit result lives in the top of a 16-bit shifter
    hi = np.arange(256)[:, None]
    lo = np.arange(256)[None, :]
    packed = np.zeros((_N_STATES, 256, 256), dtype=np.uint16)
    for state in range(_N_STATES):
        s1 = _STUFF8_NEXT[state, hi]
        c1 = _STUFF8_COUNT[state, hi]
        s2 = _STUFF8_NEXT[s1, lo]
        c2 = _STUFF8_COUNT[s1, lo]
        packed[state] = (s2.astype(np.uint16) << 3) | (c1 + c2)
    return crc16, packed.ravel()


CRC15_TABLE16, _STUFF16_PACKED = _two_byte_tables()


def _header_bits(can_id: int, extended: bool, remote: bool, dlc_code: int) -> list[int]:
    """Bits from SOF to the end of the DLC field (before any stuffing)."""
    def field(value: int, width: int) -> list[int]:
        return [(value >> k) & 1 for k in range(width - 1, -1, -1)]

    rtr = 1 if remote else 0
    if extended:
        return ([0] + field(can_id >> 18, 11) + [1, 1] + field(can_id & 0x3FFFF, 18)
                + [rtr, 0, 0] + field(dlc_code, 4))
    return [0] + field(can_id & 0x7FF, 11) + [rtr, 0, 0] + field(dlc_code, 4)


def _header_state(can_id: int, extended: bool, remote: bool, dlc_code: int) -> tuple[int, int, int]:
    """(CRC-15 state, stuffing state, stuff bits so far) after the header of a frame."""
    bits = _header_bits(can_id, extended, remote, dlc_code)
    state, stuffed = 8, 0
    for bit in bits:
        state, add = _stuff_step(state, bit)
        stuffed += add
    return _crc15_bits(bits), state, stuffed


def exact_bits_reference(can_id: int, data: bytes, extended: bool = False,
                         remote: bool = False) -> int:
    """Exact length of one classic frame in bits, bit by bit (slow; the reference for tests).

    Args:
        can_id: identifier without flags.
        data: the data bytes (empty for a remote frame; its DLC is then ``len(data)`` = 0).
        extended: 29-bit identifier.
        remote: remote frame (no data field on the wire).
    """
    payload = b"" if remote else bytes(data)
    bits = _header_bits(can_id, extended, remote, len(data))
    for byte in payload:
        bits += [(byte >> k) & 1 for k in range(7, -1, -1)]
    crc = _crc15_bits(bits)
    bits += [(crc >> k) & 1 for k in range(14, -1, -1)]
    stuffed, last, run = 0, None, 0
    for bit in bits:
        if bit == last:
            run += 1
        else:
            last, run = bit, 1
        if run == 5:
            stuffed += 1
            last, run = 1 - bit, 1
    return len(bits) + stuffed + _TRAILER_BITS


def frame_bits(can_id: np.ndarray, flags: np.ndarray, dlc: np.ndarray,
               data: np.ndarray) -> dict[str, np.ndarray]:
    """Length in bits of every frame: ``nominal``, ``exact`` and ``worst`` (see module docstring).

    Args:
        can_id: (N,) identifiers without flags.
        flags: (N,) ``FLAG_*`` bits.
        dlc: (N,) data length in bytes (0..8 classic, up to 64 FD).
        data: (N, 8) the first 8 data bytes.

    Returns:
        dict of three (N,) int32 arrays. Error frames get 0 (their length is unknown).
    """
    n = len(can_id)
    extended = (flags & FLAG_EXTENDED) != 0
    remote = (flags & FLAG_REMOTE) != 0
    fd = (flags & FLAG_FD) != 0
    error = (flags & FLAG_ERROR) != 0
    if not (flags & (FLAG_EXTENDED | FLAG_REMOTE | FLAG_FD | FLAG_ERROR)).any():
        # the usual HIL log: classic data frames with 11-bit IDs only
        payload = dlc.astype(np.int32)
        return {"nominal": 47 + 8 * payload,
                "exact": _exact_classic(can_id, extended, remote, np.minimum(dlc, 8).astype(
                    np.int32), data),
                "worst": 55 + 10 * payload}
    payload = np.where(remote, 0, dlc.astype(np.int32))
    nominal = np.where(extended, 67, 47) + 8 * payload
    worst = np.where(extended, 80, 55) + 10 * payload
    exact = np.zeros(n, dtype=np.int32)

    classic = ~fd & ~error
    if classic.any():
        idx = np.flatnonzero(classic)
        exact[idx] = _exact_classic(can_id[idx], extended[idx], remote[idx],
                                    np.minimum(dlc[idx], 8).astype(np.int32), data[idx])
    if fd.any():
        # canframelen.c's FD approximation (arbitration bit rate throughout).
        fd_nominal = (1 + np.where(extended, 29, 11) + np.where(dlc >= 16, 21, 17) + 5 + 12
                      + 8 * dlc.astype(np.int32))
        nominal = np.where(fd, fd_nominal, nominal)
        worst = np.where(fd, fd_nominal * 5 // 4, worst)
        exact = np.where(fd, fd_nominal, exact)
    nominal = np.where(error, 0, nominal).astype(np.int32)
    worst = np.where(error, 0, worst).astype(np.int32)
    exact = np.where(error, 0, exact).astype(np.int32)
    return {"nominal": nominal, "exact": exact, "worst": worst}


def _exact_classic(can_id, extended, remote, dlc, data) -> np.ndarray:
    """Vectorised exact bit count of classic frames."""
    headers = (can_id.astype(np.int64) << 7) | (extended.astype(np.int64) << 6) \
        | (remote.astype(np.int64) << 5) | dlc
    if not extended.any():  # 11-bit IDs: headers < 2**18, find the distinct ones without sorting
        present = np.flatnonzero(np.bincount(headers, minlength=1))
        lookup = np.zeros(int(present[-1]) + 1, dtype=np.int64)
        lookup[present] = np.arange(len(present))
        unique, inverse = present, lookup[headers]
    else:
        unique, inverse = np.unique(headers, return_inverse=True)
    crc0 = np.empty(len(unique), dtype=np.uint16)
    state0 = np.empty(len(unique), dtype=np.uint8)
    stuffed0 = np.empty(len(unique), dtype=np.int32)
    for k, h in enumerate(unique.tolist()):
        crc0[k], state0[k], stuffed0[k] = _header_state(h >> 7, bool(h & 64), bool(h & 32), h & 31)
    crc = crc0[inverse]
    state = state0[inverse]
    stuffed = stuffed0[inverse].astype(np.int32)
    payload = np.where(remote, 0, dlc)
    all_full = bool((payload == 8).all())  # the usual case: no masking needed
    if all_full:  # two bytes per table step
        words = np.ascontiguousarray(data).view(">u2").astype(np.uint16)
        state = state.astype(np.uint32)
        stuffed = stuffed.astype(np.uint16)
        for j in range(4):
            word = words[:, j]
            crc = CRC15_TABLE16.take((crc << 1) ^ word)
            packed = _STUFF16_PACKED.take((state << 16) | word)
            stuffed += packed & 7
            state = (packed >> 3).astype(np.uint32)
        state = state.astype(np.uint8)
        stuffed = stuffed.astype(np.int32)
    for j in range(0 if not all_full else 8, 8):
        active = payload > j
        if not active.any():
            break
        byte = data[:, j]
        new_crc = CRC15_TABLE[((crc >> 7) ^ byte) & 0xFF] ^ ((crc << 8) & 0x7FFF)
        crc = np.where(active, new_crc, crc).astype(np.uint16)
        stuffed += np.where(active, _STUFF8_COUNT[state, byte], 0)
        state = np.where(active, _STUFF8_NEXT[state, byte], state)
    high = (crc >> 7) & 0xFF
    low = crc & 0x7F
    stuffed += _STUFF8_COUNT[state, high]
    state = _STUFF8_NEXT[state, high]
    stuffed += _STUFF7_COUNT[state, low]
    header_len = np.where(extended, 39, 19)
    return (header_len + 8 * payload + 15 + stuffed + _TRAILER_BITS).astype(np.int32)


def load_windows(timestamps: np.ndarray, bits: np.ndarray, bitrate: float,
                 window: float = 0.010, window_end: np.ndarray | None = None,
                 bin_index: np.ndarray | None = None) -> dict:
    """Bus load over time from frame timestamps and lengths.

    Args:
        timestamps: (N,) sorted frame times, s.
        bits: (N,) frame lengths, bits.
        bitrate: bus bit rate, bit/s.
        window: window length, s.
        window_end: optional ``searchsorted(timestamps, timestamps + window)`` (to share it).
        bin_index: optional ``((timestamps - timestamps[0]) / window).astype(int64)`` (same).

    Returns:
        dict with ``mean`` (all bits over the time from the first to the last frame), ``peak``
        (largest load in any window of ``window`` s, found over windows starting at each frame;
        NaN if the log is shorter than one window), ``peak_time`` (s, start of that window) and
        ``bins``: (start times, loads) of consecutive whole windows from the first frame (a
        partial last window is left out), for plots and percentiles.
        Loads are fractions of the bus capacity (1.0 = 100 %).
    """
    n = len(timestamps)
    if n == 0:
        return {"mean": 0.0, "peak": 0.0, "peak_time": None,
                "bins": (np.zeros(0), np.zeros(0))}
    total = float(bits.sum(dtype=np.int64))
    duration = float(timestamps[-1] - timestamps[0])
    mean = total / bitrate / duration if duration > 0 else float("nan")
    cumulative = np.concatenate(([0], np.cumsum(bits, dtype=np.int64)))
    end = window_end if window_end is not None else np.searchsorted(
        timestamps, timestamps + window, side="left")
    in_window = cumulative[end] - cumulative[:-1]
    best = int(np.argmax(in_window))
    peak = float(in_window[best]) / bitrate / window
    if duration < window:  # no whole window in the log: a "peak" would be below the mean
        peak, best = float("nan"), None
    t0 = float(timestamps[0])
    nbins = max(1, int(np.floor(duration / window)))  # whole windows only: no partial last bin
    which = bin_index if bin_index is not None else ((timestamps - t0) / window).astype(np.int64)
    per_bin = np.bincount(which, weights=bits, minlength=nbins)[:nbins]
    starts = t0 + window * np.arange(nbins)
    return {"mean": mean, "peak": peak,
            "peak_time": float(timestamps[best]) if best is not None else None,
            "bins": (starts, per_bin / bitrate / window)}
