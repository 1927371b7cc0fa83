"""Error-state (multiplicative) EKF for attitude, NED velocity, gyro bias and accelerometer bias.

The nonlinear parts - nominal propagation, innovations, Jacobians - are :mod:`estimator.models`; what is left
for the 12-dimensional error state (kept at zero between steps) is a *linear* Kalman step, filterpy's
``KalmanFilter``: the Joseph-form ``update(y, R, H)``, and ``predict(F, Q)``'s ``P <- F P F^T + Q`` - written
out as filterpy's own expression (the same bits, tested), as its bookkeeping for the zero error state (``F x``,
the prior copies) costs more than the product, and with the replays the filter predicts about three times
per IMU sample. The
gate's NIS comes first, from :func:`estimator.models.innovation_nis` (closed-form ``S^-1``). After each update
the error estimate is injected into the nominal state and ``P <- G P G^T``. The nominal state is kept as
tuples of floats (the hot path is scalar Python; numpy only for the 12x12 products).

Timing. Every sample is processed at its own timestamp, never at its arrival time:

- IMU samples (>= 200 Hz) define *steps* ``(t_prev, t]``; the rate and specific force inside a step are the
  linear interpolation of the two bracketing samples (so a step uses their mean);
- a measurement stamped inside the newest step waits (``pending``) for the IMU sample that closes its step,
  then is fused after propagating exactly to its stamp;
- a measurement stamped *before* the newest IMU sample (latency) is inserted into the stored history and the
  filter is replayed from the snapshot before it (buffer + replay, ``max_delay`` deep) - but only up to the
  step that contains it, which decides the measurement (gate) at once; the steps after it are re-run when the
  newest state is next needed (the next IMU sample, or any read), so several delayed measurements arriving
  between two IMU samples cost one replay of the steps after them; likewise a new step without measurements
  is first run when the newest state is needed, so the delayed measurement that often follows its IMU sample
  does not make that run a wasted one;
- when the IMU is silent for ``imu_timeout`` while measurements keep arriving, *virtual* steps holding the
  last IMU sample are created at the measurements' stamps, with extra process noise (``gap_*_walk``); the
  same noise is added to any step longer than ``imu_gap``.

Robustness: NaN/inf samples, duplicates and out-of-order samples (per source) are dropped and counted;
innovations with NIS above the chi-square ``gate_probability`` quantile are rejected and counted, and a source
rejected ``gate_reset_count`` times in a row is re-acquired with an inflated covariance; a persistent
backwards jump of the IMU clock (``clock_reset_samples`` samples) is accepted as a new time base. ``P`` is
symmetrised at the end of every step that fused a measurement (``F P F^T`` alone stays symmetric to rounding,
relative 1e-15). Pure computation: no I/O, no clock.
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
    N_ERR,
    attitude_residual,
    innovation_nis,
    inverse_3x3,
    output_terms,
    predict_step,
    quat_times_exp_floats,
    quat_to_rot_fast,
    reset_covariance,
    velocity_body_terms,
)

_ZERO3 = (0.0, 0.0, 0.0)
_EYE3 = np.eye(3)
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
    __slots__ = ("decision", "kind", "nis", "post", "seq", "t", "z")

    def __init__(self, t: float, seq: int, kind: str, z: np.ndarray) -> None:
        self.t = t
        self.seq = seq
        self.kind = kind
        self.z = z
        self.decision: str | None = None  # None until first processed; then accept / reject / reset
        self.nis = math.nan
        self.post: tuple | None = None  # (q, v, b_g, b_a, P) right after it was last fused


class _Step:
    """IMU sample closing the interval ``(t_prev, t]`` (readings as float tuples), the measurements inside it,
    and the state at ``t``."""

    __slots__ = ("P", "accel", "ba", "bg", "gyro", "meas", "q", "t", "v", "virtual", "whole")

    def __init__(self, t: float, gyro: tuple | None, accel: tuple | None, virtual: bool) -> None:
        self.t = t
        self.gyro = gyro
        self.accel = accel
        self.virtual = virtual
        self.meas: list[_Meas] = []
        self.whole: tuple | None = None  # (span, gyro and accel averaged over the step, Q), once known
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
        self._gravity = cfg.gravity
        self.counters: Counter[str] = Counter()
        self.record_nis = record_nis
        self.nis: dict[str, list[float]] = {k: [] for k in _SOURCES}
        self._gate = chi2_ppf(cfg.gate_probability, 3)
        self._r_att = cfg.attitude_noise**2  # both measurement noises are isotropic: r I
        self._r_vel = cfg.velocity_noise**2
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
        self._q_cache: dict[tuple[float, bool], np.ndarray] = {}
        self._omega_cache: tuple[float, np.ndarray] = (math.nan, np.zeros((9, 9)))
        self._q = (1.0, 0.0, 0.0, 0.0)
        self._v = self._bg = self._ba = _ZERO3
        self._P = np.eye(N_ERR)
        self.kf = KalmanFilter(dim_x=N_ERR, dim_z=3)  # the linear error-state step; P lives in self._P
        self.kf.x = np.zeros(N_ERR)  # the error state, zero between updates (1-D: z and dx are 1-D too)
        self.kf.inv = inverse_3x3  # S^-1 of update's 3x3 S in closed form (filterpy's hook; default np.linalg.inv)
        self._h_select = {j: np.eye(3, N_ERR, j) for j in (0, 3)}  # attitude, NED velocity: selections
        self._r_mat = {r: r * _EYE3 for r in (self._r_att, self._r_vel)}  # filterpy's R, built once
        self.initialized = False
        self._reset_bookkeeping()

    # -- set-up -------------------------------------------------------------------------------------
    def _reset_bookkeeping(self) -> None:
        self._steps: list[_Step] = []
        self._times: list[float] = []
        self._valid = -1  # the state is that of _steps[_valid]; the steps after it wait to be re-run (_sync)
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
        self._q = quat_times_exp_floats(q / np.linalg.norm(q), 0.0, 0.0, 0.0)
        self._v = _floats3(velocity_ned)
        self._bg = _ZERO3 if gyro_bias is None else _floats3(gyro_bias)
        self._ba = _ZERO3 if accel_bias is None else _floats3(accel_bias)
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
        self._P = np.array(covariance, dtype=float)
        anchor = _Step(float(t), None, None, False)
        self._t_start = anchor.t
        self._store(anchor)
        self._steps.append(anchor)
        self._times.append(anchor.t)
        self._valid = 0
        self.initialized = True

    # -- state snapshots ----------------------------------------------------------------------------
    @property
    def t(self) -> float:
        return self._steps[-1].t if self._steps else math.nan

    # The nominal state and P at the newest step (re-running the steps a delayed measurement left behind).
    @property
    def q(self) -> np.ndarray:
        self._sync()
        return np.array(self._q)

    @property
    def v(self) -> np.ndarray:
        self._sync()
        return np.array(self._v)

    @property
    def bg(self) -> np.ndarray:
        self._sync()
        return np.array(self._bg)

    @property
    def ba(self) -> np.ndarray:
        self._sync()
        return np.array(self._ba)

    @property
    def P(self) -> np.ndarray:
        self._sync()
        return self._P

    # Snapshots hold references, not copies: the nominal state is immutable tuples, every operation rebinds P to
    # a new array, and the only in-place write (the reset G P G^T in _fuse) is to the array filterpy's update has
    # just made. The exact-replay test guards this.
    def _store(self, s: _Step) -> None:
        s.q, s.v, s.bg, s.ba, s.P = self._q, self._v, self._bg, self._ba, self._P

    def _load(self, s: _Step) -> None:
        self._q, self._v, self._bg, self._ba, self._P = s.q, s.v, s.bg, s.ba, s.P

    def _sync(self) -> None:
        """Bring the state to the newest step: re-run the steps after ``_valid`` (left by a delayed measurement)."""
        steps = self._steps
        for i in range(self._valid + 1, len(steps)):
            self._run_step(steps[i - 1], steps[i])
        self._valid = len(steps) - 1

    # -- propagation --------------------------------------------------------------------------------
    def _predict(self, dt: float, gyro: tuple, accel: tuple, q_mat: np.ndarray) -> None:
        """The nominal step over ``dt > 0`` and ``P <- F P F^T + Q``: filterpy's ``KalmanFilter.predict`` of the zero
        error state, written as its own expression (``_alpha_sq`` 1) so as to skip its bookkeeping - ``F x`` of the
        zero ``x`` and the copies to ``x_prior`` / ``P_prior`` cost more than the product; the same bits (tested)."""
        self._q, self._v, f_mat = predict_step(self._q, self._v, self._bg, self._ba, gyro, accel, dt, self._gravity)
        self._P = np.dot(np.dot(f_mat, self._P), f_mat.T) + q_mat

    def _process_noise(self, dt: float, gap: bool) -> np.ndarray:
        """``Q`` of a ``dt`` interval (diagonal; cached, the IMU's intervals repeat)."""
        q_mat = self._q_cache.get((dt, gap))
        if q_mat is None:
            q_diag = self._q_density * dt
            if gap:
                q_diag = q_diag + self._gap_density * dt
            if len(self._q_cache) > 64:
                self._q_cache.clear()
            q_mat = self._q_cache[(dt, gap)] = np.diag(q_diag)
        return q_mat

    def _interval(self, prev: _Step, step: _Step) -> tuple:
        """``(t0, g0, g1, a0, a1, span, gap)`` of the step after ``prev``: its start, the IMU samples at its two ends
        (the later one at both before the first), its length and whether it takes the gap process noise."""
        g1, a1 = step.gyro, step.accel
        g0 = prev.gyro if prev.gyro is not None else g1
        a0 = prev.accel if prev.accel is not None else a1
        span = step.t - prev.t
        return prev.t, g0, g1, a0, a1, span, step.virtual or prev.virtual or span > self.cfg.imu_gap

    def _whole(self, prev: _Step, step: _Step) -> tuple:
        """``step``'s run in one piece - its span, the mean of its two IMU samples, its ``Q`` - as ``_predict``'s
        arguments, kept on the step: every replay re-runs the step with them."""
        _, g0, g1, a0, a1, span, gap = self._interval(prev, step)
        step.whole = (span, _lerp(g0, g1, 0.5), _lerp(a0, a1, 0.5), self._process_noise(span, gap))
        return step.whole

    def _predict_part(self, ta: float, tb: float, interval: tuple) -> None:
        """Predict over ``(ta, tb]`` inside a step (:meth:`_interval`) with the IMU readings at its midpoint."""
        t0, g0, g1, a0, a1, span, gap = interval
        mid = (0.5 * (ta + tb) - t0) / span
        dt = tb - ta
        self._predict(dt, _lerp(g0, g1, mid), _lerp(a0, a1, mid), self._process_noise(dt, gap))

    def _run_step(self, prev: _Step, step: _Step, first: int = 0) -> None:
        """Propagate from ``prev`` (state loaded) through ``step``, fusing its measurements in time order - from
        measurement ``first`` on, with the state loaded being the one right after measurement ``first - 1``.
        Inside the step the IMU readings are the linear interpolation of its two samples, so a sub-interval
        uses their value at its midpoint."""
        meas = step.meas
        if not meas:  # most runs: the whole step with the mean of its two samples, the state stored as its snapshot
            self._predict(*(step.whole or self._whole(prev, step)))
            self._store(step)
            return
        t0, t1 = prev.t, step.t
        interval = self._interval(prev, step)
        tc = meas[first - 1].t if first else t0
        for i in range(first, len(meas)):
            m = meas[i]
            if m.t > tc:
                if tc == t0 and m.t == t1:
                    self._predict(*(step.whole or self._whole(prev, step)))
                else:
                    self._predict_part(tc, m.t, interval)
                tc = m.t
            self._fuse(m)
            m.post = (self._q, self._v, self._bg, self._ba, self._P)
        if t1 > tc:
            self._predict_part(tc, t1, interval)
        self._close(step)

    def _close(self, step: _Step) -> None:
        """End of the run of ``step`` with measurements: symmetrise P, store the state as the step's snapshot."""
        p = self._P  # F P F^T and the Joseph update keep P symmetric to rounding; symmetrised once per update step
        self._P = 0.5 * (p + p.T)
        self._store(step)

    def _append_step(self, step: _Step) -> None:
        """Close the newest step with ``step``: take the pending measurements inside it and run it - at once if
        it has any (their decisions are due), else when the newest state is next needed (:meth:`_sync`): a
        delayed measurement arriving before that would make the run a wasted one."""
        if self._valid < len(self._steps) - 1:
            self._sync()
        if self._pending:
            inside = [m for m in self._pending if m.t <= step.t]
            if inside:
                self._pending = [m for m in self._pending if m.t > step.t]
                step.meas = sorted(inside, key=_meas_order)
        if step.meas:
            self._run_step(self._steps[-1], step)
            self._valid += 1
        self._steps.append(step)
        self._times.append(step.t)
        horizon = step.t - self.cfg.max_delay
        k = bisect.bisect_left(self._times, horizon) - 1  # keep one step at or before the horizon
        if k > 0:
            if k > self._valid:
                self._sync()
            del self._steps[:k]
            del self._times[:k]
            self._valid -= k

    def _replay_to(self, k: int, m: _Meas) -> None:
        """Re-run step ``k``, to which ``m`` was just added, from the snapshot of step ``k - 1`` - or, if steps
        before ``k`` are still waiting to be re-run, from the oldest of them. If step ``k`` is current, the
        measurements before ``m`` saw the same state as in its last run: resume right after the one before
        ``m``. The steps after ``k`` wait for :meth:`_sync`."""
        self.counters["replays"] += 1
        steps = self._steps
        if k <= self._valid:
            step = steps[k]
            i = step.meas.index(m)
            if i == 0 and m.t == step.t and len(step.meas) == 1:
                # m alone at the end of the step: the state before it is the step's own prediction, its snapshot
                self._load(step)
                self._fuse(m)
                m.post = (self._q, self._v, self._bg, self._ba, self._P)
                self._close(step)
            else:
                if i:
                    self._q, self._v, self._bg, self._ba, self._P = step.meas[i - 1].post
                else:
                    self._load(steps[k - 1])
                self._run_step(steps[k - 1], step, i)
        else:
            for j in range(self._valid + 1, k + 1):
                self._run_step(steps[j - 1], steps[j])
        self._valid = k

    # -- inputs ---------------------------------------------------------------------------------------
    def push_imu(self, t: float, gyro: np.ndarray, accel: np.ndarray) -> bool:
        """An IMU sample (rate rad/s and specific force m/s^2, body FRD) stamped ``t``. True if used."""
        g = _floats3(gyro)
        a = _floats3(accel)
        if not (math.isfinite(t) and math.isfinite(g[0] + g[1] + g[2] + a[0] + a[1] + a[2])):
            self.counters["imu_nonfinite"] += 1
            return False
        if not self.initialized:
            self.counters["imu_before_init"] += 1
            return False
        last = self._steps[-1].t
        if t == last and len(self._steps) == 1 and self._steps[0].gyro is None:
            self._steps[0].gyro, self._steps[0].accel = g, a  # first sample at the alignment time
            self._last_imu_t, self._last_gyro = t, g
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
                self._clock_reset(t, g, a)
                return True
            return False
        self._backwards = 0
        if math.isfinite(self._last_imu_t) and t - last > self.cfg.max_imu_outage:
            # a forward jump of the IMU clock (or an outage longer than we are willing to dead-reckon)
            self.counters["imu_time_jump"] += 1
            self._clock_reset(t, g, a, lost=self.cfg.max_imu_outage)
            return True
        if math.isfinite(self._last_imu_t):
            self._imu_dt = t - self._last_imu_t
        self._since_imu = 0
        self._append_step(_Step(t, g, a, False))
        self._last_imu_t = t
        self._last_gyro = g
        self.counters["imu"] += 1
        return True

    def _clock_reset(self, t: float, gyro: tuple, accel: tuple, lost: float | None = None) -> None:
        """Accept a new IMU time base: keep the state, widen P over the time lost meanwhile."""
        if lost is None:
            lost = self._backwards * (self._imu_dt if math.isfinite(self._imu_dt) else self.cfg.imu_gap)
        self._sync()
        q, v, bg, ba, p = self._q, self._v, self._bg, self._ba, self._P
        self.counters["clock_resets"] += 1
        self._reset_bookkeeping()
        self._P = p + np.diag(self._gap_density * lost)
        self._q, self._v, self._bg, self._ba = q, v, bg, ba
        anchor = _Step(t, gyro, accel, False)
        self._store(anchor)
        self._steps.append(anchor)
        self._times.append(t)
        self._valid = 0
        self._last_imu_t = t
        self._last_gyro = gyro

    def _held_imu(self) -> tuple[tuple, tuple]:
        """The newest IMU sample, or (before any) the readings of a vehicle at rest in this attitude."""
        last = self._steps[-1]
        if last.gyro is not None:
            return last.gyro, last.accel
        self._sync()
        g = self.cfg.gravity
        r = quat_to_rot_fast(self._q)
        ba = self._ba
        return self._bg, (ba[0] - g * r[2, 0], ba[1] - g * r[2, 1], ba[2] - g * r[2, 2])

    def push_attitude(self, t: float, quaternion: np.ndarray) -> str:
        """An attitude quaternion (w, x, y, z; body -> NED) describing time ``t``. Returns what became of it:
        accept / reject / reset (gated), pending (waits for the IMU sample closing its step), or why it was
        dropped (nonfinite, invalid, duplicate, out_of_order, too_old, future, not_initialized)."""
        if t == self._last_src.get("attitude"):  # a repeat (e.g. a 250 Hz stream of a 50 Hz source): no more
            self.counters["attitude_duplicate"] += 1
            return "duplicate"
        q = np.asarray(quaternion, dtype=float)
        if q.shape != (4,):
            self.counters["attitude_invalid"] += 1
            return "invalid"
        qf = q.tolist()
        n2 = qf[0] * qf[0] + qf[1] * qf[1] + qf[2] * qf[2] + qf[3] * qf[3]
        if math.isfinite(n2) and not 0.25 < n2 < 2.25:
            self.counters["attitude_invalid"] += 1
            return "invalid"
        if math.isfinite(n2):
            inv = 1.0 / math.sqrt(n2)
            qf = [x * inv for x in qf]
        return self._push_meas(t, "attitude", tuple(qf), n2)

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
        zf = tuple(z.tolist())
        return self._push_meas(t, kind, zf, zf[0] * zf[0] + zf[1] * zf[1] + zf[2] * zf[2])

    def _push_meas(self, t: float, kind: str, z: tuple, sq: float) -> str:
        if not (math.isfinite(t) and math.isfinite(sq)):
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
            self._replay_to(k, m)
        return m.decision or "pending"

    # -- measurement update -------------------------------------------------------------------------
    def _fuse(self, m: _Meas) -> None:
        """Gate (first time only; replays reuse the decision), update (Joseph form), inject, reset."""
        if m.decision == "reject":
            return
        h = None
        if m.kind == "attitude":
            y = attitude_residual(self._q, m.z).tolist()
            r_m, j = self._r_att, 0
        elif m.kind == "velocity":
            v, z = self._v, m.z
            y = [z[0] - v[0], z[1] - v[1], z[2] - v[2]]
            r_m, j = self._r_vel, 3
        else:  # velocity_body
            (bx, by, bz), h = velocity_body_terms(self._q, self._v)
            z = m.z
            y = [z[0] - bx, z[1] - by, z[2] - bz]
            r_m, j = self._r_vel, 3
        p = self._P
        if m.decision == "reset":
            p = _inflated(p, j, y)
        nis = innovation_nis(p, y, r_m, h, j)
        if m.decision is None:  # first time: NIS of the prior, then decide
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
                p = _inflated(p, j, y)
            else:
                m.decision = "reject"
                self._rejects[m.kind] += 1
                self.counters[f"{m.kind}_rejected"] += 1
                return
            self.counters[m.kind] += 1
        # filterpy's Joseph update of the zero error state, then the reset P <- G P G^T with G = blockdiag(I -
        # dtheta^/2, I); both keep P symmetric to rounding, _run_step symmetrises it at the end of the step
        kf = self.kf
        kf.P = p
        kf.update(np.asarray(y), R=self._r_mat[r_m], H=self._h_select[j] if h is None else h)
        d = kf.x.tolist()
        kf.x = np.zeros(N_ERR)  # injected below: the error state is zero again
        self._P = reset_covariance(kf.P, d[0:3])  # kf.P is update's new array, no snapshot's
        self._q = quat_times_exp_floats(self._q, d[0], d[1], d[2])
        v, bg, ba = self._v, self._bg, self._ba
        self._v = (v[0] + d[3], v[1] + d[4], v[2] + d[5])
        self._bg = (bg[0] + d[6], bg[1] + d[7], bg[2] + d[8])
        self._ba = (ba[0] + d[9], ba[1] + d[10], ba[2] + d[11])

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
        return self._degraded(self.missing(t_now), self.P if p is None else p)

    def _degraded(self, miss: tuple[str, ...], p: np.ndarray) -> tuple[str, ...]:
        out = []
        diag = p.diagonal().tolist()
        att_sigma = math.sqrt(max(max(diag[0:3]), 0.0))
        vel_sigma = math.sqrt(max(max(diag[3:6]), 0.0))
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
        q, v, p = self._extrapolate(t_now)
        return np.array(q), np.array(v), p

    def _extrapolate(self, t_now: float) -> tuple[tuple, tuple, np.ndarray]:
        self._sync()
        q, v, p = self._q, self._v, self._P
        dt = min(t_now - self._steps[-1].t, 1.0)
        if dt > 0.0:
            gyro, accel = self._held_imu()
            q, v, fm = predict_step(q, v, self._bg, self._ba, gyro, accel, dt, self.cfg.gravity)
            q_diag = (self._q_density + (self._gap_density if dt > self.cfg.imu_gap else 0.0)) * dt
            p = fm @ p @ fm.T + np.diag(q_diag)
        return q, v, p

    def _omega_noise(self) -> np.ndarray:
        """The gyro's white noise on ``Omega`` (9x9, in the ``dOmega`` block) at the IMU's sample interval."""
        imu_dt = self._imu_dt if self._imu_dt > 0 else self.cfg.imu_gap
        if self._omega_cache[0] != imu_dt:
            noise = np.zeros((9, 9))
            noise[6:9, 6:9] = (self.cfg.gyro_noise_density**2 / imu_dt) * np.eye(3)
            self._omega_cache = (imu_dt, noise)
        return self._omega_cache[1]

    def estimate(self, t_now: float | None = None, position: np.ndarray | None = None) -> StateEstimate:
        """The estimate at ``t_now`` (default: the newest step's time), see :meth:`extrapolate`; ``position`` is
        passed through. Pure read (apart from re-running steps a delayed measurement left behind, as any read)."""
        if not self.initialized:
            raise RuntimeError("ErrorStateEkf.estimate() before initialize()")
        last = self._steps[-1]
        t_now = last.t if t_now is None else float(t_now)
        q, v, p = self._extrapolate(t_now)
        rotation, v_body, j = output_terms(q, v)
        cov = j @ p @ j.T
        cov += self._omega_noise()
        bg = self._bg
        g = self._last_gyro if last.gyro is not None else _ZERO3
        miss = self.missing(t_now)
        return StateEstimate(
            t=t_now,
            rotation=rotation,
            velocity=np.array(v_body),
            omega=np.array((g[0] - bg[0], g[1] - bg[1], g[2] - bg[2])),
            covariance=0.5 * (cov + cov.T),
            degraded=self._degraded(miss, p),
            missing=miss,
            quaternion=np.array(q),
            velocity_ned=np.array(v),
            gyro_bias=np.array(bg),
            accel_bias=np.array(self._ba),
            position=position,
        )


def _lerp(a: tuple, b: tuple, u: float) -> tuple[float, float, float]:
    return (a[0] + u * (b[0] - a[0]), a[1] + u * (b[1] - a[1]), a[2] + u * (b[2] - a[2]))


def _floats3(x) -> tuple[float, float, float]:
    a, b, c = np.asarray(x, dtype=float).tolist()
    return (a, b, c)


def _inflated(p: np.ndarray, j: int, y) -> np.ndarray:
    """Re-acquisition after persistent gating: widen the state block ``j..j+2`` by the innovation itself."""
    p = p.copy()
    p[j : j + 3, j : j + 3] += np.diag(np.square(y))
    return p
