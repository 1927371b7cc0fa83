"""Protocol tests: the sim as a separate process (``python -m sim_bridge``) over UDP loopback."""

from __future__ import annotations

import asyncio
import itertools
import math
import struct
import time
from collections import Counter

import pytest
from sim_harness import HOST, SimProcess

from offboard.app.events import refusal_reason
from sim_bridge.camera_stream import GRAY8, read_frame

mavlink = pytest.importorskip("pymavlink.dialects.v20.common")

ARM, SET_MODE, TAKEOFF, LAND = 400, 176, 22, 21
SET_INTERVAL, REQUEST_MESSAGE = 511, 512
CUSTOM = 1  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
NAN = math.nan


def main_sub(hb) -> tuple[int, int]:
    return (hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF


def gcs_heartbeat(c):
    return c.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE)


def rates_setpoint(c, thrust: float, t_ms: int = 0):
    return c.mav.set_attitude_target_encode(t_ms, 1, 1, 128, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, thrust)


@pytest.fixture(scope="module")
def realtime():
    with SimProcess("--speed", "1") as sim:
        yield sim


@pytest.fixture
def fast():
    with SimProcess("--speed", "8") as sim:
        yield sim


def test_identity_heartbeat_mavlink2(realtime):
    c = realtime.api
    c.keep_raw = True
    hb = c.recv("HEARTBEAT", 3.0)
    c.keep_raw = False
    assert hb is not None
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR and hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
    assert hb.base_mode & CUSTOM and not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert main_sub(hb) == (4, 3)  # AUTO.LOITER (Hold) after boot
    assert hb.system_status == mavlink.MAV_STATE_STANDBY
    assert c.raw and all(pkt[0] == 0xFD for pkt in c.raw)  # MAVLink 2 framing
    # the GCS link is a separate instance with its own stream set
    assert realtime.gcs.recv("HEARTBEAT", 3.0) is not None


def _rates(msgs, names):
    """Messages per second of *sim* time (from each message's own timestamp)."""
    out = {}
    for name in names:
        ts = [m.time_usec if hasattr(m, "time_usec") else m.time_boot_ms * 1000 for m in msgs if m.get_type() == name]
        if len(ts) >= 3:
            out[name] = (len(ts) - 1) / ((ts[-1] - ts[0]) * 1e-6)
    return out


def test_stream_rates_within_10_percent_and_set_message_interval(realtime):
    c = realtime.api
    window = 2.0
    c.flush()
    msgs = c.drain(window)
    wall = Counter(m.get_type() for m in msgs)
    expected = {"HIGHRES_IMU": 50, "ATTITUDE": 50, "ATTITUDE_QUATERNION": 50, "LOCAL_POSITION_NED": 50,
                "ODOMETRY": 50, "GLOBAL_POSITION_INT": 10, "SYS_STATUS": 5, "EXTENDED_SYS_STATE": 5}  # fmt: skip
    for name, hz in expected.items():
        assert wall[name] / window == pytest.approx(hz, rel=0.10), name  # wall clock, speed 1
    sim = _rates(msgs, [n for n in expected if n not in ("SYS_STATUS", "EXTENDED_SYS_STATE")])
    for name, hz in sim.items():
        assert hz == pytest.approx(expected[name], rel=0.10), name  # sim clock
    assert 1 <= wall["HEARTBEAT"] <= 3 and wall["BATTERY_STATUS"] >= 1

    ack = c.command(SET_INTERVAL, 30, 5000)  # ATTITUDE at 200 Hz
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    ack = c.command(SET_INTERVAL, 32, -1)  # LOCAL_POSITION_NED off
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert c.command(SET_INTERVAL, 9999, 1000).result == mavlink.MAV_RESULT_DENIED
    c.drain(0.2)
    c.flush()
    msgs = c.drain(1.0)
    n = Counter(m.get_type() for m in msgs)
    assert _rates(msgs, ["ATTITUDE"])["ATTITUDE"] == pytest.approx(200, rel=0.10)
    assert n["LOCAL_POSITION_NED"] == 0
    assert c.command(SET_INTERVAL, 30, 0).result == mavlink.MAV_RESULT_ACCEPTED  # 0 = default
    assert c.command(SET_INTERVAL, 32, 0).result == mavlink.MAV_RESULT_ACCEPTED
    c.drain(0.2)
    c.flush()
    msgs = c.drain(1.0)
    r = _rates(msgs, ["ATTITUDE", "LOCAL_POSITION_NED"])
    assert r["ATTITUDE"] == pytest.approx(50, rel=0.10) and r["LOCAL_POSITION_NED"] == pytest.approx(50, rel=0.10)
    # the GCS link kept its own rates throughout
    realtime.gcs.flush()
    g = Counter(m.get_type() for m in realtime.gcs.drain(2.0))
    assert g["ATTITUDE"] / 2.0 == pytest.approx(20, rel=0.10) and g["LOCAL_POSITION_NED"] / 2.0 == pytest.approx(
        10, rel=0.10
    )
    assert g["HIGHRES_IMU"] == 0 and g["ODOMETRY"] == 0


