"""offboard.analysis.report and offboard.analysis.flightplots: on a run folder written by RunRecorder from a
scripted flight whose answers are known in closed form, and on a real app flight (tests/flight_records.py)."""

from __future__ import annotations

import json
import math
import os
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.analysis.flightplots import plot_run
from offboard.analysis.report import flight_report, format_report
from offboard.core.config import Fields
from offboard.core.features import exact_features
from offboard.core.scenario import Target
from offboard.records.reader import load_run
from offboard.records.stamps import ms_to_s
from offboard.records.writer import RunRecorder
from tests.flight_records import CONFIG, app_run
from tests.mavlogdump import read_tlog

TAU, V_D, T_SERVO, T_END, DT = 1.0, 0.3, 2.0, 10.0, 0.02
E0, H0 = 0.5, 0.3  # initial lateral and height errors
LATENCY = 0.003  # s, telemetry -> setpoint in the scripted run
LOST = 3  # vehicle packets "lost" (sequence numbers skipped) at t = 4 s


def trajectory(t: float) -> tuple[np.ndarray, np.ndarray]:
    """Goal line: y = 0, z = -0.6 (CONFIG's target and set point). Errors decay as exp(-(t - 2) / TAU)."""
    s = max(t - T_SERVO, 0.0)
    d = math.exp(-s / TAU)
    x = V_D * (s - TAU * (1.0 - d))
    pos = np.array([x, E0 * d, -0.6 + H0 * d])
    vel = np.array([V_D * (1.0 - d), 0.0, 0.0]) if t >= T_SERVO else np.zeros(3)
    if t >= T_SERVO:
        vel[1], vel[2] = -E0 * d / TAU, -H0 * d / TAU
    return pos, vel


def pack(enc, msg) -> bytes:
    buf = bytes(msg.pack(enc))
    enc.seq = (enc.seq + 1) % 256
    return buf


