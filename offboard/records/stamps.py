"""The vehicle's MAVLink time stamps in seconds, read the same way by the app, its records and their replay."""

from __future__ import annotations


def ms_to_s(time_boot_ms: int) -> float:
    """A ``time_boot_ms`` stamp in seconds, the very float its instant gives in ``time_usec`` (``us * 1e-6``):
    ``ms * 1e-3`` is one bit off for about a third of the stamps, so an ATTITUDE_QUATERNION stamped with the
    HIGHRES_IMU's instant would look a few 1e-17 s apart from it to the EKF (a split step, no shortcut)."""
    return time_boot_ms * 1000 * 1e-6
