"""The app's settings: what ``run_app`` needs, read from the ``[link]``, ``[app]`` and ``[failsafe]`` tables of a
TOML config (and ``[vehicle]``, ``[initial]``, ``[camera]`` of a scenario merged into it)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from offboard.app.link import MAV_COMP_ID_ONBOARD_COMPUTER, message_id, parse_endpoint
from offboard.core.config import ConfigError, Fields, load_toml, resolve_config
from offboard.core.mission import MissionConfig
from offboard.core.setpoints import SetpointConfig, setpoint_config_from_fields
from offboard.core.takeoff import HoldGains

DEFAULT_STREAMS: dict[str, float] = {
    "HIGHRES_IMU": 250.0,
    "ATTITUDE_QUATERNION": 250.0,
    "LOCAL_POSITION_NED": 50.0,
    "ODOMETRY": 50.0,
    "EXTENDED_SYS_STATE": 5.0,
    "ATTITUDE": 0.0,  # stopped on our link: ATTITUDE_QUATERNION carries the same
}
CLOCKS = ("wall", "vehicle", "lockstep")  # offboard.app.clock: what paces the control loop and the mission
LAWS = ("auto", "rates", "torque")  # [app] law: the servo controller the composition root builds (offboard.cli.fly)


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
    law: str = "auto"  # "rates" (rates_law.RatesController), "torque" (control.IbvsController), "auto": the output's
    handover_time: float = 0.0  # s: the law's rates blended in from the hold's at servo start (offboard.core.step)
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
        if self.clock not in CLOCKS:
            raise ValueError(f"clock must be 'wall', 'vehicle' or 'lockstep', not {self.clock!r}")
        if not self.control_rate_hz > 0:
            raise ValueError("control_rate_hz must be > 0")
        if self.law not in LAWS:
            raise ConfigError(f"app.law = {self.law!r}: must be one of {', '.join(LAWS)}")
        if self.law == "rates" and self.setpoints.mode != "rates":
            raise ConfigError(f"app.law = 'rates' with output {self.setpoints.mode!r}: the rates-level law gives body "
                              "rates, which only output 'rates' (SET_ATTITUDE_TARGET) takes")
        if not self.handover_time >= 0.0:
            raise ConfigError(f"app.handover_time = {self.handover_time!r}: must be >= 0 s")

    @property
    def controller_law(self) -> str:
        """The servo law to fly: ``law``, or for ``"auto"`` the one the output takes (body rates: the rates law)."""
        if self.law != "auto":
            return self.law
        return "rates" if self.setpoints.mode == "rates" else "torque"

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
        law = app.str("law", "auto", choices=LAWS)
        if law == "rates" and sp.mode != "rates":
            raise app.error("law", law, f"the rates-level law needs output = 'rates', not {sp.mode!r}")
        hold_gains = _hold_gains(app.section("hold", {}))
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
        start_x, start_y, start_z = (float(x) for x in app.vector("start_position", 3, start_default))
        mission = MissionConfig(
            streams=_stream_ids(streams),
            autopilot=app.str("autopilot", "auto", choices=("auto", "px4", "ardupilot")),
            hover_param=app.str("hover_thrust_param", "auto"),
            hover_fallback=app.optional_float("hover_thrust_fallback", gt=0.0, lt=1.0),
            prestream_time=app.float("prestream_time", 1.2, ge=0.0),
            start_position=(start_x, start_y, start_z),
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
            clock=app.str("clock", "wall", choices=CLOCKS),
            inertia=inertia,
            hold_gains=hold_gains,
            law=law,
            handover_time=app.float("handover_time", 0.0, ge=0.0, le=10.0),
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


def _hold_gains(f: Fields) -> HoldGains:
    """``[app.hold]``: the take-off/hold law's gains (``offboard.core.takeoff.HoldGains``; absent keys: its defaults).
    ``k_rate`` is not read: the app's step sets it to ``1 / rate_lead_time`` (``offboard.core.step``)."""
    d = HoldGains()
    values = {
        "kp": f.float("kp", d.kp, gt=0.0),
        "kd": f.float("kd", d.kd, gt=0.0),
        "k_att": f.float("k_att", d.k_att, gt=0.0),
        "max_error": f.float("max_error", d.max_error, gt=0.0),
        "max_accel": f.float("max_accel", d.max_accel, gt=0.0),
        "max_tilt": f.float("max_tilt", d.max_tilt, gt=0.0, lt=1.5),
        "max_integral": f.float("max_integral", d.max_integral, gt=0.0),
    }
    ki = f.float("ki", d.ki, ge=0.0)
    if ki >= values["kp"] * values["kd"]:
        raise f.error("ki", ki, f"must be < kp kd = {values['kp'] * values['kd']:g} (the vertical PID's Routh bound)")
    f.done()
    return HoldGains(**values, ki=ki)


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
