"""One control step of the offboard app, pure: the same code makes the app's setpoints and their replay.

:class:`ControlStep` turns (estimate, mission control mode, latest features, telemetry position and
velocity, hold position, hover throttle, vehicle time) into the controller or hold output, the setpoint
and its MAVLink message. No I/O, no asyncio, no clock: every input is an argument; the only state is
what a step must carry to the next one (the take-off/hold law's, whether the controller has been reset
for this servo phase, the last output, error counters).

- ``mode == "idle"`` or no estimate: the idle setpoint (zero rates / thrust);
- ``"servo"``: ``controller.update(estimate, features)`` (reset once when servo starts, from the thrust
  of the last output); if it fails, the hold law this step (the caller decides when to failsafe). For
  ``handover_time`` s after servo starts, an output's own body rates are blended from the last rates flown
  before it into the law's (``control.smoothstep``), so the first rate setpoint does not step;
- ``"takeoff"``: :class:`offboard.core.takeoff.PoseHold` to the mission's start pose (its height integral is
  reset while ``"idle"``);
- ``"hover"``: :class:`PoseHold` at ``hold_position`` (the telemetry position when None);
- a setpoint the conversion refuses: the hover hold instead, or no setpoint at all.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np

from offboard.core.control import ControllerOutput, StateInput, smoothstep, torque_from_tau
from offboard.core.estimate import Estimate
from offboard.core.features import FeaturesLost, LineFeatures
from offboard.core.geometry import rot_to_euler
from offboard.core.mission import MissionConfig
from offboard.core.setpoints import (
    RatesSetpoint,
    SetpointConfig,
    SetpointError,
    TorqueSetpoint,
    hold_setpoint,
    setpoint,
    setpoint_message,
)
from offboard.core.takeoff import HoldGains, PoseHold

CONTROLLER_OUTPUT_FIELDS = ("t", "thrust", "tau", "torque")


class Controller(Protocol):
    """What the step asks of the injected controller (``offboard.core.control.IbvsController``,
    ``offboard.core.rates_law.RatesController``)."""

    def reset(self, thrust: float, *, t: float) -> None: ...

    def update(self, state: StateInput, features: LineFeatures | FeaturesLost | None) -> ControllerOutput: ...


class StepTarget(Protocol):
    """Whom the setpoints are for."""

    @property
    def target_system(self) -> int: ...

    @property
    def target_component(self) -> int: ...


class StepSettings(Protocol):
    """What the step reads of the app's settings (``offboard.app.settings.AppSettings`` has it)."""

    @property
    def setpoints(self) -> SetpointConfig: ...

    @property
    def inertia(self) -> np.ndarray: ...

    @property
    def hold_gains(self) -> HoldGains: ...

    @property
    def mission(self) -> MissionConfig: ...

    @property
    def link(self) -> StepTarget: ...

    @property
    def handover_time(self) -> float: ...


@dataclass
class StepResult:
    output: ControllerOutput | None  # controller / hold output, or None (idle)
    setpoint: RatesSetpoint | TorqueSetpoint | None  # None: refused
    message: Any  # the pymavlink message, or None (nothing to send)
    stamp: float  # vehicle time the message carries, s
    error: str = ""
    controller_ran: bool = False  # the controller was asked (servo) ...
    controller_error: BaseException | None = None  # ... and failed with this
    setpoint_refused: bool = False  # the output made no valid setpoint (``error`` says why); the hover hold's instead


