"""Error-state (multiplicative) EKF for attitude, NED velocity, gyro bias and accelerometer bias.

The covariance algebra runs on filterpy (12-dimensional error state, ``x`` kept at zero between steps): the
nonlinear parts - nominal propagation, innovations, Jacobians - are ours (:mod:`estimator.models`), and what is
left for the error state is a *linear* Kalman step, so the class that fits is
:class:`filterpy.kalman.KalmanFilter`: ``predict(F=F, Q=Q)`` and ``update(y, R=R, H=H)`` (Joseph form), with
``inv = numpy.linalg.inv``. (``ExtendedKalmanFilter.update`` computes the same but through callables and
``scipy.linalg.inv``, about 10 us slower per predict+update; the algebra is identical.)
After each update the error estimate is injected into the nominal state and ``P <- G P G^T``.

Timing. Every sample is processed at its own timestamp, never at its arrival time:

- IMU samples (>= 200 Hz) define *steps* ``(t_prev, t]``; the rate and specific force inside a step are the
  linear interpolation of the two bracketing samples (so a step uses their mean);
- a measurement stamped inside the newest step waits (``pending``) for the IMU sample that closes its step,
  then is fused after propagating exactly to its stamp;
- a measurement stamped *before* the newest IMU sample (latency) is inserted into the stored history and the
  filter is replayed from the snapshot before it (buffer + replay, ``max_delay`` deep);
- when the IMU is silent for ``imu_timeout`` while measurements keep arriving, *virtual* steps holding the
  last IMU sample are created at the measurements' stamps, with extra process noise (``gap_*_walk``); the
  same noise is added to any step longer than ``imu_gap``.

Robustness: NaN/inf samples, duplicates and out-of-order samples (per source) are dropped and counted;
innovations with NIS above the chi-square ``gate_probability`` quantile are rejected and counted, and a source
rejected ``gate_reset_count`` times in a row is re-acquired with an inflated covariance; a persistent
backwards jump of the IMU clock (``clock_reset_samples`` samples) is accepted as a new time base. ``P`` is
symmetrised after every step and update. Pure computation: no I/O, no clock.
"""

from __future__ import annotations

import bisect
import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
from filterpy.kalman import KalmanFilter

from estimator.config import EstimatorConfig, chi2_ppf
from estimator.models import (
    E3,
    H_ATTITUDE,
    H_VELOCITY_NED,
    N_ERR,
    attitude_residual,
    error_transition,
    exp_so3,
    inject,
    output_jacobian,
    predict_step,
    quat_times_exp,
    quat_to_rot_fast,
    reset_jacobian_attitude,
    velocity_body_jacobian,
    velocity_body_predict,
)

_ZERO3 = np.zeros(3)
_SOURCE_REORDER = 3  # consecutive older stamps from one source before its newest stamp is distrusted
_FROZEN_SIGMA = 1e-6  # 1-sigma of b_a when estimate_accel_bias is off: b_a stays ~0, P stays positive definite


@dataclass(frozen=True)
class StateEstimate:
    """What the controller consumes (Remark 3.1): ``R`` (body -> NED), ``V`` (body FRD), ``Omega`` (body).

    ``covariance`` is 9x9 over ``(dtheta, dV, dOmega)``: ``dtheta`` the body-frame attitude error
    (``R_true = R Exp(dtheta)``), then body velocity and body rate errors. ``degraded`` lists the states
    (``attitude``, ``velocity``, ``omega``) not backed by their sensors; ``missing`` lists the sources
    (``imu``, ``attitude``, ``velocity``, ``clock``) behind that."""

    t: float
    rotation: np.ndarray
    velocity: np.ndarray
    omega: np.ndarray
    covariance: np.ndarray
    degraded: tuple[str, ...] = ()
    missing: tuple[str, ...] = ()
    quaternion: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    velocity_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gyro_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    accel_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    position: np.ndarray | None = None  # NED, passed through by adapters that receive it (not estimated)


