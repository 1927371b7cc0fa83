"""Position hold used by the offboard app outside the servo phase (take-off to the start pose, and
holding while the vehicle switches out of OFFBOARD). Pure: no I/O, no clock.

It produces the IBVS controller's :class:`offboard.core.control.ControllerOutput` (thrust ``T``, angular
acceleration ``tau``, torque ``Gamma``; it sets ``T`` directly, so ``dT/dt`` and ``f`` are 0), so the same
setpoint conversion serves both:

- acceleration demand, NED: ``a = kp clip(p* - p, e_max) - kd v``, its norm clipped to ``a_max``;
- thrust vector: ``m (g e3 - a)`` (thrust acts along ``-R e3``), its tilt from the vertical clipped to
  ``max_tilt``; ``T`` is its projection on the current thrust axis ``R e3``;
- desired attitude ``R_d``: body z along the thrust vector, body x toward the yaw ``psi*``;
- attitude error ``e_R = vee(R_d^T R - R^T R_d) / 2`` (Lee et al.), rate demand ``w_d = -k_att e_R``;
- ``tau = k_rate (w_d - w)`` and ``Gamma = I tau + w x I w``.

With ``k_rate = 1 / rate_lead_time`` the ``rates`` setpoint ``w + tau T_lead`` is exactly ``w_d``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from offboard.core.control import E3, ControllerOutput, torque_from_tau
from offboard.core.geometry import cross, vee


@dataclass(frozen=True)
class HoldGains:
    kp: float = 1.2  # 1/s^2
    kd: float = 1.8  # 1/s
    k_att: float = 5.0  # 1/s
    k_rate: float = 20.0  # 1/s
    max_error: float = 2.0  # m (limits the approach speed to ~kp/kd * max_error)
    max_accel: float = 3.0  # m/s^2
    max_tilt: float = 0.4  # rad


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
        if n > g.max_error:
            err = err * (g.max_error / n)
        acc = g.kp * err - g.kd * np.asarray(velocity_ned, dtype=float)
        n = float(np.linalg.norm(acc))
        if n > g.max_accel:
            acc = acc * (g.max_accel / n)
        f = self.gravity * E3 - acc  # specific thrust, along R e3
        f[2] = max(f[2], 0.2 * self.gravity)  # never ask to push down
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
        return ControllerOutput(t, max(thrust, 0.0), 0.0, 0.0, tau, torque, status)
