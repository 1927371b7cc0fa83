"""Camera frames over loopback TCP: the reader asks, the sim answers with its newest frame.

Transport: the sim listens on ``127.0.0.1:<camera_port>`` (TCP, default 14570). Any number of
readers may connect. Flow control is by credit: **the reader sends one byte (any value) for every
frame it is ready to take**; the sim answers each credit with the newest frame that reader has not
had yet - at once if one is waiting, else as soon as the next one is rendered. A slow reader
therefore always gets the freshest frame (gaps in ``seq``), never a backlog; kernel socket buffers
cannot hold stale frames because nothing is sent without a credit. A reader that wants every
frame keeps one credit outstanding (send a byte, read a frame, repeat) or a few.

Each frame is ``HEADER`` (32 bytes, little-endian) followed by ``length`` payload bytes::

    offset size  field
    0      4     magic      b"X4FR"
    4      2     version    1
    6      2     format     1 = GRAY8, 2 = RGB8, 3 = BGR8  (row-major, no padding)
    8      4     seq        frame counter from 0, over all frames rendered (gaps = frames skipped)
    12     8     t_us       sim time of the pose the frame was rendered from, microseconds
    20     4     width      pixels
    24     4     height     pixels
    28     4     length     payload bytes = width * height * channels

Frames are rendered at ``camera_rate_hz`` of sim time from the true pose by a ``frame_source``:
``frame_source(state, t) -> numpy uint8 array (H, W) or (H, W, 3) RGB``. :func:`synthetic_frame_source`
is a test pattern; the renderer (``sim_bridge.renderer``) plugs in the same way. The sim announces
each published frame with a MAVLink CAMERA_TRIGGER (``time_usec`` = ``t_us``, ``seq``) on the API link.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from offboard.core.frame_wire import GRAY8, HEADER, MAGIC, RGB8, VERSION
from offboard.core.vehicle import PlantState

FrameSource = Callable[[PlantState, float], np.ndarray]


@dataclass(frozen=True)
class Frame:
    seq: int
    t_us: int
    width: int
    height: int
    fmt: int
    data: bytes


def encode_frame(seq: int, t_us: int, image: np.ndarray) -> tuple[bytes, memoryview]:
    """The header and the payload of a frame; the payload is a view of ``image``'s bytes (no copy), so the
    image must not be changed afterwards (frame sources return a new array per frame)."""
    img = np.ascontiguousarray(image, dtype=np.uint8)
    if img.ndim == 2:
        fmt = GRAY8
    elif img.ndim == 3 and img.shape[2] == 3:
        fmt = RGB8
    else:
        raise ValueError(f"frame must be (H, W) or (H, W, 3) uint8, got shape {img.shape}")
    header = HEADER.pack(MAGIC, VERSION, fmt, seq, t_us, img.shape[1], img.shape[0], img.nbytes)
    return header, img.data.cast("B")


def parse_header(buf: bytes) -> tuple[int, int, int, int, int, int, int]:
    """(version, format, seq, t_us, width, height, length) of a frame header; ValueError if not one."""
    magic, version, fmt, seq, t_us, width, height, length = HEADER.unpack(buf[: HEADER.size])
    if magic != MAGIC:
        raise ValueError(f"bad frame magic {magic!r}")
    return version, fmt, seq, t_us, width, height, length


async def read_frame(reader: asyncio.StreamReader, writer: asyncio.StreamWriter | None = None) -> Frame:
    """Read one frame from a camera stream (for apps and tests); with ``writer``, ask for it first."""
    if writer is not None:
        writer.write(b"\x01")
        await writer.drain()
    head = await reader.readexactly(HEADER.size)
    _, fmt, seq, t_us, width, height, length = parse_header(head)
    data = await reader.readexactly(length)
    return Frame(seq, t_us, width, height, fmt, data)


def synthetic_frame_source(width: int = 160, height: int = 120) -> FrameSource:
    """A deterministic test pattern that moves with the pose: stripes shifted by x, y and yaw."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)

    def source(state: PlantState, t: float) -> np.ndarray:
        r = state.rotation
        yaw = float(np.arctan2(r[1, 0], r[0, 0]))
        px, py = float(state.position[0]), float(state.position[1])
        c, s = np.cos(yaw), np.sin(yaw)
        u = (xx - width / 2) * c - (yy - height / 2) * s + 40.0 * py
        v = (xx - width / 2) * s + (yy - height / 2) * c + 40.0 * px
        return ((np.sin(u / 6.0) * np.sin(v / 6.0) * 0.5 + 0.5) * 255.0).astype(np.uint8)

    return source


