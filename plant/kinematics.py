"""Kinematics of the free-floating manipulator, vectorised over leading batch axes.

Frames: ``I`` inertial, ``B`` base (origin at the base CoM). Jacobians map the 7 joint
rates of joints 2..8 to twists with rows ``[v; ω]``. Every function accepts any number
of leading batch dimensions: ``joint_angles`` of shape ``(..., 7)``.

The free-floating model (Eqs. 8–12): with zero linear and angular momentum, the base
twist is a linear function of the joint rates, ``[v_0; ω_0] = H_base @ φ̇``, and the
end-effector twist is ``[v_e; ω_e] = J_gen_E @ φ̇`` (the generalized Jacobian).
Both depend only on the joint angles when expressed in ``B``; expressed in ``I`` they are
rotated by the base attitude ``R_I_B``.

Production path: :func:`arm_pose_B`, :func:`arm_jacobians_B` and :func:`arm_kinematics_B` run the
compiled kernels of :mod:`plant.kernels`. :func:`arm_pose_B_reference` and
:func:`arm_jacobians_B_reference` are the same equations in NumPy: the documented reference the
tests hold the kernels to, called by no production code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import TypeVar

import numpy as np

from plant import kernels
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
    if not (all(map(math.isfinite, arr.tolist())) if arr.ndim == 1 and arr.size <= 16 else np.isfinite(arr).all()):
        raise ValueError(f"{name}: expected finite values, got NaN or infinity in {arr.tolist()}")
    return arr


QUATERNION_NORM_TOLERANCE = 1e-3
"""How far from 1 the norm of a given attitude quaternion may be (float32 sensor data and
rounded JSON both stay far inside it); within it the quaternion is normalised, outside it
refused. The one tolerance of every quaternion check."""


def check_quaternion(name: str, value: object, tol: float = QUATERNION_NORM_TOLERANCE) -> np.ndarray:
    """Return ``value`` as unit quaternions ``(..., 4)`` or raise ``ValueError``.

    Shape and finiteness as :func:`check_array`; the norm must be within ``tol`` of 1 (a zero
    or non-unit quaternion is refused, never normalised into NaN), and the result is normalised.
    """
    q = check_array(name, value, (4,))
    if q.shape == (4,):  # one quaternion (a sensor's): the same arithmetic without the reductions' overhead
        w, x, y, z = q.tolist()
        n1 = math.sqrt(w * w + x * x + y * y + z * z)
        if abs(n1 - 1.0) > tol:
            raise ValueError(f"{name}: expected a unit quaternion (w, x, y, z) with norm 1 ± {tol:g}, got norm {n1:.6g}")
        return q / n1
    norm = np.sqrt(np.add.reduce(q * q, axis=-1))  # np.linalg.norm(q, axis=-1), without its dispatch
    bad = np.abs(norm - 1.0) > tol
    if bad.any():
        found = np.atleast_1d(norm)[np.atleast_1d(bad)]
        raise ValueError(f"{name}: expected a unit quaternion (w, x, y, z) with norm 1 ± {tol:g}, "
                         f"got norm {float(found[0]):.6g}")
    return q / norm[..., None]


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis (broadcasting), faster than ``np.cross`` for small arrays."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0), axis=-1)


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between vectors ``a`` and ``b`` over the last axis, rad in ``[0, π]``; scale-free.

    ``atan2(|a × b|, a · b)`` is accurate near 0 and π, where ``arccos`` of the dot product is not.
    """
    c = cross(a, b)
    return np.arctan2(np.sqrt((c * c).sum(-1)), (a * b).sum(-1))


