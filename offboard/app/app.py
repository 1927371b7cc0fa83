"""The offboard app: asyncio tasks around the pure pieces.

::

    link rx ──> Telemetry ──> estimator.handle(sample) ──> [state slot] ─┐
                  │  HEARTBEAT/ACK/PARAM/EXTENDED_SYS_STATE ─> mission    ├─> control task ──> link tx
    feature source ─────────────────────────────────────> [features slot]┘    (250 Hz)       SET_ATTITUDE_TARGET
    mission task (20 Hz + on ACK/PARAM): OffboardMission.step -> COMMAND_LONG / PARAM_REQUEST_READ  or ACTUATOR_CONTROL
    status task: one line on stderr; records: every packet, frame, control step and event

The control step itself is :class:`offboard.core.step.ControlStep` (pure; ``offboard.analysis.replay`` runs the same
one), and :class:`Telemetry` is a pure parser behind a :class:`TelemetryListener`. The run folder's
config.json records what flew under ``flown`` (:func:`flight_record`: effective settings, scenario,
controller, estimator).

Tasks exchange small dataclasses through latest-value slots (no queues: a slow consumer sees the
newest value, never a backlog). Injected objects:

- ``controller.update(state, features) -> output`` (``offboard.core.control.IbvsController``); ``state`` is a
  :class:`VehicleState` (``.t``, ``.rotation``, ``.velocity`` body, ``.omega``), ``features`` the latest
  ``LineFeatures | FeaturesLost`` (or None). The output needs ``.t``, ``.thrust``, ``.tau``,
  ``.torque`` (``.thrust_rate`` and ``.status`` are recorded). ``controller.reset(thrust, thrust_rate,
  t)`` is called when servo starts, if the controller has it.
- ``estimator`` (optional): ``handle(sample)`` for each :class:`ImuSample`, :class:`AttitudeSample`,
  :class:`PositionSample`, :class:`OdometrySample`, and ``estimate() -> VehicleState | None``.
  Default :class:`TelemetryEstimator` passes the autopilot's own estimate through.
- ``feature_source`` (optional): an async iterable of ``LineFeatures | FeaturesLost`` or of
  :class:`FrameResult`; feature time ``.t`` must be on the vehicle clock (the built-in sim stamps frames
  with sim time). :func:`extract_in_thread` turns frames + an extractor into one. If it has
  ``attach_link(link)``, that is called with the app's :class:`MavLink` before the link opens (add a
  listener, send on it: ``offboard.app.timesync.TimesyncSource`` runs TIMESYNC this way).

Clock: ``clock = "wall"`` runs the control loop on a wall-clock timer (plus one step as soon as new
features arrive); ``clock = "vehicle"`` runs one step per ``1 / control_rate_hz`` of *vehicle* time as
telemetry arrives. ``clock = "lockstep"`` (the built-in sim's lockstep, docs/sim.md): every end-of-step
SYSTEM_TIME marker, from the first (t = 0) to the end of the run, is answered where it is parsed by one
mission step when due (at 20 Hz of vehicle time and after an ACK/PARAM: its commands act at that marker)
and, in the streaming phases, one control step whose setpoint carries the marker's time; outside them (or
when no setpoint could be made) the answer is the marker's echo, SYSTEM_TIME(time_unix_usec = 0,
time_boot_ms = t_k) on the same link, which releases the step without being a setpoint (a vehicle someone
switched to OFFBOARD meanwhile gets none and its offboard-loss failsafe acts). Heartbeats do not trigger a
mission step in lockstep: the sim sends keepalive heartbeats at wall-clock points of the stream, and one
in the block of every mode/arming change, so the mission reads the heartbeat state at its own sim-time
steps. A frame the vehicle announced with CAMERA_TRIGGER for a time <= the marker's minus ``frame_latency``
(the camera's ``exposure_latency_s``, 0 for the paper's ideal camera) holds the answer until its features are
in (or ``[app] frame_wait_timeout`` wall s, counted and logged), so the same scenario
flies the same setpoints run after run. The answer to marker t_k depends only on what came before it: a sim
with ``lockstep_lead = 1`` runs the next block meanwhile and sends on, so while a marker waits the link
stops dispatching (``MavLink.hold``; the packets after it are dispatched in order after the answer, where
a marker may wait again), and a frame's features are queued and used from the first answer at or after
the frame's time plus ``frame_latency``. With a latency of a few blocks the frame's lines are extracted
while the sim and the app go on, instead of both waiting for them. The mission's clock is then
vehicle time too; only its link watchdogs (heartbeat, telemetry age) stay on the wall clock. Inside the math,
time is always the message timestamps.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import AsyncIterable, AsyncIterator, Callable, Coroutine, Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Protocol, TypeVar

import numpy as np

from offboard.app.link import (
    MAV_COMP_ID_ONBOARD_COMPUTER,
    LinkError,
    LinkStats,
    MavLink,
    is_loopback,
    message_id,
    parse_endpoint,
)
from offboard.app.status import LatencyMeter, RateMeter, StatusLine
from offboard.app.timesync import TimesyncResponder
from offboard.core import frame_wire
from offboard.core.autopilots import PX4
from offboard.core.config import ConfigError, Fields, load_toml, resolve_config
from offboard.core.features import FeaturesLost, LineFeatures
from offboard.core.geometry import quat_to_rot
from offboard.core.mission import (
    Command,
    MissionConfig,
    OffboardMission,
    ParamRequest,
    Phase,
    VehicleView,
)
from offboard.core.setpoints import (
    SetpointConfig,
    setpoint_config_from_fields,
)
from offboard.core.step import ControlStep
from offboard.core.takeoff import HoldGains
from offboard.records.writer import RunRecorder, new_run_dir

log = logging.getLogger(__name__)
T = TypeVar("T")

MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_LANDED_STATE_ON_GROUND = 1
MAV_FRAME_BODY_FRD = 12
MAV_FRAME_BODY_NED = 8
MAV_FRAME_LOCAL_FRD = 20
GCS_OR_COMPANION_TYPES = {6, 18, 26, 27}  # GCS, ONBOARD_CONTROLLER, GIMBAL, ADSB: not a vehicle

MISSION_PERIOD = 0.05  # s between mission steps (vehicle time in lockstep), plus one per ACK/PARAM (/heartbeat
# outside lockstep)
LOCKSTEP_STALL = 2.0  # wall s without a marker after which, in lockstep, the mission steps by itself (watchdogs)

DEFAULT_STREAMS: dict[str, float] = {
    "HIGHRES_IMU": 250.0,
    "ATTITUDE_QUATERNION": 250.0,
    "LOCAL_POSITION_NED": 50.0,
    "ODOMETRY": 50.0,
    "EXTENDED_SYS_STATE": 5.0,
    "ATTITUDE": 0.0,  # stopped on our link: ATTITUDE_QUATERNION carries the same
}


# -- wake-ups ------------------------------------------------------------------------------------------


class Wakeup:
    """A level-triggered wake-up with a timeout and no task per wait.

    (``asyncio.wait_for(event.wait(), t)`` can swallow a cancellation on Python < 3.12 when the timeout
    and the cancel coincide, which left a task running after shutdown.)
    """

    def __init__(self) -> None:
        self._flag = False
        self._fut: asyncio.Future[None] | None = None

    def set(self) -> None:
        self._flag = True
        if self._fut is not None and not self._fut.done():
            self._fut.set_result(None)

    async def wait(self, timeout: float) -> None:
        """Return when set (clearing it) or after ``timeout`` s; cancellation propagates."""
        if not self._flag and timeout > 0:
            loop = asyncio.get_running_loop()
            fut = self._fut = loop.create_future()
            handle = loop.call_later(timeout, _resolve, fut)
            try:
                await fut
            finally:
                handle.cancel()
                self._fut = None
        self._flag = False


def _resolve(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)


# -- samples and state ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class ImuSample:
    t: float  # vehicle time, s
    accel: np.ndarray  # specific force, body FRD, m/s^2
    gyro: np.ndarray  # body FRD, rad/s


@dataclass(frozen=True)
class AttitudeSample:
    t: float
    q: np.ndarray  # (w, x, y, z) body -> NED
    omega: np.ndarray  # body, rad/s


@dataclass(frozen=True)
class PositionSample:
    t: float
    position: np.ndarray  # NED, m
    velocity: np.ndarray  # NED, m/s


@dataclass(frozen=True)
class OdometrySample:
    t: float
    position: np.ndarray  # NED, m
    q: np.ndarray
    velocity_body: np.ndarray  # body FRD, m/s
    omega: np.ndarray


Sample = ImuSample | AttitudeSample | PositionSample | OdometrySample


@dataclass(frozen=True)
class VehicleState:
    """What the controller gets (``offboard.core.control.StateInput`` has the same first four fields)."""

    t: float
    rotation: np.ndarray  # R, body -> NED
    velocity: np.ndarray  # V, body FRD, m/s
    omega: np.ndarray  # Omega, body FRD, rad/s
    position: np.ndarray | None = None  # NED, m (not used by the IBVS law)


class Estimator(Protocol):
    def handle(self, sample: Sample) -> None: ...

    def estimate(self) -> VehicleState | None: ...


class TelemetryEstimator:
    """Pass-through: the autopilot's attitude, rates and velocity as they arrive (no filtering)."""

    def __init__(self) -> None:
        self._att: AttitudeSample | None = None
        self._gyro: ImuSample | None = None
        self._vel_ned: np.ndarray | None = None
        self._vel_body: tuple[float, np.ndarray] | None = None
        self._pos: np.ndarray | None = None

    def handle(self, sample: Sample) -> None:
        if isinstance(sample, AttitudeSample):
            if self._att is None or sample.t >= self._att.t:
                self._att = sample
        elif isinstance(sample, ImuSample):
            if self._gyro is None or sample.t >= self._gyro.t:
                self._gyro = sample
        elif isinstance(sample, PositionSample):
            self._vel_ned, self._pos = sample.velocity, sample.position
            self._vel_body = None
        elif isinstance(sample, OdometrySample):
            self._att = (
                AttitudeSample(sample.t, sample.q, sample.omega)
                if (self._att is None or sample.t >= self._att.t)
                else self._att
            )
            self._vel_body = (sample.t, sample.velocity_body)
            self._pos = sample.position

    def estimate(self) -> VehicleState | None:
        if self._att is None:
            return None
        r = quat_to_rot(self._att.q)
        omega, t = self._att.omega, self._att.t
        if self._gyro is not None and self._gyro.t > t:
            omega, t = self._gyro.gyro, self._gyro.t
        if self._vel_body is not None:
            v = self._vel_body[1]
        elif self._vel_ned is not None:
            v = r.T @ self._vel_ned
        else:
            v = np.zeros(3)
        return VehicleState(t, r, v, omega, self._pos)


