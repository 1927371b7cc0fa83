"""The paper's scenarios with real sensing in the loop: sensors + EKF, and features from rendered pixels."""

import numpy as np
import pytest

from offboard.core.config import ConfigError
from offboard.core.scenario import load_scenario
from offboard.core.steady_state import drag_steady_speed
from sim_bridge.harness.inprocess import run_scenario, summarize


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


@pytest.mark.parametrize("name", ["paper_ideal_pixels", "paper_perturbed_pixels"])
def test_pixel_scenarios_reach_the_exact_feature_final_state(name):
    """Features from rendered 640x480 frames at 30 Hz against exact features, same scenario, same seed.

    Tolerances: final position within 1 cm (ideal) / 3 cm (perturbed), forward speed within 1 %.
    """
    duration = 40.0
    sc = load_scenario(name)
    pixels = summarize(run_scenario(sc, duration=duration))
    exact = summarize(run_scenario(sc.with_sensing(features="exact"), duration=duration))
    tol = 0.01 if "ideal" in name else 0.03
    for axis in ("y", "z"):
        assert pixels["final_state"][axis] == pytest.approx(exact["final_state"][axis], abs=tol)
    assert pixels["steady_state_mean"]["v_forward"] == pytest.approx(exact["steady_state_mean"]["v_forward"], rel=0.01)
    assert pixels["delta1_final"] < 0.05 * pixels["delta1_initial"]
