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

from offboard.core.geometry import so3_exp, so3_log

N_ERR = 12
E3 = np.array([0.0, 0.0, 1.0])
_I3 = np.eye(3)
_EYE12 = np.eye(N_ERR)


def skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def exp_so3(phi: np.ndarray) -> np.ndarray:
    """``Exp(phi)`` (Rodrigues), inlined for speed; equal to ``offboard.core.geometry.so3_exp``."""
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
    return np.array(quat_times_exp_floats(q, float(phi[0]), float(phi[1]), float(phi[2])))


def quat_times_exp_floats(q, px: float, py: float, pz: float) -> tuple[float, float, float, float]:
    """:func:`quat_times_exp` on floats (``q`` any sequence of 4 floats), for the filter's hot path."""
    hx, hy, hz = 0.5 * px, 0.5 * py, 0.5 * pz
    h2 = hx * hx + hy * hy + hz * hz
    if h2 < 1e-12:
        dw, a = 1.0 - 0.5 * h2, 1.0 - h2 / 6.0
    else:
        th = math.sqrt(h2)
        dw, a = math.cos(th), math.sin(th) / th
    return _times_unit(q, dw, a * hx, a * hy, a * hz)


def _times_unit(q, dw: float, dx: float, dy: float, dz: float) -> tuple[float, float, float, float]:
    """``q * (dw, dx, dy, dz)`` renormalised with ``w >= 0``, in floats (the filter's hot path)."""
    qw, qx, qy, qz = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    ow = qw * dw - qx * dx - qy * dy - qz * dz
    ox = qw * dx + qx * dw + qy * dz - qz * dy
    oy = qw * dy - qx * dz + qy * dw + qz * dx
    oz = qw * dz + qx * dy - qy * dx + qz * dw
    inv = 1.0 / math.sqrt(ow * ow + ox * ox + oy * oy + oz * oz)
    if ow < 0.0:
        inv = -inv
    return (ow * inv, ox * inv, oy * inv, oz * inv)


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


