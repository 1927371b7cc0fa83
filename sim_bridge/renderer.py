"""A downward camera's view of painted stripes on a textured ground (grayscale, uint8).

Each pixel's ray (through the lens distortion of :class:`offboard.core.camera.CameraConfig`) is cast onto the
ground plane ``z = ground_z`` (NED, so the ground is below a camera at ``z < ground_z``). Rays that do
not reach the ground in front of the camera (above the horizon, beyond ``max_range_m``) see the sky;
points behind the camera are never drawn, which is the near-plane clipping of the infinite lines.

A stripe is the set of ground points within ``width_m / 2`` of a target line (``offboard.core.features.
WorldLine``, which must lie in the ground plane and be horizontal). Stripe edges are anti-aliased with a
signed-distance box filter (the lateral ground distance divided by its pixel gradient), so edges sit at
the right sub-pixel place. The ground carries a world-fixed, periodic band-limited noise texture (it
moves with the ground, not with the image; brightness clipped at 0 DN). After shading: optional optical
blur (Gaussian PSF, kernel truncated at 3 sigma), linear motion blur, brightness gain (with optional
per-frame jitter), Gaussian sensor noise (a window at a per-frame random offset of a fixed, seeded bank
of samples), then quantisation to uint8.

Two implementations of that model, selected by ``StripeConfig.method``:

- ``"homography"`` (fast, ~1 ms CPU per 640x480 frame on one core, ~2.5 ms with lens distortion):
  everything drawn lies in the ground plane, so through a pinhole the ground is a homography of the
  image. The frame is first drawn on an *ideal* (undistorted) pinhole canvas with the camera's ``fx, fy``,
  large enough to hold every pixel's undistorted position: the texture by one ``cv2.warpPerspective`` of
  the periodic tile (``BORDER_REPLICATE`` when the canvas maps inside the 2x2 tile, else ``BORDER_WRAP``);
  each stripe edge projects to a straight line, so the signed pixel distance to it is affine in the
  canvas pixel and the anti-aliased coverage (the same 1-D box filter of one pixel across the edge) is
  computed exactly, only in a window of pixels along the stripe (a run of pixels per row or column; the
  runs of stripes side by side, the usual frame, all at once);
  sky / beyond-range pixels from the ray directions (a linear and a quadratic form of the canvas pixel).
  Lens distortion is then one precomputed ``cv2.remap`` from the canvas to the sensor (identity without
  distortion: the canvas is the image). Blur, brightness, noise and quantisation follow as below
  (brightness, noise and quantisation in one ``cv2.addWeighted`` into uint8).
- ``"raycast"`` (exact per-pixel ray casting, ~10-15 ms): every pixel's distorted ray is intersected with
  the ground; the stripe footprint comes from the analytic ray derivatives on a 4x coarser grid.
- ``"auto"`` (default): the homography unless the undistorted canvas would exceed
  ``_MAX_CANVAS_AREA`` times the image area (a very wide or strongly distorted lens), then the ray cast.

Both honour every option of :class:`StripeConfig`; their frames differ by the resampling of the
distortion remap (a sub-pixel bilinear blur) and the texture/edge sampling, well inside the extractor's
accuracy budget (benchmarks/bench_vision.py).

Deterministic: the texture comes from ``seed`` and the per-frame randomness from ``(seed, frame)``.
Pure computation, no I/O, no clock.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from offboard.core.camera import CameraConfig
from offboard.core.config import Fields
from offboard.core.features import WorldLine

_TEXTURE_SIZE = 512
_FOOTPRINT_DECIMATION = 4
_MAX_CANVAS_AREA = 3.0  # "auto": the homography path when its undistorted canvas is at most this x the image
METHODS = ("auto", "homography", "raycast")


@dataclass(frozen=True)
class StripeConfig:
    """Appearance of the painted stripes, the ground and the sensor. Intensities in DN (0..255)."""

    width_m: float = 0.10  # painted stripe width
    stripe_level: float = 210.0  # stripe brightness (darker than the ground gives dark stripes)
    ground_level: float = 90.0  # mean ground brightness
    texture_contrast: float = 15.0  # ground texture standard deviation
    texture_scale_m: float = 0.04  # texel size of the ground texture (finest detail ~ 2 texels)
    sky_level: float = 200.0
    ground_z: float = 0.0  # NED height of the ground plane
    max_range_m: float = 200.0  # ground farther than this is drawn as sky
    psf_sigma_px: float = 0.6  # optical blur (Gaussian sigma); 0 disables
    motion_blur_px: float = 0.0  # length of a linear motion-blur kernel; 0 disables
    motion_blur_angle_deg: float = 0.0  # its direction in the image (0 = along +u)
    brightness_gain: float = 1.0
    brightness_jitter: float = 0.0  # relative std of a per-frame random gain
    noise_sigma: float = 0.0  # Gaussian sensor noise std
    method: str = "auto"  # "homography" (fast), "raycast" (exact per-pixel rays) or "auto" (see the module doc)

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"StripeConfig.method must be one of {', '.join(METHODS)}, got {self.method!r}")

    @property
    def polarity(self) -> int:
        """+1 for stripes brighter than the ground, -1 for darker ones."""
        return 1 if self.stripe_level >= self.ground_level else -1

    @classmethod
    def from_fields(cls, f: Fields) -> StripeConfig:
        """Read a ``[stripes]`` table (see configs/camera.toml); unknown keys are refused."""
        d = cls()
        out = cls(
            width_m=f.float("width_m", d.width_m, gt=0.0, le=10.0),
            stripe_level=f.float("stripe_level", d.stripe_level, ge=0.0, le=255.0),
            ground_level=f.float("ground_level", d.ground_level, ge=0.0, le=255.0),
            texture_contrast=f.float("texture_contrast", d.texture_contrast, ge=0.0, le=128.0),
            texture_scale_m=f.float("texture_scale_m", d.texture_scale_m, gt=0.0, le=100.0),
            sky_level=f.float("sky_level", d.sky_level, ge=0.0, le=255.0),
            ground_z=f.float("ground_z", d.ground_z),
            max_range_m=f.float("max_range_m", d.max_range_m, gt=0.0),
            psf_sigma_px=f.float("psf_sigma_px", d.psf_sigma_px, ge=0.0, le=20.0),
            motion_blur_px=f.float("motion_blur_px", d.motion_blur_px, ge=0.0, le=100.0),
            motion_blur_angle_deg=f.float("motion_blur_angle_deg", d.motion_blur_angle_deg),
            brightness_gain=f.float("brightness_gain", d.brightness_gain, ge=0.0, le=10.0),
            brightness_jitter=f.float("brightness_jitter", d.brightness_jitter, ge=0.0, le=1.0),
            noise_sigma=f.float("noise_sigma", d.noise_sigma, ge=0.0, le=100.0),
            method=f.str("method", d.method, choices=METHODS),
        )
        f.done()
        if abs(out.stripe_level - out.ground_level) < 1.0:
            raise f.error("stripe_level", out.stripe_level, "must differ from ground_level (no contrast)")
        return out


def parallel_lines(
    count: int, spacing_m: float, direction: np.ndarray = (1.0, 0.0, 0.0), centre: np.ndarray = (0.0, 0.0, 0.0)
) -> list[WorldLine]:
    """``count`` horizontal parallel lines ``spacing_m`` apart, centred on ``centre`` (NED)."""
    u = np.asarray(direction, dtype=float)
    u = u / np.linalg.norm(u)
    e = np.array([-u[1], u[0], 0.0])
    e = e / np.linalg.norm(e)
    c = np.asarray(centre, dtype=float)
    offsets = (np.arange(count) - (count - 1) / 2.0) * spacing_m
    return [WorldLine(c + o * e, u.copy()) for o in offsets]


def _texture(seed: int) -> np.ndarray:
    """A periodic, zero-mean, unit-std band-limited noise tile (float32, _TEXTURE_SIZE^2)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0x7E47]))
    n = _TEXTURE_SIZE
    f = np.fft.fftfreq(n)
    fr = np.sqrt(f[:, None] ** 2 + f[None, :] ** 2)
    amp = 1.0 / (fr + 4.0 / n) * np.exp(-((fr / 0.2) ** 2))  # pink-ish, cut below ~2.5 texels
    spec = amp * np.exp(2j * np.pi * rng.random((n, n)))
    tile = np.real(np.fft.ifft2(spec))
    tile = (tile - tile.mean()) / tile.std()
    return tile.astype(np.float32)


