"""The one-line live status, and small latency/rate meters. Pure formatting, no I/O."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np


class RateMeter:
    """Events per second over a sliding window of (wall) times."""

    def __init__(self, window: float = 2.0) -> None:
        self.window = window
        self._times: deque[float] = deque()

    def tick(self, now: float) -> None:
        self._times.append(now)
        while self._times and now - self._times[0] > self.window:
            self._times.popleft()

    def rate(self, now: float) -> float:
        while self._times and now - self._times[0] > self.window:
            self._times.popleft()
        if len(self._times) < 2:
            return 0.0
        span = max(now - self._times[0], self._times[-1] - self._times[0])
        return (len(self._times) - 1) / span if span > 0 else 0.0


class LatencyMeter:
    """Keeps the last ``size`` samples (seconds); percentiles in milliseconds."""

    def __init__(self, size: int = 20000) -> None:
        self.samples: deque[float] = deque(maxlen=size)
        self.count = 0

    def add(self, seconds: float) -> None:
        self.samples.append(seconds)
        self.count += 1

    def percentile_ms(self, q: float) -> float:
        if not self.samples:
            return math.nan
        return float(np.percentile(np.fromiter(self.samples, float), q)) * 1e3

    def summary(self) -> dict[str, float]:
        return {
            "count": self.count,
            "p50_ms": self.percentile_ms(50),
            "p99_ms": self.percentile_ms(99),
            "max_ms": max(self.samples) * 1e3 if self.samples else math.nan,
        }


@dataclass(frozen=True)
class StatusLine:
    phase: str
    mode: str
    armed: bool
    delta1: float | None  # |delta1|
    vx: float | None  # body forward speed, m/s
    lines: int | None
    fps: float
    control_hz: float
    latency_ms: float
    vehicle_time: float | None

    def format(self) -> str:
        def num(x: float | None, fmt: str) -> str:
            return "-" if x is None or not math.isfinite(x) else format(x, fmt)

        return (
            f"t={num(self.vehicle_time, '7.2f')} {self.phase:<12} {self.mode:<11} "
            f"{'ARMED' if self.armed else 'disarmed':<8} |d1|={num(self.delta1, '.3f')} "
            f"vx={num(self.vx, '+.2f')} lines={'-' if self.lines is None else self.lines} "
            f"fps={self.fps:4.1f} ctl={self.control_hz:5.1f}Hz lat={num(self.latency_ms, '.2f')}ms"
        )