@dataclass(frozen=True)
class FrameResult:
    """A feature result with its frame's bookkeeping (what a feature source may yield)."""

    features: LineFeatures | FeaturesLost
    seq: int | None = None
    t_arrival: float | None = None  # time.perf_counter() when the frame arrived
    extract_ms: float | None = None


async def extract_in_thread(
    frames: AsyncIterable[Any], extractor: Callable[[Any], LineFeatures | FeaturesLost]
) -> AsyncIterator[FrameResult]:
    """Run ``extractor(frame)`` in a worker thread for each frame (latest frame wins when it is slow).

    A frame needs ``.t`` (vehicle time) and may have ``.seq``; the extractor gets the frame object. The thread
    takes the newest frame from a one-frame slot and hands each result back with one ``call_soon_threadsafe``
    (no executor future per frame: the event loop's share of a frame is then a third smaller); an exception of
    the extractor, or of ``frames``, is raised here. ``extract_ms`` is the extractor's own time.
    """
    loop = asyncio.get_running_loop()
    results: asyncio.Queue[FrameResult | BaseException | None] = asyncio.Queue()  # None: the frames ended
    slot: list[tuple[Any, float]] = []  # the newest frame not taken yet, with its time.perf_counter() of arrival
    ended = False  # no more frames will come (the source ended, or the iteration stopped)
    changed = threading.Condition()

    def post(item: FrameResult | BaseException | None) -> None:
        with contextlib.suppress(RuntimeError):  # the loop is closed: nobody is waiting any more
            loop.call_soon_threadsafe(results.put_nowait, item)

    def work() -> None:
        while True:
            with changed:
                while not slot and not ended:
                    changed.wait()
                if not slot:
                    break
                frame, t_arrival = slot.pop()
            t0 = time.perf_counter()
            try:
                features = extractor(frame)
            except BaseException as exc:  # raised in the consumer, as an awaited executor call would
                post(exc)
                return
            post(FrameResult(features, getattr(frame, "seq", None), t_arrival, (time.perf_counter() - t0) * 1e3))
        post(None)

    def end(drop: bool = False) -> None:
        """No more frames; with ``drop`` the one waiting is not extracted either (nobody takes its result)."""
        nonlocal ended
        with changed:
            ended = True
            if drop:
                slot.clear()
            changed.notify()

    async def pump() -> None:
        try:
            async for frame in frames:
                with changed:
                    slot[:] = [(frame, time.perf_counter())]
                    changed.notify()
        except Exception as exc:
            results.put_nowait(exc)
            raise
        finally:
            end()

    threading.Thread(target=work, name="extract", daemon=True).start()
    task = asyncio.create_task(pump())
    try:
        while True:
            item = await results.get()
            if item is None:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        end(drop=True)
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):  # a failure of the frames was raised above
            await task


@dataclass(frozen=True)
class CameraFrame:
    t: float  # vehicle time of the exposure, s
    seq: int
    image: np.ndarray  # (H, W) or (H, W, 3) uint8
    fmt: int


class _CameraProtocol(asyncio.BufferedProtocol):
    """The camera stream read straight into each frame's array (one copy, from the socket), a credit sent
    as soon as a frame is complete (before it is handed on)."""

    def __init__(self) -> None:
        self.frames: asyncio.Queue[CameraFrame | BaseException | None] = asyncio.Queue()  # None: stream ended
        self._head = bytearray(frame_wire.HEADER.size)
        self._buf = memoryview(self._head)
        self._pos = 0
        self._frame: tuple[int, int, int, tuple[int, ...], np.ndarray] | None = None  # (seq, t_us, fmt, shape, data)
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        transport.write(b"\x01")  # type: ignore[attr-defined]

    def get_buffer(self, sizehint: int) -> memoryview:
        return self._buf[self._pos :]

    def buffer_updated(self, nbytes: int) -> None:
        self._pos += nbytes
        if self._pos < len(self._buf):
            return
        self._pos = 0
        if self._frame is None:  # a header
            magic, _version, fmt, seq, t_us, width, height, length = frame_wire.HEADER.unpack(self._head)
            channels = frame_wire.CHANNELS.get(fmt)
            if magic != frame_wire.MAGIC or channels is None or length != width * height * channels:
                self.frames.put_nowait(ValueError(f"camera stream: bad frame header {bytes(self._head)!r}"))
                assert self.transport is not None
                self.transport.close()
                return
            shape = (height, width) if channels == 1 else (height, width, 3)
            data = np.empty(length, np.uint8)
            self._frame = (seq, t_us, fmt, shape, data)
            self._buf = memoryview(data)
            if length:
                return
        seq, t_us, fmt, shape, data = self._frame
        self._frame = None
        self._buf = memoryview(self._head)
        assert self.transport is not None
        self.transport.write(b"\x01")  # ask for the next one before handing this one on
        self.frames.put_nowait(CameraFrame(t_us * 1e-6, seq, data.reshape(shape), fmt))

    def connection_lost(self, exc: Exception | None) -> None:
        self.frames.put_nowait(None)


