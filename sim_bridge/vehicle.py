"""The built-in X4 as a PX4-like vehicle: modes, arming, inner loops, failsafe, ground contact.

Pure logic, no sockets and no wall clock: every method takes or uses the simulation time ``self.t``,
which only :meth:`Vehicle.step` advances. The MAVLink face (``sim_bridge.mavlink_sim``) translates
messages into the calls below and the vehicle's state back into telemetry.

What it models, and how closely
--------------------------------
- **Modes** (PX4 nav states, heartbeat custom-mode encoding ``main << 16 | sub << 24``):
  AUTO.LOITER ("Hold", the boot mode), AUTO.TAKEOFF, AUTO.LAND and OFFBOARD. The sim has no RC, so
  the manual-family modes (MANUAL, ALTCTL, POSCTL, ACRO, STABILIZED) and AUTO.MISSION / AUTO.RTL are
  refused with ``TEMPORARILY_REJECTED``, which is what PX4 answers for a mode it cannot enter.
- **Arming** (MAV_CMD_COMPONENT_ARM_DISARM): refused (``TEMPORARILY_REJECTED``) in OFFBOARD without a
  live setpoint stream; disarm refused in the air unless forced (param2 = 21196), as PX4's
  "Disarming denied: not landed". Auto-disarm after landing (COM_DISARM_LAND) and when no takeoff
  follows arming (COM_DISARM_PRFLT); zero or negative disables either, as in PX4.
- **OFFBOARD**: entered only while setpoints stream (the last one younger than COM_OF_LOSS_T); left
  for the COM_OBL_RC_ACT action when the stream stops for COM_OF_LOSS_T. Actions: 0 Position,
  1 Altitude, 5 Hold -> hold position (the sim has no sticks, so Position/Altitude mode without
  stick input *is* a position hold); 3 Return -> land here (no RTL navigator); 4 Land; 6 Terminate
  and 7 Disarm -> motors off.
- **Setpoints**: body rates + normalised thrust (SET_ATTITUDE_TARGET type_mask 128), attitude +
  thrust (type_mask 7), position/velocity (SET_POSITION_TARGET_LOCAL_NED), and, built-in sim only,
  collective thrust [N] + body torque [N m] (SET_ACTUATOR_CONTROL_TARGET group 200, see
  ``mavlink_sim``) for the paper-exact mode.
- **Inner loops**: PX4's cascade shape - attitude P (MC_*_P, quaternion error, rate limits
  MC_*RATE_MAX) -> body-rate PI with gyroscopic feed-forward (SIM_RATE_*; in rad/s^2 per rad/s, scaled
  by the inertia, because the plant takes torques and not PX4's normalised actuator outputs) ->
  :meth:`X4Mixer.allocate` (rotor limits, PX4-like priorities; per step as ``allocate_floats``). The
  position loop of Hold/Takeoff/Land follows mc_pos_control (MPC_XY_P, MPC_Z_P, MPC_*_VEL_P_ACC/I_ACC,
  MPC_TILTMAX_AIR).
- **Thrust curve**: normalised thrust ``u`` in [0, 1] gives ``T = m g u / u_hover`` (linear, PX4's
  THR_MDL_FAC = 0), ``u_hover`` = MPC_THR_HOVER unless the inner-loop model sets a true hover throttle
  that differs from it. Above what the rotors can give, the mixer saturates.
- **Inner-loop model** (``[sim_vehicle.inner_loop]``, :class:`InnerLoopConfig`; every effect off by default,
  and then the vehicle flies bit for bit as without it): the rate target's first-order response and
  angular-acceleration limit (ArduPilot's ``input_shaping_ang_vel``), the true hover throttle, a fixed
  attitude-estimate error, angle boost (ArduPilot's ATC_ANGLE_BOOST). Drag is the plant's (72) per axis,
  ``[perturbations] drag_coefficients``. Presets in ``configs/presets/`` (``[sim_vehicle] preset``).
- **Ground**: the plane ``z = ground_z`` (NED). On it the vehicle rests level (yaw kept) until the
  thrust lifts it; it touches down when it reaches it descending. Landed state for
  EXTENDED_SYS_STATE is derived from that and the mode.
- **Battery**: PX4 SITL's model - drains linearly over SIM_BAT_DRAIN s while armed, down to
  SIM_BAT_MIN_PCT.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from offboard.core.config import ConfigError, Fields
from offboard.core.geometry import euler_to_quat, quat_conjugate, quat_multiply, quat_to_rot, rot_to_quat
from offboard.core.vehicle import Perturbations, PlantState, VehicleParams
from sim_bridge.plant import E3, X4Plant

# -- PX4 custom modes (px4_custom_mode.h) ---------------------------------------------------------


class MainMode(IntEnum):
    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7
    RATTITUDE = 8


class AutoSubMode(IntEnum):
    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6
    RTGS = 7
    FOLLOW_TARGET = 8
    PRECLAND = 9


class Mode(IntEnum):
    """The nav states the sim implements."""

    HOLD = 0  # AUTO.LOITER
    TAKEOFF = 1  # AUTO.TAKEOFF
    LAND = 2  # AUTO.LAND
    OFFBOARD = 3

    @property
    def main_sub(self) -> tuple[int, int]:
        return _MAIN_SUB[self]

    @property
    def custom_mode(self) -> int:
        return _CUSTOM_MODE[self]  # main << 16 | sub << 24 (read every step: looked up, not computed)


_MAIN_SUB: dict[Mode, tuple[int, int]] = {
    Mode.HOLD: (MainMode.AUTO, AutoSubMode.LOITER),
    Mode.TAKEOFF: (MainMode.AUTO, AutoSubMode.TAKEOFF),
    Mode.LAND: (MainMode.AUTO, AutoSubMode.LAND),
    Mode.OFFBOARD: (MainMode.OFFBOARD, 0),
}
_CUSTOM_MODE = {mode: (int(main) << 16) | (int(sub) << 24) for mode, (main, sub) in _MAIN_SUB.items()}


def decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 custom mode word."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def mode_from_px4(main: int, sub: int) -> Mode | None:
    """The sim mode for a PX4 (main, sub) pair, or None when the sim does not implement it."""
    if main == MainMode.OFFBOARD:
        return Mode.OFFBOARD
    if main == MainMode.AUTO:
        auto: dict[int, Mode] = {AutoSubMode.LOITER: Mode.HOLD, AutoSubMode.TAKEOFF: Mode.TAKEOFF,
                                 AutoSubMode.LAND: Mode.LAND}
        return auto.get(sub)
    return None


class Result(IntEnum):
    """MAV_RESULT values."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


