"""EKF speed and accuracy.

    python benchmarks/bench_ekf.py            # speed + 50-run Monte-Carlo accuracy (about a minute)
    python benchmarks/bench_ekf.py --quick    # speed + 10 runs
    python benchmarks/bench_ekf.py --paper 50 # + 50 runs of the paper_perturbed scenario, EKF in the loop (~2 min)

Speed (single thread, BLAS threads off): median wall time of
- ``predict``: one IMU step (``push_imu``, no measurement in the step),
- ``predict+update``: one IMU step that also fuses one attitude measurement stamped at the IMU sample's time
  (``push_attitude`` pending + ``push_imu``) - the figure the issue's 100 us goal refers to,
- the same with the measurement stamped between two IMU samples (the step is split at the stamp: 2 predicts),
- ``per IMU sample, default sensors``: everything the filter does per IMU sample with the default sensor suite
  (50 Hz attitude with 10 ms latency and 50 Hz velocity with 30 ms latency, i.e. including the replays that fuse
  delayed measurements at their own time), amortised; the sensor simulation is not timed.
- ``fly stream``: CPU time (``time.thread_time``, this thread only) of ``EkfTelemetryEstimator.handle`` and
  ``estimate`` on the stream the app gets in ``offboard fly`` (built-in sim, lockstep, "model" sensors), per
  second of sim time: see :func:`fly_stream`; and the filter's work on that stream (step runs, covariance
  predicts, measurement updates per second), counted in an untimed pass.

Accuracy: RMS errors of the estimate vs truth over a representative perturbed flight
(``sim_bridge.harness.evaluation.representative_flight``) against the raw measurements, and the filter's consistency
(average NEES / NIS against their two-sided 95 % chi-square bounds).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core: no BLAS threads (must precede the numpy import)

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from estimator.config import EstimatorConfig, chi2_ppf  # noqa: E402
from estimator.ekf import ErrorStateEkf  # noqa: E402
from estimator.telemetry import EkfTelemetryEstimator  # noqa: E402
from offboard.core.config import load_toml  # noqa: E402
from offboard.core.estimate import AttitudeSample, ImuSample, OdometrySample, PositionSample  # noqa: E402
from offboard.core.geometry import quat_to_rot  # noqa: E402
from sim_bridge.harness.evaluation import (  # noqa: E402
    PAPER_VEHICLE,
    NeesRecorder,
    RunResult,
    representative_flight,
    run_filter,
)
from sim_bridge.sensors import AttitudeSample as SensedAttitude  # noqa: E402
from sim_bridge.sensors import ImuSample as SensedImu  # noqa: E402
from sim_bridge.sensors import SensorConfig, SensorSuite  # noqa: E402
from sim_bridge.sensors import VelocitySample as SensedVelocity  # noqa: E402
from sim_bridge.simconfig import load_sim_config  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
Call = ImuSample | AttitudeSample | PositionSample | OdometrySample | None  # a sample handed over, or estimate()


def _median_us(samples: list[int]) -> float:
    return float(np.median(samples)) / 1000.0


def bench_speed(n: int = 5000) -> dict[str, float]:
    rng = np.random.default_rng(0)
    cfg = EstimatorConfig(gravity=PAPER_VEHICLE.gravity)
    ekf = ErrorStateEkf(cfg)
    ekf.initialize(0.0, np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3))
    dt = 1.0 / 250.0
    gyro = lambda: 0.01 * rng.standard_normal(3)  # noqa: E731
    accel = lambda: np.array([0.0, 0.0, -10.0]) + 0.01 * rng.standard_normal(3)  # noqa: E731
    t = 0.0
    pred, both, split = [], [], []
    for i in range(n):
        t += dt
        g, a = gyro(), accel()
        q = np.array([1.0, 0.001, -0.001, 0.0005]) + 0.001 * rng.standard_normal(4)
        if i % 3 == 0:
            t0 = time.perf_counter_ns()
            ekf.push_imu(t, g, a)  # a step without measurements is run when the state is next read:
            ekf.P  # noqa: B018
            pred.append(time.perf_counter_ns() - t0)
        elif i % 3 == 1:  # attitude stamped at the IMU sample's time (as the simulated sensors do)
            t0 = time.perf_counter_ns()
            ekf.push_attitude(t, q)
            ekf.push_imu(t, g, a)
            both.append(time.perf_counter_ns() - t0)
        else:  # attitude stamped between two IMU samples: the step is split at its stamp (two predicts)
            t0 = time.perf_counter_ns()
            ekf.push_attitude(t - 0.5 * dt, q)
            ekf.push_imu(t, g, a)
            split.append(time.perf_counter_ns() - t0)
    # amortised, default sensors (with latencies -> replays), on the representative flight: filter time only
    flight = representative_flight(4.0)
    suite = SensorSuite(SensorConfig(), np.random.default_rng(0))
    stream = []
    for i, tt in enumerate(flight.t):
        stream.extend(suite.step(float(tt), flight.quaternion[i], flight.omega[i], flight.velocity_ned[i],
                                 flight.specific_force[i]))  # fmt: skip
    ekf = ErrorStateEkf(cfg)
    ekf.initialize(float(flight.t[0]), flight.quaternion[0], flight.velocity_ned[0])
    t0 = time.perf_counter_ns()
    for x in stream:
        if x.kind == "imu":
            ekf.push_imu(x.t, x.gyro, x.accel)
        elif x.kind == "attitude":
            ekf.push_attitude(x.t, x.quaternion)
        else:
            ekf.push_velocity_ned(x.t, x.velocity_ned)
    per_sample = (time.perf_counter_ns() - t0) / 1000.0 / ekf.counters["imu"]
    res_replays = ekf.counters["replays"]
    return {
        "predict": _median_us(pred),
        "predict+update": _median_us(both),
        "predict+update split": _median_us(split),
        "per_sample_default": per_sample,
        "replays_per_s": res_replays / float(flight.t[-1] - flight.t[0]),
    }


def fly_stream(duration: float = 8.0) -> tuple[list[Call], dict[str, float]]:
    """The calls ``offboard fly`` makes on its estimator, for ``duration`` s of the representative flight.

    As the built-in sim does it (``sim_bridge/mavlink_sim.py``: ``_step``, ``_publish``, ``_state_message``): a
    physics step every ``[sim_vehicle] dt`` (configs/sim.toml), the sensor models (configs/sensors.toml's
    defaults: 250 Hz IMU, 50 Hz attitude 10 ms late, 50 Hz velocity 30 ms late) stepped at each, and each
    stream of ``[app.streams]`` (configs/link.toml: HIGHRES_IMU and ATTITUDE_QUATERNION at 250 Hz,
    LOCAL_POSITION_NED and ODOMETRY at 50 Hz) sending the newest delivered sample of its kind when due, with
    the message's stamp resolution (ms or us). ODOMETRY carries the attitude sample's stamp and quaternion and
    the newest velocity rotated into that attitude's body axes. In lockstep the app runs one control step
    (``estimate()``) per ``lockstep_period``, after that block's messages. Returns the calls (a sample or
    None for ``estimate()``) and, per measurement kind, the median lateness behind the newest IMU sample when a
    stamp is first sent."""
    sim = load_sim_config()  # configs/sim.toml through the sim's own loader (its table names, defaults)
    dt, period = float(sim.sim_vehicle.dt), float(sim.link.lockstep_period)
    rates = load_toml(REPO / "configs" / "link.toml")["app"]["streams"]
    names = ("HIGHRES_IMU", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "ODOMETRY")
    interval = {n: 1.0 / float(rates[n]) for n in names}
    flight = representative_flight(duration, rate=1.0 / dt)
    suite = SensorSuite(SensorConfig(), np.random.default_rng(0))
    imu: SensedImu | None = None
    att: SensedAttitude | None = None
    vel: SensedVelocity | None = None
    due = dict.fromkeys(names, 0.0)  # requested at t = 0: each stream fires at the multiples of its interval
    per_block = round(period / dt)
    calls: list[Call] = []
    late: dict[str, dict[float, float]] = {"attitude": {}, "velocity": {}, "odometry": {}}
    t_imu = -np.inf
    for i in range(1, len(flight.t)):
        t = float(flight.t[i])
        for x in suite.step(t, flight.quaternion[i], flight.omega[i], flight.velocity_ned[i], flight.specific_force[i]):
            if x.kind == "imu":
                imu = x
            elif x.kind == "attitude":
                att = x
            else:
                vel = x
        if imu is not None and att is not None and vel is not None:
            t_att_us = round(att.t * 1e6)
            for n in names:
                if t < due[n] - 1e-9:
                    continue
                due[n] += interval[n]
                if n == "HIGHRES_IMU":
                    calls.append(ImuSample(round(imu.t * 1e6) * 1e-6, imu.accel, imu.gyro))
                    t_imu = imu.t
                elif n == "ATTITUDE_QUATERNION":
                    calls.append(AttitudeSample(t_att_us // 1000 * 1000 * 1e-6, att.quaternion, imu.gyro))
                    _first(late, "attitude", att.t, t_imu)
                elif n == "LOCAL_POSITION_NED":
                    t_vel_ms = round(vel.t * 1e6) // 1000
                    calls.append(PositionSample(t_vel_ms * 1000 * 1e-6, np.zeros(3), vel.velocity_ned))
                    _first(late, "velocity", vel.t, t_imu)
                else:
                    v_body = quat_to_rot(att.quaternion).T @ vel.velocity_ned
                    calls.append(OdometrySample(t_att_us * 1e-6, np.zeros(3), att.quaternion, v_body, imu.gyro))
                    _first(late, "odometry", att.t, t_imu)
        if i % per_block == 0:
            calls.append(None)
    return calls, {k: float(np.median(list(v.values()))) for k, v in late.items()}


def _first(late: dict[str, dict[float, float]], kind: str, t: float, t_imu: float) -> None:
    """Lateness of a sample behind the newest IMU sample when its stamp is first sent."""
    late[kind].setdefault(t, t_imu - t)


def bench_fly_stream(rounds: int = 5, duration: float = 8.0) -> tuple[dict[str, float], dict[str, float]]:
    """CPU per sim second of the estimator on :func:`fly_stream` (best of ``rounds``) and per IMU sample, the
    filter's work on the stream; and the rate of each message kind (per second)."""
    calls, late = fly_stream(duration)
    best = np.inf
    for _ in range(rounds):
        est = EkfTelemetryEstimator(EstimatorConfig(gravity=PAPER_VEHICLE.gravity))
        t0 = time.thread_time()
        for c in calls:
            if c is None:
                est.estimate()
            else:
                est.handle(c)
        best = min(best, time.thread_time() - t0)
    n_imu = sum(isinstance(c, ImuSample) for c in calls)
    counters = est.ekf.counters
    work = _work_counts(calls)
    rejected = sum(v for k, v in counters.items() if k.endswith("_rejected"))
    fused = counters["attitude"] + counters["velocity"] + counters["velocity_body"]
    rates = {k.__name__: sum(isinstance(x, k) for x in calls) / duration
             for k in (ImuSample, AttitudeSample, PositionSample, OdometrySample)}  # fmt: skip
    return {
        "estimates_per_s": sum(x is None for x in calls) / duration,
        "ms_per_s": best / duration * 1e3,
        "us_per_imu": best / n_imu * 1e6,
        "replays_per_s": counters["replays"] / duration,
        **{f"{k}_per_s": v / duration for k, v in work.items()},
        "refusions_per_s": (work["updates"] - rejected - fused) / duration,
        "rejected": rejected,
        "fused": fused,
        **{f"late_{k}": v for k, v in late.items()},
    }, rates


