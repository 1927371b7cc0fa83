"""Process and measurement models of the error-state (multiplicative) EKF, as pure functions.

Nominal state ``x = (q, v, b_g, b_a)`` (:class:`NominalState`): attitude quaternion ``q`` (scalar first, body FRD
-> world NED), NED velocity ``v`` (m/s), gyro bias ``b_g`` (rad/s) and accelerometer bias ``b_a`` (m/s^2), both
in body axes.

Error state ``dx = (dtheta, dv, db_g, db_a)`` (12), defined by the *right* (body-frame) perturbation

    R = R_hat Exp(dtheta),   v = v_hat + dv,   b_g = b_g_hat + db_g,   b_a = b_a_hat + db_a.

IMU model: ``gyro = Omega + b_g + n_g``, ``accel = a + b_a + n_a`` with ``a = (F - m g R^T e3) / m`` the
specific force in body axes (what an ideal accelerometer reads: ``(-T e3 + drag) / m`` for the X4).

Discrete nominal propagation over ``dt`` with the bias-corrected mean rate ``w = gyro_mean - b_g`` and mean
specific force ``f = accel_mean - b_a`` (the filter averages the two IMU samples bracketing the interval):

    R+ = R Exp(w dt),   v+ = v + (R Exp(w dt / 2) f + g e3) dt,   b+ = b.

:func:`predict` gives that map and its *exact* Jacobian with respect to the error state (checked against
finite differences in ``tests/test_ekf.py``). The paper (Remark 3.1) leaves the filter to the reader:
the equations here are the standard error-state filter's, not numbered in it. :func:`predict` and the functions it
calls are compiled (``offboard.core.compiled``, issue 16). No I/O, no clock.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from offboard.core.compiled import compiled
from offboard.core.geometry import (
    mat_mul,
    mat_vec,
    quat_conjugate,
    quat_multiply,
    quat_normalize,
    quat_to_rot,
    quat_to_rotvec,
    rotvec_to_quat,
    skew,
    so3_exp,
)

N_ERR = 12
E3 = np.array([0.0, 0.0, 1.0])
_I3 = np.eye(3)


class NominalState(NamedTuple):
    """``x = (q, v, b_g, b_a)``: unit quaternion (w >= 0), NED velocity, gyro and accelerometer biases (body)."""

    q: np.ndarray
    v: np.ndarray
    b_g: np.ndarray
    b_a: np.ndarray


class ImuReading(NamedTuple):
    """Gyro rate (rad/s) and specific force (m/s^2), body FRD, as the IMU reads them (biases included)."""

    gyro: np.ndarray
    accel: np.ndarray


@compiled
def right_jacobian(phi: np.ndarray) -> np.ndarray:
    """``J_r(phi)`` with ``Exp(phi + d) = Exp(phi) Exp(J_r(phi) d) + O(d^2)``."""
    th2 = np.sum(phi * phi)
    k = skew(phi)
    if th2 < 1e-12:
        return _I3 - 0.5 * k + (1.0 / 6.0) * mat_mul(k, k)
    th = math.sqrt(th2)
    return _I3 - ((1.0 - math.cos(th)) / th2) * k + ((th - math.sin(th)) / (th2 * th)) * mat_mul(k, k)


@compiled
def quat_times_exp(q: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """``q * Exp(phi)`` renormalised, sign fixed to ``w >= 0`` (right perturbation of a scalar-first quaternion)."""
    out = quat_normalize(quat_multiply(q, rotvec_to_quat(phi)))
    return -out if out[0] < 0.0 else out


# -- process model --------------------------------------------------------------------------------


@compiled
def predict(x: NominalState, imu: ImuReading, dt: float, gravity: float) -> tuple[NominalState, np.ndarray]:
    """``(x+, F)``: the nominal state after ``dt`` with the mean IMU readings ``imu``, and the exact Jacobian
    ``F = d dx+ / d dx`` of that map at the estimate ``x``.

    With ``R = R_hat`` at the start of the step, ``w`` and ``f`` the bias-corrected mean rate and specific force
    and ``M = Exp(w dt / 2)``:

        R+ = R Exp(w dt),   v+ = v + (R M f + g e3) dt,   b+ = b,

    and the non-identity blocks of ``F`` are

        dtheta+ = Exp(-w dt) dtheta - dt J_r(w dt) db_g
        dv+     = dv - dt R (M f)^ dtheta + (dt^2 / 2) R M f^ J_r(w dt / 2) db_g - dt R M db_a
    """
    w = imu.gyro - x.b_g
    f = imu.accel - x.b_a
    phi = dt * w
    m = so3_exp(0.5 * phi)
    r = quat_to_rot(x.q)
    rm = mat_mul(r, m)
    x_next = NominalState(quat_times_exp(x.q, phi), x.v + dt * mat_vec(rm, f) + (dt * gravity) * E3, x.b_g, x.b_a)
    f_big = np.eye(N_ERR)
    f_big[0:3, 0:3] = so3_exp(phi).T
    f_big[0:3, 6:9] = -dt * right_jacobian(phi)
    f_big[3:6, 0:3] = -dt * mat_mul(r, skew(mat_vec(m, f)))
    f_big[3:6, 6:9] = (0.5 * dt * dt) * mat_mul(mat_mul(rm, skew(f)), right_jacobian(0.5 * phi))
    f_big[3:6, 9:12] = -dt * rm
    return x_next, f_big


def held_imu_at_rest(x: NominalState, gravity: float) -> ImuReading:
    """What the IMU of a vehicle at rest in the attitude ``x.q`` reads: ``b_g`` and ``b_a - g R^T e3``."""
    return ImuReading(x.b_g, x.b_a - gravity * (quat_to_rot(x.q).T @ E3))


# -- measurement models ---------------------------------------------------------------------------

H_ATTITUDE = np.hstack((np.eye(3), np.zeros((3, 9))))
H_VELOCITY_NED = np.hstack((np.zeros((3, 3)), np.eye(3), np.zeros((3, 6))))


def attitude_residual(q_hat: np.ndarray, q_meas: np.ndarray) -> np.ndarray:
    """Innovation of an attitude quaternion measurement: ``Log(R_hat^T R_meas)`` (body frame, rad).

    With ``R_meas = R Exp(n)`` and ``R = R_hat Exp(dtheta)`` it is ``dtheta + n`` to first order, so the
    Jacobian is :data:`H_ATTITUDE`."""
    return quat_to_rotvec(quat_multiply(quat_conjugate(q_hat), q_meas))


def velocity_body_predict(r: np.ndarray, v_ned: np.ndarray) -> np.ndarray:
    """Predicted body-frame velocity ``R_hat^T v_hat`` (ODOMETRY-style body velocity)."""
    return r.T @ v_ned


def velocity_body_jacobian(r: np.ndarray, v_ned: np.ndarray) -> np.ndarray:
    """``d(R^T v)/d dx = [ (R^T v)^, R^T, 0, 0 ]`` for the right perturbation."""
    h = np.zeros((3, N_ERR))
    h[:, 0:3] = skew(r.T @ v_ned)
    h[:, 3:6] = r.T
    return h


def innovation_nis(p: np.ndarray, h: np.ndarray, y: np.ndarray, r_mat: np.ndarray) -> float:
    """NIS ``y^T S^-1 y`` of the innovation ``y`` with ``S = H P H^T + R``."""
    s = h @ p @ h.T + r_mat
    return float(y @ np.linalg.solve(s, y))


# -- error-state bookkeeping ----------------------------------------------------------------------


def inject(x: NominalState, dx: np.ndarray) -> NominalState:
    """``x boxplus dx``: the nominal state corrected by an error-state estimate."""
    return NominalState(quat_times_exp(x.q, dx[0:3]), x.v + dx[3:6], x.b_g + dx[6:9], x.b_a + dx[9:12])


def reset_jacobian(dtheta: np.ndarray) -> np.ndarray:
    """``G = d dx_new / d dx_old = blockdiag(I - dtheta^ / 2, I)`` after injecting ``dtheta`` (first order)."""
    g = np.eye(N_ERR)
    g[0:3, 0:3] = _I3 - 0.5 * skew(dtheta)
    return g


def reset_covariance(p: np.ndarray, dtheta: np.ndarray) -> np.ndarray:
    """``G P G^T``, the covariance of the error state reset after injecting ``dtheta`` (:func:`reset_jacobian`)."""
    g = reset_jacobian(dtheta)
    return g @ p @ g.T


def state_error(truth: NominalState, estimate: NominalState) -> np.ndarray:
    """``x_true boxminus x_hat`` in the filter's error coordinates (for NEES)."""
    return np.concatenate(
        (
            attitude_residual(estimate.q, truth.q),
            truth.v - estimate.v,
            truth.b_g - estimate.b_g,
            truth.b_a - estimate.b_a,
        )
    )


def output_jacobian(r: np.ndarray, v_ned: np.ndarray) -> np.ndarray:
    """``J`` mapping ``dx`` to the output error ``(dtheta, dV_body, dOmega)``: ``dV_body = (R^T v)^ dtheta +
    R^T dv`` and ``dOmega = -db_g`` (plus the gyro's own white noise, added by the caller)."""
    j = np.zeros((9, N_ERR))
    j[0:3, 0:3] = _I3
    j[3:6, :] = velocity_body_jacobian(r, v_ned)
    j[6:9, 6:9] = -_I3
    return j
