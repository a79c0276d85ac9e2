"""hil.rt.datagram.decode: python-can's udp_multicast datagram read without msgpack.

Every datagram here is built by python-can's own ``pack_message``; the reference is python-can's
own ``unpack_message(..., check=True)`` (what its receiver does). For the frames ``decode`` takes
it must give the same ``can.Message`` field for field; for everything else it must decline
(None), so that the caller falls back to python-can and nothing python-can refuses gets in.
"""
import random

import can
import msgpack
import pytest
from can.interfaces.udp_multicast.utils import pack_message, unpack_message

from hil.rt.datagram import decode

FIELDS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame",
          "channel", "dlc", "is_fd", "bitrate_switch", "error_state_indicator", "is_rx")


def _same(a: can.Message, b: can.Message) -> None:
    for name in FIELDS:
        assert getattr(a, name) == getattr(b, name), name
    assert bytes(a.data) == bytes(b.data)
    assert type(a.data) is type(b.data)


def _reference(raw: bytes, ts: float):
    try:
        return unpack_message(raw, {"timestamp": ts}, True)
    except Exception:   # noqa: BLE001 - whatever python-can refuses
        return None


@pytest.mark.parametrize("ident,extended", [(0, False), (0x7F, False), (0x80, False),
                                            (0xFF, False), (0x100, False), (0x7FF, False),
                                            (0x800, True), (0xFFFF, True), (0x10000, True),
                                            (0x1FFFFFFF, True), (5, True)])
@pytest.mark.parametrize("dlc", [0, 1, 7, 8])
def test_classic_frames_decode_like_python_can(ident, extended, dlc):
    data = bytes(range(0xA0, 0xA0 + dlc))
    msg = can.Message(arbitration_id=ident, is_extended_id=extended, data=data,
                      timestamp=123.25)
    raw = pack_message(msg)
    ours = decode(raw, 4.5)
    assert ours is not None
    _same(ours, unpack_message(raw, {"timestamp": 4.5}, True))
    assert ours.timestamp == 4.5            # the receive time, not the sender's


@pytest.mark.parametrize("kwargs", [
    {"is_remote_frame": True, "dlc": 8, "data": b""},
    {"is_error_frame": True},
    {"is_fd": True, "data": bytes(12)},
    {"is_fd": True, "bitrate_switch": True, "data": bytes(8)},
    {"is_fd": True, "error_state_indicator": True, "data": bytes(8)},
    {"channel": "vcan0"},
    {"channel": 3},
])
def test_other_frames_are_left_to_python_can(kwargs):
    fields = {"arbitration_id": 0x181, "is_extended_id": False, "data": bytes(8)} | kwargs
    raw = pack_message(can.Message(**fields))
    assert decode(raw, 1.0) is None
    assert unpack_message(raw, {"timestamp": 1.0}, True) is not None   # python-can takes it


def test_layouts_python_can_would_refuse_or_read_otherwise_are_declined():
    good = can.Message(arbitration_id=0x10, is_extended_id=False, data=bytes(8))
    fields = {"timestamp": 0.0, "arbitration_id": 0x10, "is_extended_id": False,
              "is_remote_frame": False, "is_error_frame": False, "channel": None, "dlc": 8,
              "data": bytes(8), "is_fd": False, "bitrate_switch": False,
              "error_state_indicator": False}
    assert pack_message(good) == msgpack.packb(fields, use_bin_type=True)
    bad = [
        fields | {"arbitration_id": 0x800},                      # 11-bit ID out of range
        fields | {"arbitration_id": 0x20000000, "is_extended_id": True},
        fields | {"dlc": 9},                                     # dlc without its bytes
        fields | {"dlc": 7},                                     # dlc != len(data)
        fields | {"data": bytes(9), "dlc": 9},                   # 9 bytes on classic CAN
        fields | {"timestamp": 1},                               # an int, not a float64
        {k: fields[k] for k in reversed(fields)},                # another field order
        {k: v for k, v in fields.items() if k != "channel"},     # a field missing
        fields | {"extra": 1},                                   # a field more
    ]
    for variant in bad:
        raw = msgpack.packb(variant, use_bin_type=True)
        assert decode(raw, 1.0) is None, variant
    raw = pack_message(good)
    for cut in (0, 1, 20, 60, len(raw) - 1):
        assert decode(raw[:cut], 1.0) is None
    assert decode(raw + b"\x00", 1.0) is None


def test_mutated_datagrams_never_decode_to_something_python_can_reads_otherwise():
    """Random byte flips of real datagrams: whatever decode takes, python-can reads the same."""
    rng = random.Random(20261217)
    taken = declined = 0
    for _ in range(3000):
        ident = rng.choice([0x10, 0x181, 0x7FF, 0x1ABCDE])
        dlc = rng.randint(0, 8)
        raw = bytearray(pack_message(can.Message(
            arbitration_id=ident, is_extended_id=ident > 0x7FF,
            data=bytes(rng.getrandbits(8) for _ in range(dlc)))))
        if rng.random() < 0.5:   # one byte of the timestamp or the data: still a frame
            spots = list(range(12, 20)) + list(range(len(raw) - 46 - dlc, len(raw) - 46))
            raw[rng.choice(spots)] = rng.getrandbits(8)
        else:                     # anywhere, one to three bytes
            for _ in range(rng.randint(1, 3)):
                raw[rng.randrange(len(raw))] = rng.getrandbits(8)
        ours = decode(bytes(raw), 2.0)
        if ours is None:
            declined += 1
            continue
        taken += 1
        ref = _reference(bytes(raw), 2.0)
        assert ref is not None, bytes(raw)
        _same(ours, ref)
    # Flips in the timestamp or the data bytes still decode; most others are declined.
    assert taken > 1000 and declined > 1000, (taken, declined)
