"""TIMESYNC clock mapping: the pure estimator on synthetic exchanges, then against the real sim process."""

from __future__ import annotations

import asyncio
import random
import statistics
import time

import pytest
from sim_harness import SimProcess

from offboard.app.link import MavLink
from offboard.app.timesync import TimesyncEstimator, TimesyncResponder, TimesyncSource, VehicleClock
from offboard.cli.fly import HOST, SimulatorProcess, free_udp_port

MS = 1_000_000
S = 1_000_000_000


class FakeVehicle:
    """A vehicle clock ``offset + (1 + drift) * host`` behind a link with a per-direction delay (ns)."""

    def __init__(self, offset: int, drift: float = 0.0) -> None:
        self.offset, self.drift = offset, drift

    def clock(self, host_ns: float) -> int:
        return round(self.offset + (1.0 + self.drift) * host_ns)

    def exchange(self, est: TimesyncEstimator, t_send: int, up: int, down: int) -> bool:
        ts1 = est.request(t_send)
        tc1 = self.clock(t_send + up)
        return est.on_reply(tc1, ts1, t_send + up + down)

    def error_ms(self, est: TimesyncEstimator, host_ns: int) -> float:
        v = est.vehicle_ns(host_ns)
        assert v is not None
        return (v - self.clock(host_ns)) / MS


def test_symmetric_exchange_is_exact_and_reports_rtt():
    est = TimesyncEstimator()
    veh = FakeVehicle(offset=-123 * S)  # vehicle booted long after the host clock's origin
    assert not est.valid() and est.vehicle_ns(0) is None
    assert veh.exchange(est, 50 * S, 2 * MS, 2 * MS)
    assert est.valid(51 * S)
    assert est.rtt_ns == 4 * MS
    assert est.offset_ns == pytest.approx(-123 * S, abs=1)
    assert VehicleClock(est, host=lambda: 60.0).now() == pytest.approx(60.0 - 123.0, abs=1e-6)


def test_asymmetric_delay_error_is_bounded_by_half_rtt():
    est = TimesyncEstimator()
    veh = FakeVehicle(offset=7 * S)
    veh.exchange(est, 10 * S, 9 * MS, 1 * MS)
    assert abs(veh.error_ms(est, 11 * S)) == pytest.approx(4.0, abs=1e-3)  # (up - down) / 2
    assert abs(veh.error_ms(est, 11 * S)) <= est.rtt_ns / 2 / MS


def test_jitter_and_outliers_min_rtt_sample_wins():
    rng = random.Random(3)
    est = TimesyncEstimator(window=10)
    veh = FakeVehicle(offset=5 * S)
    errors = []
    for k in range(60):
        t = 100 * S + k * S
        if k % 7 == 3:  # a queued reply: 200 ms on the way back
            assert not veh.exchange(est, t, 1 * MS, 200 * MS)
            continue
        up, down = (rng.randint(500_000, 3 * MS) for _ in range(2))
        veh.exchange(est, t, up, down)
        if k >= 10:
            errors.append(abs(veh.error_ms(est, t)))
    assert est.rejected >= 8
    assert max(errors) < 1.5  # jitter up to 3 ms each way; the min-RTT sample is within ~1 ms
    # one raw sample can be off by (3 - 0.5) / 2 ms: the estimate is better than a naive last-sample
    assert statistics.median(errors) < 1.0


def test_drift_is_tracked_by_the_window():
    est = TimesyncEstimator(window=5)
    veh = FakeVehicle(offset=2 * S, drift=200e-6)  # 200 ppm: 0.2 ms/s, 60 ms over the run
    worst = 0.0
    for k in range(300):
        t = k * S
        veh.exchange(est, t, 1 * MS, 1 * MS)
        if k > 5:
            worst = max(worst, abs(veh.error_ms(est, t)))
    assert worst < 1.5  # window 5 s x 0.2 ms/s (a frozen offset would be 60 ms off at the end)
    assert abs(veh.error_ms(est, 299 * S)) < 1.5


def test_unknown_replies_requests_and_stale_estimates():
    est = TimesyncEstimator(max_age_ns=3 * S)
    veh = FakeVehicle(offset=S)
    assert not est.on_reply(veh.clock(0), 424242, 5 * MS)  # not an answer to one of our requests
    ts1 = est.request(0)
    assert not est.on_reply(0, ts1, 1 * MS)  # tc1 = 0 is a request, not a reply
    assert est.on_reply(veh.clock(MS), ts1, 2 * MS)
    assert not est.on_reply(veh.clock(MS), ts1, 2 * MS)  # answered once already
    assert est.valid(2 * S) and not est.valid(4 * S)
    assert VehicleClock(est).now(4.0) is None


def test_vehicle_reboot_restarts_the_estimate():
    est = TimesyncEstimator(reset_count=3)
    veh = FakeVehicle(offset=10 * S)
    for k in range(5):
        veh.exchange(est, k * S, MS, MS)
    veh.offset = -3 * S  # rebooted: its clock starts over
    assert not veh.exchange(est, 5 * S, MS, MS)
    assert not veh.exchange(est, 6 * S, MS, MS)
    assert abs(veh.error_ms(est, 6 * S)) > 1000  # still the old estimate: two replies are not a reboot
    assert veh.exchange(est, 7 * S, MS, MS)
    assert est.resets == 1
    assert abs(veh.error_ms(est, 7 * S)) < 0.01


# -- the real sim process ------------------------------------------------------------------------------


