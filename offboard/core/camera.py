"""The camera model shared by the renderer (``sim_bridge.renderer``) and the extractor (``offboard.core.vision``).

Frames and conventions:

- camera frame: OpenCV, ``x`` right, ``y`` down, ``z`` along the optical axis; pixel ``(u, v)`` has its
  centre at integer coordinates (OpenCV), ``u`` to the right, ``v`` down;
- pinhole intrinsics ``fx, fy, cx, cy`` and the OpenCV radial-tangential distortion ``(k1, k2, p1, p2, k3)``
  applied to the normalised coordinates ``(x, y) = (X/Z, Y/Z)``;
- the mount: ``mount_rotation`` maps camera vectors to body (FRD) vectors, ``x_b = R_bc @ x_c`` (the same
  direction of mapping as the attitude ``R``, body -> world), and ``mount_offset`` is the optical
  centre in body coordinates (m). The default mount looks straight down with the image top toward the
  nose: camera ``z`` = body ``+z`` (down), camera ``-y`` (image up) = body ``+x`` (nose), camera ``x`` =
  body ``+y`` (right).

The line features (``offboard.core.features``) assume the optical centre at the body origin (the paper's
assumption): the extractor uses ``mount_rotation`` only; a non-zero ``mount_offset`` is rendered but
ignored by the features, which then carry a small parallax bias of order ``|offset| / distance``.

Pure math, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from offboard.core.config import Fields
from offboard.core.geometry import euler_to_rot, quat_to_rot


def default_mount_rotation() -> np.ndarray:
    """``R_bc`` of the downward camera, image top toward the nose (columns: camera axes in body)."""
    return np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True, eq=False)
class CameraConfig:
    """Intrinsics, distortion, timing and mount of the camera. Lengths in m, times in s, angles in rad."""

    width: int = 640
    height: int = 480
    fx: float = 320.0
    fy: float = 320.0
    cx: float = 319.5
    cy: float = 239.5
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0
    rate_hz: float = 30.0
    exposure_latency_s: float = 0.0
    mount_rotation: np.ndarray = field(default_factory=default_mount_rotation)  # R_bc, camera -> body
    mount_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))  # optical centre, body frame, m

    def __post_init__(self) -> None:
        r = np.asarray(self.mount_rotation, dtype=float)
        if r.shape != (3, 3) or not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0.0:
            raise ValueError(f"mount_rotation must be a rotation matrix, got {r!r}")
        object.__setattr__(self, "mount_rotation", r)
        object.__setattr__(self, "mount_offset", np.asarray(self.mount_offset, dtype=float).reshape(3))
        if self.width < 16 or self.height < 16:
            raise ValueError(f"image size {self.width}x{self.height} too small")
        if not (self.fx > 0.0 and self.fy > 0.0):
            raise ValueError("fx and fy must be > 0")

    # -- construction ---------------------------------------------------------------------------
    @classmethod
    def from_fields(cls, f: Fields) -> CameraConfig:
        """Read a ``[camera]`` table (see configs/camera.toml); unknown keys are refused."""
        width = f.int("width", 640, ge=16, le=16384)
        height = f.int("height", 480, ge=16, le=16384)
        fx = f.float("fx", 320.0 * width / 640.0, gt=0.0)
        fy = f.float("fy", fx, gt=0.0)
        cx = f.float("cx", (width - 1) / 2.0, gt=-width, lt=2.0 * width)
        cy = f.float("cy", (height - 1) / 2.0, gt=-height, lt=2.0 * height)
        dist = {k: f.float(k, 0.0, ge=-10.0, le=10.0) for k in ("k1", "k2", "p1", "p2", "k3")}
        rate = f.float("rate_hz", 30.0, gt=0.0, le=10000.0)
        latency = f.float("exposure_latency_s", 0.0, ge=0.0, le=10.0)
        if f.has("mount_quaternion") and f.has("mount_rpy_deg"):
            raise f.error("mount_rpy_deg", "...", "give mount_quaternion or mount_rpy_deg, not both")
        if f.has("mount_quaternion"):
            mount = quat_to_rot(f.vector("mount_quaternion", 4, unit=True))
        else:
            rpy = np.radians(f.vector("mount_rpy_deg", 3, [0.0, 0.0, 0.0]))
            mount = euler_to_rot(*rpy) @ default_mount_rotation()
        offset = f.vector("mount_offset_m", 3, [0.0, 0.0, 0.0])
        f.done()
        cam = cls(width, height, fx, fy, cx, cy, rate_hz=rate, exposure_latency_s=latency,
                  mount_rotation=mount, mount_offset=offset, **dist)
        # a distortion that folds over inside the image would make pixels ambiguous
        if not cam.distortion_is_monotonic():
            raise f.error("k1", dist["k1"], "the distortion folds over inside the image (not invertible)")
        return cam

    # -- matrices ---------------------------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> np.ndarray:
        """OpenCV order ``(k1, k2, p1, p2, k3)``."""
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3])

    @property
    def has_distortion(self) -> bool:
        return any(c != 0.0 for c in (self.k1, self.k2, self.p1, self.p2, self.k3))

    @property
    def shape(self) -> tuple[int, int]:
        """``(height, width)``, the numpy shape of a grayscale frame."""
        return (self.height, self.width)

    def scaled(self, width: int, height: int) -> CameraConfig:
        """The same lens at another resolution (intrinsics scaled, pixel-centre convention kept)."""
        sx, sy = width / self.width, height / self.height
        return CameraConfig(width, height, self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5,
                            (self.cy + 0.5) * sy - 0.5, self.k1, self.k2, self.p1, self.p2, self.k3,
                            self.rate_hz, self.exposure_latency_s, self.mount_rotation, self.mount_offset)

    # -- distortion (normalised coordinates) --------------------------------------------------------
    def distort(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ideal normalised ``(x, y)`` -> distorted normalised coordinates (OpenCV model)."""
        if not self.has_distortion:
            return x, y
        r2 = x * x + y * y
        radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x)
        yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y
        return xd, yd

    def undistort(self, xd: np.ndarray, yd: np.ndarray, iterations: int = 30) -> tuple[np.ndarray, np.ndarray]:
        """Distorted normalised -> ideal normalised coordinates (Newton iterations on the OpenCV model).

        Converges to ~1e-12 inside the region where the model is monotonic (checked by
        :meth:`distortion_is_monotonic` for the image area).
        """
        xd = np.asarray(xd, dtype=float)
        yd = np.asarray(yd, dtype=float)
        if not self.has_distortion:
            return xd.copy(), yd.copy()
        k1, k2, k3, p1, p2 = self.k1, self.k2, self.k3, self.p1, self.p2
        x, y = xd.copy(), yd.copy()
        for _ in range(iterations):
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            drad = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
            fx = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xd
            fy = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - yd
            # the Jacobian [[a, b], [b, d]] of the model (symmetric), inverted for the Newton step
            a = radial + 2.0 * x * x * drad + 2.0 * p1 * y + 6.0 * p2 * x
            b = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y
            d = radial + 2.0 * y * y * drad + 6.0 * p1 * y + 2.0 * p2 * x
            det = a * d - b * b
            det = np.where(np.abs(det) < 1e-12, 1e-12, det)
            dx = (d * fx - b * fy) / det
            dy = (a * fy - b * fx) / det
            x = x - dx
            y = y - dy
            if float(np.max(np.abs(dx), initial=0.0)) < 1e-14 and float(np.max(np.abs(dy), initial=0.0)) < 1e-14:
                break
        return x, y

    def distortion_is_monotonic(self, samples: int = 64) -> bool:
        """True when the radial distortion does not fold over out to the image corners."""
        if not self.has_distortion:
            return True
        corners_u = np.array([0.0, self.width - 1.0])
        corners_v = np.array([0.0, self.height - 1.0])
        xd = (corners_u - self.cx) / self.fx
        yd = (corners_v - self.cy) / self.fy
        rd_max = float(np.sqrt(np.max(xd**2) + np.max(yd**2)))
        # find the ideal radius reaching rd_max along the diagonal, checking d r_d / d r > 0 on the way
        r = np.linspace(0.0, 4.0 * max(rd_max, 1e-3), samples * 8)
        r2 = r * r
        rd = r * (1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3)))
        drd = np.diff(rd)
        reach = np.nonzero(rd >= rd_max * (1.0 + 1e-3) + 2.0 * (abs(self.p1) + abs(self.p2)) * rd_max**2)[0]
        if reach.size == 0:
            return False
        return bool(np.all(drd[: reach[0]] > 0.0))

    # -- pixels <-> rays --------------------------------------------------------------------------
    def pixel_to_normalized(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates -> ideal (undistorted) normalised coordinates."""
        xd = (np.asarray(u, dtype=float) - self.cx) / self.fx
        yd = (np.asarray(v, dtype=float) - self.cy) / self.fy
        return self.undistort(xd, yd)

    def normalized_to_pixel(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ideal normalised coordinates -> (distorted) pixel coordinates."""
        xd, yd = self.distort(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        return self.fx * xd + self.cx, self.fy * yd + self.cy

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points (n, 3) -> pixels (n, 2) and a mask of points in front of the camera."""
        p = np.atleast_2d(np.asarray(points_cam, dtype=float))
        z = p[:, 2]
        front = z > 1e-9
        zs = np.where(front, z, 1.0)
        u, v = self.normalized_to_pixel(p[:, 0] / zs, p[:, 1] / zs)
        return np.stack([u, v], axis=1), front

    def unproject(self, pixels: np.ndarray) -> np.ndarray:
        """Pixels (n, 2) -> unit rays (n, 3) in the camera frame."""
        px = np.atleast_2d(np.asarray(pixels, dtype=float))
        x, y = self.pixel_to_normalized(px[:, 0], px[:, 1])
        rays = np.stack([x, y, np.ones_like(x)], axis=1)
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def in_image(self, pixels: np.ndarray, margin: float = 0.0) -> np.ndarray:
        px = np.atleast_2d(pixels)
        return (
            (px[:, 0] >= margin)
            & (px[:, 0] <= self.width - 1 - margin)
            & (px[:, 1] >= margin)
            & (px[:, 1] <= self.height - 1 - margin)
        )

    # -- poses --------------------------------------------------------------------------------------
    def camera_pose(self, position: np.ndarray, rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World position of the optical centre and ``R_wc`` (camera -> world) from the body pose."""
        rotation = np.asarray(rotation, dtype=float)
        return np.asarray(position, dtype=float) + rotation @ self.mount_offset, rotation @ self.mount_rotation

    def camera_to_body(self, v_cam: np.ndarray) -> np.ndarray:
        """Rotate camera-frame vectors (..., 3) to the body frame (the mount offset is not applied)."""
        return np.asarray(v_cam) @ self.mount_rotation.T

    def body_to_camera(self, v_body: np.ndarray) -> np.ndarray:
        return np.asarray(v_body) @ self.mount_rotation
