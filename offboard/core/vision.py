"""From a grayscale frame to the line features of Section II: ``h_i`` and ``U`` in the body frame.

Pipeline (Remark 2.1 of the paper, plus a sub-pixel refinement):

1. **Checks** - the frame must be a 2-D uint8 array of the camera's size (3-channel BGR is converted);
   a dark or featureless frame gives :class:`~offboard.core.features.FeaturesLost`.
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
``detect(frame)``) and :class:`DetectedLine`. The simulated camera (render from the true pose, then
extract) is :class:`sim_bridge.harness.pixel_source.PixelFeatureSource`.

Pure computation: the time stamp comes from the caller; no I/O. The same :class:`LineExtractor` works
on rendered frames, video files and live cameras (anything that yields uint8 grayscale or BGR arrays).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from offboard.core.camera import CameraConfig
from offboard.core.features import FeaturesLost, LineFeatures, orient_normal, q2_normalized


class StripeLook(Protocol):
    """What the extractor needs to know of the painted stripes (``offboard.core.scene.StripeConfig`` is one)."""

    @property
    def polarity(self) -> int: ...  # +1 stripes brighter than the ground, -1 darker

    @property
    def width_m(self) -> float: ...  # painted width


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
    def for_target(cls, camera: CameraConfig, stripes: StripeLook, line_count: int) -> ExtractorConfig:
        """The settings for a target of ``line_count`` stripes drawn as ``stripes``: the expected count, the
        stripes' polarity and the widest stripe to expect, the painted width seen from 0.6 m (the region of
        the paper's Fig. 6 keeps the camera farther than that from the lines)."""
        return cls(expected_lines=int(line_count), polarity=int(stripes.polarity),
                   max_stripe_px=max(8.0, camera.fx * float(stripes.width_m) / 0.6))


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
        """The lines ``have`` plus the refined ``seeds``, in the seeds' order: a seed on a line already
        kept is skipped, a refined line that duplicates a kept one replaces it when more confident."""
        out = list(have or [])
        fx = self.camera.fx
        cos_merge = np.cos(np.radians(self.config.merge_deg))
        for (n, _), ln in zip(seeds, self._refine(img, seeds), strict=True):
            if any(abs(float(n @ o.n)) > np.cos((0.5 * o.width_px + 4.0) / fx) for o in out):
                continue  # a seed on (an edge of) a stripe already refined
            if ln is None:
                continue
            dup = [i for i, o in enumerate(out) if abs(float(ln.n @ o.n)) > cos_merge]
            if dup:
                i = dup[0]
                if ln.confidence > out[i].confidence:
                    out[i] = ln
            else:
                out.append(ln)
        return out

    def _sample_lines(self, n: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Points along each line ``n_l . (x, y, 1) = 0`` (rows of ``n``, (L, 3)) inside the image, ideal
        normalised coords (``x`` and ``y``, (L, profiles) each), the unit in-plane normals (L, 2) of the
        lines, and which lines have enough of their length in view (the points of the others are
        meaningless)."""
        cfg = self.config
        x0, x1, y0, y1 = self._box
        geom = []  # per line: unit normal, foot point p0, direction d and the part [lo, hi] inside the box
        for a, b, c in n.tolist():
            ab = float(np.hypot(a, b))
            if ab < 1e-9:
                geom.append((0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, False))
                continue
            na, nb = a / ab, b / ab
            p0, d = (-c / ab * na, -c / ab * nb), (-nb, na)
            # clip to the normalised bounding box of the image (Liang-Barsky)
            lo, hi, inside = -np.inf, np.inf, True
            for pc, dc, mn, mx in ((p0[0], d[0], x0, x1), (p0[1], d[1], y0, y1)):
                if abs(dc) < 1e-12:
                    inside = inside and mn <= pc <= mx
                    continue
                ta, tb = (mn - pc) / dc, (mx - pc) / dc
                lo, hi = max(lo, min(ta, tb)), min(hi, max(ta, tb))
            inside = inside and hi > lo
            geom.append((na, nb, *p0, *d, lo, hi, True) if inside else (na, nb, *p0, *d, 0.0, 1.0, False))
        na, nb, px, py, dx, dy, lo, hi, inside = np.array(geom).T
        valid = inside != 0.0
        px, py, dx, dy = px[:, None], py[:, None], dx[:, None], dy[:, None]
        lam = np.linspace(lo, hi, 3 * cfg.profiles, axis=1)
        u, v = self.camera.normalized_to_pixel(px + lam * dx, py + lam * dy)
        w, h = self.camera.width, self.camera.height
        vis = (u >= 2.0) & (u <= w - 3.0) & (v >= 2.0) & (v <= h - 3.0)
        # spread the profiles evenly between the first and last visible points (with a distorted lens the
        # image is not convex in the ideal plane: profiles falling outside find no edges and are dropped)
        rows = np.arange(n.shape[0])
        first = np.argmax(vis, axis=1)
        last = lam.shape[1] - 1 - np.argmax(vis[:, ::-1], axis=1)
        lam_in = np.linspace(lam[rows, first], lam[rows, last], cfg.profiles, axis=1)
        span_px = np.hypot(u[rows, last] - u[rows, first], v[rows, last] - v[rows, first])
        valid &= (vis.sum(axis=1) >= cfg.min_points) & (span_px >= 4.0 * cfg.min_points)
        return px + lam_in * dx, py + lam_in * dy, np.stack([na, nb], axis=1), valid

    def _refine(self, img: np.ndarray, seeds: list[tuple[np.ndarray, float]]) -> list[DetectedLine | None]:
        """Sub-pixel centre line of the stripe near each seed (camera-frame normal ``n``, profile half-window
        ``half_px``), or None, in the seeds' order.

        All the seeds' profiles are sampled and processed together (numpy's per-call cost is much of the
        work at this size): one array row per profile, every line's profiles as long as the widest line's, each row
        looking only at its own line's window of samples ``[J - J_l, J + J_l]``.
        """
        cfg = self.config
        cam = self.camera
        out: list[DetectedLine | None] = [None] * len(seeds)
        if not seeds:
            return out
        px, py, nrm, valid = self._sample_lines(np.array([n for n, _ in seeds]))
        lines = np.nonzero(valid)[0].tolist()
        if not lines:
            return out
        if len(lines) < len(seeds):
            px, py, nrm = px[lines], py[lines], nrm[lines]
        n_lines, P = len(lines), cfg.profiles
        J_l = [math.ceil(seeds[i][1]) + 3 for i in lines]
        J = max(J_l)
        step = 1.0 / cam.fx  # ~one pixel in ideal normalised units near the centre
        s = np.arange(-J, J + 1) * step
        mu, mv = cam.normalized_to_pixel((px[:, :, None] + s * nrm[:, 0, None, None]).reshape(n_lines * P, -1),
                                         (py[:, :, None] + s * nrm[:, 1, None, None]).reshape(n_lines * P, -1))
        prof = cv2.remap(img, mu.astype(np.float32), mv.astype(np.float32), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE).astype(np.float32)
        first = np.repeat(J - np.array(J_l), P)  # each row's window: samples [first, last]
        last = 2 * J - first
        # pixels per profile step at each profile's centre (distortion changes it away from the centre)
        scale = np.maximum(0.5 * np.hypot(mu[:, J + 1] - mu[:, J - 1], mv[:, J + 1] - mv[:, J - 1]), 1e-3)
        # central difference of the profile (index i <-> sample i + 1), smoothed by [1, 2, 1] / 4 inside each
        # row's window (its end samples as they are), zero outside the window (an edge found there is weaker
        # than any threshold)
        g_raw = prof[:, 2:] - prof[:, :-2]
        smooth = g_raw.copy()
        smooth[:, 1:-1] = 0.5 * g_raw[:, 1:-1] + 0.25 * (g_raw[:, :-2] + g_raw[:, 2:])
        col = np.arange(g_raw.shape[1])
        inside = (col >= first[:, None]) & (col <= last[:, None] - 2)
        window_end = (col == first[:, None]) | (col == last[:, None] - 2)
        g = np.where(inside, np.where(window_end, g_raw, smooth), 0.0)
        if cfg.polarity != 0:
            pol: int | np.ndarray = cfg.polarity
        else:  # +1 when bright-on-dark stripes explain a line's profiles better than dark-on-bright, else -1
            rising_first = (np.argmax(np.where(inside, g_raw, -np.inf), axis=1)
                            < np.argmin(np.where(inside, g_raw, np.inf), axis=1))
            pol = np.repeat(np.where(rising_first.reshape(n_lines, P).mean(axis=1) >= 0.5, 1, -1), P)
        # sign-normalised (the stripe's first edge rising), in DN per pixel
        g *= ((0.5 * pol) / scale)[:, None]
        ia = np.argmax(g, axis=1)
        ib = np.argmin(g, axis=1)
        rows = np.arange(g.shape[0])
        strength = np.minimum(g[rows, ia], -g[rows, ib])
        width = (ib - ia) * scale
        ok = (ia < ib) & (strength > self._edge_thr) & (width < 2.0 * self._max_stripe + 4.0)
        ok3, strength3 = ok.reshape(n_lines, P), strength.reshape(n_lines, P)
        n_ok = ok3.sum(axis=1)
        alive = n_ok >= cfg.min_points
        ok3 &= strength3 > 0.35 * _masked_median(strength3, ok3, n_ok)[:, None]
        cen, good = _stripe_centroid(prof, ia + 1, ib + 1, pol, first, last)
        ok = (ok & good).reshape(n_lines, P)
        n_kept = ok.sum(axis=1)
        alive &= n_kept >= cfg.min_points
        mid = ((cen - J) * step).reshape(n_lines, P)  # offset from the seed line, ideal normalised units
        rays = np.empty((n_lines, P, 3))
        rays[:, :, 0] = px + mid * nrm[:, 0:1]
        rays[:, :, 1] = py + mid * nrm[:, 1:2]
        rays[:, :, 2] = 1.0
        rays /= np.linalg.norm(rays, axis=2, keepdims=True)
        # the plane through the optical centre fitted to each line's rays, with outlier rejection (a line
        # whose kept rays stop changing stays as it is: the same rays give the same fit)
        keep, count = ok, n_kept
        for _ in range(3):
            alive &= count >= cfg.min_points
            scatter = np.einsum("lp,lpi,lpj->lij", keep, rays, rays)  # sum of r r^T over the kept rays
            normal = np.linalg.eigh(scatter)[1][:, :, 0]  # its least eigenvector: the plane's normal
            res_px = np.einsum("lpi,li->lp", rays, normal) * cam.fx
            res_abs = np.abs(res_px)
            sigma = 1.4826 * _masked_median(res_abs, keep, count)
            new = ok & (res_abs < np.maximum(cfg.fit_tol_px, 3.0 * sigma)[:, None])
            if (new == keep).all():
                break
            keep = new
            count = keep.sum(axis=1)
        coverage = count / float(P)
        rms = np.sqrt(np.sum((res_px * keep) ** 2, axis=1) / np.maximum(count, 1))
        conf = np.minimum(coverage, 1.0) / (1.0 + (rms / 0.5) ** 2)
        alive &= (count >= cfg.min_points) & (coverage >= cfg.min_coverage)
        alive &= (rms <= cfg.max_rms_px) & (conf >= cfg.min_confidence)
        width_l = _masked_median(width.reshape(n_lines, P), keep, count)
        middle = np.argmax(np.cumsum(keep, axis=1) > (count // 2)[:, None], axis=1)  # the median kept ray
        centre = rays[np.arange(n_lines), middle]
        centre /= centre[:, 2:3]
        found = zip(normal, centre, conf.tolist(), width_l.tolist(), rms.tolist(), count.tolist(), strict=True)
        for i, use, line in zip(lines, alive.tolist(), found, strict=True):
            if use:
                out[i] = DetectedLine(*line)
        return out

    def _select(self, lines: list[DetectedLine], ref_cam: np.ndarray) -> list[DetectedLine]:
        """The largest set of lines sharing one direction (parallel in space), trimmed by confidence."""
        cfg = self.config
        if len(lines) < 2:
            return lines
        tol, sin_merge = np.sin(np.radians(cfg.parallel_deg)), np.sin(np.radians(cfg.merge_deg))
        best, best_score = lines[:0], -np.inf
        for i in range(len(lines)):
            for j in range(i + 1, len(lines)):
                d = np.cross(lines[i].n, lines[j].n)
                nd = float(np.linalg.norm(d))
                if nd < sin_merge:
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
    """1st, 50th and 99th percentiles of a uint8 image (of every other pixel of every other row)."""
    cumulative = np.cumsum(np.bincount(img[::2, ::2].ravel(), minlength=256))
    p1, p50, p99 = np.searchsorted(cumulative, np.array([0.01, 0.5, 0.99]) * cumulative[-1])
    return int(p1), int(p50), int(p99)


def _masked_median(x: np.ndarray, mask: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Median of each row of ``x`` over its ``mask``-ed entries, ``n`` of them (rows without any give an
    arbitrary value)."""
    s = np.sort(np.where(mask, x, np.inf), axis=1)
    rows = np.arange(x.shape[0])
    return 0.5 * (s[rows, (n - 1) // 2] + s[rows, n // 2]).astype(np.float64)


def _stripe_centroid(prof: np.ndarray, a: np.ndarray, b: np.ndarray, pol: int | np.ndarray, first: np.ndarray,
                     last: np.ndarray, margin: int = 3, bg: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Sub-sample centre of each profile's stripe, whose edges are near samples ``a < b``.

    The first moment of the stripe's intensity over ``[a - margin, b + margin]``, above a linear
    background through the means of ``bg`` samples on each side, all within the row's samples
    ``[first, last]``. Unlike interpolating the edge peaks it is not biased by the edges' sampling
    phase. Returns the centres (sample indices) and a validity mask.
    """
    lo = a - margin
    hi = b + margin
    good = (lo - bg >= first) & (hi + bg <= last)
    lo = np.minimum(np.maximum(lo, first + bg), last - bg)[:, None]
    hi = np.minimum(np.maximum(hi[:, None], lo), last[:, None] - bg)
    prof = prof.astype(np.float64)
    j = np.arange(prof.shape[1], dtype=np.float64)
    left = (j >= lo - bg) & (j < lo)  # the background samples on each side, and the stripe's
    right = (j > hi) & (j <= hi + bg)
    stripe = (j >= lo) & (j <= hi)
    bl = np.sum(prof * left, axis=1, keepdims=True) / bg
    br = np.sum(prof * right, axis=1, keepdims=True) / bg
    xl = lo - (bg + 1) / 2.0  # where the two background means are taken
    xr = hi + (bg + 1) / 2.0
    sign = np.reshape(pol, (-1, 1))  # the polarity of each row (or of all)
    above = sign * (prof - (bl + (br - bl) / (xr - xl) * (j - xl)))  # the stripe above the background line
    s0 = np.sum(above * stripe, axis=1)
    s1 = np.sum(above * j * stripe, axis=1)
    good &= s0 > 0.0
    cen = np.where(good, s1 / np.where(good, s0, 1.0), 0.5 * (a + b))
    return cen, good
