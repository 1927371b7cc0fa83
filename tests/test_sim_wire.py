"""sim_bridge.wire (the sim's own MAVLink 2 packing) against pymavlink, and the sim's batched datagrams."""

from __future__ import annotations

import itertools
import math
import os

import numpy as np
import pytest
from sim_harness import SimProcess

from offboard.core.mavlink2 import crc_hqx_mcrf4xx, crc_mcrf4xx
from sim_bridge.mavlink_sim import _P
from sim_bridge.wire import Decoder, Packer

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
        assert crc_hqx_mcrf4xx(data[:n]) == x25crc_slow(data[:n]).crc  # the fallback without fastcrc


def _random_args(cls, rng):
    """Random ``encode`` arguments of a message class (float and integer fields, as the sim's messages have):
    each integer field's full range, floats as float32 values of any magnitude, and zeros, so payloads get
    truncated trailing zeros too."""

    def one(kind):
        if rng.random() < 0.2:
            return 0
        if kind == "float":
            return float(np.float32(rng.normal(0.0, 10.0 ** rng.integers(-3, 6))))
        bits = int(kind.removesuffix("_t").removeprefix("u").removeprefix("int"))
        return int.from_bytes(rng.bytes(bits // 8), "little", signed=not kind.startswith("u"))

    out = []
    for name, kind in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        n = cls.array_lengths[cls.ordered_fieldnames.index(name)]
        out.append([one(kind) for _ in range(n)] if n else one(kind))
    return out


@pytest.mark.parametrize("name", sorted(_P))
def test_packer_gives_pymavlinks_bytes_on_random_values(name):
    """Every message the sim packs, 300 random argument sets, random link ids and sequence numbers."""
    rng = np.random.default_rng(sum(name.encode()))
    packer = _P[name]
    cls = getattr(mavlink, f"MAVLink_{name.lower()}_message")
    for _ in range(300):
        sysid, compid, seq = (int(v) for v in rng.integers(0, 256, 3))
        ours, ref = mavlink.MAVLink(None, sysid, compid), mavlink.MAVLink(None, sysid, compid)
        ours.seq = ref.seq = seq
        args = _random_args(cls, rng)
        assert packer.pack(ours, *args) == getattr(ref, f"{name.lower()}_encode")(*args).pack(ref), args
        assert ours.seq == (seq + 1) % 256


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
