"""The offboard app against the built-in simulator (``python -m sim_bridge``) as a separate process,
over UDP loopback: the paper's scenario flown through MAVLink with the real IBVS controller, in
``rates`` mode (exact features computed from the app's own telemetry, ``--sensors ideal``: the true
pose) and ``torque`` mode from pixels (the sim's camera stream through offboard.core.vision), and the app
killed and restarted mid-flight.
"""

from __future__ import annotations

import asyncio
import json
import os
import select
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

pytest.importorskip("sim_bridge.mavlink_sim")

from offboard.app.app import OffboardApp
from offboard.app.frames import FrameResult
from offboard.app.settings import AppSettings, LinkSettings
from offboard.core.autopilots import px4_mode
from offboard.core.control import IbvsController
from offboard.core.mission import MissionConfig
from offboard.core.scenario import load_scenario
from offboard.core.setpoints import SetpointConfig
from offboard.records.writer import LINK_OUT
from tests.flight_records import vehicle_clock_features
from tests.mavlogdump import read_tlog
from tests.sim_harness import SimProcess

REPO = Path(__file__).resolve().parent.parent
STREAMS = ((31, 250.0), (105, 250.0), (32, 250.0), (245, 5.0))


async def exact_features_on_vehicle_clock(app: OffboardApp, lines, rate: float = 30.0):
    """:func:`tests.flight_records.vehicle_clock_features` with each result's arrival time (for latency)."""
    async for features in vehicle_clock_features(app, lines, rate):
        yield FrameResult(features, t_arrival=time.perf_counter())


def app_settings(port: int, records: Path, *, mode: str = "rates", servo: float = 6.0, **mission) -> AppSettings:
    return AppSettings(
        link=LinkSettings(connect=f"udpin:127.0.0.1:{port}"),
        setpoints=SetpointConfig(mode=mode, mass=0.6, gravity=10.0, torque_group=200 if mode == "torque" else 0),
        mission=MissionConfig(
            streams=STREAMS, start_position=(5.0, 2.5, -4.0), servo_duration=servo, takeoff_settle=0.2, **mission
        ),
        clock="lockstep",
        records_dir=records,
        status=False,
        handle_signals=False,
        wall_timeout=120.0,
    )


def start_sim(*args: str) -> tuple[SimProcess, int]:
    sim = SimProcess("--scenario", "paper_ideal", *args).start()
    port = sim.api.port
    sim.api.sock.close()  # the app binds the port the sim sends its API link to
    return sim, port


def positions(tlog: Path) -> np.ndarray:
    rows = read_tlog(tlog)
    return np.array(
        [
            (m.time_boot_ms * 1e-3, m.x, m.y, m.z, m.vx)
            for _, link, m in rows
            if link == 0 and m.get_type() == "LOCAL_POSITION_NED"
        ]
    )


def pixel_features(sc, camera_port: int):
    """Frames from the sim's camera stream through the real extractor, in a worker thread."""
    from offboard.app.frames import camera_stream_frames, extract_in_thread, extractor_function
    from offboard.core.camera import CameraConfig
    from offboard.core.config import Fields
    from offboard.core.scene import StripeConfig
    from offboard.core.vision import ExtractorConfig, LineExtractor

    cam = CameraConfig.from_fields(Fields(sc.raw.get("camera", {}), "camera"))
    stripes = StripeConfig.from_fields(Fields(sc.raw.get("stripes", {}), "stripes"))
    ex = LineExtractor(
        cam,
        ExtractorConfig(
            expected_lines=len(sc.lines),
            polarity=stripes.polarity,
            max_stripe_px=max(8.0, cam.fx * stripes.width_m / 0.6),
        ),
    )
    return extract_in_thread(camera_stream_frames("127.0.0.1", camera_port), extractor_function(ex))


