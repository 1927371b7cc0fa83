"""offboard.records.tlog on a tlog written by pymavlink's own logger (a mavutil UDP connection with a logfile,
fed real encoded packets over loopback), then truncated and corrupted."""

from __future__ import annotations

import os
import random
import socket
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.records.tlog import TlogStats, iter_tlog, read_tlog_file, sequence_gaps
from tests.mavlogdump import read_tlog

N_STATES = 60


def _messages():
    """(sender, message) in sending order: a vehicle (1, 1) streaming state, a companion (7, 191) setpoints."""
    out = []
    for i in range(N_STATES):
        t_ms = 1000 + 4 * i
        if i % 20 == 0:
            out.append(("veh", mavlink.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3)))
        out.append(
            (
                "veh",
                mavlink.MAVLink_highres_imu_message(
                    t_ms * 1000, 0.01 * i, -0.02, -9.81, 0.001 * i, 0.0, -0.003, 0, 0, 0, 0, 0, 0, 0, 0x1FFF, 0
                ),
            )
        )
        out.append(("veh", mavlink.MAVLink_attitude_quaternion_message(t_ms, 1.0, 0.0, 0.0, 0.001 * i, 0.0, 0.0, 0.01)))
        if i % 5 == 0:
            out.append(("veh", mavlink.MAVLink_local_position_ned_message(t_ms, 1.0, 0.5, -0.01 * i, 0.1, 0.0, -0.2)))
        out.append(
            (
                "app",
                mavlink.MAVLink_set_attitude_target_message(
                    t_ms, 1, 1, 128, (1.0, 0.0, 0.0, 0.0), 0.01 * i, -0.02, 0.003, 0.42
                ),
            )
        )
    return out  # fmt: skip


@pytest.fixture(scope="module")
def pymavlink_tlog(tmp_path_factory):
    """A tlog written by pymavlink's mavfile logger (``setup_logfile``, what MAVProxy uses), fed over a
    loopback TCP stream (pymavlink's UDP class does not log), and the messages sent."""
    path = tmp_path_factory.mktemp("tlog") / "pymavlink.tlog"
    conn = mavutil.mavlink_connection("tcpin:127.0.0.1:0", dialect="ardupilotmega")
    conn.setup_logfile(str(path))
    tx = socket.create_connection(("127.0.0.1", conn.listen.getsockname()[1]))
    enc = {"veh": mavlink.MAVLink(None, srcSystem=1, srcComponent=1),
           "app": mavlink.MAVLink(None, srcSystem=7, srcComponent=191)}  # fmt: skip
    sent = _messages()
    got = []
    t0 = time.time()
    for who, msg in sent:
        tx.sendall(msg.pack(enc[who]))
        enc[who].seq = (enc[who].seq + 1) % 256  # as MAVLink.send does
        m = conn.recv_match(blocking=True, timeout=2.0)
        assert m is not None
        got.append(m)
    conn.logfile.close()
    conn.close()
    tx.close()
    return path, sent, got, t0


def test_reads_every_record_of_a_pymavlink_tlog(pymavlink_tlog):
    path, sent, _, t0 = pymavlink_tlog
    records, stats = read_tlog_file(path)
    assert stats.bad_spans == [] and stats.records == len(sent) and stats.size == path.stat().st_size
    assert [r.type for r in records] == [m.get_type() for _, m in sent]
    times = [r.t for r in records]
    assert times == sorted(times) and t0 - 1.0 < times[0] < times[-1] < time.time()
    for r, (who, _) in zip(records, sent):
        assert (r.msg.get_srcSystem(), r.msg.get_srcComponent()) == ((1, 1) if who == "veh" else (7, 191))
        assert r.raw == bytes(r.msg.get_msgbuf())
    sp = [r.msg for r in records if r.type == "SET_ATTITUDE_TARGET"]
    assert [m.time_boot_ms for m in sp] == [1000 + 4 * i for i in range(N_STATES)]
    assert sp[7].body_roll_rate == pytest.approx(0.07, abs=1e-7) and sp[7].thrust == pytest.approx(0.42)
    # the same messages as pymavlink's own reader sees
    ref = read_tlog(path)
    assert [(m.get_type(), m.get_seq()) for _, _, m in ref] == [(r.type, r.msg.get_seq()) for r in records]
    assert sequence_gaps(records) == {(1, 1): {"packets": len(sent) - N_STATES, "lost": 0, "restarts": 0},
                                      (7, 191): {"packets": N_STATES, "lost": 0, "restarts": 0}}  # fmt: skip


def _clean(pymavlink_tlog):
    path = pymavlink_tlog[0]
    data = path.read_bytes()
    records = list(iter_tlog(data))
    offsets = [r.offset for r in records] + [len(data)]
    return data, records, offsets


