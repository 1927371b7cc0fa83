"""Replay of flight records: the recorded telemetry and features, in recorded order, through the app's code.

A run folder (``offboard.records.writer``) holds every packet in and out (``flight.tlog``), the feature result of
every frame (``features.jsonl`` + ``frames.csv``, with their wall time of arrival), every control step
(``control.csv``: its vehicle-time stamp and the mission phase), the events and the config. The app is one
asyncio thread: a packet is recorded, then parsed and handed to the estimator, synchronously; a setpoint is
recorded when it is sent, right after the control step that made it. So the *file order* of the tlog is
the order in which the app's estimator saw the telemetry and made each setpoint, and the wall times
interleave the feature results and events with it. Replay walks that merged sequence of events:

- :class:`PacketEvent`, a received packet: it goes through ``offboard.app.telemetry.Telemetry`` (the app's own
  parser) into the estimator (``TelemetryEstimator`` like the app's default, or
  ``estimator.telemetry.EkfTelemetryEstimator``);
- :class:`FeatureEvent`, a feature result: it becomes the controller's latest features, as in the app's
  features slot;
- :class:`HoldEvent`, the mission set its hold position (an event that carries it, or the transition into LEAVE);
- :class:`PacketEvent`, a recorded setpoint: a control step. The phase it was made in comes from
  ``control.csv``, and the app's own step (``offboard.core.step.ControlStep``: the controller, the
  take-off/hold law ``PoseHold`` and the conversion ``setpoint`` + ``setpoint_message``) re-computes it with
  the same controller class (``IbvsController``); the message is re-encoded with the recorded sender, sequence
  number and stamp and compared byte for byte with the recorded packet.

What to replay with comes from the record (``offboard.analysis.recorded_config``: config.json and its
``flown`` section, the settings, the scenario, the controller and the estimator as they flew;
``offboard.analysis.rebuild``: the controller and the estimator made from them), so a record replays without
``--scenario`` / ``--estimator`` (those, and ``controller=``, remain overrides). Records made before ``flown``
existed need them.

With the recorded config the replayed packets are identical; with ``overrides`` (another gain, lead time,
filter setting ...) the difference is the effect of that change on the recorded inputs (open loop: the
recorded vehicle does not respond to the new setpoints).

A tlog without a run folder (QGroundControl, MAVProxy) has no features and no phases: the estimator alone
is replayed on its IMU / attitude / velocity messages and compared with the autopilot's own estimate.

Pure computation over loaded records (``offboard.records.reader.load_run``); the files are written by
``offboard.analysis.replay_result.write_replay``.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from estimator.passthrough import TelemetryEstimator
from offboard.analysis.packets import (
    SETPOINT_TYPES,
    decode,
    encode_like,
    sender,
    setpoint_stamp,
    setpoint_values,
    vehicle_ids,
)
from offboard.analysis.rebuild import ReplayEstimator, build_controller, estimator_from_config
from offboard.analysis.recorded_config import Flown, merge_overrides, replay_settings, settings_from_config, touches
from offboard.analysis.replay_result import EstimatorPoint, ReplayResult, ReplayStep
from offboard.app.settings import AppSettings
from offboard.app.telemetry import Telemetry, TelemetryListener
from offboard.core.estimate import Sample, VehicleState
from offboard.core.features import FeaturesLost, LineFeatures
from offboard.core.geometry import quat_to_rot, rot_to_euler
from offboard.core.mission import MissionConfig
from offboard.core.step import Controller, ControlStep
from offboard.records.reader import RunData
from offboard.records.stamps import ms_to_s
from offboard.records.tlog import TlogRecord
from offboard.records.writer import LINK_IN, LINK_OUT

if TYPE_CHECKING:
    from estimator.ekf import StateEstimate

T = TypeVar("T")
Progress = Callable[[float], None] | None
PROGRESS_EVERY = 2000  # events between two progress reports
POINT_INTERVAL = 0.02  # s of vehicle time between two estimator points
SCENARIO_CONTROL_TABLES = ("vehicle", "target", "setpoint")  # overriding one of them rebuilds from the tables


# -- the events ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PacketEvent:
    """A packet of the tlog, received or sent."""

    record: TlogRecord


@dataclass(frozen=True)
class FeatureEvent:
    """A feature result reached the app."""

    t_wall: float
    features: LineFeatures | FeaturesLost


@dataclass(frozen=True)
class HoldEvent:
    """The mission set its hold position: ``position`` as an event recorded it, or None (the transition into
    LEAVE): the telemetry position at that moment."""

    t_wall: float
    position: np.ndarray | None


ReplayEvent = PacketEvent | FeatureEvent | HoldEvent


def _hold_events(events: Iterable[Mapping[str, Any]]) -> list[HoldEvent]:
    """Each moment the mission's hold position was set, in wall-time order: an event that carries it
    (``hold_position``: exact), or the transition into LEAVE."""
    out = []
    for e in events:
        if "t_wall" not in e:
            continue
        if isinstance(e.get("hold_position"), list) and len(e["hold_position"]) == 3:
            out.append(HoldEvent(float(e["t_wall"]), np.asarray(e["hold_position"], dtype=float)))
        elif e.get("event") == "transition" and e.get("dst") == "leave":
            out.append(HoldEvent(float(e["t_wall"]), None))
    return sorted(out, key=lambda h: h.t_wall)


def _goes_before(event: FeatureEvent | HoldEvent, t_packet: float) -> bool:
    """A feature result goes before the first packet recorded at or after it, a hold after the packets of
    its own wall time."""
    return event.t_wall < t_packet or (event.t_wall == t_packet and isinstance(event, FeatureEvent))


def _merge_key(event: FeatureEvent | HoldEvent) -> tuple[float, bool]:
    return event.t_wall, isinstance(event, HoldEvent)  # at the same wall time, the feature result first


def control_events(run: RunData) -> list[ReplayEvent]:
    """The packets, feature results and hold positions of a run folder in the order the app saw them. Each
    stream keeps its own file order (a wall-clock step cannot reorder the tlog)."""
    features: Iterable[FeatureEvent | HoldEvent] = [FeatureEvent(f.t_wall, f.features) for f in run.features]
    holds: Iterable[FeatureEvent | HoldEvent] = _hold_events(run.events)
    side = list(heapq.merge(features, holds, key=_merge_key))
    out: list[ReplayEvent] = []
    j = 0
    for r in run.records:
        while j < len(side) and _goes_before(side[j], r.t):
            out.append(side[j])
            j += 1
        out.append(PacketEvent(r))
    out.extend(side[j:])
    return out


def _reporting(items: Sequence[T], progress: Progress) -> Iterator[T]:
    """``items``, telling ``progress`` how far the walk through them is."""
    for k, item in enumerate(items):
        if progress is not None and k % PROGRESS_EVERY == 0:
            progress(k / max(len(items), 1))
        yield item
    if progress is not None:
        progress(1.0)


# -- the app's telemetry intake ---------------------------------------------------------------------------


class _ReplayListener(TelemetryListener):
    """``offboard.app.telemetry.Telemetry`` -> the replay: samples to the estimator; parameters kept (the mission is
    not replayed, its phases come from control.csv); the clock is the record's wall time."""

    def __init__(self, mission: MissionConfig, estimator: ReplayEstimator) -> None:
        self.cfg = mission
        self.estimator = estimator
        self.now = 0.0
        self.params: list[tuple[str, float]] = []

    def time(self) -> float:
        return self.now

    def on_sample(self, sample: Sample, state: bool) -> None:
        self.estimator.handle(sample)

    def on_param(self, name: str, value: float) -> None:
        self.params.append((name, value))

    def hover_thrust(self) -> float | None:
        """The hover throttle the mission took from the autopilot's parameter (as ``OffboardMission``)."""
        for name, value in self.params:
            if name in self.cfg.hover_params() and 0.0 < value < 1.0 and math.isfinite(value):
                return float(value)
        return None


