"""Closed-form steady-state analysis of the closed loop (docs/paper-notes.md, note 9). Pure math."""

from __future__ import annotations

import numpy as np

from offboard.core.control import Gains


def drag_steady_speed(v_d: float, drag_x: float, gains: Gains, mass: float) -> float:
    """Forward speed reached under quadratic drag ``D_x = -c |V_x| V_x`` with the (42) thrust chain.

    In steady flight ``d/dt (F^T U) = 0`` (so eta4 = eta3) and ``w2 = 0``, which with (29) and the
    corrected (42) gives ``F^T U = -l2 eta2 (l2 + l3 + l4) / (2 l2 + l3 + l4)``; the model force must
    cancel the drag, ``F^T U = c v^2``, with ``eta2 = m (v - v_d)``:

        v_d - v = a v^2,   a = c (2 l2 + l3 + l4) / (m l2 (l2 + l3 + l4)).
    """
    if drag_x == 0.0:
        return v_d
    l2, l3, l4 = gains.l2, gains.l3, gains.l4
    a = drag_x * (2 * l2 + l3 + l4) / (mass * l2 * (l2 + l3 + l4))
    sign = np.sign(v_d) or 1.0
    v = abs(v_d)
    return float(sign * (-1.0 + np.sqrt(1.0 + 4.0 * a * v)) / (2.0 * a))


def drag_steady_pitch(speed: float, drag_x: float, mass: float, gravity: float) -> float:
    """Pitch (rad, nose up positive) that tilts the thrust forward to cancel the drag: ``T sin = c v^2``."""
    return float(-np.arcsin(np.clip(drag_x * speed * abs(speed) / (mass * gravity), -1.0, 1.0)))
