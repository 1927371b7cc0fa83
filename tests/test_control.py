import dataclasses

import numpy as np
import pytest

from offboard.core.config import ConfigError, Fields
from offboard.core.control import (
    THRUST_AXIS,
    Gains,
    IbvsController,
    control_law,
    lemma_3_3_violation,
    sigma_block,
    thrust_force_rate,
    torque_from_tau,
)
from offboard.core.estimate import VehicleState
from offboard.core.features import FeaturesLost, exact_features
from offboard.core.geometry import cross, euler_to_rot
from offboard.core.scenario import load_scenario
from offboard.core.takeoff import HoldGains, PoseHold
from sim_bridge.plant import X4Plant

PAPER_GAINS = {"k1": 0.4, "k2": 6.0, "k3": 3.5, "k4": 2.0, "l2": 1.0, "l3": 1.0, "l4": 1.0, "c1": 1.0, "c2": 1.0,
               "lambda_min": 0.01, "lambda_max": 5.0}


@pytest.fixture(scope="module")
def sc():
    return load_scenario("paper_ideal")


def gains(**over):
    return Gains.from_fields(Fields({**PAPER_GAINS, **over}, "gains"))


def test_paper_gains_pass_lemma_3_3():
    g = gains()
    assert lemma_3_3_violation(g) is None
    for lam in np.linspace(g.lambda_min, g.lambda_max, 50):
        assert np.linalg.eigvalsh(sigma_block(g, lam)).min() > 0


@pytest.mark.parametrize(
    ("over", "pattern"),
    [
        ({"k4": 0.5}, r"gains: Sigma of Lemma 3.3 is not positive definite at lambda\(Q\) = 0.01: smallest eig.* -0.0"),
        ({"k2": 4.0}, r"gains: k2 = 4.0 must exceed lambda_max = 5.0"),
        ({"k3": 0.2}, r"not positive definite at lambda\(Q\) = 5.0.*k3=0.2"),
        ({"k1": -0.4}, r"gains.k1 = -0.4: must be > 0"),
        ({"lambda_max": 0.001}, r"gains.lambda_max = 0.001: must be > 0.01"),
    ],
)
def test_bad_gains_are_refused_with_the_numbers(over, pattern):
    with pytest.raises(ConfigError, match=pattern):
        gains(**over)


def test_endpoint_check_is_exact_for_the_affine_block():
    """Positive definiteness on an interval of lambda is decided by its ends (affine in lambda)."""
    rng = np.random.default_rng(2)
    for _ in range(200):
        g = dataclasses.replace(gains(), k1=rng.uniform(0.1, 2), k3=rng.uniform(0.1, 5), k4=rng.uniform(0.1, 5))
        dense = all(np.linalg.eigvalsh(sigma_block(g, lam)).min() > 0 for lam in np.linspace(0.01, 5.0, 200))
        ends = lemma_3_3_violation(g) is None
        assert dense == ends


def _law_at(sc, xi, rpy, V, W, T, Td):
    r = euler_to_rot(*rpy)
    feats = exact_features(sc.lines, np.asarray(xi, float), r, 0.0)
    return control_law(feats, r, np.asarray(V, float), np.asarray(W, float), T, Td, sc.gains, sc.control_target(),
                       sc.model()), feats, r


def test_solve_of_41_realises_w1_and_w2(sc):
    """Plugging the computed (tau, f) into D(D(F)) gives back the w1, w2 of (42) (across U for w1)."""
    rng = np.random.default_rng(4)
    for _ in range(25):
        W = rng.normal(scale=0.5, size=3)
        T, Td = rng.uniform(4, 8), rng.normal()
        out, feats, _ = _law_at(sc, rng.uniform([-3, -2, -5], [3, 2, -1]), rng.uniform(-0.3, 0.3, 3),
                                rng.normal(scale=0.5, size=3), W, T, Td)
        U, bf, law = feats.U, THRUST_AXIS, out.law
        d2f = -(out.f * bf + 2 * Td * cross(W, bf) + T * cross(out.tau, bf) + T * cross(W, cross(W, bf)))
        w1 = cross(d2f, U) - cross(W, cross(thrust_force_rate(T, Td, W), U))
        w2 = U @ d2f
        assert w2 == pytest.approx(law.w2, rel=1e-9, abs=1e-9)
        proj = np.eye(3) - np.outer(U, U)
        np.testing.assert_allclose(proj @ w1, proj @ law.w1, atol=1e-9 * max(1.0, np.abs(law.w1).max()))


