"""Sim-side cost of one lockstep block, in-process: the built-in sim (``SimServer``, lockstep, model sensors)
answered by a minimal client in the same event loop: after the first marker the vehicle is put in OFFBOARD
and every end-of-step marker is answered with a SET_ATTITUDE_TARGET (zero body rates, hover thrust), the
path ``offboard fly`` takes in servo. The API link streams at the app's rates, ``[app.streams]`` of
configs/link.toml (SET_MESSAGE_INTERVAL as the app asks for them: HIGHRES_IMU and ATTITUDE_QUATERNION 250 Hz,
LOCAL_POSITION_NED and ODOMETRY 50 Hz ...), the other streams at configs/sim.toml's rates.

    python benchmarks/bench_sim_step.py [--seconds 3] [--scenario paper_ideal_pixels] [--profile] [--camera]

Prints sim seconds per wall second and wall/CPU ms per lockstep block (4 ms of sim time by default) of
the sim alone (the client's share is a recv + one encode), then a second, timed run with the share of each
part per block (physics, sensor models, telemetry encode + send, truth, render, input; the rest is the
event loop and the lockstep wait's bookkeeping), optionally with cProfile's top functions.
``--camera`` connects a frame reader that always holds a credit, so frames are rendered at the
camera rate (the renderer's share shows). The sim's outputs go to closed loopback ports (sent, unread).
"""

from __future__ import annotations

import argparse
import asyncio
import cProfile
import os
import pstats
import socket
import struct
import sys
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.app import load_app_settings
from sim_bridge.mavlink_sim import Ports, SimServer
from sim_bridge.simconfig import load_sim_config, renderer_frame_source, sensor_config
from sim_bridge.vehicle import MainMode, RatesThrust


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def end_of_step_marker(data: bytes) -> int | None:
    """``time_boot_ms`` of a SYSTEM_TIME (the lockstep marker) among the MAVLink 2 packets of a datagram.

    Walks the packet headers only (no CRC check, no pymavlink parse), so the client's share stays small."""
    i, n, found = 0, len(data), None
    while i + 12 <= n and data[i] == 0xFD:
        plen = data[i + 1]
        if data[i + 7] == 2 and data[i + 8] == 0 and data[i + 9] == 0:  # msgid 2 = SYSTEM_TIME
            payload = data[i + 10 : i + 10 + plen] + bytes(12)  # MAVLink 2 truncates trailing zeros
            found = struct.unpack_from("<I", payload, 8)[0]
        i += 12 + plen + (13 if data[i + 2] & 1 else 0)
    return found


async def drive(server: SimServer, seconds: float, camera: bool) -> tuple[float, float, float, int, float]:
    loop = asyncio.get_running_loop()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", server.ports.api))
    sock.setblocking(False)
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    hover = server.vehicle.params["MPC_THR_HOVER"]

    def rates(t_ms: int):  # body rates + thrust (type_mask 128: ignore the attitude)
        return mav.set_attitude_target_encode(t_ms, 1, 1, 128, [1, 0, 0, 0], 0.0, 0.0, 0.0, hover)
    run = asyncio.ensure_future(server.run())
    reader_task = None
    if camera:
        await asyncio.sleep(0)
        r, w = await asyncio.open_connection("127.0.0.1", server.camera.port)

        async def frames() -> None:
            from sim_bridge.camera_stream import read_frame

            w.write(b"\x01\x01")
            while True:
                await read_frame(r, w)

        reader_task = asyncio.ensure_future(frames())
    sim_addr = None
    t0 = c0 = None
    start_ms = 0
    last_ms = 0
    blocks = 0
    client = 0.0  # the client's own time (finding the marker, encoding and sending the setpoint)
    while True:
        data, addr = await loop.sock_recvfrom(sock, 65536)
        tc = time.perf_counter()
        marker = end_of_step_marker(data)
        if marker is not None:
            sim_addr = addr
            if t0 is None:
                t0, c0, start_ms = time.perf_counter(), time.process_time(), marker
                server.vehicle.offer_setpoint(RatesThrust(np.zeros(3), hover))
                server.vehicle.set_mode(MainMode.OFFBOARD, 0)
            last_ms = marker
            blocks += 1
            sock.sendto(rates(marker).pack(mav), sim_addr)
        client += time.perf_counter() - tc
        if t0 is not None and time.perf_counter() - t0 >= seconds:
            break
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    print(f"vehicle mode at the end: {server.vehicle.mode.name}, z {server.vehicle.state.position[2]:.2f} m")
    if reader_task is not None:
        reader_task.cancel()
        w.close()
    server.stop()
    await asyncio.wait_for(run, 5.0)
    await server.close()
    sock.close()
    return (last_ms - start_ms) / 1000.0, wall, cpu, blocks, client


