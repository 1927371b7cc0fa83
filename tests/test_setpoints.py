"""Controller output -> SET_ATTITUDE_TARGET / SET_ACTUATOR_CONTROL_TARGET (pure conversion + real encoding)."""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.core.control import ControllerOutput
from offboard.core.setpoints import (
    RatesSetpoint,
    SetpointConfig,
    SetpointError,
    hold_setpoint,
    rates_message,
    rates_setpoint,
    setpoint,
    torque_message,
    torque_setpoint,
)


def output(t: float, thrust: float, tau: np.ndarray, torque: np.ndarray) -> ControllerOutput:
    """A controller output with what the setpoint conversion reads (the rest zero)."""
    return ControllerOutput(t, thrust, 0.0, 0.0, tau, torque, "servo")


CFG = SetpointConfig(mass=0.6, gravity=10.0, hover_thrust=0.5, rate_lead_time=0.05, max_body_rate=6.0)


def test_per_axis_lead_time():
    cfg = SetpointConfig(rate_lead_time=np.array([0.05, 0.05, 0.2]))
    sp = rates_setpoint(output(0.0, 6.0, np.array([1.0, 2.0, 3.0]), np.zeros(3)), np.zeros(3), cfg)
    np.testing.assert_allclose(sp.rates, [0.05, 0.1, 0.6])
    with pytest.raises(ValueError):
        SetpointConfig(rate_lead_time=np.array([0.05, 0.0, 0.2]))


def test_sim_si_group_passes_newton_metres():
    cfg = SetpointConfig(mode="torque", torque_group=200)
    sp = torque_setpoint(output(1.0, 6.5, np.zeros(3), np.array([3.0, -0.2, 0.01])), cfg)
    m = _roundtrip(torque_message(sp, 1, 1, stamp=1.004))
    assert m.group_mlx == 200 and m.time_usec == 1_004_000
    np.testing.assert_allclose(m.controls[:4], [3.0, -0.2, 0.01, 6.5], rtol=1e-6)
    with pytest.raises(ValueError):
        SetpointConfig(mode="torque", torque_group=1)


def test_hover_thrust_maps_to_mpc_thr_hover():
    sp = rates_setpoint(output(1.0, 6.0, np.zeros(3), np.zeros(3)), np.zeros(3), CFG, hover_thrust=0.37)
    assert sp.thrust == pytest.approx(0.37)
    assert not sp.saturated
    sp2 = rates_setpoint(output(1.0, 9.0, np.zeros(3), np.zeros(3)), np.zeros(3), CFG, hover_thrust=0.37)
    assert sp2.thrust == pytest.approx(0.37 * 1.5)


def test_thrust_clipped_to_unit_interval():
    hi = rates_setpoint(output(0.0, 100.0, np.zeros(3), np.zeros(3)), np.zeros(3), CFG)
    lo = rates_setpoint(output(0.0, -3.0, np.zeros(3), np.zeros(3)), np.zeros(3), CFG)
    assert hi.thrust == 1.0 and hi.saturated
    assert lo.thrust == 0.0 and lo.saturated


def test_rate_setpoint_is_estimate_plus_tau_times_lead():
    omega = np.array([0.1, -0.2, 0.05])
    tau = np.array([2.0, 4.0, -1.0])
    sp = rates_setpoint(output(0.0, 6.0, tau, np.zeros(3)), omega, CFG)
    np.testing.assert_allclose(sp.rates, omega + 0.05 * tau)
    # First-order rate loop dOmega/dt = (sp - Omega)/T_lead delivers exactly tau at this instant.
    np.testing.assert_allclose((sp.rates - omega) / CFG.rate_lead_time, tau)


def test_rates_clipped_per_axis():
    sp = rates_setpoint(output(0.0, 6.0, np.array([1000.0, -1000.0, 0.0]), np.zeros(3)), np.zeros(3), CFG)
    np.testing.assert_allclose(sp.rates, [6.0, -6.0, 0.0])
    assert sp.saturated


