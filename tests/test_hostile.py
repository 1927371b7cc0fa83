"""Hostile input and faults, against real parts on 127.0.0.1 ephemeral ports: the simulator as its own process
(``python -m sim_bridge``), the app's link (``offboard.app.link.MavLink``) on real UDP sockets, and one
``offboard fly`` flown while another process sends garbage to both ends.

Every kind of datagram a local process can send: garbage, cut packets, bad CRCs, unknown message ids, valid
packets from other systems or posing as an autopilot, absurd but finite and NaN setpoints, random field values of
every message the sim handles, and floods bounded in count and time. What must hold: nothing crashes, the
counters say what was refused and why, and no peer is re-targeted by anything but a valid packet of its peer.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import random
import re
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sim_harness import HOST, REPO, SimProcess, udp_socket

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink

from offboard.app.link import LinkError, MavLink

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
GARBAGE = bytes(b for b in range(256) if b not in (0xFD, 0xFE))  # no MAVLink magic: one datagram, one bad run


def garbage(rng: random.Random, n: int = 40) -> bytes:
    return bytes(rng.choice(GARBAGE) for _ in range(n))


def packet(mav: mavlink.MAVLink, msg) -> bytes:
    buf = bytes(msg.pack(mav))
    mav.seq = (mav.seq + 1) % 256
    return buf


def bad_crc(buf: bytes) -> bytes:
    out = bytearray(buf)
    out[-1] ^= 0x5A
    return bytes(out)


def unknown_id(buf: bytes) -> bytes:
    out = bytearray(buf)
    out[7:10] = (4242).to_bytes(3, "little")
    return bytes(out)


def heartbeat(mav: mavlink.MAVLink, kind: int = mavlink.MAV_TYPE_GCS):
    return mav.heartbeat_encode(kind, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE)


def summary_counts(stderr: str) -> dict[str, dict[str, int]]:
    """The sim's exit line ``sim: refused input: api: bad_crc=3 ...; gcs: none; ...; vehicle: ...`` by link."""
    (line,) = [ln for ln in stderr.splitlines() if ln.startswith("sim: refused input: ")]
    out: dict[str, dict[str, int]] = {}
    for part in line.removeprefix("sim: refused input: ").split("; "):
        name, _, counts = part.partition(": ")
        out[name] = {k: int(v) for k, v in (c.split("=") for c in counts.split() if c != "none")}
    return out


def stop_and_read(sim: SimProcess) -> tuple[int, str]:
    """SIGTERM the sim, wait for it, return (returncode, stderr)."""
    assert sim.proc is not None and sim.proc.poll() is None, "the sim died"
    sim.proc.send_signal(signal.SIGTERM)
    _, err = sim.proc.communicate(timeout=20)
    return sim.proc.returncode, err


# -- the simulator process ---------------------------------------------------------------------------


def test_sim_refuses_every_kind_of_bad_datagram_counts_it_and_keeps_its_peer():
    """Exact counts of each kind from a second local socket; the sim's API link still talks to its client only,
    NAMED_VALUE_INT reports the counters while it runs, and its exit line has them by link and reason."""
    rng = random.Random(1)
    with SimProcess("--speed", "4") as sim:
        c = sim.api
        c.send(heartbeat(c.mav))
        assert c.recv("HEARTBEAT", 3.0) is not None
        hostile = udp_socket()
        api = (HOST, sim.info["ports"]["api_local"])
        spoof = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)  # poses as an autopilot (this one)
        good = packet(mavlink.MAVLink(None, srcSystem=200, srcComponent=190), heartbeat(c.mav))
        sent = {"bad_prefix": 30, "bad_crc": 20, "truncated": 15, "unknown_id": 10, "autopilot": 12}
        for _ in range(sent["bad_prefix"]):
            hostile.sendto(garbage(rng), api)
        for _ in range(sent["bad_crc"]):
            hostile.sendto(bad_crc(good), api)
        for k in range(sent["truncated"]):
            hostile.sendto(good[: 3 + k % 10], api)
        for _ in range(sent["unknown_id"]):
            hostile.sendto(unknown_id(good), api)
        for _ in range(sent["autopilot"]):
            hostile.sendto(packet(spoof, spoof.heartbeat_encode(2, 12, 0, 0, 3)), api)
        told: dict[str, int] = {}
        deadline = time.monotonic() + 5.0
        while told != sent and time.monotonic() < deadline:
            m = c.recv("NAMED_VALUE_INT", 1.0)
            if m is not None and m.name in sent:
                told[m.name] = m.value
        assert told == sent
        # the peer is still the client: telemetry and answers come to it, nothing to the hostile socket
        c.flush()
        assert c.command(512, 148).result == mavlink.MAV_RESULT_ACCEPTED
        hostile.settimeout(0.5)
        with pytest.raises(TimeoutError):
            hostile.recvfrom(65535)
        rc, err = stop_and_read(sim)
        hostile.close()
    assert rc == 0
    counts = summary_counts(err)
    assert counts["api"] == sent and counts["gcs"] == {}
    assert len([ln for ln in err.splitlines() if "refused (bad_prefix)" in ln]) <= 3  # one line a second


