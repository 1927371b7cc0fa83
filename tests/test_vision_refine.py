"""The extractor against plain references: the batched refinement (``LineExtractor._refine``: all seeds'
profiles in one set of array operations) gives the same lines as a one-line-at-a-time refinement written
plainly, to rounding; the frame's percentiles are those of the sorted samples; U and the h_i are formed with
``np.cross``'s bits."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from offboard.core.camera import CameraConfig
from offboard.core.features import orient_normal, q2, q2_normalized
from offboard.core.geometry import cross, euler_to_rot
from offboard.core.scene import StripeConfig
from offboard.core.vision import DetectedLine, ExtractorConfig, LineExtractor, _percentiles
from sim_bridge.renderer import Renderer, parallel_lines

LINES = parallel_lines(2, 2.0)
DISTORTED = CameraConfig(k1=-0.12, k2=0.02, p1=0.0005, p2=-0.0003)


def _median(x: np.ndarray) -> float:
    s = np.sort(x)
    n = s.size
    return float(s[n // 2]) if n % 2 else 0.5 * float(s[n // 2 - 1] + s[n // 2])


def ref_sample_line(ex: LineExtractor, n: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    a, b, c = n
    ab = float(np.hypot(a, b))
    if ab < 1e-9:
        return None
    nrm = np.array([a, b]) / ab
    p0 = -c / ab * nrm
    d = np.array([-nrm[1], nrm[0]])
    x0, x1, y0, y1 = ex._box
    lo, hi = -np.inf, np.inf
    for pc, dc, mn, mx in ((p0[0], d[0], x0, x1), (p0[1], d[1], y0, y1)):
        if abs(dc) < 1e-12:
            if pc < mn or pc > mx:
                return None
            continue
        ta, tb = (mn - pc) / dc, (mx - pc) / dc
        lo, hi = max(lo, min(ta, tb)), min(hi, max(ta, tb))
    if not hi > lo:
        return None
    lam = np.linspace(lo, hi, 3 * ex.config.profiles)
    pts = p0[None, :] + lam[:, None] * d[None, :]
    u, v = ex.camera.normalized_to_pixel(pts[:, 0], pts[:, 1])
    w, h = ex.camera.width, ex.camera.height
    idx = np.nonzero((u >= 2.0) & (u <= w - 3.0) & (v >= 2.0) & (v <= h - 3.0))[0]
    if idx.size < ex.config.min_points:
        return None
    lam_in = np.linspace(lam[idx[0]], lam[idx[-1]], ex.config.profiles)
    span_px = np.hypot(u[idx[-1]] - u[idx[0]], v[idx[-1]] - v[idx[0]])
    if span_px < 4.0 * ex.config.min_points:
        return None
    return p0[None, :] + lam_in[:, None] * d[None, :], nrm


def ref_centroid(prof: np.ndarray, a: np.ndarray, b: np.ndarray, pol: int, margin: int = 3, bg: int = 3
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Profile by profile: the first moment of the stripe over ``[a - margin, b + margin]`` above the line
    through the means of the ``bg`` samples on each side."""
    k, n = prof.shape
    cen, good = 0.5 * (a + b), np.zeros(k, bool)
    for i in range(k):
        lo, hi = a[i] - margin, b[i] + margin
        ok = lo - bg >= 0 and hi + bg <= n - 1
        lo = min(max(lo, bg), n - 1 - bg)
        hi = min(max(hi, lo), n - 1 - bg)
        p = prof[i].astype(np.float64)
        bl, br = p[lo - bg : lo].mean(), p[hi + 1 : hi + bg + 1].mean()
        xl, xr = lo - (bg + 1) / 2.0, hi + (bg + 1) / 2.0
        j = np.arange(lo, hi + 1, dtype=np.float64)
        above = pol * (p[lo : hi + 1] - (bl + (br - bl) / (xr - xl) * (j - xl)))
        if ok and above.sum() > 0.0:
            cen[i], good[i] = (above * j).sum() / above.sum(), True
    return cen, good


