"""Offline evaluation of the estimator: a representative X4 flight (truth), sensors, filter, error statistics.

The flight is the paper's vehicle (m = 0.6 kg, I = diag(0.4, 0.4, 0.6), g = 10, d = 0.25, kappa = 0.01) with
the Section IV plant perturbations (drag (72), torque surge (71)) flown by a simple velocity + attitude
controller on *truth* (the estimator is evaluated open loop: the same truth trajectory for every Monte-Carlo
run, new sensor noise each run). The commanded velocity is the paper's 0.5 m/s forward plus slow lateral,
vertical and yaw oscillations, so that attitude, accelerometer bias and yaw all get excited. Used by
``tests/test_ekf.py`` and ``benchmarks/bench_ekf.py``. Pure: no I/O, no clock.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from estimator.config import EstimatorConfig
from estimator.ekf import ErrorStateEkf, StateEstimate
from estimator.models import E3, NominalState, attitude_residual, quat_times_exp, state_error
from offboard.core.geometry import vee
from offboard.core.vehicle import Perturbations, PlantState, VehicleParams, drag_force
from sim_bridge.harness.ekf_source import EkfStateSource
from sim_bridge.plant import X4Plant
from sim_bridge.sensors import Sample, SensorConfig, SensorSuite

PAPER_VEHICLE = VehicleParams(0.6, np.diag([0.4, 0.4, 0.6]), 10.0, 0.25, 0.01)
PAPER_PERTURBATIONS = Perturbations(drag=np.array([0.3, 0.3, 0.5]), torque_surge_amplitude=0.05)


@dataclass(frozen=True)
class Flight:
    t: np.ndarray  # (K,)
    quaternion: np.ndarray  # (K, 4)
    velocity_ned: np.ndarray  # (K, 3)
    velocity_body: np.ndarray  # (K, 3)
    omega: np.ndarray  # (K, 3)
    specific_force: np.ndarray  # (K, 3) body, what an ideal accelerometer reads
    thrust: np.ndarray  # (K,)
    states: tuple[PlantState, ...]


def _velocity_command(t: float) -> tuple[np.ndarray, float]:
    v = np.array([0.5 + 0.3 * np.sin(0.5 * t), 0.4 * np.sin(0.7 * t), 0.2 * np.sin(0.9 * t)])
    return v, 0.3 * np.sin(0.3 * t)


def _control(
    rotation: np.ndarray, velocity_body: np.ndarray, omega: np.ndarray, t: float, p: VehicleParams
) -> tuple[float, np.ndarray]:
    """Velocity loop -> thrust direction + yaw -> attitude PD (natural frequency 6 rad/s): (T, torque)."""
    v_des, yaw = _velocity_command(t)
    r = rotation
    a_des = 1.5 * (v_des - r @ velocity_body)
    f_ned = p.mass * (a_des - p.gravity * E3)  # = -T R e3
    b3 = -f_ned / np.linalg.norm(f_ned)
    b1c = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    b2 = np.cross(b3, b1c)
    b2 /= np.linalg.norm(b2)
    r_des = np.column_stack((np.cross(b2, b3), b2, b3))
    thrust = float(-f_ned @ (r @ E3))
    e_r = 0.5 * vee(r_des.T @ r - r.T @ r_des)
    inertia = p.inertia
    wn = 6.0
    torque = -inertia @ (wn * wn * e_r + 2.0 * 0.8 * wn * omega) + np.cross(omega, inertia @ omega)
    return thrust, torque


def representative_flight(duration: float = 8.0, rate: float = 250.0, perturbed: bool = True) -> Flight:
    p = PAPER_VEHICLE
    pert = PAPER_PERTURBATIONS if perturbed else Perturbations()
    plant = X4Plant(p, pert)
    dt = 1.0 / rate
    s = PlantState(np.array([5.0, 2.5, -4.0]), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), 0.0)
    n = int(round(duration * rate)) + 1
    states, thrusts, forces = [], [], []
    for _ in range(n):
        thrust, torque = _control(s.rotation, s.velocity, s.omega, s.time, p)
        force = -thrust * E3
        if pert.drag is not None:
            force = force + drag_force(s.velocity, pert.drag)
        states.append(s)
        thrusts.append(thrust)
        forces.append(force / p.mass)
        s = plant.step_wrench(s, dt, thrust, torque)
    return Flight(
        t=np.array([x.time for x in states]),
        quaternion=np.array([x.quaternion for x in states]),
        velocity_ned=np.array([x.velocity_ned for x in states]),
        velocity_body=np.array([x.velocity for x in states]),
        omega=np.array([x.omega for x in states]),
        specific_force=np.array(forces),
        thrust=np.array(thrusts),
        states=tuple(states),
    )


def closed_loop_flight(
    source: EkfStateSource, duration: float = 6.0, rate: float = 250.0, perturbed: bool = True
) -> tuple[list[PlantState], list[StateEstimate]]:
    """The same flight with ``source`` *in the loop*: the controller sees ``source.update(truth, thrust)`` instead of
    the truth. Returns (truth states, estimates)."""
    p = PAPER_VEHICLE
    plant = X4Plant(p, PAPER_PERTURBATIONS if perturbed else Perturbations())
    dt = 1.0 / rate
    s = PlantState(np.array([5.0, 2.5, -4.0]), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), 0.0)
    est = source.reset(s)
    thrust = p.mass * p.gravity
    states, estimates = [], []
    for i in range(int(round(duration * rate)) + 1):
        if i:
            est = source.update(s, thrust)
        thrust, torque = _control(est.rotation, est.velocity, est.omega, s.time, p)
        states.append(s)
        estimates.append(est)
        s = plant.step_wrench(s, dt, thrust, torque)
    return states, estimates


# A fault hook rewrites the delivered sample stream: (time index, list of samples) -> list of samples.
Fault = Callable[[float, list[Sample]], list[Sample]]


@dataclass
class RunResult:
    t: np.ndarray  # (K,)
    err: np.ndarray  # (K, 12) true boxminus estimate, filter error coordinates
    nees: np.ndarray  # (K,) 12-dof
    nees_av: np.ndarray  # (K,) 6-dof (attitude, velocity)
    sigma: np.ndarray  # (K, 12) filter 1-sigma
    raw_att_err: np.ndarray  # (M,) rad, angle of each raw attitude measurement's error
    raw_vel_err: np.ndarray  # (N, 3) m/s, raw velocity measurement errors
    omega_err: np.ndarray  # (K, 3) estimate - truth
    raw_gyro_err: np.ndarray  # (K, 3) raw gyro - truth
    finite: bool
    degraded: list[tuple[str, ...]]  # (K,) tuples of degraded states at the evaluated samples
    missing: list[tuple[str, ...]]  # (K,) tuples of missing sources at the evaluated samples
    p_min_eig: np.ndarray  # (K,) smallest eigenvalue of the filter's P (at the newest step)
    p_asym: np.ndarray  # (K,) max |P - P^T|
    nis: dict[str, np.ndarray]
    counters: dict[str, int]
    ekf: ErrorStateEkf


def run_filter(
    flight: Flight,
    sensor_cfg: SensorConfig | None = None,
    est_cfg: EstimatorConfig | None = None,
    seed: int = 0,
    fault: Fault | None = None,
    every: int = 1,
    clock: Callable[[float], float] | None = None,
) -> RunResult:
    """One Monte-Carlo run: fresh sensor noise from ``seed``, alignment drawn from the filter's P0.

    Errors, NEES and sigmas are evaluated at every ``every``-th truth sample (rows of the other samples
    stay zero and are dropped from the result). ``fault(t, samples)`` may rewrite the delivered samples;
    ``clock(t)`` maps truth time to the vehicle time at which the estimate is queried (clock faults)."""
    sensor_cfg = sensor_cfg or SensorConfig()
    est_cfg = est_cfg or EstimatorConfig(gravity=PAPER_VEHICLE.gravity)
    rng = np.random.default_rng([seed, 0])
    suite = SensorSuite(sensor_cfg, rng)
    align = np.random.default_rng([seed, 1])
    ekf = ErrorStateEkf(est_cfg, record_nis=True)
    q0 = quat_times_exp(flight.quaternion[0], est_cfg.init_attitude_sigma * align.standard_normal(3))
    v0 = flight.velocity_ned[0] + est_cfg.init_velocity_sigma * align.standard_normal(3)
    ekf.initialize(float(flight.t[0]), q0, v0)
    k = len(flight.t)
    err = np.zeros((k, 12))
    nees = np.zeros(k)
    nees_av = np.zeros(k)
    sigma = np.zeros((k, 12))
    om_err = np.zeros((k, 3))
    gy_err = np.zeros((k, 3))
    raw_att, raw_vel, degraded, missing = [], [], [], []
    p_min_eig, p_asym = np.zeros(k), np.zeros(k)
    finite = True
    for i in range(k):
        t = float(flight.t[i])
        samples = suite.step(t, flight.quaternion[i], flight.omega[i], flight.velocity_ned[i], flight.specific_force[i])
        if fault is not None:
            samples = fault(t, samples)
        for s in samples:
            if s.kind == "imu":
                ekf.push_imu(s.t, s.gyro, s.accel)
                j = int(round((s.t - flight.t[0]) / (flight.t[1] - flight.t[0])))
                if 0 <= j < k and abs(flight.t[j] - s.t) < 1e-9:
                    gy_err[j] = s.gyro - flight.omega[j]
            elif s.kind == "attitude":
                ekf.push_attitude(s.t, s.quaternion)
                j = int(np.argmin(np.abs(flight.t - s.t)))
                if abs(flight.t[j] - s.t) < 1e-9 and np.all(np.isfinite(s.quaternion)):
                    raw_att.append(np.linalg.norm(attitude_residual(s.quaternion, flight.quaternion[j])))
            else:
                ekf.push_velocity_ned(s.t, s.velocity_ned)
                j = int(np.argmin(np.abs(flight.t - s.t)))
                if abs(flight.t[j] - s.t) < 1e-9 and np.all(np.isfinite(s.velocity_ned)):
                    raw_vel.append(s.velocity_ned - flight.velocity_ned[j])
        if i % every:
            continue
        t_query = clock(t) if clock is not None else t
        est = ekf.estimate(t_query)
        truth = NominalState(flight.quaternion[i], flight.velocity_ned[i], suite.imu.gyro_bias, suite.imu.accel_bias)
        e = state_error(truth, _nominal(est))
        p = ekf.extrapolate(t_query)[2]
        err[i] = e
        sigma[i] = np.sqrt(np.clip(np.diag(p), 0.0, None))
        finite = finite and bool(np.all(np.isfinite(e)) and np.all(np.isfinite(p)))
        if finite:
            nees[i] = float(e @ np.linalg.solve(p, e))
            nees_av[i] = float(e[0:6] @ np.linalg.solve(p[0:6, 0:6], e[0:6]))
        om_err[i] = est.omega - flight.omega[i]
        degraded.append(est.degraded)
        missing.append(est.missing)
        p_min_eig[i] = float(np.linalg.eigvalsh(ekf.P)[0]) if finite else np.nan
        p_asym[i] = float(np.max(np.abs(ekf.P - ekf.P.T)))
    sel = slice(0, k, every)
    err, nees, nees_av, sigma, om_err = err[sel], nees[sel], nees_av[sel], sigma[sel], om_err[sel]
    p_min_eig, p_asym = p_min_eig[sel], p_asym[sel]
    return RunResult(
        t=flight.t[sel], err=err, nees=nees, nees_av=nees_av, sigma=sigma,
        raw_att_err=np.array(raw_att), raw_vel_err=np.array(raw_vel).reshape(-1, 3),
        omega_err=om_err, raw_gyro_err=gy_err, finite=finite, degraded=degraded, missing=missing,
        p_min_eig=p_min_eig, p_asym=p_asym,
        nis={kk: np.array(vv) for kk, vv in ekf.nis.items()}, counters=dict(ekf.counters), ekf=ekf,
    )  # fmt: skip


def _nominal(est: StateEstimate) -> NominalState:
    """The nominal state an estimate reports."""
    return NominalState(est.quaternion, est.velocity_ned, est.gyro_bias, est.accel_bias)


class NeesRecorder:
    """A ``StateSource`` for ``sim_bridge.harness.inprocess.run_scenario``: EkfStateSource, plus NEES against truth."""

    def __init__(self, src: EkfStateSource) -> None:
        self.src = src
        src.ekf.record_nis = True
        self.nees: list[float] = []
        self.att: list[float] = []
        self.vel: list[float] = []

    def estimate(self, truth: PlantState, applied_thrust: float) -> StateEstimate:
        est = self.src.update(truth, applied_thrust)
        assert self.src.sensors is not None  # update() has reset the source
        imu = self.src.sensors.imu
        true_x = NominalState(truth.quaternion, truth.velocity_ned, imu.gyro_bias, imu.accel_bias)
        e = state_error(true_x, _nominal(est))
        p = self.src.ekf.extrapolate(truth.time)[2]
        self.nees.append(float(e @ np.linalg.solve(p, e)))
        self.att.append(float(np.linalg.norm(e[0:3])))
        self.vel.append(float(np.linalg.norm(e[3:6])))
        return est
