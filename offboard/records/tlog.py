"""A robust reader for telemetry logs in the QGroundControl / MAVProxy format.

A tlog is a sequence of records ``>Q usec`` (Unix time in microseconds, big-endian) followed by one raw
MAVLink v1 (``0xFE``) or v2 (``0xFD``) packet. The offboard app's run folders put the direction in the two
low bits of the timestamp (``offboard.records.writer``: 0 = from the vehicle, 1 = sent by the app); MAVProxy puts
its link number there; QGroundControl leaves them as they fall.

pymavlink's own reader (``mavutil.mavlink_connection(path)``) skips what it cannot parse without telling
where or how much. :func:`read_tlog` instead walks the records itself, checks every packet's length and CRC
(pymavlink's decoder), and when a record does not parse it looks for the next offset where a plausible
timestamp is followed by a packet that does, and reports the skipped bytes as a :class:`BadSpan` (byte
offsets, length, why). A record cut by the end of the file (a crash while writing) is a span of kind
``"truncated"``. Everything else is used.

Pure parsing over ``bytes``; :func:`read_tlog_file` is the file edge.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink

MAGIC_V1, MAGIC_V2 = 0xFE, 0xFD
# plausible Unix times (2000-01-01 .. 2100-01-01) in microseconds
T_MIN_US, T_MAX_US = 946_684_800 * 10**6, 4_102_444_800 * 10**6
MAX_BACKWARDS_US = 60 * 10**6  # resync candidates may step back at most this far (clock slew)
MAX_FORWARDS_US = 7 * 86_400 * 10**6
# larger steps are accepted only when the next record confirms the new time base
SUSPECT_BACKWARDS_US, SUSPECT_FORWARDS_US = 1 * 10**6, 10 * 10**6


@dataclass(frozen=True)
class TlogRecord:
    offset: int  # byte offset of the record (its timestamp) in the file
    t: float  # Unix time, s (the low two bits included, as pymavlink's tlog reader stamps its messages)
    link: int  # the two low timestamp bits: direction in offboard run folders, link number for MAVProxy
    msg: Any  # the pymavlink message
    raw: bytes  # the packet as recorded (header .. CRC [.. signature])

    @property
    def type(self) -> str:
        return self.msg.get_type()


@dataclass(frozen=True)
class BadSpan:
    start: int  # byte offset of the first skipped byte
    end: int  # byte offset just after the last skipped byte
    kind: str  # "corrupt" (resynchronised after it) or "truncated" (the file ends inside a record)
    reason: str

    @property
    def length(self) -> int:
        return self.end - self.start


@dataclass
class TlogStats:
    size: int = 0
    records: int = 0
    unknown: int = 0  # records whose message id the dialect does not know (kept, not CRC-checked)
    clock_jumps: int = 0  # steps of the timestamps (> 1 s back or > 10 s on) confirmed by the next record
    bad_spans: list[BadSpan] = field(default_factory=list)

    @property
    def bad_bytes(self) -> int:
        return sum(s.length for s in self.bad_spans)

    def describe(self) -> str:
        text = f"{self.records} records, {self.size} bytes"
        if self.unknown:
            text += f", {self.unknown} of unknown message ids"
        if self.clock_jumps:
            text += f", {self.clock_jumps} clock jump(s)"
        if self.bad_spans:
            spans = "; ".join(
                f"{s.kind} bytes {s.start}..{s.end} ({s.length} B: {s.reason})" for s in self.bad_spans[:5]
            )
            more = f"; ... {len(self.bad_spans) - 5} more" if len(self.bad_spans) > 5 else ""
            text += f"; {len(self.bad_spans)} bad span(s), {self.bad_bytes} B skipped: {spans}{more}"
        return text


def _packet_length(data: bytes | memoryview, p: int) -> int | None:
    """Length of the packet starting at ``p`` from its header, or None if ``p`` is not a magic byte."""
    magic = data[p]
    if magic == MAGIC_V2:
        if p + 3 > len(data):
            return 12  # at least a header: reported as truncated by the caller
        signed = data[p + 2] & mavlink.MAVLINK_IFLAG_SIGNED
        return 10 + data[p + 1] + 2 + (mavlink.MAVLINK_SIGNATURE_BLOCK_LEN if signed else 0)
    if magic == MAGIC_V1:
        if p + 2 > len(data):
            return 8
        return 6 + data[p + 1] + 2
    return None


class _Decoder:
    def __init__(self) -> None:
        self.mav = mavlink.MAVLink(None)
        self.mav.robust_parsing = True

    def decode(self, buf: bytes) -> Any:
        """The message, or raises ``mavlink.MAVError`` (bad length, bad CRC, bad payload)."""
        try:
            return self.mav.decode(bytearray(buf))
        except mavlink.MAVError:
            raise
        except Exception as exc:  # struct errors on malformed payloads
            raise mavlink.MAVError(f"undecodable payload: {exc!r}") from None


def _try_record(
    data: bytes,
    p: int,
    dec: _Decoder,
    prev_us: int | None,
    window: tuple[int, int] = (MAX_BACKWARDS_US, MAX_FORWARDS_US),
) -> tuple[int, int, Any, int] | str:
    """Parse one record at ``p``: ``(usec, packet_len, msg, end)`` or a reason string. With ``prev_us``, the
    timestamp must lie within ``window`` (back, forwards) of it."""
    n = len(data)
    if p + 8 > n:
        return "truncated"
    usec = struct.unpack_from(">Q", data, p)[0]
    if not T_MIN_US <= usec <= T_MAX_US:
        return f"implausible timestamp {usec}"
    if prev_us is not None and not (prev_us - window[0] <= usec <= prev_us + window[1]):
        return f"timestamp jump {usec - prev_us} us"
    if p + 8 >= n:
        return "truncated"
    plen = _packet_length(data, p + 8)
    if plen is None:
        return f"no MAVLink magic (0x{data[p + 8]:02x})"
    end = p + 8 + plen
    if end > n:
        return "truncated"
    try:
        msg = dec.decode(data[p + 8 : end])
    except mavlink.MAVError as exc:
        return str(exc)
    return usec, plen, msg, end


def _resync(data: bytes, start: int, dec: _Decoder, prev_us: int | None) -> int | None:
    """The first offset ``>= start`` where a record parses and is followed by a record boundary (another
    parsing record or the end of the data), or None."""
    n = len(data)
    p = start
    while True:
        # a record begins 8 bytes before a magic byte
        cand = [i for i in (data.find(b"\xfd", p + 8), data.find(b"\xfe", p + 8)) if i >= 0]
        if not cand:
            return None
        q = min(cand) - 8
        got = _try_record(data, q, dec, prev_us)
        if not isinstance(got, str):
            end = got[3]
            if end == n:
                return q
            nxt = _try_record(data, end, dec, got[0])
            if not isinstance(nxt, str) or nxt == "truncated":
                return q
        p = q + 1
        if p >= n:
            return None


def iter_tlog(
    data: bytes, stats: TlogStats | None = None, progress: Callable[[float], None] | None = None
) -> Iterator[TlogRecord]:
    """The records of a tlog held in ``data``, in file order; bad spans go to ``stats.bad_spans``."""
    stats = stats if stats is not None else TlogStats()
    data = bytes(data)
    n = len(data)
    stats.size = n
    dec = _Decoder()
    p = 0
    prev_us: int | None = None
    next_progress = 0
    while p < n:
        if progress is not None and p >= next_progress:
            progress(p / n)
            next_progress = p + max(n // 200, 1 << 16)
        got = _try_record(data, p, dec, None)
        if not isinstance(got, str) and prev_us is not None:
            step = got[0] - prev_us
            if step > SUSPECT_FORWARDS_US or step < -SUSPECT_BACKWARDS_US:
                # a clock step (logs appended to each other, the PC's clock set) if the next record agrees
                # with the new time base; otherwise this one timestamp is damaged
                strict = (SUSPECT_BACKWARDS_US, SUSPECT_FORWARDS_US)
                nxt = "truncated" if got[3] == n else _try_record(data, got[3], dec, got[0], strict)
                if not isinstance(nxt, str) or nxt == "truncated":
                    stats.clock_jumps += 1
                else:
                    got = f"timestamp jump {step} us (the next record does not follow it)"
        if isinstance(got, str):
            q = _resync(data, p + 1, dec, prev_us)
            if q is None and prev_us is not None:  # nothing on the old time base: look for a new one
                q = _resync(data, p + 1, dec, None)
            if q is None:
                if got == "truncated":
                    stats.bad_spans.append(BadSpan(p, n, "truncated", "the file ends inside a record"))
                else:
                    stats.bad_spans.append(BadSpan(p, n, "corrupt", f"{got}; no valid record after it"))
                break
            stats.bad_spans.append(BadSpan(p, q, "corrupt", got))
            p = q
            continue
        usec, _plen, msg, end = got
        if msg.get_type().startswith("UNKNOWN"):
            stats.unknown += 1
        stats.records += 1
        prev_us = usec
        yield TlogRecord(p, usec * 1e-6, usec & 3, msg, data[p + 8 : end])
        p = end
    if progress is not None:
        progress(1.0)


def read_tlog_file(
    path: str | Path, progress: Callable[[float], None] | None = None
) -> tuple[list[TlogRecord], TlogStats]:
    """All usable records of the tlog at ``path`` and what was skipped."""
    stats = TlogStats()
    data = Path(path).read_bytes()
    return list(iter_tlog(data, stats, progress)), stats


def sequence_gaps(records: list[TlogRecord], link: int | None = None) -> dict[tuple[int, int], dict[str, int]]:
    """Per sender ``(sysid, compid)``: packets seen and packets missing according to the MAVLink sequence
    numbers (a jump of 128 or more is taken as a restart or reordering, not as loss)."""
    out: dict[tuple[int, int], dict[str, int]] = {}
    last: dict[tuple[int, int], int] = {}
    for r in records:
        if link is not None and r.link != link:
            continue
        key = (r.msg.get_srcSystem(), r.msg.get_srcComponent())
        d = out.setdefault(key, {"packets": 0, "lost": 0, "restarts": 0})
        d["packets"] += 1
        seq = r.msg.get_seq()
        if key in last:
            gap = (seq - last[key] - 1) % 256
            if gap < 128:
                d["lost"] += gap
            else:
                d["restarts"] += 1
        last[key] = seq
    return out


__all__ = ["BadSpan", "TlogRecord", "TlogStats", "iter_tlog", "read_tlog_file", "sequence_gaps"]