def ref_refine(ex: LineExtractor, img: np.ndarray, n: np.ndarray, half_px: float) -> DetectedLine | None:
    """The refinement of one seed, written plainly."""
    cfg, cam = ex.config, ex.camera
    sampled = ref_sample_line(ex, n)
    if sampled is None:
        return None
    pts, nrm = sampled
    J = int(np.ceil(half_px)) + 3
    step = 1.0 / cam.fx
    s = np.arange(-J, J + 1) * step
    mu, mv = cam.normalized_to_pixel(pts[:, 0:1] + s[None, :] * nrm[0], pts[:, 1:2] + s[None, :] * nrm[1])
    prof = cv2.remap(img, mu.astype(np.float32), mv.astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE).astype(np.float32)
    scale = np.maximum(0.5 * np.hypot(mu[:, J + 1] - mu[:, J - 1], mv[:, J + 1] - mv[:, J - 1]), 1e-3)
    if cfg.polarity != 0:
        pol = cfg.polarity
    else:
        g0 = prof[:, 2:] - prof[:, :-2]
        pol = 1 if float(np.mean(np.argmax(g0, axis=1) < np.argmin(g0, axis=1))) >= 0.5 else -1
    g = prof[:, 2:] - prof[:, :-2]
    g[:, 1:-1] = 0.5 * g[:, 1:-1] + 0.25 * (g[:, :-2] + g[:, 2:])
    g *= (0.5 * pol) / scale[:, None]
    ia, ib = np.argmax(g, axis=1), np.argmin(g, axis=1)
    rows = np.arange(g.shape[0])
    strength = np.minimum(g[rows, ia], -g[rows, ib])
    width = (ib - ia) * scale
    ok = (ia < ib) & (strength > ex._edge_thr) & (width < 2.0 * ex._max_stripe + 4.0)
    if np.count_nonzero(ok) < cfg.min_points:
        return None
    ok &= strength > 0.35 * _median(strength[ok])
    cen, good = ref_centroid(prof, ia + 1, ib + 1, pol)
    ok &= good
    if np.count_nonzero(ok) < cfg.min_points:
        return None
    mid = (cen - J) * step
    rays = np.stack([pts[:, 0] + mid * nrm[0], pts[:, 1] + mid * nrm[1], np.ones(len(mid))], axis=1)
    rays /= np.linalg.norm(rays, axis=1)[:, None]
    keep, normal, res_px = ok, None, np.zeros(0)
    for _ in range(3):
        if np.count_nonzero(keep) < cfg.min_points:
            return None
        r = rays[keep]
        normal = np.linalg.eigh(r.T @ r)[1][:, 0]
        res_px = (rays @ normal) * cam.fx
        sigma = 1.4826 * _median(np.abs(res_px[keep]))
        new = ok & (np.abs(res_px) < max(cfg.fit_tol_px, 3.0 * sigma))
        if np.array_equal(new, keep):
            break
        keep = new
    count = int(np.count_nonzero(keep))
    coverage = count / float(cfg.profiles)
    if count < cfg.min_points or coverage < cfg.min_coverage:
        return None
    rms = float(np.sqrt(np.mean(res_px[keep] ** 2)))
    conf = float(min(coverage, 1.0) / (1.0 + (rms / 0.5) ** 2))
    if rms > cfg.max_rms_px or conf < cfg.min_confidence:
        return None
    centre = rays[keep][count // 2]
    assert normal is not None
    return DetectedLine(normal, centre / centre[2], conf, _median(width[keep]), rms, count)


def _cases() -> list[tuple[CameraConfig, StripeConfig, int]]:
    """(camera, stripes, polarity) with bright, dark and either-polarity stripes, pinhole and distorted."""
    return [
        (CameraConfig(), StripeConfig(noise_sigma=2.0), 1),
        (DISTORTED, StripeConfig(noise_sigma=3.0, brightness_jitter=0.1), 1),
        (CameraConfig(), StripeConfig(stripe_level=30.0, ground_level=140.0, noise_sigma=2.0), -1),
        (DISTORTED, StripeConfig(noise_sigma=2.0, motion_blur_px=5.0), 0),
    ]


@pytest.mark.parametrize("case", range(4))
def test_batched_refinement_matches_the_one_line_reference(case: int) -> None:
    cam, st, pol = _cases()[case]
    ex = LineExtractor(cam, ExtractorConfig(expected_lines=2, polarity=pol, tracking=False))
    ren = Renderer(cam, st, seed=case)
    rng = np.random.default_rng(10 + case)
    compared = found = 0
    for k in range(12):
        pos = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), -rng.uniform(1.0, 6.0)])
        R = euler_to_rot(*np.radians(rng.uniform(-20, 20, 3)))
        img = ren.render(pos, R, LINES, frame=k)
        lines = ex.detect(img)  # sets the frame's edge threshold
        small = cv2.resize(img, ex._small_size, interpolation=cv2.INTER_AREA)
        seeds = list(ex._coarse(small))
        # the tracker's seeds (narrow windows of different widths), perturbed seeds, and lines off the image
        seeds += [(ln.n, ln.width_px / 2.0 + 0.03 * cam.fx) for ln in lines]
        for n, half in list(seeds):
            tilt = n + rng.normal(0.0, 0.01, 3)
            seeds.append((tilt / np.linalg.norm(tilt), half * rng.uniform(0.3, 1.5)))
        # narrow windows beside a stripe, its edges just outside them (processed with the wide windows above)
        for ln in lines:
            for shift_px in (-14.0, -9.0, -6.0, 6.0, 9.0, 14.0):
                n = ln.n - np.array([0.0, 0.0, shift_px / cam.fx * np.hypot(ln.n[0], ln.n[1])])
                seeds.append((n / np.linalg.norm(n), 4.0))
        seeds += [(np.array([0.0, 0.0, 1.0]), 10.0), (np.array([1.0, 0.0, 5.0]) / np.sqrt(26.0), 10.0)]
        got = ex._refine(img, seeds)
        assert len(got) == len(seeds)
        for (n, half), line in zip(seeds, got, strict=True):
            ref = ref_refine(ex, img, n, half)
            compared += 1
            assert (line is None) == (ref is None), (k, n, half)
            if line is None or ref is None:
                continue
            found += 1
            assert abs(abs(float(line.n @ ref.n)) - 1.0) < 1e-12
            np.testing.assert_allclose(line.point, ref.point, rtol=0, atol=1e-12)
            assert line.inliers == ref.inliers
            assert line.width_px == pytest.approx(ref.width_px, abs=1e-9)
            assert line.rms_px == pytest.approx(ref.rms_px, rel=1e-9, abs=1e-12)
            assert line.confidence == pytest.approx(ref.confidence, rel=1e-9)
    assert found > compared // 4  # the comparison is not only of rejections


