"""Real flight records for the replay / report tests: the offboard app flies a whole mission (streams,
OFFBOARD, arm, take-off, IBVS servo on two lines, land) against the scripted PX4-like vehicle on UDP
loopback, with the real IbvsController and exact line features from the vehicle's true pose at 30 Hz.
The run folder is written by the app's own RunRecorder. One flight per test session (~6 s)."""

from __future__ import annotations

import asyncio
import copy
import os
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("MAVLINK20", "1")

from offboard.analysis.rebuild import build_controller, estimator_from_config
from offboard.app.app import OffboardApp, run_app
from offboard.app.settings import AppSettings, LinkSettings
from offboard.core.config import Fields
from offboard.core.control import IbvsController
from offboard.core.features import exact_features
from offboard.core.geometry import quat_to_rot
from offboard.core.mission import MissionConfig
from offboard.core.scenario import Target, load_scenario
from offboard.core.setpoints import SetpointConfig
from tests.scripted_vehicle import Script, ScriptedVehicle

START = (1.0, 0.5, 0.0)

CONFIG: dict[str, Any] = {
    "vehicle": {"mass": 0.6, "inertia_diag": [0.4, 0.4, 0.6], "gravity": 10.0, "arm": 0.25, "kappa": 0.01},
    # two lines 2 m apart, 2 m below the start pose (z = -0.6): the goal is 2 m above them, centred
    "target": {"direction": [1.0, 0.0, 0.0], "center": [0.0, 0.0, 1.4], "count": 2, "spacing": 2.0},
    "setpoint": {"height": 2.0, "speed": 0.3, "lateral": 0.0, "goal_ramp_time": 1.0},
    "gains": {
        "k1": 0.4,
        "k2": 6.0,
        "k3": 3.5,
        "k4": 2.0,
        "l2": 1.0,
        "l3": 1.0,
        "l4": 1.0,
        "c1": 1.0,
        "c2": 1.0,
        "lambda_min": 0.01,
        "lambda_max": 5.0,
    },
    "link": {"connect": "udpout:127.0.0.1:9", "sysid": 7},
    "app": {
        "output": "rates",
        "law": "torque",  # the torque law through rate_lead_time (CONFIG_RATES_LAW: the rates-level law)
        "control_rate_hz": 250.0,
        "clock": "wall",
        "servo_duration": 2.5,
        "prestream_time": 0.6,
        "start_position": [1.0, 0.5, -0.6],
        "takeoff_tolerance": 0.2,
        "takeoff_speed_tolerance": 0.3,
        "takeoff_settle": 0.2,
        "takeoff_timeout": 15.0,
        "status": False,
        "streams": {"ODOMETRY": 0.0, "LOCAL_POSITION_NED": 50.0, "EXTENDED_SYS_STATE": 10.0},
    },
    "failsafe": {"command_timeout": 0.3, "features_lost_timeout": 0.4, "land_timeout": 10.0, "vehicle_timeout": 5.0},
}


async def _features(vehicle: ScriptedVehicle, lines, rate: float = 30.0):
    while True:
        await asyncio.sleep(1.0 / rate)
        st = vehicle.state
        try:
            yield exact_features(lines, st.position.copy(), quat_to_rot(st.quaternion), st.time)
        except ValueError:
            continue


async def _fly(folder: Path, config: dict[str, Any], estimator: str | None = None) -> Any:
    vehicle = ScriptedVehicle(Script(hover_param=0.42), position=START)
    port = await vehicle.start()
    data = copy.deepcopy(config)
    data["link"]["connect"] = f"udpout:127.0.0.1:{port}"
    settings = AppSettings.from_config(
        data, records_dir=folder, run_name="flight", status=False, handle_signals=False, wall_timeout=40.0
    )
    lines = Target.from_fields(Fields(data["target"], "target")).lines()
    try:
        features = _features(vehicle, lines)
        est = None if estimator is None else estimator_from_config(estimator, data)
        controller = build_controller(data, law=settings.controller_law)
        return await run_app(settings, controller=controller, feature_source=features, estimator=est)
    finally:
        await vehicle.stop()


