"""Sim-side cost of one lockstep block, in-process: the built-in sim (``SimServer``, lockstep, model sensors)
answered by a minimal client in the same event loop: after the first marker the vehicle is put in OFFBOARD
and every end-of-step marker is answered with a SET_ATTITUDE_TARGET (zero body rates, hover thrust), the
path ``offboard fly`` takes in servo.

    python benchmarks/bench_sim_step.py [--seconds 3] [--scenario paper_ideal_pixels] [--profile] [--camera]

Prints sim seconds per wall second and wall/CPU ms per lockstep block (4 ms of sim time by default) of
the sim alone (the client's share is a recv + one encode), optionally with cProfile's top functions.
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
import sys
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_bridge.mavlink_sim import Ports, SimServer
from sim_bridge.simconfig import load_sim_config, renderer_frame_source, sensor_config
from sim_bridge.vehicle import MainMode, RatesThrust


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def drive(server: SimServer, seconds: float, camera: bool) -> tuple[float, float, float, int]:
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
    while True:
        data, addr = await loop.sock_recvfrom(sock, 65536)
        for m in mav.parse_buffer(data) or []:
            if m.get_type() != "SYSTEM_TIME":
                continue
            sim_addr = addr
            if t0 is None:
                t0, c0, start_ms = time.perf_counter(), time.process_time(), m.time_boot_ms
                server.vehicle.offer_setpoint(RatesThrust(np.zeros(3), hover))
                server.vehicle.set_mode(MainMode.OFFBOARD, 0)
            last_ms = m.time_boot_ms
            blocks += 1
            sock.sendto(rates(m.time_boot_ms).pack(mav), sim_addr)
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
    return (last_ms - start_ms) / 1000.0, wall, cpu, blocks


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--scenario", default="paper_ideal_pixels")
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--camera", action="store_true")
    ap.add_argument("--top", type=int, default=25)
    a = ap.parse_args()
    cfg = load_sim_config(a.scenario)
    ports = Ports(_free_port(), 0, _free_port(), 0, _free_port(), 0)
    source, hz = renderer_frame_source(cfg, cfg.seed) if a.camera else (None, None)
    server = SimServer(cfg, seed=cfg.seed, lockstep=True, ports=ports, frame_source=source, camera_rate_hz=hz,
                       sensors=sensor_config(cfg))  # fmt: skip

    async def go() -> tuple[float, float, float, int]:
        await server.start()
        return await drive(server, a.seconds, a.camera)

    prof = cProfile.Profile() if a.profile else None
    if prof:
        prof.enable()
    sim_s, wall, cpu, blocks = asyncio.run(go())
    if prof:
        prof.disable()
    print(f"{a.scenario}: {sim_s:.2f} sim s in {wall:.2f} wall s -> {sim_s / wall:.1f}x real time; "
          f"{blocks} lockstep blocks, {wall / blocks * 1e3:.3f} ms wall and {cpu / blocks * 1e3:.3f} ms CPU per block "
          f"(sim + a minimal client, one process){' (profiled)' if prof else ''}")
    if prof:
        pstats.Stats(prof).sort_stats("tottime").print_stats(a.top)


if __name__ == "__main__":
    main()