class ControlStep:
    """The app's control step (see the module docstring). ``settings`` is an ``offboard.app.settings.AppSettings``
    (``setpoints``, ``inertia``, ``hold_gains``, ``mission.start_position``/``start_yaw``, ``link`` targets)."""

    def __init__(self, settings: StepSettings, controller: Controller | None) -> None:
        self.settings = settings
        self.controller = controller
        sp = settings.setpoints
        self.pose_hold = PoseHold(sp.mass, sp.gravity, settings.inertia, replace(settings.hold_gains, k_rate=1.0))
        self.k_rate = 1.0 / sp.rate_lead_time  # per axis: the rates setpoint is then exactly w_d
        self.servo_started = False
        self.last_output: ControllerOutput | None = None
        self._handover: tuple[float, np.ndarray] | None = None  # servo start time, the rates flown before it
        self.controller_errors = 0
        self.setpoint_errors = 0

    def restart_servo(self) -> None:
        """The next servo step resets the controller (the mission entered SERVO)."""
        self.servo_started = False

    def step(
        self,
        est: Estimate | None,
        mode: str,
        features: LineFeatures | FeaturesLost | None,
        position: np.ndarray | None,
        velocity_ned: np.ndarray | None,
        hold_position: np.ndarray | None,
        hover_thrust: float,
        vehicle_time: float | None,
    ) -> StepResult:
        s = self.settings
        stamp = vehicle_time if vehicle_time is not None else 0.0
        out: ControllerOutput | None = None
        sp: RatesSetpoint | TorqueSetpoint | None = None
        err = ""
        ran, failure = False, None
        refused = False
        if mode != "servo":
            self.servo_started = False
        if mode == "idle":
            self.pose_hold.reset()
        try:
            if est is None or mode == "idle":
                sp = hold_setpoint(est.t if est is not None else 0.0, s.setpoints)
            else:
                if mode == "servo":
                    ran = True
                    out, failure = self._servo_output(est, features)
                    if failure is not None:
                        err = f"controller failed: {failure!r}"
                if out is None:  # takeoff/hover, or the controller failed this step
                    out = self._hold_output(est, mode, position, velocity_ned, hold_position)
                sp = setpoint(out, est.omega, s.setpoints, hover_thrust)
        except SetpointError as exc:
            self.setpoint_errors += 1
            refused = True
            err = f"setpoint refused: {exc}"
            out = sp = None
            if est is not None:  # the hover hold instead
                out = self._hold_output(est, "hover", position, velocity_ned, hold_position)
                with contextlib.suppress(SetpointError):
                    sp = setpoint(out, est.omega, s.setpoints, hover_thrust)
            if sp is None:
                return StepResult(out, None, None, stamp, err, ran, failure, setpoint_refused=refused)
        if out is not None:
            self.last_output = out
        msg = setpoint_message(sp, s.link.target_system, s.link.target_component, stamp)
        return StepResult(out, sp, msg, stamp, err, ran, failure, setpoint_refused=refused)

    def _servo_output(
        self, est: Estimate, features: LineFeatures | FeaturesLost | None
    ) -> tuple[ControllerOutput | None, BaseException | None]:
        s = self.settings
        if self.controller is None:  # a replay without a controller does not step servo
            return None, RuntimeError("no controller")
        if not self.servo_started:  # the dynamic extension starts from the thrust flown until now
            self.servo_started = True
            last = self.last_output
            thrust = last.thrust if last is not None else s.setpoints.mass * s.setpoints.gravity
            self.controller.reset(thrust, t=est.t)
            before = None if last is None else last.rates
            self._handover = None if before is None else (est.t, np.asarray(before, dtype=float))
        try:
            out = self.controller.update(est, features)
            for name in CONTROLLER_OUTPUT_FIELDS:
                getattr(out, name)
        except Exception as exc:
            self.controller_errors += 1
            return None, exc
        return self._blend(out), None

    def _blend(self, out: ControllerOutput) -> ControllerOutput:
        """The output's rates, blended from the rates flown before servo over ``handover_time`` (module docstring)."""
        period = self.settings.handover_time
        if out.rates is None or self._handover is None or period <= 0.0:
            return out
        t0, before = self._handover
        x = (out.t - t0) / period
        if x >= 1.0:
            self._handover = None
            return out
        return replace(out, rates=before + smoothstep(x) * (out.rates - before))

    def _hold_output(
        self,
        est: Estimate,
        mode: str,
        position: np.ndarray | None,
        velocity_ned: np.ndarray | None,
        hold_position: np.ndarray | None,
    ) -> ControllerOutput:
        m = self.settings.mission
        pos = position if position is not None else est.position
        if pos is None:
            pos = np.zeros(3)
            vel = np.zeros(3)
        else:
            vel = velocity_ned if velocity_ned is not None else est.rotation @ est.velocity
        if mode == "takeoff":
            target, yaw = np.asarray(m.start_position, dtype=float), m.start_yaw
        else:
            target = hold_position if hold_position is not None else pos
            yaw = rot_to_euler(est.rotation)[2]
        out = self.pose_hold.update(est.t, pos, vel, est.rotation, est.omega, target, yaw, mode)
        # PoseHold ran with k_rate = 1: scale to 1 / T_lead per axis so that the rates setpoint is w_d
        tau = out.tau * self.k_rate
        return replace(out, tau=tau, torque=torque_from_tau(tau, est.omega, self.settings.inertia))


__all__ = ["ControlStep", "Controller", "StepResult"]
