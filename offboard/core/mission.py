"""The offboard state machine. Pure: no I/O, no clock; time and the vehicle's state come in a
:class:`VehicleView`, commands go out as :class:`Command` / :class:`ParamRequest` actions.

Phases, in order (each transition is logged with its reason):

``wait_vehicle``  until a heartbeat from the autopilot (``vehicle_timeout``);
``streams``       SET_MESSAGE_INTERVAL (MAV_CMD 511) for each configured stream, one at a time;
``params``        PARAM_REQUEST_READ of the hover throttle (PX4 ``MPC_THR_HOVER``, ArduPilot
                  ``MOT_THST_HOVER``) for thrust normalisation, and of any parameter the autopilot needs
                  checked (ArduPilot with body rates: ``GUID_OPTIONS`` bit 3, else the run fails here);
``prestream``     setpoints streamed for ``prestream_time`` s: PX4 refuses OFFBOARD without them
                  (ArduPilot: skipped);
``offboard``      MAV_CMD_DO_SET_MODE (176) with ``MAV_MODE_FLAG_CUSTOM_MODE_ENABLED`` and the autopilot's
                  offboard mode (PX4 OFFBOARD, ArduPilot GUIDED); confirmed by the heartbeat's custom_mode;
``arm``           MAV_CMD_COMPONENT_ARM_DISARM (400), param1 = 1; confirmed by the heartbeat's armed flag;
``takeoff``       (ArduPilot on the ground: MAV_CMD_NAV_TAKEOFF (22) to the start height first, no
                  setpoints until it is near it) the app flies to the start pose (position hold on
                  LOCAL_POSITION_NED) until it is within tolerance and slow for ``takeoff_settle`` s;
``servo``         the injected controller flies; ends after ``servo_duration`` s of *vehicle* time, on a
                  stop request (Ctrl-C) or on a failsafe (features or telemetry lost);
``leave``         DO_SET_MODE to the hold (PX4 AUTO.LOITER, ArduPilot LOITER) or land mode (AUTO.LAND,
                  LAND), confirmed by the heartbeat; while it is pending the app holds the position it
                  had at the stop;
``landing``       (LAND only) until EXTENDED_SYS_STATE says on ground, or the vehicle disarms itself;
``disarm``        MAV_CMD_COMPONENT_ARM_DISARM, param1 = 0 - only on the ground: after LOITER in the air
                  the vehicle is left holding, armed, and the summary says so;
``done`` / ``failed``.

The autopilot (:mod:`offboard.core.autopilots`: mode numbers, parameters, take-off) is the heartbeat's
``autopilot`` field unless ``MissionConfig.autopilot`` names one.

Commands are retried (``command_retries``) when no COMMAND_ACK arrives within ``command_timeout``;
``MAV_RESULT_IN_PROGRESS`` extends the wait; any other refusal is reported with its MAV_RESULT name.
If the vehicle leaves OFFBOARD by itself (pilot, failsafe) the machine does not fight it: it stops
streaming and ends with outcome ``handed_over``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum

import numpy as np

from offboard.core.autopilots import AUTOPILOTS, PX4, Autopilot, autopilot_for

log = logging.getLogger(__name__)

# MAVLink constants (common.xml) - spelled out so this module needs no pymavlink.
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_IN_PROGRESS = 5
_RESULT_NAMES = {
    0: "MAV_RESULT_ACCEPTED",
    1: "MAV_RESULT_TEMPORARILY_REJECTED",
    2: "MAV_RESULT_DENIED",
    3: "MAV_RESULT_UNSUPPORTED",
    4: "MAV_RESULT_FAILED",
    5: "MAV_RESULT_IN_PROGRESS",
    6: "MAV_RESULT_CANCELLED",
    7: "MAV_RESULT_COMMAND_LONG_ONLY",
    8: "MAV_RESULT_COMMAND_INT_ONLY",
    9: "MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME",
}


def result_name(result: int) -> str:
    return _RESULT_NAMES.get(result, f"MAV_RESULT({result})")


class Phase(str, Enum):
    WAIT_VEHICLE = "wait_vehicle"
    STREAMS = "streams"
    PARAMS = "params"
    PRESTREAM = "prestream"
    OFFBOARD = "offboard"
    ARM = "arm"
    TAKEOFF = "takeoff"
    SERVO = "servo"
    LEAVE = "leave"
    LANDING = "landing"
    DISARM = "disarm"
    DONE = "done"
    FAILED = "failed"


TERMINAL = (Phase.DONE, Phase.FAILED)


@dataclass(frozen=True)
class MissionConfig:
    streams: tuple[tuple[int, float], ...] = ()  # (message id, rate Hz)
    autopilot: str = "auto"  # "auto" (the heartbeat's autopilot field), "px4" or "ardupilot"
    output: str = "rates"  # the setpoints flown ("rates" / "torque"): which parameters must be checked
    hover_param: str = "auto"  # hover throttle parameter; "auto": the autopilot's (MPC_THR_HOVER, MOT_THST_HOVER)
    hover_fallback: float | None = None  # used if the vehicle does not answer; None: fail
    prestream_time: float = 1.2  # s; PX4 wants > 1 s of setpoints before OFFBOARD
    command_timeout: float = 0.5  # s per attempt
    command_retries: int = 3
    mode_confirm_timeout: float = 2.0  # s from ACK to the heartbeat showing the mode / armed flag
    vehicle_timeout: float = 15.0  # s to hear the first heartbeat
    heartbeat_timeout: float = 3.0  # s without a heartbeat: vehicle lost
    telemetry_timeout: float = 0.5  # s without attitude telemetry while flying: failsafe
    features_lost_timeout: float = 2.0  # s without usable features in servo: failsafe
    start_position: tuple[float, float, float] = (5.0, 2.5, -4.0)  # NED, m
    start_yaw: float = 0.0  # rad
    takeoff_tolerance: float = 0.25  # m
    takeoff_speed_tolerance: float = 0.25  # m/s
    takeoff_settle: float = 1.0  # s (vehicle time)
    takeoff_timeout: float = 60.0  # s (wall)
    servo_duration: float | None = 60.0  # s of vehicle time; None: until stopped
    on_stop: str = "land"  # "land" or "loiter"
    on_failsafe: str = "land"
    land_timeout: float = 60.0  # s
    arm: bool = True  # False: expect the vehicle armed already (e.g. taking over in the air)

    def __post_init__(self) -> None:
        for name in ("on_stop", "on_failsafe"):
            if getattr(self, name) not in ("land", "loiter"):
                raise ValueError(f"{name} must be 'land' or 'loiter', not {getattr(self, name)!r}")
        if self.autopilot != "auto" and self.autopilot not in AUTOPILOTS:
            raise ValueError(f"autopilot must be 'auto', {' or '.join(map(repr, AUTOPILOTS))}, not {self.autopilot!r}")

    def hover_params(self) -> set[str]:
        """The parameter names the hover throttle may come from."""
        if self.hover_param != "auto":
            return {self.hover_param}
        return {a.hover_param for a in AUTOPILOTS.values()}


@dataclass(frozen=True)
class VehicleView:
    """What the state machine sees of the vehicle at one instant."""

    now: float  # wall (monotonic) time, s - for timeouts only
    heartbeat_age: float | None = None  # s since the vehicle's last heartbeat; None: never heard
    armed: bool = False
    custom_mode: int = 0  # the heartbeat's
    autopilot: int = PX4.mav_autopilot  # the heartbeat's MAV_AUTOPILOT
    landed: bool | None = None  # EXTENDED_SYS_STATE on ground; None: unknown
    position: np.ndarray | None = None  # NED, m
    velocity: np.ndarray | None = None  # NED, m/s
    telemetry_age: float | None = None  # s since the last attitude sample arrived
    features_age: float | None = None  # s since the last usable features arrived
    camera_fault: str | None = None  # why the camera stopped delivering frames (closed, bad header ...), if it did
    vehicle_time: float | None = None  # latest vehicle clock, s


@dataclass(frozen=True)
class Command:
    command: int
    params: tuple[float, float, float, float, float, float, float]
    confirmation: int = 0
    label: str = ""


@dataclass(frozen=True)
class ParamRequest:
    name: str


Action = Command | ParamRequest


@dataclass(frozen=True)
class Event:
    now: float
    kind: str  # "transition", "refused", "failsafe", "warning", "info"
    text: str
    src: str = ""
    dst: str = ""


@dataclass
class _Pending:
    command: Command
    attempts: int = 0
    sent_at: float = -math.inf
    result: int | None = None
    accepted_at: float | None = None


class OffboardMission:
    def __init__(self, cfg: MissionConfig) -> None:
        self.cfg = cfg
        self.phase = Phase.WAIT_VEHICLE
        self.hover_thrust: float | None = None
        self.outcome = ""  # completed / stopped / failsafe / handed_over / failed
        self.reason = ""
        self.events: list[Event] = []
        self._new_events: list[Event] = []
        self._actions: list[Action] = []
        self._pending: _Pending | None = None
        self._phase_since = math.nan
        self._started = math.nan
        self._stream_index = 0
        self.autopilot: Autopilot = AUTOPILOTS.get(cfg.autopilot, PX4)  # "auto": set by the first heartbeat
        self.params: dict[str, float] = {}  # the parameters read (hover throttle, checks)
        self._param_names: list[str] = []  # still to read
        self._param_attempts = 0
        self._param_sent = -math.inf
        self._stop: tuple[str, str, str] | None = None  # (outcome, reason, action)
        self._leave_target = "land"  # the autopilot mode leaving to ("land" / "hold")
        self._leave_tried_land = False
        self._climbed = False  # ArduPilot: MAV_CMD_NAV_TAKEOFF done (or not needed)
        self._settled_since: float | None = None
        self._servo_t0: float | None = None
        self.servo_time = 0.0  # vehicle seconds spent in servo
        self.hold_position: np.ndarray | None = None  # where to hold while leaving offboard
        # The handler of each phase that is not terminal, in the order the phases run.
        self._handlers: dict[Phase, Callable[[VehicleView], None]] = {
            Phase.WAIT_VEHICLE: self._step_wait_vehicle,
            Phase.STREAMS: self._step_streams,
            Phase.PARAMS: self._step_params,
            Phase.PRESTREAM: self._step_prestream,
            Phase.OFFBOARD: self._step_offboard,
            Phase.ARM: self._step_arm,
            Phase.TAKEOFF: self._step_takeoff,
            Phase.SERVO: self._step_servo,
            Phase.LEAVE: self._step_leave,
            Phase.LANDING: self._step_landing,
            Phase.DISARM: self._step_disarm,
        }

    # -- outputs the app reads -----------------------------------------------------------------------
    @property
    def done(self) -> bool:
        return self.phase in TERMINAL

    @property
    def streaming(self) -> bool:
        """Whether setpoints must be streamed now. ArduPilot: not before the take-off climb is done (in
        GUIDED an attitude target would take over from its take-off)."""
        if not self.autopilot.prestream:
            return self.phase in (Phase.SERVO, Phase.LEAVE) or (self.phase == Phase.TAKEOFF and self._climbed)
        return self.phase in (Phase.PRESTREAM, Phase.OFFBOARD, Phase.ARM, Phase.TAKEOFF, Phase.SERVO, Phase.LEAVE)

    def in_mode(self, v: VehicleView, mode: str) -> bool:
        """Whether the heartbeat shows the autopilot's ``mode`` ("offboard", "hold", "land")."""
        return self.autopilot.is_mode(v.custom_mode, mode)

    def mode_name(self, custom_mode: int) -> str:
        return self.autopilot.mode_name(custom_mode)

    @property
    def control(self) -> str:
        """What produces the setpoints: "idle" (zero rates/thrust: on the ground, disarmed), "takeoff",
        "servo" or "hover" (hold ``hold_position``: while leaving OFFBOARD, and before take-off when
        the vehicle is already armed - taking over in the air must never stream zero thrust)."""
        if self.phase == Phase.TAKEOFF:
            return "takeoff"
        if self.phase == Phase.SERVO:
            return "servo"
        if self.phase in (Phase.PRESTREAM, Phase.OFFBOARD, Phase.ARM, Phase.LEAVE) and self.hold_position is not None:
            return "hover"
        return "idle"

    def pop_events(self) -> list[Event]:
        out, self._new_events = self._new_events, []
        return out

    # -- inputs ---------------------------------------------------------------------------------------
    def on_ack(self, command: int, result: int) -> None:
        p = self._pending
        if p is not None and p.command.command == command and p.result is None:
            p.result = result

    def on_param(self, name: str, value: float) -> None:
        if self.phase != Phase.PARAMS or not self._param_names or name != self._param_names[0]:
            return
        hover = name == self._hover_param
        if hover and not (0.0 < value < 1.0 and math.isfinite(value)):
            self._event(self._phase_since, "warning", f"{name} = {value} is not a hover throttle in (0, 1)")
            self._param_attempts = 10**6  # fall back now (_step_params)
            return
        self.params[name] = float(value)
        self._param_names.pop(0)
        self._param_attempts = 0
        self._param_sent = -math.inf
        if hover:
            self.hover_thrust = float(value)

    @property
    def _hover_param(self) -> str:
        return self.autopilot.hover_param if self.cfg.hover_param == "auto" else self.cfg.hover_param

    def request_stop(self, reason: str) -> None:
        """Ctrl-C or end of mission: leave offboard per ``on_stop``."""
        if self._stop is None:
            self._stop = ("stopped", reason, self.cfg.on_stop)

    def failsafe(self, reason: str) -> None:
        """Something the app detected (controller failing ...): leave offboard per ``on_failsafe``."""
        if self._stop is None or self._stop[0] == "stopped":
            self._stop = ("failsafe", reason, self.cfg.on_failsafe)

    # -- the machine ----------------------------------------------------------------------------------
    def step(self, v: VehicleView) -> list[Action]:
        self._actions = []
        if math.isnan(self._started):
            self._started = v.now
            self._phase_since = v.now
        if self.done:
            return []
        if self.phase in (Phase.PRESTREAM, Phase.OFFBOARD, Phase.ARM):
            if v.armed and self.hold_position is None and v.position is not None:
                self.hold_position = np.asarray(v.position, dtype=float).copy()  # armed already: in the air?
            elif not v.armed:
                self.hold_position = None
        if self._check_global(v):
            self._handlers[self.phase](v)
        return self._actions

    def _check_global(self, v: VehicleView) -> bool:
        """Stop requests and failsafes that apply in several phases. False: the phase handler is skipped."""
        silent = v.heartbeat_age
        if self.phase != Phase.WAIT_VEHICLE and silent is not None and silent > self.cfg.heartbeat_timeout:
            self._finish(Phase.FAILED, "failed", f"vehicle lost: no heartbeat for {silent:.1f} s", v)
            return False
        if self.phase in (Phase.TAKEOFF, Phase.SERVO) and not self.in_mode(v, "offboard"):
            self._finish(
                Phase.DONE,
                "handed_over",
                f"vehicle left {self.autopilot.label('offboard')} by itself "
                f"(now {self.mode_name(v.custom_mode)}): not fighting it",
                v,
            )
            return False
        if self.phase in (Phase.TAKEOFF, Phase.SERVO) and not v.armed:
            self._finish(Phase.DONE, "handed_over", "vehicle disarmed by itself", v)
            return False
        if self._armed_phase() and self._stop is None:
            if v.telemetry_age is None or v.telemetry_age > self.cfg.telemetry_timeout:
                age = "never" if v.telemetry_age is None else f"{v.telemetry_age:.2f} s ago"
                self.failsafe(f"attitude telemetry lost (last {age})")
        if self._stop is not None and self.phase not in (Phase.LEAVE, Phase.LANDING, Phase.DISARM):
            outcome, reason, action = self._stop
            if self._armed_phase() or v.armed:
                self._begin_leave(v, action, outcome, reason)
            else:
                self._finish(Phase.DONE, outcome, reason, v)
            return False
        return True

    def _armed_phase(self) -> bool:
        return self.phase in (Phase.TAKEOFF, Phase.SERVO)

    # phase handlers
    def _step_wait_vehicle(self, v: VehicleView) -> None:
        if v.heartbeat_age is not None:
            if self.cfg.autopilot == "auto":
                found = autopilot_for(v.autopilot)
                if found is None:
                    self._finish(Phase.FAILED, "failed", f"unknown autopilot (HEARTBEAT autopilot = {v.autopilot}): "
                                 f"set [app] autopilot to one of {', '.join(AUTOPILOTS)}", v)
                    return
                self.autopilot = found
            if self.cfg.output not in self.autopilot.outputs:
                self._finish(Phase.FAILED, "failed", f"{self.autopilot.name} takes no {self.cfg.output!r} setpoints "
                             f"(it takes {', '.join(self.autopilot.outputs)}): set [app] output", v)
                return
            self._param_names = [self._hover_param, *self.autopilot.required_params(self.cfg.output)]
            self._goto(Phase.STREAMS, f"vehicle heartbeat received ({self.autopilot.name})", v)
        elif v.now - self._phase_since > self.cfg.vehicle_timeout:
            self._finish(Phase.FAILED, "failed", f"no vehicle heartbeat within {self.cfg.vehicle_timeout:.0f} s", v)

    def _step_streams(self, v: VehicleView) -> None:
        while self._stream_index < len(self.cfg.streams):
            msg_id, rate = self.cfg.streams[self._stream_index]
            interval_us = 1e6 / rate if rate > 0 else -1.0
            cmd = Command(
                MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), interval_us, 0, 0, 0, 0, 0), label=f"msg {msg_id}"
            )
            state = self._run(cmd, v)
            if state == "pending":
                return
            if state != "accepted":  # not fatal: the vehicle may stream it anyway
                self._event(v.now, "warning", f"stream request for message {msg_id} at {rate:g} Hz: {state}")
            self._pending = None
            self._stream_index += 1
        self._goto(Phase.PARAMS, f"{len(self.cfg.streams)} stream rate(s) requested", v)

    def _step_params(self, v: VehicleView) -> None:
        for name, value in self.params.items():
            why = self.autopilot.check_param(name, value)
            if why is not None:
                self._event(v.now, "refused", why)
                self._finish(Phase.FAILED, "failed", why, v)
                return
        if not self._param_names:
            self._goto(Phase.PRESTREAM, ", ".join(f"{k} = {x:g}" for k, x in self.params.items()), v)
            return
        name = self._param_names[0]
        if v.now - self._param_sent >= self.cfg.command_timeout:
            if self._param_attempts > self.cfg.command_retries:
                if name != self._hover_param:
                    self._finish(Phase.FAILED, "failed", f"{name} not received (needed to check it)", v)
                elif self.cfg.hover_fallback is None:
                    self._finish(Phase.FAILED, "failed", f"{name} not received", v)
                else:
                    self.hover_thrust = self.cfg.hover_fallback
                    self._event(v.now, "warning", f"{name} not received; using {self.hover_thrust}")
                    self._param_names.pop(0)
                    self._param_attempts = 0
                return
            self._actions.append(ParamRequest(name))
            self._param_attempts += 1
            self._param_sent = v.now

    def _step_prestream(self, v: VehicleView) -> None:
        if not self.autopilot.prestream:
            self._goto(Phase.OFFBOARD, f"{self.autopilot.name} needs no setpoints before the mode switch", v)
        elif v.now - self._phase_since >= self.cfg.prestream_time:
            self._goto(Phase.OFFBOARD, f"setpoints streamed for {self.cfg.prestream_time:.1f} s", v)

    def _set_mode(self, mode: str) -> Command:
        label = self.autopilot.label(mode)
        return Command(MAV_CMD_DO_SET_MODE, (*self.autopilot.set_mode_params(mode), 0, 0, 0, 0), label=label)

    def _step_offboard(self, v: VehicleView) -> None:
        name = self.autopilot.label("offboard")
        if self.in_mode(v, "offboard") and self._pending is None:
            self._goto(Phase.ARM, f"vehicle already in {name}", v)
            return
        state = self._run(self._set_mode("offboard"), v, confirmed=self.in_mode(v, "offboard"))
        if state == "accepted":
            self._pending = None
            self._goto(Phase.ARM, f"vehicle in {name}", v)
        elif state != "pending":
            self._event(v.now, "refused", f"{name}: {state}")
            self._finish(Phase.FAILED, "failed", f"{name} refused by the vehicle: {state}", v)

    def _step_arm(self, v: VehicleView) -> None:
        if v.armed and self._pending is None:
            self._goto(Phase.TAKEOFF, "vehicle already armed", v)
            return
        if not self.cfg.arm:
            if v.now - self._phase_since > self.cfg.mode_confirm_timeout:
                self._finish(Phase.FAILED, "failed", "vehicle not armed and arming is disabled (arm = false)", v)
            return
        cmd = Command(MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0, 0, 0, 0, 0, 0), label="arm")
        state = self._run(cmd, v, confirmed=v.armed)
        if state == "accepted":
            self._pending = None
            self._climbed = False
            self._goto(Phase.TAKEOFF, "vehicle armed", v)
        elif state != "pending":
            # on the ground and disarmed: stopping the setpoints is enough, PX4 drops out of OFFBOARD
            self._event(v.now, "refused", f"arm: {state}")
            self._finish(Phase.FAILED, "failed", f"arming refused by the vehicle: {state}", v)

    def _step_takeoff(self, v: VehicleView) -> None:
        if v.now - self._phase_since > self.cfg.takeoff_timeout:
            self.failsafe(f"start pose not reached within {self.cfg.takeoff_timeout:.0f} s")
            return
        if v.position is None or v.velocity is None or v.vehicle_time is None:
            return
        if not self._climbed and not self._climb(v, v.position):
            return
        err = float(np.linalg.norm(np.asarray(v.position) - np.asarray(self.cfg.start_position)))
        speed = float(np.linalg.norm(v.velocity))
        if err <= self.cfg.takeoff_tolerance and speed <= self.cfg.takeoff_speed_tolerance:
            if self._settled_since is None:
                self._settled_since = v.vehicle_time
            elif v.vehicle_time - self._settled_since >= self.cfg.takeoff_settle:
                self._servo_t0 = v.vehicle_time
                self._goto(Phase.SERVO, f"at the start pose ({err:.2f} m, {speed:.2f} m/s)", v)
        else:
            self._settled_since = None

    def _climb(self, v: VehicleView, position: np.ndarray) -> bool:
        """ArduPilot: MAV_CMD_NAV_TAKEOFF to the start height (relative to home, the local origin) and
        wait until the vehicle is within ``takeoff_tolerance`` of it. True once done (or not needed)."""
        height = -float(self.cfg.start_position[2])
        first = self._pending is None or self._pending.command.command != MAV_CMD_NAV_TAKEOFF
        if first and (not self.autopilot.takeoff_command or v.landed is False or height <= 0.0):
            self._climbed = True  # nothing to climb, or in the air already when the phase began
            return True
        cmd = Command(MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, height), label=f"takeoff to {height:g} m")
        state = self._run(cmd, v)
        if state not in ("pending", "accepted"):
            self._event(v.now, "refused", f"take-off: {state}")
            self.failsafe(f"take-off refused by the vehicle: {state}")
            return False
        if -float(position[2]) >= height - self.cfg.takeoff_tolerance:
            self._pending = None
            self._climbed = True
            self._event(v.now, "info", f"take-off climb done at {-float(position[2]):.2f} m; setpoints from now on")
            return True
        return False

    def _step_servo(self, v: VehicleView) -> None:
        if v.vehicle_time is not None and self._servo_t0 is not None:
            self.servo_time = v.vehicle_time - self._servo_t0
        if self.cfg.servo_duration is not None and self.servo_time >= self.cfg.servo_duration:
            self._stop = ("completed", f"servo for {self.servo_time:.1f} s (mission end)", self.cfg.on_stop)
            self._begin_leave(v, self.cfg.on_stop, *self._stop[:2])
            return
        age = v.features_age if v.features_age is not None else v.now - self._phase_since
        if age > self.cfg.features_lost_timeout:
            what = "never received" if v.features_age is None else f"lost for {age:.1f} s"
            why = "" if v.camera_fault is None else f" ({v.camera_fault})"
            self._begin_leave(v, self.cfg.on_failsafe, "failsafe", f"features {what}{why}")

    def _begin_leave(self, v: VehicleView, action: str, outcome: str, reason: str) -> None:
        self.outcome, self.reason = outcome, reason
        self._stop = (outcome, reason, action)
        self._pending = None
        self._leave_target = "land" if action == "land" else "hold"
        self._leave_tried_land = action == "land"
        if v.position is not None:
            self.hold_position = np.asarray(v.position, dtype=float).copy()
        if outcome == "failsafe":
            self._event(v.now, "failsafe", reason)
        self._goto(Phase.LEAVE, f"{reason} -> {self.autopilot.label(self._leave_target)}", v)

    def _step_leave(self, v: VehicleView) -> None:
        target = self._leave_target
        name = self.autopilot.label(target)
        if not v.armed and not self.in_mode(v, "offboard"):
            self._finish(Phase.DONE, self.outcome, f"{self.reason}; vehicle disarmed", v)
            return
        state = self._run(self._set_mode(target), v, confirmed=self.in_mode(v, target))
        if state == "pending":
            return
        if state == "accepted":
            self._pending = None
            if target == "land":
                self._goto(Phase.LANDING, f"vehicle in {name}", v)
            elif v.landed:
                self._goto(Phase.DISARM, f"vehicle in {name}, on the ground", v)
            else:
                self._finish(Phase.DONE, self.outcome, f"{self.reason}; vehicle holding in {name} (armed)", v)
            return
        # refused or no answer: try LAND if the hold failed, otherwise give up and stop streaming
        self._event(v.now, "refused", f"{name}: {state}")
        self._pending = None
        if not self._leave_tried_land:
            self._leave_tried_land = True
            self._leave_target = "land"
            return
        self._finish(
            Phase.FAILED,
            "failed",
            f"{self.reason}; could not leave {self.autopilot.label('offboard')} ({state}): "
            "setpoints stopped, the vehicle's offboard-loss failsafe takes over",
            v,
        )

    def _step_landing(self, v: VehicleView) -> None:
        if not v.armed:
            self._finish(Phase.DONE, self.outcome, f"{self.reason}; landed, vehicle disarmed itself", v)
        elif v.landed:
            self._goto(Phase.DISARM, "landed", v)
        elif v.now - self._phase_since > self.cfg.land_timeout:
            self._finish(
                Phase.DONE, self.outcome, f"{self.reason}; still landing after {self.cfg.land_timeout:.0f} s", v
            )

    def _step_disarm(self, v: VehicleView) -> None:
        if not v.armed:
            self._finish(Phase.DONE, self.outcome, f"{self.reason}; landed and disarmed", v)
            return
        cmd = Command(MAV_CMD_COMPONENT_ARM_DISARM, (0.0, 0, 0, 0, 0, 0, 0), label="disarm")
        state = self._run(cmd, v, confirmed=not v.armed)
        if state in ("pending", "accepted"):
            return  # accepted: wait for the heartbeat to show it
        self._event(v.now, "refused", f"disarm: {state}")
        self._finish(Phase.DONE, self.outcome, f"{self.reason}; disarm refused ({state})", v)

    # -- helpers --------------------------------------------------------------------------------------
    def _run(self, cmd: Command, v: VehicleView, confirmed: bool | None = None) -> str:
        """Drive one command: send, retry, wait for the ACK (and ``confirmed`` when given).

        Returns "pending", "accepted" or a refusal text with the MAV_RESULT name.
        """
        p = self._pending
        if p is None or p.command.command != cmd.command or p.command.params != cmd.params:
            p = self._pending = _Pending(cmd)
        if p.result is not None:
            if p.result == MAV_RESULT_IN_PROGRESS:
                p.result = None
                p.sent_at = v.now  # keep waiting, no resend
                return "pending"
            if p.result != MAV_RESULT_ACCEPTED:
                return result_name(p.result)
            if p.accepted_at is None:
                p.accepted_at = v.now
            if confirmed is None or confirmed:
                return "accepted"
            if v.now - p.accepted_at > self.cfg.mode_confirm_timeout:
                return f"accepted, but the heartbeat did not confirm it within {self.cfg.mode_confirm_timeout:.1f} s"
            return "pending"
        if v.now - p.sent_at >= self.cfg.command_timeout:
            if p.attempts > self.cfg.command_retries:
                return f"no COMMAND_ACK after {p.attempts} attempts"
            self._actions.append(Command(cmd.command, cmd.params, confirmation=min(p.attempts, 255), label=cmd.label))
            p.attempts += 1
            p.sent_at = v.now
        return "pending"

    def _goto(self, phase: Phase, reason: str, v: VehicleView) -> None:
        src = self.phase
        self.phase = phase
        self._phase_since = v.now
        if phase != Phase.TAKEOFF:
            self._settled_since = None
        self._event(v.now, "transition", reason, src.value, phase.value)

    def _finish(self, phase: Phase, outcome: str, reason: str, v: VehicleView) -> None:
        self.outcome, self.reason = outcome, reason
        self._pending = None
        self._goto(phase, reason, v)

    def _event(self, now: float, kind: str, text: str, src: str = "", dst: str = "") -> None:
        ev = Event(now, kind, text, src, dst)
        self.events.append(ev)
        self._new_events.append(ev)
        if kind == "transition":
            log.info("%s -> %s: %s", src, dst, text)
        elif kind in ("refused", "failsafe", "warning"):
            log.warning("%s: %s", kind, text)
        else:
            log.info("%s", text)

