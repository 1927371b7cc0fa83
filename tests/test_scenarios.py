"""Section IV reproduced: the three scenarios flown in-process for the paper's 100 s."""

import numpy as np
import pytest

from offboard.core.scenario import load_scenario
from offboard.core.steady_state import drag_steady_pitch, drag_steady_speed
from sim_bridge.harness.inprocess import run_scenario, summarize


@pytest.fixture(scope="module")
def ideal():
    r = run_scenario(load_scenario("paper_ideal"))
    return r, summarize(r)


@pytest.fixture(scope="module")
def perturbed():
    r = run_scenario(load_scenario("paper_perturbed"))
    return r, summarize(r)


@pytest.fixture(scope="module")
def limited():
    r = run_scenario(load_scenario("paper_ideal_limited"))
    return r, summarize(r)


def test_paper_ideal_converges_with_a_monotone_lyapunov_function(ideal):
    r, s = ideal
    assert s["duration_s"] == pytest.approx(100.0)
    assert r.lyapunov_monotone, f"L increased by {r.lyapunov_worst_increase}"
    final = s["final_state"]
    assert abs(final["y"]) < 0.01
    assert abs(final["z"] - (-2.0)) < 0.01
    assert final["vx"] == pytest.approx(0.5, rel=0.01)
    assert abs(final["roll"]) < 1e-3 and abs(final["pitch"]) < 1e-3 and abs(final["yaw"]) < 1e-3
    assert s["convergence_time_s"] is not None and s["convergence_time_s"] < 80
    # the paper's gains ask for negative rotor thrusts in the first second (no limits in this scenario)
    assert s["rotor_thrust_min_N"] < 0


def test_paper_perturbed_steady_state_matches_the_drag_analysis(perturbed):
    r, s = perturbed
    sc = r.scenario
    drag_x = float(sc.perturbations.drag[0])
    v_pred = drag_steady_speed(sc.setpoint.speed, drag_x, sc.gains, sc.vehicle.mass)
    v_sim = s["steady_state_mean"]["v_forward"]
    assert v_sim == pytest.approx(v_pred, rel=0.01)
    pitch_pred = drag_steady_pitch(v_pred, drag_x, sc.vehicle.mass, sc.vehicle.gravity)
    assert s["steady_state_mean"]["pitch"] == pytest.approx(pitch_pred, rel=0.1)
    assert abs(s["steady_state_lateral_offset_m"]) < 0.05
    assert abs(s["steady_state_height_error_m"]) < 0.05
    assert not r.lyapunov_monotone  # noise and sampling do perturb L; the test would catch a silent ideal run


def test_paper_ideal_limited_converges_inside_the_rotor_limits(limited):
    r, s = limited
    lo, hi = r.scenario.vehicle.rotor_thrust_min, r.scenario.vehicle.rotor_thrust_max
    assert r.rotors_within_limits
    assert lo <= s["rotor_thrust_min_N"] and s["rotor_thrust_max_N"] <= hi
    assert np.all(r.log[:, -5:-1] >= lo) and np.all(r.log[:, -5:-1] <= hi)
    final = s["final_state"]
    assert abs(final["y"]) < 0.01 and abs(final["z"] + 2.0) < 0.01
    assert final["vx"] == pytest.approx(0.5, rel=0.01)


def test_drag_analysis_limits():
    from offboard.core.control import Gains

    g = Gains(0.4, 6, 3.5, 2, 1, 1, 1, 1, 1, 0.01, 5)
    assert drag_steady_speed(0.5, 0.0, g, 0.6) == 0.5
    v = drag_steady_speed(0.5, 0.3, g, 0.6)
    a = 0.3 * 4 / (0.6 * 3)
    assert 0.5 - v == pytest.approx(a * v * v)
