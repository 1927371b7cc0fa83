"""Sensor models (sim_bridge/sensors.py): statistics, rates, latency, determinism, config validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimator.models import attitude_residual
from offboard.core.config import ConfigError, Fields
from offboard.core.geometry import euler_to_quat
from sim_bridge.sensors import ImuModel, Sample, SensorConfig, SensorSuite, VelocitySample, noisy_attitude

Q0 = euler_to_quat(0.1, -0.2, 0.7)
OMEGA = np.array([0.1, -0.2, 0.3])
V_NED = np.array([0.5, -0.1, 0.2])
F_BODY = np.array([0.0, 0.0, -10.0])


def _stream(cfg: SensorConfig, seed: int, n: int = 500, rate: float = 250.0) -> list[Sample]:
    suite = SensorSuite(cfg, np.random.default_rng(seed))
    out = []
    for i in range(n):
        out.extend(suite.step(i / rate, Q0, OMEGA, V_NED, F_BODY))
    return out


def _flat(samples: list[Sample]) -> np.ndarray:
    parts = []
    for s in samples:
        parts.append([s.t])
        for name in ("gyro", "accel", "quaternion", "velocity_ned"):
            if hasattr(s, name):
                parts.append(getattr(s, name))
    return np.concatenate(parts)


def test_defaults_are_the_datasheet_figures() -> None:
    c = SensorConfig()
    assert c.gyro_noise_density == pytest.approx(0.014 * math.pi / 180.0)  # BMI088 0.014 deg/s/sqrt(Hz)
    assert c.accel_noise_density == pytest.approx(175e-6 * 9.80665)  # BMI088 175 ug/sqrt(Hz)
    assert c.imu_rate >= 200.0
    assert c.attitude_noise == pytest.approx(math.radians(0.5))


def test_from_fields_reads_validates_and_refuses_unknown_keys() -> None:
    c = SensorConfig.from_fields(Fields({"imu_rate": 500.0, "velocity_latency": 0.05}, "sensors"))
    assert c.imu_rate == 500.0 and c.velocity_latency == 0.05 and c.attitude_rate == SensorConfig().attitude_rate
    with pytest.raises(ConfigError, match="imu_rate"):
        SensorConfig.from_fields(Fields({"imu_rate": 100.0}, "sensors"))
    with pytest.raises(ConfigError, match="attitude_rate"):
        SensorConfig.from_fields(Fields({"imu_rate": 250.0, "attitude_rate": 300.0}, "sensors"))
    with pytest.raises(ConfigError, match="gyro_noise_density"):
        SensorConfig.from_fields(Fields({"gyro_noise_density": -1.0}, "sensors"))
    with pytest.raises(ConfigError, match="unknown field"):
        SensorConfig.from_fields(Fields({"imu_rat": 250.0}, "sensors"))


def test_deterministic_per_seed_and_different_across_seeds() -> None:
    a = _flat(_stream(SensorConfig(), 7))
    b = _flat(_stream(SensorConfig(), 7))
    c = _flat(_stream(SensorConfig(), 8))
    np.testing.assert_array_equal(a, b)
    assert a.shape == c.shape and not np.allclose(a, c)


def test_imu_white_noise_matches_density() -> None:
    cfg = SensorConfig(gyro_bias_sigma=0.0, accel_bias_sigma=0.0, gyro_bias_random_walk=0.0, accel_bias_random_walk=0.0)
    imu = ImuModel(cfg, np.random.default_rng(1))
    n = 20000
    g = np.empty((n, 3))
    a = np.empty((n, 3))
    for i in range(n):
        s = imu.sample(i / cfg.imu_rate, OMEGA, F_BODY)
        g[i], a[i] = s.gyro - OMEGA, s.accel - F_BODY
    sg = cfg.gyro_noise_density * math.sqrt(cfg.imu_rate)
    sa = cfg.accel_noise_density * math.sqrt(cfg.imu_rate)
    np.testing.assert_allclose(g.std(axis=0), sg, rtol=0.03)
    np.testing.assert_allclose(a.std(axis=0), sa, rtol=0.03)
    assert np.all(np.abs(g.mean(axis=0)) < 4.0 * sg / math.sqrt(n))
    # white: lag-1 autocorrelation ~ 0
    assert abs(np.corrcoef(g[:-1, 0], g[1:, 0])[0, 1]) < 0.03


def test_imu_bias_turn_on_spread_and_random_walk_growth() -> None:
    cfg = SensorConfig(gyro_noise_density=0.0, accel_noise_density=0.0)
    rng = np.random.default_rng(2)
    imus = [ImuModel(cfg, rng) for _ in range(1000)]
    b0 = np.array([m.gyro_bias for m in imus])
    a0 = np.array([m.accel_bias for m in imus])
    np.testing.assert_allclose(b0.std(axis=0), cfg.gyro_bias_sigma, rtol=0.12)
    np.testing.assert_allclose(a0.std(axis=0), cfg.accel_bias_sigma, rtol=0.12)
    horizon = 4.0
    for m in imus:
        for t in np.arange(0.0, horizon + 1e-9, 0.2):
            m.sample(float(t), OMEGA, F_BODY)
    db = np.array([m.gyro_bias for m in imus]) - b0
    da = np.array([m.accel_bias for m in imus]) - a0
    np.testing.assert_allclose(db.std(axis=0), cfg.gyro_bias_random_walk * math.sqrt(horizon), rtol=0.12)
    np.testing.assert_allclose(da.std(axis=0), cfg.accel_bias_random_walk * math.sqrt(horizon), rtol=0.12)
    # the IMU output carries the bias
    s = imus[0].sample(horizon + 0.2, OMEGA, F_BODY)
    np.testing.assert_allclose(s.gyro, OMEGA + imus[0].gyro_bias, atol=1e-12)


def test_attitude_noise_is_white_unit_and_of_the_stated_size() -> None:
    rng = np.random.default_rng(3)
    sigma = math.radians(0.5)
    residuals = []
    for _ in range(5000):
        q = noisy_attitude(Q0, sigma, rng)
        assert abs(np.linalg.norm(q) - 1.0) < 1e-12 and q[0] >= 0.0
        residuals.append(attitude_residual(Q0, q))
    errs = np.array(residuals)
    np.testing.assert_allclose(errs.std(axis=0), sigma, rtol=0.05)
    assert np.all(np.abs(errs.mean(axis=0)) < 4.0 * sigma / math.sqrt(len(errs)))


def test_rates_latency_and_stamps() -> None:
    cfg = SensorConfig()
    suite = SensorSuite(cfg, np.random.default_rng(4))
    arrivals = []  # (arrival time, sample)
    rate = 1000.0  # a 1 kHz caller: IMU still at its own 250 Hz
    for i in range(2001):
        t = i / rate
        for s in suite.step(t, Q0, OMEGA, V_NED, F_BODY):
            arrivals.append((t, s))
    kinds = {k: [(ta, s) for ta, s in arrivals if s.kind == k] for k in ("imu", "attitude", "velocity")}
    assert len(kinds["imu"]) == pytest.approx(2.0 * cfg.imu_rate, abs=2)
    assert len(kinds["attitude"]) == pytest.approx(2.0 * cfg.attitude_rate, abs=2)
    assert len(kinds["velocity"]) == pytest.approx(2.0 * cfg.velocity_rate, abs=2)
    for kind, latency in (("imu", 0.0), ("attitude", cfg.attitude_latency), ("velocity", cfg.velocity_latency)):
        lags = np.array([ta - s.t for ta, s in kinds[kind]])
        assert np.all(lags >= latency - 1e-9) and np.all(lags < latency + 1.0 / rate + 1e-9), kind
        stamps = np.array([s.t for _, s in kinds[kind]])
        assert np.all(np.diff(stamps) > 0.0)
    vel = np.array([s.velocity_ned for _, s in kinds["velocity"] if isinstance(s, VelocitySample)]) - V_NED
    assert len(vel) == len(kinds["velocity"])
    assert 0.5 * cfg.velocity_noise < vel.std() < 1.5 * cfg.velocity_noise


def test_disabled_sources_produce_nothing() -> None:
    samples = _stream(SensorConfig(attitude_rate=0.0, velocity_rate=0.0), 5, n=100)
    assert samples and all(s.kind == "imu" for s in samples)


def test_imu_samples_are_rate_plus_bias_plus_noise_from_one_draw_per_sample() -> None:
    """ImuModel.sample against the model restated from the same generator: one draw per sample (6, or 12 with the
    bias walks first), ``Omega + b_g + n_g`` and ``a + b_a + n_a``."""
    cfg = SensorConfig()
    imu, rng = ImuModel(cfg, np.random.default_rng(5)), np.random.default_rng(5)
    bg, ba = cfg.gyro_bias_sigma * rng.standard_normal(3), cfg.accel_bias_sigma * rng.standard_normal(3)
    sg, sa = cfg.gyro_noise_density * math.sqrt(cfg.imu_rate), cfg.accel_noise_density * math.sqrt(cfg.imu_rate)
    inputs = np.random.default_rng(6)
    t_last: float | None = None
    for k in range(50):
        t = 0.004 * (k // 2 * 2)  # each time twice: no walk the second time
        omega, force = inputs.normal(size=3), inputs.normal(size=3)
        sample = imu.sample(t, omega, force)
        walk = t_last is not None and t > t_last
        n = rng.standard_normal(12 if walk else 6)
        if t_last is not None and walk:
            sq = math.sqrt(t - t_last)
            bg = bg + cfg.gyro_bias_random_walk * sq * n[0:3]
            ba = ba + cfg.accel_bias_random_walk * sq * n[3:6]
            n = n[6:]
        t_last = t
        np.testing.assert_array_equal(sample.gyro, omega + bg + sg * n[0:3])
        np.testing.assert_array_equal(sample.accel, force + ba + sa * n[3:6])
        np.testing.assert_array_equal(imu.gyro_bias, bg)
        np.testing.assert_array_equal(imu.accel_bias, ba)
