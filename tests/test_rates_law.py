"""The rates-level law (offboard/core/rates_law.py, docs/paper-notes.md note 12).

Derivatives along the closed loop with the rates realised exactly, from random states: the world rate of
F is the law's demand, dL3/dt = -X'Sigma_3 X/m <= 0, and the yaw task's (54) with sigma2 = 0. The
linearised margin behind a first-order rate loop, formula against eigenvalues. Closed loop in-process
(sim_bridge/harness/rate_loop.py): the paper's scenario behind a first-order rate loop with ArduPilot's
19.2 rad/s^2 rate-change limit converges at tau_r = 0.05, 0.1, 0.2 s; the torque law converted through
T_lead diverges at 0.2 s.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator

import numpy as np
import pytest

from offboard.core.config import ConfigError, Fields
from offboard.core.control import THRUST_AXIS, YAW_REFERENCE, ControllerOutput, Y, thrust_force
from offboard.core.estimate import VehicleState
from offboard.core.features import FeaturesLost, exact_features, interaction_q
from offboard.core.features import delta1 as image_error
from offboard.core.geometry import cross, euler_to_quat, projector, quat_multiply, quat_to_rot, rotvec_to_quat, skew
from offboard.core.rates_law import (
    RatesController,
    RatesGains,
    RatesIntegral,
    RatesTerms,
    forward_channel_polynomial,
    handover_integral,
    image_channel_polynomial,
    image_integral_bound,
    rate_loop_margin,
    rates_errors,
    rates_gains,
    rates_law,
    sigma3_matrix,
)
from offboard.core.scenario import Scenario, load_scenario
from offboard.core.setpoints import SetpointConfig
from sim_bridge.harness.rate_loop import RateLoop, RateLoopVehicle, closed_loop_jacobian, fly, stability_margin
from sim_bridge.plant import X4Plant

DT = 1e-3
N = 300
ARDUPILOT_ACCEL_MAX = 19.2  # rad/s^2, ATC_ACCEL_R/P_MAX = 110000 cdeg/s^2


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return load_scenario("paper_ideal")


@pytest.fixture(scope="module")
def gains(scenario: Scenario) -> RatesGains:
    return rates_gains(scenario)


# -- config ------------------------------------------------------------------------------------------


def _table(**over: float) -> dict[str, float]:
    t = {"k1": 0.4, "k2": 3.0, "k3": 2.0, "l2": 1.0, "l3": 1.0, "c1": 1.0, "lambda_min": 0.01, "lambda_max": 2.5}
    t.update(over)
    return t


def test_rates_gains_are_validated_with_the_field_named() -> None:
    expected = RatesGains(0.4, 3.0, 2.0, 1.0, 1.0, 1.0, 0.01, 2.5)
    assert RatesGains.from_fields(Fields(_table(), "rates_gains"), 0.6) == expected
    with pytest.raises(ConfigError, match=r"rates_gains\.k1 = -0\.4: must be > 0"):
        RatesGains.from_fields(Fields(_table(k1=-0.4), "rates_gains"), 0.6)
    with pytest.raises(ConfigError, match=r"k2 = 2\.0 must exceed lambda_max = 2\.5"):
        RatesGains.from_fields(Fields(_table(k2=2.0), "rates_gains"), 0.6)
    with pytest.raises(ConfigError, match=r"Sigma_3 is not positive definite at lambda\(Q\) = 2\.5"):
        RatesGains.from_fields(Fields(_table(k3=1.0), "rates_gains"), 0.6)
    with pytest.raises(ConfigError, match="unknown field"):
        RatesGains.from_fields(Fields(_table(k4=2.0), "rates_gains"), 0.6)


# -- derivatives along the closed loop with the rates realised ----------------------------------------


def _random_states(count: int, seed: int) -> Iterator[np.ndarray]:
    rng = np.random.default_rng(seed)
    for _ in range(count):
        position = np.array([rng.uniform(-5, 5), rng.uniform(-3, 3), rng.uniform(-5, -1.5)])
        q = euler_to_quat(*np.radians(rng.uniform([-20, -20, -30], [20, 20, 30])))
        velocity = rng.uniform(-1, 1, 3)
        yield np.concatenate((position, velocity, q, [rng.uniform(4.0, 8.0)]))


def _closed_loop(sc: Scenario, gains: RatesGains, x0: np.ndarray) -> tuple[np.ndarray, list[ControllerOutput]]:
    """RK4 on (xi, V, q, T) with Omega = the law's rates and dT/dt = the law's thrust rate."""
    plant, target, model = X4Plant(sc.vehicle), sc.control_target(), sc.model()

    def law(t: float, x: np.ndarray) -> ControllerOutput:
        r = quat_to_rot(x[6:10])
        return rates_law(exact_features(sc.lines, x[0:3], r, t), r, x[3:6], x[10], gains, target, model)

    def deriv(t: float, x: np.ndarray) -> np.ndarray:
        out = law(t, x)
        d = plant.derivative(t, np.concatenate((x[:10], _rates(out))), x[10], np.zeros(3))
        return np.concatenate((d[:10], [out.thrust_rate]))

    xs, outs = [], []
    x = x0.copy()
    for k in range(N):
        t = k * DT
        xs.append(x.copy())
        outs.append(law(t, x))
        k1 = deriv(t, x)
        k2 = deriv(t + DT / 2, x + DT / 2 * k1)
        k3 = deriv(t + DT / 2, x + DT / 2 * k2)
        k4 = deriv(t + DT, x + DT * k3)
        x = x + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        x[6:10] /= np.linalg.norm(x[6:10])
    return np.array(xs), outs


def _terms(out: ControllerOutput) -> RatesTerms:
    assert isinstance(out.law, RatesTerms), f"the rates law did not run: {out.status}"
    return out.law


def _rates(out: ControllerOutput) -> np.ndarray:
    assert out.rates is not None, "the rates law and its hold give body rates"
    return out.rates


def _fd(values: object) -> np.ndarray:
    v = np.asarray(values)
    return (v[2:] - v[:-2]) / (2 * DT)


def _assert_matches(fd: np.ndarray, predicted: object, rtol: float = 2e-4) -> None:
    pred = np.asarray(predicted)[1:-1]
    scale = max(float(np.max(np.abs(pred))), 1e-9)
    err = float(np.max(np.abs(fd - pred)))
    assert err <= rtol * scale, f"finite difference differs by {err:.3e} (scale {scale:.3e})"


@pytest.mark.parametrize("seed", range(6))
def test_realised_rates_give_the_demanded_force_rate_and_lyapunov_decrease(
    scenario: Scenario, gains: RatesGains, seed: int
) -> None:
    model = scenario.model()
    for x0 in _random_states(2, seed):
        xs, rates_out = _closed_loop(scenario, gains, x0)
        outs = [_terms(o) for o in rates_out]
        rots = [quat_to_rot(x[6:10]) for x in xs]
        # the world-frame force R F moves at R D(F)^v (note 12): the solve for (dT/dt, Omega) is exact
        force_world = [r @ thrust_force(x[10], r, model) for r, x in zip(rots, xs, strict=True)]
        _assert_matches(_fd(force_world), [r @ o.force_rate for r, o in zip(rots, outs, strict=True)])
        # dL3/dt = -X' Sigma_3 X / m <= 0 with the rates as inputs (note 12)
        lyap = [o.primary.lyapunov for o in outs]
        pred = []
        for x, r, o in zip(xs, rots, outs, strict=True):
            q_mat = interaction_q(scenario.lines, x[0:3], r)
            e = o.primary.stacked()
            pred.append(-(e @ sigma3_matrix(gains, q_mat, model.mass) @ e) / model.mass)
        fd = _fd(lyap)
        _assert_matches(fd, pred)
        assert max(pred) < 0.0 and float(fd.max()) < 0.0
        # the yaw task, (54) with sigma2 = 0: F^T Omega = -c1 Y' sigma1 and
        # dW1/dt = sigma1' sk(F2) pi_F Omega - c1 (Y' sigma1)^2
        w1 = [0.5 * o.sigma1 @ o.sigma1 for o in outs]
        w1_pred = [
            o.sigma1 @ skew(YAW_REFERENCE) @ projector(THRUST_AXIS) @ out.rates - gains.c1 * (Y @ o.sigma1) ** 2
            for o, out in zip(outs, rates_out, strict=True)
        ]
        _assert_matches(_fd(w1), w1_pred)
        for o, out in zip(outs, rates_out, strict=True):
            assert out.rates @ THRUST_AXIS == pytest.approx(-gains.c1 * (Y @ o.sigma1), abs=1e-12)


def test_the_rates_solve_the_force_rate_of_note_3(scenario: Scenario, gains: RatesGains) -> None:
    """D(F) = -dT/dt F - T Omega x F at the law's (dT/dt, Omega) is the demand, whatever the state."""
    model = scenario.model()
    for x in _random_states(20, 99):
        r = quat_to_rot(x[6:10])
        out = rates_law(exact_features(scenario.lines, x[0:3], r, 0.0), r, x[3:6], x[10], gains,
                        scenario.control_target(), model)  # fmt: skip
        realised = -out.thrust_rate * THRUST_AXIS - x[10] * cross(_rates(out), THRUST_AXIS)
        terms = _terms(out)
        np.testing.assert_allclose(realised, terms.force_rate, atol=1e-12)
        # the demand's structure: across U it is -k1^2 k2 (k1 k2 + k3)/m^2 U x delta3, along U -l2 (l2 + l3) eta3
        U = exact_features(scenario.lines, x[0:3], r, 0.0).U
        e = terms.primary
        np.testing.assert_allclose(cross(terms.force_rate, U), -gains.force_rate_gain / model.mass**2 * e.delta3,
                                   atol=1e-10)  # fmt: skip
        assert U @ terms.force_rate == pytest.approx(-gains.l2 * (gains.l2 + gains.l3) * e.eta3)