def test_request_message_timesync_and_unsupported(realtime):
    c = realtime.api
    ack = c.command(REQUEST_MESSAGE, 148)  # AUTOPILOT_VERSION
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    av = c.recv("AUTOPILOT_VERSION", 2.0)
    assert av is not None and av.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert av.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert c.command(REQUEST_MESSAGE, 242).result == mavlink.MAV_RESULT_ACCEPTED
    home = c.recv("HOME_POSITION", 2.0)
    assert home.latitude == 473977420 and home.longitude == 85455940
    assert c.command(REQUEST_MESSAGE, 9999).result == mavlink.MAV_RESULT_DENIED
    assert c.command(183, 1, 1500).result == mavlink.MAV_RESULT_UNSUPPORTED  # DO_SET_SERVO
    c.send(c.mav.timesync_encode(0, 123456789))
    ts = c.recv("TIMESYNC", 2.0, cond=lambda m: m.ts1 == 123456789)
    att = c.recv("ATTITUDE", 2.0)
    assert ts is not None and ts.tc1 > 0
    assert abs(ts.tc1 / 1e6 - att.time_boot_ms) < 200  # sim nanoseconds vs sim milliseconds


def test_param_protocol(realtime):
    c = realtime.api
    c.send(c.mav.param_request_list_encode(1, 1))
    values = {}
    deadline = time.monotonic() + 3.0
    count = None
    while time.monotonic() < deadline and (count is None or len(values) < count):
        m = c.recv("PARAM_VALUE", 1.0)
        if m is None:
            break
        values[m.param_id] = m
        count = m.param_count
    assert count and len(values) == count
    assert sorted(m.param_index for m in values.values()) == list(range(count))
    for name in ("MPC_THR_HOVER", "COM_OF_LOSS_T", "COM_OBL_RC_ACT", "SIM_BAT_DRAIN", "MIS_TAKEOFF_ALT"):
        assert name in values
    assert values["MPC_THR_HOVER"].param_type == mavlink.MAV_PARAM_TYPE_REAL32
    assert values["MPC_THR_HOVER"].param_value == pytest.approx(0.5)
    obl = values["COM_OBL_RC_ACT"]
    assert obl.param_type == mavlink.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", obl.param_value))[0] == 0  # byte-wise, as PX4

    def read(name):
        c.send(c.mav.param_request_read_encode(1, 1, name.encode(), -1))
        return c.recv("PARAM_VALUE", 2.0, cond=lambda m: m.param_id == name)

    def write(name, value, kind):
        c.send(c.mav.param_set_encode(1, 1, name.encode(), value, kind))
        return c.recv("PARAM_VALUE", 2.0, cond=lambda m: m.param_id == name)

    assert write("MPC_THR_HOVER", 0.45, mavlink.MAV_PARAM_TYPE_REAL32).param_value == pytest.approx(0.45)
    assert read("MPC_THR_HOVER").param_value == pytest.approx(0.45)
    assert write("MPC_THR_HOVER", 0.95, mavlink.MAV_PARAM_TYPE_REAL32).param_value == pytest.approx(0.45)  # range
    bytewise = struct.unpack("<f", struct.pack("<i", 4))[0]
    got = write("COM_OBL_RC_ACT", bytewise, mavlink.MAV_PARAM_TYPE_INT32)
    assert struct.unpack("<i", struct.pack("<f", got.param_value))[0] == 4
    got = write("COM_OBL_RC_ACT", 5.0, mavlink.MAV_PARAM_TYPE_INT32)  # a C-cast client
    assert struct.unpack("<i", struct.pack("<f", got.param_value))[0] == 5
    c.send(c.mav.param_request_read_encode(1, 1, b"", values["COM_OF_LOSS_T"].param_index))
    assert c.recv("PARAM_VALUE", 2.0).param_id == "COM_OF_LOSS_T"
    c.send(c.mav.param_set_encode(1, 1, b"NO_SUCH_PARAM", 1.0, mavlink.MAV_PARAM_TYPE_REAL32))
    assert c.recv("PARAM_VALUE", 0.5) is None
    write("MPC_THR_HOVER", 0.5, mavlink.MAV_PARAM_TYPE_REAL32)
    write("COM_OBL_RC_ACT", 0.0, mavlink.MAV_PARAM_TYPE_INT32)


