"""The controller and the estimator of a flight, rebuilt from its config: the same classes the app flew with.

- :func:`scenario_from_config`: the controller's part of a scenario from the config's tables;
- :func:`build_controller`: the controller to replay with (``IbvsController``, the torque law, or ``RatesController``,
  the rates-level law), from the record or from the scenario tables;
- :func:`estimator_from_config`: the app's estimator, the pass-through or the EKF.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeAlias

import numpy as np

from estimator.passthrough import TelemetryEstimator
from offboard.core.config import ConfigError, Fields
from offboard.core.control import ControlTarget, Gains, HoldGains, IbvsController, ModelParams
from offboard.core.rates_law import RatesController, RatesGains, rates_gains
from offboard.core.scenario import Scenario, SetPoint, Target
from offboard.core.vehicle import VehicleParams

if TYPE_CHECKING:
    from estimator.telemetry import EkfTelemetryEstimator

CONTROLLER_TABLES = ("vehicle", "target", "setpoint", "gains")  # the scenario tables the controller is made from
IBVS_CONTROLLER = "offboard.core.control.IbvsController"  # the class names flight records carry
RATES_CONTROLLER = "offboard.core.rates_law.RatesController"
CONTROLLER_CLASSES = {"torque": IBVS_CONTROLLER, "rates": RATES_CONTROLLER}  # by [app] law

ReplayEstimator: TypeAlias = "TelemetryEstimator | EkfTelemetryEstimator"
ReplayController: TypeAlias = "IbvsController | RatesController"


def scenario_from_config(cfg: Mapping[str, Any]) -> Scenario | None:
    """The controller's part of a ``Scenario`` (vehicle, target, set point, gains, and ``[rates_gains]`` in its
    ``raw`` when the config has it) from the tables of a config (``[vehicle]``, ``[target]``, ``[setpoint]``,
    ``[gains]``); None if the config has no scenario. The other fields (initial state, perturbations, sensing,
    sim) are not needed here and are left None."""
    if not all(isinstance(cfg.get(k), Mapping) for k in CONTROLLER_TABLES):
        return None
    src = "config: "
    head = cfg.get("scenario")
    return Scenario(
        name=str(head.get("name", "replay")) if isinstance(head, Mapping) else "replay",
        path=Path("config.json"),
        description=str(head.get("description", "")) if isinstance(head, Mapping) else "",
        duration=0.0,
        vehicle=VehicleParams.from_fields(Fields(cfg["vehicle"], "vehicle", src)),
        perturbations=None,  # type: ignore[arg-type]
        target=Target.from_fields(Fields(cfg["target"], "target", src)),
        setpoint=SetPoint.from_fields(Fields(cfg["setpoint"], "setpoint", src)),
        gains=Gains.from_fields(Fields(cfg["gains"], "gains", src)),
        initial=None,  # type: ignore[arg-type]
        sensing=None,  # type: ignore[arg-type]
        sim=None,  # type: ignore[arg-type]
        raw={"rates_gains": cfg["rates_gains"]} if isinstance(cfg.get("rates_gains"), Mapping) else {},
    )


def _recorded_controller(recorded: Mapping[str, Any], cfg: Mapping[str, Any]) -> ReplayController:
    """The controller of config.json's ``flown.controller`` (class, gains, target, model, feature_timeout, hold
    gains), with ``cfg``'s ``[gains]`` (the torque law) or ``[rates_gains]`` (the rates law) on top of the
    recorded gains."""
    try:
        t, m = recorded["target"], recorded["model"]
        q0 = t.get("q_start_world")
        target = ControlTarget(
            np.asarray(t["q_star_world"], dtype=float),
            float(t["v_d"]),
            float(t.get("ramp_time", 0.0)),
            None if q0 is None else np.asarray(q0, dtype=float),
            float(t.get("t0", 0.0)),
        )
        model = ModelParams(float(m["mass"]), float(m["gravity"]), np.asarray(m["inertia"], dtype=float))
        timeout = float(recorded.get("feature_timeout", 0.5))
        hold = HoldGains(**recorded.get("hold", {}))
        if recorded.get("class") == RATES_CONTROLLER:
            over = cfg["rates_gains"] if isinstance(cfg.get("rates_gains"), Mapping) else {}
            rg = RatesGains.from_fields(Fields({**recorded["gains"], **over}, "rates_gains", "config: "), model.mass)
            return RatesController(rg, target, model, timeout, hold)
        over = cfg["gains"] if isinstance(cfg.get("gains"), Mapping) else {}
        gains = Gains.from_fields(Fields({**recorded["gains"], **over}, "gains", "config: "))
        return IbvsController(gains, target, model, timeout, hold)
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"config.json flown.controller: {exc!r}") from None


def _scenario_controller(scenario: Scenario, recorded: Mapping[str, Any] | None, law: str) -> ReplayController:
    """The controller of a scenario as the app is given it (``offboard.cli.fly``: the rates law with
    ``[rates_gains]``, or the torque law with ``[gains]``), with the recorded parameters a scenario does not hold
    (feature timeout, hold gains)."""
    ctl: ReplayController
    if law == "rates":
        ctl = RatesController(rates_gains(scenario), scenario.control_target(), scenario.model())
    else:
        ctl = IbvsController(scenario.gains, scenario.control_target(), scenario.model())
    if recorded is not None and "feature_timeout" in recorded:
        ctl.feature_timeout = float(recorded["feature_timeout"])
    if recorded is not None and isinstance(recorded.get("hold"), Mapping):
        ctl.hold = HoldGains(**recorded["hold"])
    return ctl


def build_controller(
    cfg: Mapping[str, Any], recorded: Mapping[str, Any] | None = None, *, law: str, from_tables: bool = False
) -> ReplayController | None:
    """The controller of a flight. ``cfg``: its config (recorded + overrides); ``recorded``: the controller
    config.json records (``flown.controller``), if any; ``law``: the servo law the settings name
    (``AppSettings.controller_law``: "rates" or "torque"), for a record that does not say which class flew. The
    cases:

    - the recorded controller, ``cfg``'s ``[gains]`` / ``[rates_gains]`` on top: a record that has one, unless
      ``from_tables``;
    - the controller of ``cfg``'s scenario tables (``[vehicle]``, ``[target]``, ``[setpoint]``, ``[gains]``,
      ``[rates_gains]``), of the recorded class (else of ``law``), with the recorded feature timeout and hold
      gains: ``from_tables`` (a scenario given, or its tables overridden), or nothing recorded (a record made
      before the app recorded its controller, or the app's own config);
    - the recorded controller again when ``from_tables`` but ``cfg`` has no scenario tables;
    - None: neither recorded nor in the tables.
    """
    if law not in CONTROLLER_CLASSES:
        raise ConfigError(f"law {law!r}: expected 'rates' or 'torque'")
    from_record = None if recorded is None else _recorded_controller(recorded, cfg)
    if from_record is not None and not from_tables:
        return from_record  # the recorded controller
    scenario = scenario_from_config(cfg)
    if scenario is None:
        return from_record  # no tables to build from: the recorded controller, or none
    if recorded is not None and recorded.get("class") in CONTROLLER_CLASSES.values():
        law = next(k for k, v in CONTROLLER_CLASSES.items() if v == recorded["class"])
    return _scenario_controller(scenario, recorded, law)  # the scenario tables' controller


def estimator_from_config(kind: str, cfg: Mapping[str, Any]) -> ReplayEstimator:
    """The app's estimator: ``TelemetryEstimator`` (pass-through, the app's default) or the EKF behind the
    app's interface (``estimator.telemetry.EkfTelemetryEstimator``) with the config's ``[estimator]`` table
    (gravity defaulting to ``[vehicle] gravity``)."""
    if kind == "telemetry":
        return TelemetryEstimator()
    if kind == "ekf":
        from estimator.config import EstimatorConfig
        from estimator.telemetry import EkfTelemetryEstimator

        gravity = None
        if isinstance(cfg.get("vehicle"), Mapping) and "gravity" in cfg["vehicle"]:
            gravity = float(cfg["vehicle"]["gravity"])
        table = cfg.get("estimator", {})
        return EkfTelemetryEstimator(
            EstimatorConfig.from_fields(Fields(table, "estimator", "config: "), gravity=gravity)
        )
    raise ConfigError(f"estimator {kind!r}: expected 'telemetry' or 'ekf'")


__all__ = ["ReplayController", "ReplayEstimator", "build_controller", "estimator_from_config", "scenario_from_config"]