def test_sim_survives_absurd_and_nan_setpoints_and_counts_them():
    """The inputs that once killed it (1e38 and 1e6 rates, 1e38 thrust and torque), NaN ones, a null quaternion:
    the sim flies on with finite telemetry; the vehicle limits the finite ones, the link refuses the others."""
    with SimProcess("--speed", "4") as sim:
        c = sim.api
        assert c.recv("HEARTBEAT", 3.0) is not None
        nan, big = math.nan, 1e38
        absurd = [
            c.mav.set_attitude_target_encode(0, 1, 1, 128, [1, 0, 0, 0], big, big, -big, big),
            c.mav.set_attitude_target_encode(0, 1, 1, 128, [1, 0, 0, 0], 1e6, -1e6, 1e6, 0.5),
            c.mav.set_actuator_control_target_encode(0, 200, 1, 1, [big, -big, big, big, 0, 0, 0, 0]),
            c.mav.set_actuator_control_target_encode(0, 200, 1, 1, [1e6, 1e6, 1e6, -1e6, 0, 0, 0, 0]),
        ]
        non_finite = [
            c.mav.set_attitude_target_encode(0, 1, 1, 128, [1, 0, 0, 0], nan, 0, 0, 0.5),
            c.mav.set_attitude_target_encode(0, 1, 1, 128, [1, 0, 0, 0], 0, 0, math.inf, 0.5),
            c.mav.set_actuator_control_target_encode(0, 0, 1, 1, [0, nan, 0, 0.5, 0, 0, 0, 0]),
        ]
        invalid = [c.mav.set_attitude_target_encode(0, 1, 1, 0, [0, 0, 0, 0], 0, 0, 0, 0.5),
                   c.mav.set_actuator_control_target_encode(0, 7, 1, 1, [0] * 8)]  # fmt: skip
        for _ in range(5):
            for msg in absurd + non_finite + invalid:
                c.send(msg)
                time.sleep(0.01)
        c.send(c.mav.command_long_encode(1, 1, 400, 0, 1, 21196, 0, 0, 0, 0, 0))  # armed: a flying vehicle's state
        for _ in range(50):
            c.send(absurd[0])
            time.sleep(0.01)
        c.flush()
        msgs = c.drain(1.0)
        lp = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"]
        assert lp and all(math.isfinite(v) for m in lp for v in (m.x, m.y, m.z, m.vx, m.vy, m.vz))
        assert any(m.get_type() == "GLOBAL_POSITION_INT" for m in msgs)
        rc, err = stop_and_read(sim)
    assert rc == 0
    counts = summary_counts(err)
    assert counts["api"] == {"sp_nonfin": 5 * len(non_finite), "sp_invalid": 5 * len(invalid)}
    assert counts["vehicle"] == {"sp_refused": 0, "sp_limited": 5 * len(absurd) + 50}


_HANDLED = ["COMMAND_LONG", "COMMAND_INT", "SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED",
            "SET_ACTUATOR_CONTROL_TARGET", "PARAM_SET", "PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "TIMESYNC",
            "SYSTEM_TIME", "HEARTBEAT"]  # fmt: skip
_INT_RANGES = {"int8_t": (-(2**7), 2**7 - 1), "uint8_t": (0, 2**8 - 1), "int16_t": (-(2**15), 2**15 - 1),
               "uint16_t": (0, 2**16 - 1), "int32_t": (-(2**31), 2**31 - 1), "uint32_t": (0, 2**32 - 1),
               "int64_t": (-(2**63), 2**63 - 1), "uint64_t": (0, 2**64 - 1), "uint8_t_mavlink_version": (0, 255)}
