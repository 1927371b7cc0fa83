"""MAVLink 2 framing for the sim's hot paths, byte for byte what pymavlink's ``encode(...).pack(mav)`` gives.

pymavlink builds a message object per packet and computes the CRC in pure Python (~10 us for a 60-byte
packet unless the optional ``fastcrc`` is installed); at the API link's rates that was most of the sim's
telemetry cost. :class:`Packer` packs a message type straight from the ``encode`` arguments with a
precompiled ``struct``, and :func:`crc_mcrf4xx` computes MAVLink's CRC-16/MCRF4XX with ``fastcrc`` where it
is installed (as pymavlink does; 0.1 us for a packet), else with ``binascii.crc_hqx`` (the same CRC
polynomial unreflected: reflect the input bytes and the result; 0.35 us).
:class:`Decoder` is the inverse for the setpoints that arrive every lockstep block. Unsigned MAVLink 2
only (the sim never signs); sequence numbers and counters are those of the link's ``pymavlink.MAVLink``,
so packets from here and from pymavlink interleave on one link.
"""

from __future__ import annotations

import binascii
import inspect
import operator
import struct
from typing import Any

try:
    from fastcrc.crc16 import mcrf4xx as _fast_crc  # pymavlink's optional C CRC
except ImportError:  # pragma: no cover - fastcrc is optional
    _fast_crc = None

_REV8 = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))
_CRC = struct.Struct("<H")
_HEAD = struct.Struct("<6B")  # len, incompat flags, compat flags, seq, sysid, compid
STX2 = 0xFD
_STX2 = bytes((STX2,))


def crc_hqx_mcrf4xx(data: bytes) -> int:
    """MAVLink's X.25 CRC (CRC-16/MCRF4XX: poly 0x1021 reflected, init 0xFFFF) of ``data``, by ``binascii``."""
    c = binascii.crc_hqx(data.translate(_REV8), 0xFFFF)
    return _REV8[c & 0xFF] << 8 | _REV8[c >> 8]


crc_mcrf4xx = crc_hqx_mcrf4xx if _fast_crc is None else _fast_crc


def _wire_plan(cls: Any) -> list[tuple[int, int]]:
    """(index in the ``encode`` argument list, array length or 0) of each field in wire order."""
    return [(cls.fieldnames.index(n), k) for n, k in zip(cls.ordered_fieldnames, cls.array_lengths, strict=True)]


class Packer:
    """``Packer(dialect, "NAME").pack(mav, *args)`` -> the packet ``mav.name_encode(*args).pack(mav)`` is,
    ``args`` as ``name_encode`` takes them (trailing extension fields may be left to their defaults)."""

    def __init__(self, dialect: Any, name: str) -> None:
        cls = getattr(dialect, f"MAVLink_{name.lower()}_message")
        params = inspect.signature(getattr(dialect.MAVLink, f"{name.lower()}_encode")).parameters.values()
        self._defaults = tuple(p.default for p in params if p.default is not inspect.Parameter.empty)
        self._n_args = len(cls.fieldnames)
        self.msg_id = cls.id
        self._struct = struct.Struct(cls.unpacker.format)
        self._extra = bytes([cls.crc_extra])
        self._plan = _wire_plan(cls)
        self._plain = all(k == 0 for _, k in self._plan)
        # the wire order of a message without array fields, picked from the arguments in C
        self._wire_order = operator.itemgetter(*(i for i, _ in self._plan)) if self._plain else None
        self._msg_id_bytes = struct.pack("<I", self.msg_id)[:3]  # 24-bit little-endian

    def pack(self, mav: Any, *args: Any) -> bytes:
        if len(args) < self._n_args:
            args += self._defaults[len(args) - self._n_args :]
        if self._wire_order is not None:
            values = self._wire_order(args)
        else:
            values = []
            for i, k in self._plan:
                if k:
                    values.extend(args[i])
                else:
                    values.append(args[i])
        payload = self._struct.pack(*values).rstrip(b"\0") or b"\0"  # MAVLink 2 trailing-zero truncation
        seq = mav.seq
        mav.seq = (seq + 1) % 256
        # the header after STX, then the msgid; the CRC covers them and the payload
        body = _HEAD.pack(len(payload), 0, 0, seq, mav.srcSystem, mav.srcComponent) + self._msg_id_bytes + payload
        packet = _STX2 + body + _CRC.pack(crc_mcrf4xx(body + self._extra))
        mav.total_packets_sent += 1
        mav.total_bytes_sent += len(packet)
        return packet


class Decoder:
    """A single unsigned MAVLink 2 packet of one message type -> the pymavlink message object, or None."""

    def __init__(self, dialect: Any, cls: Any) -> None:
        self.cls = cls
        self.msg_id = cls.id
        self._struct = struct.Struct(cls.unpacker.format)
        self._extra = bytes([cls.crc_extra])
        self._plan = _wire_plan(cls)
        self._n_args = len(cls.fieldnames)
        self._header_cls = dialect.MAVLink_header

    def decode(self, buf: bytes) -> Any | None:
        """``buf`` must be exactly one packet (a datagram); None if it is not one of this type, or bad."""
        if len(buf) < 12 or buf[0] != STX2 or buf[2] != 0:  # incompat flags (signing): not here
            return None
        plen = buf[1]
        if len(buf) != 12 + plen or (buf[7] | buf[8] << 8 | buf[9] << 16) != self.msg_id:
            return None
        crc = _CRC.unpack_from(buf, 10 + plen)[0]
        if crc_mcrf4xx(buf[1 : 10 + plen] + self._extra) != crc:
            return None
        size = self._struct.size
        raw = buf[10 : 10 + plen]
        payload = raw + bytes(size - plen) if plen < size else raw  # trailing zeros that MAVLink 2 truncated
        values = self._struct.unpack(payload[:size])
        args: list[Any] = [None] * self._n_args
        j = 0
        for i, k in self._plan:
            if k:
                args[i] = list(values[j : j + k])
                j += k
            else:
                args[i] = values[j]
                j += 1
        msg = self.cls(*args)
        msg._header = self._header_cls(self.msg_id, 0, buf[3], plen, buf[4], buf[5], buf[6])
        msg._msgbuf = bytearray(buf)
        msg._payload = raw
        msg._crc = crc
        return msg
