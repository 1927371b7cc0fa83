"""The offboard state machine: pure transitions, then the whole app against a scripted PX4-like vehicle
on real UDP loopback sockets (ephemeral ports)."""

from __future__ import annotations

import asyncio
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from offboard.app.app import run_app
from offboard.app.settings import AppSettings, LinkSettings
from offboard.core.autopilots import ARDUPILOT, PX4, Autopilot, px4_custom_mode, px4_mode
from offboard.core.control import ControllerOutput
from offboard.core.features import FeaturesLost, LineFeatures
from offboard.core.mission import (
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_NAV_TAKEOFF,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    Command,
    MissionConfig,
    OffboardMission,
    ParamRequest,
    Phase,
    VehicleView,
)
from offboard.core.setpoints import SetpointConfig
from offboard.records.writer import LINK_OUT
from tests.mavlogdump import read_tlog
from tests.scripted_vehicle import LAND, LOITER, OFFBOARD, POSCTL, Script, ScriptedVehicle

# -- pure state machine ------------------------------------------------------------------------------


def test_px4_custom_mode_encoding():
    assert px4_custom_mode(6) == 6 << 16 == 393216
    assert px4_mode(px4_custom_mode(4, 3)) == (4, 3)


class Harness:
    """Drives OffboardMission with synthetic views and an instant, obedient (or scripted) vehicle."""

    def __init__(self, cfg: MissionConfig, refuse: dict[int, int] | None = None, autopilot: Autopilot = PX4,
                 params: dict[str, float] | None = None) -> None:
        self.m = OffboardMission(cfg)
        self.now = 0.0
        self.refuse = refuse or {}
        self.ap = autopilot
        self.params = {"MPC_THR_HOVER": 0.4, "MOT_THST_HOVER": 0.4, **(params or {})}
        self.view = VehicleView(now=0.0, heartbeat_age=0.0, telemetry_age=0.0, features_age=0.0,
                                autopilot=autopilot.mav_autopilot)
        self.sent: list = []

    def step(self, dt: float = 0.05, **view) -> list:
        self.now += dt
        self.view = replace(self.view, now=self.now, **view)
        actions = self.m.step(self.view)
        self.sent.extend(actions)
        return actions

    def answer(self, actions, obey: bool = True) -> None:
        for a in actions:
            if isinstance(a, Command):
                result = self.refuse.get(a.command, 0)
                self.m.on_ack(a.command, result)
                if obey and result == 0 and a.command == MAV_CMD_DO_SET_MODE:
                    mode = px4_custom_mode(int(a.params[1]), int(a.params[2])) if self.ap is PX4 else int(a.params[1])
                    self.view = replace(self.view, custom_mode=mode)
                if obey and result == 0 and a.command == MAV_CMD_COMPONENT_ARM_DISARM:
                    self.view = replace(self.view, armed=a.params[0] == 1.0)
            elif isinstance(a, ParamRequest) and a.name in self.params:
                self.m.on_param(a.name, self.params[a.name])


CFG = MissionConfig(streams=((31, 250.0), (105, 250.0)), prestream_time=0.2, servo_duration=1.0, takeoff_settle=0.1)


def test_happy_path_transitions_in_order():
    h = Harness(CFG)
    h.view = replace(h.view, heartbeat_age=None)
    h.step()
    assert h.m.phase == Phase.WAIT_VEHICLE
    for _ in range(40):
        h.answer(h.step(heartbeat_age=0.0, vehicle_time=h.now))
        if h.m.phase == Phase.TAKEOFF:
            h.view = replace(h.view, position=np.array(CFG.start_position), velocity=np.zeros(3))
        if h.m.phase == Phase.SERVO:
            break
    assert h.m.phase == Phase.SERVO, h.m.events
    assert h.m.hover_thrust == 0.4
    for _ in range(40):  # servo_duration = 1 s of vehicle time, then AUTO.LAND (obeyed at once)
        h.answer(h.step(vehicle_time=h.now))
        if h.m.phase == Phase.LANDING:
            break
    assert px4_mode(h.view.custom_mode) == (4, 6)
    assert h.m.servo_time == pytest.approx(1.0, abs=0.06)
    h.view = replace(h.view, landed=True)
    for _ in range(5):
        h.answer(h.step())
    assert not h.view.armed
    assert h.m.phase == Phase.DONE and h.m.outcome == "completed"
    order = [e.dst for e in h.m.events if e.kind == "transition"]
    assert order == [
        "streams", "params", "prestream", "offboard", "arm", "takeoff", "servo", "leave", "landing", "disarm", "done"
    ]  # fmt: skip
    intervals = [a for a in h.sent if isinstance(a, Command) and a.command == MAV_CMD_SET_MESSAGE_INTERVAL]
    assert [(a.params[0], a.params[1]) for a in intervals] == [(31.0, 4000.0), (105.0, 4000.0)]


