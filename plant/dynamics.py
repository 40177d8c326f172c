"""State of the free-floating system and its integration under commanded joint rates.

The state is ``(base_position r_0 in I, base attitude q_IB as a unit quaternion wxyz,
joint angles φ of joints 2..8)``; the joint rates are the input, held constant over a
step (zero-order hold, as a rate-controlled arm is commanded).

Integration, exact where the physics allows it:

* joint angles: ``φ(t + h) = φ + h φ̇`` (exact for a held rate);
* attitude: ``q̇_IB = ½ q_IB ⊗ (0, ω_0^B(φ(t)))`` with ``ω_0^B`` from the generalized
  Jacobian, which depends on the joint angles only; classical RK4 over the known joint
  path ``φ(t)``, then renormalised (error measured in ``bench/`` and in the tests);
* base position: zero linear momentum keeps the system CoM fixed, so ``r_0`` follows from
  the CoM: ``r_0 = r_g - R_I_B c_g(φ)``; the CoM therefore does not drift at all.

Production path: :func:`kinematics` and :func:`step` run the compiled kernels of
:mod:`plant.kernels`; :func:`kinematics_reference` and :func:`step_reference` are the NumPy
reference the tests hold them to.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from plant import kernels
from plant.kinematics import (
    ArmKinematicsB,
    arm_kinematics_B,
    arm_kinematics_B_reference,
    base_position_from_com,
    check_array,
    check_quaternion,
    quat_multiply,
    quat_to_rotation_reference,
    rotate_points,
    rotate_twist_map,
    rotate_vector,
)
from plant.params import DEFAULT_PARAMS, N_JOINTS, N_LINKS, RobotParams


@dataclass(frozen=True)
class PlantState:
    """One state (or a batch of states) of the free-floating system, all in I."""

    base_position: np.ndarray
    """Base CoM ``r_0`` in I, ``(..., 3)``, m."""
    base_quaternion_wxyz: np.ndarray
    """Base attitude ``q_IB`` (rotates B into I), unit quaternion ``wxyz``, ``(..., 4)``."""
    joint_angles: np.ndarray
    """Angles of joints 2..8, ``(..., 7)``, rad."""

    @classmethod
    def checked(cls, base_position: object, base_quaternion_wxyz: object, joint_angles: object) -> PlantState:
        """Build a state from user input, raising ``ValueError`` that names the field on wrong
        shapes, non-finite values or a quaternion that is not unit (:func:`check_quaternion`)."""
        r0 = check_array("base_position", base_position, (3,))
        q = check_quaternion("base_quaternion_wxyz", base_quaternion_wxyz)
        phi = check_array("joint_angles", joint_angles, (N_JOINTS,))
        return cls(r0, q, phi)

    @classmethod
    def at_rest(cls, joint_angles: np.ndarray, base_position: np.ndarray | tuple[float, ...]) -> PlantState:
        """The states ``(n, ...)`` in which runs start: the base's CoM at ``base_position`` ``(3,)`` with
        the identity attitude, the arm at ``joint_angles`` ``(n, 7)``."""
        phi = np.array(joint_angles, dtype=float)
        n = phi.shape[0]
        return cls(np.tile(np.asarray(base_position, float), (n, 1)), np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)), phi)

    def take(self, rows: np.ndarray) -> PlantState:
        """The states of these rows of a batch (an index array or a boolean mask)."""
        return PlantState(self.base_position[rows], self.base_quaternion_wxyz[rows], self.joint_angles[rows])

    @classmethod
    def concatenate(cls, states: list[PlantState]) -> PlantState:
        """The batches ``states`` (each ``(n_i, ...)``) as one, in order: :meth:`take`'s inverse."""
        return cls(*(np.concatenate([getattr(s, f.name) for s in states]) for f in fields(cls)))


def batched_state(state: PlantState) -> tuple[PlantState, bool]:
    """The checked boundary form of a state given by a caller: ``(state with (N, ...) float
    arrays, single)``, ``single`` when the joint angles were one run ``(7,)``.

    Every field is checked as in :meth:`PlantState.checked` (``ValueError`` naming the field);
    base position and attitude broadcast over the runs.
    """
    checked = PlantState.checked(state.base_position, state.base_quaternion_wxyz, state.joint_angles)
    phi = checked.joint_angles
    if phi.ndim > 2:
        raise ValueError(f"joint_angles: expected (7,) or (N, 7), got {phi.shape}")
    single = phi.ndim == 1
    n = 1 if single else phi.shape[0]
    return PlantState(_runs(checked.base_position, n), _runs(checked.base_quaternion_wxyz, n),
                      phi.reshape(1, N_JOINTS).copy() if single else phi.copy()), single


def _runs(x: np.ndarray, n: int) -> np.ndarray:
    """A checked float field ``(width,)`` or ``(N, width)`` as a new ``(n, width)`` array."""
    return x.reshape(1, -1).repeat(n, axis=0) if x.ndim == 1 else np.broadcast_to(x, (n, x.shape[-1])).copy()


