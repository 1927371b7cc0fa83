"""offboard.app.link over real loopback sockets (UDP, TCP) and a pseudo-terminal, with real pymavlink bytes."""

from __future__ import annotations

import asyncio
import os
import random
import socket
import struct
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.app.link import Endpoint, LinkError, MavLink, message_id, message_name, parse_endpoint, result_name


def run(coro, timeout=10.0):
    return asyncio.run(asyncio.wait_for(coro, timeout))


# -- connection strings ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "url, expected",
    [
        ("udpin:127.0.0.1:14540", Endpoint("udpin", "127.0.0.1", 14540)),
        ("udp:127.0.0.1:14540", Endpoint("udpin", "127.0.0.1", 14540)),
        ("udpout:127.0.0.1:14580", Endpoint("udpout", "127.0.0.1", 14580)),
        ("tcp:localhost:5760", Endpoint("tcp", "localhost", 5760)),
        ("tcpin:127.0.0.1:5760", Endpoint("tcpin", "127.0.0.1", 5760)),
        ("/dev/ttyUSB0", Endpoint("serial", device="/dev/ttyUSB0", baud=57600)),
        ("/dev/ttyUSB0,921600", Endpoint("serial", device="/dev/ttyUSB0", baud=921600)),
        ("serial:/dev/ttyACM0:115200", Endpoint("serial", device="/dev/ttyACM0", baud=115200)),
    ],
)
def test_parse_endpoint(url, expected):
    assert parse_endpoint(url) == expected


@pytest.mark.parametrize(
    "url, words",
    [
        ("udpin:127.0.0.1", "HOST:PORT"),
        ("udpout:127.0.0.1:abc", "port"),
        ("udpout:127.0.0.1:70000", "out of range"),
        ("udpout:10.0.0.2:14550", "loopback"),
        ("http://x", "expected"),
        ("/dev/ttyUSB0,12345", "baud"),
        ("", "empty"),
    ],
)
def test_parse_endpoint_errors_name_the_problem(url, words):
    with pytest.raises(LinkError, match=words):
        parse_endpoint(url)


def test_remote_host_allowed_only_when_asked():
    assert parse_endpoint("udpout:10.0.0.2:14550", loopback_only=False).host == "10.0.0.2"


def test_names():
    assert message_id("ATTITUDE_QUATERNION") == 31
    assert message_name(105) == "HIGHRES_IMU"
    assert result_name(2) == "MAV_RESULT_DENIED"


# -- a raw pymavlink peer on a UDP socket ----------------------------------------------------------


