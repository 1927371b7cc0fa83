"""What flew and how it went: the flight record of config.json's ``flown`` (:func:`flight_record`: effective
settings, scenario, controller, estimator; ``offboard.analysis.replay`` reads it) and the :class:`RunSummary`
of a run."""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from offboard.app.settings import AppSettings
from offboard.core.config import ConfigError, load_toml, resolve_config
from offboard.core.estimate import Estimator
from offboard.core.scenario import SCENARIO_TABLES
from offboard.core.step import Controller

log = logging.getLogger(__name__)

_NOT_FLOWN = ("config_data", "config_sources", "records_dir", "run_name", "status", "status_interval", "handle_signals")


def _class_name(obj: object) -> str:
    cls = type(obj)
    return f"{cls.__module__}.{cls.__qualname__}"


def describe_controller(controller: Controller) -> dict[str, Any]:
    """The controller's class and parameters (for ``IbvsController`` and ``RatesController``: gains, target,
    model, feature_timeout, hold gains), as far as the object has them."""
    out: dict[str, Any] = {"class": _class_name(controller)}
    for name in ("gains", "target", "model", "feature_timeout", "hold"):
        if hasattr(controller, name):
            out[name] = getattr(controller, name)
    return out


def describe_estimator(estimator: Estimator) -> dict[str, Any]:
    """``kind`` (what the estimator says it is: "telemetry" for the pass-through, "ekf" for
    ``estimator.telemetry.EkfTelemetryEstimator``), its class and its config when it has one."""
    description = estimator.describe()
    out: dict[str, Any] = {"kind": description.kind, "class": _class_name(estimator)}
    if description.config is not None:
        out["config"] = description.config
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


def flight_record(settings: AppSettings, controller: Controller, estimator: Estimator) -> dict[str, Any]:
    """What flew, for config.json's ``flown``: the effective settings (including what was set in code after
    the config was read), the scenario, the controller and the estimator (``offboard.analysis.replay`` reads it)."""
    return {
        "settings": {f.name: getattr(settings, f.name) for f in fields(settings) if f.name not in _NOT_FLOWN},
        "scenario": describe_scenario(settings),
        "controller": describe_controller(controller),
        "estimator": describe_estimator(estimator),
    }


# -- how it went ---------------------------------------------------------------------------------------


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
