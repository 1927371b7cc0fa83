"""A downward camera's view of painted stripes on a textured ground (grayscale, uint8).

The rendering model, pixel by pixel (``(u, v)`` a sensor pixel, NED world, camera frame as in
:mod:`offboard.core.camera`):

1. **Ray.** The pixel's ideal (undistorted) normalised coordinates ``(x, y)`` come from the lens model
   (``CameraConfig.pixel_to_normalized``); its ray is ``d = R_wc (x, y, 1)`` in the world.
2. **Ground point (perspective).** The ray meets the ground plane ``z = ground_z`` at
   ``g = c + t d``, ``t = (ground_z - c_z) / d_z``, for a camera at ``c`` above the ground. A pixel
   whose ray does not point down (``d_z <= 1e-6``) or whose ground point is farther than ``max_range_m``
   sees the sky (``sky_level``); points behind the camera are never drawn, which is the near-plane
   clipping of the infinite lines. A camera at or below the ground sees only sky.
3. **Texture.** The ground carries a world-fixed, periodic, band-limited noise tile of
   ``_TEXTURE_SIZE`` texels of ``texture_scale_m``: brightness ``ground_level + texture_contrast * tile``,
   clipped at 0 DN, bilinearly interpolated at the ground point (it moves with the ground, not with the
   image).
4. **Stripe coverage (antialiasing).** A stripe is the set of ground points within ``width_m / 2`` of a
   target line (``offboard.core.features.WorldLine``, horizontal, in the ground plane). Its two edges
   are straight lines in the ideal pinhole image (the camera's ``fx, fy``, no distortion), where the
   pixel sits at ``(fx x + cx, fy y + cy)``. With ``a`` and ``b`` the signed distances in ideal pixels
   from the pixel to the edges (positive inside), the stripe covers ``max(0, min(a, 1/2) + min(b, 1/2))``
   of the pixel: a one-pixel box filter across each edge (right for stripes thinner than a pixel too; with
   lens distortion the box is a pixel of the ideal image, a sensor pixel scaled by the distortion's local
   magnification). An edge whose image is the line at infinity (a degenerate pose) is not drawn. Where
   stripes overlap the largest coverage counts; the pixel is ``ground + coverage * (stripe_level -
   ground)``.
5. **Optics.** Optional Gaussian PSF (``psf_sigma_px``, kernel truncated at 3 sigma) and linear motion
   blur (``motion_blur_px`` along ``motion_blur_angle_deg``).
6. **Sensor noise and quantisation.** Brightness gain (``brightness_gain``, with an optional per-frame
   relative jitter), additive Gaussian noise of ``noise_sigma`` DN (a window at a per-frame random offset
   of a fixed, seeded bank of N(0, 1) samples twice the frame size), then rounding half to even and
   clipping to uint8.

Deterministic: the texture comes from ``seed`` and the per-frame randomness from ``(seed, frame)``.
Pure computation, no I/O, no clock.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np

from offboard.core.camera import CameraConfig
from offboard.core.features import WorldLine
from offboard.core.scene import StripeConfig
from offboard.core.vehicle import PlantState

_TEXTURE_SIZE = 512


def parallel_lines(
    count: int,
    spacing_m: float,
    direction: tuple[float, float, float] | np.ndarray = (1.0, 0.0, 0.0),
    centre: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 0.0),
) -> list[WorldLine]:
    """``count`` horizontal parallel lines ``spacing_m`` apart, centred on ``centre`` (NED)."""
    u = np.asarray(direction, dtype=float)
    u = u / np.linalg.norm(u)
    e = np.array([-u[1], u[0], 0.0])
    e = e / np.linalg.norm(e)
    c = np.asarray(centre, dtype=float)
    offsets = (np.arange(count) - (count - 1) / 2.0) * spacing_m
    return [WorldLine(c + o * e, u.copy()) for o in offsets]


def texture_tile(seed: int) -> np.ndarray:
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


def stripe_edges(line: WorldLine, c: np.ndarray, r_wc: np.ndarray, k: np.ndarray, width_m: float,
                 ground_z: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The stripe's two edges as linear forms ``f . (u, v, 1)`` of the ideal pinhole pixel ``(u, v)`` (camera
    matrix ``k``, optical centre ``c``, attitude ``r_wc``) whose value is the signed distance in pixels to the
    edge, positive inside the stripe (where the pixel's ray points down, ``d_z > 0``); None when an edge's
    image is the line at infinity.

    With ``e`` the line's in-ground unit normal and ``s = e . (g - p)`` the ground point's lateral offset
    from the line, ``(s + w/2) d_z`` and ``(w/2 - s) d_z`` are linear in the pixel; their zero lines are
    the edges, and divided by the norm of their pixel gradient they are distances in pixels.
    """
    q = r_wc @ np.linalg.inv(k)  # rows: the world ray (x, y, z) as linear forms of the pixel (u, v, 1)
    d = np.asarray(line.direction, dtype=float)
    e = np.array([-d[1], d[0]]) / math.hypot(d[0], d[1])
    offset = float(e @ (np.asarray(line.point, dtype=float)[:2] - c[:2]))
    height = ground_z - float(c[2])
    lateral = e @ q[:2]  # e . d as a linear form
    half = width_m / 2.0
    fa = height * lateral + (half - offset) * q[2]
    fb = -height * lateral + (half + offset) * q[2]
    na, nb = math.hypot(fa[0], fa[1]), math.hypot(fb[0], fb[1])
    if na < 1e-15 or nb < 1e-15:
        return None
    return fa / na, fb / nb