@pytest.mark.parametrize("where", [0.2, 0.5, 0.77, 0.999])
def test_truncated_tail_is_reported_and_the_rest_used(pymavlink_tlog, where):
    data, records, offsets = _clean(pymavlink_tlog)
    cut = int(len(data) * where)
    k = max(i for i, o in enumerate(offsets[:-1]) if o <= cut)  # the record the cut falls in
    stats = TlogStats()
    got = list(iter_tlog(data[:cut], stats))
    if cut == offsets[k]:  # cut on a boundary: nothing lost, nothing to report
        assert len(got) == k and stats.bad_spans == []
        return
    assert [r.raw for r in got] == [r.raw for r in records[:k]]
    assert len(stats.bad_spans) == 1
    span = stats.bad_spans[0]
    assert (span.kind, span.start, span.end) == ("truncated", offsets[k], cut)


def test_corrupt_spans_are_located_exactly_and_everything_else_is_kept(pymavlink_tlog):
    data, records, offsets = _clean(pymavlink_tlog)
    rng = random.Random(3)
    buf = bytearray(data)
    # (a) a payload byte flipped in record 10 (CRC fails), (b) the timestamp of record 40 overwritten,
    # (c) the length byte of record 70 changed, (d) 37 bytes of garbage inserted before record 100
    buf[offsets[10] + 8 + 12] ^= 0x5A
    buf[offsets[40] : offsets[40] + 8] = b"\xff" * 8
    buf[offsets[70] + 9] = (buf[offsets[70] + 9] + 7) % 256
    garbage = bytes(rng.randrange(256) for _ in range(37)).replace(b"\xfd", b"\x00").replace(b"\xfe", b"\x00")
    buf[offsets[100] : offsets[100]] = garbage
    stats = TlogStats()
    got = list(iter_tlog(bytes(buf), stats))
    lost = {10, 40, 70}
    assert [r.raw for r in got] == [r.raw for i, r in enumerate(records) if i not in lost]
    spans = [(s.kind, s.start, s.end) for s in stats.bad_spans]
    g = len(garbage)
    assert spans == [
        ("corrupt", offsets[10], offsets[11]),
        ("corrupt", offsets[40], offsets[41]),
        ("corrupt", offsets[70], offsets[71]),
        ("corrupt", offsets[100], offsets[100] + g),
    ]
    assert stats.bad_bytes == sum(offsets[i + 1] - offsets[i] for i in lost) + g
    assert "4 bad span(s)" in stats.describe()
    # offsets of the records after the garbage are where they are in the corrupted file
    after = [r for r in got if r.offset >= offsets[100]]
    assert after[0].offset == offsets[100] + g and after[0].raw == records[100].raw


def test_dropped_records_show_as_sequence_gaps(pymavlink_tlog):
    data, records, offsets = _clean(pymavlink_tlog)
    drop = {5, 6, 50, 51, 52, 133}
    kept = b"".join(data[offsets[i] : offsets[i + 1]] for i in range(len(records)) if i not in drop)
    got = list(iter_tlog(kept))
    assert len(got) == len(records) - len(drop)
    gaps = sequence_gaps(got)
    lost_per_sender: dict = {}
    for i in drop:
        key = (records[i].msg.get_srcSystem(), records[i].msg.get_srcComponent())
        lost_per_sender[key] = lost_per_sender.get(key, 0) + 1
    assert {k: v["lost"] for k, v in gaps.items()} == {k: lost_per_sender.get(k, 0) for k in gaps}


def test_garbage_only_and_empty_files():
    stats = TlogStats()
    assert list(iter_tlog(b"", stats)) == [] and stats.bad_spans == []
    stats = TlogStats()
    assert list(iter_tlog(bytes(range(256)) * 4, stats)) == []
    assert len(stats.bad_spans) == 1 and stats.bad_spans[0].start == 0 and stats.bad_spans[0].end == 1024


def test_appended_logs_with_a_clock_step_are_read_whole(pymavlink_tlog):
    data, records, _ = _clean(pymavlink_tlog)
    hour_earlier = bytearray()
    for r in records:
        usec = int.from_bytes(data[r.offset : r.offset + 8], "big") - 3600 * 10**6
        hour_earlier += usec.to_bytes(8, "big") + r.raw
    # a single record whose timestamp is 71 minutes off (a flipped bit) is not a clock step: it is dropped
    bad = bytearray(data)
    bad[offsets_of(records)[130] + 3] ^= 0x01
    stats = TlogStats()
    got = list(iter_tlog(bytes(bad), stats))
    assert len(got) == len(records) - 1 and stats.clock_jumps == 0
    assert [(s.start, s.end) for s in stats.bad_spans] == [(records[130].offset, records[131].offset)]
    stats = TlogStats()
    got = list(iter_tlog(data + bytes(hour_earlier), stats))
    assert len(got) == 2 * len(records) and stats.bad_spans == [] and stats.clock_jumps == 1
    assert got[len(records)].t == pytest.approx(records[0].t - 3600.0)


def offsets_of(records):
    return [r.offset for r in records]
