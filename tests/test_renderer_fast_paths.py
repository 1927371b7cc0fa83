"""The renderer's fast paths against their references: the texture warp's border mode, the stripe
windows' coverage, the fused exposure / noise / quantisation, and whole homography-path frames against the
model written plainly."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from offboard.core.camera import CameraConfig
from offboard.core.features import WorldLine
from offboard.core.geometry import euler_to_rot
from sim_bridge import renderer as rd
from sim_bridge.renderer import Renderer, StripeConfig, parallel_lines


def _reference_edge_forms(line, c: np.ndarray, q: np.ndarray, height: float, width_m: float):
    """A stripe's two edges as linear forms over homogeneous pixels (``q = R K^-1``, camera at ``c``), normalised
    so that their value is a signed distance in pixels: the renderer's model written plainly."""
    d = line.direction / np.linalg.norm(line.direction[:2])
    ex, ey = -d[1], d[0]
    off = ex * (line.point[0] - c[0]) + ey * (line.point[1] - c[1])
    e = ex * q[0] + ey * q[1]
    fa = height * e + (width_m / 2 - off) * q[2]
    fb = -height * e + (width_m / 2 + off) * q[2]
    return fa / np.hypot(fa[0], fa[1]), fb / np.hypot(fb[0], fb[1])


def _reference_coverage(fa: np.ndarray, fb: np.ndarray, width: int, height: int) -> np.ndarray:
    """``max(0, min(a, 1/2) + min(b, 1/2))`` at every canvas pixel, in float64."""
    v, u = np.mgrid[0:height, 0:width].astype(float)
    a = fa[0] * u + fa[1] * v + fa[2]
    b = fb[0] * u + fb[1] * v + fb[2]
    return np.maximum(0.0, np.minimum(a, 0.5) + np.minimum(b, 0.5))


