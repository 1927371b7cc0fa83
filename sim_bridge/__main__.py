"""``python -m sim_bridge``: run the built-in X4 as a MAVLink 2 vehicle on loopback UDP.

Examples::

    python -m sim_bridge                                  # sim.toml, real time, PX4 SITL ports
    python -m sim_bridge --scenario paper_ideal --speed 5
    python -m sim_bridge --lockstep --seed 3 --ports api=24540,api_local=0,gcs=24550,gcs_local=0
    python -m sim_bridge --key vehicle.key                # MAVLink 2 signing (offboard keygen vehicle.key)

Once the sockets are bound it prints one JSON line ``{"ready": true, "ports": {...}, ...}`` on stdout
(``api_local``/``gcs_local`` are the actually bound ports, useful with 0 = ephemeral). Ports, the
lockstep contract and the camera stream: see ``sim_bridge.mavlink_sim``, ``sim_bridge.clock`` and
``sim_bridge.camera_stream``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import logging
import signal
import sys

from offboard.core.config import ConfigError
from offboard.core.keys import KeyFileError, load_key


def build_parser(prog: str = "python -m sim_bridge", add_help: bool = True) -> argparse.ArgumentParser:
    """The sim's options; ``offboard sim`` takes them as a parent parser (``add_help=False``)."""
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0], add_help=add_help)
    p.add_argument("--scenario", default=None, help="scenario name or .toml path, merged over configs/sim.toml")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=1.0, help="sim seconds per wall second (default 1)")
    pace.add_argument("--lockstep", action="store_true", help="advance only when the app's setpoint arrives")
    p.add_argument(
        "--lockstep-timeout",
        type=float,
        default=None,
        help="wall seconds to wait for the app's setpoint before running on (default: [sim_link] lockstep_timeout)",
    )
    p.add_argument(
        "--lockstep-lead",
        type=int,
        default=None,
        choices=(0, 1),
        help="blocks the sim runs ahead of the app's answers (default: [sim_link] lockstep_lead)",
    )
    p.add_argument("--seed", type=int, default=None, help="noise seed (default: the scenario's [sim] seed, else 0)")
    p.add_argument(
        "--ports",
        default="",
        help="comma list of api=,api_local=,gcs=,gcs_local=,truth=,camera= (0 = ephemeral for the bound ones)",
    )
    p.add_argument("--duration", type=float, default=None, help="stop after this much sim time, s")
    p.add_argument(
        "--camera",
        choices=("auto", "render", "synthetic", "off"),
        default="auto",
        help="camera frames: render the scenario's [camera]/[stripes]/[target] with sim_bridge.renderer, "
        "a synthetic test pattern, or none; auto = render if the scenario has a [camera], else synthetic",
    )
    p.add_argument(
        "--sensors",
        choices=("ideal", "model"),
        default=None,
        help="state telemetry: true state (ideal) or sim_bridge.sensors models with the scenario's [sensors] "
        "(else configs/sensors.toml); default [sim_vehicle] sensors",
    )
    p.add_argument("--key", default=None, metavar="FILE",
                   help="MAVLink 2 signing key file (`offboard keygen`): sign everything, refuse unsigned or wrongly "
                        "signed commands and setpoints (docs/sim.md, Signing)")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def main(argv: list[str] | None = None, prog: str = "python -m sim_bridge") -> int:
    """The sim's entry point."""
    return run(build_parser(prog).parse_args(argv))


def run(args: argparse.Namespace) -> int:
    """Run the sim with parsed options (``python -m sim_bridge`` and ``offboard sim``)."""
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, stream=sys.stderr)
    from sim_bridge.camera_stream import synthetic_frame_source
    from sim_bridge.mavlink_sim import PortInUseError, Ports, SimServer, print_ready, serve
    from sim_bridge.simconfig import load_sim_config, renderer_frame_source, sensor_config

    try:
        cfg = load_sim_config(args.scenario)
        key = None if args.key is None else load_key(args.key)
    except (ConfigError, KeyFileError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not args.speed > 0:
        print("error: --speed must be > 0", file=sys.stderr)
        return 2
    if args.lockstep_timeout is not None:
        if not args.lockstep_timeout > 0:
            print("error: --lockstep-timeout must be > 0", file=sys.stderr)
            return 2
        cfg.link = dataclasses.replace(cfg.link, lockstep_timeout=args.lockstep_timeout)
    if args.lockstep_lead is not None:
        cfg.link = dataclasses.replace(cfg.link, lockstep_lead=args.lockstep_lead)
    lc = cfg.link
    base = Ports(lc.api_port, lc.api_local_port, lc.gcs_port, lc.gcs_local_port, lc.truth_port, lc.camera_port)
    try:
        ports = Ports.parse(args.ports, base)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    seed = cfg.seed if args.seed is None else args.seed
    frame_source, camera_hz = None, None
    if args.camera in ("auto", "render"):
        try:
            rendered = renderer_frame_source(cfg, seed)
        except ConfigError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        if rendered is not None:
            frame_source, camera_hz = rendered
        elif args.camera == "render":
            print("error: --camera render needs [camera] and [target] in the scenario", file=sys.stderr)
            return 2
    if frame_source is None and args.camera in ("auto", "synthetic"):
        frame_source = synthetic_frame_source()
    sensors = None
    if (args.sensors or cfg.sim_vehicle.sensors) == "model":
        try:
            sensors = sensor_config(cfg)
        except ConfigError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    server = SimServer(
        cfg,
        seed=seed,
        lockstep=args.lockstep,
        speed=args.speed,
        ports=ports,
        frame_source=frame_source,
        camera_rate_hz=camera_hz,
        sensors=sensors,
        duration=args.duration,
        key=key,
    )

    async def go() -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError):
                loop.add_signal_handler(sig, server.stop)
        await serve(server, lambda p: print_ready(server, p))

    try:
        asyncio.run(go())
    except PortInUseError as exc:  # one line, as for a bad option: the user picks other ports
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
