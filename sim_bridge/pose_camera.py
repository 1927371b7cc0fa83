"""A rendered downward camera for any autopilot: the vehicle's pose from MAVLink, the scenario's lines, the
built-in sim's camera stream (``offboard camera``, docs/sim.md *Pose camera*).

The pose comes from one MAVLink link (pymavlink): the ground truth where the autopilot's simulator publishes
it - PX4 SIH's HIL_STATE_QUATERNION (on the SIH display link, UDP 19410), ArduPilot SITL's SIM_STATE - else
the autopilot's estimate, LOCAL_POSITION_NED + ATTITUDE_QUATERNION. Positions are taken relative to the
vehicle's first HOME_POSITION (kept fixed when the autopilot moves home later, e.g. at arming): the truth's
latitude, longitude and altitude about home's, the estimate's local x, y, z minus home's. The scenario's lines
lie at ``origin`` (NED, m) from home; a frame is rendered by ``sim_bridge.renderer`` (the frames the built-in
sim serves) from the pose ``p_home - origin`` and served by :class:`sim_bridge.camera_stream.CameraServer`.

Frame times are on the autopilot's clock: the pose message's ``time_boot_ms`` / ``time_usec``. A pose message
without a time of its own (SIM_STATE; PX4 SIH sends HIL_STATE_QUATERNION with ``time_usec = 0``) takes the
newest boot time the link has carried (PX4 SIH sends HIL_ACTUATOR_CONTROLS at 200 Hz on the same link,
ArduPilot its ATTITUDE stream), so its stamp is late by at most that stream's period.

:class:`PoseTracker` and :class:`FrameClock` are pure (messages in, poses out); :func:`serve` is the I/O.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from offboard.core.vehicle import PlantState
from sim_bridge.camera_stream import CameraServer, FrameSource

PoseSource = Literal["auto", "truth", "estimate"]
POSE_SOURCES: tuple[PoseSource, ...] = ("auto", "truth", "estimate")

EARTH_RADIUS_M = 6371000.0  # PX4's CONSTANTS_RADIUS_OF_EARTH (its map projection)
_BOOT_TIME_LIMIT_US = 10**15  # a time field above this is a Unix time (about 31 years after boot), not boot time

# MAVLink ids the camera asks for
MSG_ATTITUDE_QUATERNION = 31
MSG_LOCAL_POSITION_NED = 32
MSG_SIM_STATE = 108
MSG_HIL_STATE_QUATERNION = 115
MSG_HOME_POSITION = 242
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512


class Message(Protocol):
    """What the tracker reads of a pymavlink message (its fields are read by name)."""

    def get_type(self) -> str: ...


@dataclass(frozen=True)
class StampedPose:
    """The body pose in the lines' frame (NED, m; quaternion w, x, y, z body -> NED) at ``t_us`` (autopilot boot
    time, microseconds); ``truth`` says whether it is the simulator's ground truth or the autopilot's estimate."""

    t_us: int
    position: np.ndarray
    quaternion: np.ndarray
    truth: bool

    def state(self) -> PlantState:
        """As the renderer's frame sources take it (velocity and rates are not rendered)."""
        return PlantState(self.position, np.zeros(3), self.quaternion, np.zeros(3), self.t_us * 1e-6)


def geodetic_to_ned(lat_deg: float, lon_deg: float, alt_m: float,
                    lat0_deg: float, lon0_deg: float, alt0_m: float) -> np.ndarray:
    """NED (m) of a point about a reference: PX4's azimuthal equidistant map projection (``MapProjection::
    project``), down = reference altitude - altitude."""
    lat, lon, lat0, lon0 = (math.radians(v) for v in (lat_deg, lon_deg, lat0_deg, lon0_deg))
    cos_dlon = math.cos(lon - lon0)
    arg = math.sin(lat0) * math.sin(lat) + math.cos(lat0) * math.cos(lat) * cos_dlon
    c = math.acos(min(max(arg, -1.0), 1.0))
    k = c / math.sin(c) if abs(c) > 1e-12 else 1.0
    north = k * (math.cos(lat0) * math.sin(lat) - math.sin(lat0) * math.cos(lat) * cos_dlon) * EARTH_RADIUS_M
    east = k * math.cos(lat) * math.sin(lon - lon0) * EARTH_RADIUS_M
    return np.array([north, east, alt0_m - alt_m])


