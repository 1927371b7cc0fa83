"""`offboard fly --mode rates` (the rates-level law, offboard/core/rates_law.py) on the built-in vehicle with the ideal
inner loop and with the inner loops of real autopilots (configs/presets/px4_like.toml, ardupilot_like.toml: rate lag,
hover-throttle error, rate-change limit, angle boost; docs/sim.md), lockstep, on ephemeral ports, `--estimator
telemetry` (the vehicle's own estimate, as against a real autopilot).

The bars of issue 14 on the last 20 s of a 60 s servo (offboard/analysis/report.py's steady state, from the vehicle's
telemetry): |lateral| <= 5 cm, |height error| <= 5 cm, forward speed within 5 % of v_d, tilt < 30 deg, roll-rate RMS
<= 0.1 rad/s; and a hand-over without a step: the first servo rate setpoint is the take-off hold's last.

px4_like's attitude-estimate bias is not in the sim's MAVLink telemetry yet (sim_bridge/mavlink_sim.py still sends
the true attitude): these flights do not see it.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

SERVO = 60.0
POSITION_BAR = 0.05  # m
SPEED_BAR = 0.05  # of v_d
TILT_BAR = 30.0  # deg
ROLL_RATE_BAR = 0.1  # rad/s RMS


def fly(tmp_path: Path, scenario: str) -> tuple[str, Path]:
    res = subprocess.run(
        [sys.executable, "-m", "offboard.cli", "fly", "--scenario", scenario, "--mode", "rates",
         "--estimator", "telemetry", "--duration", str(SERVO), "--api-port", "0", "--out", str(tmp_path), "--quiet"],
        capture_output=True, text=True, timeout=1200,
    )  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    (run_dir,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    return res.stdout, run_dir


def rate_setpoints(run_dir: Path) -> list[dict[str, Any]]:
    with open(run_dir / "control.csv") as fh:
        return [r for r in csv.DictReader(fh) if r["phase"] in ("takeoff", "hover", "servo")]


@pytest.mark.parametrize(
    "scenario", ["paper_ideal_pixels", "paper_ideal_pixels_px4_like", "paper_ideal_pixels_ardupilot_like"]
)
def test_the_rates_law_meets_the_bars_behind_real_inner_loops(tmp_path: Path, scenario: str) -> None:
    out, run_dir = fly(tmp_path, scenario)
    assert "outcome: completed" in out and "landed and disarmed" in out
    config = json.loads((run_dir / "config.json").read_text())
    assert config["flown"]["controller"]["class"] == "offboard.core.rates_law.RatesController"
    report = json.loads((run_dir / "report.json").read_text())
    servo = report["servo"]
    assert report["servo_duration_s"] == pytest.approx(SERVO, abs=0.01)
    steady = servo["steady_state"]
    assert steady["window_s"][1] - steady["window_s"][0] == pytest.approx(SERVO / 3.0, abs=0.01)  # the last 20 s
    figures = {
        "lateral_max_abs": steady["lateral"]["max_abs"],
        "height_max_abs": steady["height"]["max_abs"],
        "speed_error_max_abs": steady["speed_error"]["max_abs"],
        "tilt_max_deg": steady["tilt_max_deg"],
        "roll_rate_rms": steady["roll_rate"]["rms"],
    }
    v_d = steady["v_d"]
    assert figures["lateral_max_abs"] <= POSITION_BAR, figures
    assert figures["height_max_abs"] <= POSITION_BAR, figures
    assert figures["speed_error_max_abs"] <= SPEED_BAR * v_d, figures
    assert figures["tilt_max_deg"] < TILT_BAR, figures
    assert figures["roll_rate_rms"] <= ROLL_RATE_BAR, figures
    # the hand-over: the first servo rate setpoint continues the hold's (the law's blended in over handover_time)
    rows = rate_setpoints(run_dir)
    k = next(i for i, r in enumerate(rows) if r["phase"] == "servo")
    before, first = rows[k - 1], rows[k]
    jump = max(abs(float(first[f"sp_{i}"]) - float(before[f"sp_{i}"])) for i in range(3))
    assert jump < 0.01, (before, first)