def test_each_line_sees_only_its_own_window() -> None:
    """A stronger stripe just outside a narrow window does not capture that line's profiles, although a
    wider window in the same batch covers it."""
    cam = CameraConfig()
    ex = LineExtractor(cam, ExtractorConfig(expected_lines=2))
    rng = np.random.default_rng(5)
    level = np.clip(90.0 + rng.normal(0.0, 2.0, cam.shape), 0, 255)
    level[:, 296:306] = 170.0  # the stripe
    level[:, 330:342] = 255.0  # a brighter one 30 px to its right
    img = cv2.GaussianBlur(level.astype(np.uint8), (0, 0), 0.8)
    ex.detect(img)
    x_centre = (300.5 - cam.cx) / cam.fx
    seeds = [(np.array([1.0, 0.0, -x_centre]) / np.hypot(1.0, x_centre), 14.0),
             (np.array([1.0, 0.0, -x_centre]) / np.hypot(1.0, x_centre), 45.0)]
    got = ex._refine(img, seeds)
    for (n, half), ln in zip(seeds, got, strict=True):
        ref = ref_refine(ex, img, n, half)
        assert ln is not None and ref is not None
        np.testing.assert_allclose(ln.point, ref.point, rtol=0, atol=1e-12)
    assert got[0] is not None and got[1] is not None
    assert abs(got[0].point[0] * cam.fx + cam.cx - 300.5) < 0.5  # the narrow window's own stripe
    assert got[1].point[0] * cam.fx + cam.cx > 320.0  # the wide window: the brighter stripe


def test_batched_refinement_of_no_seed_and_of_unusable_seeds() -> None:
    cam = CameraConfig()
    ex = LineExtractor(cam, ExtractorConfig(expected_lines=2))
    img = Renderer(cam, StripeConfig(), 0).render(np.array([0.0, 0.0, -3.0]), np.eye(3), LINES)
    assert ex._refine(img, []) == []
    assert ex._refine(img, [(np.array([0.0, 0.0, 1.0]), 8.0), (np.array([0.0, 1.0, 3.0]) / np.sqrt(10.0), 8.0)]) \
        == [None, None]


def test_percentiles_match_numpy() -> None:
    rng = np.random.default_rng(2)
    for k in range(60):
        img = rng.integers(0, 256, (int(rng.integers(16, 400)), int(rng.integers(16, 500))), dtype=np.uint8)
        if k % 3 == 0:
            img[:] = k  # a flat frame
        elif k % 3 == 1:
            img = np.clip(rng.normal(90.0, 5.0, img.shape), 0, 255).astype(np.uint8)  # a narrow histogram
        # the smallest value v with at least q N of the N samples <= v
        samples = np.sort(img[::2, ::2].ravel())
        ref = [samples[max(math.ceil(q * samples.size) - 1, 0)] for q in np.array([0.01, 0.5, 0.99])]
        assert _percentiles(img) == tuple(int(x) for x in ref)


def test_features_cross_products_have_np_cross_bits() -> None:
    """q2 (Section III-B) and orient_normal with geometry.cross: the same bits as with ``np.cross``."""
    rng = np.random.default_rng(5)
    for _ in range(300):
        a, b = rng.normal(size=(2, 3)) * 10.0 ** rng.uniform(-6, 6, (2, 1))
        assert np.array_equal(cross(a, b), np.cross(a, b))
        assert np.array_equal(cross(a.tolist(), b.tolist()), np.cross(a, b))
        h = rng.normal(size=(int(rng.integers(2, 6)), 3))
        h /= np.linalg.norm(h, axis=1)[:, None]
        ref = rng.normal(size=3)
        terms = np.array([np.cross(h[i], h[j]) for i in range(len(h)) for j in range(i + 1, len(h))])
        signs = np.where(terms @ ref >= 0.0, 1.0, -1.0)
        assert np.array_equal(q2(h, ref), signs @ terms)
        v = signs @ terms
        assert np.array_equal(q2_normalized(h, ref), v / float(np.linalg.norm(v)))
        U, ray = h[1] / np.linalg.norm(h[1]), rng.normal(size=3)
        n = h[0] / np.linalg.norm(h[0])
        assert np.array_equal(orient_normal(h[0], U, ray), n if n @ np.cross(U, ray) >= 0.0 else -n)