async def camera_stream_frames(host: str, port: int, *, loopback_only: bool = True) -> AsyncIterator[CameraFrame]:
    """Frames from the built-in sim's camera stream (TCP, credit-based: one byte asks for one frame).

    One credit is kept outstanding: the next frame is requested as soon as one has arrived, so a slow
    consumer gets the newest frame, never a backlog (and in lockstep the sim writes every frame at once).
    Each frame's pixels are read from the socket straight into its array. Ends when the stream closes.
    """
    if loopback_only and not is_loopback(host):
        raise LinkError(f"camera host {host!r} is not a loopback address (loopback_only)")
    loop = asyncio.get_running_loop()
    transport, protocol = await loop.create_connection(_CameraProtocol, host, port)
    try:
        while True:
            item = await protocol.frames.get()
            if item is None:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        transport.close()


def extractor_function(extractor: Any) -> Callable[[Any], LineFeatures | FeaturesLost]:
    """Adapts ``offboard.core.vision.LineExtractor`` (``extract(image, t)``) to ``extract_in_thread``."""
    return lambda frame: extractor.extract(frame.image, frame.t)


# -- settings --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LinkSettings:
    connect: str = "udpin:127.0.0.1:14540"
    sysid: int = 1
    compid: int = MAV_COMP_ID_ONBOARD_COMPUTER
    target_system: int = 1
    target_component: int = 1
    heartbeat_hz: float = 1.0
    loopback_only: bool = True

    @classmethod
    def from_fields(cls, f: Fields) -> LinkSettings:
        loopback_only = f.bool("loopback_only", True)
        connect = f.str("connect", "udpin:127.0.0.1:14540")
        try:
            parse_endpoint(connect, loopback_only=loopback_only)
        except ValueError as exc:
            raise f.error("connect", connect, str(exc)) from None
        out = cls(
            connect=connect,
            sysid=f.int("sysid", 1, ge=1, le=255),
            compid=f.int("compid", MAV_COMP_ID_ONBOARD_COMPUTER, ge=1, le=255),
            target_system=f.int("target_system", 1, ge=1, le=255),
            target_component=f.int("target_component", 1, ge=0, le=255),
            heartbeat_hz=f.float("heartbeat_hz", 1.0, ge=0.0, le=50.0),
            loopback_only=loopback_only,
        )
        f.done()
        return out


@dataclass(frozen=True)
class AppSettings:
    """Everything ``run_app`` needs; build it with :meth:`from_config` or field by field."""

    link: LinkSettings = field(default_factory=LinkSettings)
    setpoints: SetpointConfig = field(default_factory=SetpointConfig)
    mission: MissionConfig = field(default_factory=lambda: MissionConfig(streams=_stream_ids(DEFAULT_STREAMS)))
    control_rate_hz: float = 250.0
    clock: str = "wall"  # "wall", "vehicle" or "lockstep"
    inertia: np.ndarray = field(default_factory=lambda: np.diag([0.4, 0.4, 0.6]))  # for the take-off hold
    hold_gains: HoldGains = field(default_factory=HoldGains)
    controller_error_limit: float = 0.5  # s of consecutive controller failures before a failsafe
    records_dir: Path | None = Path("runs")  # run folders are created here; None: no records
    run_name: str | None = None
    status: bool = True  # one-line status on stderr
    status_interval: float = 0.5  # s
    wall_timeout: float | None = None  # s: request a stop after this long (tests, benchmarks)
    frame_wait_timeout: float = 0.25  # lockstep: wall s to wait for an announced frame's features ([app])
    frame_latency: float = 0.0  # lockstep: vehicle s from a frame's time to the first answer that uses its features
    # ([camera] exposure_latency_s, as the in-process runner applies it)
    handle_signals: bool = True  # SIGINT/SIGTERM: first = leave offboard and land, second = abort
    config_sources: tuple[str, ...] = ()  # TOML files copied into the run folder
    config_data: Mapping[str, Any] | None = None  # the merged config, written as config.json
    scenario: str | Path | None = None  # the scenario the controller was made from (recorded with its tables)

    def __post_init__(self) -> None:
        if self.clock not in ("wall", "vehicle", "lockstep"):
            raise ValueError(f"clock must be 'wall', 'vehicle' or 'lockstep', not {self.clock!r}")
        if not self.control_rate_hz > 0:
            raise ValueError("control_rate_hz must be > 0")

    @classmethod
    def from_config(cls, data: Mapping[str, Any], source: str = "", **overrides: Any) -> AppSettings:
        """Read ``[link]``, ``[app]``, ``[failsafe]`` (and ``[vehicle]``, ``[initial]`` if present)."""
        src = f"{source}: " if source else ""
        root = Fields(data, "", src)
        link = LinkSettings.from_fields(root.section("link", {}))
        vehicle = data.get("vehicle")
        mass, gravity, inertia = 0.6, 10.0, np.diag([0.4, 0.4, 0.6])
        if isinstance(vehicle, Mapping):
            vf = Fields(vehicle, "vehicle", src)
            mass = vf.float("mass", mass, gt=0.0)
            gravity = vf.float("gravity", gravity, gt=0.0)
            inertia = np.diag(vf.vector("inertia_diag", 3, np.diag(inertia)))
        start_default: Any = [5.0, 2.5, -4.0]
        yaw_default = 0.0
        initial = data.get("initial")
        if isinstance(initial, Mapping):
            start_default = initial.get("position", start_default)
            euler = initial.get("attitude_euler_deg")
            if isinstance(euler, list) and len(euler) == 3:
                yaw_default = float(euler[2])
        app = root.section("app", {})
        failsafe = root.section("failsafe", {})
        sp = setpoint_config_from_fields(app, mass=mass, gravity=gravity)
        streams_f = app.section("streams", {})
        streams = dict(DEFAULT_STREAMS)
        raw_streams = data.get("app", {}).get("streams", {}) if isinstance(data.get("app"), Mapping) else {}
        for name in raw_streams:
            try:
                message_id(name)
            except ValueError:
                raise streams_f.error(name, raw_streams[name], "unknown MAVLink message") from None
            streams[name] = streams_f.float(name, ge=0.0, le=1000.0)
        streams_f.done()
        duration = app.float("servo_duration", 60.0, ge=0.0)
        mission = MissionConfig(
            streams=_stream_ids(streams),
            autopilot=app.str("autopilot", "auto", choices=("auto", "px4", "ardupilot")),
            hover_param=app.str("hover_thrust_param", "auto"),
            hover_fallback=app.optional_float("hover_thrust_fallback", gt=0.0, lt=1.0),
            prestream_time=app.float("prestream_time", 1.2, ge=0.0),
            start_position=tuple(float(x) for x in app.vector("start_position", 3, start_default)),
            start_yaw=math.radians(app.float("start_yaw_deg", yaw_default)),
            takeoff_tolerance=app.float("takeoff_tolerance", 0.25, gt=0.0),
            takeoff_speed_tolerance=app.float("takeoff_speed_tolerance", 0.25, gt=0.0),
            takeoff_settle=app.float("takeoff_settle", 1.0, ge=0.0),
            takeoff_timeout=app.float("takeoff_timeout", 60.0, gt=0.0),
            servo_duration=None if duration == 0.0 else duration,
            arm=app.bool("arm", True),
            command_timeout=failsafe.float("command_timeout", 0.5, gt=0.0),
            command_retries=failsafe.int("command_retries", 3, ge=0, le=20),
            mode_confirm_timeout=failsafe.float("mode_confirm_timeout", 2.0, gt=0.0),
            vehicle_timeout=failsafe.float("vehicle_timeout", 15.0, gt=0.0),
            heartbeat_timeout=failsafe.float("heartbeat_timeout", 3.0, gt=0.0),
            telemetry_timeout=failsafe.float("telemetry_timeout", 0.5, gt=0.0),
            features_lost_timeout=failsafe.float("features_lost_timeout", 2.0, gt=0.0),
            on_stop=failsafe.str("on_stop", "land", choices=("land", "loiter")),
            on_failsafe=failsafe.str("on_failsafe", "land", choices=("land", "loiter")),
            land_timeout=failsafe.float("land_timeout", 60.0, gt=0.0),
        )
        records = app.str("records_dir", "runs")
        values: dict[str, Any] = dict(
            link=link,
            setpoints=sp,
            mission=mission,
            control_rate_hz=app.float("control_rate_hz", 250.0, gt=0.0, le=2000.0),
            clock=app.str("clock", "wall", choices=("wall", "vehicle", "lockstep")),
            inertia=inertia,
            controller_error_limit=failsafe.float("controller_error_limit", 0.5, gt=0.0),
            records_dir=Path(records) if records else None,
            status=app.bool("status", True),
            status_interval=app.float("status_interval", 0.5, gt=0.0),
            frame_wait_timeout=app.float("frame_wait_timeout", 0.25, gt=0.0, le=60.0),
            frame_latency=_exposure_latency(data, src),
            config_sources=(source,) if source else (),
            config_data=data,
        )
        app.done()
        failsafe.done()
        values.update(overrides)
        return cls(**values)


def _exposure_latency(data: Mapping[str, Any], src: str) -> float:
    """``[camera] exposure_latency_s`` of a merged scenario config (0 without a [camera] table); the other
    camera fields are the extractor's to read."""
    camera = data.get("camera")
    if not isinstance(camera, Mapping):
        return 0.0
    return Fields(camera, "camera", src).float("exposure_latency_s", 0.0, ge=0.0, le=10.0)


def _stream_ids(streams: Mapping[str, float]) -> tuple[tuple[int, float], ...]:
    return tuple((message_id(name), float(rate)) for name, rate in streams.items())


def load_app_settings(path: str | Path, **overrides: Any) -> AppSettings:
    """``AppSettings`` from a TOML file (with its ``extends`` chain), e.g. configs/link.toml."""
    p = resolve_config(path)
    return AppSettings.from_config(load_toml(p), str(p), **overrides)


# -- what flew (config.json "flown") ----------------------------------------------------------------

SCENARIO_TABLES = (
    "scenario", "vehicle", "target", "setpoint", "gains", "initial", "perturbations", "sensing", "sim",
    "camera", "stripes", "sensors", "estimator", "sim_vehicle", "params",
)  # fmt: skip
_NOT_FLOWN = ("config_data", "config_sources", "records_dir", "run_name", "status", "status_interval", "handle_signals")


def _class_name(obj: Any) -> str:
    cls = type(obj)
    return f"{cls.__module__}.{cls.__qualname__}"


def describe_controller(controller: Any) -> dict[str, Any]:
    """The controller's class and parameters (for ``IbvsController``: gains, target, model, feature_timeout,
    hold gains), as far as the object has them."""
    out: dict[str, Any] = {"class": _class_name(controller)}
    for name in ("gains", "target", "model", "feature_timeout", "hold"):
        if hasattr(controller, name):
            out[name] = getattr(controller, name)
    return out


def describe_estimator(estimator: Any) -> dict[str, Any]:
    """``kind``: "telemetry" (the pass-through), "ekf" (``estimator.telemetry.EkfTelemetryEstimator``) or
    "other"; its class and its config when it has one."""
    if isinstance(estimator, TelemetryEstimator):
        kind = "telemetry"
    elif type(estimator).__name__ == "EkfTelemetryEstimator":
        kind = "ekf"
    else:
        kind = "other"
    out: dict[str, Any] = {"kind": kind, "class": _class_name(estimator)}
    config = getattr(estimator, "config", None)
    if config is not None:
        out["config"] = config
    return out


def describe_scenario(settings: AppSettings) -> dict[str, Any] | None:
    """Name, path and tables of the scenario: ``settings.scenario`` (read from its file), else the scenario
    tables of ``settings.config_data`` (a scenario merged into the config); None if neither."""
    data: Mapping[str, Any] = settings.config_data if isinstance(settings.config_data, Mapping) else {}
    path: str | None = None
    if settings.scenario is not None:
        try:
            p = resolve_config(settings.scenario)
            data = load_toml(p)
        except (ConfigError, OSError) as exc:
            log.warning("scenario %s not recorded: %s", settings.scenario, exc)
            return {"name": str(settings.scenario), "path": None, "error": str(exc)}
        path = str(p)
    elif all(isinstance(data.get(k), Mapping) for k in ("vehicle", "target", "setpoint", "gains")):
        path = str(settings.config_sources[0]) if settings.config_sources else None
    else:
        return None
    head = data.get("scenario")
    name = head.get("name") if isinstance(head, Mapping) else None
    if name is None:
        name = Path(path).stem if path else None
    return {"name": name, "path": path, "tables": {k: data[k] for k in SCENARIO_TABLES if k in data}}


def flight_record(settings: AppSettings, controller: Any, estimator: Any) -> dict[str, Any]:
    """What flew, for config.json's ``flown``: the effective settings (including what was set in code after
    the config was read), the scenario, the controller and the estimator (``offboard.analysis.replay`` reads it)."""
    return {
        "settings": {f.name: getattr(settings, f.name) for f in fields(settings) if f.name not in _NOT_FLOWN},
        "scenario": describe_scenario(settings),
        "controller": describe_controller(controller),
        "estimator": describe_estimator(estimator),
    }


# -- summary ---------------------------------------------------------------------------------------


@dataclass
class RunSummary:
    outcome: str  # completed / stopped / failsafe / handed_over / failed / aborted
    reason: str
    final_phase: str
    transitions: list[tuple[str, str, str]]
    refusals: list[str]
    wall_time: float  # s
    servo_time: float  # s of vehicle time in servo
    control_steps: int
    control_rate_hz: float  # achieved, over the streaming time
    setpoints_sent: int
    setpoint_errors: int
    controller_errors: int
    frames: int
    features_lost: int
    hover_thrust: float | None
    latency_telemetry_ms: dict[str, float]  # state message arrival -> setpoint on the wire
    latency_frame_ms: dict[str, float]  # frame/features arrival -> setpoint on the wire
    link: dict[str, Any]
    run_dir: str | None
    frame_triggers: int = 0  # frames the vehicle announced (CAMERA_TRIGGER)
    frame_wait_timeouts: int = 0  # lockstep: markers answered without an announced frame's features
    frames_not_due: int = 0  # lockstep: announced frames whose features were not due by the last answer (not used)

    @property
    def ok(self) -> bool:
        return self.outcome in ("completed", "stopped")


# -- the app ---------------------------------------------------------------------------------------


def ms_to_s(time_boot_ms: int) -> float:
    """A ``time_boot_ms`` stamp in seconds, the very float its instant gives in ``time_usec`` (``us * 1e-6``):
    ``ms * 1e-3`` is one bit off for about a third of the stamps, so an ATTITUDE_QUATERNION stamped with the
    HIGHRES_IMU's instant would look a few 1e-17 s apart from it to the EKF (a split step, no shortcut)."""
    return time_boot_ms * 1000 * 1e-6


def _unit_quaternion(q: Any) -> np.ndarray | None:
    """``q / |q|`` of a message's four floats (the very floats of ``np.array(q) / |q|``, element for element: a
    numpy norm and division cost ~20x more on 4 floats); None unless 0.5 < |q| < 1.5 (NaN included)."""
    n = math.hypot(*q)
    if not 0.5 < n < 1.5:
        return None
    return np.array([float(x) / n for x in q])


