import numpy as np
import pytest

from offboard.core import geometry as g

RNG = np.random.default_rng(7)


def random_rotvecs(n: int = 50) -> np.ndarray:
    v = RNG.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1)[:, None] * RNG.uniform(0.0, np.pi - 1e-3, n)[:, None]


def test_skew_and_cross() -> None:
    a, b = RNG.normal(size=3), RNG.normal(size=3)
    np.testing.assert_allclose(g.skew(a) @ b, np.cross(a, b), atol=1e-14)
    np.testing.assert_allclose(g.cross(a, b), np.cross(a, b), atol=1e-14)
    np.testing.assert_allclose(g.vee(g.skew(a)), a)
    # the identity quoted before (39): sk(a) sk(b) - sk(b) sk(a) = sk(a x b)
    np.testing.assert_allclose(g.skew(a) @ g.skew(b) - g.skew(b) @ g.skew(a), g.skew(np.cross(a, b)), atol=1e-12)


@pytest.mark.parametrize("phi", random_rotvecs())
def test_exp_log_quaternion_round_trips(phi: np.ndarray) -> None:
    r = g.so3_exp(phi)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(g.so3_log(r), phi, atol=1e-9)
    q = g.rotvec_to_quat(phi)
    np.testing.assert_allclose(g.quat_to_rot(q), r, atol=1e-12)
    np.testing.assert_allclose(g.rot_to_quat(r), q if q[0] >= 0 else -q, atol=1e-12)


def test_quaternion_product_composes_rotations() -> None:
    a, b = g.rotvec_to_quat(RNG.normal(size=3)), g.rotvec_to_quat(RNG.normal(size=3))
    np.testing.assert_allclose(g.quat_to_rot(g.quat_multiply(a, b)), g.quat_to_rot(a) @ g.quat_to_rot(b), atol=1e-12)
    np.testing.assert_allclose(g.quat_multiply(a, g.quat_conjugate(a)), [1, 0, 0, 0], atol=1e-12)


def test_euler_zyx_conventions() -> None:
    # yaw +90 deg: the nose (body x) points east (world y) in NED
    np.testing.assert_allclose(g.euler_to_rot(0, 0, np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    # pitch +10 deg: nose up, i.e. body x gets a negative (up) z component in NED
    assert (g.euler_to_rot(0, np.radians(10), 0) @ [1, 0, 0])[2] < 0
    # roll +10 deg: right wing down, body y gets a positive (down) z component
    assert (g.euler_to_rot(np.radians(10), 0, 0) @ [0, 1, 0])[2] > 0
    for _ in range(20):
        rpy = RNG.uniform([-3, -1.5, -3], [3, 1.5, 3])
        np.testing.assert_allclose(g.rot_to_euler(g.euler_to_rot(*rpy)), rpy, atol=1e-9)
        np.testing.assert_allclose(g.quat_to_euler(g.euler_to_quat(*rpy)), rpy, atol=1e-9)


def test_reorthonormalize_returns_nearest_rotation() -> None:
    r = g.so3_exp(RNG.normal(size=3))
    noisy = r + 1e-3 * RNG.normal(size=(3, 3))
    fixed = g.reorthonormalize(noisy)
    np.testing.assert_allclose(fixed @ fixed.T, np.eye(3), atol=1e-12)
    assert np.linalg.norm(fixed - r) < 3e-3


def test_normalize_refuses_zero_and_nan() -> None:
    with pytest.raises(ValueError):
        g.quat_normalize(np.zeros(4))
    with pytest.raises(ValueError):
        g.quat_normalize(np.array([np.nan, 0, 0, 1.0]))


def test_compiled_helpers_take_what_python_callers_pass() -> None:
    """cross, quat_multiply and quat_to_rot are compiled: strided views and integer arrays still work, with numpy's
    results."""
    m = RNG.normal(size=(3, 3))
    a, b = m[:, 0], m[:, 1]  # column views (strided)
    np.testing.assert_allclose(g.cross(a, b), np.cross(a, b), atol=1e-14)
    np.testing.assert_array_equal(g.cross(np.array([1, 0, 0]), np.array([0, 1, 0])), [0, 0, 1])
    q = g.rotvec_to_quat(RNG.normal(size=3))
    columns = np.stack((q, 3.0 * q), axis=1)  # q and 3 q as strided views
    np.testing.assert_allclose(g.quat_to_rot(columns[:, 1]), g.quat_to_rot(q), atol=1e-14)
    np.testing.assert_array_equal(g.quat_to_rot(np.array([0, 0, 0, 2])), np.diag([-1.0, -1.0, 1.0]))
    np.testing.assert_allclose(g.quat_multiply(columns[:, 0], np.array([1.0, 0.0, 0.0, 0.0])), q)
    with pytest.raises(ValueError):
        g.quat_to_rot(np.array([0.0, 0.0, np.inf, 0.0]))
