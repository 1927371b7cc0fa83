"""The X4 plant: rigid body (1)-(4) with the X4 wrench (60)-(61) and the Section IV perturbations.

State: position ``xi`` (NED, m), body velocity ``V`` (FRD, m/s), attitude quaternion ``q`` (w, x, y, z,
body to world) and body rate ``Omega`` (rad/s). Inputs are the four rotor thrusts, held constant over
a step (zero-order hold). Integration is classical RK4 on (xi, V, q, Omega) with the quaternion
renormalised after every step, so ``R(q)`` is orthonormal to machine precision however long the run.

Pure: no I/O, no clock; time is an argument.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from offboard.core.vehicle import Perturbations, PlantState, VehicleParams

E3 = np.array([0.0, 0.0, 1.0])


@dataclass
class X4Plant:
    """Rigid body (1)-(4) driven by rotor thrusts through (60)-(65)."""

    params: VehicleParams
    perturbations: Perturbations = field(default_factory=Perturbations)

    def __post_init__(self) -> None:
        self.mixer = self.params.mixer()
        inertia = self.params.inertia
        if np.any(np.abs(inertia - np.diag(np.diag(inertia))) > 0.0):
            raise ValueError("the plant takes a diagonal inertia (body axes = principal axes)")
        self._inertia = tuple(float(v) for v in np.diag(inertia))
        p, pert = self.params, self.perturbations
        drag = None if pert.drag is None else tuple(float(c) for c in pert.drag)
        # what _derivative reads on every call, looked up once (the same floats, so the same results)
        self._constants = (p.mass, p.mass * p.gravity, drag, pert.torque_surge_amplitude)

    def derivative(self, t: float, x: np.ndarray, thrust: float, torque: np.ndarray) -> np.ndarray:
        """Time derivative of the stacked state ``(xi, V, q, Omega)`` for the wrench ``(T, Gamma)``."""
        return np.array(self._derivative(t, [float(v) for v in x], float(thrust), [float(v) for v in torque]))

    def _derivative(self, t: float, x: list[float], thrust: float, torque: list[float]) -> list[float]:
        # Written out in floats: on 3-vectors this is ~10x faster than numpy, and the plant is the
        # innermost loop of every simulation. The numpy form of each line is in the comment.
        m, mg, drag, amp = self._constants
        _, _, _, v1, v2, v3, qw, qx, qy, qz, w1, w2, w3 = x
        n2 = qw * qw + qx * qx + qy * qy + qz * qz  # R(q / |q|) without the square root
        s = 2.0 / n2
        r11, r12, r13 = 1.0 - s * (qy * qy + qz * qz), s * (qx * qy - qw * qz), s * (qx * qz + qw * qy)
        r21, r22, r23 = s * (qx * qy + qw * qz), 1.0 - s * (qx * qx + qz * qz), s * (qy * qz - qw * qx)
        r31, r32, r33 = s * (qx * qz - qw * qy), s * (qy * qz + qw * qx), 1.0 - s * (qx * qx + qy * qy)
        f1, f2, f3 = mg * r31, mg * r32, mg * r33 - thrust  # (60): F = -T E3 + m g R^T E3
        if drag is not None:  # (69) with Delta = D of (72)
            c1, c2, c3 = drag
            f1, f2, f3 = f1 - c1 * abs(v1) * v1, f2 - c2 * abs(v2) * v2, f3 - c3 * abs(v3) * v3
        ix, iy, iz = self._inertia
        g1, g2, g3 = torque
        a1 = (g1 - (w2 * iz * w3 - w3 * iy * w2)) / ix  # (4): I dOmega = -Omega x I Omega + Gamma
        a2 = (g2 - (w3 * ix * w1 - w1 * iz * w3)) / iy
        a3 = (g3 - (w1 * iy * w2 - w2 * ix * w1)) / iz
        if amp is not None:  # (70)-(71)
            a2 += amp * 0.1 * math.cos(t / 10.0) * math.sin(t / 5.0)
            a3 += amp * math.cos(t / 5.0) * math.sin(t / 10.0)
        return [
            r11 * v1 + r12 * v2 + r13 * v3,  # (1): dxi/dt = R V
            r21 * v1 + r22 * v2 + r23 * v3,
            r31 * v1 + r32 * v2 + r33 * v3,
            -(w2 * v3 - w3 * v2) + f1 / m,  # (2): m dV/dt = -m Omega x V + F
            -(w3 * v1 - w1 * v3) + f2 / m,
            -(w1 * v2 - w2 * v1) + f3 / m,
            0.5 * (-qx * w1 - qy * w2 - qz * w3),  # (3) as dq/dt = q * (0, Omega) / 2
            0.5 * (qw * w1 + qy * w3 - qz * w2),
            0.5 * (qw * w2 - qx * w3 + qz * w1),
            0.5 * (qw * w3 + qx * w2 - qy * w1),
            a1,
            a2,
            a3,
        ]

    def _rk4(self, t: float, x: list[float], dt: float, thrust: float, torque: list[float]) -> list[float]:
        h = 0.5 * dt
        k1 = self._derivative(t, x, thrust, torque)
        k2 = self._derivative(t + h, _axpy(x, h, k1), thrust, torque)
        k3 = self._derivative(t + h, _axpy(x, h, k2), thrust, torque)
        k4 = self._derivative(t + dt, _axpy(x, dt, k3), thrust, torque)
        y = _rk4_sum(x, dt / 6.0, k1, k2, k3, k4)
        n = (y[6] * y[6] + y[7] * y[7] + y[8] * y[8] + y[9] * y[9]) ** 0.5  # back onto |q| = 1
        y[6], y[7], y[8], y[9] = y[6] / n, y[7] / n, y[8] / n, y[9] / n
        return y

    def advance(
        self, state: PlantState, dt: float, steps: int, thrust: float, torque: np.ndarray | tuple[float, ...]
    ) -> PlantState:
        """``steps`` RK4 steps of length ``dt`` with the wrench ``(T, Gamma)`` held (zero-order hold)."""
        # (tolist: the same floats as float() of each element, without the concatenation and the copies)
        x = state.position.tolist() + state.velocity.tolist() + state.quaternion.tolist() + state.omega.tolist()
        thrust = float(thrust)
        torque_list = torque.tolist() if isinstance(torque, np.ndarray) else [float(v) for v in torque]
        t0 = state.time
        for k in range(steps):
            x = self._rk4(t0 + k * dt, x, dt, thrust, torque_list)
        array = np.array
        return PlantState(array(x[0:3]), array(x[3:6]), array(x[6:10]), array(x[10:13]), t0 + steps * dt)

    def step_wrench(
        self, state: PlantState, dt: float, thrust: float, torque: np.ndarray | tuple[float, ...]
    ) -> PlantState:
        """One RK4 step of length ``dt`` with the wrench held constant, then ``q <- q / |q|``."""
        return self.advance(state, dt, 1, thrust, torque)

    def step(self, state: PlantState, dt: float, rotor_thrusts: np.ndarray) -> PlantState:
        """One step with the four rotor thrusts (fr, fl, rr, rl) held; (62)-(65) give the wrench."""
        thrust, torque = self.mixer.wrench(np.asarray(rotor_thrusts, dtype=float))
        return self.step_wrench(state, dt, thrust, torque)


# The RK4 combinations on the 13 floats of (xi, V, q, Omega), element by element: written out, they cost half
# what a comprehension over zip() does (four of them per physics step). The same operations in the same order:
# test_plant_numbers_are_pinned holds the results to the bit.


def _axpy(x: list[float], h: float, k: list[float]) -> list[float]:
    """``x + h k``, the state of an RK4 stage."""
    x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11, x12, x13 = x
    k1, k2, k3, k4, k5, k6, k7, k8, k9, k10, k11, k12, k13 = k
    return [
        x1 + h * k1, x2 + h * k2, x3 + h * k3,  # xi
        x4 + h * k4, x5 + h * k5, x6 + h * k6,  # V
        x7 + h * k7, x8 + h * k8, x9 + h * k9, x10 + h * k10,  # q
        x11 + h * k11, x12 + h * k12, x13 + h * k13,  # Omega
    ]  # fmt: skip


def _rk4_sum(
    x: list[float], dt6: float, k1: list[float], k2: list[float], k3: list[float], k4: list[float]
) -> list[float]:
    """``x + dt6 (k1 + 2 k2 + 2 k3 + k4)``, the RK4 step (``dt6 = dt / 6``)."""
    x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11, x12, x13 = x
    a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11, a12, a13 = k1
    b1, b2, b3, b4, b5, b6, b7, b8, b9, b10, b11, b12, b13 = k2
    c1, c2, c3, c4, c5, c6, c7, c8, c9, c10, c11, c12, c13 = k3
    d1, d2, d3, d4, d5, d6, d7, d8, d9, d10, d11, d12, d13 = k4
    return [
        x1 + dt6 * (a1 + 2.0 * b1 + 2.0 * c1 + d1),
        x2 + dt6 * (a2 + 2.0 * b2 + 2.0 * c2 + d2),
        x3 + dt6 * (a3 + 2.0 * b3 + 2.0 * c3 + d3),
        x4 + dt6 * (a4 + 2.0 * b4 + 2.0 * c4 + d4),
        x5 + dt6 * (a5 + 2.0 * b5 + 2.0 * c5 + d5),
        x6 + dt6 * (a6 + 2.0 * b6 + 2.0 * c6 + d6),
        x7 + dt6 * (a7 + 2.0 * b7 + 2.0 * c7 + d7),
        x8 + dt6 * (a8 + 2.0 * b8 + 2.0 * c8 + d8),
        x9 + dt6 * (a9 + 2.0 * b9 + 2.0 * c9 + d9),
        x10 + dt6 * (a10 + 2.0 * b10 + 2.0 * c10 + d10),
        x11 + dt6 * (a11 + 2.0 * b11 + 2.0 * c11 + d11),
        x12 + dt6 * (a12 + 2.0 * b12 + 2.0 * c12 + d12),
        x13 + dt6 * (a13 + 2.0 * b13 + 2.0 * c13 + d13),
    ]
