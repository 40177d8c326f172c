"""The runtime's one configuration: limits, margins, filter gains, estimator noise; and the operator's pins
(:class:`OperatorPins`: the plant's limits a model file must fit inside)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from plant.barrier import PROJECTION_ITERATIONS, CollisionBarrier
from plant.params import BARRIER_MARGIN, CONTROL_DT, JOINT_RATE_LIMIT, SAFE_DISTANCE

if TYPE_CHECKING:
    from runtime.policy import PolicyLike, TargetDomain

UNIFORM_5DEG_STD = math.radians(5.0) / math.sqrt(3.0)
"""Standard deviation of a uniform error on [-5°, +5°] (Section 4.4), rad: a / √3."""

_BARRIER = CollisionBarrier()


@dataclass(frozen=True)
class RuntimeConfig:
    """Settings of :class:`runtime.Controller`, :class:`runtime.StateEstimator` and
    :class:`runtime.SafetyFilter`. SI units; defaults follow the paper where it has a value."""

    # -- safety filter -------------------------------------------------------------------
    d_safe: float = SAFE_DISTANCE
    """Contact distance of two links, m (two link radii: the paper's minimum safety distance,
    Eq. 21). Its one meaning: the filter never sends a command whose predicted minimum link
    distance after the step crosses below it (and, already below it, never lets it decrease).
    The barrier itself aims higher, at ``d_safe + d_margin``."""
    d_margin: float = BARRIER_MARGIN
    """The barrier aims at ``d_safe + d_margin``, m: room for the estimation error and the
    curvature of ``d(φ)`` that the linear prediction leaves out."""
    barrier_gamma: float = _BARRIER.gamma
    """γ of the barrier constraint ``ḋ ≥ -γ (d - d_safe - d_margin)``, 1/s (capped at 1/dt)."""
    d_active: float = _BARRIER.d_active
    """Link pairs farther apart than this are not constrained, m."""
    rate_limit: float | None = None
    """Joint-rate limit, rad/s; ``None``: the policy's ``action_limit``. A value above the
    policy's limit is refused (the filter never widens what the policy was trained for)."""
    joint_margin: float = 0.0
    """Commands keep each joint this far inside its range at the end of the step, rad."""
    projection_iterations: int = PROJECTION_ITERATIONS
    """Dykstra iterations of the projection onto the rate box and the barrier half-spaces."""
    backoff_scales: tuple[float, ...] = (0.5, 0.25, 0.1)
    """If the projected command fails the exact one-step check, these fractions of it are
    tried in order before the filter stops the arm."""

    # -- the filter's use of the estimate's uncertainty ---------------------------------------
    uncertainty_kappa: float = 3.0
    """κ of the uncertainty margin ``u_k = κ √(G_kᵀ diag(P) G_k)`` of link pair k, m (``P``: the
    estimator's joint-angle variances, ``G_k = ∂d_k/∂φ``). The barrier aims at
    ``d_safe + max(d_margin, u_k)`` and the exact check keeps ``d_k - u_k ≥ d_safe``; 0: off."""
    caution_std_full: float = 0.06
    """Full speed while every joint's estimate has a standard deviation up to this, rad (3.4°:
    above the default first estimate's 2.9°)."""
    caution_std_stop: float = 0.2
    """The arm stops while some joint's standard deviation exceeds this, rad (11.5°); between the
    two the rate box shrinks linearly."""
    distrust_rejections: int = 3
    """While some joint's measurements were rejected by the gate this many times in a row, the rate
    box shrinks to ``distrust_speed`` of the limit."""
    distrust_speed: float = 0.1
    """The fraction of the rate limit left while the estimate is distrusted (0: stop)."""

    # -- state estimator ------------------------------------------------------------------
    measurement_noise_std: float = UNIFORM_5DEG_STD
    """Standard deviation of the joint-angle measurement error, rad (default: uniform ±5°)."""
    process_noise_std: float = 1.0e-3
    """Standard deviation of the per-step joint-angle error of the prediction ``φ + dt φ̇_cmd``
    (rate tracking of the joint servos), rad per step."""
    initial_std: float | None = None
    """Standard deviation of the first joint-angle estimate, rad; ``None``: the measurement's."""
    gate_sigma: float = 4.0
    """Innovation gate: a joint measurement farther than this many innovation standard
    deviations from the prediction is rejected as an outlier."""
    max_rejections: int = 8
    """After this many consecutive rejections of one joint the estimate of that joint is
    re-initialised from the measurement (the prediction, not the sensor, is then wrong)."""
    noise_adapt_steps: int = 50
    """The measurement noise ``σ_z`` of each joint follows the innovations it sees (covariance
    matching, a running mean over about this many steps); 0: ``σ_z`` stays as configured."""
    noise_adapt_clip: float = 3.0
    """An innovation enters the running mean clipped at this many innovation standard deviations
    (outliers raise ``σ_z`` by a bounded amount)."""
    min_measurement_std: float = 1.0e-3
    """The adapted ``σ_z`` never falls below this, rad."""
    camera_position_std: float = 0.005
    """Standard deviation of a hand camera's target position in the end-effector frame, m."""
    camera_direction_std: float = math.radians(0.2)
    """Standard deviation of its target pointing direction, rad."""
    camera_offset_prior_std: float = math.radians(5.0)
    """Prior standard deviation of the joint-angle offset (encoder bias) the camera corrects, rad."""
    camera_offset_process_std: float = 1.0e-5
    """Per-step random walk of that offset, rad."""
    camera_gate_sigma: float = 6.0
    """A camera measurement farther than this many standard deviations (Mahalanobis) is rejected."""
    attitude_offset: bool = False
    """Learn the joint-angle offset (encoder bias) from the base's measured attitude as well: the base turns
    as momentum conservation says the true joint motion turns it (Eq. 12), so a measured attitude that
    turns otherwise than the measured joints predict reveals their offset."""
    attitude_offset_prior_std: float = math.radians(1.0)
    """Prior standard deviation of the joint-angle offset where it is learnt from the attitude
    (:attr:`attitude_offset`; in place of :attr:`camera_offset_prior_std`), rad: a calibrated encoder's
    residual bias. The base's turn tells little of the wrist's offsets, and under ±5° joint noise a wide
    prior lets them wander by the noise the filtered joints still carry."""
    attitude_inertia_prior_std: float = 0.2
    """Prior standard deviation of the relative error of each of the base's principal moments of inertia,
    learnt with the offset where it is learnt from the attitude (:attr:`attitude_offset`; 0: the model's
    moments are taken as exact). The base's turn scales with its inertia, so a base whose moments are off
    the model's by a few percent turns otherwise than the model predicts too; learnt as an offset alone,
    that difference would drive the joints' offset away."""
    attitude_increment_std: float = 1.0e-5
    """The least standard deviation of the base's measured turn over one step, per axis, rad (attitude sensor
    noise and what the model of the base's rate leaves out). The update measures the turn's noise from its
    innovations (covariance matching over :attr:`noise_adapt_steps`, its first that many turns only
    measuring), so a star tracker noisier than this is not over-trusted; with :attr:`noise_adapt_steps` 0
    this is the noise."""
    attitude_gate_sigma: float = 6.0
    """A step whose measured turn is farther than this many standard deviations (Mahalanobis) from the
    predicted one is not used (a joint held at its stop, a push on the base)."""
    attitude_offset_limit: float = math.radians(2.0)
    """The largest offset the attitude may teach, rad (twice :attr:`attitude_offset_prior_std`): a run whose
    learnt offset passes it on any joint is refused the update for the rest of the run, its offset and moments
    set back to zero (:attr:`runtime.Estimate.attitude_refused`). A calibrated encoder is not that far off; an
    update that goes there is fitting a base its model does not describe (moments taken as exact on a base off
    them drove offsets 10-16° astray, and the safety filter, which trusts the estimate, let links touch).
    ``inf``: never refused."""
    com_gain_min: float = 0.01
    """Smallest gain of the running estimate of the conserved system CoM from measured base
    positions (the gain is 1/n for the n-th measurement until it reaches this value)."""

    # -- controller -----------------------------------------------------------------------
    check_target_domain: bool = True
    """Refuse a target outside the model's declared target domain."""
    control_dt: float | None = None
    """The control period of the system the runtime drives, s; if set, a policy whose ``dt``
    differs (by more than 1e-9 s) is refused when the controller is built."""

    def __post_init__(self) -> None:
        rules: dict[str, tuple[bool, str]] = {
            "d_safe": (self.d_safe > 0, "> 0"), "d_margin": (self.d_margin >= 0, ">= 0"),
            "barrier_gamma": (self.barrier_gamma > 0, "> 0"),
            "d_active": (self.d_active > self.d_safe + self.d_margin, "> d_safe + d_margin"),
            "rate_limit": (self.rate_limit is None or self.rate_limit > 0, "None or > 0"),
            "joint_margin": (self.joint_margin >= 0, ">= 0"),
            "projection_iterations": (self.projection_iterations >= 1, ">= 1"),
            "backoff_scales": (all(0 < s < 1 for s in self.backoff_scales), "each in (0, 1)"),
            "measurement_noise_std": (self.measurement_noise_std > 0, "> 0"),
            "process_noise_std": (self.process_noise_std > 0, "> 0"),
            "initial_std": (self.initial_std is None or self.initial_std > 0, "None or > 0"),
            "gate_sigma": (self.gate_sigma > 0, "> 0"), "max_rejections": (self.max_rejections >= 1, ">= 1"),
            "com_gain_min": (0 < self.com_gain_min <= 1, "in (0, 1]"),
            "uncertainty_kappa": (self.uncertainty_kappa >= 0, ">= 0"),
            "caution_std_full": (self.caution_std_full > 0, "> 0"),
            "caution_std_stop": (self.caution_std_stop > self.caution_std_full, "> caution_std_full"),
            "distrust_rejections": (self.distrust_rejections >= 1, ">= 1"),
            "distrust_speed": (0 <= self.distrust_speed <= 1, "in [0, 1]"),
            "noise_adapt_steps": (self.noise_adapt_steps >= 0, ">= 0"),
            "noise_adapt_clip": (self.noise_adapt_clip > 0, "> 0"),
            "min_measurement_std": (0 < self.min_measurement_std, "> 0"),
            "camera_position_std": (self.camera_position_std > 0, "> 0"),
            "camera_direction_std": (self.camera_direction_std > 0, "> 0"),
            "camera_offset_prior_std": (self.camera_offset_prior_std > 0, "> 0"),
            "camera_offset_process_std": (self.camera_offset_process_std >= 0, ">= 0"),
            "camera_gate_sigma": (self.camera_gate_sigma > 0, "> 0"),
            "attitude_offset_prior_std": (self.attitude_offset_prior_std > 0, "> 0"),
            "attitude_inertia_prior_std": (0 <= self.attitude_inertia_prior_std < 1, ">= 0 and < 1"),
            "attitude_increment_std": (self.attitude_increment_std > 0, "> 0"),
            "attitude_gate_sigma": (self.attitude_gate_sigma > 0, "> 0"),
            "attitude_offset_limit": (self.attitude_offset_limit > 0, "> 0"),
            "control_dt": (self.control_dt is None or self.control_dt > 0, "None or > 0"),
        }
        bad = [f"{name} = {getattr(self, name)!r} (must be {rule})" for name, (ok, rule) in rules.items() if not ok]
        if bad:
            raise ValueError(f"RuntimeConfig: {'; '.join(bad)}")