@dataclass(frozen=True)
class Home:
    """The first HOME_POSITION: geodetic (deg, deg, m AMSL) and local NED (m)."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    local: np.ndarray


def _field(msg: Message, name: str) -> float:
    """A numeric field of a pymavlink message (NaN when it has none of that name)."""
    value = getattr(msg, name, math.nan)
    return float(value) if isinstance(value, (int, float)) else math.nan


def _fields(msg: Message, *names: str) -> np.ndarray:
    return np.array([_field(msg, n) for n in names])


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _unit_quaternion(a: np.ndarray) -> np.ndarray | None:
    """``a`` normalised with w >= 0, or None when it is no quaternion (shape, non-finite, norm < 0.5)."""
    n = float(np.linalg.norm(a))
    if a.shape != (4,) or not math.isfinite(n) or n < 0.5:
        return None
    a = a / n
    return a if a[0] >= 0.0 else -a


class PoseTracker:
    """MAVLink messages in, :class:`StampedPose` out (pure: time comes from the messages).

    ``source``: ``"truth"`` uses only HIL_STATE_QUATERNION / SIM_STATE, ``"estimate"`` only LOCAL_POSITION_NED +
    ATTITUDE_QUATERNION, ``"auto"`` the estimate until the first truth message, then the truth only. Nothing is
    produced before HOME_POSITION; malformed messages (non-finite fields, a zero quaternion) are ignored and
    counted in ``ignored``."""

    def __init__(self, origin: np.ndarray, source: PoseSource = "auto") -> None:
        if source not in POSE_SOURCES:
            raise ValueError(f"pose source {source!r}: must be one of {', '.join(POSE_SOURCES)}")
        self.origin = np.asarray(origin, dtype=float).reshape(3)
        if not np.all(np.isfinite(self.origin)):
            raise ValueError(f"origin {self.origin.tolist()}: must be finite")
        self.source = source
        self.home: Home | None = None
        self.link_time_us: int | None = None  # newest boot time the link carried
        self.seen_truth = False
        self.ignored = 0
        self._position: tuple[int, np.ndarray] | None = None  # (t_us, local NED) of the last LOCAL_POSITION_NED

    def update(self, msg: Message) -> StampedPose | None:
        kind = msg.get_type()
        stamp = self._link_time(msg)
        if kind == "HOME_POSITION":
            self._home(msg)
            return None
        if kind in ("HIL_STATE_QUATERNION", "SIM_STATE"):
            if self.source == "estimate":
                return None
            pose = self._truth(msg, kind, stamp)
            if pose is not None:
                self.seen_truth = True
            return pose
        if self.source == "truth" or (self.source == "auto" and self.seen_truth):
            return None
        if kind == "LOCAL_POSITION_NED":
            p = _fields(msg, "x", "y", "z")
            if stamp is None or not np.all(np.isfinite(p)):
                self.ignored += 1
                return None
            self._position = (stamp, p)
            return None
        if kind == "ATTITUDE_QUATERNION":
            q = _unit_quaternion(_fields(msg, "q1", "q2", "q3", "q4"))
            if q is None or stamp is None:
                self.ignored += 1
                return None
            if self.home is None or self._position is None:
                return None
            return StampedPose(stamp, self._position[1] - self.home.local - self.origin, q, False)
        return None

    def _link_time(self, msg: Message) -> int | None:
        """The message's boot time (us), also kept as the link's newest; None when it has none."""
        t: int | None = None
        boot_ms = getattr(msg, "time_boot_ms", None)
        usec = getattr(msg, "time_usec", None)
        if isinstance(boot_ms, int) and boot_ms > 0:
            t = boot_ms * 1000
        elif isinstance(usec, int) and 0 < usec < _BOOT_TIME_LIMIT_US and msg.get_type() != "HOME_POSITION":
            t = usec
        if t is not None and (self.link_time_us is None or t > self.link_time_us):
            self.link_time_us = t
        return t

    def _home(self, msg: Message) -> None:
        if self.home is not None:
            return  # the lines stay where they were put
        lat, lon, alt = _fields(msg, "latitude", "longitude", "altitude") * np.array([1e-7, 1e-7, 1e-3])
        local = _fields(msg, "x", "y", "z")
        if not (_finite(lat, lon, alt) and np.all(np.isfinite(local))) or (lat == 0.0 and lon == 0.0):
            self.ignored += 1
            return
        self.home = Home(lat, lon, alt, local)

    def _truth(self, msg: Message, kind: str, stamp: int | None) -> StampedPose | None:
        if kind == "HIL_STATE_QUATERNION":  # degE7, degE7, mm
            q = _unit_quaternion(np.asarray(getattr(msg, "attitude_quaternion", ()), dtype=float))
            lat, lon, alt = _fields(msg, "lat", "lon", "alt") * np.array([1e-7, 1e-7, 1e-3])
        else:  # SIM_STATE: lat_int/lon_int degE7 (MAVLink 2 extensions), else the float lat/lon; alt m
            q = _unit_quaternion(_fields(msg, "q1", "q2", "q3", "q4"))
            lat_int, lon_int = _field(msg, "lat_int"), _field(msg, "lon_int")
            use_int = math.isfinite(lat_int) and math.isfinite(lon_int) and (lat_int != 0.0 or lon_int != 0.0)
            lat, lon = (lat_int, lon_int) if use_int else (_field(msg, "lat"), _field(msg, "lon"))
            if use_int or abs(lat) > 90.0 or abs(lon) > 180.0:  # degE7: ArduPilot fills the floats with degE7 too
                lat, lon = lat * 1e-7, lon * 1e-7
            alt = _field(msg, "alt")
        t = stamp if stamp is not None else self.link_time_us
        if q is None or not _finite(lat, lon, alt) or (lat == 0.0 and lon == 0.0):
            self.ignored += 1
            return None
        if self.home is None or t is None:
            return None
        h = self.home
        return StampedPose(t, geodetic_to_ned(lat, lon, alt, h.lat_deg, h.lon_deg, h.alt_m) - self.origin, q, True)


class FrameClock:
    """Which poses become frames: one every ``1 / rate_hz`` of autopilot time on average (a schedule, so poses
    at a rate that is no multiple of the camera's still give ``rate_hz``), never two at one time."""

    def __init__(self, rate_hz: float) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0.0):
            raise ValueError(f"camera rate {rate_hz!r} Hz: must be a finite number > 0")
        self.period_us = 1e6 / rate_hz
        self._due: float | None = None
        self._last: int | None = None

    def due(self, t_us: int) -> bool:
        if self._last is not None and self._last - self.period_us <= t_us <= self._last:
            return False  # not newer than the last frame (a repeated or reordered stamp)
        if self._due is None or t_us >= self._due + self.period_us or t_us < self._due - 2.0 * self.period_us:
            self._due = t_us + self.period_us  # first frame, a gap, or a clock that went back (reboot)
        elif t_us >= self._due:
            self._due += self.period_us
        else:
            return False
        self._last = t_us
        return True


