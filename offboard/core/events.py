"""PX4's events interface (libevents over MAVLink EVENT, id 410): event ids, the refusal events the built-in sim
sends and the EVENT packet's payload, pure functions both the sim and the app read.

An event id is PX4's ``events::ID(name)``: the low 24 bits of the 32-bit FNV-1a hash of the event's name, with
the autopilot's component (1) in the top 8 bits. ``log_levels`` packs the internal level in the high nibble
and the external one in the low nibble (``events::Log``: 0 emergency ... 2 critical ... 6 info ... 7 debug).

The pymavlink release this project uses (2.4.50) generates no EVENT class in any of its dialects, so the
payload is written and read here after the message definition of MAVLink's common.xml (fields in wire
order: ``id`` u32, ``event_time_boot_ms`` u32, ``sequence`` u16, ``destination_component`` u8,
``destination_system`` u8, ``log_levels`` u8, ``arguments`` u8[40]); its CRC extra comes from that
definition as mavgen computes it (:func:`crc_extra`).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

MSG_ID_EVENT = 410
EVENT_FORMAT = struct.Struct("<IIHBBB40s")
_WIRE_FIELDS = (  # (type, name, array length) in wire order (largest type first, as mavgen sorts them)
    ("uint32_t", "id", 0),
    ("uint32_t", "event_time_boot_ms", 0),
    ("uint16_t", "sequence", 0),
    ("uint8_t", "destination_component", 0),
    ("uint8_t", "destination_system", 0),
    ("uint8_t", "log_levels", 0),
    ("uint8_t", "arguments", 40),
)
LOG_CRITICAL, LOG_INFO = 2, 6
AUTOPILOT_COMPONENT = 1  # the top 8 bits of a PX4 (autopilot) event id


def _x25(data: bytes, crc: int = 0xFFFF) -> int:
    """MAVLink's CRC-16/MCRF4XX (X.25), bytewise."""
    for b in data:
        tmp = b ^ (crc & 0xFF)
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


def crc_extra() -> int:
    """mavgen's CRC extra of EVENT: X.25 over ``"EVENT "`` and each field's ``"type name "`` (plus the array length
    as one byte), folded to 8 bits."""
    text = b"EVENT "
    for ftype, fname, length in _WIRE_FIELDS:
        text += f"{ftype} {fname} ".encode()
        if length:
            text += bytes((length,))
    crc = _x25(text)
    return (crc & 0xFF) ^ (crc >> 8)


EVENT_CRC_EXTRA = crc_extra()


def fnv1a_32(name: str) -> int:
    h = 0x811C9DC5
    for b in name.encode():
        h = ((h ^ b) * 0x01000193) & 0xFFFFFFFF
    return h


def event_id(name: str, component: int = AUTOPILOT_COMPONENT) -> int:
    """PX4's ``events::ID(name)``."""
    return (fnv1a_32(name) & 0xFFFFFF) | (component << 24)


@dataclass(frozen=True)
class EventDef:
    """One event: its name (PX4's where PX4 has the same event), external log level and message; ``{1}``, ``{2}``
    in the message are its arguments (``args``: struct formats, little-endian, packed in order)."""

    name: str
    level: int
    message: str
    args: str = ""

    @property
    def id(self) -> int:
        return event_id(self.name)


# The refusals the built-in vehicle reports. commander_disarming_denied_not_landed and
# commander_modeswitch_not_avail (arguments: the PX4 custom mode, u32, and PX4's navigation_mode_t, u8) are PX4's
# own events; the three arming refusals are the sim's (PX4 reports those through its health and arming checks).
REFUSALS = (
    EventDef("sim_arm_denied_not_landed", LOG_CRITICAL, "Arming denied: not landed"),
    EventDef("sim_arm_denied_offboard_lost", LOG_CRITICAL, "Arming denied: offboard signal lost"),
    EventDef("sim_arm_denied_land_mode", LOG_CRITICAL, "Arming denied: land mode"),
    EventDef("commander_disarming_denied_not_landed", LOG_CRITICAL, "Disarming denied, not landed"),
    EventDef("commander_modeswitch_not_avail", LOG_CRITICAL,
             "Switching to mode '{2}' is currently not possible", "IB"),
)
BY_ID = {e.id: e for e in REFUSALS}
BY_NAME = {e.name: e for e in REFUSALS}
# PX4's navigation_mode_t (vehicle_status nav_state) values the events name
NAVIGATION_MODES = {0: "Manual", 1: "Altitude", 2: "Position", 3: "Mission", 4: "Hold", 5: "Return", 10: "Acro",
                    12: "Descend", 13: "Termination", 14: "Offboard", 15: "Stabilized", 17: "Takeoff", 18: "Land"}


_NAV_STATE = {(1, 0): 0, (2, 0): 1, (3, 0): 2, (4, 2): 17, (4, 3): 4, (4, 4): 3, (4, 5): 5, (4, 6): 18,
              (5, 0): 10, (6, 0): 14, (7, 0): 15}  # (PX4 main mode, sub mode) -> navigation_mode_t


def navigation_mode(main: int, sub: int) -> int:
    """PX4's navigation_mode_t of a custom (main, sub) mode; 255 (unknown) for one PX4 does not have."""
    return _NAV_STATE.get((main, sub), 255)


@dataclass(frozen=True)
class Event:
    """A decoded EVENT payload."""

    id: int
    time_boot_ms: int
    sequence: int
    destination_component: int
    destination_system: int
    log_levels: int
    arguments: bytes

    @property
    def level(self) -> int:
        """The external log level (``events::Log``)."""
        return self.log_levels & 0x0F


def event_payload(defn: EventDef, time_boot_ms: int, sequence: int, args: tuple[int, ...] = (),
                  destination: tuple[int, int] = (0, 0)) -> bytes:
    """The EVENT payload of ``defn`` (broadcast unless ``destination`` = (system, component))."""
    arguments = struct.pack("<" + defn.args, *args) if defn.args else b""
    return EVENT_FORMAT.pack(defn.id, time_boot_ms & 0xFFFFFFFF, sequence & 0xFFFF, destination[1], destination[0],
                             (LOG_INFO << 4) | defn.level, arguments)


def decode_event_payload(payload: bytes) -> Event:
    """An EVENT payload (MAVLink 2 trims trailing zeros: shorter payloads are zero-extended)."""
    raw = bytes(payload[: EVENT_FORMAT.size]).ljust(EVENT_FORMAT.size, b"\x00")
    eid, t_ms, seq, dcomp, dsys, levels, arguments = EVENT_FORMAT.unpack(raw)
    return Event(eid, t_ms, seq, dcomp, dsys, levels, arguments)


def event_text(event: Event) -> str:
    """The readable message of ``event``: the catalogue's, with its arguments; else the id in hex."""
    defn = BY_ID.get(event.id)
    if defn is None:
        return f"event 0x{event.id:08x}"
    values: tuple[int, ...] = ()
    if defn.args:
        values = struct.unpack_from("<" + defn.args, event.arguments)
    if defn.name == "commander_modeswitch_not_avail":
        custom, nav = values
        return defn.message.replace("{2}", NAVIGATION_MODES.get(nav, f"{(custom >> 16) & 0xFF}.{custom >> 24}"))
    return defn.message