def predict_step(q, v, b_g, b_a, gyro, accel, dt: float, gravity: float) -> tuple[tuple, tuple, np.ndarray]:
    """``(q+, v+, F)``: :func:`propagate_nominal` and :func:`error_transition` in one pass, the filter's hot path.

    Inputs are sequences of floats (tuples or arrays); ``q+`` and ``v+`` come back as tuples of floats. The
    nominal maps and the non-identity rows of ``F`` are scalar closed forms (numpy's per-call overhead exceeds
    the arithmetic of 3x3 blocks), written into ``F`` with one assignment. Equal to the two reference
    functions to rounding (tests)."""
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    bgx, bgy, bgz = b_g[0], b_g[1], b_g[2]
    fx, fy, fz = accel[0] - b_a[0], accel[1] - b_a[1], accel[2] - b_a[2]
    hdt = 0.5 * dt
    hx, hy, hz = hdt * (gyro[0] - bgx), hdt * (gyro[1] - bgy), hdt * (gyro[2] - bgz)
    h2 = hx * hx + hy * hy + hz * hz  # h = phi / 2
    if h2 < 1e-12:
        a, b, c = 1.0 - h2 / 6.0, 0.5 - h2 / 24.0, 1.0 / 6.0 - h2 / 120.0
        ch = 1.0 - 0.5 * h2
        a2, b2, c2 = 1.0 - 4.0 * h2 / 6.0, 0.5 - 4.0 * h2 / 24.0, 1.0 / 6.0 - 4.0 * h2 / 120.0  # at phi = 2 h
    else:
        th = math.sqrt(h2)
        sn, ch = math.sin(th), math.cos(th)
        a, b, c = sn / th, (1.0 - ch) / h2, (th - sn) / (h2 * th)
        tp, p2 = 2.0 * th, 4.0 * h2
        sp = math.sin(tp)
        a2, b2, c2 = sp / tp, (1.0 - math.cos(tp)) / p2, (tp - sp) / (p2 * tp)
    xx, yy, zz, xy, xz, yz = hx * hx, hy * hy, hz * hz, hx * hy, hx * hz, hy * hz
    # M = Exp(h) = I + a K + b K^2 with K = h^, K^2 = h h^T - |h|^2 I
    d = 1.0 - b * h2
    m00, m01, m02 = d + b * xx, b * xy - a * hz, b * xz + a * hy
    m10, m11, m12 = b * xy + a * hz, d + b * yy, b * yz - a * hx
    m20, m21, m22 = b * xz - a * hy, b * yz + a * hx, d + b * zz
    # R (body -> NED) of the unit quaternion q
    r00, r01, r02 = 1.0 - 2.0 * (qy * qy + qz * qz), 2.0 * (qx * qy - qw * qz), 2.0 * (qx * qz + qw * qy)
    r10, r11, r12 = 2.0 * (qx * qy + qw * qz), 1.0 - 2.0 * (qx * qx + qz * qz), 2.0 * (qy * qz - qw * qx)
    r20, r21, r22 = 2.0 * (qx * qz - qw * qy), 2.0 * (qy * qz + qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy)
    ux, uy, uz = m00 * fx + m01 * fy + m02 * fz, m10 * fx + m11 * fy + m12 * fz, m20 * fx + m21 * fy + m22 * fz
    v_next = (
        v[0] + dt * (r00 * ux + r01 * uy + r02 * uz),
        v[1] + dt * (r10 * ux + r11 * uy + r12 * uz),
        v[2] + dt * (r20 * ux + r21 * uy + r22 * uz) + dt * gravity,
    )
    # Exp(phi)^T = Exp(-2 h) and J_r(phi) = I - 2 b2 K + 4 c2 K^2, J_r(phi / 2) = I - b K + c K^2
    ea, eb = -2.0 * a2, 4.0 * b2
    de = 1.0 - eb * h2
    ja, jb = -2.0 * b2, 4.0 * c2
    dj = 1.0 - jb * h2
    mdt = -dt
    # rows of M f^ are the rows of M crossed with f; then (M f^) J_r(phi / 2)
    s00, s01, s02 = m01 * fz - m02 * fy, m02 * fx - m00 * fz, m00 * fy - m01 * fx
    s10, s11, s12 = m11 * fz - m12 * fy, m12 * fx - m10 * fz, m10 * fy - m11 * fx
    s20, s21, s22 = m21 * fz - m22 * fy, m22 * fx - m20 * fz, m20 * fy - m21 * fx
    dh = 1.0 - c * h2
    j00, j01, j02 = dh + c * xx, c * xy + b * hz, c * xz - b * hy
    j10, j11, j12 = c * xy - b * hz, dh + c * yy, c * yz + b * hx
    j20, j21, j22 = c * xz + b * hy, c * yz - b * hx, dh + c * zz
    d00 = s00 * j00 + s01 * j10 + s02 * j20
    d01 = s00 * j01 + s01 * j11 + s02 * j21
    d02 = s00 * j02 + s01 * j12 + s02 * j22
    d10 = s10 * j00 + s11 * j10 + s12 * j20
    d11 = s10 * j01 + s11 * j11 + s12 * j21
    d12 = s10 * j02 + s11 * j12 + s12 * j22
    d20 = s20 * j00 + s21 * j10 + s22 * j20
    d21 = s20 * j01 + s21 * j11 + s22 * j21
    d22 = s20 * j02 + s21 * j12 + s22 * j22
    k = 0.5 * dt * dt
    # rows of R [-dt (M f)^ | I | (dt^2 / 2) (M f^) J_r(phi / 2) | -dt M]
    d00, d01, d02, d10, d11, d12 = k * d00, k * d01, k * d02, k * d10, k * d11, k * d12
    d20, d21, d22 = k * d20, k * d21, k * d22
    m00, m01, m02, m10, m11, m12 = mdt * m00, mdt * m01, mdt * m02, mdt * m10, mdt * m11, mdt * m12
    m20, m21, m22 = mdt * m20, mdt * m21, mdt * m22
    ux, uy, uz = dt * ux, dt * uy, dt * uz
    fb = _EYE12.copy()
    fb.reshape(N_ERR * N_ERR)[0:72] = [  # rows 0-5, through a flat view: cheaper than a nested list
        de + eb * xx, eb * xy - ea * hz, eb * xz + ea * hy, 0.0, 0.0, 0.0,
            mdt * (dj + jb * xx), mdt * (jb * xy - ja * hz), mdt * (jb * xz + ja * hy), 0.0, 0.0, 0.0,
        eb * xy + ea * hz, de + eb * yy, eb * yz - ea * hx, 0.0, 0.0, 0.0,
            mdt * (jb * xy + ja * hz), mdt * (dj + jb * yy), mdt * (jb * yz - ja * hx), 0.0, 0.0, 0.0,
        eb * xz - ea * hy, eb * yz + ea * hx, de + eb * zz, 0.0, 0.0, 0.0,
            mdt * (jb * xz - ja * hy), mdt * (jb * yz + ja * hx), mdt * (dj + jb * zz), 0.0, 0.0, 0.0,
        r02 * uy - r01 * uz, r00 * uz - r02 * ux, r01 * ux - r00 * uy, 1.0, 0.0, 0.0,
            r00 * d00 + r01 * d10 + r02 * d20, r00 * d01 + r01 * d11 + r02 * d21, r00 * d02 + r01 * d12 + r02 * d22,
            r00 * m00 + r01 * m10 + r02 * m20, r00 * m01 + r01 * m11 + r02 * m21, r00 * m02 + r01 * m12 + r02 * m22,
        r12 * uy - r11 * uz, r10 * uz - r12 * ux, r11 * ux - r10 * uy, 0.0, 1.0, 0.0,
            r10 * d00 + r11 * d10 + r12 * d20, r10 * d01 + r11 * d11 + r12 * d21, r10 * d02 + r11 * d12 + r12 * d22,
            r10 * m00 + r11 * m10 + r12 * m20, r10 * m01 + r11 * m11 + r12 * m21, r10 * m02 + r11 * m12 + r12 * m22,
        r22 * uy - r21 * uz, r20 * uz - r22 * ux, r21 * ux - r20 * uy, 0.0, 0.0, 1.0,
            r20 * d00 + r21 * d10 + r22 * d20, r20 * d01 + r21 * d11 + r22 * d21, r20 * d02 + r21 * d12 + r22 * d22,
            r20 * m00 + r21 * m10 + r22 * m20, r20 * m01 + r21 * m11 + r22 * m21, r20 * m02 + r21 * m12 + r22 * m22,
    ]  # fmt: skip
    # q * Exp(phi); the quaternion of Exp(phi) is (cos|h|, sin|h| h / |h|)
    return _times_unit(q, ch, a * hx, a * hy, a * hz), v_next, fb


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