def _work_counts(calls: list[Call]) -> dict[str, int]:
    """What the filter does on the stream (an untimed pass with its methods wrapped): step runs (new steps and
    re-runs after delayed measurements), covariance predicts, measurement updates (re-fusions included)."""
    est = EkfTelemetryEstimator(EstimatorConfig(gravity=PAPER_VEHICLE.gravity))
    counts = {"step_runs": 0, "predicts": 0, "updates": 0}
    for key, name in (("step_runs", "_run_step"), ("predicts", "_predict"), ("updates", "_fuse")):
        method = getattr(est.ekf, name)

        def counted(*args: object, _method: Callable[..., object] = method, _key: str = key) -> object:
            counts[_key] += 1
            return _method(*args)

        setattr(est.ekf, name, counted)
    for c in calls:
        if c is None:
            est.estimate()
        else:
            est.handle(c)
    return counts


def bench_accuracy(runs: int, duration: float = 6.0) -> None:
    flight = representative_flight(duration)
    results = [run_filter(flight, seed=s, every=5) for s in range(runs)]
    att = np.concatenate([np.linalg.norm(r.err[:, 0:3], axis=1) for r in results])
    vel = np.concatenate([np.linalg.norm(r.err[:, 3:6], axis=1) for r in results])
    om = np.concatenate([np.linalg.norm(r.omega_err, axis=1) for r in results])
    raw_att = np.concatenate([r.raw_att_err for r in results])
    raw_vel = np.concatenate([np.linalg.norm(r.raw_vel_err, axis=1) for r in results])
    raw_gyro = np.concatenate([np.linalg.norm(r.raw_gyro_err, axis=1) for r in results])
    rms = lambda x: float(np.sqrt(np.mean(x**2)))  # noqa: E731
    print(f"accuracy: {runs} Monte-Carlo runs x {duration:.0f} s, paper vehicle, drag + torque surge, 250 Hz IMU")
    deg = np.degrees
    print(f"  attitude RMS  {deg(rms(att)):7.3f} deg   raw ATTITUDE_QUATERNION {deg(rms(raw_att)):.3f} deg")
    print(f"  velocity RMS  {rms(vel):7.4f} m/s   raw LOCAL_POSITION_NED  {rms(raw_vel):7.4f} m/s")
    print(f"  rate RMS      {rms(om):7.4f} rad/s raw gyro              {rms(raw_gyro):7.4f} rad/s")
    nees = np.mean([r.nees for r in results], axis=0)
    lo, hi = chi2_ppf(0.025, 12 * runs) / runs, chi2_ppf(0.975, 12 * runs) / runs
    print(f"  NEES (12 dof) run-average, time mean {nees.mean():6.2f}  95% bounds [{lo:.2f}, {hi:.2f}]"
          f"  epochs inside {np.mean((nees > lo) & (nees < hi)):.1%}")  # fmt: skip
    for kind in ("attitude", "velocity"):
        nis = np.concatenate([r.nis[kind] for r in results])
        n = len(nis)
        lo, hi = chi2_ppf(0.025, 3 * n) / n, chi2_ppf(0.975, 3 * n) / n
        print(f"  NIS {kind:8s} mean {nis.mean():6.3f} over {n} updates  95% bounds [{lo:.3f}, {hi:.3f}]")
    _report_gating(results)


