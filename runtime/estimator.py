"""Per-step state estimator for noisy joint-angle measurements (paper Section 4.4).

The paper feeds the planner joint angles with a uniform error of up to ±5° at every step.
The runtime knows the joint rates it commanded exactly, so it predicts with them and
corrects with the measurement — a scalar Kalman filter per joint:

====================  ==========================================================
predict               ``φ⁻ = φ + dt φ̇_cmd``,  ``P⁻ = P + σ_q²``
innovation            ``y = z - φ⁻``,  ``S = P⁻ + σ_z²``
gate                  reject ``|y| > gate_sigma √S`` (outlier); after
                      ``max_rejections`` in a row the joint is re-initialised to ``z``
correct               ``K = P⁻ / S``,  ``φ = φ⁻ + K y``,  ``P = (1 - K) P⁻``
missing measurement   keep ``φ⁻`` and ``P⁻`` (the prediction goes on)
====================  ==========================================================

``σ_z`` is :attr:`RuntimeConfig.measurement_noise_std` (uniform ±5°: 5°/√3 = 0.0504 rad),
``σ_q`` :attr:`RuntimeConfig.process_noise_std` (1e-3 rad per step). In steady state the
gain is about ``σ_q / σ_z`` ≈ 0.02 and the error about ``√(σ_q σ_z)`` ≈ 0.007 rad, 7× below
the raw noise.

The measurement noise ``σ_z`` of each joint follows the innovations (covariance matching:
``σ_z² = max(σ_min², m₂ - P⁻)`` with ``m₂`` a running mean of ``min(y², c² S)`` over about
:attr:`RuntimeConfig.noise_adapt_steps` steps, and ``P`` rescaled with ``σ_z²``), so a sensor
noisier than configured widens the gate instead of being rejected. A hand camera's view of the
target (:class:`CameraMeasurement`) feeds an extended Kalman filter of the joint-angle offset
``b`` (encoder bias; :func:`_camera_offset_update`); the estimate is ``φ̂ - b``. With
:attr:`RuntimeConfig.attitude_offset` the base's measured attitude feeds the same offset
(:func:`plant.kernels.attitude_offset_step`; reference :func:`_attitude_offset_update_reference`): a
free-floating base turns as momentum conservation says the *true* joint motion turns it (Eq. 12), so a
measured turn that differs from the one the measured joints predict reveals their offset, without a camera
(the shoulder's and the elbow's within seconds of motion; the wrist's roll, which hardly turns the base, not
at all). The base's principal moments of inertia are learnt with it (``[b; s]``, the moments ``I (1 + s)``):
a base off the model's turns otherwise too, and would otherwise be taken for a bias.

The base is then re-derived from the free-floating model rather than measured noise:

* attitude: the measured quaternion when one is given (attitude sensors are precise; the
  paper's noise is on the joints; a quaternion whose norm is off 1 by more than
  :data:`plant.kinematics.QUATERNION_NORM_TOLERANCE` is refused), else ``q ⊗ exp(ω̄_B dt)``
  (:func:`plant.kinematics.quat_rotate_body`) with ``ω_B = H_base__B φ̇_cmd``
  (Eq. 12) averaged over the estimates at the start and end of the step;
* position: the system CoM is conserved (zero linear momentum), so ``r_0 = r_g - R_I_B c_g(φ)``
  (:func:`plant.kinematics.base_position_from_com`);
  ``r_g`` is set from the initial state and refined by a running mean of measured base
  positions;
* base velocities: ``[v_0; ω_0] = H_base φ̇_cmd`` (the controller's observation does this).

Everything is batched over runs: ``(N, 7)`` joint arrays, no loop over N.

:meth:`StateEstimator.update` is :func:`_check_measurement` (the whole input, checked before anything
changes: the quaternion with :func:`plant.kinematics.check_quaternion`; a joint angle the mask marks
present must be finite, which the compiled update checks before it computes anything), then one compiled
call (:func:`plant.kernels.estimate_and_observe`: the per-joint Kalman step of the table above, the
B-frame kinematics of the estimate, the attitude and the base position from the CoM; in a control session
the observation of the estimate too), and one :class:`_RunState` whose ``take(idx)`` / ``put(idx, part)``
serve both the all-runs update and ``rows=``. The NumPy reference is :meth:`StateEstimator._update_reference`
(:func:`_kalman_joint_step_reference`, :func:`_base_from_model_reference`): the tests hold the compiled
update to it over many steps. A camera measurement adds :func:`_camera_offset_update` (its innovation in
NumPy, the update in :func:`plant.kernels.offset_ekf_step`) after it; the attitude's offset one compiled call,
:func:`plant.kernels.attitude_offset_step`.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from plant import kernels
from plant.dynamics import PlantState, batched_state
from plant.kinematics import (
    ArmKinematicsB,
    arm_kinematics_B,
    arm_kinematics_B_reference,
    base_position_from_com,
    check_array,
    check_quaternion,
    quat_log,
    quat_multiply,
    quat_rotate_body_reference,
    quat_to_rotation,
    quat_to_rotation_reference,
    rotate_vector,
    skew,
)
from plant.params import DEFAULT_PARAMS, N_JOINTS, RobotParams
from runtime.config import RuntimeConfig
from runtime.records import maker

_NO_QUAT = np.array([[1.0, 0.0, 0.0, 0.0]])
"""Stands in for a measured attitude that was not given (never read: the kernel models the attitude)."""
_NO_POSITION = np.zeros((1, 3))
"""Stands in for a measured base position that was not given (never read)."""
_ALL_PRESENT = np.ones((1, N_JOINTS), dtype=bool)
_NO_VIEW = (np.zeros((1, N_JOINTS)), np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(1, dtype=bool),
            np.zeros((1, 3)), np.zeros(1, dtype=bool), np.zeros(6))
"""The observation inputs of an update that builds no observation (never read)."""


def _row_mask(name: str, mask: object, n: int, width: int) -> np.ndarray:
    """``mask`` as a new boolean array ``(n, width)`` (what the compiled update takes)."""
    if mask is None:  # every joint present (one kept for a single run: the kernel only reads it)
        return _ALL_PRESENT if n == 1 and width == N_JOINTS else np.ones((n, width), dtype=bool)
    m = np.asarray(mask, dtype=bool)
    if m.shape == (n,):
        m = m[:, None]
    if m.shape == () or m.shape == (n, 1) or m.shape == (n, width) or m.shape == (width,):
        return np.array(np.broadcast_to(m, (n, width)), dtype=bool)
    raise ValueError(f"{name}: expected a boolean mask of shape ({n},) or ({n}, {width}), got {m.shape}")


@dataclass(frozen=True)
class Estimate:
    """The estimator's output after one update (batch axis first)."""

    state: PlantState
    """Estimated state ``(N, ·)``."""
    arm: ArmKinematicsB
    """B-frame kinematics with Jacobians at the estimated joint angles (reuse it)."""
    joint_std: np.ndarray
    """Standard deviation of each joint estimate ``(N, 7)``, rad."""
    accepted: np.ndarray
    """Joint measurements used ``(N, 7)``."""
    rejected: np.ndarray
    """Joint measurements rejected by the innovation gate ``(N, 7)``."""
    missing: np.ndarray
    """Joint measurements absent ``(N, 7)``."""
    reinitialised: np.ndarray
    """Joints re-initialised from the measurement after repeated rejections ``(N, 7)``."""
    rejection_streak: np.ndarray | None = None
    """Consecutive gate rejections of each joint ``(N, 7)`` (the safety filter stops the arm while
    one reaches :attr:`RuntimeConfig.distrust_rejections`)."""
    measurement_std: np.ndarray | None = None
    """Each joint's measurement noise ``σ_z`` as the estimator now models it ``(N, 7)``, rad (adapted to the
    innovations unless :attr:`RuntimeConfig.noise_adapt_steps` is 0)."""
    joint_offset: np.ndarray | None = None
    """The joint-angle offset (encoder bias) the hand camera has revealed ``(N, 7)``, rad: the
    estimate is the filtered measurement less it (zero without camera measurements)."""
    camera_accepted: np.ndarray | None = None
    """``(N,)``: a camera measurement was given and passed its gate."""
    camera_rejected: np.ndarray | None = None
    """``(N,)``: a camera measurement was given and rejected by its gate."""
    attitude_rejected: np.ndarray | None = None
    """``(N,)``: with :attr:`RuntimeConfig.attitude_offset`, the base's measured turn over the step was too far
    from the model's prediction to learn the offset from (its gate)."""
    base_inertia_error: np.ndarray | None = None
    """``(N, 3)``: with :attr:`RuntimeConfig.attitude_offset`, the relative error of the base's principal
    moments of inertia learnt with the offset (the moments are ``I (1 + s)``; zero otherwise)."""
    attitude_refused: np.ndarray | None = None
    """``(N,)``: with :attr:`RuntimeConfig.attitude_offset`, the run's offset learnt from the attitude passed
    :attr:`RuntimeConfig.attitude_offset_limit` (at this step or before): the run learns no more from the
    attitude, its offset and moments set back to zero (the model of the base does not describe the plant)."""


