"""Controller output -> MAVLink setpoint. Pure functions, no I/O, no clock.

The backstepping controller (``offboard.core.control``) asks for a collective thrust ``T`` (N), an angular
acceleration ``tau`` (rad/s^2, body) and the torque ``Gamma = I tau + Omega x I Omega`` (N m); the rates-level
law (``offboard.core.rates_law``) and the pose hold ask for body rates ``rates`` directly. Two ways to hand that
to a vehicle:

``rates`` (PX4 and ArduPilot, standard): SET_ATTITUDE_TARGET, ``type_mask = 128`` (ignore the
attitude; use the three body rates and the throttle), ``q = (1, 0, 0, 0)``.

- Thrust: the vehicle maps a normalised throttle to thrust through its hover throttle, so
  ``thrust_norm = MPC_THR_HOVER * T / (m g)`` (exact at hover, first order around it; PX4's
  ``MPC_THR_HOVER``, ArduPilot's ``MOT_THST_HOVER``), clipped to [0, 1].
- Body rates: a law's own ``rates``, clipped to ``max_body_rate`` per axis. For the torque law's ``tau``:
  the vehicle's inner rate loop behaves, to first order, like
  ``dOmega/dt = (Omega_sp - Omega) / T_lead`` with ``T_lead`` its closed-loop time constant. To obtain
  the angular acceleration ``tau`` the controller wants, we ask for
  ``Omega_sp = Omega_est + tau * T_lead`` (per axis). ``T_lead`` (``rate_lead_time``) must match the
  vehicle's rate loop: ``1 / P`` of a rate controller ``dOmega/dt = P (Omega_sp - Omega) + ...``
  (the built-in sim: ``1 / SIM_RATE_RP_P = 0.05 s`` roll/pitch, ``1 / SIM_RATE_Y_P = 0.2 s`` yaw).
  Too small a value under-delivers tau (a soft, lagging attitude);
  too large over-delivers (overshoot). The setpoint is clipped to ``max_body_rate`` per axis.

``torque`` (the built-in sim only, paper-exact): SET_ACTUATOR_CONTROL_TARGET group 0 with
``controls = (Gamma_1 / G1_max, Gamma_2 / G2_max, Gamma_3 / G3_max, T / T_max, 0, 0, 0, 0)``, the
torques clipped to [-1, 1] and the thrust to [0, 1]. The full scales (``torque_full_scale``,
``thrust_full_scale``) must be the ones the sim uses to turn controls back into N m and N (the
built-in sim: ``G_max = (d, d, kappa) T_max / 2`` and ``T_max = m g / MPC_THR_HOVER``). With
``torque_group = 200`` the built-in sim takes the torque in N m and the thrust in N unscaled.

Message timestamps: ``time_boot_ms`` / ``time_usec`` carry the *vehicle* time of the state the
setpoint was computed from (the controller output's ``t``), so a lockstep simulator and the flight
records can pair each setpoint with the sample that caused it.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.core.config import Fields
from offboard.core.control import ControllerOutput

TYPE_MASK_RATES_THRUST = mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE  # 128
ACTUATOR_GROUP_FLIGHT_CONTROL = 0
ACTUATOR_GROUP_SIM_SI = 200  # built-in sim only: controls[0:3] torque in N m, controls[3] thrust in N
IDENTITY_Q = (1.0, 0.0, 0.0, 0.0)


class SetpointError(ValueError):
    """The controller output cannot be turned into a setpoint (NaN, inf, wrong shape)."""


@dataclass(frozen=True)
class SetpointConfig:
    """The ``[app]`` fields that shape setpoints (see configs/link.toml)."""

    mode: str = "rates"  # "rates" or "torque"
    mass: float = 0.6  # m, kg (for thrust normalisation)
    gravity: float = 10.0  # g, m/s^2
    hover_thrust: float = 0.5  # fallback for MPC_THR_HOVER until the vehicle's value is read
    rate_lead_time: np.ndarray = field(default_factory=lambda: np.array([0.05, 0.05, 0.2]))  # T_lead per axis, s
    max_body_rate: float = 6.0  # rad/s, per axis
    torque_full_scale: np.ndarray = field(default_factory=lambda: np.array([1.5, 1.5, 0.06]))  # N m
    thrust_full_scale: float = 12.0  # N
    torque_group: int = ACTUATOR_GROUP_FLIGHT_CONTROL  # 0: normalised; 200: built-in sim SI (N m, N)

    def __post_init__(self) -> None:
        if self.mode not in ("rates", "torque"):
            raise ValueError(f"mode must be 'rates' or 'torque', not {self.mode!r}")
        if self.torque_group not in (ACTUATOR_GROUP_FLIGHT_CONTROL, ACTUATOR_GROUP_SIM_SI):
            raise ValueError(f"torque_group must be 0 or 200, not {self.torque_group!r}")
        lead = np.broadcast_to(np.asarray(self.rate_lead_time, dtype=float), (3,)).copy()
        if np.any(lead <= 0.0):
            raise ValueError(f"rate_lead_time must be > 0, got {lead.tolist()}")
        object.__setattr__(self, "rate_lead_time", lead)


@dataclass(frozen=True)
class RatesSetpoint:
    t: float  # vehicle time of the state it was computed from, s
    rates: np.ndarray  # (3,) body FRD rad/s
    thrust: float  # normalised [0, 1]
    saturated: bool  # thrust or a rate was clipped

    def values(self) -> tuple[float, float, float, float]:
        return (float(self.rates[0]), float(self.rates[1]), float(self.rates[2]), self.thrust)


@dataclass(frozen=True)
class TorqueSetpoint:
    t: float
    controls: np.ndarray  # (4,) roll, pitch, yaw torque in [-1, 1], thrust in [0, 1] (group 200: N m, N)
    saturated: bool
    group: int = ACTUATOR_GROUP_FLIGHT_CONTROL

    def values(self) -> tuple[float, float, float, float]:
        return tuple(float(v) for v in self.controls)  # type: ignore[return-value]


def _finite_vec(name: str, v: Any) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.shape != (3,):
        raise SetpointError(f"{name} must have shape (3,), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise SetpointError(f"{name} is not finite: {a.tolist()}")
    return a


def _finite(name: str, x: Any) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise SetpointError(f"{name} is not a number: {x!r}") from None
    if not math.isfinite(v):
        raise SetpointError(f"{name} is not finite: {v}")
    return v


def normalized_thrust(thrust: float, hover_thrust: float, mass: float, gravity: float) -> tuple[float, bool]:
    """``MPC_THR_HOVER * T / (m g)`` clipped to [0, 1], and whether it was clipped."""
    raw = hover_thrust * thrust / (mass * gravity)
    clipped = min(1.0, max(0.0, raw))
    return clipped, clipped != raw


def rates_setpoint(
    output: ControllerOutput, omega: np.ndarray, cfg: SetpointConfig, hover_thrust: float | None = None
) -> RatesSetpoint:
    """Body-rate + throttle setpoint, ``thr = hover T / (m g)``: the law's own rates ``output.rates`` (a
    rates-level law, the pose hold), else the torque law's ``tau`` through ``Omega_sp = Omega_est + tau T_lead``."""
    hover = cfg.hover_thrust if hover_thrust is None else hover_thrust
    if not 0.0 < hover < 1.0:
        raise SetpointError(f"hover thrust {hover} is not in (0, 1)")
    t = _finite("t", output.t)
    thrust = _finite("thrust", output.thrust)
    if output.rates is not None:
        raw = _finite_vec("rates", output.rates)
    else:
        raw = _finite_vec("omega", omega) + _finite_vec("tau", output.tau) * cfg.rate_lead_time
    rates = np.clip(raw, -cfg.max_body_rate, cfg.max_body_rate)
    thr, thr_sat = normalized_thrust(thrust, hover, cfg.mass, cfg.gravity)
    return RatesSetpoint(t, rates, thr, thr_sat or bool(np.any(rates != raw)))