def test_offboard_refusal_reports_the_ack_result():
    h = Harness(CFG, refuse={MAV_CMD_DO_SET_MODE: 2})
    for _ in range(20):
        h.answer(h.step())
    assert h.m.phase == Phase.FAILED
    assert "MAV_RESULT_DENIED" in h.m.reason
    assert not any(isinstance(a, Command) and a.command == MAV_CMD_COMPONENT_ARM_DISARM for a in h.sent)
    assert not h.m.streaming


def test_in_progress_waits_and_missing_ack_retries_with_confirmation():
    h = Harness(replace(CFG, streams=((31, 100.0),), command_timeout=0.2, command_retries=2))
    h.step()  # -> streams
    first = h.step()
    assert [a.confirmation for a in first] == [0]
    h.m.on_ack(MAV_CMD_SET_MESSAGE_INTERVAL, 5)  # IN_PROGRESS: no resend
    assert h.step(0.15) == []  # IN_PROGRESS seen here: the wait restarts
    assert h.step(0.1) == []
    resend = h.step(0.15)
    assert [a.confirmation for a in resend] == [1]
    for _ in range(4):
        h.step(0.2)
    assert h.m.phase == Phase.PARAMS  # a stream refusal or silence is a warning, not fatal
    assert sum(isinstance(a, Command) for a in h.sent) == 3  # 1 + command_retries
    assert any(e.kind == "warning" and "no COMMAND_ACK" in e.text for e in h.m.events)


def test_accepted_but_never_confirmed_fails():
    h = Harness(replace(CFG, streams=(), mode_confirm_timeout=0.3))
    for _ in range(30):
        h.answer(h.step(), obey=False)  # the vehicle ACKs OFFBOARD but its heartbeat never shows it
    assert h.m.phase == Phase.FAILED and "did not confirm" in h.m.reason


def test_stop_before_arming_ends_without_commands():
    h = Harness(replace(CFG, streams=()))
    h.step()
    h.m.request_stop("Ctrl-C")
    h.step()
    assert h.m.phase == Phase.DONE and h.m.outcome == "stopped"
    assert not any(isinstance(a, Command) for a in h.sent)


def test_param_fallback_and_failure():
    for fallback, phase in ((0.35, Phase.PRESTREAM), (None, Phase.FAILED)):
        h = Harness(replace(CFG, streams=(), hover_fallback=fallback, command_timeout=0.1, command_retries=1))
        for _ in range(20):
            h.step()
            if h.m.phase not in (Phase.WAIT_VEHICLE, Phase.STREAMS, Phase.PARAMS):
                break
        assert h.m.phase == phase
        assert h.m.hover_thrust == fallback
        assert sum(isinstance(a, ParamRequest) for a in h.sent) == 2


def test_a_hover_throttle_outside_0_1_is_not_used():
    for fallback, phase in ((0.35, Phase.PRESTREAM), (None, Phase.FAILED)):
        h = Harness(replace(CFG, streams=(), hover_fallback=fallback), params={"MPC_THR_HOVER": 1.5})
        for _ in range(20):
            h.answer(h.step())
            if h.m.phase not in (Phase.WAIT_VEHICLE, Phase.STREAMS, Phase.PARAMS):
                break
        assert h.m.phase == phase and h.m.hover_thrust == fallback
        assert any(e.kind == "warning" and "not a hover throttle" in e.text for e in h.m.events)
        assert "MPC_THR_HOVER" not in h.m.params  # never taken as read


def test_armed_vehicle_is_held_never_given_zero_thrust():
    h = Harness(replace(CFG, streams=(), prestream_time=10.0))
    while h.m.phase != Phase.PRESTREAM:
        h.answer(h.step())
    assert h.m.control == "idle"  # disarmed on the ground: zero is right
    h.step(armed=True, position=np.array([5.0, 2.5, -4.0]))  # taking over a vehicle already in the air
    assert h.m.control == "hover"
    np.testing.assert_allclose(h.m.hold_position, [5.0, 2.5, -4.0])


def test_telemetry_loss_in_flight_is_a_failsafe():
    h = Harness(replace(CFG, streams=(), on_failsafe="loiter"))
    h.m.phase = Phase.SERVO  # as if it got there
    h.view = replace(h.view, armed=True, custom_mode=px4_custom_mode(6), position=np.zeros(3))
    h.step(telemetry_age=2.0)
    assert h.m.phase == Phase.LEAVE and h.m.outcome == "failsafe" and "telemetry" in h.m.reason
    assert h.m.control == "hover"
    acts = h.step()
    assert [(a.params[1], a.params[2]) for a in acts] == [(4.0, 3.0)]  # AUTO.LOITER


def ardupilot_run(params: dict[str, float]) -> Harness:
    """Drive the machine against an obedient ArduCopter until servo (or failure)."""
    h = Harness(CFG, autopilot=ARDUPILOT, params=params)
    for _ in range(200):
        acts = h.step(vehicle_time=h.now)
        h.answer(acts)
        if any(isinstance(a, Command) and a.command == MAV_CMD_NAV_TAKEOFF for a in acts):
            h.view = replace(h.view, landed=False)
        if h.m.phase == Phase.TAKEOFF:  # climbing: 0.5 m per step towards the start height
            z = h.view.position[2] if h.view.position is not None else 0.0
            if any(a.command == MAV_CMD_NAV_TAKEOFF for a in h.sent if isinstance(a, Command)):
                z = max(z - 0.5, CFG.start_position[2])
            h.view = replace(h.view, position=np.array([*CFG.start_position[:2], z]), velocity=np.zeros(3))
        if h.m.phase in (Phase.SERVO, Phase.FAILED):
            break
    return h


def test_ardupilot_guided_takeoff_command_then_setpoints():
    h = ardupilot_run({"GUID_OPTIONS": 8.0})
    assert h.m.phase == Phase.SERVO, h.m.events
    assert h.m.autopilot is ARDUPILOT and h.m.hover_thrust == 0.4
    assert [a.name for a in h.sent if isinstance(a, ParamRequest)] == ["MOT_THST_HOVER", "GUID_OPTIONS"]
    cmds = [a for a in h.sent if isinstance(a, Command) and a.command != MAV_CMD_SET_MESSAGE_INTERVAL]
    assert [(a.command, a.params[:2]) for a in cmds[:2]] == [(MAV_CMD_DO_SET_MODE, (1.0, 4.0)),  # GUIDED
                                                            (MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0))]
    assert cmds[2].command == MAV_CMD_NAV_TAKEOFF and cmds[2].params[6] == -CFG.start_position[2]
    order = [e.dst for e in h.m.events if e.kind == "transition"]
    assert order == ["streams", "params", "prestream", "offboard", "arm", "takeoff", "servo"]
    for _ in range(40):  # servo ends: LAND (9)
        h.answer(h.step(vehicle_time=h.now))
        if h.m.phase == Phase.LANDING:
            break
    assert h.view.custom_mode == 9


def test_ardupilot_streams_nothing_before_the_takeoff_climb_is_done():
    h = Harness(CFG, autopilot=ARDUPILOT, params={"GUID_OPTIONS": 8.0})
    seen = []
    for _ in range(200):
        h.answer(h.step(vehicle_time=h.now, position=np.zeros(3), velocity=np.zeros(3)))
        seen.append((h.m.phase, h.m.streaming))
        if h.m.phase == Phase.TAKEOFF and len([p for p, _ in seen if p == Phase.TAKEOFF]) > 10:
            break
    assert {p for p, _ in seen} >= {Phase.OFFBOARD, Phase.ARM, Phase.TAKEOFF}
    assert not any(streaming for _, streaming in seen)  # on the ground, the climb never done: no setpoints
    h.step(position=np.array([*CFG.start_position[:2], CFG.start_position[2] + 0.1]))
    assert h.m.streaming and h.m.control == "takeoff"


def test_ardupilot_without_thrust_as_thrust_is_refused_before_arming():
    h = ardupilot_run({"GUID_OPTIONS": 0.0})
    assert h.m.phase == Phase.FAILED
    assert "GUID_OPTIONS = 0" in h.m.reason and "set GUID_OPTIONS to 8" in h.m.reason
    assert not any(isinstance(a, Command) and a.command in (MAV_CMD_DO_SET_MODE, MAV_CMD_COMPONENT_ARM_DISARM)
                   for a in h.sent)


