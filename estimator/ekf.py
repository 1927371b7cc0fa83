"""Error-state (multiplicative) EKF for attitude, NED velocity, gyro bias and accelerometer bias.

The nonlinear parts - nominal propagation, innovations, Jacobians - are :mod:`estimator.models`; what is left
for the 12-dimensional error state (kept at zero between steps) is a *linear* Kalman step, filterpy's
``KalmanFilter``: ``predict(F, Q)``, ``P <- F P F^T + Q``, and the Joseph-form ``update(y, R, H)``. The gate's
NIS comes first, from :func:`estimator.models.innovation_nis`. After each update the error estimate is injected
into the nominal state (:class:`estimator.models.NominalState`) and ``P <- G P G^T``.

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
    H_ATTITUDE,
    H_VELOCITY_NED,
    N_ERR,
    ImuReading,
    NominalState,
    attitude_residual,
    held_imu_at_rest,
    inject,
    innovation_nis,
    output_jacobian,
    predict,
    reset_covariance,
    velocity_body_jacobian,
    velocity_body_predict,
)
from offboard.core.geometry import quat_normalize, quat_to_rot

_ZERO3 = np.zeros(3)
_SOURCE_REORDER = 3  # consecutive older stamps from one source before its newest stamp is distrusted
_FROZEN_SIGMA = 1e-6  # 1-sigma of b_a when estimate_accel_bias is off: b_a stays ~0, P stays positive definite


@dataclass(frozen=True)
class StateEstimate:
    """What the controller consumes (Remark 3.1): ``R`` (body -> NED), ``V`` (body FRD), ``Omega`` (body), an
    :class:`offboard.core.control.StateInput`; and what is known of them.

    ``covariance`` is 9x9 over ``(dtheta, dV, dOmega)``: ``dtheta`` the body-frame attitude error
    (``R_true = R Exp(dtheta)``), then body velocity and body rate errors. ``degraded`` lists the states
    (``attitude``, ``velocity``, ``omega``) not backed by their sensors; ``missing`` lists the sources
    (``imu``, ``attitude``, ``velocity``, ``clock``) behind that."""

    t: float
    rotation: np.ndarray  # R, body -> NED
    velocity: np.ndarray  # V, body FRD, m/s
    omega: np.ndarray  # Omega = gyro - b_g, body FRD, rad/s
    covariance: np.ndarray
    degraded: tuple[str, ...] = ()
    missing: tuple[str, ...] = ()
    quaternion: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    velocity_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gyro_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    accel_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    position: np.ndarray | None = None  # NED, passed through by adapters that receive it (not estimated)


@dataclass(frozen=True)
class _Snapshot:
    """The filter's state at one instant: the nominal state and the error covariance ``P``."""

    x: NominalState
    P: np.ndarray


class _Meas:
    __slots__ = ("decision", "kind", "nis", "post", "seq", "t", "z")

    def __init__(self, t: float, seq: int, kind: str, z: np.ndarray) -> None:
        self.t = t
        self.seq = seq
        self.kind = kind
        self.z = z
        self.decision: str | None = None  # None until first processed; then accept / reject / reset
        self.nis = math.nan
        self.post: _Snapshot | None = None  # the state right after it was last fused


@dataclass(frozen=True)
class _Prediction:
    """One predict's arguments: its length, the IMU readings over it, whether it takes the gap process noise."""

    dt: float
    imu: ImuReading
    gap: bool


@dataclass(frozen=True)
class _Interval:
    """A step's interval ``(t0, t0 + span]``: the IMU readings at its two ends (linearly interpolated between) and
    whether it takes the gap process noise."""

    t0: float
    span: float
    start: ImuReading
    end: ImuReading
    gap: bool

    def part(self, ta: float, tb: float) -> _Prediction:
        """The predict over ``(ta, tb]`` inside the interval, with the readings at its midpoint."""
        u = (0.5 * (ta + tb) - self.t0) / self.span
        return _Prediction(tb - ta, _lerp(self.start, self.end, u), self.gap)


