"""The app's lockstep answer, against a scripted vehicle on UDP loopback: every end-of-step marker is answered
(from t = 0, in every phase), and a marker waits for the features of the frames CAMERA_TRIGGER announced up to
its time (or for ``frame_wait_timeout``)."""

from __future__ import annotations

import asyncio
import os
import socket
import time

os.environ.setdefault("MAVLINK20", "1")
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.app.app import OffboardApp
from offboard.app.frames import FrameResult
from offboard.app.settings import AppSettings, LinkSettings
from offboard.core.features import FeaturesLost
from offboard.core.mission import MissionConfig

HOST = "127.0.0.1"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((HOST, 0))
        return int(s.getsockname()[1])


class Vehicle:
    """Sends SYSTEM_TIME markers and CAMERA_TRIGGERs to the app's port; collects its setpoints."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((HOST, 0))
        self.sock.setblocking(False)
        self.app = (HOST, port)
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = mavlink.MAVLink(None)

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.app)

    def marker(self, t_ms: int) -> None:
        self.send(mavlink.MAVLink_system_time_message(0, t_ms))

    def trigger(self, t_us: int, seq: int) -> None:
        self.send(mavlink.MAVLink_camera_trigger_message(t_us, seq))

    def heartbeat(self) -> None:
        self.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                                    mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4 << 16 | 3 << 24,
                                                    mavlink.MAV_STATE_STANDBY, 3))

    async def answer(self, timeout: float) -> tuple[str, int, float] | None:
        """(type, time_boot_ms, wall time) of the app's next answer to a marker - a SET_ATTITUDE_TARGET or the
        marker's SYSTEM_TIME echo - or None after ``timeout``."""
        loop = asyncio.get_running_loop()
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                data = await asyncio.wait_for(loop.sock_recv(self.sock, 65535), left)
            except asyncio.TimeoutError:
                return None
            for m in self.rx.parse_buffer(data) or []:
                if m.get_type() in ("SET_ATTITUDE_TARGET", "SYSTEM_TIME"):
                    return m.get_type(), m.time_boot_ms, time.monotonic()
        return None

    async def setpoint(self, timeout: float) -> tuple[int, float] | None:
        """(time_boot_ms, wall time) of the next answer (setpoint or echo), or None after ``timeout``."""
        a = await self.answer(timeout)
        return None if a is None else (a[1], a[2])


async def _fly(script, frame_wait_timeout: float = 0.3, frame_latency: float = 0.0):
    port = free_port()
    results: asyncio.Queue = asyncio.Queue()

    async def features():
        while True:
            yield await results.get()

    settings = AppSettings(
        link=LinkSettings(connect=f"udpin:{HOST}:{port}", heartbeat_hz=0.0),
        mission=MissionConfig(streams=(), vehicle_timeout=30.0),
        clock="lockstep",
        records_dir=None,
        status=False,
        handle_signals=False,
        frame_wait_timeout=frame_wait_timeout,
        frame_latency=frame_latency,
    )
    app = OffboardApp(settings, controller=None, feature_source=features())
    run = asyncio.create_task(app.run())
    await asyncio.sleep(0.2)  # the app's link is bound
    vehicle = Vehicle(port)
    vehicle.app_phase = lambda: app.mission.phase.value
    vehicle.app_vehicle_time = lambda: app.telemetry.vehicle_time
    vehicle.app_frames = lambda: app.frames
    try:
        await script(vehicle, results)
    finally:
        app.request_stop("test over")  # waiting for a vehicle: the mission ends at once
        summary = await asyncio.wait_for(run, 10.0)
        vehicle.sock.close()
    return app, summary


def lost(t: float, seq: int) -> FrameResult:
    return FrameResult(FeaturesLost(t, "test"), seq=seq, t_arrival=time.perf_counter())


def test_every_marker_is_answered_from_t0_in_any_phase():
    async def script(v: Vehicle, results):
        for k in range(20):  # the mission is still waiting for a heartbeat: the markers' echoes release the steps
            v.marker(4 * k)
            assert (await v.answer(2.0))[:2] == ("SYSTEM_TIME", 4 * k)

    app, summary = asyncio.run(_fly(script))
    # no setpoint outside streaming: a vehicle switched to OFFBOARD meanwhile must not get zero thrust
    assert app.mission.phase.value in ("wait_vehicle", "done") and summary.setpoints_sent == 0


def test_a_heartbeat_does_not_step_the_mission_in_lockstep():
    """The sim's wall-clock keepalive heartbeats land at wall-clock points of the stream: the mission reads the
    heartbeat at its own sim-time steps (every 50 ms of markers), not when one arrives."""

    async def script(v: Vehicle, results):
        v.marker(0)  # the first mission step (no vehicle heard yet)
        assert (await v.answer(2.0))[:2] == ("SYSTEM_TIME", 0)
        v.heartbeat()
        for t_ms in range(4, 52, 4):
            v.marker(t_ms)
            assert (await v.answer(2.0))[1] == t_ms
            assert v.app_phase() == "wait_vehicle", t_ms  # heard, but the mission has not stepped since
        v.marker(52)  # >= 50 ms after the last mission step: it steps and finds the heartbeat
        assert (await v.answer(2.0))[1] == 52
        assert v.app_phase() != "wait_vehicle"

    asyncio.run(_fly(script))


