"""MAVLink 2 framing for the sim's hot paths, byte for byte what pymavlink's ``encode(...).pack(mav)`` gives.

pymavlink builds a message object per packet; at the API link's rates that was most of the sim's telemetry
cost. :class:`Packer` packs a message type straight from the ``encode`` arguments with a precompiled ``struct``
into the packet :func:`offboard.core.mavlink2.packet` frames (the framing and CRC the app's link uses too).
:class:`Decoder` is the inverse for the setpoints that arrive every lockstep block. Unsigned MAVLink 2
only (the sim never signs); sequence numbers and counters are those of the link's ``pymavlink.MAVLink``,
so packets from here and from pymavlink interleave on one link.
"""

from __future__ import annotations

import inspect
import operator
import struct
from typing import Any

from offboard.core.mavlink2 import CRC16, STX2, crc_mcrf4xx, msg_id_bytes, packet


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
        self._msg_id_bytes = msg_id_bytes(self.msg_id)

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
        seq = mav.seq
        mav.seq = (seq + 1) % 256
        buf = packet(self._struct.pack(*values), seq, mav.srcSystem, mav.srcComponent, self._msg_id_bytes, self._extra)
        mav.total_packets_sent += 1
        mav.total_bytes_sent += len(buf)
        return buf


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
        crc = CRC16.unpack_from(buf, 10 + plen)[0]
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
