"""``EkfTelemetryEstimator``: the EKF behind the offboard app's estimator interface
(:class:`offboard.core.estimate.Estimator`: ``handle`` / ``estimate``).

The app hands every decoded telemetry sample to ``estimator.handle(sample)`` and asks ``estimator.estimate()``
at each control step. By sample type:

- :class:`ImuSample` (HIGHRES_IMU): prediction;
- :class:`OdometrySample` (ODOMETRY): attitude + body-velocity measurements - the body velocity only while
  no NED velocity has arrived: PX4's ODOMETRY and LOCAL_POSITION_NED carry the same EKF2 velocity (the
  built-in sim's the same sensor sample), so fusing both would count one measurement twice;
- :class:`AttitudeSample` (ATTITUDE_QUATERNION): an attitude measurement;
- :class:`PositionSample` (LOCAL_POSITION_NED): a NED velocity measurement (position is passed through).

The filter starts at the first attitude sample (velocity from the newest velocity sample if any, else 0 with a
wide 1-sigma). ``estimate()`` is the state at the newest sample time the filter has accepted.
"""

from __future__ import annotations

import numpy as np

from estimator.config import EstimatorConfig
from estimator.ekf import ErrorStateEkf, StateEstimate
from offboard.core.estimate import (
    AttitudeSample,
    EstimatorDescription,
    ImuSample,
    OdometrySample,
    PositionSample,
    Sample,
)

UNKNOWN_VELOCITY_SIGMA = 2.0  # m/s, initial 1-sigma when no velocity has been received before alignment


class EkfTelemetryEstimator:
    def __init__(self, config: EstimatorConfig | None = None) -> None:
        self.config = config or EstimatorConfig()
        self.ekf = ErrorStateEkf(self.config)
        self._t = -np.inf
        self._vel_ned: np.ndarray | None = None
        self._position: np.ndarray | None = None
        self.duplicate_velocity = 0  # ODOMETRY body velocities not fused (a LOCAL_POSITION_NED velocity came)

    def describe(self) -> EstimatorDescription:
        return EstimatorDescription("ekf", self.config)

    def _stamp(self, t: float, used: bool | str) -> None:
        if used is True or used in ("accept", "pending", "reject", "reset"):
            self._t = max(self._t, float(t))

    def _start(self, t: float, q: np.ndarray) -> None:
        cfg = self.config
        sig_v = cfg.init_velocity_sigma if self._vel_ned is not None else UNKNOWN_VELOCITY_SIGMA
        sig = np.concatenate(
            (
                np.full(3, cfg.init_attitude_sigma),
                np.full(3, sig_v),
                np.full(3, cfg.init_gyro_bias_sigma),
                np.full(3, cfg.init_accel_bias_sigma if cfg.estimate_accel_bias else 1e-6),
            )
        )
        v0 = self._vel_ned if self._vel_ned is not None else np.zeros(3)
        self.ekf.initialize(t, q, v0, covariance=np.diag(sig**2))
        self._t = float(t)

    def handle(self, sample: Sample) -> None:
        t = float(sample.t)
        if isinstance(sample, ImuSample):
            if self.ekf.initialized:
                self._stamp(t, self.ekf.push_imu(t, sample.gyro, sample.accel))
        elif isinstance(sample, (AttitudeSample, OdometrySample)):
            q = np.asarray(sample.q, dtype=float)
            if isinstance(sample, OdometrySample):
                self._position = np.asarray(sample.position, dtype=float)
            if not self.ekf.initialized:
                if not np.all(np.isfinite(q)) or np.linalg.norm(q) < 0.5:
                    return
                self._start(t, q)
            self._stamp(t, self.ekf.push_attitude(t, q))
            if isinstance(sample, OdometrySample):
                if self._vel_ned is None:
                    self._stamp(t, self.ekf.push_velocity_body(t, sample.velocity_body))
                else:
                    self.duplicate_velocity += 1
        elif isinstance(sample, PositionSample):
            self._position = np.asarray(sample.position, dtype=float)
            self._vel_ned = np.asarray(sample.velocity, dtype=float)
            if self.ekf.initialized:
                self._stamp(t, self.ekf.push_velocity_ned(t, sample.velocity))

    def estimate(self) -> StateEstimate | None:
        """The estimate at the newest accepted sample time (None before the first attitude sample). An
        :class:`offboard.core.estimate.Estimate` (``position`` passed through from the telemetry), plus
        ``covariance``, ``degraded`` and ``missing``."""
        if not self.ekf.initialized:
            return None
        return self.ekf.estimate(max(self._t, self.ekf.t), position=self._position)
