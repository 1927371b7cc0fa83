"""`offboard fly`, the README's main job, end to end: the simulator process, the app over UDP loopback,
features from the sim's rendered camera, the EKF on the sim's sensor models, lockstep. Each flight is
compared with the in-process closed loop of the same scenario at the same servo time, on exact features
and with the same estimator: the EKF on the same sensor models (other noise draws). Against the true
state the EKF alone moves the ideal scenario's height by about 3 cm at 30 s, in process as over MAVLink:
its velocity error (a few mm/s, e.g. a mean of -4 mm/s vertical over 5-15 s, from the 5 cm/s velocity
sensor noise) is integrated by the slow image loop. Compared with the truth, the test would measure the
estimator, not the MAVLink path.

Rates mode flies the rates-level law (offboard/core/rates_law.py, the default of `--mode rates`, `[app] law =
"auto"`), so its reference is that law in process behind a first-order rate loop of the built-in vehicle's time
constant (1 / SIM_RATE_RP_P = 0.05 s; sim_bridge/harness/rate_loop.py), on exact features and the true state:
these flights use `--estimator telemetry` (the sim's ideal sensors), as the harness has no EKF.

Tolerances (30 s of servo): torque mode is the paper-exact input, so the MAVLink flight must land within
2 cm of the in-process position and 10 % of its |delta1|; rates mode adds the vehicle's inner rate loop
(the PI of the built-in vehicle, not exactly the reference's first-order lag; it also rejects the perturbed
scenario's torque surge) and the take-off hold's hand-over, so 5 cm, 20 % and 5 % on the forward speed (3 % in
torque mode). With a camera latency (paper_ideal_pixels_latency) the torque reference's features come as late;
the rates reference has none (within the same tolerances).
"""

import csv
import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from offboard.app.settings import AppSettings
from offboard.core.config import ConfigError
from offboard.core.control import IbvsController
from offboard.core.rates_law import RatesController, rates_gains
from offboard.core.scenario import load_scenario
from sim_bridge.harness.inprocess import ExactFeatures, run_scenario
from sim_bridge.harness.rate_loop import RateLoop
from sim_bridge.harness.rate_loop import fly as fly_in_process

SERVO = 30.0
SIM_RATE_TIME_CONSTANT = 0.05  # s: 1 / SIM_RATE_RP_P of the built-in vehicle (configs/sim.toml)


def fly(tmp_path, scenario, mode, *extra):
    res = subprocess.run(
        [sys.executable, "-m", "offboard.cli", "fly", "--scenario", scenario, "--mode", mode,
         "--duration", str(SERVO), "--api-port", "0", "--out", str(tmp_path), "--quiet", *extra],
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
    out, run_dir = fly(tmp_path, scenario, mode, *(("--estimator", "telemetry") if mode == "rates" else ()))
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
    flown = json.loads((run_dir / "config.json").read_text())["flown"]["controller"]["class"]
    last = rows[-1]
    report = json.loads((run_dir / "report.json").read_text())
    if mode == "rates":
        assert flown == "offboard.core.rates_law.RatesController"
        ref = fly_in_process(sc, RateLoop(SIM_RATE_TIME_CONSTANT), "rates", servo_time, gains=rates_gains(sc))
        assert ref.diverged_at is None
        y_ref, z_ref = ref.position[-1, 1], ref.position[-1, 2]
        v_ref = float(np.mean(ref.velocity[-1250:] @ sc.target.direction))  # last 5 s at 250 Hz
    else:
        assert flown == "offboard.core.control.IbvsController"
        # exact features, delivered after the camera's exposure latency as over MAVLink (the runner applies it)
        latency = SimpleNamespace(exposure_latency_s=sc.raw["camera"].get("exposure_latency_s", 0.0))
        exact = SimpleNamespace(measure=ExactFeatures(sc.lines).measure, camera=latency)
        reference = run_scenario(sc.with_sensing(features="exact", estimator="ekf"), duration=servo_time,
                                 features=exact)
        y_ref, z_ref = reference.column("y")[-1], reference.column("z")[-1]
        assert float(last["delta1_norm"]) == pytest.approx(reference.column("delta1_norm")[-1], rel=d1_rel)
        v_ref = float(np.mean(reference.column("v_forward")[-250:]))  # last 5 s of the 50 Hz log
    assert float(last["y"]) == pytest.approx(y_ref, abs=pos_tol)
    assert float(last["z"]) == pytest.approx(z_ref, abs=pos_tol)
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


def test_the_servo_law_follows_the_output_unless_the_config_names_one(tmp_path: Path) -> None:
    """`[app] law` (configs/link.toml): "auto" flies the rates-level law for `--mode rates` (what real autopilots
    take) and the torque law for `--mode torque`; "torque" keeps the torque law with rates output (through
    T_lead); "rates" with torque output is refused, naming the field."""
    from offboard.cli.fly import _controller, app_settings

    sc = load_scenario("paper_ideal_pixels")

    def settings(mode: str, **app: str) -> AppSettings:
        return app_settings(sc, "udpin:127.0.0.1:14540", mode, "lockstep", 10.0, tmp_path, **app)

    rates = settings("rates")
    assert rates.law == "auto" and rates.controller_law == "rates" and rates.handover_time == 1.0
    ctl = _controller(sc, rates)
    assert isinstance(ctl, RatesController) and ctl.gains == rates_gains(sc)
    assert not ctl.gains.integrating  # the paper's scenario: no integral action
    assert isinstance(_controller(sc, settings("torque")), IbvsController)
    assert isinstance(_controller(sc, settings("rates", law="torque")), IbvsController)
    with pytest.raises(ConfigError, match=r"app\.law = 'rates' with output 'torque'"):
        settings("torque", law="rates")
    presets = [load_scenario(f"paper_ideal_pixels_{p}") for p in ("px4_like", "ardupilot_like")]
    assert all(rates_gains(p).integrating for p in presets)  # on where the vehicle's hover throttle is off
