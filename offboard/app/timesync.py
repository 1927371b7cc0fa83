"""Host-to-vehicle clock mapping from MAVLink TIMESYNC round trips (the PX4 convention).

Request: ``TIMESYNC(tc1=0, ts1=host time ns)``; the vehicle answers ``TIMESYNC(tc1=vehicle time ns,
ts1=echoed)``. With ``t_send = ts1`` and ``t_recv`` the host time the reply arrived, the vehicle stamped
``tc1`` about halfway through the round trip, so

    offset = tc1 - (t_send + t_recv) / 2        (vehicle minus host, ns; error at most RTT / 2)

:class:`TimesyncEstimator` is pure (host times are passed in): it rejects round trips longer than
``outlier_factor`` times the running minimum (queueing, a busy vehicle), keeps a window of the accepted
ones and reports the offset of the minimum-RTT sample in that window (the one with the smallest error
bound; the window bounds what clock drift adds). A run of replies that disagree with the estimate by
more than ``reset_ns`` (a vehicle reboot) restarts it. :class:`VehicleClock` maps host time (s) to
vehicle time (s, the clock of the message timestamps), or None while the estimate is not valid.

:class:`TimesyncResponder` answers the vehicle's own requests the same way, as a companion must (PX4 and
ArduPilot send them to estimate the companion's clock; MAVSDK answers them too): a request ``tc1 = 0``
gets ``TIMESYNC(tc1 = host time ns, ts1 = echoed)`` at once.

:class:`TimesyncSource` is the app side: a feature-source wrapper that ``run_app`` hands its link
(``attach_link``); while it is iterated it sends requests on that link (every ``fast_period`` s until
``fast_count`` replies are in, then every ``period`` s) and feeds the replies to the estimator.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import deque
from collections.abc import AsyncIterable, AsyncIterator, Callable
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

log = logging.getLogger(__name__)

T = TypeVar("T")


class TimesyncLink(Protocol):
    """What the exchange needs of the app's link (:class:`offboard.app.link.MavLink`). Messages are
    pymavlink's (``get_type()``, ``tc1``, ``ts1``), and ``mav`` is its encoder (``timesync_encode``)."""

    mav: Any

    def send(self, msg: Any) -> None: ...

    def add_listener(self, fn: Callable[[Any], None]) -> None: ...

    def remove_listener(self, fn: Callable[[Any], None]) -> None: ...


class Stamped(Protocol):
    """A frame with its vehicle-clock time ``t`` (s)."""

    @property
    def t(self) -> float: ...


F = TypeVar("F", bound=Stamped)


@dataclass(frozen=True)
class TimesyncSample:
    t_send: int  # host ns
    t_recv: int  # host ns
    tc1: int  # vehicle ns

    @property
    def rtt(self) -> int:
        return self.t_recv - self.t_send

    @property
    def offset(self) -> float:
        return self.tc1 - (self.t_send + self.t_recv) / 2.0


class TimesyncEstimator:
    """Vehicle-minus-host clock offset from TIMESYNC round trips (all times integer ns of the host clock)."""

    def __init__(
        self,
        *,
        window: int = 10,
        outlier_factor: float = 3.0,
        outlier_slack_ns: int = 1_000_000,
        rtt_history: int = 30,
        max_rtt_ns: int = 500_000_000,
        max_age_ns: int = 10_000_000_000,
        reset_ns: int = 100_000_000,
        reset_count: int = 3,
        pending: int = 64,
    ) -> None:
        self.window = window
        self.outlier_factor = outlier_factor
        self.outlier_slack_ns = outlier_slack_ns
        self.max_rtt_ns = max_rtt_ns
        self.max_age_ns = max_age_ns
        self.reset_ns = reset_ns
        self.reset_count = reset_count
        self._samples: deque[TimesyncSample] = deque(maxlen=window)
        self._rtts: deque[int] = deque(maxlen=rtt_history)  # every plausible RTT, accepted or not
        self._pending: deque[int] = deque(maxlen=pending)  # ts1 of requests not answered yet
        self._disagree = 0
        self.accepted = 0
        self.rejected = 0
        self.resets = 0

    # -- exchanges ----------------------------------------------------------------------------------
    def request(self, t_send: int) -> int:
        """Note a request sent at host time ``t_send`` (ns); returns the ``ts1`` to send."""
        self._pending.append(int(t_send))
        return int(t_send)

    def on_reply(self, tc1: int, ts1: int, t_recv: int) -> bool:
        """A reply (``tc1`` != 0) that arrived at host time ``t_recv``; True if it was used."""
        if tc1 == 0 or ts1 not in self._pending:  # a request, or not an answer to us
            return False
        self._pending.remove(ts1)
        s = TimesyncSample(int(ts1), int(t_recv), int(tc1))
        if s.rtt < 0 or s.rtt > self.max_rtt_ns:
            self.rejected += 1
            return False
        self._rtts.append(s.rtt)
        floor = min(self._rtts)
        if s.rtt > max(self.outlier_factor * floor, floor + self.outlier_slack_ns):
            self.rejected += 1
            return False
        best = self._best()
        if best is not None and abs(s.offset - best.offset) > self.reset_ns + s.rtt:
            self._disagree += 1
            if self._disagree < self.reset_count:
                self.rejected += 1
                return False
            log.warning("timesync: vehicle clock jumped by %.3f s; restarting the estimate",
                        (s.offset - best.offset) * 1e-9)
            self._samples.clear()
            self._rtts.clear()
            self._rtts.append(s.rtt)
            self.resets += 1
        self._disagree = 0
        self._samples.append(s)
        self.accepted += 1
        return True

    # -- estimate -----------------------------------------------------------------------------------
    def _best(self) -> TimesyncSample | None:
        return min(self._samples, key=lambda s: s.rtt) if self._samples else None

    def valid(self, now: int | None = None) -> bool:
        """An estimate exists (and, given host ``now`` ns, its newest sample is younger than ``max_age_ns``)."""
        if not self._samples:
            return False
        return now is None or now - self._samples[-1].t_recv <= self.max_age_ns

    @property
    def offset_ns(self) -> float | None:
        best = self._best()
        return None if best is None else best.offset

    @property
    def rtt_ns(self) -> int | None:
        """Round trip of the sample the offset comes from (the error bound is half of it)."""
        best = self._best()
        return None if best is None else best.rtt

    def vehicle_ns(self, host_ns: int) -> float | None:
        if not self.valid(host_ns):
            return None
        return host_ns + self.offset_ns  # type: ignore[operator]