# the other output and clock: SET_ACTUATOR_CONTROL_TARGET (group 200: N m, N) stepped on the vehicle's clock
CONFIG_TORQUE: dict[str, Any] = copy.deepcopy(CONFIG)
CONFIG_TORQUE["app"].update({"output": "torque", "torque_group": 200, "clock": "vehicle", "servo_duration": 1.5})
# the rates-level law (offboard/core/rates_law.py) with its integral action, the hold's height integral and the
# hand-over blend on
CONFIG_RATES_LAW: dict[str, Any] = copy.deepcopy(CONFIG)
CONFIG_RATES_LAW["app"].update({"law": "rates", "handover_time": 0.5, "hold": {"ki": 0.4}})
CONFIG_RATES_LAW["rates_gains"] = {
    "k1": 0.4, "k2": 3.0, "k3": 2.0, "l2": 1.0, "l3": 1.0, "c1": 1.0, "lambda_min": 0.01, "lambda_max": 2.5,
    "ki_image": 0.02, "ki_speed": 0.2, "integral_force_max": 1.5, "integral_band": 0.05,
}  # fmt: skip

_CACHE: dict[str, Any] = {}


async def vehicle_clock_features(app: OffboardApp, lines, rate: float = 30.0):
    """Exact features from the app's own telemetry at ``rate`` Hz of vehicle time (the sim, --sensors ideal)."""
    last = None
    while True:
        await asyncio.sleep(0.0005)
        vt, est, pos = app.telemetry.vehicle_time, app.estimator.estimate(), app.telemetry.position
        if vt is None or est is None or pos is None or (last is not None and vt - last < 1.0 / rate - 1e-9):
            continue
        last = vt
        yield exact_features(lines, pos, est.rotation, est.t)


def sim_run(base: Path) -> tuple[Path, Any]:
    """(run folder, RunSummary) of the app flying paper_ideal against ``python -m sim_bridge --lockstep`` (a
    separate process, UDP loopback), settings built in code (config.json is then a dump of AppSettings and
    carries no scenario), 2 s of servo, then AUTO.LOITER. Made once per session."""
    if "sim" in _CACHE:
        return _CACHE["sim"]
    from tests.sim_harness import SimProcess

    sc = load_scenario("paper_ideal")
    sim = SimProcess("--scenario", "paper_ideal", "--lockstep").start()
    port = sim.api.port
    sim.api.sock.close()  # the app binds the port the sim sends its API link to
    settings = AppSettings(
        link=LinkSettings(connect=f"udpin:127.0.0.1:{port}"),
        setpoints=SetpointConfig(mass=0.6, gravity=10.0),
        mission=MissionConfig(
            streams=((31, 250.0), (105, 250.0), (32, 250.0), (245, 5.0)),
            start_position=(5.0, 2.5, -4.0),
            servo_duration=2.0,
            takeoff_settle=0.2,
            on_stop="loiter",
        ),
        clock="lockstep",
        law="torque",  # the IbvsController below
        records_dir=base,
        status=False,
        handle_signals=False,
        wall_timeout=60.0,
    )

    async def main():
        app = OffboardApp(settings, IbvsController(sc.gains, sc.control_target(), sc.model()))
        app.feature_source = vehicle_clock_features(app, sc.lines)
        return await app.run()

    try:
        summary = asyncio.run(asyncio.wait_for(main(), 90.0))
    finally:
        sim.stop()
    assert summary.outcome == "completed", summary
    _CACHE["sim"] = (Path(summary.run_dir), summary)
    return _CACHE["sim"]


def app_run(base: Path, variant: str = "rates") -> tuple[Path, Any]:
    """(run folder, RunSummary) of one real app flight ("rates": wall clock, SET_ATTITUDE_TARGET from the torque law;
    "torque": vehicle clock, SET_ACTUATOR_CONTROL_TARGET; "ekf": as "rates" with the EKF
    (estimator.telemetry.EkfTelemetryEstimator) as the app's estimator; "rates_law": as "rates" with the rates-level
    law), made once per session under ``base``."""
    if variant not in _CACHE:
        cfg = {"torque": CONFIG_TORQUE, "rates_law": CONFIG_RATES_LAW}.get(variant, CONFIG)
        est = "ekf" if variant == "ekf" else None
        summary = asyncio.run(asyncio.wait_for(_fly(base, cfg, est), 60.0))
        assert summary.outcome == "completed", summary
        _CACHE[variant] = (Path(summary.run_dir), summary)
    return _CACHE[variant]


__all__ = ["CONFIG", "CONFIG_RATES_LAW", "CONFIG_TORQUE", "app_run", "np", "sim_run"]
