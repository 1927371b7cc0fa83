"""Decoding the vehicle's MAVLink telemetry into estimator samples and vehicle status.

:class:`Telemetry` is a link listener and a pure parser: no I/O and no clock of its own. Samples
(:mod:`offboard.core.estimate`), step markers, camera triggers, heartbeats, ACKs, parameters and status texts
go to a :class:`TelemetryListener`: the app acts on them, ``offboard.analysis.replay`` feeds its estimator
from a record with the same parser.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from offboard.app.events import decode_event, refusal_reason
from offboard.app.link import sender
from offboard.core.estimate import AttitudeSample, ImuSample, OdometrySample, PositionSample, Sample
from offboard.core.geometry import quat_to_rot
from offboard.records.stamps import ms_to_s

MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_LANDED_STATE_ON_GROUND = 1
MAV_FRAME_BODY_FRD = 12
MAV_FRAME_BODY_NED = 8
GCS_OR_COMPANION_TYPES = {6, 18, 26, 27}  # GCS, ONBOARD_CONTROLLER, GIMBAL, ADSB: not a vehicle


def _unit_quaternion(q: Sequence[float]) -> np.ndarray | None:
    """``q / |q|`` of a message's four floats (the very floats of ``np.array(q) / |q|``, element for element: a
    numpy norm and division cost ~20x more on 4 floats); None unless 0.5 < |q| < 1.5 (NaN included)."""
    n = math.hypot(*q)
    if not 0.5 < n < 1.5:
        return None
    return np.array([float(x) / n for x in q])


class TelemetryListener:
    """What :class:`Telemetry` hands on, and the clock it stamps arrivals with: a small explicit interface
    (``OffboardApp`` acts on it; ``offboard.analysis.replay`` feeds the estimator and keeps the parameters). Every
    method is a no-op here."""

    def time(self) -> float:
        """Now on the host's clock (the event loop's), for ``heartbeat_at`` / ``attitude_at``."""
        return 0.0

    def on_sample(self, sample: Sample, state: bool) -> None:
        """A finite sample for the estimator; ``state``: a state message (not position-only)."""

    def on_step_marker(self, t: float) -> None:
        """SYSTEM_TIME: the built-in sim's end-of-step marker in lockstep (``t`` may be 0: the first one)."""

    def on_camera_trigger(self, seq: int, t: float) -> None:
        """CAMERA_TRIGGER: frame ``seq`` of the pose at vehicle time ``t`` exists (the built-in sim's camera)."""

    def on_heartbeat(self) -> None: ...

    def on_ack(self, command: int, result: int) -> None: ...

    def on_param(self, name: str, value: float) -> None: ...

    def on_statustext(self, severity: int, text: str) -> None: ...


