"""The filter against references: its outputs on two streams against recorded trajectories, within a stated
tolerance; and its replay shortcuts against the plain runs they save, bit for bit.

``tests/data/ekf_reference.npz`` holds what the filter gave on

- the **fly stream**, as ``offboard fly`` feeds it (:func:`fly_stream_outputs`), every ``FLY_EVERY``-th estimate;
- two **Monte-Carlo runs** of the accuracy figures (:func:`monte_carlo_outputs`, seeds 0 and 1), every
  ``RUN_EVERY``-th truth sample, and every NIS.

Floats are compared within ``REL_TOL`` of each component's largest magnitude over the recording (a component:
one entry of a vector or matrix output, through time): the BLAS kernels and the order of a sum's terms change
the last bits - the filter written with its products in another order stays within about 1e-12 of scale (its
output covariance moves most) - while a changed equation or parameter changes far more (1 % more gyro noise
density: :func:`test_the_comparison_fails_on_a_changed_filter`). Counters, gating decisions, ``degraded`` and
``missing`` are compared exactly. When the filter's behaviour is meant to change, re-record (and say so in the
commit)::

    PYTHONPATH=$PWD python3 -c "from tests.test_ekf_reference import record_reference; record_reference()"
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from estimator.config import EstimatorConfig
from estimator.ekf import ErrorStateEkf, _Prediction
from offboard.core.geometry import quat_to_rot
from sim_bridge.harness.evaluation import PAPER_VEHICLE, representative_flight, run_filter
from sim_bridge.sensors import SensorConfig, SensorSuite
from tests.reference import assert_within_reference

REFERENCE = Path(__file__).resolve().parent / "data" / "ekf_reference.npz"
FLY_EVERY = 10  # keep every 10th of the fly stream's 750 estimates
RUN_EVERY = 5  # keep every 5th of a Monte-Carlo run's 501 truth samples
MONTE_CARLO_SEEDS = (0, 1)
REL_TOL = 1e-9

_ESTIMATE_ARRAYS = ("rotation", "velocity", "omega", "covariance", "quaternion", "velocity_ned", "gyro_bias",
                    "accel_bias")  # fmt: skip
_RUN_ARRAYS = ("err", "nees", "sigma", "omega_err", "p_min_eig")


def fly_stream_outputs() -> dict[str, np.ndarray]:
    """As ``offboard fly`` feeds the filter: 1 kHz physics, the default sensors (250 Hz IMU; 50 Hz attitude and
    velocity, 10 and 30 ms late, stamped between IMU samples) and an ``estimate()`` every 4 ms, as 250 Hz
    control does; the attitude repeated by every 4 ms block (duplicates), a body velocity for the first 0.5 s.
    Returns every ``FLY_EVERY``-th estimate's arrays (stacked), its ``degraded`` / ``missing``, the final ``P``
    and the counters."""
    flight = representative_flight(3.0, rate=1000.0)
    suite = SensorSuite(SensorConfig(), np.random.default_rng(3))
    ekf = ErrorStateEkf(EstimatorConfig(gravity=PAPER_VEHICLE.gravity))
    ekf.initialize(0.0, flight.quaternion[0], flight.velocity_ned[0])
    kept: dict[str, list[np.ndarray]] = {name: [] for name in (*_ESTIMATE_ARRAYS, "t")}
    flags: list[str] = []
    att = None
    for i in range(1, len(flight.t)):
        t = float(flight.t[i])
        for s in suite.step(t, flight.quaternion[i], flight.omega[i], flight.velocity_ned[i], flight.specific_force[i]):
            if s.kind == "imu":
                ekf.push_imu(s.t, s.gyro, s.accel)
            elif s.kind == "attitude":
                att = s
                ekf.push_attitude(s.t, s.quaternion)
            elif t < 0.5:
                ekf.push_velocity_body(s.t, quat_to_rot(flight.quaternion[i]).T @ s.velocity_ned)
            else:
                ekf.push_velocity_ned(s.t, s.velocity_ned)
        if i % 4 == 0:
            if att is not None:
                ekf.push_attitude(att.t, att.quaternion)  # a repeat: dropped
            e = ekf.estimate(t)
            if (i // 4) % FLY_EVERY == 0:
                for name in _ESTIMATE_ARRAYS:
                    kept[name].append(np.asarray(getattr(e, name), dtype=float))
                kept["t"].append(np.array(e.t))
                flags.append(repr((e.degraded, e.missing)))
    out = {f"fly_{name}": np.array(v) for name, v in kept.items()}
    out["fly_flags"] = np.array(flags)
    out["fly_final_P"] = ekf.P.copy()
    out["fly_counters"] = np.array(json.dumps(dict(sorted(ekf.counters.items()))))
    return out


def monte_carlo_outputs(seed: int) -> dict[str, np.ndarray]:
    """The Monte-Carlo run of the accuracy figures (estimate and extrapolate at every truth sample), every
    ``RUN_EVERY``-th sample kept, all NIS."""
    r = run_filter(representative_flight(2.0), seed=seed)
    sel = slice(0, len(r.t), RUN_EVERY)
    out = {f"run{seed}_{name}": np.asarray(getattr(r, name))[sel] for name in _RUN_ARRAYS}
    out[f"run{seed}_nis_attitude"] = r.nis["attitude"]
    out[f"run{seed}_nis_velocity"] = r.nis["velocity"]
    out[f"run{seed}_flags"] = np.array([repr(x) for x in zip(r.degraded[sel], r.missing[sel])])
    out[f"run{seed}_counters"] = np.array(json.dumps(dict(sorted(r.counters.items()))))
    return out


def record_reference(path: Path = REFERENCE) -> None:
    """Write the reference file from the filter as it is now."""
    arrays = fly_stream_outputs()
    for seed in MONTE_CARLO_SEEDS:
        arrays.update(monte_carlo_outputs(seed))
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, allow_pickle=False, **arrays)


def _assert_matches_reference(actual: dict[str, np.ndarray]) -> None:
    with np.load(REFERENCE) as ref:
        assert set(actual) <= set(ref.files)
        for name, value in actual.items():
            expected = ref[name]
            if expected.dtype.kind in "US":  # counters, flags: exactly
                np.testing.assert_array_equal(value, expected, err_msg=name)
                continue
            assert_within_reference(value, expected, REL_TOL, name)


def test_the_fly_stream_gives_the_recorded_estimates() -> None:
    _assert_matches_reference(fly_stream_outputs())


def test_monte_carlo_runs_give_the_recorded_results() -> None:
    for seed in MONTE_CARLO_SEEDS:
        _assert_matches_reference(monte_carlo_outputs(seed))


def test_the_comparison_fails_on_a_changed_filter() -> None:
    """The tolerance is tight enough to see a change far below the filter's noise: gyro noise density 1 % off."""
    flight = representative_flight(2.0)
    cfg = EstimatorConfig(gravity=PAPER_VEHICLE.gravity)
    changed = EstimatorConfig(gravity=PAPER_VEHICLE.gravity, gyro_noise_density=1.01 * cfg.gyro_noise_density)
    r = run_filter(flight, est_cfg=changed, seed=0)
    with np.load(REFERENCE) as ref:
        expected = ref["run0_err"]
    with pytest.raises(AssertionError, match="run0_err: deviates"):
        assert_within_reference(r.err[::RUN_EVERY], expected, REL_TOL, "run0_err")