@pytest.mark.parametrize(
    "out",
    [
        output(0.0, float("nan"), np.zeros(3), np.zeros(3)),
        output(0.0, 6.0, np.array([np.inf, 0, 0]), np.zeros(3)),
        output(0.0, 6.0, np.zeros(2), np.zeros(3)),
    ],
)
def test_non_finite_output_refused(out):
    with pytest.raises(SetpointError):
        rates_setpoint(out, np.zeros(3), CFG)


def test_torque_mode_normalises_and_clips():
    cfg = SetpointConfig(mode="torque", torque_full_scale=np.array([2.0, 2.0, 0.2]), thrust_full_scale=12.0)
    sp = torque_setpoint(output(0.0, 6.0, np.zeros(3), np.array([1.0, -3.0, 0.05])), cfg)
    np.testing.assert_allclose(sp.controls, [0.5, -1.0, 0.25, 0.5])
    assert sp.saturated
    sp2 = setpoint(output(0.0, 6.0, np.zeros(3), np.array([1.0, -1.0, 0.05])), np.zeros(3), cfg)
    assert not sp2.saturated


def _roundtrip(msg):
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    buf = msg.pack(enc)
    assert buf[0] == 0xFD  # MAVLink 2
    dec = mavlink.MAVLink(None)
    return dec.parse_buffer(buf)[0]


def test_rates_message_encodes_type_mask_128():
    sp = RatesSetpoint(12.3456, np.array([0.1, -0.2, 0.3]), 0.42, False)
    m = _roundtrip(rates_message(sp, 1, 1))
    assert m.get_type() == "SET_ATTITUDE_TARGET"
    assert m.type_mask == 128
    assert m.time_boot_ms == 12346
    assert (m.target_system, m.target_component) == (1, 1)
    np.testing.assert_allclose([m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate], [0.1, -0.2, 0.3], rtol=1e-6)
    assert m.thrust == pytest.approx(0.42)
    assert list(m.q) == [1.0, 0.0, 0.0, 0.0]


def test_torque_message_group0():
    cfg = SetpointConfig(mode="torque", torque_full_scale=np.array([2.0, 2.0, 0.2]))
    sp = torque_setpoint(output(2.5, 6.0, np.zeros(3), np.array([0.2, 0.4, -0.02])), cfg)
    m = _roundtrip(torque_message(sp, 1, 1))
    assert m.get_type() == "SET_ACTUATOR_CONTROL_TARGET"
    assert m.group_mlx == 0 and m.time_usec == 2_500_000
    np.testing.assert_allclose(m.controls[:4], [0.1, 0.2, -0.1, 0.5], rtol=1e-6)
    assert list(m.controls[4:]) == [0.0] * 4


def test_hold_setpoint_is_harmless():
    assert hold_setpoint(0.0, CFG).values() == (0.0, 0.0, 0.0, 0.0)
    assert hold_setpoint(0.0, SetpointConfig(mode="torque")).values() == (0.0, 0.0, 0.0, 0.0)


def test_bad_mode_refused():
    with pytest.raises(ValueError):
        SetpointConfig(mode="attitude")



def test_the_control_step_flags_a_refused_setpoint_and_sends_the_hover_hold_instead():
    """offboard.core.step.ControlStep: a servo output that makes no setpoint (NaN thrust) is flagged
    ``setpoint_refused``, says why, and the hover hold's setpoint goes out in its place."""
    from types import SimpleNamespace

    from offboard.app.settings import AppSettings
    from offboard.core.step import ControlStep

    class Controller:
        thrust = 5.0

        def reset(self, thrust, *, t):
            pass

        def update(self, est, features):
            return output(est.t, self.thrust, np.zeros(3), np.zeros(3))

    est = SimpleNamespace(t=1.0, rotation=np.eye(3), velocity=np.zeros(3), omega=np.zeros(3), position=np.zeros(3))
    controller = Controller()
    step = ControlStep(AppSettings(), controller)
    args = (est, "servo", None, np.zeros(3), np.zeros(3), np.zeros(3), 0.5, 1.0)
    ok = step.step(*args)
    assert not ok.setpoint_refused and ok.error == "" and ok.message is not None
    controller.thrust = float("nan")
    res = step.step(*args)
    assert res.setpoint_refused and res.error.startswith("setpoint refused")
    assert res.message is not None and np.isfinite(res.message.thrust) and res.setpoint is not None
    assert step.setpoint_errors == 1


