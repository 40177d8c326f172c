"""Classical controllers on the plant's kinematics (NumPy, batched).

* :func:`dls_rates`: resolved-motion-rate control with the generalized Jacobian
  (Umetani & Yoshida) on the 5-D task — tip position and pointing, roll about the
  pointing axis free — by damped least squares, rates scaled into the limit.

* :func:`dls_limits_rates`: the same task by a DLS that respects the joint range and the
  self-collision barrier (joint weights, null-space motion away from the limits and close link
  pairs, then the projection of :class:`plant.barrier.SafeRates`): the training teacher
  ``dls-limits`` and ``ffsm validate --controller dls-limits``.

* :func:`candidate_settings`: the nine settings of :func:`dls_limits_rates` that
  ``dls-lookahead`` chooses among and a choosing policy weighs (the observation's
  ``candidate_rates`` block).

The self-collision barrier and its projection live in :mod:`plant.barrier`.
:func:`dls_rates` and :func:`dls_limits_rates` run the compiled kernels of :mod:`plant.kernels` (the
6×6 damped systems solved by Cholesky); :func:`dls_rates_reference` and
:func:`dls_limits_rates_reference` are the NumPy references the tests hold them to.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from plant import kernels
from plant.barrier import PROJECTION_ITERATIONS, BarrierHalfSpaces, CollisionBarrier, SafeRates
from plant.collision import pair_distance_gradients_reference
from plant.dynamics import Kinematics
from plant.kinematics import check_array, cross
from plant.params import DEFAULT_PARAMS, JOINT_RATE_LIMIT, N_JOINTS, RobotParams


@dataclass(frozen=True)
class DLSConfig:
    """Gains of the damped-least-squares controller."""

    position_gain: float = 1.0
    """Desired tip velocity per metre of position error, 1/s."""
    pointing_gain: float = 1.0
    """Desired angular rate per radian of pointing error, 1/s."""
    damping: float = 0.05
    """Damping λ of ``J^T (J J^T + λ² E)^{-1}``."""
    qdot_max: float = JOINT_RATE_LIMIT
    """Rates are scaled down uniformly so that none exceeds this, rad/s."""


def dls_rates(
    kin: Kinematics, target_position: np.ndarray, target_direction: np.ndarray, config: DLSConfig = DLSConfig()
) -> np.ndarray:
    """Joint rates ``(..., 7)`` toward the target with the generalized Jacobian ``J_gen_E__I`` (compiled)."""
    batch = kin.ee_position.shape[:-1]

    def rows(x: np.ndarray, tail: tuple[int, ...]) -> np.ndarray:
        return kernels.rows(x, batch, tail)

    out = kernels.dls_rates(rows(kin.ee_position, (3,)), rows(kin.ee_direction, (3,)),
                            rows(kin.J_gen_E__I, (6, 7)), rows(target_position, (3,)), rows(target_direction, (3,)),
                            float(config.position_gain), float(config.pointing_gain), float(config.damping),
                            float(config.qdot_max))
    return out.reshape(batch + (7,))


def dls_rates_reference(
    kin: Kinematics, target_position: np.ndarray, target_direction: np.ndarray, config: DLSConfig = DLSConfig()
) -> np.ndarray:
    """NumPy reference of :func:`dls_rates`."""
    n_e = kin.ee_direction
    n_t = target_direction / np.linalg.norm(target_direction, axis=-1, keepdims=True)
    e_p = target_position - kin.ee_position
    e_w = cross(n_e, n_t)  # rotation axis × sin(a_et): turns n_e toward n_t
    # Roll about n_e is free: keep only the angular rows orthogonal to n_e.
    P = np.eye(3) - n_e[..., :, None] * n_e[..., None, :]
    J = np.concatenate((kin.J_gen_E__I[..., :3, :], P @ kin.J_gen_E__I[..., 3:, :]), axis=-2)
    x = np.concatenate((config.position_gain * e_p, config.pointing_gain * e_w), axis=-1)
    JJt = J @ np.swapaxes(J, -1, -2) + (config.damping**2) * np.eye(6)
    qd = np.einsum("...ji,...j->...i", J, np.linalg.solve(JJt, x[..., None])[..., 0])
    peak = np.max(np.abs(qd), axis=-1, keepdims=True)
    return qd * np.minimum(1.0, config.qdot_max / np.maximum(peak, 1e-12))


@dataclass(frozen=True)
class LimitsConfig:
    """Settings of :func:`dls_limits_rates`, the DLS that respects the joint range and the barrier."""

    dls: DLSConfig = DLSConfig()
    """Gains, damping and rate limit of the task's DLS."""
    barrier: CollisionBarrier = CollisionBarrier()
    """The self-collision barrier (the runtime safety filter's by default)."""
    joint_margin: float = 0.02
    """The command keeps every joint this far inside its range, rad (the joint-range box)."""
    limit_zone: float = 0.6
    """Within this of a joint limit the joint is weighted down and pushed back, rad."""
    min_weight: float = 0.3
    """Weight of a joint at its limit moving toward it (1 far from the limits)."""
    limit_gain: float = 0.1
    """Null-space rate away from a joint limit, at the limit, rad/s (linear to 0 at ``limit_zone``)."""
    barrier_gain: float = 0.1
    """Null-space rate away from a close link pair at ``d_target``, rad/s (linear to 0 at ``d_active``)."""

    @classmethod
    def at(cls, qdot_max: float, dt: float) -> LimitsConfig:
        """The default settings for a plant of rate limit ``qdot_max`` rad/s and control step ``dt`` s: the
        DLS scaled into that limit, the barrier of that step (what ``dls-limits`` and ``dls-plan`` run with
        in every closed loop, the service's ``dls-plan`` sessions included)."""
        return cls(dls=DLSConfig(qdot_max=qdot_max), barrier=CollisionBarrier(dt=dt))

    def __post_init__(self) -> None:
        rules = {
            "joint_margin": (self.joint_margin >= 0, ">= 0"), "limit_zone": (self.limit_zone > 0, "> 0"),
            "min_weight": (0 < self.min_weight <= 1, "in (0, 1]"), "limit_gain": (self.limit_gain >= 0, ">= 0"),
            "barrier_gain": (self.barrier_gain >= 0, ">= 0"),
        }
        bad = [f"{name} = {getattr(self, name)!r} (must be {rule})" for name, (ok, rule) in rules.items() if not ok]
        if bad:
            raise ValueError(f"LimitsConfig: {'; '.join(bad)}")