def test_66_structure_of_the_input_map():
    """(66), corrected: f F + T tau x F = (T tau2, -T tau1, f) for F = E3."""
    tau, T, f = np.array([0.3, -0.7, 0.2]), 5.0, 1.5
    np.testing.assert_allclose(f * THRUST_AXIS + T * np.cross(tau, THRUST_AXIS), [T * tau[1], -T * tau[0], f])


def test_torque_from_tau_inverts_37(sc):
    plant = X4Plant(sc.vehicle)
    W, tau = np.array([0.4, -1.0, 0.7]), np.array([0.2, 0.1, -0.3])
    x = np.concatenate((np.zeros(3), np.zeros(3), [1.0, 0, 0, 0], W))
    d = plant.derivative(0.0, x, 6.0, torque_from_tau(tau, W, sc.vehicle.inertia))
    np.testing.assert_allclose(d[10:13], tau, atol=1e-12)


def test_law_is_zero_on_the_goal_trajectory(sc):
    """On xi* + t u, level, V = v_d u, T = m g: every error and every input vanishes."""
    out, _, _ = _law_at(sc, sc.goal_position + np.array([3.0, 0, 0]), (0, 0, 0), [0.5, 0, 0], [0, 0, 0], 6.0, 0.0)
    assert out.law.primary.lyapunov < 1e-20
    np.testing.assert_allclose(out.tau, 0, atol=1e-12)
    assert abs(out.f) < 1e-12


def test_secondary_task_turns_the_nose_back_onto_the_lines(sc):
    # yawed right by 0.2 rad relative to the lines: the yaw demand must be negative (turn left)
    v = [0.5 * np.cos(0.2), -0.5 * np.sin(0.2), 0]
    out, _, _ = _law_at(sc, sc.goal_position, (0, 0, 0.2), v, [0, 0, 0], 6.0, 0)
    assert out.tau[2] < 0
    assert out.law.secondary.sigma2 == pytest.approx(np.sin(0.2))


def test_law_refuses_non_positive_thrust(sc):
    with pytest.raises(ValueError, match="T > 0"):
        _law_at(sc, sc.goal_position, (0, 0, 0), [0, 0, 0], [0, 0, 0], 0.0, 0.0)


def _state(t, rpy=(0, 0, 0), V=(0, 0, 0), W=(0, 0, 0)):
    return VehicleState(t, euler_to_rot(*rpy), np.array(V, float), np.array(W, float))


def test_controller_integrates_the_dynamic_extension_exactly(sc):
    c = IbvsController(sc.gains, sc.control_target(), sc.model())
    feats = exact_features(sc.lines, sc.initial.position, np.eye(3), 0.0)
    out0 = c.update(_state(0.0), feats)
    f0 = out0.f
    feats1 = exact_features(sc.lines, sc.initial.position, np.eye(3), 0.01)
    out1 = c.update(_state(0.01), feats1)
    assert out1.thrust == pytest.approx(6.0 + 0.5 * f0 * 0.01**2)
    assert out1.thrust_rate == pytest.approx(f0 * 0.01)
    with pytest.raises(ValueError, match="backwards"):
        c.update(_state(0.005), feats1)


def test_controller_holds_level_when_features_are_lost(sc):
    c = IbvsController(sc.gains, sc.control_target(), sc.model(), feature_timeout=0.2)
    out = c.update(_state(0.0, rpy=(0.2, 0, 0)), FeaturesLost(0.0, "dark frame"))
    assert out.status == "hold"
    assert out.tau[0] < 0  # rolls back to level
    assert np.all(np.isfinite(out.torque))
    feats = exact_features(sc.lines, sc.initial.position, np.eye(3), 0.1)
    assert c.update(_state(0.1), feats).status == "servo"
    # stale features (older than the timeout) fall back to hold as well
    assert c.update(_state(0.5), FeaturesLost(0.5, "no lines")).status == "hold"


