"""The MAVLink 2 face of the built-in X4: to any client it is a PX4 quadrotor on SITL's UDP ports.

Sockets (all on 127.0.0.1; ports from ``[sim_link]`` of configs/sim.toml or ``--ports``):

==============  =========================  ==========================================================
link            sim binds -> sends to      traffic
==============  =========================  ==========================================================
offboard API    14580 -> 14540 (app)       full MAVLink: telemetry (``api_rates``), commands, params,
                                           setpoints; lockstep marker SYSTEM_TIME; CAMERA_TRIGGER
                                           (seq, t_us) for each camera frame published
GCS             18570 -> 14550 (QGC)       same protocol, GCS rates (``gcs_rates``)
ground truth    ephemeral -> 14560         send-only: HIL_STATE_QUATERNION, LOCAL_POSITION_NED and
                                           ATTITUDE_QUATERNION (float, true state), ACTUATOR_OUTPUT_STATUS
                                           (rotor thrusts in N), all stamped with sim time
camera          TCP listen 14570           frames, see ``sim_bridge.camera_stream``
==============  =========================  ==========================================================

As PX4 does, each UDP link replies to the last address that sent to it (so MAVSDK/mavutil
``udpin:127.0.0.1:14540`` on the app side and a client that connects *to* 14580 both work); "sent" means a
CRC-valid packet of a known message from a GCS or companion: whatever else arrives is refused, counted by
reason and logged at most once a second per reason (docs/sim.md, Bad input). Ports are bound without sharing:
one in use is a :class:`PortInUseError` that names it.
Identity: sysid 1, compid 1 (MAV_COMP_ID_AUTOPILOT1), MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, PX4
custom modes (``sim_bridge.vehicle.Mode``). Times in messages are sim time (``time_boot_ms`` since sim
start; TIMESYNC answers with sim nanoseconds).

Commands (COMMAND_LONG and COMMAND_INT), each answered by COMMAND_ACK:
400 COMPONENT_ARM_DISARM (param2 21196 forces), 176 DO_SET_MODE (param1 must have
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED; param2 main, param3 sub mode), 22 NAV_TAKEOFF (param7 AMSL, NaN ->
MIS_TAKEOFF_ALT), 21 NAV_LAND, 511 SET_MESSAGE_INTERVAL (param2 us; -1 off, 0 default),
510 GET_MESSAGE_INTERVAL, 512 REQUEST_MESSAGE (answered ACCEPTED then the message; DENIED if the sim
cannot produce it), 520 REQUEST_AUTOPILOT_CAPABILITIES. Anything else: UNSUPPORTED.

Setpoints: SET_ATTITUDE_TARGET (type_mask 128 rates + thrust; 7 attitude + thrust; other masks by the
bits), SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED; position and/or velocity, yaw, yaw rate),
SET_ACTUATOR_CONTROL_TARGET: group_mlx 0 = PX4 normalised (controls[0..2] roll/pitch/yaw torque in
[-1, 1] of the mixer's full scale, controls[3] thrust in [0, 1] through the thrust curve);
**group_mlx 200 = built-in sim only, paper-exact: controls[0..2] body torque in N m (FRD),
controls[3] collective thrust in N**, straight to the rotor allocation.

Signing (``--key FILE``, :meth:`SimServer.sign_with`): every link signs what it sends (link ids 0 api, 1 GCS,
2 truth, one replay window over all of them) and refuses every packet not signed with the key, counted as
``unsigned`` or ``bad_sign`` (a wrong signature, a replayed or too old timestamp), except HEARTBEAT and
RADIO_STATUS, accepted unsigned as PX4 does (``offboard.core.keys.UNSIGNED_OK``) but never moving a link's peer.
SETUP_SIGNING sets the key of every link (all zeros: signing off), as PX4 stores it; with a key it must come
signed with that key (docs/sim.md, Signing).

Parameters: PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET, INT32 values byte-wise encoded as
PX4 does (a C-cast float is accepted on PARAM_SET when unambiguous). A PARAM_SET out of range is
answered with the unchanged value; unknown names get no answer.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import errno
import functools
import json
import logging
import math
import os
import re
import socket
import struct
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink

from offboard.core.events import BY_NAME, EVENT_CRC_EXTRA, MSG_ID_EVENT, EventDef, event_payload, navigation_mode
from offboard.core.keys import (
    KEY_BYTES,
    accept_unsigned_ok,
    bad_data_reason,
    check_keeping_window,
    setup_signing,
)
from sim_bridge.camera_stream import CameraServer, FrameSource
from sim_bridge.clock import LockstepGate, RealTimePacer, SimClock
from sim_bridge.sensors import SensorConfig, SensorSuite
from sim_bridge.simconfig import STREAMS, SimConfig
from sim_bridge.vehicle import (
    FORCE_MAGIC,
    INT32,
    PARAM_BY_NAME,
    AttitudeThrust,
    Mode,
    PositionTarget,
    RatesThrust,
    Result,
    TorqueThrust,
    Vehicle,
    decode_custom_mode,
)

log = logging.getLogger(__name__)

SYSID, COMPID = 1, 1
HOST = "127.0.0.1"
EARTH_RADIUS = 6378137.0
GROUP_SI = 200  # SET_ACTUATOR_CONTROL_TARGET group of the paper-exact torque + thrust input
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # "1.15.0 official", for AUTOPILOT_VERSION
_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
)
_CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
)
_MAG_NED = (0.21, 0.015, 0.42)  # gauss, roughly PX4 SITL's home
_NAN21 = [math.nan] * 21
_STATE_MESSAGES = ("HIGHRES_IMU", "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "ODOMETRY")
_STREAM_BY_ID = {v: k for k, v in STREAMS.items()}


class _StateSample(NamedTuple):
    """The values of the state messages at one step (plain floats; times in us; a tuple: built every step)."""

    t_imu: int
    accel: list[float]
    gyro: list[float]
    t_att: int
    q: list[float]
    rates: list[float]
    rot: tuple[float, ...]  # R(q) row-major
    t_vel: int
    v_ned: list[float]
    position: list[float]


def _rot(q: list[float]) -> tuple[float, ...]:
    """R(q / |q|), body -> NED, row-major (offboard.core.geometry.quat_to_rot in floats)."""
    w, x, y, z = q
    s = 2.0 / (w * w + x * x + y * y + z * z)
    return (
        1.0 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y),
        s * (x * y + w * z), 1.0 - s * (x * x + z * z), s * (y * z - w * x),
        s * (x * z - w * y), s * (y * z + w * x), 1.0 - s * (x * x + y * y),
    )  # fmt: skip


def _rotate(r: tuple[float, ...], v: Any) -> list[float]:
    """``R v``."""
    return [r[0] * v[0] + r[1] * v[1] + r[2] * v[2], r[3] * v[0] + r[4] * v[1] + r[5] * v[2],
            r[6] * v[0] + r[7] * v[1] + r[8] * v[2]]  # fmt: skip


def _velocity_ned(s: Any) -> list[float]:
    """``R(q) V`` of a plant state (``PlantState.velocity_ned`` in floats)."""
    return _rotate(_rot(s.quaternion.tolist()), s.velocity.tolist())


def _rotate_t(r: tuple[float, ...], v: Any) -> list[float]:
    """``R^T v``."""
    return [r[0] * v[0] + r[3] * v[1] + r[6] * v[2], r[1] * v[0] + r[4] * v[1] + r[7] * v[2],
            r[2] * v[0] + r[5] * v[1] + r[8] * v[2]]  # fmt: skip


def int_to_param_float(value: int) -> float:
    """PX4's byte-wise encoding of an INT32 parameter in PARAM_VALUE.param_value."""
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def param_float_to_int(value: float) -> int:
    return struct.unpack("<i", struct.pack("<f", value))[0]