LOOKAHEAD_STEPS = 600
"""Steps ``dls-lookahead`` rolls each of :func:`candidate_settings` out for (18 s at the paper's 30 ms),
and the look-ahead of a choosing policy's labels unless its run sets another."""

LONG_LOOKAHEAD_STEPS = 1500
"""Steps ``dls-lookahead-long`` rolls each setting out for (45 s): it scores by their steps to success
the starts that :data:`LOOKAHEAD_STEPS` can only score by their closeness at its horizon."""

LOOKAHEAD_HORIZONS = {"dls-lookahead": LOOKAHEAD_STEPS, "dls-lookahead-long": LONG_LOOKAHEAD_STEPS}
"""The look-ahead controllers by name, with the steps each rolls its settings out for."""

CLASSICAL_CONTROLLERS = ("gjm-dls", "dls-limits", "dls-barrier", *LOOKAHEAD_HORIZONS, "dls-plan")
"""The classical rate controllers by name: what ``ffsm evaluate --controller`` runs raw and ``ffsm validate
--controller`` runs behind the runtime (``validation.pipeline.make_rate_policy`` builds each; the one list
both commands take)."""


def candidate_settings(config: LimitsConfig = LimitsConfig()) -> tuple[LimitsConfig, ...]:
    """Nine settings of :func:`dls_limits_rates`: ``config`` itself first, then its pointing gain
    × 0.3, 0.5, 2 and 3, its damping 0.1 and 0.2, its position gain × 0.3 and its barrier gain 1.0
    (the settings that, chosen per start, avoid most of ``dls-limits``' stalls). ``dls-lookahead``
    chooses among them by rolling each out; a choosing policy weighs their commands."""
    d = config.dls
    return (config,
            *(replace(config, dls=replace(d, pointing_gain=d.pointing_gain * f)) for f in (0.3, 0.5, 2.0, 3.0)),
            *(replace(config, dls=replace(d, damping=v)) for v in (0.1, 0.2)),
            replace(config, dls=replace(d, position_gain=d.position_gain * 0.3)),
            replace(config, barrier_gain=1.0))