_FLOATS = st.one_of(st.floats(width=32), st.sampled_from([1e38, -1e38, 1e6, math.nan, math.inf, 0.0]))


def _field(ftype: str, length: int) -> st.SearchStrategy:
    if ftype == "char":
        return st.binary(max_size=length or 1)
    one = _FLOATS if ftype in ("float", "double") else st.integers(*_INT_RANGES[ftype])
    return st.lists(one, min_size=length, max_size=length) if length else one


@st.composite
def handled_messages(draw: st.DrawFn):
    """A message the sim handles with arbitrary field values, addressed to it (target 1/1 where it has one)."""
    cls = mavlink.mavlink_map[getattr(mavlink, f"MAVLINK_MSG_ID_{draw(st.sampled_from(_HANDLED))}")]
    values = {}
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes):
        length = lengths[name]
        values[name] = 1 if name in ("target_system", "target_component") else draw(_field(ftype, length))
    if "command" in values:  # the commands the sim implements, most of the time
        values["command"] = draw(st.sampled_from([400, 176, 22, 21, 511, 510, 512, 520, values["command"]]))
    return cls(**values)


def test_sim_fuzzed_fields_of_every_handled_message_never_reach_a_handler_error():
    """Random values (NaN, inf, 1e38, any integer) in every field of every message the sim handles, from a valid
    GCS: the sim answers on, no handler raises, no telemetry fails to pack."""
    with SimProcess("--speed", "4") as sim:
        c = sim.api
        assert c.recv("HEARTBEAT", 3.0) is not None

        @FUZZ
        @given(handled_messages())
        def send(msg):
            c.send(msg)
            c.flush()

        send()
        c.flush()
        # alive and still answering the client (streams may be off now: SET_MESSAGE_INTERVAL was fuzzed too)
        assert c.command(512, 148).result == mavlink.MAV_RESULT_ACCEPTED
        rc, err = stop_and_read(sim)
    assert rc == 0
    counts = summary_counts(err)
    assert "handler" not in counts["api"] and "pack" not in counts["api"], err[-2000:]


def test_sim_fuzzed_datagrams_from_a_stranger_never_retarget_it():
    """Arbitrary bytes (and arbitrary bytes after a MAVLink 2 magic) from a second socket: no answer ever goes to
    it; the client keeps its telemetry."""
    with SimProcess("--speed", "4") as sim:
        c = sim.api
        assert c.recv("HEARTBEAT", 3.0) is not None
        hostile = udp_socket()
        api = (HOST, sim.info["ports"]["api_local"])

        @FUZZ
        @given(st.one_of(st.binary(max_size=300), st.binary(max_size=280).map(lambda b: b"\xfd" + b)))
        def send(data):
            hostile.sendto(data, api)

        send()
        time.sleep(0.3)
        hostile.settimeout(0.3)
        with pytest.raises(TimeoutError):
            hostile.recvfrom(65535)
        c.flush()
        assert c.recv("ATTITUDE", 2.0) is not None
        rc, _ = stop_and_read(sim)
        hostile.close()
    assert rc == 0


def test_sim_flood_of_50k_datagrams_does_not_cut_the_clients_telemetry():
    """50 000 garbage datagrams as fast as one socket sends them (bounded: at most 20 s): the client's telemetry
    is back within a second, nothing went to the flooder, and the count is no more than what was sent."""
    with SimProcess("--speed", "1") as sim:
        c = sim.api
        assert c.recv("HEARTBEAT", 3.0) is not None
        hostile = udp_socket()
        api = (HOST, sim.info["ports"]["api_local"])
        rng = random.Random(3)
        junk = [garbage(rng, 64) for _ in range(64)]
        t0, n = time.monotonic(), 50_000
        for k in range(n):
            try:
                hostile.sendto(junk[k % 64], api)
            except BlockingIOError:  # the kernel's queue is full: that datagram is lost, as on a real host
                pass
            if time.monotonic() - t0 > 20.0:
                break
        c.flush()
        assert c.recv("ATTITUDE", 1.0) is not None
        hostile.settimeout(0.3)
        with pytest.raises(TimeoutError):
            hostile.recvfrom(65535)
        rc, err = stop_and_read(sim)
        hostile.close()
    assert rc == 0
    assert 0 < summary_counts(err)["api"]["bad_prefix"] <= n


