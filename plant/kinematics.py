"""Kinematics of the free-floating manipulator, vectorised over leading batch axes.

Frames: ``I`` inertial, ``B`` base (origin at the base CoM). Jacobians map the 7 joint
rates of joints 2..8 to twists with rows ``[v; ω]``. Every function accepts any number
of leading batch dimensions: ``joint_angles`` of shape ``(..., 7)``.

The free-floating model (Eqs. 8–12): with zero linear and angular momentum, the base
twist is a linear function of the joint rates, ``[v_0; ω_0] = H_base @ φ̇``, and the
end-effector twist is ``[v_e; ω_e] = J_gen_E @ φ̇`` (the generalized Jacobian).
Both depend only on the joint angles when expressed in ``B``; expressed in ``I`` they are
rotated by the base attitude ``R_I_B``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant.params import DEFAULT_PARAMS, N_JOINTS, N_LINKS, RobotParams


def check_array(name: str, value: object, tail: tuple[int, ...]) -> np.ndarray:
    """Return ``value`` as a float array of shape ``(..., *tail)`` or raise ``ValueError``.

    The error names the argument, the expected shape and what was wrong.
    """
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected numbers of shape (..., {', '.join(map(str, tail))}), "
                         f"got {type(value).__name__} ({exc})") from None
    if arr.ndim < len(tail) or arr.shape[arr.ndim - len(tail):] != tail:
        want = "(..., " + ", ".join(map(str, tail)) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite values, got NaN or infinity in {arr.tolist()}")
    return arr


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis (broadcasting), faster than ``np.cross`` for small arrays."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0), axis=-1)


def skew(v: np.ndarray) -> np.ndarray:
    """The cross-product matrix of Eq. (7): ``skew(v) @ x == v × x``; shape ``(..., 3, 3)``."""
    z = np.zeros_like(v[..., 0])
    return np.stack(
        (
            np.stack((z, -v[..., 2], v[..., 1]), axis=-1),
            np.stack((v[..., 2], z, -v[..., 0]), axis=-1),
            np.stack((-v[..., 1], v[..., 0], z), axis=-1),
        ),
        axis=-2,
    )


def quat_to_rotation(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix ``R_I_B`` of a unit quaternion (order ``wxyz``), shape ``(..., 3, 3)``."""
    w, x, y, z = (q_wxyz[..., i] for i in range(4))
    return np.stack(
        (
            np.stack((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)), -1),
            np.stack((2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)), -1),
            np.stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)), -1),
        ),
        axis=-2,
    )


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a ⊗ b`` of quaternions in ``wxyz`` order."""
    aw, ax, ay, az = (a[..., i] for i in range(4))
    bw, bx, by, bz = (b[..., i] for i in range(4))
    return np.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        axis=-1,
    )


def rotation_angle_of_quat(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation angle (rad) of a unit quaternion ``wxyz`` relative to identity, shape ``(...)``."""
    return 2.0 * np.arctan2(np.linalg.norm(q_wxyz[..., 1:], axis=-1), np.abs(q_wxyz[..., 0]))


@dataclass(frozen=True)
class ArmKinematicsB:
    """Kinematics of the arm expressed in the base frame ``B`` (origin at the base CoM).

    Shapes carry the batch axes first. Link ``k`` (1..8) is index ``k-1``; joint ``j``
    (2..8) is column ``j-2`` of the Jacobians.
    """

    link_rotations: np.ndarray
    """``R_B_Lk`` of links 1..8, ``(..., 8, 3, 3)``."""
    joint_positions: np.ndarray
    """Joints 1..8 then the end-effector tip, ``(..., 9, 3)``, m."""
    link_coms: np.ndarray
    """Centres of mass of links 1..8, ``(..., 8, 3)``, m."""
    joint_axes: np.ndarray
    """Unit axes of joints 2..8, ``(..., 7, 3)``."""
    com: np.ndarray
    """System CoM ``r_g`` relative to the base CoM, ``(..., 3)``, m."""
    H_base__B: np.ndarray
    """Base twist per joint rate, rows ``[v_0; ω_0]``, ``(..., 6, 7)`` (Eq. 12, upper block)."""
    J_E__B: np.ndarray
    """Fixed-base end-effector Jacobian ``J_φ`` (Eq. 6), rows ``[v_e; ω_e]``, ``(..., 6, 7)``."""
    J_gen_E__B: np.ndarray
    """Generalized end-effector Jacobian (Eq. 12, lower block), ``(..., 6, 7)``."""

    @property
    def ee_position(self) -> np.ndarray:
        """End-effector tip relative to the base CoM, ``(..., 3)``."""
        return self.joint_positions[..., 8, :]

    @property
    def ee_direction(self) -> np.ndarray:
        """Pointing vector of the end-effector (axis of link 8), ``(..., 3)``."""
        return self.link_rotations[..., 7, :, 1]


