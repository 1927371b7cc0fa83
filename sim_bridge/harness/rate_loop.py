"""The X4 behind an autopilot's body-rate loop, flown in one process by a rates-level law.

Real autopilots take body rates and thrust (SET_ATTITUDE_TARGET) and close their own rate loop. The
model here is the smallest one that carries what matters to the outer law (docs/paper-notes.md,
note 12): the rate target moves towards the setpoint no faster than ``accel_limit`` (ArduPilot's
input shaping, ATC_ACCEL_R/P/Y_MAX, 19.2 rad/s^2 by default), and the body rate follows the target
to first order, ``dOmega/dt = (Omega_target - Omega) / tau_r`` (PX4's loop answers in about 0.1 s),
computed at ``loop_rate_hz`` and held as the torque ``Gamma = I dOmega/dt + Omega x I Omega`` on the
rigid body (1)-(4) of ``sim_bridge.plant``. The thrust is applied as commanded.

Two laws fly it: the rates-level law (``offboard.core.rates_law``), and, for comparison, the torque
law converted as the app does today (``offboard.core.setpoints.rates_setpoint``: ``Omega_sp = Omega +
tau T_lead``). :func:`closed_loop_jacobian` linearises the rates-level closed loop about steady flight
at the goal, from which :func:`stability_margin` finds the largest ``tau_r`` that keeps it stable.

Pure: no I/O, no clock.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from offboard.core.config import Fields
from offboard.core.control import IbvsController
from offboard.core.estimate import VehicleState
from offboard.core.features import exact_features
from offboard.core.geometry import quat_multiply, quat_to_rot, rotvec_to_quat
from offboard.core.rates_law import RatesController, RatesGains, rates_law
from offboard.core.scenario import Scenario
from offboard.core.setpoints import SetpointConfig, rates_setpoint
from offboard.core.vehicle import PlantState
from sim_bridge.plant import X4Plant

LAWS = ("rates", "torque_lead")


@dataclass(frozen=True)
class RateLoop:
    """The autopilot's rate loop as the outer law sees it."""

    time_constant: float  # tau_r, s: first-order response of Omega to the rate target
    accel_limit: float = np.inf  # rad/s^2: how fast the rate target may move towards the setpoint
    loop_rate_hz: float = 1000.0  # the rate loop's update rate (the plant steps at this rate)

    def __post_init__(self) -> None:
        if not self.time_constant > 0.0:
            raise ValueError(f"time_constant = {self.time_constant}: must be > 0 s")
        if not self.accel_limit > 0.0:
            raise ValueError(f"accel_limit = {self.accel_limit}: must be > 0 rad/s^2")
        if not self.time_constant * self.loop_rate_hz > 1.0:
            raise ValueError(f"loop_rate_hz = {self.loop_rate_hz}: the loop must run faster than 1/time_constant")

    @classmethod
    def from_fields(cls, f: Fields) -> RateLoop:
        loop = cls(
            f.float("time_constant", gt=0.0, le=1.0),
            f.float("accel_limit", float("inf"), gt=0.0),
            f.float("loop_rate_hz", 1000.0, gt=0.0),
        )
        f.done()
        return loop


@dataclass
class RateLoopVehicle:
    """``plant`` behind the rate loop: :meth:`advance` holds a rates + thrust setpoint for a while."""

    plant: X4Plant
    loop: RateLoop

    def __post_init__(self) -> None:
        self.rate_target = np.zeros(3)
        self._inertia = self.plant.params.inertia

    def advance(self, state: PlantState, duration: float, thrust: float, rates_sp: np.ndarray) -> PlantState:
        """Fly ``duration`` s (a whole number of loop periods) with the setpoint held."""
        n = int(round(duration * self.loop.loop_rate_hz))
        h = 1.0 / self.loop.loop_rate_hz
        step = self.loop.accel_limit * h
        for _ in range(n):
            self.rate_target = self.rate_target + np.clip(rates_sp - self.rate_target, -step, step)
            w = state.omega
            accel = (self.rate_target - w) / self.loop.time_constant  # first-order rate loop
            torque = self._inertia @ accel + np.cross(w, self._inertia @ w)  # (4) inverted
            state = self.plant.advance(state, h, 1, thrust, torque)
        return state


