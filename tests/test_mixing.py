import numpy as np
import pytest

from offboard.core.mixing import X4Mixer, mixing_matrix, rotor_positions

D, KAPPA = 0.25, 0.01


def test_mixing_matches_lever_arms():
    """(62)-(64) against r_i x F_i for rotors at (+-d, +-d, 0) pushing -T_i E3 (FRD)."""
    rng = np.random.default_rng(1)
    for _ in range(20):
        thrusts = rng.uniform(0, 3, 4)
        torque = sum(np.cross(r, [0, 0, -t]) for r, t in zip(rotor_positions(D), thrusts, strict=True))
        w = mixing_matrix(D, KAPPA) @ thrusts
        assert w[0] == pytest.approx(thrusts.sum())
        np.testing.assert_allclose(w[1:3], torque[:2], atol=1e-12)


def test_yaw_sign_follows_px4_quad_x():
    """fr and rl spin counter-clockwise seen from above: more thrust on them yaws the nose right (+)."""
    w = mixing_matrix(D, KAPPA) @ np.array([1.0, 0.0, 0.0, 1.0])
    assert w[3] > 0


def test_inverse_round_trip():
    mixer = X4Mixer(D, KAPPA)
    rotors = mixer.rotors(6.0, np.array([0.1, -0.2, 0.01]))
    t, g = mixer.wrench(rotors)
    assert t == pytest.approx(6.0)
    np.testing.assert_allclose(g, [0.1, -0.2, 0.01], atol=1e-12)


def test_allocation_unlimited_passes_through_negative_thrusts():
    a = X4Mixer(D, KAPPA).allocate(6.0, np.array([5.0, 0.0, 0.0]))
    assert not a.saturated and a.rotor_thrusts.min() < 0


def test_allocation_within_limits_keeps_thrust_and_torque_direction():
    mixer = X4Mixer(D, KAPPA, 0.0, 3.0)
    demand = np.array([3.0, -1.5, 0.2])
    a = mixer.allocate(6.0, demand)
    assert a.saturated
    assert np.all(a.rotor_thrusts >= 0.0) and np.all(a.rotor_thrusts <= 3.0)
    assert a.thrust == pytest.approx(6.0)
    # roll/pitch scaled together: same direction, smaller magnitude
    ratio = a.torque[:2] / demand[:2]
    assert ratio[0] == pytest.approx(ratio[1]) and 0 < ratio[0] < 1


def test_allocation_feasible_demand_is_exact():
    mixer = X4Mixer(D, KAPPA, 0.0, 3.0)
    a = mixer.allocate(6.0, np.array([0.1, 0.05, 0.005]))
    assert not a.saturated
    np.testing.assert_allclose(a.torque, [0.1, 0.05, 0.005], atol=1e-12)


def test_allocation_clips_impossible_total_thrust():
    a = X4Mixer(D, KAPPA, 0.0, 3.0).allocate(20.0, np.zeros(3))
    np.testing.assert_allclose(a.rotor_thrusts, 3.0)
    a = X4Mixer(D, KAPPA, 0.0, 3.0).allocate(-1.0, np.zeros(3))
    np.testing.assert_allclose(a.rotor_thrusts, 0.0)


@pytest.mark.parametrize(("t_min", "t_max"), [(None, None), (0.0, 3.0), (None, 3.0), (0.5, None)])
def test_allocate_floats_is_allocate(t_min, t_max):
    """The vehicle's float path against the numpy allocation: feasible, saturated and unlimited demands."""
    mixer = X4Mixer(D, KAPPA, t_min, t_max)
    rng = np.random.default_rng(7)
    seen = set()
    for _ in range(300):
        thrust = float(rng.uniform(-2.0, 16.0))
        torque = rng.normal(0.0, [0.4, 0.4, 0.02]) * rng.choice([0.01, 1.0])
        ref = mixer.allocate(thrust, torque)
        rotors, t, g, saturated = mixer.allocate_floats(thrust, tuple(torque.tolist()))
        assert saturated == ref.saturated
        seen.add(saturated)
        np.testing.assert_allclose(rotors, ref.rotor_thrusts, rtol=0.0, atol=1e-12)
        assert t == pytest.approx(ref.thrust, rel=0.0, abs=1e-12)
        np.testing.assert_allclose(g, ref.torque, rtol=0.0, atol=1e-12)
        assert all(type(v) is float for v in (*rotors, t, *g))
    assert seen == ({False} if t_min is None and t_max is None else {False, True})
