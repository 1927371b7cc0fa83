"""The X4 plant: rigid body (1)-(4) with the X4 wrench (60)-(61) and the Section IV perturbations.

State: position ``xi`` (NED, m), body velocity ``V`` (FRD, m/s), attitude quaternion ``q`` (w, x, y, z,
body to world) and body rate ``Omega`` (rad/s), stacked as ``x = (xi, V, q, Omega)``. Inputs are the four rotor
thrusts, held constant over a step (zero-order hold). Integration is classical RK4 of :func:`rigid_body_derivative`
with the quaternion renormalised after every step, so ``R(q)`` is orthonormal to machine precision however long
the run.

The derivative and the RK4 loop are compiled (``offboard.core.compiled``, issue 16), with the geometry, drag and
surge they call; :class:`X4Plant` is their Python face. Pure: no I/O, no clock; time is an argument.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from offboard.core.compiled import compiled
from offboard.core.geometry import cross, mat_vec, quat_multiply, quat_to_rot
from offboard.core.vehicle import Perturbations, PlantState, VehicleParams, drag_force, torque_surge

E3 = np.array([0.0, 0.0, 1.0])


class RigidBody(NamedTuple):
    """The constants of (1)-(4) and of the perturbations, as the compiled code takes them."""

    mass: float  # m, kg
    gravity: float  # g, m/s^2
    inertia: np.ndarray  # the diagonal of I, kg m^2 (body axes = principal axes)
    drag: np.ndarray  # (72) coefficients c_i, kg/m; zeros = drag off
    surge: float  # (71) leading factor; 0 = surge off


@compiled
def rigid_body_derivative(t: float, x: np.ndarray, thrust: float, torque: np.ndarray, body: RigidBody) -> np.ndarray:
    """Time derivative of the stacked state ``x = (xi, V, q, Omega)`` for the wrench ``(T, Gamma)``."""
    v, q, omega = x[3:6], x[6:10], x[10:13]
    r = quat_to_rot(q)
    force = -thrust * E3 + body.mass * body.gravity * r[2]  # (60): F = -T e3 + m g R^T e3 (R^T e3: R's third row)
    force += drag_force(v, body.drag)  # (69) with Delta = D of (72)
    omega_dot = (torque - cross(omega, body.inertia * omega)) / body.inertia  # (4), I diagonal
    omega_dot += torque_surge(t, body.surge)  # (70)-(71)
    dx = np.empty(13)
    dx[0:3] = mat_vec(r, v)  # (1): dxi/dt = R V
    dx[3:6] = force / body.mass - cross(omega, v)  # (2): m dV/dt = -m Omega x V + F
    dx[6:10] = 0.5 * quat_multiply(q, np.array([0.0, omega[0], omega[1], omega[2]]))  # (3): dq/dt = q * (0, Omega) / 2
    dx[10:13] = omega_dot
    return dx


@compiled
def rk4_advance(
    t0: float, x0: np.ndarray, dt: float, steps: int, thrust: float, torque: np.ndarray, body: RigidBody
) -> np.ndarray:
    """``steps`` classical RK4 steps of :func:`rigid_body_derivative`, each followed by ``q <- q / |q|``."""
    x = x0.copy()
    h = 0.5 * dt
    for k in range(steps):
        t = t0 + k * dt
        k1 = rigid_body_derivative(t, x, thrust, torque, body)
        k2 = rigid_body_derivative(t + h, x + h * k1, thrust, torque, body)
        k3 = rigid_body_derivative(t + h, x + h * k2, thrust, torque, body)
        k4 = rigid_body_derivative(t + dt, x + dt * k3, thrust, torque, body)
        x = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        x[6:10] /= math.sqrt(x[6] * x[6] + x[7] * x[7] + x[8] * x[8] + x[9] * x[9])
    return x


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
        p, pert = self.params, self.perturbations
        drag = np.zeros(3) if pert.drag is None else np.ascontiguousarray(pert.drag, dtype=float)
        surge = 0.0 if pert.torque_surge_amplitude is None else float(pert.torque_surge_amplitude)
        self.body = RigidBody(float(p.mass), float(p.gravity), np.diag(inertia).astype(float), drag, surge)
        # Load the machine code (compile it, the first time after a change) now rather than at a flight's first step.
        rk4_advance(0.0, np.zeros(13), 0.0, 0, 0.0, np.zeros(3), self.body)

    def derivative(self, t: float, x: np.ndarray, thrust: float, torque: np.ndarray) -> np.ndarray:
        """Time derivative of the stacked state ``x = (xi, V, q, Omega)`` for the wrench ``(T, Gamma)``."""
        return rigid_body_derivative(
            float(t), np.ascontiguousarray(x, dtype=float), float(thrust), np.asarray(torque, dtype=float), self.body
        )

    def advance(
        self, state: PlantState, dt: float, steps: int, thrust: float, torque: np.ndarray | tuple[float, ...]
    ) -> PlantState:
        """``steps`` RK4 steps of length ``dt`` with the wrench ``(T, Gamma)`` held (zero-order hold)."""
        torque = np.ascontiguousarray(torque, dtype=float)
        x = rk4_advance(float(state.time), state.as_vector(), float(dt), int(steps), float(thrust), torque, self.body)
        return PlantState.from_vector(x, state.time + steps * dt)

    def step_wrench(
        self, state: PlantState, dt: float, thrust: float, torque: np.ndarray | tuple[float, ...]
    ) -> PlantState:
        """One RK4 step of length ``dt`` with the wrench held constant, then ``q <- q / |q|``."""
        return self.advance(state, dt, 1, thrust, torque)

    def step(self, state: PlantState, dt: float, rotor_thrusts: np.ndarray) -> PlantState:
        """One step with the four rotor thrusts (fr, fl, rr, rl) held; (62)-(65) give the wrench."""
        thrust, torque = self.mixer.wrench(np.asarray(rotor_thrusts, dtype=float))
        return self.step_wrench(state, dt, thrust, torque)
