"""Every time derivative the design uses, against central differences along simulated trajectories.

Open loop (arbitrary smooth f, tau): (6)-(9), (12)/(19), (20), (21), (30), (33)-(36), (49), (52), (56).
Closed loop (the control law in every RK4 stage): (43), (44), dL/dt = -X^T Sigma X / m of Lemma 3.3
with the corrected Sigma, and (59).
"""

from __future__ import annotations

import numpy as np
import pytest
from trajectories import closed_loop_inputs, initial_vector, integrate, smooth_inputs

from offboard.core.control import (
    THRUST_AXIS,
    YAW_REFERENCE,
    primary_errors,
    secondary_errors,
    sigma_matrix,
    thrust_force,
    thrust_force_rate,
)
from offboard.core.features import binormalized, interaction_q, plucker
from offboard.core.geometry import cross, projector, skew
from offboard.core.scenario import load_scenario
from sim_bridge.plant import X4Plant

DT = 1e-3
N = 1500


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("paper_ideal")


@pytest.fixture(scope="module")
def open_loop(scenario):
    m = scenario.model()
    return integrate(X4Plant(scenario.vehicle), m, initial_vector(scenario), smooth_inputs(m.mass, m.gravity), DT, N)


@pytest.fixture(scope="module")
def closed_loop(scenario):
    m = scenario.model()
    inputs = closed_loop_inputs(scenario, scenario.control_target())
    return integrate(X4Plant(scenario.vehicle), m, initial_vector(scenario), inputs, DT, N)


def _assert_matches(traj, values, predicted, rtol=2e-4, project=None):
    """FD of ``values`` against ``predicted`` at the interior samples; scale-aware tolerance.

    ``project``: per-sample matrices applied to both sides (to compare components only).
    """
    fd = traj.central_difference(np.asarray(values))
    pred = np.asarray(predicted)[1:-1]
    if project is not None:
        proj = np.asarray(project)[1:-1]
        fd, pred = np.einsum("kij,kj->ki", proj, fd), np.einsum("kij,kj->ki", proj, pred)
    scale = max(float(np.max(np.abs(pred))), 1e-9)
    err = float(np.max(np.abs(fd - pred)))
    assert err <= rtol * scale, f"finite difference differs by {err:.3e} (scale {scale:.3e})"


def _states(traj):
    for k in range(len(traj.t)):
        x = traj.x[k]
        yield k, x[0:3], x[3:6], traj.rotation(k), x[10:13], x[13], x[14]


def test_line_kinematics_6_to_9(scenario, open_loop):
    line = scenario.lines[0]
    U, P, H, h, pred = [], [], [], [], {"U": [], "P": [], "H": [], "h": []}
    for _, xi, V, R, W, _, _ in _states(open_loop):
        u_b, H_b = plucker(line, xi, R)
        rel = R.T @ (line.point - xi)
        P_b = rel - (rel @ u_b) * u_b
        _, h_b, dist = binormalized(line, xi, R)
        U.append(u_b), P.append(P_b), H.append(H_b), h.append(h_b)
        pred["U"].append(-cross(W, u_b))  # (6)
        pred["P"].append(-cross(W, P_b) - projector(u_b) @ V)  # (7), corrected sign (note 1)
        pred["H"].append(-cross(W, H_b) + cross(V, u_b))  # (8), with H = U x P (note 1)
        pred["h"].append(-cross(W, h_b) + projector(h_b) @ cross(V, u_b) / dist)  # (9)
    for name, values in (("U", U), ("P", P), ("H", H), ("h", h)):
        _assert_matches(open_loop, values, pred[name])


def test_printed_sign_of_H_fails_8(scenario, open_loop):
    """The printed H = P x U does *not* satisfy (8): the test that forced note 1."""
    line = scenario.lines[0]
    H, pred = [], []
    for _, xi, V, R, W, _, _ in _states(open_loop):
        u_b, H_b = plucker(line, xi, R)
        H.append(-H_b)  # P x U
        pred.append(-cross(W, -H_b) + cross(V, u_b))
    with pytest.raises(AssertionError):
        _assert_matches(open_loop, H, pred)


def test_image_error_12_19_and_translational_20_21(scenario, open_loop):
    target, m = scenario.control_target(), scenario.model()
    d1, d1_pred, vxu, vxu_pred, vu, vu_pred = [], [], [], [], [], []
    for _, xi, V, R, W, T, _ in _states(open_loop):
        feats = [binormalized(ln, xi, R) for ln in scenario.lines]
        U = feats[0][0]
        delta1 = R.T @ target.q_star_world - sum(f[1] for f in feats)
        Q = interaction_q(scenario.lines, xi, R)
        F = thrust_force(T, R, m)
        d1.append(delta1)
        d1_pred.append(-cross(W, delta1) - Q @ cross(V, U))  # (12) = (19)
        vxu.append(m.mass * cross(V, U))
        vxu_pred.append(-cross(W, m.mass * cross(V, U)) + cross(F, U))  # (20)
        vu.append(m.mass * (V @ U))
        vu_pred.append(F @ U)  # (21)
    _assert_matches(open_loop, d1, d1_pred)
    _assert_matches(open_loop, vxu, vxu_pred)
    _assert_matches(open_loop, vu, vu_pred)