def torque_setpoint(output: ControllerOutput, cfg: SetpointConfig) -> TorqueSetpoint:
    """Normalised torque + thrust for SET_ACTUATOR_CONTROL_TARGET group 0 (built-in sim only)."""
    t = _finite("t", output.t)
    thrust = _finite("thrust", output.thrust)
    torque = _finite_vec("torque", output.torque)
    if cfg.torque_group == ACTUATOR_GROUP_SIM_SI:
        return TorqueSetpoint(t, np.concatenate((torque, [max(thrust, 0.0)])), thrust < 0.0, cfg.torque_group)
    raw = np.concatenate((torque / np.asarray(cfg.torque_full_scale, dtype=float), [thrust / cfg.thrust_full_scale]))
    lo = np.array([-1.0, -1.0, -1.0, 0.0])
    hi = np.ones(4)
    controls = np.clip(raw, lo, hi)
    return TorqueSetpoint(t, controls, bool(np.any(controls != raw)), cfg.torque_group)


def setpoint(
    output: ControllerOutput, omega: np.ndarray, cfg: SetpointConfig, hover_thrust: float | None = None
) -> RatesSetpoint | TorqueSetpoint:
    if cfg.mode == "rates":
        return rates_setpoint(output, omega, cfg, hover_thrust)
    return torque_setpoint(output, cfg)