def test_sim_statustext_only_on_links_with_a_gcs_heartbeat():
    """A refusal on both links: STATUSTEXT on the GCS link once a GCS heartbeat came in there, never on the API
    link that has seen none; the EVENT on both."""
    with SimProcess("--speed", "4") as sim:
        api, gcs = sim.api, sim.gcs
        assert api.recv("HEARTBEAT", 3.0) is not None and gcs.recv("HEARTBEAT", 3.0) is not None
        gcs.send(heartbeat(gcs.mav))
        time.sleep(0.2)
        api.flush()
        gcs.flush()
        assert api.command(176, 1, 6, 0).result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # OFFBOARD, no stream
        a = api.drain(0.5)
        g = gcs.drain(0.5)
        stop_and_read(sim)
    assert [m.get_type() for m in a].count("STATUSTEXT") == 0
    assert [m.get_type() for m in g].count("STATUSTEXT") == 1
    assert [m.get_type() for m in a].count("UNKNOWN_410") == 1 and [m.get_type() for m in g].count("UNKNOWN_410") == 1


class _Transport:
    """The datagrams a sim link sends, without a socket."""

    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def sendto(self, data: bytes, addr: object = None) -> None:
        self.sent.append(data)


def test_sim_telemetry_of_an_absurd_state_fits_its_fields_or_is_dropped_and_counted():
    """A state no limit lets the vehicle reach (10^30 m away, 10^39 m beyond float32): every integer field is
    clamped into its type (latitude within +-90 deg, longitude wrapped), a float32 field that cannot hold the
    value drops that one packet (counted as ``pack``), and nothing raises into the sim's loop."""
    from sim_bridge.mavlink_sim import SimServer
    from sim_bridge.simconfig import load_sim_config

    server = SimServer(load_sim_config())
    for link in (server.api, server.truth):
        link.transport = _Transport()
    parser = mavlink.MAVLink(None)
    server.vehicle.state.position[:] = (1e30, -1e30, -1e30)
    server.vehicle.state.velocity[:] = (1e30, 1e30, 1e30)
    server._send_truth()
    server._send_stream(server.api, "GLOBAL_POSITION_INT")
    msgs = [m for link in (server.api, server.truth) for d in link.transport.sent for m in parser.parse_buffer(d)]
    by_type = {m.get_type(): m for m in msgs}
    gp, hil = by_type["GLOBAL_POSITION_INT"], by_type["HIL_STATE_QUATERNION"]
    assert -90e7 <= gp.lat <= 90e7 and -180e7 <= gp.lon < 180e7 and gp.alt == 2**31 - 1
    assert hil.vx == 32767 and hil.ind_airspeed == 65535
    assert server.truth.dropped == {} and server.api.dropped == {}
    server.vehicle.state.position[:] = (1e39, 0.0, 0.0)  # beyond float32: LOCAL_POSITION_NED cannot carry it
    server._send_stream(server.api, "LOCAL_POSITION_NED")
    server._send_truth()
    assert server.api.dropped == {"pack": 1} and server.truth.dropped == {"pack": 1}


def test_event_decoding_checks_the_crc_pymavlink_cannot():
    """An EVENT from the sim reads as its refusal; the same packet with one payload bit flipped is refused (pymavlink
    hands both on as UNKNOWN_410 unchecked)."""
    from offboard.app.events import decode_event, refusal_reason
    from sim_bridge.mavlink_sim import SimServer
    from sim_bridge.simconfig import load_sim_config

    server = SimServer(load_sim_config())
    server.api.transport = _Transport()
    server.gcs.transport = _Transport()
    server._statustext(2, "Arming denied: land mode")
    (data,) = server.api.transport.sent
    (msg,) = mavlink.MAVLink(None).parse_buffer(data)
    assert msg.get_type() == "UNKNOWN_410" and refusal_reason(msg) == "Arming denied: land mode"
    assert decode_event(msg).level == 2  # critical
    flipped = bytearray(data)
    flipped[12] ^= 0x01
    (bad,) = mavlink.MAVLink(None).parse_buffer(bytes(flipped))
    assert bad.get_type() == "UNKNOWN_410" and refusal_reason(bad) is None
    assert [m.get_type() for d in server.gcs.transport.sent for m in mavlink.MAVLink(None).parse_buffer(d)] == [
        "UNKNOWN_410"]  # no GCS heartbeat on either link: no STATUSTEXT