def test_a_law_s_own_rates_are_the_setpoint_clipped_without_the_lead_time() -> None:
    """A rates-level output (rates_law, the pose hold): Omega_sp = its rates, whatever tau, omega and T_lead;
    clipped per axis; non-finite refused; the torque conversion refuses it (it has no torque)."""
    nan3 = np.full(3, np.nan)
    out = ControllerOutput(0.1, 6.0, 0.0, 0.0, nan3, nan3, "servo", rates=np.array([0.2, -7.0, 0.05]))
    sp = rates_setpoint(out, np.array([3.0, 3.0, 3.0]), CFG, 0.5)
    np.testing.assert_array_equal(sp.rates, [0.2, -6.0, 0.05])
    assert sp.saturated and sp.thrust == pytest.approx(0.5)
    with pytest.raises(SetpointError, match="rates is not finite"):
        rates_setpoint(ControllerOutput(0.1, 6.0, 0.0, 0.0, nan3, nan3, "servo", rates=nan3), np.zeros(3), CFG)
    with pytest.raises(SetpointError, match="torque is not finite"):
        torque_setpoint(out, SetpointConfig(mode="torque"))


def test_the_hand_over_blends_the_law_s_rates_in_from_the_hold_s() -> None:
    """offboard.core.step.ControlStep with handover_time = 1 s: the first servo setpoint is the last take-off
    rate setpoint, half-way (smoothstep(0.5) = 1/2) the mean of the two, the law's own from 1 s on; the
    controller is reset from the thrust flown; without handover_time the law's rates go out at once."""
    import dataclasses
    from types import SimpleNamespace

    from offboard.app.settings import AppSettings
    from offboard.core.step import ControlStep

    law_rates = np.array([0.4, -0.2, 0.1])

    class Controller:
        reset_to: tuple[float, float] | None = None

        def reset(self, thrust: float, *, t: float) -> None:
            self.reset_to = (thrust, t)

        def update(self, est: Any, features: Any) -> ControllerOutput:
            nan3 = np.full(3, np.nan)
            return ControllerOutput(est.t, 5.5, 0.0, 0.0, nan3, nan3, "servo", rates=law_rates)

    def est(t: float) -> Any:
        return SimpleNamespace(t=t, rotation=np.eye(3), velocity=np.zeros(3), omega=np.zeros(3), position=None)

    def sent(step: ControlStep, t: float, mode: str) -> np.ndarray:
        res = step.step(est(t), mode, None, np.array([0.0, 0.0, -3.9]), np.zeros(3), None, 0.5, t)
        return np.array([res.message.body_roll_rate, res.message.body_pitch_rate, res.message.body_yaw_rate])

    settings = dataclasses.replace(AppSettings(), handover_time=1.0)
    controller = Controller()
    step = ControlStep(settings, controller)
    hold = sent(step, 9.996, "takeoff")
    assert np.linalg.norm(hold - law_rates) > 0.1  # the two differ: the blend shows
    assert step.last_output is not None
    hold_thrust = step.last_output.thrust
    first = sent(step, 10.0, "servo")
    np.testing.assert_allclose(first, hold, atol=1e-7)  # float32 on the wire
    assert controller.reset_to == (hold_thrust, 10.0)
    np.testing.assert_allclose(sent(step, 10.5, "servo"), 0.5 * (hold + law_rates), atol=1e-7)
    np.testing.assert_allclose(sent(step, 11.0, "servo"), law_rates, atol=1e-7)
    np.testing.assert_allclose(sent(step, 11.5, "servo"), law_rates, atol=1e-7)
    at_once = ControlStep(AppSettings(), Controller())
    sent(at_once, 9.996, "takeoff")
    np.testing.assert_allclose(sent(at_once, 10.0, "servo"), law_rates, atol=1e-7)