class LandedState(IntEnum):
    """MAV_LANDED_STATE values."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2 that forces (PX4 Commander)

# -- parameters -----------------------------------------------------------------------------------

REAL32, INT32 = 9, 6  # MAV_PARAM_TYPE


@dataclass(frozen=True)
class ParamSpec:
    name: str
    kind: int  # REAL32 or INT32
    default: float
    lo: float
    hi: float
    doc: str


PARAM_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("MPC_THR_HOVER", REAL32, 0.5, 0.1, 0.8, "normalised thrust that hovers (thrust curve)"),
    ParamSpec("COM_OF_LOSS_T", REAL32, 1.0, 0.0, 60.0, "offboard loss timeout, s"),
    ParamSpec("COM_OBL_RC_ACT", INT32, 0, 0, 7, "offboard loss action (0 pos..7 disarm)"),
    ParamSpec("COM_DISARM_LAND", REAL32, 2.0, -1.0, 20.0, "auto-disarm after landing, s (<= 0 off)"),
    ParamSpec("COM_DISARM_PRFLT", REAL32, 10.0, -1.0, 20.0, "auto-disarm without takeoff, s (<= 0 off)"),
    ParamSpec("MIS_TAKEOFF_ALT", REAL32, 2.5, 0.0, 80.0, "takeoff altitude above home, m"),
    ParamSpec("MPC_TKO_SPEED", REAL32, 1.5, 0.1, 5.0, "takeoff climb rate, m/s"),
    ParamSpec("MPC_LAND_SPEED", REAL32, 0.7, 0.1, 5.0, "landing descent rate, m/s"),
    ParamSpec("MPC_XY_P", REAL32, 0.95, 0.0, 2.0, "horizontal position gain, 1/s"),
    ParamSpec("MPC_Z_P", REAL32, 1.0, 0.1, 1.5, "vertical position gain, 1/s"),
    ParamSpec("MPC_XY_VEL_P_ACC", REAL32, 1.8, 1.2, 5.0, "horizontal velocity P, 1/s"),
    ParamSpec("MPC_XY_VEL_I_ACC", REAL32, 0.4, 0.0, 60.0, "horizontal velocity I, 1/s^2"),
    ParamSpec("MPC_Z_VEL_P_ACC", REAL32, 4.0, 2.0, 15.0, "vertical velocity P, 1/s"),
    ParamSpec("MPC_Z_VEL_I_ACC", REAL32, 2.0, 0.2, 3.0, "vertical velocity I, 1/s^2"),
    ParamSpec("MPC_XY_VEL_MAX", REAL32, 12.0, 0.0, 20.0, "horizontal speed limit, m/s"),
    ParamSpec("MPC_Z_VEL_MAX_UP", REAL32, 3.0, 0.5, 8.0, "climb rate limit, m/s"),
    ParamSpec("MPC_Z_VEL_MAX_DN", REAL32, 1.5, 0.5, 4.0, "descent rate limit, m/s"),
    ParamSpec("MPC_TILTMAX_AIR", REAL32, 45.0, 20.0, 89.0, "tilt limit of the position loop, deg"),
    ParamSpec("MC_ROLL_P", REAL32, 6.5, 0.0, 12.0, "roll attitude gain, 1/s"),
    ParamSpec("MC_PITCH_P", REAL32, 6.5, 0.0, 12.0, "pitch attitude gain, 1/s"),
    ParamSpec("MC_YAW_P", REAL32, 2.8, 0.0, 5.0, "yaw attitude gain, 1/s"),
    ParamSpec("MC_ROLLRATE_MAX", REAL32, 220.0, 0.0, 1800.0, "roll rate limit of the attitude loop, deg/s"),
    ParamSpec("MC_PITCHRATE_MAX", REAL32, 220.0, 0.0, 1800.0, "pitch rate limit of the attitude loop, deg/s"),
    ParamSpec("MC_YAWRATE_MAX", REAL32, 200.0, 0.0, 1800.0, "yaw rate limit of the attitude loop, deg/s"),
    ParamSpec("SIM_RATE_RP_P", REAL32, 20.0, 0.0, 500.0, "sim rate loop roll/pitch P, rad/s^2 per rad/s"),
    ParamSpec("SIM_RATE_RP_I", REAL32, 5.0, 0.0, 500.0, "sim rate loop roll/pitch I, rad/s^2 per rad"),
    ParamSpec("SIM_RATE_Y_P", REAL32, 5.0, 0.0, 500.0, "sim rate loop yaw P, rad/s^2 per rad/s"),
    ParamSpec("SIM_RATE_Y_I", REAL32, 1.0, 0.0, 500.0, "sim rate loop yaw I, rad/s^2 per rad"),
    ParamSpec("SIM_BAT_DRAIN", REAL32, 60.0, 1.0, 86400.0, "battery drain time 100% -> 0% while armed, s"),
    ParamSpec("SIM_BAT_MIN_PCT", REAL32, 50.0, 0.0, 100.0, "battery stops draining here, %"),
)
PARAM_BY_NAME = {p.name: p for p in PARAM_SPECS}
FAILSAFE_PARAMS = ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "COM_DISARM_LAND", "COM_DISARM_PRFLT")


class ParamTable:
    """The vehicle's MAVLink parameters, in PX4's names, with range checks."""

    def __init__(self, overrides: dict[str, float] | None = None) -> None:
        self.values: dict[str, float] = {p.name: float(p.default) for p in PARAM_SPECS}
        for name, value in (overrides or {}).items():
            if not self.set(name, value):
                spec = PARAM_BY_NAME.get(name)
                rng = f"[{spec.lo}, {spec.hi}]" if spec else "unknown parameter"
                raise ConfigError(f"parameter {name} = {value!r}: {rng}")

    def __getitem__(self, name: str) -> float:
        return self.values[name]

    def names(self) -> list[str]:
        return [p.name for p in PARAM_SPECS]

    def set(self, name: str, value: float) -> bool:
        """Set a parameter; False (and no change) for an unknown name or an out-of-range value."""
        spec = PARAM_BY_NAME.get(name)
        if spec is None or not math.isfinite(value):
            return False
        if spec.kind == INT32:
            if value != round(value):
                return False
            value = float(round(value))
        if not spec.lo <= value <= spec.hi:
            return False
        self.values[name] = float(value)
        return True


def read_param_overrides(f: Fields, names: tuple[str, ...] | None = None) -> dict[str, float]:
    """A ``[sim_params]``/``[sim_failsafe]`` table: PX4 names -> values, each range-checked; unknown refused."""
    out: dict[str, float] = {}
    for spec in PARAM_SPECS:
        if names is not None and spec.name not in names:
            continue
        if f.has(spec.name):
            if spec.kind == INT32:
                out[spec.name] = float(f.int(spec.name, ge=int(spec.lo), le=int(spec.hi)))
            else:
                out[spec.name] = f.float(spec.name, ge=spec.lo, le=spec.hi)
    f.done()
    return out


# -- configuration of the sim vehicle ------------------------------------------------------------


def _axes(f: Fields, key: str, default: float, *, hi: float) -> tuple[float, float, float]:
    """A roll/pitch/yaw triple of ``key``, each in [0, hi]."""
    v = f.vector(key, 3, [default] * 3)
    if np.any(v < 0.0) or np.any(v > hi):
        raise f.error(key, v.tolist(), f"each must be in [0, {hi}]")
    return float(v[0]), float(v[1]), float(v[2])


@dataclass(frozen=True)
class InnerLoopConfig:
    """``[sim_vehicle.inner_loop]``: how the inner loop differs from the ideal one (docs/sim.md, "Inner-loop model").

    The defaults switch every effect off: the vehicle then flies bit for bit as it does without this table."""

    rate_time_constant: tuple[float, float, float] = (0.0, 0.0, 0.0)  # s, roll/pitch/yaw; 0 = the rate PI alone
    angular_accel_max: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rad/s^2, roll/pitch/yaw; 0 = no limit
    hover_throttle: float | None = None  # the true hover throttle; None = MPC_THR_HOVER's value (exact)
    attitude_bias_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # roll/pitch/yaw of the estimate in body axes
    bias_in_attitude_loop: bool = True  # the vehicle's own attitude loop flies the biased estimate
    angle_boost: bool = False  # offboard thrust scaled by 1 / cos(tilt) (ArduPilot ATC_ANGLE_BOOST)

    @property
    def shapes_rates(self) -> bool:
        return any(self.rate_time_constant) or any(self.angular_accel_max)

    @property
    def biased(self) -> bool:
        return any(self.attitude_bias_deg)

    @classmethod
    def from_fields(cls, f: Fields) -> InnerLoopConfig:
        tau = _axes(f, "rate_time_constant", 0.0, hi=2.0)
        acc = _axes(f, "angular_accel_max", 0.0, hi=1.0e4)
        hover = f.optional_float("hover_throttle", ge=0.1, le=0.8)  # MPC_THR_HOVER's range
        b = f.vector("attitude_bias_deg", 3, [0.0, 0.0, 0.0])
        if np.any(np.abs(b) > 10.0):
            raise f.error("attitude_bias_deg", b.tolist(), "each must be within +-10 deg (a small estimate error)")
        out = cls(tau, acc, hover, (float(b[0]), float(b[1]), float(b[2])),
                  f.bool("bias_in_attitude_loop", True), f.bool("angle_boost", False))
        f.done()
        return out


@dataclass(frozen=True)
class SimVehicleConfig:
    """``[sim_vehicle]``: the sim-only parts (integration step, start, home, sensor noise)."""

    dt: float = 0.002  # physics and inner-loop step, s
    start: str = "auto"  # "ground" | "airborne" (armed, holding at the start pose) | "auto" (airborne if above ground)
    initial_position: tuple[float, float, float] = (0.0, 0.0, 0.0)  # NED, m (z clamped to the ground)
    initial_yaw_deg: float = 0.0
    ground_z: float = 0.0  # NED down coordinate of the ground plane, m
    home_lat_deg: float = 47.397742  # PX4 SITL's default home
    home_lon_deg: float = 8.545594
    home_alt_m: float = 488.0  # AMSL of the ground plane
    gyro_noise: float = 0.0  # white noise std per sample, rad/s
    accel_noise: float = 0.0  # m/s^2
    sensors: str = "ideal"  # telemetry: "ideal" (true state + the noise above) or "model" (sim_bridge.sensors)
    preset: str = ""  # configs/presets/<preset>.toml, merged under the scenario (sim_bridge.simconfig); "" = none
    inner_loop: InnerLoopConfig = field(default_factory=InnerLoopConfig)

    @classmethod
    def from_fields(cls, f: Fields) -> SimVehicleConfig:
        dt = f.float("dt", 0.002, gt=0.0, le=0.05)
        start = f.str("start", "auto", choices=("auto", "ground", "airborne"))
        pos = f.vector("initial_position", 3, [0.0, 0.0, 0.0])
        yaw = f.float("initial_yaw_deg", 0.0)
        ground_z = f.float("ground_z", 0.0)
        lat = f.float("home_lat_deg", 47.397742, ge=-89.0, le=89.0)
        lon = f.float("home_lon_deg", 8.545594, ge=-180.0, le=180.0)
        alt = f.float("home_alt_m", 488.0)
        gyro = f.float("gyro_noise", 0.0, ge=0.0)
        accel = f.float("accel_noise", 0.0, ge=0.0)
        sensors = f.str("sensors", "ideal", choices=("ideal", "model"))
        preset = f.str("preset", "")
        inner = InnerLoopConfig.from_fields(f.section("inner_loop", {}))
        f.done()
        xyz = (float(pos[0]), float(pos[1]), float(pos[2]))
        return cls(dt, start, xyz, yaw, ground_z, lat, lon, alt, gyro, accel, sensors, preset, inner)


# -- setpoints ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RatesThrust:
    rates: np.ndarray  # body FRD, rad/s
    thrust: float  # normalised [0, 1]


@dataclass(frozen=True)
class AttitudeThrust:
    quaternion: np.ndarray  # (w, x, y, z) body -> NED
    thrust: float  # normalised [0, 1]
    rates_ff: np.ndarray  # body rates feed-forward, rad/s


@dataclass(frozen=True)
class TorqueThrust:
    """Built-in-sim only: collective thrust [N] and body torque [N m], straight to the allocator."""

    thrust: float
    torque: np.ndarray


@dataclass(frozen=True)
class PositionTarget:
    position: np.ndarray | None  # NED, m (None: not controlled)
    velocity: np.ndarray | None  # NED, m/s (feed-forward with a position, else the target)
    yaw: float | None  # rad
    yaw_rate: float | None  # rad/s


Setpoint = RatesThrust | AttitudeThrust | TorqueThrust | PositionTarget


# -- the vehicle ------------------------------------------------------------------------------------


@dataclass
class Imu:
    accel: np.ndarray  # specific force, body FRD, m/s^2
    gyro: np.ndarray  # body FRD, rad/s


@dataclass
class _PosCtl:
    integ: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])


class Vehicle:
    """A PX4-like quadrotor around :class:`X4Plant`. Time only moves in :meth:`step`."""

    def __init__(
        self,
        params: VehicleParams,
        perturbations: Perturbations | None = None,
        config: SimVehicleConfig | None = None,
        param_overrides: dict[str, float] | None = None,
        initial_state: PlantState | None = None,
        seed: int = 0,
    ) -> None:
        self.vp = params
        self.config = config or SimVehicleConfig()
        self.plant = X4Plant(params, perturbations or Perturbations())
        self.mixer = self.plant.mixer
        self.params = ParamTable(param_overrides)
        self.rng = np.random.default_rng(seed)
        self.t = 0.0
        self.statustext: deque[tuple[int, str]] = deque(maxlen=64)  # (MAV_SEVERITY, text) for the link
        c = self.config
        if initial_state is None:
            q0 = euler_to_quat(0.0, 0.0, math.radians(c.initial_yaw_deg))
            initial_state = PlantState(np.array(c.initial_position, float), np.zeros(3), q0, np.zeros(3), 0.0)
        self.state = initial_state.copy()
        self.state.time = 0.0
        self.on_ground = False
        self.armed = False
        self.mode = Mode.HOLD
        self.failsafe = False  # an offboard-loss action is in force
        self.terminated = False
        self.setpoint: Setpoint | None = None
        self.last_setpoint_t: float | None = None  # sim time of the last offboard setpoint
        self.setpoint_count = 0
        self.refused_setpoints = 0  # non-finite (offer_setpoint)
        self.limited_setpoints = 0  # beyond the vehicle's limits, limited to them
        self.arm_time = 0.0
        self.have_taken_off = False
        self.ground_since: float | None = None
        self.battery = 1.0
        self._rotor_thrusts: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
        self.thrust = 0.0  # achieved collective thrust, N
        self._torque: tuple[float, ...] = (0.0, 0.0, 0.0)
        self.saturated = False
        self._rate_integ = [0.0, 0.0, 0.0]
        inner = self._inner = c.inner_loop
        self._shapes_rates = inner.shapes_rates  # (read every step: looked up once)
        self._rate_target: list[float] = [0.0, 0.0, 0.0]  # the body rate the rate PI tracked in the last step
        self._rate_target_step = -1  # the physics step it belongs to (shaping continues from the step before only)
        self._steps = 0  # physics steps taken
        b = inner.attitude_bias_deg
        self._q_bias = euler_to_quat(*(math.radians(x) for x in b)) if inner.biased else None
        self._pos = _PosCtl()
        self._hold_pos = self.state.position.copy()
        self._hold_yaw = self._loop_yaw
        self._takeoff_z = 0.0
        self._takeoff_climb = False
        self._specific_force = np.zeros(3)
        above = self.state.position[2] < c.ground_z
        if c.start in ("airborne", "auto") and above:
            self.armed = True
            self.have_taken_off = True
            self._enter_hold()
        else:
            self.state.position[2] = min(self.state.position[2], c.ground_z)
            if self.state.position[2] >= c.ground_z - 1e-9:
                self._touch_down()
        self._specific_force = self._measured_specific_force()
        self._draw_imu_noise()

    # -- derived quantities -------------------------------------------------------------------
    @property
    def yaw(self) -> float:
        r = self.state.rotation
        return math.atan2(r[1, 0], r[0, 0])

    @property
    def reported_quaternion(self) -> np.ndarray:
        """The attitude the vehicle reports (ATTITUDE, ATTITUDE_QUATERNION, ODOMETRY): its estimate, the truth
        rotated by the inner-loop model's fixed bias in body axes, ``q_est = q (x) q_bias``; the truth itself
        without a bias (the same array, not a copy)."""
        if self._q_bias is None:
            return self.state.quaternion
        return quat_multiply(self.state.quaternion, self._q_bias)

    @property
    def _loop_quaternion(self) -> np.ndarray:
        """The attitude the vehicle's own loops fly (attitude P, angle boost, the yaw it holds)."""
        return self.reported_quaternion if self._inner.bias_in_attitude_loop else self.state.quaternion

    @property
    def _loop_yaw(self) -> float:
        if self._q_bias is None or not self._inner.bias_in_attitude_loop:
            return self.yaw
        r = quat_to_rot(self._loop_quaternion)
        return math.atan2(r[1, 0], r[0, 0])

    @property
    def rate_target(self) -> np.ndarray:
        """The body rate (FRD, rad/s) the rate PI tracked in the last step: the rate setpoint, shaped by the
        inner-loop model's time constant and angular-acceleration limit when it has them."""
        return np.array(self._rate_target)

    @property
    def rotor_thrusts(self) -> np.ndarray:
        """The rotor thrusts of the last step, N, order (fr, fl, rr, rl)."""
        return np.array(self._rotor_thrusts)

    @property
    def torque(self) -> np.ndarray:
        """The achieved body torque of the last step, N m."""
        return np.array(self._torque)

    @property
    def hover_thrust_n(self) -> float:
        return self.vp.mass * self.vp.gravity

    def thrust_from_normalised(self, u: float) -> float:
        """The thrust curve: ``T = m g u / u_hover`` for ``u`` clipped to [0, 1]. ``u_hover`` is the true hover
        throttle: the inner-loop model's ``hover_throttle`` if set, else MPC_THR_HOVER (which the vehicle reports
        and its own position loop uses either way)."""
        hover = self._inner.hover_throttle
        if hover is None:
            hover = self.params.values["MPC_THR_HOVER"]
        return self.hover_thrust_n * min(max(u, 0.0), 1.0) / hover

    def _boosted(self, u: float) -> float:
        """Angle boost (ArduPilot ATC_ANGLE_BOOST, ``AC_AttitudeControl_Multi::get_throttle_boosted``): ``u`` times
        ``min(max(10 cos t, 0), 1) / min(max(cos t, 0.1), 1)`` for the estimated tilt ``t``, so that the vertical
        thrust is the commanded one up to 84 deg (faded out towards 90); ``u`` itself when boost is off."""
        if not self._inner.angle_boost:
            return u
        _, qx, qy, _ = self._loop_quaternion.tolist()
        c = 1.0 - 2.0 * (qx * qx + qy * qy)  # R33 = cos(tilt)
        return u * min(max(10.0 * c, 0.0), 1.0) / min(max(c, 0.1), 1.0)

    @property
    def full_thrust_n(self) -> float:
        return self.thrust_from_normalised(1.0)

    def offboard_available(self) -> bool:
        last = self.last_setpoint_t
        return last is not None and self.t - last <= self.params.values["COM_OF_LOSS_T"]

    @property
    def landed_state(self) -> LandedState:
        if self.on_ground:
            return LandedState.ON_GROUND
        if self.armed and self.mode == Mode.TAKEOFF:
            return LandedState.TAKEOFF
        if self.armed and self.mode == Mode.LAND:
            return LandedState.LANDING
        return LandedState.IN_AIR

    def imu(self) -> Imu:
        """The IMU sample of the current step: true specific force and body rate plus white noise.

        The noise is drawn once per physics step from the seeded generator (so the sequence depends
        on the seed and the sim time only, not on how often telemetry asks)."""
        return Imu(self._specific_force + self._accel_noise, self.state.omega + self._gyro_noise)

    @property
    def specific_force(self) -> np.ndarray:
        """True specific force (body FRD, m/s^2), no noise."""
        return self._specific_force.copy()

    def _draw_imu_noise(self) -> None:
        c = self.config
        self._accel_noise = self.rng.normal(0.0, c.accel_noise, 3) if c.accel_noise > 0.0 else _ZERO3
        self._gyro_noise = self.rng.normal(0.0, c.gyro_noise, 3) if c.gyro_noise > 0.0 else _ZERO3

    def _say(self, severity: int, text: str) -> None:
        self.statustext.append((severity, text))

    # -- commands -----------------------------------------------------------------------------------
    def arm(self, arm: bool, force: bool = False) -> Result:
        if arm:
            if self.armed:
                return Result.ACCEPTED
            if not force:
                if not self.on_ground:
                    self._say(2, "Arming denied: not landed")
                    return Result.TEMPORARILY_REJECTED
                if self.mode == Mode.OFFBOARD and not self.offboard_available():
                    self._say(2, "Arming denied: offboard signal lost")
                    return Result.TEMPORARILY_REJECTED
                if self.mode == Mode.LAND:
                    self._say(2, "Arming denied: land mode")
                    return Result.TEMPORARILY_REJECTED
            self.armed = True
            self.terminated = False
            self.arm_time = self.t
            self.have_taken_off = not self.on_ground
            self.failsafe = False
            self._reset_integrators()
            if self.mode == Mode.HOLD:
                self._enter_hold()
            elif self.mode == Mode.TAKEOFF:
                self._enter_takeoff(None)
            self._say(6, "Armed by external command")
            return Result.ACCEPTED
        if not self.armed:
            return Result.ACCEPTED
        if not force and not self.on_ground:
            self._say(2, "Disarming denied: not landed")
            return Result.TEMPORARILY_REJECTED
        self._disarm("external command")
        return Result.ACCEPTED

    def _disarm(self, why: str) -> None:
        self.armed = False
        self.have_taken_off = False
        self._reset_integrators()
        self._say(6, f"Disarmed by {why}")

    def set_mode(self, main: int, sub: int) -> Result:
        mode = mode_from_px4(main, sub)
        if mode is None:
            self._say(2, f"Switching to mode {main}.{sub} is not possible (no RC / not implemented)")
            return Result.TEMPORARILY_REJECTED
        return self._request_mode(mode)

    def _request_mode(self, mode: Mode, takeoff_alt: float | None = None) -> Result:
        if mode == Mode.OFFBOARD:
            if not self.offboard_available():
                self._say(2, "Switching to Offboard is currently not possible")
                return Result.TEMPORARILY_REJECTED
            self.mode = Mode.OFFBOARD
            self.failsafe = False
            return Result.ACCEPTED
        self.failsafe = False
        if mode == Mode.HOLD:
            self.mode = Mode.HOLD
            self._enter_hold()
        elif mode == Mode.TAKEOFF:
            self.mode = Mode.TAKEOFF
            self._enter_takeoff(takeoff_alt)
        elif mode == Mode.LAND:
            self.mode = Mode.LAND
            self._enter_land()
        return Result.ACCEPTED

    def takeoff(self, altitude_amsl: float = math.nan) -> Result:
        """MAV_CMD_NAV_TAKEOFF: param7 AMSL; NaN uses MIS_TAKEOFF_ALT above home."""
        alt = None
        if math.isfinite(altitude_amsl):
            alt = altitude_amsl - self.config.home_alt_m
        return self._request_mode(Mode.TAKEOFF, alt)

    def land(self) -> Result:
        return self._request_mode(Mode.LAND)

    def offer_setpoint(self, setpoint: Setpoint) -> None:
        """An offboard setpoint arrived (at the current sim time). One with a non-finite value is refused
        (``refused_setpoints``); one beyond what the vehicle can fly is limited to it (``limited_setpoints``), so no
        input, however absurd, can drive the physics out of range: see :meth:`_within_limits`."""
        limited = self._within_limits(setpoint)
        if limited is None:
            self.refused_setpoints += 1
            return
        if limited is not setpoint:
            self.limited_setpoints += 1
        self.setpoint = limited
        self.last_setpoint_t = self.t
        self.setpoint_count += 1

    def _within_limits(self, sp: Setpoint) -> Setpoint | None:
        """``sp`` as the flight controller takes it: body rates within MC_*RATE_MAX, normalised thrust within
        [0, 1], attitude quaternions normalised, torque and thrust (N, N m) within what four rotors at their
        limit (else at the vehicle's full thrust each) can give; None if a value is not finite. Returns ``sp``
        itself when nothing had to change."""
        values = [v for v in vars(sp).values() if v is not None]
        if not all(np.all(np.isfinite(v)) for v in values):
            return None
        p = self.params
        rate_max = np.radians([p["MC_ROLLRATE_MAX"], p["MC_PITCHRATE_MAX"], p["MC_YAWRATE_MAX"]])
        if isinstance(sp, RatesThrust):
            out: Setpoint = RatesThrust(np.clip(sp.rates, -rate_max, rate_max), min(max(sp.thrust, 0.0), 1.0))
        elif isinstance(sp, AttitudeThrust):
            n = float(np.linalg.norm(sp.quaternion))
            if n < 0.5:
                return None
            q = sp.quaternion if abs(n - 1.0) < 1e-9 else sp.quaternion / n
            out = AttitudeThrust(q, min(max(sp.thrust, 0.0), 1.0),
                                 np.clip(sp.rates_ff, -rate_max, rate_max))
        elif isinstance(sp, TorqueThrust):
            rotor = self.full_thrust_n if self.vp.rotor_thrust_max is None else self.vp.rotor_thrust_max
            torque_max = np.abs(self.mixer.m[1:]).sum(axis=1) * rotor
            thrust = min(max(sp.thrust, -4.0 * rotor), 4.0 * rotor)
            out = TorqueThrust(thrust, np.clip(sp.torque, -torque_max, torque_max))
        else:
            return sp
        unchanged = all(np.array_equal(a, b) for a, b in zip(vars(sp).values(), vars(out).values(), strict=True))
        return sp if unchanged else out

    # -- mode entry -----------------------------------------------------------------------------------
    def _enter_hold(self) -> None:
        self._hold_pos = self.state.position.copy()
        self._hold_yaw = self._loop_yaw
        self._pos.integ = [0.0, 0.0, 0.0]

    def _enter_takeoff(self, alt_above_home: float | None) -> None:
        minimum = self.params["MIS_TAKEOFF_ALT"]
        if alt_above_home is None:
            alt_above_home = minimum
        elif alt_above_home < minimum:  # PX4 navigator: raised to home + MIS_TAKEOFF_ALT
            if alt_above_home < minimum - 0.1:
                self._say(2, f"Using minimum takeoff altitude: {minimum:.2f} m")
            alt_above_home = minimum
        self._hold_pos = self.state.position.copy()
        self._hold_yaw = self._loop_yaw
        self._takeoff_z = self.config.ground_z - alt_above_home
        self._takeoff_climb = self.state.position[2] > self._takeoff_z + 0.1  # else: already higher
        self._pos.integ = [0.0, 0.0, 0.0]

    def _enter_land(self) -> None:
        self._hold_pos = self.state.position.copy()
        self._hold_yaw = self._loop_yaw
        self._pos.integ = [0.0, 0.0, 0.0]

    def _reset_integrators(self) -> None:
        self._rate_integ = [0.0, 0.0, 0.0]
        self._pos.integ = [0.0, 0.0, 0.0]
        self._rate_target_step = -1

    # -- supervision (failsafe, auto-disarm) ---------------------------------------------------------
    def _supervise(self) -> None:
        if not self.armed:
            return
        p = self.params
        if self.mode == Mode.OFFBOARD and not self.offboard_available():
            action = int(p["COM_OBL_RC_ACT"])
            self.failsafe = True
            self._say(2, f"Failsafe activated: no offboard (action {action})")
            if action in (0, 1, 2, 5):
                self.mode = Mode.HOLD
                self._enter_hold()
            elif action in (3, 4):
                self.mode = Mode.LAND
                self._enter_land()
            else:
                self.mode = Mode.HOLD
                self.terminated = action == 6
                self._disarm("failsafe")
                return
        if self.mode == Mode.TAKEOFF and not self.on_ground:
            if self.state.position[2] <= self._takeoff_z + 0.1:
                self.mode = Mode.HOLD
                self._enter_hold()
                if self._takeoff_climb:
                    self._hold_pos[2] = self._takeoff_z  # settle at the takeoff altitude
                else:
                    self._say(4, "Already higher than takeoff altitude")
        if self.on_ground and self.ground_since is not None:
            t_land, t_pre = p["COM_DISARM_LAND"], p["COM_DISARM_PRFLT"]
            grounded = self.t - self.ground_since
            if self.have_taken_off and t_land > 0.0 and grounded >= t_land - 1e-9:
                self._disarm("landing")
            elif not self.have_taken_off and t_pre > 0.0 and self.t - self.arm_time >= t_pre - 1e-9:
                if self.mode != Mode.TAKEOFF:
                    self._disarm("auto preflight disarming")

    # -- controllers ------------------------------------------------------------------------------------
    def _shape_rates(self, rates_sp: list[float], dt: float) -> tuple[list[float], list[float]]:
        """The inner-loop model's rate target, per axis as ArduPilot's ``input_shaping_ang_vel``: the target moves
        towards the setpoint as a first-order lag of time constant ``tau`` (exact over the step: by
        ``(1 - exp(-dt / tau))`` of the gap; the whole gap when ``tau`` = 0), that move limited to ``a_max dt``
        (ATC_ACCEL_*_MAX; no limit when 0). Returns (the target at the start of this step, its slope over the
        step). The target starts from the measured rate when the rate loop did not run in the step before."""
        inner = self._inner
        if self._rate_target_step != self._steps - 1:
            self._rate_target = self.state.omega.tolist()
        start = list(self._rate_target)
        slope = []
        for i in range(3):
            gap = rates_sp[i] - start[i]
            tau, a_max = inner.rate_time_constant[i], inner.angular_accel_max[i]
            move = -gap * math.expm1(-dt / tau) if tau > 0.0 else gap
            if a_max > 0.0:
                move = min(max(move, -a_max * dt), a_max * dt)
            slope.append(move / dt)
        self._rate_target = [start[i] + slope[i] * dt for i in range(3)]
        return start, slope

    def _rate_control(self, rates_sp: np.ndarray, dt: float) -> tuple[float, float, float]:
        """Rate PI with gyroscopic feed-forward: ``I (kp e + ki int e) + w x I w`` (scalar arithmetic on
        purpose: this runs every physics step, numpy on 3-vectors is several times slower). With the inner-loop
        model's rate shaping, ``e`` is the error to the shaped target and ``I`` times the target's slope is fed
        forward, so that the body rate follows the target (first order, limited slope) exactly on the model."""
        p = self.params.values
        kp_rp, kp_y = p["SIM_RATE_RP_P"], p["SIM_RATE_Y_P"]
        ki_rp, ki_y = p["SIM_RATE_RP_I"], p["SIM_RATE_Y_I"]
        w1, w2, w3 = self.state.omega.tolist()
        shaped = self._shapes_rates
        if shaped:
            (s1, s2, s3), (a1, a2, a3) = self._shape_rates(rates_sp.tolist(), dt)
        else:
            self._rate_target = rates_sp.tolist()
            s1, s2, s3 = self._rate_target
        self._rate_target_step = self._steps
        e1, e2, e3 = s1 - w1, s2 - w2, s3 - w3
        i1, i2, i3 = self._rate_integ
        if not self.on_ground and not self.saturated:
            i1 = min(max(i1 + e1 * dt, -0.5), 0.5)
            i2 = min(max(i2 + e2 * dt, -0.5), 0.5)
            i3 = min(max(i3 + e3 * dt, -0.5), 0.5)
            self._rate_integ = [i1, i2, i3]
        ix, iy, iz = np.diag(self.plant.params.inertia).tolist()  # diagonal (the plant refuses any other)
        g1, g2, g3 = (
            ix * (kp_rp * e1 + ki_rp * i1) + (w2 * (iz * w3) - w3 * (iy * w2)),
            iy * (kp_rp * e2 + ki_rp * i2) + (w3 * (ix * w1) - w1 * (iz * w3)),
            iz * (kp_y * e3 + ki_y * i3) + (w1 * (iy * w2) - w2 * (ix * w1)),
        )
        if shaped:
            return g1 + ix * a1, g2 + iy * a2, g3 + iz * a3
        return g1, g2, g3

    def _attitude_control(self, q_sp: np.ndarray, rates_ff: np.ndarray) -> np.ndarray:
        p = self.params
        qe = quat_multiply(quat_conjugate(self._loop_quaternion), q_sp)
        if qe[0] < 0.0:
            qe = -qe
        k = np.array([p["MC_ROLL_P"], p["MC_PITCH_P"], p["MC_YAW_P"]])
        rates = 2.0 * k * qe[1:] + rates_ff
        lim = np.radians([p["MC_ROLLRATE_MAX"], p["MC_PITCHRATE_MAX"], p["MC_YAWRATE_MAX"]])
        return np.minimum(np.maximum(rates, -lim), lim)

    def _position_control(
        self, pos_sp: np.ndarray | None, vel_sp: np.ndarray | None, yaw_sp: float, dt: float
    ) -> tuple[np.ndarray, float]:
        """mc_pos_control's shape: P on position, PI on velocity -> attitude and normalised thrust.

        Scalar arithmetic on purpose (this runs every physics step; numpy on 3-vectors is slower)."""
        p = self.params.values
        pos = self.state.position.tolist()
        vel = self.state.velocity_ned.tolist()
        v_sp = [0.0, 0.0, 0.0]
        if vel_sp is not None:
            v_sp = [float(x) if math.isfinite(x) else 0.0 for x in vel_sp]
        if pos_sp is not None:
            kpos = (p["MPC_XY_P"], p["MPC_XY_P"], p["MPC_Z_P"])
            for i in range(3):
                if math.isfinite(pos_sp[i]):
                    v_sp[i] += kpos[i] * (float(pos_sp[i]) - pos[i])
        vxy = math.hypot(v_sp[0], v_sp[1])
        if vxy > p["MPC_XY_VEL_MAX"]:
            scale = p["MPC_XY_VEL_MAX"] / vxy
            v_sp[0] *= scale
            v_sp[1] *= scale
        v_sp[2] = min(max(v_sp[2], -p["MPC_Z_VEL_MAX_UP"]), p["MPC_Z_VEL_MAX_DN"])
        kp = (p["MPC_XY_VEL_P_ACC"], p["MPC_XY_VEL_P_ACC"], p["MPC_Z_VEL_P_ACC"])
        ki = (p["MPC_XY_VEL_I_ACC"], p["MPC_XY_VEL_I_ACC"], p["MPC_Z_VEL_I_ACC"])
        err = [v_sp[i] - vel[i] for i in range(3)]
        integ = self._pos.integ
        if not self.on_ground:
            integ = [min(max(integ[i] + err[i] * dt, -5.0), 5.0) for i in range(3)]
            self._pos.integ = integ
        acc = [kp[i] * err[i] + ki[i] * integ[i] for i in range(3)]
        m, g = self.vp.mass, self.vp.gravity
        # m a = m g e3 - T b3  =>  T b3 = m (g e3 - a); the tilt of b3 is limited.
        fx, fy, fz = -m * acc[0], -m * acc[1], max(m * (g - acc[2]), 0.1 * m * g)
        lim = fz * math.tan(math.radians(p["MPC_TILTMAX_AIR"]))
        fxy = math.hypot(fx, fy)
        if fxy > lim:
            fx, fy = fx * lim / fxy, fy * lim / fxy
        thrust_n = math.sqrt(fx * fx + fy * fy + fz * fz)
        b3 = (fx / thrust_n, fy / thrust_n, fz / thrust_n)
        cy, sy = math.cos(yaw_sp), math.sin(yaw_sp)
        b2 = (-b3[2] * sy, b3[2] * cy, b3[0] * sy - b3[1] * cy)  # b3 x (cos, sin, 0)
        n2 = math.sqrt(b2[0] ** 2 + b2[1] ** 2 + b2[2] ** 2)
        b2 = (b2[0] / n2, b2[1] / n2, b2[2] / n2)
        b1 = (b2[1] * b3[2] - b2[2] * b3[1], b2[2] * b3[0] - b2[0] * b3[2], b2[0] * b3[1] - b2[1] * b3[0])
        r = np.array([[b1[0], b2[0], b3[0]], [b1[1], b2[1], b3[1]], [b1[2], b2[2], b3[2]]])
        return rot_to_quat(r), thrust_n * p["MPC_THR_HOVER"] / self.hover_thrust_n

    def _wrench_demand(self, dt: float) -> tuple[float, tuple[float, float, float]]:
        """(collective thrust N, body torque N m) the flight controller asks for at this step."""
        if not self.armed:
            return 0.0, _NO_TORQUE
        mode = self.mode
        if mode == Mode.OFFBOARD:
            sp = self.setpoint
            if isinstance(sp, TorqueThrust):
                g1, g2, g3 = (float(g) for g in sp.torque)
                return float(sp.thrust), (g1, g2, g3)
            if isinstance(sp, RatesThrust):
                return self.thrust_from_normalised(self._boosted(sp.thrust)), self._rate_control(sp.rates, dt)
            if isinstance(sp, AttitudeThrust):
                rates = self._attitude_control(sp.quaternion, sp.rates_ff)
                return self.thrust_from_normalised(self._boosted(sp.thrust)), self._rate_control(rates, dt)
            if isinstance(sp, PositionTarget):
                yaw = self._hold_yaw if sp.yaw is None else sp.yaw
                if sp.yaw is None and sp.yaw_rate is not None:
                    self._hold_yaw = yaw = _wrap(self._hold_yaw + sp.yaw_rate * dt)
                q_sp, u = self._position_control(sp.position, sp.velocity, yaw, dt)
                rates = self._attitude_control(q_sp, np.zeros(3))
                return self.thrust_from_normalised(u), self._rate_control(rates, dt)
            return 0.0, _NO_TORQUE
        # AUTO modes
        if mode == Mode.HOLD and self.on_ground:
            return 0.0, _NO_TORQUE  # armed on the ground in Hold: idle, as PX4
        pos_sp = self._hold_pos.copy()
        vel_ff = None
        if mode == Mode.TAKEOFF:
            pos_sp[2] = math.nan
            vel_ff = np.array([0.0, 0.0, -self.params["MPC_TKO_SPEED"]])
        elif mode == Mode.LAND:
            pos_sp[2] = math.nan
            vel_ff = np.array([0.0, 0.0, self.params["MPC_LAND_SPEED"]])
        q_sp, u = self._position_control(pos_sp, vel_ff, self._hold_yaw, dt)
        if mode == Mode.LAND and self.on_ground:
            u = 0.0
        rates = self._attitude_control(q_sp, np.zeros(3))
        return self.thrust_from_normalised(u), self._rate_control(rates, dt)

    # -- physics ------------------------------------------------------------------------------------
    def _measured_specific_force(self) -> np.ndarray:
        if self.on_ground:
            return self.state.rotation.T @ (-self.vp.gravity * E3)
        m = self.vp.mass
        drag = self.plant.perturbations.drag
        if drag is None:
            return np.array([-0.0, -0.0, -self.thrust / m])  # (-T e3) / m, signed zeros included
        v = self.state.velocity
        return (-self.thrust * E3 - drag * np.abs(v) * v) / m

    def _touch_down(self) -> None:
        s = self.state
        s.position[2] = self.config.ground_z
        s.velocity = np.zeros(3)
        s.omega = np.zeros(3)
        s.quaternion = euler_to_quat(0.0, 0.0, self.yaw)
        if not self.on_ground:
            self.ground_since = self.t
        self.on_ground = True
        self._rate_integ = [0.0, 0.0, 0.0]
        self._rate_target_step = -1

    def step(self, dt: float | None = None) -> None:
        """Advance by ``dt`` (default: the configured step): supervise, control, allocate, integrate."""
        dt = self.config.dt if dt is None else dt
        self._steps += 1
        self._supervise()
        thrust, torque = self._wrench_demand(dt)
        self._rotor_thrusts, self.thrust, self._torque, self.saturated = self.mixer.allocate_floats(thrust, torque)
        p = self.params.values
        if self.armed and self.battery > p["SIM_BAT_MIN_PCT"] / 100.0:
            self.battery = max(p["SIM_BAT_MIN_PCT"] / 100.0, self.battery - dt / p["SIM_BAT_DRAIN"])
        g = self.vp.gravity
        if self.on_ground:
            # Lift-off once the vertical thrust beats the weight; until then the ground holds it.
            lift = self.thrust * float(self.state.rotation[2, 2])
            if lift > self.vp.mass * g * (1.0 + 1e-9):
                self.on_ground = False
                self.ground_since = None
            else:
                self.t += dt
                self.state.time = self.t
                self._specific_force = self._measured_specific_force()
                self._draw_imu_noise()
                return
        self.state = self.plant.step_wrench(self.state, dt, self.thrust, np.array(self._torque))  # the achieved wrench
        self.t = self.state.time
        if self.armed and not self.have_taken_off and self.state.position[2] < self.config.ground_z - 0.05:
            self.have_taken_off = True
        if self.state.position[2] >= self.config.ground_z and self.state.velocity_ned[2] >= 0.0:
            self._touch_down()
        self._specific_force = self._measured_specific_force()
        self._draw_imu_noise()


_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False  # shared: the noise of a noiseless IMU
_NO_TORQUE = (0.0, 0.0, 0.0)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi
