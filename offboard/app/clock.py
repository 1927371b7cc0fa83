"""What paces the app: one clock object per ``[app] clock``, chosen once (:func:`make_clock`).

- :class:`WallClock` (``"wall"``): the control loop on a wall-clock timer at ``control_rate_hz``, plus one step
  as soon as new features arrive; the mission at 20 Hz and on every ACK, parameter and heartbeat.
- :class:`VehicleClock` (``"vehicle"``): one control step per ``1 / control_rate_hz`` of *vehicle* time as
  telemetry arrives (and on new features, and at least every ``KEEPALIVE`` wall s); the mission as with the
  wall clock.
- :class:`LockstepClock` (``"lockstep"``, the built-in sim's lockstep: docs/sim.md, :mod:`offboard.app.lockstep`):
  no control loop. Every end-of-step marker is answered where it is parsed, by one mission step when due and,
  in the streaming phases, one control step whose setpoint carries the marker's time (else the marker's
  echo). Heartbeats do not step the mission (the sim sends keepalive heartbeats at wall-clock points of the
  stream). A marker whose announced frames are due and not in holds the link's dispatch
  (``MavLink.hold``) until their features are in or ``frame_wait_timeout`` wall s have passed, so the same
  scenario flies the same setpoints run after run. The mission's clock is then vehicle time too; only its
  link watchdogs (heartbeat, telemetry age) stay on the wall clock, and it steps by itself only when the
  vehicle has been silent for ``LOCKSTEP_STALL`` wall s.

The clocks act on the app through :class:`ClockedApp`. Inside the math, time is always the message stamps.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Coroutine
from typing import Any, Protocol

from offboard.app.frames import FrameResult
from offboard.app.link import MavLink
from offboard.app.lockstep import LockstepSchedule, marker_echo
from offboard.app.settings import AppSettings
from offboard.app.telemetry import Telemetry
from offboard.core.features import LineFeatures
from offboard.core.mission import OffboardMission

log = logging.getLogger(__name__)

MISSION_PERIOD = 0.05  # s between mission steps (vehicle time in lockstep), plus one per ACK/PARAM (/heartbeat
# outside lockstep)
LOCKSTEP_STALL = 2.0  # wall s without a marker after which, in lockstep, the mission steps by itself (watchdogs)
IDLE_POLL = 0.05  # wall s: outside the streaming phases the control loop waits this long for the mission
KEEPALIVE = 0.1  # wall s: with the vehicle's clock, stream at least this often (start, telemetry gaps)


class Wakeup:
    """A level-triggered wake-up with a timeout and no task per wait.

    (``asyncio.wait_for(event.wait(), t)`` can swallow a cancellation on Python < 3.12 when the timeout
    and the cancel coincide, which left a task running after shutdown.)
    """

    def __init__(self) -> None:
        self._flag = False
        self._fut: asyncio.Future[None] | None = None

    def set(self) -> None:
        self._flag = True
        if self._fut is not None and not self._fut.done():
            self._fut.set_result(None)

    async def wait(self, timeout: float) -> None:
        """Return when set (clearing it) or after ``timeout`` s; cancellation propagates."""
        if not self._flag and timeout > 0:
            loop = asyncio.get_running_loop()
            fut = self._fut = loop.create_future()
            handle = loop.call_later(timeout, _resolve, fut)
            try:
                await fut
            finally:
                handle.cancel()
                self._fut = None
        self._flag = False


def _resolve(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)


class ClockedApp(Protocol):
    """The app as its clock sees it (``offboard.app.app.OffboardApp``)."""

    loop: asyncio.AbstractEventLoop
    link: MavLink
    mission: OffboardMission
    telemetry: Telemetry
    aborted: str | None  # why the app stopped sending (a second stop), or None
    new_features: bool  # features were used since the last control step
    last_control_wall: float  # loop time of the last setpoint sent (-inf: none yet)
    last_control_vt: float | None  # vehicle time of the last setpoint sent
    state_trigger: float | None  # perf_counter of the newest state not answered yet (latency)
    frame_trigger: float | None  # perf_counter of the newest frame not answered yet (latency)

    def control_step(self) -> bool:
        """One control step; True if it sent a setpoint."""

    def mission_step(self) -> None:
        """One mission step (its commands go out at once)."""

    def wake_mission(self) -> None:
        """The mission steps soon (an ACK, a parameter, a stop, the end)."""

    def use_features(self, result: FrameResult) -> None:
        """The latest features from now on."""

    def record_event(self, kind: str, **fields: Any) -> None: ...


class AppClock:
    """What the three clocks answer (the no-op hooks and defaults are the wall and vehicle clocks': the
    mission on the loop's clock, stepped by the mission task)."""

    heartbeat_steps_mission = True  # a heartbeat's arrival wakes the mission
    mission_wait = MISSION_PERIOD  # wall s the mission task waits between its steps (or a wake-up)
    frame_wait_timeouts = 0  # markers answered without an announced frame's features (lockstep)

    def __init__(self, app: ClockedApp, settings: AppSettings) -> None:
        self.app = app
        self.settings = settings
        self.t_start = 0.0  # loop time the app started

    def start(self, t_start: float) -> None:
        self.t_start = t_start

    def mission_now(self) -> float:
        """The mission's ``now`` (phase times, command timeouts)."""
        return self.app.loop.time()

    def features_time(self, features: LineFeatures) -> float:
        """The mission clock's time of usable features (for their age)."""
        return self.app.loop.time()

    def mission_steps_here(self) -> bool:
        """Whether the mission task steps the mission now (else the markers' answers do)."""
        return True

    def request_mission_step(self) -> None:
        """An ACK, a parameter or a stop came (the mission task is woken as well)."""

    def on_state_sample(self) -> None:
        """A state message (attitude, IMU, odometry) was handed to the estimator."""

    def on_step_marker(self, t: float) -> None:
        """SYSTEM_TIME of vehicle time ``t``: the built-in sim's end-of-step marker in lockstep."""

    def on_camera_trigger(self, seq: int, t: float) -> None:
        """CAMERA_TRIGGER: frame ``seq`` of vehicle time ``t`` exists."""

    def on_features(self, result: FrameResult) -> None:
        """New features from the feature source."""
        raise NotImplementedError

    def control_task(self) -> Coroutine[Any, Any, None] | None:
        """The control loop to run as a task (None: control steps happen elsewhere)."""
        raise NotImplementedError

    def finish(self) -> int:
        """The run is over; returns how many announced frames were not due by the last answer (lockstep)."""
        return 0


class _PacedClock(AppClock):
    """A control loop of its own: a step when :meth:`_control_due` says so, woken at :meth:`_control_deadline`
    or by new features (and new state, with the vehicle's clock)."""

    def __init__(self, app: ClockedApp, settings: AppSettings) -> None:
        super().__init__(app, settings)
        self.period = 1.0 / settings.control_rate_hz
        self.wake_control = Wakeup()

    def on_features(self, result: FrameResult) -> None:
        self.app.use_features(result)
        self.wake_control.set()

    def control_task(self) -> Coroutine[Any, Any, None] | None:
        return self._control_loop()

    def _control_start(self, now: float) -> None:
        """The control loop starts at loop time ``now``."""

    def _control_deadline(self) -> float:
        """Loop time to wake up at while streaming (unless woken earlier)."""
        raise NotImplementedError

    def _control_idle(self, now: float) -> None:
        """Nothing is streamed at loop time ``now``."""

    def _control_due(self, now: float) -> bool:
        """Whether a control step is due at loop time ``now`` (streaming)."""
        raise NotImplementedError

    async def _control_loop(self) -> None:
        app, loop = self.app, self.app.loop
        self._control_start(loop.time())
        while True:
            deadline = self._control_deadline() if app.mission.streaming else loop.time() + IDLE_POLL
            await self.wake_control.wait(deadline - loop.time())
            now = loop.time()
            if not app.mission.streaming:
                self._control_idle(now)
                app.state_trigger = app.frame_trigger = None
                continue
            if self._control_due(now):
                app.control_step()


class WallClock(_PacedClock):
    def __init__(self, app: ClockedApp, settings: AppSettings) -> None:
        super().__init__(app, settings)
        self._next_tick = -math.inf  # loop time of the next timer step

    def on_features(self, result: FrameResult) -> None:
        self.app.use_features(result)
        if self.app.mission.streaming:
            self.app.control_step()  # at once: one wake-up less per frame
        else:
            self.wake_control.set()

    def _control_start(self, now: float) -> None:
        self._next_tick = now

    def _control_deadline(self) -> float:
        return self._next_tick

    def _control_idle(self, now: float) -> None:
        self._next_tick = now + self.period

    def _control_due(self, now: float) -> bool:
        due = self.app.new_features
        if now >= self._next_tick:
            due = True
            self._next_tick += self.period
            if self._next_tick < now:  # fell behind (GC, slow step): do not burst to catch up
                self._next_tick = now + self.period
        return due


class VehicleClock(_PacedClock):
    def on_state_sample(self) -> None:
        self.wake_control.set()

    def _control_deadline(self) -> float:
        return max(self.app.last_control_wall, self.app.loop.time() - KEEPALIVE) + KEEPALIVE

    def _control_due(self, now: float) -> bool:
        app = self.app
        vt, last_vt = app.telemetry.vehicle_time, app.last_control_vt
        due = vt is not None and (last_vt is None or vt - last_vt >= self.period - 1e-6)
        return due or app.new_features or now - app.last_control_wall >= KEEPALIVE


class LockstepClock(AppClock):
    heartbeat_steps_mission = False  # keepalive heartbeats come at wall-clock points of the stream
    mission_wait = LOCKSTEP_STALL / 4

    def __init__(self, app: ClockedApp, settings: AppSettings, *, frames: bool) -> None:
        super().__init__(app, settings)
        self.frames = frames  # the app has a feature source: announced frames are waited for
        self.schedule = LockstepSchedule(settings.frame_latency, MISSION_PERIOD)
        self.frame_wait_timeouts = 0
        self._marker_wall = -math.inf  # loop time the newest marker arrived
        self._waiting = False  # the newest marker waits for an announced frame's features (the link is held)
        self._frame_wait: asyncio.TimerHandle | None = None  # ... until this wall-clock safety timeout

    def mission_now(self) -> float:
        """The newest marker's vehicle time (phase times and command timeouts in sim time, so that a run is
        reproducible; wall seconds since the start before the first marker)."""
        t = self.schedule.marker_time
        return t if t is not None else self.app.loop.time() - self.t_start

    def features_time(self, features: LineFeatures) -> float:
        return features.t

    def mission_steps_here(self) -> bool:
        return self.app.loop.time() - max(self._marker_wall, self.t_start) > LOCKSTEP_STALL

    def request_mission_step(self) -> None:
        self.schedule.request_mission_step()

    def control_task(self) -> Coroutine[Any, Any, None] | None:
        return None

    def on_step_marker(self, t: float) -> None:
        """Answered at once, unless a frame announced for a time <= ``t - frame_latency`` has no features yet:
        then when they are in, or after ``frame_wait_timeout`` s."""
        if not self.schedule.marker(t):
            return
        app = self.app
        self._marker_wall = app.loop.time()
        app.state_trigger = time.perf_counter()
        if self.schedule.waits():
            self._waiting = True
            # nothing after the marker may count in its answer (a sim running a block ahead sends on)
            app.link.hold()
            if self._frame_wait is None:  # (a sim running on in real time sends markers while we wait)
                self._frame_wait = app.loop.call_later(self.settings.frame_wait_timeout, self._frame_wait_expired)
            return
        self._answer()

    def on_camera_trigger(self, seq: int, t: float) -> None:
        if self.frames:
            self.schedule.announced(seq, t)

    def on_features(self, result: FrameResult) -> None:
        """Queued: used from the answer to the first marker at or after the frame's time + frame_latency (a
        sim running a block ahead may already be past it: the answer to marker t_k sees frames up to t_k)."""
        self.schedule.features_in(result)
        if self._waiting and not self.schedule.waits():
            self._answer()

    def finish(self) -> int:
        """Frames not due by the last answer (the sim a block ahead, a camera latency) are left out of the
        records, whether or not their features came in before the end, so the records do not depend on that
        race."""
        if self._frame_wait is not None:
            self._frame_wait.cancel()
        return self.schedule.not_due()

    def _frame_wait_expired(self) -> None:
        self._frame_wait = None
        if not self._waiting:
            return
        self.frame_wait_timeouts += 1
        late = self.schedule.give_up()
        log.warning("lockstep: no features of frame(s) %s after %.2f s: going on without them (%d so far)",
                    late, self.settings.frame_wait_timeout, self.frame_wait_timeouts)
        self.app.record_event("frame_wait_timeout", text=f"no features of frame(s) {late}", seq=late,
                              t=self.schedule.marker_time)
        self._answer()

    def _answer(self) -> None:
        """The newest marker's answer: the features due, the mission's step when due (its commands act at this
        marker), then the control step, or the marker's echo."""
        app = self.app
        held = self._waiting  # it held the link (on_step_marker)
        self._waiting = False
        if self._frame_wait is not None:
            self._frame_wait.cancel()
            self._frame_wait = None
        t = self.schedule.marker_time
        assert t is not None
        try:
            for result in self.schedule.due_features():
                app.use_features(result)
            m = app.mission
            if not m.done and app.aborted is None and self.schedule.mission_step_due():
                app.mission_step()
                if m.done:
                    app.wake_mission()
            if m.done or app.aborted is not None:
                return
            if not (m.streaming and app.control_step()):
                # no setpoint (outside the streaming phases, or refused): release the step with the marker's
                # echo, which is no setpoint (a vehicle switched to OFFBOARD meanwhile gets none; docs/sim.md)
                app.link.send(marker_echo(app.link.mav, t))
        finally:
            if held:  # what came after the marker, in order (a marker in it may hold again)
                app.link.resume()


def make_clock(app: ClockedApp, settings: AppSettings, *, frames: bool) -> AppClock:
    """The clock of ``settings.clock``; ``frames``: the app has a feature source."""
    if settings.clock == "lockstep":
        return LockstepClock(app, settings, frames=frames)
    if settings.clock == "vehicle":
        return VehicleClock(app, settings)
    return WallClock(app, settings)