def test_goal_ramp_starts_at_the_first_image_and_ends_at_q_star(sc):
    target = dataclasses.replace(sc.control_target(), ramp_time=2.0)
    c = IbvsController(sc.gains, target, sc.model())
    feats = exact_features(sc.lines, sc.initial.position, np.eye(3), 1.0)
    out = c.update(_state(1.0), feats)
    assert np.linalg.norm(out.law.primary.delta1) < 1e-12  # the goal starts at the seen image
    np.testing.assert_allclose(c.target.goal(3.0), sc.control_target().q_star_world)
    np.testing.assert_allclose(c.target.goal(2.0), 0.5 * (c.target.q_start_world + c.target.q_star_world))


def _numpy_law(feats, R, V, W, T, Td, g, target, p):
    """The law written out here as one numpy expression per equation, independently of control_law's assembly."""
    F, F2, E3 = THRUST_AXIS, np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    m, U = p.mass, feats.U
    force = -T * F + m * p.gravity * (R.T @ E3)
    force_rate = -Td * F - T * np.cross(W, F)
    d1 = R.T @ target.goal(feats.t) - feats.h.sum(axis=0)
    d2 = (m / g.k1) * np.cross(V, U) - d1
    d3 = (m / (g.k1**2 * g.k2)) * np.cross(force, U) + d2
    d4 = (m**2 / (g.k1**2 * g.k2 * (g.k1 * g.k2 + g.k3))) * np.cross(force_rate, U) + d3
    eta2 = m * (U @ V - target.v_d)
    eta3 = force @ U / g.l2 + eta2
    eta4 = U @ force_rate / (g.l2 * (g.l2 + g.l3)) + eta3
    w1 = (g.k1**2 * g.k2 * (g.k1 * g.k2 + g.k3) / m**3) * (
        m * np.cross(W, d3) - g.k1 * g.k2 * d3 - (g.k1 * g.k2 + g.k3 + g.k4) * d4
    )
    w2 = g.l2 * (g.l2 + g.l3) * (g.l2 * eta2 - g.l2 * eta3 - (g.l2 + g.l3 + g.l4) * eta4)
    d2_force = U * w2 + np.cross(U, w1 + np.cross(W, np.cross(force_rate, U)))
    b = -d2_force - 2.0 * Td * np.cross(W, F) - T * np.cross(W, np.cross(W, F))
    sigma1, Y = U - F2, np.cross(F2, F)
    sigma2 = F @ W / g.c1 + Y @ sigma1
    tau_axial = (g.c1 * Y @ np.cross(W, sigma1) - g.c1 * Y @ np.cross(F2, W - F * (F @ W))
                 - g.c1 * (g.c1 * Y @ Y + g.c2) * sigma2)
    tau = np.cross(F, b) / T + tau_axial * F
    return tau, F @ b, w1, w2, (d1, d2, d3, d4, eta2, eta3, eta4), (sigma1, sigma2, Y)


def test_law_matches_the_equations_written_out(sc):
    """control_law gives, to rounding, the values of (11), (18)-(31), (41)-(42), (48)-(57) written out here."""
    rng = np.random.default_rng(7)
    target, model = sc.control_target(), sc.model()
    for _ in range(200):
        V, W = rng.normal(scale=0.5, size=3), rng.normal(scale=0.5, size=3)
        T, Td = rng.uniform(4, 8), rng.normal()
        out, feats, r = _law_at(sc, rng.uniform([-3, -2, -5], [3, 2, -1]), rng.uniform(-0.3, 0.3, 3), V, W, T, Td)
        tau, f, w1, w2, primary, secondary = _numpy_law(feats, r, V, W, T, Td, sc.gains, target, model)
        close = {"rtol": 1e-12, "atol": 1e-12}
        law = out.law
        np.testing.assert_allclose(out.tau, tau, **close)
        np.testing.assert_allclose([out.f, law.w2], [f, w2], **close)
        np.testing.assert_allclose(law.w1, w1, **close)
        e = law.primary
        for got, want in zip((e.delta1, e.delta2, e.delta3, e.delta4, e.eta2, e.eta3, e.eta4), primary):
            np.testing.assert_allclose(got, want, **close)
        s = law.secondary
        for got, want in zip((s.sigma1, s.sigma2, s.Y), secondary):
            np.testing.assert_allclose(got, want, **close)
        for got in (out.tau, out.torque, law.w1, e.delta2, s.sigma1):
            assert type(got) is np.ndarray and got.dtype == np.float64 and got.shape == (3,)
        np.testing.assert_allclose(out.torque, model.inertia @ tau + np.cross(W, model.inertia @ W), **close)