class Peer:
    """The vehicle side: a plain UDP socket and pymavlink's encoder/parser (sysid 1, compid 1)."""

    def __init__(self, bind_port: int = 0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", bind_port))
        self.sock.setblocking(False)
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.received: list = []
        self.last_addr = None

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def packet(self, msg) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return bytes(buf)

    def sendto(self, data: bytes, port: int) -> None:
        self.sock.sendto(data, ("127.0.0.1", port))

    def poll(self) -> list:
        out = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except BlockingIOError:
                break
            self.last_addr = addr
            for m in self.parser.parse_buffer(data) or []:
                if m.get_type() != "BAD_DATA":
                    out.append(m)
        self.received.extend(out)
        return out

    async def wait_for(self, type_: str, timeout: float = 2.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for m in self.poll():
                if m.get_type() == type_:
                    return m
            await asyncio.sleep(0.005)
        return None

    def close(self) -> None:
        self.sock.close()


class Packets(list):
    """A ``file`` for pymavlink's ``MAVLink``: keeps the packets it writes."""

    write = list.append


def vehicle_heartbeat():
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0, 3, 3
    )


def test_udpout_heartbeat_as_onboard_controller_at_1hz():
    async def main():
        peer = Peer()
        rec = []
        link = MavLink(f"udpout:127.0.0.1:{peer.port}", sysid=42, recorder=lambda d, b, t: rec.append((d, b, t)))
        await link.open()
        try:
            first = await peer.wait_for("HEARTBEAT", 1.0)
            t0 = time.monotonic()
            second = await peer.wait_for("HEARTBEAT", 2.0)
            dt = time.monotonic() - t0
        finally:
            await link.close()
            peer.close()
        return first, second, dt, rec

    first, second, dt, rec = run(main())
    assert first is not None and second is not None
    assert first.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
    assert first.autopilot == mavlink.MAV_AUTOPILOT_INVALID
    assert (first.get_srcSystem(), first.get_srcComponent()) == (42, 191)
    assert first.get_msgbuf()[0] == 0xFD  # MAVLink 2
    assert 0.8 < dt < 1.25
    assert [d for d, _, _ in rec].count("out") >= 2
    assert second.get_seq() == (first.get_seq() + 1) % 256


def test_udpin_replies_to_last_sender_and_dispatches_typed_messages():
    async def main():
        link = MavLink("udpin:127.0.0.1:0", heartbeat_hz=0)
        await link.open()
        port = link.local_address[1]
        peer = Peer()
        got = []
        link.add_listener(got.append)
        try:
            peer.sendto(peer.packet(vehicle_heartbeat()), port)
            hb = await link.recv_match("HEARTBEAT", timeout=1.0)
            link.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            cmd = await peer.wait_for("COMMAND_LONG")
        finally:
            await link.close()
            peer.close()
        return hb, cmd, got, link.stats

    hb, cmd, got, stats = run(main())
    assert hb is not None and hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
    assert cmd is not None and cmd.command == 400 and cmd.param1 == 1.0
    assert (cmd.get_srcSystem(), cmd.get_srcComponent()) == (1, 191)
    assert [m.get_type() for m in got] == ["HEARTBEAT"]
    assert stats.rx_packets == 1 and stats.tx_packets == 1 and stats.tx_errors == 0


def test_udpin_cannot_send_before_a_peer_is_known():
    async def main():
        link = MavLink("udpin:127.0.0.1:0", heartbeat_hz=0)
        await link.open()
        link.send_heartbeat()
        await link.close()
        return link.stats

    stats = run(main())
    assert stats.tx_packets == 0 and stats.tx_errors == 1


def test_malformed_bytes_are_counted_and_skipped():
    async def main():
        link = MavLink("udpin:127.0.0.1:0", heartbeat_hz=0)
        await link.open()
        port = link.local_address[1]
        peer = Peer()
        got = []
        link.add_listener(lambda m: got.append(m.get_type()))
        good = peer.packet(vehicle_heartbeat())
        bad_crc = bytearray(peer.packet(vehicle_heartbeat()))
        bad_crc[-1] ^= 0xFF
        truncated = peer.packet(mavlink.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0, 0, 0))[:9]
        try:
            peer.sendto(b"\x00\x01garbage\xff" * 5, port)
            peer.sendto(bytes(bad_crc), port)
            peer.sendto(good, port)
            peer.sendto(truncated, port)  # a datagram cut short: the parser resyncs on the next one
            peer.sendto(random.Random(7).randbytes(300), port)
            for _ in range(3):
                peer.sendto(peer.packet(vehicle_heartbeat()), port)
            peer.sendto(good[:3] + b"\xfd\xfd\xfd" + good, port)
            await asyncio.sleep(0.2)
        finally:
            await link.close()
            peer.close()
        return got, link.stats

    got, stats = run(main())
    assert got.count("HEARTBEAT") >= 4  # the good ones, whatever the garbage around them
    assert stats.bad_packets >= 3 and stats.bad_bytes >= 50


