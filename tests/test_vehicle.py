"""The PX4-like vehicle logic of the built-in sim, without sockets (sim_bridge.vehicle)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from offboard.core.config import ConfigError, Fields
from offboard.core.geometry import euler_to_quat, quat_to_euler
from offboard.core.vehicle import PlantState, VehicleParams
from sim_bridge.plant import X4Plant
from sim_bridge.simconfig import config_from_data, load_sim_config
from sim_bridge.vehicle import (
    AttitudeThrust,
    LandedState,
    MainMode,
    Mode,
    ParamTable,
    PositionTarget,
    RatesThrust,
    Result,
    SimVehicleConfig,
    TorqueThrust,
    Vehicle,
    decode_custom_mode,
)

X4 = dict(mass=0.6, inertia_diag=[0.4, 0.4, 0.6], gravity=10.0, arm=0.25, kappa=0.01)


def params(limited: bool = True) -> VehicleParams:
    table = dict(X4, rotor_thrust_min=0.0, rotor_thrust_max=3.0) if limited else dict(X4)
    return VehicleParams.from_fields(Fields(table, "vehicle"))


def hovering(limited: bool = True, z: float = -3.0, **overrides: float) -> Vehicle:
    state = PlantState(np.array([0.0, 0.0, z]), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
    cfg = SimVehicleConfig(start="airborne")
    return Vehicle(params(limited), config=cfg, initial_state=state, param_overrides=overrides)


def run(v: Vehicle, seconds: float, setpoint=None) -> None:
    for _ in range(round(seconds / v.config.dt)):
        if setpoint is not None:
            v.offer_setpoint(setpoint)
        v.step()


def test_boot_state_and_px4_custom_mode_encoding():
    v = Vehicle(params())
    assert v.on_ground and not v.armed and v.mode == Mode.HOLD
    assert v.landed_state == LandedState.ON_GROUND
    assert Mode.HOLD.custom_mode == (4 << 16) | (3 << 24)
    assert Mode.OFFBOARD.custom_mode == 393216  # 6 << 16, the value every PX4 offboard example checks
    assert decode_custom_mode(Mode.LAND.custom_mode) == (4, 6)
    assert decode_custom_mode(Mode.TAKEOFF.custom_mode) == (4, 2)


def test_offboard_refused_until_setpoints_stream_then_accepted():
    v = Vehicle(params())
    assert v.set_mode(MainMode.OFFBOARD, 0) == Result.TEMPORARILY_REJECTED
    assert v.mode == Mode.HOLD
    v.offer_setpoint(RatesThrust(np.zeros(3), 0.0))
    assert v.set_mode(MainMode.OFFBOARD, 0) == Result.ACCEPTED
    assert v.mode == Mode.OFFBOARD
    # setpoints older than COM_OF_LOSS_T no longer count: arming in OFFBOARD is then refused
    run(v, 1.2)
    assert v.arm(True) == Result.TEMPORARILY_REJECTED
    v.offer_setpoint(RatesThrust(np.zeros(3), 0.0))
    assert v.arm(True) == Result.ACCEPTED and v.armed


def test_manual_modes_are_refused_without_rc():
    v = Vehicle(params())
    for main in (MainMode.MANUAL, MainMode.ALTCTL, MainMode.POSCTL, MainMode.ACRO, MainMode.STABILIZED):
        assert v.set_mode(main, 0) == Result.TEMPORARILY_REJECTED
    assert v.mode == Mode.HOLD


def test_disarm_in_air_needs_force():
    v = hovering()
    assert v.armed and not v.on_ground
    assert v.arm(False) == Result.TEMPORARILY_REJECTED and v.armed
    assert v.arm(False, force=True) == Result.ACCEPTED and not v.armed
    assert any("not landed" in text for _, text in v.statustext)


def test_thrust_curve_hovers_at_mpc_thr_hover():
    for hover in (0.5, 0.35):
        v = hovering(MPC_THR_HOVER=hover, limited=False)
        assert v.thrust_from_normalised(hover) == pytest.approx(v.vp.mass * v.vp.gravity)
        v.offer_setpoint(RatesThrust(np.zeros(3), hover))
        assert v.set_mode(MainMode.OFFBOARD, 0) == Result.ACCEPTED
        run(v, 3.0, RatesThrust(np.zeros(3), hover))
        assert v.mode == Mode.OFFBOARD
        assert v.state.position[2] == pytest.approx(-3.0, abs=1e-6)
        assert np.linalg.norm(v.state.velocity) < 1e-6


def test_rate_loop_tracks_a_body_rate_step():
    v = hovering()
    v.offer_setpoint(RatesThrust(np.zeros(3), 0.5))
    v.set_mode(MainMode.OFFBOARD, 0)
    sp = RatesThrust(np.array([0.2, -0.1, 0.0]), 0.5)
    run(v, 0.5, sp)
    assert v.state.omega[:2] == pytest.approx([0.2, -0.1], abs=0.01)


def test_attitude_setpoint_is_reached():
    v = hovering()
    q = euler_to_quat(math.radians(5.0), math.radians(-3.0), 0.0)
    sp = AttitudeThrust(q, 0.5, np.zeros(3))
    v.offer_setpoint(sp)
    v.set_mode(MainMode.OFFBOARD, 0)
    run(v, 2.0, sp)
    roll, pitch, yaw = quat_to_euler(v.state.quaternion)
    assert math.degrees(roll) == pytest.approx(5.0, abs=0.2)
    assert math.degrees(pitch) == pytest.approx(-3.0, abs=0.2)
    assert abs(math.degrees(yaw)) < 0.5


def test_torque_thrust_mode_is_the_plant_exactly():
    """Paper-exact input: with no rotor limits the vehicle integrates the plant with the given wrench."""
    v = hovering(limited=False)
    torque = np.array([0.01, -0.02, 0.003])
    sp = TorqueThrust(6.3, torque)
    v.offer_setpoint(sp)
    v.set_mode(MainMode.OFFBOARD, 0)
    plant = X4Plant(params(limited=False))
    ref = v.state.copy()
    for _ in range(500):
        v.step()
        ref = plant.step_wrench(ref, v.config.dt, 6.3, torque)
        v.offer_setpoint(sp)
    assert v.thrust == pytest.approx(6.3) and v.torque == pytest.approx(torque)
    assert np.array_equal(v.state.as_vector(), ref.as_vector())


def test_offboard_loss_hold_after_com_of_loss_t():
    v = hovering(COM_OF_LOSS_T=0.5, COM_OBL_RC_ACT=5)
    sp = RatesThrust(np.zeros(3), 0.5)
    v.offer_setpoint(sp)
    v.set_mode(MainMode.OFFBOARD, 0)
    run(v, 1.0, sp)
    t_last = v.last_setpoint_t
    while v.mode == Mode.OFFBOARD:
        v.step()
    assert v.t - t_last == pytest.approx(0.5, abs=v.config.dt + 1e-9)
    assert v.mode == Mode.HOLD and v.failsafe and v.armed
    z = v.state.position[2]
    run(v, 3.0)
    assert v.state.position[2] == pytest.approx(z, abs=0.05)


def test_offboard_loss_land_then_auto_disarm():
    v = hovering(COM_OF_LOSS_T=1.0, COM_OBL_RC_ACT=4, COM_DISARM_LAND=2.0, z=-1.5)
    sp = RatesThrust(np.zeros(3), 0.5)
    v.offer_setpoint(sp)
    v.set_mode(MainMode.OFFBOARD, 0)
    run(v, 0.5, sp)
    run(v, 1.1)
    assert v.mode == Mode.LAND and v.landed_state == LandedState.LANDING
    while not v.on_ground:
        v.step()
        assert v.t < 20.0
    touchdown = v.t
    while v.armed:
        v.step()
    assert v.t - touchdown == pytest.approx(2.0, abs=2 * v.config.dt)
    assert v.state.position[2] == 0.0


def test_takeoff_climbs_to_mis_takeoff_alt_then_holds():
    v = Vehicle(params(), param_overrides={"MIS_TAKEOFF_ALT": 2.0})
    assert v.arm(True) == Result.ACCEPTED
    assert v.takeoff() == Result.ACCEPTED and v.mode == Mode.TAKEOFF
    run(v, 1.0)
    assert v.landed_state == LandedState.TAKEOFF and v.state.position[2] < -0.5
    run(v, 9.0)
    assert v.mode == Mode.HOLD
    assert v.state.position[2] == pytest.approx(-2.0, abs=0.15)
    assert v.land() == Result.ACCEPTED
    run(v, 8.0)
    assert v.on_ground and not v.armed


def test_takeoff_when_already_higher_holds_where_it_is():
    v = hovering(z=-6.0)
    assert v.takeoff() == Result.ACCEPTED
    run(v, 3.0)
    assert v.mode == Mode.HOLD and v.state.position[2] == pytest.approx(-6.0, abs=0.05)
    assert any("Already higher" in text for _, text in v.statustext)


def test_position_setpoint_goes_there():
    v = hovering()
    sp = PositionTarget(np.array([1.0, -0.5, -2.5]), None, 0.0, None)
    v.offer_setpoint(sp)
    v.set_mode(MainMode.OFFBOARD, 0)
    run(v, 12.0, sp)
    assert v.state.position == pytest.approx([1.0, -0.5, -2.5], abs=0.05)


def test_auto_preflight_disarm():
    v = Vehicle(params(), param_overrides={"COM_DISARM_PRFLT": 3.0})
    v.arm(True)
    run(v, 2.9)
    assert v.armed
    run(v, 0.2)
    assert not v.armed


def test_disarmed_vehicle_falls_and_rests_on_the_ground():
    state = PlantState(np.array([0.0, 0.0, -1.0]), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
    v = Vehicle(params(), config=SimVehicleConfig(start="ground"), initial_state=state)
    assert not v.on_ground and not v.armed
    run(v, 1.0)
    assert v.on_ground and v.state.position[2] == 0.0
    assert v.imu().accel == pytest.approx([0.0, 0.0, -10.0])


def test_auto_start_is_airborne_above_the_ground():
    cfg = load_sim_config("paper_ideal")
    v = Vehicle(cfg.vehicle, config=cfg.sim_vehicle, initial_state=cfg.initial_state)
    assert v.armed and not v.on_ground and v.mode == Mode.HOLD
    run(v, 3.0)
    assert v.state.position == pytest.approx([5.0, 2.5, -4.0], abs=0.05)


def test_param_table_ranges():
    table = ParamTable()
    assert not table.set("MPC_THR_HOVER", 0.95)
    assert table["MPC_THR_HOVER"] == 0.5
    assert not table.set("COM_OBL_RC_ACT", 2.5)
    assert table.set("COM_OBL_RC_ACT", 4)
    assert not table.set("NO_SUCH_PARAM", 1.0)
    with pytest.raises(ConfigError, match="MPC_THR_HOVER"):
        ParamTable({"MPC_THR_HOVER": 2.0})


def test_seeded_imu_noise_is_reproducible():
    cfg = SimVehicleConfig(gyro_noise=0.01, accel_noise=0.1)
    a, b = Vehicle(params(), config=cfg, seed=7), Vehicle(params(), config=cfg, seed=7)
    c = Vehicle(params(), config=cfg, seed=8)
    for v in (a, b, c):
        run(v, 0.1)
    ia, ib, ic = a.imu(), b.imu(), c.imu()
    assert np.array_equal(ia.gyro, ib.gyro) and not np.array_equal(ia.gyro, ic.gyro)
    assert np.array_equal(a.imu().accel, ia.accel)  # one sample per step, however often it is read
    g = np.array([a.imu().gyro for _ in range(3)])
    assert np.all(g == g[0])
    assert np.linalg.norm(ia.accel - a.specific_force) > 0.0


def test_sim_toml_loads_and_scenarios_keep_their_vehicle():
    cfg = load_sim_config()
    assert cfg.vehicle.rotor_thrust_max == 3.0 and cfg.steps_per_lockstep == 2
    assert cfg.link.api_port == 14540 and cfg.link.gcs_port == 14550
    with pytest.raises(ConfigError, match="sim_vehicle: unknown field"):
        config_from_data({"vehicle": dict(X4), "sim_vehicle": {"dtt": 0.01}})
    with pytest.raises(ConfigError, match=r"sim_failsafe\.COM_OBL_RC_ACT"):
        config_from_data({"vehicle": dict(X4), "sim_failsafe": {"COM_OBL_RC_ACT": 9}})
    with pytest.raises(ConfigError, match="not a multiple"):
        config_from_data({"vehicle": dict(X4), "sim_link": {"lockstep_period": 0.003}})
    # one file can carry the app's tables too (configs/link.toml's [link], [app], [failsafe]): not the sim's
    app = {"link": {"connect": "udpin:127.0.0.1:14540"}, "failsafe": {"on_stop": "land"}, "app": {"output": "rates"}}
    both = config_from_data({"vehicle": dict(X4), "sim_link": {"lockstep_timeout": 2.0}, **app})
    assert both.link.lockstep_timeout == 2.0 and both.link.api_port == 14540


@pytest.mark.parametrize(
    "setpoint",
    [
        RatesThrust(np.array([1e38, -1e6, 1e6]), 1e30),
        RatesThrust(np.array([1e6, 1e6, 1e6]), -5.0),
        AttitudeThrust(np.array([1e30, 0.0, 0.0, 1e30]), 2.0, np.array([1e9, 0.0, 0.0])),
        TorqueThrust(1e6, np.array([1e6, -1e6, 1e6])),
        TorqueThrust(-1e30, np.array([0.0, 0.0, -1e38])),
    ],
)
def test_absurd_setpoints_are_limited_and_the_physics_stays_in_range(setpoint):
    """Inputs a hostile or broken client may send (finite but absurd) are limited to what the vehicle can fly:
    rates to MC_*RATE_MAX, thrust to [0, 1], torque to what the rotors give; the state stays finite."""
    v = hovering(limited=isinstance(setpoint, RatesThrust))
    v.offer_setpoint(RatesThrust(np.zeros(3), 0.5))
    v.set_mode(MainMode.OFFBOARD, 0)
    run(v, 2.0, setpoint)
    assert v.limited_setpoints == round(2.0 / v.config.dt) and v.refused_setpoints == 0
    assert np.all(np.isfinite(v.state.as_vector()))
    if isinstance(setpoint, TorqueThrust):  # the wrench stays what four rotors at full thrust give
        rotor = v.full_thrust_n
        assert np.all(np.abs(v.torque) <= np.abs(v.mixer.m[1:]).sum(axis=1) * rotor + 1e-9)
        assert abs(v.thrust) <= 4.0 * rotor + 1e-9
    else:  # the rate loop follows rates within MC_*RATE_MAX
        rate_max = np.radians([v.params[f"MC_{a}RATE_MAX"] for a in ("ROLL", "PITCH", "YAW")])
        assert np.all(np.abs(v.setpoint.rates if isinstance(v.setpoint, RatesThrust) else v.setpoint.rates_ff)
                      <= rate_max)
        assert np.all(np.abs(v.state.omega) < 1.5 * rate_max)


def test_non_finite_setpoints_are_refused_and_counted():
    v = hovering()
    sp = RatesThrust(np.zeros(3), 0.5)
    v.offer_setpoint(sp)
    v.offer_setpoint(RatesThrust(np.array([math.nan, 0.0, 0.0]), 0.5))
    v.offer_setpoint(TorqueThrust(math.inf, np.zeros(3)))
    v.offer_setpoint(AttitudeThrust(np.zeros(4), 0.5, np.zeros(3)))  # no attitude at all
    assert v.setpoint is sp and v.refused_setpoints == 3 and v.setpoint_count == 1


def test_setpoints_within_the_limits_pass_unchanged():
    v = hovering()
    for sp in (RatesThrust(np.array([0.2, -0.1, 0.0]), 0.5), TorqueThrust(6.0, np.array([0.01, 0.0, 0.0])),
               AttitudeThrust(euler_to_quat(0.1, 0.0, 0.0), 0.4, np.zeros(3))):
        v.offer_setpoint(sp)
        assert v.setpoint is sp
    assert v.limited_setpoints == 0 and v.refused_setpoints == 0
