"""Extractor on rendered frames: accuracy against exact geometry, robustness, tracking, the feature source."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from offboard.core.camera import CameraConfig
from offboard.core.features import FeaturesLost, LineFeatures, WorldLine, exact_features
from offboard.core.geometry import euler_to_rot
from offboard.core.scene import StripeConfig
from offboard.core.vision import ExtractorConfig, LineExtractor
from sim_bridge.harness.pixel_source import PixelFeatureSource
from sim_bridge.renderer import Renderer, parallel_lines

LINES = parallel_lines(2, 2.0)  # y = -1 and y = +1, along world x, on the ground z = 0
DISTORTED = CameraConfig(k1=-0.12, k2=0.02, p1=0.0005, p2=-0.0003)


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), float(a @ b))))


def visible_px(cam: CameraConfig, line: WorldLine, pos: np.ndarray, R: np.ndarray) -> float:
    c, r_wc = cam.camera_pose(pos, R)
    s = np.linspace(-60.0, 60.0, 2401)
    pc = (line.point + s[:, None] * line.direction - c) @ r_wc
    px, front = cam.project(pc)
    ok = front & (pc[:, 2] > 0.05) & cam.in_image(px, 10.0)
    seg = np.linalg.norm(np.diff(px, axis=0), axis=1)
    return float(np.sum(seg[ok[1:] & ok[:-1]]))


def random_poses(cam: CameraConfig, n: int, seed: int, lines: list[WorldLine] = LINES
                 ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Camera 1-6 m above, tilt <= 25 deg, yaw <= 30 deg, both lines visible over >= 150 px."""
    rng = np.random.default_rng(seed)
    out: list[tuple[np.ndarray, np.ndarray]] = []
    while len(out) < n:
        pos = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), -rng.uniform(1.0, 6.0)])
        roll, pitch = rng.uniform(-25, 25, 2)
        if np.hypot(roll, pitch) > 25:
            continue
        R = euler_to_rot(*np.radians([roll, pitch, rng.uniform(-30, 30)]))
        if all(visible_px(cam, ln, pos, R) >= 150.0 for ln in lines):
            out.append((pos, R))
    return out


def errors(f: LineFeatures, lines: list[WorldLine], pos: np.ndarray, R: np.ndarray) -> tuple[list[float], float]:
    truth = exact_features(lines, pos, R, 0.0)
    return [min(angle_deg(h, ht) for ht in truth.h) for h in f.h], angle_deg(f.U, truth.U)


@pytest.mark.parametrize("distorted", [False, True], ids=["pinhole", "distorted"])
@pytest.mark.parametrize("noise", [0.0, 3.0], ids=["clean", "noisy"])
def test_accuracy_over_random_poses(distorted: bool, noise: float) -> None:
    cam = DISTORTED if distorted else CameraConfig()
    st = StripeConfig(noise_sigma=noise, brightness_jitter=0.1 if noise else 0.0)
    ren = Renderer(cam, st, seed=3)
    ex = LineExtractor(cam, ExtractorConfig(expected_lines=2, tracking=False))
    h_err: list[float] = []
    u_err: list[float] = []
    lost = 0
    poses = random_poses(cam, 60, seed=11 + distorted)
    for k, (pos, R) in enumerate(poses):
        f = ex.extract(ren.render(pos, R, LINES, frame=k), 0.0)
        if isinstance(f, FeaturesLost):
            lost += 1
            continue
        assert f.count == 2 and f.confidence.shape == (2,)
        assert np.all((f.confidence > 0) & (f.confidence <= 1))
        eh, eu = errors(f, LINES, pos, R)
        h_err += eh
        u_err.append(eu)
    assert lost <= 1
    # issue #3 goals: median <= 0.1 deg, p99 <= 0.5 deg (measured ~0.01 / ~0.05 deg, see the benchmark)
    assert np.median(h_err) <= 0.1 and np.percentile(h_err, 99) <= 0.5, (np.median(h_err), max(h_err))
    assert np.median(u_err) <= 0.1 and np.percentile(u_err, 99) <= 0.5, (np.median(u_err), max(u_err))
    # regression guard, well inside the goals (the benchmark measures ~0.006 deg and ~0.015 deg)
    assert np.median(h_err) <= 0.03 and np.median(u_err) <= 0.05