# -- MAVLink messages -------------------------------------------------------------------------------


def rates_message(sp: RatesSetpoint, target_system: int, target_component: int, stamp: float | None = None) -> Any:
    """SET_ATTITUDE_TARGET with type_mask 128 (body rates + throttle), stamped ``stamp`` (default ``sp.t``)."""
    return mavlink.MAVLink_set_attitude_target_message(
        time_boot_ms=_ms(sp.t if stamp is None else stamp),
        target_system=target_system,
        target_component=target_component,
        type_mask=TYPE_MASK_RATES_THRUST,
        q=IDENTITY_Q,
        body_roll_rate=float(sp.rates[0]),
        body_pitch_rate=float(sp.rates[1]),
        body_yaw_rate=float(sp.rates[2]),
        thrust=float(sp.thrust),
    )


def torque_message(sp: TorqueSetpoint, target_system: int, target_component: int, stamp: float | None = None) -> Any:
    """SET_ACTUATOR_CONTROL_TARGET, group 0 (or 200): (roll, pitch, yaw, thrust, 0, 0, 0, 0)."""
    controls = [float(v) for v in sp.controls] + [0.0] * 4
    return mavlink.MAVLink_set_actuator_control_target_message(
        time_usec=max(0, round((sp.t if stamp is None else stamp) * 1e6)),
        group_mlx=sp.group,
        target_system=target_system,
        target_component=target_component,
        controls=controls,
    )


def setpoint_message(
    sp: RatesSetpoint | TorqueSetpoint, target_system: int, target_component: int, stamp: float | None = None
) -> Any:
    if isinstance(sp, RatesSetpoint):
        return rates_message(sp, target_system, target_component, stamp)
    return torque_message(sp, target_system, target_component, stamp)


def hold_setpoint(t: float, cfg: SetpointConfig, hover_thrust: float | None = None) -> RatesSetpoint | TorqueSetpoint:
    """What is streamed before the controller runs (pre-offboard 'proof of life', on the ground):
    zero body rates / zero torque and zero throttle - harmless while disarmed."""
    if cfg.mode == "rates":
        return RatesSetpoint(t, np.zeros(3), 0.0, False)
    return TorqueSetpoint(t, np.zeros(4), False, cfg.torque_group)


def _ms(t: float) -> int:
    return max(0, min(2**32 - 1, round(t * 1000.0)))


def setpoint_config_from_fields(f: Fields, *, mass: float, gravity: float) -> SetpointConfig:
    """Reads the setpoint keys of ``[app]`` (the caller calls ``f.done()``)."""
    mode = f.str("output", "rates", choices=("rates", "torque"))
    hover = f.float("hover_thrust_default", 0.5, gt=0.0, lt=1.0)
    lead = f.vector("rate_lead_time", 3, [0.05, 0.05, 0.2])
    if np.any(lead <= 0.0) or np.any(lead > 1.0):
        raise f.error("rate_lead_time", lead.tolist(), "each entry must be in (0, 1] s")
    max_rate = f.float("max_body_rate", 6.0, gt=0.0)
    full = f.vector("torque_full_scale", 3, [1.5, 1.5, 0.06])
    if np.any(full <= 0.0):
        raise f.error("torque_full_scale", full.tolist(), "all entries must be > 0")
    thrust_full = f.float("thrust_full_scale", 12.0, gt=0.0)
    group = f.int("torque_group", 0)
    if group not in (ACTUATOR_GROUP_FLIGHT_CONTROL, ACTUATOR_GROUP_SIM_SI):
        raise f.error("torque_group", group, "must be 0 (normalised) or 200 (built-in sim, SI units)")
    return SetpointConfig(mode, mass, gravity, hover, lead, max_rate, full, thrust_full, group)
