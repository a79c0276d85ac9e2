"""python-can's udp_multicast datagrams, decoded without msgpack for the common frame.

python-can (``can.interfaces.udp_multicast.utils.pack_message``) sends each frame as a msgpack
map of eleven fields in a fixed order: timestamp, arbitration_id, is_extended_id,
is_remote_frame, is_error_frame, channel, dlc, data, is_fd, bitrate_switch,
error_state_indicator. Its receiver decodes that with ``msgpack.unpackb``, builds a dict and
calls ``can.Message(check=True, **fields)``: about 10 us a frame on these machines, paid by
every node for every frame it reads and by the run's frame logger for every frame on the bus.

:func:`decode` reads that layout directly for the frame every node of this project sends and
receives: a classic data frame (not remote, not error, not FD), no channel, 0-8 data bytes,
11- or 29-bit identifier. It returns None for anything else (any other field value, another
layout, a shorter or longer datagram), and the caller then uses python-can's decoder, so what
python-can would accept or refuse is unchanged. For the frames it does decode, the
``can.Message`` is field for field the one python-can's decoder gives (checked in
``tests/test_busio.py`` against ``unpack_message`` on generated and mutated datagrams).
"""
from __future__ import annotations

import can

__all__ = ["decode"]

_HEAD = b"\x8b\xa9timestamp\xcb"           # map of 11, "timestamp", float64 follows
_ID_KEY = b"\xaearbitration_id"
_EXT_KEY = b"\xaeis_extended_id"
# is_remote_frame False, is_error_frame False, channel None, then the "dlc" key
_FLAGS = b"\xafis_remote_frame\xc2\xaeis_error_frame\xc2\xa7channel\xc0\xa3dlc"
_DATA_KEY = b"\xa4data\xc4"                 # "data", bin 8 (its length byte follows)
_TAIL = b"\xa5is_fd\xc2\xaebitrate_switch\xc2\xb5error_state_indicator\xc2"
_ID_AT = len(_HEAD) + 8 + len(_ID_KEY)      # the identifier's first byte
_N_FLAGS = len(_FLAGS)
_N_TAIL = len(_TAIL)
_FALSE, _TRUE = 0xC2, 0xC3
_Message = can.Message


def decode(raw: bytes, timestamp: float) -> can.Message | None:
    """The frame in one udp_multicast datagram, or None if it is not the common layout.

    Args:
        raw: the whole datagram (``bytes``).
        timestamp: the receive time to give the frame, s (python-can's receiver replaces the
            sender's timestamp by the socket's receive time in the same way).

    Returns:
        The ``can.Message``, or None: decode it with python-can's ``unpack_message``.
    """
    if not raw.startswith(_HEAD) or not raw.startswith(_ID_KEY, 20):
        return None
    at = _ID_AT
    first = raw[at]
    if first < 0x80:                 # positive fixint
        ident, at = first, at + 1
    elif first == 0xCC:              # uint 8
        ident, at = raw[at + 1], at + 2
    elif first == 0xCD:              # uint 16
        ident, at = (raw[at + 1] << 8) | raw[at + 2], at + 3
    elif first == 0xCE:              # uint 32
        ident, at = int.from_bytes(raw[at + 1:at + 5], "big"), at + 5
    else:
        return None
    if not raw.startswith(_EXT_KEY, at):
        return None
    flag = raw[at + 15]
    if flag == _FALSE:
        extended, limit = False, 0x800
    elif flag == _TRUE:
        extended, limit = True, 0x20000000
    else:
        return None
    at += 16
    if ident >= limit or not raw.startswith(_FLAGS, at):
        return None
    at += _N_FLAGS
    dlc = raw[at]
    if dlc > 8 or not raw.startswith(_DATA_KEY, at + 1) or raw[at + 7] != dlc:
        return None
    start = at + 8
    end = start + dlc
    if len(raw) != end + _N_TAIL or not raw.endswith(_TAIL):
        return None
    return _Message(timestamp=timestamp, arbitration_id=ident, is_extended_id=extended,
                    dlc=dlc, data=raw[start:end], check=False)