@dataclass
class Ports:
    """Where the sim sends (app/GCS/truth) and binds (api_local/gcs_local/camera); 0 binds = ephemeral."""

    api: int = 14540
    api_local: int = 14580
    gcs: int = 14550
    gcs_local: int = 18570
    truth: int = 14560
    camera: int = 14570

    @classmethod
    def parse(cls, spec: str, base: Ports) -> Ports:
        """``api=24540,api_local=0,gcs=24550,...`` over ``base``."""
        values = dict(base.__dict__)
        for item in filter(None, (s.strip() for s in spec.split(","))):
            key, sep, val = item.partition("=")
            if not sep or key not in values:
                raise ValueError(f"--ports: {item!r}: expected one of {', '.join(values)} = PORT")
            port = int(val)
            if not 0 <= port <= 65535:
                raise ValueError(f"--ports: {item!r}: port out of range")
            values[key] = port
        return cls(**values)


class PortInUseError(RuntimeError):
    """A port the sim must bind is taken (another flight, PX4 SITL, a GCS ...); the message names it."""


def _bind_udp(port: int, what: str) -> socket.socket:
    """A UDP socket bound to ``HOST:port`` (0: ephemeral). No SO_REUSEADDR or SO_REUSEPORT: a port another socket
    holds is refused (:class:`PortInUseError`), never shared."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((HOST, port))
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise PortInUseError(_in_use("UDP", port, what)) from None
        raise
    sock.setblocking(False)
    return sock


def _in_use(proto: str, port: int, what: str) -> str:
    return (f"{proto} port {HOST}:{port} ({what}) is already in use (another flight or autopilot on this machine?); "
            "choose free ports with --ports or [sim_link]")


class RateLimitedLog:
    """Log lines at most once a second (wall clock) per key; the ones held back are counted in the next line."""

    def __init__(self, period: float = 1.0) -> None:
        self.period = period
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}

    def note(self, key: str, detail: str) -> None:
        now = time.monotonic()
        if now - self._last.get(key, -math.inf) < self.period:
            self._held[key] = self._held.get(key, 0) + 1
            return
        self._last[key] = now
        held = self._held.pop(key, 0)
        log.warning("%s: %s%s", key, detail, f" (and {held} more since the last line)" if held else "")


class _GuardedMAVLink(mavlink.MAVLink):
    """pymavlink's ``MAVLink`` whose :meth:`send` (every ``<name>_send`` goes through it) drops, counts and logs a
    message that cannot be packed instead of raising into the sim's loop."""

    def __init__(self, link: Link, file: _Wire, srcSystem: int, srcComponent: int) -> None:
        super().__init__(file, srcSystem=srcSystem, srcComponent=srcComponent)
        self._link = link

    def send(self, mavmsg: Any, force_mavlink1: bool = False) -> None:
        try:
            super().send(mavmsg, force_mavlink1=force_mavlink1)
        except (struct.error, ArithmeticError, ValueError, TypeError) as exc:
            self._link.refuse("pack", f"{mavmsg.get_type()} not sent: {exc!r}")


class _Parser(mavlink.MAVLink):
    """pymavlink's parser, whose signature check leaves the replay window as it was when a packet fails it
    (``offboard.core.keys.check_keeping_window``: one forged packet cannot make a client's next ones look old)."""

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        return check_keeping_window(self.signing, msgbuf, srcSystem, srcComponent, super().check_signature)


class _EventMessage(mavlink.MAVLink_message):
    """A MAVLink EVENT (410) packet around a payload from ``offboard.core.events`` (pymavlink 2.4.50 has no EVENT
    class), framed by pymavlink like any message."""

    def __init__(self, payload: bytes) -> None:
        super().__init__(MSG_ID_EVENT, "EVENT")
        self._payload = payload

    def pack(self, mav: Any, force_mavlink1: bool = False) -> bytes:
        return bytes(self._pack(mav, EVENT_CRC_EXTRA, self._payload, force_mavlink1=force_mavlink1))


class _Udp(asyncio.DatagramProtocol):
    def __init__(self, link: Link) -> None:
        self.link = link

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.link.received(data, addr)

    def error_received(self, exc: Exception) -> None:  # e.g. ICMP port unreachable: nobody listening
        self.link.send_errors += 1
        self.link.unreachable_wall = time.monotonic()


@dataclass
class Stream:
    interval: float  # s of sim time; 0 = off
    default: float
    next_due: float = 0.0


DATAGRAM_MAX = 1400  # bytes: the packets of a step (a lockstep block) share datagrams up to this size


class _Wire:
    """The ``file`` a link's pymavlink ``MAVLink`` writes each packet into: :meth:`Link.send_packet`."""

    def __init__(self, link: Link) -> None:
        self._link = link

    def write(self, buf: bytes) -> None:
        self._link.send_packet(buf)