class _Meas:
    __slots__ = ("decision", "kind", "nis", "seq", "t", "z")

    def __init__(self, t: float, seq: int, kind: str, z: np.ndarray) -> None:
        self.t = t
        self.seq = seq
        self.kind = kind
        self.z = z
        self.decision: str | None = None  # None until first processed; then accept / reject / reset
        self.nis = math.nan


class _Step:
    """IMU sample closing the interval ``(t_prev, t]``, the measurements inside it, and the state at ``t``."""

    __slots__ = ("P", "accel", "ba", "bg", "gyro", "meas", "q", "t", "v", "virtual")

    def __init__(self, t: float, gyro: np.ndarray | None, accel: np.ndarray | None, virtual: bool) -> None:
        self.t = t
        self.gyro = gyro
        self.accel = accel
        self.virtual = virtual
        self.meas: list[_Meas] = []
        self.q = self.v = self.bg = self.ba = self.P = None


_SOURCES = ("attitude", "velocity", "velocity_body")
_KIND_ORDER = {k: i for i, k in enumerate(_SOURCES)}


def _meas_order(m: _Meas) -> tuple[float, int, int]:
    """Fusion order inside a step: by stamp, then by source, then by arrival - so that the result does not
    depend on the sources' relative latencies."""
    return (m.t, _KIND_ORDER[m.kind], m.seq)


