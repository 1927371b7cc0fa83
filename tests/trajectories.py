"""Trajectories for the derivative tests: the X4 plant with the dynamic extension ``T'' = f``.

``integrate`` runs RK4 on ``(xi, V, q, Omega, T, dT/dt)`` with inputs ``(f, tau)`` given as a function
of time and state (open loop: smooth signals; closed loop: the control law), so every derivative the
design uses can be compared with central differences of the sampled trajectory.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from offboard.core.control import ControlTarget, ModelParams, control_law, torque_from_tau
from offboard.core.features import exact_features
from offboard.core.geometry import quat_to_rot
from offboard.core.scenario import Scenario
from sim_bridge.plant import X4Plant


@dataclass
class Trajectory:
    t: np.ndarray  # (n,)
    x: np.ndarray  # (n, 15): xi, V, q, Omega, T, dT
    f: np.ndarray  # (n,) input f at the samples
    tau: np.ndarray  # (n, 3) input tau at the samples

    def rotation(self, k: int) -> np.ndarray:
        return quat_to_rot(self.x[k, 6:10])

    def central_difference(self, values: np.ndarray) -> np.ndarray:
        """d/dt of a sampled quantity at the interior samples 1..n-2."""
        dt = self.t[1] - self.t[0]
        return (values[2:] - values[:-2]) / (2.0 * dt)


def integrate(plant: X4Plant, model: ModelParams, x0: np.ndarray, inputs, dt: float, n: int) -> Trajectory:
    def deriv(t, x):
        f, tau = inputs(t, x)
        torque = torque_from_tau(tau, x[10:13], model.inertia)
        d = plant.derivative(t, x[:13], x[13], torque)
        return np.concatenate((d, [x[14], f])), f, tau

    xs, fs, taus, ts = [], [], [], []
    x = x0.astype(float).copy()
    for k in range(n):
        t = k * dt
        k1, f, tau = deriv(t, x)
        xs.append(x.copy())
        fs.append(f)
        taus.append(tau)
        ts.append(t)
        k2 = deriv(t + dt / 2, x + dt / 2 * k1)[0]
        k3 = deriv(t + dt / 2, x + dt / 2 * k2)[0]
        k4 = deriv(t + dt, x + dt * k3)[0]
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        x[6:10] /= np.linalg.norm(x[6:10])
    return Trajectory(np.array(ts), np.array(xs), np.array(fs), np.array(taus))


def smooth_inputs(mass: float, gravity: float):
    """Open-loop f(t), tau(t): a few incommensurate sines, large enough to tilt and turn the airframe."""

    def inputs(t, x):
        f = 3.0 * np.sin(1.3 * t) + 1.5 * np.cos(2.1 * t)
        tau = np.array([0.8 * np.sin(1.7 * t), -0.6 * np.cos(1.1 * t + 0.3), 0.5 * np.sin(0.9 * t)])
        return f, tau

    return inputs


def closed_loop_inputs(sc: Scenario, target: ControlTarget):
    model = sc.model()

    def inputs(t, x):
        r = quat_to_rot(x[6:10])
        feats = exact_features(sc.lines, x[0:3], r, t)
        law = control_law(feats, r, x[3:6], x[10:13], x[13], x[14], sc.gains, target, model)
        return law.f, law.tau

    return inputs


def initial_vector(sc: Scenario, thrust: float | None = None) -> np.ndarray:
    m = sc.model()
    t0 = m.mass * m.gravity if thrust is None else thrust
    return np.concatenate((sc.initial.as_vector(), [t0, 0.0]))
