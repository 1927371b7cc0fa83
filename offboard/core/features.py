"""Linear image features of Section II: binormalised Plücker coordinates and the image errors.

A line is given in the world by a point ``p`` and its unit direction ``u``. Seen from a camera at the
body origin ``xi`` with attitude ``R``, in body coordinates (paper's notation):

- ``U = R^T u`` - the line direction;
- ``P`` - the point of the line closest to the body origin;
- ``H = U x P`` - the Plücker moment.  The paper prints ``H = P x U``; only ``H = U x P`` satisfies
  the kinematics (8) ``dH/dt = -Omega x H + V x U`` (docs/paper-notes.md, note 1);
- ``h = H / |H|`` - the binormalised coordinate, the unit normal of the plane through the optical
  centre and the line.

Seen in an image, ``h`` is known only up to sign; the sign is fixed from ``U`` and any back-projected
ray ``r`` through the line (positive depth): ``h . (U x r) > 0`` (see :func:`orient_normal`).

Pure functions; no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from offboard.core.geometry import cross, projector


@dataclass(frozen=True)
class WorldLine:
    point: np.ndarray  # any point of the line, NED, m
    direction: np.ndarray  # unit direction u, NED


@dataclass(frozen=True)
class LineFeatures:
    """What the camera gives the controller: the h_i and U in the body frame at time ``t``."""

    t: float
    h: np.ndarray  # (n, 3) unit normals, body frame, sign convention above
    U: np.ndarray  # (3,) unit line direction, body frame
    confidence: np.ndarray = field(default_factory=lambda: np.ones(0))  # (n,) in [0, 1]

    @property
    def count(self) -> int:
        return int(self.h.shape[0])


@dataclass(frozen=True)
class FeaturesLost:
    """Explicit 'no usable features' result (fewer than two lines, dark frame, ...)."""

    t: float
    reason: str


def plucker(line: WorldLine, position: np.ndarray, rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame ``(U, H)`` of a world line seen from pose ``(xi, R)``; ``H = U x P``."""
    U = rotation.T @ line.direction
    rel = rotation.T @ (line.point - position)  # a point of the line, body frame
    P = rel - (rel @ U) * U  # closest point to the origin
    return U, cross(U, P)


def binormalized(line: WorldLine, position: np.ndarray, rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """``(U, h, |H|)``: the binormalised Plücker coordinates and the distance to the line."""
    U, H = plucker(line, position, rotation)
    norm = float(np.linalg.norm(H))
    if norm < 1e-12:
        raise ValueError("the camera centre lies on the line: h is undefined")
    return U, H / norm, norm


def exact_features(lines: list[WorldLine], position: np.ndarray, rotation: np.ndarray, t: float) -> LineFeatures:
    """Features of ideal continuous sensing: the true h_i and U (the paper's Section IV-A), by
    :func:`binormalized` for each line (the lines are parallel: U is the first one's)."""
    seen = [binormalized(line, position, rotation) for line in lines]
    return LineFeatures(t, np.array([h for _, h, _ in seen]), seen[0][0], np.ones(len(lines)))


def q1(h: np.ndarray) -> np.ndarray:
    """Eq. (10): ``q1 = sum_i h_i``."""
    return np.sum(h, axis=0)


def delta1(q_star_body: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Eq. (11): ``delta1 = q* - q1``."""
    return q_star_body - q1(h)


def q_star(lines: list[WorldLine], goal_position: np.ndarray, goal_rotation: np.ndarray) -> np.ndarray:
    """The goal vector ``q* = sum h_i*`` seen from the set point, returned in the *world* frame.

    q* is fixed in the world (it inherits ``dq*/dt = -Omega x q*`` in the body), so the controller uses
    ``R^T q*_world`` at every step.
    """
    h_star = exact_features(lines, goal_position, goal_rotation, 0.0).h
    return goal_rotation @ q1(h_star)


def interaction_q(lines: list[WorldLine], position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Eq. (13): ``Q = sum_i pi_{h_i} / |H_i|`` (needs the unknown depths: for analysis and tests)."""
    q = np.zeros((3, 3))
    for line in lines:
        _, h, dist = binormalized(line, position, rotation)
        q += projector(h) / dist
    return q


def q2(h: np.ndarray, reference: np.ndarray | None = None) -> np.ndarray:
    """Section III-B: ``q2 = sum_{i<j} a_ij (h_i x h_j)`` with the signs ``a_ij = +-1`` chosen so that
    every term points the same way as the largest one (or as ``reference`` when given).

    Each ``h_i x h_j`` is parallel to U, so the sign rule only stops terms from cancelling.
    """
    n = h.shape[0]
    if n < 2:
        raise ValueError("q2 needs at least two lines")
    terms = np.array([cross(h[i], h[j]) for i in range(n) for j in range(i + 1, n)])
    ref = terms[np.argmax(np.linalg.norm(terms, axis=1))] if reference is None else reference
    signs = np.where(terms @ ref >= 0.0, 1.0, -1.0)
    return signs @ terms


def q2_normalized(h: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``q2^0 = q2 / |q2|`` (~ U), with the sign taken so that ``q2^0 . reference >= 0``."""
    v = q2(h, reference)
    norm = float(np.linalg.norm(v))
    if norm < 1e-9:
        raise ValueError("q2 vanishes: the lines' normals are parallel (camera in the lines' plane?)")
    return v / norm


def orient_normal(normal: np.ndarray, U: np.ndarray, ray: np.ndarray) -> np.ndarray:
    """Give an image-line normal the sign of ``h = U x P / |U x P|``, using a ray through the line."""
    n = normal / np.linalg.norm(normal)
    return n if n @ cross(U, ray) >= 0.0 else -n
