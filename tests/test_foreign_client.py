"""A foreign client flies the built-in X4: MAVSDK (the native ``mavsdk`` 4.x package, no mavsdk_server
process needed) connects on loopback as it would to PX4 SITL, reads parameters, arms, takes off, switches
to OFFBOARD with body-rate + thrust setpoints, hovers, leaves offboard and lands."""

from __future__ import annotations

import asyncio
import socket
import subprocess
import sys

import pytest
from sim_harness import REPO

mavsdk = pytest.importorskip("mavsdk")

from mavsdk import ComponentType, Configuration  # noqa: E402
from mavsdk.asyncio import Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import AttitudeRate, OffboardAsync  # noqa: E402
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
        await asyncio.sleep(0.3 / SPEED)
        a = await until(tel.subscribe_position_velocity_ned(), lambda _: True, 2.0)
        await asyncio.sleep(1.5 / SPEED)
        b = await until(tel.subscribe_position_velocity_ned(), lambda _: True, 2.0)
        out["hover_vz"] = (a.velocity.down_m_s, b.velocity.down_m_s)
        out["hover_z"] = (a.position.down_m, b.position.down_m)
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
    assert vz1 == pytest.approx(vz0, abs=0.02)  # then constant at the hover thrust
    assert out["hover_z"][1] < out["hover_z"][0]
    assert out["after_stop"] == FlightMode.HOLD
    assert out["armed_at_end"] is False
