"""The seam between the app, its estimator and its controller: telemetry samples, state estimate, the two roles.

The app decodes the vehicle's telemetry into the four sample types below and hands each to
``Estimator.handle``; at every control step it asks ``Estimator.estimate()`` for the state the
:class:`Controller` gets (Remark 3.1: ``R``, ``V``, ``Omega``). Times are vehicle time in seconds (the
messages' stamps), frames are NED (world) and FRD (body), quaternions (w, x, y, z) body -> NED.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from offboard.core.control import StateInput


@dataclass(frozen=True)
class ImuSample:
    t: float  # vehicle time, s
    accel: np.ndarray  # specific force, body FRD, m/s^2
    gyro: np.ndarray  # body FRD, rad/s


@dataclass(frozen=True)
class AttitudeSample:
    t: float
    q: np.ndarray  # (w, x, y, z) body -> NED
    omega: np.ndarray  # body, rad/s


@dataclass(frozen=True)
class PositionSample:
    t: float
    position: np.ndarray  # NED, m
    velocity: np.ndarray  # NED, m/s


@dataclass(frozen=True)
class OdometrySample:
    t: float
    position: np.ndarray  # NED, m
    q: np.ndarray
    velocity_body: np.ndarray  # body FRD, m/s
    omega: np.ndarray


Sample = ImuSample | AttitudeSample | PositionSample | OdometrySample


class Estimate(StateInput, Protocol):
    """What the app's control step gets from an estimator: the controller's state and, where known, position."""

    @property
    def position(self) -> np.ndarray | None: ...  # NED, m (not used by the IBVS law)


@dataclass(frozen=True)
class VehicleState:
    """An :class:`Estimate` as a plain value (the autopilot's own estimate passed through)."""

    t: float
    rotation: np.ndarray  # R, body -> NED
    velocity: np.ndarray  # V, body FRD, m/s
    omega: np.ndarray  # Omega, body FRD, rad/s
    position: np.ndarray | None = None  # NED, m (not used by the IBVS law)


@dataclass(frozen=True)
class EstimatorDescription:
    """What a flight record says about its estimator: ``kind`` (e.g. "telemetry", "ekf") and its config."""

    kind: str
    config: object | None = None


class Estimator(Protocol):
    def handle(self, sample: Sample) -> None:
        """One decoded telemetry sample (finite, in arrival order)."""

    def estimate(self) -> Estimate | None:
        """The state now (None until there is one)."""

    def describe(self) -> EstimatorDescription:
        """Kind and configuration, for the flight record."""
