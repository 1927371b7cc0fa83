"""``EkfStateSource``: sensor models + EKF behind the one call a closed-loop runner makes per control step.

The runner hands over the *true* plant state (and the collective thrust acting on it); this class samples
the simulated IMU, attitude and velocity sensors from it at their own rates (``sim_bridge.sensors``), delivers
them after their latencies to :class:`estimator.ekf.ErrorStateEkf`, and returns the filter's estimate at the
state's time. Nothing here reads a clock: time is ``true_state.time``.

The accelerometer needs the specific force ``a = (F - m g R^T e3) / m``. With ``vehicle`` given (the plant's
``VehicleParams``; and ``drag`` the plant's drag coefficients if drag is on) it is exact:
``a = (-T e3 + drag(V)) / m``. Without it, ``a`` is taken from the change of the true NED velocity between
two calls, ``R^T ((v_k - v_{k-1}) / dt - g e3)`` (first order; the thrust argument is then unused).
"""

from __future__ import annotations

import numpy as np

from estimator.config import EstimatorConfig
from estimator.ekf import ErrorStateEkf, StateEstimate
from estimator.models import E3, quat_times_exp
from offboard.core.vehicle import PlantState, VehicleParams, drag_force
from sim_bridge.sensors import SensorConfig, SensorSuite


class EkfStateSource:
    """Truth in, estimate out: ``reset(state)`` once, then ``update(state, thrust)`` at every control step."""

    def __init__(
        self,
        sensor_config: SensorConfig | None = None,
        estimator_config: EstimatorConfig | None = None,
        seed: int = 0,
        *,
        vehicle: VehicleParams | None = None,
        drag: np.ndarray | None = None,
    ) -> None:
        self.sensor_config = sensor_config or SensorConfig()
        self.estimator_config = estimator_config or EstimatorConfig()
        if vehicle is not None and abs(vehicle.gravity - self.estimator_config.gravity) > 1e-9:
            raise ValueError(
                f"estimator gravity {self.estimator_config.gravity} != vehicle gravity {vehicle.gravity}: "
                "set [estimator] gravity to the plant's g"
            )
        self.seed = int(seed)
        self.vehicle = vehicle
        self.drag = None if drag is None else np.asarray(drag, dtype=float)
        self.sensors: SensorSuite | None = None
        self.ekf = ErrorStateEkf(self.estimator_config)
        self._prev: tuple[float, np.ndarray] | None = None
        self.last: StateEstimate | None = None

    def reset(self, true_state: PlantState) -> StateEstimate:
        """Restart sensors (same seed: same noise) and the filter from an alignment drawn around the truth
        with the filter's own initial sigmas (so the initial covariance is honest)."""
        cfg = self.estimator_config
        self.sensors = SensorSuite(self.sensor_config, np.random.default_rng([self.seed, 0]))
        align = np.random.default_rng([self.seed, 1])
        q0 = quat_times_exp(true_state.quaternion, cfg.init_attitude_sigma * align.standard_normal(3))
        v0 = true_state.velocity_ned + cfg.init_velocity_sigma * align.standard_normal(3)
        self.ekf.initialize(true_state.time, q0, v0)
        self._prev = None
        self.last = self.ekf.estimate(true_state.time)
        return self.last

    def specific_force(self, state: PlantState, thrust: float) -> np.ndarray:
        r = state.rotation
        if self.vehicle is not None:
            force = -float(thrust) * E3
            if self.drag is not None:
                force = force + drag_force(state.velocity, self.drag)
            return force / self.vehicle.mass
        v_ned = r @ state.velocity
        g = self.estimator_config.gravity
        if self._prev is None or state.time <= self._prev[0]:
            accel_ned = np.zeros(3)
        else:
            accel_ned = (v_ned - self._prev[1]) / (state.time - self._prev[0])
        return r.T @ (accel_ned - g * E3)

    def update(self, true_state: PlantState, applied_thrust: float) -> StateEstimate:
        """Sample the sensors at ``true_state.time``, feed the filter, return the estimate at that time."""
        if self.sensors is None:
            self.reset(true_state)
        assert self.sensors is not None
        r = true_state.rotation
        v_ned = r @ true_state.velocity
        f = self.specific_force(true_state, applied_thrust)
        self._prev = (true_state.time, v_ned)
        for s in self.sensors.step(true_state.time, true_state.quaternion, true_state.omega, v_ned, f):
            if s.kind == "imu":
                self.ekf.push_imu(s.t, s.gyro, s.accel)
            elif s.kind == "attitude":
                self.ekf.push_attitude(s.t, s.quaternion)
            else:
                self.ekf.push_velocity_ned(s.t, s.velocity_ned)
        self.last = self.ekf.estimate(true_state.time)
        return self.last

    def estimate(self, truth: PlantState, applied_thrust: float) -> StateEstimate:
        """Same as :meth:`update` (the ``sim_bridge.harness.inprocess.StateSource`` protocol's name); a
        :class:`StateEstimate` is an ``offboard.core.control.StateInput``."""
        return self.update(truth, applied_thrust)

    @property
    def counters(self) -> dict[str, int]:
        return dict(self.ekf.counters)