def rotate_vector(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``R @ v`` for rotations ``(..., 3, 3)`` and vectors ``(..., 3)``."""
    return np.einsum("...ab,...b->...a", R, v)


def rotate_points(R: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``R @ x_k`` for rotations ``(..., 3, 3)`` and a set of vectors ``(..., K, 3)``."""
    return np.einsum("...ab,...kb->...ka", R, x)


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
    """Rotation matrix ``R_I_B`` of a unit quaternion (order ``wxyz``), shape ``(..., 3, 3)`` (compiled;
    :func:`quat_to_rotation_reference`)."""
    q, batch = _rows("base_quaternion_wxyz", q_wxyz, 4)
    return kernels.quat_to_rotation(q).reshape(batch + (3, 3))


def quat_to_rotation_reference(q_wxyz: np.ndarray) -> np.ndarray:
    """NumPy reference of :func:`quat_to_rotation`."""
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


def quat_exp(rotation_vector: np.ndarray) -> np.ndarray:
    """Unit quaternion ``wxyz`` ``(..., 4)`` of the rotation vector θ ``(..., 3)`` (angle ``|θ|`` about
    ``θ/|θ|``): ``(cos(|θ|/2), sin(|θ|/2) θ/|θ|)``, exact at θ = 0."""
    theta = np.asarray(rotation_vector, dtype=float)
    angle = np.linalg.norm(theta, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(|θ|/2)/|θ| with its limit 1/2 at 0.
    k = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 1e-12, angle, 1.0), 0.5)
    return np.concatenate((np.cos(half), k * theta), axis=-1)


def quat_log(q_wxyz: np.ndarray) -> np.ndarray:
    """The rotation vector θ ``(..., 3)`` of the unit quaternion ``wxyz`` ``(..., 4)``, angle in ``[0, π]``
    (``q`` and ``-q`` give the same): the inverse of :func:`quat_exp`, exact at the identity."""
    q = np.asarray(q_wxyz, dtype=float)
    q = np.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    # angle / sin(angle/2) with its limit 2 at 0.
    return np.where(s > 1e-15, angle / np.where(s > 1e-15, s, 1.0), 2.0) * v


def quat_rotate_body(q_wxyz: np.ndarray, rotation_vector_B: np.ndarray) -> np.ndarray:
    """``q ⊗ exp(θ)``: attitude ``q`` (wxyz) turned by the body-frame rotation vector θ ``(..., 3)``,
    renormalised (compiled; :func:`quat_rotate_body_reference`)."""
    q = np.asarray(q_wxyz, dtype=float)
    theta = np.asarray(rotation_vector_B, dtype=float)
    batch = np.broadcast_shapes(q.shape[:-1], theta.shape[:-1])
    if q.shape[-1:] != (4,) or theta.shape[-1:] != (3,):
        raise ValueError(f"quat_rotate_body: expected (..., 4) and (..., 3), got {q.shape} and {theta.shape}")
    return kernels.quat_rotate_body(kernels.rows(q, batch, (4,)), kernels.rows(theta, batch, (3,))).reshape(batch + (4,))


