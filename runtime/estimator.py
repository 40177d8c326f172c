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

:meth:`StateEstimator.update` is four named parts: :func:`_check_measurement` (the whole input,
checked before anything changes: the quaternion with :func:`plant.kinematics.check_quaternion`),
:func:`_kalman_joint_step` (the table above, a pure array function), :func:`_base_from_model`
(the attitude and the CoM offset) and one :class:`_RunState` whose ``take(idx)`` / ``put(idx,
part)`` serve both the all-runs update and ``rows=``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import ArrayLike

from plant import kernels
from plant.dynamics import PlantState, batched_state
from plant.kinematics import (
    ArmKinematicsB,
    arm_kinematics_B,
    base_position_from_com,
    check_array,
    check_quaternion,
    quat_rotate_body,
    quat_to_rotation,
    rotate_vector,
)
from plant.params import DEFAULT_PARAMS, N_JOINTS, RobotParams
from runtime.config import RuntimeConfig


def _row_mask(name: str, mask: object, n: int, width: int) -> np.ndarray:
    if mask is None:
        return np.ones((n, width), dtype=bool)
    m = np.asarray(mask, dtype=bool)
    if m.shape == (n,):
        m = m[:, None]
    if m.shape == () or m.shape == (n, 1) or m.shape == (n, width) or m.shape == (width,):
        return np.broadcast_to(m, (n, width))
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


# -- the measurement ----------------------------------------------------------------------------

@dataclass(frozen=True)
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


def _check_measurement(n: int, commanded_rates: ArrayLike | None, joint_angles: ArrayLike | None,
                       joint_mask: ArrayLike | None, base_quaternion_wxyz: ArrayLike | None,
                       base_position: ArrayLike | None) -> _Measurement:
    """The whole measurement checked before anything changes (``ValueError`` naming the field)."""
    u = np.zeros((n, N_JOINTS)) if commanded_rates is None else kernels.rows(
        check_array("commanded_rates", commanded_rates, (N_JOINTS,)), (n,), (N_JOINTS,))
    qm = None if base_quaternion_wxyz is None else kernels.rows(
        check_quaternion("base_quaternion_wxyz", base_quaternion_wxyz), (n,), (4,))
    r0m = None if base_position is None else kernels.rows(check_array("base_position", base_position, (3,)), (n,), (3,))
    if joint_angles is None:
        return _Measurement(u, None, np.zeros((n, N_JOINTS), dtype=bool), qm, r0m)
    try:
        z = np.asarray(joint_angles, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"joint_angles: expected numbers of shape ({n}, 7)") from None
    if z.shape not in ((N_JOINTS,), (n, N_JOINTS)):
        raise ValueError(f"joint_angles: expected shape ({n}, 7), got {z.shape}")
    z = kernels.rows(z, (n,), (N_JOINTS,))
    present = _row_mask("joint_mask", joint_mask, n, N_JOINTS)
    if not (np.isfinite(z) if joint_mask is None else np.isfinite(z[present])).all():
        raise ValueError("joint_angles: expected finite values where the mask marks a measurement present")
    return _Measurement(u, z, present, qm, r0m)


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

    @classmethod
    def of(cls, config: RuntimeConfig, dt: float) -> _JointFilter:
        return cls(dt, config.process_noise_std ** 2, config.measurement_noise_std ** 2, config.gate_sigma,
                   config.max_rejections)


@dataclass(frozen=True)
class _JointStep:
    """The outcome of one Kalman step, every array ``(n, 7)``."""

    phi: np.ndarray
    P: np.ndarray
    rejections: np.ndarray
    accepted: np.ndarray
    rejected: np.ndarray
    reinitialised: np.ndarray


def _kalman_joint_step(phi: np.ndarray, P: np.ndarray, rejections: np.ndarray, u: np.ndarray,
                       z: np.ndarray | None, present: np.ndarray, cfg: _JointFilter) -> _JointStep:
    """One predict → gate → correct step of the scalar Kalman filters (module docstring's table),
    element-wise over ``(n, 7)`` arrays; pure; compiled (:func:`plant.kernels.kalman_joint_step`,
    reference :func:`_kalman_joint_step_reference`). ``z`` ``None``: no measurement."""
    shape = np.shape(phi)
    out = kernels.kalman_joint_step(
        kernels.rows(phi, shape[:1], shape[1:]), kernels.rows(P, shape[:1], shape[1:]),
        kernels.rows(rejections, shape[:1], shape[1:], np.int64), kernels.rows(u, shape[:1], shape[1:]),
        kernels.rows(phi if z is None else z, shape[:1], shape[1:]), kernels.rows(present, shape[:1], shape[1:], np.bool_),
        cfg.dt, cfg.process_var, cfg.measurement_var, cfg.gate_sigma, int(cfg.max_rejections))
    return _JointStep(*out)


