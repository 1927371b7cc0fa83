"""Renderer: geometry of the stripes in the image, horizon / near-plane clipping, determinism, sensor."""

from __future__ import annotations

import numpy as np
import pytest

from offboard.core.camera import CameraConfig
from offboard.core.config import ConfigError, Fields, load_toml
from offboard.core.features import WorldLine
from offboard.core.geometry import euler_to_rot
from sim_bridge.renderer import Renderer, StripeConfig, parallel_lines

LINES = parallel_lines(2, 2.0)
PLAIN = StripeConfig(texture_contrast=0.0, psf_sigma_px=0.0)


def _row_centroids(img: np.ndarray, level: float) -> list[float]:
    """Sub-pixel centres of the bright runs in one image row (intensity above ``level``)."""
    w = np.clip(img.astype(float) - level, 0.0, None)
    idx = np.nonzero(w > 0)[0]
    runs = np.split(idx, np.nonzero(np.diff(idx) > 1)[0] + 1)
    return [float(np.sum(w[r] * r) / np.sum(w[r])) for r in runs if r.size]


@pytest.mark.parametrize("distorted", [False, True])
def test_stripes_are_drawn_where_the_lines_project(distorted):
    cam = CameraConfig(k1=-0.12, k2=0.02) if distorted else CameraConfig()
    ren = Renderer(cam, PLAIN, seed=0)
    pos, R = np.array([0.3, 0.2, -2.5]), euler_to_rot(0.08, -0.1, 0.25)
    img = ren.render(pos, R, LINES)
    assert img.dtype == np.uint8 and img.shape == (cam.height, cam.width)
    c, r_wc = cam.camera_pose(pos, R)
    errs = []
    for v in range(40, cam.height - 40, 40):
        found = _row_centroids(img[v], PLAIN.ground_level + 1.0)
        assert len(found) == 2, f"row {v}: {found}"
        # the exact image of each line crossing this row: intersect the line's plane with the pixel row
        for line in LINES:
            s = np.linspace(-30.0, 30.0, 6001)
            pc = (line.point + s[:, None] * line.direction - c) @ r_wc
            px, front = cam.project(pc)
            px = px[front]
            order = np.argsort(px[:, 1])
            u_exact = np.interp(v, px[order, 1], px[order, 0])
            errs.append(min(abs(u_exact - f) for f in found))
    # the centroid of an anti-aliased stripe sits on the projected centre line
    assert max(errs) < 0.1, errs


def test_horizon_and_near_plane_clipping():
    cam = CameraConfig()
    st = StripeConfig(texture_contrast=0.0, psf_sigma_px=0.0, sky_level=250.0)
    ren = Renderer(cam, st, seed=0)
    # nose up 45 deg: the top row looks 90 - 45 - atan(cy / fy) = 8 deg below the horizon: no sky
    R = euler_to_rot(0.0, np.radians(45.0), 0.0)
    img = ren.render(np.array([0.0, 0.0, -2.0]), R, LINES)
    assert not np.any(img == 250)
    # nose up 80 deg: horizon at v = cy - fy tan(10 deg); sky above it, ground below
    R = euler_to_rot(0.0, np.radians(80.0), 0.0)
    img = ren.render(np.array([0.0, 0.0, -2.0]), R, LINES)
    v_h = cam.cy - cam.fy * np.tan(np.radians(10.0))
    assert np.all(img[: int(v_h) - 2] == 250)
    # (ground beyond max_range_m = 200 m is sky too: 0.6 deg, ~3 px below the horizon at 2 m height)
    assert not np.any(img[int(v_h) + 6 :] == 250)
    # the stripes converge toward the vanishing point (the image centre column) below the horizon
    row = img[int(v_h) + 30].astype(float)
    bright = np.nonzero(row > st.ground_level + 20)[0]
    assert bright.size and abs(bright.mean() - cam.cx) < 40
    # camera below the ground plane sees only sky; a camera looking up sees only sky
    assert np.all(ren.render(np.array([0.0, 0.0, 1.0]), np.eye(3), LINES) == 250)
    assert np.all(ren.render(np.array([0.0, 0.0, -2.0]), euler_to_rot(np.pi, 0.0, 0.0), LINES) == 250)


