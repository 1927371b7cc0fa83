import asyncio
import threading
import time
from dataclasses import dataclass

import pytest

from offboard.app.frames import extract_in_thread
from offboard.core.features import FeaturesLost


@dataclass
class Frame:
    t: float
    seq: int


async def _frames(n, period=0.0, fail=None):
    for k in range(n):
        if period:
            await asyncio.sleep(period)
        if fail is not None and k == fail:
            raise OSError("camera gone")
        yield Frame(0.01 * k, k)


def _extract(delay=0.0, fail_at=None):
    def extractor(frame):
        if delay:
            time.sleep(delay)
        if frame.seq == fail_at:
            raise ValueError(f"frame {frame.seq}")
        return FeaturesLost(frame.t, f"frame {frame.seq}")

    return extractor


def _run(frames, extractor):
    async def main():
        return [r async for r in extract_in_thread(frames, extractor)]

    return asyncio.run(main())


def _workers():
    return sum(t.name == "extract" for t in threading.enumerate())


def test_every_frame_of_a_camera_paced_source_is_extracted_in_order():
    """A frame waits in the slot until the thread takes it; only a newer one replaces it (a frame period, 33 ms
    at 30 fps, covers the thread's wake-up on a loaded machine)."""
    results = _run(_frames(20, period=0.033), _extract())
    assert [r.seq for r in results] == list(range(20))
    assert all(r.features.t == pytest.approx(0.01 * r.seq) for r in results)
    assert all(r.t_arrival is not None and 0.0 <= r.extract_ms < 1000.0 for r in results)


def test_a_slow_extractor_gets_the_newest_frame_and_the_last_one():
    results = _run(_frames(40, period=0.001), _extract(delay=0.01))
    seqs = [r.seq for r in results]
    assert seqs == sorted(set(seqs)) and seqs[-1] == 39 and len(seqs) < 40
    assert min(r.extract_ms for r in results) >= 9.0  # the extractor's own time


def test_failures_of_the_extractor_and_of_the_frames_are_raised_to_the_consumer():
    with pytest.raises(ValueError, match="frame 3"):
        _run(_frames(10, period=0.002), _extract(fail_at=3))
    with pytest.raises(OSError, match="camera gone"):
        _run(_frames(10, period=0.002, fail=5), _extract())


def test_the_worker_thread_ends_with_the_iteration():
    before = _workers()

    async def main():
        agen = extract_in_thread(_frames(100, period=0.001), _extract(delay=0.002))
        async for r in agen:
            if r.seq >= 3:
                break
        await agen.aclose()

    asyncio.run(main())
    deadline = time.monotonic() + 2.0
    while _workers() > before and time.monotonic() < deadline:
        time.sleep(0.01)
    assert _workers() == before