class Telemetry:
    """Link listener: parses the vehicle's messages into samples and status (latest-value slots).

    Pure parsing: no I/O and no clock of its own; what it finds goes to ``listener`` (a
    :class:`TelemetryListener`). Only messages from ``target`` = (system, component; 0 = any) count.
    """

    def __init__(self, target: tuple[int, int], listener: TelemetryListener) -> None:
        self.listener = listener
        self.target = (int(target[0]), int(target[1]))
        self.heartbeat_at: float | None = None  # listener time
        self.armed = False
        self.custom_mode = 0
        self.autopilot: int | None = None  # the heartbeat's MAV_AUTOPILOT
        self.landed: bool | None = None
        self.position: np.ndarray | None = None
        self.velocity_ned: np.ndarray | None = None
        self.attitude_at: float | None = None  # listener time of the last attitude sample
        self.vehicle_time: float | None = None  # newest vehicle timestamp seen
        self.rejected = 0
        self.statustext: list[str] = []
        self._handlers: dict[str, Callable[[Any], None] | None] = {}  # message type -> _on_<type>

    def __call__(self, msg: Any) -> None:
        system, component = sender(msg)
        if system != self.target[0] or (self.target[1] != 0 and component != self.target[1]):
            return
        kind = msg.get_type()
        try:
            handler = self._handlers[kind]
        except KeyError:
            handler = self._handlers[kind] = getattr(self, "_on_" + kind.lower(), None)
        if handler is not None:
            handler(msg)

    def _clock(self, t: float) -> None:
        if self.vehicle_time is None or t > self.vehicle_time:
            self.vehicle_time = t

    def _sample(self, sample: Sample, values: tuple[float, ...], *, state: bool) -> bool:
        """Hands ``sample`` on if its time and ``values`` (the message fields its arrays are made of) are finite."""
        if not all(map(math.isfinite, values)) or not math.isfinite(sample.t):
            self.rejected += 1
            return False
        self._clock(sample.t)
        self.listener.on_sample(sample, state)
        return True

    def _on_heartbeat(self, msg: Any) -> None:
        if msg.type in GCS_OR_COMPANION_TYPES:
            return
        self.heartbeat_at = self.listener.time()
        self.autopilot = msg.autopilot
        self.armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        self.custom_mode = msg.custom_mode
        self.listener.on_heartbeat()

    def _on_command_ack(self, msg: Any) -> None:
        self.listener.on_ack(msg.command, msg.result)

    def _on_param_value(self, msg: Any) -> None:
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id
        self.listener.on_param(name, float(msg.param_value))

    def _on_extended_sys_state(self, msg: Any) -> None:
        self.landed = msg.landed_state == MAV_LANDED_STATE_ON_GROUND

    def _on_statustext(self, msg: Any) -> None:
        text = msg.text.rstrip("\x00") if isinstance(msg.text, str) else str(msg.text)
        self.statustext.append(text)
        self.listener.on_statustext(int(msg.severity), text)

    def _on_unknown_410(self, msg: Any) -> None:  # EVENT (PX4's refusal reasons; pymavlink has no class for it)
        event = decode_event(msg)
        text = refusal_reason(msg)
        if event is not None and text is not None:
            self.statustext.append(text)
            self.listener.on_statustext(event.level, text)

    def _on_system_time(self, msg: Any) -> None:
        t = ms_to_s(msg.time_boot_ms)
        self._clock(t)
        self.listener.on_step_marker(t)

    def _on_camera_trigger(self, msg: Any) -> None:
        self.listener.on_camera_trigger(int(msg.seq), msg.time_usec * 1e-6)

    def _on_highres_imu(self, msg: Any) -> None:
        t = msg.time_usec * 1e-6
        acc, gyro = (msg.xacc, msg.yacc, msg.zacc), (msg.xgyro, msg.ygyro, msg.zgyro)
        self._sample(ImuSample(t, np.array(acc), np.array(gyro)), acc + gyro, state=True)

    def _on_attitude_quaternion(self, msg: Any) -> None:
        t = ms_to_s(msg.time_boot_ms)
        q_unit = _unit_quaternion((msg.q1, msg.q2, msg.q3, msg.q4))
        if q_unit is None:
            self.rejected += 1
            return
        w = (msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        if self._sample(AttitudeSample(t, q_unit, np.array(w)), w, state=True):  # q is finite: 0.5 < |q| < 1.5
            self.attitude_at = self.listener.time()

    def _on_local_position_ned(self, msg: Any) -> None:
        t = ms_to_s(msg.time_boot_ms)
        values = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
        pos, vel = np.array(values[:3]), np.array(values[3:])
        if all(map(math.isfinite, values)):
            self.position, self.velocity_ned = pos, vel
        self._sample(PositionSample(t, pos, vel), values, state=False)

    def _on_odometry(self, msg: Any) -> None:
        t = msg.time_usec * 1e-6
        q = _unit_quaternion(msg.q)
        if q is None:
            self.rejected += 1
            return
        values = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        pos = np.array(values[:3])
        vel = np.array(values[3:6])
        if msg.child_frame_id not in (MAV_FRAME_BODY_FRD, MAV_FRAME_BODY_NED):
            vel = quat_to_rot(q).T @ vel  # given in the local frame (finite with q and the given velocity)
        sample = OdometrySample(t, pos, q, vel, np.array(values[6:]))
        if self._sample(sample, values, state=True):
            self.attitude_at = self.listener.time()
            if self.position is None:
                self.position, self.velocity_ned = pos, quat_to_rot(q) @ vel