def _kalman_joint_step_reference(phi: np.ndarray, P: np.ndarray, rejections: np.ndarray, u: np.ndarray,
                       z: np.ndarray | None, present: np.ndarray, cfg: _JointFilter) -> _JointStep:
    """NumPy reference of :func:`_kalman_joint_step`."""
    phi_pred = phi + cfg.dt * u  # predict with the known command
    P_pred = P + cfg.process_var
    z = phi_pred if z is None else np.where(present, z, phi_pred)
    y = z - phi_pred
    S = P_pred + cfg.measurement_var
    rejected = present & (np.abs(y) > cfg.gate_sigma * np.sqrt(S))
    accepted = present & ~rejected
    K = np.where(accepted, P_pred / S, 0.0)
    rej = np.where(rejected, rejections + 1, np.where(accepted, 0, rejections))
    reinit = rej >= cfg.max_rejections  # the prediction, not the sensor, is wrong: start again from z
    phi_new = np.where(reinit, z, phi_pred + K * y)
    P_new = np.where(reinit, cfg.measurement_var, (1.0 - K) * P_pred)
    return _JointStep(phi_new, P_new, np.where(reinit, 0, rej), accepted, rejected, reinit)


# -- the base from the model ------------------------------------------------------------------

def _base_rate(H_base__B: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``ω_0`` in B of joint rates ``u`` ``(n, 7)`` with the base map ``(n, 6, 7)`` (Eq. 12), ``(n, 3)``."""
    return np.einsum("nij,nj->ni", H_base__B[:, 3:, :], u)


def _base_from_model(quat0: np.ndarray, H0_base__B: np.ndarray, arm1: ArmKinematicsB, u: np.ndarray, dt: float,
                     measured_quat: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """The base attitude after the step, as a quaternion and as ``R_I_B``.

    The measured one if given, else ``q0 ⊗ exp(ω̄_B dt)`` with ``ω_B`` of Eq. (12) averaged over
    the estimates at the start (base map ``H0_base__B``) and the end (``arm1``) of the step.
    Returns ``(quat (n, 4), R_I_B (n, 3, 3))``.
    """
    if measured_quat is not None:
        quat = measured_quat
    else:
        omega_B = 0.5 * (_base_rate(H0_base__B, u) + _base_rate(arm1.H_base__B, u))
        quat = quat_rotate_body(quat0, omega_B * dt)
    return quat, quat_to_rotation(quat)


# -- the per-run state ------------------------------------------------------------------------

@dataclass(frozen=True)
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
    """Base twist per joint rate at ``phi`` ``(N, 6, 7)`` (the next step's start, Eq. 12)."""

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
    def state(self) -> PlantState:
        return PlantState(self.base_position, self.quat, self.phi)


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
        p0 = (config.initial_std if config.initial_std is not None else config.measurement_noise_std) ** 2
        phi = state.joint_angles.copy()
        quat = state.base_quaternion_wxyz.copy()
        arm = arm_kinematics_B(phi, params)
        self._run = _RunState(
            phi=phi, P=np.full_like(phi, p0), rejections=np.zeros(phi.shape, dtype=np.int64), quat=quat,
            com=state.base_position + rotate_vector(quat_to_rotation(quat), arm.com),
            com_count=np.ones(self.num_runs), base_position=state.base_position, H_base__B=arm.H_base__B,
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
    ) -> Estimate:
        """Advance the estimate by one step of ``dt`` and correct it with a measurement.

        ``commanded_rates`` ``(N, 7)`` rad/s: what was commanded over the step just ended
        (``None``: zero). ``joint_angles`` ``(N, 7)`` rad, or ``None`` when the measurement was
        lost; ``joint_mask`` (``(N,)`` or ``(N, 7)`` bool) marks which entries are present.
        ``base_quaternion_wxyz`` ``(N, 4)`` and ``base_position`` ``(N, 3)`` are optional.
        ``rows`` (indices into the ``N`` runs): advance only these runs (the others are left
        as they are, e.g. finished Monte Carlo runs); every array argument then has ``len(rows)``
        rows and so has the returned estimate.
        """
        idx = self.row_indices(rows)
        n = self.num_runs if idx is None else idx.size
        m = _check_measurement(n, commanded_rates, joint_angles, joint_mask, base_quaternion_wxyz, base_position)
        before = self._run.take(idx)
        joints = _kalman_joint_step(before.phi, before.P, before.rejections, m.rates, m.joint_angles, m.present,
                                    self._filter)
        arm = arm_kinematics_B(joints.phi, self.params)
        quat, R_I_B = _base_from_model(before.quat, before.H_base__B, arm, m.rates, self.dt, m.base_quaternion_wxyz)
        com, count = before.com, before.com_count
        if m.base_position is not None:  # refine the conserved CoM with the measured base position
            count = count + 1.0
            gain = np.maximum(1.0 / count, self.config.com_gain_min)[:, None]
            com = com + gain * (m.base_position + rotate_vector(R_I_B, arm.com) - com)
        r0 = base_position_from_com(com, R_I_B, arm.com)
        after = _RunState(joints.phi, joints.P, joints.rejections, quat, com, count, r0, arm.H_base__B)
        self._run = self._run.put(idx, after)
        return Estimate(after.state, arm, np.sqrt(joints.P), joints.accepted, joints.rejected, ~m.present,
                        joints.reinitialised)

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