def test_lines_behind_the_camera_are_not_drawn():
    cam = CameraConfig()
    ren = Renderer(cam, PLAIN, seed=0)
    # a stripe across the track (along world y) 3 m behind a camera looking 45 deg forward:
    # it is behind the image plane's visible half-space, so it must not appear (no wrap-around)
    behind = [WorldLine(np.array([-3.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))]
    R = euler_to_rot(0.0, np.radians(45.0), 0.0)
    img = ren.render(np.array([0.0, 0.0, -1.0]), R, behind)
    assert img.max() <= PLAIN.ground_level + 1
    ahead = [WorldLine(np.array([3.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))]
    assert ren.render(np.array([0.0, 0.0, -1.0]), R, ahead).max() >= PLAIN.stripe_level - 1


def test_deterministic_per_seed_and_frame():
    cam = CameraConfig()
    st = StripeConfig(noise_sigma=3.0, brightness_jitter=0.05)
    pose = (np.array([0.0, 0.4, -3.0]), euler_to_rot(0.1, 0.05, -0.2))
    a = Renderer(cam, st, seed=5).render(*pose, LINES, frame=7)
    b = Renderer(cam, st, seed=5).render(*pose, LINES, frame=7)
    c = Renderer(cam, st, seed=5).render(*pose, LINES, frame=8)
    d = Renderer(cam, st, seed=6).render(*pose, LINES, frame=7)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c) and not np.array_equal(a, d)


def test_texture_is_fixed_to_the_ground():
    cam = CameraConfig()
    st = StripeConfig(psf_sigma_px=0.0)
    ren = Renderer(cam, st, seed=2)
    # moving the camera by exactly 10 texels along x (image up) shifts the image by 10 texels in v
    h = 2.0
    shift_m = 10 * st.texture_scale_m
    a = ren.render(np.array([0.0, 0.0, -h]), np.eye(3), []).astype(float)
    b = ren.render(np.array([shift_m, 0.0, -h]), np.eye(3), []).astype(float)
    dv = shift_m * cam.fy / h  # pixels
    k = round(dv)
    assert abs(dv - k) < 1e-9
    diff_shifted = np.abs(a[100 : 300, 100:500] - b[100 + k : 300 + k, 100:500]).mean()
    diff_same = np.abs(a[100:300, 100:500] - b[100:300, 100:500]).mean()
    assert diff_shifted < 1.0 < diff_same


def test_noise_brightness_and_quantisation():
    cam = CameraConfig()
    flat = StripeConfig(texture_contrast=0.0, psf_sigma_px=0.0, noise_sigma=4.0, ground_level=100.0)
    img = Renderer(cam, flat, seed=0).render(np.array([0.0, 0.0, -2.0]), np.eye(3), [])
    assert abs(img.mean() - 100.0) < 0.2 and abs(img.std() - 4.0) < 0.2
    dim = StripeConfig(texture_contrast=0.0, psf_sigma_px=0.0, ground_level=100.0, brightness_gain=0.5)
    img = Renderer(cam, dim, seed=0).render(np.array([0.0, 0.0, -2.0]), np.eye(3), [])
    assert np.all(img == 50)
    bright = StripeConfig(texture_contrast=0.0, ground_level=200.0, brightness_gain=2.0)
    assert np.all(Renderer(cam, bright).render(np.array([0.0, 0.0, -2.0]), np.eye(3), []) == 255)


def test_motion_blur_spreads_the_stripe_across_its_direction():
    cam = CameraConfig()
    sharp = Renderer(cam, PLAIN).render(np.array([0.0, 0.0, -2.0]), np.eye(3), LINES)
    blur = StripeConfig(texture_contrast=0.0, psf_sigma_px=0.0, motion_blur_px=9.0, motion_blur_angle_deg=0.0)
    blurred = Renderer(cam, blur).render(np.array([0.0, 0.0, -2.0]), np.eye(3), LINES)
    row_s, row_b = sharp[240].astype(float), blurred[240].astype(float)
    assert np.count_nonzero(row_b > 95) > np.count_nonzero(row_s > 95) + 10
    assert abs(row_b.sum() - row_s.sum()) < 0.01 * row_s.sum()  # blur preserves energy


def test_stripe_config_from_fields():
    data = load_toml("configs/camera.toml")
    st = StripeConfig.from_fields(Fields(data["stripes"], "stripes"))
    assert st == StripeConfig()
    assert StripeConfig.from_fields(Fields({"stripe_level": 20.0}, "stripes")).polarity == -1
    with pytest.raises(ConfigError, match="unknown"):
        StripeConfig.from_fields(Fields({"widht_m": 0.1}, "stripes"))
    with pytest.raises(ConfigError, match="no contrast"):
        StripeConfig.from_fields(Fields({"stripe_level": 90.0}, "stripes"))


def test_lines_off_the_ground_are_refused():
    ren = Renderer(CameraConfig(), PLAIN)
    bad = [WorldLine(np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0]))]
    with pytest.raises(ValueError, match="ground plane"):
        ren.render(np.array([0.0, 0.0, -3.0]), np.eye(3), bad)