_HIGH_WATER = 8 << 20  # bytes queued in a reader's transport above which frames wait for it to drain


class _Reader:
    """One connected reader: its credits and the newest frame it has not had.

    A frame that finds a credit is written into the reader's transport at once (inside
    :meth:`CameraServer.publish`), so in lockstep it is on its way before the step's marker. Only a
    reader that has let more than ``_HIGH_WATER`` bytes pile up waits, in :meth:`pump`, for its
    transport to drain; meanwhile newer frames replace the waiting one."""

    def __init__(self, writer: asyncio.StreamWriter) -> None:
        self.writer = writer
        self.latest: tuple[bytes, memoryview] | None = None  # (header, payload)
        self.credits = 0
        self.event = asyncio.Event()
        self.sent = 0
        self.task: asyncio.Task[None] | None = None  # pump
        self.handler: asyncio.Task[None] | None = None  # the connection's CameraServer._accept

    def offer(self, packet: tuple[bytes, memoryview]) -> None:
        self.latest = packet  # newest wins
        self._send()

    def grant(self, n: int) -> None:
        self.credits += n
        self._send()

    def _send(self) -> None:
        if self.credits <= 0 or self.latest is None or self.writer.is_closing():
            return
        if self.writer.transport.get_write_buffer_size() > _HIGH_WATER:
            self.event.set()  # pump: drain first
            return
        (header, payload), self.latest = self.latest, None
        self.credits -= 1
        self.writer.write(header)
        self.writer.write(payload)  # sent from the image's memory, copied only if the socket is full
        self.sent += 1

    async def pump(self) -> None:
        try:
            while True:
                await self.event.wait()
                self.event.clear()
                await self.writer.drain()
                self._send()
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            with contextlib.suppress(Exception):
                self.writer.close()


class CameraServer:
    """TCP server for the frame stream (see the module docstring)."""

    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        self.host, self.port = host, port
        self.readers: list[_Reader] = []
        self.server: asyncio.base_events.Server | None = None
        self.seq = 0

    async def start(self) -> int:
        self.server = await asyncio.start_server(self._accept, self.host, self.port)
        self.port = self.server.sockets[0].getsockname()[1]
        return self.port

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        r = _Reader(writer)
        r.handler = asyncio.current_task()
        self.readers.append(r)
        r.task = asyncio.ensure_future(r.pump())
        try:
            while data := await reader.read(4096):  # each byte = one frame credit
                r.grant(len(data))
        except ConnectionError:
            pass
        finally:
            r.task.cancel()
            if r in self.readers:
                self.readers.remove(r)

    @property
    def has_readers(self) -> bool:
        return bool(self.readers)

    def publish(self, t_us: int, image: np.ndarray, seq: int | None = None) -> int:
        """Hand a frame to every reader (written at once to those holding a credit); returns its seq."""
        seq = self.seq if seq is None else seq
        self.seq = seq + 1
        packet = encode_frame(seq, t_us, image)
        for r in list(self.readers):
            r.offer(packet)
        return seq

    async def close(self) -> None:
        handlers = []
        for r in list(self.readers):
            if r.task is not None:
                r.task.cancel()
            r.writer.close()  # the handler's read then sees the end of the stream and returns
            if r.handler is not None:
                handlers.append(r.handler)
        if handlers:
            await asyncio.wait(handlers, timeout=1.0)
        if self.server is not None:
            self.server.close()
            with contextlib.suppress(Exception):
                await self.server.wait_closed()