def _task(kin: Kinematics, target_position: np.ndarray, target_direction: np.ndarray,
          config: DLSConfig) -> tuple[np.ndarray, np.ndarray]:
    """The 5-D task of :func:`dls_rates_reference`: its Jacobian ``(N, 6, 7)`` and desired rate ``(N, 6)``."""
    n_e = kin.ee_direction
    n_t = target_direction / np.linalg.norm(target_direction, axis=-1, keepdims=True)
    e_w = cross(n_e, n_t)
    P = np.eye(3) - n_e[..., :, None] * n_e[..., None, :]
    J = np.concatenate((kin.J_gen_E__I[..., :3, :], P @ kin.J_gen_E__I[..., 3:, :]), axis=-2)
    x = np.concatenate((config.position_gain * (target_position - kin.ee_position), config.pointing_gain * e_w), axis=-1)
    return J, x


def _weighted_dls(J: np.ndarray, w: np.ndarray, damping: float) -> np.ndarray:
    """``W J^T (J W J^T + λ² E)^{-1}`` ``(N, 7, 6)`` with ``W = diag(w)`` ``(N, 7)``."""
    WJt = w[:, :, None] * np.swapaxes(J, -1, -2)
    A = J @ WJt + (damping**2) * np.eye(J.shape[-2])
    return np.swapaxes(np.linalg.solve(A, np.swapaxes(WJt, -1, -2)), -1, -2)


def dls_limits_rates(kin: Kinematics, joint_angles: np.ndarray, target_position: np.ndarray,
                     target_direction: np.ndarray, config: LimitsConfig = LimitsConfig(),
                     params: RobotParams = DEFAULT_PARAMS) -> np.ndarray:
    """Joint rates ``(N, 7)`` toward the target that respect the joint range and the barrier (compiled).

    Generalized-Jacobian DLS on the task of :func:`dls_rates`, in four steps:

    1. joint weights (Chan & Dubey's weighted least norm): a joint within ``limit_zone`` of a
       limit whose plain DLS rate heads toward it gets weight ``w = max(min_weight, s / zone)``
       (``s``: its distance to that limit), so the task is carried by the other joints;
    2. the weighted DLS ``W J^T (J W J^T + λ² E)^{-1} ẋ``;
    3. null-space motion: with ``z = W g``, ``q̇ = z + W J^T (J W J^T + λ² E)^{-1} (ẋ - J z)``, where ``g``
       pushes each joint out of its limit zone (``limit_gain``, linear in the depth) and every
       active link pair apart along ``∂d/∂φ`` (``barrier_gain``, linear from ``d_active`` to ``d_target``);
    4. the sum scaled uniformly into the rate limit, then projected onto the rate box ∩ the joint
       range (``joint_margin`` inside it) ∩ the barrier (:class:`plant.barrier.SafeRates`: the box
       clip where that satisfies the barrier, else Dykstra's iterations).

    ``kin``: the kinematics at ``joint_angles`` ``(N, 7)`` rad. Runs the kernel
    :func:`plant.kernels.dls_limits_rates`; :func:`dls_limits_rates_reference` is its NumPy reference.
    """
    phi = _joint_angles(kin, joint_angles)
    n, c, d, b = phi.shape[0], config, config.dls, config.barrier
    lower, upper = params.joint_limits

    def rows(x: np.ndarray, tail: tuple[int, ...]) -> np.ndarray:
        return kernels.rows(x, (n,), tail)

    return kernels.dls_limits_rates(
        rows(kin.ee_position, (3,)), rows(kin.ee_direction, (3,)), rows(kin.J_gen_E__I, (6, N_JOINTS)),
        rows(target_position, (3,)), rows(target_direction, (3,)), rows(phi, (N_JOINTS,)),
        rows(kin.arm.joint_positions, (9, 3)), rows(kin.arm.joint_axes, (N_JOINTS, 3)), float(d.position_gain),
        float(d.pointing_gain), float(d.damping), float(d.qdot_max), np.ascontiguousarray(lower, dtype=float),
        np.ascontiguousarray(upper, dtype=float), float(c.joint_margin), float(b.dt), float(c.limit_zone),
        float(c.min_weight), float(c.limit_gain), float(c.barrier_gain), float(b.rate_gain), float(b.d_target),
        float(b.d_active), PROJECTION_ITERATIONS)