@pytest.mark.parametrize("mode", ["rates", "torque"])
def test_paper_ideal_through_mavlink_lockstep(tmp_path, mode):
    """rates: exact features, the whole mission down to landing and disarming (the sim's landing sped up
    through PARAM_SET); torque: features from the sim's rendered frames, servo, then hold."""
    pixels = mode == "torque"
    sc = load_scenario("paper_ideal_pixels" if pixels else "paper_ideal")
    sim = SimProcess("--scenario", sc.name, "--lockstep", camera=pixels).start()
    port = sim.api.port
    sim.api.sock.close()  # the app binds the port the sim sends its API link to
    try:
        for name, value in (("MPC_LAND_SPEED", 2.0), ("MPC_Z_VEL_MAX_DN", 2.0)):
            sim.gcs.send(sim.gcs.mav.param_set_encode(1, 1, name.encode(), value, 9))
            assert sim.gcs.recv("PARAM_VALUE", 5.0, cond=lambda m, n=name: m.param_id == n).param_value == value

        async def main():
            settings = app_settings(port, tmp_path, mode=mode, on_stop="loiter" if pixels else "land")
            app = OffboardApp(settings, IbvsController(sc.gains, sc.control_target(), sc.model()))
            if pixels:
                app.feature_source = pixel_features(sc, sim.info["ports"]["camera"])
            else:
                app.feature_source = exact_features_on_vehicle_clock(app, sc.lines)
            return await app.run()

        summary = asyncio.run(main())
    finally:
        sim.stop()
    assert summary.outcome == "completed", summary
    dsts = [d for _, d, _ in summary.transitions]
    assert dsts[-4:] == (["takeoff", "servo", "leave", "done"] if pixels else ["leave", "landing", "disarm", "done"])
    assert ("arm", "takeoff", "vehicle already armed") in summary.transitions  # the sim starts in the air
    assert summary.controller_errors == 0 and summary.setpoint_errors == 0
    if pixels:
        # a few frames lose a line while the first large roll of the servo swings the camera
        assert summary.frames > 100 and summary.features_lost < 0.1 * summary.frames
    tlog = Path(summary.run_dir) / "flight.tlog"
    p = positions(tlog)
    t_servo = p[0, 0] + 0.5
    before = p[p[:, 0] < t_servo]
    assert before[:, 3].max() < -3.8  # held at the start pose while switching to OFFBOARD: no sag
    flying = p[p[:, 3] < -1.0]
    # 6 s of the paper's servo: y from 2.5 toward 0, v_x toward 0.5 m/s (Fig. 7)
    assert flying[-1, 2] < 1.2 and flying[:, 4].max() > 0.4
    # the image error |delta1| the controller saw, from the run's control.csv: it shrinks during servo
    import csv

    with open(Path(summary.run_dir) / "control.csv", newline="") as fh:
        d1 = [float(r["delta1_norm"]) for r in csv.DictReader(fh) if r["phase"] == "servo" and r["delta1_norm"]]
    assert len(d1) > 500 and d1[-1] < 0.6 * d1[0]
    sent = [m for _, link, m in read_tlog(tlog) if link == LINK_OUT]
    kind = "SET_ATTITUDE_TARGET" if mode == "rates" else "SET_ACTUATOR_CONTROL_TARGET"
    assert sum(m.get_type() == kind for m in sent) == summary.setpoints_sent
    tool = shutil.which("mavlogdump.py")
    if tool is not None and mode == "rates":  # pymavlink's own tool reads every setpoint back
        out = subprocess.run(
            [sys.executable, tool, "--types", kind, str(tlog)], capture_output=True, text=True, timeout=60
        )
        assert out.returncode == 0 and out.stdout.count(kind) == summary.setpoints_sent


APP_CHILD = textwrap.dedent(
    """
    import asyncio, logging, sys
    sys.path.insert(0, sys.argv[1])
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(message)s")
    from pathlib import Path
    from tests.test_app_sim import app_settings, exact_features_on_vehicle_clock
    from offboard.app.app import OffboardApp
    from offboard.core.control import IbvsController
    from offboard.core.scenario import load_scenario

    async def main():
        sc = load_scenario("paper_ideal")
        s = app_settings(int(sys.argv[2]), Path(sys.argv[3]), servo=60.0)
        app = OffboardApp(s, IbvsController(sc.gains, sc.control_target(), sc.model()))
        app.feature_source = exact_features_on_vehicle_clock(app, sc.lines)
        await app.run()

    asyncio.run(main())
    """
)


def test_app_killed_mid_flight_vehicle_fails_safe_and_a_new_app_takes_over(tmp_path):
    sc = load_scenario("paper_ideal")
    sim, port = start_sim("--lockstep")
    child = None
    try:
        child = subprocess.Popen(
            [sys.executable, "-c", APP_CHILD, str(REPO), str(port), str(tmp_path / "first")],
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONPATH": str(REPO)},
        )
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline:
            r, _, _ = select.select([child.stderr], [], [], 0.5)
            if r and "-> servo" in child.stderr.readline():
                break
        else:
            pytest.fail("the first app never reached servo")
        time.sleep(1.0)
        child.send_signal(signal.SIGKILL)
        child.wait(5)
        # the sim (lockstep runs on in real time without the app) fails safe: OFFBOARD -> Hold, still armed
        sim.gcs.flush()
        hb = sim.gcs.recv("HEARTBEAT", timeout=6.0, cond=lambda m: m.type == 2 and px4_mode(m.custom_mode) != (6, 0))
        assert hb is not None and px4_mode(hb.custom_mode) == (4, 3) and hb.base_mode & 128

        async def second():
            s = app_settings(port, tmp_path / "second", servo=2.0, on_stop="loiter")
            app = OffboardApp(s, IbvsController(sc.gains, sc.control_target(), sc.model()))
            app.feature_source = exact_features_on_vehicle_clock(app, sc.lines)
            return await app.run()

        summary = asyncio.run(second())
    finally:
        if child is not None and child.poll() is None:
            child.kill()
        sim.stop()
    assert summary.outcome == "completed", summary
    dsts = [d for _, d, _ in summary.transitions]
    assert "servo" in dsts and ("arm", "takeoff", "vehicle already armed") in summary.transitions
    assert "holding in AUTO.LOITER" in summary.reason
    # the first run's records survived the SIGKILL and read back
    first = next((tmp_path / "first").iterdir())
    assert len(read_tlog(first / "flight.tlog")) > 1000
    assert json.loads((first / "events.jsonl").read_text().splitlines()[0])["event"] == "transition"
