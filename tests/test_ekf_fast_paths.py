"""The error-state EKF's shortcuts against the generic paths they replace: each gives the same numbers."""

from __future__ import annotations

import numpy as np
from filterpy.kalman import KalmanFilter

from estimator.config import EstimatorConfig
from estimator.ekf import ErrorStateEkf
from estimator.models import (
    inverse_3x3,
    output_jacobian,
    output_terms,
    predict_step,
    quat_to_rot_fast,
    reset_jacobian_attitude,
    skew,
    velocity_body_predict,
)

G = 9.81
DT = 0.004


def test_inverse_3x3_is_numpys_inverse():
    rng = np.random.default_rng(11)
    for _ in range(50):
        a = rng.normal(size=(3, 3))
        for s in (a, a @ a.T * 1e-4 + 1e-4 * np.eye(3)):  # general, and like an innovation covariance
            np.testing.assert_allclose(inverse_3x3(s), np.linalg.inv(s), rtol=1e-9, atol=1e-12 * np.abs(s).max())


def test_reset_jacobian_attitude_is_i_minus_half_skew():
    dtheta = [0.01, -0.02, 0.03]
    np.testing.assert_array_equal(reset_jacobian_attitude(dtheta), np.eye(3) - 0.5 * skew(np.array(dtheta)))


def test_output_terms_are_the_rotation_body_velocity_and_output_jacobian():
    q = np.array([0.9, 0.2, -0.3, 0.25])
    q /= np.linalg.norm(q)
    v = np.array([1.5, -0.7, 0.3])
    rotation, v_body, j = output_terms(tuple(q.tolist()), tuple(v.tolist()))
    r = quat_to_rot_fast(q)
    np.testing.assert_array_equal(rotation, r)
    np.testing.assert_allclose(v_body, velocity_body_predict(r, v), rtol=0, atol=1e-15)
    np.testing.assert_allclose(j, output_jacobian(r, v), rtol=0, atol=1e-15)


def _counting(ekf: ErrorStateEkf) -> list[int]:
    """Count covariance predicts (one per propagated interval)."""
    calls = [0]
    predict = ekf._predict

    def counted(*args):
        calls[0] += 1
        predict(*args)

    ekf._predict = counted
    return calls


def test_the_covariance_predict_is_filterpys_bit_for_bit():
    """``_predict`` writes ``P <- F P F^T + Q`` itself instead of calling filterpy's ``KalmanFilter.predict`` (its
    prior bookkeeping costs more than the product): the same bits, on whole and split steps, with and without
    the gap noise."""
    ekf = _started()
    ekf.push_attitude(5.5 * DT, Q_MEAS)
    for k in range(4, 8):
        _imu(ekf, k)
    ekf.estimate()  # every step run
    for dt, gap in ((DT, False), (0.3 * DT, False), (DT, True)):
        q, v, bg, ba, p = ekf._q, ekf._v, ekf._bg, ekf._ba, ekf._P
        gyro, accel = (0.3, -0.2, 0.1), (0.5, -0.4, -G)
        f_mat = predict_step(q, v, bg, ba, gyro, accel, dt, G)[2]
        kf = KalmanFilter(dim_x=12, dim_z=3)
        kf.x, kf.P = np.zeros(12), p
        kf.predict(F=f_mat, Q=ekf._process_noise(dt, gap))
        ekf._predict(dt, gyro, accel, ekf._process_noise(dt, gap))
        np.testing.assert_array_equal(ekf._P, kf.P)
        assert ekf._P is not p and not np.array_equal(ekf._P, p)
        np.testing.assert_array_equal(kf.x, np.zeros(12))  # the error state stays zero


def _imu(ekf: ErrorStateEkf, k: int) -> None:
    w = 0.1 * k
    ekf.push_imu(k * DT, np.array([0.2 + w, -0.1, 0.05 * w]), np.array([0.3, 0.1 * w, -G + 0.2]))


def _started() -> ErrorStateEkf:
    ekf = ErrorStateEkf(EstimatorConfig(gravity=G))
    ekf.initialize(0.0, np.array([0.99, 0.05, -0.08, 0.1]), np.array([1.0, -0.5, 0.2]))
    for k in range(4):
        _imu(ekf, k)
    return ekf


Q_MEAS = np.array([0.99, 0.06, -0.07, 0.1])
V_MEAS = np.array([1.05, -0.45, 0.25])


def test_a_delayed_measurement_at_its_steps_end_is_fused_on_the_steps_snapshot():
    """A measurement stamped at an IMU sample's time, alone in that step, arriving once the step has been run: it
    is fused on the step's stored prediction (no predict of that step again), bit for bit as if it had been in
    the step when the step was first run."""
    ref = _started()
    ref.push_attitude(4 * DT, Q_MEAS)  # pending: fused when the IMU sample at 4 DT closes the step
    ref.push_velocity_ned(4 * DT, V_MEAS)
    for k in range(4, 8):
        _imu(ref, k)
    fast = _started()
    for k in range(4, 8):
        _imu(fast, k)
    fast.estimate()  # every step run: the step ending at 4 DT is current
    calls = _counting(fast)
    assert fast.push_attitude(4 * DT, Q_MEAS) == "accept"
    assert calls[0] == 0  # the step ending at the stamp is not predicted again
    assert fast.push_velocity_ned(4 * DT, V_MEAS) == "accept"  # resumes right after the attitude's update
    assert calls[0] == 0
    fast.estimate()
    assert calls[0] == 3  # the three steps after it
    np.testing.assert_array_equal(fast.q, ref.q)
    np.testing.assert_array_equal(fast.v, ref.v)
    np.testing.assert_array_equal(fast.P, ref.P)


def test_a_new_step_without_measurements_runs_when_the_state_is_next_needed():
    """An IMU sample closing a step with no measurement in it defers the step's run to the next read (or the
    next IMU sample), so a delayed measurement arriving in between costs no wasted run - with the same result."""
    eager = _started()
    lazy = _started()
    calls = _counting(lazy)
    for k in range(4, 8):
        _imu(eager, k)
        eager.estimate()
        _imu(lazy, k)
        assert calls[0] == k - 3  # the step before the newest is run now, the newest one waits
    for ekf in (eager, lazy):
        ekf.push_attitude(5.5 * DT, Q_MEAS)
    assert calls[0] == 6  # the step from 5 DT to 6 DT, split at the stamp; the newest step still waits
    lazy.estimate()
    assert calls[0] == 7  # the newest step, run once
    np.testing.assert_array_equal(lazy.q, eager.q)
    np.testing.assert_array_equal(lazy.v, eager.v)
    np.testing.assert_array_equal(lazy.P, eager.P)