class MavConnection(Protocol):
    """The part of a pymavlink ``mavfile`` the camera uses."""

    target_system: int
    target_component: int
    fd: int  # the socket, for the event loop's reader

    def recv_msg(self) -> Message | None: ...


class CommandSender(Protocol):
    def command_long_send(self, target_system: int, target_component: int, command: int, confirmation: int,
                          param1: float, param2: float, param3: float, param4: float, param5: float,
                          param6: float, param7: float) -> None: ...


@dataclass
class CameraStats:
    poses: int = 0  # poses the tracker produced
    frames: int = 0  # frames rendered and published


def pose_messages(source: PoseSource) -> tuple[int, ...]:
    """The messages asked for (SET_MESSAGE_INTERVAL) for a pose source: the autopilot streams what it has."""
    truth = (MSG_HIL_STATE_QUATERNION, MSG_SIM_STATE)
    estimate = (MSG_LOCAL_POSITION_NED, MSG_ATTITUDE_QUATERNION)
    return {"truth": truth, "estimate": estimate, "auto": truth + estimate}[source]


async def serve(conn: MavConnection, mav: CommandSender, tracker: PoseTracker, frame_source: FrameSource,
                rate_hz: float, port: int, *, pose_rate_hz: float = 100.0,
                ready: Callable[[int], None] | None = None, on_home: Callable[[Home], None] | None = None,
                stop: asyncio.Event | None = None) -> CameraStats:
    """Serve frames on TCP ``port`` (0: any free port; ``ready(port)`` once bound) until ``stop`` is set;
    ``on_home(home)`` once the tracker has its home (the reference every frame is rendered from).

    Every second until HOME_POSITION has come the camera asks for it (MAV_CMD_REQUEST_MESSAGE) and for the pose
    messages at ``pose_rate_hz`` (SET_MESSAGE_INTERVAL); an autopilot without some of them simply ignores those.
    A frame is rendered only while a reader is connected."""
    stats = CameraStats()
    stop = stop or asyncio.Event()
    clock = FrameClock(rate_hz)
    server = CameraServer(port)
    bound = await server.start()
    if ready is not None:
        ready(bound)
    loop = asyncio.get_running_loop()

    def on_readable() -> None:
        while (msg := conn.recv_msg()) is not None:
            had_home = tracker.home is not None
            pose = tracker.update(msg)
            if not had_home and tracker.home is not None and on_home is not None:
                on_home(tracker.home)
            if pose is None:
                continue
            stats.poses += 1
            if server.has_readers and clock.due(pose.t_us):
                server.publish(pose.t_us, frame_source(pose.state(), pose.t_us * 1e-6))
                stats.frames += 1

    def ask() -> None:
        sysid, compid = conn.target_system or 1, conn.target_component or 1
        mav.command_long_send(sysid, compid, MAV_CMD_REQUEST_MESSAGE, 0, MSG_HOME_POSITION, 0, 0, 0, 0, 0, 0)
        for msg_id in pose_messages(tracker.source):
            mav.command_long_send(sysid, compid, MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 1e6 / pose_rate_hz,
                                  0, 0, 0, 0, 0)

    loop.add_reader(conn.fd, on_readable)
    try:
        asked = 0
        next_ask = time.monotonic()  # wall clock for the request cadence only, never for a frame
        while not stop.is_set():
            if asked < 3 and time.monotonic() >= next_ask:  # three rounds after home: rate requests can get lost
                ask()
                next_ask = time.monotonic() + 1.0
                asked = asked + 1 if tracker.home is not None else 0
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(stop.wait(), timeout=0.2)
    finally:
        loop.remove_reader(conn.fd)
        await server.close()
    return stats