class _Intake:
    """Received packets through the app's parser into the estimator, at the wall time they were recorded."""

    def __init__(self, settings: AppSettings, estimator: ReplayEstimator) -> None:
        self.estimator = estimator
        self.listener = _ReplayListener(settings.mission, estimator)
        self.telemetry = Telemetry((settings.link.target_system, settings.link.target_component), self.listener)
        self.packets = 0

    def __call__(self, record: TlogRecord) -> None:
        self.listener.now = record.t
        self.telemetry(record.msg)
        self.packets += 1

    def position(self) -> np.ndarray | None:
        """A copy of the telemetry position (None before the first)."""
        pos = self.telemetry.position
        return None if pos is None else np.asarray(pos, dtype=float).copy()

    def estimator_counters(self) -> dict[str, int]:
        """The EKF's counters (what it fused, rejected, replayed ...); none for the pass-through."""
        if isinstance(self.estimator, TelemetryEstimator):
            return {}
        return {f"ekf_{k}": v for k, v in self.estimator.ekf.counters.items()}


def _euler(rotation: np.ndarray) -> tuple[float, float, float]:
    r, p, y = rot_to_euler(rotation)
    return float(r), float(p), float(y)


def _estimate_tuple(est: VehicleState | StateEstimate | None) -> tuple[float, ...]:
    """roll, pitch, yaw, body velocity, body rates (empty without an estimate)."""
    if est is None:
        return ()
    return (*_euler(est.rotation), *map(float, est.velocity), *map(float, est.omega))