# -- operator pins ---------------------------------------------------------------------------
_FIT_EPS = 1e-9
"""Slack of the fit checks (m, rad, rad/s, s), so that a model exactly at a pin fits."""


@dataclass(frozen=True)
class OperatorPins:
    """What the operator of the plant fixes, whatever a model file declares (the service's
    ``FFSM_JOINT_RATE_LIMIT``, ``FFSM_CONTROL_DT``, ``FFSM_TARGET_DOMAIN``, ``FFSM_MODEL_SHA256``).

    A model must fit inside them (:meth:`mismatches`); :meth:`runtime_config` then makes the safety
    filter's rate box the smaller of the plant's and the model's joint-rate limits and refuses a
    policy of another control period when the controller is built."""

    joint_rate_limit: float = JOINT_RATE_LIMIT
    """The plant's joint-rate limit, rad/s: a model whose ``action_limit`` exceeds it is refused."""
    control_dt: float = CONTROL_DT
    """The plant's control period, s: a model whose ``dt`` differs (by more than 1e-9 s) is refused."""
    target_domain: str | None = None
    """The targets the operator allows, as the JSON of a :class:`runtime.TargetDomain`; a model whose
    declared domain is not inside it is refused. ``None``: the model's own domain is the limit."""
    model_sha256: str | None = None
    """The sha256 (64 hex digits) the served model file must have; ``None``: any."""

    def __post_init__(self) -> None:
        bad = []
        if not (math.isfinite(self.joint_rate_limit) and self.joint_rate_limit > 0):
            bad.append(f"joint_rate_limit = {self.joint_rate_limit!r} (must be finite and > 0)")
        if not (math.isfinite(self.control_dt) and self.control_dt > 0):
            bad.append(f"control_dt = {self.control_dt!r} (must be finite and > 0)")
        if self.model_sha256 is not None and not is_sha256(self.model_sha256):
            bad.append(f"model_sha256 = {self.model_sha256!r} (must be 64 hex digits)")
        if bad:
            raise ValueError(f"OperatorPins: {'; '.join(bad)}")
        if self.target_domain is not None:
            self.allowed_domain()  # ValueError naming what is wrong with the JSON

    def allowed_domain(self) -> TargetDomain | None:
        """The parsed :attr:`target_domain` (``None`` when unset)."""
        from runtime.policy import TargetDomain

        return None if self.target_domain is None else TargetDomain.from_json(self.target_domain)

    def mismatches(self, policy: PolicyLike) -> list[str]:
        """Each way ``policy`` does not fit inside the pins, one clause naming the pin (empty: it fits)."""
        out = []
        if self.model_sha256 is not None and str(policy.model_id).lower() != self.model_sha256.lower():
            out.append(f"model_sha256: the model's sha256 is {policy.model_id}, the operator expects "
                       f"{self.model_sha256.lower()}")
        limit = float(policy.action_limit)
        if not limit <= self.joint_rate_limit + _FIT_EPS:
            out.append(f"joint_rate_limit: the model's action_limit {limit:g} rad/s exceeds the plant's joint-rate "
                       f"limit {self.joint_rate_limit:g} rad/s")
        if abs(float(policy.dt) - self.control_dt) > _FIT_EPS:
            out.append(f"control_dt: the model's dt is {float(policy.dt):g} s, the plant runs at {self.control_dt:g} s")
        allowed = self.allowed_domain()
        if allowed is not None:
            why = domain_outside(policy.target_domain, allowed)
            if why:
                out.append(f"target_domain: the model's target domain {json.dumps(policy.target_domain.to_json())} "
                           f"is not inside the allowed {json.dumps(allowed.to_json())} ({why})")
        return out

    def runtime_config(self, policy: PolicyLike, base: RuntimeConfig = RuntimeConfig()) -> RuntimeConfig:
        """``base`` with the rate box at the smallest of the plant's limit, the model's ``action_limit``
        and ``base.rate_limit``, and ``control_dt`` pinned to the plant's period."""
        limits = [self.joint_rate_limit, float(policy.action_limit)]
        if base.rate_limit is not None:
            limits.append(base.rate_limit)
        return replace(base, rate_limit=min(limits), control_dt=self.control_dt)