# -- the linearised margin behind a first-order rate loop --------------------------------------------


def test_rate_loop_margin_formula_matches_the_eigenvalues(scenario: Scenario, gains: RatesGains) -> None:
    """Note 12: the lateral channel (lambda = 2 h^2 / rho^3 at the goal) loses stability first, at
    tau_r = (m/k2)(1/k1 - lambda/(k1 k2 + k3)): 0.455 s with the configured gains, 0.238 s with the paper's."""
    m = scenario.model().mass
    h, r = 2.0, 2.0
    rho = np.hypot(h, r / 2)
    lam_lateral = 2 * h**2 / rho**3  # note 7
    paper = RatesGains(0.4, 6.0, 3.5, 1.0, 1.0, 1.0, 0.01, 5.0)
    for g, stated in ((gains, 0.455), (paper, 0.238)):
        formula = rate_loop_margin(g, lam_lateral, m)
        assert formula == pytest.approx(stated, abs=5e-4)
        assert stability_margin(scenario, g) == pytest.approx(formula, abs=5e-4)
    for tau in (0.05, 0.1, 0.2):
        assert np.linalg.eigvals(closed_loop_jacobian(scenario, gains, tau)).real.max() < -0.1
    assert np.linalg.eigvals(closed_loop_jacobian(scenario, paper, 0.25)).real.max() > 0.0


