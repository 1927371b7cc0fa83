"""The app's side of the built-in sim's lockstep (the contract: ``sim_bridge.clock``'s docstring, docs/sim.md).

The sim ends every block of sim time ``t_k`` with an end-of-step marker, SYSTEM_TIME(time_boot_ms = t_k), and
waits for its answer: a setpoint stamped ``t_k`` in the streaming phases, else the marker's echo,
SYSTEM_TIME(time_unix_usec = 0, time_boot_ms = t_k), which releases the step without being a setpoint.
:class:`LockstepSchedule` is what the answer to marker ``t_k`` depends on, kept so that it depends only on
what came before the marker:

- the frames the vehicle announced with CAMERA_TRIGGER whose features are due by ``t_k`` (frame time +
  ``frame_latency`` <= ``t_k``) and not in yet: the answer waits for them (:meth:`LockstepSchedule.waits`);
- the features that are in, used from the first answer at or after their frame's time + ``frame_latency``
  (:meth:`LockstepSchedule.due_features`), never earlier, whatever the sim (running a block ahead) sent since;
- the mission's step, due every ``mission_period`` of vehicle time and after an ACK or a parameter
  (:meth:`LockstepSchedule.mission_step_due`): its commands act at the marker it answers.

Pure bookkeeping: ``offboard.app.clock.LockstepClock`` holds the link and the wall-clock timeout around it.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

from offboard.app.frames import FrameResult

TIME_EPS = 1e-9  # s: vehicle times closer than this are the same instant (stamps are whole us or ms)


def marker_echo(mav: Any, t: float) -> Any:
    """The echo of the marker of vehicle time ``t`` (``mav``: the link's pymavlink encoder)."""
    return mav.system_time_encode(0, round(t * 1000.0))


class LockstepSchedule:
    def __init__(self, frame_latency: float, mission_period: float) -> None:
        self.frame_latency = frame_latency
        self.mission_period = mission_period
        self.marker_time: float | None = None  # the newest marker's vehicle time
        self._triggers: deque[tuple[int, float]] = deque()  # announced frames (seq, t) whose features are not in
        self._frames_done: tuple[int | None, float] = (None, -math.inf)  # (seq, t) of the newest features in
        self._features: deque[FrameResult] = deque()  # in, not used yet
        self._mission_due = True  # step the mission at the next marker (start, ACK, parameter, stop)
        self._mission_next = -math.inf  # vehicle time of the next periodic mission step

    def marker(self, t: float) -> bool:
        """A marker of time ``t`` arrived; False if it is not newer than the last one (nothing to answer)."""
        if self.marker_time is not None and t <= self.marker_time:
            return False
        self.marker_time = t
        return True

    def announced(self, seq: int, t: float) -> None:
        """CAMERA_TRIGGER: frame ``seq`` of vehicle time ``t`` exists (unless its features are in already:
        the trigger may come after the frame itself, on another socket)."""
        done_seq, done_t = self._frames_done
        if not ((done_seq is not None and seq <= done_seq) or t <= done_t + TIME_EPS):
            self._triggers.append((seq, t))

    def features_in(self, result: FrameResult) -> None:
        """The features of a frame are in: queued for their due time; the frames announced up to it are done."""
        self._features.append(result)
        seq, t = result.seq, result.features.t
        self._frames_done = (seq, t)
        trig = self._triggers
        while trig and ((seq is not None and trig[0][0] <= seq) or trig[0][1] <= t + TIME_EPS):
            trig.popleft()

    def _pending(self, t: float) -> bool:
        return bool(self._triggers) and self._triggers[0][1] + self.frame_latency <= t + TIME_EPS

    def waits(self) -> bool:
        """The newest marker's answer waits: a frame due by its time has no features yet."""
        return self.marker_time is not None and self._pending(self.marker_time)

    def give_up(self) -> list[int]:
        """The frames the newest marker waits for, forgotten (their features took too long): their seqs."""
        late = []
        while self.waits():
            late.append(self._triggers.popleft()[0])
        return late

    def due_features(self) -> list[FrameResult]:
        """The features due by the newest marker (frames up to its time - ``frame_latency``), oldest first."""
        q = self._features
        due = []
        if self.marker_time is not None:
            while q and q[0].features.t + self.frame_latency <= self.marker_time + TIME_EPS:
                due.append(q.popleft())
        return due

    def request_mission_step(self) -> None:
        """The mission steps at the next marker (an ACK, a parameter or a stop came)."""
        self._mission_due = True

    def mission_step_due(self) -> bool:
        """Whether the mission steps in the newest marker's answer (then the next periodic one is scheduled)."""
        t = self.marker_time
        if t is None or not (self._mission_due or t >= self._mission_next - TIME_EPS):
            return False
        self._mission_due = False
        self._mission_next = t + self.mission_period
        return True

    def not_due(self) -> int:
        """Announced frames whose features were not due by the newest marker (in or not)."""
        return len(self._triggers) + len(self._features)
