"""What differs between autopilots for an offboard companion: mode numbers, take-off, parameters.

Pure tables and functions, no pymavlink. The state machine (:mod:`offboard.core.mission`) asks an
:class:`Autopilot` for the custom mode of the three modes it uses - ``offboard`` (the companion
flies), ``hold`` (hover in place) and ``land`` - and for the name of any heartbeat's mode.

=============  ====================================  =====================================
               PX4 (MAV_AUTOPILOT_PX4 = 12)          ArduPilot Copter (ARDUPILOTMEGA = 3)
=============  ====================================  =====================================
offboard       OFFBOARD: main 6                      GUIDED: 4
hold           AUTO.LOITER: main 4, sub 3            LOITER: 5
land           AUTO.LAND: main 4, sub 6              LAND: 9
custom_mode    main << 16 | sub << 24                the mode number
DO_SET_MODE    param1 = 1 (custom), param2 = main,   param1 = 1, param2 = the mode number
               param3 = sub
hover thrust   MPC_THR_HOVER                         MOT_THST_HOVER
entering       refused unless setpoints stream       accepted; attitude targets switch it
               (> 1 s before the switch)             to attitude control, so none are sent
                                                     before take-off
take-off       the app's setpoints (hold controller)  MAV_CMD_NAV_TAKEOFF (22) after arming,
                                                     then the app's setpoints
torque output  SET_ACTUATOR_CONTROL_TARGET (PX4      none: body rates only
               up to v1.13; the built-in sim)
=============  ====================================  =====================================

ArduPilot reads SET_ATTITUDE_TARGET's thrust as a climb rate (0.5 = hold height) unless GUID_OPTIONS
bit 3 ("SetAttitudeTarget interpreted as Thrust", value 8) is set: body-rate setpoints with thrust
(our ``rates`` output) need it, and the mission refuses to fly without it (:meth:`Autopilot.check_param`).
Sources: PX4 ``px4_custom_mode.h``; ArduCopter ``mode.h`` (``Mode::Number``), ``GCS_Mavlink.cpp`` and
``AP_ExternalControl_Copter.cpp``; the ArduPilot wiki "Copter Commands in Guided Mode".
"""

from __future__ import annotations

from dataclasses import dataclass

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12

PX4_MODE_NAMES = {
    (1, 0): "MANUAL",
    (2, 0): "ALTCTL",
    (3, 0): "POSCTL",
    (4, 1): "AUTO.READY",
    (4, 2): "AUTO.TAKEOFF",
    (4, 3): "AUTO.LOITER",
    (4, 4): "AUTO.MISSION",
    (4, 5): "AUTO.RTL",
    (4, 6): "AUTO.LAND",
    (5, 0): "ACRO",
    (6, 0): "OFFBOARD",
    (7, 0): "STABILIZED",
}

COPTER_MODE_NAMES = {
    0: "STABILIZE",
    1: "ACRO",
    2: "ALT_HOLD",
    3: "AUTO",
    4: "GUIDED",
    5: "LOITER",
    6: "RTL",
    7: "CIRCLE",
    9: "LAND",
    11: "DRIFT",
    13: "SPORT",
    14: "FLIP",
    15: "AUTOTUNE",
    16: "POSHOLD",
    17: "BRAKE",
    18: "THROW",
    19: "AVOID_ADSB",
    20: "GUIDED_NOGPS",
    21: "SMART_RTL",
    22: "FLOWHOLD",
    23: "FOLLOW",
    24: "ZIGZAG",
    25: "SYSTEMID",
    26: "AUTOROTATE",
    27: "AUTO_RTL",
}

GUID_OPTIONS_THRUST_AS_THRUST = 8  # ArduCopter GUID_OPTIONS bit 3
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1  # DO_SET_MODE param1: param2.. are the autopilot's custom mode


def px4_mode(custom_mode: int) -> tuple[int, int]:
    """``(main, sub)`` of a PX4 heartbeat custom_mode."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


@dataclass(frozen=True)
class Autopilot:
    """One autopilot's conventions (see the module table). ``modes``: our mode -> its custom_mode."""

    key: str  # "px4" / "ardupilot": the [app] autopilot setting
    name: str
    mav_autopilot: int
    modes: dict[str, int]
    hover_param: str
    takeoff_command: bool  # True: MAV_CMD_NAV_TAKEOFF after arming (ArduPilot); False: setpoints only
    prestream: bool  # True: stream setpoints before asking for the offboard mode (PX4 requires it)
    outputs: tuple[str, ...]  # the setpoint kinds it takes ("rates", "torque")

    def is_mode(self, custom_mode: int, mode: str) -> bool:
        return custom_mode == self.modes[mode]

    def set_mode_params(self, mode: str) -> tuple[float, float, float]:
        """param1..3 of MAV_CMD_DO_SET_MODE for ``mode``."""
        cm = self.modes[mode]
        if self.key == "px4":
            main, sub = px4_mode(cm)
            return float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub)
        return float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(cm), 0.0

    def mode_name(self, custom_mode: int) -> str:
        if self.key == "px4":
            main, sub = px4_mode(custom_mode)
            return PX4_MODE_NAMES.get((main, sub), PX4_MODE_NAMES.get((main, 0), f"mode({main},{sub})"))
        return COPTER_MODE_NAMES.get(custom_mode, f"mode({custom_mode})")

    def label(self, mode: str) -> str:
        """The name of our ``mode`` ("offboard", "hold", "land") on this autopilot (OFFBOARD, GUIDED ...)."""
        return self.mode_name(self.modes[mode])

    def required_params(self, output: str) -> tuple[str, ...]:
        """Parameters to read before flying with ``output`` ("rates" / "torque"), besides the hover thrust."""
        return ("GUID_OPTIONS",) if self.key == "ardupilot" and output == "rates" else ()

    def check_param(self, name: str, value: float) -> str | None:
        """None if ``value`` of a :meth:`required_params` entry allows the flight, else why not."""
        if self.key == "ardupilot" and name == "GUID_OPTIONS" and not int(value) & GUID_OPTIONS_THRUST_AS_THRUST:
            return (f"GUID_OPTIONS = {int(value)}: ArduPilot reads SET_ATTITUDE_TARGET thrust as a climb rate "
                    f"unless bit 3 ({GUID_OPTIONS_THRUST_AS_THRUST}) is set; set GUID_OPTIONS to "
                    f"{int(value) | GUID_OPTIONS_THRUST_AS_THRUST} on the vehicle")
        return None


PX4 = Autopilot(
    "px4",
    "PX4",
    MAV_AUTOPILOT_PX4,
    {"offboard": px4_custom_mode(6), "hold": px4_custom_mode(4, 3), "land": px4_custom_mode(4, 6)},
    hover_param="MPC_THR_HOVER",
    takeoff_command=False,
    prestream=True,
    outputs=("rates", "torque"),
)
ARDUPILOT = Autopilot(
    "ardupilot",
    "ArduPilot",
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    {"offboard": 4, "hold": 5, "land": 9},
    hover_param="MOT_THST_HOVER",
    takeoff_command=True,
    prestream=False,
    outputs=("rates",),
)
AUTOPILOTS = {a.key: a for a in (PX4, ARDUPILOT)}


def autopilot_for(mav_autopilot: int) -> Autopilot | None:
    """The :class:`Autopilot` of a HEARTBEAT's ``autopilot`` field, or None if we do not know it."""
    return next((a for a in AUTOPILOTS.values() if a.mav_autopilot == mav_autopilot), None)
