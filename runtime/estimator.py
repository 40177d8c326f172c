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
  paper's noise is on the joints), else ``q ⊗ exp(ω̄_B dt)`` with ``ω_B = H_base__B φ̇_cmd``
  (Eq. 12) averaged over the estimates at the start and end of the step;
* position: the system CoM is conserved (zero linear momentum), so ``r_0 = r_g - R_I_B c_g(φ)``;
  ``r_g`` is set from the initial state and refined by a running mean of measured base
  positions;
* base velocities: ``[v_0; ω_0] = H_base φ̇_cmd`` (the controller's observation does this).

Everything is batched over runs: ``(N, 7)`` joint arrays, no loop over N.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from plant.dynamics import PlantState
from plant.kinematics import ArmKinematicsB, arm_kinematics_B, check_array, quat_multiply, quat_to_rotation
from plant.params import DEFAULT_PARAMS, N_JOINTS, RobotParams
from runtime.config import RuntimeConfig


def quat_exp_body(q_wxyz: np.ndarray, rotation_vector_B: np.ndarray) -> np.ndarray:
    """``q ⊗ exp(θ/2)``: turn attitude ``q`` (wxyz) by the body-frame rotation vector θ ``(..., 3)``."""
    angle = np.linalg.norm(rotation_vector_B, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(x)/x with its limit at 0.
    k = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 1e-12, angle, 1.0), 0.5)
    dq = np.concatenate((np.cos(half), k * rotation_vector_B), axis=-1)
    out = quat_multiply(q_wxyz, dq)
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def _rot(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("...ab,...b->...a", R, v)


def _batched_state(state: PlantState) -> tuple[PlantState, bool]:
    phi = check_array("joint_angles", state.joint_angles, (N_JOINTS,))
    single = phi.ndim == 1
    if phi.ndim > 2:
        raise ValueError(f"joint_angles: expected (7,) or (N, 7), got {phi.shape}")
    n = 1 if single else phi.shape[0]
    r0 = np.broadcast_to(check_array("base_position", state.base_position, (3,)), (n, 3)).astype(float)
    q = np.broadcast_to(check_array("base_quaternion_wxyz", state.base_quaternion_wxyz, (4,)), (n, 4)).astype(float)
    return PlantState(r0, q / np.linalg.norm(q, axis=-1, keepdims=True), np.atleast_2d(phi).astype(float)), single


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


class StateEstimator:
    """Kalman filter per joint with a known input, and the base re-derived from the model.

    ``initial_state`` is a :class:`plant.dynamics.PlantState`, single ``(7,)`` or batched
    ``(N, 7)``; estimates are always batched ``(N, ·)``.
    """

    def __init__(self, initial_state: PlantState, dt: float, config: RuntimeConfig = RuntimeConfig(),
                 params: RobotParams = DEFAULT_PARAMS) -> None:
        if not dt > 0:
            raise ValueError(f"dt: expected a positive step, got {dt}")
        state, self.single = _batched_state(initial_state)
        self.dt = float(dt)
        self.config = config
        self.params = params
        self.num_runs = state.joint_angles.shape[0]
        self.R_meas = config.measurement_noise_std ** 2
        self.Q = config.process_noise_std ** 2
        p0 = (config.initial_std if config.initial_std is not None else config.measurement_noise_std) ** 2
        self.phi = state.joint_angles.copy()
        self.P = np.full_like(self.phi, p0)
        self.quat = state.base_quaternion_wxyz.copy()
        self.arm = arm_kinematics_B(self.phi, params)
        self.com = state.base_position + _rot(quat_to_rotation(self.quat), self.arm.com)
        self._com_count = np.ones(self.num_runs)
        self.rejections = np.zeros(self.phi.shape, dtype=np.int64)
        self.state = state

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
        cfg = self.config
        idx = self._rows(rows)
        n = self.num_runs if idx is None else idx.size
        u = np.zeros((n, N_JOINTS)) if commanded_rates is None else np.broadcast_to(
            check_array("commanded_rates", commanded_rates, (N_JOINTS,)), (n, N_JOINTS))
        # Validate the whole measurement before anything changes.
        qm = r0m = None
        if base_quaternion_wxyz is not None:
            qm = np.broadcast_to(check_array("base_quaternion_wxyz", base_quaternion_wxyz, (4,)), (n, 4))
            norm = np.linalg.norm(qm, axis=-1, keepdims=True)
            if np.any(np.abs(norm - 1.0) > 1e-3):
                raise ValueError(f"base_quaternion_wxyz: expected unit quaternions (norm 1 ± 1e-3), got {norm.ravel()}")
            qm = qm / norm
        if base_position is not None:
            r0m = np.broadcast_to(check_array("base_position", base_position, (3,)), (n, 3))
        if joint_angles is None:
            present = np.zeros((n, N_JOINTS), dtype=bool)
            z = None
        else:
            try:
                z = np.asarray(joint_angles, dtype=float)
            except (TypeError, ValueError):
                raise ValueError(f"joint_angles: expected numbers of shape ({n}, 7)") from None
            if z.shape not in ((N_JOINTS,), (n, N_JOINTS)):
                raise ValueError(f"joint_angles: expected shape ({n}, 7), got {z.shape}")
            z = np.broadcast_to(z, (n, N_JOINTS))
            present = _row_mask("joint_mask", joint_mask, n, N_JOINTS)
            if not np.all(np.isfinite(z[present])):
                raise ValueError("joint_angles: expected finite values where the mask marks a measurement present")
        take = (lambda x: x) if idx is None else (lambda x: x[idx])  # noqa: E731
        phi0, P0, quat0, com0 = take(self.phi), take(self.P), take(self.quat), take(self.com)
        # Predict with the known command.
        phi_pred = phi0 + self.dt * u
        P_pred = P0 + self.Q
        omega_start = None if qm is not None else np.einsum("nij,nj->ni", take(self.arm.H_base__B)[:, 3:, :], u)
        # Correct with the measurement, behind the innovation gate.
        z = phi_pred if z is None else np.where(present, z, phi_pred)
        y = z - phi_pred
        S = P_pred + self.R_meas
        rejected = present & (np.abs(y) > cfg.gate_sigma * np.sqrt(S))
        accepted = present & ~rejected
        K = np.where(accepted, P_pred / S, 0.0)
        phi = phi_pred + K * y
        P = (1.0 - K) * P_pred
        rej = take(self.rejections)
        rej = np.where(rejected, rej + 1, np.where(accepted, 0, rej))
        reinit = rej >= cfg.max_rejections
        phi = np.where(reinit, z, phi)
        P = np.where(reinit, self.R_meas, P)
        rej[reinit] = 0
        arm = arm_kinematics_B(phi, self.params)
        # Base attitude: measured, or propagated with the model's base rate (Eq. 12).
        if qm is not None:
            quat = qm
        else:
            assert omega_start is not None
            omega_end = np.einsum("nij,nj->ni", arm.H_base__B[:, 3:, :], u)
            quat = quat_exp_body(quat0, 0.5 * (omega_start + omega_end) * self.dt)
        c_g = _rot(quat_to_rotation(quat), arm.com)
        # Base position from the conserved system CoM, refined by measured base positions.
        com = com0
        if r0m is not None:
            count = take(self._com_count) + 1.0
            gain = np.maximum(1.0 / count, cfg.com_gain_min)[:, None]
            com = com0 + gain * (r0m + c_g - com0)
        r0 = com - c_g
        if idx is None:
            self.phi, self.P, self.quat, self.com, self.rejections, self.arm = phi, P, quat, com, rej, arm
            if r0m is not None:
                self._com_count = count
            self.state = PlantState(r0, quat, phi)
        else:
            def put(full: np.ndarray, part: np.ndarray) -> np.ndarray:
                out = full.copy()  # never write into arrays handed out with an earlier estimate
                out[idx] = part
                return out

            self.phi, self.P, self.quat = put(self.phi, phi), put(self.P, P), put(self.quat, quat)
            self.com, self.rejections = put(self.com, com), put(self.rejections, rej)
            if r0m is not None:
                self._com_count = put(self._com_count, count)
            self.arm = ArmKinematicsB(**{f.name: put(getattr(self.arm, f.name), getattr(arm, f.name))
                                         for f in dataclasses.fields(ArmKinematicsB)})
            self.state = PlantState(put(self.state.base_position, r0), self.quat, self.phi)
        return Estimate(PlantState(r0, quat, phi), arm, np.sqrt(P), accepted, rejected, ~present, reinit)

    def _rows(self, rows: ArrayLike | None) -> np.ndarray | None:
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
