"""Run folders: the tlog reads back with pymavlink (and mavlogdump.py), and SIGKILL loses at most ~1 s."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.core.features import FeaturesLost, LineFeatures
from offboard.records.reader import load_run
from offboard.records.writer import LINK_IN, LINK_OUT, RunRecorder, new_run_dir, tlog_record
from tests.mavlogdump import read_tlog

REPO = Path(__file__).resolve().parent.parent


def packet(enc, msg) -> bytes:
    buf = bytes(msg.pack(enc))
    enc.seq = (enc.seq + 1) % 256
    return buf


def test_tlog_format_is_qgc_mavproxy():
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    pkt = packet(enc, mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))
    rec = tlog_record(pkt, 1_700_000_000.123456, LINK_OUT)
    assert len(rec) == 8 + len(pkt)
    usec = int.from_bytes(rec[:8], "big")
    assert usec & 3 == LINK_OUT
    assert abs(usec - 1_700_000_000_123_456) <= 3
    assert rec[8:] == pkt


def test_packets_in_and_out_read_back_with_pymavlink(tmp_path):
    veh = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    app = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    t0 = time.time()
    sent = []
    with RunRecorder(tmp_path) as rec:
        for i in range(200):
            rec.packet("in", packet(veh, mavlink.MAVLink_attitude_message(i, 0.01 * i, 0, 0, 0, 0, 0)), t0 + 0.004 * i)
            msg = mavlink.MAVLink_set_attitude_target_message(i, 1, 1, 128, (1, 0, 0, 0), 0.001 * i, 0, 0, 0.5)
            rec.packet("out", packet(app, msg), t0 + 0.004 * i + 0.001)
            sent.append(i)
    rows = read_tlog(tmp_path / "flight.tlog")
    assert len(rows) == 400
    ins = [(t, m) for t, link, m in rows if link == LINK_IN]
    outs = [(t, m) for t, link, m in rows if link == LINK_OUT]
    assert [m.time_boot_ms for _, m in ins] == list(range(200))
    assert [m.time_boot_ms for _, m in outs] == sent
    assert all(m.get_type() == "SET_ATTITUDE_TARGET" and m.get_srcComponent() == 191 for _, m in outs)
    times = [t for t, _, _ in rows]
    assert times == sorted(times) and abs(times[0] - t0) < 1e-5


@pytest.mark.skipif(shutil.which("mavlogdump.py") is None, reason="mavlogdump.py not installed")
def test_mavlogdump_reads_the_tlog(tmp_path):
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    with RunRecorder(tmp_path) as rec:
        for i in range(25):
            msg = mavlink.MAVLink_set_attitude_target_message(i, 1, 1, 128, (1, 0, 0, 0), 0, 0, 0, 0.5)
            rec.packet("out", packet(enc, msg), time.time())
    out = subprocess.run(
        [
            sys.executable,
            shutil.which("mavlogdump.py"),
            "--types",
            "SET_ATTITUDE_TARGET",
            str(tmp_path / "flight.tlog"),
        ],
        capture_output=True,
        text=True,
        timeout=30,
        env={**os.environ, "MAVLINK20": "1"},
    )
    assert out.returncode == 0, out.stderr
    lines = [ln for ln in out.stdout.splitlines() if "SET_ATTITUDE_TARGET" in ln]
    assert len(lines) == 25
    assert "type_mask : 128" in lines[0]


def test_frames_features_events_config(tmp_path):
    with RunRecorder(tmp_path) as rec:
        h = np.array([[0.0, 0.6, 0.8], [0.0, -0.6, 0.8]])
        rec.frame(LineFeatures(1.0, h, np.array([1.0, 0, 0]), np.ones(2)), seq=3, extract_ms=1.25)
        rec.frame(FeaturesLost(1.033, "dark frame"), seq=4)
        rec.event("transition", src="a", dst="b", reason="because")
        rec.config({"link": {"connect": "udpin:127.0.0.1:14540"}, "v": np.arange(3)})
        rec.control(1.0, "servo", None, [0.1, 0.2, 0.3, 0.4], np.array([5.0, 2.5, -4.0]))
        rec.summary({"outcome": "ok", "nan": float("nan")})
    frames = (tmp_path / "frames.csv").read_text().splitlines()
    assert frames[0] == "t,seq,t_wall,lines,status,extract_ms"
    assert frames[1].startswith("1.000000,3,") and frames[1].endswith(",2,ok,1.250")
    assert "lost: dark frame" in frames[2]
    feats = [json.loads(x) for x in (tmp_path / "features.jsonl").read_text().splitlines()]
    assert feats[0]["h"] == h.tolist() and feats[1]["lost"] == "dark frame"
    ev = json.loads((tmp_path / "events.jsonl").read_text())
    assert ev["event"] == "transition" and ev["reason"] == "because"
    assert json.loads((tmp_path / "config.json").read_text())["v"] == [0, 1, 2]
    assert json.loads((tmp_path / "summary.json").read_text()) == {"outcome": "ok", "nan": None}
    control = (tmp_path / "control.csv").read_text().splitlines()
    assert control[0].endswith(",status,x,y,z,delta1_norm")
    assert control[1].startswith("1.000000,servo,nan,") and control[1].endswith(
        ",0.1,0.2,0.3,0.4,,5.0000,2.5000,-4.0000,"
    )


def test_new_run_dir_is_unique(tmp_path):
    a, b = new_run_dir(tmp_path, "x"), new_run_dir(tmp_path, "x")
    assert a != b and a.is_dir() and b.is_dir()


CHILD = textwrap.dedent(
    """
    import asyncio, os, sys, time
    os.environ["MAVLINK20"] = "1"
    from pymavlink.dialects.v20 import ardupilotmega as mavlink
    from offboard.records.writer import RunRecorder

    async def main(folder, burst):
        rec = RunRecorder(folder, flush_interval=0.5)
        flusher = asyncio.create_task(rec.flush_periodically())
        enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
        i = 0
        print("ready", flush=True)
        while True:
            if not burst or i < 100:
                msg = mavlink.MAVLink_set_attitude_target_message(i, 1, 1, 128, (1, 0, 0, 0), 0, 0, 0, 0.5)
                buf = bytes(msg.pack(enc)); enc.seq = (enc.seq + 1) % 256
                rec.packet("out", buf, time.time())
                rec.event("tick", i=i)
                i += 1
            await asyncio.sleep(0.002)

    asyncio.run(main(sys.argv[1], sys.argv[2] == "burst"))
    """
)


@pytest.mark.parametrize("mode", ["stream", "burst"])
def test_sigkill_loses_at_most_the_last_second(tmp_path, mode):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(tmp_path), mode], stdout=subprocess.PIPE, env=env, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(1.6)
        t_kill = time.time()
        proc.send_signal(signal.SIGKILL)
        proc.wait(5)
    finally:
        if proc.poll() is None:
            proc.kill()
    rows = read_tlog(tmp_path / "flight.tlog")
    idx = [m.time_boot_ms for _, _, m in rows]
    assert idx == list(range(len(idx))), "records must be contiguous: no hole, no garbage"
    if mode == "burst":
        assert len(idx) == 100  # written ~1.5 s before the kill, idle since: all of it is on disk
    else:
        assert len(idx) > 100
        assert rows[-1][0] >= t_kill - 1.0  # at most the last second is lost
    events = (tmp_path / "events.jsonl").read_text().splitlines()
    complete = [json.loads(x) for x in events[:-1]]  # the last line may be cut mid-write
    assert [e["i"] for e in complete] == list(range(len(complete)))


def test_control_rows_are_the_rows_csv_writer_writes(tmp_path):
    """``RunRecorder.control`` formats its row in one go when no field needs quotes: the same bytes as the
    csv.writer row of the same f-strings (NaN, inf, -0, tiny and huge values, no output, odd texts)."""
    import csv
    import io
    import math
    from types import SimpleNamespace

    rng = np.random.default_rng(3)
    special = [math.nan, math.inf, -math.inf, -0.0, 0.0, 1e-310, 1e300, 123456.5, -7.25e-7]

    def value():
        return float(rng.choice(special)) if rng.random() < 0.3 else float(rng.normal() * 10.0 ** rng.integers(-8, 9))

    ref = io.StringIO()
    writer = csv.writer(ref)
    with RunRecorder(tmp_path) as rec:
        for k in range(400):
            law = SimpleNamespace(primary=SimpleNamespace(delta1=np.array([value(), value(), value()])))
            status = ["servo", "hold", "a,b", 'say "x"', "", "line\nbreak"][k % 6]
            output = SimpleNamespace(thrust=value(), tau=np.array([value() for _ in range(3)]),
                                     torque=np.array([value() for _ in range(3)]), status=status, law=law)
            if k % 7 == 0:
                output, status = None, ""
            sp = [value() for _ in range(4)] if k % 5 else None
            pos = None if k % 3 == 0 else np.array([value() for _ in range(3)])
            phase = "servo" if k % 11 else "take,off"
            t = value()
            rec.control(t, phase, output, sp, pos)
            nan3 = (math.nan,) * 3
            spv = ((list(sp) if sp is not None else []) + [math.nan] * 4)[:4]
            d1 = None if output is None else output.law.primary.delta1
            writer.writerow((
                f"{t:.6f}", phase, f"{float(getattr(output, 'thrust', math.nan)):.6g}",
                *[f"{v:.6g}" for v in (getattr(output, "tau", nan3))],
                *[f"{v:.6g}" for v in (getattr(output, "torque", nan3))],
                *[f"{float(v):.6g}" for v in spv], status,
                *[f"{v:.4f}" for v in (nan3 if pos is None else pos)],
                "" if d1 is None else f"{math.hypot(*d1.tolist()):.6g}",
            ))  # fmt: skip
    body = (tmp_path / "control.csv").read_bytes().split(b"\r\n", 1)[1]
    assert body == ref.getvalue().encode()


def test_what_the_writer_writes_the_reader_reads(tmp_path):
    """A run folder written by RunRecorder and loaded by offboard.records.reader.load_run: every file read back."""
    veh = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    app = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    heartbeat = packet(veh, mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))
    setpoint = packet(app, mavlink.MAVLink_set_attitude_target_message(7, 1, 1, 128, (1, 0, 0, 0), 0.1, 0, 0, 0.5))
    h = np.array([[0.0, 0.6, 0.8], [0.0, -0.6, 0.8]])
    u = np.array([1.0, 0.0, 0.0])
    frames = [
        LineFeatures(1.0, h, u, np.array([0.9, 0.7])),
        LineFeatures(1.02, -h, u),
        FeaturesLost(1.033, "dark frame"),
    ]
    t0 = 1_700_000_000.0
    config = {"link": {"connect": "udpin:127.0.0.1:14540"}, "flown": {"estimator": {"kind": "telemetry"}}}
    with RunRecorder(tmp_path) as rec:
        rec.packet("in", heartbeat, t0)
        rec.packet("out", setpoint, t0 + 0.001)
        for i, f in enumerate(frames):
            rec.frame(f, seq=10 + i, t_wall=t0 + 0.01 * (i + 1))
        rec.control(1.0, "servo", None, [0.1, 0.2, 0.3, 0.4], np.array([5.0, 2.5, -4.0]))
        rec.event("transition", src="servo", dst="leave", hold_position=np.array([1.0, 2.0, -3.0]))
        rec.config({k: v for k, v in config.items() if k != "flown"}, flown=config["flown"])
        rec.summary({"outcome": "completed", "hover_thrust": 0.42})

    run = load_run(tmp_path)
    assert run.run_folder and run.tlog_path == tmp_path / "flight.tlog" and run.warnings == []
    assert [(r.link, r.type, r.raw) for r in run.records] == [
        (LINK_IN, "HEARTBEAT", heartbeat),
        (LINK_OUT, "SET_ATTITUDE_TARGET", setpoint),
    ]
    assert [f.seq for f in run.features] == [10, 11, 12]
    assert [f.t_wall for f in run.features] == pytest.approx([t0 + 0.01, t0 + 0.02, t0 + 0.03], abs=1e-6)
    for got, sent in zip(run.features, frames):
        assert type(got.features) is type(sent) and got.features.t == sent.t
        if isinstance(sent, LineFeatures):
            assert np.array_equal(got.features.h, sent.h) and np.array_equal(got.features.U, sent.U)
            assert np.array_equal(got.features.confidence, sent.confidence)
        else:
            assert got.features.reason == "dark frame"
    assert len(run.control) == 1
    row = run.control[0]
    assert (row["t"], row["phase"], row["sp_0"], row["z"]) == ("1.000000", "servo", "0.1", "-4.0000")
    events = [(e["event"], e["dst"], e["hold_position"]) for e in run.events]
    assert events == [("transition", "leave", [1.0, 2.0, -3.0])]
    assert run.config == config
    assert run.summary == {"outcome": "completed", "hover_thrust": 0.42}


def test_the_reader_skips_what_a_crash_cut_and_says_so(tmp_path):
    with RunRecorder(tmp_path) as rec:
        for i in range(3):
            rec.frame(FeaturesLost(1.0 + i, "dark frame"), seq=i, t_wall=1_700_000_000.0 + i)
        rec.control(1.0, "idle", None, None)
    with open(tmp_path / "features.jsonl", "a") as fh:
        fh.write('{"t": 4.0, "seq"')  # the last line, cut mid-write
    with open(tmp_path / "control.csv", "a") as fh:
        fh.write("2.000000,idle")  # a row cut short
    run = load_run(tmp_path)
    assert [f.seq for f in run.features] == [0, 1, 2] and len(run.control) == 1
    assert any("features.jsonl: line 4 is not JSON" in w for w in run.warnings)
    assert any("control.csv: 1 incomplete row(s) skipped" in w for w in run.warnings)


def test_a_full_disk_stops_the_recording_not_the_flight(tmp_path, caplog):
    """Writes that fail with ENOSPC (the tlog on /dev/full, a device that is always full) stop the recording with
    one log line; every later call returns quietly; what was written to the other files before stays readable."""
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "flight.tlog").symlink_to("/dev/full")
    rec = RunRecorder(folder, flush_interval=0.0)
    rec.event("takeoff", text="before the disk filled")
    with caplog.at_level("ERROR"):
        for i in range(1000):  # a flight's worth of packets, events and control rows
            rec.packet("in", b"\xfd" + bytes(20), 1.0 + i)
            rec.event("tick", i=i)
            rec.control(0.004 * i, "servo", None, [0.0, 0.0, 0.0, 0.5])
        rec.close()
    assert rec.failed is not None and "No space left on device" in rec.failed
    assert len([r for r in caplog.records if "recording stopped" in r.getMessage()]) == 1
    events = (folder / "events.jsonl").read_text()
    assert "before the disk filled" in events