class ErrorStateEkf:
    """The filter. Feed it with :meth:`push_imu`, :meth:`push_attitude`, :meth:`push_velocity_ned`
    (and :meth:`push_velocity_body`), in arrival order, and read :meth:`estimate` at any time."""

    def __init__(self, config: EstimatorConfig | None = None, *, record_nis: bool = False) -> None:
        self.cfg = cfg = config or EstimatorConfig()
        self.kf = KalmanFilter(dim_x=N_ERR, dim_z=3)
        self.kf.inv = np.linalg.inv  # 3x3 innovation covariances
        self.kf.x = np.zeros(N_ERR)  # 1-D so that filterpy's x + K y stays a vector
        self.counters: Counter[str] = Counter()
        self.record_nis = record_nis
        self.nis: dict[str, list[float]] = {k: [] for k in _SOURCES}
        self._gate = chi2_ppf(cfg.gate_probability, 3)
        self._r_att = cfg.attitude_noise**2 * np.eye(3)
        self._r_vel = cfg.velocity_noise**2 * np.eye(3)
        self._q_density = np.concatenate(
            (
                np.full(3, cfg.gyro_noise_density**2),
                np.full(3, cfg.accel_noise_density**2),
                np.full(3, cfg.gyro_bias_random_walk**2),
                np.full(3, cfg.accel_bias_random_walk**2 if cfg.estimate_accel_bias else 0.0),
            )
        )
        self._gap_density = np.concatenate(
            (np.full(3, cfg.gap_attitude_walk**2), np.full(3, cfg.gap_velocity_walk**2), np.zeros(6))
        )
        self._x_zero = np.zeros(N_ERR)
        self._q_cache: dict[tuple[float, bool], np.ndarray] = {}
        self.initialized = False
        self._reset_bookkeeping()

    # -- set-up -------------------------------------------------------------------------------------
    def _reset_bookkeeping(self) -> None:
        self._steps: list[_Step] = []
        self._times: list[float] = []
        self._pending: list[_Meas] = []
        self._seq = 0
        self._last_src: dict[str, float] = {}
        self._last_imu_t = -math.inf  # newest *real* IMU sample
        self._t_start = -math.inf  # alignment / time-base start (acts as an IMU sample for the timeout)
        self._last_gyro = _ZERO3
        self._imu_dt = math.nan
        self._backwards = 0
        self._since_imu = 0  # measurements received since the newest real IMU sample
        self._src_backwards: Counter[str] = Counter()
        self._rejects: Counter[str] = Counter()

    def initialize(
        self,
        t: float,
        quaternion: np.ndarray,
        velocity_ned: np.ndarray,
        gyro_bias: np.ndarray | None = None,
        accel_bias: np.ndarray | None = None,
        covariance: np.ndarray | None = None,
    ) -> None:
        """Start (or restart) at time ``t`` from an alignment; ``covariance`` defaults to the config's
        ``init_*_sigma``."""
        cfg = self.cfg
        self._reset_bookkeeping()
        q = np.asarray(quaternion, dtype=float)
        self.q = quat_times_exp(q / np.linalg.norm(q), _ZERO3)
        self.v = np.array(velocity_ned, dtype=float)
        self.bg = np.zeros(3) if gyro_bias is None else np.array(gyro_bias, dtype=float)
        self.ba = np.zeros(3) if accel_bias is None else np.array(accel_bias, dtype=float)
        if covariance is None:
            sig = np.concatenate(
                (
                    np.full(3, cfg.init_attitude_sigma),
                    np.full(3, cfg.init_velocity_sigma),
                    np.full(3, cfg.init_gyro_bias_sigma),
                    np.full(3, cfg.init_accel_bias_sigma if cfg.estimate_accel_bias else _FROZEN_SIGMA),
                )
            )
            covariance = np.diag(sig**2)
        self.kf.P = np.array(covariance, dtype=float)
        self.kf.x = np.zeros(N_ERR)
        anchor = _Step(float(t), None, None, False)
        self._t_start = anchor.t
        self._store(anchor)
        self._steps.append(anchor)
        self._times.append(anchor.t)
        self.initialized = True

    # -- state snapshots ----------------------------------------------------------------------------
    @property
    def t(self) -> float:
        return self._steps[-1].t if self._steps else math.nan

    @property
    def P(self) -> np.ndarray:
        return self.kf.P

    # Snapshots hold references, not copies: every operation rebinds q, v, b_g, b_a and P to new arrays
    # (filterpy's predict/update do too), and the only in-place write (the reset in _fuse) is to the fresh P
    # that filterpy's update has just returned. The exact-replay test guards this.
    def _store(self, s: _Step) -> None:
        s.q, s.v, s.bg, s.ba, s.P = self.q, self.v, self.bg, self.ba, self.kf.P

    def _load(self, s: _Step) -> None:
        self.q, self.v, self.bg, self.ba = s.q, s.v, s.bg, s.ba
        self.kf.P = s.P

    # -- propagation --------------------------------------------------------------------------------
    def _predict(self, dt: float, gyro: np.ndarray, accel: np.ndarray, gap: bool) -> None:
        if dt <= 0.0:
            return
        kf = self.kf
        self.q, self.v, f_mat = predict_step(self.q, self.v, self.bg, self.ba, gyro, accel, dt, self.cfg.gravity)
        key = (dt, gap)
        q_mat = self._q_cache.get(key)
        if q_mat is None:
            q_diag = self._q_density * dt
            if gap:
                q_diag = q_diag + self._gap_density * dt
            q_mat = np.diag(q_diag)
            if len(self._q_cache) > 64:
                self._q_cache.clear()
            self._q_cache[key] = q_mat
        kf.predict(F=f_mat, Q=q_mat)

    def _run_step(self, prev: _Step, step: _Step) -> None:
        """Propagate from ``prev`` (state loaded) through ``step``, fusing its measurements in time order.
        Inside the step the IMU readings are the linear interpolation of its two samples, so a sub-interval
        uses their value at its midpoint."""
        t0, t1 = prev.t, step.t
        g1, a1 = step.gyro, step.accel
        g0 = prev.gyro if prev.gyro is not None else g1
        a0 = prev.accel if prev.accel is not None else a1
        span = t1 - t0
        gap = step.virtual or prev.virtual or span > self.cfg.imu_gap
        tc = t0
        for m in step.meas:
            if m.t > tc:
                if tc == t0 and m.t == t1:
                    self._predict(span, 0.5 * (g0 + g1), 0.5 * (a0 + a1), gap)
                else:
                    mid = (0.5 * (tc + m.t) - t0) / span
                    self._predict(m.t - tc, g0 + mid * (g1 - g0), a0 + mid * (a1 - a0), gap)
                tc = m.t
            self._fuse(m)
        if tc == t0:  # no measurement inside: the whole step with the mean of its two samples
            self._predict(span, 0.5 * (g0 + g1), 0.5 * (a0 + a1), gap)
        elif t1 > tc:
            mid = (0.5 * (tc + t1) - t0) / span
            self._predict(t1 - tc, g0 + mid * (g1 - g0), a0 + mid * (a1 - a0), gap)
        p = self.kf.P
        self.kf.P = 0.5 * (p + p.T)  # once per step: predictions and Joseph updates are symmetric to rounding
        self._store(step)

    def _append_step(self, step: _Step) -> None:
        """Close the newest step with ``step``: take the pending measurements inside it and run it."""
        inside = [m for m in self._pending if m.t <= step.t]
        if inside:
            self._pending = [m for m in self._pending if m.t > step.t]
            step.meas = sorted(inside, key=_meas_order)
        self._run_step(self._steps[-1], step)
        self._steps.append(step)
        self._times.append(step.t)
        horizon = step.t - self.cfg.max_delay
        k = bisect.bisect_left(self._times, horizon) - 1  # keep one step at or before the horizon
        if k > 0:
            del self._steps[:k]
            del self._times[:k]

    def _replay_from(self, k: int) -> None:
        """Re-run steps ``k..`` from the snapshot of step ``k - 1``."""
        self.counters["replays"] += 1
        self._load(self._steps[k - 1])
        for i in range(k, len(self._steps)):
            self._run_step(self._steps[i - 1], self._steps[i])

    # -- inputs ---------------------------------------------------------------------------------------
    def push_imu(self, t: float, gyro: np.ndarray, accel: np.ndarray) -> bool:
        """An IMU sample (rate rad/s and specific force m/s^2, body FRD) stamped ``t``. True if used."""
        gyro = np.asarray(gyro, dtype=float)
        accel = np.asarray(accel, dtype=float)
        if not (math.isfinite(t) and math.isfinite(float(gyro @ gyro) + float(accel @ accel))):
            self.counters["imu_nonfinite"] += 1
            return False
        if not self.initialized:
            self.counters["imu_before_init"] += 1
            return False
        last = self._steps[-1].t
        if t == last and len(self._steps) == 1 and self._steps[0].gyro is None:
            self._steps[0].gyro, self._steps[0].accel = gyro, accel  # first sample at the alignment time
            self._last_imu_t, self._last_gyro = t, gyro
            self.counters["imu"] += 1
            return True
        if t == self._last_imu_t:
            self.counters["imu_duplicate"] += 1
            return False
        if t <= last:
            if t > self._last_imu_t:  # older than a virtual step, newer than the last real sample: late
                self.counters["imu_late"] += 1
                return False
            self.counters["imu_out_of_order"] += 1
            self._backwards += 1
            if self._backwards >= self.cfg.clock_reset_samples:
                self._clock_reset(t, gyro, accel)
                return True
            return False
        self._backwards = 0
        if math.isfinite(self._last_imu_t) and t - last > self.cfg.max_imu_outage:
            # a forward jump of the IMU clock (or an outage longer than we are willing to dead-reckon)
            self.counters["imu_time_jump"] += 1
            self._clock_reset(t, gyro, accel, lost=self.cfg.max_imu_outage)
            return True
        if math.isfinite(self._last_imu_t):
            self._imu_dt = t - self._last_imu_t
        self._since_imu = 0
        self._append_step(_Step(t, gyro, accel, False))
        self._last_imu_t = t
        self._last_gyro = gyro
        self.counters["imu"] += 1
        return True

    def _clock_reset(self, t: float, gyro: np.ndarray, accel: np.ndarray, lost: float | None = None) -> None:
        """Accept a new IMU time base: keep the state, widen P over the time lost meanwhile."""
        if lost is None:
            lost = self._backwards * (self._imu_dt if math.isfinite(self._imu_dt) else self.cfg.imu_gap)
        q, v, bg, ba, p = self.q, self.v, self.bg, self.ba, self.kf.P
        self.counters["clock_resets"] += 1
        self._reset_bookkeeping()
        self.kf.P = p + np.diag(self._gap_density * lost)
        self.q, self.v, self.bg, self.ba = q, v, bg, ba
        anchor = _Step(t, gyro, accel, False)
        self._store(anchor)
        self._steps.append(anchor)
        self._times.append(t)
        self._last_imu_t = t
        self._last_gyro = gyro

    def _held_imu(self) -> tuple[np.ndarray, np.ndarray]:
        """The newest IMU sample, or (before any) the readings of a vehicle at rest in this attitude."""
        last = self._steps[-1]
        if last.gyro is not None:
            return last.gyro, last.accel
        return self.bg.copy(), self.ba - self.cfg.gravity * (quat_to_rot_fast(self.q).T @ E3)

    def push_attitude(self, t: float, quaternion: np.ndarray) -> str:
        """An attitude quaternion (w, x, y, z; body -> NED) describing time ``t``. Returns what became of it:
        accept / reject / reset (gated), pending (waits for the IMU sample closing its step), or why it was
        dropped (nonfinite, invalid, duplicate, out_of_order, too_old, future, not_initialized)."""
        q = np.asarray(quaternion, dtype=float)
        if q.shape != (4,):
            self.counters["attitude_invalid"] += 1
            return "invalid"
        n2 = float(q @ q)
        if math.isfinite(n2) and not 0.25 < n2 < 2.25:
            self.counters["attitude_invalid"] += 1
            return "invalid"
        return self._push_meas(t, "attitude", q / math.sqrt(n2) if math.isfinite(n2) else q, n2)

    def push_velocity_ned(self, t: float, velocity_ned: np.ndarray) -> str:
        """A NED velocity (m/s, LOCAL_POSITION_NED vx vy vz) describing time ``t``; returns as push_attitude."""
        return self._push_vec3(t, "velocity", velocity_ned)

    def push_velocity_body(self, t: float, velocity_body: np.ndarray) -> str:
        """A body-frame velocity (m/s, ODOMETRY-style, same noise as ``velocity_noise``) at time ``t``."""
        return self._push_vec3(t, "velocity_body", velocity_body)

    def _push_vec3(self, t: float, kind: str, z: np.ndarray) -> str:
        z = np.asarray(z, dtype=float)
        if z.shape != (3,):
            self.counters[f"{kind}_invalid"] += 1
            return "invalid"
        return self._push_meas(t, kind, z)

    def _push_meas(self, t: float, kind: str, z: np.ndarray, sq: float | None = None) -> str:
        if not (math.isfinite(t) and math.isfinite(float(z @ z) if sq is None else sq)):
            self.counters[f"{kind}_nonfinite"] += 1
            return "nonfinite"
        if not self.initialized:
            self.counters[f"{kind}_before_init"] += 1
            return "not_initialized"
        last = self._last_src.get(kind, -math.inf)
        if t == last:
            self.counters[f"{kind}_duplicate"] += 1
            return "duplicate"
        if t < last:
            self._src_backwards[kind] += 1
            if self._src_backwards[kind] < _SOURCE_REORDER or t <= self._steps[0].t:
                self.counters[f"{kind}_out_of_order"] += 1
                return "out_of_order"
            # the source keeps sending older stamps: its newest one was the odd one (a forward glitch) -
            # forget it (if still pending) and follow the source again
            self._pending = [p for p in self._pending if not (p.kind == kind and p.t > t)]
            self.counters[f"{kind}_reordered"] += 1
        self._src_backwards[kind] = 0
        at_anchor = t == self._steps[0].t and len(self._steps) == 1
        if t <= self._steps[0].t and not at_anchor:
            self.counters[f"{kind}_too_old"] += 1
            return "too_old"
        newest = self._steps[-1].t
        if t - max(newest, self._last_imu_t, self._t_start) > self.cfg.max_imu_outage:
            self.counters[f"{kind}_future"] += 1  # a stamp from the future: drop it (and keep the source order)
            return "future"
        self._last_src[kind] = t
        self._since_imu += 1
        m = _Meas(t, self._seq, kind, z)
        self._seq += 1
        if at_anchor:  # at the alignment time, before any IMU step: fuse right there
            self._fuse(m)
            self._store(self._steps[0])
            return m.decision or "pending"
        if t > newest:
            silent = t - max(self._last_imu_t, self._t_start) > self.cfg.imu_timeout
            if silent and self._since_imu >= 2:
                # the IMU is silent (and not just one odd stamp): advance on a virtual step holding the last sample
                gyro, accel = self._held_imu()
                self._pending.append(m)
                self._append_step(_Step(t, gyro, accel, True))
                self.counters["virtual_steps"] += 1
            else:
                self._pending.append(m)
                return "pending"
        else:
            k = bisect.bisect_left(self._times, t)  # first step with t_step >= t (k >= 1)
            step = self._steps[k]
            step.meas.append(m)
            step.meas.sort(key=_meas_order)
            self.counters[f"{kind}_delayed"] += 1
            self._replay_from(k)
        return m.decision or "pending"

    # -- measurement update -------------------------------------------------------------------------
    def _fuse(self, m: _Meas) -> None:
        """Gate (first time only; replays reuse the decision), update through filterpy, inject, reset."""
        if m.kind == "attitude":
            y = attitude_residual(self.q, m.z)
            h, r_m, blk = H_ATTITUDE, self._r_att, slice(0, 3)
        elif m.kind == "velocity":
            y = m.z - self.v
            h, r_m, blk = H_VELOCITY_NED, self._r_vel, slice(3, 6)
        else:  # velocity_body
            r = quat_to_rot_fast(self.q)
            y = m.z - velocity_body_predict(r, self.v)
            h, r_m, blk = velocity_body_jacobian(r, self.v), self._r_vel, slice(3, 6)
        kf = self.kf
        p_prior = kf.P  # filterpy rebinds P on update, so this reference stays the prior
        if m.decision == "reset":
            kf.P = self._inflated(p_prior, blk, y)
        if m.decision == "reject":
            return
        kf.x = self._x_zero
        kf.update(y, R=r_m, H=h)
        if m.decision is None:  # first time: NIS from filterpy's S^-1, then decide
            nis = float(y @ kf.SI @ y)
            m.nis = nis
            if self.record_nis:
                self.nis[m.kind].append(nis)
            if math.isfinite(nis) and nis <= self._gate:
                m.decision = "accept"
                self._rejects[m.kind] = 0
            elif math.isfinite(nis) and self._rejects[m.kind] + 1 >= self.cfg.gate_reset_count:
                m.decision = "reset"
                self._rejects[m.kind] = 0
                self.counters[f"{m.kind}_gate_resets"] += 1
                kf.P = self._inflated(p_prior, blk, y)
                kf.x = np.zeros(N_ERR)
                kf.update(y, R=r_m, H=h)
            else:
                m.decision = "reject"
                self._rejects[m.kind] += 1
                self.counters[f"{m.kind}_rejected"] += 1
                kf.P = p_prior
                kf.x = np.zeros(N_ERR)
                return
            self.counters[m.kind] += 1
        dx = kf.x  # filterpy rebinds x (x + K y), so _x_zero itself is never modified
        kf.x = self._x_zero
        self.q, self.v, self.bg, self.ba = inject(self.q, self.v, self.bg, self.ba, dx)
        # reset P <- G P G^T with G = blockdiag(I - dtheta^/2, I): only the attitude rows and columns change
        g3 = reset_jacobian_attitude(dx[0:3])
        p = kf.P  # Joseph form and G P G^T keep P symmetric to rounding; _predict re-symmetrises each step
        p[0:3, :] = g3 @ p[0:3, :]
        p[:, 0:3] = p[:, 0:3] @ g3.T

    @staticmethod
    def _inflated(p: np.ndarray, blk: slice, y: np.ndarray) -> np.ndarray:
        """Re-acquisition after persistent gating: widen the state block by the innovation itself."""
        p = p.copy()
        p[blk, blk] += np.diag(y * y)
        return p

    # -- outputs --------------------------------------------------------------------------------------
    def missing(self, t_now: float) -> tuple[str, ...]:
        """Sources not heard from recently enough at ``t_now`` (and ``clock`` for time-base trouble)."""
        if not self.initialized:
            return ("imu", "attitude", "velocity")
        cfg = self.cfg
        out = []
        clock = self._backwards > 0 or t_now < self._steps[-1].t - cfg.imu_timeout
        if clock or t_now - self._last_imu_t > cfg.imu_timeout:
            out.append("imu")
        if t_now - self._last_src.get("attitude", -math.inf) > cfg.attitude_timeout:
            out.append("attitude")
        last_vel = max(self._last_src.get("velocity", -math.inf), self._last_src.get("velocity_body", -math.inf))
        if t_now - last_vel > cfg.velocity_timeout:
            out.append("velocity")
        if clock:
            out.append("clock")
        return tuple(out)

    def degraded(self, t_now: float, p: np.ndarray | None = None) -> tuple[str, ...]:
        miss = self.missing(t_now)
        p = self.kf.P if p is None else p
        out = []
        att_sigma = math.sqrt(max(float(np.max(np.diag(p)[0:3])), 0.0))
        vel_sigma = math.sqrt(max(float(np.max(np.diag(p)[3:6])), 0.0))
        if "imu" in miss or "attitude" in miss or att_sigma > self.cfg.max_attitude_sigma:
            out.append("attitude")
        if "imu" in miss or "velocity" in miss or vel_sigma > self.cfg.max_velocity_sigma:
            out.append("velocity")
        if "imu" in miss:
            out.append("omega")
        return tuple(out)

    def extrapolate(self, t_now: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(q, v_ned, P)`` (P: full 12x12) at ``t_now``, extrapolated from the newest step with the held IMU
        sample when ``t_now`` is later (at most 1 s); the newest step itself otherwise."""
        q, v, p = self.q, self.v, self.kf.P
        dt = min(t_now - self._steps[-1].t, 1.0)
        if dt > 0.0:
            gyro, accel = self._held_imu()
            w, f = gyro - self.bg, accel - self.ba
            r = quat_to_rot_fast(q)
            fm = error_transition(r, w, f, dt)
            q_diag = (self._q_density + (self._gap_density if dt > self.cfg.imu_gap else 0.0)) * dt
            p = fm @ p @ fm.T + np.diag(q_diag)
            v = v + dt * (r @ (exp_so3(0.5 * dt * w) @ f)) + (dt * self.cfg.gravity) * E3
            q = quat_times_exp(q, dt * w)
        return q, v, p

    def estimate(self, t_now: float | None = None) -> StateEstimate:
        """The estimate at ``t_now`` (default: the newest step's time), see :meth:`extrapolate`. Pure read."""
        if not self.initialized:
            raise RuntimeError("ErrorStateEkf.estimate() before initialize()")
        last = self._steps[-1]
        t_now = last.t if t_now is None else float(t_now)
        q, v, p = self.extrapolate(t_now)
        r = quat_to_rot_fast(q)
        j = output_jacobian(r, v)
        cov = j @ p @ j.T
        gyro_var = self.cfg.gyro_noise_density**2 / (self._imu_dt if self._imu_dt > 0 else self.cfg.imu_gap)
        cov[6:9, 6:9] += gyro_var * np.eye(3)
        omega = self._last_gyro - self.bg if last.gyro is not None else -self.bg
        return StateEstimate(
            t=t_now,
            rotation=r,
            velocity=r.T @ v,
            omega=omega,
            covariance=0.5 * (cov + cov.T),
            degraded=self.degraded(t_now, p),
            missing=self.missing(t_now),
            quaternion=q.copy(),
            velocity_ned=v.copy(),
            gyro_bias=self.bg.copy(),
            accel_bias=self.ba.copy(),
        )