# -- the replay shortcuts against the plain runs -----------------------------------------------------------

G = 9.81
DT = 0.004


def _counting(ekf: ErrorStateEkf) -> list[int]:
    """Count covariance predicts (one per propagated interval)."""
    calls = [0]
    predict = ekf._predict

    def counted(pred: _Prediction) -> None:
        calls[0] += 1
        predict(pred)

    setattr(ekf, "_predict", counted)  # noqa: B010 (an instance attribute shadowing the method)
    return calls


def _imu(ekf: ErrorStateEkf, k: int) -> None:
    w = 0.1 * k
    ekf.push_imu(k * DT, np.array([0.2 + w, -0.1, 0.05 * w]), np.array([0.3, 0.1 * w, -G + 0.2]))


def _started() -> ErrorStateEkf:
    ekf = ErrorStateEkf(EstimatorConfig(gravity=G))
    ekf.initialize(0.0, np.array([0.99, 0.05, -0.08, 0.1]), np.array([1.0, -0.5, 0.2]))
    for k in range(4):
        _imu(ekf, k)
    return ekf


Q_MEAS = np.array([0.99, 0.06, -0.07, 0.1])
V_MEAS = np.array([1.05, -0.45, 0.25])


def test_a_delayed_measurement_at_its_steps_end_is_fused_on_the_steps_snapshot() -> None:
    """A measurement stamped at an IMU sample's time, alone in that step, arriving once the step has been run: it
    is fused on the step's stored prediction (no predict of that step again), bit for bit as if it had been in
    the step when the step was first run."""
    ref = _started()
    ref.push_attitude(4 * DT, Q_MEAS)  # pending: fused when the IMU sample at 4 DT closes the step
    ref.push_velocity_ned(4 * DT, V_MEAS)
    for k in range(4, 8):
        _imu(ref, k)
    fast = _started()
    for k in range(4, 8):
        _imu(fast, k)
    fast.estimate()  # every step run: the step ending at 4 DT is current
    calls = _counting(fast)
    assert fast.push_attitude(4 * DT, Q_MEAS) == "accept"
    assert calls[0] == 0  # the step ending at the stamp is not predicted again
    assert fast.push_velocity_ned(4 * DT, V_MEAS) == "accept"  # resumes right after the attitude's update
    assert calls[0] == 0
    fast.estimate()
    assert calls[0] == 3  # the three steps after it
    np.testing.assert_array_equal(fast.q, ref.q)
    np.testing.assert_array_equal(fast.v, ref.v)
    np.testing.assert_array_equal(fast.P, ref.P)


