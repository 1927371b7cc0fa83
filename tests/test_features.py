import numpy as np
import pytest

from offboard.core.features import (
    WorldLine,
    binormalized,
    delta1,
    exact_features,
    interaction_q,
    orient_normal,
    q2,
    q2_normalized,
    q_star,
)
from offboard.core.geometry import euler_to_rot
from offboard.core.scenario import load_scenario


@pytest.fixture(scope="module")
def sc():
    return load_scenario("paper_ideal")


def test_h_is_the_unit_normal_of_the_plane_through_camera_and_line(sc):
    line = sc.lines[0]
    xi, r = np.array([1.0, 0.3, -3.0]), euler_to_rot(0.1, -0.2, 0.4)
    U, h, dist = binormalized(line, xi, r)
    for t in (-5.0, 0.0, 7.0):
        point_body = r.T @ (line.point + t * line.direction - xi)
        assert abs(h @ point_body) < 1e-12  # the plane contains every point of the line
    assert abs(h @ U) < 1e-12 and np.linalg.norm(h) == pytest.approx(1.0)
    # |H| is the distance from the camera centre to the line
    rel = line.point - xi
    assert dist == pytest.approx(np.linalg.norm(rel - (rel @ line.direction) * line.direction))


def test_orient_normal_reproduces_the_sign_convention(sc):
    xi, r = np.array([0.0, 0.5, -2.5]), euler_to_rot(-0.1, 0.05, 0.3)
    for line in sc.lines:
        U, h, _ = binormalized(line, xi, r)
        ray = r.T @ (line.point + 3.0 * line.direction - xi)
        np.testing.assert_allclose(orient_normal(-h, U, ray), h, atol=1e-12)
        np.testing.assert_allclose(orient_normal(h, U, ray), h, atol=1e-12)


def test_q_star_set_point_geometry(sc):
    """2 m above two lines 2 m apart: h_i* = (0, -2, +-1)/sqrt(5) (with H = U x P), q* = (0, -4/sqrt(5), 0)."""
    np.testing.assert_allclose(sc.control_target().q_star_world, [0, -4 / np.sqrt(5), 0], atol=1e-12)


def test_lemma_2_3_delta1_vanishes_exactly_on_the_goal_line(sc):
    target = sc.control_target()
    goal = sc.goal_position
    r = np.eye(3)
    # zero along xi* + t u
    for t in (-20.0, 0.0, 3.3, 50.0):
        d = delta1(r.T @ target.q_star_world, exact_features(sc.lines, goal + t * sc.target.direction, r, 0).h)
        assert np.linalg.norm(d) < 1e-12
    # and nowhere else on a grid of positions around it (the grid holds the goal point (0, -2))
    norms = {}
    for y in np.linspace(-4, 4, 33):
        for z in np.linspace(-6, -0.25, 24):
            d = delta1(target.q_star_world, exact_features(sc.lines, np.array([0.0, y, z]), r, 0).h)
            norms[(round(y, 6), round(z, 6))] = float(np.linalg.norm(d))
    zeros = [p for p, n in norms.items() if n < 1e-9]
    assert zeros == [(0.0, goal[2])]
    assert min(n for p, n in norms.items() if p != (0.0, goal[2])) > 1e-3


def test_Q_is_positive_definite_with_U_as_eigenvector(sc):
    xi, r = np.array([0.0, 0.7, -3.0]), euler_to_rot(0.05, 0.1, -0.2)
    Q = interaction_q(sc.lines, xi, r)
    eig = np.linalg.eigvalsh(Q)
    assert eig.min() > 0
    U = r.T @ sc.target.direction
    dists = [binormalized(ln, xi, r)[2] for ln in sc.lines]
    np.testing.assert_allclose(Q @ U, sum(1 / d for d in dists) * U, atol=1e-12)  # lambda_max = sum 1/|H_i|
    assert eig.max() == pytest.approx(sum(1 / d for d in dists))


def test_q2_sign_rule_recovers_U_from_any_normal_signs(sc):
    rng = np.random.default_rng(5)
    lines = [WorldLine(np.array([0.0, y, 0.0]), np.array([1.0, 0, 0])) for y in (-2.0, -0.5, 1.0, 2.5)]
    xi, r = np.array([0.0, 0.3, -3.0]), euler_to_rot(0.1, -0.1, 0.5)
    feats = exact_features(lines, xi, r, 0.0)
    for _ in range(10):
        signs = rng.choice([-1.0, 1.0], size=(len(lines), 1))
        h = feats.h * signs
        # without the sign rule terms cancel; with it q2 is parallel to U and as long as possible
        u0 = q2_normalized(h, np.array([1.0, 0, 0]))
        np.testing.assert_allclose(u0, feats.U, atol=1e-12)
        assert np.linalg.norm(q2(h)) == pytest.approx(np.linalg.norm(q2(feats.h)))


def test_q2_needs_two_non_parallel_lines():
    h = np.array([[0.0, 1.0, 0.0]])
    with pytest.raises(ValueError):
        q2(h)
    with pytest.raises(ValueError):
        q2_normalized(np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]]), np.array([1.0, 0, 0]))


def test_camera_on_a_line_is_refused(sc):
    with pytest.raises(ValueError, match="on the line"):
        binormalized(sc.lines[0], sc.lines[0].point + 2 * sc.lines[0].direction, np.eye(3))


def test_q_star_world_is_independent_of_goal_point_along_u(sc):
    a = q_star(sc.lines, sc.goal_position, sc.goal_rotation)
    b = q_star(sc.lines, sc.goal_position + 10 * sc.target.direction, sc.goal_rotation)
    np.testing.assert_allclose(a, b, atol=1e-12)
