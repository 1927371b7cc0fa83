"""Closed loop in one process: plant + sensing + controller, for the paper's Section IV scenarios.

Two integrations, chosen by ``[sim] integration``:

- ``continuous`` (Section IV-A, "the camera is modeled as a continuous system"): the state is
  ``(xi, V, q, Omega, T, dT/dt)`` and the control law is evaluated inside every RK4 stage, so the
  result is the continuous-time closed loop up to RK4 error;
- ``sampled`` (Section IV-B): the controller runs at ``control_rate_hz`` on sampled measurements, its
  wrench is held over the plant sub-steps, and features are sampled at ``camera_rate_hz`` and held.

Feature and state sources are small objects with one method, so the same runner flies exact
features, rendered pixels or an EKF in the loop. No I/O here: :mod:`offboard.cli.main` writes the files.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from offboard.core.config import ConfigError, Fields
from offboard.core.control import (
    ControllerOutput,
    ControlTarget,
    IbvsController,
    ModelParams,
    PrimaryErrors,
    StateInput,
    control_law,
    primary_errors,
)
from offboard.core.estimate import VehicleState
from offboard.core.features import FeaturesLost, LineFeatures, WorldLine, exact_features
from offboard.core.geometry import quat_to_rot, rot_to_euler
from offboard.core.mixing import Allocation
from offboard.core.scenario import Scenario
from offboard.core.vehicle import PlantState
from sim_bridge.plant import X4Plant
from sim_bridge.sensors import noisy_attitude


class FeatureSource(Protocol):
    def measure(self, t: float, position: np.ndarray, rotation: np.ndarray) -> LineFeatures | FeaturesLost: ...


class StateSource(Protocol):
    def estimate(self, truth: PlantState, applied_thrust: float) -> StateInput: ...


@dataclass
class ExactFeatures:
    """The true h_i and U (ideal camera)."""

    lines: list[WorldLine]

    def measure(self, t: float, position: np.ndarray, rotation: np.ndarray) -> LineFeatures:
        return exact_features(self.lines, position, rotation, t)


@dataclass
class TruthWithAttitudeNoise:
    """The true (R, V, Omega), with white attitude noise of ``std_rad`` per axis (Fig. 8) when > 0."""

    std_rad: float = 0.0
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))

    def estimate(self, truth: PlantState, applied_thrust: float) -> StateInput:
        q = truth.quaternion
        if self.std_rad > 0.0:
            q = noisy_attitude(q, self.std_rad, self.rng)
        return VehicleState(truth.time, quat_to_rot(q), truth.velocity.copy(), truth.omega.copy())


LOG_COLUMNS = (
    "t", "x", "y", "z", "vx", "vy", "vz", "roll", "pitch", "yaw",
    "delta1_norm", "lyapunov", "thrust", "eta2", "v_forward", "sigma_yaw",
    "rotor_fr", "rotor_fl", "rotor_rr", "rotor_rl", "saturated",
)  # fmt: skip


@dataclass
class RunResult:
    scenario: Scenario
    log: np.ndarray  # rows of LOG_COLUMNS at the log rate
    rotor_min: float
    rotor_max: float
    lyapunov_monotone: bool  # L never increased between integration steps
    lyapunov_worst_increase: float
    steps: int
    saturated_steps: int
    rotors_within_limits: bool

    def column(self, name: str) -> np.ndarray:
        return self.log[:, LOG_COLUMNS.index(name)]


def true_errors(
    sc: Scenario, state: PlantState, thrust: float, thrust_rate: float, target: ControlTarget, model: ModelParams
) -> PrimaryErrors:
    """The primary errors from the *true* state (what the figures and Lemma 3.3 talk about)."""
    r = state.rotation
    feats = exact_features(sc.lines, state.position, r, state.time)
    delta1 = r.T @ target.q_star_world - feats.h.sum(axis=0)
    return primary_errors(delta1, feats.U, r, state.velocity, state.omega, thrust, thrust_rate, sc.gains, target, model)


class _Recorder:
    def __init__(self, sc: Scenario, target: ControlTarget, model: ModelParams, mixer_limits: tuple):
        self.sc, self.target, self.model = sc, target, model
        self.rows: list[list[float]] = []
        self.rotor_min, self.rotor_max = np.inf, -np.inf
        self.t_min, self.t_max = mixer_limits
        self.within = True
        self.last_l: float | None = None
        self.worst_increase = 0.0
        self.saturated_steps = 0
        self.steps = 0

    def step(self, state: PlantState, thrust: float, thrust_rate: float, rotors: np.ndarray, saturated: bool) -> float:
        self.steps += 1
        self.saturated_steps += int(saturated)
        self.rotor_min = min(self.rotor_min, float(rotors.min()))
        self.rotor_max = max(self.rotor_max, float(rotors.max()))
        lo = -np.inf if self.t_min is None else self.t_min - 1e-9
        hi = np.inf if self.t_max is None else self.t_max + 1e-9
        self.within &= bool(np.all(rotors >= lo) and np.all(rotors <= hi))
        e = true_errors(self.sc, state, thrust, thrust_rate, self.target, self.model)
        lyap = e.lyapunov
        if self.last_l is not None:
            self.worst_increase = max(self.worst_increase, lyap - self.last_l)
        self.last_l = lyap
        return lyap

    def row(self, state: PlantState, thrust: float, thrust_rate: float, rotors: np.ndarray, saturated: bool) -> None:
        e = true_errors(self.sc, state, thrust, thrust_rate, self.target, self.model)
        r = state.rotation
        v_ned = r @ state.velocity
        roll, pitch, yaw = rot_to_euler(r)
        u = self.sc.target.direction
        U = r.T @ u
        sigma_yaw = float(np.arctan2(-U[1], U[0]))  # angle of the lines in the body x-y plane
        self.rows.append(
            [state.time, *state.position, *v_ned, roll, pitch, yaw,
             float(np.linalg.norm(e.delta1)), e.lyapunov, thrust, e.eta2, float(u @ v_ned), sigma_yaw,
             *rotors, float(saturated)]
        )  # fmt: skip


def make_feature_source(sc: Scenario) -> FeatureSource:
    """The scenario's camera: exact features, or frames rendered from the true pose and extracted."""
    if sc.sensing.features == "exact":
        return ExactFeatures(sc.lines)
    from offboard.core.camera import CameraConfig
    from offboard.core.scene import StripeConfig
    from sim_bridge.harness.pixel_source import PixelFeatureSource

    where = f"{sc.path}: "
    camera = CameraConfig.from_fields(Fields(sc.raw.get("camera", {}), "camera", where))
    if abs(camera.rate_hz - sc.sensing.camera_rate_hz) > 1e-9:
        raise ConfigError(f"{where}sensing.camera_rate_hz = {sc.sensing.camera_rate_hz}: "
                          f"must equal camera.rate_hz = {camera.rate_hz} for pixel features")
    stripes = StripeConfig.from_fields(Fields(sc.raw.get("stripes", {}), "stripes", where))
    return PixelFeatureSource(camera, stripes, sc.lines, seed=sc.sim.seed)