# -- control replay: a run folder ------------------------------------------------------------------------


def _control_phases(rows: list[dict[str, str]], setpoints: list[TlogRecord]) -> list[tuple[str, str]]:
    """(phase, status) of each recorded setpoint, from the control.csv row with the same stamp, in order
    (rows whose setpoint never reached the wire - no peer yet - have no packet and are skipped)."""
    out: list[tuple[str, str]] = []
    j = 0
    last = ("idle", "")
    for r in setpoints:
        want = setpoint_stamp(r.msg)
        k = j
        found = None
        while k < len(rows):
            try:
                t = float(rows[k]["t"])
            except ValueError:
                k += 1
                continue
            same = (
                round(t * 1000.0) == r.msg.time_boot_ms if r.type == "SET_ATTITUDE_TARGET" else abs(t - want) < 1.5e-6
            )
            if same:
                found = k
                break
            k += 1
        if found is None:
            out.append(last)  # control.csv ends earlier (crash): the phase continues
            continue
        last = (rows[found].get("phase", "idle"), rows[found].get("status", ""))
        out.append(last)
        j = found + 1
    return out


def _own_ids(run: RunData, settings: AppSettings) -> tuple[int, int]:
    """The app's (system, component): the sender of its first setpoint, else its settings."""
    for r in run.records:
        if r.link == LINK_OUT and r.type in SETPOINT_TYPES:
            return sender(r)
    return settings.link.sysid, settings.link.compid


def _law_figures(output: object) -> tuple[float, float]:
    """|delta1| and the Lyapunov function of the law's primary errors (nan for an output without them)."""
    primary = getattr(getattr(output, "law", None), "primary", None)
    if primary is None:
        return math.nan, math.nan
    return float(np.linalg.norm(primary.delta1)), float(primary.lyapunov)