def test_commands_acks_and_refusals(fast):
    c = fast.api
    R = mavlink
    assert c.recv("HEARTBEAT", 3.0) is not None
    # OFFBOARD without a setpoint stream: refused, as PX4, with PX4's event
    assert c.command(SET_MODE, CUSTOM, 6, 0).result == R.MAV_RESULT_TEMPORARILY_REJECTED
    reason = refusal_reason(c.recv("UNKNOWN_410", 2.0))
    assert reason == "Switching to mode 'Offboard' is currently not possible"
    assert c.command(SET_MODE, CUSTOM, 3, 0).result == R.MAV_RESULT_TEMPORARILY_REJECTED  # POSCTL, no RC
    assert c.command(SET_MODE, CUSTOM, 4, 3).result == R.MAV_RESULT_ACCEPTED  # Hold
    assert c.command(ARM, 2).result == R.MAV_RESULT_UNSUPPORTED
    assert c.command(ARM, 1).result == R.MAV_RESULT_ACCEPTED
    hb = c.recv("HEARTBEAT", 3.0, cond=lambda m: m.base_mode & R.MAV_MODE_FLAG_SAFETY_ARMED)
    assert hb is not None and hb.system_status == R.MAV_STATE_ACTIVE
    assert c.command(ARM, 0).result == R.MAV_RESULT_ACCEPTED  # on the ground: fine
    assert c.command(ARM, 1).result == R.MAV_RESULT_ACCEPTED
    assert c.command(TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, NAN).result == R.MAV_RESULT_ACCEPTED
    assert c.recv("EXTENDED_SYS_STATE", 3.0, cond=lambda m: m.landed_state == R.MAV_LANDED_STATE_TAKEOFF)
    hb = c.recv("HEARTBEAT", 10.0, cond=lambda m: main_sub(m) == (4, 3))  # back in Hold at MIS_TAKEOFF_ALT
    assert hb is not None
    lp = c.recv("LOCAL_POSITION_NED", 2.0)
    assert lp.z == pytest.approx(-2.5, abs=0.3)
    assert c.recv("EXTENDED_SYS_STATE", 2.0).landed_state == R.MAV_LANDED_STATE_IN_AIR
    assert c.command(ARM, 0).result == R.MAV_RESULT_TEMPORARILY_REJECTED  # not landed
    # as PX4: the refusal as an EVENT on every link, as STATUSTEXT only on a link that has seen a GCS heartbeat
    first = c.recv(("STATUSTEXT", "UNKNOWN_410"), 2.0)
    assert first is not None and first.get_type() == "UNKNOWN_410"
    assert refusal_reason(first) == "Disarming denied, not landed"
    c.send(gcs_heartbeat(c))
    assert c.command(ARM, 0).result == R.MAV_RESULT_TEMPORARILY_REJECTED
    st = c.recv("STATUSTEXT", 2.0, cond=lambda m: "not landed" in m.text)
    assert st is not None
    assert refusal_reason(c.recv("UNKNOWN_410", 2.0)) == "Disarming denied, not landed"
    assert c.command(LAND).result == R.MAV_RESULT_ACCEPTED
    assert c.recv("HEARTBEAT", 3.0, cond=lambda m: main_sub(m) == (4, 6)) is not None
    assert c.recv("EXTENDED_SYS_STATE", 3.0, cond=lambda m: m.landed_state == R.MAV_LANDED_STATE_LANDING)
    # landed and auto-disarmed after COM_DISARM_LAND
    hb = c.recv("HEARTBEAT", 15.0, cond=lambda m: not m.base_mode & R.MAV_MODE_FLAG_SAFETY_ARMED)
    assert hb is not None
    assert c.recv("LOCAL_POSITION_NED", 2.0).z == 0.0
    # COMMAND_INT is handled too; force disarm in the air
    assert c.command(ARM, 1).result == R.MAV_RESULT_TEMPORARILY_REJECTED  # still in AUTO.LAND
    assert c.command(SET_MODE, CUSTOM, 4, 3).result == R.MAV_RESULT_ACCEPTED
    assert c.command(ARM, 1).result == R.MAV_RESULT_ACCEPTED
    c.send(c.mav.command_int_encode(1, 1, 0, TAKEOFF, 0, 0, NAN, 0, 0, NAN, 0, 0, NAN))
    assert c.recv("COMMAND_ACK", 2.0, cond=lambda m: m.command == TAKEOFF).result == R.MAV_RESULT_ACCEPTED
    assert c.recv("LOCAL_POSITION_NED", 5.0, cond=lambda m: m.z < -1.0) is not None
    assert c.command(ARM, 0, 21196).result == R.MAV_RESULT_ACCEPTED
    assert c.recv("HEARTBEAT", 3.0, cond=lambda m: not m.base_mode & R.MAV_MODE_FLAG_SAFETY_ARMED)