def test_ardupilot_refuses_torque_output_and_unknown_autopilots_fail():
    h = Harness(replace(CFG, output="torque"), autopilot=ARDUPILOT)
    h.step()
    assert h.m.phase == Phase.FAILED and "ArduPilot takes no 'torque' setpoints" in h.m.reason
    assert not h.sent
    h = Harness(CFG)
    h.view = replace(h.view, autopilot=8)  # MAV_AUTOPILOT_INVALID
    h.step()
    assert h.m.phase == Phase.FAILED and "unknown autopilot" in h.m.reason
    h = Harness(replace(CFG, autopilot="ardupilot"))  # forced: the heartbeat's field is not asked
    h.step()
    assert h.m.autopilot is ARDUPILOT


# -- the app against the scripted vehicle --------------------------------------------------------------


class FakeController:
    """Hover at constant thrust, level: enough to check the plumbing (the IBVS law is tested elsewhere)."""

    def __init__(self) -> None:
        self.calls: list = []
        self.resets: list = []

    def reset(self, thrust, thrust_rate=0.0, t=None):
        self.resets.append((thrust, thrust_rate, t))

    def update(self, state, features):
        self.calls.append((state.t, time.time(), features))
        tilt = np.cross(np.array([0.0, 0.0, 1.0]), state.rotation.T @ np.array([0.0, 0.0, 1.0]))
        tau = 4.0 * tilt - 4.0 * state.omega
        return ControllerOutput(state.t, 6.0, 0.0, 0.0, tau, 0.4 * tau, "servo")


async def features_from(vehicle: ScriptedVehicle, rate: float = 30.0, lose_after: float | None = None,
                        fail_after: float | None = None):
    """Features stamped with the vehicle's clock, as the sim's camera stream does; ``fail_after`` s into servo the
    stream fails as the camera client does on a bad header."""
    h = np.array([[0.0, 0.6, 0.8], [0.0, -0.6, 0.8]])
    t_first = None
    while True:
        await asyncio.sleep(1.0 / rate)
        t = vehicle.t
        t_first = t if t_first is None else t_first
        if fail_after is not None and vehicle.mode == OFFBOARD and vehicle.armed and t - t_first > fail_after:
            raise ValueError("camera stream: bad frame header b'NOPE'")
        if lose_after is not None and vehicle.mode == OFFBOARD and vehicle.armed and t - t_first > lose_after:
            yield FeaturesLost(t, "test: lines left the image")
        else:
            yield LineFeatures(t, h, np.array([1.0, 0.0, 0.0]), np.ones(2))


def settings_for(port: int, tmp_path, **mission) -> AppSettings:
    m = MissionConfig(
        streams=((31, 250.0), (105, 250.0), (32, 50.0), (245, 10.0)),
        prestream_time=0.6,
        start_position=(1.0, 0.5, -0.6),
        takeoff_tolerance=0.2,
        takeoff_speed_tolerance=0.3,
        takeoff_settle=0.2,
        takeoff_timeout=15.0,
        servo_duration=0.8,
        command_timeout=0.3,
        features_lost_timeout=0.4,
        land_timeout=10.0,
        vehicle_timeout=5.0,
    )
    m = replace(m, **mission)
    return AppSettings(
        link=LinkSettings(connect=f"udpout:127.0.0.1:{port}", sysid=7),
        setpoints=SetpointConfig(mass=0.6, gravity=10.0, rate_lead_time=np.array([0.05, 0.05, 0.2])),
        mission=m,
        records_dir=tmp_path,
        status=False,
        handle_signals=False,
        wall_timeout=40.0,
    )


async def fly(script: Script | None, tmp_path, *, controller=None, lose_after=None, fail_after=None, during=None,
              **mission):
    vehicle = ScriptedVehicle(script, position=(1.0, 0.5, 0.0))
    port = await vehicle.start()
    controller = controller or FakeController()
    settings = settings_for(port, tmp_path, **mission)
    stop = asyncio.Event()
    side = asyncio.create_task(during(vehicle, stop)) if during else None
    try:
        summary = await run_app(
            settings,
            controller=controller,
            feature_source=features_from(vehicle, lose_after=lose_after, fail_after=fail_after),
            stop=stop,
        )
    finally:
        if side:
            side.cancel()
        await vehicle.stop()
    return summary, vehicle, controller