class Renderer:
    """Renders frames of one camera; caches the per-pixel rays and the ground texture."""

    def __init__(self, camera: CameraConfig, stripes: StripeConfig, seed: int = 0) -> None:
        self.camera = camera
        self.stripes = stripes
        self.seed = int(seed)
        u, v = np.meshgrid(np.arange(camera.width, dtype=float), np.arange(camera.height, dtype=float))
        x, y = camera.pixel_to_normalized(u, v)
        self._noise: np.ndarray | None = None
        self._motion_kernel = self._make_motion_kernel()
        tile = _texture(self.seed)
        self.method = self._setup_canvas(x, y, stripes.method)
        if self.method == "homography":
            # the tile repeated 2 x 2: every homography is shifted by whole periods so that the ground under
            # the canvas centre falls in its middle, and the slow BORDER_WRAP is only needed by footprints
            # wider than about a period (~20 m at the default texel size; see _texture_border)
            tex = np.float32(stripes.ground_level) + np.float32(stripes.texture_contrast) * tile
            np.maximum(tex, np.float32(0.0), out=tex)  # no negative brightness (the quantisation would clip it)
            self._tex_dn = np.ascontiguousarray(np.tile(tex.astype(np.float32), (2, 2)))
            # and transposed: warpPerspective reads the source along the image rows, fastest when they run
            # along the texture's rows in memory; _shade_homography picks the orientation per frame
            self._tex_dn_t = np.ascontiguousarray(self._tex_dn.T)
            return
        self._x = x.astype(np.float32)  # ideal normalised coordinates of every pixel (ray = (x, y, 1))
        self._y = y.astype(np.float32)
        # d(x, y) / d(u, v) of the (undistorted) normalised coordinates, for the anti-aliasing footprint
        # (smooth: kept on a grid 4x coarser, where the stripes' pixel footprint is computed)
        q = _FOOTPRINT_DECIMATION
        self._low_size = (max(2, camera.width // q), max(2, camera.height // q))

        def low(a: np.ndarray) -> np.ndarray:
            return cv2.resize(a.astype(np.float32), self._low_size, interpolation=cv2.INTER_AREA)

        self._xl, self._yl = low(x), low(y)
        self._xu, self._yu = low(np.gradient(x, axis=1)), low(np.gradient(y, axis=1))
        self._xv, self._yv = low(np.gradient(x, axis=0)), low(np.gradient(y, axis=0))
        self._n2 = (x * x + y * y + 1.0).astype(np.float32)  # |ray|^2, rotation invariant
        self._border_x = np.concatenate([x[0], x[-1], x[:, 0], x[:, -1]])
        self._border_y = np.concatenate([y[0], y[-1], y[:, 0], y[:, -1]])
        self._tex = np.pad(tile, ((0, 1), (0, 1)), mode="wrap")  # so bilinear lookups never leave it

    def _setup_canvas(self, x: np.ndarray, y: np.ndarray, method: str) -> str:
        """The undistorted pinhole canvas of the homography path (and the remap from it to the sensor);
        returns the method actually used ("auto" resolved)."""
        cam = self.camera
        if method == "raycast":
            return method
        if not cam.has_distortion:
            self._cw, self._ch, self._ccx, self._ccy = cam.width, cam.height, cam.cx, cam.cy
            self._map = None
        else:
            us, vs = cam.fx * x, cam.fy * y  # ideal pixel offsets from the principal point
            finite = bool(np.all(np.isfinite(us)) and np.all(np.isfinite(vs)))
            u0, v0 = (np.floor(us.min()) - 2.0, np.floor(vs.min()) - 2.0) if finite else (0.0, 0.0)
            cw = int(np.ceil(us.max()) - u0) + 3 if finite else 1 << 30
            ch = int(np.ceil(vs.max()) - v0) + 3 if finite else 1 << 30
            if cw * ch > _MAX_CANVAS_AREA * cam.width * cam.height:
                if method == "homography":
                    raise ValueError(
                        f"StripeConfig.method = 'homography': the undistorted canvas of this lens would be "
                        f"{cw}x{ch} px (> {_MAX_CANVAS_AREA}x the image); use 'raycast' or 'auto'"
                    )
                return "raycast"
            self._cw, self._ch, self._ccx, self._ccy = cw, ch, -u0, -v0
            # sensor pixel -> canvas pixel (float maps: faster here than the fixed-point CV_16SC2 ones)
            self._map = ((us - u0).astype(np.float32), (vs - v0).astype(np.float32))
        cw, ch = self._cw, self._ch
        self._cu = np.arange(cw, dtype=np.float64)
        self._cv = np.arange(ch, dtype=np.float64)
        self._cu32 = self._cu.astype(np.float32)  # for _canvas_form
        self._cxn = ((self._cu - self._ccx) / cam.fx).astype(np.float32)  # canvas normalised coordinates
        self._cyn = ((self._cv - self._ccy) / cam.fy).astype(np.float32)
        # the canvas corners: the canvas rays fill the convex cone of the corner rays, over which dz (linear)
        # and, once dz > 0 at the corners, the angle from the nadir (quasi-convex) are extreme at a corner
        self._corners = [
            (float((bu - self._ccx) / cam.fx), float((bv - self._ccy) / cam.fy))
            for bu, bv in ((0.0, 0.0), (cw - 1.0, 0.0), (0.0, ch - 1.0), (cw - 1.0, ch - 1.0))
        ]
        # canvas pixel (u, v, 1) -> normalised ray (x, y, 1)
        self._kinv = np.array([[1.0 / cam.fx, 0.0, -self._ccx / cam.fx], [0.0, 1.0 / cam.fy, -self._ccy / cam.fy],
                               [0.0, 0.0, 1.0]])  # fmt: skip
        return "homography"

    def _make_motion_kernel(self) -> np.ndarray | None:
        length = self.stripes.motion_blur_px
        if length < 1.0:
            return None
        size = int(np.ceil(length)) | 1
        k = np.zeros((size, size), np.float32)
        c = size // 2
        a = np.radians(self.stripes.motion_blur_angle_deg)
        for s in np.linspace(-length / 2.0, length / 2.0, 4 * size):
            k[int(round(c + s * np.sin(a))), int(round(c + s * np.cos(a)))] += 1.0
        return k / k.sum()

    def check_lines(self, lines: list[WorldLine]) -> None:
        """Raise ``ValueError`` unless every line is horizontal and lies in the ground plane."""
        for line in lines:
            u = np.asarray(line.direction, dtype=float)
            if abs(u[2]) > 1e-6 or abs(line.point[2] - self.stripes.ground_z) > 1e-6 or np.hypot(u[0], u[1]) < 1e-9:
                raise ValueError(
                    f"stripe lines must be horizontal and lie in the ground plane z = {self.stripes.ground_z}: "
                    f"got point {line.point}, direction {line.direction}"
                )

    def render(self, position: np.ndarray, rotation: np.ndarray, lines: list[WorldLine], frame: int = 0) -> np.ndarray:
        """The frame seen from the *body* pose ``(position, R)`` (the mount is applied)."""
        cam_pos, r_wc = self.camera.camera_pose(position, rotation)
        return self.render_camera(cam_pos, r_wc, lines, frame)

    def render_camera(
        self, cam_position: np.ndarray, r_wc: np.ndarray, lines: list[WorldLine], frame: int = 0
    ) -> np.ndarray:
        """The frame seen from an optical centre ``cam_position`` with attitude ``r_wc`` (camera -> world)."""
        st = self.stripes
        c = np.asarray(cam_position, dtype=float)
        r = np.asarray(r_wc, dtype=float)
        self.check_lines(lines)
        height = st.ground_z - c[2]  # > 0 when the camera is above the ground
        if self.method == "homography":
            if height <= 0.0:
                img = np.full(self.camera.shape, np.float32(st.sky_level))
            else:
                img = self._shade_homography(c, r, height, lines)
                if self._map is not None:
                    img = cv2.remap(img, self._map[0], self._map[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            return self._sensor(img, frame)
        if height <= 0.0:
            img = np.full(self._x.shape, np.float32(st.sky_level))
        else:
            img = self._shade(c, r, height, lines)
        return self._sensor(img, frame)

    def _all_ground(self, r: np.ndarray, height: float) -> bool:
        """Does every ray of the canvas (its corners) hit the ground within range? (dz is linear in the ideal
        coordinates, and the angle from the nadir is largest on the border.) In Python floats: four rays."""
        r20, r21, r22 = r[2].tolist()
        h2, max_range = float(height) ** 2, self.stripes.max_range_m
        for bx, by in self._corners:
            bz = bx * r20 + by * r21 + r22
            if not (bz > 1e-6 and h2 * (bx * bx + by * by + 1.0) < (max_range * bz) ** 2):
                return False
        return True

    def _canvas_form(self, f: np.ndarray) -> np.ndarray:
        """The linear form ``f[0] u + f[1] v + f[2]`` at every canvas pixel, float32 (rows v, columns u)."""
        f32 = np.float32
        return (f32(f[0]) * self._cu32)[None, :] + (f[1] * self._cv + f[2]).astype(f32)[:, None]

    def _shade_homography(self, c: np.ndarray, r: np.ndarray, height: float, lines: list[WorldLine]) -> np.ndarray:
        """The undistorted canvas: texture by a homography of the tile, stripes by their edge lines, sky."""
        st = self.stripes
        f32 = np.float32
        cw, ch = self._cw, self._ch
        # the 3 x 3 algebra of the frame in Python floats (numpy's per-call cost dwarfs nine multiplications)
        q = (r @ self._kinv).tolist()  # rows: the world ray (x, y, z) as linear forms of the canvas pixel (u, v, 1)
        qx, qy, qz = q
        cx, cy, height = float(c[0]), float(c[1]), float(height)
        texel, n = st.texture_scale_m, _TEXTURE_SIZE
        ox, oy = cx / texel % n, cy / texel % n
        s = height / texel
        m0 = [s * a + ox * b for a, b in zip(qx, qz, strict=True)]  # texel coordinates (projective) of the ground point
        m1 = [s * a + oy * b for a, b in zip(qy, qz, strict=True)]
        uc, vc = (cw - 1) / 2.0, (ch - 1) / 2.0
        xc, yc, wc = (f[0] * uc + f[1] * vc + f[2] for f in (m0, m1, qz))
        if wc > 1e-9:  # whole periods (the texture is periodic): the centre to the middle of the 2x2 tile
            kx, ky = n * round((n - xc / wc) / n), n * round((n - yc / wc) / n)
            m0 = [a + kx * b for a, b in zip(m0, qz, strict=True)]
            m1 = [a + ky * b for a, b in zip(m1, qz, strict=True)]
        scale = max(abs(a) for a in (*m0, *m1, *qz))
        m0, m1, m2 = ([a / scale for a in f] for f in (m0, m1, qz))
        # d(texel x, y)/du at the canvas centre (times its w): if a canvas row runs mostly along the texel
        # y axis, warp the transposed tile with x and y swapped (the same samples, read along memory rows)
        xc, yc, wc = (f[0] * uc + f[1] * vc + f[2] for f in (m0, m1, m2))
        along_y = abs(wc * m1[0] - yc * m2[0]) > abs(wc * m0[0] - xc * m2[0])
        tex, mt = (self._tex_dn_t, [m1, m0, m2]) if along_y else (self._tex_dn, [m0, m1, m2])
        img = cv2.warpPerspective(tex, np.array(mt), (cw, ch), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                  borderMode=_texture_border(mt, cw, ch, tex.shape[0]))  # fmt: skip

        half = st.width_m / 2.0
        edges: list[tuple[list[float], list[float]]] = []  # (fa, fb) of every stripe
        for line in lines:
            dx, dy = float(line.direction[0]), float(line.direction[1])
            norm = math.hypot(dx, dy)
            ex, ey = -dy / norm, dx / norm  # in-ground unit normal of the line
            off = ex * (float(line.point[0]) - cx) + ey * (float(line.point[1]) - cy)
            # (s + half) dz and (half - s) dz, linear in the canvas pixel; dz > 0 on the ground, so their
            # zero lines are the stripe's edges and, normalised, the signed pixel distances to them
            e = [ex * a + ey * b for a, b in zip(qx, qy, strict=True)]
            fa = [height * a + (half - off) * b for a, b in zip(e, qz, strict=True)]
            fb = [-height * a + (half + off) * b for a, b in zip(e, qz, strict=True)]
            na, nb = math.hypot(fa[0], fa[1]), math.hypot(fb[0], fb[1])
            if na < 1e-15 or nb < 1e-15:
                continue  # an edge at infinity (the camera's optical centre on the edge's vertical plane ...)
            edges.append(([a / na for a in fa], [b / nb for b in fb]))
        level = f32(st.stripe_level)
        runs = _Runs.of(edges, cw, ch)
        windows = [] if runs is not None else [_stripe_window(*edge, cw, ch) for edge in edges]
        if runs is not None:  # the usual frame: stripes side by side across the canvas, all at once
            runs.blend(img, edges, level)
        elif any(w is None for w in windows):
            # a stripe without a narrow band (near the vanishing point)
            cover = None
            for fa, fb in edges:
                ca, cb = self._canvas_form(fa), self._canvas_form(fb)
                np.minimum(ca, f32(0.5), out=ca)
                np.minimum(cb, f32(0.5), out=cb)
                ca += cb
                np.maximum(ca, f32(0.0), out=ca)
                cover = ca if cover is None else np.maximum(cover, ca, out=cover)
            tmp = level - img
            tmp *= cover
            img += tmp
        else:
            shown = [(w, edge) for w, edge in zip(windows, edges, strict=True) if w.rows.size]
            # each window's pixels, all read before any is written (windows may share pixels), and where
            # stripes overlap the largest coverage, as the ray cast does
            views = [w.view(img) for w, _ in shown]
            vals = [view[w.rows, w.starts] for view, (w, _) in zip(views, shown, strict=True)]
            boxes = [w.box() for w, _ in shown]
            for view, val, box, (w, edge) in zip(views, vals, boxes, shown, strict=True):
                cov = w.coverage(*edge)
                for other_box, (_, other) in zip(boxes, shown, strict=True):
                    if other is not edge and _boxes_meet(box, other_box):
                        np.maximum(cov, w.coverage(*other), out=cov)
                val += cov * (level - val)
                view[w.rows, w.starts] = val

        if not self._all_ground(r, height):
            dz = self._canvas_form(q[2])
            n2 = self._cxn[None, :] ** 2 + (self._cyn**2 + f32(1.0))[:, None]
            sky = (dz <= f32(1e-6)) | (f32(height**2) * n2 >= f32(st.max_range_m**2) * dz * dz)
            img[sky] = f32(st.sky_level)
        return img

    def _shade(self, c: np.ndarray, r: np.ndarray, height: float, lines: list[WorldLine]) -> np.ndarray:
        st = self.stripes
        f32 = np.float32
        aw = cv2.addWeighted  # a * alpha + b * beta + gamma in one pass (float32 in, float32 out)
        x, y = self._x, self._y
        # world direction of every pixel's ray (unnormalised, camera z component 1)
        dx = aw(x, r[0, 0], y, r[0, 1], r[0, 2])
        dy = aw(x, r[1, 0], y, r[1, 1], r[1, 2])
        dz = aw(x, r[2, 0], y, r[2, 1], r[2, 2])
        # Does every ray hit the ground within range? The extremes are on the image border (dz is linear
        # in the ideal coordinates, and the angle from the nadir is largest on the border).
        bz = self._border_x * r[2, 0] + self._border_y * r[2, 1] + r[2, 2]
        bn2 = self._border_x**2 + self._border_y**2 + 1.0
        all_ground = bool(np.all(bz > 1e-6) and np.all(height**2 * bn2 < (st.max_range_m * bz) ** 2))
        if all_ground:
            t = f32(height) / dz
            ground = None
        else:
            # rays at or above the horizon get a huge range and are sky; |ray| >= 1, so t <= max_range
            # keeps every ground point drawn within range
            t = np.minimum(f32(height) / np.maximum(dz, f32(1e-6)), f32(st.max_range_m))
            ground = (dz > f32(1e-6)) & (t * t * self._n2 < f32(st.max_range_m**2))
        # ground coordinates relative to the point under the camera (keeps float32 precise)
        gx = t * dx
        gy = t * dy
        # pixel footprint on the ground, on the coarse grid: d g / d(x, y) = h / dz^2 (R[:, j] dz - d R[2, j]),
        # chained with d(x, y) / d(u, v); where the ray misses the ground the footprint is made huge
        xl, yl = self._xl, self._yl
        dxl = aw(xl, r[0, 0], yl, r[0, 1], r[0, 2])
        dyl = aw(xl, r[1, 0], yl, r[1, 1], r[1, 2])
        dzl = aw(xl, r[2, 0], yl, r[2, 1], r[2, 2])
        hits = dzl > 1e-6
        kl = f32(height) / np.where(hits, dzl * dzl, f32(1.0))

        # world-fixed texture: texel coordinates wrapped into the (1-texel padded) tile by hand, which is
        # much faster than remap's BORDER_WRAP
        texel = st.texture_scale_m
        n = _TEXTURE_SIZE
        ox = float(np.mod(c[0] / texel, n))
        oy = float(np.mod(c[1] / texel, n))
        mapx = aw(gx, 1.0 / texel, gx, 0.0, ox)
        mapy = aw(gy, 1.0 / texel, gy, 0.0, oy)
        mapx -= f32(n) * np.floor(mapx * f32(1.0 / n))
        mapy -= f32(n) * np.floor(mapy * f32(1.0 / n))
        tex = cv2.remap(self._tex, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        img = aw(tex, st.texture_contrast, tex, 0.0, st.ground_level)
        np.maximum(img, f32(0.0), out=img)  # no negative brightness (as the homography path's texture)

        cover = None
        half = f32(st.width_m / 2.0)
        size = (self.camera.width, self.camera.height)
        for line in lines:
            u = np.asarray(line.direction, dtype=float)
            u = u / np.linalg.norm(u[:2])
            ex, ey = -u[1], u[0]  # in-ground unit normal of the line
            off = ex * (line.point[0] - c[0]) + ey * (line.point[1] - c[1])
            s = aw(gx, ex, gy, ey, -off)  # signed lateral distance from the line, m
            a0 = f32(ex * r[0, 0] + ey * r[1, 0])
            a1 = f32(ex * r[0, 1] + ey * r[1, 1])
            edl = aw(dxl, ex, dyl, ey, 0.0)
            sx = kl * (a0 * dzl - edl * f32(r[2, 0]))
            sy = kl * (a1 * dzl - edl * f32(r[2, 1]))
            gu = sx * self._xu + sy * self._yu
            gv = sx * self._xv + sy * self._yv
            foot = np.where(hits, np.sqrt(gu * gu + gv * gv), f32(1e6)) + f32(1e-9)  # m per pixel
            fh = cv2.resize(f32(0.5) * foot, size, interpolation=cv2.INTER_LINEAR)
            inv = cv2.resize(f32(1.0) / foot, size, interpolation=cv2.INTER_LINEAR)
            # 1-D box filter of the pixel footprint across the stripe: the covered fraction of
            # [s - foot/2, s + foot/2] by [-half, half] (right for stripes thinner than a pixel too)
            a = np.abs(s)
            cov = np.minimum(a + fh, half)
            cov -= np.maximum(a - fh, -half)
            cov *= inv
            cover = cov if cover is None else np.maximum(cover, cov, out=cover)
        if cover is not None:
            np.maximum(cover, f32(0.0), out=cover)
            img += cover * (f32(st.stripe_level) - img)
        if ground is not None:
            sky = f32(st.sky_level)
            img -= sky
            img *= ground
            img += sky
        return img

    def _optics(self, img: np.ndarray) -> np.ndarray:
        """Optical blur (Gaussian PSF) and linear motion blur of a shaded float32 image."""
        sigma = self.stripes.psf_sigma_px
        if sigma > 0.0:
            k = 2 * math.ceil(3.0 * sigma) + 1  # taps to 3 sigma (OpenCV's default for float images is 4)
            img = cv2.GaussianBlur(img, (k, k), sigma)
        if self._motion_kernel is not None:
            img = cv2.filter2D(img, -1, self._motion_kernel, borderType=cv2.BORDER_REPLICATE)
        return img

    def _exposure(self, frame: int, shape: tuple[int, int]) -> tuple[float, np.ndarray | None]:
        """The frame's brightness gain and its unit-variance noise image (None without noise), seeded by frame.

        The noise is a window at a random offset of a fixed bank of Gaussian samples (drawing 0.3 M normal
        samples per frame would cost more than the rest of the rendering).
        """
        st = self.stripes
        gain, window = st.brightness_gain, None
        if st.brightness_jitter > 0.0 or st.noise_sigma > 0.0:
            rng = np.random.default_rng(np.random.SeedSequence([self.seed & 0xFFFFFFFF, int(frame) & 0xFFFFFFFF]))
            if st.brightness_jitter > 0.0:
                gain *= max(0.0, 1.0 + st.brightness_jitter * float(rng.standard_normal()))
            if st.noise_sigma > 0.0:
                h, w = shape
                oy, ox = int(rng.integers(0, h)), int(rng.integers(0, w))
                window = self._noise_bank()[oy : oy + h, ox : ox + w]
        return gain, window

    def _sensor(self, img: np.ndarray, frame: int) -> np.ndarray:
        """Optics, exposure, noise and quantisation of a shaded (non-negative) float32 image. Gain, noise and
        rounding to uint8 (half to even, saturated: negative values to 0) in one pass, ``cv2.addWeighted``
        into uint8 (``cv2.convertScaleAbs`` without noise, where the image cannot be negative)."""
        img = self._optics(img)
        gain, window = self._exposure(frame, img.shape)
        if window is None:
            return cv2.convertScaleAbs(img, alpha=gain)
        return cv2.addWeighted(img, gain, window, self.stripes.noise_sigma, 0.0, dtype=cv2.CV_8U)

    def _noise_bank(self) -> np.ndarray:
        if self._noise is None:
            h, w = self.camera.shape
            rng = np.random.default_rng(np.random.SeedSequence([self.seed & 0xFFFFFFFF, 0x401CE]))
            self._noise = rng.standard_normal((2 * h, 2 * w), dtype=np.float32)
        return self._noise


def _texture_border(m: np.ndarray | list[list[float]], width: int, height: int, size: int) -> int:
    """The border mode for warping the (periodic) ``size`` x ``size`` texture by ``m`` (canvas pixel ->
    texel, projective) onto a ``width`` x ``height`` canvas: ``cv2.BORDER_REPLICATE`` when every bilinear
    sample lies inside the texture, where it gives the pixels of ``cv2.BORDER_WRAP`` (to float rounding) in
    about half the time,
    else ``cv2.BORDER_WRAP``. With ``w > 0`` at the four corners (so on the whole canvas) the canvas maps
    onto the convex quadrilateral of its corners' images, and checking those suffices (one texel of margin
    for the interpolation's rounding)."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = np.asarray(m, dtype=float).tolist()
    for u, v in ((0.0, 0.0), (width - 1.0, 0.0), (0.0, height - 1.0), (width - 1.0, height - 1.0)):
        w = m20 * u + m21 * v + m22
        if not w > 0.0:
            return cv2.BORDER_WRAP
        x, y = (m00 * u + m01 * v + m02) / w, (m10 * u + m11 * v + m12) / w
        if not (1.0 <= x <= size - 2.0 and 1.0 <= y <= size - 2.0):
            return cv2.BORDER_WRAP
    return cv2.BORDER_REPLICATE


@dataclass(frozen=True)
class _Window:
    """The canvas pixels near one stripe: in each of the rows ``rows`` (canvas rows if ``by_rows``, else
    columns), the ``span`` pixels from ``starts`` on. Where a stripe's coverage can be > 0 lies inside."""

    by_rows: bool
    rows: np.ndarray  # intp, ascending
    starts: np.ndarray  # intp, monotonic (the run's first pixel moves steadily along a straight band)
    span: int

    def view(self, img: np.ndarray) -> np.ndarray:
        """A writeable view ``(row, start, k)`` of ``img``'s windows: ``view[rows, starts]`` are the pixels."""
        return _run_view(img, self.by_rows, self.span)

    def box(self) -> tuple[int, int, int, int]:
        """The canvas rectangle ``(u0, u1, v0, v1)`` (inclusive) holding the window's pixels."""
        r0, r1 = int(self.rows[0]), int(self.rows[-1])
        s0, s1 = sorted((int(self.starts[0]), int(self.starts[-1])))  # monotonic: the extremes are at the ends
        return (s0, s1 + self.span - 1, r0, r1) if self.by_rows else (r0, r1, s0, s1 + self.span - 1)

    def coverage(self, fa: np.ndarray, fb: np.ndarray) -> np.ndarray:
        """A stripe's coverage ``max(0, min(a, 1/2) + min(b, 1/2))`` at the window's pixels (float32,
        ``(rows, span)``), ``a, b`` the signed pixel distances to its edges as linear forms of ``(u, v, 1)``
        (the overlap of the pixel's unit box across the edges with the stripe; 0 outside the stripe)."""
        along, across = (0, 1) if self.by_rows else (1, 0)
        f32 = np.float32
        # a and b stacked: (f[along] i0 + f[across] j + f[2]) at each run's first pixel in float64, then
        # + f[along] k along the run in float32
        at_start = np.multiply.outer((fa[along], fb[along]), self.starts.astype(float))
        at_start += np.multiply.outer((fa[across], fb[across]), self.rows.astype(float))
        at_start += ((fa[2],), (fb[2],))
        step = np.multiply.outer(np.array((fa[along], fb[along]), f32), _arange(self.span, f32))
        ab = at_start.astype(f32)[:, :, None] + step[:, None, :]
        np.minimum(ab, f32(0.5), out=ab)
        a = ab[0]
        a += ab[1]
        np.maximum(a, f32(0.0), out=a)
        return a


def _run_view(img: np.ndarray, by_rows: bool, span: int) -> np.ndarray:
    """A writeable view ``(row, start, k)`` of the C-contiguous ``img``: the runs of ``span`` pixels along its
    rows (``by_rows``) or columns."""
    (h, w), (s0, s1) = img.shape, img.strides
    if not by_rows:
        h, w, s0, s1 = w, h, s1, s0
    return np.ndarray((h, w - span + 1, span), img.dtype, buffer=img, strides=(s0, s1, s1))


@dataclass(frozen=True)
class _Runs:
    """Every stripe's window at once (see :class:`_Window`), when all run along the same canvas axis and no
    two share a pixel: the usual frame, stripes side by side across the image. ``starts[s, j]``: the first of
    the ``span`` pixels of stripe ``s`` in row (or column) ``j``. The windows of :func:`_stripe_window` but
    for one span, the widest, and with a run in every row (of zero coverage where the stripe has no pixel,
    e.g. where it leaves the canvas sideways): per frame a fixed number of numpy passes instead of that
    number per stripe."""

    by_rows: bool
    starts: np.ndarray  # intp, (stripes, rows)
    span: int

    @staticmethod
    def of(edges: list[tuple[list[float], list[float]]], width: int, height: int) -> _Runs | None:
        """The runs of the stripes with the normalised edge forms ``edges`` (see :func:`_stripe_window`), or
        None when they do not qualify."""
        if not edges:
            return None
        by_rows = {abs(fa[0]) + abs(fb[0]) >= abs(fa[1]) + abs(fb[1]) for fa, fb in edges}
        if len(by_rows) != 1:
            return None
        along, across = (0, 1) if (by_rows := by_rows.pop()) else (1, 0)
        n_along, n_across = (width, height) if by_rows else (height, width)
        if any(fa[along] * fb[along] >= 0.0 for fa, fb in edges):
            return None
        # the low ends (-1/2 - l j - f[2]) / k of every stripe, then the high ends (as _stripe_window)
        low = [(fa, fb) if fa[along] > 0.0 else (fb, fa) for fa, fb in edges]
        forms = [lo for lo, _ in low] + [hi for _, hi in low]
        ends = np.multiply.outer([f[across] for f in forms], _arange(n_across, np.float64))
        np.subtract(-0.5, ends, out=ends)
        ends -= np.array([f[2] for f in forms])[:, None]
        ends /= np.array([f[along] for f in forms])[:, None]
        count = len(edges)
        lo, hi = ends[:count], ends[count:]
        np.ceil(lo, out=lo)
        np.floor(hi, out=hi)
        np.maximum(lo, 0.0, out=lo)
        np.minimum(lo, n_along, out=lo)
        np.maximum(hi, -1.0, out=hi)
        np.minimum(hi, n_along - 1.0, out=hi)
        hi -= lo
        span = int(hi.max()) + 1
        if not 1 <= span <= max(8, n_along // 3):
            return None  # nothing in the canvas, or a stripe without a narrow band
        np.minimum(lo, n_along - span, out=lo)
        starts = lo.astype(np.intp)
        if count > 1 and (np.diff(np.sort(starts, axis=0), axis=0) < span).any():
            return None  # stripes share pixels: the largest coverage, window by window
        return _Runs(by_rows, starts, span)

    def blend(self, img: np.ndarray, edges: list[tuple[list[float], list[float]]], level: np.float32) -> None:
        """Blend the stripes into ``img`` (in place) by their coverage, computed as :meth:`_Window.coverage`
        but (stripe, k, row): numpy's inner loops then run along the hundreds of rows rather than along the
        few pixels of a run (the runs' pixels are read and written in memory order, (stripe, row, k))."""
        along, across = (0, 1) if self.by_rows else (1, 0)
        f32 = np.float32
        n_across = self.starts.shape[1]
        # [a, b] x stripe x row: the forms at each run's first pixel in float64, then along the run in float32
        k_along = np.array([[fa[along] for fa, _ in edges], [fb[along] for _, fb in edges]])
        k_across = np.array([[fa[across] for fa, _ in edges], [fb[across] for _, fb in edges]])
        k_const = np.array([[fa[2] for fa, _ in edges], [fb[2] for _, fb in edges]])
        at_start = k_along[:, :, None] * self.starts.astype(float)
        at_start += k_across[:, :, None] * _arange(n_across, np.float64)
        at_start += k_const[:, :, None]
        step = np.multiply.outer(k_along.astype(f32), _arange(self.span, f32))
        ab = at_start.astype(f32)[:, :, None, :] + step[:, :, :, None]
        np.minimum(ab, f32(0.5), out=ab)
        cov = ab[0]
        cov += ab[1]
        np.maximum(cov, f32(0.0), out=cov)
        view = _run_view(img, self.by_rows, self.span)
        rows = _arange(n_across, np.intp)
        val = view[rows, self.starts]
        val += cov.transpose(0, 2, 1).copy() * (level - val)
        view[rows, self.starts] = val


def _boxes_meet(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> bool:
    """Do two inclusive pixel rectangles ``(u0, u1, v0, v1)`` share a pixel?"""
    return a[0] <= b[1] and b[0] <= a[1] and a[2] <= b[3] and b[2] <= a[3]


def _stripe_window(fa: np.ndarray, fb: np.ndarray, width: int, height: int) -> _Window | None:
    """The window of canvas pixels where a stripe's coverage can be > 0 (see :class:`_Window`; no rows when
    the stripe is outside the canvas), or None when the stripe has no narrow band along rows or columns
    (e.g. at the vanishing point). ``fa``, ``fb``: the signed pixel distances ``a, b`` to the stripe's two
    edges (positive inside) as linear forms of ``(u, v, 1)``."""
    by_rows = abs(fa[0]) + abs(fb[0]) >= abs(fa[1]) + abs(fb[1])
    if by_rows:  # i = u along the row, j = v the row
        ka, la, kb, lb, n_along, n_across = fa[0], fa[1], fb[0], fb[1], width, height
    else:
        ka, la, kb, lb, n_along, n_across = fa[1], fa[0], fb[1], fb[0], height, width
    if ka * kb >= 0.0:
        return None
    # where a = -1/2 and where b = -1/2 along each row, (-1/2 - l j - f[2]) / k: a > -1/2 on one side of the
    # first, b > -1/2 on the other side of the second (the coverage is 0 unless both); stacked, the low end first
    low, high = ((la, fa[2], ka), (lb, fb[2], kb)) if ka > 0.0 else ((lb, fb[2], kb), (la, fa[2], ka))
    ends = np.multiply.outer((low[0], high[0]), _arange(n_across, np.float64))
    np.subtract(-0.5, ends, out=ends)
    ends -= ((low[1],), (high[1],))
    ends /= ((low[2],), (high[2],))
    # the first and last pixel of each row's run, clipped to the row (ceil and floor commute with the
    # clip at the whole numbers -1 and n_along)
    lo, hi = ends
    np.ceil(lo, out=lo)
    np.floor(hi, out=hi)
    np.maximum(ends, ((0.0,), (-1.0,)), out=ends)
    np.minimum(ends, ((n_along,), (n_along - 1.0,)), out=ends)
    ok = hi >= lo
    if ok.all():  # the stripe crosses the canvas: every row has a run
        rows = _arange(n_across, np.intp)
    elif ok.any():
        rows, lo, hi = np.nonzero(ok)[0], lo[ok], hi[ok]
    else:
        return _Window(by_rows, np.zeros(0, np.intp), np.zeros(0, np.intp), 1)
    hi -= lo
    span = int(hi.max()) + 1
    if span > max(8, n_along // 3):
        return None
    np.minimum(lo, n_along - span, out=lo)
    return _Window(by_rows, rows, lo.astype(np.intp), span)


@functools.cache
def _arange(n: int, dtype: type) -> np.ndarray:
    """``np.arange(n, dtype=dtype)``, shared and read-only (the stripe windows' row and run indices)."""
    a = np.arange(n, dtype=dtype)
    a.flags.writeable = False
    return a


def render(
    camera: CameraConfig,
    stripes: StripeConfig,
    lines: list[WorldLine],
    position: np.ndarray,
    rotation: np.ndarray,
    seed: int = 0,
    frame: int = 0,
) -> np.ndarray:
    """One-shot convenience: build a :class:`Renderer` and render the body pose (slow for sequences)."""
    return Renderer(camera, stripes, seed).render(position, rotation, lines, frame)


def frame_source(renderer: Renderer, lines: list[WorldLine]) -> Callable[[Any, float], np.ndarray]:
    """A ``frame_source(state, t)`` for ``sim_bridge.camera_stream``: renders the body pose of any state with
    ``position`` and ``rotation`` (e.g. ``offboard.core.vehicle.PlantState``); the noise is seeded from ``t``."""
    lines = list(lines)

    def source(state: Any, t: float) -> np.ndarray:
        return renderer.render(state.position, state.rotation, lines, frame_index(t))

    return source


def frame_index(t: float) -> int:
    """The per-frame seed used for the time ``t`` (s): microseconds, wrapped to 32 bits."""
    return int(round(abs(float(t)) * 1e6)) & 0xFFFFFFFF
