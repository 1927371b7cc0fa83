"""CAMERA_TRIGGER on the API link: one per frame handed to the camera readers, with the frame's seq and t_us;
in lockstep before the end-of-step marker of the block that rendered it."""

from __future__ import annotations

import asyncio
import itertools
import socket
import time

import pytest
from sim_harness import HOST, SimProcess, udp_socket

from sim_bridge.camera_stream import HEADER, parse_header, read_frame, synthetic_frame_source
from sim_bridge.mavlink_sim import Ports, SimServer
from sim_bridge.simconfig import load_sim_config

mavlink = pytest.importorskip("pymavlink.dialects.v20.common")

PERIOD_US = 4000  # configs/sim.toml [sim_link] lockstep_period


def rates_setpoint(mav, t_ms: int):
    return mav.set_attitude_target_encode(t_ms, 1, 1, 128, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.0)


def _read_exact(sock: socket.socket, n: int) -> bytes:
    buf = b""
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        assert chunk, "camera stream closed"
        buf += chunk
    return buf


def _read_frame(sock: socket.socket) -> tuple[int, int]:
    _, _, seq, t_us, _, _, length = parse_header(_read_exact(sock, HEADER.size))
    _read_exact(sock, length)
    return seq, t_us


def test_lockstep_every_frame_has_a_trigger_before_its_blocks_marker():
    blocks = 120  # 0.48 s of sim time: 15 frames at 30 Hz
    with SimProcess("--lockstep", "--lockstep-timeout", "10", camera=True) as sim:
        c = sim.api
        cam = socket.create_connection((HOST, sim.info["ports"]["camera"]), timeout=5.0)
        cam.sendall(b"\x01")  # one credit outstanding all along: every frame is sent
        assert c.recv("SYSTEM_TIME", 5.0).time_boot_ms == 0  # waits at t = 0 until the first setpoint
        time.sleep(0.2)  # the sim has accepted the camera connection before the first frame
        triggers: dict[int, int] = {}
        frames: list[tuple[int, int]] = []
        c.send(rates_setpoint(c.mav, 0))
        for k in range(1, blocks):
            while True:
                m = c.recv(("CAMERA_TRIGGER", "SYSTEM_TIME"), 5.0)
                assert m is not None, f"no marker for block {k}"
                if m.get_type() == "SYSTEM_TIME":
                    break
                # rendered in this block: pose time in (t_k - period, t_k], t_k = k * period
                assert k * PERIOD_US - PERIOD_US < m.time_usec <= k * PERIOD_US, (k, m.time_usec)
                assert m.seq not in triggers
                triggers[m.seq] = m.time_usec
                frames.append(_read_frame(cam))  # it is on its way: the sim waits for our setpoint
                cam.sendall(b"\x01")
            assert m.time_boot_ms == 4 * k
            c.send(rates_setpoint(c.mav, m.time_boot_ms))
        cam.close()
    assert len(frames) >= 14
    assert frames == sorted(triggers.items())  # every frame's (seq, t_us) was triggered, nothing else
    assert [s for s, _ in frames] == list(range(frames[0][0], frames[0][0] + len(frames)))  # no frame skipped
    assert all(abs(b - a - 33333) <= 2000 for (_, a), (_, b) in itertools.pairwise(frames))


def test_realtime_trigger_when_the_frame_is_published():
    with SimProcess("--speed", "1", camera=True) as sim:
        c = sim.api

        async def read() -> list:
            reader, writer = await asyncio.open_connection(HOST, sim.info["ports"]["camera"])
            frames = [await asyncio.wait_for(read_frame(reader, writer), 3.0) for _ in range(8)]
            writer.close()
            return frames

        frames = asyncio.run(read())
        triggers = {(m.seq, m.time_usec) for m in c.drain(0.3) if m.get_type() == "CAMERA_TRIGGER"}
    assert {(f.seq, f.t_us) for f in frames} <= triggers


def test_no_trigger_without_a_camera_reader():
    with SimProcess("--speed", "1", camera=True) as sim:  # camera on, nobody reading: nothing rendered
        msgs = sim.api.drain(0.5)
    assert any(m.get_type() == "ATTITUDE" for m in msgs)
    assert not any(m.get_type() == "CAMERA_TRIGGER" for m in msgs)


def test_lockstep_frame_written_to_a_reader_with_credit_before_the_marker():
    """In-process: when the marker of a block goes out, every frame rendered in that block is already in
    the transport of the reader that held a credit (not left to a task that runs while the sim waits)."""
    api, gcs, truth = udp_socket(), udp_socket(), udp_socket()
    ports = Ports(api.getsockname()[1], 0, gcs.getsockname()[1], 0, truth.getsockname()[1], 0)
    server = SimServer(load_sim_config(), lockstep=True, ports=ports, frame_source=synthetic_frame_source())
    at_marker: list[tuple[int, int, int]] = []  # (t_us, frames published, frames written to the reader)
    published: list[int] = []
    marker = server._end_of_step_marker

    async def go() -> None:
        await server.start()
        assert server.camera is not None
        publish = server.camera.publish

        def counting_publish(*a, **kw):
            seq = publish(*a, **kw)
            published.append(seq)
            return seq

        def recording_marker() -> None:
            readers = server.camera.readers
            at_marker.append((server.t_us, len(published), readers[0].sent if readers else -1))
            marker()

        server.camera.publish = counting_publish
        server._end_of_step_marker = recording_marker
        _, writer = await asyncio.open_connection(HOST, server.camera.port)
        writer.write(b"\x01" * 1000)  # credits for every frame of the run
        await writer.drain()
        while not (server.camera.readers and server.camera.readers[0].credits):
            await asyncio.sleep(0.01)
        run = asyncio.ensure_future(server.run())
        loop = asyncio.get_running_loop()
        api.setblocking(False)
        mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        done = 0
        while done < 100:
            data, addr = await asyncio.wait_for(loop.sock_recvfrom(api, 65536), 5.0)  # fails, not hangs
            for m in mav.parse_buffer(data) or []:
                if m.get_type() == "SYSTEM_TIME":
                    api.sendto(rates_setpoint(mav, m.time_boot_ms).pack(mav), addr)
                    done += 1
        server.stop()
        await asyncio.wait_for(run, 5.0)
        writer.close()
        await server.close()

    asyncio.run(go())
    for s in (api, gcs, truth):
        s.close()
    assert len(published) >= 10
    assert at_marker[-1][1] == len(published)
    for t_us, n_published, n_written in at_marker:
        assert n_written == n_published, f"marker at {t_us} us: {n_published} frames rendered, {n_written} written"
