"""In-process closed-loop speed: plant step (in one ``advance`` and one per call, as the sim steps it), control law,
and simulated seconds per wall second.

Run: python3 benchmarks/bench_inprocess.py [--duration S]
"""

from __future__ import annotations

import argparse
import sys
import time
import timeit
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # runs without `pip install -e .` too

from offboard.core.control import control_law
from offboard.core.features import exact_features
from offboard.core.rates_law import rates_gains, rates_law
from offboard.core.scenario import load_scenario
from sim_bridge.harness.inprocess import run_scenario
from sim_bridge.plant import X4Plant


def per_call_us(fn: Callable[[], object], number: int) -> float:
    return min(timeit.repeat(fn, number=number, repeat=5)) / number * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration", type=float, default=20.0, help="simulated seconds per scenario")
    args = parser.parse_args()

    sc = load_scenario("paper_perturbed")
    plant = X4Plant(sc.vehicle, sc.perturbations)
    state = sc.initial.copy()
    torque = np.array([0.01, -0.02, 0.0])
    n = 20000
    t0 = time.perf_counter()
    plant.advance(state, 1e-3, n, 6.0, torque)
    print(f"plant RK4 step (drag + surge on): {(time.perf_counter() - t0) / n * 1e6:7.2f} us")
    one_step_us = per_call_us(lambda: plant.step_wrench(state, 1e-3, 6.0, torque), 5000)
    print(f"plant step_wrench (one per call): {one_step_us:7.2f} us")

    r = state.rotation
    feats = exact_features(sc.lines, state.position, r, 0.0)
    target, model = sc.control_target(), sc.model()
    feats_us = per_call_us(lambda: exact_features(sc.lines, state.position, r, 0.0), 2000)
    print(f"exact features (2 lines):         {feats_us:7.2f} us")
    law = lambda: control_law(feats, r, state.velocity, state.omega, 6.0, 0.0, sc.gains, target, model)  # noqa: E731
    print(f"control law (41)-(42), (57):      {per_call_us(law, 2000):7.2f} us")
    gains = rates_gains(sc)
    rates = lambda: rates_law(feats, r, state.velocity, 6.0, gains, target, model)  # noqa: E731
    print(f"rates-level law (note 12):        {per_call_us(rates, 2000):7.2f} us")

    for name in ("paper_ideal", "paper_perturbed", "paper_ideal_limited"):
        s = load_scenario(name)
        t0 = time.perf_counter()
        run_scenario(s, duration=args.duration)
        wall = time.perf_counter() - t0
        print(f"{name:22s} {s.sim.integration:10s}: {args.duration / wall:6.1f} sim s per wall s "
              f"({args.duration:.0f} s in {wall:.2f} s)")


if __name__ == "__main__":
    main()
