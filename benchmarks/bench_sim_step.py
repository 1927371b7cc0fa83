"""Sim-side cost of one lockstep block: the built-in sim (``SimServer``, lockstep, model sensors) in this
process, answered by a minimal client in a child process: the vehicle is put in OFFBOARD and every
end-of-step marker is answered with a SET_ATTITUDE_TARGET (zero body rates, hover thrust), the path
``offboard fly`` takes in servo. The API link streams at the app's rates, ``[app.streams]`` of
configs/link.toml (SET_MESSAGE_INTERVAL as the app asks for them: HIGHRES_IMU and ATTITUDE_QUATERNION 250 Hz,
LOCAL_POSITION_NED and ODOMETRY 50 Hz ...), the other streams at configs/sim.toml's rates.

    python benchmarks/bench_sim_step.py [--seconds 3] [--scenario paper_ideal_pixels] [--profile] [--camera]
                                        [--lockstep-lead 0|1] [--uvloop] [--no-parts]

Prints sim seconds per wall second and, per lockstep block (4 ms of sim time by default), the wall time
(sim + client + loopback) and the CPU time of this process (the sim alone: the client runs elsewhere; of
it, the loop's thread), then a second, timed run with the CPU share of each part per block (physics, sensor
models, telemetry encode, truth, render, input, marker, datagram send; the rest is the event loop, the
lockstep wait and the schedule; other threads are the renderer's OpenCV workers), or with ``--profile``
cProfile's top functions. ``--lockstep-lead``: as ``offboard fly``'s (default 1: the sim computes a block
while the client answers the previous marker). ``--uvloop``: the sim on uvloop's event loop. ``--camera``:
the child also reads frames, always holding a credit, so frames are rendered at the camera rate (the
renderer's share shows). The ground truth goes to a port nobody listens on, as in ``offboard fly``; GCS
telemetry to a closed port.
"""

from __future__ import annotations

import argparse
import asyncio
import cProfile
import dataclasses
import multiprocessing as mp
import os
import pstats
import socket
import struct
import sys
import threading
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from offboard.app.settings import load_app_settings
from sim_bridge.camera_stream import HEADER, parse_header
from sim_bridge.mavlink_sim import Ports, SimServer
from sim_bridge.simconfig import load_sim_config, renderer_frame_source, sensor_config
from sim_bridge.vehicle import MainMode, RatesThrust

WARM_UP = 0.2  # s of sim time before the measurement starts


def _free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def end_of_step_marker(data: bytes) -> int | None:
    """``time_boot_ms`` of a SYSTEM_TIME (the lockstep marker) among the MAVLink 2 packets of a datagram.

    Walks the packet headers only (no CRC check, no pymavlink parse), so the client keeps up easily."""
    i, n, found = 0, len(data), None
    while i + 12 <= n and data[i] == 0xFD:
        plen = data[i + 1]
        if data[i + 7] == 2 and data[i + 8] == 0 and data[i + 9] == 0:  # msgid 2 = SYSTEM_TIME
            payload = data[i + 10 : i + 10 + plen] + bytes(12)  # MAVLink 2 truncates trailing zeros
            found = struct.unpack_from("<I", payload, 8)[0]
        i += 12 + plen + (13 if data[i + 2] & 1 else 0)
    return found


def _read_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("camera stream closed")
        buf += chunk
    return bytes(buf)


def _frames(port: int, stop: threading.Event) -> None:
    """Read frames for ever, two credits outstanding."""
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.sendall(b"\x01\x01")
        try:
            while not stop.is_set():
                length = parse_header(_read_exact(s, HEADER.size))[-1]
                _read_exact(s, length)
                s.sendall(b"\x01")
        except OSError:
            pass