_new_estimate, _new_state, _new_arm = maker(Estimate), maker(PlantState), maker(ArmKinematicsB)


# -- the measurement ----------------------------------------------------------------------------

@dataclass
class _Measurement:
    """One update's inputs, checked and broadcast to the ``n`` runs it advances."""

    rates: np.ndarray
    """Commanded joint rates over the step just ended ``(n, 7)``, rad/s."""
    joint_angles: np.ndarray | None
    """Measured joint angles ``(n, 7)``, rad (``None``: no measurement)."""
    present: np.ndarray
    """``(n, 7)`` bool: the joint measurement is there."""
    base_quaternion_wxyz: np.ndarray | None
    """Measured unit attitude ``(n, 4)``, or ``None``."""
    base_position: np.ndarray | None
    """Measured base position ``(n, 3)``, m, or ``None``."""


@dataclass(frozen=True)
class CameraMeasurement:
    """A hand camera's view of the target from the end-effector, for ``n`` runs (frame ``E``: link 8's,
    its y axis the pointing vector).

    ``position_E`` ``(n, 3)`` m: the target point in ``E`` (``R_I_Eᵀ (p_T - p_E)``); ``direction_E``
    ``(n, 3)``: the target's pointing direction in ``E`` (``R_I_Eᵀ d_T``, any non-zero length); where
    ``present`` ``(n,)`` is set. ``target_position`` / ``target_direction`` ``(n, 3)``: the target in
    ``I`` that the camera sees (the session's). ``position_std`` m and ``direction_std`` rad ``(n,)``:
    the camera's noise.
    """

    position_E: np.ndarray
    direction_E: np.ndarray
    present: np.ndarray
    target_position: np.ndarray
    target_direction: np.ndarray
    position_std: np.ndarray
    direction_std: np.ndarray

    def take(self, rows: np.ndarray) -> CameraMeasurement:
        return CameraMeasurement(*(getattr(self, f.name)[rows] for f in fields(self)))


CAMERA_STD_FLOOR = 1e-6
"""The least camera noise (m, rad) the offset update uses: a smaller one (the sessions API takes any positive
value) is taken as this. The direction measurement tells nothing along the direction itself (its rows of
``H`` have rank 2), so the innovation covariance is invertible only through the noise; ``1e-6²`` keeps it so
where a noise of, say, 1e-200 would square to 0."""


