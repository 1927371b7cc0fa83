"""The X4 plant: rigid body (1)-(4) with the X4 wrench (60)-(61) and the Section IV perturbations.

State: position ``xi`` (NED, m), body velocity ``V`` (FRD, m/s), attitude quaternion ``q`` (w, x, y, z,
body to world) and body rate ``Omega`` (rad/s), stacked as ``x = (xi, V, q, Omega)``. Inputs are the four rotor
thrusts, held constant over a step (zero-order hold). Integration is classical RK4 of :meth:`X4Plant.derivative`
with the quaternion renormalised after every step, so ``R(q)`` is orthonormal to machine precision however long
the run.

Pure: no I/O, no clock; time is an argument.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from offboard.core.geometry import cross, quat_multiply, quat_to_rot
from offboard.core.vehicle import Perturbations, PlantState, VehicleParams, drag_force, torque_surge

E3 = np.array([0.0, 0.0, 1.0])


@dataclass
class X4Plant:
    """Rigid body (1)-(4) driven by rotor thrusts through (60)-(65)."""

    params: VehicleParams
    perturbations: Perturbations = field(default_factory=Perturbations)

    def __post_init__(self) -> None:
        self.mixer = self.params.mixer()
        inertia = self.params.inertia
        if np.any(inertia != np.diag(np.diag(inertia))):
            raise ValueError("the plant takes a diagonal inertia (body axes = principal axes)")
        self._inertia_inv = np.linalg.inv(inertia)

    def derivative(self, t: float, x: np.ndarray, thrust: float, torque: np.ndarray) -> np.ndarray:
        """Time derivative of the stacked state ``x = (xi, V, q, Omega)`` for the wrench ``(T, Gamma)``."""
        p, pert = self.params, self.perturbations
        v, q, omega = x[3:6], x[6:10], x[10:13]
        r = quat_to_rot(q)
        force = -thrust * E3 + p.mass * p.gravity * (r.T @ E3)  # (60): F = -T e3 + m g R^T e3
        if pert.drag is not None:
            force = force + drag_force(v, pert.drag)  # (69) with Delta = D of (72)
        omega_dot = self._inertia_inv @ (torque - cross(omega, p.inertia @ omega))  # (4)
        if pert.torque_surge_amplitude is not None:
            omega_dot = omega_dot + torque_surge(t, pert.torque_surge_amplitude)  # (70)-(71)
        return np.concatenate(
            (
                r @ v,  # (1): dxi/dt = R V
                force / p.mass - cross(omega, v),  # (2): m dV/dt = -m Omega x V + F
                0.5 * quat_multiply(q, np.array([0.0, *omega])),  # (3) as dq/dt = q * (0, Omega) / 2
                omega_dot,
            )
        )

    def _rk4(self, t: float, x: np.ndarray, dt: float, thrust: float, torque: np.ndarray) -> np.ndarray:
        """One classical RK4 step of :meth:`derivative`, then ``q <- q / |q|``."""
        h = 0.5 * dt
        k1 = self.derivative(t, x, thrust, torque)
        k2 = self.derivative(t + h, x + h * k1, thrust, torque)
        k3 = self.derivative(t + h, x + h * k2, thrust, torque)
        k4 = self.derivative(t + dt, x + dt * k3, thrust, torque)
        y = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        y[6:10] /= np.linalg.norm(y[6:10])
        return y

    def advance(
        self, state: PlantState, dt: float, steps: int, thrust: float, torque: np.ndarray | tuple[float, ...]
    ) -> PlantState:
        """``steps`` RK4 steps of length ``dt`` with the wrench ``(T, Gamma)`` held (zero-order hold)."""
        x = state.as_vector()
        thrust = float(thrust)
        torque = np.asarray(torque, dtype=float)
        t0 = state.time
        for k in range(steps):
            x = self._rk4(t0 + k * dt, x, dt, thrust, torque)
        return PlantState.from_vector(x, t0 + steps * dt)

    def step_wrench(
        self, state: PlantState, dt: float, thrust: float, torque: np.ndarray | tuple[float, ...]
    ) -> PlantState:
        """One RK4 step of length ``dt`` with the wrench held constant, then ``q <- q / |q|``."""
        return self.advance(state, dt, 1, thrust, torque)

    def step(self, state: PlantState, dt: float, rotor_thrusts: np.ndarray) -> PlantState:
        """One step with the four rotor thrusts (fr, fl, rr, rl) held; (62)-(65) give the wrench."""
        thrust, torque = self.mixer.wrench(np.asarray(rotor_thrusts, dtype=float))
        return self.step_wrench(state, dt, thrust, torque)
