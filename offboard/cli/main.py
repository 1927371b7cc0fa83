"""The ``offboard`` command line. Each sub-command is a thin edge over pure code."""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from offboard.app.link import LinkError
from offboard.cli.fly import FLY_LOCKSTEP_LEAD
from offboard.core.config import ConfigError
from offboard.core.keys import KeyFileError


def _finite(text: str, ok: Callable[[float], bool], what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and ok(value)):
        raise argparse.ArgumentTypeError(f"{text!r}: must be a finite number {what}")
    return value


def positive_seconds(text: str) -> float:
    """A finite number > 0 (durations, speed factors); argparse's message names the option."""
    return _finite(text, lambda v: v > 0.0, "> 0")


def non_negative_seconds(text: str) -> float:
    """A finite number >= 0 (latencies)."""
    return _finite(text, lambda v: v >= 0.0, ">= 0")


def udp_port(text: str) -> int:
    """A port number 0..65535 (0: any free port)."""
    if not text.isdigit() or int(text) > 65535:
        raise argparse.ArgumentTypeError(f"{text!r}: must be a port number 0..65535")
    return int(text)


def cmd_simulate(args: argparse.Namespace) -> int:
    from offboard.analysis.plots import trajectory_figure
    from offboard.cli.analysis import progress_bar
    from offboard.core.scenario import load_scenario
    from offboard.core.steady_state import drag_steady_pitch, drag_steady_speed
    from sim_bridge.harness.inprocess import LOG_COLUMNS, run_scenario, summarize

    sc = load_scenario(args.scenario)
    if args.estimator or args.features:
        sc = sc.with_sensing(estimator=args.estimator, features=args.features)
    out = Path(args.out or Path("runs") / sc.name)
    out.mkdir(parents=True, exist_ok=True)
    wall = time.monotonic()
    result = run_scenario(sc, duration=args.duration, progress=progress_bar(sc.name))
    wall = time.monotonic() - wall
    summary = summarize(result)
    summary["wall_time_s"] = wall
    setpoint = None
    if sc.perturbations.drag is not None:
        v_pred = drag_steady_speed(sc.setpoint.speed, float(sc.perturbations.drag[0]), sc.gains, sc.vehicle.mass)
        summary["steady_state_analysis"] = {
            "predicted_speed": v_pred,
            "predicted_pitch_rad": drag_steady_pitch(v_pred, float(sc.perturbations.drag[0]), sc.vehicle.mass,
                                                     sc.vehicle.gravity),
            "speed_error_relative": summary["steady_state_mean"]["v_forward"] / v_pred - 1.0,
        }
        setpoint = {"speed": sc.setpoint.speed, "predicted_speed": v_pred}
    with open(out / "trajectory.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(LOG_COLUMNS)
        writer.writerows(np.round(result.log, 9).tolist())
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    columns = {name: result.column(name) for name in LOG_COLUMNS}
    trajectory_figure(columns, f"{sc.name}: {sc.description}", out / "figure.png", setpoint)
    _print_summary(summary, out)
    return 0


def _print_summary(s: dict, out: Path) -> None:
    ss = s["steady_state_mean"]
    conv = s["convergence_time_s"]
    print(f"scenario {s['scenario']}: {s['duration_s']:.1f} s simulated in {s['wall_time_s']:.1f} s")
    print(f"  |delta1|: {s['delta1_initial']:.4f} -> {s['delta1_final']:.2e}; "
          f"1 % convergence at {'never' if conv is None else f'{conv:.2f} s'}")
    print(f"  steady state (last third): lateral offset {s['steady_state_lateral_offset_m']:+.4f} m, "
          f"height error {s['steady_state_height_error_m']:+.4f} m, v_forward {ss['v_forward']:.4f} m/s, "
          f"roll {np.degrees(ss['roll']):+.3f} deg, pitch {np.degrees(ss['pitch']):+.3f} deg")
    if "steady_state_analysis" in s:
        a = s["steady_state_analysis"]
        print(f"  drag analysis: v = {a['predicted_speed']:.4f} m/s, pitch {np.degrees(a['predicted_pitch_rad']):+.3f} "
              f"deg (simulated speed {100 * a['speed_error_relative']:+.2f} %)")
    print(f"  rotor thrusts {s['rotor_thrust_min_N']:.3f} .. {s['rotor_thrust_max_N']:.3f} N "
          f"(limits {s['rotor_limits']}, within: {s['rotors_within_limits']}); "
          f"Lyapunov monotone: {s['lyapunov_monotone']}")
    print(f"  wrote {out / 'trajectory.csv'}, {out / 'summary.json'}, {out / 'figure.png'}")


def cmd_region(args: argparse.Namespace) -> int:
    from offboard.analysis.plots import region_figure
    from offboard.core.region import h_max_estimate, region_grid
    from offboard.core.scenario import load_scenario

    sc = load_scenario(args.scenario)
    g, t = sc.gains, sc.target
    half = 0.5 * (t.count - 1) * t.spacing
    extent = max(8.0, 2.0 * half + 4.0)
    y = np.linspace(-extent, extent, args.resolution)
    z = np.linspace(t.center[2] - extent, t.center[2] + 1.0, args.resolution)
    grid = region_grid(sc.lines, y, z, g.lambda_min, g.lambda_max)
    points = np.array([[ln.point @ t.across, ln.point[2]] for ln in sc.lines])
    trajectory = None
    if args.trajectory:
        data = np.genfromtxt(args.trajectory, delimiter=",", names=True)
        trajectory = np.column_stack((data["y"], data["z"]))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    region_figure(grid, points, g.lambda_min, g.lambda_max, out, trajectory)
    est = h_max_estimate(t.spacing, g.lambda_min)
    print(f"(68) estimate: h_max = {est:.3f} m for r = {t.spacing} m, lambda_min = {g.lambda_min} 1/m")
    print(f"grid ({args.resolution}x{args.resolution}): Upsilon reaches {grid.max_height(t.center[2]):.3f} m "
          "above the target plane")
    print(f"wrote {out}")
    return 0


def cmd_fly(args: argparse.Namespace) -> int:
    from offboard.cli.fly import fly

    return fly(args.scenario, mode=args.mode, estimator=args.estimator, lockstep=args.speed is None,
               speed=args.speed or 1.0, duration=args.duration, records=Path(args.out), api_port=args.api_port,
               status=not args.quiet, lockstep_lead=args.lockstep_lead, cpus=args.cpus, signing=not args.no_signing)


def cmd_run(args: argparse.Namespace) -> int:
    from offboard.cli.fly import run

    return run(args.connect, args.camera, args.scenario, mode=args.mode, estimator=args.estimator,
               duration=args.duration, records=Path(args.out), link_config=args.config,
               camera_latency=args.camera_latency, key_file=args.key, setup_signing=args.setup_signing,
               allow_unsigned=args.allow_unsigned)


def cmd_keygen(args: argparse.Namespace) -> int:
    from offboard.core.keys import write_key

    write_key(args.file, force=args.force)
    print(f"wrote a new 32-byte signing key to {args.file} (mode 0600)")  # (never the key itself)
    return 0


def origin_ned(text: str) -> tuple[float, float, float]:
    """N,E,D in metres, finite."""
    parts = text.split(",")
    try:
        values = tuple(float(v) for v in parts)
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: must be three finite numbers N,E,D in metres")
    return values[0], values[1], values[2]


def cmd_camera(args: argparse.Namespace) -> int:
    """The pose camera (sim_bridge/pose_camera.py): an autopilot's pose over MAVLink -> rendered frames on TCP."""
    import asyncio
    import contextlib
    import signal

    from pymavlink import mavutil

    from offboard.app.link import is_loopback, parse_endpoint
    from sim_bridge.pose_camera import Home, PoseTracker, serve
    from sim_bridge.simconfig import load_sim_config, renderer_frame_source

    endpoint = parse_endpoint(args.connect, loopback_only=False)  # LinkError: exit 2, one line
    if endpoint.kind != "serial" and not is_loopback(endpoint.host):
        raise LinkError(f"--connect {args.connect!r}: host {endpoint.host!r} is not a loopback address (the pose "
                        "camera renders for simulated autopilots on this machine)")
    cfg = load_sim_config(args.scenario)
    rendered = renderer_frame_source(cfg, cfg.seed)
    if rendered is None:
        raise ConfigError(f"scenario {args.scenario!r}: the pose camera needs [camera] and [target] tables")
    frame_source, rate_hz = rendered
    tracker = PoseTracker(np.array(args.origin), args.pose)
    conn = mavutil.mavlink_connection(str(endpoint) if endpoint.kind != "serial" else endpoint.device,
                                      baud=endpoint.baud, source_system=255, source_component=100,
                                      dialect="ardupilotmega")

    def ready(port: int) -> None:
        print(json.dumps({"ready": True, "port": port, "connect": args.connect, "pose": args.pose,
                          "rate_hz": rate_hz, "origin": list(args.origin)}), flush=True)

    def on_home(home: Home) -> None:  # the reference of every frame, once it is known
        print(json.dumps({"home": {"lat_deg": home.lat_deg, "lon_deg": home.lon_deg, "alt_m": home.alt_m,
                                   "local_ned": home.local.tolist()}}), flush=True)

    async def go() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError):
                loop.add_signal_handler(sig, stop.set)
        stats = await serve(conn, conn.mav, tracker, frame_source, rate_hz, args.port,
                            pose_rate_hz=args.pose_rate, ready=ready, on_home=on_home, stop=stop)
        source = "truth" if tracker.seen_truth else "estimate"
        print(f"offboard camera: {stats.poses} poses ({source}), {stats.frames} frames, "
              f"{tracker.ignored} messages ignored", file=sys.stderr)

    try:
        asyncio.run(go())
    finally:
        conn.close()
    return 0


