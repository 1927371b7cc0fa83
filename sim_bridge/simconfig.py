"""Reading the sim's configuration: ``configs/sim.toml`` with a scenario deep-merged over it.

Sections read here: ``[vehicle]`` (:class:`VehicleParams`), ``[perturbations]``, ``[initial]`` (the
start pose, if the scenario has one), ``[sim_vehicle]`` (with ``[sim_vehicle.inner_loop]``), ``[sim_link]``,
``[sim_failsafe]``, ``[sim_params]`` (``sim_`` tables: a scenario file is read by the app too, whose ``[link]``
and ``[failsafe]`` are its own). Every other section of a scenario belongs to someone else and is left alone.

``[sim_vehicle] preset = "NAME"`` (in the scenario or sim.toml) layers ``configs/presets/NAME.toml`` between
sim.toml and the scenario: sim.toml < preset < scenario. A preset holds ``[sim_vehicle]`` (its inner-loop model)
and ``[sim_params]`` only: it says what the autopilot is like, not the airframe or the scenario.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from offboard.core.config import ConfigError, Fields, config_dirs, load_toml, resolve_config
from offboard.core.geometry import euler_to_quat
from offboard.core.vehicle import Perturbations, PlantState, VehicleParams
from sim_bridge.vehicle import FAILSAFE_PARAMS, PARAM_SPECS, SimVehicleConfig, read_param_overrides

# Message names the sim can stream, and their MAVLink ids.
STREAMS: dict[str, int] = {
    "HEARTBEAT": 0,
    "SYS_STATUS": 1,
    "SYSTEM_TIME": 2,
    "EXTENDED_SYS_STATE": 245,
    "HIGHRES_IMU": 105,
    "ATTITUDE": 30,
    "ATTITUDE_QUATERNION": 31,
    "LOCAL_POSITION_NED": 32,
    "GLOBAL_POSITION_INT": 33,
    "ODOMETRY": 331,
    "BATTERY_STATUS": 147,
    "HOME_POSITION": 242,
}


@dataclass(frozen=True)
class LinkConfig:
    api_port: int = 14540
    api_local_port: int = 14580
    gcs_port: int = 14550
    gcs_local_port: int = 18570
    truth_port: int = 14560
    camera_port: int = 14570
    truth_rate_hz: float = 100.0
    camera_rate_hz: float = 30.0
    lockstep_period: float = 0.004
    lockstep_timeout: float = 0.5
    lockstep_lead: int = 0  # blocks the sim may run ahead of the app's answers (docs/sim.md, Clock)
    api_rates: dict[str, float] = field(default_factory=dict)
    gcs_rates: dict[str, float] = field(default_factory=dict)

    @classmethod
    def from_fields(cls, f: Fields) -> LinkConfig:
        def port(key: str, default: int) -> int:
            return f.int(key, default, ge=0, le=65535)

        def rates(key: str) -> dict[str, float]:
            s = f.section(key, {})
            out = {name: s.float(name, ge=0.0, le=1000.0) for name in STREAMS if s.has(name)}
            s.done()
            return out

        out = cls(
            api_port=port("api_port", 14540),
            api_local_port=port("api_local_port", 14580),
            gcs_port=port("gcs_port", 14550),
            gcs_local_port=port("gcs_local_port", 18570),
            truth_port=port("truth_port", 14560),
            camera_port=port("camera_port", 14570),
            truth_rate_hz=f.float("truth_rate_hz", 100.0, gt=0.0),
            camera_rate_hz=f.float("camera_rate_hz", 30.0, ge=0.0),
            lockstep_period=f.float("lockstep_period", 0.004, ge=0.001),
            lockstep_timeout=f.float("lockstep_timeout", 0.5, gt=0.0),
            lockstep_lead=f.int("lockstep_lead", 0, ge=0, le=1),
            api_rates=rates("api_rates"),
            gcs_rates=rates("gcs_rates"),
        )
        f.done()
        return out


@dataclass
class SimConfig:
    source: str
    vehicle: VehicleParams
    perturbations: Perturbations
    sim_vehicle: SimVehicleConfig
    link: LinkConfig
    param_overrides: dict[str, float]
    initial_state: PlantState | None
    seed: int = 0  # [sim] seed of the scenario, if any (--seed overrides)
    raw: Mapping[str, Any] = field(default_factory=dict)  # the merged tables (for [camera]/[stripes]/[target])

    @property
    def steps_per_lockstep(self) -> int:
        n = self.link.lockstep_period / self.sim_vehicle.dt
        if abs(n - round(n)) > 1e-6 or round(n) < 1:
            raise ConfigError(
                f"{self.source}: sim_link.lockstep_period = {self.link.lockstep_period} is not a multiple of "
                f"sim_vehicle.dt = {self.sim_vehicle.dt}"
            )
        return round(n)


_WHOLE = ("vehicle", "initial", "perturbations")


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _merge(dict(out[k]), v)
        else:
            out[k] = v
    return out


def sim_toml_path() -> Path:
    return resolve_config("sim")


_PRESET_TABLES = ("sim_vehicle", "sim_params")


def preset_names() -> list[str]:
    """The presets in ``presets/`` of :func:`offboard.core.config.config_dirs`."""
    return sorted({p.stem for d in config_dirs() if (d / "presets").is_dir() for p in (d / "presets").glob("*.toml")})


def load_preset(name: str, where: str = "sim_vehicle.preset") -> dict[str, Any]:
    """The tables of ``configs/presets/<name>.toml``; ``where`` names the field in errors."""
    paths = [d / "presets" / f"{name}.toml" for d in config_dirs()] if name and Path(name).name == name else []
    path = next((p for p in paths if p.is_file()), None)
    if path is None:
        raise ConfigError(f"{where} = {name!r}: no such preset (known: {', '.join(preset_names()) or 'none'})")
    data = load_toml(path)
    others = sorted(set(data) - set(_PRESET_TABLES))
    if others:
        raise ConfigError(f"{path}: a preset holds only [{'], ['.join(_PRESET_TABLES)}], not {', '.join(others)}")
    if "preset" in data.get("sim_vehicle", {}):
        raise ConfigError(f"{path}: sim_vehicle.preset: a preset cannot name another")
    return data


def _preset_name(data: Mapping[str, Any]) -> str:
    table = data.get("sim_vehicle")
    name = table.get("preset", "") if isinstance(table, Mapping) else ""
    return name if isinstance(name, str) else ""  # (a non-string is refused by SimVehicleConfig.from_fields)


def load_sim_config(scenario: str | None = None) -> SimConfig:
    """``configs/sim.toml``, with ``scenario`` (a name or a path) merged over it when given, and the preset either
    names layered between the two."""
    base_path = sim_toml_path()
    data = load_toml(base_path)
    source = str(base_path)
    over: dict[str, Any] = {}
    if scenario and Path(scenario).stem != "sim":
        path = resolve_config(scenario)
        over = load_toml(path)
        source = f"{path} (over {base_path.name})"
    preset = _preset_name(_merge(data, over))
    if preset:
        data = _merge(data, load_preset(preset, f"{source}: sim_vehicle.preset"))
    # The scenario's vehicle and start state are whole: a scenario without rotor limits must not
    # inherit sim.toml's. The sim's own sections merge key by key.
    data = _merge({k: v for k, v in data.items() if k not in over or k not in _WHOLE}, over)
    return config_from_data(data, source)


def config_from_data(data: Mapping[str, Any], source: str = "<data>") -> SimConfig:
    """The sim's config from merged tables. A ``[sim_vehicle] preset`` is layered under ``data`` (which is then
    unchanged if :func:`load_sim_config` layered it already)."""
    where = f"{source}: "
    preset = _preset_name(data)
    if preset:
        data = _merge(load_preset(preset, f"{where}sim_vehicle.preset"), data)
    vehicle = VehicleParams.from_fields(Fields(data.get("vehicle", {}), "vehicle", where))
    perturbations = Perturbations.from_fields(Fields(data.get("perturbations", {}), "perturbations", where))
    sim_vehicle = SimVehicleConfig.from_fields(Fields(data.get("sim_vehicle", {}), "sim_vehicle", where))
    link = LinkConfig.from_fields(Fields(data.get("sim_link", {}), "sim_link", where))
    overrides = read_param_overrides(Fields(data.get("sim_failsafe", {}), "sim_failsafe", where), FAILSAFE_PARAMS)
    others = tuple(p.name for p in PARAM_SPECS if p.name not in FAILSAFE_PARAMS)
    overrides.update(read_param_overrides(Fields(data.get("sim_params", {}), "sim_params", where), others))
    initial = None
    if "initial" in data:
        # [initial] is the scenario's (read, not owned: no done()).
        f = Fields(data["initial"], "initial", where)
        pos = f.vector("position", 3, list(sim_vehicle.initial_position))
        vel = f.vector("velocity", 3, [0.0, 0.0, 0.0])
        eul = np.radians(f.vector("attitude_euler_deg", 3, [0.0, 0.0, sim_vehicle.initial_yaw_deg]))
        omega = f.vector("omega", 3, [0.0, 0.0, 0.0])
        q = euler_to_quat(float(eul[0]), float(eul[1]), float(eul[2]))
        # velocity is the plant's body-frame V, as offboard.core.scenario reads it
        initial = PlantState(pos, vel, q, omega, 0.0)
    seed = 0
    sim = data.get("sim")
    if isinstance(sim, Mapping) and isinstance(sim.get("seed"), int) and not isinstance(sim.get("seed"), bool):
        seed = int(sim["seed"])
    cfg = SimConfig(source, vehicle, perturbations, sim_vehicle, link, overrides, initial, seed, data)
    _ = cfg.steps_per_lockstep  # validate now
    if not math.isfinite(sim_vehicle.dt):
        raise ConfigError(f"{source}: sim_vehicle.dt must be finite")
    return cfg


def renderer_frame_source(cfg: SimConfig, seed: int) -> tuple[Any, float] | None:
    """(frame_source, rate_hz) rendering the scenario's stripes with ``sim_bridge.renderer``, or None
    when the scenario has no ``[camera]`` + ``[target]`` (or the renderer is not available)."""
    data = cfg.raw
    if not isinstance(data.get("camera"), Mapping) or not isinstance(data.get("target"), Mapping):
        return None
    try:
        from offboard.core.camera import CameraConfig
        from offboard.core.scene import StripeConfig
        from sim_bridge.renderer import Renderer, frame_source, parallel_lines
    except ImportError:
        return None
    where = f"{cfg.source}: "
    camera = CameraConfig.from_fields(Fields(data["camera"], "camera", where))
    stripes = StripeConfig.from_fields(Fields(data.get("stripes", {}), "stripes", where))
    # [target] belongs to the scenario (offboard.core.scenario validates it); only its line geometry is read here.
    t = Fields(data["target"], "target", where)
    lines = parallel_lines(
        t.int("count", 2, ge=1),
        t.float("spacing", gt=0.0),
        t.vector("direction", 3, [1.0, 0.0, 0.0], unit=True),
        t.vector("center", 3, [0.0, 0.0, 0.0]),
    )
    source = frame_source(Renderer(camera, stripes, seed), lines)  # per-frame noise seeded from t
    source.slow = True  # type: ignore[attr-defined]  # rendered off the sim loop in real time
    return source, camera.rate_hz


def sensor_config(cfg: SimConfig) -> Any:
    """``sim_bridge.sensors.SensorConfig`` from the scenario's ``[sensors]``, else configs/sensors.toml's."""
    from sim_bridge.sensors import SensorConfig

    table = cfg.raw.get("sensors")
    source = cfg.source
    if not isinstance(table, Mapping):
        path = resolve_config("sensors")
        table, source = load_toml(path).get("sensors", {}), str(path)
    return SensorConfig.from_fields(Fields(table, "sensors", f"{source}: "))