# -- ports in use ------------------------------------------------------------------------------------


def _held_udp(reuse: bool) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    if reuse:  # what a sharing-minded second flight would set: it must not get in either
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    s.bind((HOST, 0))
    return s


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}


@pytest.mark.parametrize("reuse", [False, True])
def test_sim_refuses_a_udp_port_in_use_with_one_line_rc_2(reuse):
    held = _held_udp(reuse)
    port = held.getsockname()[1]
    res = subprocess.run([sys.executable, "-m", "offboard.cli", "sim", "--ports", f"api_local={port},gcs_local=0",
                          "--camera", "off", "--duration", "1"], capture_output=True, text=True, timeout=60,
                         cwd=REPO, env=_env())  # fmt: skip
    held.close()
    assert res.returncode == 2
    assert res.stderr.strip().count("\n") == 0 and f"{port} (api_local) is already in use" in res.stderr


def test_sim_refuses_a_camera_port_in_use():
    held = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    held.bind((HOST, 0))
    held.listen()
    port = held.getsockname()[1]
    res = subprocess.run([sys.executable, "-m", "sim_bridge", "--ports", f"api_local=0,gcs_local=0,camera={port}",
                          "--camera", "synthetic", "--duration", "1"], capture_output=True, text=True, timeout=60,
                         cwd=REPO, env=_env())  # fmt: skip
    held.close()
    assert res.returncode == 2
    assert res.stderr.strip().count("\n") == 0 and f"TCP port {HOST}:{port} (camera) is already in use" in res.stderr


@pytest.mark.parametrize("reuse", [False, True])
def test_app_link_refuses_a_port_in_use(reuse):
    held = _held_udp(reuse)
    port = held.getsockname()[1]

    async def main():
        with pytest.raises(LinkError, match=f"UDP port {port} on {HOST} is already in use"):
            await MavLink(f"udpin:{HOST}:{port}", heartbeat_hz=0).open()

    asyncio.run(main())
    held.close()


def test_offboard_run_on_a_port_in_use_exits_with_one_line_rc_2(tmp_path):
    held = _held_udp(True)
    port = held.getsockname()[1]
    res = subprocess.run([sys.executable, "-m", "offboard.cli", "run", "--connect", f"udpin:{HOST}:{port}",
                          "--camera", "sim:1", "--out", str(tmp_path), "--duration", "1"],
                         capture_output=True, text=True, timeout=60, cwd=REPO, env=_env())  # fmt: skip
    held.close()
    assert res.returncode == 2, res.stderr
    assert res.stderr.strip().count("\n") == 0 and f"UDP port {port}" in res.stderr


# -- the app's link ----------------------------------------------------------------------------------


class _Vehicle:
    """The vehicle side on its own UDP socket: pymavlink encoder (sysid 1, compid 1) and parser."""

    def __init__(self) -> None:
        self.sock = udp_socket()
        self.sock.setblocking(False)
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True

    def received(self) -> list:
        out = []
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except BlockingIOError:
                return out
            out += [m for m in self.parser.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]


def _datagrams_received(sock: socket.socket) -> int:
    n = 0
    sock.setblocking(False)
    while True:
        try:
            sock.recvfrom(65535)
        except BlockingIOError:
            return n
        n += 1


