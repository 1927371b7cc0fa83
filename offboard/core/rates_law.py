"""The rates-level IBVS law: the backstepping of Section III stopped where body rates and thrust enter.

When the vehicle takes body rates and a collective thrust (SET_ATTITUDE_TARGET), the force ``F`` of (5)
has the world-frame rate ``D(F) = -dT/dt bold_F - T Omega x bold_F`` (docs/paper-notes.md, note 3), which
``(dT/dt, Omega_1, Omega_2)`` assign directly. The law is then the delta3 step of the paper's design:
the virtual assignments of ``D(F) x U`` and ``U^T D(F)`` that the paper's delta4 and eta4 track
(between (29) and (30)) are realised exactly, solved for ``(dT/dt, pi_F Omega)``, and ``F^T Omega`` serves
the yaw task at its first stage ((53) with ``sigma2 = 0``). Derivation, Lyapunov function, inner-loop
margin and the gains: docs/paper-notes.md, note 12.

Integral action (note 12, "Integral action"): the image error across the lines (height and lateral) and the
forward speed error, integrated, bias ``delta1`` and ``eta2`` so that a constant force the model does not know
(hover-throttle error, drag, an attitude-estimate bias, wind) leaves no steady offset; off with the gains
``ki_image = ki_speed = 0`` (the paper's scenarios).

Pure: :func:`rates_law` is a function of the features, the state estimate ``(R, V, Omega)``, the thrust ``T``
the law integrates (a first-order dynamic extension ``dT/dt = thrust_rate``) and the integral state;
:class:`RatesController` owns ``T`` and the integral state for sampled use. Both return the one
:class:`offboard.core.control.ControllerOutput`, with the body rates in its ``rates``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from offboard.core.config import ConfigError, Fields
from offboard.core.control import (
    E3,
    THRUST_AXIS,
    YAW_REFERENCE,
    ControllerOutput,
    ControlTarget,
    HoldGains,
    ModelParams,
    StateInput,
    Y,
    indefinite_end,
    thrust_force,
    thrust_vector_errors,
)
from offboard.core.features import FeaturesLost, LineFeatures, delta1, q1
from offboard.core.geometry import cross
from offboard.core.scenario import Scenario

# -- gains and the Lyapunov condition ---------------------------------------------------------------


@dataclass(frozen=True)
class RatesGains:
    """The ``[rates_gains]`` table: the gains of (24), (27), (30) and (53) for the rates-level law."""

    k1: float  # kg m/s, (24)
    k2: float  # 1/m, (27)
    k3: float  # kg/s, (30)
    l2: float  # 1/s, (27)
    l3: float  # 1/s, (30)
    c1: float  # 1/s, (53)
    lambda_min: float  # 1/m, (17): the region the Lyapunov condition is checked on
    lambda_max: float  # 1/m, (17)
    ki_image: float = 0.0  # 1/s: integral action on the image error delta1 (note 12); 0 = off
    ki_speed: float = 0.0  # 1/s: integral action on the forward speed error eta2 (note 12); 0 = off
    integral_force_max: float = 0.0  # N: anti-windup, the largest force bias the integrals may stand for
    integral_band: float = 0.0  # anti-windup: the integrals run only while |delta1| <= this (conditional integration)

    @classmethod
    def from_fields(cls, f: Fields, mass: float) -> RatesGains:
        """The ``[rates_gains]`` table; ``mass`` (kg, the vehicle's) sets the integral action's stability bound."""
        values = {name: f.float(name, gt=0.0) for name in ("k1", "k2", "k3", "l2", "l3", "c1")}
        lam_min = f.float("lambda_min", gt=0.0)
        lam_max = f.float("lambda_max", gt=lam_min)
        ki_image = f.float("ki_image", 0.0, ge=0.0)
        ki_speed = f.float("ki_speed", 0.0, ge=0.0)
        force_max = f.float("integral_force_max", 0.0, ge=0.0)
        band = f.float("integral_band", 0.0, ge=0.0)
        for name, value in (("integral_force_max", force_max), ("integral_band", band)):
            if (ki_image > 0.0 or ki_speed > 0.0) and value <= 0.0:
                raise f.error(name, value, "must be > 0 when ki_image or ki_speed is on (anti-windup)")
        gains = cls(**values, lambda_min=lam_min, lambda_max=lam_max, ki_image=ki_image, ki_speed=ki_speed,
                    integral_force_max=force_max, integral_band=band)
        bound = image_integral_bound(gains, lam_max, mass)
        if ki_image >= bound:
            raise f.error("ki_image", ki_image, f"must be < {bound:.4g} 1/s: the linearised image channel at "
                          f"lambda_max = {lam_max} is unstable beyond it (docs/paper-notes.md note 12)")
        if ki_speed >= gains.l2 + gains.l3:
            raise f.error("ki_speed", ki_speed, f"must be < l2 + l3 = {gains.l2 + gains.l3:g} 1/s: the linearised "
                          "forward channel is unstable beyond it (docs/paper-notes.md note 12)")
        f.done()
        problem = rates_lyapunov_violation(gains)
        if problem:
            raise f.section_error(problem)
        return gains

    @property
    def integrating(self) -> bool:
        return self.ki_image > 0.0 or self.ki_speed > 0.0

    @property
    def force_rate_gain(self) -> float:
        """``k1^2 k2 (k1 k2 + k3) / m^2`` times ``m^2``: the paper's assignment of ``D(F) x U``, (30)."""
        return self.k1**2 * self.k2 * (self.k1 * self.k2 + self.k3)


def rates_gains(sc: Scenario) -> RatesGains:
    """The scenario's ``[rates_gains]`` table, validated (errors name the file and field)."""
    if "rates_gains" not in sc.raw:
        raise ConfigError(f"{sc.path}: missing section rates_gains (the rates-level law's gains)")
    return RatesGains.from_fields(Fields(sc.raw["rates_gains"], "rates_gains", f"{sc.path}: "), sc.vehicle.mass)


def sigma3_block(gains: RatesGains, lam: float) -> np.ndarray:
    """The 3x3 block of Sigma_3 for one eigenvalue ``lam`` of Q (note 12): ``-m dL3/dt = X'Sigma_3 X``
    with ``X = (delta1, delta2, delta3, eta2, eta3)`` when the rates are realised."""
    k1, k2, k3 = gains.k1, gains.k2, gains.k3
    s13 = -k1 * lam / 2.0
    return np.array([[k1 * lam, 0.0, s13], [0.0, k1 * (k2 - lam), s13], [s13, s13, k3]])


def sigma3_matrix(gains: RatesGains, Q: np.ndarray, mass: float) -> np.ndarray:
    """The full 11x11 Sigma_3 for ``X = (delta1, delta2, delta3, eta2, eta3)`` (note 12)."""
    k1, k2, k3 = gains.k1, gains.k2, gains.k3
    eye, zero = np.eye(3), np.zeros((3, 3))
    s13 = -k1 * Q / 2.0
    s = np.zeros((11, 11))
    s[:9, :9] = np.block([[k1 * Q, zero, s13], [zero, k1 * (k2 * eye - Q), s13], [s13, s13, k3 * eye]])
    s[9:, 9:] = np.diag([mass * gains.l2, mass * gains.l3])
    return s


def rates_lyapunov_violation(gains: RatesGains) -> str | None:
    """Why Sigma_3 fails to be positive definite on ``lambda_min <= lambda(Q) <= lambda_max``, or None.

    The block is affine in ``lam``, so checking both ends is exact (the argument of note 5).
    """
    if gains.k2 <= gains.lambda_max:
        return f"k2 = {gains.k2} must exceed lambda_max = {gains.lambda_max} (27)"
    bad = indefinite_end(lambda lam: sigma3_block(gains, lam), gains.lambda_min, gains.lambda_max)
    if bad is None:
        return None
    lam, eig = bad
    return (
        f"Sigma_3 is not positive definite at lambda(Q) = {lam}: smallest eigenvalue {eig:.4g} with "
        f"k1={gains.k1}, k2={gains.k2}, k3={gains.k3} (raise k3 or lower k1, docs/paper-notes.md note 12)"
    )


def rate_loop_margin(gains: RatesGains, lam: float, mass: float) -> float:
    """The largest time constant ``tau_r`` of a first-order rate loop for which the law, linearised about
    steady flight, stays stable in the channel whose eigenvalue of Q is ``lam`` (note 12, Routh on
    ``tau_r s^4 + s^3 + a s^2 + b s + c``): ``tau_r < (m / k2) (1 / k1 - lam / (k1 k2 + k3))``."""
    return (mass / gains.k2) * (1.0 / gains.k1 - lam / (gains.k1 * gains.k2 + gains.k3))


def image_channel_polynomial(gains: RatesGains, lam: float, mass: float, tau_r: float) -> np.ndarray:
    """The characteristic polynomial (highest power first) of a lateral or height channel with integral action,
    linearised about steady flight at the goal behind a first-order rate loop ``tau_r`` (note 12):
    ``tau_r s^5 + s^4 + a s^3 + b s^2 + c s + c ki_image`` (the height channel, actuated through dT/dt, has
    ``tau_r = 0``). Without integral action its lowest root is 0 and the rest is note 12's quartic."""
    a, b, c = _channel_coefficients(gains, lam, mass)
    return np.array([tau_r, 1.0, a, b, c, c * gains.ki_image])


def forward_channel_polynomial(gains: RatesGains, tau_r: float) -> np.ndarray:
    """The forward channel's with integral action (note 12):
    ``tau_r s^4 + s^3 + (l2 + l3) s^2 + l2 (l2 + l3) s + l2 (l2 + l3) ki_speed``."""
    l2, l3 = gains.l2, gains.l3
    return np.array([tau_r, 1.0, l2 + l3, l2 * (l2 + l3), l2 * (l2 + l3) * gains.ki_speed])


def image_integral_bound(gains: RatesGains, lam: float, mass: float) -> float:
    """The largest ``ki_image`` for which the image channel of eigenvalue ``lam`` is stable with an ideal rate
    loop (Routh on ``s^4 + a s^3 + b s^2 + c s + c ki``): ``ki < (a b - c) / a^2`` (note 12)."""
    a, b, c = _channel_coefficients(gains, lam, mass)
    return (a * b - c) / a**2


def _channel_coefficients(gains: RatesGains, lam: float, mass: float) -> tuple[float, float, float]:
    """``a = (k1 k2 + k3)/m, b = k1 k2 (k1 k2 + k3)/m^2, c = lam k1^2 k2 (k1 k2 + k3)/m^3`` (note 12)."""
    k1, k2, k3, m = gains.k1, gains.k2, gains.k3, mass
    return (k1 * k2 + k3) / m, k1 * k2 * (k1 * k2 + k3) / m**2, lam * gains.force_rate_gain / m**3


# -- the law ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RatesIntegral:
    """The integral action's state (note 12): ``image`` biases delta1 (world frame, delta1's units: q* and the
    lines are fixed in the world), ``speed`` biases eta2 (kg m/s). Zero: the paper's law."""

    image: np.ndarray = field(default_factory=lambda: np.zeros(3))
    speed: float = 0.0

    def clipped(self, gains: RatesGains, mass: float) -> RatesIntegral:
        """Anti-windup: each part limited to what a force bias of ``integral_force_max`` N stands for
        (``delta1`` of ``m/(k1^2 k2) |F x U|``, ``eta2`` of ``|F^T U| / l2``, from (28), (29))."""
        image_max = gains.integral_force_max * mass / (gains.k1**2 * gains.k2)
        n = float(np.linalg.norm(self.image))
        image = self.image * (image_max / n) if n > image_max else self.image
        speed_max = gains.integral_force_max / gains.l2
        return RatesIntegral(image, min(max(self.speed, -speed_max), speed_max))


NO_INTEGRAL = RatesIntegral()
NAN3 = np.full(3, np.nan)  # the rates law demands no angular acceleration or torque: ControllerOutput's tau, torque


@dataclass(frozen=True)
class RatesErrors:
    """The errors of the rates-level design: (11), (24), (28) and (18), (29). ``delta1`` is the measured image
    error; with integral action the others carry the integrals (note 12)."""

    delta1: np.ndarray
    delta2: np.ndarray
    delta3: np.ndarray
    eta2: float
    eta3: float

    @property
    def lyapunov(self) -> float:
        """``L3 = S_{1,2} + S_3``, (25) and (32) (note 12)."""
        d = (self.delta1, self.delta2, self.delta3)
        return 0.5 * (sum(float(x @ x) for x in d) + self.eta2**2 + self.eta3**2)

    def stacked(self) -> np.ndarray:
        """``X = (delta1, delta2, delta3, eta2, eta3)``."""
        return np.concatenate((self.delta1, self.delta2, self.delta3, [self.eta2, self.eta3]))


def rates_errors(
    d1: np.ndarray,
    U: np.ndarray,
    rotation: np.ndarray,
    velocity: np.ndarray,
    thrust: float,
    gains: RatesGains,
    target: ControlTarget,
    p: ModelParams,
    integral: RatesIntegral = NO_INTEGRAL,
) -> RatesErrors:
    """(24), (28), (18), (29) behind the image error ``delta1`` (11), from ``(R, V, T)``, with the rates
    design's gains (``control.thrust_vector_errors``, the torque design's first stages); the integral action
    adds ``R^T integral.image`` to delta1 in (24) and ``integral.speed`` to eta2 in (18), (29) (note 12)."""
    biased = d1 + rotation.T @ integral.image
    delta2, delta3, eta2, eta3 = thrust_vector_errors(biased, U, rotation, velocity, thrust, gains.k1, gains.k2,
                                                      gains.l2, target, p)
    return RatesErrors(d1, delta2, delta3, eta2 + integral.speed, eta3 + integral.speed)


def force_rate_demand(e: RatesErrors, U: np.ndarray, gains: RatesGains, mass: float) -> np.ndarray:
    """The stabilising function of the delta3 step: ``D(F)^v``, the world-frame rate of F (in the body)
    with ``D(F) x U = -k1^2 k2 (k1 k2 + k3) / m^2 delta3`` and ``U^T D(F) = -l2 (l2 + l3) eta3``
    (the virtual assignments before (30), note 4's l2 factor; note 12). delta3 is orthogonal to U, so
    ``a = U (U^T a) + U x (a x U)`` gives it in one line."""
    across = -(gains.force_rate_gain / mass**2) * cross(U, e.delta3)
    return across - gains.l2 * (gains.l2 + gains.l3) * e.eta3 * U


@dataclass(frozen=True)
class RatesTerms:
    """The law's intermediate terms at one evaluation (records, figures and tests read them; ``primary`` is
    named as the torque law's ``LawTerms.primary``, whose ``delta1`` and ``lyapunov`` the records read)."""

    primary: RatesErrors
    sigma1: np.ndarray  # the yaw task's error (48)
    force_rate: np.ndarray  # D(F)^v, body, N/s (note 12)
    integral: RatesIntegral  # the integral action's state it ran with


def rates_law(
    features: LineFeatures,
    rotation: np.ndarray,
    velocity: np.ndarray,
    thrust: float,
    gains: RatesGains,
    target: ControlTarget,
    p: ModelParams,
    integral: RatesIntegral = NO_INTEGRAL,
) -> ControllerOutput:
    """Body rates (``ControllerOutput.rates``) and thrust rate for the current measurements, and the thrust ``T``
    (note 12); ``tau`` and ``torque`` are nan (the law demands none).

    ``D(F) = -dT/dt F - T Omega x F`` (note 3) is solved for the demand ``D(F)^v``: along the thrust
    axis ``dT/dt = -F^T D(F)^v``, across it ``pi_F Omega = -F x D(F)^v / T``; the yaw rate is the yaw
    task's virtual input, ``F^T Omega = -c1 Y^T sigma1`` ((53) with ``sigma2 = 0``). The measured
    body rate is not an input: the rates are the law's output.
    """
    if thrust <= 1e-6:
        raise ValueError(f"thrust T = {thrust} <= 0: the rates-level law needs T > 0 (note 12)")
    F, U = THRUST_AXIS, features.U
    q_star_body = rotation.T @ target.goal(features.t)  # q* is fixed in the world (Section II)
    d1 = delta1(q_star_body, features.h)  # (10)-(11)
    e = rates_errors(d1, U, rotation, velocity, thrust, gains, target, p, integral)
    demand = force_rate_demand(e, U, gains, p.mass)
    thrust_rate = -float(F @ demand)  # F^T D(F) = -dT/dt (note 3)
    sigma1 = U - YAW_REFERENCE  # (48), q2^0 ~ U
    yaw_rate = -gains.c1 * float(Y @ sigma1)  # (53) with sigma2 = 0
    rates = -cross(F, demand) / thrust + yaw_rate * F  # F x D(F) = -T pi_F Omega (note 3)
    terms = RatesTerms(e, sigma1, demand, integral)
    return ControllerOutput(features.t, thrust, thrust_rate, 0.0, NAN3, NAN3, "servo", terms, rates)


def handover_integral(
    U: np.ndarray, rotation: np.ndarray, thrust: float, gains: RatesGains, p: ModelParams
) -> RatesIntegral:
    """The integral state that puts the law at rest at the hand-over from the take-off hold (note 12): in steady
    hover the model force ``F`` of (5) at the thrust flown is the opposite of the force bias the hold has taken up
    (a hover-throttle error, a tilt the estimate does not see), so ``R^T image = m/(k1^2 k2) F x U`` and
    ``speed = -F^T U / l2`` cancel it in delta3 and eta3 ((28), (29)); clipped like the integrals."""
    force = thrust_force(thrust, rotation, p)  # (5)
    image = rotation @ ((p.mass / (gains.k1**2 * gains.k2)) * cross(force, U))
    return RatesIntegral(image, -float(force @ U) / gains.l2).clipped(gains, p.mass)


# -- sampled controller --------------------------------------------------------------------------


@dataclass
class RatesController:
    """Sampled use of :func:`rates_law`: owns the thrust ``T``, its extension ``dT/dt = thrust_rate`` and the
    integral state.

    ``update`` integrates ``T`` and the integrals exactly under the previous rates from the previous time stamp
    to this one, then evaluates the law. Anti-windup: the integrals run only while ``|delta1| <=
    integral_band`` (not while the vehicle is still far from the goal image) and are clipped to
    ``integral_force_max``. After :meth:`reset` with
    integral action on, the first evaluation starts the integrals at :func:`handover_integral`. Features older
    than ``feature_timeout``, or none yet, switch to a level hover (body rates that level the airframe, T brought
    to the hover thrust; the integrals frozen) until they return.
    """

    gains: RatesGains
    target: ControlTarget
    model: ModelParams
    feature_timeout: float = 0.5
    hold: HoldGains = field(default_factory=HoldGains)

    def __post_init__(self) -> None:
        self.reset(self.model.mass * self.model.gravity)

    def reset(self, thrust: float, t: float | None = None) -> None:
        self.thrust = float(thrust)
        self._thrust_rate = 0.0
        self.integral = NO_INTEGRAL
        self._integral_rate = NO_INTEGRAL
        self._handover = self.gains.integrating
        self._t = t
        self._features: LineFeatures | None = None

    def update(self, state: StateInput, features: LineFeatures | FeaturesLost | None) -> ControllerOutput:
        if self._t is not None:
            dt = state.t - self._t
            if dt < 0.0:
                raise ValueError(f"time went backwards: {self._t} -> {state.t}")
            self.thrust += self._thrust_rate * dt
            if self.gains.integrating:
                rate = self._integral_rate
                moved = RatesIntegral(self.integral.image + rate.image * dt, self.integral.speed + rate.speed * dt)
                self.integral = moved.clipped(self.gains, self.model.mass)
        self._t = state.t
        if isinstance(features, LineFeatures):
            self._features = features
            if self.target.ramp_time > 0.0 and self.target.q_start_world is None:
                self.target = self.target.started(features.t, state.rotation @ q1(features.h))
        seen = self._features
        if seen is not None and state.t - seen.t <= self.feature_timeout and self.thrust > 1e-6:
            if self._handover:
                self._handover = False
                self.integral = handover_integral(seen.U, state.rotation, self.thrust, self.gains, self.model)
            out = rates_law(seen, state.rotation, state.velocity, self.thrust, self.gains, self.target, self.model,
                            self.integral)  # fmt: skip
            self._thrust_rate = out.thrust_rate
            if self.gains.integrating:
                assert isinstance(out.law, RatesTerms)
                e = out.law.primary
                near = float(np.linalg.norm(e.delta1)) <= self.gains.integral_band
                image_rate = self.gains.ki_image * (state.rotation @ e.delta1)
                speed_rate = self.gains.ki_speed * (e.eta2 - self.integral.speed)
                self._integral_rate = RatesIntegral(image_rate, speed_rate) if near else NO_INTEGRAL
            return replace(out, t=state.t)
        rates, self._thrust_rate = self._hold(state)
        self._integral_rate = NO_INTEGRAL
        return ControllerOutput(state.t, self.thrust, self._thrust_rate, 0.0, NAN3, NAN3, "hold", rates=rates)

    def _hold(self, state: StateInput) -> tuple[np.ndarray, float]:
        """Level the airframe by its rates and bring T to the hover thrust (no yaw or position control)."""
        g_body = state.rotation.T @ E3  # world down, in the body
        rates = (self.hold.attitude / self.hold.rate) * cross(E3, g_body)  # small-angle tilt error
        hover = self.model.mass * self.model.gravity / max(float(g_body[2]), 0.5)
        return rates, -self.hold.thrust * (self.thrust - hover)