def test_offboard_rate_hover_and_loss_failsafe_timing():
    """Rates + thrust setpoints in OFFBOARD; when they stop, COM_OBL_RC_ACT acts after COM_OF_LOSS_T of sim
    time. In lockstep the sim time at which the last setpoint arrived is known exactly (the step it
    answered); after lockstep_timeout the sim runs on in real time and the failsafe acts in sim time."""
    with SimProcess("--lockstep", "--lockstep-timeout", "0.2") as sim:
        c = sim.api
        R = mavlink
        assert c.recv("SYSTEM_TIME", 5.0).time_boot_ms == 0  # waiting at t = 0 to be attached
        c.send(gcs_heartbeat(c))  # STATUSTEXT (the failsafe's) goes to links that have seen a GCS
        c.send(c.mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", 0.5, R.MAV_PARAM_TYPE_REAL32))
        assert c.recv("PARAM_VALUE", 2.0, cond=lambda m: m.param_id == "COM_OF_LOSS_T").param_value == 0.5
        c.send(c.mav.param_set_encode(1, 1, b"COM_OBL_RC_ACT", 4.0, R.MAV_PARAM_TYPE_INT32))  # Land
        assert c.recv("PARAM_VALUE", 2.0, cond=lambda m: m.param_id == "COM_OBL_RC_ACT")
        assert c.command(SET_INTERVAL, 0, 4000).result == R.MAV_RESULT_ACCEPTED  # HEARTBEAT each 4 ms
        assert c.command(SET_INTERVAL, 32, 4000).result == R.MAV_RESULT_ACCEPTED  # LOCAL_POSITION_NED
        assert c.command(ARM, 1).result == R.MAV_RESULT_ACCEPTED  # Hold, on the ground
        c.send(rates_setpoint(c, 0.0, 0))  # attach: releases step 0
        lp, k = None, 0
        while True:  # one setpoint per end-of-step marker
            m = c.recv(("LOCAL_POSITION_NED", "SYSTEM_TIME"), 5.0)
            assert m is not None
            if m.get_type() == "LOCAL_POSITION_NED":
                lp = m
                continue
            k += 1
            if k == 2:
                assert c.command(SET_MODE, CUSTOM, 6, 0).result == R.MAV_RESULT_ACCEPTED
            if m.time_boot_ms == 1000:
                v_hover = lp.vz
            t = m.time_boot_ms
            c.send(rates_setpoint(c, 0.6 if t < 1000 else 0.5, t))  # climb 1 s, then MPC_THR_HOVER
            if t >= 2000:
                t_last = t
                break
        assert v_hover < -1.5  # climbed at 0.2 g for 1 s
        assert lp.vz == pytest.approx(v_hover, abs=1e-3)  # hover thrust: no vertical acceleration
        # stop answering: collect everything (nothing is discarded) until the switch to AUTO.LAND
        msgs, switched = [], None
        deadline = time.monotonic() + 5.0
        while switched is None and time.monotonic() < deadline:
            msgs.extend(c.drain(0.05))
            for i, m in enumerate(msgs):
                if m.get_type() == "HEARTBEAT" and main_sub(m) == (4, 6):
                    switched = next(x for x in msgs[i:] if x.get_type() == "LOCAL_POSITION_NED").time_boot_ms
                    break
        assert switched is not None
        msgs.extend(c.drain(0.2))
        before = [m for m in msgs if m.get_type() == "HEARTBEAT" and main_sub(m) == (6, 0)]
        assert before and before[-1].system_status == R.MAV_STATE_ACTIVE
        assert (switched - t_last) / 1000 == pytest.approx(0.5, abs=0.005)
        assert any(m.get_type() == "HEARTBEAT" and m.system_status == R.MAV_STATE_CRITICAL for m in msgs)
        assert any(m.get_type() == "STATUSTEXT" and "Failsafe" in m.text for m in msgs)


def test_actuator_control_target_si_group_is_exact_hover():
    """Built-in-sim-only group 200: thrust [N] = m g exactly hovers the paper X4 at its start pose."""
    with SimProcess("--speed", "4", "--scenario", "paper_ideal") as sim:
        c = sim.api
        sp = c.mav.set_actuator_control_target_encode(0, 200, 1, 1, [0.0, 0.0, 0.0, 6.0, 0, 0, 0, 0])
        c.send(sp)
        assert c.command(SET_MODE, CUSTOM, 6, 0).result == mavlink.MAV_RESULT_ACCEPTED  # started airborne
        t0 = None
        while True:
            m = c.recv("LOCAL_POSITION_NED", 2.0)
            c.send(sp)
            t0 = t0 or m.time_boot_ms
            if m.time_boot_ms - t0 > 2000:
                break
        assert (m.x, m.y) == (5.0, 2.5)
        assert m.z == pytest.approx(-4.0, abs=1e-3) and abs(m.vz) < 1e-3


NOISY = """
[vehicle]
mass = 0.6
inertia_diag = [0.4, 0.4, 0.6]
gravity = 10.0
arm = 0.25
kappa = 0.01
rotor_thrust_min = 0.0
rotor_thrust_max = 3.0

[sim_vehicle]
gyro_noise = 0.01
accel_noise = 0.1
"""


def _fly_lockstep(scenario: str, seed: int, steps: int) -> tuple[list[bytes], list[tuple]]:
    """A deterministic app in lockstep: arm, offboard, a P loop on height. Returns the ground-truth
    datagrams and the (seeded, noisy) HIGHRES_IMU samples the app received."""
    args = ("--lockstep", "--lockstep-timeout", "10", "--seed", str(seed), "--duration", f"{steps * 0.004:.3f}")
    with SimProcess(*args, "--scenario", scenario) as sim:
        c, truth = sim.api, sim.truth
        truth.keep_raw = True
        R = mavlink
        imu = []
        marker = c.recv("SYSTEM_TIME", 5.0)
        assert marker.time_boot_ms == 0
        assert c.command(SET_INTERVAL, 32, 4000).result == R.MAV_RESULT_ACCEPTED
        # commands before the first setpoint take effect at t = 0 (the sim waits to be attached)
        assert c.command(ARM, 1).result == R.MAV_RESULT_ACCEPTED
        c.send(rates_setpoint(c, 0.0, 0))  # attach: releases step 0
        pos = None
        for k in range(1, steps):
            while True:
                m = c.recv(("LOCAL_POSITION_NED", "HIGHRES_IMU", "SYSTEM_TIME"), 5.0)
                assert m is not None, f"no marker for step {k}"
                if m.get_type() == "LOCAL_POSITION_NED":
                    pos = m
                elif m.get_type() == "HIGHRES_IMU":
                    imu.append((m.time_usec, m.xacc, m.yacc, m.zacc, m.xgyro, m.ygyro, m.zgyro))
                else:
                    break
            assert m.time_boot_ms == 4 * k
            if k == 5:
                assert c.command(SET_MODE, CUSTOM, 6, 0).result == R.MAV_RESULT_ACCEPTED
            thrust = min(max(0.5 + 0.3 * (pos.z + 1.0) + 0.2 * pos.vz, 0.0), 1.0)  # to 1 m
            c.send(rates_setpoint(c, thrust, m.time_boot_ms))
        assert pos.z < -0.5  # it flew
        truth.drain(0.3)
        return truth.raw, imu


def test_lockstep_determinism_same_truth_bytes(tmp_path):
    noisy = tmp_path / "noisy.toml"
    noisy.write_text(NOISY)
    truth_a, imu_a = _fly_lockstep(str(noisy), 1, 300)
    truth_b, imu_b = _fly_lockstep(str(noisy), 1, 300)
    truth_c, imu_c = _fly_lockstep(str(noisy), 2, 300)
    assert len(truth_a) > 100 and len(imu_a) > 50
    assert truth_a == truth_b  # byte for byte
    assert imu_a == imu_b  # the seeded noise too
    assert imu_c != imu_a  # another seed, other noise (the app ignores the IMU: same flight)
    assert truth_c == truth_a


def test_lockstep_runs_on_after_timeout():
    with SimProcess("--lockstep") as sim:
        c = sim.api
        marker = c.recv("SYSTEM_TIME", 5.0)
        c.send(rates_setpoint(c, 0.0, marker.time_boot_ms))  # attach
        # not held at t = 0 for ever: after lockstep_timeout the sim runs on in real time
        time.sleep(1.5)
        last = None
        for m in c.drain(0.5):
            if m.get_type() == "SYSTEM_TIME":
                last = m.time_boot_ms
        # 1.5 + 0.5 s of wall time, 0.5 s of which were the timeout: about 1.5 s of sim time, paced
        # by the wall clock (never faster than real time; a loaded machine may fall a bit behind)
        assert last is not None and 300 <= last <= 1700


def test_camera_stream_header_seq_and_latest_wins():
    with SimProcess("--speed", "1", camera=True) as sim:
        port = sim.info["ports"]["camera"]

        async def read() -> tuple[list, object]:
            reader, writer = await asyncio.open_connection(HOST, port)
            frames = [await asyncio.wait_for(read_frame(reader, writer), 3.0) for _ in range(4)]
            await asyncio.sleep(1.0)  # a slow reader: ~30 frames rendered meanwhile
            fresh = await asyncio.wait_for(read_frame(reader, writer), 3.0)
            writer.close()
            return frames, fresh

        frames, fresh = asyncio.run(read())
        assert all(f.fmt == GRAY8 and (f.width, f.height) == (160, 120) for f in frames)
        assert len(frames[0].data) == 160 * 120
        for a, b in itertools.pairwise(frames):
            # consecutive camera ticks at 30 Hz of sim time (a loaded machine may skip one: latest wins)
            assert 1 <= b.seq - a.seq <= 2
            assert abs((b.t_us - a.t_us) - 33333 * (b.seq - a.seq)) <= 2000
        # after the pause the next frame is the newest one, not the next of a backlog
        assert fresh.seq - frames[-1].seq >= 25
        assert fresh.t_us - frames[-1].t_us >= 900_000


def test_renderer_frame_source_from_a_pixels_scenario():
    """--camera auto/render builds the frame source from the scenario's [camera]/[stripes]/[target]."""
    import numpy as np

    from sim_bridge.simconfig import load_sim_config, renderer_frame_source

    cfg = load_sim_config("paper_ideal_pixels")
    rendered = renderer_frame_source(cfg, seed=0)
    assert rendered is not None
    source, rate = rendered
    assert rate == 30.0 and getattr(source, "slow", False)
    state = cfg.initial_state
    a = source(state, 0.0)
    assert a.shape == (480, 640) and a.dtype == np.uint8
    moved = state.copy()
    moved.position = moved.position + np.array([0.0, 0.5, 0.0])
    assert np.mean(np.abs(source(moved, 0.0).astype(int) - a.astype(int))) > 1.0  # the stripes moved
    assert renderer_frame_source(load_sim_config(), seed=0) is None  # sim.toml has no [camera]


def test_sensor_models_in_the_telemetry():
    """--sensors model: HIGHRES_IMU, attitude and velocity come from sim_bridge.sensors (bias, noise, latency)."""
    import numpy as np

    with SimProcess("--speed", "4", "--sensors", "model", "--seed", "0") as sim:
        c = sim.api
        c.recv("HIGHRES_IMU", 3.0)
        c.flush()
        msgs = c.drain(1.0)
    imu = [m for m in msgs if m.get_type() == "HIGHRES_IMU"]
    att = [m for m in msgs if m.get_type() == "ATTITUDE_QUATERNION"]
    lp = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"]
    assert len(imu) > 50 and att and lp
    gyro = np.array([[m.xgyro, m.ygyro, m.zgyro] for m in imu])  # at rest on the ground: bias + noise
    white = 2.443e-4 * math.sqrt(250.0)  # configs/sensors.toml density at 250 Hz
    assert gyro.std(axis=0) == pytest.approx([white] * 3, rel=0.25)
    assert np.linalg.norm(gyro.mean(axis=0)) > 5 * white / math.sqrt(len(imu))  # a turn-on bias
    q = np.array([[m.q1, m.q2, m.q3, m.q4] for m in att])
    tilt = np.degrees(2 * np.linalg.norm(q[:, 1:3], axis=1))  # truth is level
    assert 0.1 < np.sqrt(np.mean(tilt**2)) < 2.0  # ~0.5 deg per axis
    # each message carries the time of its sample: attitude and velocity lag the IMU by their latencies
    last_imu_ms = imu[-1].time_usec // 1000
    assert last_imu_ms - att[-1].time_boot_ms >= 10 and last_imu_ms - lp[-1].time_boot_ms >= 30


def test_lockstep_waits_at_t0_for_a_late_app_and_repeats_its_telemetry():
    with SimProcess("--lockstep") as sim:
        c = sim.api
        time.sleep(1.5)  # the app starts late
        c.flush()  # what was sent at start is gone
        msgs = c.drain(1.2)
        kinds = {m.get_type() for m in msgs}
        assert {"HEARTBEAT", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "SYSTEM_TIME"} <= kinds
        assert all(m.time_boot_ms == 0 for m in msgs if hasattr(m, "time_boot_ms"))  # still at t = 0
        c.send(rates_setpoint(c, 0.0, 0))
        assert c.recv("SYSTEM_TIME", 2.0, cond=lambda m: m.time_boot_ms == 4) is not None


def test_cli_refuses_bad_arguments(capsys):
    from sim_bridge.__main__ import main

    assert main(["--ports", "bogus=1"]) == 2
    assert "bogus=1" in capsys.readouterr().err
    assert main(["--scenario", "no_such_scenario"]) == 2
    assert "no_such_scenario" in capsys.readouterr().err
    assert main(["--speed", "0"]) == 2
    assert main(["--lockstep", "--lockstep-timeout", "-1"]) == 2
    with pytest.raises(SystemExit):
        main(["--lockstep", "--lockstep-lead", "2"])
    capsys.readouterr()


def test_lockstep_lead_is_validated(tmp_path):
    from offboard.core.config import ConfigError
    from sim_bridge.simconfig import load_sim_config

    assert load_sim_config().link.lockstep_lead == 0
    bad = tmp_path / "lead.toml"
    bad.write_text("[sim_link]\nlockstep_lead = 2\n")
    with pytest.raises(ConfigError, match=r"sim_link\.lockstep_lead"):
        load_sim_config(str(bad))


def test_lockstep_heartbeat_keepalive_in_wall_time_when_the_app_is_slow():
    with SimProcess("--lockstep", "--lockstep-timeout", "10") as sim:
        c = sim.api
        c.recv("SYSTEM_TIME", 5.0)
        c.send(rates_setpoint(c, 0.0, 0))
        beats, t0, t_sim = 0, time.monotonic(), 0
        while time.monotonic() - t0 < 2.5:  # a slow app: one step per 0.1 s wall (0.04x real time)
            m = c.recv(("SYSTEM_TIME", "HEARTBEAT"), 2.0)
            assert m is not None
            if m.get_type() == "HEARTBEAT":
                beats += 1
                continue
            t_sim = m.time_boot_ms
            time.sleep(0.1)
            c.send(rates_setpoint(c, 0.0, t_sim))
        assert 0 < t_sim < 200  # < 0.2 s of sim time: no 1 Hz-of-sim-time heartbeat due yet
        assert beats >= 2  # yet one per wall second


def test_attitude_and_normalised_actuator_setpoints_over_mavlink():
    """SET_ATTITUDE_TARGET type_mask 7 (attitude + thrust) and SET_ACTUATOR_CONTROL_TARGET group 0, in
    lockstep from the paper's airborne start (armed, Hold at 4 m)."""
    from offboard.core.geometry import euler_to_quat

    with SimProcess("--lockstep", "--lockstep-timeout", "10", "--scenario", "paper_ideal") as sim:
        c = sim.api
        assert c.recv("SYSTEM_TIME", 5.0).time_boot_ms == 0
        assert c.command(SET_INTERVAL, 30, 4000).result == mavlink.MAV_RESULT_ACCEPTED  # ATTITUDE each step
        q = [float(x) for x in euler_to_quat(math.radians(5.0), 0.0, 0.0)]

        def attitude(t_ms):
            return c.mav.set_attitude_target_encode(t_ms, 1, 1, 7, q, 0.0, 0.0, 0.0, 0.5)

        c.send(attitude(0))
        att = None
        for k in range(1, 751):  # 3 s
            while (m := c.recv(("ATTITUDE", "SYSTEM_TIME"), 5.0)).get_type() == "ATTITUDE":
                att = m
            if k == 1:
                assert c.command(SET_MODE, CUSTOM, 6, 0).result == mavlink.MAV_RESULT_ACCEPTED
            c.send(attitude(m.time_boot_ms))
        assert math.degrees(att.roll) == pytest.approx(5.0, abs=0.3) and abs(math.degrees(att.pitch)) < 0.3
        # group 0: normalised controls; thrust 0.5 of T_max = m g / MPC_THR_HOVER (= 12 N) is hover,
        # a pitch control of +0.01 of (d T_max / 2 = 1.5 N m) pitches the nose up at 0.0375 rad/s^2
        for k in range(250):  # 1 s
            while (m := c.recv(("ATTITUDE", "SYSTEM_TIME"), 5.0)).get_type() == "ATTITUDE":
                att = m
            if k == 0:
                q_rate0 = att.pitchspeed
            c.send(
                c.mav.set_actuator_control_target_encode(m.time_boot_ms * 1000, 0, 1, 1, [0, 0.01, 0, 0.5, 0, 0, 0, 0])
            )
        assert (att.pitchspeed - q_rate0) == pytest.approx(0.0375, rel=0.05)


def test_lockstep_echo_releases_and_mode_changes_are_told_in_their_block():
    """The marker's SYSTEM_TIME echo (time_unix_usec 0, API link) releases a step without being a setpoint;
    a GCS clock does not; a mode change is told by a HEARTBEAT in the block it happens in (a command's right
    after its ACK; the offboard-loss failsafe's in sim time), not at the next 1 Hz tick."""
    with SimProcess("--lockstep", "--lockstep-timeout", "10", "--scenario", "paper_ideal") as sim:
        c = sim.api
        assert c.recv("SYSTEM_TIME", 5.0).time_boot_ms == 0
        c.send(c.mav.system_time_encode(0, 0))  # the echo attaches and releases t = 0
        assert c.recv("SYSTEM_TIME", 2.0).time_boot_ms == 4
        c.send(c.mav.system_time_encode(1_700_000_000_000_000, 4))  # a clock, not an echo
        sim.gcs.send(sim.gcs.mav.system_time_encode(0, 4))  # an echo on the GCS link
        c.send(c.mav.system_time_encode(0, 3))  # an echo of an older step
        assert c.recv("SYSTEM_TIME", 0.5) is None  # still at 4 ms
        t_ms = 4
        for _ in range(50):  # setpoints, so that OFFBOARD is allowed
            c.send(rates_setpoint(c, 0.5, t_ms))
            t_ms = c.recv("SYSTEM_TIME", 2.0).time_boot_ms
        t_sp = t_ms - 4  # the last setpoint's step
        c.flush()
        c.send(c.mav.command_long_encode(1, 1, SET_MODE, 0, CUSTOM, 6, 0, 0, 0, 0, 0))
        m = c.recv(("COMMAND_ACK", "HEARTBEAT", "SYSTEM_TIME"), 2.0)
        assert m.get_type() == "COMMAND_ACK" and m.result == mavlink.MAV_RESULT_ACCEPTED
        m = c.recv(("HEARTBEAT", "SYSTEM_TIME"), 2.0)
        assert m.get_type() == "HEARTBEAT" and main_sub(m) == (6, 0)  # before the next marker
        hold_at = None
        while hold_at is None:  # echoes only: no setpoint keeps OFFBOARD alive
            c.send(c.mav.system_time_encode(0, t_ms))
            m = c.recv(("HEARTBEAT", "SYSTEM_TIME"), 2.0)
            while m.get_type() == "HEARTBEAT":
                if main_sub(m) == (4, 3):
                    hold_at = m
                m = c.recv(("HEARTBEAT", "SYSTEM_TIME"), 2.0)
            t_ms = m.time_boot_ms
            assert t_ms < t_sp + 3000
        assert hold_at.system_status == mavlink.MAV_STATE_CRITICAL
        # COM_OF_LOSS_T = 1 s after the last setpoint: in the block where it fired
        assert t_ms == t_sp + 1004, (t_sp, t_ms)


def test_lockstep_lead_1_runs_a_block_ahead_and_handles_input_at_the_boundary():
    """--lockstep-lead 1: after the marker of t_k the next block needs the answer to t_k - 4 ms; input is
    queued and handled at the block boundary in order, through that answer (what follows waits a block)."""
    with SimProcess("--lockstep", "--lockstep-timeout", "10", "--lockstep-lead", "1") as sim:
        c = sim.api

        def next_of(types, timeout=2.0):
            return c.recv(types, timeout)

        assert next_of("SYSTEM_TIME", 5.0).time_boot_ms == 0
        c.send(rates_setpoint(c, 0.0, 0))  # attach: the answer to t = 0 releases the block to 4 ms ...
        assert next_of("SYSTEM_TIME").time_boot_ms == 4
        assert next_of("SYSTEM_TIME").time_boot_ms == 8  # ... and (lead 1) the one to 8 ms
        assert next_of("SYSTEM_TIME", 0.3) is None  # the block to 12 ms waits for the answer to 4 ms
        # a request before the answer is handled at this boundary, one after it at the next
        c.send(c.mav.command_long_encode(1, 1, REQUEST_MESSAGE, 0, 2, 0, 0, 0, 0, 0, 0))  # SYSTEM_TIME: a reply
        after = c.mav.command_long_encode(1, 1, SET_INTERVAL, 0, 0, 500000, 0, 0, 0, 0, 0)
        c.sock.sendto(rates_setpoint(c, 0.0, 4).pack(c.mav) + after.pack(c.mav), c.remote)  # one datagram
        seen = [(m.get_type(), getattr(m, "command", None) or getattr(m, "time_boot_ms", None))
                for m in c.drain(0.3) if m.get_type() in ("COMMAND_ACK", "SYSTEM_TIME")]
        assert seen == [("COMMAND_ACK", REQUEST_MESSAGE), ("SYSTEM_TIME", 8),  # at 8 ms, then the answer to 4
                        ("SYSTEM_TIME", 12), ("COMMAND_ACK", SET_INTERVAL)]  # the marker, then the boundary at 12
        assert next_of("SYSTEM_TIME", 0.3) is None  # the block to 16 ms waits for the answer to 8 ms
        c.send(rates_setpoint(c, 0.0, 8))
        assert next_of("SYSTEM_TIME").time_boot_ms == 16


def test_a_sim_that_cannot_start_is_stopped_and_its_error_shown():
    """The shared launcher (offboard.cli.fly.launch_simulator): the sim exits at once on a bad option; the harness
    says so with the sim's own error, and offboard fly's launcher points at its log."""
    from offboard.cli.fly import SimulatorProcess

    with pytest.raises(RuntimeError, match=r"sim did not start(.|\n)*no_such_scenario"):
        SimProcess("--scenario", "no_such_scenario").start(timeout=20.0)
    sim = SimulatorProcess("no_such_scenario", log_path=None)
    with pytest.raises(RuntimeError, match="the simulator did not start"):
        sim.start(timeout=20.0)
    assert sim.proc is not None and sim.proc.poll() is not None