def test_a_marker_waits_for_the_announced_frame_and_goes_on_when_its_features_are_in():
    async def script(v: Vehicle, results):
        v.marker(0)
        assert (await v.setpoint(2.0))[0] == 0
        v.trigger(3000, 7)  # frame 7 of t = 3 ms, rendered in the block ending at 4 ms
        v.marker(4)
        assert await v.setpoint(0.1) is None  # held: no features of frame 7 yet
        await results.put(lost(0.003, 7))  # the extractor's answer (lost features count as in)
        t_ms, _ = await v.setpoint(2.0)
        assert t_ms == 4
        v.marker(8)  # nothing announced up to 8 ms: at once
        assert (await v.setpoint(2.0))[0] == 8
        # the features of frame 8 are in before its trigger arrives (camera socket vs. MAVLink): no wait
        await results.put(lost(0.010, 8))
        await asyncio.sleep(0.05)
        v.trigger(10000, 8)
        v.marker(12)
        assert (await v.setpoint(0.2))[0] == 12

    _app, summary = asyncio.run(_fly(script))
    assert summary.frame_wait_timeouts == 0 and summary.frame_triggers == 2 and summary.frames == 2


def test_a_frame_that_never_comes_holds_its_marker_for_the_timeout_only():
    async def script(v: Vehicle, results):
        v.marker(0)
        assert (await v.setpoint(2.0))[0] == 0
        v.trigger(2000, 3)
        v.marker(4)
        t0 = time.monotonic()
        t_ms, t1 = await v.setpoint(3.0)
        assert t_ms == 4 and 0.25 <= t1 - t0 < 1.0  # frame_wait_timeout = 0.3 s
        v.marker(8)  # frame 3 is given up: the next marker is not held for it
        assert (await v.setpoint(0.2))[0] == 8

    _app, summary = asyncio.run(_fly(script))
    assert summary.frame_wait_timeouts == 1


def test_a_held_marker_sees_nothing_that_came_after_it():
    """A sim running a block ahead (lockstep_lead 1) sends on while the app holds a marker: what came after the
    marker is dispatched after its answer, in order (a marker in it may hold again)."""

    async def script(v: Vehicle, results):
        v.marker(0)
        assert (await v.answer(2.0))[1] == 0
        v.trigger(3000, 7)
        v.marker(4)  # held for frame 7
        v.trigger(7000, 8)
        v.marker(8)  # the next block's, already here: held behind marker 4, then for frame 8
        await asyncio.sleep(0.1)
        assert v.app_vehicle_time() == 0.004 and await v.answer(0.05) is None
        await results.put(lost(0.003, 7))
        assert (await v.answer(2.0))[1] == 4
        assert v.app_vehicle_time() == 0.008 and await v.answer(0.1) is None  # marker 8 holds for frame 8
        await results.put(lost(0.007, 8))
        assert (await v.answer(2.0))[1] == 8

    _app, summary = asyncio.run(_fly(script))
    assert summary.frame_wait_timeouts == 0 and summary.frames == 2


def test_features_count_from_the_first_answer_at_or_after_their_frame_time():
    """Features of a frame later than a marker (a sim a block ahead rendered it already) are not used in that
    marker's answer, but in the first one at or after the frame's time."""

    async def script(v: Vehicle, results):
        v.marker(0)
        assert (await v.answer(2.0))[1] == 0
        await results.put(lost(0.006, 2))  # frame of t = 6 ms, in before marker 4 is answered
        await asyncio.sleep(0.05)
        v.marker(4)
        assert (await v.answer(2.0))[1] == 4
        assert v.app_frames() == 0
        v.marker(8)
        assert (await v.answer(2.0))[1] == 8
        assert v.app_frames() == 1

    asyncio.run(_fly(script))


def test_with_a_frame_latency_markers_go_on_until_the_features_are_due_then_wait_for_them():
    """``frame_latency`` (the camera's exposure_latency_s): the features of a frame of time t_f are used from the
    first answer at or after t_f + latency, and only that marker waits for them; the ones before are answered
    at once while the frame is extracted."""

    async def script(v: Vehicle, results):
        v.marker(0)
        assert (await v.answer(2.0))[1] == 0
        v.trigger(3000, 7)  # frame of t = 3 ms: due at 3 + 10 = 13 ms
        for t_ms in (4, 8, 12):
            v.marker(t_ms)
            assert (await v.answer(0.2))[1] == t_ms  # not held
        await results.put(lost(0.003, 7))
        await asyncio.sleep(0.05)
        assert v.app_frames() == 0  # in, but not due before 13 ms
        v.marker(16)
        assert (await v.answer(2.0))[1] == 16
        assert v.app_frames() == 1
        v.trigger(19000, 8)  # due at 29 ms
        v.marker(20)
        assert (await v.answer(0.2))[1] == 20
        v.marker(28)
        assert (await v.answer(0.2))[1] == 28
        v.marker(32)
        assert await v.answer(0.1) is None  # due and not in: held
        await results.put(lost(0.019, 8))
        assert (await v.answer(2.0))[1] == 32
        assert v.app_frames() == 2

    _app, summary = asyncio.run(_fly(script, frame_latency=0.010))
    assert summary.frame_wait_timeouts == 0 and summary.frames == 2


def test_frame_latency_is_the_scenarios_camera_exposure_latency_and_a_bad_one_is_named():
    from offboard.core.config import ConfigError, load_toml, resolve_config

    merged = {**load_toml(resolve_config("paper_ideal_pixels")), **load_toml(resolve_config("link"))}
    assert AppSettings.from_config(merged).frame_latency == 0.0
    merged["camera"] = {**merged["camera"], "exposure_latency_s": 0.02}
    assert AppSettings.from_config(merged).frame_latency == 0.02
    merged["camera"]["exposure_latency_s"] = -0.01
    with pytest.raises(ConfigError, match=r"camera\.exposure_latency_s"):
        AppSettings.from_config(merged, "x.toml")
    assert AppSettings.from_config(load_toml(resolve_config("link"))).frame_latency == 0.0  # no [camera]