# -- closed loop behind the rate loop ----------------------------------------------------------------

SETTLE_BY = 50.0  # s: lateral and height within 5 cm, forward speed within 5 % of v_d from then on


@pytest.mark.parametrize("tau_r", [0.05, 0.1, 0.2])
def test_paper_scenario_converges_behind_a_slew_limited_rate_loop(
    scenario: Scenario, gains: RatesGains, tau_r: float
) -> None:
    run = fly(scenario, RateLoop(tau_r, ARDUPILOT_ACCEL_MAX), "rates", 60.0, gains=gains)
    assert run.diverged_at is None
    settled = run.settling_time(0.05, 0.05 * scenario.setpoint.speed)
    assert settled is not None and settled <= SETTLE_BY, f"settled at {settled}"
    # the commanded angular acceleration stays well inside the rate-change limit once servoing has started
    # (the first setpoint is a step from the hover's zero rates, taken by the limiter: 0.72 rad/s)
    assert run.commanded_accel(after=0.0) <= 15.0
    assert np.abs(run.rates_sp[0]).max() < 0.8


@pytest.mark.parametrize("lead", [0.05, 0.2])
def test_torque_law_through_t_lead_diverges_behind_a_slow_rate_loop(scenario: Scenario, lead: float) -> None:
    """Today's conversion Omega_sp = Omega + tau T_lead (setpoints.rates_setpoint), with the built-in
    sim's lead time and with one matched to the loop, leaves the region at tau_r = 0.2 s."""
    cfg = SetpointConfig(rate_lead_time=np.array([lead, lead, 0.2]))
    run = fly(scenario, RateLoop(0.2, ARDUPILOT_ACCEL_MAX), "torque_lead", 30.0, lead=cfg)
    assert run.diverged_at is not None and run.diverged_at < 10.0