@dataclass(frozen=True)
class Kinematics:
    """Kinematics of a state in I (see :class:`plant.kinematics.ArmKinematicsB` for B)."""

    arm: ArmKinematicsB
    """The same quantities in B."""
    R_I_B: np.ndarray
    """Base attitude as a rotation matrix, ``(..., 3, 3)``."""
    joint_positions: np.ndarray
    """Joints 1..8 and the tip in I, ``(..., 9, 3)``."""
    joint_axes: np.ndarray
    """Axes of joints 2..8 in I, ``(..., 7, 3)``."""
    link_coms: np.ndarray
    """CoMs of links 1..8 in I, ``(..., 8, 3)``."""
    ee_position: np.ndarray
    """End-effector tip ``p_e`` in I, ``(..., 3)``."""
    ee_direction: np.ndarray
    """End-effector pointing vector in I, ``(..., 3)``."""
    com: np.ndarray
    """System CoM ``r_g`` in I, ``(..., 3)``."""
    H_base__I: np.ndarray
    """Base twist ``[v_0; ω_0]`` in I per joint rate, ``(..., 6, 7)``."""
    J_gen_E__I: np.ndarray
    """Generalized Jacobian of the end-effector, rows ``[v_e; ω_e]`` in I, ``(..., 6, 7)``."""
    J_E__I: np.ndarray
    """Fixed-base Jacobian of the end-effector (Eq. 6) in I, ``(..., 6, 7)``."""


def _flat(x: np.ndarray, batch: tuple[int, ...], tail: tuple[int, ...]) -> np.ndarray:
    """``x`` broadcast to ``batch + tail`` as C-contiguous float rows ``(N, *tail)`` for a kernel."""
    return kernels.rows(x, batch, tail)


def _arm_rows(arm: ArmKinematicsB, batch: tuple[int, ...]) -> tuple[np.ndarray, ...]:
    return (_flat(arm.link_rotations, batch, (N_LINKS, 3, 3)), _flat(arm.joint_positions, batch, (N_LINKS + 1, 3)),
            _flat(arm.link_coms, batch, (N_LINKS, 3)), _flat(arm.joint_axes, batch, (N_JOINTS, 3)),
            _flat(arm.com, batch, (3,)), _flat(arm.H_base__B, batch, (6, N_JOINTS)),
            _flat(arm.J_E__B, batch, (6, N_JOINTS)), _flat(arm.J_gen_E__B, batch, (6, N_JOINTS)))


def kinematics(state: PlantState, params: RobotParams = DEFAULT_PARAMS, arm: ArmKinematicsB | None = None) -> Kinematics:
    """All kinematic quantities of ``state`` in I (pass ``arm`` to reuse a B-frame result); compiled
    (:func:`kinematics_reference`). Finite state required (``ValueError`` naming the field)."""
    if arm is None:
        arm = arm_kinematics_B(state.joint_angles, params)
    r0, q = np.asarray(state.base_position), np.asarray(state.base_quaternion_wxyz)
    batch = np.broadcast_shapes(r0.shape[:-1], q.shape[:-1], arm.com.shape[:-1])
    out = kernels.in_inertial_frame(_flat(r0, batch, (3,)), _flat(q, batch, (4,)), *_arm_rows(arm, batch))
    R, joints, axes, coms, pe, ne, com, H, Jg, Jf = (x.reshape(batch + x.shape[1:]) for x in out)
    if arm.com.shape[:-1] != batch:
        arm = ArmKinematicsB(*(np.broadcast_to(getattr(arm, f), batch + getattr(arm, f).shape[arm.com.ndim - 1:])
                               for f in ("link_rotations", "joint_positions", "link_coms", "joint_axes", "com",
                                         "H_base__B", "J_E__B", "J_gen_E__B")))
    return Kinematics(arm=arm, R_I_B=R, joint_positions=joints, joint_axes=axes, link_coms=coms, ee_position=pe,
                      ee_direction=ne, com=com, H_base__I=H, J_gen_E__I=Jg, J_E__I=Jf)


def kinematics_reference(state: PlantState, params: RobotParams = DEFAULT_PARAMS,
                         arm: ArmKinematicsB | None = None) -> Kinematics:
    """NumPy reference of :func:`kinematics`."""
    if arm is None:
        arm = arm_kinematics_B_reference(state.joint_angles, params)
    R = quat_to_rotation_reference(state.base_quaternion_wxyz)
    r0 = state.base_position
    joints = r0[..., None, :] + rotate_points(R, arm.joint_positions)
    return Kinematics(
        arm=arm,
        R_I_B=R,
        joint_positions=joints,
        joint_axes=rotate_points(R, arm.joint_axes),
        link_coms=r0[..., None, :] + rotate_points(R, arm.link_coms),
        ee_position=joints[..., 8, :],
        ee_direction=rotate_vector(R, arm.ee_direction),
        com=r0 + rotate_vector(R, arm.com),
        H_base__I=rotate_twist_map(R, arm.H_base__B),
        J_gen_E__I=rotate_twist_map(R, arm.J_gen_E__B),
        J_E__I=rotate_twist_map(R, arm.J_E__B),
    )


