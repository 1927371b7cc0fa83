"""From a grayscale frame to the line features of Section II: ``h_i`` and ``U`` in the body frame.

Pipeline (Remark 2.1 of the paper, plus a sub-pixel refinement):

1. **Checks** - the frame must be a 2-D uint8 array of the camera's size (3-channel BGR is converted);
   a dark or featureless frame gives :class:`~offboard.features.FeaturesLost`.
2. **Coarse detection** - the frame is reduced (``detect_width``, 320 px by default), Canny finds
   edges, the edge pixels are moved to an undistorted image of the whole field (so image lines are
   straight), and the standard Hough transform gives candidate lines; lines that stay within half a
   stripe width of each other across the image (the two edges of a stripe) seed a single
   refinement. With tracking on, the previous frame's lines are tried first and the Hough stage is
   skipped when all the expected lines are found again.
3. **Refinement** (full resolution, distortion-exact) - across each candidate, short intensity
   profiles are sampled along straight segments *of the ideal (undistorted) image plane*, mapped
   through the lens distortion to pixels. In each profile the stripe's two edges (rising then falling
   for bright stripes) are found, and the first moment of the stripe's intensity between them (above
   a linear background) is one point of the stripe's centre line, in ideal normalised coordinates:
   this merges the two edges of a stripe into one line, with no bias from the edges' pixel phase.
   A plane through the optical centre is fitted to those rays (least squares on the unit sphere,
   with outlier rejection): its normal is the camera-frame ``h`` up to sign.
4. **Selection** - duplicates (the two edges of one stripe seeded separately) are merged; the lines
   of the target are parallel in space, so their normals must all be orthogonal to one direction
   ``U``: the largest consistent set is kept (spurious edges are rejected), trimmed to the expected
   count by confidence. Fewer than ``min_lines`` lines give ``FeaturesLost``.
5. **Features** - normals are rotated to the body frame with the mount rotation (the optical centre is
   taken at the body origin, the paper's assumption: a mount offset is ignored), ``U =
   q2_normalized(h, reference)`` with the previous ``U`` (tracking) or the body ``x`` axis as the sign
   reference, and each ``h_i`` gets its sign from ``orient_normal`` with a ray through the line.

Each line's confidence in [0, 1] combines the fraction of profiles that found the stripe and the fit's
RMS residual. The centre of the stripe's image is not exactly the image of its centre line under
perspective: the error is second order in ``w / d``, of the order of ``w^2 / (8 d^2)`` rad for a
stripe of width ``w`` at distance ``d`` (~0.03 deg for 10 cm at 1.4 m; measured figures in
benchmarks/bench_vision.py).

Public API: :class:`ExtractorConfig`, :class:`LineExtractor` (``extract(frame, t)``, ``reset()``,
``detect(frame)``), :class:`DetectedLine`, and :class:`PixelFeatureSource` (``measure(t, position,
rotation)``: render from the true pose, then extract - the simulated camera).

Pure computation: the time stamp comes from the caller; no I/O. The same :class:`LineExtractor` works
on rendered frames, video files and live cameras (anything that yields uint8 grayscale or BGR arrays).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .camera import CameraConfig
from .features import FeaturesLost, LineFeatures, WorldLine, orient_normal, q2_normalized


@dataclass(frozen=True)
class ExtractorConfig:
    """Tuning of :class:`LineExtractor`. Pixel quantities are at the camera's full resolution."""

    expected_lines: int | None = None  # the target's line count; extra detections are trimmed
    min_lines: int = 2  # fewer usable lines -> FeaturesLost
    polarity: int = 1  # +1 stripes brighter than the ground, -1 darker, 0 either
    detect_width: int = 320  # width of the reduced image used by Canny + Hough
    max_candidates: int = 8  # coarse candidates refined per frame
    profiles: int = 40  # profiles sampled across each line
    max_stripe_px: float | None = None  # widest stripe expected in the image (default 0.16 fx)
    min_edge: float = 6.0  # minimum edge strength, DN per pixel ...
    min_edge_rel: float = 0.12  # ... and relative to the frame's contrast (p99 - p50 or p50 - p1)
    min_points: int = 8  # minimum profiles with both edges found
    min_coverage: float = 0.2  # minimum fraction of the profiles with the stripe found
    fit_tol_px: float = 1.0  # residuals beyond max(this, 3 sigma) are outliers
    max_rms_px: float = 1.0  # a fit with a larger RMS residual is not a stripe
    min_confidence: float = 0.1  # weaker lines are dropped
    merge_deg: float = 0.5  # refined lines closer than this are the same line
    parallel_deg: float = 1.0  # tolerance of the common-direction (vanishing point) test
    min_dynamic_range: float = 12.0  # p99 - p1 of a usable frame, DN
    min_brightness: float = 15.0  # p99 of a usable frame, DN
    tracking: bool = True  # False: every frame is processed alone (U's sign from the body x axis)
    track_max_gap_s: float = 0.5  # beyond this gap the previous lines are not used as seeds
    u_reference_gap_s: float = 1.0  # the last U (even across lost frames) fixes U's sign for this long

    @classmethod
    def for_target(cls, camera: CameraConfig, stripes: object, line_count: int, **overrides: object) -> ExtractorConfig:
        """The settings for a target of ``line_count`` stripes drawn as ``stripes`` (a
        ``sim_bridge.renderer.StripeConfig`` or anything with ``polarity`` and ``width_m``): the expected
        count, the stripes' polarity and the widest stripe to expect, the painted width seen from 0.6 m
        (the region of the paper's Fig. 6 keeps the camera farther than that from the lines)."""
        kw: dict[str, object] = {
            "expected_lines": int(line_count),
            "polarity": int(stripes.polarity),
            "max_stripe_px": max(8.0, camera.fx * float(stripes.width_m) / 0.6),
        }
        kw.update(overrides)
        return cls(**kw)