@dataclass
class Link:
    """One MAVLink UDP endpoint of the sim.

    Outgoing packets are collected while the sim computes a step (``SimServer.batching``) and go out
    concatenated, as few datagrams of at most ``DATAGRAM_MAX`` bytes as they fill (PX4 batches its
    MAVLink UDP output the same way), when the step's work is done; otherwise at once. ``connected``:
    a send-only link on a connected socket (the ground truth), so the kernel's port-unreachable
    errors show (``unreachable_wall``).

    ``mav`` is the link's pymavlink ``MAVLink``: it encodes (``mav.<name>_send(...)``, :meth:`send`) into
    :meth:`send_packet` and parses what arrives, both through pymavlink's public API, so a key in
    ``mav.signing`` signs what the link sends and checks what it receives."""

    name: str
    remote: tuple[str, int]
    server: SimServer
    rates: dict[str, float]
    connected: bool = False
    mav: mavlink.MAVLink = field(init=False)
    transport: asyncio.DatagramTransport | None = None
    streams: dict[str, Stream] = field(default_factory=dict)
    rx: int = 0
    tx: int = 0
    send_errors: int = 0
    unreachable_wall: float = -math.inf
    remote_sysid: int = 255
    remote_compid: int = 0
    last_heartbeat_wall: float = 0.0
    active: list[tuple[str, Stream]] | None = None  # the streams that are on (None: to be listed again)
    next_due: float = -math.inf  # sim time when the first of them is due
    gcs_seen: bool = False  # a GCS heartbeat came in on this link: it gets STATUSTEXT (as PX4 sends it)
    dropped: dict[str, int] = field(default_factory=dict)  # refused input by reason (docs/sim.md, Bad input)
    _out: list[bytes] = field(default_factory=list)
    _out_len: int = 0
    _parser: mavlink.MAVLink = field(init=False)

    def __post_init__(self) -> None:
        self.mav = _GuardedMAVLink(self, _Wire(self), srcSystem=SYSID, srcComponent=COMPID)
        self._parser = self._new_parser()
        for name in STREAMS:
            hz = float(self.rates.get(name, 0.0))
            interval = 1.0 / hz if hz > 0 else 0.0
            self.streams[name] = Stream(interval, interval)

    @property
    def local_port(self) -> int:
        assert self.transport is not None
        return self.transport.get_extra_info("sockname")[1]

    def received(self, data: bytes, addr: tuple[str, int]) -> None:
        """A datagram: its good packets are handled, everything else counted in ``dropped`` by reason (nothing
        received can raise out of here). The link's peer (``remote``) moves to ``addr`` only on a CRC-valid packet
        of a known message from a GCS or companion (not from an autopilot component: another vehicle, or one
        posing as this one), so garbage never re-targets it."""
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception as exc:  # robust parsing should not raise; never let a datagram kill the sim
            self.refuse("parser", f"parser raised {exc!r}")
            self._parser = self._new_parser()
            return
        if self._parser.buf_len() > 0:  # MAVLink over UDP never splits a packet: a leftover is a cut packet
            self.refuse("truncated", f"{self._parser.buf_len()} bytes of a cut packet from {addr}")
            self._parser = self._new_parser()
        server = self.server
        for msg in msgs:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                self.refuse(bad_data_reason(msg.reason, msg.data), f"{msg.reason} from {addr}")
                continue
            if kind.startswith("UNKNOWN_"):  # no definition: its CRC cannot be checked
                self.refuse("unknown_id", f"{kind} from {addr}")
                continue
            if msg.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1:
                self.refuse("autopilot", f"{kind} from autopilot {msg.get_srcSystem()}/1 at {addr}")
                continue
            self.rx += 1
            if self.mav.signing.secret_key is None or msg.get_signed():  # (an UNSIGNED_OK message moves nothing)
                self.remote = addr
                self.remote_sysid, self.remote_compid = msg.get_srcSystem(), msg.get_srcComponent()
            if server.queueing():  # lockstep with a lead: handled at the next block boundary, in order
                server.inbox.append((self, msg))
                server.wake_input()
            else:
                self.dispatch(msg)

    def refuse(self, reason: str, detail: str) -> None:
        """Count one refused input under ``reason`` and log it (at most one line a second per reason)."""
        self.dropped[reason] = self.dropped.get(reason, 0) + 1
        self.server.refusals.note(f"{self.name} link: refused ({reason})", detail)

    def dispatch(self, msg: Any) -> None:
        try:
            self.server.handle(self, msg)
        except Exception as exc:  # a handler's bug or an input it did not foresee: counted, the sim flies on
            self.refuse("handler", f"{msg.get_type()}: {exc!r}")

    def _new_parser(self) -> mavlink.MAVLink:
        """A robust pymavlink parser checking signatures with ``mav.signing`` (the same object: a key set there
        signs what is sent and checks what arrives); its own, so a cut packet is dropped without touching the
        encoder's sequence."""
        parser = _Parser(None)
        parser.robust_parsing = True
        parser.signing = self.mav.signing
        return parser

    def send(self, msg: Any) -> None:
        """Send a pymavlink message object (with this link's sequence number): ``mav.send``."""
        self.mav.send(msg)

    def send_packet(self, buf: bytes) -> None:
        """Send a packed MAVLink packet: now, or with the rest of the step (``SimServer.batching``)."""
        if self.transport is None:
            return
        self.tx += 1
        if self._out_len + len(buf) > DATAGRAM_MAX:
            self.flush()
        self._out.append(buf)
        self._out_len += len(buf)
        if not self.server.batching:
            self.flush()

    def flush(self) -> None:
        if not self._out or self.transport is None:
            return
        data = self._out[0] if len(self._out) == 1 else b"".join(self._out)
        self._out.clear()
        self._out_len = 0
        try:
            self.transport.sendto(data, None if self.connected else self.remote)
        except OSError:
            self.send_errors += 1