def _errors_along(scenario, traj):
    target, m, g = scenario.control_target(), scenario.model(), scenario.gains
    out = []
    for k, xi, V, R, W, T, Td in _states(traj):
        feats = [binormalized(ln, xi, R) for ln in scenario.lines]
        U = feats[0][0]
        delta1 = R.T @ target.q_star_world - sum(f[1] for f in feats)
        e = primary_errors(delta1, U, R, V, W, T, Td, g, target, m)
        Q = interaction_q(scenario.lines, xi, R)
        # (35)-(36) from the physical inputs: D(D(F)) = -(f F + 2 dT Omega x F + T tau x F + T Omega x (Omega x F))
        f, tau, bf = traj.f[k], traj.tau[k], THRUST_AXIS
        d2f = -(f * bf + 2 * Td * cross(W, bf) + T * cross(tau, bf) + T * cross(W, cross(W, bf)))
        w1 = cross(d2f, U) - cross(W, cross(thrust_force_rate(T, Td, W), U))
        out.append((e, Q, U, W, V, T, Td, w1, float(U @ d2f), tau))
    return out


def test_backstepping_errors_30_33_34(scenario, open_loop):
    g, m = scenario.gains, scenario.model().mass
    k1, k2, k3, l2, l3 = g.k1, g.k2, g.k3, g.l2, g.l3
    rows = _errors_along(scenario, open_loop)
    d3 = [r[0].delta3 for r in rows]
    e3 = [r[0].eta3 for r in rows]
    d4 = [r[0].delta4 for r in rows]
    e4 = [r[0].eta4 for r in rows]
    d3p, e3p, d4p, e4p = [], [], [], []
    c4 = m**2 / (k1**2 * k2 * (k1 * k2 + k3))
    for e, Q, _, W, _, _, _, w1, w2, _ in rows:
        common = (k1 / m) * Q @ e.delta1 - (k1 / m) * (k2 * np.eye(3) - Q) @ e.delta2 - (k3 / m) * e.delta3
        d3p.append(-cross(W, e.delta3) + common + (k1 * k2 + k3) / m * e.delta4)  # (30)
        e3p.append(-l2 * e.eta2 - l3 * e.eta3 + (l2 + l3) * e.eta4)  # (30), corrected (note 4)
        d4p.append(c4 * w1 - cross(W, e.delta3) + common + (k1 * k2 + k3) / m * e.delta4)  # (33)
        e4p.append(w2 / (l2 * (l2 + l3)) - l2 * e.eta2 - l3 * e.eta3 + (l2 + l3) * e.eta4)  # (34), corrected
    _assert_matches(open_loop, d3, d3p)
    _assert_matches(open_loop, e3, e3p)
    _assert_matches(open_loop, d4, d4p)
    _assert_matches(open_loop, e4, e4p)


def test_world_rate_of_force_and_w1_w2_35_36(scenario, open_loop):
    """D(F) (note 3), and w1 (35), w2 (36) in closed form from (f, tau), against differences."""
    m = scenario.model()
    rows = _errors_along(scenario, open_loop)
    fxu, fxu_rate, fu, fu_rate, d3, w1, w2 = [], [], [], [], [], [], []
    for (_, _, _, R, W, T, Td), row in zip(_states(open_loop), rows, strict=True):
        U = row[2]
        F, DF = thrust_force(T, R, m), thrust_force_rate(T, Td, W)
        fxu.append(cross(F, U))
        fxu_rate.append(cross(DF, U) - cross(W, cross(F, U)))  # d/dt(F x U) = D(F) x U - Omega x (F x U)
        fu.append(F @ U)
        fu_rate.append(U @ DF)  # d/dt(F^T U) = U^T D(F)
        d3.append(cross(DF, U))  # D3 = d/dt(F x U) + Omega x (F x U)
        w1.append(row[7])
        w2.append(row[8])
    _assert_matches(open_loop, fxu, fxu_rate)
    _assert_matches(open_loop, fu, fu_rate)
    _assert_matches(open_loop, d3, w1)  # (35): w1 = d/dt D3
    _assert_matches(open_loop, fu_rate, w2)  # (36): w2 = d^2/dt^2 (U^T F)