def test_frame_source_for_the_camera_stream():
    from offboard.core.vehicle import PlantState
    from sim_bridge.renderer import frame_source

    cam = CameraConfig()
    ren = Renderer(cam, StripeConfig(noise_sigma=2.0), seed=1)
    state = PlantState(np.array([0.0, 0.2, -3.0]), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3))
    src = frame_source(ren, LINES)
    a, b = src(state, 0.5), src(state, 0.5)
    assert a.shape == cam.shape and a.dtype == np.uint8 and np.array_equal(a, b)
    assert not np.array_equal(a, src(state, 0.5 + 1 / 30))


def test_method_is_validated_and_auto_resolves():
    with pytest.raises(ValueError, match="method"):
        StripeConfig(method="fast")
    with pytest.raises(ConfigError, match="method"):
        StripeConfig.from_fields(Fields({"method": "gpu"}, "stripes"))
    assert StripeConfig.from_fields(Fields({"method": "raycast"}, "stripes")).method == "raycast"
    assert Renderer(CameraConfig(), StripeConfig()).method == "homography"
    assert Renderer(CameraConfig(k1=-0.12, k2=0.02), StripeConfig()).method == "homography"
    assert Renderer(CameraConfig(), StripeConfig(method="raycast")).method == "raycast"
    # a lens whose undistorted canvas would be huge: auto falls back to the ray cast, homography refuses
    wide = CameraConfig(fx=80.0, fy=80.0, k1=-0.08, k2=0.002)
    assert Renderer(wide, StripeConfig()).method == "raycast"
    with pytest.raises(ValueError, match="canvas"):
        Renderer(wide, StripeConfig(method="homography"))


@pytest.mark.parametrize("distorted", [False, True])
def test_homography_and_raycast_draw_the_same_frame(distorted):
    cam = CameraConfig(k1=-0.12, k2=0.02, p1=0.0005, p2=-0.0003) if distorted else CameraConfig()
    lines = [*LINES, WorldLine(np.array([2.0, 0.0, 0.0]), np.array([0.3, 1.0, 0.0]))]  # one crossing the others
    for pos, R, horizon in (
        (np.array([0.3, 0.2, -2.5]), euler_to_rot(0.08, -0.1, 0.25), False),
        (np.array([-1.0, 0.7, -5.0]), euler_to_rot(-0.3, 0.2, -0.5), False),
        (np.array([0.0, 0.0, -2.0]), euler_to_rot(0.0, np.radians(80.0), 0.3), True),
    ):
        a = Renderer(cam, StripeConfig(method="homography"), seed=4).render(pos, R, lines).astype(float)
        b = Renderer(cam, StripeConfig(method="raycast"), seed=4).render(pos, R, lines).astype(float)
        d = np.abs(a - b)
        sky_a, sky_b = np.count_nonzero(a == 200), np.count_nonzero(b == 200)
        assert abs(sky_a - sky_b) <= 0.01 * cam.width * cam.height
        if distorted:  # the canvas -> sensor remap resamples (a sub-pixel bilinear blur; the horizon's step)
            assert d.mean() < (1.5 if horizon else 0.5)
            assert horizon or np.percentile(d, 99) <= 6.0
        else:  # the same samples; only the far stripes' footprint differs (exact here, linearised there)
            assert d.mean() < 0.01 and d.max() <= (10.0 if horizon else 2.0)


def test_raycast_path_draws_stripes_where_the_lines_project():
    cam = CameraConfig(k1=-0.12, k2=0.02)
    img = Renderer(cam, StripeConfig(texture_contrast=0.0, psf_sigma_px=0.0, method="raycast")).render(
        np.array([0.3, 0.2, -2.5]), euler_to_rot(0.08, -0.1, 0.25), LINES
    )
    fast = Renderer(cam, PLAIN).render(np.array([0.3, 0.2, -2.5]), euler_to_rot(0.08, -0.1, 0.25), LINES)
    for v in range(40, cam.height - 40, 40):
        a, b = _row_centroids(img[v], PLAIN.ground_level + 1.0), _row_centroids(fast[v], PLAIN.ground_level + 1.0)
        assert len(a) == len(b) == 2 and max(abs(p - q) for p, q in zip(a, b, strict=True)) < 0.1