class _Step:
    """IMU sample closing the interval ``(t_prev, t]``, the measurements inside it, and the state at ``t``."""

    __slots__ = ("imu", "meas", "state", "t", "virtual", "whole")

    def __init__(self, t: float, imu: ImuReading | None, virtual: bool) -> None:
        self.t = t
        self.imu = imu
        self.virtual = virtual
        self.meas: list[_Meas] = []
        self.whole: _Prediction | None = None  # the step in one piece (the mean of its two samples), once known
        self.state: _Snapshot | None = None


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
        self._r_att = cfg.attitude_noise**2 * np.eye(3)  # filterpy's R: both measurement noises are isotropic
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
        self._x = NominalState(np.array([1.0, 0.0, 0.0, 0.0]), _ZERO3, _ZERO3, _ZERO3)
        # Load predict's machine code (compile it, the first time after a change) now, not at the first IMU sample.
        predict(self._x, ImuReading(_ZERO3, _ZERO3), 0.0, self._gravity)
        self._P = np.eye(N_ERR)
        self.kf = KalmanFilter(dim_x=N_ERR, dim_z=3)  # the linear error-state step; P lives in self._P
        self.kf.x = np.zeros(N_ERR)  # the error state, zero between updates (1-D: z and dx are 1-D too)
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
        self._last_gyro: np.ndarray = _ZERO3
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
        q = quat_normalize(np.asarray(quaternion, dtype=float))
        self._x = NominalState(
            -q if q[0] < 0.0 else q,
            _vec3(velocity_ned),
            _ZERO3 if gyro_bias is None else _vec3(gyro_bias),
            _ZERO3 if accel_bias is None else _vec3(accel_bias),
        )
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
        anchor = _Step(float(t), None, False)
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
        return self._x.q.copy()

    @property
    def v(self) -> np.ndarray:
        self._sync()
        return self._x.v.copy()

    @property
    def bg(self) -> np.ndarray:
        self._sync()
        return self._x.b_g.copy()

    @property
    def ba(self) -> np.ndarray:
        self._sync()
        return self._x.b_a.copy()

    @property
    def P(self) -> np.ndarray:
        self._sync()
        return self._P

    # Snapshots hold references, not copies: no array of the nominal state or P is ever written in place, every
    # operation makes new ones (and the properties above hand out copies). The exact-replay test guards this.
    def _snapshot(self) -> _Snapshot:
        return _Snapshot(self._x, self._P)

    def _restore(self, state: _Snapshot | None) -> None:
        assert state is not None, "a step or measurement before the current one has been run"
        self._x, self._P = state.x, state.P

    def _store(self, s: _Step) -> None:
        s.state = self._snapshot()

    def _load(self, s: _Step) -> None:
        self._restore(s.state)

    def _sync(self) -> None:
        """Bring the state to the newest step: re-run the steps after ``_valid`` (left by a delayed measurement)."""
        steps = self._steps
        for i in range(self._valid + 1, len(steps)):
            self._run_step(steps[i - 1], steps[i])
        self._valid = len(steps) - 1

    # -- propagation --------------------------------------------------------------------------------
    def _propagated(self, x: NominalState, p: np.ndarray, pred: _Prediction) -> tuple[NominalState, np.ndarray]:
        """The nominal step and its ``F`` (:func:`estimator.models.predict`), and filterpy's ``P <- F P F^T + Q`` of
        the zero error state."""
        x_next, f_mat = predict(x, pred.imu, pred.dt, self._gravity)
        kf = self.kf
        kf.P = p
        kf.predict(F=f_mat, Q=self._process_noise(pred.dt, pred.gap))
        return x_next, kf.P

    def _predict(self, pred: _Prediction) -> None:
        """Propagate the filter's state over one predict."""
        self._x, self._P = self._propagated(self._x, self._P, pred)

    def _process_noise(self, dt: float, gap: bool) -> np.ndarray:
        """``Q`` of a ``dt`` interval: the noise densities times ``dt`` (diagonal), plus the gap's if ``gap``."""
        density = self._q_density + self._gap_density if gap else self._q_density
        return np.diag(density * dt)

    def _interval(self, prev: _Step, step: _Step) -> _Interval:
        """The interval of the step after ``prev``: the IMU samples at its two ends (the later one at both before
        the first), its length and whether it takes the gap process noise."""
        end = step.imu
        assert end is not None, "every step after the anchor closes on an IMU sample"
        span = step.t - prev.t
        gap = step.virtual or prev.virtual or span > self.cfg.imu_gap
        return _Interval(prev.t, span, prev.imu if prev.imu is not None else end, end, gap)

    def _whole(self, prev: _Step, step: _Step) -> _Prediction:
        """``step``'s predict in one piece, with the mean of its two IMU samples; kept on the step, as every replay
        re-runs the step with it."""
        if step.whole is None:
            interval = self._interval(prev, step)
            step.whole = _Prediction(interval.span, _lerp(interval.start, interval.end, 0.5), interval.gap)
        return step.whole

    def _run_step(self, prev: _Step, step: _Step, first: int = 0) -> None:
        """Propagate from ``prev`` (state loaded) through ``step``, fusing its measurements in time order - from
        measurement ``first`` on, with the state loaded being the one right after measurement ``first - 1``.
        Inside the step the IMU readings are the linear interpolation of its two samples, so a sub-interval
        uses their value at its midpoint."""
        meas = step.meas
        if not meas:  # most runs: the whole step with the mean of its two samples, the state stored as its snapshot
            self._predict(self._whole(prev, step))
            self._store(step)
            return
        t0, t1 = prev.t, step.t
        interval = self._interval(prev, step)
        tc = meas[first - 1].t if first else t0
        for i in range(first, len(meas)):
            m = meas[i]
            if m.t > tc:
                self._predict(self._whole(prev, step) if tc == t0 and m.t == t1 else interval.part(tc, m.t))
                tc = m.t
            self._fuse(m)
            m.post = self._snapshot()
        if t1 > tc:
            self._predict(interval.part(tc, t1))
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
                m.post = self._snapshot()
                self._close(step)
            else:
                if i:
                    self._restore(step.meas[i - 1].post)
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
        imu = ImuReading(_vec3(gyro), _vec3(accel))
        if not (math.isfinite(t) and np.all(np.isfinite(imu.gyro)) and np.all(np.isfinite(imu.accel))):
            self.counters["imu_nonfinite"] += 1
            return False
        if not self.initialized:
            self.counters["imu_before_init"] += 1
            return False
        last = self._steps[-1].t
        if t == last and len(self._steps) == 1 and self._steps[0].imu is None:
            self._steps[0].imu = imu  # first sample at the alignment time
            self._last_imu_t, self._last_gyro = t, imu.gyro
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
                self._clock_reset(t, imu)
                return True
            return False
        self._backwards = 0
        if math.isfinite(self._last_imu_t) and t - last > self.cfg.max_imu_outage:
            # a forward jump of the IMU clock (or an outage longer than we are willing to dead-reckon)
            self.counters["imu_time_jump"] += 1
            self._clock_reset(t, imu, lost=self.cfg.max_imu_outage)
            return True
        if math.isfinite(self._last_imu_t):
            self._imu_dt = t - self._last_imu_t
        self._since_imu = 0
        self._append_step(_Step(t, imu, False))
        self._last_imu_t = t
        self._last_gyro = imu.gyro
        self.counters["imu"] += 1
        return True

    def _clock_reset(self, t: float, imu: ImuReading, lost: float | None = None) -> None:
        """Accept a new IMU time base: keep the state, widen P over the time lost meanwhile."""
        if lost is None:
            lost = self._backwards * (self._imu_dt if math.isfinite(self._imu_dt) else self.cfg.imu_gap)
        self._sync()
        self.counters["clock_resets"] += 1
        self._reset_bookkeeping()
        self._P = self._P + np.diag(self._gap_density * lost)
        anchor = _Step(t, imu, False)
        self._store(anchor)
        self._steps.append(anchor)
        self._times.append(t)
        self._valid = 0
        self._last_imu_t = t
        self._last_gyro = imu.gyro

    def _held_imu(self) -> ImuReading:
        """The newest IMU sample, or (before any) the readings of a vehicle at rest in this attitude."""
        last = self._steps[-1]
        if last.imu is not None:
            return last.imu
        self._sync()
        return held_imu_at_rest(self._x, self._gravity)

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
        n2 = float(q @ q)
        if math.isfinite(n2) and not 0.25 < n2 < 2.25:
            self.counters["attitude_invalid"] += 1
            return "invalid"
        if math.isfinite(n2):
            q = q / math.sqrt(n2)
        return self._push_meas(t, "attitude", q, math.isfinite(n2))

    def push_velocity_ned(self, t: float, velocity_ned: np.ndarray) -> str:
        """A NED velocity (m/s, LOCAL_POSITION_NED vx vy vz) describing time ``t``; returns as push_attitude."""
        return self._push_vec3(t, "velocity", velocity_ned)

    def push_velocity_body(self, t: float, velocity_body: np.ndarray) -> str:
        """A body-frame velocity (m/s, ODOMETRY-style, same noise as ``velocity_noise``) at time ``t``."""
        return self._push_vec3(t, "velocity_body", velocity_body)

    def _push_vec3(self, t: float, kind: str, z: np.ndarray) -> str:
        z = np.array(z, dtype=float)
        if z.shape != (3,):
            self.counters[f"{kind}_invalid"] += 1
            return "invalid"
        return self._push_meas(t, kind, z, math.isfinite(float(z @ z)))

    def _push_meas(self, t: float, kind: str, z: np.ndarray, finite: bool) -> str:
        if not (math.isfinite(t) and finite):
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
                held = self._held_imu()
                self._pending.append(m)
                self._append_step(_Step(t, held, True))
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
        x = self._x
        if m.kind == "attitude":
            y, h, r_m, j = attitude_residual(x.q, m.z), H_ATTITUDE, self._r_att, 0
        elif m.kind == "velocity":
            y, h, r_m, j = m.z - x.v, H_VELOCITY_NED, self._r_vel, 3
        else:  # velocity_body
            r = quat_to_rot(x.q)
            y, h, r_m, j = m.z - velocity_body_predict(r, x.v), velocity_body_jacobian(r, x.v), self._r_vel, 3
        p = self._P
        if m.decision == "reset":
            p = _inflated(p, j, y)
        nis = innovation_nis(p, h, y, r_m)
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
        kf.update(y, R=r_m, H=h)
        dx = kf.x
        kf.x = np.zeros(N_ERR)  # injected below: the error state is zero again
        self._P = reset_covariance(kf.P, dx[0:3])
        self._x = inject(x, dx)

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
        x, p = self._extrapolate(t_now)
        return x.q.copy(), x.v.copy(), p

    def _extrapolate(self, t_now: float) -> tuple[NominalState, np.ndarray]:
        self._sync()
        dt = min(t_now - self._steps[-1].t, 1.0)
        if dt <= 0.0:
            return self._x, self._P
        return self._propagated(self._x, self._P, _Prediction(dt, self._held_imu(), dt > self.cfg.imu_gap))

    def _omega_noise(self) -> np.ndarray:
        """The gyro's white noise on ``Omega`` (9x9, in the ``dOmega`` block) at the IMU's sample interval."""
        imu_dt = self._imu_dt if self._imu_dt > 0 else self.cfg.imu_gap
        noise = np.zeros((9, 9))
        noise[6:9, 6:9] = (self.cfg.gyro_noise_density**2 / imu_dt) * np.eye(3)
        return noise

    def estimate(self, t_now: float | None = None, position: np.ndarray | None = None) -> StateEstimate:
        """The estimate at ``t_now`` (default: the newest step's time), see :meth:`extrapolate`; ``position`` is
        passed through. Pure read (apart from re-running steps a delayed measurement left behind, as any read)."""
        if not self.initialized:
            raise RuntimeError("ErrorStateEkf.estimate() before initialize()")
        last = self._steps[-1]
        t_now = last.t if t_now is None else float(t_now)
        x, p = self._extrapolate(t_now)
        r = quat_to_rot(x.q)
        j = output_jacobian(r, x.v)
        cov = j @ p @ j.T + self._omega_noise()
        gyro = self._last_gyro if last.imu is not None else _ZERO3
        miss = self.missing(t_now)
        return StateEstimate(
            t=t_now,
            rotation=r,
            velocity=velocity_body_predict(r, x.v),
            omega=gyro - x.b_g,
            covariance=0.5 * (cov + cov.T),
            degraded=self._degraded(miss, p),
            missing=miss,
            quaternion=x.q.copy(),
            velocity_ned=x.v.copy(),
            gyro_bias=x.b_g.copy(),
            accel_bias=x.b_a.copy(),
            position=position,
        )


def _lerp(a: ImuReading, b: ImuReading, u: float) -> ImuReading:
    """The readings a fraction ``u`` of the way from ``a`` to ``b``."""
    return ImuReading(a.gyro + u * (b.gyro - a.gyro), a.accel + u * (b.accel - a.accel))


def _vec3(x: np.ndarray) -> np.ndarray:
    """``x`` as a new float 3-vector."""
    v = np.array(x, dtype=float)
    if v.shape != (3,):
        raise ValueError(f"expected a 3-vector, got shape {v.shape}")
    return v


def _inflated(p: np.ndarray, j: int, y: np.ndarray) -> np.ndarray:
    """Re-acquisition after persistent gating: widen the state block ``j..j+2`` by the innovation itself."""
    p = p.copy()
    p[j : j + 3, j : j + 3] += np.diag(np.square(y))
    return p