def test_sign_convention_and_body_frame() -> None:
    cam = CameraConfig()
    pos, R = np.array([0.5, 0.3, -3.0]), euler_to_rot(0.1, -0.15, 0.3)
    img = Renderer(cam, StripeConfig(), 0).render(pos, R, LINES)
    f = LineExtractor(cam, ExtractorConfig(expected_lines=2)).extract(img, 1.25)
    assert isinstance(f, LineFeatures) and f.t == 1.25
    truth = exact_features(LINES, pos, R, 0.0)
    assert f.U @ truth.U > np.cos(np.radians(0.1))
    for h in f.h:  # each extracted h matches an exact one *with its sign*
        assert max(h @ ht for ht in truth.h) > np.cos(np.radians(0.1))
    assert np.allclose(np.linalg.norm(f.h, axis=1), 1.0) and np.allclose(f.h @ f.U, 0.0, atol=1e-9)


def test_u_sign_follows_the_nose_when_flying_against_the_lines() -> None:
    cam = CameraConfig()
    pos, R = np.array([0.0, 0.2, -3.0]), euler_to_rot(0.05, 0.05, np.radians(170.0))
    img = Renderer(cam, StripeConfig(), 0).render(pos, R, LINES)
    f = LineExtractor(cam, ExtractorConfig(expected_lines=2)).extract(img, 0.0)
    assert isinstance(f, LineFeatures)
    assert f.U[0] > 0.9  # the sign reference is the body x axis
    reversed_lines = [WorldLine(ln.point, -ln.direction) for ln in LINES]
    eh, eu = errors(f, reversed_lines, pos, R)
    assert max(eh) < 0.2 and eu < 0.2


def _frame(cam: CameraConfig, st: StripeConfig, pos: np.ndarray, R: np.ndarray, lines: list[WorldLine] = LINES,
           seed: int = 0) -> np.ndarray:
    return Renderer(cam, st, seed).render(pos, R, lines)


