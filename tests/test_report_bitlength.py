"""Bit lengths of CAN frames and bus load, against hand counts and can-utils' canframelen.c."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from hil.report.bitlength import (CRC15_TABLE, FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE,
                                  exact_bits_reference, frame_bits, load_windows)

# Exact lengths printed by can-utils' canframelen.c (can_frame_length(..., CFL_EXACT, CAN_MTU)),
# compiled from linux-can/can-utils and run on these frames once; nominal = CFL_NO_BITSTUFFING,
# worst = CFL_WORSTCASE. (id, extended, data hex, nominal, worst, exact)
CANFRAMELEN = [
    (0x000, False, "", 47, 55, 53),
    (0x000, False, "0000000000000000", 111, 135, 127),
    (0x7FF, False, "FFFFFFFFFFFFFFFF", 111, 135, 126),
    (0x555, False, "5555555555555555", 111, 135, 112),
    (0x030, False, "0011223344556677", 111, 135, 115),
    (0x020, False, "E803012A00002A9C", 111, 135, 118),
    (0x701, False, "00", 55, 65, 59),
    (0x123, False, "001122", 71, 85, 74),
    (0x12345678, True, "0011223344556677", 131, 160, 134),
    (0x00000000, True, "", 67, 80, 74),
    (0x1FFFFFFF, True, "FFFFFFFFFFFFFFFF", 131, 160, 149),
]


def _arrays(frames):
    n = len(frames)
    ids = np.array([f[0] for f in frames], dtype=np.uint32)
    flags = np.array([FLAG_EXTENDED if f[1] else 0 for f in frames], dtype=np.uint8)
    payloads = [bytes.fromhex(f[2]) for f in frames]
    dlc = np.array([len(p) for p in payloads], dtype=np.uint8)
    data = np.zeros((n, 8), dtype=np.uint8)
    for i, p in enumerate(payloads):
        data[i, :len(p)] = list(p)
    return ids, flags, dlc, data


def test_crc15_table_matches_canframelen():
    # first entries of crc_table[] in canframelen.c (CRC-15/CAN, polynomial 0x4599)
    assert CRC15_TABLE[:8].tolist() == [0x0000, 0x4599, 0x4EAB, 0x0B32, 0x58CF, 0x1D56,
                                        0x1664, 0x53FD]
    assert CRC15_TABLE[255] == 0x0095


def test_all_zero_frame_by_hand():
    # ID 0, DLC 0: SOF + 11 ID + RTR + IDE + r0 + 4 DLC = 19 zeros, CRC-15 of zeros = 0: 15 more.
    # 34 equal bits: a stuff bit after bits 5, 10 (the stuff bit starts the next run, so 5 more
    # zeros are needed each time), 15, 20, 25, 30: 6 stuff bits. 34 + 6 + 13 trailer = 53.
    assert exact_bits_reference(0, b"") == 53
    bits = frame_bits(*_arrays([(0, False, "", 0, 0, 0)]))
    assert bits["exact"][0] == 53 and bits["nominal"][0] == 47 and bits["worst"][0] == 55


def test_frames_against_canframelen():
    ids, flags, dlc, data = _arrays(CANFRAMELEN)
    bits = frame_bits(ids, flags, dlc, data)
    assert bits["nominal"].tolist() == [f[3] for f in CANFRAMELEN]
    assert bits["worst"].tolist() == [f[4] for f in CANFRAMELEN]
    assert bits["exact"].tolist() == [f[5] for f in CANFRAMELEN]
    for f in CANFRAMELEN:
        assert exact_bits_reference(f[0], bytes.fromhex(f[2]), extended=f[1]) == f[5]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8)),
                min_size=1, max_size=40))
def test_vectorised_matches_bit_by_bit(frames):
    n = len(frames)
    ids = np.array([f[0] for f in frames], dtype=np.uint32)
    dlc = np.array([len(f[1]) for f in frames], dtype=np.uint8)
    data = np.zeros((n, 8), dtype=np.uint8)
    for i, (_, payload) in enumerate(frames):
        data[i, :len(payload)] = list(payload)
    exact = frame_bits(ids, np.zeros(n, np.uint8), dlc, data)["exact"]
    expected = [exact_bits_reference(i, p) for i, p in frames]
    assert exact.tolist() == expected
    # stuffing is bounded by the worst case and adds at least nothing
    assert all(47 + 8 * len(p) <= e <= 55 + 10 * len(p) for (_, p), e in zip(frames, expected))


def test_extended_vectorised_matches_bit_by_bit():
    rng = np.random.default_rng(3)
    n = 200
    ids = rng.integers(0, 1 << 29, n).astype(np.uint32)
    dlc = rng.integers(0, 9, n).astype(np.uint8)
    data = rng.integers(0, 256, (n, 8)).astype(np.uint8)
    exact = frame_bits(ids, np.full(n, FLAG_EXTENDED, np.uint8), dlc, data)["exact"]
    expected = [exact_bits_reference(int(i), bytes(d[:k]), extended=True)
                for i, d, k in zip(ids, data, dlc)]
    assert exact.tolist() == expected


def test_remote_and_error_frames():
    ids = np.array([0x123, 0x123, 0x0], dtype=np.uint32)
    flags = np.array([FLAG_REMOTE, 0, FLAG_ERROR], dtype=np.uint8)
    dlc = np.array([4, 0, 8], dtype=np.uint8)
    bits = frame_bits(ids, flags, dlc, np.zeros((3, 8), np.uint8))
    # a remote frame has no data field: same length as a data frame with DLC 0 except the RTR bit
    assert bits["nominal"][0] == 47 and bits["worst"][0] == 55
    assert bits["exact"][0] == exact_bits_reference(0x123, bytes(4), remote=True)
    assert bits["exact"][2] == 0 and bits["nominal"][2] == 0  # error frames: length unknown


def test_load_windows_by_hand():
    # 100 frames of 100 bits every 1 ms at 1 Mbit/s. A 10.5 ms window (no frame can sit on its
    # edge) always holds 11 of them. Mean: all bits over the time from the first to the last frame.
    t = np.arange(100) * 1e-3
    w = load_windows(t, np.full(100, 100), 1e6, 0.0105)
    assert w["mean"] == pytest.approx(100 * 100 / 1e6 / 0.099)
    assert w["peak"] == pytest.approx(11 * 100 / 1e6 / 0.0105)
    starts, loads = w["bins"]
    assert len(starts) == 9  # whole 10.5 ms bins in 99 ms
    # frames 0..94 fall in the 9 whole bins (94.5 ms); frame 95.. in the partial one, left out
    assert loads.sum() * 0.0105 * 1e6 == pytest.approx(95 * 100)
    # then 20 frames 0.1 ms apart at 0.2 s: the peak window starts at the burst and holds all 20
    t2 = np.concatenate((t, 0.2 + np.arange(20) * 1e-4))
    w = load_windows(t2, np.full(len(t2), 100), 1e6, 0.0105)
    assert w["peak"] == pytest.approx(20 * 100 / 1e6 / 0.0105)
    assert w["peak_time"] == pytest.approx(0.2)


def test_all_eight_byte_frames_fast_path_matches_bit_by_bit():
    # the usual HIL log (11-bit IDs, 8 data bytes only) takes a two-bytes-per-step path
    rng = np.random.default_rng(11)
    n = 400
    ids = rng.integers(0, 0x800, n).astype(np.uint32)
    data = rng.integers(0, 256, (n, 8)).astype(np.uint8)
    data[:50] = 0x00  # long runs: many stuff bits
    data[50:100] = 0xFF
    exact = frame_bits(ids, np.zeros(n, np.uint8), np.full(n, 8, np.uint8), data)["exact"]
    assert exact.tolist() == [exact_bits_reference(int(i), bytes(d)) for i, d in zip(ids, data)]