def run(coro, timeout=60.0):
    return asyncio.run(asyncio.wait_for(coro, timeout))


def test_full_mission_against_scripted_vehicle(tmp_path):
    summary, veh, ctl = run(fly(Script(hover_param=0.42), tmp_path))
    assert summary.outcome == "completed", summary
    assert [d for _, d, _ in summary.transitions] == [
        "streams", "params", "prestream", "offboard", "arm", "takeoff", "servo", "leave", "landing", "disarm", "done"
    ]  # fmt: skip
    assert summary.hover_thrust == pytest.approx(0.42)
    assert not veh.armed and veh.on_ground
    # the vehicle got our identity, stream requests and the PX4 mode numbers
    hb = [m for m in veh.received if m.get_type() == "HEARTBEAT"]
    assert hb and all((m.get_srcSystem(), m.get_srcComponent(), m.type) == (7, 191, 18) for m in hb)
    cmds = [(c.command, c.param1, c.param2, c.param3) for c in veh.commands]
    assert (511, 31.0, 4000.0, 0.0) in cmds and (511, 105.0, 4000.0, 0.0) in cmds
    assert (176, 1.0, 6.0, 0.0) in cmds and (400, 1.0, 0.0, 0.0) in cmds
    assert (176, 1.0, 4.0, 6.0) in cmds and (400, 0.0, 0.0, 0.0) in cmds  # AUTO.LAND, then disarm
    # the vehicle's TIMESYNC requests were answered: ts1 echoed, tc1 our clock
    assert len(veh.timesync_replies) >= 3 and all(ts1 >= 0 and tc1 > 0 for ts1, tc1 in veh.timesync_replies)
    assert [m for _, m in veh.mode_log] == [OFFBOARD, LAND]
    # setpoints: type_mask 128, hover throttle from MPC_THR_HOVER, stamped with vehicle time
    sps = [m for _, m in veh.setpoints]
    assert sps and all(m.get_type() == "SET_ATTITUDE_TARGET" and m.type_mask == 128 for m in sps)
    servo = [m for t, m in veh.setpoints if m.thrust > 0 and abs(m.thrust - 0.42 * 6.0 / 6.0) < 1e-6]
    assert len(servo) > 50  # FakeController asks for T = m g exactly -> thrust = MPC_THR_HOVER
    stamps = [m.time_boot_ms for m in sps]
    assert stamps == sorted(stamps) and stamps[-1] <= round(veh.t * 1000) + 1
    # the controller saw message time (vehicle clock), not the wall clock; reset at servo start
    assert ctl.resets and ctl.calls
    assert all(abs(t_state - t_wall) > 1e6 for t_state, t_wall, _ in ctl.calls)
    assert isinstance(ctl.calls[-1][2], LineFeatures)
    # control rate near 250 Hz while streaming; latency figures present
    assert 150.0 < summary.control_rate_hz < 300.0
    assert summary.latency_telemetry_ms["p50_ms"] < 5.0
    assert summary.link["bad_packets"] == 0
    # the tlog holds every setpoint sent, and what the vehicle received
    rows = read_tlog(os.path.join(summary.run_dir, "flight.tlog"))
    sent = [m for _, link, m in rows if link == LINK_OUT and m.get_type() == "SET_ATTITUDE_TARGET"]
    assert len(sent) == summary.setpoints_sent == len(sps)
    assert [m.time_boot_ms for m in sent] == stamps
    assert any(link == 0 and m.get_type() == "COMMAND_ACK" for _, link, m in rows)
    for name in ("frames.csv", "features.jsonl", "control.csv", "events.jsonl", "config.json", "summary.json"):
        assert os.path.getsize(os.path.join(summary.run_dir, name)) > 0