def test_partial_occlusion_of_one_line() -> None:
    cam = CameraConfig()
    st = StripeConfig(noise_sigma=2.0)
    pos, R = np.array([0.0, 0.0, -3.0]), euler_to_rot(0.05, -0.05, 0.1)
    img = _frame(cam, st, pos, R)
    # a dark object covers the lower 55% of the left half of the image (most of one stripe)
    cv2.rectangle(img, (0, 215), (cam.width // 2, cam.height - 1), 40, thickness=-1)
    f = LineExtractor(cam, ExtractorConfig(expected_lines=2)).extract(img, 0.0)
    assert isinstance(f, LineFeatures) and f.count == 2
    eh, eu = errors(f, LINES, pos, R)
    assert max(eh) < 0.2 and eu < 0.3
    assert min(f.confidence) < 0.6 < max(f.confidence)  # the occluded line is the less trusted


def test_lines_leaving_the_image() -> None:
    cam = CameraConfig()
    st = StripeConfig(noise_sigma=2.0)
    ex = LineExtractor(cam, ExtractorConfig(expected_lines=2))
    # low and off to one side: the line at y = +1 is below the camera, the other one out of view
    pos, R = np.array([0.0, 1.3, -1.0]), euler_to_rot(0.0, 0.0, 0.0)
    assert visible_px(cam, LINES[0], pos, R) == 0.0 < visible_px(cam, LINES[1], pos, R)
    for seed in range(12):  # the visible stripe (32 px wide) is found under every noise draw
        f = ex.extract(_frame(cam, st, pos, R, seed=seed), 0.0)
        assert isinstance(f, FeaturesLost) and "1 usable line" in f.reason, (seed, f)
    # three lines, the outer one out of view: the two visible ones are returned
    three = parallel_lines(3, 1.5)
    pos = np.array([0.0, 0.9, -1.2])
    assert visible_px(cam, three[0], pos, R) == 0.0
    f = LineExtractor(cam, ExtractorConfig(expected_lines=3)).extract(_frame(cam, st, pos, R, three), 0.0)
    assert isinstance(f, LineFeatures) and f.count == 2
    eh, eu = errors(f, three, pos, R)
    assert max(eh) < 0.2 and eu < 0.3


def test_spurious_bright_edge_and_non_parallel_stripe_are_rejected() -> None:
    cam = CameraConfig()
    st = StripeConfig(noise_sigma=2.0)
    pos, R = np.array([0.2, 0.1, -3.5]), euler_to_rot(-0.05, 0.08, -0.2)
    img = _frame(cam, st, pos, R)
    # a bright region with a long straight border (a step edge, not a stripe) across the image
    pts = np.array([[0, 300], [640, 140], [640, 480], [0, 480]], np.int32)
    edge_img = img.copy()
    cv2.fillPoly(edge_img, [pts], 200)
    edge_img[np.nonzero(edge_img == 200)] = np.maximum(img[np.nonzero(edge_img == 200)], 170)
    f = LineExtractor(cam, ExtractorConfig(expected_lines=2)).extract(edge_img, 0.0)
    assert isinstance(f, LineFeatures) and f.count == 2
    eh, eu = errors(f, LINES, pos, R)
    assert max(eh) < 0.3 and eu < 0.5
    # three target lines plus a painted bar that is not parallel to them: the bar is rejected
    three = parallel_lines(3, 1.0)
    img3 = _frame(cam, st, pos, R, three)
    cv2.line(img3, (40, 60), (600, 420), 210, thickness=9, lineType=cv2.LINE_AA)
    f = LineExtractor(cam, ExtractorConfig(expected_lines=3)).extract(img3, 0.0)
    assert isinstance(f, LineFeatures) and f.count == 3
    eh, eu = errors(f, three, pos, R)
    assert max(eh) < 0.5 and eu < 0.5


@pytest.mark.parametrize(
    "frame",
    [
        np.zeros((480, 640), np.uint8),
        np.full((480, 640), 128, np.uint8),
        np.zeros((240, 320), np.uint8),
        np.zeros((480, 640), np.float32),
        np.zeros((480, 640, 2), np.uint8),
        np.zeros((0, 0), np.uint8),
        None,
        [[1, 2], [3, 4]],
    ],
    ids=["black", "flat", "wrong-size", "float", "2-channel", "empty", "none", "list"],
)
def test_bad_frames_give_features_lost(frame: object) -> None:
    f = LineExtractor(CameraConfig(), ExtractorConfig(expected_lines=2)).extract(frame, 2.0)
    assert isinstance(f, FeaturesLost) and f.t == 2.0 and f.reason


def test_dark_frame_and_colour_frame() -> None:
    cam = CameraConfig()
    pos, R = np.array([0.0, 0.0, -3.0]), np.eye(3)
    ex = LineExtractor(cam, ExtractorConfig(expected_lines=2))
    dark = _frame(cam, StripeConfig(brightness_gain=0.04, noise_sigma=1.0), pos, R)
    assert isinstance(ex.extract(dark, 0.0), FeaturesLost)
    bgr = cv2.cvtColor(_frame(cam, StripeConfig(), pos, R), cv2.COLOR_GRAY2BGR)
    f = ex.extract(bgr, 0.0)
    assert isinstance(f, LineFeatures) and f.count == 2


def test_dark_stripes_motion_blur_and_hd() -> None:
    pos, R = np.array([0.3, -0.2, -2.5]), euler_to_rot(0.1, 0.05, 0.2)
    cases = [
        (CameraConfig(), StripeConfig(stripe_level=30.0, ground_level=140.0, noise_sigma=2.0)),
        (CameraConfig(), StripeConfig(motion_blur_px=6.0, motion_blur_angle_deg=30.0, noise_sigma=2.0)),
        (DISTORTED.scaled(1280, 720), StripeConfig(noise_sigma=2.0)),
    ]
    for cam, st in cases:
        f = LineExtractor(cam, ExtractorConfig(expected_lines=2, polarity=st.polarity)).extract(
            _frame(cam, st, pos, R), 0.0)
        assert isinstance(f, LineFeatures) and f.count == 2, (cam.width, st)
        eh, eu = errors(f, LINES, pos, R)
        assert max(eh) < 0.1 and eu < 0.2, (cam.width, st, eh, eu)
    # either polarity when asked to detect both
    cam, st = cases[0]
    f = LineExtractor(cam, ExtractorConfig(expected_lines=2, polarity=0)).extract(_frame(cam, st, pos, R), 0.0)
    assert isinstance(f, LineFeatures) and max(errors(f, LINES, pos, R)[0]) < 0.1


def test_tracking_along_a_trajectory() -> None:
    cam = DISTORTED
    st = StripeConfig(noise_sigma=2.0)
    ren = Renderer(cam, st, seed=1)
    ex = LineExtractor(cam, ExtractorConfig(expected_lines=2, tracking=True))
    used, worst_h, worst_u, prev_U = 0, 0.0, 0.0, None
    for k in range(45):
        t = k / 30.0
        pos = np.array([0.5 * t, 0.6 * np.sin(0.8 * t), -3.0 - np.sin(0.5 * t)])
        R = euler_to_rot(np.radians(15 * np.sin(1.5 * t)), np.radians(10 * np.cos(1.1 * t)), np.radians(25 * t))
        f = ex.extract(ren.render(pos, R, LINES, frame=k), t)
        assert isinstance(f, LineFeatures) and f.count == 2, (k, f)
        used += ex.last_used_tracking
        eh, eu = errors(f, LINES, pos, R)
        worst_h, worst_u = max(worst_h, *eh), max(worst_u, eu)
        if prev_U is not None:
            assert f.U @ prev_U > 0.9  # U's sign follows the track
        prev_U = f.U
    assert used >= 40
    assert worst_h < 0.2 and worst_u < 0.3
    # a long gap or a lost frame drops the track (and a fresh detection still works)
    assert isinstance(ex.extract(np.zeros(cam.shape, np.uint8), 10.0), FeaturesLost)
    assert ex._prev == []


def test_pixel_feature_source() -> None:
    cam = DISTORTED
    st = StripeConfig(noise_sigma=2.0)
    a = PixelFeatureSource(cam, st, LINES, seed=4)
    b = PixelFeatureSource(cam, st, LINES, seed=4)
    pos, R = np.array([1.0, 0.4, -4.0]), euler_to_rot(0.05, -0.1, 0.15)
    fa, fb = a.measure(0.5, pos, R), b.measure(0.5, pos, R)
    assert isinstance(fa, LineFeatures) and isinstance(fb, LineFeatures) and fa.t == 0.5
    assert np.array_equal(fa.h, fb.h) and np.array_equal(fa.U, fb.U)
    eh, eu = errors(fa, LINES, pos, R)
    assert max(eh) < 0.1 and eu < 0.2
    assert a.last_frame is not None and a.last_frame.shape == cam.shape
    # looking at the sky (upside down): features lost, no exception
    assert isinstance(a.measure(0.6, pos, euler_to_rot(np.pi, 0.0, 0.0)), FeaturesLost)


def test_close_wide_stripes() -> None:
    # 0.7 m above stripes 0.8 m apart: each 10 cm stripe is ~45 px wide, both edges seed the Hough stage
    cam = CameraConfig()
    lines = parallel_lines(2, 0.8)
    pos, R = np.array([0.0, 0.05, -0.7]), euler_to_rot(0.05, -0.05, 0.1)
    img = _frame(cam, StripeConfig(noise_sigma=2.0), pos, R, lines)
    ex = LineExtractor(cam, ExtractorConfig(expected_lines=2))
    f = ex.extract(img, 0.0)
    assert isinstance(f, LineFeatures) and f.count == 2
    assert all(ln.width_px > 35 for ln in ex.detect(img))
    eh, eu = errors(f, lines, pos, R)
    assert max(eh) < 0.1 and eu < 0.2


def test_extractor_config_for_target() -> None:
    cfg = ExtractorConfig.for_target(CameraConfig(), StripeConfig(stripe_level=20.0, width_m=0.2), 3)
    assert cfg.expected_lines == 3 and cfg.polarity == -1
    assert cfg.max_stripe_px is not None and np.isclose(cfg.max_stripe_px, 320.0 * 0.2 / 0.6)
    # the widest stripe is never taken below 8 px
    assert ExtractorConfig.for_target(CameraConfig(), StripeConfig(width_m=0.005), 2).max_stripe_px == 8.0


def test_pixel_feature_source_refuses_a_target_off_the_ground() -> None:
    bad = [WorldLine(np.array([0.0, -1.0, -0.5]), np.array([1.0, 0.0, 0.0])), LINES[1]]
    with pytest.raises(ValueError, match="ground plane"):
        PixelFeatureSource(CameraConfig(), StripeConfig(), bad)


def test_tilted_mount_gives_body_frame_features() -> None:
    # camera pitched 20 deg toward the nose and rolled 5 deg: the features are still body-frame h_i, U
    from offboard.core.config import Fields

    cam = CameraConfig.from_fields(Fields({"mount_rpy_deg": [5.0, 20.0, 0.0], "k1": -0.05}, "camera"))
    pos, R = np.array([0.0, 0.3, -3.0]), euler_to_rot(0.05, -0.3, 0.2)
    f = LineExtractor(cam, ExtractorConfig(expected_lines=2)).extract(_frame(cam, StripeConfig(), pos, R), 0.0)
    assert isinstance(f, LineFeatures) and f.count == 2
    eh, eu = errors(f, LINES, pos, R)
    assert max(eh) < 0.1 and eu < 0.2


def test_u_sign_stays_continuous_across_a_lost_frame() -> None:
    # yawing through 90 deg relative to the lines, with a black frame at 90 deg: with tracking, U keeps
    # the sign of the track (the true u = +x), where the body-x reference alone would flip it
    cam = CameraConfig()
    ren = Renderer(cam, StripeConfig(noise_sigma=2.0), seed=2)
    ex = LineExtractor(cam, ExtractorConfig(expected_lines=2, tracking=True))
    pos = np.array([0.0, 0.0, -4.0])
    for k in range(31):
        t, yaw = k / 30.0, np.radians(60.0 + 2.0 * k)
        R = euler_to_rot(0.0, 0.0, yaw)
        frame = np.zeros(cam.shape, np.uint8) if k == 15 else ren.render(pos, R, LINES, frame=k)
        f = ex.extract(frame, t)
        if k == 15:
            assert isinstance(f, FeaturesLost)
            continue
        assert isinstance(f, LineFeatures) and f.count == 2, k
        eh, eu = errors(f, LINES, pos, R)
        assert eu < 0.2 and max(eh) < 0.2, (k, eu)
    # processed alone (no tracking), the same last frame takes U's sign from the body x axis
    f = LineExtractor(cam, ExtractorConfig(expected_lines=2, tracking=False)).extract(frame, t)
    assert isinstance(f, LineFeatures) and f.U[0] > 0 and errors(f, LINES, pos, R)[1] > 179.0
