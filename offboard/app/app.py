"""The offboard app: asyncio tasks around the pure pieces.

::

    link rx ──> Telemetry ──> estimator.handle(sample) ──> [state slot] ─┐
                  │  HEARTBEAT/ACK/PARAM/EXTENDED_SYS_STATE ─> mission    ├─> control step ──> link tx
    feature source ─────────────────────────────────────> [features slot]┘    (the clock)    SET_ATTITUDE_TARGET
    mission task (20 Hz + on ACK/PARAM): OffboardMission.step -> COMMAND_LONG / PARAM_REQUEST_READ  or ACTUATOR_CONTROL
    status task: one line on stderr; records: every packet, frame, control step and event

The control step itself is :class:`offboard.core.step.ControlStep` (pure; ``offboard.analysis.replay`` runs the same
one), and :class:`offboard.app.telemetry.Telemetry` is a pure parser behind a listener. What paces the control
step and the mission is the clock of ``settings.clock`` (:mod:`offboard.app.clock`: wall, vehicle or the built-in
sim's lockstep), chosen once. The run folder's config.json records what flew under ``flown``
(:func:`offboard.app.flight_record.flight_record`).

Tasks exchange small dataclasses through latest-value slots (no queues: a slow consumer sees the
newest value, never a backlog). Injected objects:

- ``controller`` (:class:`offboard.core.step.Controller`, e.g. ``offboard.core.control.IbvsController``):
  ``update(state, features) -> output``, ``state`` the estimate, ``features`` the latest
  ``LineFeatures | FeaturesLost`` (or None).
- ``estimator`` (optional, :class:`offboard.core.estimate.Estimator`): ``handle(sample)`` for each telemetry sample,
  ``estimate()``. Default :class:`estimator.passthrough.TelemetryEstimator` passes the autopilot's own estimate
  through.
- ``feature_source`` (optional): an async iterable of ``LineFeatures | FeaturesLost`` or of
  :class:`offboard.app.frames.FrameResult`; feature time ``.t`` must be on the vehicle clock (the built-in sim
  stamps frames with sim time). :func:`offboard.app.frames.extract_in_thread` turns frames + an extractor into
  one. If it has ``attach_link(link)``, that is called with the app's :class:`MavLink` before the link opens
  (add a listener, send on it: ``offboard.app.timesync.TimesyncSource`` runs TIMESYNC this way).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import signal
import sys
import time
from collections.abc import AsyncIterable, Coroutine
from dataclasses import replace
from typing import Any, TypeVar

import numpy as np

from estimator.passthrough import TelemetryEstimator
from offboard.app.clock import Wakeup, make_clock
from offboard.app.flight_record import RunSummary, flight_record
from offboard.app.frames import FrameResult
from offboard.app.link import LinkError, LinkStats, MavLink
from offboard.app.settings import AppSettings
from offboard.app.status import LatencyMeter, RateMeter, StatusLine
from offboard.app.telemetry import Telemetry, TelemetryListener
from offboard.app.timesync import TimesyncResponder
from offboard.core.autopilots import PX4
from offboard.core.estimate import Estimator, Sample
from offboard.core.features import FeaturesLost, LineFeatures
from offboard.core.mission import Command, OffboardMission, ParamRequest, Phase, VehicleView
from offboard.core.step import Controller, ControlStep
from offboard.records.writer import RunRecorder, new_run_dir

log = logging.getLogger(__name__)
T = TypeVar("T")
FeatureSource = AsyncIterable[LineFeatures | FeaturesLost | FrameResult]


class _AppListener(TelemetryListener):
    """``Telemetry`` -> the app: samples to its estimator, markers and triggers to its clock, ACKs and parameters
    to its mission."""

    def __init__(self, app: OffboardApp) -> None:
        self.app = app

    def time(self) -> float:
        return self.app.loop.time()

    def on_sample(self, sample: Sample, state: bool) -> None:
        self.app.estimator.handle(sample)
        if state:
            self.app.on_state_sample()

    def on_step_marker(self, t: float) -> None:
        self.app.clock.on_step_marker(t)

    def on_camera_trigger(self, seq: int, t: float) -> None:
        self.app.on_camera_trigger(seq, t)

    def on_heartbeat(self) -> None:
        if self.app.clock.heartbeat_steps_mission:
            self.app.wake_mission()

    def on_ack(self, command: int, result: int) -> None:
        self.app.mission.on_ack(command, result)
        self.app.wake_mission()

    def on_param(self, name: str, value: float) -> None:
        self.app.mission.on_param(name, value)
        self.app.wake_mission()

    def on_statustext(self, severity: int, text: str) -> None:
        self.app.record_event("statustext", severity=severity, text=text)
        log.info("vehicle: %s", text)


class OffboardApp:
    def __init__(
        self,
        settings: AppSettings,
        controller: Controller,
        *,
        feature_source: FeatureSource | None = None,
        estimator: Estimator | None = None,
        recorder: RunRecorder | None = None,
    ) -> None:
        self.settings = settings
        self.controller = controller
        self.feature_source = feature_source
        self.estimator: Estimator = estimator or TelemetryEstimator()
        self.mission = OffboardMission(replace(settings.mission, output=settings.setpoints.mode))
        self.recorder = recorder
        self.stepper = ControlStep(settings, controller)  # the pure control step (offboard.core.step)
        self.clock = make_clock(self, settings, frames=feature_source is not None)
        self.loop: asyncio.AbstractEventLoop = None  # type: ignore[assignment]
        self.link: MavLink = None  # type: ignore[assignment]
        self.telemetry = Telemetry((settings.link.target_system, settings.link.target_component), _AppListener(self))
        self._wake_mission = Wakeup()
        self._features: LineFeatures | FeaturesLost | None = None
        self.camera_fault: str | None = None  # why the feature source stopped, once it has
        self._features_at: float | None = None  # mission-clock time of the last *usable* features
        self.new_features = False  # features were used since the last control step
        self.frame_trigger: float | None = None  # perf_counter of the newest unconsumed frame
        self.state_trigger: float | None = None  # perf_counter of the newest unconsumed state sample
        self.last_control_vt: float | None = None
        self.last_control_wall = -math.inf
        self._first_control_wall: float | None = None
        self._controller_fail_since: float | None = None
        self.control_steps = 0
        self.setpoints_sent = 0
        self.frames = 0
        self.features_lost = 0
        self.frame_triggers = 0  # frames the vehicle announced (CAMERA_TRIGGER)
        self.frames_not_due = 0  # lockstep: of those, not due by the last answer (counted at the end)
        self.lat_state = LatencyMeter()
        self.lat_frame = LatencyMeter()
        self.control_meter = RateMeter()
        self.frame_meter = RateMeter()
        self.aborted: str | None = None  # why the setpoints stopped at once (a second stop), or None
        self._recorded_hold: np.ndarray | None = None
        self._stop_count = 0

    def on_state_sample(self) -> None:
        if self.state_trigger is None:
            self.state_trigger = time.perf_counter()
        self.clock.on_state_sample()

    def on_camera_trigger(self, seq: int, t: float) -> None:
        self.frame_triggers += 1
        self.clock.on_camera_trigger(seq, t)

    def wake_mission(self) -> None:
        self.clock.request_mission_step()
        self._wake_mission.set()

    def record_event(self, kind: str, **fields: Any) -> None:
        if self.recorder is not None:
            self.recorder.event(kind, **fields)

    # -- stop ---------------------------------------------------------------------------------------
    def request_stop(self, reason: str = "stop requested") -> None:
        self._stop_count += 1
        if self._stop_count == 1:
            log.warning("%s: leaving offboard (%s); again to abort", reason, self.settings.mission.on_stop)
            self.mission.request_stop(reason)
        else:
            log.warning("second stop: aborting now (setpoints stop; the vehicle's offboard-loss failsafe acts)")
            self.aborted = reason
        self.wake_mission()

    # -- tasks --------------------------------------------------------------------------------------
    async def run(self, stop: asyncio.Event | None = None) -> RunSummary:
        self.loop = asyncio.get_running_loop()
        s = self.settings
        t_start = self.loop.time()
        self.clock.start(t_start)
        own_recorder = False
        if self.recorder is None and s.records_dir is not None:
            self.recorder = RunRecorder(new_run_dir(s.records_dir, s.run_name))
            own_recorder = True
        if self.recorder is not None:
            self.recorder.config(
                s.config_data if s.config_data is not None else s,
                s.config_sources,
                flown=flight_record(s, self.controller, self.estimator),
            )
        self.link = MavLink(
            s.link.connect,
            sysid=s.link.sysid,
            compid=s.link.compid,
            recorder=self.recorder,
            heartbeat_hz=s.link.heartbeat_hz,
            loopback_only=s.link.loopback_only,
            vehicle_sysid=s.link.target_system,
        )
        self.link.add_listener(self.telemetry)
        self.link.add_listener(TimesyncResponder(self.link))  # the autopilot's TIMESYNC requests, as a companion must
        attach = getattr(self.feature_source, "attach_link", None)
        if attach is not None:  # e.g. offboard.app.timesync.TimesyncSource: its listener and requests on our link
            attach(self.link)
        try:
            await self.link.open()
        except LinkError:  # e.g. the port is in use: nothing flew, so no run folder is left behind
            if own_recorder and self.recorder is not None:
                self.recorder.discard()
            raise
        installed = self._install_signals() if s.handle_signals else []
        tasks: list[asyncio.Task[Any]] = []
        try:
            tasks = [asyncio.create_task(self._status_task(), name="status")]
            control = self.clock.control_task()
            if control is not None:  # (lockstep: each marker is answered where it is parsed)
                tasks.append(asyncio.create_task(control, name="control"))
            if self.feature_source is not None:
                tasks.append(asyncio.create_task(self._features_task(), name="features"))
            if self.recorder is not None:
                tasks.append(asyncio.create_task(self.recorder.flush_periodically(), name="flush"))
            if stop is not None:
                tasks.append(asyncio.create_task(self._watch_stop(stop), name="stop"))
            if s.wall_timeout is not None:
                tasks.append(asyncio.create_task(self._watch_timeout(s.wall_timeout), name="timeout"))
            await self._mission_task()
        finally:
            self.frames_not_due = self.clock.finish()
            for task in tasks:
                task.cancel()
            for task in tasks:
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
            for sig in installed:
                with contextlib.suppress(Exception):
                    self.loop.remove_signal_handler(sig)
            await self.link.close()
            if s.status and sys.stderr.isatty():
                sys.stderr.write("\n")
        summary = self._summary(self.loop.time() - t_start)
        if self.recorder is not None:
            self.recorder.summary(summary)
            if own_recorder:
                self.recorder.close()
        return summary

    def _install_signals(self) -> list[signal.Signals]:
        out = []
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self.loop.add_signal_handler(sig, self.request_stop, f"signal {signal.Signals(sig).name}")
                out.append(sig)
            except (RuntimeError, ValueError, NotImplementedError):  # not the main thread
                pass
        return out

    async def _watch_stop(self, stop: asyncio.Event) -> None:
        await stop.wait()
        self.request_stop("stop requested")
        while True:
            await asyncio.sleep(3600)

    async def _watch_timeout(self, seconds: float) -> None:
        await asyncio.sleep(seconds)
        self.request_stop(f"wall timeout {seconds:.1f} s")
        await asyncio.sleep(max(10.0, seconds))
        self.aborted = "wall timeout: the mission did not end after the stop request"
        self.wake_mission()

    def _view(self) -> VehicleView:
        tel = self.telemetry
        now = self.clock.mission_now()
        wall = self.loop.time()  # the link watchdogs (heartbeat, telemetry) stay on the wall clock
        return VehicleView(
            now=now,
            heartbeat_age=None if tel.heartbeat_at is None else wall - tel.heartbeat_at,
            armed=tel.armed,
            custom_mode=tel.custom_mode,
            autopilot=PX4.mav_autopilot if tel.autopilot is None else tel.autopilot,
            landed=tel.landed,
            position=tel.position,
            velocity=tel.velocity_ned,
            telemetry_age=None if tel.attitude_at is None else wall - tel.attitude_at,
            features_age=None if self._features_at is None else now - self._features_at,
            camera_fault=self.camera_fault,
            vehicle_time=tel.vehicle_time,
        )

    def mission_step(self) -> None:
        s = self.settings.link
        m = self.mission
        for action in m.step(self._view()):
            if isinstance(action, Command):
                self.link.mav.command_long_send(
                    s.target_system, s.target_component, action.command, action.confirmation, *action.params
                )
            elif isinstance(action, ParamRequest):
                self.link.mav.param_request_read_send(s.target_system, s.target_component, action.name.encode(), -1)
        for ev in m.pop_events():
            self.record_event(ev.kind, text=ev.text, src=ev.src, dst=ev.dst)
            if ev.kind == "transition" and ev.dst == Phase.SERVO.value:
                self.stepper.restart_servo()
        if m.hold_position is not self._recorded_hold:  # where "hover" holds: exact, for replays
            self._recorded_hold = m.hold_position
            if m.hold_position is not None:
                self.record_event("hold", text="hold position set", hold_position=m.hold_position.tolist())

    async def _mission_task(self) -> None:
        """The mission steps here when the clock says so (wall and vehicle clocks: every ``mission_wait`` s and
        on each wake-up; lockstep: only when the vehicle has been silent, so that the link watchdogs fire)."""
        m = self.mission
        clock = self.clock
        while not m.done and self.aborted is None:
            if clock.mission_steps_here():
                self.mission_step()
                if m.done:
                    break
            await self._wake_mission.wait(clock.mission_wait)
        for ev in m.pop_events():
            self.record_event(ev.kind, text=ev.text, src=ev.src, dst=ev.dst)
        if self.aborted is not None:
            self.record_event("aborted", text=self.aborted)

    async def _features_task(self) -> None:
        """The feature source's results to the clock; when the source fails or ends, the fault is named (logged,
        recorded, and given with the features-lost failsafe) and the flight goes on to that failsafe."""
        assert self.feature_source is not None
        try:
            async for item in self.feature_source:
                now_pc = time.perf_counter()
                if isinstance(item, FrameResult):
                    result = item if item.t_arrival is not None else replace(item, t_arrival=now_pc)
                else:
                    result = FrameResult(item, getattr(item, "seq", None), now_pc)
                self.clock.on_features(result)
            self.camera_fault = "camera: the stream ended"
        except (OSError, ValueError) as exc:  # refused, reset, a bad header, an unreadable source (ConfigError)
            self.camera_fault = f"camera: {exc}"
        log.warning("%s", self.camera_fault)
        self.record_event("camera", text=self.camera_fault)

    def use_features(self, result: FrameResult) -> None:
        """``result``'s features are the latest from now on (counted, recorded)."""
        feats = result.features
        self.frames += 1
        self.frame_meter.tick(self.loop.time())
        self._features = feats
        if isinstance(feats, LineFeatures):
            self._features_at = self.clock.features_time(feats)
        else:
            self.features_lost += 1
        self.frame_trigger = result.t_arrival
        self.new_features = True
        if self.recorder is not None:
            self.recorder.frame(feats, seq=result.seq, extract_ms=result.extract_ms)

    # counters and the last output live in the pure step (offboard.core.step.ControlStep)
    @property
    def controller_errors(self) -> int:
        return self.stepper.controller_errors

    @property
    def setpoint_errors(self) -> int:
        return self.stepper.setpoint_errors

    def control_step(self) -> bool:
        """One control step (the estimate now, the mission's control mode); True if it sent a setpoint."""
        s = self.settings
        m = self.mission
        tel = self.telemetry
        now = self.loop.time()
        self.new_features = False
        vt = tel.vehicle_time
        mode = m.control
        hover = m.hover_thrust if m.hover_thrust is not None else s.setpoints.hover_thrust
        est = self.estimator.estimate()
        res = self.stepper.step(est, mode, self._features, tel.position, tel.velocity_ned, m.hold_position, hover, vt)
        if res.controller_error is not None:
            exc = res.controller_error
            t_fail = self.clock.mission_now()
            if self._controller_fail_since is None:
                self._controller_fail_since = t_fail
                log.warning("controller failed: %r (holding position meanwhile)", exc)
            if t_fail - self._controller_fail_since > s.controller_error_limit:
                self.mission.failsafe(f"controller failing for {t_fail - self._controller_fail_since:.2f} s: {exc!r}")
                self.wake_mission()
        elif res.controller_ran:
            self._controller_fail_since = None
        if res.setpoint_refused:
            log.debug("%s", res.error)
        if res.message is None:
            return False
        self.link.send(res.message)
        t_sent = time.perf_counter()
        self.setpoints_sent += 1
        self.control_steps += 1
        self.control_meter.tick(now)
        self.last_control_wall = now
        self.last_control_vt = vt
        if self._first_control_wall is None:
            self._first_control_wall = now
        if self.state_trigger is not None:
            self.lat_state.add(t_sent - self.state_trigger)
            self.state_trigger = None
        if self.frame_trigger is not None:
            self.lat_frame.add(t_sent - self.frame_trigger)
            self.frame_trigger = None
        if self.recorder is not None and res.setpoint is not None:  # a message carries its setpoint
            self.recorder.control(res.stamp, mode, res.output, res.setpoint.values(), tel.position)
        return True

    async def _status_task(self) -> None:
        s = self.settings
        tty = sys.stderr.isatty()
        interval = s.status_interval if tty else max(5.0, s.status_interval)
        while True:
            await asyncio.sleep(interval)
            if not s.status:
                continue
            line = self.status_line().format()
            if tty:
                sys.stderr.write("\r" + line[:160] + "\x1b[K")
                sys.stderr.flush()
            else:
                log.info("%s", line)

    def status_line(self) -> StatusLine:
        now = self.loop.time()
        tel = self.telemetry
        out = self.stepper.last_output
        delta1 = None
        law = getattr(out, "law", None)
        primary = getattr(law, "primary", None)
        d1 = getattr(primary, "delta1", None)
        if d1 is not None:
            delta1 = float(np.linalg.norm(d1))
        est = self.estimator.estimate()
        lines = self._features.count if isinstance(self._features, LineFeatures) else (0 if self._features else None)
        return StatusLine(
            phase=self.mission.phase.value,
            mode=self.mission.mode_name(tel.custom_mode) if tel.heartbeat_at is not None else "-",
            armed=tel.armed,
            delta1=delta1,
            vx=None if est is None else float(est.velocity[0]),
            lines=lines,
            fps=self.frame_meter.rate(now),
            control_hz=self.control_meter.rate(now),
            latency_ms=self.lat_state.percentile_ms(50),
            vehicle_time=tel.vehicle_time,
        )

    def _summary(self, wall: float) -> RunSummary:
        m = self.mission
        outcome, reason = m.outcome or ("failed" if m.phase == Phase.FAILED else ""), m.reason
        if self.aborted is not None:
            outcome, reason = "aborted", self.aborted
        # over the streaming time: first to last control step
        span = self.last_control_wall - self._first_control_wall if self._first_control_wall is not None else 0.0
        st: LinkStats = self.link.stats
        return RunSummary(
            outcome=outcome,
            reason=reason,
            final_phase=m.phase.value,
            transitions=[(e.src, e.dst, e.text) for e in m.events if e.kind == "transition"],
            refusals=[e.text for e in m.events if e.kind == "refused"],
            wall_time=wall,
            servo_time=m.servo_time,
            control_steps=self.control_steps,
            control_rate_hz=(self.control_steps - 1) / span if span > 0 else 0.0,
            setpoints_sent=self.setpoints_sent,
            setpoint_errors=self.setpoint_errors,
            controller_errors=self.controller_errors,
            frames=self.frames,
            features_lost=self.features_lost,
            hover_thrust=m.hover_thrust,
            latency_telemetry_ms=self.lat_state.summary(),
            latency_frame_ms=self.lat_frame.summary(),
            link={
                "rx_packets": st.rx_packets,
                "tx_packets": st.tx_packets,
                "bad_packets": st.bad_packets,
                "bad_bytes": st.bad_bytes,
                "rx_seq_lost": st.rx_seq_lost,
                "tx_errors": st.tx_errors,
                "rejected_samples": self.telemetry.rejected,
            },
            run_dir=str(self.recorder.folder) if self.recorder is not None else None,
            frame_triggers=self.frame_triggers,
            frame_wait_timeouts=self.clock.frame_wait_timeouts,
            frames_not_due=self.frames_not_due,
        )


def run_event_loop(main: Coroutine[Any, Any, T]) -> T:
    """``asyncio.run(main)`` on uvloop's event loop where uvloop is installed (a dependency except on Windows:
    its loop costs the 250 Hz lockstep a fraction of asyncio's), else on asyncio's own."""
    try:
        import uvloop
    except ImportError:
        return asyncio.run(main)
    return uvloop.run(main)


async def run_app(
    settings: AppSettings,
    *,
    controller: Controller,
    feature_source: FeatureSource | None = None,
    estimator: Estimator | None = None,
    stop: asyncio.Event | None = None,
) -> RunSummary:
    """Fly one mission (see the module docstring); returns when it has ended, however it ended."""
    app = OffboardApp(settings, controller, feature_source=feature_source, estimator=estimator)
    return await app.run(stop)
