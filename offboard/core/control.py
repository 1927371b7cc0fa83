"""The IBVS backstepping controller of Section III (primary task (18)-(46), secondary task (47)-(57)).

Everything here is pure: the control law is :func:`control_law`, a function of the measured image
features, the state estimate ``(R, V, Omega)`` and the dynamic-extension state ``(T, dT/dt)``;
:class:`IbvsController` wraps it for sampled use (it owns ``(T, dT/dt)`` and integrates ``T'' = f``
between calls, using the time stamps it is given).

Corrections to the printed equations are derived in docs/paper-notes.md; the note number is given
beside the code. The thrust direction is ``F = E3`` (body z, X4), the secondary reference ``F2 = E1``
(67).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Protocol

import numpy as np

from offboard.core.config import Fields
from offboard.core.features import FeaturesLost, LineFeatures, delta1, q1
from offboard.core.geometry import cross, projector

if TYPE_CHECKING:
    from offboard.core.rates_law import RatesTerms

E1 = np.array([1.0, 0.0, 0.0])
E3 = np.array([0.0, 0.0, 1.0])
THRUST_AXIS = E3  # bold F: the body direction of the thrust, (60)
YAW_REFERENCE = E1  # bold F2, (67)


# -- gains and the Lyapunov conditions -------------------------------------------------------------


@dataclass(frozen=True)
class Gains:
    k1: float  # kg m/s, (24)
    k2: float  # 1/m, (27)
    k3: float  # kg/s, (30)
    k4: float  # kg/s, (42)
    l2: float  # 1/s, (27)
    l3: float  # 1/s, (30)
    l4: float  # 1/s, (42)
    c1: float  # 1/s, (53)
    c2: float  # 1/s, (57)
    lambda_min: float  # 1/m, (17): lower bound of the eigenvalues of Q on the region
    lambda_max: float  # 1/m, (17): upper bound

    @classmethod
    def from_fields(cls, f: Fields) -> Gains:
        values = {name: f.float(name, gt=0.0) for name in ("k1", "k2", "k3", "k4", "l2", "l3", "l4", "c1", "c2")}
        lam_min = f.float("lambda_min", gt=0.0)
        lam_max = f.float("lambda_max", gt=lam_min)
        f.done()
        gains = cls(**values, lambda_min=lam_min, lambda_max=lam_max)
        problem = lemma_3_3_violation(gains)
        if problem:
            raise f.section_error(problem)
        return gains


def _sigma_delta(gains: Gains, Q: np.ndarray | float, eye: np.ndarray | float) -> np.ndarray:
    """The delta part of the corrected Sigma of Lemma 3.3 (note 5), for ``Q`` with ``eye = I``, or for
    one eigenvalue of Q with ``eye = 1``.

    Summing (26), S3' and (46) gives ``-m dL/dt = X^T Sigma X`` with, for the delta part,
    ``S11 = k1 Q, S22 = k1 (k2 I - Q), S33 = k3 I, S44 = k4 I, S13 = S23 = S14 = -k1 Q / 2`` and
    ``S24 = +k1 (k2 I - Q) / 2``; the eta part is ``diag(m l2, m l3, m l4)``.
    """
    k1, k2, k3, k4 = gains.k1, gains.k2, gains.k3, gains.k4
    s11, s22, zero = k1 * Q, k1 * (k2 * eye - Q), 0.0 * eye
    s13 = -s11 / 2
    return np.block(
        [
            [s11, zero, s13, s13],
            [zero, s22, s13, s22 / 2],
            [s13, s13, k3 * eye, zero],
            [s13, s22 / 2, zero, k4 * eye],
        ]
    )


def sigma_block(gains: Gains, lam: float) -> np.ndarray:
    """The 4x4 block of Sigma for one eigenvalue ``lam`` of Q: every block of Sigma is a polynomial in
    Q, so Sigma > 0 iff this block is > 0 for every eigenvalue of Q (note 5)."""
    return _sigma_delta(gains, lam, 1.0)


def sigma_matrix(gains: Gains, Q: np.ndarray, mass: float) -> np.ndarray:
    """The full 15x15 Sigma for ``X = (delta1..delta4, eta2..eta4)`` (note 5)."""
    s = np.zeros((15, 15))
    s[:12, :12] = _sigma_delta(gains, Q, np.eye(3))
    s[12:, 12:] = np.diag([mass * gains.l2, mass * gains.l3, mass * gains.l4])
    return s


def lemma_3_3_violation(gains: Gains) -> str | None:
    """Why the gains fail Lemma 3.3 on ``lambda_min <= lambda(Q) <= lambda_max``, or None.

    The block is affine in ``lam``, and the set of ``lam`` where an affine symmetric matrix is
    positive definite is an interval, so checking both ends is exact.
    """
    if gains.k2 <= gains.lambda_max:
        return f"k2 = {gains.k2} must exceed lambda_max = {gains.lambda_max} (27)"
    bad = indefinite_end(lambda lam: sigma_block(gains, lam), gains.lambda_min, gains.lambda_max)
    if bad is None:
        return None
    lam, eig = bad
    return (
        f"Sigma of Lemma 3.3 is not positive definite at lambda(Q) = {lam}: smallest eigenvalue "
        f"{eig:.4g} with k1={gains.k1}, k2={gains.k2}, k3={gains.k3}, k4={gains.k4} "
        "(raise k3/k4 or lower k1, see docs/paper-notes.md note 5)"
    )


def indefinite_end(block: Callable[[float], np.ndarray], lam_min: float, lam_max: float) -> tuple[float, float] | None:
    """``(lam, smallest eigenvalue)`` at the first end of ``[lam_min, lam_max]`` where the symmetric ``block(lam)``
    is not positive definite, or None. For a block affine in ``lam`` the set where it is positive definite is an
    interval, so checking both ends is exact (note 5)."""
    for lam in (lam_min, lam_max):
        eig = float(np.linalg.eigvalsh(block(lam)).min())
        if eig <= 0.0:
            return lam, eig
    return None


# -- the control law -------------------------------------------------------------------------------


@dataclass(frozen=True)
class ControlTarget:
    """What the task asks for: the goal image and the forward speed.

    With ``ramp_time > 0`` the goal image moves from ``q_start_world`` (the image seen when servoing
    starts, at ``t0``) to ``q_star_world`` along a C3 smoothstep: a reference governor that keeps
    delta1, and with it the initial torque demand, small (docs/paper-notes.md, note 8). Once the ramp
    is over the goal is fixed in the world and Lemma 3.3 applies unchanged.
    """

    q_star_world: np.ndarray  # q* in the world frame (fixed in the world, Section II)
    v_d: float  # desired speed along U, m/s (constant: dv_d/dt = 0 in (27))
    ramp_time: float = 0.0  # s; 0 = the paper's fixed goal
    q_start_world: np.ndarray | None = None
    t0: float = 0.0

    def started(self, t0: float, q_start_world: np.ndarray) -> ControlTarget:
        return replace(self, t0=t0, q_start_world=np.asarray(q_start_world, dtype=float))

    def goal(self, t: float) -> np.ndarray:
        """q*(t) in the world frame."""
        if self.ramp_time <= 0.0 or self.q_start_world is None:
            return self.q_star_world
        s = smoothstep((t - self.t0) / self.ramp_time)
        return self.q_start_world + s * (self.q_star_world - self.q_start_world)


def smoothstep(x: float) -> float:
    """The C3 smoothstep of note 8 on [0, 1] (0 before, 1 after): value and first three derivatives 0 at 0 and
    1, so a quantity ramped by it starts and ends without a step in it or its first three rates."""
    x = min(max(x, 0.0), 1.0)
    return x**4 * (35.0 - 84.0 * x + 70.0 * x**2 - 20.0 * x**3)


@dataclass(frozen=True)
class PrimaryErrors:
    delta1: np.ndarray
    delta2: np.ndarray
    delta3: np.ndarray
    delta4: np.ndarray
    eta2: float
    eta3: float
    eta4: float

    @property
    def lyapunov(self) -> float:
        """``L = S_{1,2} + S_3 + S_4``, (25), (32), (45)."""
        d = (self.delta1, self.delta2, self.delta3, self.delta4)
        return 0.5 * (sum(float(x @ x) for x in d) + self.eta2**2 + self.eta3**2 + self.eta4**2)

    def stacked(self) -> np.ndarray:
        """``X = (delta1, ..., delta4, eta2, ..., eta4)`` of Lemma 3.3."""
        return np.concatenate((self.delta1, self.delta2, self.delta3, self.delta4, [self.eta2, self.eta3, self.eta4]))


@dataclass(frozen=True)
class ModelParams:
    mass: float
    gravity: float
    inertia: np.ndarray


def thrust_force(thrust: float, rotation: np.ndarray, p: ModelParams) -> np.ndarray:
    """Eq. (5)/(60): ``F = -T F + m g R^T E3`` (body frame, the model's force, no drag)."""
    return -thrust * THRUST_AXIS + p.mass * p.gravity * (rotation.T @ E3)


def thrust_force_rate(thrust: float, thrust_rate: float, omega: np.ndarray) -> np.ndarray:
    """``D(F) = dF/dt + Omega x F`` (the world-frame rate of F, in the body frame).

    Gravity is fixed in the world, so only the thrust term moves: ``D(F) = -dT/dt F - T Omega x F``.
    This gives ``d/dt(F x U) + Omega x (F x U) = D(F) x U`` and ``d/dt(F^T U) = U^T D(F)`` (note 3).
    """
    return -thrust_rate * THRUST_AXIS - thrust * cross(omega, THRUST_AXIS)


def thrust_vector_errors(
    delta1: np.ndarray,
    U: np.ndarray,
    rotation: np.ndarray,
    velocity: np.ndarray,
    thrust: float,
    k1: float,
    k2: float,
    l2: float,
    target: ControlTarget,
    p: ModelParams,
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """``(delta2, delta3, eta2, eta3)``: the backstepping errors up to the thrust vector, (24), (28), (18),
    (29), behind the image error ``delta1`` (11). Shared by the torque design and the rates design (note 12)."""
    m = p.mass
    force = thrust_force(thrust, rotation, p)  # (5)
    delta2 = (m / k1) * cross(velocity, U) - delta1  # (24)
    delta3 = (m / (k1**2 * k2)) * cross(force, U) + delta2  # (28)
    eta2 = m * (float(U @ velocity) - target.v_d)  # (18)
    eta3 = float(force @ U) / l2 + eta2  # (29)
    return delta2, delta3, eta2, eta3


def primary_errors(
    delta1: np.ndarray,
    U: np.ndarray,
    rotation: np.ndarray,
    velocity: np.ndarray,
    omega: np.ndarray,
    thrust: float,
    thrust_rate: float,
    gains: Gains,
    target: ControlTarget,
    p: ModelParams,
) -> PrimaryErrors:
    """The backstepping errors (18), (24), (28)-(31) behind the image error ``delta1`` (11)."""
    k1, k2, k3, l2, l3 = gains.k1, gains.k2, gains.k3, gains.l2, gains.l3
    m = p.mass
    delta2, delta3, eta2, eta3 = thrust_vector_errors(delta1, U, rotation, velocity, thrust, k1, k2, l2, target, p)
    force_rate = thrust_force_rate(thrust, thrust_rate, omega)
    delta4 = (m**2 / (k1**2 * k2 * (k1 * k2 + k3))) * cross(force_rate, U) + delta3  # (31)
    eta4 = float(U @ force_rate) / (l2 * (l2 + l3)) + eta3  # (31), corrected l2 factor (note 4)
    return PrimaryErrors(delta1, delta2, delta3, delta4, eta2, eta3, eta4)


@dataclass(frozen=True)
class SecondaryErrors:
    sigma1: np.ndarray  # (48)
    sigma2: float  # (53)
    Y: np.ndarray  # (51)


Y = cross(YAW_REFERENCE, THRUST_AXIS)  # (51)
PI_F = projector(THRUST_AXIS)  # pi_F, the projection across the thrust axis


def secondary_errors(q2_0: np.ndarray, omega: np.ndarray, gains: Gains) -> SecondaryErrors:
    """The yaw task's errors (48), (53) for the image direction ``q2^0`` (~ U)."""
    sigma1 = q2_0 - YAW_REFERENCE  # (48)
    sigma2 = float(THRUST_AXIS @ omega) / gains.c1 + float(Y @ sigma1)  # (53)
    return SecondaryErrors(sigma1, sigma2, Y)


@dataclass(frozen=True)
class LawTerms:
    """The IBVS law's intermediate terms at one evaluation (records, figures and tests read them)."""

    primary: PrimaryErrors
    secondary: SecondaryErrors
    w1: np.ndarray  # intermediary input, (42)
    w2: float  # intermediary input, (42)


@dataclass(frozen=True)
class ControllerOutput:
    """What a control law asks of the vehicle for one step, whichever law ran; the setpoint conversion
    (``offboard.core.setpoints``) reads ``t``, ``thrust``, ``rates`` or ``tau``, and ``torque``.

    The laws: :func:`control_law` (status ``"servo"``) and the level hover of :class:`IbvsController` when
    the features are lost (``"hold"``): ``tau``, ``torque``, no ``rates``; the rates-level law
    (``offboard.core.rates_law``: ``"servo"`` and its level hover ``"hold"``): ``rates``, with ``tau`` and
    ``torque`` nan (it demands no angular acceleration); the pose hold of ``offboard.core.takeoff`` (status: the
    mission phase it serves, ``"takeoff"``, ``"hover"``, or ``"servo"`` when it stands in for a failed
    controller): all three.
    """

    t: float  # s: the state's time (control_law, given no state time, stamps the features' time)
    thrust: float  # T, N
    thrust_rate: float  # dT/dt, N/s, of the dynamic extension; 0 for the pose hold, which sets T directly
    f: float  # T'' = f, N/s^2: the torque law's extension input, (41) or the level hover's; 0 for the others
    tau: np.ndarray  # angular acceleration demand Omega' = tau (38), body, rad/s^2
    torque: np.ndarray  # Gamma = I tau + Omega x I Omega, (37) inverted, body, N m
    status: str  # which law ran, see above
    law: LawTerms | RatesTerms | None = None  # the law's errors and intermediary terms; None for the holds
    rates: np.ndarray | None = None  # the law's own body-rate setpoint, body FRD, rad/s (a rates-level law)


def control_law(
    features: LineFeatures,
    rotation: np.ndarray,
    velocity: np.ndarray,
    omega: np.ndarray,
    thrust: float,
    thrust_rate: float,
    gains: Gains,
    target: ControlTarget,
    p: ModelParams,
) -> ControllerOutput:
    """Primary (41)-(42) and secondary (57) inputs ``(tau, f)`` for the current measurements."""
    if thrust <= 1e-6:
        raise ValueError(f"thrust T = {thrust} <= 0: the backstepping law needs T > 0 (Section III-A)")
    k1, k2, k3, k4 = gains.k1, gains.k2, gains.k3, gains.k4
    l2, l3, l4 = gains.l2, gains.l3, gains.l4
    c1, c2 = gains.c1, gains.c2
    m, U, W = p.mass, features.U, omega
    F, F2 = THRUST_AXIS, YAW_REFERENCE
    q_star_body = rotation.T @ target.goal(features.t)  # q* is fixed in the world (Section II)
    d1 = delta1(q_star_body, features.h)  # (10)-(11)
    e = primary_errors(d1, U, rotation, velocity, W, thrust, thrust_rate, gains, target, p)

    # (42): intermediary inputs; w2 with the l2 factors of the corrected (31) (note 4)
    w1 = (k1**2 * k2 * (k1 * k2 + k3) / m**3) * (
        m * cross(W, e.delta3) - k1 * k2 * e.delta3 - (k1 * k2 + k3 + k4) * e.delta4
    )
    w2 = l2 * (l2 + l3) * (l2 * e.eta2 - l2 * e.eta3 - (l2 + l3 + l4) * e.eta4)

    # (39)-(41), corrected (note 3). With D(x) = dx/dt + Omega x x (the world-frame rate, in the body),
    # (35)-(36) read w1 = D(D(F)) x U - Omega x D3 and w2 = U^T D(D(F)), D3 = D(F) x U, so
    #   D(D(F)) = U w2 + U x (w1 + Omega x D3) = -(f F + 2 dT Omega x F + T tau x F + T Omega x (Omega x F))
    D3 = cross(thrust_force_rate(thrust, thrust_rate, W), U)  # d/dt(F x U) + Omega x (F x U)
    omega_f = cross(W, F)
    b = -(U * w2 + cross(U, w1 + cross(W, D3))) - 2.0 * thrust_rate * omega_f - thrust * cross(W, omega_f)
    # b = f F + T tau x F, (41); (66), corrected: (T tau2, -T tau1, f) for F = E3. Solve for f and pi_F tau:
    f = float(F @ b)
    tau_across = cross(F, b) / thrust

    # (57): the free component F^T tau drives the secondary task
    s = secondary_errors(U, W, gains)
    tau_along = (
        c1 * float(Y @ cross(W, s.sigma1))
        - c1 * float(Y @ cross(F2, PI_F @ W))
        - c1 * (c1 * float(Y @ Y) + c2) * s.sigma2
    )
    tau = tau_across + tau_along * F
    torque = torque_from_tau(tau, W, p.inertia)
    return ControllerOutput(features.t, thrust, thrust_rate, f, tau, torque, "servo", LawTerms(e, s, w1, w2))


def torque_from_tau(tau: np.ndarray, omega: np.ndarray, inertia: np.ndarray) -> np.ndarray:
    """Invert (37): ``Gamma = I tau + Omega x I Omega``."""
    return inertia @ tau + cross(omega, inertia @ omega)


# -- sampled controller ----------------------------------------------------------------------------


class StateInput(Protocol):
    """The state estimate the controller needs (Remark 3.1): any estimate with these (``VehicleState``, the EKF's)."""

    @property
    def t(self) -> float: ...

    @property
    def rotation(self) -> np.ndarray: ...  # R, body -> world

    @property
    def velocity(self) -> np.ndarray: ...  # V, body, m/s

    @property
    def omega(self) -> np.ndarray: ...  # Omega, body, rad/s


@dataclass
class HoldGains:
    """Level-hover fallback when the features are lost: attitude PD and a critically damped thrust."""

    attitude: float = 4.0  # 1/s^2
    rate: float = 4.0  # 1/s
    thrust: float = 4.0  # 1/s


@dataclass
class IbvsController:
    """Sampled use of :func:`control_law`: owns the dynamic extension ``T'' = f``.

    ``update`` integrates ``(T, dT/dt)`` exactly under the previous ``f`` from the previous time stamp
    to this one, then evaluates the law. Features older than ``feature_timeout`` or a
    :class:`FeaturesLost` result switch to the level-hover fallback until features come back.
    """

    gains: Gains
    target: ControlTarget
    model: ModelParams
    feature_timeout: float = 0.5
    hold: HoldGains = field(default_factory=HoldGains)

    def __post_init__(self) -> None:
        self.reset(self.model.mass * self.model.gravity)

    def reset(self, thrust: float, thrust_rate: float = 0.0, t: float | None = None) -> None:
        self.thrust = float(thrust)
        self.thrust_rate = float(thrust_rate)
        self._f = 0.0
        self._t = t
        self._features: LineFeatures | None = None

    def update(self, state: StateInput, features: LineFeatures | FeaturesLost | None) -> ControllerOutput:
        if self._t is not None:
            dt = state.t - self._t
            if dt < 0.0:
                raise ValueError(f"time went backwards: {self._t} -> {state.t}")
            self.thrust += self.thrust_rate * dt + 0.5 * self._f * dt * dt
            self.thrust_rate += self._f * dt
        self._t = state.t
        if isinstance(features, LineFeatures):
            self._features = features
            if self.target.ramp_time > 0.0 and self.target.q_start_world is None:
                self.target = self.target.started(features.t, state.rotation @ q1(features.h))
        seen = self._features
        if seen is not None and state.t - seen.t <= self.feature_timeout and self.thrust > 1e-6:
            out = control_law(
                seen, state.rotation, state.velocity, state.omega,
                self.thrust, self.thrust_rate, self.gains, self.target, self.model,
            )  # fmt: skip
            self._f = out.f
            return replace(out, t=state.t)
        tau, self._f = self._hold(state)
        torque = torque_from_tau(tau, state.omega, self.model.inertia)
        return ControllerOutput(state.t, self.thrust, self.thrust_rate, self._f, tau, torque, "hold")

    def _hold(self, state: StateInput) -> tuple[np.ndarray, float]:
        """Level the airframe and bring T to the hover thrust (no yaw or position control)."""
        g_body = state.rotation.T @ E3  # world down, in the body
        tilt = cross(E3, g_body)  # small-angle tilt error: rotate body z back onto the world down
        tau = self.hold.attitude * tilt - self.hold.rate * state.omega
        tau[2] = -self.hold.rate * state.omega[2]
        hover = self.model.mass * self.model.gravity / max(float(g_body[2]), 0.5)
        k = self.hold.thrust
        f = -(k**2) * (self.thrust - hover) - 2.0 * k * self.thrust_rate
        return tau, f