def test_listener_exception_does_not_kill_the_link():
    async def main():
        link = MavLink("udpin:127.0.0.1:0", heartbeat_hz=0)
        await link.open()
        peer = Peer()

        def boom(msg):
            raise RuntimeError("listener bug")

        link.add_listener(boom)
        peer.sendto(peer.packet(vehicle_heartbeat()), link.local_address[1])
        await asyncio.sleep(0.05)
        peer.sendto(peer.packet(vehicle_heartbeat()), link.local_address[1])
        hb = await link.recv_match("HEARTBEAT", timeout=1.0)
        await link.close()
        peer.close()
        return hb, link.stats

    hb, stats = run(main())
    assert hb is not None and stats.rx_packets == 2


def test_sequence_gaps_counted():
    async def main():
        link = MavLink("udpin:127.0.0.1:0", heartbeat_hz=0)
        await link.open()
        peer = Peer()
        port = link.local_address[1]
        peer.sendto(peer.packet(vehicle_heartbeat()), port)
        for _ in range(3):  # three packets "lost" on the way
            peer.packet(vehicle_heartbeat())
        peer.sendto(peer.packet(vehicle_heartbeat()), port)
        await asyncio.sleep(0.1)
        await link.close()
        peer.close()
        return link.stats

    stats = run(main())
    assert stats.rx_packets == 2 and stats.rx_seq_lost == 3


