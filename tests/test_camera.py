"""Camera model: conventions of the mount, distortion round trips, projection, config reading."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from offboard.core.camera import CameraConfig, default_mount_rotation
from offboard.core.config import ConfigError, Fields, load_toml
from offboard.core.geometry import euler_to_rot

DISTORTED = CameraConfig(k1=-0.12, k2=0.02, p1=0.0005, p2=-0.0003, k3=0.001)


def test_default_mount_looks_down_with_image_top_to_the_nose() -> None:
    cam = CameraConfig()
    r = cam.mount_rotation
    assert np.allclose(r, default_mount_rotation())
    assert np.allclose(r @ [0, 0, 1], [0, 0, 1])  # optical axis = body down
    assert np.allclose(r @ [0, -1, 0], [1, 0, 0])  # image up = nose
    assert np.allclose(r @ [1, 0, 0], [0, 1, 0])  # image right = body right
    assert np.isclose(np.linalg.det(r), 1.0)
    # a point ahead of and below the vehicle is in the upper half of the image
    px, front = cam.project(cam.body_to_camera(np.array([[1.0, 0.0, 3.0]])))
    assert front[0] and px[0, 1] < cam.cy and np.isclose(px[0, 0], cam.cx)


def test_distortion_round_trip_matches_opencv() -> None:
    cam = DISTORTED
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-1.0, 1.0, 500), rng.uniform(-0.75, 0.75, 500)
    xd, yd = cam.distort(x, y)
    xu, yu = cam.undistort(xd, yd)
    assert np.max(np.abs(xu - x)) < 1e-10 and np.max(np.abs(yu - y)) < 1e-10
    # the forward model is OpenCV's
    pts = np.stack([x, y, np.ones_like(x)], axis=1)
    ocv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, cam.dist_coeffs)
    u, v = cam.normalized_to_pixel(x, y)
    assert np.max(np.abs(ocv[:, 0, 0] - u)) < 1e-6 and np.max(np.abs(ocv[:, 0, 1] - v)) < 1e-6


def test_project_unproject_round_trip() -> None:
    cam = DISTORTED
    rng = np.random.default_rng(1)
    px = np.stack([rng.uniform(0, cam.width - 1, 200), rng.uniform(0, cam.height - 1, 200)], axis=1)
    rays = cam.unproject(px)
    assert np.allclose(np.linalg.norm(rays, axis=1), 1.0)
    back, front = cam.project(rays * rng.uniform(0.5, 20.0, (200, 1)))
    assert front.all()
    assert np.max(np.abs(back - px)) < 1e-8
    _, front = cam.project(np.array([[0.0, 0.0, -1.0]]))
    assert not front[0]


def test_camera_pose_applies_mount_rotation_and_offset() -> None:
    cam = CameraConfig(mount_offset=np.array([0.1, 0.0, 0.05]))
    R = euler_to_rot(0.1, -0.2, 0.3)
    p = np.array([1.0, 2.0, -3.0])
    c, r_wc = cam.camera_pose(p, R)
    assert np.allclose(c, p + R @ [0.1, 0.0, 0.05])
    assert np.allclose(r_wc, R @ default_mount_rotation())
    v = np.array([0.3, -0.2, 0.9])
    assert np.allclose(cam.camera_to_body(cam.body_to_camera(v)), v)


def test_scaled_keeps_the_field_of_view() -> None:
    cam = DISTORTED
    big = cam.scaled(1280, 960)
    # the same ray hits the same relative place of the image
    ray = np.array([[0.3, -0.2, 1.0]])
    a, _ = cam.project(ray)
    b, _ = big.project(ray)
    assert np.allclose((b + 0.5) / 2.0 - 0.5, a, atol=1e-9)


def test_from_fields_reads_the_example_config() -> None:
    data = load_toml("configs/camera.toml")
    cam = CameraConfig.from_fields(Fields(data["camera"], "camera"))
    assert (cam.width, cam.height, cam.fx, cam.rate_hz) == (640, 480, 320.0, 30.0)
    assert np.allclose(cam.mount_rotation, default_mount_rotation())
    # defaults everywhere
    cam2 = CameraConfig.from_fields(Fields({"width": 1280, "height": 720}, "camera"))
    assert cam2.fx == 640.0 and cam2.cx == 639.5 and cam2.cy == 359.5
    # a tilted mount: pitch +20 deg turns the optical axis toward the nose
    tilted = CameraConfig.from_fields(Fields({"mount_rpy_deg": [0.0, 20.0, 0.0]}, "camera"))
    axis = tilted.mount_rotation @ [0, 0, 1]
    assert axis[0] > 0 and np.isclose(np.degrees(np.arccos(axis[2])), 20.0)
    q = CameraConfig.from_fields(Fields({"mount_quaternion": [0.70710678, 0, 0, 0.70710678]}, "camera"))
    assert np.allclose(q.mount_rotation, default_mount_rotation(), atol=1e-7)


@pytest.mark.parametrize(
    ("table", "needle"),
    [
        ({"fx": -1.0}, "camera.fx"),
        ({"widht": 640}, "widht"),
        ({"mount_rpy_deg": [0, 0, 0], "mount_quaternion": [1, 0, 0, 0]}, "not both"),
        ({"k1": -0.6}, "folds over"),
        ({"rate_hz": 0.0}, "camera.rate_hz"),
    ],
)
def test_from_fields_refuses_bad_values(table: dict[str, object], needle: str) -> None:
    with pytest.raises(ConfigError, match=needle):
        CameraConfig.from_fields(Fields(table, "camera"))


def test_strong_distortion_is_detected_as_folding() -> None:
    assert DISTORTED.distortion_is_monotonic()
    assert not CameraConfig(k1=-0.6).distortion_is_monotonic()
