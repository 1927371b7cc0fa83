"""PX4's events (MAVLink EVENT, 410) as the app reads them: the vehicle's refusal reasons in words.

PX4 and the built-in sim report why they refused a command (arming, a mode change) as STATUSTEXT only on links
that have seen a GCS heartbeat, and as an EVENT on every link; the app, a companion (MAV_TYPE_ONBOARD_CONTROLLER),
reads the EVENT. pymavlink 2.4.50 has no EVENT class, so its parser hands the packet on as ``UNKNOWN_410``
without checking its CRC: :func:`decode_event` checks it with EVENT's CRC extra (``offboard.core.events``) and
decodes the payload. (pymavlink does not check the signature of a message it does not know either: on a signed
link an EVENT is as trustworthy as an unsigned packet.)

The app's telemetry listener calls :func:`refusal_reason` on each ``UNKNOWN_410`` it is handed.
"""

from __future__ import annotations

import os
import struct

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.app.link import Message
from offboard.core.events import EVENT_CRC_EXTRA, MSG_ID_EVENT, Event, decode_event_payload, event_text

EVENT_TYPE = f"UNKNOWN_{MSG_ID_EVENT}"  # how pymavlink names a received EVENT
_HEADER_V2 = 10
_SIGNATURE = 13


def decode_event(msg: Message) -> Event | None:
    """The EVENT in ``msg`` (an ``UNKNOWN_410`` from the link), its CRC checked; None for any other message, a
    MAVLink 1 frame or a bad CRC."""
    if msg.get_type() != EVENT_TYPE:
        return None
    buf = bytes(msg.get_msgbuf())
    if len(buf) < _HEADER_V2 + 2 or buf[0] != mavlink.PROTOCOL_MARKER_V2:
        return None
    end = len(buf) - 2 - (_SIGNATURE if buf[2] & mavlink.MAVLINK_IFLAG_SIGNED else 0)
    if end < _HEADER_V2:
        return None
    crc = mavlink.x25crc(buf[1:end])
    crc.accumulate(bytes((EVENT_CRC_EXTRA,)))
    if struct.unpack_from("<H", buf, end)[0] != crc.crc:
        return None
    return decode_event_payload(buf[_HEADER_V2:end])


def refusal_reason(msg: Message, sysid: int = 0, compid: int = 0) -> str | None:
    """The readable text of the EVENT in ``msg`` if it is broadcast or addressed to ``(sysid, compid)`` (0: any),
    e.g. ``"Arming denied: not landed"``, ``"Switching to mode 'Offboard' is currently not possible"``; an event
    the catalogue does not know reads ``"event 0x…"``. None if ``msg`` is no (valid) EVENT for us."""
    event = decode_event(msg)
    if event is None:
        return None
    if event.destination_system not in (0, sysid) and sysid != 0:
        return None
    if event.destination_component not in (0, compid) and compid != 0:
        return None
    return event_text(event)
