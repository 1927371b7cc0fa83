"""Sensor models of the simulated X4: IMU, attitude estimate and velocity, sampled from the plant's truth.

- IMU (HIGHRES_IMU-like): ``gyro = Omega + b_g + n_g``, ``accel = a + b_a + n_a`` in body FRD, where ``a`` is
  the specific force ``(F - m g R^T e3) / m`` (``(-T e3 + drag) / m`` for the X4). White noise of density
  ``N`` gives a per-sample standard deviation ``N sqrt(rate)``; biases start from ``N(0, sigma_0^2)``
  (turn-on offset) and random-walk with ``b += sigma_w sqrt(dt) xi``.
- Attitude (ATTITUDE_QUATERNION-like): ``q_meas = q * Exp(n)``, ``n ~ N(0, sigma^2 I)`` rad, white - the
  "high-frequency noise added to the attitude estimates" of the paper's perturbed simulation (Fig. 8), plus a
  transport latency.
- Velocity (LOCAL_POSITION_NED vx, vy, vz-like): NED velocity plus white noise, with a latency.

Every sample carries the time it *describes* (``t``); the suite hands it out once ``latency`` has passed
(delivery order = arrival order at the estimator). Deterministic for a given ``numpy.random.Generator``.
Defaults: Bosch BMI088 datasheet figures (BST-BMI088-DS001): gyro noise density 0.014 deg/s/sqrt(Hz),
zero-rate offset +-1 deg/s typ.; accelerometer noise density 175 ug/sqrt(Hz), zero-g offset +-20 mg typ.
Bias random walks are not datasheet figures (Bosch gives none); the values are typical of small MEMS
IMUs. Pure: no I/O, no clock; time is an argument.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from offboard.core.config import Fields
from offboard.core.geometry import quat_multiply, rotvec_to_quat

_DEG = math.pi / 180.0
_G0 = 9.80665


@dataclass(frozen=True)
class SensorConfig:
    # IMU (BMI088)
    imu_rate: float = 250.0  # Hz (>= 200 as HIGHRES_IMU; the adapter samples at most once per control step)
    gyro_noise_density: float = 0.014 * _DEG  # rad/s/sqrt(Hz)  = 2.443e-4 (datasheet 0.014 deg/s/sqrt(Hz))
    accel_noise_density: float = 175e-6 * _G0  # m/s^2/sqrt(Hz) = 1.716e-3 (datasheet 175 ug/sqrt(Hz))
    gyro_bias_sigma: float = 0.5 * _DEG  # rad/s, turn-on bias 1 sigma (datasheet ZRO +-1 deg/s typ.)
    accel_bias_sigma: float = 0.1  # m/s^2, turn-on bias 1 sigma (~10 mg; datasheet +-20 mg typ.)
    gyro_bias_random_walk: float = 1.0e-4  # rad/s/sqrt(s) (not in the datasheet; typical MEMS)
    accel_bias_random_walk: float = 1.0e-3  # m/s^2/sqrt(s) (not in the datasheet; typical MEMS)
    # attitude estimate (Fig. 8 noise)
    attitude_rate: float = 50.0  # Hz; 0 disables
    attitude_noise: float = 0.5 * _DEG  # rad per axis, 1 sigma, white (configs/paper_perturbed.toml: 0.5 deg)
    attitude_latency: float = 0.01  # s
    # NED velocity
    velocity_rate: float = 50.0  # Hz; 0 disables
    velocity_noise: float = 0.05  # m/s per axis, 1 sigma, white
    velocity_latency: float = 0.03  # s

    @classmethod
    def from_fields(cls, f: Fields) -> SensorConfig:
        d = cls()
        kw: dict[str, float] = {"imu_rate": f.float("imu_rate", d.imu_rate, ge=200.0, le=10000.0)}
        for name in ["gyro_noise_density", "accel_noise_density", "gyro_bias_sigma", "accel_bias_sigma",
                     "gyro_bias_random_walk", "accel_bias_random_walk", "attitude_noise", "velocity_noise",
                     "attitude_latency", "velocity_latency"]:  # fmt: skip
            kw[name] = f.float(name, getattr(d, name), ge=0.0)
        for name in ["attitude_rate", "velocity_rate"]:
            kw[name] = f.float(name, getattr(d, name), ge=0.0, le=kw["imu_rate"])
        for name in ["attitude_latency", "velocity_latency"]:
            if kw[name] > 1.0:
                raise f.error(name, kw[name], "must be <= 1 s")
        f.done()
        return cls(**kw)


@dataclass(frozen=True)
class ImuSample:
    t: float
    gyro: np.ndarray  # rad/s, body FRD
    accel: np.ndarray  # m/s^2, specific force, body FRD
    kind: Literal["imu"] = "imu"


@dataclass(frozen=True)
class AttitudeSample:
    t: float
    quaternion: np.ndarray  # (w, x, y, z), body -> NED
    kind: Literal["attitude"] = "attitude"


@dataclass(frozen=True)
class VelocitySample:
    t: float
    velocity_ned: np.ndarray  # m/s
    kind: Literal["velocity"] = "velocity"


Sample = ImuSample | AttitudeSample | VelocitySample


class ImuModel:
    """Gyro + accelerometer with white noise and random-walk biases; ``gyro_bias``/``accel_bias`` are truth."""

    def __init__(self, cfg: SensorConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.rng = rng
        self._bg = cfg.gyro_bias_sigma * rng.standard_normal(3)  # turn-on biases
        self._ba = cfg.accel_bias_sigma * rng.standard_normal(3)
        self._sg = cfg.gyro_noise_density * math.sqrt(cfg.imu_rate)  # per-sample white noise sigmas
        self._sa = cfg.accel_noise_density * math.sqrt(cfg.imu_rate)
        self._t: float | None = None

    @property
    def gyro_bias(self) -> np.ndarray:
        return self._bg.copy()

    @property
    def accel_bias(self) -> np.ndarray:
        return self._ba.copy()

    def sample(self, t: float, omega: np.ndarray, specific_force: np.ndarray) -> ImuSample:
        # one draw for the bias walks and the white noise: the same numbers as a draw of 3 for each
        walk = self._t is not None and t > self._t
        n = self.rng.standard_normal(12 if walk else 6)
        if self._t is not None and walk:  # b += sigma_w sqrt(dt) xi
            sq = math.sqrt(t - self._t)
            self._bg = self._bg + self.cfg.gyro_bias_random_walk * sq * n[0:3]
            self._ba = self._ba + self.cfg.accel_bias_random_walk * sq * n[3:6]
            n = n[6:]
        self._t = t
        gyro = omega + self._bg + self._sg * n[0:3]  # Omega + b_g + n_g
        accel = specific_force + self._ba + self._sa * n[3:6]  # a + b_a + n_a
        return ImuSample(t, gyro, accel)


def noisy_attitude(q: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """``q * Exp(n)`` with ``n ~ N(0, sigma^2 I)`` (body-frame noise), sign fixed to ``w >= 0``."""
    out = quat_multiply(q, rotvec_to_quat(sigma * rng.standard_normal(3)))
    out = out / np.linalg.norm(out)
    return -out if out[0] < 0.0 else out


class _Schedule:
    """Fires at ``rate`` on the caller's time grid (never more than once per call, no bursts)."""

    def __init__(self, rate: float) -> None:
        self.period = 1.0 / rate if rate > 0.0 else math.inf
        self.next: float | None = None

    def pending(self, t: float) -> bool:
        """Whether :meth:`due` would fire at ``t`` (without firing)."""
        return math.isfinite(self.period) and (self.next is None or t >= self.next - 1e-9)

    def due(self, t: float) -> bool:
        if not self.pending(t):
            return False
        nxt = (self.next if self.next is not None else t) + self.period
        self.next = nxt if nxt > t + 1e-9 else t + self.period
        return True