class _ControlReplay:
    """The app's control step on the events of a run folder: one :class:`ReplayStep` per recorded setpoint."""

    def __init__(
        self,
        run: RunData,
        settings: AppSettings,
        intake: _Intake,
        controller: Controller | None,
        recorded_hover: float | None,
    ) -> None:
        self.settings = settings
        self.intake = intake
        self.recorded_hover = recorded_hover
        self.has_controller = controller is not None
        self.stepper = ControlStep(settings, controller)  # the app's control step
        self.own = _own_ids(run, settings)
        self.setpoints = [
            r for r in run.records if r.link == LINK_OUT and r.type in SETPOINT_TYPES and sender(r) == self.own
        ]
        self.phases = _control_phases(run.control, self.setpoints)
        self._index = {id(r): i for i, r in enumerate(self.setpoints)}
        self.features: LineFeatures | FeaturesLost | None = None
        self.features_fed = 0
        self.hold_position: np.ndarray | None = None
        self.hold_fresh = False  # a hold event since the last change of phase
        self.holds_guessed = 0
        self.phase = ""
        self.steps: list[ReplayStep] = []

    def __call__(self, event: ReplayEvent) -> None:
        match event:
            case FeatureEvent():
                self.features = event.features
                self.features_fed += 1
            case HoldEvent():
                self.hold_position = self.intake.position() if event.position is None else event.position.copy()
                self.hold_fresh = True
            case PacketEvent(record=r) if r.link == LINK_IN:
                if sender(r) != self.own:
                    self.intake(r)
            case PacketEvent(record=r):
                index = self._index.get(id(r))
                if index is not None:
                    self.steps.append(self._step(index, r))

    def _enter(self, phase: str) -> None:
        if phase == self.phase:
            return
        if phase == "hover" and not self.hold_fresh:
            # the mission set its hold position (armed before take-off: in the air) without an event saying
            # where: the telemetry position now is the best guess (exact for a vehicle at rest)
            self.hold_position = self.intake.position()
            self.holds_guessed += 1
        self.hold_fresh = False
        self.phase = phase

    def hover_thrust(self) -> float | None:
        return self.recorded_hover if self.recorded_hover is not None else self.intake.listener.hover_thrust()

    def _step(self, index: int, r: TlogRecord) -> ReplayStep:
        phase, status = self.phases[index]
        self._enter(phase)
        hover = self.hover_thrust()
        if hover is None:
            hover = self.settings.setpoints.hover_thrust
        est = self.intake.estimator.estimate()
        recorded = setpoint_values(r.msg)
        stamp = setpoint_stamp(r.msg)
        estimate = _estimate_tuple(est)
        if phase == "servo" and not self.has_controller:  # nothing to re-compute them with
            return ReplayStep(index, r.t, stamp, phase, recorded, None, False, status, estimate=estimate,
                              error="no controller")  # fmt: skip
        tel = self.intake.telemetry
        res = self.stepper.step(
            est, phase, self.features, tel.position, tel.velocity_ned, self.hold_position, hover, tel.vehicle_time
        )
        replayed = None
        identical = False
        if res.message is not None:
            packet = encode_like(res.message, r)
            identical = packet == r.raw
            replayed = setpoint_values(decode(packet))  # as the vehicle would read it
        d1, lyapunov = _law_figures(res.output)
        return ReplayStep(index, r.t, stamp, phase, recorded, replayed, identical,
                          getattr(res.output, "status", status), d1, lyapunov,
                          float(getattr(res.output, "thrust", math.nan)), estimate, res.error)  # fmt: skip

    def counters(self) -> dict[str, int]:
        return {"controller_errors": self.stepper.controller_errors, "setpoint_errors": self.stepper.setpoint_errors,
                "rejected_samples": self.intake.telemetry.rejected, "hold_positions_guessed": self.holds_guessed,
                **self.intake.estimator_counters()}  # fmt: skip


# -- estimator replay: a foreign tlog --------------------------------------------------------------------


class _EstimatorReplay:
    """The estimator alone on every packet, beside the autopilot's own estimate (ATTITUDE_QUATERNION,
    LOCAL_POSITION_NED): one :class:`EstimatorPoint` per attitude message, at most every ``POINT_INTERVAL``."""

    def __init__(self, intake: _Intake) -> None:
        self.intake = intake
        self.points: list[EstimatorPoint] = []
        self.attitude: tuple[float, float, float] = (math.nan,) * 3  # the autopilot's roll, pitch, yaw
        self.velocity: tuple[float, float, float] = (math.nan,) * 3  # the autopilot's NED velocity
        self._last_point = -math.inf

    def __call__(self, record: TlogRecord) -> None:
        self.intake(record)
        msg = record.msg
        if record.type == "ATTITUDE_QUATERNION":
            q = np.array([msg.q1, msg.q2, msg.q3, msg.q4])
            if np.all(np.isfinite(q)) and np.linalg.norm(q) > 0.5:
                self.attitude = _euler(quat_to_rot(q / np.linalg.norm(q)))
            self._point(ms_to_s(msg.time_boot_ms))
        elif record.type == "LOCAL_POSITION_NED":
            self.velocity = (float(msg.vx), float(msg.vy), float(msg.vz))

    def _point(self, t: float) -> None:
        est = self.intake.estimator.estimate()
        if est is None or t - self._last_point < POINT_INTERVAL - 1e-9:
            return
        self._last_point = t
        v_ned = est.rotation @ est.velocity
        estimate = (*_euler(est.rotation), *map(float, v_ned))
        self.points.append(EstimatorPoint(t, estimate, (*self.attitude, *self.velocity)))

    def counters(self) -> dict[str, int]:
        return {"controller_errors": 0, "setpoint_errors": 0, "rejected_samples": self.intake.telemetry.rejected,
                "hold_positions_guessed": 0, **self.intake.estimator_counters()}  # fmt: skip


# -- the replay ------------------------------------------------------------------------------------------


