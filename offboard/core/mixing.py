"""X4 mixing, eq. (62)-(65), its inverse, and a saturation-aware allocation.

Rotor order everywhere: ``(fr, fl, rr, rl)`` = front-right, front-left, rear-right, rear-left, rotors at
``(+-d, +-d, 0)`` in the FRD body frame, fr and rl spinning counter-clockwise seen from above (PX4's
quad-X motors 1 and 2). A rotor at ``r_i`` pushing ``-T_i e3`` gives the torque ``r_i x (-T_i e3) =
T_i (-y_i, x_i, 0)``, so:

- (62) ``T  = T_fr + T_fl + T_rr + T_rl``
- (63) ``G1 = d (T_fl + T_rl - T_fr - T_rr)`` - roll: the *left* rotors lift the left side;
- (64) ``G2 = d (T_fr + T_fl - T_rr - T_rl)`` - pitch: the *front* rotors lift the nose;
- (65) ``G3 = kappa (T_fr + T_rl - T_fl - T_rr)`` - yaw from the rotors' reaction torques.

The paper prints (63) with the front/rear difference and (64) with the left/right one; in FRD that
swaps roll and pitch (docs/paper-notes.md, note 6). The test ``test_mixing_matches_lever_arms`` checks
these against ``r x F``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def mixing_matrix(d: float, kappa: float) -> np.ndarray:
    """``M`` with ``(T, G1, G2, G3) = M @ (T_fr, T_fl, T_rr, T_rl)``, eq. (62)-(65)."""
    return np.array(
        [
            [1.0, 1.0, 1.0, 1.0],
            [-d, d, -d, d],
            [d, d, -d, -d],
            [kappa, -kappa, -kappa, kappa],
        ]
    )


def rotor_positions(d: float) -> np.ndarray:
    """Rotor hub positions in FRD, rows in the order (fr, fl, rr, rl)."""
    return np.array([[d, d, 0.0], [d, -d, 0.0], [-d, d, 0.0], [-d, -d, 0.0]])


@dataclass(frozen=True)
class Allocation:
    rotor_thrusts: np.ndarray  # (4,) N, order (fr, fl, rr, rl)
    thrust: float  # achieved total thrust T, N
    torque: np.ndarray  # achieved (G1, G2, G3), N m
    saturated: bool  # True when the demand had to be changed to respect the limits


class X4Mixer:
    """Maps a wrench demand ``(T, Gamma)`` to rotor thrusts, and back."""

    def __init__(self, d: float, kappa: float, t_min: float | None = None, t_max: float | None = None):
        self.m = mixing_matrix(d, kappa)
        self.m_inv = np.linalg.inv(self.m)
        self.t_min = t_min
        self.t_max = t_max
        self._m_inv_rows = tuple(tuple(float(v) for v in row) for row in self.m_inv)  # for allocate_floats

    @property
    def limited(self) -> bool:
        return self.t_min is not None or self.t_max is not None

    def wrench(self, rotor_thrusts: np.ndarray) -> tuple[float, np.ndarray]:
        """Eq. (62)-(65)."""
        w = self.m @ rotor_thrusts
        return float(w[0]), w[1:]

    def rotors(self, thrust: float, torque: np.ndarray) -> np.ndarray:
        """Inverse of (62)-(65), no limits."""
        return self.m_inv @ np.concatenate(([thrust], torque))

    def allocate(self, thrust: float, torque: np.ndarray) -> Allocation:
        """Rotor thrusts for the demand, inside ``[t_min, t_max]`` when limits are set.

        Priorities when the demand cannot be met: total thrust first (clipped to what four rotors can
        give), then roll/pitch torque (scaled down together, so the torque *direction* that the
        backstepping law asks for is kept), yaw torque last. Each stage keeps the largest feasible
        fraction, found in closed form because rotor thrusts are affine in each fraction.
        """
        torque = np.asarray(torque, dtype=float)
        raw = self.rotors(thrust, torque)
        if not self.limited:
            return Allocation(raw, float(thrust), torque.copy(), False)
        lo = -np.inf if self.t_min is None else self.t_min
        hi = np.inf if self.t_max is None else self.t_max
        if np.all(raw >= lo - 1e-12) and np.all(raw <= hi + 1e-12):
            return Allocation(np.clip(raw, lo, hi), float(thrust), torque.copy(), False)
        t = float(np.clip(thrust, 4 * lo, 4 * hi))
        base = self.rotors(t, np.zeros(3))
        rp = self.rotors(0.0, np.array([torque[0], torque[1], 0.0]))
        a = _largest_fraction(base, rp, lo, hi)
        base = base + a * rp
        yaw = self.rotors(0.0, np.array([0.0, 0.0, torque[2]]))
        b = _largest_fraction(base, yaw, lo, hi)
        rotors = np.clip(base + b * yaw, lo, hi)
        t_out, g_out = self.wrench(rotors)
        return Allocation(rotors, t_out, g_out, True)

    def allocate_floats(
        self, thrust: float, torque: tuple[float, float, float]
    ) -> tuple[tuple[float, ...], float, tuple[float, ...], bool]:
        """:meth:`allocate` in floats for a flight controller's step: ``(rotor_thrusts, thrust, torque,
        saturated)``. A demand inside the limits (or without limits) is passed through, with the rotor
        thrusts of the inverse of (62)-(65) written out; one that is not goes through :meth:`allocate`."""
        g1, g2, g3 = torque
        (a1, b1, c1, d1), (a2, b2, c2, d2), (a3, b3, c3, d3), (a4, b4, c4, d4) = self._m_inv_rows
        raw = (
            a1 * thrust + b1 * g1 + c1 * g2 + d1 * g3,
            a2 * thrust + b2 * g1 + c2 * g2 + d2 * g3,
            a3 * thrust + b3 * g1 + c3 * g2 + d3 * g3,
            a4 * thrust + b4 * g1 + c4 * g2 + d4 * g3,
        )
        lo, hi = self.t_min, self.t_max
        if lo is None and hi is None:
            return raw, thrust, (g1, g2, g3), False
        lo = -math.inf if lo is None else lo
        hi = math.inf if hi is None else hi
        if min(raw) >= lo - 1e-12 and max(raw) <= hi + 1e-12:
            return tuple(min(max(r, lo), hi) for r in raw), thrust, (g1, g2, g3), False
        a = self.allocate(thrust, np.array(torque))
        return tuple(a.rotor_thrusts.tolist()), a.thrust, tuple(a.torque.tolist()), True


def _largest_fraction(base: np.ndarray, step: np.ndarray, lo: float, hi: float) -> float:
    """Largest ``a`` in [0, 1] with ``lo <= base + a step <= hi`` (``base`` assumed feasible)."""
    a = 1.0
    for b, s in zip(base, step, strict=True):
        if s > 1e-15 and np.isfinite(hi):
            a = min(a, (hi - b) / s)
        elif s < -1e-15 and np.isfinite(lo):
            a = min(a, (lo - b) / s)
    return max(0.0, a)
