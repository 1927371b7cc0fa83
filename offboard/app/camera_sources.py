"""Camera sources other than the built-in simulator's stream: OpenCV VideoCapture (device, file, URL).

Each yields :class:`offboard.app.frames.CameraFrame` objects (``t`` on the vehicle clock, ``seq``, a uint8 image),
so the same ``extract_in_thread(frames, extractor_function(LineExtractor(...)))`` pipeline runs on rendered
frames, video files and live cameras alike.

Frame time:
- a file is stamped with its container time, ``t = time_offset + CAP_PROP_POS_MSEC / 1000`` (the frame's own
  presentation time: replaying a recorded video against a recorded flight lines up with ``time_offset``);
- a live device or URL is stamped at arrival on the clock ``clock()`` you pass (map your host clock to the
  vehicle clock there, e.g. with the offset TIMESYNC measures), minus ``latency`` (exposure to arrival).

Reading happens in a worker thread; a slow consumer gets the newest frame (the pipeline keeps one).
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator, Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import TypeGuard

import cv2
import numpy as np

from offboard.app.frames import CameraFrame
from offboard.core.config import ConfigError

GRAY8 = 1


def parse_source(source: str) -> int | str:
    """``"0"`` -> device 0; anything else is a file path or a URL, passed to VideoCapture as is."""
    return int(source) if source.isdigit() else source


def is_file(source: int | str) -> TypeGuard[str]:
    """A video file (a path, not a device index or a URL)."""
    return isinstance(source, str) and "://" not in source


def check_source(source: int | str) -> None:
    """Refuse a video file that does not exist, before a flight starts."""
    if is_file(source) and not Path(source).is_file():
        raise ConfigError(f"--camera {source!r}: no such video file")


def open_capture(source: int | str) -> cv2.VideoCapture:
    check_source(source)
    cap = cv2.VideoCapture(source)
    if not cap.isOpened():
        raise ConfigError(f"--camera {source!r}: OpenCV cannot open it")
    return cap


def _gray(image: np.ndarray) -> np.ndarray:
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


async def videocapture_frames(
    source: int | str,
    *,
    time_offset: float = 0.0,
    clock: Callable[[], float] | None = None,
    latency: float = 0.0,
    realtime: bool = False,
) -> AsyncIterator[CameraFrame]:
    """Frames from ``cv2.VideoCapture(source)`` until it ends.

    Files use their container time (plus ``time_offset``); with ``realtime`` they are paced at that time,
    otherwise read as fast as the consumer takes them. Devices and URLs need ``clock`` (vehicle time now).
    """
    file = is_file(source)
    if not file and clock is None:
        raise ConfigError(f"camera {source!r}: a live source needs a clock mapping host time to vehicle time")
    cap = open_capture(source)
    start = time.monotonic()
    seq = 0
    reader = ThreadPoolExecutor(max_workers=1, thread_name_prefix="videocapture")
    reading: Future | None = None
    try:
        while True:
            reading = reader.submit(cap.read)
            ok, image = await asyncio.wrap_future(reading)
            if not ok or image is None:
                return
            if file:
                t_file = cap.get(cv2.CAP_PROP_POS_MSEC) / 1e3
                t = time_offset + t_file
                if realtime:
                    delay = start + t_file - time.monotonic()
                    if delay > 0:
                        await asyncio.sleep(delay)
            else:
                assert clock is not None  # a live source has one (checked above)
                t = clock() - latency
            yield CameraFrame(t, seq, _gray(image), GRAY8)
            seq += 1
    finally:
        # never release the capture under a read still running in the worker thread (cancelled mid-read):
        # the worker releases it when that read returns
        if reading is not None and not reading.done():
            reading.add_done_callback(lambda _: cap.release())
        else:
            with contextlib.suppress(Exception):
                cap.release()
        reader.shutdown(wait=False)
