"""A scripted PX4-like (or ArduCopter-like) vehicle for the app's tests: real UDP on 127.0.0.1, real pymavlink bytes.

Not the built-in simulator (``python -m sim_bridge``): a small, fast stand-in whose behaviour each test
can script (refuse a command, drop ACKs, withhold a parameter, leave OFFBOARD by itself ...).

- Binds 127.0.0.1:0 and replies to the last sender (the app connects with ``udpout:127.0.0.1:PORT``).
- HEARTBEAT (10 Hz), ATTITUDE_QUATERNION, HIGHRES_IMU, LOCAL_POSITION_NED, EXTENDED_SYS_STATE at the
  rates SET_MESSAGE_INTERVAL asks for; COMMAND_ACK for 176/400/511; PARAM_VALUE for MPC_THR_HOVER.
- Physics: ``sim_bridge.plant.X4Plant`` at 250 Hz in real time. OFFBOARD: SET_ATTITUDE_TARGET
  (type_mask 128) through a rate loop ``dw/dt = P (w_sp - w)`` (P = 20, 20, 5 1/s) and the thrust curve
  ``T = m g u / MPC_THR_HOVER``; SET_ACTUATOR_CONTROL_TARGET group 0 (full scales) and 200 (N m, N).
  AUTO.LOITER freezes the vehicle level in place; AUTO.LAND descends at 2 m/s; on the ground it
  auto-disarms after 2 s. Offboard loss (no setpoint for 0.5 s) -> AUTO.LOITER.
- PX4's rule: OFFBOARD is refused (DENIED) unless setpoints have been streaming for >= 0.5 s.
- ``Script(autopilot="ardupilot")``: HEARTBEAT autopilot 3 and ArduCopter mode numbers (GUIDED 4 takes
  the setpoints, LOITER 5, LAND 9, STABILIZE 0 at start); GUIDED is never refused; MAV_CMD_NAV_TAKEOFF
  (armed, on the ground, GUIDED) climbs kinematically at 1 m/s to param7 m, and an attitude target
  during the climb ends it (``takeover_height``: the height of the first one in GUIDED); parameters
  MOT_THST_HOVER and
  GUID_OPTIONS (bit 3 clear: thrust would be a climb rate - counted in ``climb_rate_setpoints``).
"""

from __future__ import annotations

import asyncio
import math
import os
import time
from dataclasses import dataclass, field

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.core.geometry import euler_to_quat, quat_to_rot
from offboard.core.vehicle import PlantState, VehicleParams
from sim_bridge.plant import X4Plant

E3 = np.array([0.0, 0.0, 1.0])
OFFBOARD = (6, 0)
LOITER = (4, 3)
LAND = (4, 6)
POSCTL = (3, 0)
PX4_MODES = {"offboard": OFFBOARD, "hold": LOITER, "land": LAND, "start": POSCTL}
ARDUPILOT_MODES = {"offboard": 4, "hold": 5, "land": 9, "start": 0}  # GUIDED, LOITER, LAND, STABILIZE


@dataclass
class Script:
    hover_param: float | None = 0.42  # None: never answer the PARAM request
    refuse: dict[int, int] = field(default_factory=dict)  # command -> MAV_RESULT to answer instead
    drop_acks: dict[int, int] = field(default_factory=dict)  # command -> how many first ACKs to drop
    ack_only: set[int] = field(default_factory=set)  # accept but do not act (never confirm in heartbeat)
    offboard_loss_timeout: float = 0.5
    heartbeat_hz: float = 10.0
    rate_p: tuple[float, float, float] = (20.0, 20.0, 5.0)
    autopilot: str = "px4"  # or "ardupilot"
    guid_options: int = 8  # ArduPilot GUID_OPTIONS (bit 3: SET_ATTITUDE_TARGET thrust is thrust)


