"""The paper's scenarios with real sensing in the loop: sensors + EKF, and features from rendered pixels."""

import numpy as np
import pytest

from offboard.analysis import drag_steady_speed
from offboard.config import ConfigError
from offboard.scenario import load_scenario
from sim_bridge.inprocess import run_scenario, summarize


def test_paper_perturbed_with_the_ekf_converges():
    sc = load_scenario("paper_perturbed").with_sensing(estimator="ekf")
    r = run_scenario(sc, duration=80.0)
    s = summarize(r)
    assert abs(s["steady_state_lateral_offset_m"]) < 0.05
    assert abs(s["steady_state_height_error_m"]) < 0.05
    v_pred = drag_steady_speed(sc.setpoint.speed, float(sc.perturbations.drag[0]), sc.gains, sc.vehicle.mass)
    assert s["steady_state_mean"]["v_forward"] == pytest.approx(v_pred, rel=0.03)
    assert s["delta1_final"] < 0.05 * s["delta1_initial"]
    assert np.all(np.isfinite(r.log))


def test_continuous_scenarios_refuse_sampled_sensing():
    with pytest.raises(ConfigError, match="continuous"):
        load_scenario("paper_ideal").with_sensing(estimator="ekf")
    with pytest.raises(ConfigError, match="camera_rate_hz"):
        load_scenario("paper_ideal").with_sensing(features="pixels")
