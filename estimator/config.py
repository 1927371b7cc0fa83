"""The ``[estimator]`` table: noise model, initial uncertainty, timing and fault-handling limits of the EKF.

The noise defaults match the default sensor models in ``sim_bridge/sensors.py`` (Bosch BMI088 IMU, as on
the Crazyflie 2.1 and many small flight controllers; see ``configs/sensors.toml`` for the figures), so that a
default filter is *consistent* with the default simulated sensors. On real telemetry, set them from the
vehicle's IMU datasheet and the autopilot's reported estimator accuracy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from offboard.core.config import Fields


def _gammainc_lower_regularized(a: float, x: float) -> float:
    """``P(a, x)`` by its power series (fine for the small ``a`` and moderate ``x`` used for gates)."""
    if x <= 0.0:
        return 0.0
    term = 1.0 / a
    total = term
    n = 1
    while abs(term) > 1e-15 * abs(total) and n < 10000:
        term *= x / (a + n)
        total += term
        n += 1
    return min(1.0, total * math.exp(-x + a * math.log(x) - math.lgamma(a)))


def chi2_ppf(p: float, dof: int) -> float:
    """Quantile of the chi-square distribution (bisection on the CDF; no scipy at run time)."""
    if not 0.0 < p < 1.0 or dof < 1:
        raise ValueError(f"chi2_ppf: need 0 < p < 1 and dof >= 1, got {p}, {dof}")
    lo, hi = 0.0, max(10.0, 10.0 * dof)
    while _gammainc_lower_regularized(0.5 * dof, 0.5 * hi) < p:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _gammainc_lower_regularized(0.5 * dof, 0.5 * mid) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-10 * hi:
            break
    return 0.5 * (lo + hi)


_POSITIVE = (
    "gravity", "gyro_noise_density", "accel_noise_density", "attitude_noise", "velocity_noise",
    "init_attitude_sigma", "init_velocity_sigma", "max_delay", "imu_gap", "imu_timeout", "max_imu_outage",
    "attitude_timeout", "velocity_timeout", "max_attitude_sigma", "max_velocity_sigma",
)  # fmt: skip
_NON_NEGATIVE = (
    "gyro_bias_random_walk", "accel_bias_random_walk", "init_gyro_bias_sigma", "init_accel_bias_sigma",
    "gap_attitude_walk", "gap_velocity_walk",
)  # fmt: skip


@dataclass(frozen=True)
class EstimatorConfig:
    gravity: float = 9.80665  # m/s^2; must equal the plant's / the world's g
    # IMU noise model (continuous densities, see configs/sensors.toml for their datasheet origin)
    gyro_noise_density: float = 2.443e-4  # rad/s/sqrt(Hz)   (BMI088: 0.014 deg/s/sqrt(Hz))
    accel_noise_density: float = 1.716e-3  # m/s^2/sqrt(Hz)  (BMI088: 175 ug/sqrt(Hz))
    gyro_bias_random_walk: float = 1.0e-4  # rad/s/sqrt(s)
    accel_bias_random_walk: float = 1.0e-3  # m/s^2/sqrt(s)
    estimate_accel_bias: bool = True  # False: b_a frozen at 0 (P block 1e-12, no process noise)
    # measurement noise (1 sigma)
    attitude_noise: float = math.radians(0.5)  # rad per axis (ATTITUDE_QUATERNION; Fig. 8, as paper_perturbed)
    velocity_noise: float = 0.05  # m/s per axis (LOCAL_POSITION_NED vx, vy, vz)
    # initial uncertainty (1 sigma)
    init_attitude_sigma: float = 0.02  # rad
    init_velocity_sigma: float = 0.1  # m/s
    init_gyro_bias_sigma: float = 8.73e-3  # rad/s (0.5 deg/s)
    init_accel_bias_sigma: float = 0.1  # m/s^2 (~10 mg)
    # timing
    max_delay: float = 0.3  # s; measurements older than this (relative to the newest IMU sample) are dropped
    imu_gap: float = 0.02  # s; an IMU interval longer than this is a gap (extra process noise)
    gap_attitude_walk: float = 0.2  # rad/sqrt(s) added over IMU gaps (unknown angular motion)
    gap_velocity_walk: float = 1.0  # m/s/sqrt(s) added over IMU gaps (unknown specific force)
    imu_timeout: float = 0.05  # s without IMU -> 'imu' missing
    max_imu_outage: float = 2.0  # s; longer IMU silence / forward clock jumps re-anchor instead of dead-reckoning
    attitude_timeout: float = 0.25  # s without an attitude measurement -> 'attitude' source missing
    velocity_timeout: float = 0.3  # s without a velocity measurement -> 'velocity' source missing
    # robustness
    gate_probability: float = 0.999  # NIS gate: reject innovations above this chi-square quantile
    gate_reset_count: int = 25  # consecutive rejections of one source before re-acquiring it
    clock_reset_samples: int = 25  # consecutive backwards IMU stamps before accepting a new time base
    max_attitude_sigma: float = 0.05  # rad; larger 1-sigma -> 'attitude' degraded
    max_velocity_sigma: float = 0.5  # m/s; larger 1-sigma -> 'velocity' degraded

    def __post_init__(self) -> None:
        for name in _POSITIVE:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"EstimatorConfig.{name} = {value!r}: must be finite and > 0")
        for name in _NON_NEGATIVE:
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"EstimatorConfig.{name} = {value!r}: must be finite and >= 0")
        if not 0.5 < self.gate_probability < 1.0:
            raise ValueError(f"EstimatorConfig.gate_probability = {self.gate_probability}: must be in (0.5, 1)")
        if self.gate_reset_count < 1 or self.clock_reset_samples < 1:
            raise ValueError("EstimatorConfig.gate_reset_count and clock_reset_samples must be >= 1")

    @property
    def gate3(self) -> float:
        """NIS gate for a 3-dimensional innovation (16.27 at 99.9 %)."""
        return chi2_ppf(self.gate_probability, 3)

    @classmethod
    def from_fields(cls, f: Fields, *, gravity: float | None = None) -> EstimatorConfig:
        """Read ``[estimator]``; ``gravity`` (e.g. the vehicle's g) is the default of the ``gravity`` key."""
        d = cls()
        kw: dict[str, object] = {}
        kw["gravity"] = f.float("gravity", d.gravity if gravity is None else gravity, gt=0.0)
        for name in _POSITIVE[1:]:
            kw[name] = f.float(name, getattr(d, name), gt=0.0)
        for name in _NON_NEGATIVE:
            kw[name] = f.float(name, getattr(d, name), ge=0.0)
        kw["estimate_accel_bias"] = f.bool("estimate_accel_bias", d.estimate_accel_bias)
        kw["gate_probability"] = f.float("gate_probability", d.gate_probability, gt=0.5, lt=1.0)
        kw["gate_reset_count"] = f.int("gate_reset_count", d.gate_reset_count, ge=1)
        kw["clock_reset_samples"] = f.int("clock_reset_samples", d.clock_reset_samples, ge=1)
        if kw["max_delay"] < kw["imu_gap"]:  # type: ignore[operator]
            raise f.error("max_delay", kw["max_delay"], f"must be >= imu_gap = {kw['imu_gap']}")
        if kw["max_imu_outage"] <= kw["imu_timeout"]:  # type: ignore[operator]
            raise f.error("max_imu_outage", kw["max_imu_outage"], f"must be > imu_timeout = {kw['imu_timeout']}")
        f.done()
        return cls(**kw)  # type: ignore[arg-type]