def _joint_angles(kin: Kinematics, joint_angles: np.ndarray) -> np.ndarray:
    phi = check_array("joint_angles", joint_angles, (N_JOINTS,))
    n = kin.ee_position.shape[0] if kin.ee_position.ndim == 2 else -1
    if phi.ndim != 2 or phi.shape[0] != n:
        raise ValueError(f"joint_angles: expected shape ({n}, 7) (one row per run of kin), got {phi.shape}")
    return phi


def dls_limits_rates_reference(kin: Kinematics, joint_angles: np.ndarray, target_position: np.ndarray,
                               target_direction: np.ndarray, config: LimitsConfig = LimitsConfig(),
                               params: RobotParams = DEFAULT_PARAMS) -> np.ndarray:
    """NumPy reference of :func:`dls_limits_rates`."""
    phi = _joint_angles(kin, joint_angles)
    c, d, b = config, config.dls, config.barrier
    lower, upper = params.joint_limits
    J, x = _task(kin, target_position, target_direction, d)
    # 1. weights from the plain DLS direction
    qd0 = np.einsum("nij,nj->ni", _weighted_dls(J, np.ones_like(phi), d.damping), x)
    room = np.where(qd0 >= 0, upper - phi, phi - lower)  # distance to the limit the joint heads for
    w = np.clip(room / c.limit_zone, c.min_weight, 1.0)
    # 3. the null-space push: out of the limit zones, link pairs apart
    g = c.limit_gain * (np.clip(1.0 - (phi - lower) / c.limit_zone, 0.0, 1.0)
                        - np.clip(1.0 - (upper - phi) / c.limit_zone, 0.0, 1.0))
    dist, grad = pair_distance_gradients_reference(kin.arm.joint_positions, kin.arm.joint_axes)
    hs = BarrierHalfSpaces(dist, grad, -b.rate_gain * (dist - b.d_target), dist < b.d_active)
    push = np.where(hs.active, np.clip((b.d_active - hs.distances) / (b.d_active - b.d_target), 0.0, 1.0), 0.0)
    G_unit = hs.gradients / np.maximum(np.linalg.norm(hs.gradients, axis=-1, keepdims=True), 1e-9)
    z = w * (g + c.barrier_gain * np.einsum("nk,nkj->nj", push, G_unit))
    # 2.+3. the weighted DLS of what the null-space motion leaves of the task
    qd = z + np.einsum("nij,nj->ni", _weighted_dls(J, w, d.damping), x - np.einsum("nij,nj->ni", J, z))
    # 4. into the rate limit, then onto box ∩ range ∩ barrier
    peak = np.max(np.abs(qd), axis=-1, keepdims=True)
    qd = qd * np.minimum(1.0, d.qdot_max / np.maximum(peak, 1e-12))
    safe = SafeRates.of(d.qdot_max, b, lower + c.joint_margin, upper - c.joint_margin)
    lo, hi = safe.bounds(phi)
    lo_n, hi_n = np.broadcast_to(lo, qd.shape), np.broadcast_to(hi, qd.shape)
    return CollisionBarrier.project_onto_reference(qd, np.clip(qd, lo_n, hi_n), hs, lo_n, hi_n)[0]
