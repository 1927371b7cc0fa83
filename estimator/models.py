"""Process and measurement models of the error-state (multiplicative) EKF, as pure functions.

Nominal state ``x = (q, v, b_g, b_a)``: attitude quaternion ``q`` (scalar first, body FRD -> world NED),
NED velocity ``v`` (m/s), gyro bias ``b_g`` (rad/s) and accelerometer bias ``b_a`` (m/s^2), both in body axes.

Error state ``dx = (dtheta, dv, db_g, db_a)`` (12), defined by the *right* (body-frame) perturbation

    R = R_hat Exp(dtheta),   v = v_hat + dv,   b_g = b_g_hat + db_g,   b_a = b_a_hat + db_a.

IMU model: ``gyro = Omega + b_g + n_g``, ``accel = a + b_a + n_a`` with ``a = (F - m g R^T e3) / m`` the
specific force in body axes (what an ideal accelerometer reads: ``(-T e3 + drag) / m`` for the X4).

Discrete nominal propagation over ``dt`` with the bias-corrected mean rate ``w = gyro_mean - b_g`` and mean
specific force ``f = accel_mean - b_a`` (the filter averages the two IMU samples bracketing the interval):

    R+ = R Exp(w dt),   v+ = v + (R Exp(w dt / 2) f + g e3) dt,   b+ = b.

:func:`error_transition` is the *exact* Jacobian of that map with respect to the error state (checked
against finite differences in ``tests/test_ekf.py``). No I/O, no clock.
"""

from __future__ import annotations

import math

import numpy as np

from offboard.geometry import so3_exp, so3_log

N_ERR = 12
ATT = slice(0, 3)
VEL = slice(3, 6)
BG = slice(6, 9)
BA = slice(9, 12)
E3 = np.array([0.0, 0.0, 1.0])
_I3 = np.eye(3)
_EYE12 = np.eye(N_ERR)


def skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def exp_so3(phi: np.ndarray) -> np.ndarray:
    """``Exp(phi)`` (Rodrigues), inlined for speed; equal to ``offboard.geometry.so3_exp``."""
    x, y, z = float(phi[0]), float(phi[1]), float(phi[2])
    th2 = x * x + y * y + z * z
    if th2 < 1e-16:
        a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    return np.array(
        [
            [1.0 - b * (y * y + z * z), -a * z + b * x * y, a * y + b * x * z],
            [a * z + b * x * y, 1.0 - b * (x * x + z * z), -a * x + b * y * z],
            [-a * y + b * x * z, a * x + b * y * z, 1.0 - b * (x * x + y * y)],
        ]
    )


def right_jacobian(phi: np.ndarray) -> np.ndarray:
    """``J_r(phi)`` with ``Exp(phi + d) = Exp(phi) Exp(J_r(phi) d) + O(d^2)``."""
    th2 = float(phi @ phi)
    k = skew(phi)
    if th2 < 1e-12:
        return _I3 - 0.5 * k + (1.0 / 6.0) * (k @ k)
    th = math.sqrt(th2)
    return _I3 - ((1.0 - math.cos(th)) / th2) * k + ((th - math.sin(th)) / (th2 * th)) * (k @ k)


