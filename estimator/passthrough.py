"""``TelemetryEstimator``: the autopilot's own estimate passed through, the app's default estimator."""

from __future__ import annotations

import numpy as np

from offboard.core.estimate import (
    AttitudeSample,
    EstimatorDescription,
    ImuSample,
    OdometrySample,
    PositionSample,
    Sample,
    VehicleState,
)
from offboard.core.geometry import quat_to_rot


class TelemetryEstimator:
    """Pass-through: the autopilot's attitude, rates and velocity as they arrive (no filtering)."""

    def __init__(self) -> None:
        self._att: AttitudeSample | None = None
        self._gyro: ImuSample | None = None
        self._vel_ned: np.ndarray | None = None
        self._vel_body: tuple[float, np.ndarray] | None = None
        self._pos: np.ndarray | None = None

    def describe(self) -> EstimatorDescription:
        return EstimatorDescription("telemetry")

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