# -- the take-off / hold law's height integral (offboard/core/takeoff.py) ------------------------------


def _hold_flight(hold: PoseHold, thrust_scale: float, duration: float, start_z: float = -4.0,
                 target_z: float = -4.0) -> np.ndarray:
    """A point mass under the pose hold, level, vertical only: the thrust flown is ``thrust_scale`` times the
    hold's (a hover-throttle parameter off by that factor). Returns (times, heights, integrals)."""
    m, g, dt = 0.6, 10.0, 0.004
    z, vz = start_z, 0.0
    out: list[tuple[float, float, float]] = []
    for k in range(int(duration / dt)):
        t = k * dt
        o = hold.update(t, np.array([0.0, 0.0, z]), np.array([0.0, 0.0, vz]), np.eye(3), np.zeros(3),
                        np.array([0.0, 0.0, target_z]), 0.0)
        vz += (g - thrust_scale * o.thrust / m) * dt
        z += vz * dt
        out.append((t, z, hold.integral))
    return np.array(out).T


def test_the_hold_height_integral_takes_up_a_hover_throttle_error() -> None:
    """ArduCopter SITL hovers at 0.365 but reports 0.39: without the integral the hold settles 0.53 m high
    (g (1 - 0.365/0.39) / kp), with ki = 0.4 it reaches the pose within the take-off tolerance (0.25 m) in
    under 10 s and settles on it; the integral then stands for the thrust error."""
    scale = 0.39 / 0.365
    t, z, _ = _hold_flight(PoseHold(0.6, 10.0, np.diag([0.4, 0.4, 0.6]), HoldGains()), scale, 30.0)
    assert z[-1] == pytest.approx(-4.0 - 10.0 * (1.0 - 1.0 / scale) / 1.2, abs=0.005)
    t, z, integral = _hold_flight(PoseHold(0.6, 10.0, np.diag([0.4, 0.4, 0.6]), HoldGains(ki=0.4)), scale, 30.0)
    assert np.all(np.abs(z[t > 10.0] + 4.0) < 0.25) and abs(z[-1] + 4.0) < 0.005
    assert integral[-1] == pytest.approx(10.0 * (1.0 - 1.0 / scale), rel=0.01)  # a = g - T/m: T = m g / scale


def test_the_hold_integral_does_not_wind_up() -> None:
    """Far from the pose (beyond max_error) the integral does not run; near it, a thrust error it cannot take up
    (the vehicle never climbs) leaves it at max_integral; reset() forgets it; ki >= kp kd is refused."""
    hold = PoseHold(0.6, 10.0, np.diag([0.4, 0.4, 0.6]), HoldGains(ki=0.4, max_integral=0.5))
    _, z, integral = _hold_flight(hold, 1.0, 5.0, start_z=0.0, target_z=-40.0)  # climbing far below the pose
    assert np.all(integral == 0.0) and z[-1] < -5.0
    # 0.9 of the thrust needs an integral of g (1 - 1/0.9) = -1.11 m/s^2: it stops at -0.5, the rest is an offset
    _, z, integral = _hold_flight(hold, 0.9, 40.0, start_z=-4.0, target_z=-4.0)
    assert integral.min() == -0.5 and integral[-1] == -0.5
    assert z[-1] == pytest.approx(-4.0 + (10.0 / 0.9 - 10.0 - 0.5) / 1.2, abs=0.01)
    hold.reset()
    assert hold.integral == 0.0
    with pytest.raises(ValueError, match=r"ki = 2\.2: must be >= 0 and < kp kd = 2\.16"):
        HoldGains(ki=2.2)