def test_torque_law_through_t_lead_flies_a_fast_loop(scenario: Scenario) -> None:
    """The comparison is fair: the same conversion converges at tau_r = 0.05 s with T_lead = 0.05 s and no limit."""
    run = fly(scenario, RateLoop(0.05), "torque_lead", 60.0, lead=SetpointConfig())
    assert run.diverged_at is None
    assert abs(run.lateral_error[-1]) < 0.05 and abs(run.height_error[-1]) < 0.05


# -- sampled controller ------------------------------------------------------------------------------


def test_controller_integrates_thrust_and_holds_level_when_features_are_lost(
    scenario: Scenario, gains: RatesGains
) -> None:
    model = scenario.model()
    ctl = RatesController(gains, scenario.control_target(), model)
    s = scenario.initial
    state = VehicleState(0.0, s.rotation, s.velocity, s.omega)
    out = ctl.update(state, exact_features(scenario.lines, s.position, s.rotation, 0.0))
    assert out.status == "servo"
    later = ctl.update(VehicleState(0.01, s.rotation, s.velocity, s.omega), None)
    assert later.thrust == pytest.approx(out.thrust + 0.01 * out.thrust_rate)
    tilted = quat_to_rot(euler_to_quat(0.1, 0.0, 0.0))
    lost = ctl.update(VehicleState(1.0, tilted, s.velocity, s.omega), FeaturesLost(1.0, "dark"))
    assert lost.status == "hold" and lost.law is None
    assert _rates(lost)[0] < 0.0  # rolled right: roll back left
    with pytest.raises(ValueError, match="time went backwards"):
        ctl.update(VehicleState(0.5, s.rotation, s.velocity, s.omega), None)


# -- integral action (note 12, "Integral action") ------------------------------------------------------

INTEGRAL = {"ki_image": 0.02, "ki_speed": 0.2, "integral_force_max": 1.5, "integral_band": 0.05}
LAM_LATERAL = 2 * 2.0**2 / np.hypot(2.0, 1.0) ** 3  # note 7, at the goal (h = 2 m, r = 2 m)
LAM_HEIGHT = 2.0**2 / (2 * np.hypot(2.0, 1.0) ** 3)


def test_integral_gains_are_validated_with_the_field_named() -> None:
    g = RatesGains.from_fields(Fields(_table(**INTEGRAL), "rates_gains"), 0.6)
    assert (g.ki_image, g.ki_speed, g.integral_force_max, g.integral_band) == (0.02, 0.2, 1.5, 0.05)
    assert g.integrating
    assert not RatesGains.from_fields(Fields(_table(), "rates_gains"), 0.6).integrating  # off by default
    bound = image_integral_bound(g, 2.5, 0.6)
    assert bound == pytest.approx(1.375)  # (a b - c) / a^2 at lambda_max, m = 0.6
    with pytest.raises(ConfigError, match=r"rates_gains\.ki_image = 1\.4: must be < 1\.375"):
        RatesGains.from_fields(Fields(_table(**{**INTEGRAL, "ki_image": 1.4}), "rates_gains"), 0.6)
    with pytest.raises(ConfigError, match=r"rates_gains\.ki_speed = 2\.0: must be < l2 \+ l3 = 2"):
        RatesGains.from_fields(Fields(_table(**{**INTEGRAL, "ki_speed": 2.0}), "rates_gains"), 0.6)
    with pytest.raises(ConfigError, match=r"rates_gains\.integral_force_max = 0\.0: must be > 0"):
        RatesGains.from_fields(Fields(_table(ki_image=0.1), "rates_gains"), 0.6)
    with pytest.raises(ConfigError, match=r"rates_gains\.integral_band = 0\.0: must be > 0"):
        RatesGains.from_fields(Fields(_table(ki_image=0.1, integral_force_max=1.0), "rates_gains"), 0.6)


