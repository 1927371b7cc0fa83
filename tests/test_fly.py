"""`offboard fly`, the README's main job, end to end: the simulator process, the app over UDP loopback,
features from the sim's rendered camera, the EKF on the sim's sensor models, lockstep. Each flight is
compared with the in-process closed loop of the same scenario at the same servo time, on exact features
and with the same estimator: the EKF on the same sensor models (other noise draws). Against the true
state the EKF alone moves the ideal scenario's height by about 3 cm at 30 s, in process as over MAVLink:
its velocity error (a few mm/s, e.g. a mean of -4 mm/s vertical over 5-15 s, from the 5 cm/s velocity
sensor noise) is integrated by the slow image loop. Compared with the truth, the test would measure the
estimator, not the MAVLink path.

Tolerances (30 s of servo): torque mode is the paper-exact input, so the MAVLink flight must land within
2 cm of the in-process position and 10 % of its |delta1|; rates mode adds the vehicle's inner rate loop
(a first-order lag the law does not model; it also rejects the perturbed scenario's torque surge, which
the law meets in torque mode), so 5 cm, 20 % and 5 % on the forward speed (3 % in torque mode). With a
camera latency (paper_ideal_pixels_latency) the reference's features come as late.
"""

import csv
import json
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from offboard.core.scenario import load_scenario
from sim_bridge.harness.inprocess import ExactFeatures, run_scenario

SERVO = 30.0


def fly(tmp_path, scenario, mode):
    res = subprocess.run(
        [sys.executable, "-m", "offboard.cli", "fly", "--scenario", scenario, "--mode", mode,
         "--duration", str(SERVO), "--api-port", "0", "--out", str(tmp_path), "--quiet"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    (run_dir,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    return res.stdout, run_dir


def servo_rows(run_dir):
    with open(run_dir / "control.csv") as fh:
        return [r for r in csv.DictReader(fh) if r["phase"] == "servo"]


@pytest.mark.parametrize(
    ("scenario", "mode", "pos_tol", "d1_rel", "v_rel"),
    [
        ("paper_ideal_pixels", "torque", 0.02, 0.10, 0.03),
        ("paper_perturbed_pixels", "torque", 0.02, 0.10, 0.03),
        ("paper_ideal_pixels", "rates", 0.05, 0.20, 0.05),
        ("paper_perturbed_pixels", "rates", 0.05, 0.20, 0.05),
        ("paper_ideal_pixels_latency", "rates", 0.05, 0.20, 0.05),
    ],
)
def test_fly_matches_the_in_process_closed_loop(tmp_path, scenario, mode, pos_tol, d1_rel, v_rel):
    out, run_dir = fly(tmp_path, scenario, mode)
    assert "outcome: completed" in out and "landed and disarmed" in out
    for name in ("flight.tlog", "control.csv", "frames.csv", "features.jsonl", "events.jsonl", "config.json",
                 "report.json", "flight.png", "errors.png", "link.png"):
        assert (run_dir / name).stat().st_size > 0, name
    rows = servo_rows(run_dir)
    servo_time = float(rows[-1]["t"]) - float(rows[0]["t"])
    # the mission leaves servo SERVO s of vehicle time after it began (in lockstep at that very marker: the
    # last servo setpoint answers the marker one 4 ms step before)
    assert SERVO - 0.005 <= servo_time < SERVO + 1.0
    assert len(rows) == pytest.approx(servo_time * 250, rel=0.01)  # one setpoint per 4 ms lockstep step

    sc = load_scenario(scenario)
    # exact features, delivered after the camera's exposure latency as over MAVLink (the runner applies it)
    latency = SimpleNamespace(exposure_latency_s=sc.raw["camera"].get("exposure_latency_s", 0.0))
    exact = SimpleNamespace(measure=ExactFeatures(sc.lines).measure, camera=latency)
    reference = run_scenario(sc.with_sensing(features="exact", estimator="ekf"), duration=servo_time,
                             features=exact)
    last = rows[-1]
    assert float(last["y"]) == pytest.approx(reference.column("y")[-1], abs=pos_tol)
    assert float(last["z"]) == pytest.approx(reference.column("z")[-1], abs=pos_tol)
    assert float(last["delta1_norm"]) == pytest.approx(reference.column("delta1_norm")[-1], rel=d1_rel)

    report = json.loads((run_dir / "report.json").read_text())
    v_ref = float(np.mean(reference.column("v_forward")[-250:]))  # last 5 s of the 50 Hz log
    assert report["servo"]["steady_state"]["v_forward_mean"] == pytest.approx(v_ref, rel=v_rel)
    frames = report["frames"]
    assert frames["count"] > 25 * SERVO


def test_fly_in_real_time_holds_the_lines(tmp_path):
    """Speed 1 (wall clock, no lockstep): 20 s of servo from the paper's start pose holds the lines."""
    res = subprocess.run(
        [sys.executable, "-m", "offboard.cli", "fly", "--speed", "1", "--duration", "20", "--api-port", "0",
         "--out", str(tmp_path), "--quiet"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    (run_dir,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    report = json.loads((run_dir / "report.json").read_text())
    servo = report["servo"]
    assert servo["delta1_final"] < 0.15 * servo["delta1_initial"]
    steady = servo["steady_state"]
    assert abs(steady["lateral"]["mean"]) < 0.05 and steady["lateral"]["max_abs"] < 0.15
    assert steady["v_forward_mean"] == pytest.approx(0.5, abs=0.03)
    assert report["setpoints"]["rate_hz"] > 200  # the 250 Hz control loop kept up in real time