def cmd_sim(args: argparse.Namespace) -> int:
    from sim_bridge.__main__ import run as sim_run

    return sim_run(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="offboard",
        description="Image-based visual servoing of a multirotor on parallel lines (Mahony & Hamel), over MAVLink.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("simulate", help="fly a scenario in-process (no MAVLink) and write its figures")
    p.add_argument("--scenario", required=True, help="scenario name in configs/ or a .toml path")
    p.add_argument("--duration", type=positive_seconds, default=None,
                   help="simulated seconds (default: the scenario's)")
    p.add_argument("--out", default=None, help="output folder (default: runs/SCENARIO)")
    p.add_argument("--estimator", choices=("truth", "ekf"), default=None,
                   help="state estimate: the truth (plus the scenario's attitude noise) or sensors + EKF")
    p.add_argument("--features", choices=("exact", "pixels"), default=None,
                   help="image features: exact geometry or rendered frames + extractor")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("region", help="draw Fig. 6 (the region Upsilon) and print the (68) estimate")
    p.add_argument("--scenario", required=True)
    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument("--resolution", type=int, default=161, help="grid points per axis")
    p.add_argument("--trajectory", default=None, help="trajectory.csv of a run to overlay")
    p.set_defaults(func=cmd_region)

    p = sub.add_parser("fly", help="the main job: start the built-in simulator and fly a scenario from its camera")
    p.add_argument("--scenario", default="paper_ideal_pixels", help="a scenario with a [camera] (default: %(default)s)")
    p.add_argument("--mode", choices=("rates", "torque"), default="rates",
                   help="setpoints: body rates + thrust (PX4/ArduPilot standard) or torque + thrust (built-in sim)")
    p.add_argument("--estimator", choices=("ekf", "telemetry"), default="ekf",
                   help="our EKF on the sim's sensor models, or the vehicle's own estimate")
    p.add_argument("--speed", type=positive_seconds, default=None,
                   help="run the sim in real time times SPEED instead of lockstep")
    p.add_argument("--lockstep-lead", type=int, choices=(0, 1), default=FLY_LOCKSTEP_LEAD,
                   help="lockstep: blocks the sim runs ahead of the app's answers, 1 = sim and app in parallel, "
                        "setpoints act one 4 ms block later (default: %(default)s; docs/sim.md, Clock)")
    p.add_argument("--cpus", choices=("apart", "shared"), default="apart",
                   help="lockstep: the sim and the app pinned to separate CPUs (Linux, 2 or more), or scheduled as the "
                        "system likes (default: %(default)s)")
    p.add_argument("--duration", type=positive_seconds, default=None,
                   help="servo seconds (default: [app] servo_duration)")
    p.add_argument("--out", default="runs", help="where run folders are created (default: %(default)s)")
    p.add_argument("--api-port", type=udp_port, default=None,
                   help="UDP port of the offboard API link (default 14540, PX4 SITL's; 0 = any free port)")
    p.add_argument("--quiet", action="store_true", help="no live status line")
    p.add_argument("--no-signing", action="store_true",
                   help="no MAVLink 2 signing (default: the sim and the app sign with a key made for the run)")
    p.set_defaults(func=cmd_fly)

    p = sub.add_parser("run", help="fly against an autopilot (PX4, ArduPilot, the built-in sim)")
    p.add_argument("--connect", required=True,
                   help="udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or a serial device")
    p.add_argument("--camera", required=True,
                   help="sim:PORT (the built-in simulator's camera stream), a video file, or a live camera: a device "
                        "index (0) or a URL (rtsp://...), stamped on the vehicle clock measured with TIMESYNC")
    p.add_argument("--camera-latency", type=non_negative_seconds, default=0.0, metavar="S",
                   help="live camera: seconds from exposure to frame arrival, subtracted from its stamp (default 0)")
    p.add_argument("--scenario", default="paper_ideal_pixels", help="target, gains, vehicle and camera")
    p.add_argument("--config", default="link", help="link/app/failsafe config (default: configs/link.toml)")
    p.add_argument("--mode", choices=("rates", "torque"), default="rates")
    p.add_argument("--estimator", choices=("ekf", "telemetry"), default="ekf")
    p.add_argument("--duration", type=positive_seconds, default=None, help="servo seconds")
    p.add_argument("--out", default="runs")
    p.add_argument("--key", default=None, metavar="FILE",
                   help="MAVLink 2 signing key file (offboard keygen): sign everything, accept only signed packets")
    p.add_argument("--setup-signing", action="store_true",
                   help="first send the --key to the vehicle (SETUP_SIGNING, in clear: only over a link you trust)")
    p.add_argument("--allow-unsigned", action="store_true",
                   help="fly without a key even if the vehicle signs (refused by default)")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("camera", help="a rendered downward camera for any autopilot: its pose over MAVLink, the "
                                      "scenario's lines, the built-in sim's camera stream (docs/sim.md, Pose camera)")
    p.add_argument("--connect", required=True,
                   help="the autopilot's link for the pose: PX4 SIH ground truth udpin:127.0.0.1:19410, ArduPilot "
                        "SITL tcp:127.0.0.1:5762 (SIM_STATE), or any link with LOCAL_POSITION_NED")
    p.add_argument("--scenario", default="paper_ideal_pixels", help="the [camera], [stripes] and [target] rendered")
    p.add_argument("--port", type=udp_port, default=14570,
                   help="TCP port of the camera stream (default: %(default)s, the built-in sim's; 0 = any free port, "
                        "printed on the ready line)")
    p.add_argument("--origin", type=origin_ned, default=(0.0, 0.0, 0.0), metavar="N,E,D",
                   help="where the scenario's frame origin lies from the autopilot's home, m NED (default 0,0,0)")
    p.add_argument("--pose", choices=("auto", "truth", "estimate"), default="auto",
                   help="the simulator's ground truth (HIL_STATE_QUATERNION, SIM_STATE), the autopilot's estimate "
                        "(LOCAL_POSITION_NED + ATTITUDE_QUATERNION), or auto: the truth once it arrives")
    p.add_argument("--pose-rate", type=positive_seconds, default=100.0, metavar="HZ",
                   help="rate asked for the pose messages (SET_MESSAGE_INTERVAL; default %(default)s Hz)")
    p.set_defaults(func=cmd_camera)

    p = sub.add_parser("keygen", help="write a new MAVLink 2 signing key file (32 random bytes, mode 0600)")
    p.add_argument("file", help="the key file to create")
    p.add_argument("--force", action="store_true", help="replace an existing file")
    p.set_defaults(func=cmd_keygen)

    from sim_bridge.__main__ import build_parser as sim_parser

    p = sub.add_parser("sim", parents=[sim_parser(add_help=False)],
                       help="the built-in X4 as a MAVLink vehicle (same arguments as python -m sim_bridge)")
    p.set_defaults(func=cmd_sim)

    from offboard.cli.analysis import add_subcommands

    add_subcommands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"offboard: config error: {exc}", file=sys.stderr)
        return 2
    except LinkError as exc:  # a connection string refused before the flight
        print(f"offboard: {exc}", file=sys.stderr)
        return 2
    except KeyFileError as exc:  # a signing key file that cannot be used (one line; never the key)
        print(f"offboard: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("offboard: interrupted", file=sys.stderr)
        return 130
    except OSError as exc:
        print(f"offboard: {exc}", file=sys.stderr)
        return 1
