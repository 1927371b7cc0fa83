"""The sim vehicle's inner-loop model (sim_bridge.vehicle.InnerLoopConfig), each effect measured on the vehicle alone.

Rate time constant, angular-acceleration limit, true hover throttle, attitude-estimate bias, angle boost, per-axis
drag (the plant's (72)); the presets and their validation; and the defaults, which fly bit for bit as the vehicle
without an inner-loop table."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from offboard.core.config import ConfigError, Fields
from offboard.core.geometry import euler_to_quat, quat_conjugate, quat_multiply, quat_to_euler
from offboard.core.vehicle import Perturbations, PlantState, VehicleParams
from sim_bridge.simconfig import config_from_data, load_sim_config
from sim_bridge.vehicle import (
    AttitudeThrust,
    AutoSubMode,
    InnerLoopConfig,
    MainMode,
    PositionTarget,
    RatesThrust,
    Setpoint,
    SimVehicleConfig,
    TorqueThrust,
    Vehicle,
)

X4 = dict(mass=0.6, inertia_diag=[0.4, 0.4, 0.6], gravity=10.0, arm=0.25, kappa=0.01)
CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def params(limited: bool) -> VehicleParams:
    table = dict(X4, rotor_thrust_min=0.0, rotor_thrust_max=3.0) if limited else dict(X4)
    return VehicleParams.from_fields(Fields(table, "vehicle"))


def vehicle(inner: InnerLoopConfig | None = None, *, limited: bool = False, perturbations: Perturbations | None = None,
            velocity: tuple[float, float, float] = (0.0, 0.0, 0.0), **overrides: float) -> Vehicle:
    """Airborne at 10 m, level, in Hold; with ``inner`` as its inner-loop model (None: no inner-loop table)."""
    state = PlantState(np.array([0.0, 0.0, -10.0]), np.array(velocity), np.array([1.0, 0, 0, 0]), np.zeros(3))
    cfg = SimVehicleConfig(start="airborne") if inner is None else SimVehicleConfig(start="airborne", inner_loop=inner)
    return Vehicle(params(limited), perturbations, cfg, overrides, state)


def offboard(v: Vehicle, sp: Setpoint) -> None:
    v.offer_setpoint(sp)
    assert v.set_mode(MainMode.OFFBOARD, 0) == 0


def fly(v: Vehicle, seconds: float, sp: Setpoint | None = None) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """(t, body rate, rate target) after each step."""
    out = []
    for _ in range(round(seconds / v.config.dt)):
        if sp is not None:
            v.offer_setpoint(sp)
        v.step()
        out.append((v.t, v.state.omega.copy(), v.rate_target))
    return out


def crossing(t: np.ndarray, y: np.ndarray, level: float) -> float:
    """The first time ``y`` reaches ``level``, interpolated between samples."""
    k = int(np.argmax(y >= level))
    assert y[k] >= level > y[k - 1]
    return float(t[k - 1] + (level - y[k - 1]) / (y[k] - y[k - 1]) * (t[k] - t[k - 1]))


def step_time_constants(v: Vehicle, step: np.ndarray) -> np.ndarray:
    """Per axis, the time the body rate takes to 63.2 % of a setpoint step from rest."""
    offboard(v, RatesThrust(np.zeros(3), 0.5))
    t0 = v.t
    log = fly(v, 1.5, RatesThrust(step, 0.5))
    t = np.array([t0] + [s[0] for s in log]) - t0
    w = np.array([np.zeros(3)] + [s[1] for s in log]) / step  # normalised: 0 -> 1
    return np.array([crossing(t, w[:, i], 1.0 - math.exp(-1.0)) for i in range(3)])


def test_rate_step_response_has_the_configured_time_constant_per_axis() -> None:
    tau = (0.08, 0.15, 0.3)
    step = np.array([0.3, -0.2, 0.25])
    measured = step_time_constants(vehicle(InnerLoopConfig(rate_time_constant=tau)), step)
    assert measured == pytest.approx(tau, rel=0.10)
    # the first-order shape, not only one point of it: at 2 tau the rate is at 1 - e^-2 of the step
    v = vehicle(InnerLoopConfig(rate_time_constant=tau))
    offboard(v, RatesThrust(np.zeros(3), 0.5))
    log = fly(v, 2.0 * tau[0], RatesThrust(step, 0.5))
    assert log[-1][1][0] / step[0] == pytest.approx(1.0 - math.exp(-2.0), abs=0.02)
    # the ideal loop (no inner-loop model) answers otherwise: roll/pitch with its PI's 1/SIM_RATE_RP_P = 0.05 s
    ideal = step_time_constants(vehicle(), step)
    assert not np.any(np.abs(ideal / np.array(tau) - 1.0) <= 0.10)


@pytest.mark.parametrize("tau", [(0.0, 0.0, 0.0), (0.05, 0.05, 0.1)])
def test_rate_target_slope_never_exceeds_the_angular_acceleration_limit(tau: tuple[float, float, float]) -> None:
    limit = (19.2, 19.2, 4.7)
    a_max = np.array(limit)
    v = vehicle(InnerLoopConfig(rate_time_constant=tau, angular_accel_max=limit))
    offboard(v, RatesThrust(np.zeros(3), 0.5))
    sp = np.array([1.0, -1.0, 0.3])
    log = fly(v, 0.3, RatesThrust(sp, 0.5)) + fly(v, 1.0, RatesThrust(-sp, 0.5))  # a step, then a reversal
    target = np.array([np.zeros(3)] + [s[2] for s in log])
    rate = np.array([np.zeros(3)] + [s[1] for s in log])
    dt = v.config.dt
    slope = np.abs(np.diff(target, axis=0)) / dt
    assert np.all(slope <= a_max * (1.0 + 1e-9))
    if not any(tau):  # the pure slew: at the limit until the target is there
        assert slope[0] == pytest.approx(a_max, rel=1e-9)
    assert target[-1] == pytest.approx(-sp, abs=1e-3)  # and it gets there
    # the body rate follows the target: its slope is within 1 % of the limit (the gyroscopic terms)
    assert np.all(np.abs(np.diff(rate, axis=0)) / dt <= a_max * 1.01)
    assert rate[-1] == pytest.approx(-sp, abs=2e-3)


def test_the_limit_shapes_the_attitude_loops_rate_setpoint_too() -> None:
    a_max = (19.2, 19.2, 4.7)
    v = vehicle(InnerLoopConfig(angular_accel_max=a_max))
    sp = AttitudeThrust(euler_to_quat(math.radians(30.0), math.radians(-20.0), 0.5), 0.5, np.zeros(3))
    offboard(v, sp)
    log = fly(v, 2.0, sp)
    slope = np.abs(np.diff(np.array([s[2] for s in log]), axis=0)) / v.config.dt
    assert np.all(slope <= np.array(a_max) * (1.0 + 1e-9))
    assert slope[:, 0].max() == pytest.approx(a_max[0], rel=1e-9)  # the limit was in force
    roll, pitch, yaw = quat_to_euler(v.state.quaternion)
    assert (math.degrees(roll), math.degrees(pitch), yaw) == pytest.approx((30.0, -20.0, 0.5), abs=0.3)


def test_hovers_at_the_true_hover_throttle_not_the_reported_one() -> None:
    inner = InnerLoopConfig(hover_throttle=0.4903)
    v = vehicle(inner, MPC_THR_HOVER=0.5)
    assert v.params["MPC_THR_HOVER"] == 0.5  # what the vehicle reports
    offboard(v, RatesThrust(np.zeros(3), 0.4903))
    fly(v, 3.0, RatesThrust(np.zeros(3), 0.4903))
    assert v.state.position[2] == pytest.approx(-10.0, abs=1e-6)
    assert np.linalg.norm(v.state.velocity) < 1e-6
    # the reported throttle climbs: a = g (0.5 / 0.4903 - 1) = 0.198 m/s^2
    v = vehicle(inner, MPC_THR_HOVER=0.5)
    offboard(v, RatesThrust(np.zeros(3), 0.5))
    fly(v, 3.0, RatesThrust(np.zeros(3), 0.5))
    assert v.state.velocity_ned[2] == pytest.approx(-10.0 * (0.5 / 0.4903 - 1.0) * 3.0, rel=1e-3)
    # the vehicle's own position loop (which believes MPC_THR_HOVER) holds height with its integrator
    v = vehicle(InnerLoopConfig(hover_throttle=0.365), MPC_THR_HOVER=0.39)
    fly(v, 15.0)
    assert v.state.position[2] == pytest.approx(-10.0, abs=0.02)


def rotation_angle(q: np.ndarray) -> float:
    return 2.0 * math.atan2(float(np.linalg.norm(q[1:])), abs(float(q[0])))


@pytest.mark.parametrize("in_loop", [True, False])
def test_reported_attitude_is_the_truth_rotated_by_the_bias(in_loop: bool) -> None:
    bias = (1.0, -1.5, 2.0)
    q_bias = euler_to_quat(*np.radians(bias))
    v = vehicle(InnerLoopConfig(attitude_bias_deg=bias, bias_in_attitude_loop=in_loop))
    q_sp = euler_to_quat(math.radians(10.0), math.radians(-5.0), 0.3)
    sp = AttitudeThrust(q_sp, 0.5, np.zeros(3))
    offboard(v, sp)
    for _ in range(5):  # through the manoeuvre, not only at rest
        fly(v, 0.4, sp)
        rel = quat_multiply(quat_conjugate(v.state.quaternion), v.reported_quaternion)
        assert rel * np.sign(rel[0]) == pytest.approx(q_bias, abs=1e-12)
        assert math.degrees(rotation_angle(rel)) == pytest.approx(math.degrees(rotation_angle(q_bias)), abs=1e-9)
    # the attitude loop flies the estimate (as a real autopilot) or, if told not to, the truth
    flown = v.reported_quaternion if in_loop else v.state.quaternion
    other = v.state.quaternion if in_loop else v.reported_quaternion
    assert math.degrees(rotation_angle(quat_multiply(quat_conjugate(flown), q_sp))) < 0.2  # (the slow yaw axis)
    assert math.degrees(rotation_angle(quat_multiply(quat_conjugate(other), q_sp))) == pytest.approx(
        math.degrees(rotation_angle(q_bias)), abs=0.2)  # 2.7 deg


def test_without_a_bias_the_reported_attitude_is_the_truth() -> None:
    v = vehicle()
    assert v.reported_quaternion is v.state.quaternion


def test_hold_returns_to_its_position_and_keeps_its_estimated_heading_with_a_biased_estimate() -> None:
    bias = (1.0, -1.5, 2.0)
    v = vehicle(InnerLoopConfig(attitude_bias_deg=bias))
    excursion = 0.0
    for _ in range(20):
        fly(v, 1.0)
        excursion = max(excursion, float(np.linalg.norm(v.state.position[:2])))
    assert 0.05 < excursion < 0.2  # flying the tilted estimate pushes it off until the velocity integrator has it
    assert v.state.position == pytest.approx([0.0, 0.0, -10.0], abs=5e-3)
    assert quat_to_euler(v.reported_quaternion)[2] == pytest.approx(math.radians(bias[2]), abs=1e-3)


@pytest.mark.parametrize("tilt_deg", [20.0, 40.0])
def test_angle_boost_keeps_height_at_tilt(tilt_deg: float) -> None:
    q = euler_to_quat(math.radians(tilt_deg), 0.0, 0.0)
    sp = AttitudeThrust(q, 0.5, np.zeros(3))  # MPC_THR_HOVER: hover thrust, whatever the tilt
    boosted = vehicle(InnerLoopConfig(angle_boost=True))
    offboard(boosted, sp)
    fly(boosted, 2.0, sp)
    assert math.degrees(quat_to_euler(boosted.state.quaternion)[0]) == pytest.approx(tilt_deg, abs=0.1)
    w_z = boosted.state.velocity_ned[2]
    fly(boosted, 1.0, sp)
    # at the tilt the vertical thrust is the weight: no vertical acceleration; while tilting, the boost of the
    # step's start attitude lags the tilt by up to one step, which costs a few mm
    assert boosted.state.velocity_ned[2] == pytest.approx(w_z, abs=1e-6)
    assert abs(w_z) < 0.01
    assert boosted.state.position[2] == pytest.approx(-10.0, abs=0.02)
    plain = vehicle()
    offboard(plain, sp)
    fly(plain, 3.0, sp)
    assert plain.state.position[2] > -10.0 + 0.5 * 10.0 * (1.0 - math.cos(math.radians(tilt_deg))) * 2.0**2  # sinks


def test_drag_per_axis_is_the_plants_72() -> None:
    """Drag is [perturbations] drag_coefficients, per body axis: D_i = -c_i |V_i| V_i, as the plant has it."""
    c = np.array([0.3, 0.6, 0.5])
    v = vehicle(perturbations=Perturbations(drag=c), velocity=(2.0, 2.0, 0.0))
    offboard(v, RatesThrust(np.zeros(3), 0.5))
    v0 = v.state.velocity.copy()
    fly(v, 0.01, RatesThrust(np.zeros(3), 0.5))
    decel = (v.state.velocity - v0) / 0.01
    assert decel[:2] == pytest.approx(-c[:2] * 4.0 / 0.6, rel=0.02)
    assert v.specific_force[:2] == pytest.approx(-c[:2] * np.abs(v.state.velocity[:2]) * v.state.velocity[:2] / 0.6)


def mixed_flight(v: Vehicle) -> np.ndarray:
    """Every mode and setpoint kind, the state and rotor thrusts after each step."""
    out = []

    def run(seconds: float, sp: Setpoint | None = None) -> None:
        for _ in range(round(seconds / v.config.dt)):
            if sp is not None:
                v.offer_setpoint(sp)
            v.step()
            s = v.state
            out.append(np.concatenate((s.position, s.velocity, s.quaternion, s.omega, v.rotor_thrusts, [v.t])))

    run(0.5)
    rates = RatesThrust(np.array([0.3, -0.2, 0.1]), 0.55)
    offboard(v, rates)
    run(1.0, rates)
    run(1.0, AttitudeThrust(euler_to_quat(0.1, -0.05, 0.3), 0.5, np.zeros(3)))
    run(2.0, PositionTarget(np.array([1.0, -1.0, -12.0]), None, 0.5, None))
    run(0.2, TorqueThrust(6.0, np.array([0.01, 0.0, -0.01])))
    run(0.5, rates)
    v.set_mode(MainMode.AUTO, AutoSubMode.LAND)
    run(4.0)
    return np.array(out)


def test_defaults_fly_bit_for_bit_as_the_vehicle_without_an_inner_loop_table() -> None:
    reference = mixed_flight(vehicle(limited=True))
    explicit = InnerLoopConfig((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.5, (0.0, 0.0, 0.0), True, False)
    assert np.array_equal(mixed_flight(vehicle(explicit, limited=True)), reference)  # hover 0.5 = MPC_THR_HOVER
    loaded = load_sim_config().sim_vehicle.inner_loop  # configs/sim.toml's table
    assert np.array_equal(mixed_flight(vehicle(loaded, limited=True)), reference)
    # the comparison tells a changed loop: each effect alone moves the trajectory
    for changed in (InnerLoopConfig(rate_time_constant=(0.1, 0.1, 0.1)), InnerLoopConfig(hover_throttle=0.49),
                    InnerLoopConfig(angular_accel_max=(19.2, 19.2, 4.7)), InnerLoopConfig(angle_boost=True),
                    InnerLoopConfig(attitude_bias_deg=(0.0, 0.5, 0.0))):
        assert not np.array_equal(mixed_flight(vehicle(changed, limited=True)), reference)


def write(directory: Path, name: str, text: str) -> Path:
    path = directory / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def test_presets_carry_the_measured_figures_and_a_scenario_selects_them(tmp_path: Path) -> None:
    paper = CONFIGS / "paper_ideal.toml"
    scenario = write(tmp_path, "s.toml", f'extends = "{paper}"\n[sim_vehicle]\npreset = "ardupilot_like"\n')
    cfg = load_sim_config(str(scenario))
    inner = cfg.sim_vehicle.inner_loop
    assert cfg.sim_vehicle.preset == "ardupilot_like" and cfg.vehicle.rotor_thrust_max is None  # paper_ideal's X4
    cdeg = math.pi / 18000.0  # ATC_ACCEL_*_MAX are in cdeg/s^2
    assert inner.angular_accel_max == pytest.approx((110000 * cdeg, 110000 * cdeg, 27000 * cdeg), rel=1e-4)
    assert inner.hover_throttle == 0.365 and cfg.param_overrides["MPC_THR_HOVER"] == 0.39 and inner.angle_boost
    px4 = load_sim_config(str(write(tmp_path, "p.toml", '[sim_vehicle]\npreset = "px4_like"\n')))
    inner = px4.sim_vehicle.inner_loop
    assert inner.hover_throttle == 0.4903 and px4.param_overrides["MPC_THR_HOVER"] == 0.5
    assert inner.rate_time_constant == (0.1, 0.1, 0.1) and not any(inner.angular_accel_max)
    bias = math.degrees(rotation_angle(euler_to_quat(*np.radians(inner.attitude_bias_deg))))
    assert 1.0 <= bias <= 3.0
    # sim.toml < preset < scenario: the scenario's own values win, key by key
    mine = write(tmp_path, "m.toml", '[sim_vehicle]\npreset = "ardupilot_like"\n[sim_vehicle.inner_loop]\n'
                 'angle_boost = false\n[sim_params]\nMPC_THR_HOVER = 0.4\n')
    cfg = load_sim_config(str(mine))
    assert not cfg.sim_vehicle.inner_loop.angle_boost and cfg.sim_vehicle.inner_loop.hover_throttle == 0.365
    assert cfg.param_overrides["MPC_THR_HOVER"] == 0.4
    # tables given directly get the same layering
    data = config_from_data({"vehicle": dict(X4), "sim_vehicle": {"preset": "px4_like"}})
    assert data.sim_vehicle.inner_loop == px4.sim_vehicle.inner_loop


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"rate_time_constant": [-0.1, 0.0, 0.0]}, r"\.rate_time_constant = \[-0\.1, 0\.0, 0\.0\]: each must be in"),
        ({"rate_time_constant": [0.1, 0.1]}, r"\.rate_time_constant = \[0\.1, 0\.1\]: must be a list of 3"),
        ({"angular_accel_max": [19.2, -1.0, 4.7]}, r"\.angular_accel_max = \[19\.2, -1\.0, 4\.7\]: each must be"),
        ({"hover_throttle": 0.95}, r"\.hover_throttle = 0\.95: must be <= 0\.8"),
        ({"hover_throttle": 0.0}, r"\.hover_throttle = 0\.0: must be >= 0\.1"),
        ({"attitude_bias_deg": [20.0, 0.0, 0.0]}, r"\.attitude_bias_deg = \[20\.0, 0\.0, 0\.0\]: each must be within"),
        ({"angle_boost": 1}, r"\.angle_boost = 1: must be true or false"),
        ({"rate_tau": [0.1, 0.1, 0.1]}, r": unknown field\(s\) rate_tau"),
    ],
)
def test_inner_loop_values_are_validated_at_load(table: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match=r"^x\.toml: sim_vehicle\.inner_loop" + message):
        config_from_data({"vehicle": dict(X4), "sim_vehicle": {"inner_loop": table}}, "x.toml")


def test_bad_presets_are_refused_with_their_name(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ConfigError, match=r"sim_vehicle\.preset = 'px5_like': no such preset \(known: ardupilot_like"):
        config_from_data({"vehicle": dict(X4), "sim_vehicle": {"preset": "px5_like"}})
    with pytest.raises(ConfigError, match=r"sim_vehicle\.preset = '\.\./sim': no such preset"):
        config_from_data({"vehicle": dict(X4), "sim_vehicle": {"preset": "../sim"}})
    with pytest.raises(ConfigError, match=r"sim_vehicle\.preset = 3: must be a string"):
        config_from_data({"vehicle": dict(X4), "sim_vehicle": {"preset": 3}})
    monkeypatch.setenv("OFFBOARD_CONFIGS", str(tmp_path))  # looked up first
    write(tmp_path, "presets/airframe.toml", "[vehicle]\nmass = 2.0\n")
    with pytest.raises(ConfigError, match=r"airframe\.toml: a preset holds only \[sim_vehicle\], \[sim_params\]"):
        config_from_data({"vehicle": dict(X4), "sim_vehicle": {"preset": "airframe"}})
    write(tmp_path, "presets/bad.toml", "[sim_vehicle.inner_loop]\nhover_throttle = 2.0\n")
    with pytest.raises(ConfigError, match=r"sim_vehicle\.inner_loop\.hover_throttle = 2\.0"):
        config_from_data({"vehicle": dict(X4), "sim_vehicle": {"preset": "bad"}})


def test_shaping_restarts_from_the_measured_rate_after_the_torque_mode() -> None:
    v = vehicle(InnerLoopConfig(rate_time_constant=(0.1, 0.1, 0.1), angular_accel_max=(19.2, 19.2, 4.7)))
    offboard(v, TorqueThrust(6.0, np.array([0.08, 0.0, 0.0])))
    fly(v, 0.5, TorqueThrust(6.0, np.array([0.08, 0.0, 0.0])))  # spun up to 0.1 rad/s in roll, past the loop
    w = v.state.omega.copy()
    fly(v, v.config.dt, RatesThrust(w, 0.5))
    assert v.rate_target == pytest.approx(w, abs=1e-12)  # no jump from a stale target
