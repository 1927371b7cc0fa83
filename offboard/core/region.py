"""The region Upsilon of (17) and the height estimate (68) (Section IV-A, Fig. 6). Pure math."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from offboard.core.features import WorldLine, interaction_q


def h_max_estimate(spacing: float, lambda_min: float) -> float:
    """Solve (68) ``lambda_min = 4 r^2 / (4 h^2 + r^2)^(3/2)`` for h.

    (68) is exact at the point symmetrically above two lines (docs/paper-notes.md, note 7): the
    eigenvalue of Q across the lines there is ``r^2 / (2 rho^3)`` with ``rho^2 = h^2 + r^2 / 4``.
    """
    r = spacing
    inner = (4.0 * r * r / lambda_min) ** (2.0 / 3.0) - r * r
    if inner <= 0.0:
        return 0.0
    return float(np.sqrt(inner / 4.0))


@dataclass(frozen=True)
class RegionGrid:
    y: np.ndarray  # (ny,) across-line coordinate, m
    z: np.ndarray  # (nz,) NED z, m (negative above the ground)
    lam_min: np.ndarray  # (nz, ny) smallest eigenvalue of Q
    lam_max: np.ndarray  # (nz, ny) largest eigenvalue of Q
    inside: np.ndarray  # (nz, ny) bool: lambda_min < lambda_i(Q) < lambda_max

    def max_height(self, plane_z: float = 0.0) -> float:
        """Highest point of Upsilon above the target plane on the grid."""
        rows = np.nonzero(self.inside.any(axis=1))[0]
        return float(plane_z - self.z[rows].min()) if rows.size else 0.0


def region_grid(
    lines: list[WorldLine], y: np.ndarray, z: np.ndarray, lambda_min: float, lambda_max: float, x: float = 0.0
) -> RegionGrid:
    """Eigenvalues of Q (13) over the (y, z) cross-section at ``x``, level attitude."""
    rot = np.eye(3)
    lo = np.full((z.size, y.size), np.nan)
    hi = np.full((z.size, y.size), np.nan)
    for i, zi in enumerate(z):
        for j, yj in enumerate(y):
            try:
                eig = np.linalg.eigvalsh(interaction_q(lines, np.array([x, yj, zi]), rot))
            except ValueError:  # on a line
                continue
            lo[i, j], hi[i, j] = eig[0], eig[-1]
    inside = np.nan_to_num(lo, nan=-1.0) > lambda_min
    inside &= np.nan_to_num(hi, nan=np.inf) < lambda_max
    return RegionGrid(y, z, lo, hi, inside)