def _report_gating(results: list[RunResult]) -> None:
    rejected = sum(r.counters.get("attitude_rejected", 0) + r.counters.get("velocity_rejected", 0) for r in results)
    total = sum(len(r.nis["attitude"]) + len(r.nis["velocity"]) for r in results)
    print(f"  gated (NIS > chi2 99.9%): {rejected} of {total}")


def bench_accel_bias_ablation(runs: int = 10, duration: float = 6.0) -> None:
    """Does estimating the accelerometer bias pay? Same flight and noise, b_a frozen at 0 instead."""
    flight = representative_flight(duration)
    print(f"accelerometer-bias state ({runs} runs): estimated vs frozen at 0")
    for on in (True, False):
        cfg = EstimatorConfig(gravity=PAPER_VEHICLE.gravity, estimate_accel_bias=on)
        rs = [run_filter(flight, est_cfg=cfg, seed=s, every=5) for s in range(runs)]
        att = np.concatenate([np.linalg.norm(r.err[:, 0:3], axis=1) for r in rs])
        vel = np.concatenate([np.linalg.norm(r.err[:, 3:6], axis=1) for r in rs])
        nees6 = float(np.mean([r.nees_av for r in rs]))
        rej = sum(r.counters.get("velocity_rejected", 0) for r in rs)
        print(f"  {'estimated' if on else 'frozen   '}  attitude RMS {np.degrees(np.sqrt(np.mean(att**2))):.3f} deg"
              f"  velocity RMS {np.sqrt(np.mean(vel**2)):.4f} m/s  NEES(6 dof) {nees6:8.2f}"
              f"  velocity updates gated {rej}")  # fmt: skip