class TelemetryListener:
    """What :class:`Telemetry` hands on, and the clock it stamps arrivals with: a small explicit interface
    (``OffboardApp`` acts on it; ``offboard.analysis.replay`` feeds the estimator and keeps the parameters). Every
    method is a no-op here."""

    def time(self) -> float:
        """Now on the host's clock (the event loop's), for ``heartbeat_at`` / ``attitude_at``."""
        return 0.0

    def on_sample(self, sample: Sample, state: bool) -> None:
        """A finite sample for the estimator; ``state``: a state message (not position-only)."""

    def on_step_marker(self, t: float) -> None:
        """SYSTEM_TIME: the built-in sim's end-of-step marker in lockstep (``t`` may be 0: the first one)."""

    def on_camera_trigger(self, seq: int, t: float) -> None:
        """CAMERA_TRIGGER: frame ``seq`` of the pose at vehicle time ``t`` exists (the built-in sim's camera)."""

    def on_heartbeat(self) -> None: ...

    def on_ack(self, command: int, result: int) -> None: ...

    def on_param(self, name: str, value: float) -> None: ...

    def on_statustext(self, severity: int, text: str) -> None: ...


class Telemetry:
    """Link listener: parses the vehicle's messages into samples and status (latest-value slots).

    Pure parsing: no I/O and no clock of its own; what it finds goes to ``listener`` (a
    :class:`TelemetryListener`). Only messages from ``target`` = (system, component; 0 = any) count.
    """

    def __init__(self, target: tuple[int, int], listener: TelemetryListener) -> None:
        self.listener = listener
        self.target = (int(target[0]), int(target[1]))
        self.heartbeat_at: float | None = None  # listener time
        self.armed = False
        self.custom_mode = 0
        self.autopilot: int | None = None  # the heartbeat's MAV_AUTOPILOT
        self.landed: bool | None = None
        self.position: np.ndarray | None = None
        self.velocity_ned: np.ndarray | None = None
        self.attitude_at: float | None = None  # listener time of the last attitude sample
        self.vehicle_time: float | None = None  # newest vehicle timestamp seen
        self.rejected = 0
        self.statustext: list[str] = []
        self._handlers: dict[str, Callable[[Any], None] | None] = {}  # message type -> _on_<type>

    def __call__(self, msg: Any) -> None:
        header = msg._header  # what get_srcSystem() and get_srcComponent() read (five messages a lockstep step)
        if header.srcSystem != self.target[0]:
            return
        if self.target[1] != 0 and header.srcComponent != self.target[1]:
            return
        kind = msg._type  # get_type()
        try:
            handler = self._handlers[kind]
        except KeyError:
            handler = self._handlers[kind] = getattr(self, "_on_" + kind.lower(), None)
        if handler is not None:
            handler(msg)

    def _clock(self, t: float) -> None:
        if self.vehicle_time is None or t > self.vehicle_time:
            self.vehicle_time = t

    def _sample(self, sample: Sample, values: tuple[float, ...], *, state: bool) -> bool:
        """Hands ``sample`` on if its time and ``values`` (the message fields its arrays are made of) are finite."""
        if not all(map(math.isfinite, values)) or not math.isfinite(sample.t):
            self.rejected += 1
            return False
        self._clock(sample.t)
        self.listener.on_sample(sample, state)
        return True

    def _on_heartbeat(self, msg: Any) -> None:
        if msg.type in GCS_OR_COMPANION_TYPES:
            return
        self.heartbeat_at = self.listener.time()
        self.autopilot = msg.autopilot
        self.armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        self.custom_mode = msg.custom_mode
        self.listener.on_heartbeat()

    def _on_command_ack(self, msg: Any) -> None:
        self.listener.on_ack(msg.command, msg.result)

    def _on_param_value(self, msg: Any) -> None:
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id
        self.listener.on_param(name, float(msg.param_value))

    def _on_extended_sys_state(self, msg: Any) -> None:
        self.landed = msg.landed_state == MAV_LANDED_STATE_ON_GROUND

    def _on_statustext(self, msg: Any) -> None:
        text = msg.text.rstrip("\x00") if isinstance(msg.text, str) else str(msg.text)
        self.statustext.append(text)
        self.listener.on_statustext(int(msg.severity), text)

    def _on_system_time(self, msg: Any) -> None:
        t = ms_to_s(msg.time_boot_ms)
        self._clock(t)
        self.listener.on_step_marker(t)

    def _on_camera_trigger(self, msg: Any) -> None:
        self.listener.on_camera_trigger(int(msg.seq), msg.time_usec * 1e-6)

    def _on_highres_imu(self, msg: Any) -> None:
        t = msg.time_usec * 1e-6
        acc, gyro = (msg.xacc, msg.yacc, msg.zacc), (msg.xgyro, msg.ygyro, msg.zgyro)
        self._sample(ImuSample(t, np.array(acc), np.array(gyro)), acc + gyro, state=True)

    def _on_attitude_quaternion(self, msg: Any) -> None:
        t = ms_to_s(msg.time_boot_ms)
        q_unit = _unit_quaternion((msg.q1, msg.q2, msg.q3, msg.q4))
        if q_unit is None:
            self.rejected += 1
            return
        w = (msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        if self._sample(AttitudeSample(t, q_unit, np.array(w)), w, state=True):  # q is finite: 0.5 < |q| < 1.5
            self.attitude_at = self.listener.time()

    def _on_local_position_ned(self, msg: Any) -> None:
        t = ms_to_s(msg.time_boot_ms)
        values = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
        pos, vel = np.array(values[:3]), np.array(values[3:])
        if all(map(math.isfinite, values)):
            self.position, self.velocity_ned = pos, vel
        self._sample(PositionSample(t, pos, vel), values, state=False)

    def _on_odometry(self, msg: Any) -> None:
        t = msg.time_usec * 1e-6
        q = _unit_quaternion(msg.q)
        if q is None:
            self.rejected += 1
            return
        values = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        pos = np.array(values[:3])
        vel = np.array(values[3:6])
        if msg.child_frame_id not in (MAV_FRAME_BODY_FRD, MAV_FRAME_BODY_NED):
            vel = quat_to_rot(q).T @ vel  # given in the local frame (finite with q and the given velocity)
        sample = OdometrySample(t, pos, q, vel, np.array(values[6:]))
        if self._sample(sample, values, state=True):
            self.attitude_at = self.listener.time()
            if self.position is None:
                self.position, self.velocity_ned = pos, quat_to_rot(q) @ vel


class _AppListener(TelemetryListener):
    """``Telemetry`` -> the app: samples to its estimator, ACKs and parameters to its mission."""

    def __init__(self, app: OffboardApp) -> None:
        self.app = app

    def time(self) -> float:
        return self.app.loop.time()

    def on_sample(self, sample: Sample, state: bool) -> None:
        self.app.estimator.handle(sample)
        if state:
            self.app.on_state_sample(sample.t)

    def on_step_marker(self, t: float) -> None:
        self.app.on_step_marker(t)

    def on_camera_trigger(self, seq: int, t: float) -> None:
        self.app.on_camera_trigger(seq, t)

    def on_heartbeat(self) -> None:
        if self.app.settings.clock != "lockstep":  # lockstep: keepalive heartbeats come at wall-clock points
            self.app.wake_mission()

    def on_ack(self, command: int, result: int) -> None:
        self.app.mission.on_ack(command, result)
        self.app.wake_mission()

    def on_param(self, name: str, value: float) -> None:
        self.app.mission.on_param(name, value)
        self.app.wake_mission()

    def on_statustext(self, severity: int, text: str) -> None:
        self.app.record_event("statustext", severity=severity, text=text)
        log.info("vehicle: %s", text)


class OffboardApp:
    def __init__(
        self,
        settings: AppSettings,
        controller: Any,
        *,
        feature_source: AsyncIterable[Any] | None = None,
        estimator: Estimator | None = None,
        recorder: RunRecorder | None = None,
    ) -> None:
        self.settings = settings
        self.controller = controller
        self.feature_source = feature_source
        self.estimator: Estimator = estimator or TelemetryEstimator()
        self.mission = OffboardMission(replace(settings.mission, output=settings.setpoints.mode))
        self.recorder = recorder
        self.stepper = ControlStep(settings, controller)  # the pure control step (offboard.core.step)
        self.loop: asyncio.AbstractEventLoop = None  # type: ignore[assignment]
        self.link: MavLink = None  # type: ignore[assignment]
        self.telemetry = Telemetry((settings.link.target_system, settings.link.target_component), _AppListener(self))
        self._wake_control = Wakeup()
        self._wake_mission_ev = Wakeup()
        self._features: LineFeatures | FeaturesLost | None = None
        self._features_at: float | None = None  # loop time of the last *usable* features
        self._new_features = False
        self._frame_trigger: float | None = None  # perf_counter of the newest unconsumed frame
        self._state_trigger: float | None = None  # perf_counter of the newest unconsumed state sample
        self._last_control_vt: float | None = None
        self._marker_time: float | None = None  # newest lockstep end-of-step marker (vehicle time)
        self._marker_wall = -math.inf  # loop time it arrived
        self._marker_waiting = False  # lockstep: the newest marker waits for an announced frame's features (and
        # holds the link's dispatch meanwhile)
        self._frame_wait: asyncio.TimerHandle | None = None  # ... until this wall-clock safety timeout
        self._triggers: deque[tuple[int, float]] = deque()  # announced frames (seq, t) whose features are not in
        self._frames_done: tuple[int | None, float] = (None, -math.inf)  # (seq, t) of the newest features in
        self._feature_queue: deque[tuple[Any, int | None, float | None, float]] = deque()  # lockstep: not used yet
        self._mission_due = True  # lockstep: step the mission at the next marker (ACK, param, stop)
        self._mission_next = -math.inf  # lockstep: vehicle time of the next periodic mission step
        self._t_start = 0.0
        self._last_control_wall = -math.inf
        self._first_control_wall: float | None = None
        self._controller_fail_since: float | None = None
        self.control_steps = 0
        self.setpoints_sent = 0
        self.frames = 0
        self.features_lost = 0
        self.frame_triggers = 0  # frames the vehicle announced (CAMERA_TRIGGER)
        self.frames_not_due = 0  # lockstep: of those, not due by the last answer (counted at the end)
        self.frame_wait_timeouts = 0  # lockstep: markers answered without the announced frame's features
        self.lat_state = LatencyMeter()
        self.lat_frame = LatencyMeter()
        self.control_meter = RateMeter()
        self.frame_meter = RateMeter()
        self._aborted: str | None = None
        self._recorded_hold: np.ndarray | None = None
        self._stop_count = 0

    # -- callbacks from the telemetry -----------------------------------------------------------------
    def on_state_sample(self, t: float) -> None:
        if self._state_trigger is None:
            self._state_trigger = time.perf_counter()
        if self.settings.clock == "vehicle":
            self._wake_control.set()

    def on_step_marker(self, t: float) -> None:
        """SYSTEM_TIME from the vehicle: in lockstep, the end of a sim block (all its telemetry is in).

        Answered at once (mission step when due, control step, setpoint), unless a frame announced for a
        time <= ``t`` has no features yet: then when they are in, or after ``frame_wait_timeout`` s."""
        if self.settings.clock != "lockstep" or (self._marker_time is not None and t <= self._marker_time):
            return
        self._marker_time = t
        self._marker_wall = self.loop.time()
        self._state_trigger = time.perf_counter()
        if self._frame_pending(t):
            self._marker_waiting = True
            # nothing after the marker may count in its answer (a sim running a block ahead sends on)
            self.link.hold()
            if self._frame_wait is None:  # (a sim running on in real time sends markers while we wait)
                self._frame_wait = self.loop.call_later(self.settings.frame_wait_timeout, self._frame_wait_expired)
            return
        self._answer_marker()

    def on_camera_trigger(self, seq: int, t: float) -> None:
        self.frame_triggers += 1
        if self.settings.clock != "lockstep" or self.feature_source is None:
            return
        done_seq, done_t = self._frames_done
        if not ((done_seq is not None and seq <= done_seq) or t <= done_t + 1e-9):  # features not in already
            self._triggers.append((seq, t))

    def _frame_pending(self, t: float) -> bool:
        """A frame whose features are due by ``t`` (announced for a time <= ``t - frame_latency``) has no
        features yet (the oldest such comes first)."""
        return bool(self._triggers) and self._triggers[0][1] + self.settings.frame_latency <= t + 1e-9

    def _frames_in(self, seq: int | None, t: float) -> None:
        """Features of frame ``seq`` (or of time ``t``) are in: the frames announced up to it are done (their
        CAMERA_TRIGGER may come after the frame itself: another socket)."""
        self._frames_done = (seq, t)
        trig = self._triggers
        while trig and ((seq is not None and trig[0][0] <= seq) or trig[0][1] <= t + 1e-9):
            trig.popleft()
        if self._marker_waiting and not self._frame_pending(self._marker_time):
            self._answer_marker()

    def _frame_wait_expired(self) -> None:
        self._frame_wait = None
        if not self._marker_waiting:
            return
        self.frame_wait_timeouts += 1
        trig = self._triggers
        late = []
        while self._frame_pending(self._marker_time):
            late.append(trig.popleft()[0])
        log.warning("lockstep: no features of frame(s) %s after %.2f s: going on without them (%d so far)",
                    late, self.settings.frame_wait_timeout, self.frame_wait_timeouts)
        self.record_event("frame_wait_timeout", text=f"no features of frame(s) {late}", seq=late,
                          t=self._marker_time)
        self._answer_marker()

    def _answer_marker(self) -> None:
        """Lockstep: the mission's step when due (its commands act at this marker), then the control step."""
        held = self._marker_waiting  # it held the link (on_step_marker)
        self._marker_waiting = False
        if self._frame_wait is not None:
            self._frame_wait.cancel()
            self._frame_wait = None
        t = self._marker_time
        assert t is not None
        try:
            self._features_due(t)
            m = self.mission
            if not m.done and self._aborted is None and (self._mission_due or t >= self._mission_next - 1e-9):
                self._mission_due = False
                self._mission_next = t + MISSION_PERIOD
                self._mission_step()
                if m.done:
                    self._wake_mission_ev.set()
            if m.done or self._aborted is not None:
                return
            if not (m.streaming and self._control_step()):
                # no setpoint (outside the streaming phases, or refused): release the step with the marker's
                # echo, which is no setpoint (a vehicle switched to OFFBOARD meanwhile gets none; docs/sim.md)
                self.link.send(self.link.mav.system_time_encode(0, round(t * 1000.0)))
        finally:
            if held:  # what came after the marker, in order (a marker in it may hold again)
                self.link.resume()

    def wake_mission(self) -> None:
        self._mission_due = True
        self._wake_mission_ev.set()

    def record_event(self, kind: str, **fields: Any) -> None:
        if self.recorder is not None:
            self.recorder.event(kind, **fields)

    # -- stop ---------------------------------------------------------------------------------------
    def request_stop(self, reason: str = "stop requested") -> None:
        self._stop_count += 1
        if self._stop_count == 1:
            log.warning("%s: leaving offboard (%s); again to abort", reason, self.settings.mission.on_stop)
            self.mission.request_stop(reason)
        else:
            log.warning("second stop: aborting now (setpoints stop; the vehicle's offboard-loss failsafe acts)")
            self._aborted = reason
        self.wake_mission()

    # -- tasks --------------------------------------------------------------------------------------
    async def run(self, stop: asyncio.Event | None = None) -> RunSummary:
        self.loop = asyncio.get_running_loop()
        s = self.settings
        t_start = self._t_start = self.loop.time()
        own_recorder = False
        if self.recorder is None and s.records_dir is not None:
            self.recorder = RunRecorder(new_run_dir(s.records_dir, s.run_name))
            own_recorder = True
        if self.recorder is not None:
            self.recorder.config(
                s.config_data if s.config_data is not None else s,
                s.config_sources,
                flown=flight_record(s, self.controller, self.estimator),
            )
        self.link = MavLink(
            s.link.connect,
            sysid=s.link.sysid,
            compid=s.link.compid,
            recorder=self.recorder,
            heartbeat_hz=s.link.heartbeat_hz,
            loopback_only=s.link.loopback_only,
        )
        self.link.add_listener(self.telemetry)
        self.link.add_listener(TimesyncResponder(self.link))  # the autopilot's TIMESYNC requests, as a companion must
        attach = getattr(self.feature_source, "attach_link", None)
        if attach is not None:  # e.g. offboard.app.timesync.TimesyncSource: its listener and requests on our link
            attach(self.link)
        installed = self._install_signals() if s.handle_signals else []
        tasks: list[asyncio.Task[Any]] = []
        try:
            await self.link.open()
            tasks = [asyncio.create_task(self._status_task(), name="status")]
            if s.clock != "lockstep":  # lockstep: each marker is answered where it is parsed (on_step_marker)
                tasks.append(asyncio.create_task(self._control_task(), name="control"))
            if self.feature_source is not None:
                tasks.append(asyncio.create_task(self._features_task(), name="features"))
            if self.recorder is not None:
                tasks.append(asyncio.create_task(self.recorder.flush_periodically(), name="flush"))
            if stop is not None:
                tasks.append(asyncio.create_task(self._watch_stop(stop), name="stop"))
            if s.wall_timeout is not None:
                tasks.append(asyncio.create_task(self._watch_timeout(s.wall_timeout), name="timeout"))
            await self._mission_task()
        finally:
            if self._frame_wait is not None:
                self._frame_wait.cancel()
            # lockstep: frames not due by the last answer (the sim a block ahead, a camera latency) are left out
            # of the records, whether or not their features came in before the end, so the records do not
            # depend on that race
            self.frames_not_due = len(self._triggers) + len(self._feature_queue)
            for task in tasks:
                task.cancel()
            for task in tasks:
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
            for sig in installed:
                with contextlib.suppress(Exception):
                    self.loop.remove_signal_handler(sig)
            await self.link.close()
            if s.status and sys.stderr.isatty():
                sys.stderr.write("\n")
        summary = self._summary(self.loop.time() - t_start)
        if self.recorder is not None:
            self.recorder.summary(summary)
            if own_recorder:
                self.recorder.close()
        return summary

    def _install_signals(self) -> list[int]:
        out = []
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self.loop.add_signal_handler(sig, self.request_stop, f"signal {signal.Signals(sig).name}")
                out.append(sig)
            except (RuntimeError, ValueError, NotImplementedError):  # not the main thread
                pass
        return out

    async def _watch_stop(self, stop: asyncio.Event) -> None:
        await stop.wait()
        self.request_stop("stop requested")
        while True:
            await asyncio.sleep(3600)

    async def _watch_timeout(self, seconds: float) -> None:
        await asyncio.sleep(seconds)
        self.request_stop(f"wall timeout {seconds:.1f} s")
        await asyncio.sleep(max(10.0, seconds))
        self._aborted = "wall timeout: the mission did not end after the stop request"
        self.wake_mission()

    def _mission_clock(self) -> float:
        """The mission's ``now``: in lockstep the newest marker's vehicle time (phase times and command
        timeouts in sim time, so that a run is reproducible; wall seconds since the start before the first
        marker), else the loop's clock."""
        if self.settings.clock == "lockstep":
            return self._marker_time if self._marker_time is not None else self.loop.time() - self._t_start
        return self.loop.time()

    def _view(self) -> VehicleView:
        tel = self.telemetry
        now = self._mission_clock()
        wall = self.loop.time()  # the link watchdogs (heartbeat, telemetry) stay on the wall clock
        return VehicleView(
            now=now,
            heartbeat_age=None if tel.heartbeat_at is None else wall - tel.heartbeat_at,
            armed=tel.armed,
            custom_mode=tel.custom_mode,
            autopilot=PX4.mav_autopilot if tel.autopilot is None else tel.autopilot,
            landed=tel.landed,
            position=tel.position,
            velocity=tel.velocity_ned,
            telemetry_age=None if tel.attitude_at is None else wall - tel.attitude_at,
            features_age=None if self._features_at is None else now - self._features_at,
            vehicle_time=tel.vehicle_time,
        )

    def _mission_step(self) -> None:
        s = self.settings.link
        m = self.mission
        for action in m.step(self._view()):
            if isinstance(action, Command):
                self.link.mav.command_long_send(
                    s.target_system, s.target_component, action.command, action.confirmation, *action.params
                )
            elif isinstance(action, ParamRequest):
                self.link.mav.param_request_read_send(s.target_system, s.target_component, action.name.encode(), -1)
        for ev in m.pop_events():
            self.record_event(ev.kind, text=ev.text, src=ev.src, dst=ev.dst)
            if ev.kind == "transition" and ev.dst == Phase.SERVO.value:
                self.stepper.restart_servo()
        if m.hold_position is not self._recorded_hold:  # where "hover" holds: exact, for replays
            self._recorded_hold = m.hold_position
            if m.hold_position is not None:
                self.record_event("hold", text="hold position set", hold_position=m.hold_position.tolist())

    async def _mission_task(self) -> None:
        """Wall and vehicle clocks: the mission steps here, at 20 Hz and on ACK/PARAM/heartbeat. Lockstep:
        it steps with the markers (``_answer_marker``); here only when the vehicle has been silent for
        ``LOCKSTEP_STALL`` s (so that the link watchdogs still fire)."""
        m = self.mission
        lockstep = self.settings.clock == "lockstep"
        while not m.done and self._aborted is None:
            if not lockstep or self.loop.time() - max(self._marker_wall, self._t_start) > LOCKSTEP_STALL:
                self._mission_step()
                if m.done:
                    break
            await self._wake_mission_ev.wait(MISSION_PERIOD if not lockstep else LOCKSTEP_STALL / 4)
        for ev in m.pop_events():
            self.record_event(ev.kind, text=ev.text, src=ev.src, dst=ev.dst)
        if self._aborted is not None:
            self.record_event("aborted", text=self._aborted)

    async def _features_task(self) -> None:
        assert self.feature_source is not None
        async for item in self.feature_source:
            now_pc = time.perf_counter()
            if isinstance(item, FrameResult):
                feats, seq, arrival, extract_ms = item.features, item.seq, item.t_arrival, item.extract_ms
            else:
                feats, seq, arrival, extract_ms = item, getattr(item, "seq", None), None, None
            trigger = arrival if arrival is not None else now_pc
            if self.settings.clock == "lockstep":
                # used from the answer to the first marker at or after the frame's time + frame_latency (a sim running a
                # block ahead may already be past it: the answer to marker t_k sees frames up to t_k only)
                self._feature_queue.append((feats, seq, extract_ms, trigger))
                self._frames_in(seq, feats.t)
                continue
            self._use_features(feats, seq, extract_ms, trigger)
            if self.settings.clock == "wall" and self.mission.streaming:
                self._control_step()  # at once: one wake-up less per frame
            else:
                self._wake_control.set()

    def _use_features(self, feats: LineFeatures | FeaturesLost, seq: int | None, extract_ms: float | None,
                      trigger: float) -> None:
        self.frames += 1
        self.frame_meter.tick(self.loop.time())
        self._features = feats
        if isinstance(feats, LineFeatures):
            self._features_at = feats.t if self.settings.clock == "lockstep" else self.loop.time()
        else:
            self.features_lost += 1
        self._frame_trigger = trigger
        self._new_features = True
        if self.recorder is not None:
            self.recorder.frame(feats, seq=seq, extract_ms=extract_ms)

    def _features_due(self, t: float) -> None:
        """Lockstep: the queued feature results due by vehicle time ``t`` (frames up to ``t - frame_latency``)."""
        q = self._feature_queue
        latency = self.settings.frame_latency
        while q and q[0][0].t + latency <= t + 1e-9:
            self._use_features(*q.popleft())

    async def _control_task(self) -> None:
        s = self.settings
        period = 1.0 / s.control_rate_hz
        loop = self.loop
        next_tick = loop.time()
        keepalive = 0.1  # s: with the vehicle's clock, stream at least this often (lockstep start, gaps)
        while True:
            if not self.mission.streaming:
                deadline = loop.time() + 0.05  # nothing to send: wait for the mission (or a wake-up)
            elif s.clock == "wall":
                deadline = next_tick
            else:
                deadline = max(self._last_control_wall, loop.time() - keepalive) + keepalive
            await self._wake_control.wait(deadline - loop.time())
            now = loop.time()
            if not self.mission.streaming:
                next_tick = now + period
                self._state_trigger = self._frame_trigger = None
                continue
            run = False
            if s.clock == "wall":
                run = self._new_features
                if now >= next_tick:
                    run = True
                    next_tick += period
                    if next_tick < now:  # fell behind (GC, slow step): do not burst to catch up
                        next_tick = now + period
            else:  # vehicle
                vt = self.telemetry.vehicle_time
                due = vt is not None and (self._last_control_vt is None or vt - self._last_control_vt >= period - 1e-6)
                run = due or self._new_features or now - self._last_control_wall >= keepalive
            if run:
                self._control_step()

    # counters and the last output live in the pure step (offboard.core.step.ControlStep)
    @property
    def controller_errors(self) -> int:
        return self.stepper.controller_errors

    @property
    def setpoint_errors(self) -> int:
        return self.stepper.setpoint_errors

    def _control_step(self) -> bool:
        """One control step (the estimate now, the mission's control mode); True if it sent a setpoint."""
        s = self.settings
        m = self.mission
        tel = self.telemetry
        now = self.loop.time()
        self._new_features = False
        vt = tel.vehicle_time
        mode = m.control
        hover = m.hover_thrust if m.hover_thrust is not None else s.setpoints.hover_thrust
        est = self.estimator.estimate()
        res = self.stepper.step(est, mode, self._features, tel.position, tel.velocity_ned, m.hold_position, hover, vt)
        if res.controller_error is not None:
            exc = res.controller_error
            t_fail = self._mission_clock()
            if self._controller_fail_since is None:
                self._controller_fail_since = t_fail
                log.warning("controller failed: %r (holding position meanwhile)", exc)
            if t_fail - self._controller_fail_since > s.controller_error_limit:
                self.mission.failsafe(f"controller failing for {t_fail - self._controller_fail_since:.2f} s: {exc!r}")
                self.wake_mission()
        elif res.controller_ran:
            self._controller_fail_since = None
        if res.setpoint_refused:
            log.debug("%s", res.error)
        if res.message is None:
            return False
        self.link.send(res.message)
        t_sent = time.perf_counter()
        self.setpoints_sent += 1
        self.control_steps += 1
        self.control_meter.tick(now)
        self._last_control_wall = now
        self._last_control_vt = vt
        if self._first_control_wall is None:
            self._first_control_wall = now
        if self._state_trigger is not None:
            self.lat_state.add(t_sent - self._state_trigger)
            self._state_trigger = None
        if self._frame_trigger is not None:
            self.lat_frame.add(t_sent - self._frame_trigger)
            self._frame_trigger = None
        if self.recorder is not None and res.setpoint is not None:  # a message carries its setpoint
            self.recorder.control(res.stamp, mode, res.output, res.setpoint.values(), tel.position)
        return True

    async def _status_task(self) -> None:
        s = self.settings
        tty = sys.stderr.isatty()
        interval = s.status_interval if tty else max(5.0, s.status_interval)
        while True:
            await asyncio.sleep(interval)
            if not s.status:
                continue
            line = self.status_line().format()
            if tty:
                sys.stderr.write("\r" + line[:160] + "\x1b[K")
                sys.stderr.flush()
            else:
                log.info("%s", line)

    def status_line(self) -> StatusLine:
        now = self.loop.time()
        tel = self.telemetry
        out = self.stepper.last_output
        delta1 = None
        law = getattr(out, "law", None)
        primary = getattr(law, "primary", None)
        d1 = getattr(primary, "delta1", None)
        if d1 is not None:
            delta1 = float(np.linalg.norm(d1))
        est = self.estimator.estimate()
        lines = self._features.count if isinstance(self._features, LineFeatures) else (0 if self._features else None)
        return StatusLine(
            phase=self.mission.phase.value,
            mode=self.mission.mode_name(tel.custom_mode) if tel.heartbeat_at is not None else "-",
            armed=tel.armed,
            delta1=delta1,
            vx=None if est is None else float(est.velocity[0]),
            lines=lines,
            fps=self.frame_meter.rate(now),
            control_hz=self.control_meter.rate(now),
            latency_ms=self.lat_state.percentile_ms(50),
            vehicle_time=tel.vehicle_time,
        )

    def _summary(self, wall: float) -> RunSummary:
        m = self.mission
        outcome, reason = m.outcome or ("failed" if m.phase == Phase.FAILED else ""), m.reason
        if self._aborted is not None:
            outcome, reason = "aborted", self._aborted
        # over the streaming time: first to last control step
        span = self._last_control_wall - self._first_control_wall if self._first_control_wall is not None else 0.0
        st: LinkStats = self.link.stats
        return RunSummary(
            outcome=outcome,
            reason=reason,
            final_phase=m.phase.value,
            transitions=[(e.src, e.dst, e.text) for e in m.events if e.kind == "transition"],
            refusals=[e.text for e in m.events if e.kind == "refused"],
            wall_time=wall,
            servo_time=m.servo_time,
            control_steps=self.control_steps,
            control_rate_hz=(self.control_steps - 1) / span if span > 0 else 0.0,
            setpoints_sent=self.setpoints_sent,
            setpoint_errors=self.setpoint_errors,
            controller_errors=self.controller_errors,
            frames=self.frames,
            features_lost=self.features_lost,
            hover_thrust=m.hover_thrust,
            latency_telemetry_ms=self.lat_state.summary(),
            latency_frame_ms=self.lat_frame.summary(),
            link={
                "rx_packets": st.rx_packets,
                "tx_packets": st.tx_packets,
                "bad_packets": st.bad_packets,
                "bad_bytes": st.bad_bytes,
                "rx_seq_lost": st.rx_seq_lost,
                "tx_errors": st.tx_errors,
                "rejected_samples": self.telemetry.rejected,
            },
            run_dir=str(self.recorder.folder) if self.recorder is not None else None,
            frame_triggers=self.frame_triggers,
            frame_wait_timeouts=self.frame_wait_timeouts,
            frames_not_due=self.frames_not_due,
        )


def run_event_loop(main: Coroutine[Any, Any, T]) -> T:
    """``asyncio.run(main)`` on uvloop's event loop where uvloop is installed (a dependency except on Windows:
    its loop costs the 250 Hz lockstep a fraction of asyncio's), else on asyncio's own."""
    try:
        import uvloop
    except ImportError:
        return asyncio.run(main)
    return uvloop.run(main)


async def run_app(
    settings: AppSettings,
    *,
    controller: Any,
    feature_source: AsyncIterable[Any] | None = None,
    estimator: Estimator | None = None,
    stop: asyncio.Event | None = None,
) -> RunSummary:
    """Fly one mission (see the module docstring); returns when it has ended, however it ended."""
    app = OffboardApp(settings, controller, feature_source=feature_source, estimator=estimator)
    return await app.run(stop)


__all__ = [
    "SCENARIO_TABLES",
    "AppSettings",
    "AttitudeSample",
    "CameraFrame",
    "ConfigError",
    "Estimator",
    "FrameResult",
    "ImuSample",
    "LinkSettings",
    "OdometrySample",
    "OffboardApp",
    "PositionSample",
    "RunSummary",
    "Telemetry",
    "TelemetryEstimator",
    "TelemetryListener",
    "VehicleState",
    "camera_stream_frames",
    "describe_controller",
    "describe_estimator",
    "describe_scenario",
    "extract_in_thread",
    "extractor_function",
    "flight_record",
    "load_app_settings",
    "run_app",
    "run_event_loop",
]
