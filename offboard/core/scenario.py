"""A scenario: vehicle, target lines, set point, gains, initial state, perturbations, sampling.

Read from ``configs/NAME.toml`` (see configs/paper_ideal.toml for every field, with comments).
Tables other modules own (``camera``, ``stripes``, ``sensors``, ``estimator``, ``link`` ...) are kept
raw in :attr:`Scenario.raw` and parsed by their owners.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from offboard.core.config import ConfigError, Fields, load_toml, resolve_config
from offboard.core.control import ControlTarget, Gains, ModelParams
from offboard.core.features import WorldLine, q_star
from offboard.core.geometry import euler_to_quat, euler_to_rot
from offboard.core.vehicle import Perturbations, PlantState, VehicleParams

# The tables of a scenario file: its own (read here), those of the camera, estimator, rates law and simulator
# (read by their modules from ``Scenario.raw``), and the app's (a scenario may carry its link settings too).
OWN_TABLES = ("scenario", "vehicle", "target", "setpoint", "gains", "initial", "perturbations", "sensing", "sim")
APP_TABLES = ("link", "app", "failsafe")
OTHER_TABLES = ("camera", "stripes", "sensors", "estimator", "rates_gains",
                "sim_vehicle", "sim_link", "sim_failsafe", "sim_params", *APP_TABLES)
SCENARIO_TABLES = OWN_TABLES + tuple(t for t in OTHER_TABLES if t not in APP_TABLES)  # all but the app's


@dataclass(frozen=True)
class Target:
    """``count`` parallel lines along ``direction`` in a horizontal plane, ``spacing`` apart."""

    direction: np.ndarray  # u, NED unit vector (horizontal)
    center: np.ndarray  # a point of the target's centre line, NED
    count: int
    spacing: float

    @classmethod
    def from_fields(cls, f: Fields) -> Target:
        direction = f.vector("direction", 3, unit=True)
        if abs(direction[2]) > 1e-9:
            raise f.error("direction", direction.tolist(), "lines must be horizontal (z component 0)")
        center = f.vector("center", 3, [0.0, 0.0, 0.0])
        count = f.int("count", ge=2, le=16)
        spacing = f.float("spacing", gt=0.0)
        f.done()
        return cls(direction, center, count, spacing)

    @property
    def across(self) -> np.ndarray:
        """Horizontal unit vector across the lines (``E3 x u``: to the right of the direction)."""
        return np.cross(np.array([0.0, 0.0, 1.0]), self.direction)

    def lines(self) -> list[WorldLine]:
        offsets = (np.arange(self.count) - 0.5 * (self.count - 1)) * self.spacing
        return [WorldLine(self.center + o * self.across, self.direction.copy()) for o in offsets]


@dataclass(frozen=True)
class SetPoint:
    height: float  # above the target plane, m (the goal is at z = center_z - height, NED)
    speed: float  # v_d along u, m/s
    lateral: float  # offset along Target.across from the centre line, m
    goal_ramp_time: float  # s, reference governor on q* (ControlTarget); 0 = the paper's fixed goal

    @classmethod
    def from_fields(cls, f: Fields) -> SetPoint:
        sp = cls(
            f.float("height", gt=0.0),
            f.float("speed"),
            f.float("lateral", 0.0),
            f.float("goal_ramp_time", 0.0, ge=0.0),
        )
        f.done()
        return sp


@dataclass(frozen=True)
class Sensing:
    """How the controller sees the world (Section IV-A ideal / IV-B perturbed)."""

    features: str  # "exact" (true h_i) or "pixels" (rendered frames + extractor)
    camera_rate_hz: float  # 0 = continuous; otherwise zero-order hold at this rate
    attitude_noise_deg: float  # std of the high-frequency attitude-estimate noise (Fig. 8), 0 = off
    estimator: str  # "truth" (true state, plus attitude noise) or "ekf"

    @classmethod
    def from_fields(cls, f: Fields) -> Sensing:
        s = cls(
            f.str("features", "exact", choices=("exact", "pixels")),
            f.float("camera_rate_hz", 0.0, ge=0.0),
            f.float("attitude_noise_deg", 0.0, ge=0.0),
            f.str("estimator", "truth", choices=("truth", "ekf")),
        )
        f.done()
        return s


@dataclass(frozen=True)
class SimSettings:
    integration: str  # "continuous": control law inside every RK4 stage; "sampled": ZOH at control rate
    dt: float  # plant step, s
    control_rate_hz: float  # sampled mode only
    log_rate_hz: float
    seed: int

    @classmethod
    def from_fields(cls, f: Fields) -> SimSettings:
        s = cls(
            f.str("integration", choices=("continuous", "sampled")),
            f.float("dt", gt=0.0, le=0.05),
            f.float("control_rate_hz", 250.0, gt=0.0),
            f.float("log_rate_hz", 50.0, gt=0.0),
            f.int("seed", 0, ge=0),
        )
        if s.integration == "sampled":
            ratio = 1.0 / (s.dt * s.control_rate_hz)
            if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
                raise f.error("dt", s.dt, f"must divide the control period 1/{s.control_rate_hz} s")
        f.done()
        return s


@dataclass(frozen=True)
class Scenario:
    name: str
    path: Path
    description: str
    duration: float
    vehicle: VehicleParams
    perturbations: Perturbations
    target: Target
    setpoint: SetPoint
    gains: Gains
    initial: PlantState
    sensing: Sensing
    sim: SimSettings
    raw: dict[str, Any] = field(default_factory=dict)

    @property
    def lines(self) -> list[WorldLine]:
        return self.target.lines()

    @property
    def goal_position(self) -> np.ndarray:
        """A point of the goal line ``xi* + t u`` (Lemma 2.3)."""
        t = self.target
        return t.center + self.setpoint.lateral * t.across - np.array([0.0, 0.0, self.setpoint.height])

    @property
    def goal_rotation(self) -> np.ndarray:
        """Level, nose along u: the attitude at which q* is defined."""
        u = self.target.direction
        return euler_to_rot(0.0, 0.0, float(np.arctan2(u[1], u[0])))

    def control_target(self) -> ControlTarget:
        q = q_star(self.lines, self.goal_position, self.goal_rotation)
        return ControlTarget(q, self.setpoint.speed, self.setpoint.goal_ramp_time)

    def with_sensing(self, estimator: str | None = None, features: str | None = None) -> Scenario:
        """The same scenario with another estimator or feature source (``offboard simulate`` flags)."""
        sensing = replace(
            self.sensing,
            estimator=estimator or self.sensing.estimator,
            features=features or self.sensing.features,
        )
        if sensing.features == "pixels" and sensing.camera_rate_hz == 0.0:
            raise ConfigError(f"{self.path}: features = 'pixels' needs sensing.camera_rate_hz > 0 (a sampled scenario)")
        if self.sim.integration == "continuous" and sensing != self.sensing:
            raise ConfigError(f"{self.path}: sim.integration = 'continuous' takes exact features and the true state; "
                              "use a sampled scenario (e.g. paper_perturbed)")
        return replace(self, sensing=sensing)

    def model(self) -> ModelParams:
        v = self.vehicle
        return ModelParams(v.mass, v.gravity, v.inertia)


def _initial_state(f: Fields) -> PlantState:
    roll, pitch, yaw = np.radians(f.vector("attitude_euler_deg", 3, [0.0, 0.0, 0.0]))
    state = PlantState(
        f.vector("position", 3),
        f.vector("velocity", 3, [0.0, 0.0, 0.0]),
        euler_to_quat(roll, pitch, yaw),
        f.vector("omega", 3, [0.0, 0.0, 0.0]),
        0.0,
    )
    f.done()
    return state


def load_scenario(name: str | Path) -> Scenario:
    """Load and validate ``configs/NAME.toml`` (or a path); errors name the field and value."""
    path = resolve_config(name)
    data = load_toml(path)
    top = Fields(data, "", f"{path}: ")
    head = top.section("scenario")
    scenario_name = head.str("name", path.stem)
    description = head.str("description", "")
    duration = head.float("duration", gt=0.0)
    head.done()
    pert = top.section("perturbations")
    perturbations = Perturbations.from_fields(pert)
    pert.done()
    sc = Scenario(
        name=scenario_name,
        path=path,
        description=description,
        duration=duration,
        vehicle=VehicleParams.from_fields(top.section("vehicle")),
        perturbations=perturbations,
        target=Target.from_fields(top.section("target")),
        setpoint=SetPoint.from_fields(top.section("setpoint")),
        gains=Gains.from_fields(top.section("gains")),
        initial=_initial_state(top.section("initial")),
        sensing=Sensing.from_fields(top.section("sensing", {})),
        sim=SimSettings.from_fields(top.section("sim")),
        raw={k: data[k] for k in OTHER_TABLES if k in data},
    )
    top.owned_elsewhere(*OTHER_TABLES)
    top.done()
    if sc.sensing.camera_rate_hz == 0.0 and sc.sim.integration == "sampled" and sc.sensing.features == "pixels":
        raise ConfigError(f"{path}: sensing.camera_rate_hz = 0: pixel features need a frame rate")
    return sc