class SimServer:
    """The vehicle, its clock and its links. :meth:`run` is the sim's main loop."""

    def __init__(
        self,
        config: SimConfig,
        *,
        seed: int = 0,
        lockstep: bool = False,
        speed: float = 1.0,
        ports: Ports | None = None,
        frame_source: FrameSource | None = None,
        camera_rate_hz: float | None = None,
        sensors: SensorConfig | None = None,
        duration: float | None = None,
        key: bytes | None = None,
    ) -> None:
        self.config = config
        self.vehicle = Vehicle(
            config.vehicle,
            config.perturbations,
            config.sim_vehicle,
            config.param_overrides,
            config.initial_state,
            seed=seed,
        )
        self.clock = SimClock(round(config.sim_vehicle.dt * 1e6))
        self.lockstep = lockstep
        self.speed = speed
        self.duration = duration
        lc = config.link
        self.ports = ports or Ports(
            lc.api_port, lc.api_local_port, lc.gcs_port, lc.gcs_local_port, lc.truth_port, lc.camera_port
        )
        self.api = Link("api", (HOST, self.ports.api), self, lc.api_rates)
        self.gcs = Link("gcs", (HOST, self.ports.gcs), self, lc.gcs_rates)
        self.truth = Link("truth", (HOST, self.ports.truth), self, {}, connected=True)
        self.links = (self.api, self.gcs)
        self.batching = False  # collect the links' packets until flush_links() (the work of a step)
        self.gate = LockstepGate()
        self.lead = lc.lockstep_lead if lockstep else 0  # blocks run ahead of the app's answers
        self._period_us = round(lc.lockstep_period * 1e6)
        self._answered_us = -1  # lead > 0: the marker time whose answer released the newest block
        self.inbox: deque[tuple[Link, Any]] = deque()  # lead > 0: input waiting for the next block boundary
        self._free_pacer = RealTimePacer(1.0)  # lockstep's run-on (real time) after a timeout
        self._release = asyncio.Event()
        self._release_waiter: asyncio.Future[bool] | None = None  # the lockstep wait's (cheap) future
        self._next_publish = -math.inf  # no stream, truth or camera tick is due before this sim time
        self.frame_source = frame_source
        self.camera: CameraServer | None = None
        self._truth_interval = 1.0 / lc.truth_rate_hz
        self._truth_due = 0.0
        cam_hz = lc.camera_rate_hz if camera_rate_hz is None else camera_rate_hz
        self._camera_interval = 1.0 / cam_hz if cam_hz > 0 else 0.0
        self._camera_due = 0.0
        self._camera_tick = 0  # frame seq = camera tick, so skipped ticks show as gaps
        self._render_busy = False
        self._render_pool: concurrent.futures.ThreadPoolExecutor | None = None
        self.frames_skipped = 0
        # sim_bridge.sensors models (None: telemetry is the true state, plus [sim_vehicle] IMU noise)
        self.sensors = None if sensors is None else SensorSuite(sensors, np.random.default_rng([seed, 0]))
        self._meas: dict[str, Any] = {}
        self._state_step = -1  # _state()'s cache: the step it was computed at
        self._state_cache: _StateSample | None = None
        self._announced = self._vehicle_status()  # (mode, armed, failsafe) the last heartbeat told
        self._handlers: dict[str, Callable[[Link, Any], None] | None] = {}  # handle(): message type -> _on_*
        self._stopping = False
        self.started = False
        self.refusals = RateLimitedLog()  # the links' refused input, one log line a second per reason
        self._event_seq = 0  # EVENT sequence (PX4's events interface)
        self._refusals_due = 0.0  # sim time of the next NAMED_VALUE_INT report of the bad-input counters
        self._refusals_told: dict[str, int] = {}
        self.steps_taken = 0
        self.wall_started = 0.0
        self.home = (config.sim_vehicle.home_lat_deg, config.sim_vehicle.home_lon_deg, config.sim_vehicle.home_alt_m)
        if key is not None:
            self.sign_with(key)

    # -- signing ----------------------------------------------------------------------------------
    def sign_with(self, key: bytes, initial_timestamp: int = 0) -> None:
        """MAVLink 2 signing with ``key`` on every link (see the module docstring); the signing timestamp starts at
        the wall clock (the spec's clock for it, not the sim's), or at ``initial_timestamp`` if that is later."""
        streams: dict[tuple[int, int, int], int] = {}  # one replay window: a packet replayed on another link fails
        for link_id, link in enumerate((self.api, self.gcs, self.truth)):
            signing = link.mav.signing
            setup_signing(signing, key, link_id, time.time(), accept_unsigned_ok)
            signing.timestamp = max(signing.timestamp, initial_timestamp)
            signing.stream_timestamps = streams

    # -- sockets ----------------------------------------------------------------------------------
    async def start(self) -> dict[str, int]:
        """Bind every port (refused with :class:`PortInUseError` if one is taken: nothing is shared)."""
        loop = asyncio.get_running_loop()
        for link, port, what in ((self.api, self.ports.api_local, "api_local"),
                                 (self.gcs, self.ports.gcs_local, "gcs_local")):  # fmt: skip
            sock = _bind_udp(port, what)
            transport, _ = await loop.create_datagram_endpoint(functools.partial(_Udp, link), sock=sock)
            link.transport = transport
        # the ground truth: send-only from an ephemeral port, connected (so port-unreachable errors show)
        transport, _ = await loop.create_datagram_endpoint(
            functools.partial(_Udp, self.truth), local_addr=(HOST, 0), remote_addr=self.truth.remote
        )
        self.truth.transport = transport
        if self.frame_source is not None:
            self.camera = CameraServer(self.ports.camera)
            try:
                await self.camera.start()
            except OSError as exc:
                if exc.errno != errno.EADDRINUSE:
                    raise
                raise PortInUseError(_in_use("TCP", self.ports.camera, "camera")) from None
        self.started = True
        return self.bound_ports()

    def bound_ports(self) -> dict[str, int]:
        return {
            "api": self.ports.api,
            "api_local": self.api.local_port,
            "gcs": self.ports.gcs,
            "gcs_local": self.gcs.local_port,
            "truth": self.ports.truth,
            "truth_local": self.truth.local_port,
            "camera": self.camera.port if self.camera else 0,
        }

    async def close(self) -> None:
        self._stopping = True
        for link in (*self.links, self.truth):
            if link.transport is not None:
                link.transport.close()
        if self.camera is not None:
            await self.camera.close()
        if self._render_pool is not None:
            self._render_pool.shutdown(wait=False, cancel_futures=True)

    def stop(self) -> None:
        self._stopping = True
        self._signal_release()

    def refused_input(self) -> dict[str, int]:
        """The bad-input counters by reason, over both links, with the vehicle's setpoint counters
        (``sp_refused``: non-finite, ``sp_limited``: limited to what it can fly)."""
        out: dict[str, int] = {}
        for link in (*self.links, self.truth):
            for reason, n in link.dropped.items():
                out[reason] = out.get(reason, 0) + n
        v = self.vehicle
        out["sp_refused"], out["sp_limited"] = v.refused_setpoints, v.limited_setpoints
        return out

    def summary(self) -> str:
        """One line for stderr at exit: the refused input by link and reason."""
        parts = []
        for link in (*self.links, self.truth):
            counts = " ".join(f"{k}={n}" for k, n in sorted(link.dropped.items())) or "none"
            parts.append(f"{link.name}: {counts}")
        v = self.vehicle
        parts.append(f"vehicle: sp_refused={v.refused_setpoints} sp_limited={v.limited_setpoints}")
        return "sim: refused input: " + "; ".join(parts)

    def queueing(self) -> bool:
        """Is input queued for the block boundary (lockstep with a lead, attached, not running on)?"""
        g = self.gate
        return self.lead > 0 and g.attached and not g.free_running

    def wake_input(self) -> None:
        """Input was queued: a lockstep wait looks at it (without releasing anything by itself)."""
        if self._release_waiter is not None:
            _resolve(self._release_waiter, True)

    def _handle_inbox(self) -> None:
        """The queued input in arrival order, through the first answer that releases the block."""
        inbox, g = self.inbox, self.gate
        while inbox and not g.released:
            link, msg = inbox.popleft()
            link.dispatch(msg)

    def _signal_release(self) -> None:
        self._release.set()
        self.wake_input()  # a wait in progress returns (and finds the event set)

    async def _wait_release(self, timeout: float) -> bool:
        """Until the release event is set (True) or ``timeout`` wall seconds pass (False).

        What ``asyncio.wait_for(event.wait(), timeout)`` does, without a task and a timeout context per
        lockstep block (one future and one timer handle)."""
        if self._release.is_set():
            return True
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[bool] = loop.create_future()
        self._release_waiter = fut
        timer = loop.call_later(timeout, _resolve, fut, False)
        try:
            return await fut
        finally:
            timer.cancel()
            self._release_waiter = None

    # -- time ------------------------------------------------------------------------------------
    @property
    def t_us(self) -> int:
        return self.clock.t_us

    @property
    def t_ms(self) -> int:
        return self.clock.t_us // 1000

    # -- main loop ---------------------------------------------------------------------------------
    def flush_links(self) -> None:
        """Send what the links collected and stop collecting (before the loop waits or sleeps)."""
        self.batching = False
        self.api.flush()
        self.gcs.flush()
        self.truth.flush()

    async def run(self) -> None:
        self.wall_started = time.monotonic()
        self.batching = True
        self._publish(first=True)
        n = self.config.steps_per_lockstep
        pacer = RealTimePacer(self.speed)
        since_yield = 0
        while not self._stopping:
            if self.duration is not None and self.clock.t >= self.duration - 1e-9:
                break
            if self.lockstep:
                self._end_of_step_marker()
                self.flush_links()
                await self._lockstep_wait()
                if self._stopping:
                    break
                self.batching = True
                for _ in range(n):
                    self._step()
                self._heartbeat_keepalive()
            else:
                self.batching = True
                self._step()
                self.flush_links()
                delay = pacer.delay(self.clock.t)
                since_yield += 1
                if delay > 0.0005:
                    await asyncio.sleep(delay)
                    since_yield = 0
                elif since_yield >= 20:
                    await asyncio.sleep(0)
                    since_yield = 0
                    if delay < -0.5:  # far behind (CPU-bound at a high speed factor): do not try to catch up
                        pacer.rebase(self.clock.t)
        self.flush_links()  # the last step's packets (a --duration run ends here)

    def _step(self) -> None:
        v = self.vehicle
        v.step(self.config.sim_vehicle.dt)
        self.clock.step += 1
        self.steps_taken += 1
        if self._vehicle_status() != self._announced:
            self._heartbeat_on_change()
        sensors, t = self.sensors, self.clock.t
        if sensors is not None and not sensors.idle(t):  # (idle: nothing to sample or deliver at t)
            st = v.state
            v_ned = np.array(_velocity_ned(st)) if sensors.velocity_due(t) else None
            for sample in sensors.step(t, st.quaternion, st.omega, v_ned, v.specific_force):
                self._meas[sample.kind] = sample  # latest delivered sample of each kind
        self._publish()

    def _measured(self) -> tuple[Any, Any, Any] | None:
        """(imu, attitude, velocity) samples from the sensor models, or None if some has not arrived yet."""
        m = self._meas
        if "imu" not in m or "attitude" not in m or "velocity" not in m:
            return None
        return m["imu"], m["attitude"], m["velocity"]

    def _end_of_step_marker(self) -> None:
        self.api.mav.system_time_send(self._unix_us(), self.t_ms)

    async def _lockstep_wait(self) -> None:
        """Until the answer the next block needs: to the marker of ``t_k - lead * period`` (lead 0: this one).

        With a lead the queued input is handled here, in order, through that answer; a block whose answer
        came already (the first ``lead`` after attaching) takes no input, but the loop still reads its sockets."""
        g = self.gate
        need_us = max(self.t_us - self.lead * self._period_us, 0)
        if self.lead and g.attached and not g.free_running and need_us <= self._answered_us:
            await asyncio.sleep(0)
            return
        g.pause(need_us)
        self._release.clear()
        self._handle_inbox()
        if g.released:  # the answer was queued already: still let the loop read the sockets once
            await asyncio.sleep(0)
        timeout = self.config.link.lockstep_timeout
        last_beat = time.monotonic()
        deadline: float | None = None
        while not g.released and not self._stopping:
            if not g.attached:
                # Not attached yet: wait indefinitely, with a heartbeat each wall second.
                await self._wait_release(1.0)
                if not g.released and time.monotonic() - last_beat >= 1.0:
                    # for an app that starts late: this instant's telemetry again (same t, same
                    # state), then the marker; stream schedules are not touched
                    for link in self.links:
                        for name, _ in self._active_streams(link):
                            self._send_stream(link, name)
                    self._end_of_step_marker()
                    last_beat = time.monotonic()
                continue
            if g.free_running:
                # running on in real time: the next block is due when the wall clock says so
                wait = max(self._free_pacer.delay(self.clock.t + self.config.link.lockstep_period), 0.0)
            else:
                if deadline is None:
                    deadline = time.monotonic() + timeout
                wait = max(deadline - time.monotonic(), 0.0)
            woke = await self._wait_release(wait)
            self._handle_inbox()
            if g.released:
                break
            if not woke:
                if not g.free_running:
                    g.timeouts += 1
                    g.free_running = True
                    self._free_pacer.rebase(self.clock.t)
                    self._statustext(4, "Lockstep: no setpoint from the app, running on in real time")
                return
        if g.released:
            self._answered_us = need_us

    # -- telemetry ----------------------------------------------------------------------------------
    def _active_streams(self, link: Link) -> list[tuple[str, Stream]]:
        """The link's streams that are on, listed again after a schedule change (``link.active = None``)."""
        if link.active is None:
            # in lockstep SYSTEM_TIME on the API link is the end-of-step marker only
            skip = "SYSTEM_TIME" if self.lockstep and link is self.api else None
            link.active = [(n, st) for n, st in link.streams.items() if st.interval > 0.0 and n != skip]
        return link.active

    def _publish(self, first: bool = False) -> None:
        t = self.clock.t
        eps = 1e-9
        if first or t >= self._next_publish - eps:  # else nothing is due: skip the schedule scan
            nxt = math.inf
            for link in self.links:
                if first or t >= link.next_due - eps:  # else none of this link's streams is due
                    link_next = math.inf
                    for name, s in self._active_streams(link):
                        if first or t >= s.next_due - eps:
                            self._send_stream(link, name)
                            s.next_due = (t if first else s.next_due) + s.interval
                            if s.next_due < t - eps:
                                s.next_due = t + s.interval
                        if s.next_due < link_next:
                            link_next = s.next_due
                    link.next_due = link_next
                nxt = min(nxt, link.next_due)
            if first or t >= self._truth_due - eps:
                self._send_truth()
                self._truth_due = (t if first else self._truth_due) + self._truth_interval
            nxt = min(nxt, self._truth_due)
            if self.camera is not None and self._camera_interval > 0.0:
                if first or t >= self._camera_due - eps:
                    self._camera_due = (t if first else self._camera_due) + self._camera_interval
                    tick = self._camera_tick
                    self._camera_tick += 1
                    if self.camera.has_readers and self.frame_source is not None:
                        self._render(tick, t)
                nxt = min(nxt, self._camera_due)
            self._next_publish = nxt
        if t >= self._refusals_due:
            self._report_refusals(t)
        while self.vehicle.statustext:
            severity, text = self.vehicle.statustext.popleft()
            self._statustext(severity, text)

    def _report_refusals(self, t: float) -> None:
        """Each bad-input counter that moved, as NAMED_VALUE_INT (name = the reason) on both links, at most once a
        second of sim time (docs/sim.md, Bad input)."""
        self._refusals_due = t + 1.0
        counts = self.refused_input()
        for reason, n in counts.items():
            if self._refusals_told.get(reason, 0) != n:
                for link in self.links:
                    link.mav.named_value_int_send(self.t_ms, reason.encode(), min(n, 2**31 - 1))
        self._refusals_told = counts

    def _render(self, tick: int, t: float) -> None:
        """Render the frame of camera tick ``tick`` from the pose at ``t``.

        Lockstep, or a cheap source: synchronously (in lockstep the frame of step k is then on its way
        before step k's marker). A source marked ``slow`` in real time: on a worker thread, so it does
        not stall the physics; a tick that comes while the previous frame is still rendering is skipped."""
        assert self.camera is not None and self.frame_source is not None
        t_us = self.t_us
        if self.lockstep or not getattr(self.frame_source, "slow", False):
            self._frame_out(self.camera.publish(t_us, self.frame_source(self.vehicle.state, t), seq=tick), t_us)
            return
        if self._render_busy:
            self.frames_skipped += 1
            return
        if self._render_pool is None:
            self._render_pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="render")
        self._render_busy = True
        state = self.vehicle.state.copy()
        fut = asyncio.get_running_loop().run_in_executor(self._render_pool, self.frame_source, state, t)

        def done(f: asyncio.Future[Any], tick: int = tick, t_us: int = t_us) -> None:
            self._render_busy = False
            if not f.cancelled() and f.exception() is None and self.camera is not None:
                self._frame_out(self.camera.publish(t_us, f.result(), seq=tick), t_us)
            elif not f.cancelled():
                log.error("frame source failed: %r", f.exception())

        fut.add_done_callback(done)

    def _frame_out(self, seq: int, t_us: int) -> None:
        """A frame has been handed to the camera readers: CAMERA_TRIGGER on the API link, as PX4 sends when
        its camera trigger fires, with the frame's header ``t_us`` (sim time of the pose) and ``seq``."""
        self.api.mav.camera_trigger_send(t_us, seq)

    def _statustext(self, severity: int, text: str) -> None:
        """STATUSTEXT on the links that have seen a GCS heartbeat (as PX4 sends its log messages); a refusal also
        as an EVENT on every link (PX4's events interface, :func:`_refusal_event`)."""
        for link in self.links:
            if link.gcs_seen:
                link.mav.statustext_send(severity, text.encode()[:50])
        event = _refusal_event(text)
        if event is not None:
            defn, args = event
            payload = event_payload(defn, self.t_ms, self._event_seq, args)
            self._event_seq = (self._event_seq + 1) & 0xFFFF
            for link in self.links:
                link.send(_EventMessage(payload))

    def _unix_us(self) -> int:
        return 1_700_000_000_000_000 + self.t_us  # a fixed epoch + sim time: deterministic

    def _geo(self) -> tuple[int, int, int, int]:
        lat0, lon0, alt0 = self.home
        n, e, d = self.vehicle.state.position.tolist()
        lat = min(max(lat0 + math.degrees(n / EARTH_RADIUS), -90.0), 90.0)
        lon = (lon0 + math.degrees(e / (EARTH_RADIUS * math.cos(math.radians(lat0)))) + 180.0) % 360.0 - 180.0
        ground = self.config.sim_vehicle.ground_z
        alt = alt0 - (d - ground)
        return _int32(lat * 1e7), _int32(lon * 1e7), _int32(alt * 1000), _int32(-(d - ground) * 1000)

    def _heartbeat(self, mav: mavlink.MAVLink) -> Any:
        v = self.vehicle
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
            mavlink.MAV_MODE_FLAG_AUTO_ENABLED
            | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
            | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        )
        if v.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if v.failsafe:
            status = mavlink.MAV_STATE_CRITICAL
        elif v.armed:
            status = mavlink.MAV_STATE_ACTIVE
        else:
            status = mavlink.MAV_STATE_STANDBY
        return mav.heartbeat_encode(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, v.mode.custom_mode, status
        )

    def _message(self, mav: mavlink.MAVLink, name: str) -> Any:
        """Message ``name`` from the current state (encoded by ``mav``), or None if the sim cannot produce it."""
        v = self.vehicle
        t_ms, t_us = self.t_ms, self.t_us
        if name in _STATE_MESSAGES:  # the most frequent: first
            return self._state_message(mav, name)
        if name == "HEARTBEAT":
            return self._heartbeat(mav)
        if name == "SYS_STATUS":
            volt, pct = self._battery()
            return mav.sys_status_encode(_SENSORS, _SENSORS, _SENSORS, 200, volt, -1, pct, 0, 0, 0, 0, 0, 0)
        if name == "SYSTEM_TIME":
            return mav.system_time_encode(self._unix_us(), t_ms)
        if name == "EXTENDED_SYS_STATE":
            return mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, int(v.landed_state))
        if name == "GLOBAL_POSITION_INT":
            lat, lon, alt, rel = self._geo()
            q = v.state.quaternion.tolist()
            vn = _rotate(_rot(q), v.state.velocity.tolist())
            yaw = math.atan2(2.0 * (q[1] * q[2] + q[0] * q[3]), 1.0 - 2.0 * (q[2] * q[2] + q[3] * q[3]))
            hdg = round(math.degrees(yaw) % 360.0 * 100) % 36000
            return mav.global_position_int_encode(t_ms, lat, lon, alt, rel, *(_int16(x * 100) for x in vn), hdg)
        if name == "BATTERY_STATUS":
            volt, pct = self._battery()
            cells = [round(volt / 4)] * 4 + [65535] * 6
            return mav.battery_status_encode(
                0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767, cells, -1, -1, -1, pct
            )
        if name == "HOME_POSITION":
            lat0, lon0, alt0 = self.home
            ground = self.config.sim_vehicle.ground_z
            return mav.home_position_encode(
                round(lat0 * 1e7), round(lon0 * 1e7), round(alt0 * 1000), 0.0, 0.0, ground,
                [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, t_us,
            )  # fmt: skip
        if name == "AUTOPILOT_VERSION":
            return mav.autopilot_version_encode(
                _CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x26AC, 0x0011, 0x5834
            )
        return None

    def _state(self) -> _StateSample | None:
        """This step's values of the state messages, computed once per step (plain floats: the state
        messages are float32 on the wire, and numpy on 3-vectors is slower than scalar arithmetic).

        The true state, or with ``sensors`` the latest modelled samples (each message then carries its
        sample's own time: IMU and attitude/velocity latencies show); None until every sensor has
        delivered a sample."""
        if self._state_step == self.clock.step:
            return self._state_cache
        v, s = self.vehicle, self.vehicle.state
        pos = s.position.tolist()
        if self.sensors is None:
            imu = v.imu()
            q = s.quaternion.tolist()
            r = _rot(q)
            t = self.t_us
            out = _StateSample(
                t, imu.accel.tolist(), imu.gyro.tolist(), t, q, s.omega.tolist(), r, t, _velocity_ned(s), pos,
            )  # fmt: skip
        else:
            meas = self._measured()
            if meas is None:
                out = None
            else:
                im, att, vel = meas
                q = att.quaternion.tolist()
                gyro = im.gyro.tolist()
                out = _StateSample(
                    round(im.t * 1e6), im.accel.tolist(), gyro, round(att.t * 1e6), q, gyro, _rot(q),
                    round(vel.t * 1e6), vel.velocity_ned.tolist(), pos,
                )  # fmt: skip
        self._state_step, self._state_cache = self.clock.step, out
        return out

    def _state_message(self, mav: mavlink.MAVLink, name: str) -> Any:
        st = self._state()
        if st is None:
            return None
        r, w = st.rot, st.rates
        if name == "HIGHRES_IMU":
            mag = _rotate_t(r, _MAG_NED)
            alt = self.home[2] - (st.position[2] - self.config.sim_vehicle.ground_z)
            pressure = 1013.25 * max(1.0 - 2.25577e-5 * alt, 0.0) ** 5.25588  # hPa, ISA (0 above 44 km)
            return mav.highres_imu_encode(st.t_imu, *st.accel, *st.gyro, *mag, pressure, 0.0, alt, 25.0, 0x1FFF, 0)
        t_att_ms = st.t_att // 1000
        if name == "ATTITUDE":
            # rot_to_euler (ZYX) on R(q)
            roll = math.atan2(r[7], r[8])
            pitch = math.asin(min(max(-r[6], -1.0), 1.0))
            yaw = math.atan2(r[3], r[0])
            return mav.attitude_encode(t_att_ms, roll, pitch, yaw, *w)
        if name == "ATTITUDE_QUATERNION":
            return mav.attitude_quaternion_encode(t_att_ms, *st.q, *w)
        if name == "LOCAL_POSITION_NED":
            return mav.local_position_ned_encode(st.t_vel // 1000, *st.position, *st.v_ned)
        # ODOMETRY: velocity in body axes of the reported attitude
        return mav.odometry_encode(
            st.t_att, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD, *st.position, st.q,
            *_rotate_t(r, st.v_ned), *w, _NAN21, _NAN21, 0, mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100,
        )  # fmt: skip

    def _battery(self) -> tuple[int, int]:
        rem = self.vehicle.battery
        volt_mv = round(4 * (3.5 + (4.05 - 3.5) * rem) * 1000)
        return volt_mv, round(rem * 100)

    def _send_stream(self, link: Link, name: str) -> None:
        msg = self._message(link.mav, name)
        if msg is not None:
            link.send(msg)
            if name == "HEARTBEAT":
                link.last_heartbeat_wall = time.monotonic()

    def _vehicle_status(self) -> tuple[Mode, bool, bool]:
        """What a HEARTBEAT tells (custom mode, base mode, system status), compared every step: the mode itself
        (one custom mode each), not its custom mode, whose lookup hashes the enum in Python."""
        v = self.vehicle
        return v.mode, v.armed, v.failsafe

    def _heartbeat_on_change(self) -> None:
        """A HEARTBEAT on every link (whose HEARTBEAT stream is on) as soon as the mode, the armed state or
        the failsafe state changed: in sim time, in the step or right after the input that changed it. So
        any heartbeat, the wall-clock keepalive's too, tells what the last of these told."""
        self._announced = self._vehicle_status()
        for link in self.links:
            if link.streams["HEARTBEAT"].interval > 0.0:
                self._send_stream(link, "HEARTBEAT")

    def _heartbeat_keepalive(self) -> None:
        """Lockstep only: a HEARTBEAT at least every wall second on each link, whatever the sim rate.

        With a slow app the sim may run far below real time, and the 1 Hz-of-sim-time heartbeat would
        then look like a lost vehicle to a wall-clock watchdog (QGC, MAVSDK, the app). The extra
        heartbeats describe the current step's state; they do not touch the ground truth."""
        now = time.monotonic()
        for link in self.links:
            if now - link.last_heartbeat_wall >= 1.0 and link.streams["HEARTBEAT"].interval > 0.0:
                self._send_stream(link, "HEARTBEAT")

    def _send_truth(self) -> None:
        truth = self.truth
        if time.monotonic() - truth.unreachable_wall < 1.0:
            return  # nobody listens on the truth port (port unreachable): try again after a wall second
        v, mav = self.vehicle, truth.mav
        s = v.state
        lat, lon, alt, _ = self._geo()
        vn = _velocity_ned(s)
        q, w, pos = s.quaternion.tolist(), s.omega.tolist(), s.position.tolist()
        acc_mg = [_int16(a / 9.80665 * 1000) for a in v.specific_force.tolist()]
        cm = [_int16(x * 100) for x in vn]
        speed = _clamped_int(math.sqrt(vn[0] * vn[0] + vn[1] * vn[1] + vn[2] * vn[2]) * 100, 0, 65535)
        t_us, t_ms = self.t_us, self.t_ms
        mav.hil_state_quaternion_send(t_us, q, *w, lat, lon, alt, *cm, speed, speed, *acc_mg)
        mav.local_position_ned_send(t_ms, *pos, *vn)
        mav.attitude_quaternion_send(t_ms, *q, *w)
        act = v.rotor_thrusts.tolist() + [0.0] * 28
        mav.actuator_output_status_send(t_us, 0xF if v.armed else 0, act)

    # -- input ---------------------------------------------------------------------------------
    def handle(self, link: Link, msg: Any) -> None:
        kind = msg.get_type()
        try:
            handler = self._handlers[kind]
        except KeyError:  # looked up once per message type (a setpoint arrives every block)
            handler = self._handlers[kind] = getattr(self, f"_on_{kind.lower()}", None)
        if handler is not None:
            handler(link, msg)
            if self._vehicle_status() != self._announced:  # a command changed the mode or arming
                self._heartbeat_on_change()

    @staticmethod
    def _for_me(msg: Any) -> bool:
        return getattr(msg, "target_system", SYSID) in (0, SYSID) and getattr(msg, "target_component", COMPID) in (
            0,
            COMPID,
        )

    def _ack(self, link: Link, msg: Any, command: int, result: int) -> None:
        link.send(link.mav.command_ack_encode(command, int(result), 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def _on_command_long(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg):
            return
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(link, msg, msg.command, p)

    def _on_command_int(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg):
            return
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
        self._command(link, msg, msg.command, p)

    def _command(self, link: Link, msg: Any, command: int, p: tuple[float, ...]) -> None:
        v = self.vehicle
        r = [round(x) if math.isfinite(x) else 0 for x in p]  # MAVSDK sends NaN for unused params
        after: Callable[[], None] | None = None
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] not in (0.0, 1.0):
                result = Result.UNSUPPORTED
            else:
                result = v.arm(p[0] == 1.0, force=r[1] == FORCE_MAGIC)
        elif command == mavlink.MAV_CMD_DO_SET_MODE:
            if r[0] & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                result = v.set_mode(r[1], r[2])
            else:
                result = Result.TEMPORARILY_REJECTED  # standard-mode flags map to manual/mission: not available
        elif command == mavlink.MAV_CMD_NAV_TAKEOFF:
            result = v.takeoff(p[6])
        elif command == mavlink.MAV_CMD_NAV_LAND:
            result = v.land()
        elif command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(link, r[0], p[1] if math.isfinite(p[1]) else 0.0)
        elif command == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            name = _STREAM_BY_ID.get(r[0])
            result = Result.ACCEPTED if name else Result.DENIED
            if name:
                us = round(link.streams[name].interval * 1e6) or -1

                def after(link: Link = link, mid: int = r[0], us: int = us) -> None:
                    link.send(link.mav.message_interval_encode(mid, us))

        elif command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            mid = r[0]
            name = _STREAM_BY_ID.get(mid) or {148: "AUTOPILOT_VERSION"}.get(mid)
            if name is not None and (name not in _STATE_MESSAGES or self._state() is not None):
                result = Result.ACCEPTED

                def after(link: Link = link, name: str = name) -> None:
                    self._send_stream(link, name)  # after the ACK, so packed (and numbered) after it

            else:
                result = Result.DENIED

        elif command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result = Result.ACCEPTED

            def after(link: Link = link) -> None:
                self._send_stream(link, "AUTOPILOT_VERSION")

        else:
            result = Result.UNSUPPORTED
        self._ack(link, msg, command, result)
        if after is not None:
            after()
        while v.statustext:
            severity, text = v.statustext.popleft()
            self._statustext(severity, text)

    def _set_interval(self, link: Link, msg_id: int, interval_us: float) -> Result:
        name = _STREAM_BY_ID.get(msg_id)
        if name is None:
            return Result.DENIED
        s = link.streams[name]
        if interval_us < 0:
            s.interval = 0.0
        elif interval_us == 0:
            s.interval = s.default
        else:
            s.interval = interval_us * 1e-6
        s.next_due = self.clock.t
        link.active, link.next_due = None, -math.inf  # the schedule changed: scan it at the next step
        self._next_publish = -math.inf
        return Result.ACCEPTED

    # setpoints
    def _setpoint_arrived(self, stamp_ms: int | None = None, stamp_us: int | None = None) -> None:
        released = self.gate.offer_us(stamp_us) if stamp_us is not None else self.gate.offer_ms(stamp_ms or 0)
        if released:
            self._signal_release()

    def _on_set_attitude_target(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg):
            return
        v = self.vehicle
        tm = msg.type_mask
        thrust = float(msg.thrust)
        body = getattr(msg, "thrust_body", None)
        if tm & 32 and body is not None:  # ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET
            thrust = -float(body[2])
        if tm & 64:  # THROTTLE_IGNORE: keep the last thrust
            last = v.setpoint
            thrust = last.thrust if isinstance(last, (RatesThrust, AttitudeThrust)) else v.params["MPC_THR_HOVER"]
        r = (
            0.0 if tm & 1 else msg.body_roll_rate,
            0.0 if tm & 2 else msg.body_pitch_rate,
            0.0 if tm & 4 else msg.body_yaw_rate,
        )
        if not (math.isfinite(r[0]) and math.isfinite(r[1]) and math.isfinite(r[2]) and math.isfinite(thrust)):
            link.refuse("sp_nonfin", f"SET_ATTITUDE_TARGET rates {r}, thrust {thrust}")
            return
        rates = np.array(r)
        if tm & 128:
            v.offer_setpoint(RatesThrust(rates, thrust))
        else:
            q = np.array(msg.q, dtype=float)
            n = float(np.linalg.norm(q))
            if not math.isfinite(n) or n < 0.5:
                link.refuse("sp_invalid", f"SET_ATTITUDE_TARGET quaternion {msg.q}")
                return
            v.offer_setpoint(AttitudeThrust(q / n, thrust, rates))
        self._setpoint_arrived(stamp_ms=msg.time_boot_ms)

    def _on_set_position_target_local_ned(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg) or msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED:
            return
        tm = msg.type_mask
        pos = None if tm & 0x7 == 0x7 else np.array([msg.x, msg.y, msg.z], float)
        vel = None if tm & 0x38 == 0x38 else np.array([msg.vx, msg.vy, msg.vz], float)
        if pos is None and vel is None:
            return
        yaw = None if tm & 1024 or not math.isfinite(msg.yaw) else float(msg.yaw)
        yaw_rate = None if tm & 2048 or not math.isfinite(msg.yaw_rate) else float(msg.yaw_rate)
        self.vehicle.offer_setpoint(PositionTarget(pos, vel, yaw, yaw_rate))
        self._setpoint_arrived(stamp_ms=msg.time_boot_ms)

    def _on_set_actuator_control_target(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg):
            return
        c = np.array(msg.controls[:4], float)
        if not np.all(np.isfinite(c)):
            link.refuse("sp_nonfin", f"SET_ACTUATOR_CONTROL_TARGET controls {c.tolist()}")
            return
        v = self.vehicle
        if msg.group_mlx == GROUP_SI:
            v.offer_setpoint(TorqueThrust(float(c[3]), c[:3].copy()))
        elif msg.group_mlx == 0:
            full = v.full_thrust_n
            vp = v.vp
            scale = np.array([vp.arm * full / 2.0, vp.arm * full / 2.0, vp.kappa * full / 2.0])
            v.offer_setpoint(TorqueThrust(v.thrust_from_normalised(float(c[3])), np.clip(c[:3], -1, 1) * scale))
        else:
            link.refuse("sp_invalid", f"SET_ACTUATOR_CONTROL_TARGET group {msg.group_mlx}")
            return
        self._setpoint_arrived(stamp_us=msg.time_usec)

    # misc
    def _on_timesync(self, link: Link, msg: Any) -> None:
        if msg.tc1 == 0:
            link.send(link.mav.timesync_encode(self.t_us * 1000, msg.ts1))

    def _on_setup_signing(self, link: Link, msg: Any) -> None:
        """The key for every link (all zeros and timestamp 0: signing off), as PX4 stores the one it is sent. With a
        key, only a SETUP_SIGNING signed with it gets here (it is not in UNSIGNED_OK)."""
        if not self._for_me(msg):
            return
        key = bytes(msg.secret_key).ljust(KEY_BYTES, b"\0")
        if key == bytes(KEY_BYTES) and msg.initial_timestamp == 0:
            for each in (*self.links, self.truth):
                each.mav.signing.secret_key, each.mav.signing.sign_outgoing = None, False
            log.warning("signing off (SETUP_SIGNING from %d/%d)", msg.get_srcSystem(), msg.get_srcComponent())
            return
        self.sign_with(key, msg.initial_timestamp)
        log.warning("signing key set (SETUP_SIGNING from %d/%d)", msg.get_srcSystem(), msg.get_srcComponent())

    def _on_heartbeat(self, link: Link, msg: Any) -> None:
        if msg.type == mavlink.MAV_TYPE_GCS:
            link.gcs_seen = True

    def _on_system_time(self, link: Link, msg: Any) -> None:
        """Lockstep: the app's echo of a marker (``time_unix_usec = 0``, on the API link) releases the step
        like a setpoint without being one (docs/sim.md, Clock). A GCS's clock (QGroundControl sends its
        unix time) releases nothing."""
        if link is self.api and msg.time_unix_usec == 0 and self.gate.offer_echo(msg.time_boot_ms):
            self._signal_release()

    # params
    def _param_value(self, link: Link, name: str) -> None:
        spec = PARAM_BY_NAME[name]
        value = self.vehicle.params[name]
        wire = int_to_param_float(round(value)) if spec.kind == INT32 else float(value)
        names = self.vehicle.params.names()
        link.send(link.mav.param_value_encode(name.encode(), wire, spec.kind, len(names), names.index(name)))

    def _on_param_request_list(self, link: Link, msg: Any) -> None:
        if self._for_me(msg):
            for name in self.vehicle.params.names():
                self._param_value(link, name)

    def _on_param_request_read(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg):
            return
        names = self.vehicle.params.names()
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self._param_value(link, names[msg.param_index])
            return
        name = _param_id(msg.param_id)
        if name in PARAM_BY_NAME:
            self._param_value(link, name)

    def _on_param_set(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg):
            return
        name = _param_id(msg.param_id)
        spec = PARAM_BY_NAME.get(name)
        if spec is None:
            return
        table = self.vehicle.params
        if spec.kind == INT32:
            as_int = param_float_to_int(msg.param_value)
            if not table.set(name, float(as_int)) and math.isfinite(msg.param_value):
                table.set(name, float(msg.param_value))  # a C-cast client
        else:
            table.set(name, float(msg.param_value))
        self._param_value(link, name)


def _param_id(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode(errors="replace")
    return str(raw).split("\x00", 1)[0]


def _clamped_int(x: float, lo: int, hi: int) -> int:
    """``round(x)`` within [lo, hi], 0 for NaN: a telemetry integer that fits its field whatever the state."""
    if x != x:
        return 0
    return lo if x <= lo else hi if x >= hi else round(x)


def _int16(x: float) -> int:
    return _clamped_int(x, -32768, 32767)


def _int32(x: float) -> int:
    return _clamped_int(x, -(2**31), 2**31 - 1)


_REFUSAL_EVENTS = {  # the vehicle's refusal texts -> their events (offboard.core.events.REFUSALS)
    "Arming denied: not landed": "sim_arm_denied_not_landed",
    "Arming denied: offboard signal lost": "sim_arm_denied_offboard_lost",
    "Arming denied: land mode": "sim_arm_denied_land_mode",
    "Disarming denied: not landed": "commander_disarming_denied_not_landed",
}
_MODE_REFUSAL = re.compile(r"Switching to (?:mode (\d+)\.(\d+)|Offboard) is")


def _refusal_event(text: str) -> tuple[EventDef, tuple[int, ...]] | None:
    """The EVENT (definition, arguments) of a vehicle refusal text, None for other texts."""
    name = _REFUSAL_EVENTS.get(text)
    if name is not None:
        return BY_NAME[name], ()
    m = _MODE_REFUSAL.match(text)
    if m is None:
        return None
    main, sub = (int(m.group(1)) & 0xFF, int(m.group(2)) & 0xFF) if m.group(1) else (6, 0)  # 6: OFFBOARD
    return BY_NAME["commander_modeswitch_not_avail"], ((main << 16) | (sub << 24), navigation_mode(main, sub))


def _resolve(fut: asyncio.Future[bool], value: bool) -> None:
    if not fut.done():
        fut.set_result(value)


async def serve(server: SimServer, ready: Callable[[dict[str, int]], None] | None = None) -> None:
    """Bind, say ``ready``, run; at the end one line on stderr with the refused input (:meth:`SimServer.summary`)."""
    try:
        ports = await server.start()
        if ready is not None:
            ready(ports)
        await server.run()
    finally:
        await server.close()
        if server.started:
            sys.stderr.write(server.summary() + "\n")
            sys.stderr.flush()


def print_ready(server: SimServer, ports: dict[str, int]) -> None:
    """One JSON line on stdout once the sockets are bound (tests and scripts wait for it)."""
    info = {
        "ready": True,
        "ports": ports,
        "lockstep": server.lockstep,
        "speed": server.speed,
        "dt": server.config.sim_vehicle.dt,
        "lockstep_period": server.config.link.lockstep_period,
        "config": server.config.source,
        "mode": Mode(server.vehicle.mode).name,
    }
    sys.stdout.write(json.dumps(info) + "\n")
    sys.stdout.flush()


__all__ = ["GROUP_SI", "PortInUseError", "Ports", "SimServer", "decode_custom_mode", "print_ready", "serve"]