def arm_kinematics_B(
    joint_angles: np.ndarray, params: RobotParams = DEFAULT_PARAMS, *, jacobians: bool = True
) -> ArmKinematicsB:
    """Forward kinematics, the system CoM and the Jacobians of Eqs. (1)–(12) in ``B``.

    ``joint_angles``: ``(..., 7)`` rad, joints 2..8. The base is at the origin of ``B`` with
    identity attitude; move the result into ``I`` with :func:`to_inertial`.
    """
    q = np.asarray(joint_angles, dtype=float)
    batch = q.shape[:-1]
    c, s = np.cos(q), np.sin(q)
    # Elementary rotations of joints 2..8 about their reference axes, all at once.
    k, a, i1, i2 = params.rotation_index
    Rj = np.zeros(batch + (N_JOINTS, 3, 3))
    Rj[..., k, a, a] = 1.0
    Rj[..., k, i1, i1] = c
    Rj[..., k, i2, i2] = c
    Rj[..., k, i2, i1] = s
    Rj[..., k, i1, i2] = -s
    R = np.empty(batch + (N_LINKS, 3, 3))
    R[..., 0, :, :] = np.eye(3)  # link 1 is fixed to the base
    R[..., 1, :, :] = Rj[..., 0, :, :]
    for j in range(1, N_JOINTS):
        R[..., j + 1, :, :] = R[..., j, :, :] @ Rj[..., j, :, :]
    dirs = R[..., :, :, 1]  # link axes (reference direction +y), (..., 8, 3)
    L = params.lengths
    steps = L[:, None] * dirs
    joints = np.empty(batch + (N_LINKS + 1, 3))
    joints[..., 0, :] = params.mount_point_B
    np.cumsum(steps, axis=-2, out=joints[..., 1:, :])
    joints[..., 1:, :] += joints[..., :1, :]
    coms = joints[..., :N_LINKS, :] + 0.5 * steps  # Eq. (1): a_j = b_j = L_j / 2
    axes = R[..., np.arange(1, N_LINKS), :, params.axis_index]  # (7, ..., 3): own-axis column
    axes = np.moveaxis(axes, 0, -2)  # (..., 7, 3)
    m = params.masses
    M = params.total_mass
    mc = m[:, None] * coms
    com = mc.sum(axis=-2) / M
    if not jacobians:
        nan = np.empty(batch + (6, N_JOINTS))
        nan.fill(np.nan)
        return ArmKinematicsB(R, joints, coms, axes, com, nan, nan, nan)

    p_j = joints[..., 1:N_LINKS, :]  # positions of joints 2..8, (..., 7, 3)
    # Reverse cumulative sums over the links moved by joint j (links j..8, index >= j-1).
    rev_m = params.rev_masses  # (7,)
    rev_mc = np.cumsum(mc[..., ::-1, :], axis=-2)[..., ::-1, :]  # Σ_{i≥k} m_i c_i, (..., 8, 3)
    RI = R @ params.inertias_ref
    inertia = RI @ np.swapaxes(R, -1, -2)  # I_i in B, (..., 8, 3, 3)
    mcc = mc[..., :, None] * coms[..., None, :]  # m_i c_i c_i^T
    # I_i - m_i c_i c_i^T and its reverse sum; the trace term m_i |c_i|^2 separately.
    K = inertia - mcc
    rev_K = np.cumsum(K[..., ::-1, :, :], axis=-3)[..., ::-1, :, :]
    mc2 = (mc * coms).sum(-1)  # m_i |c_i|^2, (..., 8)
    rev_mc2 = np.cumsum(mc2[..., ::-1], axis=-1)[..., ::-1]
    W1 = rev_mc[..., 1:, :]  # links moved by joint j, (..., 7, 3)
    # Eq. (10): J_Pφ columns z_j × Σ_i m_i (c_i - p_j).
    J_Pphi = cross(axes, W1 - rev_m[:, None] * p_j)  # (..., 7, 3)
    # Eq. (10): P_φ columns Σ_i (I_i z_j + m_i c_i × (z_j × (c_i - p_j)))
    #   = (Σ I_i - Σ m_i c_i c_i^T) z_j + z_j (Σ m_i |c_i|^2 - W1·p_j) + p_j (W1·z_j).
    P_phi = (
        (rev_K[..., 1:, :, :] @ axes[..., None])[..., 0]
        + axes * (rev_mc2[..., 1:] - (W1 * p_j).sum(-1))[..., None]
        + p_j * (W1 * axes).sum(-1)[..., None]
    )  # (..., 7, 3), angular momentum about the base CoM per joint rate
    # System inertia about the base CoM (P_ω of Eq. 9) and, by the parallel-axis
    # theorem, about the system CoM: A = I_w + M c̃_g c̃_g = I_w + M (c c^T - |c|^2 E).
    eye = np.eye(3)
    cc = com[..., :, None] * com[..., None, :]
    A = (params.base_inertia + rev_K[..., 0, :, :] + M * cc
         + (rev_mc2[..., 0] - M * (com * com).sum(-1))[..., None, None] * eye)
    # Zero momentum (Eq. 9 = 0), solved by the Schur complement of the linear block:
    #   v_0 = c_g × ω_0 - J_Pφ φ̇ / M,  A ω_0 = -(P_φ - c_g × J_Pφ) φ̇.
    rhs = P_phi - cross(com[..., None, :], J_Pphi)  # (..., 7, 3)
    w_cols = -np.linalg.solve(A[..., None, :, :], rhs[..., :, :, None])[..., 0]  # ω_0 per joint, (..., 7, 3)
    v_cols = cross(com[..., None, :], w_cols) - J_Pphi / M
    H_base = np.swapaxes(np.concatenate((v_cols, w_cols), axis=-1), -1, -2)
    # Eq. (6): fixed-base Jacobian of the end-effector tip.
    p_e = joints[..., N_LINKS, :]
    Jv_cols = cross(axes, p_e[..., None, :] - p_j)
    J_fixed = np.swapaxes(np.concatenate((Jv_cols, axes), axis=-1), -1, -2)
    # Eq. (12): v_e = v_0 + ω_0 × p_e + J_v φ̇,  ω_e = ω_0 + J_w φ̇.
    ve_cols = v_cols + cross(w_cols, p_e[..., None, :]) + Jv_cols
    J_gen = np.swapaxes(np.concatenate((ve_cols, w_cols + axes), axis=-1), -1, -2)
    return ArmKinematicsB(R, joints, coms, axes, com, H_base, J_fixed, J_gen)