class Renderer:
    """Renders frames of one camera; caches every pixel's ray, the ground texture and the noise bank."""

    def __init__(self, camera: CameraConfig, stripes: StripeConfig, seed: int = 0) -> None:
        self.camera = camera
        self.stripes = stripes
        self.seed = int(seed)
        u, v = np.meshgrid(np.arange(camera.width, dtype=float), np.arange(camera.height, dtype=float))
        x, y = camera.pixel_to_normalized(u, v)
        # every pixel's ray (x, y, 1) in the camera frame, its squared length, and where the pixel sits in the
        # ideal pinhole image (float32: the per-frame arithmetic is float32)
        self._x, self._y = x.astype(np.float32), y.astype(np.float32)
        self._ray_norm2 = (x * x + y * y + 1.0).astype(np.float32)
        self._u_ideal = (camera.fx * x + camera.cx).astype(np.float32)
        self._v_ideal = (camera.fy * y + camera.cy).astype(np.float32)
        # the texture tile in DN
        ground = np.maximum(stripes.ground_level + stripes.texture_contrast * texture_tile(self.seed), 0.0)
        self._texture = ground.astype(np.float32)
        self._motion_kernel = _motion_kernel(stripes.motion_blur_px, stripes.motion_blur_angle_deg)
        self._noise: np.ndarray | None = None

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
        self.check_lines(lines)
        c = np.asarray(cam_position, dtype=float)
        r = np.asarray(r_wc, dtype=float)
        return self._sensor(self._optics(self._shade(c, r, lines)), frame)

    def _shade(self, c: np.ndarray, r: np.ndarray, lines: list[WorldLine]) -> np.ndarray:
        """Steps 1-4 of the model: the sharp image in DN (float32)."""
        st = self.stripes
        height = st.ground_z - float(c[2])
        if height <= 0.0:
            return np.full(self.camera.shape, st.sky_level, np.float32)
        # (Python floats times float32 arrays stay float32)
        x, y = self._x, self._y
        dx, dy, dz = (r0 * x + r1 * y + r2 for r0, r1, r2 in r.tolist())  # world ray of every pixel
        # not pointing down (or not finite), or the ground point t |ray| = height |ray| / dz beyond range
        sky = ~(dz > 1e-6) | (height**2 * self._ray_norm2 >= (st.max_range_m * dz) ** 2)
        t = height / np.where(sky, 1.0, dz)  # (any finite t for the sky, painted over below)
        # texel coordinates of the ground point: the camera's, wrapped into the tile, plus the offset from it
        # (small, which keeps float32 precise); the tile repeats (BORDER_WRAP)
        texel, n = st.texture_scale_m, _TEXTURE_SIZE
        tx = t * dx / texel + float(c[0]) / texel % n
        ty = t * dy / texel + float(c[1]) / texel % n
        img = cv2.remap(self._texture, tx, ty, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        cover = np.zeros(self.camera.shape, np.float32)
        for line in lines:
            edges = stripe_edges(line, c, r, self.camera.K, st.width_m, st.ground_z)
            if edges is None:
                continue
            a, b = self._at_ideal_pixels(edges[0]), self._at_ideal_pixels(edges[1])
            cover = np.maximum(cover, np.minimum(a, 0.5) + np.minimum(b, 0.5))
        img += cover * (st.stripe_level - img)
        img[sky] = st.sky_level
        return img

    def _at_ideal_pixels(self, f: np.ndarray) -> np.ndarray:
        """The linear form ``f . (u, v, 1)`` at every pixel's ideal pinhole position (float32)."""
        f0, f1, f2 = f.tolist()
        return f0 * self._u_ideal + f1 * self._v_ideal + f2

    def _optics(self, img: np.ndarray) -> np.ndarray:
        """Step 5: optical blur (Gaussian PSF, taps to 3 sigma) and linear motion blur."""
        sigma = self.stripes.psf_sigma_px
        if sigma > 0.0:
            k = 2 * math.ceil(3.0 * sigma) + 1
            img = cv2.GaussianBlur(img, (k, k), sigma)
        if self._motion_kernel is not None:
            img = cv2.filter2D(img, -1, self._motion_kernel, borderType=cv2.BORDER_REPLICATE)
        return img

    def _sensor(self, img: np.ndarray, frame: int) -> np.ndarray:
        """Step 6: gain, noise, rounding (half to even) and clipping to uint8; seeded by ``(seed, frame)``."""
        st = self.stripes
        rng = np.random.default_rng(np.random.SeedSequence([self.seed & 0xFFFFFFFF, int(frame) & 0xFFFFFFFF]))
        gain = st.brightness_gain
        if st.brightness_jitter > 0.0:
            gain *= max(0.0, 1.0 + st.brightness_jitter * float(rng.standard_normal()))
        out = np.float32(gain) * img
        if st.noise_sigma > 0.0:
            h, w = img.shape
            oy, ox = int(rng.integers(0, h)), int(rng.integers(0, w))
            out += np.float32(st.noise_sigma) * self._noise_bank()[oy : oy + h, ox : ox + w]
        return np.clip(np.rint(out), 0.0, 255.0).astype(np.uint8)

    def _noise_bank(self) -> np.ndarray:
        """The fixed N(0, 1) samples (float32, twice the frame size) that the per-frame noise is cut from."""
        if self._noise is None:
            h, w = self.camera.shape
            rng = np.random.default_rng(np.random.SeedSequence([self.seed & 0xFFFFFFFF, 0x401CE]))
            self._noise = rng.standard_normal((2 * h, 2 * w), dtype=np.float32)
        return self._noise


def _motion_kernel(length: float, angle_deg: float) -> np.ndarray | None:
    """A normalised line kernel ``length`` pixels long at ``angle_deg`` from +u, or None below one pixel."""
    if length < 1.0:
        return None
    size = int(np.ceil(length)) | 1
    k = np.zeros((size, size), np.float32)
    c = size // 2
    a = np.radians(angle_deg)
    for s in np.linspace(-length / 2.0, length / 2.0, 4 * size):
        k[int(round(c + s * np.sin(a))), int(round(c + s * np.cos(a)))] += 1.0
    return k / k.sum()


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


def frame_source(renderer: Renderer, lines: list[WorldLine]) -> Callable[[PlantState, float], np.ndarray]:
    """A ``frame_source(state, t)`` for ``sim_bridge.camera_stream``: renders the body pose of the plant
    state; the noise is seeded from ``t``."""
    lines = list(lines)

    def source(state: PlantState, t: float) -> np.ndarray:
        return renderer.render(state.position, state.rotation, lines, frame_index(t))

    return source


def frame_index(t: float) -> int:
    """The per-frame seed used for the time ``t`` (s): microseconds, wrapped to 32 bits."""
    return int(round(abs(float(t)) * 1e6)) & 0xFFFFFFFF