def test_full_mission_against_a_scripted_ardupilot_copter(tmp_path):
    summary, veh, _ = run(fly(Script(autopilot="ardupilot", hover_param=0.42), tmp_path))
    assert summary.outcome == "completed", summary
    assert [d for _, d, _ in summary.transitions] == [
        "streams", "params", "prestream", "offboard", "arm", "takeoff", "servo", "leave", "landing", "disarm", "done"
    ]  # fmt: skip
    assert summary.hover_thrust == pytest.approx(0.42)
    asked = [m.param_id for m in veh.received if m.get_type() == "PARAM_REQUEST_READ"]
    assert asked[:2] == ["MOT_THST_HOVER", "GUID_OPTIONS"]
    cmds = [(c.command, c.param1, c.param2) for c in veh.commands if c.command != 511]
    guided, arm, takeoff = cmds[:3]
    assert (guided, arm) == ((176, 1.0, 4.0), (400, 1.0, 0.0))  # GUIDED, arm
    assert takeoff[0] == 22 and next(c.param7 for c in veh.commands if c.command == 22) == pytest.approx(0.6)
    assert (176, 1.0, 9.0) in cmds and (400, 0.0, 0.0) in cmds  # LAND, then disarm on the ground
    assert [m for _, m in veh.mode_log] == [4, 9]
    assert not veh.armed and veh.on_ground
    # nothing streamed on the ground or early in the climb (in GUIDED an attitude target ends the take-off):
    # the first comes within takeoff_tolerance (0.2 m) of the 0.6 m start height, climbing at 1 m/s
    assert 0.38 <= veh.takeover_height < 0.6 and veh.climb_rate_setpoints == 0
    assert len(veh.setpoints) > 100


def test_ardupilot_reading_thrust_as_climb_rate_is_refused_over_udp(tmp_path):
    summary, veh, _ = run(fly(Script(autopilot="ardupilot", guid_options=0), tmp_path))
    assert summary.outcome == "failed" and "GUID_OPTIONS = 0" in summary.reason
    assert not any(c.command in (176, 400, 22) for c in veh.commands) and not veh.armed
    assert veh.climb_rate_setpoints == 0


def test_offboard_refused_is_reported_and_nothing_flies(tmp_path):
    summary, veh, _ = run(fly(Script(refuse={176: 4}), tmp_path))
    assert summary.outcome == "failed"
    assert "MAV_RESULT_FAILED" in summary.reason and summary.refusals
    assert not any(c.command == 400 for c in veh.commands)
    assert not veh.armed


def test_arm_refused_and_acks_dropped_then_retried(tmp_path):
    script = Script(refuse={400: 1}, drop_acks={511: 2})
    summary, veh, _ = run(fly(script, tmp_path))
    assert summary.final_phase == "failed" and "MAV_RESULT_TEMPORARILY_REJECTED" in summary.reason
    first = [c for c in veh.commands if c.command == 511 and c.param1 == 31.0]
    assert [c.confirmation for c in first] == [0, 1, 2]  # two ACKs lost: resent with confirmation++


def test_stop_in_servo_leaves_to_loiter_and_does_not_disarm_in_the_air(tmp_path):
    async def press_ctrl_c(vehicle, stop):
        while not (vehicle.mode == OFFBOARD and vehicle.armed and vehicle.state.position[2] < -0.4):
            await asyncio.sleep(0.02)
        await asyncio.sleep(1.0)
        stop.set()

    summary, veh, _ = run(fly(None, tmp_path, during=press_ctrl_c, on_stop="loiter", servo_duration=None))
    assert summary.outcome == "stopped", summary
    assert veh.mode == LOITER and veh.armed
    assert not any(c.command == 400 and c.param1 == 0.0 for c in veh.commands)
    assert "holding in AUTO.LOITER" in summary.reason
    events = [json.loads(x) for x in open(os.path.join(summary.run_dir, "events.jsonl"))]
    holds = [e["hold_position"] for e in events if e["event"] == "hold"]
    assert holds and holds[-1][2] < -0.4  # where it held while leaving OFFBOARD, recorded exactly


def test_features_lost_triggers_failsafe_land(tmp_path):
    summary, veh, ctl = run(fly(None, tmp_path, lose_after=0.3, servo_duration=30.0))
    assert summary.outcome == "failsafe" and "features lost" in summary.reason
    assert (LAND in [m for _, m in veh.mode_log]) and not veh.armed
    assert summary.features_lost > 0
    assert any(isinstance(f, FeaturesLost) for _, _, f in ctl.calls)


def test_a_failed_camera_is_named_by_the_failsafe(tmp_path):
    """The camera stream failing mid-servo (a bad header) ends in the features-lost failsafe, which says why."""
    summary, veh, _ = run(fly(None, tmp_path, fail_after=0.3, servo_duration=30.0))
    assert summary.outcome == "failsafe" and "features lost for" in summary.reason
    assert "(camera: camera stream: bad frame header b'NOPE')" in summary.reason
    assert (LAND in [m for _, m in veh.mode_log]) and not veh.armed
    events = [json.loads(line) for line in (Path(summary.run_dir) / "events.jsonl").read_text().splitlines()]
    assert any(e.get("event") == "camera" and "bad frame header" in e.get("text", "") for e in events)