def test_tcp_client_both_ways():
    async def main():
        parser = mavlink.MAVLink(None)
        enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        received = asyncio.Queue()

        async def handle(reader, writer):
            writer.write(bytes(vehicle_heartbeat().pack(enc)))
            await writer.drain()
            while True:
                data = await reader.read(1024)
                if not data:
                    break
                for m in parser.parse_buffer(data) or []:
                    await received.put(m)

        server = await asyncio.start_server(handle, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        link = MavLink(f"tcp:127.0.0.1:{port}", heartbeat_hz=0)
        await link.open()
        try:
            hb = await link.recv_match("HEARTBEAT", timeout=2.0)
            link.mav.param_request_read_send(1, 1, b"MPC_THR_HOVER", -1)
            req = await asyncio.wait_for(received.get(), 2.0)
        finally:
            await link.close()
            server.close()
        return hb, req

    hb, req = run(main())
    assert hb is not None
    assert req.get_type() == "PARAM_REQUEST_READ" and req.param_id == "MPC_THR_HOVER"


def test_tcpin_accepts_a_client_and_the_newest_client_wins():
    async def main():
        link = MavLink("tcpin:127.0.0.1:0", heartbeat_hz=0)
        await link.open()
        port = link.local_address[1]
        enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        parser = mavlink.MAVLink(None)
        try:
            _r1, w1 = await asyncio.open_connection("127.0.0.1", port)
            w1.write(bytes(vehicle_heartbeat().pack(enc)))
            hb = await link.recv_match("HEARTBEAT", timeout=2.0)
            r2, w2 = await asyncio.open_connection("127.0.0.1", port)  # a second client replaces the first
            await asyncio.sleep(0.1)
            link.send_heartbeat()
            data = await asyncio.wait_for(r2.read(1024), 2.0)
            w1.close()
            w2.close()
        finally:
            await link.close()
        return hb, parser.parse_buffer(data)

    hb, msgs = run(main())
    assert hb is not None
    assert msgs and msgs[0].get_type() == "HEARTBEAT" and msgs[0].get_srcComponent() == 191


def test_serial_over_a_pty():
    async def main():
        master, slave = os.openpty()
        path = os.ttyname(slave)
        os.set_blocking(master, False)
        link = MavLink(f"{path},115200", heartbeat_hz=0)
        await link.open()
        enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        parser = mavlink.MAVLink(None)
        try:
            pkt = bytes(vehicle_heartbeat().pack(enc))
            os.write(master, pkt[:5])  # split across reads, as a UART delivers it
            await asyncio.sleep(0.02)
            os.write(master, pkt[5:])
            hb = await link.recv_match("HEARTBEAT", timeout=2.0)
            link.send_heartbeat()
            out = None
            for _ in range(100):
                try:
                    data = os.read(master, 1024)
                except BlockingIOError:
                    await asyncio.sleep(0.01)
                    continue
                msgs = parser.parse_buffer(data) or []
                if msgs:
                    out = msgs[0]
                    break
        finally:
            await link.close()
            os.close(master)
            os.close(slave)
        return hb, out

    hb, out = run(main())
    assert hb is not None and hb.type == mavlink.MAV_TYPE_QUADROTOR
    assert out is not None and out.get_type() == "HEARTBEAT" and out.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER


def _datagram_messages():
    """One message of each kind of field: scalars, arrays, strings, zero tails."""
    return [
        vehicle_heartbeat(),
        mavlink.MAVLink_highres_imu_message(123456, 0.1, -0.2, -9.8, 0.01, 0.02, -0.03, 0.2, 0.0, 0.4, 1013.25,
                                            0.0, 0.0, 20.0, 0x1FFF, 0),
        mavlink.MAVLink_attitude_quaternion_message(4, 0.99, 0.01, -0.02, 0.03, 0.1, 0.2, 0.3, [0.0, 0.0, 0.0, 0.0]),
        mavlink.MAVLink_odometry_message(4000, 20, 12, 5.0, 2.5, -4.0, [0.99, 0.01, 0.02, 0.03], 0.1, 0.0, 0.0,
                                         0.1, 0.2, 0.3, [float("nan")] * 21, [0.5] * 21, 3, 1, 90),
        mavlink.MAVLink_statustext_message(4, b"Lockstep: running on", 0, 0),
        mavlink.MAVLink_param_value_message(b"MPC_THR_HOVER", 0.5, 9, 40, 3),
        mavlink.MAVLink_system_time_message(0, 0),  # all zeros: the payload is cut to one byte
        mavlink.MAVLink_camera_trigger_message(34000, 1),
        mavlink.MAVLink_command_ack_message(176, 0, 0, 0, 0, 0),
    ]


def test_a_datagram_of_packets_is_dispatched_as_pymavlinks_parser_reads_it():
    """Several packets in one datagram (what a MAVLink 2 sender puts in one): each dispatched, in order, as the
    message pymavlink's parser makes of it, and recorded as it arrived; a bad CRC or a cut datagram is counted
    and skipped, an unknown message id is handed on as pymavlink's UNKNOWN_<id> and counted once."""
    rec = []
    link = MavLink("udpin:127.0.0.1:0", heartbeat_hz=0, recorder=lambda d, b, t: rec.append((d, b)))
    got = []
    link.add_listener(got.append)
    peer = Peer()
    packets = [peer.packet(m) for m in _datagram_messages()]
    datagram = b"".join(packets)
    addr = ("127.0.0.1", peer.port)
    link._feed(datagram, addr)
    ref = mavlink.MAVLink(None).parse_buffer(datagram)
    assert [m.get_type() for m in got] == [m.get_type() for m in _datagram_messages()]

    def seen(m):  # the message object as a listener reads it (JSON: NaN == NaN)
        return type(m), bytes(m.get_msgbuf()), m.get_seq(), m.get_srcSystem(), m.get_srcComponent(), m.to_json()

    assert [seen(m) for m in got] == [seen(m) for m in ref]
    assert [b for _, b in rec] == packets and {d for d, _ in rec} == {"in"}
    assert link.stats.rx_packets == len(packets) and link.stats.bad_packets == 0
    bad_crc = bytearray(packets[0])
    bad_crc[-1] ^= 0xFF
    unknown = bytearray(packets[0])
    unknown[7:10] = (4242).to_bytes(3, "little")  # a message id the dialect does not know
    assert 4242 not in mavlink.mavlink_map
    link._feed(bytes(bad_crc), addr)
    link._feed(datagram[:-1], addr)  # the last packet cut: the others are good
    link._feed(bytes(unknown), addr)
    peer.close()
    assert link.stats.bad_packets == 2 and link.stats.bad_bytes == len(packets[0]) + len(packets[-1]) - 1
    assert link.stats.rx_packets == 2 * len(packets) and got[-1].get_type() == "UNKNOWN_4242"
    assert link.stats.by_type["UNKNOWN_4242"] == 1


def test_the_link_writes_pymavlinks_bytes_for_every_message_type():
    """For every type of the dialect, random field values (decoded from random payloads: NaNs, odd strings, zero
    tails and arrays included) and a running sequence, the bytes on the wire are the ones pymavlink's
    ``MAVLink.send`` writes, and the link's counters move as pymavlink's."""
    rng = np.random.default_rng(5)
    written: list[bytes] = []
    link = MavLink("udpin:127.0.0.1:0", heartbeat_hz=0, sysid=3, compid=191)
    link._write_packet = written.append  # the encoder's output, without a socket
    ref_out = Packets()
    ref = mavlink.MAVLink(ref_out, srcSystem=3, srcComponent=191)
    for msg_id, cls in sorted(mavlink.mavlink_map.items()):
        for tail in (0, 5):
            payload = bytearray(rng.integers(0, 256, cls.unpacker.size, dtype=np.uint8).tobytes())
            payload[len(payload) - tail :] = bytes(tail)
            header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, 1, 1, msg_id & 0xFFFF, msg_id >> 16)
            crc = mavlink.x25crc(header[1:] + payload)
            crc.accumulate(bytes((cls.crc_extra,)))
            (msg,) = mavlink.MAVLink(None).parse_buffer(header + payload + struct.pack("<H", crc.crc))
            ref.send(msg)
            link.send(msg)
            assert written[-1] == ref_out[-1], cls.msgname
    assert len(written) == 2 * len(mavlink.mavlink_map)
    assert (link.mav.seq, link.mav.total_packets_sent) == (ref.seq, len(written))
    assert link.mav.total_bytes_sent == sum(map(len, written))


