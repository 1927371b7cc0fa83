"""sim_bridge.wire (the sim's own MAVLink 2 packing) against pymavlink, and the sim's batched datagrams."""

from __future__ import annotations

import itertools
import math
import os

import pytest
from sim_harness import SimProcess

from sim_bridge.wire import Decoder, Packer, crc_mcrf4xx

os.environ.setdefault("MAVLINK20", "1")
mavlink = pytest.importorskip("pymavlink.dialects.v20.common")
from pymavlink.generator.mavcrc import x25crc_slow  # noqa: E402

CASES = {
    "HIGHRES_IMU": (123456789, 0.1, -0.2, -9.8, 0.01, 0.0, -0.03, 0.2, 0.0, 0.4, 1000.0, 0.0, 488.0, 25.0, 0x1FFF),
    "ODOMETRY": (4000, 1, 8, 5.0, 2.5, -4.0, [1.0, 0.0, 0.0, 0.0], 0.5, 0.0, 0.0, 0.0, 0.0, 0.1, [math.nan] * 21,
                 [math.nan] * 21, 0, 1, 100),
    "ATTITUDE_QUATERNION": (4, 0.99, 0.01, -0.02, 0.1, 0.1, 0.2, 0.0),
    "HEARTBEAT": (2, 12, 157, 393216, 4),
    "SYSTEM_TIME": (1_700_000_000_004_000, 4),
    "SYS_STATUS": (1, 1, 1, 200, 16000, -1, 99, 0, 0, 0, 0, 0, 0),
    "CAMERA_TRIGGER": (33333, 1),
    "ACTUATOR_OUTPUT_STATUS": (4000, 0xF, [1.5, 1.5, 1.5, 1.5] + [0.0] * 28),
    "SET_ATTITUDE_TARGET": (0, 0, 0, 0, [0.0] * 4, 0.0, 0.0, 0.0, 0.0),  # all zero: truncated to one byte
}  # fmt: skip


@pytest.mark.parametrize("name", sorted(CASES))
def test_packer_gives_pymavlinks_bytes_and_numbers_the_link(name):
    ours, ref = mavlink.MAVLink(None, 1, 1), mavlink.MAVLink(None, 1, 1)
    packer = Packer(mavlink, name)
    for _ in range(3):
        buf = packer.pack(ours, *CASES[name])
        assert buf == getattr(ref, f"{name.lower()}_encode")(*CASES[name]).pack(ref)
        ref.seq = (ref.seq + 1) % 256  # pymavlink's pack alone does not count
    assert ours.seq == 3
    (msg,) = mavlink.MAVLink(None).parse_buffer(buf)
    assert msg.get_type() == name and msg.get_seq() == 2


def test_crc_is_mavlinks_x25():
    data = bytes(range(256)) * 3
    for n in (0, 1, 7, 64, 700):
        assert crc_mcrf4xx(data[:n]) == x25crc_slow(data[:n]).crc


def test_decoder_matches_pymavlinks_parser_and_refuses_bad_packets():
    client = mavlink.MAVLink(None, 255, 190)
    dec = Decoder(mavlink, mavlink.MAVLink_set_attitude_target_message)
    buf = client.set_attitude_target_encode(8, 1, 1, 128, [1.0, 0.0, 0.0, 0.0], 0.1, -0.2, 0.0, 0.5).pack(client)
    msg = dec.decode(buf)
    (ref,) = mavlink.MAVLink(None).parse_buffer(buf)
    assert msg.to_dict() == ref.to_dict()
    assert (msg.get_srcSystem(), msg.get_srcComponent()) == (255, 190)
    assert dec.decode(buf[:-1] + bytes([buf[-1] ^ 1])) is None  # CRC
    assert dec.decode(buf + buf) is None  # not one packet
    other = client.set_actuator_control_target_encode(8, 0, 1, 1, [0.0] * 8).pack(client)
    assert dec.decode(other) is None  # another message


def test_lockstep_block_in_one_datagram_ending_with_the_marker():
    with SimProcess("--lockstep", "--lockstep-timeout", "10") as sim:
        c = sim.api
        c.keep_raw = True
        assert c.recv("SYSTEM_TIME", 5.0) is not None
        assert c.command(511, 31, 4000).result == 0  # ATTITUDE_QUATERNION at 250 Hz
        c.flush()
        c.raw.clear()
        seqs = []
        for k in range(1, 40):
            c.send(c.mav.set_attitude_target_encode(4 * (k - 1), 1, 1, 128, [1.0, 0, 0, 0], 0, 0, 0, 0.0))
            m = c.recv("SYSTEM_TIME", 5.0)
            assert m.time_boot_ms == 4 * k
        for data in c.raw:
            msgs = mavlink.MAVLink(None).parse_buffer(data)
            assert len(data) <= 1400
            seqs += [m.get_seq() for m in msgs]
            if any(m.get_type() == "SYSTEM_TIME" for m in msgs):
                assert msgs[-1].get_type() == "SYSTEM_TIME"  # the marker closes its block's datagram
        blocks = [mavlink.MAVLink(None).parse_buffer(d) for d in c.raw]
        assert sum(len(b) > 1 for b in blocks) >= 30  # telemetry + marker share a datagram
        assert all((b - a) % 256 == 1 for a, b in itertools.pairwise(seqs))  # numbered, none lost