class SensorSuite:
    """All three sensors, sampled from truth at their own rates, delivered after their latencies."""

    def __init__(self, cfg: SensorConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.rng = rng
        self.imu = ImuModel(cfg, rng)
        self._imu_s = _Schedule(cfg.imu_rate)
        self._att_s = _Schedule(cfg.attitude_rate)
        self._vel_s = _Schedule(cfg.velocity_rate)
        self._queue: list[tuple[float, int, Sample]] = []
        self._seq = 0

    def idle(self, t: float) -> bool:
        """True if :meth:`step` at ``t`` would sample nothing and deliver nothing (so it can be skipped)."""
        if self._queue and self._queue[0][0] <= t + 1e-9:
            return False
        return not (self._imu_s.pending(t) or self._att_s.pending(t) or self._vel_s.pending(t))

    def velocity_due(self, t: float) -> bool:
        """True if :meth:`step` at ``t`` samples the velocity (else its ``velocity_ned`` is not read)."""
        return self._vel_s.pending(t)

    def _push(self, deliver: float, sample: Sample) -> None:
        heapq.heappush(self._queue, (deliver, self._seq, sample))
        self._seq += 1

    def step(
        self,
        t: float,
        quaternion: np.ndarray,
        omega: np.ndarray,
        velocity_ned: np.ndarray | None,
        specific_force: np.ndarray,
    ) -> list[Sample]:
        """Sample what is due at ``t`` from the true state and return what has arrived by ``t``.

        ``velocity_ned`` may be None when :meth:`velocity_due` is False (it is not read then)."""
        if self._vel_s.due(t):
            assert velocity_ned is not None, "velocity_ned is needed: the velocity is due"
            v = velocity_ned + self.cfg.velocity_noise * self.rng.standard_normal(3)
            self._push(t + self.cfg.velocity_latency, VelocitySample(t, v))
        if self._att_s.due(t):
            q = noisy_attitude(quaternion, self.cfg.attitude_noise, self.rng)
            self._push(t + self.cfg.attitude_latency, AttitudeSample(t, q))
        if self._imu_s.due(t):
            self._push(t, self.imu.sample(t, omega, specific_force))
        out: list[Sample] = []
        while self._queue and self._queue[0][0] <= t + 1e-9:
            out.append(heapq.heappop(self._queue)[2])
        return out