@dataclass(frozen=True)
class RateLoopRun:
    """One flight: samples at the control rate, and whether (and when) it left the region."""

    law: str
    t: np.ndarray  # (n,) s
    position: np.ndarray  # (n, 3) NED, m
    velocity: np.ndarray  # (n, 3) NED, m/s
    rates_sp: np.ndarray  # (n, 3) the commanded body rates, rad/s
    omega: np.ndarray  # (n, 3) the body rates, rad/s
    thrust: np.ndarray  # (n,) N
    diverged_at: float | None  # s: when the flight left the sanity bounds; None = flew to the end
    lateral_error: np.ndarray  # (n,) m, across the lines from the goal line
    height_error: np.ndarray  # (n,) m, positive = too low (NED z minus the goal's)
    speed_error: np.ndarray  # (n,) m/s, along the lines minus v_d

    def commanded_accel(self, after: float = 0.0) -> float:
        """The largest ``|dOmega_sp/dt|`` (any axis) between control ticks from ``after`` on, rad/s^2."""
        d = np.abs(np.diff(self.rates_sp, axis=0)) / np.diff(self.t)[:, None]
        return float(d[self.t[1:] > after].max())

    def settling_time(self, position_tol: float, speed_tol: float) -> float | None:
        """When lateral and height errors stay within ``position_tol`` and the speed error within
        ``speed_tol`` to the end of the flight; None if they never do (or it diverged)."""
        if self.diverged_at is not None:
            return None
        inside = (
            (np.abs(self.lateral_error) <= position_tol)
            & (np.abs(self.height_error) <= position_tol)
            & (np.abs(self.speed_error) <= speed_tol)
        )
        if not inside[-1]:
            return None
        outside = np.nonzero(~inside)[0]
        return 0.0 if outside.size == 0 else float(self.t[outside[-1] + 1])


def fly(
    sc: Scenario,
    loop: RateLoop,
    law: str,
    duration: float,
    *,
    gains: RatesGains | None = None,
    lead: SetpointConfig | None = None,
    control_rate_hz: float = 250.0,
    max_distance: float = 50.0,
) -> RateLoopRun:
    """Fly ``sc`` from its initial state behind ``loop`` with exact features and the true state.

    ``law = "rates"`` needs ``gains`` (the scenario's ``[rates_gains]``); ``"torque_lead"`` flies the
    scenario's torque law through ``rates_setpoint`` with ``lead`` (the app's ``[app]`` setpoint
    fields). The flight stops, marked diverged, when it is ``max_distance`` from the goal line, upside
    down, or not finite.
    """
    if law not in LAWS:
        raise ValueError(f"law must be one of {', '.join(LAWS)}, not {law!r}")
    period = 1.0 / control_rate_hz
    if abs(period * loop.loop_rate_hz - round(period * loop.loop_rate_hz)) > 1e-9:
        raise ValueError(f"control_rate_hz = {control_rate_hz} must divide loop_rate_hz = {loop.loop_rate_hz}")
    target, model = sc.control_target(), sc.model()
    vehicle = RateLoopVehicle(X4Plant(sc.vehicle, sc.perturbations), loop)
    if law == "rates":
        if gains is None:
            raise ValueError("law 'rates' needs the rates-level gains")
        rates_ctl = RatesController(gains, target, model)
    else:
        if lead is None:
            raise ValueError("law 'torque_lead' needs the setpoint config (rate_lead_time, max_body_rate)")
        torque_ctl, lead_cfg = IbvsController(sc.gains, target, model), lead
    goal, u, across = sc.goal_position, sc.target.direction, sc.target.across
    rows: list[tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]] = []
    state = sc.initial.copy()
    diverged_at = None
    for k in range(int(round(duration * control_rate_hz)) + 1):
        t = k * period
        state.time = t
        r = state.rotation
        est = VehicleState(t, r, state.velocity.copy(), state.omega.copy())
        feats = exact_features(sc.lines, state.position, r, t)
        if law == "rates":
            out = rates_ctl.update(est, feats)
            assert out.rates is not None  # the rates law and its hold always give body rates
            thrust, rates = out.thrust, out.rates
        else:
            torque_out = torque_ctl.update(est, feats)
            thrust, rates = torque_out.thrust, rates_setpoint(torque_out, state.omega, lead_cfg).rates
        rows.append((t, state.position.copy(), r @ state.velocity, rates, state.omega.copy(), thrust))
        off = (state.position - goal) - ((state.position - goal) @ u) * u
        if not (np.all(np.isfinite(state.as_vector())) and np.linalg.norm(off) < max_distance and r[2, 2] > 0.0):
            diverged_at = t
            break
        state = vehicle.advance(state, period, thrust, rates)
    t_arr = np.array([row[0] for row in rows])
    pos = np.array([row[1] for row in rows])
    vel = np.array([row[2] for row in rows])
    return RateLoopRun(
        law=law,
        t=t_arr,
        position=pos,
        velocity=vel,
        rates_sp=np.array([row[3] for row in rows]),
        omega=np.array([row[4] for row in rows]),
        thrust=np.array([row[5] for row in rows]),
        diverged_at=diverged_at,
        lateral_error=(pos - goal) @ across,
        height_error=pos[:, 2] - goal[2],
        speed_error=vel @ u - sc.setpoint.speed,
    )