def bench_paper_scenario(runs: int, duration: float) -> None:
    """Monte-Carlo consistency on the project's paper_perturbed scenario itself: IBVS controller, 250 Hz control,
    1 kHz plant, the EKF (fed by the sensor models) *in the loop*; a different sensor seed per run."""
    from offboard.core.config import Fields
    from offboard.core.scenario import load_scenario
    from sim_bridge.harness.ekf_source import EkfStateSource
    from sim_bridge.harness.inprocess import run_scenario
    from sim_bridge.sensors import SensorConfig

    sc = load_scenario("paper_perturbed").with_sensing(estimator="ekf")
    sensors = SensorConfig.from_fields(Fields(sc.raw.get("sensors", {}), "sensors"))
    est_cfg = EstimatorConfig.from_fields(Fields(sc.raw.get("estimator", {}), "estimator"), gravity=sc.vehicle.gravity)
    recs = []
    for seed in range(runs):
        rec = NeesRecorder(EkfStateSource(sensors, est_cfg, seed, vehicle=sc.vehicle, drag=sc.perturbations.drag))
        rec.src.reset(sc.initial)
        run_scenario(sc, duration=duration, state_source=rec)
        recs.append(rec)
    k = min(len(r.nees) for r in recs)
    nees = np.mean([r.nees[:k] for r in recs], axis=0)
    lo, hi = chi2_ppf(0.025, 12 * runs) / runs, chi2_ppf(0.975, 12 * runs) / runs
    att = np.concatenate([r.att for r in recs])
    vel = np.concatenate([r.vel for r in recs])
    print(f"paper_perturbed scenario, EKF in the loop: {runs} runs x {duration:.0f} s")
    rms_att, rms_vel = np.degrees(np.sqrt(np.mean(att**2))), np.sqrt(np.mean(vel**2))
    print(f"  attitude RMS {rms_att:.3f} deg, velocity RMS {rms_vel:.4f} m/s")
    print(f"  NEES (12 dof) run-average, time mean {nees.mean():6.2f}  95% bounds [{lo:.2f}, {hi:.2f}]"
          f"  epochs inside {np.mean((nees > lo) & (nees < hi)):.1%}")  # fmt: skip
    for kind in ("attitude", "velocity"):
        nis = np.concatenate([r.src.ekf.nis[kind] for r in recs])
        n = len(nis)
        lo_n, hi_n = chi2_ppf(0.025, 3 * n) / n, chi2_ppf(0.975, 3 * n) / n
        print(f"  NIS {kind:8s} mean {nis.mean():6.3f} over {n} updates  95% bounds [{lo_n:.3f}, {hi_n:.3f}]")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="10 Monte-Carlo runs instead of 50")
    ap.add_argument(
        "--paper",
        type=int,
        metavar="RUNS",
        default=0,
        help="also RUNS runs (e.g. 50) of the paper_perturbed scenario with the EKF in the loop (slow)",
    )
    args = ap.parse_args()
    rounds = [bench_speed() for _ in range(5)]
    s = {k: min(r[k] for r in rounds) for k in rounds[0]}  # the machine may be shared: best of 5 medians
    spread = {k: max(r[k] for r in rounds) for k in rounds[0]}
    print("speed (single thread; per item the best of 5 rounds' medians, worst round in brackets):")
    print(f"  predict                              {s['predict']:7.1f} us  [{spread['predict']:.1f}]")
    print(f"  predict+update (attitude)            {s['predict+update']:7.1f} us  [{spread['predict+update']:.1f}]"
          "   goal <= 100 us")  # fmt: skip
    print(f"  predict+update, stamp between IMU    {s['predict+update split']:7.1f} us  "
          f"[{spread['predict+update split']:.1f}]   (step split: two predicts)")  # fmt: skip
    print(f"  per IMU sample, default sensors      {s['per_sample_default']:7.1f} us  "
          f"(filter only, amortised, incl. {s['replays_per_s']:.0f} delayed-measurement replays/s)")  # fmt: skip
    fly, r = bench_fly_stream()
    print(f"  fly stream: {fly['ms_per_s']:.1f} ms CPU per sim second, {fly['us_per_imu']:.1f} us per IMU sample"
          f"   goal <= 30 ms  (per second: {r['ImuSample']:.0f} HIGHRES_IMU, {r['AttitudeSample']:.0f}"
          f" ATTITUDE_QUATERNION, {r['PositionSample']:.0f} LOCAL_POSITION_NED, {r['OdometrySample']:.0f} ODOMETRY,"
          f" {fly['estimates_per_s']:.0f} estimate(); attitude / velocity / body velocity"
          f" {1e3 * fly['late_attitude']:.0f} / {1e3 * fly['late_velocity']:.0f} /"
          f" {1e3 * fly['late_odometry']:.0f} ms behind the newest IMU sample on arrival,"
          f" {fly['replays_per_s']:.0f} delayed/s; {fly['rejected']} of {fly['fused']} gated)")  # fmt: skip
    print(f"  fly stream, the filter's work per second: {fly['step_runs_per_s']:.0f} step runs"
          f" ({fly['predicts_per_s']:.0f} covariance predicts), {fly['updates_per_s']:.0f} updates"
          f" ({fly['refusions_per_s']:.0f} of them re-fusions in replays)")  # fmt: skip
    bench_accuracy(10 if args.quick else 50)
    bench_accel_bias_ablation(5 if args.quick else 10)
    if args.paper:
        bench_paper_scenario(args.paper, duration=4.0)


if __name__ == "__main__":
    main()