def quat_to_rot_fast(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a *unit* quaternion (no normalisation, for the filter's hot path)."""
    w, x, y, z = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_times_exp(q: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """``q * Exp(phi)`` renormalised, sign fixed to ``w >= 0`` (right perturbation of a scalar-first quaternion)."""
    hx, hy, hz = 0.5 * float(phi[0]), 0.5 * float(phi[1]), 0.5 * float(phi[2])
    h2 = hx * hx + hy * hy + hz * hz
    if h2 < 1e-12:
        dw, a = 1.0 - 0.5 * h2, 1.0 - h2 / 6.0
    else:
        th = math.sqrt(h2)
        dw, a = math.cos(th), math.sin(th) / th
    return _times_unit(q, dw, a * hx, a * hy, a * hz)


def _times_unit(q: np.ndarray, dw: float, dx: float, dy: float, dz: float) -> np.ndarray:
    """``q * (dw, dx, dy, dz)`` renormalised with ``w >= 0``, in floats (the filter's hot path)."""
    qw, qx, qy, qz = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    ow = qw * dw - qx * dx - qy * dy - qz * dz
    ox = qw * dx + qx * dw + qy * dz - qz * dy
    oy = qw * dy - qx * dz + qy * dw + qz * dx
    oz = qw * dz + qx * dy - qy * dx + qz * dw
    inv = 1.0 / math.sqrt(ow * ow + ox * ox + oy * oy + oz * oz)
    if ow < 0.0:
        inv = -inv
    return np.array([ow * inv, ox * inv, oy * inv, oz * inv])


# -- process model --------------------------------------------------------------------------------


def propagate_nominal(
    q: np.ndarray,
    v: np.ndarray,
    b_g: np.ndarray,
    b_a: np.ndarray,
    gyro: np.ndarray,
    accel: np.ndarray,
    dt: float,
    gravity: float,
) -> tuple[np.ndarray, np.ndarray]:
    """``(q+, v+)`` after ``dt`` with mean IMU readings ``gyro``, ``accel`` (biases unchanged)."""
    w = gyro - b_g
    f = accel - b_a
    r = quat_to_rot_fast(q)
    half = exp_so3(0.5 * dt * w)
    v_next = v + dt * (r @ (half @ f)) + (dt * gravity) * E3
    return quat_times_exp(q, dt * w), v_next


def error_transition(r: np.ndarray, w: np.ndarray, f: np.ndarray, dt: float) -> np.ndarray:
    """Exact Jacobian ``F = d dx+ / d dx`` of :func:`propagate_nominal` at the estimate.

    ``r`` is ``R_hat`` at the start of the step, ``w`` and ``f`` the bias-corrected mean rate and specific
    force, ``M = Exp(w dt / 2)``. Non-identity blocks:

        dtheta+ = Exp(-w dt) dtheta - dt J_r(w dt) db_g
        dv+     = dv - dt R (M f)^ dtheta + (dt^2 / 2) R M f^ J_r(w dt / 2) db_g - dt R M db_a
    """
    phi = dt * w
    e = exp_so3(phi)
    m = exp_so3(0.5 * phi)
    rm = r @ m
    f_big = np.eye(N_ERR)
    f_big[0:3, 0:3] = e.T
    f_big[0:3, 6:9] = -dt * right_jacobian(phi)
    f_big[3:6, 0:3] = -dt * (r @ skew(m @ f))
    f_big[3:6, 6:9] = (0.5 * dt * dt) * (rm @ skew(f) @ right_jacobian(0.5 * phi))
    f_big[3:6, 9:12] = -dt * rm
    return f_big


def _rodrigues_like(alpha: float, beta: float, gamma: float, x: float, y: float, z: float) -> np.ndarray:
    """``alpha I + beta K + gamma K^2`` for ``K = skew((x, y, z))``, with ``K^2 = u u^T - |u|^2 I``."""
    n2 = x * x + y * y + z * z
    d = alpha - gamma * n2
    gxy, gxz, gyz = gamma * x * y, gamma * x * z, gamma * y * z
    bx, by, bz = beta * x, beta * y, beta * z
    return np.array(
        [
            [d + gamma * x * x, gxy - bz, gxz + by],
            [gxy + bz, d + gamma * y * y, gyz - bx],
            [gxz - by, gyz + bx, d + gamma * z * z],
        ]
    )


def predict_step(
    q: np.ndarray,
    v: np.ndarray,
    b_g: np.ndarray,
    b_a: np.ndarray,
    gyro: np.ndarray,
    accel: np.ndarray,
    dt: float,
    gravity: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(q+, v+, F)``: :func:`propagate_nominal` and :func:`error_transition` in one pass (the filter's hot
    path: scalar closed forms, few numpy calls; equal to the two reference functions, see the tests)."""
    f = accel - b_a
    r = quat_to_rot_fast(q)
    hdt = 0.5 * dt
    hx, hy, hz = hdt * float(gyro[0] - b_g[0]), hdt * float(gyro[1] - b_g[1]), hdt * float(gyro[2] - b_g[2])
    h2 = hx * hx + hy * hy + hz * hz  # h = phi / 2
    if h2 < 1e-12:
        a, b, c = 1.0 - h2 / 6.0, 0.5 - h2 / 24.0, 1.0 / 6.0 - h2 / 120.0
        ch = 1.0 - 0.5 * h2
        b2, c2 = 0.5 - 4.0 * h2 / 24.0, 1.0 / 6.0 - 4.0 * h2 / 120.0  # same, at phi = 2 h
    else:
        th = math.sqrt(h2)
        sn, ch = math.sin(th), math.cos(th)
        a, b, c = sn / th, (1.0 - ch) / h2, (th - sn) / (h2 * th)
        tp, p2 = 2.0 * th, 4.0 * h2
        b2, c2 = (1.0 - math.cos(tp)) / p2, (tp - math.sin(tp)) / (p2 * tp)
    m = _rodrigues_like(1.0, a, b, hx, hy, hz)  # Exp(phi / 2)
    jr_half = _rodrigues_like(1.0, -b, c, hx, hy, hz)  # J_r(phi / 2)
    jr = _rodrigues_like(1.0, -2.0 * b2, 4.0 * c2, hx, hy, hz)  # J_r(phi), K(phi) = 2 K(h)
    rm = r @ m
    mf = m @ f
    fb = _EYE12.copy()
    fb[0:3, 0:3] = (m @ m).T
    fb[0:3, 6:9] = -dt * jr
    fb[3:6, 0:3] = -dt * (r @ skew(mf))
    fb[3:6, 6:9] = (0.5 * dt * dt) * (rm @ skew(f) @ jr_half)
    fb[3:6, 9:12] = -dt * rm
    v_next = v + dt * (r @ mf)
    v_next[2] += dt * gravity
    # q * Exp(phi); the quaternion of Exp(phi) is (cos|h|, sin|h| h / |h|)
    return _times_unit(q, ch, a * hx, a * hy, a * hz), v_next, fb


def process_noise(
    dt: float, gyro_noise: float, accel_noise: float, gyro_bias_walk: float, accel_bias_walk: float
) -> np.ndarray:
    """Discrete ``Q_d`` (diagonal) for densities: gyro (rad/s/sqrt(Hz)), accel (m/s^2/sqrt(Hz)), and bias
    random walks (rad/s/sqrt(s), m/s^2/sqrt(s)). The velocity block is ``R M sigma^2 M^T R^T = sigma^2 I``."""
    d = np.empty(N_ERR)
    d[0:3] = gyro_noise * gyro_noise * dt
    d[3:6] = accel_noise * accel_noise * dt
    d[6:9] = gyro_bias_walk * gyro_bias_walk * dt
    d[9:12] = accel_bias_walk * accel_bias_walk * dt
    return np.diag(d)


# -- measurement models ---------------------------------------------------------------------------

H_ATTITUDE = np.hstack((np.eye(3), np.zeros((3, 9))))
H_VELOCITY_NED = np.hstack((np.zeros((3, 3)), np.eye(3), np.zeros((3, 6))))


def attitude_residual(q_hat: np.ndarray, q_meas: np.ndarray) -> np.ndarray:
    """Innovation of an attitude quaternion measurement: ``Log(R_hat^T R_meas)`` (body frame, rad).

    With ``R_meas = R Exp(n)`` and ``R = R_hat Exp(dtheta)`` it is ``dtheta + n`` to first order, so the
    Jacobian is :data:`H_ATTITUDE`."""
    aw, ax, ay, az = float(q_hat[0]), -float(q_hat[1]), -float(q_hat[2]), -float(q_hat[3])
    bw, bx, by, bz = float(q_meas[0]), float(q_meas[1]), float(q_meas[2]), float(q_meas[3])
    ew = aw * bw - ax * bx - ay * by - az * bz  # q_hat^-1 * q_meas
    ex = aw * bx + ax * bw + ay * bz - az * by
    ey = aw * by - ax * bz + ay * bw + az * bx
    ez = aw * bz + ax * by - ay * bx + az * bw
    if ew < 0.0:
        ew, ex, ey, ez = -ew, -ex, -ey, -ez
    s = math.sqrt(ex * ex + ey * ey + ez * ez)
    k = 2.0 if s < 1e-12 else 2.0 * math.atan2(s, ew) / s
    return np.array([k * ex, k * ey, k * ez])


def velocity_body_predict(r: np.ndarray, v_ned: np.ndarray) -> np.ndarray:
    """Predicted body-frame velocity ``R_hat^T v_hat`` (ODOMETRY-style body velocity)."""
    return r.T @ v_ned


def velocity_body_jacobian(r: np.ndarray, v_ned: np.ndarray) -> np.ndarray:
    """``d(R^T v)/d dx = [ (R^T v)^, R^T, 0, 0 ]`` for the right perturbation."""
    h = np.zeros((3, N_ERR))
    h[:, 0:3] = skew(r.T @ v_ned)
    h[:, 3:6] = r.T
    return h


# -- error-state bookkeeping ----------------------------------------------------------------------


def inject(
    q: np.ndarray, v: np.ndarray, b_g: np.ndarray, b_a: np.ndarray, dx: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``x boxplus dx``: the nominal state corrected by an error-state estimate."""
    return quat_times_exp(q, dx[0:3]), v + dx[3:6], b_g + dx[6:9], b_a + dx[9:12]


def reset_jacobian(dtheta: np.ndarray) -> np.ndarray:
    """``G = d dx_new / d dx_old`` after injecting ``dtheta`` (``P <- G P G^T``), first order."""
    g = np.eye(N_ERR)
    g[0:3, 0:3] = reset_jacobian_attitude(dtheta)
    return g


def reset_jacobian_attitude(dtheta: np.ndarray) -> np.ndarray:
    """The attitude block ``I - dtheta^ / 2`` of :func:`reset_jacobian` (the only non-identity block)."""
    return _rodrigues_like(1.0, -0.5, 0.0, float(dtheta[0]), float(dtheta[1]), float(dtheta[2]))


def state_error(
    q_true: np.ndarray,
    v_true: np.ndarray,
    bg_true: np.ndarray,
    ba_true: np.ndarray,
    q_hat: np.ndarray,
    v_hat: np.ndarray,
    bg_hat: np.ndarray,
    ba_hat: np.ndarray,
) -> np.ndarray:
    """``x_true boxminus x_hat`` in the filter's error coordinates (for NEES)."""
    return np.concatenate((attitude_residual(q_hat, q_true), v_true - v_hat, bg_true - bg_hat, ba_true - ba_hat))


def output_jacobian(r: np.ndarray, v_ned: np.ndarray) -> np.ndarray:
    """``J`` mapping ``dx`` to the output error ``(dtheta, dV_body, dOmega)``: ``dV_body = (R^T v)^ dtheta +
    R^T dv`` and ``dOmega = -db_g`` (plus the gyro's own white noise, added by the caller)."""
    j = np.zeros((9, N_ERR))
    j[0:3, 0:3] = _I3
    j[3:6, 0:3] = skew(r.T @ v_ned)
    j[3:6, 3:6] = r.T
    j[6:9, 6:9] = -_I3
    return j


__all__ = [
    "ATT",
    "BA",
    "BG",
    "H_ATTITUDE",
    "H_VELOCITY_NED",
    "N_ERR",
    "VEL",
    "attitude_residual",
    "error_transition",
    "exp_so3",
    "inject",
    "output_jacobian",
    "predict_step",
    "process_noise",
    "propagate_nominal",
    "quat_times_exp",
    "reset_jacobian",
    "reset_jacobian_attitude",
    "right_jacobian",
    "so3_exp",
    "so3_log",
    "state_error",
    "velocity_body_jacobian",
    "velocity_body_predict",
]