def make_state_source(sc: Scenario) -> StateSource:
    """The scenario's state estimate: the truth (plus Fig. 8 attitude noise), or sensors + EKF."""
    if sc.sensing.estimator == "truth":
        rng = np.random.default_rng(sc.sim.seed)
        return TruthWithAttitudeNoise(np.radians(sc.sensing.attitude_noise_deg), rng)
    from estimator.config import EstimatorConfig
    from sim_bridge.harness.ekf_source import EkfStateSource
    from sim_bridge.sensors import SensorConfig

    where = f"{sc.path}: "
    sensors = SensorConfig.from_fields(Fields(sc.raw.get("sensors", {}), "sensors", where))
    estimator = EstimatorConfig.from_fields(Fields(sc.raw.get("estimator", {}), "estimator", where),
                                            gravity=sc.vehicle.gravity)
    source = EkfStateSource(sensors, estimator, sc.sim.seed, vehicle=sc.vehicle, drag=sc.perturbations.drag)
    source.reset(sc.initial)
    return source


def run_scenario(
    sc: Scenario,
    duration: float | None = None,
    features: FeatureSource | None = None,
    state_source: StateSource | None = None,
    progress: Callable[[float], None] | None = None,
) -> RunResult:
    """Fly ``sc`` for ``duration`` (default: the scenario's) and return the log and figures.

    The feature and state sources default to the scenario's ``[sensing]`` choices.
    """
    duration = sc.duration if duration is None else duration
    if sc.sim.integration == "continuous":
        if features is not None or state_source is not None or sc.sensing.camera_rate_hz > 0:
            raise ValueError("continuous integration takes exact features and the true state only")
        if sc.sensing.features != "exact" or sc.sensing.estimator != "truth":
            raise ConfigError(f"{sc.path}: sim.integration = 'continuous' needs exact features and the true state")
        return _run_continuous(sc, duration, progress)
    features = make_feature_source(sc) if features is None else features
    states = make_state_source(sc) if state_source is None else state_source
    return _run_sampled(sc, duration, features, states, progress)


