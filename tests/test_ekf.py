"""Error-state EKF (estimator/): Jacobians vs finite differences, Monte-Carlo consistency, faults, adapter."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
from scipy.stats import chi2

from estimator.config import EstimatorConfig, chi2_ppf
from estimator.ekf import ErrorStateEkf, StateEstimate
from estimator.models import (
    H_ATTITUDE,
    H_VELOCITY_NED,
    ImuReading,
    NominalState,
    attitude_residual,
    inject,
    innovation_nis,
    output_jacobian,
    predict,
    quat_times_exp,
    reset_covariance,
    reset_jacobian,
    state_error,
    velocity_body_jacobian,
    velocity_body_predict,
)
from offboard.core import estimate
from offboard.core.config import ConfigError, Fields
from offboard.core.geometry import quat_to_rot, so3_exp
from offboard.core.vehicle import PlantState
from sim_bridge.harness.ekf_source import EkfStateSource
from sim_bridge.harness.evaluation import (
    PAPER_PERTURBATIONS,
    PAPER_VEHICLE,
    Fault,
    Flight,
    RunResult,
    representative_flight,
    run_filter,
)
from sim_bridge.sensors import AttitudeSample, ImuSample, Sample, SensorConfig, VelocitySample

G = PAPER_VEHICLE.gravity
N_MC = 50


def _random_state(rng: np.random.Generator, rate_scale: float = 1.0) -> tuple[NominalState, ImuReading]:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    q = q if q[0] >= 0 else -q
    bg = 0.05 * rng.normal(size=3)
    x = NominalState(q, rng.normal(size=3), bg, 0.2 * rng.normal(size=3))
    imu = ImuReading(rate_scale * rng.normal(size=3) + bg, np.array([0.0, 0.0, -G]) + rng.normal(size=3))
    return x, imu


# -- Jacobians ------------------------------------------------------------------------------------


@pytest.mark.parametrize(("rate_scale", "dt"), [(0.0, 0.004), (1.0, 0.004), (3.0, 0.05), (20.0, 0.02)])
def test_process_jacobian_matches_central_differences(rate_scale: float, dt: float) -> None:
    rng = np.random.default_rng(int(rate_scale * 10) + 1)
    x, imu = _random_state(rng, rate_scale)
    f_an = predict(x, imu, dt, G)[1]

    def prop(dx: np.ndarray) -> NominalState:
        return predict(inject(x, dx), imu, dt, G)[0]

    ref = prop(np.zeros(12))
    eps = 1e-6
    f_num = np.zeros((12, 12))
    for i in range(12):
        d = np.zeros(12)
        d[i] = eps
        f_num[:, i] = (state_error(prop(d), ref) - state_error(prop(-d), ref)) / (2 * eps)
    np.testing.assert_allclose(f_an, f_num, atol=1e-8)
    # and the map itself: R+ = R Exp(w dt), v+ = v + (R Exp(w dt / 2) f + g e3) dt, biases held
    w, f = imu.gyro - x.b_g, imu.accel - x.b_a
    x_next = predict(x, imu, dt, G)[0]
    np.testing.assert_allclose(quat_to_rot(x_next.q), quat_to_rot(x.q) @ so3_exp(dt * w), atol=1e-12)
    v_next = x.v + dt * (quat_to_rot(x.q) @ so3_exp(0.5 * dt * w) @ f + G * np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(x_next.v, v_next, atol=1e-12)
    np.testing.assert_array_equal(np.concatenate((x_next.b_g, x_next.b_a)), np.concatenate((x.b_g, x.b_a)))


def test_measurement_jacobians_match_central_differences() -> None:
    rng = np.random.default_rng(5)
    x, _ = _random_state(rng)
    eps = 1e-6

    def num(h: Callable[[NominalState], np.ndarray]) -> np.ndarray:
        cols = []
        for i in range(12):
            d = np.zeros(12)
            d[i] = eps
            cols.append((h(inject(x, d)) - h(inject(x, -d))) / (2 * eps))
        return np.array(cols).T

    # attitude: innovation z boxminus h(x) with z = h(x_true): d/d dx of Log(R_hat^T R(x + dx))
    np.testing.assert_allclose(num(lambda xx: attitude_residual(x.q, xx.q)), H_ATTITUDE, atol=1e-8)
    np.testing.assert_allclose(num(lambda xx: xx.v), H_VELOCITY_NED, atol=1e-8)
    r = quat_to_rot(x.q)
    np.testing.assert_allclose(
        num(lambda xx: velocity_body_predict(quat_to_rot(xx.q), xx.v)), velocity_body_jacobian(r, x.v), atol=1e-8
    )
    # outputs (dtheta, V_body, Omega = gyro - b_g)
    gyro = rng.normal(size=3)

    def out(xx: NominalState) -> np.ndarray:
        return np.concatenate((attitude_residual(x.q, xx.q), quat_to_rot(xx.q).T @ xx.v, gyro - xx.b_g))

    np.testing.assert_allclose(num(out), output_jacobian(r, x.v), atol=1e-8)


def test_gate_nis_is_filterpys_and_the_reset_is_g_p_gt() -> None:
    """The gate's NIS (innovation_nis) is filterpy's y^T S^-1 y for the attitude, NED velocity and body velocity
    updates; reset_covariance is G P+ G^T, and not P+."""
    from filterpy.kalman import KalmanFilter

    rng = np.random.default_rng(8)
    a = rng.normal(size=(12, 12))
    p = a @ a.T * 1e-3 + 1e-4 * np.eye(12)
    y = 0.01 * rng.normal(size=3)
    x, _ = _random_state(rng)
    dense = velocity_body_jacobian(quat_to_rot(x.q), x.v)
    for h, r_var in ((H_ATTITUDE, 1e-4), (H_VELOCITY_NED, 2.5e-3), (dense, 2.5e-3)):
        kf = KalmanFilter(dim_x=12, dim_z=3)
        kf.x, kf.P = np.zeros(12), p.copy()
        kf.update(y, R=r_var * np.eye(3), H=h)
        nis = innovation_nis(p, h, y, r_var * np.eye(3))
        assert nis == pytest.approx(float(y @ kf.SI @ y), rel=1e-10)
        g = reset_jacobian(kf.x[0:3])
        p_reset = reset_covariance(kf.P, kf.x[0:3])
        np.testing.assert_allclose(p_reset, g @ kf.P @ g.T, rtol=1e-10, atol=1e-15)
        assert np.max(np.abs(p_reset - kf.P)) > 1e-3 * np.max(np.abs(kf.P[0:3, 0:3]))  # the reset does something


def test_reset_jacobian_matches_finite_differences() -> None:
    """After injecting dtheta_hat the error is redefined, dtheta' = Log(Exp(dtheta_hat)^T Exp(dtheta)); G is
    its Jacobian to first order in |dtheta_hat| (the standard ESKF reset), so the mismatch is O(|dtheta_hat|^2)."""
    rng = np.random.default_rng(6)
    direction = rng.normal(size=3)
    one = np.array([1.0, 0.0, 0.0, 0.0])
    eps = 1e-7
    for scale in (0.1, 0.01):
        dth = scale * direction
        num = np.zeros((3, 3))
        for i in range(3):
            d = np.zeros(3)
            d[i] = eps
            err_p = attitude_residual(quat_times_exp(one, dth), quat_times_exp(one, dth + d))
            err_m = attitude_residual(quat_times_exp(one, dth), quat_times_exp(one, dth - d))
            num[:, i] = (err_p - err_m) / (2 * eps)
        g = reset_jacobian(dth)
        assert np.max(np.abs(g[0:3, 0:3] - num)) < 0.25 * float(dth @ dth)
        assert np.max(np.abs(g[0:3, 0:3] - np.eye(3))) > 0.1 * scale  # and it is not just the identity
        np.testing.assert_allclose(g[3:, 3:], np.eye(9))


def test_quaternion_perturbation_and_residual_are_exp_and_log() -> None:
    rng = np.random.default_rng(7)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        phi = rng.normal(size=3)
        np.testing.assert_allclose(quat_to_rot(quat_times_exp(q, phi)), quat_to_rot(q) @ so3_exp(phi), atol=1e-12)
        assert quat_times_exp(q, phi)[0] >= 0.0
        np.testing.assert_allclose(attitude_residual(q, quat_times_exp(q, 0.3 * phi / np.linalg.norm(phi))),
                                   0.3 * phi / np.linalg.norm(phi), atol=1e-12)  # fmt: skip


def test_chi2_ppf_matches_scipy() -> None:
    for p in (0.025, 0.5, 0.975, 0.999):
        for dof in (1, 3, 6, 12, 600):
            assert chi2_ppf(p, dof) == pytest.approx(chi2.ppf(p, dof), rel=1e-6)
    assert EstimatorConfig().gate3 == pytest.approx(16.266, abs=1e-3)


def test_estimator_config_from_fields() -> None:
    c = EstimatorConfig.from_fields(Fields({"velocity_noise": 0.1}, "estimator"), gravity=10.0)
    assert c.gravity == 10.0 and c.velocity_noise == 0.1
    assert EstimatorConfig.from_fields(Fields({"gravity": 9.81}, "estimator"), gravity=10.0).gravity == 9.81
    with pytest.raises(ConfigError, match="unknown field"):
        EstimatorConfig.from_fields(Fields({"velocity_nois": 0.1}, "estimator"))
    with pytest.raises(ConfigError, match="attitude_noise"):
        EstimatorConfig.from_fields(Fields({"attitude_noise": 0.0}, "estimator"))
    with pytest.raises(ConfigError, match="gate_probability"):
        EstimatorConfig.from_fields(Fields({"gate_probability": 1.0}, "estimator"))
    with pytest.raises(ValueError, match="velocity_noise"):
        EstimatorConfig(velocity_noise=-1.0)


# -- Monte-Carlo consistency ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def flight() -> Flight:
    return representative_flight(duration=4.0)


@pytest.fixture(scope="module")
def mc(flight: Flight) -> list[RunResult]:
    return [run_filter(flight, seed=s, every=5) for s in range(N_MC)]


def _in_bounds(avg: np.ndarray, dof: int, n_runs: int) -> tuple[float, float, float]:
    lo, hi = chi2.ppf([0.025, 0.975], dof * n_runs) / n_runs
    return lo, hi, np.mean((avg > lo) & (avg < hi))


def test_mc_average_nees_inside_95_percent_bounds(mc: list[RunResult]) -> None:
    nees = np.mean([r.nees for r in mc], axis=0)  # average over runs at each epoch (12 dof)
    lo, hi, frac = _in_bounds(nees, 12, N_MC)
    assert lo < nees.mean() < hi, (nees.mean(), lo, hi)
    # most epochs inside too; not 95 %: the bias errors of a run persist for seconds, so consecutive epochs'
    # averages are strongly correlated and leave the band together (seen with other seed sets: 83 %)
    assert frac > 0.75, frac
    nees6 = np.mean([r.nees_av for r in mc], axis=0)  # attitude + velocity only
    lo6, hi6, frac6 = _in_bounds(nees6, 6, N_MC)
    assert lo6 < nees6.mean() < hi6 and frac6 > 0.75, (nees6.mean(), lo6, hi6, frac6)


@pytest.mark.parametrize("kind", ["attitude", "velocity"])
def test_mc_average_nis_inside_95_percent_bounds(mc: list[RunResult], kind: str) -> None:
    n_upd = min(len(r.nis[kind]) for r in mc)
    assert n_upd > 150
    nis = np.mean([r.nis[kind][:n_upd] for r in mc], axis=0)  # average over runs at each update
    lo, hi, frac = _in_bounds(nis, 3, N_MC)
    assert lo < nis.mean() < hi, (nis.mean(), lo, hi)
    assert frac > 0.85, frac
    pooled = np.concatenate([r.nis[kind] for r in mc])  # every update of every run: a much tighter band
    lo_p, hi_p = chi2.ppf([0.025, 0.975], 3 * len(pooled)) / len(pooled)
    assert lo_p < pooled.mean() < hi_p, (pooled.mean(), lo_p, hi_p)


def test_mc_filter_beats_the_raw_measurements(mc: list[RunResult]) -> None:
    rms = lambda x: float(np.sqrt(np.mean(np.square(x))))  # noqa: E731
    att = rms(np.concatenate([np.linalg.norm(r.err[:, 0:3], axis=1) for r in mc]))
    raw_att = rms(np.concatenate([r.raw_att_err for r in mc]))
    vel = rms(np.concatenate([np.linalg.norm(r.err[:, 3:6], axis=1) for r in mc]))
    raw_vel = rms(np.concatenate([np.linalg.norm(r.raw_vel_err, axis=1) for r in mc]))
    om = rms(np.concatenate([np.linalg.norm(r.omega_err, axis=1) for r in mc]))
    raw_om = rms(np.concatenate([np.linalg.norm(r.raw_gyro_err, axis=1) for r in mc]))
    assert att < 0.5 * raw_att, (att, raw_att)
    assert vel < 0.5 * raw_vel, (vel, raw_vel)
    assert om < raw_om, (om, raw_om)


def test_mc_covariance_stays_symmetric_positive_definite_and_gating_is_rare(mc: list[RunResult]) -> None:
    for r in mc:
        assert r.finite
        assert np.all(r.p_min_eig > 0.0)
        assert np.all(r.p_asym < 1e-12)
        assert not any(r.degraded[5:])  # after the first measurements nothing is degraded
    total = sum(len(r.nis["attitude"]) + len(r.nis["velocity"]) for r in mc)
    rejected = sum(r.counters.get("attitude_rejected", 0) + r.counters.get("velocity_rejected", 0) for r in mc)
    assert rejected < 0.005 * total  # ~0.1 % expected at the 99.9 % gate


# -- timing: delayed measurements are fused at their own time ------------------------------------


def _samples(flight: Flight, sensor_cfg: SensorConfig, seed: int = 3) -> list[tuple[float, Sample]]:
    from sim_bridge.sensors import SensorSuite

    suite = SensorSuite(sensor_cfg, np.random.default_rng(seed))
    out = []
    for i, t in enumerate(flight.t):
        for s in suite.step(float(t), flight.quaternion[i], flight.omega[i], flight.velocity_ned[i],
                            flight.specific_force[i]):  # fmt: skip
            out.append((float(t), s))
    return out


def _feed(ekf: ErrorStateEkf, s: Sample) -> bool | str:
    if s.kind == "imu":
        return ekf.push_imu(s.t, s.gyro, s.accel)
    if s.kind == "attitude":
        return ekf.push_attitude(s.t, s.quaternion)
    return ekf.push_velocity_ned(s.t, s.velocity_ned)


def _ekf(flight: Flight, cfg: EstimatorConfig | None = None) -> ErrorStateEkf:
    ekf = ErrorStateEkf(cfg or EstimatorConfig(gravity=G))
    ekf.initialize(float(flight.t[0]) - 1e-3, flight.quaternion[0], flight.velocity_ned[0])
    return ekf


def test_delayed_measurements_give_the_same_estimate_as_undelayed_ones(flight: Flight) -> None:
    """Buffer + replay is exact: the same samples delivered 30-60 ms late give the same state."""
    sc = SensorConfig(attitude_latency=0.0, velocity_latency=0.0)
    samples = [s for _, s in _samples(flight, sc)]
    a = _ekf(flight)
    for s in samples:
        _feed(a, s)
    # deliver measurements late (attitude +32 ms, velocity +60 ms), keeping each source's own order
    delay = {"imu": 0.0, "attitude": 0.032, "velocity": 0.06}
    late = sorted(samples, key=lambda s: (s.t + delay[s.kind], s.kind != "imu"))
    b = _ekf(flight)
    for s in late:
        _feed(b, s)
    assert b.counters["replays"] > 100
    assert b.counters["attitude"] == a.counters["attitude"] and b.counters["velocity"] == a.counters["velocity"]
    np.testing.assert_allclose(b.q, a.q, atol=1e-10)
    np.testing.assert_allclose(b.v, a.v, atol=1e-10)
    np.testing.assert_allclose(b.P, a.P, atol=1e-12)
    # reading the estimate after every sample (which re-runs the steps a delayed measurement left behind
    # earlier than the next IMU sample would) changes nothing
    d = _ekf(flight)
    for s in late:
        _feed(d, s)
        d.estimate()
    np.testing.assert_array_equal(d.q, b.q)
    np.testing.assert_array_equal(d.v, b.v)
    np.testing.assert_array_equal(d.P, b.P)
    # fusing them at arrival time instead would be measurably worse: check the replay is doing something
    c = _ekf(flight)
    for s in late:
        if s.kind == "imu":
            _feed(c, s)
        else:
            arrival = s.t + delay[s.kind]
            _feed(c, s.__class__(arrival, *[getattr(s, f) for f in s.__dataclass_fields__ if f not in ("t", "kind")]))
    assert np.linalg.norm(c.v - a.v) > 10 * np.linalg.norm(b.v - a.v) + 1e-6


def test_measurement_between_imu_samples_is_fused_at_its_stamp() -> None:
    """A velocity measurement stamped mid-step is fused after propagating exactly to its stamp."""
    cfg = EstimatorConfig(gravity=G)
    ekf = ErrorStateEkf(cfg)
    ekf.initialize(0.0, np.array([1.0, 0, 0, 0]), np.zeros(3))
    f = np.array([1.0, 0.0, -G])  # 1 m/s^2 forward
    ekf.push_imu(0.0, np.zeros(3), f)
    assert ekf.push_velocity_ned(0.002, np.array([0.002, 0.0, 0.0])) == "pending"
    ekf.push_imu(0.004, np.zeros(3), f)
    assert ekf.counters["velocity"] == 1 and ekf.t == 0.004
    # the innovation was taken at t = 2 ms (v = 2 mm/s), so the measurement agreed with the prediction: the
    # estimate is exactly the dead-reckoned 4 mm/s
    np.testing.assert_allclose(ekf.v, [0.004, 0.0, 0.0], atol=1e-12)


# -- faults -----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def long_flight() -> Flight:
    return representative_flight(duration=9.0)


def _drop(kind: str, t0: float, t1: float) -> Fault:
    def fault(t: float, samples: list[Sample]) -> list[Sample]:
        return [s for s in samples if not (s.kind == kind and t0 <= s.t < t1)]

    return fault


def _recovered(r: RunResult, t_from: float, k_sigma: float = 4.0) -> float:
    sel = r.t >= t_from
    z = np.abs(r.err[sel, 0:6]) / r.sigma[sel, 0:6]
    return float(np.max(z))


def _ok_cov(r: RunResult) -> bool:
    return r.finite and bool(np.all(r.p_min_eig > 0.0) and np.all(r.p_asym < 1e-12))


def test_imu_gap_half_a_second(flight: Flight) -> None:
    r = run_filter(flight, seed=11, fault=_drop("imu", 2.0, 2.5), every=5)
    assert _ok_cov(r)
    gap = (r.t > 2.06) & (r.t < 2.5)
    assert all("imu" in m for m, g in zip(r.missing, gap, strict=True) if g)
    assert all({"attitude", "velocity", "omega"} <= set(d) for d, g in zip(r.degraded, gap, strict=True) if g)
    assert r.counters["virtual_steps"] > 10  # attitude and velocity kept being fused during the gap
    after = r.t > 2.6
    assert not any(d for d, a in zip(r.degraded, after, strict=True) if a)
    assert _recovered(r, 2.6) < 4.5
    # the filter kept the attitude during the gap to within a few (inflated) sigmas
    assert np.max(np.abs(r.err[gap, 0:3]) / r.sigma[gap, 0:3]) < 4.5
    assert np.degrees(np.max(np.linalg.norm(r.err[gap, 0:3], axis=1))) < 3.0


def test_velocity_source_lost_for_five_seconds(long_flight: Flight) -> None:
    r = run_filter(long_flight, seed=12, fault=_drop("velocity", 1.5, 6.5), every=5)
    assert _ok_cov(r)
    lost = (r.t > 1.5 + 0.35) & (r.t < 6.5)
    assert all("velocity" in d and "attitude" not in d for d, m in zip(r.degraded, lost, strict=True) if m)
    assert all(m == ("velocity",) for m, s in zip(r.missing, lost, strict=True) if s)
    sig = r.sigma[:, 3:6].max(axis=1)
    assert sig[np.searchsorted(r.t, 6.4)] > 2.0 * sig[np.searchsorted(r.t, 1.4)]  # honest growth
    assert np.max(np.abs(r.err[lost, 3:6]) / r.sigma[lost, 3:6]) < 4.5  # and consistent meanwhile
    assert np.max(np.linalg.norm(r.err[lost, 3:6], axis=1)) < 0.5
    after = r.t > 7.0
    assert not any(d for d, a in zip(r.degraded, after, strict=True) if a)
    assert _recovered(r, 7.0) < 4.5
    assert np.max(np.linalg.norm(r.err[after, 3:6], axis=1)) < 0.1


def test_nan_burst_is_rejected_counted_and_survived(flight: Flight) -> None:
    def nan_burst(t: float, samples: list[Sample]) -> list[Sample]:
        out = []
        for s in samples:
            if 1.5 <= s.t < 1.8:
                nan = np.full(3, np.nan)
                if s.kind == "imu":
                    s = ImuSample(s.t, nan, np.array([np.inf, 0.0, 0.0]))
                elif s.kind == "attitude":
                    s = AttitudeSample(s.t, np.array([np.nan, 0, 0, 1.0]))
                else:
                    s = VelocitySample(s.t, nan)
            out.append(s)
        return out

    r = run_filter(flight, seed=13, fault=nan_burst, every=5)
    assert _ok_cov(r)
    c = r.counters
    assert c["imu_nonfinite"] == pytest.approx(75, abs=1)
    assert c["attitude_nonfinite"] == pytest.approx(15, abs=1) and c["velocity_nonfinite"] == pytest.approx(15, abs=1)
    burst = (r.t > 1.6) & (r.t < 1.8)
    assert all({"attitude", "velocity", "omega"} <= set(d) for d, b in zip(r.degraded, burst, strict=True) if b)
    after = r.t > 2.2
    assert not any(d for d, a in zip(r.degraded, after, strict=True) if a)
    assert _recovered(r, 2.2) < 4.5


def test_single_backwards_timestamp_is_dropped(flight: Flight) -> None:
    def glitch(t: float, samples: list[Sample]) -> list[Sample]:
        return [ImuSample(s.t - 1.0, s.gyro, s.accel) if (s.kind == "imu" and abs(s.t - 2.0) < 1e-9) else s
                for s in samples]  # fmt: skip

    r = run_filter(flight, seed=14, fault=glitch, every=5)
    ref = run_filter(flight, seed=14, every=5)
    assert r.counters["imu_out_of_order"] == 1 and r.counters.get("clock_resets", 0) == 0
    assert _ok_cov(r)
    np.testing.assert_allclose(r.err[-1], ref.err[-1], atol=2e-3)  # one missing IMU sample: negligible


def test_clock_jump_backwards_is_detected_reported_and_recovered(flight: Flight) -> None:
    jump_at, jump = 2.0, 1.5

    def vehicle_time(t: float) -> float:
        return t - jump if t >= jump_at else t

    def shifted(t: float, samples: list[Sample]) -> list[Sample]:
        out = []
        for s in samples:
            if s.t >= jump_at:
                fields = {f: getattr(s, f) for f in s.__dataclass_fields__ if f != "kind"}
                fields["t"] = s.t - jump
                s = s.__class__(**fields)
            out.append(s)
        return out

    r = run_filter(flight, seed=15, fault=shifted, clock=vehicle_time, every=5)
    assert _ok_cov(r)
    c = r.counters
    cfg = EstimatorConfig()
    assert c["clock_resets"] == 1
    assert c["imu_out_of_order"] == cfg.clock_reset_samples
    during = (r.t >= jump_at) & (r.t < jump_at + (cfg.clock_reset_samples - 1) / 250.0)
    assert during.any() and all("clock" in m for m, d in zip(r.missing, during, strict=True) if d)
    after = r.t > jump_at + 0.6
    assert not any(d for d, a in zip(r.degraded, after, strict=True) if a)
    assert _recovered(r, jump_at + 0.6) < 4.5


def test_duplicates_out_of_order_and_outliers_are_counted() -> None:
    ekf = ErrorStateEkf(EstimatorConfig(gravity=G))
    ekf.initialize(0.0, np.array([1.0, 0, 0, 0]), np.zeros(3))
    f = np.array([0.0, 0.0, -G])
    for i in range(50):
        assert ekf.push_imu(0.004 * (i + 1), np.zeros(3), f)
    assert not ekf.push_imu(0.2, np.zeros(3), f)
    assert ekf.counters["imu_duplicate"] == 1
    q_id = np.array([1.0, 0, 0, 0])
    assert ekf.push_attitude(0.1, q_id) == "accept"  # delayed -> replayed -> accepted
    assert ekf.push_attitude(0.1, q_id) == "duplicate"
    assert ekf.push_attitude(0.09, q_id) == "out_of_order"
    q_before = ekf.q.copy()
    outlier = quat_times_exp(q_id, np.radians([30.0, 0.0, 0.0]))
    assert ekf.push_attitude(0.15, outlier) == "reject"
    np.testing.assert_allclose(ekf.q, q_before, atol=1e-12)  # state untouched by the rejected innovation
    assert ekf.counters["attitude_rejected"] == 1
    assert ekf.push_attitude(0.16, np.array([1.0, 0, 0, np.nan])) == "nonfinite"
    assert ekf.push_velocity_ned(-1.0, np.zeros(3)) == "too_old"
    assert ekf.push_attitude(0.17, np.array([0.1, 0, 0, 0])) == "invalid"
    assert ekf.counters["attitude_nonfinite"] == 1 and ekf.counters["velocity_too_old"] == 1


def test_persistent_offset_is_reacquired_after_gate_resets() -> None:
    """A source that jumps (e.g. an autopilot yaw reset) is rejected, then re-acquired, not ignored forever."""
    cfg = EstimatorConfig(gravity=G)
    ekf = ErrorStateEkf(cfg)
    ekf.initialize(0.0, np.array([1.0, 0, 0, 0]), np.zeros(3))
    f = np.array([0.0, 0.0, -G])
    q_new = quat_times_exp(np.array([1.0, 0, 0, 0]), np.radians([0.0, 0.0, 20.0]))
    t = 0.0
    for i in range(1, 2001):
        t = 0.004 * i
        if i % 5 == 0:
            ekf.push_attitude(t, np.array([1.0, 0, 0, 0]) if t < 2.0 else q_new)
        ekf.push_imu(t, np.zeros(3), f)
    assert ekf.counters["attitude_rejected"] >= cfg.gate_reset_count - 1
    assert ekf.counters["attitude_gate_resets"] >= 1
    assert abs(np.degrees(attitude_residual(ekf.q, q_new)[2])) < 0.5
    assert np.all(np.linalg.eigvalsh(ekf.P) > 0)


def test_without_a_velocity_source_velocity_is_reported_degraded(flight: Flight) -> None:
    r = run_filter(flight, SensorConfig(velocity_rate=0.0), seed=16, every=5)
    assert _ok_cov(r)
    assert all("velocity" in d and "attitude" not in d for d in r.degraded[20:])


# -- adapter for the in-process runner -----------------------------------------------------------


def _drive(source: EkfStateSource, flight: Flight, n: int | None = None) -> list[StateEstimate]:
    out = []
    for i, s in enumerate(flight.states[: n or len(flight.states)]):
        out.append(source.update(s, float(flight.thrust[i])) if i else source.reset(s))
    return out


@pytest.mark.parametrize("with_vehicle", [True, False])
def test_ekf_state_source_tracks_truth(flight: Flight, with_vehicle: bool) -> None:
    vehicle, drag = (PAPER_VEHICLE, PAPER_PERTURBATIONS.drag) if with_vehicle else (None, None)
    src = EkfStateSource(SensorConfig(), EstimatorConfig(gravity=G), seed=3, vehicle=vehicle, drag=drag)
    est = _drive(src, flight)
    k0 = 250
    att = [np.linalg.norm(attitude_residual(flight.quaternion[i], _q(e.rotation))) for i, e in enumerate(est)][k0:]
    vel = [np.linalg.norm(e.velocity - flight.velocity_body[i]) for i, e in enumerate(est)][k0:]
    om = [np.linalg.norm(e.omega - flight.omega[i]) for i, e in enumerate(est)][k0:]
    assert np.sqrt(np.mean(np.square(att))) < math.radians(0.3)
    assert np.sqrt(np.mean(np.square(vel))) < (0.04 if with_vehicle else 0.06)
    assert np.sqrt(np.mean(np.square(om))) < 0.02
    e = est[-1]
    assert e.t == flight.t[-1] and e.rotation.shape == (3, 3) and e.covariance.shape == (9, 9)
    assert np.all(np.linalg.eigvalsh(e.covariance) > 0) and e.degraded == ()
    assert src.counters["imu"] == len(flight.t) - 1  # reset() aligns, update() samples


def test_ekf_state_source_is_deterministic_and_checks_gravity(flight: Flight) -> None:
    a = _drive(EkfStateSource(seed=4, estimator_config=EstimatorConfig(gravity=G), vehicle=PAPER_VEHICLE), flight, 300)
    b = _drive(EkfStateSource(seed=4, estimator_config=EstimatorConfig(gravity=G), vehicle=PAPER_VEHICLE), flight, 300)
    np.testing.assert_array_equal(a[-1].rotation, b[-1].rotation)
    np.testing.assert_array_equal(a[-1].velocity, b[-1].velocity)
    with pytest.raises(ValueError, match="gravity"):
        EkfStateSource(vehicle=PAPER_VEHICLE)  # default g = 9.80665 != the paper's 10


@pytest.mark.parametrize("imu_rate", [1000.0, 250.0])
def test_ekf_state_source_at_1khz_calls(imu_rate: float) -> None:
    """Called at 1 kHz: with a 1 kHz IMU every call is a step; with a 250 Hz IMU the estimate between IMU
    samples is extrapolated from the newest step (and still accurate, and not flagged)."""
    fl = representative_flight(duration=2.0, rate=1000.0)
    src = EkfStateSource(SensorConfig(imu_rate=imu_rate), EstimatorConfig(gravity=G), seed=5, vehicle=PAPER_VEHICLE,
                         drag=PAPER_PERTURBATIONS.drag)  # fmt: skip
    est = _drive(src, fl)
    assert src.counters["imu"] == pytest.approx((len(fl.t) - 1) * imu_rate / 1000.0, abs=1)
    vel = [np.linalg.norm(e.velocity - fl.velocity_body[i]) for i, e in enumerate(est)][500:]
    att = [np.linalg.norm(attitude_residual(fl.quaternion[i], _q(e.rotation))) for i, e in enumerate(est)][500:]
    assert np.sqrt(np.mean(np.square(vel))) < 0.05
    assert np.sqrt(np.mean(np.square(att))) < math.radians(0.3)
    assert all(e.degraded == () for e in est[100:])
    assert all(e.t == s.time for e, s in zip(est, fl.states, strict=True))


def _q(r: np.ndarray) -> np.ndarray:
    from offboard.core.geometry import rot_to_quat

    return rot_to_quat(r)


def test_state_estimate_covariance_is_the_output_covariance(flight: Flight) -> None:
    """The 9x9 output covariance is J P J^T (+ gyro white noise on Omega)."""
    r = run_filter(flight, seed=17, every=50)
    ekf = r.ekf
    est = ekf.estimate()
    j = output_jacobian(quat_to_rot(ekf.q), ekf.v)
    np.testing.assert_allclose(est.covariance[0:6, 0:6], (j @ ekf.P @ j.T)[0:6, 0:6], atol=1e-15)
    assert np.all(np.diag(est.covariance)[6:9] > np.diag(ekf.P)[6:9])
    _ = PlantState  # (the adapter takes PlantState; imported for the type)


def test_configs_sensors_toml_loads_and_documents_the_defaults() -> None:
    from pathlib import Path

    from offboard.core.config import load_toml

    data = load_toml(Path(__file__).resolve().parent.parent / "configs" / "sensors.toml")
    sc = SensorConfig.from_fields(Fields(data["sensors"], "sensors"))
    ec = EstimatorConfig.from_fields(Fields(data["estimator"], "estimator"))
    assert ec.gravity == G
    d_s, d_e = SensorConfig(), EstimatorConfig()
    for name in d_s.__dataclass_fields__:
        assert getattr(sc, name) == pytest.approx(getattr(d_s, name), rel=1e-3), name
    for name in d_e.__dataclass_fields__:
        if name != "gravity":
            assert getattr(ec, name) == pytest.approx(getattr(d_e, name), rel=1e-3), name
    # the filter's noise model is the sensors' one
    assert ec.gyro_noise_density == sc.gyro_noise_density and ec.attitude_noise == sc.attitude_noise


def test_closed_loop_with_the_ekf_in_the_loop_flies_like_truth_in_the_loop() -> None:
    """The controller fed by EkfStateSource (sensors -> EKF) flies the perturbed flight as it does on truth."""
    from sim_bridge.harness.evaluation import _velocity_command, closed_loop_flight

    src = EkfStateSource(SensorConfig(), EstimatorConfig(gravity=G), seed=2, vehicle=PAPER_VEHICLE,
                         drag=PAPER_PERTURBATIONS.drag)  # fmt: skip
    states, ests = closed_loop_flight(src, duration=5.0)
    ref = representative_flight(duration=5.0)  # truth in the loop
    t = np.array([s.time for s in states])
    track = np.array([np.linalg.norm(s.velocity_ned - _velocity_command(s.time)[0]) for s in states])
    track_ref = np.array([np.linalg.norm(s.velocity_ned - _velocity_command(s.time)[0]) for s in ref.states])
    late = t > 2.0
    assert np.sqrt(np.mean(track[late] ** 2)) < 1.2 * np.sqrt(np.mean(track_ref[late] ** 2))
    dev = max(np.linalg.norm(a.velocity_ned - b.velocity_ned) for a, b in zip(states, ref.states, strict=True))
    assert dev < 0.1
    assert all(e.degraded == () for e in ests[50:])


def test_forward_time_jumps_do_not_stall_or_wreck_the_filter(flight: Flight) -> None:
    """A future-stamped measurement is dropped (>2 s) or merely waits (<2 s); a forward IMU clock jump
    re-anchors; either way the IMU keeps being used and the estimate recovers."""

    def glitches(t: float, samples: list[Sample]) -> list[Sample]:
        out = []
        for s in samples:
            fields = {f: getattr(s, f) for f in s.__dataclass_fields__ if f != "kind"}
            if s.kind == "attitude" and abs(s.t - 1.0) < 1e-9:
                fields["t"] = s.t + 100.0  # far future: dropped
            elif s.kind == "velocity" and abs(s.t - 1.2) < 1e-9:
                fields["t"] = s.t + 1.0  # near future: pending, must not stop the IMU
            elif s.t >= 2.5:
                fields["t"] = s.t + 10.0  # the whole clock jumps forward by 10 s
            out.append(s.__class__(**fields))
        return out

    r = run_filter(flight, seed=18, fault=glitches, clock=lambda t: t + 10.0 if t >= 2.5 else t, every=5)
    c = r.counters
    assert _ok_cov(r)
    assert c["attitude_future"] == 1 and c["imu_time_jump"] == 1
    assert c["velocity_reordered"] == 1 and c["velocity_out_of_order"] == 2  # the glitch cost 2 samples
    assert c.get("imu_late", 0) == 0 and c.get("virtual_steps", 0) == 0
    assert c["imu"] > 0.95 * len(flight.t)
    after = r.t > 3.1
    assert not any(d for d, a in zip(r.degraded, after, strict=True) if a)
    assert _recovered(r, 3.1) < 4.5


# -- the app's estimator interface: telemetry samples as the app decodes them (offboard.core.estimate) ---------

Imu, Att, Pos, Odom = estimate.ImuSample, estimate.AttitudeSample, estimate.PositionSample, estimate.OdometrySample


def test_telemetry_estimator_behind_the_app_interface(flight: Flight) -> None:
    """EkfTelemetryEstimator takes the app's samples and returns an estimate the controller can use."""
    from estimator.telemetry import EkfTelemetryEstimator

    est = EkfTelemetryEstimator(EstimatorConfig(gravity=G))
    assert est.estimate() is None
    for _, s in _samples(flight, SensorConfig()):
        if s.kind == "imu":
            est.handle(Imu(s.t, s.accel, s.gyro))
        elif s.kind == "attitude":
            est.handle(Att(s.t, s.quaternion, np.zeros(3)))
        else:
            est.handle(Pos(s.t, np.array([1.0, 2.0, -3.0]), s.velocity_ned))
    e = est.estimate()
    k = len(flight.t) - 1
    assert e is not None and e.t == pytest.approx(flight.t[k])
    assert np.degrees(np.linalg.norm(attitude_residual(flight.quaternion[k], _q(e.rotation)))) < 1.0
    assert np.linalg.norm(e.velocity - flight.velocity_body[k]) < 0.1
    assert np.linalg.norm(e.omega - flight.omega[k]) < 0.05
    np.testing.assert_array_equal(e.position, [1.0, 2.0, -3.0])
    assert e.degraded == () and est.ekf.counters["imu"] > 0.95 * len(flight.t)


