"""Position hold used by the offboard app outside the servo phase (take-off to the start pose, and
holding while the vehicle switches out of OFFBOARD). Pure: no I/O, no clock.

It produces the controllers' :class:`offboard.core.control.ControllerOutput` (thrust ``T``, body-rate demand
``rates``, angular acceleration ``tau``, torque ``Gamma``; it sets ``T`` directly, so ``dT/dt`` and ``f`` are 0), so
the same setpoint conversion serves all:

- acceleration demand, NED: ``a = kp clip(p* - p, e_max) - kd v + a_i``, its norm clipped to ``a_max``, with
  ``a_i = ki integral(z* - z) dt`` the height's integral action (a thrust the hover throttle does not give:
  a wrong hover-throttle parameter, a heavier vehicle), ``|a_i| <= max_integral`` and integrated only while the
  height error is within ``max_error`` and the thrust is not clipped (anti-windup); vertical PID, stable for
  ``ki < kp kd`` (Routh on ``s^3 + kd s^2 + kp s + ki``);
- thrust vector: ``m (g e3 - a)`` (thrust acts along ``-R e3``), its tilt from the vertical clipped to
  ``max_tilt``; ``T`` is its projection on the current thrust axis ``R e3``;
- desired attitude ``R_d``: body z along the thrust vector, body x toward the yaw ``psi*``;
- attitude error ``e_R = vee(R_d^T R - R^T R_d) / 2`` (Lee et al.), rate demand ``w_d = -k_att e_R``;
- ``rates = w_d``, ``tau = k_rate (w_d - w)`` and ``Gamma = I tau + w x I w``.

With ``k_rate = 1 / rate_lead_time`` the torque law's conversion ``w + tau T_lead`` of ``tau`` would give ``w_d``
too; the rates setpoint is ``w_d`` itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from offboard.core.control import E3, ControllerOutput, torque_from_tau
from offboard.core.geometry import cross, vee

MAX_INTEGRATION_STEP = 0.1  # s: a longer gap between two updates (the hold did not run meanwhile) is not integrated


@dataclass(frozen=True)
class HoldGains:
    kp: float = 1.2  # 1/s^2
    kd: float = 1.8  # 1/s
    k_att: float = 5.0  # 1/s
    k_rate: float = 20.0  # 1/s
    max_error: float = 2.0  # m (limits the approach speed to ~kp/kd * max_error)
    max_accel: float = 3.0  # m/s^2
    max_tilt: float = 0.4  # rad
    ki: float = 0.0  # 1/s^3: integral action on the height error (0 = off); needs ki < kp kd
    max_integral: float = 2.0  # m/s^2: anti-windup, the largest acceleration the integral may stand for

    def __post_init__(self) -> None:
        for name in ("kp", "kd", "k_att", "k_rate", "max_error", "max_accel", "max_tilt", "max_integral"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} = {getattr(self, name)!r}: must be > 0")
        if not 0.0 <= self.ki < self.kp * self.kd:
            raise ValueError(f"ki = {self.ki!r}: must be >= 0 and < kp kd = {self.kp * self.kd:g} (Routh)")


def desired_rotation(thrust_dir: np.ndarray, yaw: float) -> np.ndarray:
    """Body z along ``thrust_dir`` (unit, NED, pointing *down* at hover), body x toward ``yaw``."""
    b3 = thrust_dir / np.linalg.norm(thrust_dir)
    b1c = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    b2 = cross(b3, b1c)
    n = np.linalg.norm(b2)
    if n < 1e-6:  # thrust horizontal along the heading: pick any
        b2 = cross(b3, np.array([0.0, 1.0, 0.0]))
        n = np.linalg.norm(b2)
    b2 /= n
    b1 = cross(b2, b3)
    return np.column_stack((b1, b2, b3))


class PoseHold:
    def __init__(self, mass: float, gravity: float, inertia: np.ndarray, gains: HoldGains | None = None) -> None:
        self.mass, self.gravity = mass, gravity
        self.inertia = np.asarray(inertia, dtype=float)
        self.gains = gains or HoldGains()
        self.reset()

    def reset(self) -> None:
        """Forget the height integral (the vehicle is on the ground, or a new flight)."""
        self.integral = 0.0  # m/s^2, NED z: the height's integral action
        self._t: float | None = None

    def update(
        self,
        t: float,
        position: np.ndarray,
        velocity_ned: np.ndarray,
        rotation: np.ndarray,
        omega: np.ndarray,
        target: np.ndarray,
        yaw: float,
        status: str = "takeoff",
    ) -> ControllerOutput:
        g = self.gains
        err = np.asarray(target, dtype=float) - position
        n = float(np.linalg.norm(err))
        near = n <= g.max_error
        if not near:
            err = err * (g.max_error / n)
        acc = g.kp * err - g.kd * np.asarray(velocity_ned, dtype=float)
        acc[2] += self.integral
        n = float(np.linalg.norm(acc))
        clipped = n > g.max_accel
        if clipped:
            acc = acc * (g.max_accel / n)
        f = self.gravity * E3 - acc  # specific thrust, along R e3
        if f[2] < 0.2 * self.gravity:  # never ask to push down
            f[2], clipped = 0.2 * self.gravity, True
        dt = 0.0 if self._t is None else t - self._t
        self._t = t
        if g.ki > 0.0 and near and not clipped and 0.0 < dt <= MAX_INTEGRATION_STEP:
            self.integral = min(max(self.integral + g.ki * err[2] * dt, -g.max_integral), g.max_integral)
        horiz = float(np.hypot(f[0], f[1]))
        limit = f[2] * np.tan(g.max_tilt)
        if horiz > limit:
            f[:2] *= limit / horiz
        thrust = self.mass * float(f @ (rotation @ E3))
        r_d = desired_rotation(f, yaw)
        e_r = 0.5 * vee(r_d.T @ rotation - rotation.T @ r_d)
        w_d = -g.k_att * e_r
        tau = g.k_rate * (w_d - omega)
        torque = torque_from_tau(tau, omega, self.inertia)
        return ControllerOutput(t, max(thrust, 0.0), 0.0, 0.0, tau, torque, status, rates=w_d)
