"""Throughput of the built-in X4 sim: vehicle steps/s, lockstep steps/s over UDP, real-time factor, rates.

Usage::

    python benchmarks/bench_sim.py [--seconds 3]

1. ``Vehicle.step`` in-process (no sockets): OFFBOARD rates + thrust, and Hold (position loop).
2. ``python -m sim_bridge --lockstep`` as a subprocess with a client that answers every end-of-step
   marker (SYSTEM_TIME) with a SET_ATTITUDE_TARGET: lockstep steps per wall second (one step =
   lockstep_period = 4 ms of sim time by default).
3. ``--speed 1000`` (as fast as it goes): the achieved real-time factor with the default streams.
4. ``--speed 1``: measured stream rates on the API link against the configured ones.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # runs without `pip install -e .` too
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))  # the subprocess harness

from sim_harness import SimProcess

from sim_bridge.simconfig import load_sim_config
from sim_bridge.vehicle import MainMode, RatesThrust, Vehicle


def bench_vehicle(seconds: float) -> dict[str, float]:
    cfg = load_sim_config("paper_ideal")  # starts airborne, holding
    out = {}
    for label in ("offboard_rates", "hold_position_loop"):
        v = Vehicle(cfg.vehicle, config=cfg.sim_vehicle, initial_state=cfg.initial_state)
        sp = RatesThrust(np.zeros(3), 0.5)
        if label == "offboard_rates":
            v.offer_setpoint(sp)
            v.set_mode(MainMode.OFFBOARD, 0)
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            for _ in range(100):
                if label == "offboard_rates":
                    v.offer_setpoint(sp)
                v.step()
            n += 100
        out[label] = n / (time.perf_counter() - t0)
    return out


def bench_lockstep(seconds: float) -> tuple[float, float]:
    with SimProcess("--lockstep") as sim:
        c = sim.api
        n, t0, last = 0, time.monotonic(), 0
        while time.monotonic() - t0 < seconds:
            m = c.recv("SYSTEM_TIME", 2.0)
            if m is None:
                break
            c.send(c.mav.set_attitude_target_encode(m.time_boot_ms, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.0))
            n += 1
            last = m.time_boot_ms
        wall = time.monotonic() - t0
        return n / wall, last / 1000 / wall


def bench_speed(seconds: float) -> float:
    with SimProcess("--speed", "1000") as sim:
        c = sim.api
        first = c.recv("ATTITUDE", 2.0)
        t0 = time.monotonic()
        c.drain(seconds)
        c.flush()
        last = c.recv("ATTITUDE", 2.0)
        return (last.time_boot_ms - first.time_boot_ms) / 1000 / (time.monotonic() - t0)


def bench_rates(seconds: float) -> dict[str, tuple[float, float]]:
    cfg = load_sim_config()
    with SimProcess("--speed", "1") as sim:
        c = sim.api
        c.recv("HEARTBEAT", 3.0)
        c.flush()
        counts = Counter(m.get_type() for m in c.drain(seconds))
    return {name: (counts[name] / seconds, hz) for name, hz in cfg.link.api_rates.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=3.0)
    a = p.parse_args()
    for label, rate in bench_vehicle(a.seconds).items():
        print(f"vehicle.step ({label}): {rate:8.0f} steps/s  (dt 2 ms: {rate * 0.002:5.1f}x real time)")
    steps, rtf = bench_lockstep(a.seconds)
    print(f"lockstep over UDP: {steps:8.0f} steps/s of 4 ms  ({rtf:5.1f}x real time)")
    print(f"--speed 1000 (max): {bench_speed(a.seconds):5.1f}x real time")
    print("stream rates at --speed 1 (API link), measured / configured Hz:")
    for name, (got, want) in bench_rates(a.seconds).items():
        print(f"  {name:22s} {got:7.2f} / {want:6.2f}")


if __name__ == "__main__":
    main()