def test_app_link_counts_every_kind_and_keeps_its_peer():
    rng = random.Random(2)

    async def main():
        link = await MavLink(f"udpin:{HOST}:0", heartbeat_hz=0).open()
        port = link.local_address[1]
        vehicle, hostile = _Vehicle(), udp_socket()
        vehicle.sock.sendto(packet(vehicle.mav, vehicle.mav.heartbeat_encode(2, 12, 0, 0, 3)), (HOST, port))
        await asyncio.sleep(0.05)
        other = mavlink.MAVLink(None, srcSystem=9, srcComponent=1)  # valid, but another vehicle
        good = packet(vehicle.mav, vehicle.mav.heartbeat_encode(2, 12, 0, 0, 3))
        kinds = {"bad_prefix": [garbage(rng) for _ in range(20)], "bad_crc": [bad_crc(good)] * 10,
                 "truncated": [good[:5]] * 7}  # fmt: skip
        for datagrams in kinds.values():
            for d in datagrams:
                hostile.sendto(d, (HOST, port))
        for _ in range(6):
            hostile.sendto(unknown_id(good), (HOST, port))
        for _ in range(8):
            hostile.sendto(packet(other, other.heartbeat_encode(2, 12, 0, 0, 3)), (HOST, port))
        await asyncio.sleep(0.2)
        for _ in range(5):
            link.send_heartbeat()
        await asyncio.sleep(0.1)
        got = [m.get_type() for m in vehicle.received()]
        diverted = _datagrams_received(hostile)
        await link.close()
        hostile.close()
        vehicle.sock.close()
        return link.stats, got, diverted

    stats, got, diverted = asyncio.run(main())
    assert diverted == 0 and got.count("HEARTBEAT") == 5
    assert stats.dropped == {"bad_prefix": 20, "bad_crc": 10, "truncated": 7, "other_system": 8}
    assert stats.peer_changes == 1 and stats.peer_refused == 20 + 10 + 7 + 6 + 8
    assert stats.by_type == {"UNKNOWN_4242": 6, "HEARTBEAT": 1}  # another system's packets are not handed on


def test_app_link_under_1000_garbage_datagrams_a_second_diverts_no_setpoint():
    """The attack that once diverted 1332 setpoints in 11 s: 1000 datagrams/s of garbage for 3 s while the app
    streams 250 setpoints/s to its vehicle. Every setpoint reaches the vehicle, none the attacker."""

    async def main():
        link = await MavLink(f"udpin:{HOST}:0", heartbeat_hz=0).open()
        port = link.local_address[1]
        vehicle, hostile = _Vehicle(), udp_socket()
        vehicle.sock.sendto(packet(vehicle.mav, vehicle.mav.heartbeat_encode(2, 12, 0, 0, 3)), (HOST, port))
        await asyncio.sleep(0.05)
        rng = random.Random(4)
        junk = [garbage(rng, 60) for _ in range(50)]
        got, sent = [], 0
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        k = 0
        while (t := loop.time() - t0) < 3.0:
            while k < int(t * 1000):  # 1000 garbage datagrams/s
                hostile.sendto(junk[k % 50], (HOST, port))
                k += 1
            if sent < int(t * 250):
                link.mav.set_attitude_target_send(sent, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.5)
                sent += 1
            got += vehicle.received()
            await asyncio.sleep(0.001)
        await asyncio.sleep(0.1)
        got += vehicle.received()
        diverted = _datagrams_received(hostile)
        await link.close()
        hostile.close()
        vehicle.sock.close()
        return link.stats, got, sent, diverted, k

    stats, got, sent, diverted, garbage_sent = asyncio.run(main())
    assert garbage_sent >= 2900 and sent >= 700
    assert diverted == 0
    assert [m.time_boot_ms for m in got if m.get_type() == "SET_ATTITUDE_TARGET"] == list(range(sent))
    assert stats.dropped == {"bad_prefix": garbage_sent} and stats.peer_changes == 1


@FUZZ
@given(st.lists(st.one_of(st.binary(max_size=300), st.binary(max_size=280).map(lambda b: b"\xfd" + b)),
                min_size=1, max_size=5))  # fmt: skip
def test_app_link_fuzzed_datagrams_never_raise_nor_retarget(datagrams):
    async def main():
        link = await MavLink(f"udpin:{HOST}:0", heartbeat_hz=0).open()
        port = link.local_address[1]
        vehicle, hostile = _Vehicle(), udp_socket()
        vehicle.sock.sendto(packet(vehicle.mav, vehicle.mav.heartbeat_encode(2, 12, 0, 0, 3)), (HOST, port))
        await asyncio.sleep(0.01)
        for d in datagrams:
            hostile.sendto(d, (HOST, port))
        await asyncio.sleep(0.01)
        link.send_heartbeat()
        await asyncio.sleep(0.01)
        got = [m.get_type() for m in vehicle.received()]
        diverted = _datagrams_received(hostile)
        await link.close()
        hostile.close()
        vehicle.sock.close()
        return link.stats, got, diverted

    stats, got, diverted = asyncio.run(main())
    assert diverted == 0 and got == ["HEARTBEAT"] and stats.peer_changes == 1