def rotate_twist_map(R_I_B: np.ndarray, J__B: np.ndarray) -> np.ndarray:
    """Express a ``(..., 6, 7)`` twist map with rows ``[v; ω]`` given in ``B`` in ``I``."""
    return np.concatenate((R_I_B @ J__B[..., :3, :], R_I_B @ J__B[..., 3:, :]), axis=-2)


def base_position_from_com(com_I: np.ndarray, R_I_B: np.ndarray, com__B: np.ndarray) -> np.ndarray:
    """Base CoM position ``r_0`` for a system CoM ``r_g`` in I: ``r_0 = r_g - R_I_B c_g``."""
    return com_I - np.einsum("...ab,...b->...a", R_I_B, com__B)


def system_com(
    joint_angles: np.ndarray, base_position: np.ndarray, base_quaternion_wxyz: np.ndarray,
    params: RobotParams = DEFAULT_PARAMS,
) -> np.ndarray:
    """System CoM ``r_g`` in I, ``(..., 3)``."""
    kin = arm_kinematics_B(joint_angles, params, jacobians=False)
    R = quat_to_rotation(np.asarray(base_quaternion_wxyz, float))
    return np.asarray(base_position, float) + np.einsum("...ab,...b->...a", R, kin.com)


def momentum(
    joint_angles: np.ndarray,
    base_position: np.ndarray,
    base_quaternion_wxyz: np.ndarray,
    base_linear_velocity: np.ndarray,
    base_angular_velocity: np.ndarray,
    joint_rates: np.ndarray,
    params: RobotParams = DEFAULT_PARAMS,
) -> tuple[np.ndarray, np.ndarray]:
    """Linear momentum P and angular momentum H about the origin of I, Eq. (8).

    Built body by body from Eqs. (2)–(3), independently of the Jacobians of Eq. (12), so it
    checks them. All vectors in I; returns ``(P, H)``, each ``(..., 3)``.
    """
    kin = arm_kinematics_B(joint_angles, params, jacobians=False)
    R = quat_to_rotation(np.asarray(base_quaternion_wxyz, float))
    r0 = np.asarray(base_position, float)
    v0 = np.asarray(base_linear_velocity, float)
    w0 = np.asarray(base_angular_velocity, float)
    qd = np.asarray(joint_rates, float)
    rot = lambda x: np.einsum("...ab,...kb->...ka", R, x)  # noqa: E731
    coms = r0[..., None, :] + rot(kin.link_coms)  # r_i, (..., 8, 3)
    joints = r0[..., None, :] + rot(kin.joint_positions[..., 1:8, :])  # p_j of joints 2..8
    axes = rot(kin.joint_axes)  # z_j in I
    v = np.broadcast_to(v0[..., None, :], coms.shape) + cross(w0[..., None, :], coms - r0[..., None, :])
    w = np.broadcast_to(w0[..., None, :], coms.shape).copy()
    v = v.copy()
    for i in range(N_LINKS):  # Eq. (2), (3): joint j moves links i >= j
        for j in range(min(i, N_JOINTS)):
            v[..., i, :] += cross(axes[..., j, :], coms[..., i, :] - joints[..., j, :]) * qd[..., j, None]
            w[..., i, :] += axes[..., j, :] * qd[..., j, None]
    m = params.masses
    P = params.base_mass * v0 + (m[:, None] * v).sum(-2)
    inertia_I = R[..., None, :, :] @ (kin.link_rotations @ params.inertias_ref @ np.swapaxes(kin.link_rotations, -1, -2)) @ np.swapaxes(R, -1, -2)[..., None, :, :]
    I0 = R @ params.base_inertia @ np.swapaxes(R, -1, -2)
    H = (
        np.einsum("...ab,...b->...a", I0, w0)
        + params.base_mass * cross(r0, v0)
        + (np.einsum("...iab,...ib->...ia", inertia_I, w) + m[:, None] * cross(coms, v)).sum(-2)
    )
    return P, H