def _attitude_rate(q_wxyz: np.ndarray, omega_B: np.ndarray) -> np.ndarray:
    pure = np.concatenate((np.zeros(omega_B.shape[:-1] + (1,)), omega_B), axis=-1)
    return 0.5 * quat_multiply(q_wxyz, pure)


def step(
    state: PlantState,
    joint_rates: np.ndarray,
    dt: float,
    params: RobotParams = DEFAULT_PARAMS,
    arm_start: ArmKinematicsB | None = None,
) -> tuple[PlantState, ArmKinematicsB]:
    """Advance ``state`` by ``dt`` seconds under constant ``joint_rates`` ``(..., 7)`` rad/s.

    Returns the new state and its B-frame kinematics (pass it back as ``arm_start`` of the
    next step to save one evaluation). Zero momentum is assumed, as in Eq. (12). Compiled
    (:func:`step_reference`); non-finite rates or state raise ``ValueError`` naming them.
    """
    qd_in = np.asarray(joint_rates, dtype=float)
    phi_in = np.asarray(state.joint_angles, dtype=float)
    r0_in, q_in = np.asarray(state.base_position, dtype=float), np.asarray(state.base_quaternion_wxyz, dtype=float)
    batch = np.broadcast_shapes(phi_in.shape[:-1], qd_in.shape[:-1], r0_in.shape[:-1], q_in.shape[:-1])
    phi = _flat(phi_in, batch, (N_JOINTS,))
    pv = kernels.packed_params(params)
    if arm_start is None:
        start = kernels.arm_kinematics(phi, pv)
        H0, com0 = start[5], start[4]
    else:
        H0, com0 = _flat(arm_start.H_base__B, batch, (6, N_JOINTS)), _flat(arm_start.com, batch, (3,))
    r0, q, phi_end, end = kernels.integrate(
        _flat(r0_in, batch, (3,)), _flat(q_in, batch, (4,)), phi, _flat(qd_in, batch, (N_JOINTS,)), float(dt),
        H0, com0, pv)
    R, joints, coms, z, com, H, Jf, Jg = (x.reshape(batch + x.shape[1:]) for x in end)
    return (PlantState(r0.reshape(batch + (3,)), q.reshape(batch + (4,)), phi_end.reshape(batch + (N_JOINTS,))),
            ArmKinematicsB(R, joints, coms, z, com, H, Jf, Jg))


def step_reference(
    state: PlantState,
    joint_rates: np.ndarray,
    dt: float,
    params: RobotParams = DEFAULT_PARAMS,
    arm_start: ArmKinematicsB | None = None,
) -> tuple[PlantState, ArmKinematicsB]:
    """NumPy reference of :func:`step`."""
    qd = np.asarray(joint_rates, dtype=float)
    phi = state.joint_angles
    if arm_start is None:
        arm_start = arm_kinematics_B_reference(phi, params)
    arm_mid = arm_kinematics_B_reference(phi + 0.5 * dt * qd, params)
    arm_end = arm_kinematics_B_reference(phi + dt * qd, params)
    def omega_0__B(arm: ArmKinematicsB) -> np.ndarray:  # Eq. (12), angular rows of H_base in B
        return np.einsum("...ij,...j->...i", arm.H_base__B[..., 3:, :], qd)

    w0, w1, w2 = omega_0__B(arm_start), omega_0__B(arm_mid), omega_0__B(arm_end)
    q = state.base_quaternion_wxyz
    k1 = _attitude_rate(q, w0)
    k2 = _attitude_rate(q + 0.5 * dt * k1, w1)
    k3 = _attitude_rate(q + 0.5 * dt * k2, w1)
    k4 = _attitude_rate(q + dt * k3, w2)
    q_new = q + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    q_new = q_new / np.linalg.norm(q_new, axis=-1, keepdims=True)
    # The system CoM is fixed (zero linear momentum): recover r_0 from it.
    com_I = state.base_position + rotate_vector(quat_to_rotation_reference(q), arm_start.com)
    r0_new = base_position_from_com(com_I, quat_to_rotation_reference(q_new), arm_end.com)
    return PlantState(r0_new, q_new, phi + dt * qd), arm_end


def base_velocity(kin: Kinematics, joint_rates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Base linear and angular velocity in I under ``joint_rates``: ``(v_0, ω_0)``."""
    tw = np.einsum("...ij,...j->...i", kin.H_base__I, joint_rates)
    return tw[..., :3], tw[..., 3:]


def ee_velocity(kin: Kinematics, joint_rates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """End-effector linear and angular velocity in I under ``joint_rates``: ``(v_e, ω_e)``."""
    tw = np.einsum("...ij,...j->...i", kin.J_gen_E__I, joint_rates)
    return tw[..., :3], tw[..., 3:]
