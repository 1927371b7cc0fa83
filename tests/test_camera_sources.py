"""The extractor on video files through OpenCV VideoCapture, as the app reads a camera."""

import asyncio

import cv2
import numpy as np
import pytest

from offboard.app.camera_sources import videocapture_frames
from offboard.app.frames import camera_stream_frames, extract_in_thread, extractor_function
from offboard.core import frame_wire
from offboard.core.camera import CameraConfig
from offboard.core.config import ConfigError, Fields
from offboard.core.features import LineFeatures, exact_features
from offboard.core.geometry import euler_to_rot
from offboard.core.scenario import load_scenario
from offboard.core.scene import StripeConfig
from offboard.core.vision import ExtractorConfig, LineExtractor
from sim_bridge.renderer import Renderer

FPS = 30.0


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """20 frames rendered along a path above the paper's lines, written losslessly (FFV1) and lossy (MJPG)."""
    sc = load_scenario("paper_ideal_pixels")
    camera = CameraConfig.from_fields(Fields(sc.raw["camera"], "camera"))
    stripes = StripeConfig.from_fields(Fields(sc.raw["stripes"], "stripes"))
    renderer = Renderer(camera, stripes, seed=3)
    poses = [(np.array([0.2 * k, 1.5 - 0.05 * k, -3.0 + 0.03 * k]), euler_to_rot(0.05, -0.03, 0.1 - 0.01 * k))
             for k in range(20)]
    frames = [renderer.render(p, r, sc.lines, k) for k, (p, r) in enumerate(poses)]
    paths = {}
    for codec in ("FFV1", "MJPG"):
        path = tmp_path_factory.mktemp("video") / f"flight_{codec}.avi"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), FPS, (camera.width, camera.height),
                                 isColor=False)
        assert writer.isOpened()
        for f in frames:
            writer.write(f)
        writer.release()
        paths[codec] = path
    extractor = LineExtractor(camera, ExtractorConfig.for_target(camera, stripes, len(sc.lines)))
    return sc, camera, stripes, poses, frames, paths, extractor


def _features_from_file(path, extractor, offset=0.0):
    """(seq, features) per extracted frame; the pipeline keeps the newest frame, so some may be skipped."""
    async def main():
        frames = videocapture_frames(str(path), time_offset=offset)
        return [(r.seq, r.features) async for r in extract_in_thread(frames, extractor_function(extractor))]

    extractor.reset()
    return asyncio.run(main())


def _angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.abs(np.sum(a * b, axis=-1)), -1.0, 1.0)))


def test_a_lossless_video_gives_the_features_of_the_frames_themselves(flight):
    sc, camera, stripes, poses, frames, paths, extractor = flight
    from_file = _features_from_file(paths["FFV1"], extractor, offset=100.0)
    assert len(from_file) >= 5 and from_file[-1][0] == len(frames) - 1  # the last frame is never dropped
    direct = LineExtractor(camera, ExtractorConfig.for_target(camera, stripes, len(sc.lines)))
    for k, feat in from_file:
        frame, (p, r) = frames[k], poses[k]
        assert isinstance(feat, LineFeatures)
        assert feat.t == pytest.approx(100.0 + k / FPS, abs=1e-6)  # container time + offset
        np.testing.assert_allclose(feat.h, direct.extract(frame, feat.t).h, atol=1e-4)
        exact = exact_features(sc.lines, p, r, feat.t)
        assert _angle_deg(feat.h, exact.h).max() < 0.2
        assert _angle_deg(feat.U, exact.U) < 0.3


def test_a_compressed_video_still_gives_usable_features(flight):
    sc, _, _, poses, _, paths, extractor = flight
    from_file = _features_from_file(paths["MJPG"], extractor)
    assert all(isinstance(f, LineFeatures) for _, f in from_file)
    errors = [_angle_deg(f.h, exact_features(sc.lines, *poses[k], 0.0).h).max() for k, f in from_file]
    assert np.median(errors) < 0.5


def test_missing_file_and_live_source_without_clock_are_refused(tmp_path):
    async def first(gen):
        async for item in gen:
            return item

    with pytest.raises(ConfigError, match="no such video file"):
        asyncio.run(first(videocapture_frames(str(tmp_path / "missing.avi"))))
    with pytest.raises(ConfigError, match="needs a clock"):
        asyncio.run(first(videocapture_frames(0)))
    (tmp_path / "garbage.avi").write_bytes(b"not a video at all")
    with pytest.raises(ConfigError, match="cannot open"):
        asyncio.run(first(videocapture_frames(str(tmp_path / "garbage.avi"))))


def test_the_sim_camera_stream_reader_takes_frames_and_names_a_bad_header():
    """offboard.app.frames.camera_stream_frames against a loopback TCP server writing the frame header of
    offboard.core.frame_wire (the one sim_bridge.camera_stream writes): two good frames, then a bad magic."""
    image = np.arange(12, dtype=np.uint8).reshape(3, 4)

    def header(seq: int, magic: bytes = frame_wire.MAGIC) -> bytes:
        return frame_wire.HEADER.pack(magic, frame_wire.VERSION, frame_wire.GRAY8, seq, 1000 * seq, 4, 3, 12)

    async def serve(reader, writer):
        for seq in (1, 2):
            await reader.readexactly(1)  # a credit per frame
            writer.write(header(seq) + (image + seq).tobytes())
        await reader.readexactly(1)
        writer.write(header(3, magic=b"NOPE") + image.tobytes())
        await writer.drain()

    async def main():
        server = await asyncio.start_server(serve, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        got = []
        with pytest.raises(ValueError, match="bad frame header"):
            async for frame in camera_stream_frames("127.0.0.1", port):
                got.append(frame)
        server.close()
        return got

    got = asyncio.run(main())
    assert [(f.seq, f.t) for f in got] == [(1, 0.001), (2, 0.002)]
    assert all(np.array_equal(f.image, image + f.seq) for f in got) and got[0].fmt == frame_wire.GRAY8


def test_a_frame_larger_than_the_configured_camera_is_refused_before_it_is_allocated():
    """A 65535x65535 header (4.3 GB of pixels) from the stream ends it with an error naming both sizes."""
    async def serve(reader, writer):
        await reader.readexactly(1)
        length = 65535 * 65535
        writer.write(frame_wire.HEADER.pack(frame_wire.MAGIC, frame_wire.VERSION, frame_wire.GRAY8, 1, 0, 65535, 65535,
                                            length))
        await writer.drain()
        await asyncio.sleep(0.5)

    async def main():
        server = await asyncio.start_server(serve, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        try:
            with pytest.raises(ValueError, match="a 65535x65535 frame is larger than the configured 640x480 camera"):
                async for _ in camera_stream_frames("127.0.0.1", port, max_size=(640, 480)):
                    pass
        finally:
            server.close()

    asyncio.run(main())
