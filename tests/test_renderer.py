"""Renderer: geometry of the stripes in the image, horizon / near-plane clipping, determinism, sensor."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from offboard.core.camera import CameraConfig
from offboard.core.config import ConfigError, Fields, load_toml
from offboard.core.features import WorldLine
from offboard.core.geometry import euler_to_rot
from offboard.core.scene import StripeConfig
from sim_bridge import renderer as rd
from sim_bridge.renderer import Renderer, parallel_lines

LINES = parallel_lines(2, 2.0)
PLAIN = StripeConfig(texture_contrast=0.0, psf_sigma_px=0.0)


def _row_centroids(img: np.ndarray, level: float) -> list[float]:
    """Sub-pixel centres of the bright runs in one image row (intensity above ``level``)."""
    w = np.clip(img.astype(float) - level, 0.0, None)
    idx = np.nonzero(w > 0)[0]
    runs = np.split(idx, np.nonzero(np.diff(idx) > 1)[0] + 1)
    return [float(np.sum(w[r] * r) / np.sum(w[r])) for r in runs if r.size]


@pytest.mark.parametrize("distorted", [False, True])
def test_stripes_are_drawn_where_the_lines_project(distorted: bool) -> None:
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


def test_horizon_and_near_plane_clipping() -> None:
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


def test_lines_behind_the_camera_are_not_drawn() -> None:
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


def test_deterministic_per_seed_and_frame() -> None:
    cam = CameraConfig()
    st = StripeConfig(noise_sigma=3.0, brightness_jitter=0.05)
    pose = (np.array([0.0, 0.4, -3.0]), euler_to_rot(0.1, 0.05, -0.2))
    a = Renderer(cam, st, seed=5).render(*pose, LINES, frame=7)
    b = Renderer(cam, st, seed=5).render(*pose, LINES, frame=7)
    c = Renderer(cam, st, seed=5).render(*pose, LINES, frame=8)
    d = Renderer(cam, st, seed=6).render(*pose, LINES, frame=7)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c) and not np.array_equal(a, d)


def test_texture_is_fixed_to_the_ground() -> None:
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


def test_noise_brightness_and_quantisation() -> None:
    cam = CameraConfig()
    flat = StripeConfig(texture_contrast=0.0, psf_sigma_px=0.0, noise_sigma=4.0, ground_level=100.0)
    img = Renderer(cam, flat, seed=0).render(np.array([0.0, 0.0, -2.0]), np.eye(3), [])
    assert abs(img.mean() - 100.0) < 0.2 and abs(img.std() - 4.0) < 0.2
    dim = StripeConfig(texture_contrast=0.0, psf_sigma_px=0.0, ground_level=100.0, brightness_gain=0.5)
    img = Renderer(cam, dim, seed=0).render(np.array([0.0, 0.0, -2.0]), np.eye(3), [])
    assert np.all(img == 50)
    bright = StripeConfig(texture_contrast=0.0, ground_level=200.0, brightness_gain=2.0)
    assert np.all(Renderer(cam, bright).render(np.array([0.0, 0.0, -2.0]), np.eye(3), []) == 255)


def test_motion_blur_spreads_the_stripe_across_its_direction() -> None:
    cam = CameraConfig()
    sharp = Renderer(cam, PLAIN).render(np.array([0.0, 0.0, -2.0]), np.eye(3), LINES)
    blur = StripeConfig(texture_contrast=0.0, psf_sigma_px=0.0, motion_blur_px=9.0, motion_blur_angle_deg=0.0)
    blurred = Renderer(cam, blur).render(np.array([0.0, 0.0, -2.0]), np.eye(3), LINES)
    row_s, row_b = sharp[240].astype(float), blurred[240].astype(float)
    assert np.count_nonzero(row_b > 95) > np.count_nonzero(row_s > 95) + 10
    assert abs(row_b.sum() - row_s.sum()) < 0.01 * row_s.sum()  # blur preserves energy


def test_stripe_config_from_fields() -> None:
    data = load_toml("configs/camera.toml")
    st = StripeConfig.from_fields(Fields(data["stripes"], "stripes"))
    assert st == StripeConfig()
    assert StripeConfig.from_fields(Fields({"stripe_level": 20.0}, "stripes")).polarity == -1
    with pytest.raises(ConfigError, match="unknown"):
        StripeConfig.from_fields(Fields({"widht_m": 0.1}, "stripes"))
    with pytest.raises(ConfigError, match="no contrast"):
        StripeConfig.from_fields(Fields({"stripe_level": 90.0}, "stripes"))


def test_lines_off_the_ground_are_refused() -> None:
    ren = Renderer(CameraConfig(), PLAIN)
    bad = [WorldLine(np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0]))]
    with pytest.raises(ValueError, match="ground plane"):
        ren.render(np.array([0.0, 0.0, -3.0]), np.eye(3), bad)


def test_frame_source_for_the_camera_stream() -> None:
    from offboard.core.vehicle import PlantState
    from sim_bridge.renderer import frame_source

    cam = CameraConfig()
    ren = Renderer(cam, StripeConfig(noise_sigma=2.0), seed=1)
    state = PlantState(np.array([0.0, 0.2, -3.0]), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3))
    src = frame_source(ren, LINES)
    a, b = src(state, 0.5), src(state, 0.5)
    assert a.shape == cam.shape and a.dtype == np.uint8 and np.array_equal(a, b)
    assert not np.array_equal(a, src(state, 0.5 + 1 / 30))


def test_a_lens_wider_than_a_right_angle_is_drawn() -> None:
    # rays up to ~76 deg off the axis: every pixel is cast, whatever the lens
    wide = CameraConfig(fx=80.0, fy=80.0, k1=-0.08, k2=0.002)
    ren = Renderer(wide, PLAIN)
    pos, rot = np.array([0.0, 0.0, -2.0]), euler_to_rot(0.0, 0.0, 0.0)
    img = ren.render(pos, rot, LINES)
    c, r_wc = wide.camera_pose(pos, rot)
    # the pixel under each line at the image's middle row is a stripe, the one halfway between is ground
    for y_world in (-1.0, 0.0, 1.0):
        px, _ = wide.project(((np.array([0.0, y_world, 0.0]) - c) @ r_wc)[None, :])
        u, v = np.rint(px[0]).astype(int)
        expected = PLAIN.ground_level if y_world == 0.0 else PLAIN.stripe_level
        assert abs(float(img[v, u]) - expected) <= 1.0, (y_world, u, v, img[v, u])


def _bilinear_periodic(tile: np.ndarray, tx: np.ndarray, ty: np.ndarray) -> np.ndarray:
    """``tile`` (periodic) interpolated bilinearly at texel coordinates ``(tx, ty)``."""
    n = tile.shape[0]
    x0, y0 = np.floor(tx).astype(int), np.floor(ty).astype(int)
    fx, fy = tx - x0, ty - y0

    def at(dx: int, dy: int) -> np.ndarray:
        return tile[(y0 + dy) % n, (x0 + dx) % n]

    return (1 - fy) * ((1 - fx) * at(0, 0) + fx * at(1, 0)) + fy * ((1 - fx) * at(0, 1) + fx * at(1, 1))


def _reference_frame(ren: Renderer, pos: np.ndarray, rot: np.ndarray, lines: list[WorldLine], frame: int
                     ) -> np.ndarray:
    """The rendering model of the module docstring written plainly, in float64: every pixel's ray to the
    ground, the texture there, the pixel's distances to the edges' images (the image lines through two
    projected points of each edge), the optics, gain, noise and rounding."""
    cam, st = ren.camera, ren.stripes
    c, r_wc = cam.camera_pose(pos, rot)
    v, u = np.mgrid[0 : cam.height, 0 : cam.width].astype(float)
    x, y = cam.pixel_to_normalized(u, v)
    d = np.einsum("ij,jhw->ihw", r_wc, np.stack([x, y, np.ones_like(x)]))
    height = st.ground_z - c[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = height / d[2]
    g = c[:, None, None] + t * d  # the ground points
    sky = (d[2] <= 1e-6) | (t * np.sqrt(x * x + y * y + 1.0) >= st.max_range_m) | (height <= 0.0)
    texel_dn = np.maximum(st.ground_level + st.texture_contrast * rd.texture_tile(ren.seed).astype(float), 0.0)
    img = _bilinear_periodic(texel_dn, g[0] / st.texture_scale_m, g[1] / st.texture_scale_m)
    ideal = np.stack([cam.fx * x + cam.cx, cam.fy * y + cam.cy])
    cover = np.zeros(cam.shape)
    for line in lines:
        e = np.array([-line.direction[1], line.direction[0], 0.0]) / np.hypot(*line.direction[:2])
        lateral = np.einsum("i,ihw->hw", e, g - line.point[:, None, None])  # signed offset from the line
        dist = []
        for side in (-1.0, 1.0):  # the edge at s = -w/2, then at s = +w/2
            edge = line.point + side * st.width_m / 2.0 * e
            ends = np.array([edge - 50.0 * line.direction, edge + 50.0 * line.direction])
            p = (ends - c) @ r_wc
            (u0, u1), (v0, v1) = cam.fx * p[:, 0] / p[:, 2] + cam.cx, cam.fy * p[:, 1] / p[:, 2] + cam.cy
            to_line = np.abs((u1 - u0) * (v0 - ideal[1]) - (v1 - v0) * (u0 - ideal[0])) / np.hypot(u1 - u0, v1 - v0)
            inside = side * lateral < st.width_m / 2.0
            dist.append(np.where(inside, to_line, -to_line))
        cover = np.maximum(cover, np.minimum(dist[0], 0.5) + np.minimum(dist[1], 0.5))
    img = img + cover * (st.stripe_level - img)
    img[sky] = st.sky_level
    img = img.astype(np.float32)
    if st.psf_sigma_px > 0.0:
        k = 2 * int(np.ceil(3.0 * st.psf_sigma_px)) + 1
        img = cv2.GaussianBlur(img, (k, k), st.psf_sigma_px)
    rng = np.random.default_rng(np.random.SeedSequence([ren.seed, frame]))
    gain = st.brightness_gain * max(0.0, 1.0 + st.brightness_jitter * rng.standard_normal())
    out = gain * img.astype(float)
    h, w = cam.shape
    oy, ox = rng.integers(0, h), rng.integers(0, w)
    bank = np.random.default_rng(np.random.SeedSequence([ren.seed, 0x401CE])).standard_normal((2 * h, 2 * w),
                                                                                              np.float32)
    out += st.noise_sigma * bank[oy : oy + h, ox : ox + w].astype(float)
    return np.clip(np.rint(out), 0.0, 255.0)


@pytest.mark.parametrize("distorted", [False, True])
def test_frames_are_the_model_written_plainly(distorted: bool) -> None:
    # the flight scenarios' camera and stripes (configs/paper_ideal_pixels.toml) with noise and gain jitter;
    # a descent over the two lines and a third crossing them, a steep view with the horizon, one from below
    cam = CameraConfig(k1=-0.12, k2=0.02, p1=0.0005, p2=-0.0003) if distorted else CameraConfig()
    st = StripeConfig(width_m=0.10, noise_sigma=2.0, brightness_jitter=0.02)
    lines = [*LINES, WorldLine(np.array([3.0, 0.0, 0.0]), np.array([0.4, 1.0, 0.0]))]
    ren = Renderer(cam, st, seed=3)
    poses = [(np.array([5.0 - 0.8 * k, 2.5 - 0.5 * k, -4.0 + 0.4 * k]),
              euler_to_rot(0.1 * np.sin(k), 0.08 * np.cos(k), 0.3 * k)) for k in range(6)]
    poses.append((np.array([0.0, 0.3, -2.0]), euler_to_rot(0.05, np.radians(75.0), 0.2)))
    poses.append((np.array([0.0, 0.0, 0.5]), np.eye(3)))
    differ = total = 0
    for k, (pos, rot) in enumerate(poses):
        img = ren.render(pos, rot, lines, frame=100 + k).astype(float)
        ref = _reference_frame(ren, pos, rot, lines, 100 + k)
        assert np.abs(img - ref).max() <= 1.0, k
        differ += np.count_nonzero(img != ref)
        total += img.size
    assert differ <= 2e-4 * total  # float32 against float64 at the half-DN ties (3e-5 measured)
    # and the comparison sees a wrong frame: another frame's noise, a stripe a centimetre off
    wrong = ren.render(*poses[0], lines, frame=99).astype(float)
    assert np.count_nonzero(wrong != _reference_frame(ren, *poses[0], lines, 100)) > 0.1 * wrong.size
    moved = [WorldLine(ln.point + np.array([0.0, 0.01, 0.0]), ln.direction) for ln in lines]
    assert np.abs(ren.render(*poses[2], moved, frame=102) - _reference_frame(ren, *poses[2], lines, 102)).max() > 10
