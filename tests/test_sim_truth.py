"""The ground-truth link: sent while something listens on the truth port, paused while nothing does."""

from __future__ import annotations

import asyncio
import socket
import time

from sim_harness import HOST, Client, SimProcess, udp_socket

from sim_bridge.mavlink_sim import Ports, SimServer
from sim_bridge.simconfig import load_sim_config


def test_truth_pauses_without_a_listener_and_resumes_within_a_wall_second():
    with SimProcess("--speed", "1") as sim:
        port = sim.truth.port
        assert sim.truth.recv("HIL_STATE_QUATERNION", 5.0) is not None  # a listener: the stream flows
        sim.truth.sock.close()  # nobody listens: the kernel answers port unreachable
        time.sleep(0.5)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind((HOST, port))
        listener = Client(sock, None)
        t0 = time.monotonic()
        first = listener.recv("HIL_STATE_QUATERNION", 3.0)
        resumed_after = time.monotonic() - t0
        msgs = listener.drain(0.5)
        sock.close()
    assert first is not None and resumed_after <= 1.5  # probed again after a wall second
    # after the pause the full 100 Hz stream again, four messages per instant
    hil = [m for m in msgs if m.get_type() == "HIL_STATE_QUATERNION"]
    assert 35 <= len(hil) <= 60
    assert sum(m.get_type() == "ACTUATOR_OUTPUT_STATUS" for m in msgs) == len(hil) + 1  # + the first's


def test_truth_not_encoded_while_the_port_is_unreachable():
    """In-process: with nothing bound to the truth port the sim stops packing truth after the first refusal."""
    closed = udp_socket()
    truth_port = closed.getsockname()[1]
    closed.close()
    api, gcs = udp_socket(), udp_socket()
    server = SimServer(load_sim_config(), speed=1.0, ports=Ports(api.getsockname()[1], 0, gcs.getsockname()[1], 0,
                                                                 truth_port, 0))  # fmt: skip

    async def go() -> None:
        await server.start()
        run = asyncio.ensure_future(server.run())
        await asyncio.sleep(0.6)
        server.stop()
        await asyncio.wait_for(run, 5.0)
        await server.close()

    asyncio.run(go())
    api.close()
    gcs.close()
    assert server.clock.t > 0.4  # ~50 truth instants were due
    assert server.truth.send_errors >= 1
    assert server.truth.tx <= 4 * 3  # the first instants only, until the refusal came back