def test_a_new_step_without_measurements_runs_when_the_state_is_next_needed() -> None:
    """An IMU sample closing a step with no measurement in it defers the step's run to the next read (or the
    next IMU sample), so a delayed measurement arriving in between costs no wasted run - with the same result."""
    eager = _started()
    lazy = _started()
    calls = _counting(lazy)
    for k in range(4, 8):
        _imu(eager, k)
        eager.estimate()
        _imu(lazy, k)
        assert calls[0] == k - 3  # the step before the newest is run now, the newest one waits
    for ekf in (eager, lazy):
        ekf.push_attitude(5.5 * DT, Q_MEAS)
    assert calls[0] == 6  # the step from 5 DT to 6 DT, split at the stamp; the newest step still waits
    lazy.estimate()
    assert calls[0] == 7  # the newest step, run once
    np.testing.assert_array_equal(lazy.q, eager.q)
    np.testing.assert_array_equal(lazy.v, eager.v)
    np.testing.assert_array_equal(lazy.P, eager.P)


FLY_WITH_ONE_PREDICT = (
    "from estimator.config import EstimatorConfig\n"
    "from estimator.ekf import ErrorStateEkf\n"
    "from estimator.models import predict\n"
    "from tests.test_ekf_reference import fly_stream_outputs\n"
    "ErrorStateEkf(EstimatorConfig())\n"
    "built = len(predict.signatures)\n"
    "fly_stream_outputs()\n"
    "print(built, len(predict.signatures))\n"
)


def test_building_the_filter_loads_the_one_compiled_predict_the_fly_stream_uses() -> None:
    """``predict`` is compiled: building the filter loads (or compiles) it, for the argument types the fly stream
    then passes, so no IMU sample of a flight waits for the compiler. In a fresh process: one specialisation after
    building, still one after the fly stream."""
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", FLY_WITH_ONE_PREDICT], capture_output=True, text=True, cwd=root,
                         timeout=900)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["1", "1"]