def test_telemetry_estimator_with_odometry_body_velocity(flight: Flight) -> None:
    from estimator.telemetry import EkfTelemetryEstimator

    est = EkfTelemetryEstimator(EstimatorConfig(gravity=G))
    rng = np.random.default_rng(9)
    for _, s in _samples(flight, SensorConfig(velocity_rate=0.0)):
        if s.kind == "imu":
            est.handle(Imu(s.t, s.accel, s.gyro))
        else:  # ODOMETRY: the attitude sample plus a noisy body velocity at the same stamp
            assert s.kind == "attitude"  # no velocity source
            j = int(round(s.t / (flight.t[1] - flight.t[0])))
            vb = flight.velocity_body[j] + 0.05 * rng.standard_normal(3)
            est.handle(Odom(s.t, np.zeros(3), s.quaternion, vb, np.zeros(3)))
    e = est.estimate()
    assert e is not None
    c = est.ekf.counters
    assert c["velocity_body"] > 150 and c.get("velocity_body_rejected", 0) < 3
    assert np.linalg.norm(e.velocity - flight.velocity_body[-1]) < 0.1
    assert e.degraded == ()


def test_telemetry_estimator_fuses_one_velocity_when_odometry_repeats_local_position(flight: Flight) -> None:
    """PX4 (and the built-in sim) send the same velocity in LOCAL_POSITION_NED and ODOMETRY: only the NED one
    is fused once it has arrived, so no measurement counts twice."""
    from estimator.telemetry import EkfTelemetryEstimator

    est = EkfTelemetryEstimator(EstimatorConfig(gravity=G))
    dt = flight.t[1] - flight.t[0]
    n_velocity = 0
    for _, s in _samples(flight, SensorConfig()):
        if s.kind == "imu":
            est.handle(Imu(s.t, s.accel, s.gyro))
        elif s.kind == "attitude":
            est.handle(Att(s.t, s.quaternion, np.zeros(3)))
        else:
            n_velocity += 1
            est.handle(Pos(s.t, np.zeros(3), s.velocity_ned))
            q = flight.quaternion[int(round(s.t / dt))]  # ODOMETRY: the same velocity, in the body frame
            est.handle(Odom(s.t, np.zeros(3), q, quat_to_rot(q).T @ s.velocity_ned, np.zeros(3)))
    c = est.ekf.counters
    assert n_velocity > 150 and c["velocity"] > 150 and c.get("velocity_body", 0) == 0
    assert est.duplicate_velocity == n_velocity
    e = est.estimate()
    assert e is not None and e.degraded == ()


