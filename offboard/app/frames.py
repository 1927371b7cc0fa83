"""Frame intake: camera frames from the built-in sim's stream, and their line extraction in a worker thread.

:func:`camera_stream_frames` reads the sim's camera stream (TCP, the header of :mod:`offboard.core.frame_wire`)
into :class:`CameraFrame` objects (``offboard.app.camera_sources`` yields the same from OpenCV sources);
:func:`extract_in_thread` turns frames and an extractor into the :class:`FrameResult` feature source the app
reads.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections.abc import AsyncIterable, AsyncIterator, Callable
from dataclasses import dataclass
from typing import Protocol, TypeVar

import numpy as np

from offboard.app.link import LinkError, is_loopback
from offboard.core import frame_wire
from offboard.core.features import FeaturesLost, LineFeatures

F = TypeVar("F")  # a frame: has ``.t`` (vehicle time), may have ``.seq``


@dataclass(frozen=True)
class FrameResult:
    """A feature result with its frame's bookkeeping (what a feature source may yield)."""

    features: LineFeatures | FeaturesLost
    seq: int | None = None
    t_arrival: float | None = None  # time.perf_counter() when the frame arrived
    extract_ms: float | None = None


async def extract_in_thread(
    frames: AsyncIterable[F], extractor: Callable[[F], LineFeatures | FeaturesLost]
) -> AsyncIterator[FrameResult]:
    """Run ``extractor(frame)`` in a worker thread for each frame (latest frame wins when it is slow).

    A frame needs ``.t`` (vehicle time) and may have ``.seq``; the extractor gets the frame object. The thread
    takes the newest frame from a one-frame slot and hands each result back with one ``call_soon_threadsafe``
    (no executor future per frame: the event loop's share of a frame is then a third smaller); an exception of
    the extractor, or of ``frames``, is raised here. ``extract_ms`` is the extractor's own time.
    """
    loop = asyncio.get_running_loop()
    results: asyncio.Queue[FrameResult | BaseException | None] = asyncio.Queue()  # None: the frames ended
    slot: list[tuple[F, float]] = []  # the newest frame not taken yet, with its time.perf_counter() of arrival
    ended = False  # no more frames will come (the source ended, or the iteration stopped)
    changed = threading.Condition()

    def post(item: FrameResult | BaseException | None) -> None:
        with contextlib.suppress(RuntimeError):  # the loop is closed: nobody is waiting any more
            loop.call_soon_threadsafe(results.put_nowait, item)

    def work() -> None:
        while True:
            with changed:
                while not slot and not ended:
                    changed.wait()
                if not slot:
                    break
                frame, t_arrival = slot.pop()
            t0 = time.perf_counter()
            try:
                features = extractor(frame)
            except BaseException as exc:  # raised in the consumer, as an awaited executor call would
                post(exc)
                return
            post(FrameResult(features, getattr(frame, "seq", None), t_arrival, (time.perf_counter() - t0) * 1e3))
        post(None)

    def end(drop: bool = False) -> None:
        """No more frames; with ``drop`` the one waiting is not extracted either (nobody takes its result)."""
        nonlocal ended
        with changed:
            ended = True
            if drop:
                slot.clear()
            changed.notify()

    async def pump() -> None:
        try:
            async for frame in frames:
                with changed:
                    slot[:] = [(frame, time.perf_counter())]
                    changed.notify()
        except Exception as exc:
            results.put_nowait(exc)
            raise
        finally:
            end()

    threading.Thread(target=work, name="extract", daemon=True).start()
    task = asyncio.create_task(pump())
    try:
        while True:
            item = await results.get()
            if item is None:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        end(drop=True)
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):  # a failure of the frames was raised above
            await task


@dataclass(frozen=True)
class CameraFrame:
    t: float  # vehicle time of the exposure, s
    seq: int
    image: np.ndarray  # (H, W) or (H, W, 3) uint8
    fmt: int