def _edges(rng: np.random.Generator, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Two normalised edge forms of a random stripe 0.5-20 px wide crossing the canvas, edges a bit apart
    in direction (perspective)."""
    phi = rng.uniform(-np.pi, np.pi)
    centre = np.array([rng.uniform(0, width), rng.uniform(0, height)])
    half = rng.uniform(0.25, 10.0)
    forms = []
    for sign in (1.0, -1.0):
        ang = phi + rng.uniform(-0.02, 0.02)
        n = sign * np.array([np.cos(ang), np.sin(ang)])  # inward normal of this edge
        forms.append(np.array([n[0], n[1], half - n @ centre]))
    return forms[0], forms[1]


def test_stripe_windows_hold_the_whole_coverage():
    rng = np.random.default_rng(3)
    width, height = 160, 120
    checked = 0
    for _ in range(300):
        fa, fb = _edges(rng, width, height)
        ref = _reference_coverage(fa, fb, width, height)
        w = rd._stripe_window(fa, fb, width, height)
        if w is None:  # no narrow band: the caller draws the whole canvas
            continue
        got = np.zeros_like(ref)
        if w.rows.size:
            view = w.view(got)
            view[w.rows, w.starts] = w.coverage(fa, fb)
            u0, u1, v0, v1 = w.box()
            inside = np.zeros(ref.shape, bool)
            inside[v0 : v1 + 1, u0 : u1 + 1] = True
            assert not np.any(got[~inside])
        np.testing.assert_allclose(got, ref, atol=2e-5)  # float32 against float64
        checked += 1
    assert checked > 200


def test_stripes_side_by_side_are_blended_at_once():
    # runs of every stripe at once (rd._Runs) against the float64 coverage of each on the whole canvas
    rng = np.random.default_rng(5)
    width, height = 160, 120
    level = np.float32(200.0)
    batched = 0
    for _ in range(400):
        fa, fb = _edges(rng, width, height)
        shift = rng.uniform(8.0, 60.0) * np.array([fa[0], fa[1]]) / np.hypot(fa[0], fa[1])  # a neighbour stripe
        fc, fd = fa.copy(), fb.copy()
        fc[2] -= fc[:2] @ shift
        fd[2] -= fd[:2] @ shift
        edges = [(list(fa), list(fb)), (list(fc), list(fd))]
        runs = rd._Runs.of(edges, width, height)
        if runs is None:
            continue
        img = rng.uniform(50.0, 100.0, (height, width)).astype(np.float32)
        cover = np.maximum(_reference_coverage(fa, fb, width, height), _reference_coverage(fc, fd, width, height))
        ref = img + cover * (float(level) - img)
        runs.blend(img, edges, level)
        np.testing.assert_allclose(img, ref, rtol=0.0, atol=2e-3)  # float32 against float64, DN
        batched += 1
    assert batched > 150  # the others share pixels, run along different axes or have no narrow band
    # stripes sharing pixels are left to the windows (the largest coverage where they overlap)
    first, second = ([1.0, 0.0, -40.0], [-1.0, 0.0, 50.0]), ([1.0, 0.0, -45.0], [-1.0, 0.0, 55.0])  # u 40-50, 45-55
    assert rd._Runs.of([first], width, height) is not None
    assert rd._Runs.of([first, second], width, height) is None


def test_overlapping_stripes_take_the_largest_coverage():
    # a stripe crossing two others: the frame equals the frame blended over the full canvas
    cam = CameraConfig(width=320, height=240, fx=160.0)
    lines = [*parallel_lines(2, 1.0), WorldLine(np.array([1.0, 0.0, 0.0]), np.array([0.3, 1.0, 0.0]))]
    st = StripeConfig(texture_contrast=0.0, psf_sigma_px=0.0, width_m=0.3)
    ren = Renderer(cam, st)
    pos, rot = np.array([0.2, 0.1, -2.0]), euler_to_rot(0.1, -0.05, 0.2)
    img = ren.render(pos, rot, lines).astype(float)
    # the reference: the same edge forms, coverage everywhere
    c, r = cam.camera_pose(pos, rot)
    kinv = np.linalg.inv(np.array([[cam.fx, 0.0, cam.cx], [0.0, cam.fy, cam.cy], [0.0, 0.0, 1.0]]))
    q = r @ kinv
    height = st.ground_z - c[2]
    cover = np.zeros(cam.shape)
    for line in lines:
        cover = np.maximum(cover, _reference_coverage(*_reference_edge_forms(line, c, q, height, st.width_m),
                                                      cam.width, cam.height))
    ref = np.rint(st.ground_level + cover * (st.stripe_level - st.ground_level))
    assert np.count_nonzero(cover > 0.0) > 3000
    assert np.abs(img - ref).max() <= 1.0 and np.count_nonzero(img != ref) < 1e-3 * img.size


@pytest.mark.parametrize("seed", range(4))
def test_texture_border_replicate_only_where_it_equals_wrap(seed):
    rng = np.random.default_rng(seed)
    cam = CameraConfig()
    ren = Renderer(cam, StripeConfig(), seed=seed)
    tex = ren._tex_dn
    fast = 0
    for _ in range(25):
        h = rng.uniform(0.5, 30.0)
        m = np.diag([h / (cam.fx * 0.04), h / (cam.fy * 0.04), 1.0]) @ np.array(
            [[1.0, 0.0, -cam.cx], [0.0, 1.0, -cam.cy], [0.0, 0.0, 1.0]]
        )
        m = m + rng.normal(0.0, 1e-4, (3, 3)) * [[1, 1, 100], [1, 1, 100], [1, 1, 0]]  # tilt: projective
        m[:2, 2] += rng.uniform(100.0, 900.0, 2)
        border = rd._texture_border(m, cam.width, cam.height, tex.shape[0])
        if border == cv2.BORDER_REPLICATE:
            fast += 1
            flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
            a = cv2.warpPerspective(tex, m, (cam.width, cam.height), flags=flags, borderMode=cv2.BORDER_REPLICATE)
            b = cv2.warpPerspective(tex, m, (cam.width, cam.height), flags=flags, borderMode=cv2.BORDER_WRAP)
            np.testing.assert_allclose(a, b, rtol=0.0, atol=5e-3)  # DN: the same samples, float rounding
    assert 5 <= fast < 25
    far = np.diag([0.5, 0.5, 1.0])  # a footprint of 320 x 240 texels from (1000, 1000): off the 1024 tile
    far[:2, 2] = 1000.0
    assert rd._texture_border(far, cam.width, cam.height, tex.shape[0]) == cv2.BORDER_WRAP


@pytest.mark.parametrize("gain", [1.0, 0.7, 0.0])
def test_exposure_noise_and_quantisation_in_one_pass(gain):
    # against the formula: round half to even of gain (img + sigma / gain noise), clipped to 0..255
    cam = CameraConfig(width=200, height=150, fx=100.0)
    st = StripeConfig(psf_sigma_px=0.0, noise_sigma=30.0, brightness_gain=gain)  # large noise: both clips
    ren = Renderer(cam, st, seed=2)
    rng = np.random.default_rng(0)
    img = rng.uniform(0.0, 400.0, cam.shape).astype(np.float32)
    g, window = ren._exposure(5, img.shape)
    out = ren._sensor(img.copy(), 5)
    ref = np.clip(np.rint(g * img.astype(float) + st.noise_sigma * window.astype(float)), 0.0, 255.0)
    assert np.count_nonzero(out == 0) > 100 and (gain == 0.0 or np.count_nonzero(out == 255) > 100)
    d = np.abs(out - ref)
    assert d.max() <= 1.0 and np.count_nonzero(d) < 1e-3 * d.size  # float32 rounding at the half-DN ties


def _reference_frame(ren: Renderer, pos: np.ndarray, rot: np.ndarray, lines: list[WorldLine], frame: int) -> np.ndarray:
    """The homography path's frame written plainly, the renderer's model without its fast paths: the texture by
    one warp of the tile with ``BORDER_WRAP`` (numpy 3 x 3 algebra), every stripe's coverage and the sky on the
    whole canvas in float64, the remap to the sensor, the optics, then gain, noise and rounding in float64."""
    cam, st = ren.camera, ren.stripes
    c, r = cam.camera_pose(pos, rot)
    height = st.ground_z - c[2]
    cw, ch = ren._cw, ren._ch
    q = r @ np.linalg.inv(np.array([[cam.fx, 0.0, ren._ccx], [0.0, cam.fy, ren._ccy], [0.0, 0.0, 1.0]]))
    texel = st.texture_scale_m
    m = np.array([height / texel * q[0] + c[0] / texel * q[2], height / texel * q[1] + c[1] / texel * q[2], q[2]])
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    img = cv2.warpPerspective(ren._tex_dn, m, (cw, ch), flags=flags, borderMode=cv2.BORDER_WRAP).astype(float)
    v, u = np.mgrid[0:ch, 0:cw].astype(float)
    cover = np.zeros_like(img)
    for line in lines:
        cover = np.maximum(cover, _reference_coverage(*_reference_edge_forms(line, c, q, height, st.width_m), cw, ch))
    img += cover * (st.stripe_level - img)
    dz = q[2, 0] * u + q[2, 1] * v + q[2, 2]
    n2 = ((u - ren._ccx) / cam.fx) ** 2 + ((v - ren._ccy) / cam.fy) ** 2 + 1.0
    img[(dz <= 1e-6) | (height**2 * n2 >= (st.max_range_m * dz) ** 2)] = st.sky_level
    img = img.astype(np.float32)
    if ren._map is not None:
        img = cv2.remap(img, *ren._map, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if st.psf_sigma_px > 0.0:
        k = 2 * int(np.ceil(3.0 * st.psf_sigma_px)) + 1
        img = cv2.GaussianBlur(img, (k, k), st.psf_sigma_px)
    rng = np.random.default_rng(np.random.SeedSequence([ren.seed, frame]))
    gain = st.brightness_gain
    if st.brightness_jitter > 0.0:
        gain *= max(0.0, 1.0 + st.brightness_jitter * rng.standard_normal())
    out = gain * img.astype(float)
    if st.noise_sigma > 0.0:
        h, w = cam.shape
        oy, ox = rng.integers(0, h), rng.integers(0, w)
        bank_rng = np.random.default_rng(np.random.SeedSequence([ren.seed, 0x401CE]))
        bank = bank_rng.standard_normal((2 * h, 2 * w), np.float32)
        out += st.noise_sigma * bank[oy : oy + h, ox : ox + w].astype(float)
    return np.clip(np.rint(out), 0.0, 255.0)


@pytest.mark.parametrize(("distorted", "crossing"), [(False, False), (False, True), (True, True)])
def test_homography_frames_equal_the_plain_model(distorted, crossing):
    # the flight scenarios' camera and stripes (configs/paper_ideal_pixels.toml), poses along a descent over the
    # lines and a steep one with a horizon; the two lines (drawn all at once) and a third crossing them
    cam = CameraConfig(width=640, height=480, fx=320.0, **({"k1": -0.12, "k2": 0.02} if distorted else {}))
    st = StripeConfig(width_m=0.10, noise_sigma=2.0, brightness_jitter=0.02, method="homography")
    lines = parallel_lines(2, 2.0)
    if crossing:
        lines.append(WorldLine(np.array([3.0, 0.0, 0.0]), np.array([0.4, 1.0, 0.0])))
    ren = Renderer(cam, st, seed=3)
    poses = [
        (
            np.array([5.0 - 0.8 * k, 2.5 - 0.5 * k, -4.0 + 0.4 * k]),
            euler_to_rot(0.1 * np.sin(k), 0.08 * np.cos(k), 0.3 * k),
        )
        for k in range(6)
    ]
    poses.append((np.array([0.0, 0.3, -2.0]), euler_to_rot(0.05, np.radians(75.0), 0.2)))
    differ = total = 0
    for k, (pos, rot) in enumerate(poses):
        img = ren.render(pos, rot, lines, frame=100 + k).astype(float)
        ref = _reference_frame(ren, pos, rot, lines, 100 + k)
        assert np.abs(img - ref).max() <= 1.0
        differ += np.count_nonzero(img != ref)
        total += img.size
    assert differ <= 2e-4 * total  # float32 against float64 at the half-DN ties
    # and the comparison sees a wrong frame: another frame's noise
    wrong = ren.render(*poses[0], lines, frame=99).astype(float)
    assert np.count_nonzero(wrong != _reference_frame(ren, *poses[0], lines, 100)) > 0.1 * wrong.size