class VehicleClock:
    """Vehicle time (s) from host time (s on ``host``'s clock, ``time.monotonic`` by default)."""

    def __init__(self, estimator: TimesyncEstimator, host: Callable[[], float] = time.monotonic) -> None:
        self.estimator = estimator
        self.host = host

    def now(self, host_time: float | None = None) -> float | None:
        """Vehicle time at ``host_time`` (s; default: now), or None while there is no valid estimate."""
        h = self.host() if host_time is None else host_time
        v = self.estimator.vehicle_ns(round(h * 1e9))
        return None if v is None else v * 1e-9


class TimesyncResponder:
    """Link listener answering TIMESYNC requests (``tc1 == 0``) with our ``host_ns()`` clock."""

    def __init__(self, link: TimesyncLink, host_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.link = link
        self.host_ns = host_ns
        self.answered = 0

    def __call__(self, msg: Any) -> None:
        if msg.get_type() == "TIMESYNC" and msg.tc1 == 0:
            self.link.send(self.link.mav.timesync_encode(self.host_ns(), msg.ts1))
            self.answered += 1


class TimesyncSource(Generic[T]):
    """Feature-source wrapper running the TIMESYNC exchange on the app's link while it is iterated.

    ``run_app`` calls ``attach_link(link)`` (an :class:`offboard.app.link.MavLink`) before it iterates the
    feature source. Host times are ``host_ns()`` (``time.monotonic_ns``, the clock :class:`VehicleClock`
    reads in seconds), taken when the request is sent and when the reply is dispatched.
    """

    def __init__(
        self,
        inner: AsyncIterable[T],
        estimator: TimesyncEstimator,
        *,
        period: float = 1.0,
        fast_period: float = 0.1,
        fast_count: int = 10,
        host_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.inner = inner
        self.estimator = estimator
        self.period = period
        self.fast_period = fast_period
        self.fast_count = fast_count
        self.host_ns = host_ns
        self.link: TimesyncLink | None = None
        self.sent = 0

    def attach_link(self, link: TimesyncLink) -> None:
        self.link = link
        link.add_listener(self._on_message)

    def _on_message(self, msg: Any) -> None:
        if msg.get_type() == "TIMESYNC" and msg.tc1 != 0:
            self.estimator.on_reply(int(msg.tc1), int(msg.ts1), self.host_ns())

    async def run_sync(self, link: TimesyncLink) -> None:
        """Send requests on ``link`` until cancelled (faster until ``fast_count`` replies were accepted)."""
        while True:
            ts1 = self.estimator.request(self.host_ns())
            link.send(link.mav.timesync_encode(0, ts1))
            self.sent += 1
            await asyncio.sleep(self.fast_period if self.estimator.accepted < self.fast_count else self.period)

    async def _iterate(self) -> AsyncIterator[T]:
        link = self.link
        task = None
        if link is not None:
            task = asyncio.create_task(self.run_sync(link), name="timesync")
        else:
            log.warning("timesync: no link attached; the vehicle clock stays unknown")
        try:
            async for item in self.inner:
                yield item
        finally:
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
            if link is not None:
                link.remove_listener(self._on_message)

    def __aiter__(self) -> AsyncIterator[T]:
        return self._iterate()


async def synced_frames(frames: AsyncIterable[F]) -> AsyncIterator[F]:
    """Drop frames stamped before the clock was valid (``t`` not finite: see :func:`frame_clock`)."""
    async for frame in frames:
        if frame.t == frame.t and abs(frame.t) != float("inf"):
            yield frame


def frame_clock(clock: VehicleClock) -> Callable[[], float]:
    """``clock.now()`` for ``videocapture_frames(clock=...)``: NaN while unknown (:func:`synced_frames` drops those)."""

    def now() -> float:
        t = clock.now()
        return float("nan") if t is None else t

    return now
