"""The sim's float fast paths against the numpy forms they replace (results equal to float rounding)."""

from __future__ import annotations

import numpy as np

from offboard.core.vehicle import PlantState
from sim_bridge.mavlink_sim import _velocity_ned


def test_float_velocity_ned_is_the_plant_states() -> None:
    """The float ``R(q) V`` of the ground truth and the sensor models against ``PlantState.velocity_ned``."""
    rng = np.random.default_rng(11)
    for _ in range(200):
        q = rng.normal(size=4)
        s = PlantState(rng.normal(size=3), rng.normal(size=3) * 5.0, q / np.linalg.norm(q), rng.normal(size=3))
        np.testing.assert_allclose(_velocity_ned(s), s.velocity_ned, rtol=0.0, atol=1e-14)