@dataclass(frozen=True)
class DetectedLine:
    """One refined stripe (camera frame; the sign of ``n`` is arbitrary before the features are formed)."""

    n: np.ndarray  # unit normal of the plane through the optical centre, camera frame
    point: np.ndarray  # a ray through the line (camera frame, ideal normalised (x, y, 1))
    confidence: float
    width_px: float  # median stripe width across the line, pixels
    rms_px: float
    inliers: int


class LineExtractor:
    """Extracts the stripes' line features from frames of one camera (stateful only when tracking)."""

    def __init__(self, camera: CameraConfig, config: ExtractorConfig | None = None) -> None:
        self.camera = camera
        self.config = config or ExtractorConfig()
        cfg = self.config
        self._max_stripe = cfg.max_stripe_px if cfg.max_stripe_px is not None else 0.16 * camera.fx
        # reduced detection image: same lens scaled, then undistorted with the scaled pinhole
        if camera.width > cfg.detect_width:
            sw = int(cfg.detect_width)
            sh = max(16, int(round(camera.height * sw / camera.width)))
        else:
            sw, sh = camera.width, camera.height
        self._small_size = (sw, sh)
        self._small = camera.scaled(sw, sh)
        # bounding box of the image in ideal normalised coordinates (where lines are sampled)
        u = np.concatenate([np.linspace(0, camera.width - 1, 64), np.full(48, camera.width - 1.0),
                            np.linspace(0, camera.width - 1, 64), np.zeros(48)])
        v = np.concatenate([np.zeros(64), np.linspace(0, camera.height - 1, 48),
                            np.full(64, camera.height - 1.0), np.linspace(0, camera.height - 1, 48)])
        bx, by = camera.pixel_to_normalized(u, v)
        self._box = (float(bx.min()), float(bx.max()), float(by.min()), float(by.max()))
        # the undistorted detection image's pinhole: covers the whole frame (no periphery lost)
        self._maps = None
        self._detect_K = self._small.K
        if camera.has_distortion:
            x0, x1, y0, y1 = self._box
            fxn, fyn = (sw - 1) / (x1 - x0), (sh - 1) / (y1 - y0)
            self._detect_K = np.array([[fxn, 0.0, -x0 * fxn], [0.0, fyn, -y0 * fyn], [0.0, 0.0, 1.0]])
            # where each pixel of the reduced (distorted) image lands in the undistorted detection image:
            # Canny runs on the distorted image and only its edge pixels are moved (cheaper than remapping)
            uu, vv = np.meshgrid(np.arange(sw, dtype=float), np.arange(sh, dtype=float))
            xn, yn = self._small.pixel_to_normalized(uu, vv)
            self._maps = (np.clip(np.rint(fxn * xn - x0 * fxn), 0, sw - 1).astype(np.intp),
                          np.clip(np.rint(fyn * yn - y0 * fyn), 0, sh - 1).astype(np.intp))
        self._ref_cam_default = camera.body_to_camera(np.array([1.0, 0.0, 0.0]))
        self._edge_thr = self.config.min_edge  # set from each frame's contrast
        self.reset()

    def reset(self) -> None:
        """Forget the tracked lines and the previous U."""
        self._prev: list[DetectedLine] = []
        self._prev_U: np.ndarray | None = None
        self._prev_t: float | None = None
        self.last_used_tracking = False

    def _lost(self, t: float, reason: str) -> FeaturesLost:
        """Drop the tracked lines; the last U stays the sign reference for ``u_reference_gap_s``."""
        self._prev = []
        self.last_used_tracking = False
        return FeaturesLost(t, reason)

    def _reference_U(self, t: float) -> np.ndarray | None:
        if not self.config.tracking or self._prev_U is None or self._prev_t is None:
            return None
        if not 0.0 <= t - self._prev_t <= self.config.u_reference_gap_s:
            return None
        return self._prev_U

    # -- public ---------------------------------------------------------------------------------
    def extract(self, frame: object, t: float) -> LineFeatures | FeaturesLost:
        """Features of one frame taken at time ``t`` (s); never raises for a bad frame."""
        try:
            img, problem = self._check(frame)
            if problem:
                return self._lost(t, problem)
            return self._extract(img, float(t))
        except (cv2.error, ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
            return self._lost(t, f"extraction failed: {exc}")

    def detect(self, frame: np.ndarray) -> list[DetectedLine]:
        """Lines (camera frame) of one frame without tracking, selection or features (for diagnostics)."""
        img, problem = self._check(frame)
        if problem:
            return []
        small = cv2.resize(img, self._small_size, interpolation=cv2.INTER_AREA)
        levels = _percentiles(small)
        self._edge_thr = self._edge_threshold(levels)
        return self._refine_all(img, self._coarse(small, levels), None)

    def _edge_threshold(self, levels: tuple[int, int, int]) -> float:
        p1, p50, p99 = levels
        contrast = max(float(max(p99 - p50, p50 - p1)), 1.0)
        return max(self.config.min_edge, self.config.min_edge_rel * contrast)

    # -- stages -------------------------------------------------------------------------------------
    def _check(self, frame: object) -> tuple[np.ndarray, str]:
        cam = self.camera
        if not isinstance(frame, np.ndarray):
            return np.zeros(0), f"frame is a {type(frame).__name__}, not an image array"
        if frame.dtype != np.uint8:
            return frame, f"frame dtype {frame.dtype}, expected uint8"
        if frame.ndim == 3 and frame.shape[2] in (3, 4):
            code = cv2.COLOR_BGR2GRAY if frame.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
            frame = cv2.cvtColor(np.ascontiguousarray(frame), code)
        if frame.ndim != 2:
            return frame, f"frame shape {frame.shape}, expected ({cam.height}, {cam.width})"
        if frame.shape != (cam.height, cam.width):
            return frame, f"frame size {frame.shape[1]}x{frame.shape[0]}, expected {cam.width}x{cam.height}"
        return np.ascontiguousarray(frame), ""

    def _extract(self, img: np.ndarray, t: float) -> LineFeatures | FeaturesLost:
        cfg = self.config
        small = img
        if img.shape[1] > self._small_size[0]:
            small = cv2.resize(img, self._small_size, interpolation=cv2.INTER_AREA)
        p1, p50, p99 = _percentiles(small)
        if p99 < cfg.min_brightness or p99 - p1 < cfg.min_dynamic_range:
            return self._lost(t, f"dark or featureless frame (p1={p1}, p99={p99})")

        self._edge_thr = self._edge_threshold((p1, p50, p99))
        tracked = bool(
            cfg.tracking and self._prev and self._prev_t is not None and 0.0 <= t - self._prev_t <= cfg.track_max_gap_s
        )
        lines: list[DetectedLine] = []
        self.last_used_tracking = False
        if tracked:
            lines = self._refine_all(img, [(ln.n, ln.width_px / 2.0 + 0.03 * self.camera.fx) for ln in self._prev],
                                     None)
            want = cfg.expected_lines or len(self._prev)
            self.last_used_tracking = len(lines) >= want  # else detect afresh (a line may be back in view)
        if not self.last_used_tracking:
            lines = self._refine_all(img, self._coarse(small, (p1, p50, p99)), lines)

        prev_U = self._reference_U(t)
        ref_cam = self._ref_cam_default if prev_U is None else self.camera.body_to_camera(prev_U)
        lines = self._select(lines, ref_cam)
        if len(lines) < cfg.min_lines:
            expected = f" (expected {cfg.expected_lines})" if cfg.expected_lines else ""
            return self._lost(t, f"{len(lines)} usable line(s) found{expected}")

        # sort left to right in the image (deterministic order)
        lines.sort(key=lambda ln: ln.point[0] / ln.point[2])
        R_bc = self.camera.mount_rotation
        normals_b = np.array([R_bc @ ln.n for ln in lines])
        ref = prev_U if prev_U is not None else np.array([1.0, 0.0, 0.0])
        U = q2_normalized(normals_b, ref)
        h = np.array([orient_normal(nb, U, R_bc @ ln.point) for nb, ln in zip(normals_b, lines, strict=True)])
        conf = np.array([ln.confidence for ln in lines])
        self._prev, self._prev_U, self._prev_t = lines, U, t
        return LineFeatures(t, h, U, conf)

    def _coarse(self, small: np.ndarray, levels: tuple[int, int, int] | None = None) -> list[tuple[np.ndarray, float]]:
        """Candidate lines (camera-frame normal, profile half-window in px) from Canny + Hough."""
        cfg = self.config
        if small.shape[1] != self._small_size[0]:
            small = cv2.resize(small, self._small_size, interpolation=cv2.INTER_AREA)
        if levels is None:
            levels = _percentiles(small)
        _, p50, p99 = levels
        p1 = levels[0]
        contrast = max(float(max(p99 - p50, p50 - p1)), 1.0)
        high = max(20.0, 2.0 * contrast)
        edges = cv2.Canny(small, 0.5 * high, high)
        if self._maps is not None:  # move the edge pixels to the undistorted detection image
            pts = cv2.findNonZero(edges)
            edges = np.zeros_like(edges)
            if pts is not None:
                pts = pts.reshape(-1, 2)
                xs, ys = pts[:, 0], pts[:, 1]
                edges[self._maps[1][ys, xs], self._maps[0][ys, xs]] = 255
        sw, sh = self._small_size
        thr = max(15, int(0.15 * min(sw, sh)))
        found = cv2.HoughLines(edges, 1.0, np.radians(2.0), thr)
        if found is None:
            return []
        fx, fy, cx, cy = self._detect_K[0, 0], self._detect_K[1, 1], self._detect_K[0, 2], self._detect_K[1, 2]
        # Hough lines that stay within a stripe width (the widest expected, plus 3 px) of the strongest one
        # across the image - peaks of one edge, the other edge of its stripe - seed a single refinement
        # (found is sorted by votes). Half a width split stripes wider than half the widest into two lone
        # edges, each refined in a window too narrow for the stripe (a line 1 m below missed 1 time in 4).
        m = 8 * cfg.max_candidates
        rho, theta = found[:m, 0, 0].astype(float), found[:m, 0, 1].astype(float)
        c, s = np.cos(theta), np.sin(theta)
        centre = np.array([(sw - 1) / 2.0, (sh - 1) / 2.0])
        foot = rho - (c * centre[0] + s * centre[1])  # signed distance of each line from the centre
        half_len = 0.3 * float(np.hypot(sw, sh))
        px = centre[0] + foot * c  # the line's point nearest the centre, and two points half_len away
        py = centre[1] + foot * s
        ptx = np.stack([px, px - half_len * s, px + half_len * s], axis=1)
        pty = np.stack([py, py + half_len * c, py - half_len * c], axis=1)
        tol = self._max_stripe * sw / self.camera.width + 3.0
        free = np.ones(rho.size, bool)
        seeds: list[tuple[np.ndarray, float]] = []
        px_per_detect = self.camera.fx / fx  # full-resolution pixels per detection-image pixel
        big = self._max_stripe + 0.02 * self.camera.fx
        margin = 0.03 * self.camera.fx  # the Hough line's own error (2 deg bins) across the image
        while len(seeds) < cfg.max_candidates:
            left = np.nonzero(free)[0]
            if left.size == 0:
                break
            i = int(left[0])
            dist = np.abs(ptx[left] * c[i] + pty[left] * s[i] - rho[i]).max(axis=1)
            members = left[dist <= tol]
            free[members] = False
            # when the cluster holds both edges of the stripe, its spread gives the stripe's centre and
            # width, and a narrow profile window; a lone edge needs the widest window
            offs = ptx[members, 0] * c[i] + pty[members, 0] * s[i] - rho[i]
            lo, hi = float(min(offs.min(), 0.0)), float(max(offs.max(), 0.0))
            r_i = rho[i] + 0.5 * (lo + hi)
            spread = (hi - lo) * px_per_detect
            half = big if spread < 2.0 * px_per_detect else min(big, 0.5 * spread + margin)
            nrm = np.array([c[i] * fx, s[i] * fy, c[i] * cx + s[i] * cy - r_i])
            seeds.append((nrm / np.linalg.norm(nrm), half))
        return seeds

    def _refine_all(self, img: np.ndarray, seeds: list[tuple[np.ndarray, float]],
                    have: list[DetectedLine] | None) -> list[DetectedLine]:
        out = list(have or [])
        for n, half in seeds:
            fx = self.camera.fx
            if any(abs(float(n @ ln.n)) > np.cos((0.5 * ln.width_px + 4.0) / fx) for ln in out):
                continue  # a seed on (an edge of) a stripe already refined
            ln = self._refine(img, n, half)
            if ln is None:
                continue
            dup = [i for i, o in enumerate(out) if abs(float(ln.n @ o.n)) > np.cos(np.radians(self.config.merge_deg))]
            if dup:
                i = dup[0]
                if ln.confidence > out[i].confidence:
                    out[i] = ln
            else:
                out.append(ln)
        return out

    def _sample_line(self, n: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Points (k, 2) of the line ``n . (x, y, 1) = 0`` inside the image, ideal normalised coords, and
        the unit in-plane normal of the line."""
        a, b, c = n
        ab = float(np.hypot(a, b))
        if ab < 1e-9:
            return None
        nrm = np.array([a, b]) / ab
        p0 = -c / ab * nrm
        d = np.array([-nrm[1], nrm[0]])
        # clip to the normalised bounding box of the image (Liang-Barsky)
        x0, x1, y0, y1 = self._box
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
        lam = np.linspace(lo, hi, 3 * self.config.profiles)
        pts = p0[None, :] + lam[:, None] * d[None, :]
        u, v = self.camera.normalized_to_pixel(pts[:, 0], pts[:, 1])
        w, h = self.camera.width, self.camera.height
        idx = np.nonzero((u >= 2.0) & (u <= w - 3.0) & (v >= 2.0) & (v <= h - 3.0))[0]
        if idx.size < self.config.min_points:
            return None
        # spread the profiles evenly between the first and last visible points (with a distorted lens the
        # image is not convex in the ideal plane: profiles falling outside find no edges and are dropped)
        lam_in = np.linspace(lam[idx[0]], lam[idx[-1]], self.config.profiles)
        span_px = np.hypot(u[idx[-1]] - u[idx[0]], v[idx[-1]] - v[idx[0]])
        if span_px < 4.0 * self.config.min_points:
            return None
        return p0[None, :] + lam_in[:, None] * d[None, :], nrm

    def _refine(self, img: np.ndarray, n: np.ndarray, half_px: float) -> DetectedLine | None:
        """Sub-pixel centre line of the stripe near the line ``n`` (camera frame), or None."""
        cfg = self.config
        cam = self.camera
        sampled = self._sample_line(n)
        if sampled is None:
            return None
        pts, nrm = sampled
        J = int(np.ceil(half_px)) + 3
        step = 1.0 / cam.fx  # ~one pixel in ideal normalised units near the centre
        s = np.arange(-J, J + 1) * step
        mu, mv = cam.normalized_to_pixel(pts[:, 0:1] + s[None, :] * nrm[0], pts[:, 1:2] + s[None, :] * nrm[1])
        prof = cv2.remap(img, mu.astype(np.float32), mv.astype(np.float32), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE).astype(np.float32)
        # pixels per profile step at each profile's centre (distortion changes it away from the centre)
        scale = np.maximum(0.5 * np.hypot(mu[:, J + 1] - mu[:, J - 1], mv[:, J + 1] - mv[:, J - 1]), 1e-3)
        pol = cfg.polarity if cfg.polarity != 0 else self._polarity(prof)
        # smoothed central difference of the profile, sign-normalised (index i <-> sample i + 1)
        g = prof[:, 2:] - prof[:, :-2]
        g[:, 1:-1] = 0.5 * g[:, 1:-1] + 0.25 * (g[:, :-2] + g[:, 2:])
        g *= (0.5 * pol) / scale[:, None]
        ia = np.argmax(g, axis=1)
        ib = np.argmin(g, axis=1)
        rows = np.arange(g.shape[0])
        strength = np.minimum(g[rows, ia], -g[rows, ib])
        thr = self._edge_thr
        width = (ib - ia) * scale
        ok = (ia < ib) & (strength > thr) & (width < 2.0 * self._max_stripe + 4.0)
        if np.count_nonzero(ok) < cfg.min_points:
            return None
        ok &= strength > 0.35 * _median(strength[ok])
        cen, good = _stripe_centroid(prof, ia + 1, ib + 1, pol)
        ok &= good
        if np.count_nonzero(ok) < cfg.min_points:
            return None
        mid = (cen - J) * step  # offset from the seed line, ideal normalised units
        rays = np.empty((pts.shape[0], 3))
        rays[:, 0] = pts[:, 0] + mid * nrm[0]
        rays[:, 1] = pts[:, 1] + mid * nrm[1]
        rays[:, 2] = 1.0
        rays /= np.sqrt(np.einsum("ij,ij->i", rays, rays))[:, None]
        keep = ok
        normal = None
        res_px = np.zeros(0)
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
        return DetectedLine(normal, centre / centre[2], conf, _median(width[keep]), rms, count)

    @staticmethod
    def _polarity(prof: np.ndarray) -> int:
        """+1 when bright-on-dark stripes explain the profiles better than dark-on-bright, else -1."""
        g = prof[:, 2:] - prof[:, :-2]
        return 1 if float(np.mean(np.argmax(g, axis=1) < np.argmin(g, axis=1))) >= 0.5 else -1

    def _select(self, lines: list[DetectedLine], ref_cam: np.ndarray) -> list[DetectedLine]:
        """The largest set of lines sharing one direction (parallel in space), trimmed by confidence."""
        cfg = self.config
        if len(lines) < 2:
            return lines
        tol = np.sin(np.radians(cfg.parallel_deg))
        best, best_score = lines[:0], -np.inf
        for i in range(len(lines)):
            for j in range(i + 1, len(lines)):
                d = _cross(lines[i].n, lines[j].n)
                nd = float(np.linalg.norm(d))
                if nd < np.sin(np.radians(cfg.merge_deg)):
                    continue
                d /= nd
                members = [ln for ln in lines if abs(float(ln.n @ d)) < tol]
                score = sum(m.confidence for m in members) + 0.1 * abs(float(d @ ref_cam))
                if score > best_score:
                    best, best_score = members, score
        if not best:
            return []
        if cfg.expected_lines is not None and len(best) > cfg.expected_lines:
            best = sorted(best, key=lambda ln: -ln.confidence)[: cfg.expected_lines]
        return best


def _percentiles(img: np.ndarray) -> tuple[int, int, int]:
    """1st, 50th and 99th percentiles of a uint8 image (from a 2x2-subsampled histogram)."""
    hist = np.bincount(img[::2, ::2].ravel(), minlength=256).cumsum()
    p1, p50, p99 = np.searchsorted(hist, np.array([0.01, 0.5, 0.99]) * hist[-1])
    return int(p1), int(p50), int(p99)


def _median(x: np.ndarray) -> float:
    """Median of a small 1-D array (np.median's overhead dominates at this size)."""
    s = np.sort(x)
    n = s.size
    return float(s[n // 2]) if n % 2 else 0.5 * float(s[n // 2 - 1] + s[n // 2])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _stripe_centroid(prof: np.ndarray, a: np.ndarray, b: np.ndarray, pol: int,
                     margin: int = 3, bg: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Sub-sample centre of each profile's stripe, whose edges are near samples ``a < b``.

    The first moment of the stripe's intensity over ``[a - margin, b + margin]``, above a linear
    background through the means of ``bg`` samples on each side. Unlike interpolating the edge peaks it
    is not biased by the edges' sampling phase. Sums over index ranges come from cumulative sums, so
    the cost is O(samples) per profile. Returns the centres (sample indices) and a validity mask.
    """
    k, n = prof.shape
    lo = a - margin
    hi = b + margin
    good = (lo - bg >= 0) & (hi + bg <= n - 1)
    lo = np.clip(lo, bg, n - 1 - bg)
    hi = np.clip(hi, lo, n - 1 - bg)
    j = np.arange(n, dtype=np.float64)
    c0 = np.zeros((k, n + 1))
    c1 = np.zeros((k, n + 1))
    np.cumsum(prof, axis=1, out=c0[:, 1:])
    np.cumsum(prof * j[None, :], axis=1, out=c1[:, 1:])
    rows = np.arange(k)

    def span(c: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:  # sum over [x0, x1]
        return c[rows, x1 + 1] - c[rows, x0]

    bl = span(c0, lo - bg, lo - 1) / bg
    br = span(c0, hi + 1, hi + bg) / bg
    xl = lo - (bg + 1) / 2.0
    xr = hi + (bg + 1) / 2.0
    slope = (br - bl) / (xr - xl)
    m = (hi - lo + 1).astype(float)
    sj = (lo + hi) * m / 2.0  # sum of j over [lo, hi]
    sjj = (hi * (hi + 1) * (2 * hi + 1) - (lo - 1) * lo * (2 * lo - 1)) / 6.0  # sum of j^2
    s0 = span(c0, lo, hi) - (m * bl + slope * (sj - m * xl))
    s1 = span(c1, lo, hi) - (bl * sj + slope * (sjj - xl * sj))
    s0 *= pol
    s1 *= pol
    good &= s0 > 0.0
    cen = np.where(good, s1 / np.where(good, s0, 1.0), 0.5 * (a + b))
    return cen, good


class PixelFeatureSource:
    """Renders the true pose's frame and extracts its features: the camera of a simulated vehicle.

    ``measure(t, position, rotation)`` renders what the camera sees from the body pose (NED position,
    ``R`` body -> world) and returns the extractor's result stamped ``t`` (the exposure time; delaying
    delivery by ``camera.exposure_latency_s`` is the caller's job). Per-frame noise is seeded from
    ``(seed, t)``, so a run is reproducible.
    """

    def __init__(self, camera: CameraConfig, stripes: object, lines: list[WorldLine], seed: int = 0,
                 extractor: ExtractorConfig | None = None) -> None:
        from sim_bridge.renderer import Renderer, frame_index  # the simulator side; flight code does not need it

        self.camera = camera
        self.lines = list(lines)
        self.renderer = Renderer(camera, stripes, seed)
        self.renderer.check_lines(self.lines)  # a target the renderer cannot draw is a setup error
        if extractor is None:
            extractor = ExtractorConfig.for_target(camera, stripes, len(self.lines))
        self.extractor = LineExtractor(camera, extractor)
        self.last_frame: np.ndarray | None = None
        self._frame_index = frame_index

    def measure(self, t: float, position: np.ndarray, rotation: np.ndarray) -> LineFeatures | FeaturesLost:
        try:
            frame = self.renderer.render(position, rotation, self.lines, self._frame_index(t))
        except ValueError as exc:
            return FeaturesLost(t, f"render failed: {exc}")
        self.last_frame = frame
        return self.extractor.extract(frame, t)
