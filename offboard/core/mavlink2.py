"""Unsigned MAVLink 2 packets byte for byte as pymavlink's ``MAVLink.send`` writes them, without its message
objects: the framing and the CRC, defined once for the app's link (:mod:`offboard.app.link`, which packs pymavlink
message objects) and the built-in sim's telemetry (:mod:`sim_bridge.wire`, which packs ``encode`` arguments).

:func:`crc_mcrf4xx` is MAVLink's CRC-16/MCRF4XX (X.25: poly 0x1021 reflected, init 0xFFFF) by ``fastcrc`` where it
is installed (as pymavlink does; 0.1 us for a packet), else by ``binascii.crc_hqx`` (the same polynomial
unreflected: reflect the input bytes and the result; 0.35 us; pymavlink's pure-Python fallback takes ~10 us).
"""

from __future__ import annotations

import binascii
import struct

try:
    from fastcrc.crc16 import mcrf4xx as _fast_crc  # pymavlink's optional C CRC
except ImportError:  # pragma: no cover - fastcrc is optional
    _fast_crc = None

STX2 = 0xFD
_STX2 = bytes((STX2,))
_HEAD = struct.Struct("<6B")  # after STX: len, incompat flags, compat flags, seq, sysid, compid (msgid follows)
CRC16 = struct.Struct("<H")
_REV8 = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))


def crc_hqx_mcrf4xx(data: bytes) -> int:
    """:func:`crc_mcrf4xx` by ``binascii`` (the fallback without ``fastcrc``)."""
    c = binascii.crc_hqx(data.translate(_REV8), 0xFFFF)
    return _REV8[c & 0xFF] << 8 | _REV8[c >> 8]


crc_mcrf4xx = crc_hqx_mcrf4xx if _fast_crc is None else _fast_crc


def msg_id_bytes(msg_id: int) -> bytes:
    """A message id as the header carries it: 24 bits, little-endian."""
    return struct.pack("<I", msg_id)[:3]


def packet(payload: bytes, seq: int, sysid: int, compid: int, msg_id: bytes, crc_extra: bytes) -> bytes:
    """The packet of a packed payload (``msg_id`` from :func:`msg_id_bytes`, ``crc_extra`` one byte): the payload's
    trailing zeros cut (one byte kept), the header, the CRC over header, payload and CRC extra."""
    payload = payload.rstrip(b"\0") or b"\0"
    body = _HEAD.pack(len(payload), 0, 0, seq, sysid, compid) + msg_id + payload
    return _STX2 + body + CRC16.pack(crc_mcrf4xx(body + crc_extra))
