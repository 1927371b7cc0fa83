"""The scene a downward camera sees: painted stripes on a textured ground, and the sensor that images it.

The flight code reads the stripes' width and polarity (``offboard.core.vision.ExtractorConfig.for_target``); the
simulator's renderer (``sim_bridge.renderer``) draws all of it. One ``[stripes]`` table (configs/camera.toml).
"""

from __future__ import annotations

from dataclasses import dataclass

from offboard.core.config import Fields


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
        )
        f.done()
        if abs(out.stripe_level - out.ground_level) < 1.0:
            raise f.error("stripe_level", out.stripe_level, "must differ from ground_level (no contrast)")
        return out