def _integral_jacobian(sc: Scenario, gains: RatesGains, tau_r: float, eps: float = 1e-6) -> np.ndarray:
    """The Jacobian of the continuous closed loop with integral action behind a first-order rate loop, about
    steady flight at the goal: the state of rate_loop.closed_loop_jacobian and the integrals across the lines
    (world y, z) and along them (speed)."""
    model, target, plant = sc.model(), sc.control_target(), X4Plant(sc.vehicle, sc.perturbations)
    across, down = sc.target.across, np.array([0.0, 0.0, 1.0])
    q0 = np.array([1.0, 0.0, 0.0, 0.0])  # level, nose along the lines (world x)
    x0 = np.concatenate(([0.0, 0.0], [sc.setpoint.speed, 0.0, 0.0], np.zeros(6), [model.mass * model.gravity],
                         np.zeros(3)))  # fmt: skip

    def field(x: np.ndarray) -> np.ndarray:
        position = sc.goal_position + x[0] * across + x[1] * down
        q = quat_multiply(q0, rotvec_to_quat(x[5:8]))
        r = quat_to_rot(q)
        v, w, thrust = x[2:5], x[8:11], float(x[11])
        integral = RatesIntegral(np.array([0.0, x[12], x[13]]), float(x[14]))
        feats = exact_features(sc.lines, position, r, 0.0)
        out = rates_law(feats, r, v, thrust, gains, target, model, integral)
        assert out.rates is not None
        accel = (out.rates - w) / tau_r
        torque = model.inertia @ accel + np.cross(w, model.inertia @ w)
        d = plant.derivative(0.0, np.concatenate((position, v, q, w)), thrust, torque)
        d1 = r @ image_error(r.T @ target.goal(0.0), feats.h)
        eta2 = model.mass * (float(feats.U @ v) - target.v_d)
        return np.concatenate(([d[0:3] @ across, d[2]], d[3:6], w, d[10:13], [out.thrust_rate],
                               gains.ki_image * d1[1:], [gains.ki_speed * eta2]))  # fmt: skip

    n = x0.size
    jac = np.zeros((n, n))
    for i in range(n):
        dx = np.zeros(n)
        dx[i] = eps
        jac[:, i] = (field(x0 + dx) - field(x0 - dx)) / (2.0 * eps)
    return jac


@pytest.mark.parametrize("tau_r", [0.1, 0.2])
def test_integral_channel_polynomials_match_the_eigenvalues(scenario: Scenario, tau_r: float) -> None:
    """Note 12: with integral action the linearised loop at the goal splits into the lateral channel
    tau_r s^5 + s^4 + a s^3 + b s^2 + c s + c ki, the height channel (the same without tau_r, lambda of the
    height), the forward channel tau_r s^4 + s^3 + (l2 + l3) s^2 + l2 (l2 + l3)(s + ki_speed) and the yaw
    channel tau_r s^2 + s + c1: their roots are the Jacobian's eigenvalues, all in the left half-plane."""
    gains = RatesGains.from_fields(Fields(_table(**INTEGRAL), "rates_gains"), 0.6)
    m = scenario.model().mass
    eig = np.linalg.eigvals(_integral_jacobian(scenario, gains, tau_r))
    roots = np.concatenate((
        np.roots(image_channel_polynomial(gains, LAM_LATERAL, m, tau_r)),
        np.roots(image_channel_polynomial(gains, LAM_HEIGHT, m, 0.0)),
        np.roots(forward_channel_polynomial(gains, tau_r)),
        np.roots([tau_r, 1.0, gains.c1]),
    ))  # fmt: skip
    assert eig.size == roots.size == 15
    for z in roots:  # each root of the channels is an eigenvalue (to the finite differences' accuracy)
        assert np.min(np.abs(eig - z)) < 1e-4 * max(1.0, abs(z)), f"{z} not among {np.sort_complex(eig)}"
    assert eig.real.max() < -0.01  # the slowest: the image integral's, about -ki_image


def _fly_with_thrust_error(sc: Scenario, gains: RatesGains, scale: float, duration: float) -> tuple[float, float]:
    """The paper's scenario with exact features and the true state behind a first-order rate loop (0.1 s, 19.2
    rad/s^2) whose thrust is ``scale`` times the commanded (a wrong hover-throttle parameter), the controller
    reset at the start from the hover thrust flown (m g / scale, as the take-off hold leaves it). Returns the
    largest |height error| and |lateral error| over the last 20 s."""
    model, target = sc.model(), sc.control_target()
    vehicle = RateLoopVehicle(X4Plant(sc.vehicle, sc.perturbations), RateLoop(0.1, ARDUPILOT_ACCEL_MAX))
    ctl = RatesController(gains, target, model)
    state = sc.initial.copy()
    ctl.reset(model.mass * model.gravity / scale, t=0.0)
    heights, laterals = [], []
    period = 1.0 / 250.0
    for k in range(int(round(duration * 250.0))):
        t = k * period
        state.time = t
        r = state.rotation
        out = ctl.update(VehicleState(t, r, state.velocity.copy(), state.omega.copy()),
                         exact_features(sc.lines, state.position, r, t))  # fmt: skip
        assert out.rates is not None and out.status == "servo"
        if t >= duration - 20.0:
            heights.append(state.position[2] - sc.goal_position[2])
            laterals.append((state.position - sc.goal_position) @ sc.target.across)
        state = vehicle.advance(state, period, scale * out.thrust, out.rates)
    return float(np.max(np.abs(heights))), float(np.max(np.abs(laterals)))