def _touches_hover(overrides: Iterable[Mapping[str, Any]]) -> bool:
    for o in overrides:
        app = o.get("app")
        if isinstance(app, Mapping) and ("hover_thrust_default" in app or "hover_thrust_param" in app):
            return True
    return False


def _estimator(kind: str, cfg: Mapping[str, Any], flown: Flown) -> ReplayEstimator:
    """The estimator of ``kind``; an EKF that flew keeps its recorded config, the ``[estimator]`` overrides on top."""
    if kind == "ekf" and flown.estimator_config is not None:
        table = cfg["estimator"] if isinstance(cfg.get("estimator"), Mapping) else {}
        cfg = {**cfg, "estimator": {**flown.estimator_config, **table}}
    return estimator_from_config(kind, cfg)


NO_CONTROLLER = (
    "the config has no scenario ([vehicle], [target], [setpoint], [gains]) and records no controller: "
    "servo steps are not re-computed (give the scenario: --scenario NAME, or a controller to replay())"
)


def replay(
    run: RunData,
    overrides: Iterable[Mapping[str, Any]] = (),
    *,
    estimator: str | None = None,
    controller: Controller | None = None,
    base: Mapping[str, Any] | None = None,
    progress: Progress = None,
) -> ReplayResult:
    """Replay ``run`` (see the module docstring). ``estimator``: "telemetry" (the app's default) or "ekf";
    default: the recorded one, else "telemetry" for a run folder, "ekf" for a foreign tlog. ``controller``
    replaces the one built from the record (for runs flown with another controller object); ``base`` is merged
    under the recorded config (a scenario, for records whose config.json does not carry one)."""
    overrides = list(overrides)
    cfg = merge_overrides(run.config, overrides, base)
    recorded_hover = None if _touches_hover(overrides) else (run.summary or {}).get("hover_thrust")
    if not run.run_folder:
        return _replay_estimator(run, cfg, overrides, estimator or "ekf", recorded_hover, progress)
    flown = Flown.of(run.config)
    kind = estimator or flown.estimator_kind or "telemetry"
    settings = replay_settings(run.config, cfg, base)
    intake = _Intake(settings, _estimator(kind, cfg, flown))
    if controller is None:
        from_tables = base is not None or touches(overrides, SCENARIO_CONTROL_TABLES)
        controller = build_controller(cfg, flown.controller, law=settings.controller_law, from_tables=from_tables)
    control = _ControlReplay(run, settings, intake, controller, recorded_hover)
    for event in _reporting(control_events(run), progress):
        control(event)
    warnings = list(run.warnings)
    if controller is None and any(phase == "servo" for phase, _ in control.phases):
        warnings.append(NO_CONTROLLER)
    return ReplayResult(
        steps=control.steps,
        estimator_points=[],
        mode="control",
        estimator=kind,
        hover_thrust=control.hover_thrust(),
        overrides=overrides,
        config=cfg,
        features_fed=control.features_fed,
        packets_fed=intake.packets,
        warnings=warnings,
        tlog=run.tlog_stats,
        counters=control.counters(),
    )


def _replay_estimator(
    run: RunData,
    cfg: dict[str, Any],
    overrides: list[Mapping[str, Any]],
    kind: str,
    recorded_hover: float | None,
    progress: Progress,
) -> ReplayResult:
    """The estimator alone on a tlog without a run folder, listening to the vehicle that sent the heartbeats."""
    settings = settings_from_config({k: v for k, v in cfg.items() if k in ("vehicle", "estimator", "app")})
    vehicle = vehicle_ids(run.records)
    if vehicle is not None:
        link = replace(settings.link, target_system=vehicle[0], target_component=vehicle[1])
        settings = replace(settings, link=link)
    intake = _Intake(settings, estimator_from_config(kind, cfg))
    alone = _EstimatorReplay(intake)
    for record in _reporting(run.records, progress):
        alone(record)
    return ReplayResult(
        steps=[],
        estimator_points=alone.points,
        mode="estimator",
        estimator=kind,
        hover_thrust=recorded_hover if recorded_hover is not None else intake.listener.hover_thrust(),
        overrides=overrides,
        config=cfg,
        features_fed=0,
        packets_fed=intake.packets,
        warnings=list(run.warnings),
        tlog=run.tlog_stats,
        counters=alone.counters(),
    )


__all__ = ["FeatureEvent", "HoldEvent", "PacketEvent", "ReplayEvent", "control_events", "replay"]