def is_sha256(value: str) -> bool:
    """64 hex digits (either case)."""
    return len(value) == 64 and all(c in "0123456789abcdefABCDEF" for c in value)


def _positions(domain: TargetDomain) -> tuple[str, np.ndarray, np.ndarray | float]:
    """The target points of ``domain``: ``("ball", centre, radius)``, ``("box", low, high)`` or ``("all", …)``."""
    from runtime.policy import BoxTarget, SingleTarget

    if isinstance(domain, SingleTarget):
        return "ball", np.asarray(domain.position, float), float(domain.position_tolerance)
    if isinstance(domain, BoxTarget):
        return "box", np.asarray(domain.position_low, float), np.asarray(domain.position_high, float)
    return "all", np.zeros(3), math.inf


def _directions(domain: TargetDomain) -> tuple[np.ndarray, float]:
    """The pointing directions of ``domain`` as a cone: ``(unit axis, half-angle rad)`` (π: every direction)."""
    from runtime.policy import BoxTarget, SingleTarget

    if isinstance(domain, SingleTarget | BoxTarget):
        axis = np.asarray(domain.direction, float)
        half = domain.angle_tolerance if isinstance(domain, SingleTarget) else domain.max_angle
        return axis / np.linalg.norm(axis), float(half)
    return np.array([1.0, 0.0, 0.0]), math.pi