def client(api_port: int, camera_port: int, hover: float, stop) -> None:
    """The child process: answer every marker with a rates setpoint (and read frames if ``camera_port``)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", api_port))
    sock.settimeout(0.2)
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    done = threading.Event()
    if camera_port:
        threading.Thread(target=_frames, args=(camera_port, done), daemon=True).start()
    while not stop.is_set():
        try:
            data, addr = sock.recvfrom(65536)
        except TimeoutError:
            continue
        t_ms = end_of_step_marker(data)
        if t_ms is not None:  # body rates + thrust (type_mask 128: ignore the attitude)
            sock.sendto(mav.set_attitude_target_encode(t_ms, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, hover).pack(mav), addr)
    done.set()
    sock.close()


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
    """Replace ``obj.name`` by a wrapper that adds its CPU time to ``acc[0]`` and counts calls in ``acc[1]``.

    CPU time of this thread (the sim's loop), not wall time: a ``sendto`` that wakes the client on the same
    core can be preempted by it, and wall time would count the client's work as the sim's."""
    fn = getattr(obj, name)
    clock = time.thread_time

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
    cfg.link = dataclasses.replace(cfg.link, lockstep_lead=a.lockstep_lead)
    ports = Ports(_free_port(), 0, _free_port(), 0, _free_port(), _free_port(socket.SOCK_STREAM) if a.camera else 0)
    source, hz = renderer_frame_source(cfg, cfg.seed) if a.camera else (None, None)
    server = SimServer(cfg, seed=cfg.seed, lockstep=True, ports=ports, frame_source=source, camera_rate_hz=hz,
                       sensors=sensor_config(cfg))  # fmt: skip
    acc: dict[str, list[float]] = {}
    hover = server.vehicle.params["MPC_THR_HOVER"]
    ctx = mp.get_context("spawn")
    stop = ctx.Event()

    async def go() -> tuple[float, float, float, float, float, int]:
        await server.start()
        for msg_id, rate in load_app_settings("link").mission.streams:  # as the app's SET_MESSAGE_INTERVAL
            server._set_interval(server.api, msg_id, 1e6 / rate if rate > 0 else -1)
        server.vehicle.offer_setpoint(RatesThrust(np.zeros(3), hover))
        server.vehicle.set_mode(MainMode.OFFBOARD, 0)
        if with_parts:
            for label, obj, name in parts(server):
                acc[label] = [0.0, 0]
                timed(obj, name, acc[label])
        child = ctx.Process(target=client, args=(ports.api, ports.camera, hover, stop))
        child.start()
        run = asyncio.ensure_future(server.run())
        while server.clock.t < WARM_UP:
            await asyncio.sleep(0.02)
        for v in acc.values():
            v[:] = [0.0, 0]
        w0, c0, l0, s0 = time.perf_counter(), time.process_time(), time.thread_time(), server.steps_taken
        k0 = os.times().system
        if prof:
            prof.enable()
        await asyncio.sleep(a.seconds)
        if prof:
            prof.disable()
        wall, cpu, steps = time.perf_counter() - w0, time.process_time() - c0, server.steps_taken - s0
        loop_cpu, kernel = time.thread_time() - l0, os.times().system - k0
        print(f"vehicle mode at the end: {server.vehicle.mode.name}, z {server.vehicle.state.position[2]:.2f} m")
        stop.set()
        server.stop()
        await asyncio.wait_for(run, 5.0)
        await server.close()
        child.join(5.0)
        return steps * cfg.sim_vehicle.dt, wall, cpu, loop_cpu, kernel, steps // cfg.steps_per_lockstep

    if a.uvloop:
        import uvloop

        sim_s, wall, cpu, loop_cpu, kernel, blocks = uvloop.run(go())
    else:
        sim_s, wall, cpu, loop_cpu, kernel, blocks = asyncio.run(go())
    if not with_parts:
        print(f"{a.scenario}{' (camera)' if a.camera else ''}: {sim_s:.2f} sim s in {wall:.2f} wall s -> "
              f"{sim_s / wall:.1f}x real time; {blocks} lockstep blocks, {wall / blocks * 1e3:.3f} ms wall "
              f"(sim + client + loopback) and {cpu / blocks * 1e3:.3f} ms CPU of the sim per block "
              f"({loop_cpu / blocks * 1e3:.3f} ms in the loop's thread, {kernel / blocks * 1e3:.3f} ms in the kernel)"
              f"{' (profiled)' if prof else ''}")  # fmt: skip
        return
    print(f"per block, timed run ({blocks} blocks, {wall / blocks * 1e3:.3f} ms wall and {cpu / blocks * 1e3:.3f} "
          f"ms CPU per block with the timers):")  # fmt: skip
    total = 0.0
    for label, (secs, calls) in acc.items():
        total += secs
        print(f"  {label:46s} {secs / blocks * 1e3:7.4f} ms  ({calls / blocks:5.2f} calls)")
    print(f"  {'rest (event loop, lockstep wait, schedule)':46s} {(loop_cpu - total) / blocks * 1e3:7.4f} ms")
    print(f"  {'other threads (the renderer OpenCV workers)':46s} {(cpu - loop_cpu) / blocks * 1e3:7.4f} ms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--scenario", default="paper_ideal_pixels")
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--camera", action="store_true")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--lockstep-lead", type=int, choices=(0, 1), default=1, help="as offboard fly's (default 1)")
    ap.add_argument("--uvloop", action="store_true", help="run the sim on uvloop's event loop (as the app runs)")
    ap.add_argument("--no-parts", action="store_true", help="the first run only (A/B loops)")
    a = ap.parse_args()
    prof = cProfile.Profile() if a.profile else None
    measure(a, with_parts=False, prof=prof)
    if prof:
        pstats.Stats(prof).sort_stats("tottime").print_stats(a.top)
    elif not a.no_parts:
        measure(a, with_parts=True)


if __name__ == "__main__":
    main()
