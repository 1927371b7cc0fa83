"""The camera of a simulated vehicle: the renderer's frame of the true pose through the flight code's extractor."""

from __future__ import annotations

import numpy as np

from offboard.core.camera import CameraConfig
from offboard.core.features import FeaturesLost, LineFeatures, WorldLine
from offboard.core.scene import StripeConfig
from offboard.core.vision import ExtractorConfig, LineExtractor
from sim_bridge.renderer import Renderer, frame_index


class PixelFeatureSource:
    """Renders the true pose's frame and extracts its features: the camera of a simulated vehicle.

    ``measure(t, position, rotation)`` renders what the camera sees from the body pose (NED position,
    ``R`` body -> world) and returns the extractor's result stamped ``t`` (the exposure time; delaying
    delivery by ``camera.exposure_latency_s`` is the caller's job). Per-frame noise is seeded from
    ``(seed, t)``, so a run is reproducible.
    """

    def __init__(self, camera: CameraConfig, stripes: StripeConfig, lines: list[WorldLine], seed: int = 0,
                 extractor: ExtractorConfig | None = None) -> None:
        self.camera = camera
        self.lines = list(lines)
        self.renderer = Renderer(camera, stripes, seed)
        self.renderer.check_lines(self.lines)  # a target the renderer cannot draw is a setup error
        if extractor is None:
            extractor = ExtractorConfig.for_target(camera, stripes, len(self.lines))
        self.extractor = LineExtractor(camera, extractor)
        self.last_frame: np.ndarray | None = None

    def measure(self, t: float, position: np.ndarray, rotation: np.ndarray) -> LineFeatures | FeaturesLost:
        try:
            frame = self.renderer.render(position, rotation, self.lines, frame_index(t))
        except ValueError as exc:
            return FeaturesLost(t, f"render failed: {exc}")
        self.last_frame = frame
        return self.extractor.extract(frame, t)