def domain_outside(inner: TargetDomain, outer: TargetDomain) -> str:
    """Why some target of ``inner`` lies outside ``outer`` (``""``: every one is inside); exact for the
    kinds ``single`` (a ball of its position tolerance, a cone of its angle tolerance), ``box`` and ``any``."""
    kind_in, a_in, b_in = _positions(inner)
    kind_out, a_out, b_out = _positions(outer)
    position = ""
    if kind_out == "all":
        pass
    elif kind_in == "all":
        position = "it allows any target position"
    elif kind_out == "box":
        lo, hi = (a_in - b_in, a_in + b_in) if kind_in == "ball" else (a_in, b_in)
        if np.any(lo < np.asarray(a_out) - _FIT_EPS) or np.any(hi > np.asarray(b_out) + _FIT_EPS):
            position = "its target positions reach outside the allowed box"
    else:  # outer ball: the farthest point of a ball is centre + radius, of a box a corner
        centre, radius = np.asarray(a_out), float(b_out)  # type: ignore[arg-type]
        if kind_in == "ball":
            far = float(np.linalg.norm(a_in - centre)) + float(b_in)  # type: ignore[arg-type]
        else:
            corners = np.array(np.meshgrid(*zip(a_in, b_in, strict=True))).reshape(3, -1).T  # type: ignore[arg-type]
            far = float(np.max(np.linalg.norm(corners - centre, axis=1)))
        if far > radius + _FIT_EPS:
            position = f"its target positions reach {far:.4g} m from the allowed position (tolerance {radius:g} m)"
    axis_in, half_in = _directions(inner)
    axis_out, half_out = _directions(outer)
    direction = ""
    if half_out < math.pi:
        spread = math.acos(float(np.clip(axis_in @ axis_out, -1.0, 1.0))) + half_in
        if spread > half_out + _FIT_EPS:
            direction = (f"its target directions reach {spread:.4g} rad from the allowed direction "
                         f"(allowed {half_out:g} rad)")
    return "; ".join(s for s in (position, direction) if s)