# -- a flight under attack ---------------------------------------------------------------------------

_ATTACKER = textwrap.dedent("""
    import os, random, socket, sys, time
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink.dialects.v20 import common as mavlink
    targets = [("127.0.0.1", int(p)) for p in sys.argv[1:]]
    rng = random.Random(5)
    junk = [bytes(rng.choice([b for b in range(256) if b not in (0xFD, 0xFE)]) for _ in range(48)) for _ in range(32)]
    vehicle = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)  # only with a broken CRC: a valid one is the peer
    other = mavlink.MAVLink(None, srcSystem=9, srcComponent=1)  # valid: another vehicle's autopilot
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setblocking(False)
    k, t0 = 0, time.monotonic()
    while True:
        hb = bytes(other.heartbeat_encode(2, 12, 0, 0, 3).pack(other))
        own = bytes(vehicle.heartbeat_encode(2, 12, 0, 0, 3).pack(vehicle))
        for addr in targets:
            for data in (junk[k % 32], own[:-1] + bytes([own[-1] ^ 1]), own[:7], hb):
                try:
                    s.sendto(data, addr)
                except OSError:
                    pass
        k += 1
        time.sleep(max(0.0, t0 + k / 300 - time.monotonic()))  # 300 rounds/s: 1200 datagrams/s to each port
""")


def _udp_ports_of(pid: int) -> list[int]:
    """The loopback UDP ports process ``pid`` has bound (/proc: what any local process can see)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    ports = []
    for line in Path(f"/proc/{pid}/net/udp").read_text().splitlines()[1:]:
        cols = line.split()
        local, inode = cols[1], cols[9]
        if inode in inodes and local.startswith("0100007F:"):
            ports.append(int(local.split(":")[1], 16))
    return ports


def _children(pid: int) -> list[int]:
    text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    return [int(p) for p in text.split()]


def test_fly_converges_while_another_process_sends_garbage_to_both_ends(tmp_path):
    """``offboard fly`` (lockstep, 20 s of servo) while a second process sends 1200 datagrams/s of garbage, cut
    packets, the vehicle's heartbeat with a bad CRC and valid heartbeats of another vehicle to the app's port and
    to every UDP port of the sim: it completes, converges as unattacked flights do, and the sim's exit line counts what
    the attack sent it."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "offboard.cli", "fly", "--duration", "20", "--api-port", "0", "--out", str(tmp_path),
         "--quiet"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=_env(),
    )  # fmt: skip
    attacker = None
    try:
        assert proc.stdout is not None
        app_port = None
        for line in proc.stdout:
            m = re.search(r"API link on udp (\d+)", line)
            if m:
                app_port = int(m.group(1))
                break
        assert app_port is not None
        (sim_pid,) = [p for p in _children(proc.pid) if b"sim_bridge" in Path(f"/proc/{p}/cmdline").read_bytes()]
        sim_ports = _udp_ports_of(sim_pid)
        assert len(sim_ports) == 3  # api_local, gcs_local, truth_local
        attacker = subprocess.Popen([sys.executable, "-c", _ATTACKER, str(app_port), *map(str, sim_ports)],
                                    cwd=REPO, env=_env())  # fmt: skip
        out, err = proc.communicate(timeout=900)
    finally:
        if attacker is not None:
            attacker.kill()
            attacker.wait()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, out + err
    assert "outcome: completed" in out
    (run_dir,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    report = json.loads((run_dir / "report.json").read_text())
    servo = report["servo"]
    assert servo["delta1_final"] < 0.15 * servo["delta1_initial"]
    steady = servo["steady_state"]
    assert abs(steady["lateral"]["mean"]) < 0.05 and steady["lateral"]["max_abs"] < 0.15
    (log,) = tmp_path.glob("sim-*.log")
    counts = summary_counts(log.read_text())
    attacked = counts["api"]
    assert attacked["bad_prefix"] > 0 and attacked["bad_crc"] > 0 and attacked["truncated"] > 0
    assert attacked["autopilot"] > 0  # another vehicle's heartbeats: refused, not a GCS
    assert "handler" not in attacked and "pack" not in attacked