def test_secondary_task_49_52_56(scenario, open_loop):
    g = scenario.gains
    rows = _errors_along(scenario, open_loop)
    s1, s1p, w1, w1p, w2, w2p = [], [], [], [], [], []
    for e_row in rows:
        U, W, tau = e_row[2], e_row[3], e_row[9]
        s = secondary_errors(U, W, g)
        piW = projector(THRUST_AXIS) @ W
        sk2 = skew(YAW_REFERENCE)
        s1.append(s.sigma1)
        s1p.append(-cross(W, s.sigma1) + sk2 @ W)  # (49)
        w1.append(0.5 * s.sigma1 @ s.sigma1)
        w1p.append(s.sigma1 @ sk2 @ piW + (s.sigma1 @ s.Y) * (THRUST_AXIS @ W))  # (52)
        w2.append(0.5 * s.sigma2**2)
        yy = s.Y @ s.Y
        w2p.append(  # (56), with the |Y|^2 the printed equation drops (exact here: |Y| = 1)
            s.sigma2 * (THRUST_AXIS @ tau) / g.c1
            - s.sigma2 * s.Y @ (cross(W, s.sigma1) - sk2 @ piW)
            - g.c1 * yy * s.sigma2 * (s.Y @ s.sigma1)
            + g.c1 * yy * s.sigma2**2
        )
    _assert_matches(open_loop, s1, s1p)
    _assert_matches(open_loop, w1, w1p)
    _assert_matches(open_loop, w2, w2p)


def test_closed_loop_43_44_lyapunov_and_59(scenario, closed_loop):
    g, m = scenario.gains, scenario.model().mass
    k1, k2, k3, k4, l2, l3, l4 = g.k1, g.k2, g.k3, g.k4, g.l2, g.l3, g.l4
    rows = _errors_along(scenario, closed_loop)
    d4 = [r[0].delta4 for r in rows]
    e4 = [r[0].eta4 for r in rows]
    lyap = [r[0].lyapunov for r in rows]
    d4p, e4p, lyap_p, w, wp = [], [], [], [], []
    for e, Q, U, W, _, _, _, _, _, _ in rows:
        d4p.append(
            (k1 / m) * Q @ e.delta1 - (k1 / m) * (k2 * np.eye(3) - Q) @ e.delta2
            - (k1 * k2 + k3) / m * e.delta3 - (k4 / m) * e.delta4
        )  # (43)
        e4p.append(-(l2 + l3) * e.eta3 - l4 * e.eta4)  # (44)
        X = e.stacked()
        lyap_p.append(-(X @ sigma_matrix(g, Q, m) @ X) / m)  # Lemma 3.3, corrected Sigma (note 5)
        s = secondary_errors(U, W, g)
        w.append(0.5 * s.sigma1 @ s.sigma1 + 0.5 * s.sigma2**2)
        piW = projector(THRUST_AXIS) @ W
        wp.append(
            s.sigma1 @ skew(YAW_REFERENCE) @ piW - g.c1 * (s.Y @ s.sigma1) ** 2 - g.c2 * s.sigma2**2
        )  # (59)
    # (43) holds across U, the only components dL/dt sees (delta4 is orthogonal to U); along U,
    # d/dt(U^T delta4) = 0 fixes U^T d(delta4)/dt = (Omega x U)^T delta4 whatever w1 is (note 3b)
    across_u = [projector(r[2]) for r in rows]
    _assert_matches(closed_loop, d4, d4p, project=across_u)
    along_u = [np.outer(r[2], r[2]) for r in rows]
    u_rate = [r[2] * (cross(r[3], r[2]) @ r[0].delta4) for r in rows]
    _assert_matches(closed_loop, d4, u_rate, project=along_u)
    _assert_matches(closed_loop, e4, e4p)
    _assert_matches(closed_loop, lyap, lyap_p)
    _assert_matches(closed_loop, w, wp)
    assert max(lyap_p) < 0.0


def test_paper_sigma_does_not_match_dL(scenario, closed_loop):
    """The printed Sigma (S22 = k2 I - Q, S24 = -k1 Q / 2) does not give dL/dt: the test behind note 5."""
    g, m = scenario.gains, scenario.model().mass
    rows = _errors_along(scenario, closed_loop)
    lyap = [r[0].lyapunov for r in rows]
    printed = []
    for e, Q, *_ in rows:
        s = sigma_matrix(g, Q, m)
        s[3:6, 3:6] = g.k2 * np.eye(3) - Q
        s[3:6, 9:12] = s[9:12, 3:6] = -0.5 * g.k1 * Q
        X = e.stacked()
        printed.append(-(X @ s @ X) / m)
    with pytest.raises(AssertionError):
        _assert_matches(closed_loop, lyap, printed)
