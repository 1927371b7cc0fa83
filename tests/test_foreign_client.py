"""Foreign clients fly the built-in X4.

- MAVSDK (the native ``mavsdk`` 4.x package, no mavsdk_server process needed) connects on loopback as it
  would to PX4 SITL, reads/writes parameters, arms, takes off, switches to OFFBOARD with body-rate + thrust
  setpoints, hovers, flies a velocity setpoint, leaves offboard and lands.
- pymavlink ``mavutil`` (what MAVProxy is built on) on the GCS port: PX4 mode names, set_mode, arm.
"""

from __future__ import annotations

import asyncio
import os
import socket
import subprocess
import sys
import time

import pytest
from sim_harness import REPO

mavsdk = pytest.importorskip("mavsdk")

from mavsdk import ComponentType, Configuration  # noqa: E402
from mavsdk.asyncio import Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import AttitudeRate, OffboardAsync, VelocityNedYaw  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync  # noqa: E402

SPEED = 4.0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def sim_for_mavsdk():
    port = free_udp_port()
    cmd = [sys.executable, "-m", "sim_bridge", "--speed", str(SPEED), "--camera", "off",
           "--ports", f"api={port},api_local=0,gcs=0,gcs_local=0,truth=0"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert proc.stdout is not None and '"ready": true' in proc.stdout.readline()
        yield port
    finally:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


async def until(agen, pred, timeout: float):
    async def scan():
        async for value in agen:
            if pred(value):
                return value
        return None

    return await asyncio.wait_for(scan(), timeout)


async def fly(port: int) -> dict:
    out: dict = {}
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as m:
        await m.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await m.first_autopilot(timeout_s=15.0)
        assert system is not None
        out["autopilot"] = await system.autopilot_type()
        tel, act, off, par = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system), ParamAsync(system)
        out["hover_param"] = await par.get_param_float("MPC_THR_HOVER")
        await par.set_param_int("COM_OBL_RC_ACT", 4)  # PX4 INT32 param, byte-wise on the wire
        out["obl"] = await par.get_param_int("COM_OBL_RC_ACT")
        out["mode0"] = await until(tel.subscribe_flight_mode(), lambda _: True, 5.0)
        await act.set_takeoff_altitude(2.0)
        await act.arm()
        await act.takeoff()
        await until(tel.subscribe_flight_mode(), lambda fm: fm == FlightMode.TAKEOFF, 5.0)
        await until(tel.subscribe_flight_mode(), lambda fm: fm == FlightMode.HOLD, 20.0)
        pv = await until(tel.subscribe_position_velocity_ned(), lambda _: True, 2.0)
        out["takeoff_z"] = pv.position.down_m
        # OFFBOARD with body rates + normalised thrust (SET_ATTITUDE_TARGET type_mask 128)
        await off.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, 0.5))
        await off.start()
        await until(tel.subscribe_flight_mode(), lambda fm: fm == FlightMode.OFFBOARD, 5.0)
        await off.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, 0.55))  # climb a little
        await asyncio.sleep(1.0 / SPEED)
        await off.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, 0.5))  # MPC_THR_HOVER: no acceleration
        await asyncio.sleep(1.0 / SPEED)  # MAVSDK resends at 20 Hz of wall time: let the new one land
        a = await until(tel.subscribe_position_velocity_ned(), lambda _: True, 2.0)
        await asyncio.sleep(1.5 / SPEED)
        b = await until(tel.subscribe_position_velocity_ned(), lambda _: True, 2.0)
        out["hover_vz"] = (a.velocity.down_m_s, b.velocity.down_m_s)
        out["hover_z"] = (a.position.down_m, b.position.down_m)
        # velocity setpoints (SET_POSITION_TARGET_LOCAL_NED) through the sim's position/velocity loop
        await off.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 0.0))
        await asyncio.sleep(4.0 / SPEED)
        c = await until(tel.subscribe_position_velocity_ned(), lambda _: True, 2.0)
        out["vel_north"] = (c.position.north_m, c.velocity.north_m_s)
        await off.stop()
        out["after_stop"] = await until(tel.subscribe_flight_mode(), lambda fm: fm != FlightMode.OFFBOARD, 5.0)
        await act.land()
        await until(tel.subscribe_landed_state(), lambda s: s == LandedState.ON_GROUND, 30.0)
        out["armed_at_end"] = await until(tel.subscribe_armed(), lambda armed: not armed, 10.0)
    return out


def test_mavsdk_arms_takes_off_and_hovers_in_offboard_rates(sim_for_mavsdk):
    out = asyncio.run(asyncio.wait_for(fly(sim_for_mavsdk), 90.0))
    assert out["autopilot"].name == "PX4"
    assert out["hover_param"] == pytest.approx(0.5)
    assert out["obl"] == 4
    assert out["mode0"] == FlightMode.HOLD
    assert out["takeoff_z"] == pytest.approx(-2.0, abs=0.3)
    vz0, vz1 = out["hover_vz"]
    assert vz0 < -0.05  # climbing after the 0.55 burst
    # then constant at the hover thrust (0.55 would add 1 m/s^2, i.e. 1.5 m/s over the 1.5 s of sim time)
    assert vz1 == pytest.approx(vz0, abs=0.05)
    assert out["hover_z"][1] < out["hover_z"][0]
    north, v_north = out["vel_north"]
    assert north > 1.5 and v_north == pytest.approx(1.0, abs=0.15)
    assert out["after_stop"] == FlightMode.HOLD
    assert out["armed_at_end"] is False


def test_pymavlink_mavutil_as_a_gcs_sees_px4_modes_and_flies_offboard():
    """MAVProxy's stack (pymavlink ``mavutil``) on the GCS port: its PX4 mode decoding and ``set_mode``."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    gcs = free_udp_port()
    cmd = [sys.executable, "-m", "sim_bridge", "--speed", "4", "--camera", "off",
           "--ports", f"api=0,api_local=0,gcs={gcs},gcs_local=0,truth=0"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    master = None
    try:
        assert proc.stdout is not None and '"ready": true' in proc.stdout.readline()
        master = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs}", source_system=255, source_component=190)
        hb = master.wait_heartbeat(timeout=5)
        assert hb is not None and (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1) and master.target_system == 1
        assert master.mavlink20()
        assert master.flightmode == "LOITER"  # mavutil's name for AUTO.LOITER (Hold)

        def setpoint(thrust: float) -> None:
            master.mav.set_attitude_target_send(0, 1, 1, 128, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, thrust)

        setpoint(0.0)
        master.set_mode("OFFBOARD")
        ack = master.recv_match(type="COMMAND_ACK", blocking=True, timeout=3)
        assert ack.command == 176 and ack.result == mavutil.mavlink.MAV_RESULT_ACCEPTED
        master.arducopter_arm()
        ack = master.recv_match(type="COMMAND_ACK", blocking=True, timeout=3)
        assert ack.command == 400 and ack.result == mavutil.mavlink.MAV_RESULT_ACCEPTED
        deadline = time.monotonic() + 3.0
        z, modes = 0.0, []
        while time.monotonic() < deadline:  # 0.55 for ~12 s of sim time at speed 4, streaming all along
            setpoint(0.55)
            m = master.recv_match(type=["LOCAL_POSITION_NED", "HEARTBEAT"], blocking=True, timeout=0.05)
            if m is not None and m.get_type() == "HEARTBEAT":
                modes.append((master.flightmode, bool(master.motors_armed())))
            elif m is not None:
                z = m.z
        assert modes and modes[-1] == ("OFFBOARD", True)
        assert z < -2.0  # climbing
    finally:
        if master is not None:
            master.close()
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