def _rotation_and_body_velocity(q, v) -> tuple[tuple[float, ...], tuple[float, float, float]]:
    """``R(q)`` row by row and ``R^T v`` as floats: the common part of the hot-path terms below."""
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    r00, r01, r02 = 1.0 - 2.0 * (qy * qy + qz * qz), 2.0 * (qx * qy - qw * qz), 2.0 * (qx * qz + qw * qy)
    r10, r11, r12 = 2.0 * (qx * qy + qw * qz), 1.0 - 2.0 * (qx * qx + qz * qz), 2.0 * (qy * qz - qw * qx)
    r20, r21, r22 = 2.0 * (qx * qz - qw * qy), 2.0 * (qy * qz + qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy)
    vx, vy, vz = v[0], v[1], v[2]
    bx, by, bz = r00 * vx + r10 * vy + r20 * vz, r01 * vx + r11 * vy + r21 * vz, r02 * vx + r12 * vy + r22 * vz
    return (r00, r01, r02, r10, r11, r12, r20, r21, r22), (bx, by, bz)


def velocity_body_terms(q, v) -> tuple[tuple[float, float, float], np.ndarray]:
    """``(R^T v, H)``: :func:`velocity_body_predict` and :func:`velocity_body_jacobian` from the nominal ``q``
    and ``v`` (float sequences) in one pass, for the filter's hot path (equal to them, see the tests)."""
    (r00, r01, r02, r10, r11, r12, r20, r21, r22), (bx, by, bz) = _rotation_and_body_velocity(q, v)
    h = np.array(
        [
            [0.0, -bz, by, r00, r10, r20, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            [bz, 0.0, -bx, r01, r11, r21, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            [-by, bx, 0.0, r02, r12, r22, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ]
    )
    return (bx, by, bz), h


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


def reset_jacobian_attitude(dtheta) -> np.ndarray:
    """The attitude block ``I - dtheta^ / 2`` of :func:`reset_jacobian` (the only non-identity block); ``dtheta``
    any sequence of 3 floats."""
    hx, hy, hz = 0.5 * float(dtheta[0]), 0.5 * float(dtheta[1]), 0.5 * float(dtheta[2])
    return np.array([[1.0, hz, -hy], [-hz, 1.0, hx], [hy, -hx, 1.0]])


def innovation_nis(p: np.ndarray, y, r_var: float, h: np.ndarray | None = None, j: int = 0) -> float:
    """NIS ``y^T S^-1 y`` of a 3-dimensional innovation ``y`` with noise ``r_var I``, ``S = H P H^T + r_var I``:
    ``H`` is ``h`` (3 x 12), or with ``h`` None the selection of error states ``j..j+2`` (attitude: 0, NED
    velocity: 3), where ``H P H^T`` is just a block of ``P``. ``S^-1`` in closed form (``S`` symmetric positive
    definite)."""
    if h is None:
        s = p[j : j + 3, j : j + 3]
    else:
        s = h @ (p @ h.T)
    (a, b, c), (_, d, e), (_, _, f) = s.tolist()
    a += r_var
    d += r_var
    f += r_var
    c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
    c11, c12, c22 = a * f - c * c, b * c - a * e, a * d - b * b
    inv = 1.0 / (a * c00 + b * c01 + c * c02)
    i00, i01, i02, i11, i12, i22 = c00 * inv, c01 * inv, c02 * inv, c11 * inv, c12 * inv, c22 * inv
    y0, y1, y2 = y[0], y[1], y[2]
    return i00 * y0 * y0 + i11 * y1 * y1 + i22 * y2 * y2 + 2.0 * (i01 * y0 * y1 + i02 * y0 * y2 + i12 * y1 * y2)


def inverse_3x3(s: np.ndarray) -> np.ndarray:
    """``S^-1`` of a regular 3x3 matrix in closed form (adjugate over determinant): the innovation covariance's
    inverse in filterpy's update (``KalmanFilter.inv``), cheaper than ``numpy.linalg.inv`` on 3x3."""
    (a, b, c), (d, e, f), (g, h, i) = s.tolist()
    c00, c01, c02 = e * i - f * h, c * h - b * i, b * f - c * e
    c10, c11, c12 = f * g - d * i, a * i - c * g, c * d - a * f
    c20, c21, c22 = d * h - e * g, b * g - a * h, a * e - b * d
    k = 1.0 / (a * c00 + b * c10 + c * c20)
    return np.array([[c00 * k, c01 * k, c02 * k], [c10 * k, c11 * k, c12 * k], [c20 * k, c21 * k, c22 * k]])


def reset_covariance(p: np.ndarray, dtheta) -> np.ndarray:
    """``G P G^T`` for the error reset after injecting ``dtheta`` (:func:`reset_jacobian`), on the attitude rows
    and columns only (the other blocks of ``G`` are the identity). Writes into ``p`` and returns it."""
    g3 = reset_jacobian_attitude(dtheta)
    p[0:3, :] = g3 @ p[0:3, :]
    p[:, 0:3] = p[:, 0:3] @ g3.T
    return p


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


_OUTPUT_J_CONSTANT = output_jacobian(_I3, np.zeros(3))  # its rows but dV_body's (dtheta, dv) block


def output_terms(q, v) -> tuple[np.ndarray, tuple[float, float, float], np.ndarray]:
    """``(R, R^T v, J)``: :func:`quat_to_rot_fast`, :func:`velocity_body_predict` and :func:`output_jacobian` from
    the nominal ``q`` and ``v`` (float sequences) in one pass, for the filter's estimate (equal to them, tests)."""
    (r00, r01, r02, r10, r11, r12, r20, r21, r22), (bx, by, bz) = _rotation_and_body_velocity(q, v)
    j = _OUTPUT_J_CONSTANT.copy()
    j[3:6, 0:6] = [[0.0, -bz, by, r00, r10, r20], [bz, 0.0, -bx, r01, r11, r21], [-by, bx, 0.0, r02, r12, r22]]
    return np.array([[r00, r01, r02], [r10, r11, r12], [r20, r21, r22]]), (bx, by, bz), j


__all__ = [
    "H_ATTITUDE",
    "H_VELOCITY_NED",
    "N_ERR",
    "attitude_residual",
    "error_transition",
    "exp_so3",
    "inject",
    "innovation_nis",
    "inverse_3x3",
    "output_jacobian",
    "output_terms",
    "predict_step",
    "propagate_nominal",
    "quat_times_exp",
    "quat_times_exp_floats",
    "reset_covariance",
    "reset_jacobian",
    "reset_jacobian_attitude",
    "right_jacobian",
    "so3_exp",
    "so3_log",
    "state_error",
    "velocity_body_jacobian",
    "velocity_body_predict",
    "velocity_body_terms",
]