def _run_continuous(sc: Scenario, duration: float, progress: Callable[[float], None] | None) -> RunResult:
    plant = X4Plant(sc.vehicle, sc.perturbations)
    mixer = plant.mixer
    target, model = sc.control_target(), sc.model()
    lines = sc.lines
    rec = _Recorder(sc, target, model, (mixer.t_min, mixer.t_max))
    if target.ramp_time > 0.0:
        r0 = sc.initial.rotation
        target = target.started(0.0, r0 @ exact_features(lines, sc.initial.position, r0, 0.0).h.sum(axis=0))

    def wrench(t: float, x: np.ndarray) -> tuple[ControllerOutput, Allocation]:
        r = quat_to_rot(x[6:10])
        feats = exact_features(lines, x[0:3], r, t)
        law = control_law(feats, r, x[3:6], x[10:13], x[13], x[14], sc.gains, target, model)
        return law, mixer.allocate(x[13], law.torque)

    def deriv(t: float, x: np.ndarray) -> tuple[np.ndarray, Allocation]:
        law, alloc = wrench(t, x)
        d = plant.derivative(t, x[:13], alloc.thrust, alloc.torque)
        return np.concatenate((d, [x[14], law.f])), alloc

    x = np.concatenate((sc.initial.as_vector(), [model.mass * model.gravity, 0.0]))
    dt = sc.sim.dt
    n_steps = int(round(duration / dt))
    log_every = max(1, int(round(1.0 / (sc.sim.log_rate_hz * dt))))
    t = 0.0
    for k in range(n_steps + 1):
        k1, alloc = deriv(t, x)
        state = PlantState.from_vector(x[:13], t)
        rec.step(state, x[13], x[14], alloc.rotor_thrusts, alloc.saturated)
        if k % log_every == 0:
            rec.row(state, x[13], x[14], alloc.rotor_thrusts, alloc.saturated)
            if progress is not None:
                progress(t / duration)
        if k == n_steps:
            break
        k2, _ = deriv(t + 0.5 * dt, x + 0.5 * dt * k1)
        k3, _ = deriv(t + 0.5 * dt, x + 0.5 * dt * k2)
        k4, _ = deriv(t + dt, x + dt * k3)
        x = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        x[6:10] /= np.linalg.norm(x[6:10])
        t = (k + 1) * dt
    return _result(sc, rec)