def quat_rotate_body_reference(q_wxyz: np.ndarray, rotation_vector_B: np.ndarray) -> np.ndarray:
    """NumPy reference of :func:`quat_rotate_body`."""
    out = quat_multiply(q_wxyz, quat_exp(rotation_vector_B))
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def rotation_angle_of_quat(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation angle (rad) of a unit quaternion ``wxyz`` relative to identity, shape ``(...)``."""
    return 2.0 * np.arctan2(np.linalg.norm(q_wxyz[..., 1:], axis=-1), np.abs(q_wxyz[..., 0]))


def attitude_change(q_from_wxyz: np.ndarray, q_to_wxyz: np.ndarray) -> np.ndarray:
    """The angle (rad) of the rotation from attitude ``q_from`` to ``q_to`` (unit quaternions ``wxyz``),
    shape ``(...)``: how far a body turned between the two."""
    conj = np.asarray(q_from_wxyz) * np.array([1.0, -1.0, -1.0, -1.0])
    return rotation_angle_of_quat(quat_multiply(np.asarray(q_to_wxyz), conj))


class TurnTracker:
    """How far each of ``n`` bodies has turned from its start attitude.

    After every step, :meth:`update` (some of the bodies, by index) or :meth:`update_where` (a mask of
    all) with their attitudes; then, rad (:func:`attitude_change`), :attr:`net` from the start to the
    latest attitude and :attr:`peak` from the start to the attitude farthest from it so far (the one of
    least ``|q_start · q|``)."""

    def __init__(self, start_wxyz: np.ndarray) -> None:
        self.start = np.array(start_wxyz, dtype=float)
        self.latest = self.start.copy()
        self.farthest = self.start.copy()
        self._nearness = np.ones(self.start.shape[:-1])

    def update(self, rows: np.ndarray, q_wxyz: np.ndarray) -> None:
        """Bodies ``rows`` ``(k,)`` are now at attitudes ``q_wxyz`` ``(k, 4)``."""
        self.latest[rows] = q_wxyz
        dot = np.abs(np.einsum("ij,ij->i", self.start[rows], q_wxyz))
        farther = dot < self._nearness[rows]
        if farther.any():
            moved = rows[farther]
            self._nearness[moved], self.farthest[moved] = dot[farther], q_wxyz[farther]

    def update_where(self, going: np.ndarray, q_wxyz: np.ndarray) -> None:
        """The bodies where ``going`` ``(n,)`` is true are now at their rows of ``q_wxyz`` ``(n, 4)``
        (the others keep theirs): :meth:`update` without indexing, for a batch stepped as a whole."""
        np.copyto(self.latest, q_wxyz, where=going[:, None])
        dot = np.abs(np.einsum("ij,ij->i", self.start, q_wxyz))
        farther = (dot < self._nearness) & going
        if farther.any():
            self._nearness[farther], self.farthest[farther] = dot[farther], q_wxyz[farther]

    @property
    def net(self) -> np.ndarray:
        return attitude_change(self.start, self.latest)

    @property
    def peak(self) -> np.ndarray:
        return attitude_change(self.start, self.farthest)

    def peak_of(self, rows: np.ndarray) -> np.ndarray:
        """:attr:`peak` of bodies ``rows`` ``(k,)`` alone."""
        return attitude_change(self.start[rows], self.farthest[rows])


_Arm = TypeVar("_Arm", bound="ArmPoseB")


@dataclass(frozen=True)
class ArmPoseB:
    """Pose of the arm expressed in the base frame ``B`` (origin at the base CoM).

    Shapes carry the batch axes first. Link ``k`` (1..8) is index ``k-1``.
    """

    link_rotations: np.ndarray
    """``R_B_Lk`` of links 1..8, ``(..., 8, 3, 3)``."""
    joint_positions: np.ndarray
    """Joints 1..8 then the end-effector tip, ``(..., 9, 3)``, m."""
    link_coms: np.ndarray
    """Centres of mass of links 1..8, ``(..., 8, 3)``, m."""
    joint_axes: np.ndarray
    """Unit axes ``z_j`` of joints 2..8, ``(..., 7, 3)``."""
    com: np.ndarray
    """System CoM ``c_g`` relative to the base CoM, ``(..., 3)``, m."""

    @property
    def ee_position(self) -> np.ndarray:
        """End-effector tip relative to the base CoM, ``(..., 3)``."""
        return self.joint_positions[..., 8, :]

    @property
    def ee_direction(self) -> np.ndarray:
        """Pointing vector of the end-effector (axis of link 8), ``(..., 3)``."""
        return self.link_rotations[..., 7, :, 1]

    def take(self: _Arm, rows: np.ndarray) -> _Arm:
        """The same quantities of these rows of a batch (an index array or a boolean mask), of the same class."""
        return type(self)(*(getattr(self, f.name)[rows] for f in fields(self)))


@dataclass(frozen=True)
class ArmKinematicsB(ArmPoseB):
    """The pose plus the Jacobians of Eqs. (6)–(12) in ``B``; joint ``j`` (2..8) is column ``j-2``."""

    H_base__B: np.ndarray
    """Base twist per joint rate, rows ``[v_0; ω_0]``, ``(..., 6, 7)`` (Eq. 12, upper block)."""
    J_E__B: np.ndarray
    """Fixed-base end-effector Jacobian ``J_φ`` (Eq. 6), rows ``[v_e; ω_e]``, ``(..., 6, 7)``."""
    J_gen_E__B: np.ndarray
    """Generalized end-effector Jacobian (Eq. 12, lower block), ``(..., 6, 7)``."""


def _reverse_cumsum(x: np.ndarray, axis: int) -> np.ndarray:
    """``out[k] = Σ_{i ≥ k} x[i]`` along ``axis`` (the bodies moved by a joint are the outer ones)."""
    return np.flip(np.cumsum(np.flip(x, axis), axis=axis), axis)


def _rows(name: str, value: object, width: int) -> tuple[np.ndarray, tuple[int, ...]]:
    """``value`` as C-contiguous float rows ``(N, width)`` for a kernel, and its batch shape."""
    x = value if isinstance(value, np.ndarray) and value.dtype == np.float64 else np.asarray(value, dtype=float)
    if x.ndim < 1 or x.shape[-1] != width:
        raise ValueError(f"{name}: expected shape (..., {width}), got {x.shape}")
    return kernels.rows(x, x.shape[:-1], (width,)), x.shape[:-1]


def arm_pose_B(joint_angles: np.ndarray, params: RobotParams = DEFAULT_PARAMS) -> ArmPoseB:
    """Forward kinematics and the system CoM (Eq. 1) in ``B`` (compiled; :func:`arm_pose_B_reference`).

    ``joint_angles``: ``(..., 7)`` rad, joints 2..8, finite (``ValueError`` otherwise). The base is at
    the origin of ``B`` with identity attitude; move the result into ``I`` with
    :func:`plant.dynamics.kinematics`.
    """
    phi, batch = _rows("joint_angles", joint_angles, N_JOINTS)
    R, joints, coms, z, com = kernels.arm_pose(phi, kernels.packed_params(params))
    return ArmPoseB(R.reshape(batch + (N_LINKS, 3, 3)), joints.reshape(batch + (N_LINKS + 1, 3)),
                    coms.reshape(batch + (N_LINKS, 3)), z.reshape(batch + (N_JOINTS, 3)), com.reshape(batch + (3,)))


def _pose_rows(pose: ArmPoseB) -> tuple[np.ndarray, ...]:
    n = int(np.prod(pose.com.shape[:-1], dtype=np.int64))
    return tuple(kernels.rows(np.reshape(x, (n,) + x.shape[x.ndim - k:]), (n,), x.shape[x.ndim - k:]) for x, k in (
        (pose.link_rotations, 3), (pose.joint_positions, 2), (pose.link_coms, 2), (pose.joint_axes, 2), (pose.com, 1)))


def arm_jacobians_B(pose: ArmPoseB, params: RobotParams = DEFAULT_PARAMS) -> ArmKinematicsB:
    """The Jacobians of Eqs. (6)–(12) in ``B`` at ``pose`` (compiled; :func:`arm_jacobians_B_reference`)."""
    batch = pose.com.shape[:-1]
    H, Jf, Jg = kernels.arm_jacobians(*_pose_rows(pose), kernels.packed_params(params))
    shape = batch + (6, N_JOINTS)
    return ArmKinematicsB(pose.link_rotations, pose.joint_positions, pose.link_coms, pose.joint_axes, pose.com,
                          H.reshape(shape), Jf.reshape(shape), Jg.reshape(shape))


def arm_kinematics_B(joint_angles: np.ndarray, params: RobotParams = DEFAULT_PARAMS) -> ArmKinematicsB:
    """:func:`arm_pose_B` and :func:`arm_jacobians_B` of ``joint_angles`` ``(..., 7)``, in one compiled call."""
    phi, batch = _rows("joint_angles", joint_angles, N_JOINTS)
    R, joints, coms, z, com, H, Jf, Jg = kernels.arm_kinematics(phi, kernels.packed_params(params))
    shape = batch + (6, N_JOINTS)
    return ArmKinematicsB(R.reshape(batch + (N_LINKS, 3, 3)), joints.reshape(batch + (N_LINKS + 1, 3)),
                          coms.reshape(batch + (N_LINKS, 3)), z.reshape(batch + (N_JOINTS, 3)),
                          com.reshape(batch + (3,)), H.reshape(shape), Jf.reshape(shape), Jg.reshape(shape))


def arm_pose_B_reference(joint_angles: np.ndarray, params: RobotParams = DEFAULT_PARAMS) -> ArmPoseB:
    """NumPy reference of :func:`arm_pose_B` (forward kinematics and the system CoM, Eq. 1, in ``B``)."""
    q = np.asarray(joint_angles, dtype=float)
    batch = q.shape[:-1]
    c, s = np.cos(q), np.sin(q)
    # Elementary rotations of joints 2..8 about their reference axes, all at once.
    k, a, i1, i2 = params.rotation_index
    R_joint = np.zeros(batch + (N_JOINTS, 3, 3))
    R_joint[..., k, a, a] = 1.0
    R_joint[..., k, i1, i1] = c
    R_joint[..., k, i2, i2] = c
    R_joint[..., k, i2, i1] = s
    R_joint[..., k, i1, i2] = -s
    R_B_L = np.empty(batch + (N_LINKS, 3, 3))
    R_B_L[..., 0, :, :] = np.eye(3)  # link 1 is fixed to the base
    R_B_L[..., 1, :, :] = R_joint[..., 0, :, :]
    for j in range(1, N_JOINTS):
        R_B_L[..., j + 1, :, :] = R_B_L[..., j, :, :] @ R_joint[..., j, :, :]
    link_dirs = R_B_L[..., :, :, 1]  # link axes (reference direction +y), (..., 8, 3)
    link_vectors = params.lengths[:, None] * link_dirs
    joints = np.empty(batch + (N_LINKS + 1, 3))
    joints[..., 0, :] = params.mount_point_B
    np.cumsum(link_vectors, axis=-2, out=joints[..., 1:, :])
    joints[..., 1:, :] += joints[..., :1, :]
    coms = joints[..., :N_LINKS, :] + 0.5 * link_vectors  # Eq. (1): a_j = b_j = L_j / 2
    z = R_B_L[..., np.arange(1, N_LINKS), :, params.axis_index]  # (7, ..., 3): own-axis column
    z = np.moveaxis(z, 0, -2)  # (..., 7, 3)
    c_g = (params.masses[:, None] * coms).sum(axis=-2) / params.total_mass
    return ArmPoseB(R_B_L, joints, coms, z, c_g)


def arm_jacobians_B_reference(pose: ArmPoseB, params: RobotParams = DEFAULT_PARAMS) -> ArmKinematicsB:
    """NumPy reference of :func:`arm_jacobians_B`: the Jacobians of Eqs. (6)–(12) in ``B`` at ``pose``.

    Names follow the paper: ``J_Pφ`` and ``P_φ`` are the linear and angular momentum of the
    arm per joint rate (Eq. 10), ``P_ω`` the system inertia about the base CoM (Eq. 9).
    """
    R_B_L, joints, coms, z, c_g = pose.link_rotations, pose.joint_positions, pose.link_coms, pose.joint_axes, pose.com
    m, M = params.masses, params.total_mass
    p_j = joints[..., 1:N_LINKS, :]  # positions of joints 2..8, (..., 7, 3)
    m_c = m[:, None] * coms  # m_i c_i, (..., 8, 3)
    inertia = R_B_L @ params.inertias_ref @ np.swapaxes(R_B_L, -1, -2)  # I_i in B, (..., 8, 3, 3)
    # I_i - m_i c_i c_i^T and m_i |c_i|^2, summed over the links i ≥ k moved by joint k.
    inertia_minus_mcc = _reverse_cumsum(inertia - m_c[..., :, None] * coms[..., None, :], axis=-3)
    m_c2 = _reverse_cumsum((m_c * coms).sum(-1), axis=-1)  # Σ m_i |c_i|^2, (..., 8)
    m_moved = params.rev_masses  # Σ m_i over the links moved by joint j, (7,)
    m_c_moved = _reverse_cumsum(m_c, axis=-2)[..., 1:, :]  # Σ m_i c_i over the links moved by joint j, (..., 7, 3)
    # Eq. (10): J_Pφ columns z_j × Σ_i m_i (c_i - p_j).
    J_Pphi = cross(z, m_c_moved - m_moved[:, None] * p_j)  # (..., 7, 3)
    # Eq. (10): P_φ columns Σ_i (I_i z_j + m_i c_i × (z_j × (c_i - p_j)))
    #   = (Σ I_i - Σ m_i c_i c_i^T) z_j + z_j (Σ m_i |c_i|^2 - W·p_j) + p_j (W·z_j),  W = Σ m_i c_i.
    P_phi = (
        (inertia_minus_mcc[..., 1:, :, :] @ z[..., None])[..., 0]
        + z * (m_c2[..., 1:] - (m_c_moved * p_j).sum(-1))[..., None]
        + p_j * (m_c_moved * z).sum(-1)[..., None]
    )  # (..., 7, 3), angular momentum about the base CoM per joint rate
    # System inertia about the base CoM (P_ω of Eq. 9) and, by the parallel-axis
    # theorem, about the system CoM: P_ω,g = P_ω + M c̃_g c̃_g = P_ω + M (c_g c_g^T - |c_g|^2 E).
    P_omega_g = (params.base_inertia + inertia_minus_mcc[..., 0, :, :] + M * (c_g[..., :, None] * c_g[..., None, :])
                 + (m_c2[..., 0] - M * (c_g * c_g).sum(-1))[..., None, None] * np.eye(3))
    # Zero momentum (Eq. 9 = 0), solved by the Schur complement of the linear block:
    #   v_0 = c_g × ω_0 - J_Pφ φ̇ / M,  P_ω,g ω_0 = -(P_φ - c_g × J_Pφ) φ̇.
    H_momentum = P_phi - cross(c_g[..., None, :], J_Pphi)  # (..., 7, 3)
    omega_0_cols = -np.linalg.solve(P_omega_g[..., None, :, :], H_momentum[..., :, :, None])[..., 0]  # (..., 7, 3)
    v_0_cols = cross(c_g[..., None, :], omega_0_cols) - J_Pphi / M
    H_base = np.swapaxes(np.concatenate((v_0_cols, omega_0_cols), axis=-1), -1, -2)
    # Eq. (6): fixed-base Jacobian of the end-effector tip.
    p_e = joints[..., N_LINKS, :]
    J_v_cols = cross(z, p_e[..., None, :] - p_j)
    J_fixed = np.swapaxes(np.concatenate((J_v_cols, z), axis=-1), -1, -2)
    # Eq. (12): v_e = v_0 + ω_0 × p_e + J_v φ̇,  ω_e = ω_0 + J_ω φ̇.
    v_e_cols = v_0_cols + cross(omega_0_cols, p_e[..., None, :]) + J_v_cols
    J_gen = np.swapaxes(np.concatenate((v_e_cols, omega_0_cols + z), axis=-1), -1, -2)
    return ArmKinematicsB(R_B_L, joints, coms, z, c_g, H_base, J_fixed, J_gen)


def arm_kinematics_B_reference(joint_angles: np.ndarray, params: RobotParams = DEFAULT_PARAMS) -> ArmKinematicsB:
    """NumPy reference of :func:`arm_kinematics_B`."""
    return arm_jacobians_B_reference(arm_pose_B_reference(joint_angles, params), params)


def rotate_twist_map(R_I_B: np.ndarray, J__B: np.ndarray) -> np.ndarray:
    """Express a ``(..., 6, 7)`` twist map with rows ``[v; ω]`` given in ``B`` in ``I``."""
    return np.concatenate((R_I_B @ J__B[..., :3, :], R_I_B @ J__B[..., 3:, :]), axis=-2)


def base_position_from_com(com_I: np.ndarray, R_I_B: np.ndarray, com__B: np.ndarray) -> np.ndarray:
    """Base CoM position ``r_0`` for a system CoM ``r_g`` in I: ``r_0 = r_g - R_I_B c_g``."""
    return com_I - rotate_vector(R_I_B, com__B)


def system_com(
    joint_angles: np.ndarray, base_position: np.ndarray, base_quaternion_wxyz: np.ndarray,
    params: RobotParams = DEFAULT_PARAMS,
) -> np.ndarray:
    """System CoM ``r_g`` in I, ``(..., 3)``."""
    pose = arm_pose_B(joint_angles, params)
    R = quat_to_rotation(np.asarray(base_quaternion_wxyz, float))
    return np.asarray(base_position, float) + rotate_vector(R, pose.com)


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
    kin = arm_pose_B(joint_angles, params)
    R = quat_to_rotation(np.asarray(base_quaternion_wxyz, float))
    r0 = np.asarray(base_position, float)
    v0 = np.asarray(base_linear_velocity, float)
    w0 = np.asarray(base_angular_velocity, float)
    qd = np.asarray(joint_rates, float)
    def rot(x: np.ndarray) -> np.ndarray:
        return rotate_points(R, x)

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