@pytest.fixture(scope="module")
def scripted(tmp_path_factory):
    folder = tmp_path_factory.mktemp("scripted") / "run"
    veh = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    app = mavlink.MAVLink(None, srcSystem=7, srcComponent=191)
    lines = Target.from_fields(Fields(CONFIG["target"], "target")).lines()
    w0 = time.time() - 100.0
    n = round(T_END / DT)
    with RunRecorder(folder) as rec:
        rec.config(CONFIG)
        for k in range(n + 1):
            t = k * DT
            w = w0 + t
            phase = "takeoff" if t < T_SERVO else "servo"
            if k % 50 == 0:
                mode = 6 << 16 if t >= 1.0 else 3 << 16
                rec.packet(
                    "in", pack(veh, mavlink.MAVLink_heartbeat_message(2, 12, 129 if t >= 1 else 1, mode, 4, 3)), w
                )
            if k == round(4.0 / DT):
                veh.seq = (veh.seq + LOST) % 256
            pos, vel = trajectory(t)
            ms = round(t * 1000)
            rec.packet("in", pack(veh, mavlink.MAVLink_attitude_quaternion_message(ms, 1, 0, 0, 0, 0, 0, 0)), w)
            rec.packet("in", pack(veh, mavlink.MAVLink_local_position_ned_message(ms, *pos, *vel)), w)
            if k % 2 == 0:  # 25 Hz frames
                rec.frame(exact_features(lines, pos, np.eye(3), t), seq=k // 2, t_wall=w + 0.001)
            sp = mavlink.MAVLink_set_attitude_target_message(ms, 1, 1, 128, (1, 0, 0, 0), 0.0, 0.0, 0.0, 0.42)
            rec.packet("out", pack(app, sp), w + LATENCY)
            rec.control(t, phase, None, [0.0, 0.0, 0.0, 0.42])
            if k == round(6.0 / DT):
                rec.event("failsafe", text="test: features lost for 2.1 s", t_wall=w + 0.002)
        rec.event("transition", src="servo", dst="leave", text="done", t_wall=w0 + T_END)
        rec.summary({"outcome": "failsafe", "reason": "test", "final_phase": "done", "servo_time": T_END - T_SERVO})
    return folder


def test_report_figures_match_the_scripted_flight(scripted):
    rep = flight_report(load_run(scripted))
    assert rep["servo_window_s"] == pytest.approx([T_SERVO, T_END])
    sv = rep["servo"]
    # position within 0.1 m: the lateral error E0 exp(-s) is the slower one -> s = ln(E0 / 0.1), on the 50 Hz grid
    expect = math.ceil(TAU * math.log(E0 / 0.1) / DT - 1e-9) * DT
    assert sv["position_convergence_time_s"] == pytest.approx(expect, abs=1e-6)
    # steady state = last third of the servo window; means and RMS of the scripted errors on the same samples
    t = np.arange(0, round(T_END / DT) + 1) * DT
    ss = t[t >= T_SERVO + (T_END - T_SERVO) * 2 / 3 - 1e-9]
    d = np.exp(-(ss - T_SERVO) / TAU)
    st = sv["steady_state"]
    assert st["lateral"]["mean"] == pytest.approx(np.mean(E0 * d), rel=1e-5)
    assert st["lateral"]["rms"] == pytest.approx(np.sqrt(np.mean((E0 * d) ** 2)), rel=1e-5)
    assert st["height"]["mean"] == pytest.approx(np.mean(H0 * d), rel=1e-5)
    assert st["speed_error"]["mean"] == pytest.approx(np.mean(-V_D * d), rel=1e-4)
    assert st["v_d"] == V_D and abs(st["roll_mean_deg"]) < 1e-9
    # |delta1| decays with the errors: it converges to 10 % inside the window, and never to 1 % of a 0.5 m offset
    assert sv["delta1_final"] < 0.1 * sv["delta1_initial"]
    c10 = sv["convergence_time_s"]["10%"]
    assert c10 is not None and 0.0 < c10 < T_END - T_SERVO
    # setpoints at 50 Hz, latency 3 ms, the three lost packets, the failsafe at vehicle time 6 s
    sp = rep["setpoints"]
    assert sp["count"] == round(T_END / DT) + 1 and sp["rate_hz"] == pytest.approx(1 / DT, rel=1e-3)
    assert sp["interval"]["max_ms"] == pytest.approx(DT * 1e3, abs=0.01) and sp["gaps_over_50ms"] == 0
    lat = rep["link"]["latency_state_to_setpoint"]
    assert lat["p50_ms"] == pytest.approx(LATENCY * 1e3, abs=0.01)
    assert rep["link"]["rx_lost"] == LOST and rep["link"]["sequence"]["1/1"]["lost"] == LOST
    (ev,) = rep["failsafe_events"]
    assert ev["event"] == "failsafe" and ev["t"] == pytest.approx(6.0, abs=0.01)
    assert rep["frames"]["count"] == round(T_END / DT) // 2 + 1 and rep["frames"]["lost"] == 0
    # text and JSON
    json.loads(json.dumps(rep))
    text = format_report(rep)
    assert f"lateral offset {np.mean(E0 * d):+.4f} m" in text and "failsafe: test: features lost" in text
    assert "3 lost by sequence" in text


def test_report_of_a_real_app_flight(tmp_path_factory):
    folder, summary = app_run(tmp_path_factory.mktemp("flight"))
    rep = flight_report(load_run(folder))
    assert rep["outcome"]["outcome"] == "completed"
    assert rep["setpoints"]["count"] == summary.setpoints_sent
    assert rep["setpoints"]["rate_hz"] == pytest.approx(summary.control_rate_hz, rel=0.1)
    assert rep["servo_duration_s"] == pytest.approx(2.5, abs=0.1)
    assert rep["link"]["latency_state_to_setpoint"]["p50_ms"] < 20.0 and rep["failsafe_events"] == []
    # the steady-state lateral offset, recomputed from pymavlink's own reading of the tlog (stamps in seconds as
    # the report's window has them: ms * 1e-3 is one ulp off ms_to_s for some, which moves a sample on its edge)
    t0, t1 = rep["servo"]["steady_state"]["window_s"]
    ys = [m.y for _, link, m in read_tlog(folder / "flight.tlog")
          if link == 0 and m.get_type() == "LOCAL_POSITION_NED" and t0 <= ms_to_s(m.time_boot_ms) <= t1]  # fmt: skip
    assert rep["servo"]["steady_state"]["lateral"]["mean"] == pytest.approx(np.mean(ys), rel=1e-6)
    assert rep["servo"]["delta1_final"] < rep["servo"]["delta1_initial"]


def test_plots_of_a_run_folder_and_of_a_damaged_bare_tlog(scripted, tmp_path):
    paths = plot_run(load_run(scripted), tmp_path / "a")
    assert set(paths) == {"flight", "errors", "link"}
    assert all(p.stat().st_size > 20_000 for p in paths.values())
    data = (scripted / "flight.tlog").read_bytes()
    bare = tmp_path / "bare.tlog"
    bare.write_bytes(data[:5000] + b"\x00" * 64 + data[5000 : len(data) // 2])
    run = load_run(bare)
    assert len(run.tlog_stats.bad_spans) >= 1
    paths = plot_run(run, tmp_path / "b")
    assert paths["link"].stat().st_size > 20_000
    rep = flight_report(run)
    assert rep["link"]["tlog"]["bad_spans"] == len(run.tlog_stats.bad_spans) and "servo" not in rep