def test_integral_action_takes_up_a_hover_throttle_error(scenario: Scenario) -> None:
    """ArduCopter SITL hovers at 0.365 and reports 0.39: the thrust flown is 0.39/0.365 of the law's. With the gains
    the app flies (configs/paper_ideal_pixels_ardupilot_like.toml [rates_gains]) but no integral action the height
    settles off the goal (the law's model force balances an image error); with it, started at the hand-over,
    height and lateral stay within 5 cm over the last 20 s of 60 s from the paper's start pose."""
    scale = 0.39 / 0.365
    gains = rates_gains(load_scenario("paper_ideal_pixels_ardupilot_like"))
    assert gains.integrating
    off, _ = _fly_with_thrust_error(scenario, dataclasses.replace(gains, ki_image=0.0, ki_speed=0.0), scale, 60.0)
    assert off > 0.2
    height, lateral = _fly_with_thrust_error(scenario, gains, scale, 60.0)
    assert height <= 0.05 and lateral <= 0.05, (height, lateral)


def test_the_hand_over_integral_cancels_the_force_bias_and_windup_is_clipped(scenario: Scenario) -> None:
    """handover_integral: at the thrust flown, delta3 = (m/k1) V x U - delta1 and eta3 = m (U'V - v_d) (the
    model force's share cancelled); the integrals stay within integral_force_max however long an error lasts."""
    gains = RatesGains.from_fields(Fields(_table(**INTEGRAL), "rates_gains"), 0.6)
    model, target = scenario.model(), scenario.control_target()
    for x in _random_states(10, 7):
        r = quat_to_rot(x[6:10])
        feats = exact_features(scenario.lines, x[0:3], r, 0.0)
        thrust = 0.95 * model.mass * model.gravity
        integral = handover_integral(feats.U, r, thrust, gains, model)
        d1 = image_error(r.T @ target.goal(0.0), feats.h)
        e = rates_errors(d1, feats.U, r, x[3:6], thrust, gains, target, model, integral)
        force = thrust_force(thrust, r, model)
        if np.linalg.norm(cross(force, feats.U)) * model.mass / (gains.k1**2 * gains.k2) < 0.9 * 1.5 * 0.6 / 0.48:
            np.testing.assert_allclose(e.delta3, model.mass / gains.k1 * cross(x[3:6], feats.U) - d1, atol=1e-12)
        if abs(force @ feats.U) < 1.5:
            assert e.eta3 == pytest.approx(model.mass * (feats.U @ x[3:6] - target.v_d), abs=1e-12)
    # far from the goal image (the start pose, |delta1| = 0.98 > integral_band) the integrals keep the hand-over's
    ctl = RatesController(gains, target, model)
    s = scenario.initial
    hover = model.mass * model.gravity
    ctl.reset(hover, t=0.0)
    for k in range(100):
        ctl.update(VehicleState(0.1 * k, s.rotation, np.zeros(3), np.zeros(3)),
                   exact_features(scenario.lines, s.position, s.rotation, 0.1 * k))  # fmt: skip
    np.testing.assert_array_equal(ctl.integral.image, np.zeros(3))  # level hover at m g: no bias to cancel
    assert ctl.integral.speed == 0.0
    # near it (0.15 m low, inside the band) and never moving, they run until they stand for integral_force_max
    low = scenario.goal_position + np.array([0.0, 0.0, 0.15])
    ctl = RatesController(dataclasses.replace(gains, ki_image=1.0), target, model)  # a fast image integral
    ctl.reset(hover, t=0.0)
    for k in range(3000):  # 300 s
        out = ctl.update(VehicleState(0.1 * k, np.eye(3), np.zeros(3), np.zeros(3)),
                         exact_features(scenario.lines, low, np.eye(3), 0.1 * k))  # fmt: skip
    assert isinstance(out.law, RatesTerms) and 0.0 < np.linalg.norm(out.law.primary.delta1) < gains.integral_band
    image_force = np.linalg.norm(ctl.integral.image) * gains.k1**2 * gains.k2 / model.mass
    assert image_force == pytest.approx(1.5) and abs(ctl.integral.speed) * gains.l2 == pytest.approx(1.5)
