"""The vehicle and its state, as the controller, the estimator and the simulator all see them: the X4's
parameters (Section IV), the Section IV perturbations of the plant, drag (72) and torque surge (71), and
the rigid-body state ``(xi, V, q, Omega)`` of (1)-(4). Pure: no I/O, no clock. :func:`drag_force` and
:func:`torque_surge` are compiled (``offboard.core.compiled``): the plant's RK4 calls them from machine code.

State: position ``xi`` (NED, m), body velocity ``V`` (FRD, m/s), attitude quaternion ``q`` (w, x, y, z,
body to world) and body rate ``Omega`` (rad/s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from offboard.core.compiled import compiled
from offboard.core.config import Fields
from offboard.core.geometry import quat_to_rot
from offboard.core.mixing import X4Mixer


@dataclass(frozen=True)
class VehicleParams:
    mass: float  # m, kg
    inertia: np.ndarray  # I, kg m^2 (3x3, body frame)
    gravity: float  # g, m/s^2
    arm: float  # d, m (rotor offset from each body axis)
    kappa: float  # yaw-moment/thrust ratio, m
    rotor_thrust_min: float | None = None  # N (None: unlimited, as in the paper)
    rotor_thrust_max: float | None = None

    @classmethod
    def from_fields(cls, f: Fields) -> VehicleParams:
        mass = f.float("mass", gt=0.0)
        inertia = np.diag(f.vector("inertia_diag", 3))
        if np.any(np.diag(inertia) <= 0.0):
            raise f.error("inertia_diag", np.diag(inertia).tolist(), "all entries must be > 0")
        gravity = f.float("gravity", gt=0.0)
        arm = f.float("arm", gt=0.0)
        kappa = f.float("kappa", gt=0.0)
        t_min = f.optional_float("rotor_thrust_min", ge=0.0)
        t_max = f.optional_float("rotor_thrust_max", gt=0.0)
        if t_max is not None and 4.0 * t_max <= mass * gravity:
            raise f.error("rotor_thrust_max", t_max, f"four rotors cannot lift m g = {mass * gravity:.3f} N")
        if t_min is not None and t_max is not None and t_min >= t_max:
            raise f.error("rotor_thrust_min", t_min, f"must be < rotor_thrust_max = {t_max}")
        f.done()
        return cls(mass, inertia, gravity, arm, kappa, t_min, t_max)

    def mixer(self) -> X4Mixer:
        return X4Mixer(self.arm, self.kappa, self.rotor_thrust_min, self.rotor_thrust_max)


@dataclass(frozen=True)
class Perturbations:
    """Section IV perturbations of the plant (the sensing ones live with the sensors)."""

    drag: np.ndarray | None = None  # (72) diagonal coefficients, kg/m; None = off
    torque_surge_amplitude: float | None = None  # (71) leading factor (0.05 in the paper); None = off

    @classmethod
    def from_fields(cls, f: Fields) -> Perturbations:
        """Reads ``drag``/``drag_coefficients`` and ``torque_surge``/``torque_surge_amplitude``."""
        coefficients = f.vector("drag_coefficients", 3, [0.3, 0.3, 0.5])
        if np.any(coefficients < 0.0):
            raise f.error("drag_coefficients", coefficients.tolist(), "must be >= 0")
        amplitude = f.float("torque_surge_amplitude", 0.05, ge=0.0)
        drag = coefficients if f.bool("drag", False) else None
        surge = amplitude if f.bool("torque_surge", False) else None
        return cls(drag, surge)


@compiled
def drag_force(v_body: np.ndarray, coefficients: np.ndarray) -> np.ndarray:
    """Eq. (72), read component-wise: ``D_i = -c_i |V_i| V_i`` in the body frame."""
    return -coefficients * np.abs(v_body) * v_body


@compiled
def torque_surge(t: float, amplitude: float) -> np.ndarray:
    """Eq. (71): the deterministic 'surge' added to the angular acceleration tau (70), rad/s^2."""
    return amplitude * np.array(
        [0.0, 0.1 * math.cos(t / 10.0) * math.sin(t / 5.0), math.cos(t / 5.0) * math.sin(t / 10.0)]
    )


@dataclass
class PlantState:
    position: np.ndarray  # xi, NED, m
    velocity: np.ndarray  # V, body FRD, m/s
    quaternion: np.ndarray  # q, (w, x, y, z), body -> world
    omega: np.ndarray  # Omega, body FRD, rad/s
    time: float = 0.0

    @property
    def rotation(self) -> np.ndarray:
        return quat_to_rot(self.quaternion)

    @property
    def velocity_ned(self) -> np.ndarray:
        return self.rotation @ self.velocity

    def as_vector(self) -> np.ndarray:
        return np.concatenate((self.position, self.velocity, self.quaternion, self.omega))

    @classmethod
    def from_vector(cls, x: np.ndarray, time: float) -> PlantState:
        return cls(x[0:3].copy(), x[3:6].copy(), x[6:10].copy(), x[10:13].copy(), time)

    def copy(self) -> PlantState:
        return replace(
            self,
            position=self.position.copy(),
            velocity=self.velocity.copy(),
            quaternion=self.quaternion.copy(),
            omega=self.omega.copy(),
        )