class _CameraProtocol(asyncio.BufferedProtocol):
    """The camera stream read straight into each frame's array (one copy, from the socket), a credit sent
    as soon as a frame is complete (before it is handed on)."""

    def __init__(self, max_size: tuple[int, int] | None = None) -> None:
        self.max_size = max_size  # (width, height) of the configured camera: no larger frame is taken
        self.frames: asyncio.Queue[CameraFrame | BaseException | None] = asyncio.Queue()  # None: stream ended
        self._head = bytearray(frame_wire.HEADER.size)
        self._buf = memoryview(self._head)
        self._pos = 0
        self._frame: tuple[int, int, int, tuple[int, ...], np.ndarray] | None = None  # (seq, t_us, fmt, shape, data)
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        transport.write(b"\x01")  # type: ignore[attr-defined]

    def get_buffer(self, sizehint: int) -> memoryview:
        return self._buf[self._pos :]

    def buffer_updated(self, nbytes: int) -> None:
        self._pos += nbytes
        if self._pos < len(self._buf):
            return
        self._pos = 0
        if self._frame is None:  # a header
            magic, _version, fmt, seq, t_us, width, height, length = frame_wire.HEADER.unpack(self._head)
            channels = frame_wire.CHANNELS.get(fmt)
            error = None
            if magic != frame_wire.MAGIC or channels is None or length != width * height * channels:
                error = f"camera stream: bad frame header {bytes(self._head)!r}"
            elif self.max_size is not None and (width > self.max_size[0] or height > self.max_size[1]):
                error = (f"camera stream: a {width}x{height} frame is larger than the configured "
                         f"{self.max_size[0]}x{self.max_size[1]} camera")  # refused before anything is allocated
            if error is not None:
                self.frames.put_nowait(ValueError(error))
                assert self.transport is not None
                self.transport.close()
                return
            shape: tuple[int, ...] = (height, width) if channels == 1 else (height, width, 3)
            data = np.empty(length, np.uint8)
            self._frame = (seq, t_us, fmt, shape, data)
            self._buf = data.data
            if length:
                return
        seq, t_us, fmt, shape, data = self._frame
        self._frame = None
        self._buf = memoryview(self._head)
        assert self.transport is not None
        self.transport.write(b"\x01")  # ask for the next one before handing this one on
        self.frames.put_nowait(CameraFrame(t_us * 1e-6, seq, data.reshape(shape), fmt))

    def connection_lost(self, exc: Exception | None) -> None:
        self.frames.put_nowait(None)


async def camera_stream_frames(
    host: str, port: int, *, loopback_only: bool = True, max_size: tuple[int, int] | None = None
) -> AsyncIterator[CameraFrame]:
    """Frames from the built-in sim's camera stream (TCP, credit-based: one byte asks for one frame).

    ``max_size`` (width, height), the configured camera's: a larger frame ends the stream with an error that says
    so, before its pixels are allocated (a bad or hostile header cannot make the app allocate gigabytes).

    One credit is kept outstanding: the next frame is requested as soon as one has arrived, so a slow
    consumer gets the newest frame, never a backlog (and in lockstep the sim writes every frame at once).
    Each frame's pixels are read from the socket straight into its array. Ends when the stream closes.
    """
    if loopback_only and not is_loopback(host):
        raise LinkError(f"camera host {host!r} is not a loopback address (loopback_only)")
    loop = asyncio.get_running_loop()
    transport, protocol = await loop.create_connection(lambda: _CameraProtocol(max_size), host, port)
    try:
        while True:
            item = await protocol.frames.get()
            if item is None:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        transport.close()


class Extractor(Protocol):
    """``offboard.core.vision.LineExtractor``: the lines of one image of vehicle time ``t``."""

    def extract(self, frame: np.ndarray, t: float) -> LineFeatures | FeaturesLost: ...


def extractor_function(extractor: Extractor) -> Callable[[CameraFrame], LineFeatures | FeaturesLost]:
    """Adapts an :class:`Extractor` (``extract(image, t)``) to ``extract_in_thread`` over camera frames."""
    return lambda frame: extractor.extract(frame.image, frame.t)