def parts(server: SimServer) -> list[tuple[str, object, str]]:
    """(label, object, method) of the parts timed per block; a method the object lacks is left out."""
    out = [
        ("physics (Vehicle.step)", server.vehicle, "step"),
        ("sensor models (SensorSuite.step)", server.sensors, "step"),
        ("telemetry encode (_send_stream)", server, "_send_stream"),
        ("truth (_send_truth)", server, "_send_truth"),
        ("render (frame source)", server, "frame_source"),
        ("camera publish (pack, write)", server.camera, "publish"),
        ("input (Link.received)", server.api, "received"),
        ("marker (_end_of_step_marker)", server, "_end_of_step_marker"),
        ("datagram send (flush_links)", server, "flush_links"),
    ]
    return [(label, obj, name) for label, obj, name in out if obj is not None and hasattr(obj, name)]


def timed(obj: object, name: str, acc: list[float]) -> None:
    """Replace ``obj.name`` by a wrapper that adds its wall time to ``acc[0]`` and counts calls in ``acc[1]``."""
    fn = getattr(obj, name)
    clock = time.perf_counter

    def wrapper(*a, **kw):
        t = clock()
        try:
            return fn(*a, **kw)
        finally:
            acc[0] += clock() - t
            acc[1] += 1

    setattr(obj, name, wrapper)


def measure(a: argparse.Namespace, with_parts: bool, prof: cProfile.Profile | None = None) -> None:
    cfg = load_sim_config(a.scenario)
    ports = Ports(_free_port(), 0, _free_port(), 0, _free_port(), 0)
    source, hz = renderer_frame_source(cfg, cfg.seed) if a.camera else (None, None)
    server = SimServer(cfg, seed=cfg.seed, lockstep=True, ports=ports, frame_source=source, camera_rate_hz=hz,
                       sensors=sensor_config(cfg))  # fmt: skip
    acc: dict[str, list[float]] = {}

    async def go() -> tuple[float, float, float, int, float]:
        await server.start()
        for msg_id, rate in load_app_settings("link").mission.streams:  # as the app's SET_MESSAGE_INTERVAL
            server._set_interval(server.api, msg_id, 1e6 / rate if rate > 0 else -1)
        if with_parts:
            for label, obj, name in parts(server):
                acc[label] = [0.0, 0]
                timed(obj, name, acc[label])
        return await drive(server, a.seconds, a.camera)

    if prof:
        prof.enable()
    sim_s, wall, cpu, blocks, client = asyncio.run(go())
    if prof:
        prof.disable()
    if not with_parts:
        print(f"{a.scenario}: {sim_s:.2f} sim s in {wall:.2f} wall s -> {sim_s / wall:.1f}x real time; "
              f"{blocks} lockstep blocks, {wall / blocks * 1e3:.3f} ms wall and {cpu / blocks * 1e3:.3f} ms CPU "
              f"per block (sim + a minimal client, one process){' (profiled)' if prof else ''}; "
              f"without the client's {client / blocks * 1e3:.3f} ms: sim {(wall - client) / blocks * 1e3:.3f} ms "
              f"wall per block")  # fmt: skip
        return
    print(f"per block, timed run ({blocks} blocks, {wall / blocks * 1e3:.3f} ms wall per block with the timers):")
    total = 0.0
    for label, (secs, calls) in acc.items():
        total += secs
        print(f"  {label:46s} {secs / blocks * 1e3:7.4f} ms  ({calls / blocks:5.2f} calls)")
    print(f"  {'client (find marker, encode + send setpoint)':46s} {client / blocks * 1e3:7.4f} ms")
    print(f"  {'rest (event loop, lockstep wait, schedule)':46s} {(wall - total - client) / blocks * 1e3:7.4f} ms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--scenario", default="paper_ideal_pixels")
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--camera", action="store_true")
    ap.add_argument("--top", type=int, default=25)
    a = ap.parse_args()
    prof = cProfile.Profile() if a.profile else None
    measure(a, with_parts=False, prof=prof)
    if prof:
        pstats.Stats(prof).sort_stats("tottime").print_stats(a.top)
    else:
        measure(a, with_parts=True)


if __name__ == "__main__":
    main()