def _telemetry_error_ms(clock: VehicleClock, stamps: list[tuple[float, float]]) -> list[float]:
    """(host arrival s, vehicle stamp s) -> how far the mapped arrival time is after the vehicle stamp."""
    return [(clock.now(h) - v) * 1e3 for h, v in stamps]


def test_sim_timesync_maps_host_time_to_time_boot():
    with SimProcess("--speed", "1") as sim:
        c = sim.api
        est = TimesyncEstimator()
        for _ in range(15):
            ts1 = est.request(time.monotonic_ns())
            c.send(c.mav.timesync_encode(0, ts1))
            reply = c.recv("TIMESYNC", 2.0, cond=lambda m, ts1=ts1: m.ts1 == ts1 and m.tc1 != 0)
            assert reply is not None
            est.on_reply(reply.tc1, reply.ts1, time.monotonic_ns())
            time.sleep(0.02)
        assert est.valid(time.monotonic_ns()) and est.accepted >= 10
        assert est.rtt_ns < 20 * MS
        clock = VehicleClock(est)
        c.flush()
        stamps = []
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline:
            m = c.recv("HIGHRES_IMU", 1.0)
            assert m is not None
            stamps.append((time.monotonic(), m.time_usec * 1e-6))
        errors = _telemetry_error_ms(clock, stamps)
        assert len(errors) >= 20
        # arrival is just after the stamp (transit and parsing; the sim stamps TIMESYNC with its step time)
        assert -3.0 < statistics.median(errors) < 6.0, errors


def test_timesync_source_on_the_app_link_against_the_sim():
    """TimesyncSource sends on a MavLink (the app's link kind) and feeds the replies to the estimator."""
    port = free_udp_port()
    sim = SimulatorProcess("paper_ideal_pixels", lockstep=False, speed=1.0, camera="off", api_port=port,
                           gcs_port=free_udp_port(), truth_port=free_udp_port())

    async def inner():
        for k in range(15):
            await asyncio.sleep(0.1)
            yield k

    async def main():
        link = MavLink(f"udpin:{HOST}:{port}", heartbeat_hz=2.0)
        stamps: list[tuple[float, float]] = []

        def on_msg(msg):
            if msg.get_type() == "HIGHRES_IMU":
                stamps.append((time.monotonic(), msg.time_usec * 1e-6))

        est = TimesyncEstimator()
        source = TimesyncSource(inner(), est, fast_period=0.05)
        await link.open()
        try:
            await asyncio.wait_for(link.connected.wait(), 10.0)  # the sim talks first: now we know its port
            source.attach_link(link)  # what run_app does before iterating it
            link.add_listener(on_msg)
            items = [item async for item in source]
        finally:
            await link.close()
        return items, est, stamps, source

    with sim:
        items, est, stamps, source = asyncio.run(main())
    assert items == list(range(15))
    assert source.sent >= 10 and est.accepted >= 10
    clock = VehicleClock(est)
    recent = stamps[-100:]
    assert len(recent) >= 50
    errors = _telemetry_error_ms(clock, recent)
    assert -3.0 < statistics.median(errors) < 6.0


def test_responder_answers_the_vehicles_requests_over_udp():
    """A vehicle's TIMESYNC request (tc1 = 0) gets tc1 = our clock, ts1 echoed; replies are not answered."""

    async def main():
        app = MavLink(f"udpin:{HOST}:0", heartbeat_hz=0.0)
        await app.open()
        responder = TimesyncResponder(app)
        app.add_listener(responder)
        vehicle = MavLink(f"udpout:{HOST}:{app.local_address[1]}", heartbeat_hz=0.0)
        await vehicle.open()
        try:
            replies = []
            for ts1 in (1234567890, 42):
                before = time.monotonic_ns()
                vehicle.send(vehicle.mav.timesync_encode(0, ts1))
                reply = await vehicle.recv_match("TIMESYNC", timeout=5.0)
                replies.append((ts1, before, reply, time.monotonic_ns()))
            vehicle.send(vehicle.mav.timesync_encode(99, 7))  # a reply to somebody: no answer
            extra = await vehicle.recv_match("TIMESYNC", timeout=0.3)
        finally:
            await vehicle.close()
            await app.close()
        return replies, extra, responder.answered

    replies, extra, answered = asyncio.run(main())
    for ts1, before, reply, after in replies:
        assert reply is not None and reply.ts1 == ts1
        assert before <= reply.tc1 <= after
    assert extra is None and answered == 2


# -- offboard run's live camera path ---------------------------------------------------------------


@pytest.fixture(scope="module")
def live_video(tmp_path_factory):
    """A video file opened through a ``file://`` URL: OpenCV reads it, ``offboard run`` treats it as live."""
    import cv2
    import numpy as np

    path = tmp_path_factory.mktemp("live") / "stripes.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (640, 480))
    image = np.zeros((480, 640, 3), np.uint8)
    image[:, 200:260] = 255
    for _ in range(240):
        writer.write(image)
    writer.release()
    return f"file://{path}"


def test_live_source_without_a_link_stamps_nothing(live_video):
    from offboard.cli.fly import live_feature_source
    from offboard.core.config import ConfigError
    from offboard.core.scenario import load_scenario

    sc = load_scenario("paper_ideal_pixels")
    with pytest.raises(ConfigError, match="camera-latency"):
        live_feature_source(sc, live_video, -0.01)

    async def main():
        return [item async for item in live_feature_source(sc, live_video)]

    assert asyncio.run(main()) == []  # no TIMESYNC, no vehicle time: frames are dropped, never guessed
