"""What the analysis reads from recorded MAVLink packets: the vehicle's ids, the values and stamp of a setpoint,
and a message packed again as the recorded sender packed it (to compare a replayed setpoint byte for byte)."""

from __future__ import annotations

import os
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.app.telemetry import GCS_OR_COMPANION_TYPES
from offboard.core.keys import is_signed_packet
from offboard.records.stamps import ms_to_s
from offboard.records.tlog import TlogRecord

SETPOINT_TYPES = ("SET_ATTITUDE_TARGET", "SET_ACTUATOR_CONTROL_TARGET")
MAV_AUTOPILOT_INVALID = 8  # a HEARTBEAT of a component that is not a flight controller

Setpoint = tuple[float, float, float, float]


def sender(record: TlogRecord) -> tuple[int, int]:
    """(system, component) of the packet's sender."""
    return record.msg.get_srcSystem(), record.msg.get_srcComponent()


def vehicle_ids(records: list[TlogRecord]) -> tuple[int, int] | None:
    """(system, component) of the first HEARTBEAT from a vehicle (not a GCS, companion, gimbal ...)."""
    for r in records:
        if r.type != "HEARTBEAT" or r.msg.type in GCS_OR_COMPANION_TYPES:
            continue
        if r.msg.autopilot != MAV_AUTOPILOT_INVALID:
            return sender(r)
    return None


def setpoint_values(msg: Any) -> Setpoint:
    """The four numbers of a setpoint message (rates + throttle, or 4 controls)."""
    if msg.get_type() == "SET_ATTITUDE_TARGET":
        return (float(msg.body_roll_rate), float(msg.body_pitch_rate), float(msg.body_yaw_rate), float(msg.thrust))
    c = list(msg.controls)
    return (float(c[0]), float(c[1]), float(c[2]), float(c[3]))


def setpoint_stamp(msg: Any) -> float:
    """The vehicle time a setpoint message carries, s."""
    if msg.get_type() == "SET_ATTITUDE_TARGET":
        return ms_to_s(msg.time_boot_ms)
    return float(msg.time_usec * 1e-6)


def encode_like(msg: Any, recorded: TlogRecord) -> bytes:
    """``msg`` packed as the recorded packet's sender would have: same sysid, compid, sequence, version. A signed
    record (MAVLink 2 signing) is packed signed, with its signature block (link id, timestamp, signature) taken from
    the record: the key is never recorded, so the signature cannot be made again; every other byte is compared."""
    rm = recorded.msg
    raw = recorded.raw
    mav = mavlink.MAVLink(None, srcSystem=rm.get_srcSystem(), srcComponent=rm.get_srcComponent())
    mav.seq = rm.get_seq()
    if not is_signed_packet(raw):
        return bytes(msg.pack(mav, force_mavlink1=raw[0] == 0xFE))
    mav.signing.secret_key = bytes(32)  # a placeholder: its signature is replaced by the recorded one below
    mav.signing.sign_outgoing = True
    mav.signing.link_id = raw[-13]
    mav.signing.timestamp = int.from_bytes(raw[-12:-6], "little")
    return bytes(msg.pack(mav))[:-6] + bytes(raw[-6:])


_DECODER = mavlink.MAVLink(None)


def decode(packet: bytes) -> Any:
    """The message of one packet, as the vehicle would read it."""
    return _DECODER.decode(bytearray(packet))


__all__ = ["SETPOINT_TYPES", "Setpoint", "decode", "encode_like", "sender", "setpoint_stamp", "setpoint_values",
           "vehicle_ids"]  # fmt: skip
