"""Latency of the offboard app on UDP loopback: telemetry / features arrival -> setpoint on the wire.

    python benchmarks/bench_link.py [--clock vehicle|wall] [--servo 8] [--controller ibvs|fake]

The vehicle is the tests' scripted PX4-like vehicle (tests/scripted_vehicle.py) in a *separate
process*, so the app has its event loop and core to itself, as it would beside a real autopilot. The
app flies the whole mission (streams, OFFBOARD, arm, take-off to the paper's start pose, servo, land)
with the real IBVS controller (offboard.core.control, paper_ideal gains) fed with exact line features
computed from the app's own telemetry at 30 Hz.

Figures:

- ``telemetry -> setpoint`` (measured by the vehicle, both ends on its clock): from the moment the
  vehicle sends the first telemetry message of state time t to the arrival of the app's setpoint
  stamped t: two loopback hops, parsing, the state estimate, the controller, encoding. With
  ``--clock vehicle`` every 250 Hz state sample triggers a control step.
- ``features -> setpoint`` (measured in the app): from the moment a feature result is handed to the
  app to the return of ``sendto`` for the setpoint computed from it.
- the control rate achieved while streaming.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
os.environ.setdefault("MAVLINK20", "1")

from offboard.app.app import OffboardApp, run_event_loop  # noqa: E402
from offboard.app.frames import FrameResult  # noqa: E402
from offboard.app.settings import AppSettings, LinkSettings  # noqa: E402
from offboard.core.features import exact_features  # noqa: E402
from offboard.core.mission import MissionConfig  # noqa: E402
from offboard.core.setpoints import SetpointConfig  # noqa: E402

VEHICLE = textwrap.dedent(
    """
    import asyncio, json, signal, sys
    sys.path.insert(0, sys.argv[1])
    from tests.scripted_vehicle import ScriptedVehicle, Script

    async def main():
        v = ScriptedVehicle(Script(hover_param=0.5), position=(5.0, 2.5, 0.0))
        port = await v.start()
        print(json.dumps({"port": port}), flush=True)
        done = asyncio.Event()
        asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, done.set)
        await done.wait()
        lat = v.latencies
        print(json.dumps({"latencies": lat, "setpoints": len(v.setpoints)}), flush=True)
        await v.stop()

    asyncio.run(main())
    """
)


class FakeController:
    def update(self, state, features):
        from dataclasses import dataclass

        @dataclass
        class Out:
            t: float
            thrust: float
            thrust_rate: float
            tau: np.ndarray
            torque: np.ndarray
            status: str

        tau = -4.0 * state.omega
        return Out(state.t, 6.0, 0.0, tau, 0.4 * tau, "servo")


def make_controller(kind: str):
    if kind == "fake":
        return FakeController(), None
    from offboard.core.control import IbvsController
    from offboard.core.scenario import load_scenario

    sc = load_scenario("paper_ideal")
    return IbvsController(sc.gains, sc.control_target(), sc.model()), sc.lines


async def telemetry_features(app: OffboardApp, lines, rate: float = 30.0):
    """Exact features from the app's own telemetry (position + attitude), stamped with vehicle time."""
    from offboard.core.geometry import quat_to_rot  # noqa: F401  (kept for clarity of what is used)

    while True:
        await asyncio.sleep(1.0 / rate)
        est = app.estimator.estimate()
        pos = app.telemetry.position
        if est is None or pos is None or lines is None:
            continue
        try:
            feats = exact_features(lines, pos, est.rotation, est.t)
        except ValueError:
            continue
        yield FrameResult(feats, t_arrival=__import__("time").perf_counter())


async def bench(args) -> dict:
    proc = subprocess.Popen(
        [sys.executable, "-c", VEHICLE, str(REPO)], stdout=subprocess.PIPE, text=True, env={**os.environ}
    )
    try:
        port = json.loads(proc.stdout.readline())["port"]
        controller, lines = make_controller(args.controller)
        settings = AppSettings(
            link=LinkSettings(connect=f"udpout:127.0.0.1:{port}"),
            setpoints=SetpointConfig(mass=0.6, gravity=10.0),
            mission=MissionConfig(
                streams=((31, 250.0), (105, 250.0), (32, 50.0), (245, 5.0)),
                start_position=(5.0, 2.5, -4.0),
                servo_duration=args.servo,
                takeoff_settle=0.5,
                takeoff_tolerance=0.3,
                takeoff_speed_tolerance=0.3,
                features_lost_timeout=1.0,
            ),
            clock=args.clock,
            records_dir=Path(tempfile.mkdtemp(prefix="bench_link_")),
            status=False,
            handle_signals=False,
            wall_timeout=90.0,
        )
        app = OffboardApp(settings, controller)
        if lines is not None or args.controller == "fake":
            app.feature_source = telemetry_features(app, lines if lines is not None else [])
        summary = await app.run()
    finally:
        proc.terminate()
        try:
            out, _ = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
    vehicle = json.loads(out.strip().splitlines()[-1])
    lat = np.array(vehicle["latencies"]) * 1e3
    return {
        "outcome": summary.outcome,
        "reason": summary.reason,
        "clock": args.clock,
        "controller": args.controller,
        "control_rate_hz": round(summary.control_rate_hz, 1),
        "setpoints_sent": summary.setpoints_sent,
        "setpoints_received": vehicle["setpoints"],
        "telemetry_to_setpoint_ms": {
            "n": int(lat.size),
            "p50": round(float(np.percentile(lat, 50)), 3) if lat.size else None,
            "p99": round(float(np.percentile(lat, 99)), 3) if lat.size else None,
            "max": round(float(lat.max()), 3) if lat.size else None,
        },
        "features_to_setpoint_ms": {k: round(v, 3) for k, v in summary.latency_frame_ms.items()},
        "controller_errors": summary.controller_errors,
        "run_dir": summary.run_dir,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clock", choices=("vehicle", "wall"), default="vehicle")
    p.add_argument("--servo", type=float, default=8.0, help="seconds of servo (vehicle time)")
    p.add_argument("--controller", choices=("ibvs", "fake"), default="ibvs")
    args = p.parse_args()
    result = run_event_loop(bench(args))
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