class ScriptedVehicle(asyncio.DatagramProtocol):
    DT = 0.004

    def __init__(self, script: Script | None = None, position=(0.0, 0.0, 0.0), yaw: float = 0.0) -> None:
        self.script = script or Script()
        self.vp = VehicleParams(0.6, np.diag([0.4, 0.4, 0.6]), 10.0, 0.25, 0.01)
        self.plant = X4Plant(self.vp)
        self.state = PlantState(np.array(position, float), np.zeros(3), euler_to_quat(0.0, 0.0, yaw), np.zeros(3), 0.0)
        self.enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.transport: asyncio.DatagramTransport | None = None
        self.peer = None
        self.armed = False
        self.ardupilot = self.script.autopilot == "ardupilot"
        self.modes = ARDUPILOT_MODES if self.ardupilot else PX4_MODES
        self.mode = self.modes["start"]
        self.takeoff_alt: float | None = None  # ArduPilot NAV_TAKEOFF climbing to this height
        self.takeover_height: float | None = None
        self.climb_rate_setpoints = 0
        self.timesync_replies: list = []  # (ts1 we sent, tc1) of the app's answers to our TIMESYNC requests
        self.intervals: dict[int, float] = {105: 0.02, 31: 0.02, 32: 0.02, 245: 0.2}
        self._next_send: dict[int, float] = {}
        self.received: list = []  # every message from the app
        self.commands: list = []  # COMMAND_LONGs
        self.setpoints: list = []  # (vehicle time, msg)
        self.mode_log: list[tuple[float, tuple[int, int]]] = []
        self.setpoint_since: float | None = None
        self.last_setpoint: float | None = None
        self.rates_sp = np.zeros(3)
        self.thrust_sp = 0.0  # N
        self.torque_sp: np.ndarray | None = None
        self.ground_since: float | None = 0.0
        self._acks_dropped: dict[int, int] = {}
        self.sent_at: dict[int, float] = {}  # state time (ms) -> perf_counter of its first telemetry message
        self.latencies: list[float] = []  # s: telemetry for t out -> setpoint stamped t back
        self._task: asyncio.Task | None = None

    # -- lifecycle ------------------------------------------------------------------------------------
    async def start(self) -> int:
        loop = asyncio.get_running_loop()
        self.transport, _ = await loop.create_datagram_endpoint(lambda: self, local_addr=("127.0.0.1", 0))
        self._task = asyncio.create_task(self._run())
        return self.port

    @property
    def port(self) -> int:
        return self.transport.get_extra_info("sockname")[1]

    async def stop(self) -> None:
        if self._task:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
        if self.transport:
            self.transport.close()

    @property
    def t(self) -> float:
        return self.state.time

    @property
    def on_ground(self) -> bool:
        return self.state.position[2] >= -1e-6

    def set_mode(self, mode: tuple[int, int] | int) -> None:
        if mode != self.mode:
            self.mode = mode
            self.mode_log.append((self.t, mode))

    # -- io -------------------------------------------------------------------------------------------
    def send(self, msg) -> None:
        if self.peer is None or self.transport is None:
            return
        buf = msg.pack(self.enc)
        self.enc.seq = (self.enc.seq + 1) % 256
        self.transport.sendto(bytes(buf), self.peer)

    def datagram_received(self, data: bytes, addr) -> None:
        self.peer = addr
        for msg in self.parser.parse_buffer(data) or []:
            if msg.get_type() == "BAD_DATA":
                continue
            self.received.append(msg)
            handler = getattr(self, "_on_" + msg.get_type().lower(), None)
            if handler:
                handler(msg)

    def _ack(self, command: int, result: int) -> None:
        drop = self.script.drop_acks.get(command, 0)
        if self._acks_dropped.get(command, 0) < drop:
            self._acks_dropped[command] = self._acks_dropped.get(command, 0) + 1
            return
        self.send(mavlink.MAVLink_command_ack_message(command, result))

    def _on_command_long(self, msg) -> None:
        self.commands.append(msg)
        c = msg.command
        if c in self.script.refuse:
            self._ack(c, self.script.refuse[c])
            return
        if c == 511:
            self.intervals[int(msg.param1)] = msg.param2 * 1e-6 if msg.param2 > 0 else 0.0
            self._ack(c, 0)
        elif c == 22 and self.ardupilot:
            if not (self.armed and self.on_ground and self.mode == self.modes["offboard"]):
                self._ack(c, mavlink.MAV_RESULT_DENIED)
                return
            self._ack(c, 0)
            self.takeoff_alt = float(msg.param7)
        elif c == 176:
            mode = int(msg.param2) if self.ardupilot else (int(msg.param2), int(msg.param3))
            if mode == OFFBOARD and not self.ardupilot:
                streaming = self.setpoint_since is not None and self.t - self.setpoint_since >= 0.5
                if not streaming:
                    self._ack(c, mavlink.MAV_RESULT_DENIED)
                    return
            self._ack(c, 0)
            if c not in self.script.ack_only:
                self.set_mode(mode)
        elif c == 400:
            if msg.param1 == 1.0:
                self._ack(c, 0)
                if c not in self.script.ack_only:
                    self.armed = True
            else:
                if not self.on_ground and msg.param2 != 21196:
                    self._ack(c, mavlink.MAV_RESULT_DENIED)
                    return
                self._ack(c, 0)
                self.armed = False
        else:
            self._ack(c, mavlink.MAV_RESULT_UNSUPPORTED)

    def _on_param_request_read(self, msg) -> None:
        hover = "MOT_THST_HOVER" if self.ardupilot else "MPC_THR_HOVER"
        if msg.param_id == hover and self.script.hover_param is not None:
            self.send(mavlink.MAVLink_param_value_message(hover.encode(), self.script.hover_param, 9, 2, 0))
        elif msg.param_id == "GUID_OPTIONS" and self.ardupilot:
            self.send(mavlink.MAVLink_param_value_message(b"GUID_OPTIONS", float(self.script.guid_options), 6, 2, 1))

    def _setpoint_arrived(self, msg) -> None:
        stamp = getattr(msg, "time_boot_ms", None)
        stamp = round(msg.time_usec / 1000) if stamp is None else stamp
        sent = self.sent_at.pop(stamp, None)
        if sent is not None:
            self.latencies.append(time.perf_counter() - sent)
        if self.last_setpoint is None or self.t - self.last_setpoint > 0.3:
            self.setpoint_since = self.t
        self.last_setpoint = self.t
        self.setpoints.append((self.t, msg))

    def _on_timesync(self, msg) -> None:
        if msg.tc1 != 0:
            self.timesync_replies.append((msg.ts1, msg.tc1))

    def _on_set_attitude_target(self, msg) -> None:
        self._setpoint_arrived(msg)
        if self.ardupilot and self.mode == self.modes["offboard"]:
            if self.takeover_height is None:
                self.takeover_height = -float(self.state.position[2])
            self.takeoff_alt = None  # Copter: an attitude target replaces the take-off
            if not self.script.guid_options & 8:
                self.climb_rate_setpoints += 1
        if msg.type_mask == 128:
            self.rates_sp = np.array([msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate])
            self.thrust_sp = self.vp.mass * self.vp.gravity * min(max(msg.thrust, 0.0), 1.0) / self._hover
            self.torque_sp = None

    def _on_set_actuator_control_target(self, msg) -> None:
        self._setpoint_arrived(msg)
        c = np.array(msg.controls[:4])
        if msg.group_mlx == 200:
            self.torque_sp, self.thrust_sp = c[:3].copy(), float(c[3])
        elif msg.group_mlx == 0:
            full = self.vp.mass * self.vp.gravity / self._hover
            scale = np.array([self.vp.arm, self.vp.arm, self.vp.kappa]) * full / 2.0
            self.torque_sp, self.thrust_sp = np.clip(c[:3], -1, 1) * scale, full * min(max(c[3], 0.0), 1.0)

    @property
    def _hover(self) -> float:
        return self.script.hover_param or 0.5

    # -- simulation -----------------------------------------------------------------------------------
    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        next_hb = 0.0
        while True:
            now = loop.time()
            steps = 0
            while next_t <= now and steps < 10:
                self._step()
                next_t += self.DT
                steps += 1
            if next_t < now:
                next_t = now
            if self.t >= next_hb:
                self._heartbeat()
                next_hb = self.t + 1.0 / self.script.heartbeat_hz
            self._telemetry()
            await asyncio.sleep(max(0.0, next_t - loop.time()))

    def _heartbeat(self) -> None:
        if self.ardupilot:
            autopilot, custom = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, self.mode
        else:
            main, sub = self.mode
            autopilot, custom = mavlink.MAV_AUTOPILOT_PX4, (main << 16) | (sub << 24)
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        self.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, autopilot, base, custom, 4, 3))
        if round(self.t * 1e3) % 1000 < round(1e3 / self.script.heartbeat_hz):  # about once a second, as PX4
            self.send(mavlink.MAVLink_timesync_message(0, round(self.t * 1e9)))

    def _telemetry(self) -> None:
        for msg_id, interval in self.intervals.items():
            if interval <= 0:
                continue
            due = self._next_send.get(msg_id, 0.0)
            if self.t + 1e-9 < due:
                continue
            self._next_send[msg_id] = max(due + interval, self.t)
            self.send(self._message(msg_id))
            if msg_id in (31, 105):
                self.sent_at.setdefault(round(self.t * 1e3), time.perf_counter())

    def _message(self, msg_id: int):
        s = self.state
        t_ms, t_us = round(s.time * 1e3), round(s.time * 1e6)
        if msg_id == 31:
            return mavlink.MAVLink_attitude_quaternion_message(t_ms, *s.quaternion, *s.omega)
        if msg_id == 105:
            acc = -self.thrust_applied / self.vp.mass * E3 if not self.on_ground else -self.vp.gravity * E3
            return mavlink.MAVLink_highres_imu_message(t_us, *acc, *s.omega, 0, 0, 0, 1013, 0, 0, 20, 0x3F)
        if msg_id == 32:
            return mavlink.MAVLink_local_position_ned_message(t_ms, *s.position, *(s.rotation @ s.velocity))
        if msg_id == 245:
            landed = mavlink.MAV_LANDED_STATE_ON_GROUND if self.on_ground else mavlink.MAV_LANDED_STATE_IN_AIR
            return mavlink.MAVLink_extended_sys_state_message(0, landed)
        return mavlink.MAVLink_system_time_message(0, t_ms)

    thrust_applied = 0.0

    def _step(self) -> None:
        dt = self.DT
        s = self.state
        offboard = self.mode == self.modes["offboard"]
        if (
            offboard
            and not self.ardupilot
            and self.last_setpoint is not None
            and self.t - self.last_setpoint > self.script.offboard_loss_timeout
        ):
            self.set_mode(LOITER)
        climbing = offboard and self.takeoff_alt is not None
        if climbing and -s.position[2] >= self.takeoff_alt:
            self.takeoff_alt, climbing = None, False
        if not self.armed:
            thrust, torque = 0.0, np.zeros(3)
        elif offboard and not climbing and self.last_setpoint is not None:
            inertia = self.vp.inertia
            w = s.omega
            if self.torque_sp is not None:
                torque = self.torque_sp
            else:
                torque = inertia @ (np.array(self.script.rate_p) * (self.rates_sp - w)) + np.cross(w, inertia @ w)
            thrust = self.thrust_sp
        else:  # LOITER / LAND / POSCTL / take-off: a kinematic autopilot - level, and hold, descend or climb
            yaw = math.atan2(s.rotation[1, 0], s.rotation[0, 0])
            s.quaternion = euler_to_quat(0.0, 0.0, yaw)
            s.omega = np.zeros(3)
            vz = 2.0 if self.mode == self.modes["land"] and not self.on_ground else (-1.0 if climbing else 0.0)
            s.velocity = np.array([0.0, 0.0, vz])
            s.position = s.position + dt * s.velocity
            s.position[2] = min(s.position[2], 0.0)
            self.state = PlantState(s.position, s.velocity, s.quaternion, s.omega, s.time + dt)
            self.thrust_applied = self.vp.mass * self.vp.gravity
            self._ground_logic()
            return
        self.thrust_applied = thrust
        nxt = self.plant.step_wrench(s, dt, thrust, torque)
        if nxt.position[2] >= 0.0:  # the ground: no sinking, no bouncing
            nxt.position[2] = 0.0
            v_ned = quat_to_rot(nxt.quaternion) @ nxt.velocity
            if v_ned[2] > 0:
                nxt.velocity = np.zeros(3)
                nxt.omega = np.zeros(3)
                yaw = math.atan2(nxt.rotation[1, 0], nxt.rotation[0, 0])
                nxt.quaternion = euler_to_quat(0.0, 0.0, yaw)
        self.state = nxt
        self._ground_logic()

    def _ground_logic(self) -> None:
        if self.on_ground:
            if self.ground_since is None:
                self.ground_since = self.t
            if self.armed and self.mode == self.modes["land"] and self.t - self.ground_since > 2.0:
                self.armed = False  # PX4's COM_DISARM_LAND
        else:
            self.ground_since = None
