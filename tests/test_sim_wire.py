"""The sim's MAVLink face on the wire: pymavlink's packets, signed when its links have a key, and the batched
datagrams of a lockstep block."""

from __future__ import annotations

import itertools
import os

import pytest
from sim_harness import SimProcess

from sim_bridge.mavlink_sim import SimServer
from sim_bridge.simconfig import load_sim_config

os.environ.setdefault("MAVLINK20", "1")
mavlink = pytest.importorskip("pymavlink.dialects.v20.common")


class _Transport:
    """The datagrams a sim link sends, without a socket."""

    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def sendto(self, data: bytes, addr: object = None) -> None:
        self.sent.append(data)


def _parser(key: bytes | None) -> mavlink.MAVLink:
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    parser.signing.secret_key = key
    return parser


def test_a_key_in_the_links_mav_signing_signs_what_the_sim_sends_and_checks_what_it_receives():
    """With a key in ``link.mav.signing`` the API link refuses an unsigned command, answers a signed one, and
    its answers (the ACK, then the requested message) verify with the key and fail with another."""
    server = SimServer(load_sim_config())
    link = server.api
    link.transport = _Transport()
    key = bytes(range(32))
    link.mav.signing.secret_key = key
    link.mav.signing.sign_outgoing = True
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    request = gcs.command_long_encode(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
    link.received(request.pack(gcs), ("127.0.0.1", 14550))  # unsigned: refused
    assert link.rx == 0 and link.transport.sent == []
    gcs.signing.secret_key = key
    gcs.signing.sign_outgoing = True
    link.received(request.pack(gcs), ("127.0.0.1", 14550))
    assert link.rx == 1
    answers = [m for data in link.transport.sent for m in _parser(key).parse_buffer(data)]
    assert [(m.get_type(), m.get_signed()) for m in answers] == [("COMMAND_ACK", True), ("AUTOPILOT_VERSION", True)]
    assert answers[0].result == mavlink.MAV_RESULT_ACCEPTED
    stranger = [m.get_type() for data in link.transport.sent for m in _parser(bytes(32)).parse_buffer(data)]
    assert stranger == ["BAD_DATA", "BAD_DATA"]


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