def _offset_update_reference(x: np.ndarray, Px: np.ndarray, y: np.ndarray, H: np.ndarray, joint_var: np.ndarray,
                             noise: np.ndarray, process_var: np.ndarray,
                             gate_sigma: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """NumPy reference of :func:`plant.kernels.offset_ekf_step`, the extended-Kalman step that every offset
    measurement shares, for ``m`` runs: the state ``x`` ``(m, nx)`` (the joint-angle offset ``b``, then the
    base's relative moments of inertia ``s``) and its covariance ``Px``, innovation ``y`` ``(m, k)``, its
    Jacobian in ``x`` ``H`` ``(m, k, nx)``, noise ``diag(noise)`` ``(m, k)`` plus the joint estimate's own
    ``H_b diag(joint_var) H_bᵀ``, the state's random walk ``process_var`` ``(nx,)``; a measurement whose
    Mahalanobis distance exceeds ``gate_sigma`` leaves ``x`` where it was. Returns ``(x, Px, accepted (m,),
    rejected (m,))``."""
    P = Px + np.diag(process_var)
    Ht = np.swapaxes(H, -1, -2)
    Hb = H[:, :, :joint_var.shape[1]]
    S = H @ P @ Ht + (Hb * joint_var[:, None, :]) @ np.swapaxes(Hb, -1, -2) + noise[:, :, None] * np.eye(noise.shape[1])
    Sinv_y = np.linalg.solve(S, y[:, :, None])[:, :, 0]
    accepted = np.einsum("ni,ni->n", y, Sinv_y) <= gate_sigma ** 2
    K = np.swapaxes(np.linalg.solve(S, H @ P), -1, -2)  # P Hᵀ S⁻¹ (S symmetric)
    new_x = x + np.where(accepted[:, None], np.einsum("nij,nj->ni", K, y), 0.0)
    P_new = P - K @ H @ P
    P_new = 0.5 * (P_new + np.swapaxes(P_new, -1, -2))
    return new_x, np.where(accepted[:, None, None], P_new, P), accepted, ~accepted


def _camera_offset_update(x: np.ndarray, Px: np.ndarray, arm: ArmKinematicsB, R_I_B: np.ndarray,
                          r0: np.ndarray, joint_var: np.ndarray, cam: CameraMeasurement, process_var: np.ndarray,
                          gate_sigma: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One extended-Kalman step of the joint-angle offset ``b`` (the estimate is ``φ̂ - b``) from the
    camera's view of the target, for the ``m`` runs of ``cam`` (all present); ``x`` ``(m, 10)`` is ``b`` and
    the base's relative moments of inertia, which the camera does not see (their columns of ``H`` are 0).

    Measurement ``h = [R_B_Eᵀ (t_B - p_E__B); R_B_Eᵀ d_B]`` (target point and direction in ``E``,
    ``t_B``, ``d_B`` the target in ``B``); with the tip twist ``[v; ω] = J_E__B δφ`` (fixed base: the base
    attitude is measured), ``δh = [R_Eᵀ([t - p]× ω - v); R_Eᵀ [d]× ω]`` and ``δφ = -δb``, so
    ``H = -[R_Eᵀ([t - p]× J_ω - J_v); R_Eᵀ [d]× J_ω]`` ``(6, 7)``. Noise: the camera's
    (``σ_p² I₃``, ``σ_a² I₃``, each ``σ`` at least :data:`CAMERA_STD_FLOOR`) plus the joint estimate's own
    ``H diag(P_φ) Hᵀ``; a measurement whose
    Mahalanobis distance exceeds ``gate_sigma`` is rejected. Returns ``(x, Px, accepted (m,), rejected (m,))``.
    """
    R_B_E = arm.link_rotations[:, 7]
    R_E_B = np.swapaxes(R_B_E, -1, -2)
    t_B = np.einsum("nji,nj->ni", R_I_B, cam.target_position - r0)  # R_I_Bᵀ (t - r0)
    d_B = np.einsum("nji,nj->ni", R_I_B, cam.target_direction / np.linalg.norm(cam.target_direction, axis=-1,
                                                                                keepdims=True))
    rel = t_B - arm.ee_position
    z_d = cam.direction_E / np.linalg.norm(cam.direction_E, axis=-1, keepdims=True)
    y = np.concatenate((cam.position_E - np.einsum("nij,nj->ni", R_E_B, rel),
                        z_d - np.einsum("nij,nj->ni", R_E_B, d_B)), axis=-1)  # (m, 6)
    J_v, J_w = arm.J_E__B[:, :3], arm.J_E__B[:, 3:]
    H = np.zeros((y.shape[0], 6, x.shape[1]))
    H[:, :, :N_JOINTS] = -np.concatenate((R_E_B @ (skew(rel) @ J_w - J_v), R_E_B @ (skew(d_B) @ J_w)), axis=1)
    pos_std, dir_std = np.maximum(cam.position_std, CAMERA_STD_FLOOR), np.maximum(cam.direction_std, CAMERA_STD_FLOOR)
    noise = np.concatenate((np.repeat(pos_std[:, None] ** 2, 3, 1), np.repeat(dir_std[:, None] ** 2, 3, 1)), axis=1)
    xo, Po, accepted = kernels.offset_ekf_step(x, Px, y, H, joint_var, noise, process_var, gate_sigma)
    return xo, Po, accepted, ~accepted


def _with_base_moments_reference(params: RobotParams, s: np.ndarray) -> RobotParams:
    """``params`` with the base's principal moments ``I (1 + s)`` (``s`` (3), the relative errors the estimator
    learns from the attitude): NumPy reference of :func:`plant.kernels._with_base_moments`."""
    return replace(params, base_inertia_diag=tuple(np.asarray(params.base_inertia_diag, dtype=float) * (1.0 + s)))


def _arm_of_runs_reference(phi: np.ndarray, params: RobotParams, base_moments: np.ndarray) -> ArmKinematicsB:
    """NumPy reference of :func:`plant.kernels.arm_kinematics_of_runs`: run ``i``'s kinematics at ``phi[i]``
    with its base's moments ``I (1 + base_moments[i])``, batched ``(N, ...)``."""
    rows = [arm_kinematics_B_reference(phi[i:i + 1], _with_base_moments_reference(params, base_moments[i]))
            for i in range(phi.shape[0])]
    return ArmKinematicsB(*(np.concatenate([getattr(r, f.name) for r in rows]) for f in fields(ArmKinematicsB)))


def _attitude_offset_update_reference(x: np.ndarray, Px: np.ndarray, phi0: np.ndarray, phi1: np.ndarray,
                                      quat0: np.ndarray, quat1: np.ndarray, rates: np.ndarray, joint_var: np.ndarray,
                                      dt: float, params: RobotParams, increment_var: np.ndarray,
                                      increment_m2: np.ndarray, turns: np.ndarray, adapt_gain: float,
                                      adapt_clip: float, min_increment_var: float, process_var: np.ndarray,
                                      gate_sigma: float) -> tuple[np.ndarray, ...]:
    """NumPy reference of :func:`plant.kernels.attitude_offset_step`: one extended-Kalman step of the
    joint-angle offset ``b`` and the base's relative moments of inertia ``s`` (``x = [b; s]`` ``(m, 10)``)
    from the base's measured turn over the step, for ``m`` runs (momentum conservation, Eq. 12: the base
    turns by ``ω_B = H_ω(φ) φ̇`` with the true ``φ`` and the true base).

    ``phi0``, ``phi1`` ``(m, 7)``: the filtered joint measurements at the step's start and end (the offset
    still in them); ``quat0``, ``quat1``: the measured attitudes at the step's start and end. Measurement:
    the body-frame rotation vector ``θ`` of ``quat0⁻¹ ⊗ quat1``; prediction ``θ̂ = dt (ω₀ + 4 ω½ + ω₁) / 6``
    (Simpson, as the plant's integration) with ``ω = H_ω(φ - b; I (1 + s)) φ̇_cmd``, ``I`` the model's
    principal moments; ``H = dt ∂ω½/∂[b; s]`` ``(3, 10)`` by forward differences. Noise: each run's
    ``increment_var`` ``(m,)`` ``I₃`` plus the joint estimate's own ``H_b diag(joint_var) H_bᵀ`` (the caller's
    measure of that error); a measurement whose Mahalanobis distance exceeds ``gate_sigma`` is rejected (e.g. a
    joint held at its stop, where the plant did not move as commanded). With ``adapt_gain`` > 0 the noise
    follows the innovations for the next step (covariance matching: ``increment_m2``, the running mean of
    ``min(|y|²/3, adapt_clip² S)``, less the share the state and the joints explain, at least
    ``min_increment_var``), and a run's first ``1 / adapt_gain`` measured turns (``turns``, counted) only
    measure the noise (the plain mean of the same clipped ``|y|²/3``), leaving ``x`` alone. Returns ``(x, Px, accepted (m,), rejected (m,),
    increment_var, increment_m2, turns)``."""
    m = x.shape[0]
    b, s = x[:, :N_JOINTS], x[:, N_JOINTS:]
    eps = kernels.ATTITUDE_PROBE_STEP
    mid = 0.5 * (phi0 + phi1) - b
    y, H = np.empty((m, 3)), np.empty((m, 3, x.shape[1]))

    def turn_rate(phi: np.ndarray, s_run: np.ndarray, rate: np.ndarray) -> np.ndarray:
        return arm_kinematics_B(phi, _with_base_moments_reference(params, s_run)).H_base__B[:, 3:] @ rate

    for i in range(m):
        r, si = rates[i], s[i]
        w0, w1 = turn_rate(phi0[i:i + 1] - b[i], si, r)[0], turn_rate(phi1[i:i + 1] - b[i], si, r)[0]
        w = turn_rate(mid[i] + np.vstack((np.zeros(N_JOINTS), eps * np.eye(N_JOINTS))), si, r)  # (8, 3)
        ws = np.stack([turn_rate(mid[i:i + 1], si + eps * np.eye(3)[c], r)[0] for c in range(3)])
        y[i] = quat_log(quat_multiply(quat0[i] * np.array([1.0, -1.0, -1.0, -1.0]), quat1[i])) \
            - dt * (w0 + 4.0 * w[0] + w1) / 6.0
        H[i, :, :N_JOINTS] = -dt * (w[1:] - w[:1]).T / eps  # the estimate is φ - b
        H[i, :, N_JOINTS:] = dt * (ws - w[:1]).T / eps
    Hb = H[:, :, :N_JOINTS]
    explained = (np.einsum("nai,nij,naj->n", H, Px + np.diag(process_var), H)
                 + np.einsum("naj,nj,naj->n", Hb, joint_var, Hb)) / 3.0
    xs, Ps, ok, bad = _offset_update_reference(x, Px, y, H, joint_var, np.repeat(increment_var[:, None], 3, 1),
                                               process_var, gate_sigma)
    var, m2 = increment_var, increment_m2
    warm = turns < (round(1.0 / adapt_gain) if adapt_gain > 0 else 0)
    xs, Ps = np.where(warm[:, None], x, xs), np.where(warm[:, None, None], Px, Ps)
    ok, bad = ok & ~warm, bad & ~warm
    r2 = np.minimum(np.einsum("na,na->n", y, y) / 3.0, adapt_clip ** 2 * (explained + var))
    if adapt_gain > 0:
        m2 = np.where(warm, m2 + (r2 - m2) / (turns + 1.0), (1.0 - adapt_gain) * m2 + adapt_gain * r2)
        var = np.maximum(min_increment_var, m2 - explained)
    return xs, Ps, ok, bad, var, m2, turns + 1


def _check_measurement(n: int, commanded_rates: ArrayLike | None, joint_angles: ArrayLike | None,
                       joint_mask: ArrayLike | None, base_quaternion_wxyz: ArrayLike | None,
                       base_position: ArrayLike | None) -> _Measurement:
    """The whole measurement checked before anything changes (``ValueError`` naming the field)."""
    u = np.zeros((n, N_JOINTS)) if commanded_rates is None else kernels.rows(
        check_array("commanded_rates", commanded_rates, (N_JOINTS,)), (n,), (N_JOINTS,))
    return _check_sensors(n, u, joint_angles, joint_mask, base_quaternion_wxyz, base_position)


def _check_sensors(n: int, rates: np.ndarray, joint_angles: ArrayLike | None, joint_mask: ArrayLike | None,
                   base_quaternion_wxyz: ArrayLike | None, base_position: ArrayLike | None) -> _Measurement:
    """:func:`_check_measurement` of what a sensor gave, with the commanded ``rates`` ``(n, 7)`` the runtime
    itself made (a C-contiguous float array, taken as it is)."""
    qm = None if base_quaternion_wxyz is None else check_quaternion("base_quaternion_wxyz", base_quaternion_wxyz)
    if qm is not None:  # a new array: one quaternion needs only the batch axis
        qm = qm.reshape(1, 4) if n == 1 and qm.shape == (4,) else kernels.rows(qm, (n,), (4,))
    r0m = None if base_position is None else kernels.rows(check_array("base_position", base_position, (3,)), (n,), (3,))
    if joint_angles is None:
        return _Measurement(rates, None, np.zeros((n, N_JOINTS), dtype=bool), qm, r0m)
    try:
        z = np.asarray(joint_angles, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"joint_angles: expected numbers of shape ({n}, 7)") from None
    if z.shape not in ((N_JOINTS,), (n, N_JOINTS)):
        raise ValueError(f"joint_angles: expected shape ({n}, 7), got {z.shape}")
    z = kernels.rows(z, (n,), (N_JOINTS,))
    # finite where present: checked by the compiled update before it computes anything (the same ValueError)
    return _Measurement(rates, z, _row_mask("joint_mask", joint_mask, n, N_JOINTS), qm, r0m)


# -- the per-joint Kalman step ----------------------------------------------------------------

@dataclass(frozen=True)
class _JointFilter:
    """The constants of the per-joint Kalman filter."""

    dt: float
    """Step, s."""
    process_var: float
    """``σ_q²`` per step, rad²."""
    measurement_var: float
    """``σ_z²``, rad²."""
    gate_sigma: float
    """Innovation gate, in innovation standard deviations."""
    max_rejections: int
    """Consecutive rejections before a joint is re-initialised from its measurement."""
    adapt_gain: float = 0.0
    """Gain of the running mean of the squared innovations (covariance matching); 0: ``σ_z`` fixed."""
    adapt_clip: float = 3.0
    """Innovations enter that mean clipped at this many innovation standard deviations."""
    min_measurement_var: float = 1e-6
    """Floor of the adapted ``σ_z²``, rad²."""

    @classmethod
    def of(cls, config: RuntimeConfig, dt: float) -> _JointFilter:
        gain = 1.0 / config.noise_adapt_steps if config.noise_adapt_steps else 0.0
        return cls(dt, config.process_noise_std ** 2, config.measurement_noise_std ** 2, config.gate_sigma,
                   config.max_rejections, gain, config.noise_adapt_clip, config.min_measurement_std ** 2)


@dataclass(frozen=True)
class _JointStep:
    """The outcome of one Kalman step, every array ``(n, 7)``."""

    phi: np.ndarray
    P: np.ndarray
    rejections: np.ndarray
    accepted: np.ndarray
    rejected: np.ndarray
    reinitialised: np.ndarray
    measurement_var: np.ndarray
    """Each joint's ``σ_z²`` after the step (adapted where ``adapt_gain`` > 0), rad²."""
    innovation_m2: np.ndarray
    """The running mean of the (clipped) squared innovations, rad²."""


def _noise_state(shape: tuple[int, ...], cfg: _JointFilter, P: np.ndarray, measurement_var: np.ndarray | None,
                 innovation_m2: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """``(σ_z², running mean of y²)`` ``(n, 7)``; by default the configured ``σ_z²`` and its innovation variance."""
    R = np.full(shape, cfg.measurement_var) if measurement_var is None else measurement_var
    return R, (P + cfg.process_var + R if innovation_m2 is None else innovation_m2)


def _kalman_joint_step(phi: np.ndarray, P: np.ndarray, rejections: np.ndarray, u: np.ndarray,
                       z: np.ndarray | None, present: np.ndarray, cfg: _JointFilter,
                       measurement_var: np.ndarray | None = None,
                       innovation_m2: np.ndarray | None = None) -> _JointStep:
    """One predict → gate → correct (→ adapt) step of the scalar Kalman filters (module docstring's
    table), element-wise over ``(n, 7)`` arrays; pure; compiled (:func:`plant.kernels.kalman_joint_step`,
    reference :func:`_kalman_joint_step_reference`). ``z`` ``None``: no measurement.
    ``measurement_var`` / ``innovation_m2`` ``(n, 7)``: the noise state (``None``: the configured ``σ_z²``)."""
    shape = np.shape(phi)
    R, m2 = _noise_state(shape, cfg, P, measurement_var, innovation_m2)

    def r(x: object, dtype: type = np.float64) -> np.ndarray:
        return kernels.rows(x, shape[:1], shape[1:], dtype)

    out = kernels.kalman_joint_step(
        r(phi), r(P), r(rejections, np.int64), r(u), r(phi if z is None else z), r(present, np.bool_),
        cfg.dt, cfg.process_var, r(R), r(m2), cfg.gate_sigma, int(cfg.max_rejections), cfg.adapt_gain,
        cfg.adapt_clip, cfg.min_measurement_var)
    return _JointStep(*out)


def _kalman_joint_step_reference(phi: np.ndarray, P: np.ndarray, rejections: np.ndarray, u: np.ndarray,
                                 z: np.ndarray | None, present: np.ndarray, cfg: _JointFilter,
                                 measurement_var: np.ndarray | None = None,
                                 innovation_m2: np.ndarray | None = None) -> _JointStep:
    """NumPy reference of :func:`_kalman_joint_step`."""
    R, m2 = _noise_state(np.shape(phi), cfg, P, measurement_var, innovation_m2)
    phi_pred = phi + cfg.dt * u  # predict with the known command
    P_pred = P + cfg.process_var
    z = phi_pred if z is None else np.where(present, z, phi_pred)
    y = z - phi_pred
    S = P_pred + R
    rejected = present & (np.abs(y) > cfg.gate_sigma * np.sqrt(S))
    accepted = present & ~rejected
    K = np.where(accepted, P_pred / S, 0.0)
    rej = np.where(rejected, rejections + 1, np.where(accepted, 0, rejections))
    reinit = rej >= cfg.max_rejections  # the prediction, not the sensor, is wrong: start again from z
    phi_new = np.where(reinit, z, phi_pred + K * y)
    P_new = np.where(reinit, R, (1.0 - K) * P_pred)
    if cfg.adapt_gain > 0:  # covariance matching: E[y²] = P⁻ + σ_z²
        adapt = present
        m2_new = np.where(adapt, (1.0 - cfg.adapt_gain) * m2 + cfg.adapt_gain * np.minimum(
            y * y, cfg.adapt_clip ** 2 * S), m2)
        R_new = np.where(adapt, np.maximum(cfg.min_measurement_var, m2_new - P_pred), R)
        P_new = np.where(adapt, P_new * (R_new / R), P_new)  # the measurement-dominated variance scales with σ_z²
    else:
        m2_new, R_new = m2, R
    return _JointStep(phi_new, P_new, np.where(reinit, 0, rej), accepted, rejected, reinit, R_new, m2_new)


# -- the base from the model ------------------------------------------------------------------

def _base_rate(H_base__B: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``ω_0`` in B of joint rates ``u`` ``(n, 7)`` with the base map ``(n, 6, 7)`` (Eq. 12), ``(n, 3)``."""
    return np.einsum("nij,nj->ni", H_base__B[:, 3:, :], u)


def _base_from_model_reference(quat0: np.ndarray, H0_base__B: np.ndarray, arm1: ArmKinematicsB, u: np.ndarray,
                               dt: float, measured_quat: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """The base attitude after the step, as a quaternion and as ``R_I_B`` (NumPy reference of that part of
    :func:`plant.kernels.estimate_and_observe`).

    The measured one if given, else ``q0 ⊗ exp(ω̄_B dt)`` with ``ω_B`` of Eq. (12) averaged over
    the estimates at the start (base map ``H0_base__B``) and the end (``arm1``) of the step.
    Returns ``(quat (n, 4), R_I_B (n, 3, 3))``.
    """
    if measured_quat is not None:
        quat = measured_quat
    else:
        omega_B = 0.5 * (_base_rate(H0_base__B, u) + _base_rate(arm1.H_base__B, u))
        quat = quat_rotate_body_reference(quat0, omega_B * dt)
    return quat, quat_to_rotation_reference(quat)


def _refuse_implausible(x: np.ndarray, Px: np.ndarray, refused: np.ndarray, informed: np.ndarray, limit: float,
                        prior_P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Refuse the attitude's offset to the runs whose learnt offset ``x[:, :7]`` passes ``limit`` (rad) on any
    joint, unless a camera has informed it (``informed``): their ``[offset; inertia]`` set back to zero and its
    covariance to ``prior_P``, ``refused`` set. Returns ``(x, Px, refused)`` (new arrays where any changed)."""
    over = ~refused & ~informed & (np.abs(x[:, :N_JOINTS]).max(axis=1) > limit)
    if not over.any():
        return x, Px, refused
    x, Px = x.copy(), Px.copy()
    x[over], Px[over] = 0.0, prior_P
    return x, Px, refused | over


# -- the per-run state ------------------------------------------------------------------------

@dataclass
class _RunState:
    """Everything the estimator keeps per run, each ``(N, ...)``."""

    phi: np.ndarray
    """Joint-angle estimates ``(N, 7)``, rad."""
    P: np.ndarray
    """Their variances ``(N, 7)``, rad²."""
    rejections: np.ndarray
    """Consecutive rejections per joint ``(N, 7)``."""
    quat: np.ndarray
    """Base attitude ``(N, 4)`` wxyz."""
    com: np.ndarray
    """Estimate of the conserved system CoM ``r_g`` in I ``(N, 3)``, m."""
    com_count: np.ndarray
    """Base positions that went into ``com`` (the initial one included) ``(N,)``."""
    base_position: np.ndarray
    """Base position ``(N, 3)``, m."""
    H_base__B: np.ndarray
    """Base twist per joint rate at the estimate ``(N, 6, 7)`` (the next step's start, Eq. 12)."""
    R: np.ndarray
    """Each joint's measurement noise ``σ_z²`` ``(N, 7)``, rad² (adapted)."""
    m2: np.ndarray
    """Running mean of its squared innovations ``(N, 7)``, rad²."""
    offset: np.ndarray
    """Joint-angle offset learnt from the camera or the base attitude ``(N, 7)``, rad: the estimate is
    ``phi - offset``."""
    inertia: np.ndarray
    """The base's principal moments' relative error learnt with the offset from the attitude ``(N, 3)``
    (:attr:`RuntimeConfig.attitude_offset`; the moments are ``I (1 + s)``)."""
    offset_P: np.ndarray
    """The covariance of ``[offset; inertia]`` ``(N, 10, 10)``."""
    turn_var: np.ndarray
    """The measured turn's noise per axis and step as the attitude update models it ``(N,)``, rad² (adapted
    to its innovations, at least :attr:`RuntimeConfig.attitude_increment_std` ²)."""
    turn_m2: np.ndarray
    """Running mean of its squared innovations per axis ``(N,)``, rad²."""
    turns: np.ndarray
    """The measured turns the attitude update has seen ``(N,)`` (the first ``noise_adapt_steps`` only measure
    the turn's noise)."""
    quat_measured: np.ndarray
    """``(N,)`` bool: ``quat`` is a measured attitude (the initial one, or the last update's), not the model's
    prediction: only a step between two measured attitudes shows the offset (:attr:`RuntimeConfig.attitude_offset`)."""
    attitude_refused: np.ndarray
    """``(N,)`` bool: the offset learnt from the attitude passed :attr:`RuntimeConfig.attitude_offset_limit`; the
    run learns no more from the attitude."""
    camera_informed: np.ndarray
    """``(N,)`` bool: a camera measurement has been accepted in the run (its offset is the camera's too, which
    the attitude's limit does not judge)."""

    def take(self, idx: np.ndarray | None) -> _RunState:
        """The runs ``idx`` (``None``: all, the same object)."""
        if idx is None:
            return self
        return _RunState(*(getattr(self, f.name)[idx] for f in fields(self)))

    def put(self, idx: np.ndarray | None, part: _RunState) -> _RunState:
        """This state with the runs ``idx`` replaced by ``part`` (``None``: all, i.e. ``part``), in
        new arrays, so that arrays handed out with an earlier estimate never change."""
        if idx is None:
            return part
        out = []
        for f in fields(self):
            full = getattr(self, f.name).copy()
            full[idx] = getattr(part, f.name)
            out.append(full)
        return _RunState(*out)

    @property
    def estimate(self) -> np.ndarray:
        """The joint-angle estimate ``phi - offset`` ``(N, 7)``, rad."""
        return self.phi - self.offset

    @property
    def state(self) -> PlantState:
        return PlantState(self.base_position, self.quat, self.estimate)


class StateEstimator:
    """Kalman filter per joint with a known input, and the base re-derived from the model.

    ``initial_state`` is a :class:`plant.dynamics.PlantState`, single ``(7,)`` or batched
    ``(N, 7)``; estimates are always batched ``(N, ·)``.
    """

    def __init__(self, initial_state: PlantState, dt: float, config: RuntimeConfig = RuntimeConfig(),
                 params: RobotParams = DEFAULT_PARAMS) -> None:
        if not dt > 0:
            raise ValueError(f"dt: expected a positive step, got {dt}")
        state, self.single = batched_state(initial_state)
        self.dt = float(dt)
        self.config = config
        self.params = params
        self.num_runs = state.joint_angles.shape[0]
        self._filter = _JointFilter.of(config, self.dt)
        f = self._filter
        self._constants = np.array([f.dt, f.process_var, f.gate_sigma, float(f.max_rejections), f.adapt_gain,
                                    f.adapt_clip, f.min_measurement_var, config.com_gain_min])
        """The filter's constants as :func:`plant.kernels.estimate_and_observe` takes them."""
        self._packed = kernels.packed_params(params)
        self._offset_walk = np.r_[np.full(N_JOINTS, config.camera_offset_process_std ** 2), np.zeros(3)]
        """The random walk per step of ``[offset; inertia]`` (the base's moments are constant)."""
        self._offset_applied = config.attitude_offset
        p0 = (config.initial_std if config.initial_std is not None else config.measurement_noise_std) ** 2
        phi = state.joint_angles.copy()
        quat = state.base_quaternion_wxyz.copy()
        arm = arm_kinematics_B(phi, params)
        P = np.full_like(phi, p0)
        R, m2 = _noise_state(phi.shape, self._filter, P, None, None)
        offset_prior = config.attitude_offset_prior_std if config.attitude_offset else config.camera_offset_prior_std
        self._offset_prior_P = np.diag(np.r_[np.full(N_JOINTS, offset_prior ** 2),
                                             np.full(3, config.attitude_inertia_prior_std ** 2)])
        """The prior covariance of ``[offset; inertia]`` (a refused run's is set back to it)."""
        self._run = _RunState(
            phi=phi, P=P, rejections=np.zeros(phi.shape, dtype=np.int64), quat=quat,
            com=state.base_position + rotate_vector(quat_to_rotation(quat), arm.com),
            com_count=np.ones(self.num_runs), base_position=state.base_position, H_base__B=arm.H_base__B,
            R=R, m2=m2, offset=np.zeros_like(phi), inertia=np.zeros((self.num_runs, 3)),
            offset_P=np.tile(self._offset_prior_P, (self.num_runs, 1, 1)),
            turn_var=np.full(self.num_runs, config.attitude_increment_std ** 2),
            turn_m2=np.full(self.num_runs, config.attitude_increment_std ** 2),
            turns=np.zeros(self.num_runs, dtype=np.int64),
            quat_measured=np.ones(self.num_runs, dtype=bool),
            attitude_refused=np.zeros(self.num_runs, dtype=bool),
            camera_informed=np.zeros(self.num_runs, dtype=bool),
        )

    @property
    def state(self) -> PlantState:
        """The current estimate of every run ``(N, ·)``."""
        return self._run.state

    def update(
        self,
        commanded_rates: ArrayLike | None,
        joint_angles: ArrayLike | None = None,
        joint_mask: ArrayLike | None = None,
        base_quaternion_wxyz: ArrayLike | None = None,
        base_position: ArrayLike | None = None,
        rows: ArrayLike | None = None,
        camera: CameraMeasurement | None = None,
    ) -> Estimate:
        """Advance the estimate by one step of ``dt`` and correct it with a measurement.

        ``commanded_rates`` ``(N, 7)`` rad/s: what was commanded over the step just ended
        (``None``: zero). ``joint_angles`` ``(N, 7)`` rad, or ``None`` when the measurement was
        lost; ``joint_mask`` (``(N,)`` or ``(N, 7)`` bool) marks which entries are present.
        ``base_quaternion_wxyz`` ``(N, 4)`` and ``base_position`` ``(N, 3)`` are optional.
        ``rows`` (indices into the ``N`` runs): advance only these runs (the others are left
        as they are, e.g. finished Monte Carlo runs); every array argument then has ``len(rows)``
        rows and so has the returned estimate. ``camera``: a hand camera's view of the target for
        these runs (:class:`CameraMeasurement`); it corrects the joint-angle offset from the next step on.
        """
        idx = self.row_indices(rows)
        n = self.num_runs if idx is None else idx.size
        m = _check_measurement(n, commanded_rates, joint_angles, joint_mask, base_quaternion_wxyz, base_position)
        return self._advance(idx, m, camera)[0]

    def _advance(self, idx: np.ndarray | None, m: _Measurement, camera: CameraMeasurement | None,
                 view: tuple[np.ndarray, ...] | None = None, single: bool = False) -> tuple[Any, ...]:
        """:meth:`update` on a checked measurement of the runs ``idx``, in one compiled call
        (:func:`plant.kernels.estimate_and_observe`) that also builds the observation of the estimate where
        ``view`` = ``(last_action, target_position, target_direction, v0, has_v0, w0, has_w0, features)`` is
        given (kernel-ready arrays, the controller's: :func:`plant.kernels.kinematics_and_observe`'s). Returns ``(estimate, estimated joint angles (n, 7), arm,
        joint variances (n, 7), rejection streaks (n, 7), obs, d_et, a_et)``; the estimate without its batch
        axis where ``single`` (its ``arm`` stays batched)."""
        before = self._run.take(idx)
        observe = view is not None
        qd, tp, td, v0, has_v0, w0, has_w0, features = view if view is not None else _NO_VIEW
        qm, r0m = m.base_quaternion_wxyz, m.base_position
        joints, rejections, flags, arm_rows, quat, base, obs, scalars = kernels.estimate_and_observe(
            before.phi, before.P, before.rejections, before.quat, before.com, before.com_count, before.H_base__B,
            before.R, before.m2, before.offset, before.inertia, self._offset_applied, m.rates,
            before.phi if m.joint_angles is None else m.joint_angles, m.present, _NO_QUAT if qm is None else qm,
            qm is not None, _NO_POSITION if r0m is None else r0m, r0m is not None, observe, qd, tp, td, v0, has_v0,
            w0, has_w0, self._packed, self._constants, features)
        arm = _new_arm(*arm_rows)
        phi, P, R, m2 = joints[0], joints[1], joints[2], joints[3]
        com, r0 = base
        count, d_et, a_et = scalars
        n = phi.shape[0]
        x, x_P = np.concatenate((before.offset, before.inertia), axis=1), before.offset_P
        turn_var, turn_m2, turns = before.turn_var, before.turn_m2, before.turns
        cam_ok = cam_bad = att_bad = np.zeros(n, dtype=bool)
        if camera is not None and camera.present.any():
            self._offset_applied = True
            sel = np.flatnonzero(camera.present)
            xs, Ps, ok, bad = _camera_offset_update(
                x[sel], x_P[sel], arm.take(sel), quat_to_rotation(quat[sel]), r0[sel], P[sel], camera.take(sel),
                self._offset_walk, self.config.camera_gate_sigma)
            x, x_P = x.copy(), x_P.copy()
            x[sel], x_P[sel] = xs, Ps
            cam_ok, cam_bad = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
            cam_ok[sel], cam_bad[sel] = ok, bad
        learn = before.quat_measured & ~before.attitude_refused
        if self.config.attitude_offset and qm is not None and learn.any():
            # The filtered joints' error is correlated over about 1/K steps (K = P/R, the joint filter's
            # gain), so each step's share of it counts as 2R - P, not P: the information of a running mean
            # of the measurements, never more than the measurements hold.
            joint_var = np.maximum(2.0 * R - P, P)
            cfg = self.config
            every = bool(learn.all())
            rows: slice | np.ndarray = slice(None) if every else np.flatnonzero(learn)
            f = self._filter
            xs, Ps, bad, tv, tm, tc = kernels.attitude_offset_step(
                x[rows], x_P[rows], before.phi[rows], phi[rows], before.quat[rows], quat[rows], m.rates[rows],
                joint_var[rows], self.dt, self._packed, turn_var[rows], turn_m2[rows], turns[rows], f.adapt_gain,
                f.adapt_clip, cfg.attitude_increment_std ** 2, self._offset_walk, cfg.attitude_gate_sigma)
            if every:
                x, x_P, att_bad, turn_var, turn_m2, turns = xs, Ps, bad, tv, tm, tc
            else:
                x, x_P, att_bad = x.copy(), x_P.copy(), np.zeros(n, dtype=bool)
                turn_var, turn_m2, turns = turn_var.copy(), turn_m2.copy(), turns.copy()
                x[rows], x_P[rows], att_bad[rows], turn_var[rows], turn_m2[rows], turns[rows] = xs, Ps, bad, tv, tm, tc
        informed = before.camera_informed | cam_ok
        refused = before.attitude_refused
        if self.config.attitude_offset:
            x, x_P, refused = _refuse_implausible(x, x_P, refused, informed, self.config.attitude_offset_limit,
                                                  self._offset_prior_P)
        offset, inertia, offset_P = np.ascontiguousarray(x[:, :N_JOINTS]), np.ascontiguousarray(x[:, N_JOINTS:]), x_P
        measured = np.full(n, qm is not None)
        after = _RunState(phi, P, rejections, quat, com, count, r0, arm.H_base__B, R, m2, offset, inertia, offset_P,
                          turn_var, turn_m2, turns, measured, refused, informed)
        self._run = self._run.put(idx, after)
        est = joints[4]  # the offset learnt now acts from the next step
        if single:
            _, _, _, _, phi1, std1, mstd1 = joints[:, 0]
            acc1, rej1, reinit1, missing1 = flags[:, 0]
            estimate = _new_estimate(_new_state(r0[0], quat[0], phi1), arm, std1, acc1, rej1, missing1, reinit1,
                                     rejections[0], mstd1, offset[0], cam_ok[0], cam_bad[0], att_bad[0], inertia[0],
                                     refused[0])
        else:
            estimate = _new_estimate(_new_state(r0, quat, est), arm, joints[5], flags[0], flags[1], flags[3],
                                     flags[2], rejections, joints[6], offset, cam_ok, cam_bad, att_bad, inertia, refused)
        return estimate, est, arm, P, rejections, obs, d_et, a_et

    def _update_reference(self, commanded_rates: ArrayLike | None, joint_angles: ArrayLike | None = None,
                          joint_mask: ArrayLike | None = None, base_quaternion_wxyz: ArrayLike | None = None,
                          base_position: ArrayLike | None = None, rows: ArrayLike | None = None) -> Estimate:
        """NumPy reference of :meth:`update` (without a camera): the same steps with
        :func:`_kalman_joint_step_reference`, :func:`plant.kinematics.arm_kinematics_B_reference`,
        :func:`_base_from_model_reference` and, with :attr:`RuntimeConfig.attitude_offset`,
        :func:`_attitude_offset_update_reference`, that the tests hold the compiled update to."""
        idx = self.row_indices(rows)
        n = self.num_runs if idx is None else idx.size
        m = _check_measurement(n, commanded_rates, joint_angles, joint_mask, base_quaternion_wxyz, base_position)
        before = self._run.take(idx)
        joints = _kalman_joint_step_reference(before.phi, before.P, before.rejections, m.rates, m.joint_angles,
                                              m.present, self._filter, before.R, before.m2)
        offset, offset_P = before.offset, before.offset_P
        phi = joints.phi - offset if self._offset_applied else joints.phi
        arm = (_arm_of_runs_reference(phi, self.params, before.inertia) if self._offset_applied
               else arm_kinematics_B_reference(phi, self.params))
        quat, R_I_B = _base_from_model_reference(before.quat, before.H_base__B, arm, m.rates, self.dt,
                                                 m.base_quaternion_wxyz)
        com, count = before.com, before.com_count
        if m.base_position is not None:  # refine the conserved CoM with the measured base position
            count = count + 1.0
            gain = np.maximum(1.0 / count, self.config.com_gain_min)[:, None]
            com = com + gain * (m.base_position + rotate_vector(R_I_B, arm.com) - com)
        r0 = base_position_from_com(com, R_I_B, arm.com)
        inertia, att_bad = before.inertia, np.zeros(n, dtype=bool)
        turn_var, turn_m2, turns = before.turn_var, before.turn_m2, before.turns
        both = before.quat_measured & ~before.attitude_refused & (m.base_quaternion_wxyz is not None)
        if self.config.attitude_offset and both.any():
            x = np.concatenate((offset, inertia), axis=1)
            joint_var = np.maximum(2.0 * joints.measurement_var - joints.P, joints.P)
            f = self._filter
            xs, Ps, _, bad, tv, tm, tc = _attitude_offset_update_reference(
                x[both], offset_P[both], before.phi[both], joints.phi[both], before.quat[both], quat[both],
                m.rates[both], joint_var[both], self.dt, self.params, turn_var[both], turn_m2[both], turns[both],
                f.adapt_gain, f.adapt_clip, self.config.attitude_increment_std ** 2, self._offset_walk,
                self.config.attitude_gate_sigma)
            x, offset_P, turn_var, turn_m2 = x.copy(), offset_P.copy(), turn_var.copy(), turn_m2.copy()
            turns = turns.copy()
            x[both], offset_P[both], att_bad[both], turn_var[both], turn_m2[both], turns[both] = xs, Ps, bad, tv, tm, tc
            offset, inertia = x[:, :N_JOINTS], x[:, N_JOINTS:]
        refused = before.attitude_refused
        if self.config.attitude_offset:
            x, offset_P, refused = _refuse_implausible(np.concatenate((offset, inertia), axis=1), offset_P, refused,
                                                       before.camera_informed, self.config.attitude_offset_limit,
                                                       self._offset_prior_P)
            offset, inertia = x[:, :N_JOINTS], x[:, N_JOINTS:]
        after = _RunState(joints.phi, joints.P, joints.rejections, quat, com, count, r0, arm.H_base__B,
                          joints.measurement_var, joints.innovation_m2, offset, inertia, offset_P, turn_var, turn_m2,
                          turns, np.full(n, m.base_quaternion_wxyz is not None), refused, before.camera_informed)
        self._run = self._run.put(idx, after)
        no_camera = np.zeros(n, dtype=bool)
        return Estimate(PlantState(r0, quat, phi), arm, np.sqrt(joints.P), joints.accepted, joints.rejected,
                        ~m.present, joints.reinitialised, joints.rejections, np.sqrt(joints.measurement_var), offset,
                        no_camera, no_camera, att_bad, inertia, refused)

    def row_indices(self, rows: ArrayLike | None) -> np.ndarray | None:
        """The run indices ``(M,)`` of ``rows`` (indices, or a boolean mask ``(N,)``); ``None``
        for ``None`` (all runs). ``ValueError`` for indices out of range, repeated, or not integers."""
        if rows is None:
            return None
        idx = np.asarray(rows)
        if idx.dtype == bool:
            if idx.shape != (self.num_runs,):
                raise ValueError(f"rows: a boolean mask must have shape ({self.num_runs},), got {idx.shape}")
            idx = np.flatnonzero(idx)
        if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer):
            raise ValueError(f"rows: expected run indices (M,) or a boolean mask ({self.num_runs},)")
        if idx.size and (idx.min() < 0 or idx.max() >= self.num_runs or np.unique(idx).size != idx.size):
            raise ValueError(f"rows: expected distinct indices in [0, {self.num_runs}), got {idx.tolist()[:10]}")
        return idx
