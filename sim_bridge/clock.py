"""Pacing of the sim: real time with a speed factor, or lockstep with the app.

Sim time is an integer count of physics steps (``SimClock.step``), so timestamps are exact and the
same in every run; the wall clock is read only here, to decide *when* to take the next step, never
to decide *what* the step computes.

Lockstep contract (``LockstepGate``)
------------------------------------
The sim advances in blocks of ``lockstep_period`` (a whole number of physics steps). After a block
ending at sim time ``t_k`` it has sent every telemetry message due up to ``t_k``, the ground truth
for ``t_k`` and, on the API link, a ``SYSTEM_TIME`` with ``time_boot_ms = t_k`` as the end-of-step
marker. It then waits until an offboard setpoint *for that step* arrives: SET_ATTITUDE_TARGET or
SET_POSITION_TARGET_LOCAL_NED with ``time_boot_ms >= t_k`` (ms, rounded down) or
SET_ACTUATOR_CONTROL_TARGET with ``time_usec >= t_k`` (us, rounded down to whole ms); a stamp of 0
releases any step. (The lockstep period is at least 1 ms, so the previous step's stamp never counts.)
An app that has no setpoint to send (outside its streaming phases) releases the step with an echo:
SYSTEM_TIME on the API link with ``time_unix_usec = 0`` and ``time_boot_ms >= t_k`` (a stamp of 0 then
only releases t = 0); it is no setpoint, so it does not keep OFFBOARD alive.
Commands and parameter writes that arrive while it waits take effect at ``t_k``.

- Before the first releasing answer (setpoint or echo) ever arrives the sim waits indefinitely at
  t = 0 (the t = 0 telemetry and marker are repeated every wall second), so the start of a run does
  not depend on how long the app takes to start.
- Once attached, if nothing releases a step within ``lockstep_timeout`` wall seconds, the sim
  runs on in real time (speed 1), like a vehicle whose companion has gone quiet - the offboard-loss
  failsafe then acts in sim time - until a releasing setpoint arrives again.

With a lead (``[sim_link] lockstep_lead = 1``) the block after the marker of ``t_k`` needs the answer
to the marker of ``t_k - lockstep_period`` (``SimServer`` pauses the gate there), and input is queued
and handled at block boundaries through that answer (docs/sim.md, Clock).

With the same scenario, seed and a deterministic app, the sequence of states is identical run after
run: nothing in a step depends on wall time, and all input is applied at step boundaries.
"""

from __future__ import annotations

import time
from dataclasses import dataclass


@dataclass
class SimClock:
    dt_us: int  # physics step, microseconds
    step: int = 0

    @property
    def t_us(self) -> int:
        return self.step * self.dt_us

    @property
    def t(self) -> float:
        return self.t_us * 1e-6


class RealTimePacer:
    """Maps sim time to wall time with a speed factor (``speed`` sim seconds per wall second)."""

    def __init__(self, speed: float, wall: float | None = None) -> None:
        if not speed > 0.0:
            raise ValueError(f"speed must be > 0, got {speed}")
        self.speed = speed
        self._wall0 = time.monotonic() if wall is None else wall
        self._sim0 = 0.0

    def rebase(self, sim_t: float) -> None:
        """Restart the mapping at ``sim_t`` now (after a pause, or a change of speed)."""
        self._wall0 = time.monotonic()
        self._sim0 = sim_t

    def delay(self, sim_t: float) -> float:
        """Wall seconds until ``sim_t`` is due (negative: late by that much)."""
        return self._wall0 + (sim_t - self._sim0) / self.speed - time.monotonic()


class LockstepGate:
    """Which setpoint releases the step the sim is paused at (see the module docstring)."""

    def __init__(self) -> None:
        self.paused_at_us: int | None = None
        self.released = False
        self.attached = False  # a setpoint or an echo has arrived at least once
        self.free_running = False  # timed out; running in real time until the app answers again
        self.timeouts = 0
        self.releases = 0

    def pause(self, t_us: int) -> None:
        self.paused_at_us = t_us
        self.released = False

    def offer_ms(self, time_boot_ms: int) -> bool:
        return self._offer(None if time_boot_ms == 0 else time_boot_ms, (self.paused_at_us or 0) // 1000)

    def offer_echo(self, time_boot_ms: int) -> bool:
        """The app's SYSTEM_TIME echo of a marker (no setpoint): releases a step with ``time_boot_ms >= t_k``
        (0 only at t = 0)."""
        return self._offer(time_boot_ms, (self.paused_at_us or 0) // 1000)

    def offer_us(self, time_usec: int) -> bool:
        # a stamp truncated to whole ms (an app that only knows time_boot_ms) still counts
        return self._offer(None if time_usec == 0 else time_usec, (self.paused_at_us or 0) // 1000 * 1000)

    def _offer(self, stamp: int | None, need: int) -> bool:
        self.attached = True
        if self.paused_at_us is None or self.released:
            return False
        if stamp is None or stamp >= need:
            self.released = True
            self.releases += 1
            self.free_running = False
            return True
        return False