def test_a_key_in_mav_signing_signs_what_the_link_sends_and_checks_what_it_receives():
    """MAVLink 2 signing through pymavlink, switched on by the key alone: a vehicle-side link and an app-side link
    with the same key talk signed both ways; an unsigned packet, or one signed with another key, is refused
    (counted as bad, not dispatched)."""
    key = bytes(range(32))

    def sign(link: MavLink, secret: bytes) -> MavLink:
        link.mav.signing.secret_key = secret
        link.mav.signing.sign_outgoing = True
        return link

    async def main():
        vehicle = await sign(MavLink("udpin:127.0.0.1:0", heartbeat_hz=0, sysid=1, compid=1), key).open()
        url = f"udpout:127.0.0.1:{vehicle.local_address[1]}"
        app = await sign(MavLink(url, heartbeat_hz=0), key).open()
        stranger = await sign(MavLink(url, heartbeat_hz=0, sysid=9), bytes(32)).open()
        unsigned = await MavLink(url, heartbeat_hz=0, sysid=8).open()
        got = []
        vehicle.add_listener(got.append)
        try:
            stranger.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            unsigned.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            app.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            cmd = await vehicle.recv_match("COMMAND_LONG", timeout=2.0, condition=lambda m: m.get_srcSystem() == 1)
            vehicle.mav.command_ack_send(400, 0, 0, 0, 1, 191)  # to the last sender: the app
            ack = await app.recv_match("COMMAND_ACK", timeout=2.0)
        finally:
            for link in (vehicle, app, stranger, unsigned):
                await link.close()
        return cmd, ack, got, vehicle, app

    cmd, ack, got, vehicle, app = run(main())
    assert cmd is not None and cmd.get_signed() and cmd.command == 400
    assert ack is not None and ack.get_signed() and ack.command == 400
    assert [m.get_srcSystem() for m in got] == [1]  # the stranger's and the unsigned command were refused
    assert vehicle.stats.bad_packets == 2 and vehicle.mav.signing.goodsig_count == 1
    assert vehicle.mav.signing.badsig_count == 1  # the stranger's (the unsigned one has no signature to check)
    assert app.mav.signing.goodsig_count == 1