def test_vehicle_taking_over_is_not_fought(tmp_path):
    async def pilot(vehicle, stop):
        while not (vehicle.mode == OFFBOARD and vehicle.armed):
            await asyncio.sleep(0.02)
        await asyncio.sleep(0.5)
        vehicle.set_mode(POSCTL)  # the pilot flips the switch

    summary, veh, _ = run(fly(None, tmp_path, during=pilot, servo_duration=None))
    assert summary.outcome == "handed_over" and "POSCTL" in summary.reason
    modes = [(c.param2, c.param3) for c in veh.commands if c.command == 176]
    assert modes == [(6.0, 0.0)]  # only the OFFBOARD request: no fight afterwards
    assert veh.armed


# -- settings ------------------------------------------------------------------------------------------


def test_link_toml_loads_and_unknown_or_bad_fields_are_named():
    import copy

    from offboard.app.settings import load_app_settings
    from offboard.core.config import ConfigError, load_toml, resolve_config

    s = load_app_settings("link")
    assert s.link.connect == "udpin:127.0.0.1:14540" and s.link.compid == 191
    assert s.control_rate_hz == 250.0 and s.setpoints.mode == "rates"
    assert (105, 250.0) in s.mission.streams and s.mission.on_stop == "land"
    data = load_toml(resolve_config("link"))
    for table, key, value, words in [
        ("app", "outptu", "rates", "app: unknown field(s) outptu"),
        ("link", "connect", "udpout:8.8.8.8:14550", "link.connect"),
        ("app", "control_rate_hz", -1.0, "app.control_rate_hz"),
        ("failsafe", "on_stop", "crash", "failsafe.on_stop"),
        ("app", "streams", {"NOT_A_MESSAGE": 1.0}, "app.streams.NOT_A_MESSAGE"),
        ("app", "rate_lead_time", [0.05, 0.0, 0.2], "app.rate_lead_time"),
    ]:
        bad = copy.deepcopy(data)
        bad[table][key] = value
        with pytest.raises(ConfigError, match=words.replace("(", r"\(").replace(")", r"\)")):
            AppSettings.from_config(bad, "link.toml")


def test_settings_take_vehicle_and_start_pose_from_a_scenario():
    from offboard.core.config import load_toml, resolve_config

    merged = {**load_toml(resolve_config("paper_ideal")), **load_toml(resolve_config("link"))}
    merged["vehicle"] = {**merged["vehicle"], "mass": 0.9}
    s = AppSettings.from_config(merged)
    assert s.setpoints.mass == 0.9 and s.setpoints.gravity == 10.0
    assert s.mission.start_position == (5.0, 2.5, -4.0)
    np.testing.assert_allclose(np.diag(s.inertia), [0.4, 0.4, 0.6])


# -- small pieces --------------------------------------------------------------------------------------


def test_status_line_and_meters():
    from offboard.app.status import LatencyMeter, RateMeter, StatusLine

    line = StatusLine("servo", "OFFBOARD", True, 0.1234, 0.5, 2, 30.0, 250.0, 0.8, 12.5).format()
    for part in ("servo", "OFFBOARD", "ARMED", "|d1|=0.123", "vx=+0.50", "lines=2", "fps=30.0", "ctl=250.0Hz"):
        assert part in line
    assert "|d1|=-" in StatusLine("wait_vehicle", "-", False, None, None, None, 0.0, 0.0, float("nan"), None).format()
    rm = RateMeter(window=1.0)
    for i in range(101):
        rm.tick(i * 0.004)
    assert rm.rate(0.4) == pytest.approx(250.0)
    lm = LatencyMeter()
    for x in range(100):
        lm.add(x * 1e-4)
    assert lm.percentile_ms(50) == pytest.approx(4.95)


def test_wakeup_is_level_triggered_and_cancellable():
    from offboard.app.clock import Wakeup

    async def main():
        w = Wakeup()
        w.set()
        t0 = asyncio.get_running_loop().time()
        await w.wait(1.0)  # already set: returns at once
        await w.wait(0.02)  # not set: times out
        dt = asyncio.get_running_loop().time() - t0
        task = asyncio.create_task(w.wait(10.0))
        await asyncio.sleep(0.01)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        return dt

    assert 0.015 < asyncio.run(main()) < 0.5