def test_mc_consistency_on_the_paper_perturbed_scenario_with_the_ekf_in_the_loop() -> None:
    """50 runs of the project's paper_perturbed scenario (IBVS control at 250 Hz, 1 kHz plant, drag, torque
    surge) with sensors + EKF in the loop, each with its own sensor seed: average NEES and NIS inside their
    two-sided 95 % bounds. Short runs (1.2 s) to keep the suite fast; `benchmarks/bench_ekf.py --paper 50`
    runs 4 s."""
    from offboard.core.scenario import load_scenario
    from sim_bridge.harness.evaluation import NeesRecorder
    from sim_bridge.harness.inprocess import run_scenario

    sc = load_scenario("paper_perturbed").with_sensing(estimator="ekf")
    sensors = SensorConfig.from_fields(Fields(sc.raw.get("sensors", {}), "sensors"))
    est_cfg = EstimatorConfig.from_fields(Fields(sc.raw.get("estimator", {}), "estimator"), gravity=sc.vehicle.gravity)
    recs = []
    for seed in range(N_MC):
        rec = NeesRecorder(EkfStateSource(sensors, est_cfg, seed, vehicle=sc.vehicle, drag=sc.perturbations.drag))
        rec.src.reset(sc.initial)
        run_scenario(sc, duration=1.2, state_source=rec)
        recs.append(rec)
    k = min(len(r.nees) for r in recs)
    assert k > 250
    nees = np.mean([r.nees[:k] for r in recs], axis=0)
    lo, hi, frac = _in_bounds(nees, 12, N_MC)
    assert lo < nees.mean() < hi and frac > 0.75, (nees.mean(), lo, hi, frac)
    for kind in ("attitude", "velocity"):
        n = min(len(r.src.ekf.nis[kind]) for r in recs)
        nis = np.mean([r.src.ekf.nis[kind][:n] for r in recs], axis=0)
        lo, hi, frac = _in_bounds(nis, 3, N_MC)
        assert lo < nis.mean() < hi and frac > 0.85, (kind, nis.mean(), lo, hi, frac)