# -- linearisation about steady flight at the goal --------------------------------------------------


def closed_loop_jacobian(sc: Scenario, gains: RatesGains, time_constant: float, eps: float = 1e-6) -> np.ndarray:
    """The Jacobian of the continuous rates-level closed loop behind a first-order rate loop (no rate
    limit) about steady flight along the goal line at ``v_d``, level, nose along the lines.

    State ``(p_across, p_down, V, phi, Omega, T)`` (12): the position along the lines is left out (nothing
    depends on it), ``phi`` is the body-frame rotation vector of the attitude's deviation, ``dphi/dt =
    Omega`` to first order. Central differences of step ``eps``.
    """
    model = sc.model()
    target = sc.control_target()
    plant = X4Plant(sc.vehicle, sc.perturbations)
    q0 = _level_quaternion(sc)
    r0 = quat_to_rot(q0)
    u, across = sc.target.direction, sc.target.across
    down = np.array([0.0, 0.0, 1.0])
    v0 = r0.T @ (sc.setpoint.speed * u)
    x0 = np.concatenate(([0.0, 0.0], v0, np.zeros(3), np.zeros(3), [model.mass * model.gravity]))
    inertia = sc.vehicle.inertia

    def field(x: np.ndarray) -> np.ndarray:
        position = sc.goal_position + x[0] * across + x[1] * down
        q = quat_multiply(q0, rotvec_to_quat(x[5:8]))
        r = quat_to_rot(q)
        v, w, thrust = x[2:5], x[8:11], float(x[11])
        out = rates_law(exact_features(sc.lines, position, r, 0.0), r, v, thrust, gains, target, model)
        accel = (out.rates - w) / time_constant
        torque = inertia @ accel + np.cross(w, inertia @ w)
        d = plant.derivative(0.0, np.concatenate((position, v, q, w)), thrust, torque)
        return np.concatenate(([d[0:3] @ across, d[2]], d[3:6], w, d[10:13], [out.thrust_rate]))

    n = x0.size
    jac = np.zeros((n, n))
    for i in range(n):
        dx = np.zeros(n)
        dx[i] = eps
        jac[:, i] = (field(x0 + dx) - field(x0 - dx)) / (2.0 * eps)
    return jac


def stability_margin(sc: Scenario, gains: RatesGains, upper: float = 2.0, tol: float = 1e-4) -> float:
    """The largest ``tau_r`` (to ``tol``) below which the linearised closed loop is stable (bisection
    on the largest real part of the eigenvalues of :func:`closed_loop_jacobian`), or ``upper``."""

    def stable(tau: float) -> bool:
        return float(np.linalg.eigvals(closed_loop_jacobian(sc, gains, tau)).real.max()) < 0.0

    lo, hi = tol, upper
    if not stable(lo):
        return 0.0
    if stable(hi):
        return hi
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return lo


def _level_quaternion(sc: Scenario) -> np.ndarray:
    u = sc.target.direction
    yaw = float(np.arctan2(u[1], u[0]))
    return np.array([np.cos(yaw / 2.0), 0.0, 0.0, np.sin(yaw / 2.0)])