def _run_sampled(
    sc: Scenario,
    duration: float,
    features: FeatureSource,
    state_source: StateSource,
    progress: Callable[[float], None] | None,
) -> RunResult:
    plant = X4Plant(sc.vehicle, sc.perturbations)
    mixer = plant.mixer
    target, model = sc.control_target(), sc.model()
    controller = IbvsController(sc.gains, target, model)
    rec = _Recorder(sc, target, model, (mixer.t_min, mixer.t_max))
    dt = sc.sim.dt
    sub = int(round(1.0 / (sc.sim.control_rate_hz * dt)))
    n_ticks = int(round(duration * sc.sim.control_rate_hz))
    log_every = max(1, int(round(sc.sim.control_rate_hz / sc.sim.log_rate_hz)))
    frame_period = 0.0 if sc.sensing.camera_rate_hz == 0.0 else 1.0 / sc.sensing.camera_rate_hz
    latency = getattr(getattr(features, "camera", None), "exposure_latency_s", 0.0)
    next_frame = 0.0
    held: LineFeatures | FeaturesLost | None = None
    pending: list[tuple[float, LineFeatures | FeaturesLost]] = []  # (delivery time, result)
    state = sc.initial.copy()
    for k in range(n_ticks + 1):
        t = k / sc.sim.control_rate_hz
        state.time = t
        if frame_period == 0.0 or t >= next_frame - 1e-9:
            pending.append((t + latency, features.measure(t, state.position, state.rotation)))
            next_frame += frame_period
        while pending and pending[0][0] <= t + 1e-9:
            held = pending.pop(0)[1]
        estimate = state_source.estimate(state, controller.thrust)
        out = controller.update(estimate, held)
        alloc = mixer.allocate(out.thrust, out.torque)
        rec.step(state, out.thrust, out.thrust_rate, alloc.rotor_thrusts, alloc.saturated)
        if k % log_every == 0:
            rec.row(state, out.thrust, out.thrust_rate, alloc.rotor_thrusts, alloc.saturated)
            if progress is not None:
                progress(t / duration)
        if k == n_ticks:
            break
        state = plant.advance(state, dt, sub, alloc.thrust, alloc.torque)
    return _result(sc, rec)


def _result(sc: Scenario, rec: _Recorder) -> RunResult:
    return RunResult(
        scenario=sc,
        log=np.array(rec.rows),
        rotor_min=rec.rotor_min,
        rotor_max=rec.rotor_max,
        lyapunov_monotone=rec.worst_increase <= 1e-12,
        lyapunov_worst_increase=rec.worst_increase,
        steps=rec.steps,
        saturated_steps=rec.saturated_steps,
        rotors_within_limits=rec.within,
    )


def summarize(result: RunResult) -> dict:
    """The figures of ``summary.json``."""
    log = result.log
    t = result.column("t")
    d1 = result.column("delta1_norm")
    threshold = 0.01 * d1[0]
    above = np.nonzero(d1 > threshold)[0]
    if above.size == 0:
        t_conv = 0.0
    elif above[-1] + 1 < len(t):
        t_conv = float(t[above[-1] + 1])
    else:
        t_conv = None
    last = log[t >= t[-1] * 2.0 / 3.0]
    names = ("x", "y", "z", "vx", "vy", "vz", "roll", "pitch", "yaw", "v_forward", "delta1_norm")
    idx = {n: result.column(n) for n in names}
    steady = {n: float(np.mean(idx[n][t >= t[-1] * 2.0 / 3.0])) for n in names}
    goal = result.scenario.goal_position
    across = result.scenario.target.across
    return {
        "scenario": result.scenario.name,
        "duration_s": float(t[-1]),
        "delta1_initial": float(d1[0]),
        "delta1_final": float(d1[-1]),
        "convergence_time_s": t_conv,
        "convergence_criterion": "|delta1| stays below 1 % of its initial value from this time on",
        "final_state": dict(zip(("t", *LOG_COLUMNS[1:10]), map(float, log[-1, :10]), strict=True)),
        "steady_state_window_s": [float(last[0, 0]), float(t[-1])],
        "steady_state_mean": steady,
        "steady_state_lateral_offset_m": float(np.mean((last[:, 1:4] - goal) @ across)),
        "steady_state_height_error_m": float(np.mean(last[:, 3] - goal[2])),
        "rotor_thrust_min_N": result.rotor_min,
        "rotor_thrust_max_N": result.rotor_max,
        "rotor_limits": [result.scenario.vehicle.rotor_thrust_min, result.scenario.vehicle.rotor_thrust_max],
        "rotors_within_limits": result.rotors_within_limits,
        "saturated_steps": result.saturated_steps,
        "steps": result.steps,
        "lyapunov_initial": float(result.column("lyapunov")[0]),
        "lyapunov_final": float(result.column("lyapunov")[-1]),
        "lyapunov_monotone": result.lyapunov_monotone,
        "lyapunov_worst_increase": result.lyapunov_worst_increase,
    }


__all__ = [
    "LOG_COLUMNS",
    "ExactFeatures",
    "FeatureSource",
    "RunResult",
    "StateSource",
    "TruthWithAttitudeNoise",
    "run_scenario",
    "summarize",
]
