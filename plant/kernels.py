"""The compiled per-arm hot path (Numba): the production implementation of the plant's equations.

One implementation per equation in production: the public functions of :mod:`plant.kinematics`
(``arm_pose_B``, ``arm_kinematics_B``), :mod:`plant.dynamics` (``kinematics``, ``step``),
:mod:`plant.collision`, :mod:`plant.controllers` (``dls_rates``, ``dls_limits_rates``), :mod:`plant.observation`
(``build_observation``), :mod:`plant.barrier` and :mod:`runtime.safety` call the kernels below.
The NumPy versions of the same equations stay next to them as the documented reference
(the ``*_reference`` function or method next to each production one): the tests hold every kernel to them (1e-12 relative on
random states, batches and edge cases); no production code calls them.

The runtime's control step is two calls around the policy: :func:`estimate_and_observe` (the state
estimator's update, the kinematics and the observation) or :func:`kinematics_and_observe` (stateless) before
it, :func:`safety_filter` after it. They call the kernels of each equation (:func:`kalman_joint_step`,
:func:`arm_kinematics`, :func:`quat_rotate_body`, the rows of :func:`observe_from_B`) instead of copying their
arithmetic, and return their outputs in few arrays (numba boxes each returned array separately: ≈ 0.3 µs
apiece).

Every kernel takes batched, C-contiguous float64 arrays ``(N, ...)`` and loops over the runs in
plain fixed-size loops over the 7 joints, 8 links and 9 pairs of Eq. (20). The loops are serial:
at batch 1 (what flies, what the service answers) threads only cost, and the batched env at
N = 256 is already ≈ 3.3 µs per env on one core (``prange`` was not tried: see the README).

Non-finite input never reaches the arithmetic unchecked: each kernel checks its inputs first and
raises ``ValueError`` naming the argument (a NaN in a clamp or a comparison would otherwise turn
into a silently wrong distance or command). The safety filter's proposal is the one exception by
design: a non-finite proposal row is stopped and reported (:mod:`runtime.safety`).

Compilation is cached on disk (``cache=True``) in ``NUMBA_CACHE_DIR`` when set, else next to this
file (``__pycache__``), else numba's per-user folder; where no writable cache folder exists numba
compiles in memory (a warning from numba, and :func:`warm_up` logs it). :func:`warm_up` compiles
and runs every kernel once (``ffsm serve`` calls it before ``/readyz`` reports ready; the Docker
build calls it so that a container starts warm).
"""

from __future__ import annotations

import logging
import math
import os
import time
import warnings
from typing import Any

import numpy as np
from numba import njit

from plant.params import LINK_PAIRS, N_JOINTS, N_LINKS, RobotParams

log = logging.getLogger("ffsm.kernels")

IN_MEMORY: list[str] = []
"""Kernels that could not be cached on disk (no writable cache folder): compiled in memory."""


def _kernel(fn: Any) -> Any:
    """``numba.njit(cache=True)``; where no cache folder is writable (a read-only filesystem, a
    missing or unwritable ``NUMBA_CACHE_DIR``), ``njit`` without the disk cache, logged once."""
    try:
        return njit(cache=True)(fn)
    except RuntimeError as exc:  # numba: "cannot cache function ...: no locator available"
        if not IN_MEMORY:
            log.warning("compiled kernels: no writable cache folder (NUMBA_CACHE_DIR=%s: %s); compiling in "
                        "memory, every process compiles again", os.environ.get("NUMBA_CACHE_DIR"), exc)
        IN_MEMORY.append(fn.__name__)
        return njit(cache=False)(fn)

N_PAIRS = len(LINK_PAIRS)
_PAIR_A = np.array([a - 1 for a, _ in LINK_PAIRS], dtype=np.int64)
_PAIR_B = np.array([b - 1 for _, b in LINK_PAIRS], dtype=np.int64)
SEGMENT_EPS = 1e-12
"""``eps`` of :func:`plant.collision.segment_distance`."""
FEASIBLE_TOL = 1e-12
""":data:`plant.barrier.FEASIBLE_TOL` (kept here so that the kernels import nothing that imports them)."""
CONVERGED_TOL = 1e-10
""":data:`plant.barrier.CONVERGED_TOL`."""

# -- the robot as one parameter vector ---------------------------------------------------------
# Offsets into the packed vector of a RobotParams (one argument instead of eight).
_P_MASS, _P_LEN, _P_INERT, _P_BASE_I, _P_MOUNT, _P_TOTAL, _P_REV, _P_AXIS = 0, 8, 16, 88, 97, 100, 101, 108
_P_SIZE = 115

N_FEATURES = 31
"""Length of the observation kernels' ``features`` vector (:meth:`plant.observation.ObservationParams.kernel_params`):
``(kp, kw, lam, qmax, K_d, K_a)``, then ``kind`` (0: the ``dls_rates`` feature is the plain DLS, 1: the
joint-range-aware DLS of :func:`dls_limits_rates`) and that DLS's ``(margin, dt, zone, w_min, k_limit,
k_barrier, gain, d_target, d_active, iterations)``, ``lower`` (7), ``upper`` (7)."""
FEATURE_KIND, FEATURE_LIMITS, FEATURE_LOWER, FEATURE_UPPER = 6, 7, 17, 24
"""Where the kind, the joint-range-aware DLS's settings, ``lower`` and ``upper`` start in ``features``."""


def packed_params(params: RobotParams) -> np.ndarray:
    """The constants of ``params`` the kernels use, as one read-only float vector (kept on ``params``)."""
    v = params.__dict__.get("_kernel_vector")
    if v is not None:
        return v
    v = np.zeros(_P_SIZE)
    v[_P_MASS:_P_MASS + 8] = params.masses
    v[_P_LEN:_P_LEN + 8] = params.lengths
    v[_P_INERT:_P_INERT + 72] = params.inertias_ref.reshape(-1)
    v[_P_BASE_I:_P_BASE_I + 9] = params.base_inertia.reshape(-1)
    v[_P_MOUNT:_P_MOUNT + 3] = params.mount_point_B
    v[_P_TOTAL] = params.total_mass
    v[_P_REV:_P_REV + 7] = params.rev_masses
    v[_P_AXIS:_P_AXIS + 7] = params.axis_index
    v.setflags(write=False)
    object.__setattr__(params, "_kernel_vector", v)  # a derived constant of the frozen params
    return v


# -- input checks ------------------------------------------------------------------------------

@_kernel
def _all_finite(x: np.ndarray) -> bool:
    for v in x.reshape(-1):
        if not math.isfinite(v):
            return False
    return True


# -- forward kinematics and the Jacobians (Eqs. 1, 6-12) ----------------------------------------

@_kernel
def _pose_row(phi: np.ndarray, pv: np.ndarray, R: np.ndarray, joints: np.ndarray, coms: np.ndarray,
              z: np.ndarray, com: np.ndarray) -> None:
    """Forward kinematics of one run in B (:func:`plant.kinematics.arm_pose_B_reference`)."""
    for a in range(3):
        for b in range(3):
            R[0, a, b] = 1.0 if a == b else 0.0
    for j in range(N_JOINTS):
        ax = int(pv[_P_AXIS + j])
        i1 = (ax + 1) % 3
        i2 = (ax + 2) % 3
        c = math.cos(phi[j])
        s = math.sin(phi[j])
        for r in range(3):  # R_{j+1} = R_j @ R_joint: only two columns mix
            R[j + 1, r, ax] = R[j, r, ax]
            R[j + 1, r, i1] = R[j, r, i1] * c + R[j, r, i2] * s
            R[j + 1, r, i2] = R[j, r, i1] * (-s) + R[j, r, i2] * c
    acc0 = 0.0
    acc1 = 0.0
    acc2 = 0.0
    m0, m1, m2 = pv[_P_MOUNT], pv[_P_MOUNT + 1], pv[_P_MOUNT + 2]
    joints[0, 0], joints[0, 1], joints[0, 2] = m0, m1, m2
    total = pv[_P_TOTAL]
    g0 = 0.0
    g1 = 0.0
    g2 = 0.0
    for k in range(N_LINKS):
        L = pv[_P_LEN + k]
        v0, v1, v2 = L * R[k, 0, 1], L * R[k, 1, 1], L * R[k, 2, 1]
        acc0 += v0
        acc1 += v1
        acc2 += v2
        joints[k + 1, 0] = acc0 + m0
        joints[k + 1, 1] = acc1 + m1
        joints[k + 1, 2] = acc2 + m2
        coms[k, 0] = joints[k, 0] + 0.5 * v0
        coms[k, 1] = joints[k, 1] + 0.5 * v1
        coms[k, 2] = joints[k, 2] + 0.5 * v2
        m = pv[_P_MASS + k]
        g0 += m * coms[k, 0]
        g1 += m * coms[k, 1]
        g2 += m * coms[k, 2]
    com[0], com[1], com[2] = g0 / total, g1 / total, g2 / total
    for j in range(N_JOINTS):
        ax = int(pv[_P_AXIS + j])
        for r in range(3):
            z[j, r] = R[j + 1, r, ax]


@_kernel
def _cross(a0: float, a1: float, a2: float, b0: float, b1: float, b2: float) -> tuple[float, float, float]:
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@_kernel
def _solve3(A: np.ndarray, b: np.ndarray, out: np.ndarray, M: np.ndarray) -> None:
    """``out = A^{-1} b`` of a 3×3 system by Gaussian elimination with partial pivoting (``M``: 3×4 scratch)."""
    for i in range(3):
        for j in range(3):
            M[i, j] = A[i, j]
        M[i, 3] = b[i]
    for col in range(3):
        piv = col
        for r in range(col + 1, 3):
            if abs(M[r, col]) > abs(M[piv, col]):
                piv = r
        if piv != col:
            for j in range(4):
                M[col, j], M[piv, j] = M[piv, j], M[col, j]
        for r in range(col + 1, 3):
            f = M[r, col] / M[col, col]
            for j in range(col, 4):
                M[r, j] -= f * M[col, j]
    for i in range(2, -1, -1):
        acc = M[i, 3]
        for j in range(i + 1, 3):
            acc -= M[i, j] * out[j]
        out[i] = acc / M[i, i]


@_kernel
def _jacobians_row(pv: np.ndarray, R: np.ndarray, joints: np.ndarray, coms: np.ndarray, z: np.ndarray,
                   cg: np.ndarray, H: np.ndarray, Jf: np.ndarray, Jg: np.ndarray) -> None:
    """The Jacobians of Eqs. (6)-(12) of one run (:func:`plant.kinematics.arm_jacobians_B_reference`).

    One function on purpose (76 lines): it reads top to bottom as Eqs. (10), (9) and (12) do, with
    the reverse sums over the moved links written out as loops; cut into parts it would pass a
    dozen per-link scratch arrays between them and lose that reading."""
    M = pv[_P_TOTAL]
    # Per link: m c, I_i - m c c^T, m |c|^2; reverse cumulative sums over the links moved.
    S = np.zeros((N_LINKS, 3, 3))  # Σ_{i>=k} (I_i - m_i c_i c_i^T)
    mc2 = np.zeros(N_LINKS)  # Σ_{i>=k} m_i |c_i|^2
    W = np.zeros((N_LINKS, 3))  # Σ_{i>=k} m_i c_i
    accS = np.zeros((3, 3))
    accm = 0.0
    accW = np.zeros(3)
    T = np.empty((3, 3))
    for k in range(N_LINKS - 1, -1, -1):
        m = pv[_P_MASS + k]
        base = _P_INERT + 9 * k
        # I_k in B: R_k @ I_ref_k @ R_k^T
        for a in range(3):
            for b in range(3):
                acc = 0.0
                for c in range(3):
                    acc += R[k, a, c] * pv[base + 3 * c + b]
                T[a, b] = acc
        mc0, mc1, mc2_ = m * coms[k, 0], m * coms[k, 1], m * coms[k, 2]
        mcv = (mc0, mc1, mc2_)
        for a in range(3):
            for b in range(3):
                acc = 0.0
                for c in range(3):
                    acc += T[a, c] * R[k, b, c]
                accS[a, b] += acc - mcv[a] * coms[k, b]
                S[k, a, b] = accS[a, b]
        accm += mc0 * coms[k, 0] + mc1 * coms[k, 1] + mc2_ * coms[k, 2]
        mc2[k] = accm
        accW[0] += mc0
        accW[1] += mc1
        accW[2] += mc2_
        W[k, 0], W[k, 1], W[k, 2] = accW[0], accW[1], accW[2]
    c0, c1, c2 = cg[0], cg[1], cg[2]
    cc = c0 * c0 + c1 * c1 + c2 * c2
    P = np.empty((3, 3))
    cgv = (c0, c1, c2)
    for a in range(3):
        for b in range(3):
            P[a, b] = pv[_P_BASE_I + 3 * a + b] + S[0, a, b] + M * (cgv[a] * cgv[b])
            if a == b:
                P[a, b] += mc2[0] - M * cc
    pe0, pe1, pe2 = joints[N_LINKS, 0], joints[N_LINKS, 1], joints[N_LINKS, 2]
    h = np.empty(3)
    w = np.empty(3)
    scratch = np.empty((3, 4))
    for j in range(N_JOINTS):
        p0, p1, p2 = joints[j + 1, 0], joints[j + 1, 1], joints[j + 1, 2]
        z0, z1, z2 = z[j, 0], z[j, 1], z[j, 2]
        W0, W1, W2 = W[j + 1, 0], W[j + 1, 1], W[j + 1, 2]
        mm = pv[_P_REV + j]
        jp0, jp1, jp2 = _cross(z0, z1, z2, W0 - mm * p0, W1 - mm * p1, W2 - mm * p2)  # Eq. (10): J_Pφ
        wp = W0 * p0 + W1 * p1 + W2 * p2
        wz = W0 * z0 + W1 * z1 + W2 * z2
        k_z = mc2[j + 1] - wp
        for a in range(3):  # Eq. (10): P_φ, minus c_g × J_Pφ
            Sz = S[j + 1, a, 0] * z0 + S[j + 1, a, 1] * z1 + S[j + 1, a, 2] * z2
            h[a] = Sz + z[j, a] * k_z + joints[j + 1, a] * wz
        x0, x1, x2 = _cross(c0, c1, c2, jp0, jp1, jp2)
        h[0] -= x0
        h[1] -= x1
        h[2] -= x2
        _solve3(P, h, w, scratch)
        w0, w1, w2 = -w[0], -w[1], -w[2]
        y0, y1, y2 = _cross(c0, c1, c2, w0, w1, w2)
        v0, v1, v2 = y0 - jp0 / M, y1 - jp1 / M, y2 - jp2 / M
        H[0, j], H[1, j], H[2, j], H[3, j], H[4, j], H[5, j] = v0, v1, v2, w0, w1, w2
        jv0, jv1, jv2 = _cross(z0, z1, z2, pe0 - p0, pe1 - p1, pe2 - p2)  # Eq. (6)
        Jf[0, j], Jf[1, j], Jf[2, j], Jf[3, j], Jf[4, j], Jf[5, j] = jv0, jv1, jv2, z0, z1, z2
        e0, e1, e2 = _cross(w0, w1, w2, pe0, pe1, pe2)  # Eq. (12)
        Jg[0, j], Jg[1, j], Jg[2, j] = v0 + e0 + jv0, v1 + e1 + jv1, v2 + e2 + jv2
        Jg[3, j], Jg[4, j], Jg[5, j] = w0 + z0, w1 + z1, w2 + z2


@_kernel
def arm_pose(phi: np.ndarray, pv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Forward kinematics in B of ``phi`` ``(N, 7)``: ``(R_B_L, joints, coms, axes, com)``."""
    if not _all_finite(phi):
        raise ValueError("joint_angles: expected finite values, got NaN or infinity")
    n = phi.shape[0]
    R = np.empty((n, N_LINKS, 3, 3))
    joints = np.empty((n, N_LINKS + 1, 3))
    coms = np.empty((n, N_LINKS, 3))
    z = np.empty((n, N_JOINTS, 3))
    com = np.empty((n, 3))
    for i in range(n):
        _pose_row(phi[i], pv, R[i], joints[i], coms[i], z[i], com[i])
    return R, joints, coms, z, com


@_kernel
def arm_jacobians(R: np.ndarray, joints: np.ndarray, coms: np.ndarray, z: np.ndarray, com: np.ndarray,
                  pv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The Jacobians ``(H_base, J_E, J_gen_E)`` ``(N, 6, 7)`` at a pose of :func:`arm_pose`."""
    if not (_all_finite(R) and _all_finite(joints) and _all_finite(coms) and _all_finite(z) and _all_finite(com)):
        raise ValueError("pose: expected finite values, got NaN or infinity")
    n = joints.shape[0]
    H = np.empty((n, 6, N_JOINTS))
    Jf = np.empty((n, 6, N_JOINTS))
    Jg = np.empty((n, 6, N_JOINTS))
    for i in range(n):
        _jacobians_row(pv, R[i], joints[i], coms[i], z[i], com[i], H[i], Jf[i], Jg[i])
    return H, Jf, Jg


@_kernel
def _with_base_moments(pv: np.ndarray, s: np.ndarray, out: np.ndarray) -> None:
    """``out`` = ``pv`` with the base's principal moments ``I (1 + s)`` (``s`` (3): their relative errors, as the
    estimator learns them from the attitude); ``s = 0`` gives ``pv`` to the bit."""
    out[:] = pv
    for a in range(3):  # the diagonal of the base's inertia
        out[_P_BASE_I + 4 * a] = pv[_P_BASE_I + 4 * a] * (1.0 + s[a])


@_kernel
def arm_kinematics_of_runs(phi: np.ndarray, pv: np.ndarray, base_moments: np.ndarray) -> tuple:
    """:func:`arm_kinematics` with run ``i``'s base moments ``I (1 + base_moments[i])`` ``(N, 3)``
    (:func:`_with_base_moments`: the base the estimator has learnt)."""
    R, joints, coms, z, com = arm_pose(phi, pv)
    n = phi.shape[0]
    H = np.empty((n, 6, N_JOINTS))
    Jf = np.empty((n, 6, N_JOINTS))
    Jg = np.empty((n, 6, N_JOINTS))
    p = np.empty_like(pv)
    for i in range(n):
        _with_base_moments(pv, base_moments[i], p)
        _jacobians_row(p, R[i], joints[i], coms[i], z[i], com[i], H[i], Jf[i], Jg[i])
    return R, joints, coms, z, com, H, Jf, Jg


@_kernel
def arm_kinematics(phi: np.ndarray, pv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                              np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`arm_pose` and :func:`arm_jacobians`: ``(R_B_L, joints, coms, axes, com, H_base, J_E, J_gen_E)``."""
    R, joints, coms, z, com = arm_pose(phi, pv)
    n = phi.shape[0]
    H = np.empty((n, 6, N_JOINTS))
    Jf = np.empty((n, 6, N_JOINTS))
    Jg = np.empty((n, 6, N_JOINTS))
    for i in range(n):
        _jacobians_row(pv, R[i], joints[i], coms[i], z[i], com[i], H[i], Jf[i], Jg[i])
    return R, joints, coms, z, com, H, Jf, Jg


# -- the state in I -----------------------------------------------------------------------------

@_kernel
def _quat_to_rotation(q: np.ndarray, R: np.ndarray) -> None:
    w, x, y, zz = q[0], q[1], q[2], q[3]
    R[0, 0] = 1 - 2 * (y * y + zz * zz)
    R[0, 1] = 2 * (x * y - w * zz)
    R[0, 2] = 2 * (x * zz + w * y)
    R[1, 0] = 2 * (x * y + w * zz)
    R[1, 1] = 1 - 2 * (x * x + zz * zz)
    R[1, 2] = 2 * (y * zz - w * x)
    R[2, 0] = 2 * (x * zz - w * y)
    R[2, 1] = 2 * (y * zz + w * x)
    R[2, 2] = 1 - 2 * (x * x + y * y)


@_kernel
def quat_to_rotation(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(N, 3, 3)`` of unit quaternions ``(N, 4)`` wxyz (:func:`plant.kinematics.quat_to_rotation`)."""
    if not _all_finite(q):
        raise ValueError("quaternion: expected finite values, got NaN or infinity")
    n = q.shape[0]
    R = np.empty((n, 3, 3))
    for i in range(n):
        _quat_to_rotation(q[i], R[i])
    return R


@_kernel
def quat_rotate_body(q: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``q ⊗ exp(θ)`` renormalised, ``(N, 4)`` (:func:`plant.kinematics.quat_rotate_body`)."""
    if not _all_finite(q):
        raise ValueError("q_wxyz: expected finite values, got NaN or infinity")
    if not _all_finite(theta):
        raise ValueError("rotation_vector_B: expected finite values, got NaN or infinity")
    n = q.shape[0]
    out = np.empty((n, 4))
    for i in range(n):
        t0, t1, t2 = theta[i, 0], theta[i, 1], theta[i, 2]
        angle = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
        half = 0.5 * angle
        k = math.sin(half) / angle if angle > 1e-12 else 0.5  # sin(|θ|/2)/|θ|, limit 1/2 at 0
        bw, bx, by, bz = math.cos(half), k * t0, k * t1, k * t2
        aw, ax, ay, az = q[i, 0], q[i, 1], q[i, 2], q[i, 3]
        w = aw * bw - ax * bx - ay * by - az * bz
        x = aw * bx + ax * bw + ay * bz - az * by
        y = aw * by - ax * bz + ay * bw + az * bx
        z = aw * bz + ax * by - ay * bx + az * bw
        nrm = math.sqrt(w * w + x * x + y * y + z * z)
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = w / nrm, x / nrm, y / nrm, z / nrm
    return out


@_kernel
def in_inertial_frame(r0: np.ndarray, q: np.ndarray, R_B_L: np.ndarray, joints: np.ndarray, coms: np.ndarray,
                      z: np.ndarray, com: np.ndarray, H: np.ndarray, Jf: np.ndarray, Jg: np.ndarray) -> tuple:
    """The B-frame kinematics moved into I (:func:`plant.dynamics.kinematics`): ``(R_I_B, joints, axes,
    coms, ee_position, ee_direction, com, H_base, J_gen_E, J_E)``, all in I."""
    if not _all_finite(r0):
        raise ValueError("base_position: expected finite values, got NaN or infinity")
    if not _all_finite(q):
        raise ValueError("base_quaternion_wxyz: expected finite values, got NaN or infinity")
    n = r0.shape[0]
    RI = np.empty((n, 3, 3))
    jI = np.empty((n, N_LINKS + 1, 3))
    zI = np.empty((n, N_JOINTS, 3))
    cI = np.empty((n, N_LINKS, 3))
    pe = np.empty((n, 3))
    ne = np.empty((n, 3))
    gI = np.empty((n, 3))
    HI = np.empty((n, 6, N_JOINTS))
    JgI = np.empty((n, 6, N_JOINTS))
    JfI = np.empty((n, 6, N_JOINTS))
    for i in range(n):
        R = RI[i]
        _quat_to_rotation(q[i], R)
        for a in range(3):
            for k in range(N_LINKS + 1):
                jI[i, k, a] = r0[i, a] + (R[a, 0] * joints[i, k, 0] + R[a, 1] * joints[i, k, 1]
                                          + R[a, 2] * joints[i, k, 2])
            for k in range(N_LINKS):
                cI[i, k, a] = r0[i, a] + (R[a, 0] * coms[i, k, 0] + R[a, 1] * coms[i, k, 1]
                                          + R[a, 2] * coms[i, k, 2])
            for k in range(N_JOINTS):
                zI[i, k, a] = R[a, 0] * z[i, k, 0] + R[a, 1] * z[i, k, 1] + R[a, 2] * z[i, k, 2]
            pe[i, a] = jI[i, N_LINKS, a]
            ne[i, a] = R[a, 0] * R_B_L[i, 7, 0, 1] + R[a, 1] * R_B_L[i, 7, 1, 1] + R[a, 2] * R_B_L[i, 7, 2, 1]
            gI[i, a] = r0[i, a] + (R[a, 0] * com[i, 0] + R[a, 1] * com[i, 1] + R[a, 2] * com[i, 2])
            for blk in range(0, 6, 3):
                for j in range(N_JOINTS):
                    HI[i, blk + a, j] = R[a, 0] * H[i, blk, j] + R[a, 1] * H[i, blk + 1, j] + R[a, 2] * H[i, blk + 2, j]
                    JgI[i, blk + a, j] = (R[a, 0] * Jg[i, blk, j] + R[a, 1] * Jg[i, blk + 1, j]
                                          + R[a, 2] * Jg[i, blk + 2, j])
                    JfI[i, blk + a, j] = (R[a, 0] * Jf[i, blk, j] + R[a, 1] * Jf[i, blk + 1, j]
                                          + R[a, 2] * Jf[i, blk + 2, j])
    return RI, jI, zI, cI, pe, ne, gI, HI, JgI, JfI


# -- integration (plant.dynamics.step) ----------------------------------------------------------

@_kernel
def _attitude_rate(q: np.ndarray, w: np.ndarray, out: np.ndarray) -> None:
    """``½ q ⊗ (0, ω)``."""
    aw, ax, ay, az = q[0], q[1], q[2], q[3]
    bx, by, bz = w[0], w[1], w[2]
    out[0] = 0.5 * (aw * 0.0 - ax * bx - ay * by - az * bz)
    out[1] = 0.5 * (aw * bx + ax * 0.0 + ay * bz - az * by)
    out[2] = 0.5 * (aw * by - ax * bz + ay * 0.0 + az * bx)
    out[3] = 0.5 * (aw * bz + ax * by - ay * bx + az * 0.0)


@_kernel
def _base_rate(H: np.ndarray, u: np.ndarray, a: int) -> float:
    """Component ``a`` of ``ω_0 = H_base[3:] u`` (Eq. 12) of one run: the base map ``H`` (6, 7), joint rates ``u``."""
    s = 0.0
    for j in range(N_JOINTS):
        s += H[3 + a, j] * u[j]
    return s


@_kernel
def _rotated(R: np.ndarray, v: np.ndarray, a: int) -> float:
    """Component ``a`` of ``R v`` (3×3, 3)."""
    return R[a, 0] * v[0] + R[a, 1] * v[1] + R[a, 2] * v[2]


@_kernel
def integrate(r0: np.ndarray, q: np.ndarray, phi: np.ndarray, qd: np.ndarray, dt: float, H_start: np.ndarray,
              com_start: np.ndarray, pv: np.ndarray) -> tuple:
    """One step of :func:`plant.dynamics.step`: ``(r0, q, phi)`` after ``dt`` and the arm's B-frame
    kinematics at the end (the tuple of :func:`arm_kinematics`).

    About 60 lines on purpose: the input checks, then per run the RK4 step of the attitude along
    the joint path with its three Jacobian evaluations and the base position from the fixed CoM, in
    the order of :func:`plant.dynamics.step_reference`, which it must match to 1e-12."""
    if not _all_finite(qd):
        raise ValueError("joint_rates: expected finite values, got NaN or infinity")
    if not _all_finite(r0):
        raise ValueError("base_position: expected finite values, got NaN or infinity")
    if not _all_finite(q):
        raise ValueError("base_quaternion_wxyz: expected finite values, got NaN or infinity")
    n = phi.shape[0]
    phi_mid = np.empty((n, N_JOINTS))
    phi_end = np.empty((n, N_JOINTS))
    for i in range(n):
        for j in range(N_JOINTS):
            phi_mid[i, j] = phi[i, j] + 0.5 * dt * qd[i, j]
            phi_end[i, j] = phi[i, j] + dt * qd[i, j]
    mid = arm_kinematics(phi_mid, pv)
    end = arm_kinematics(phi_end, pv)
    Hm, He, com_end = mid[5], end[5], end[4]
    r_new = np.empty((n, 3))
    q_new = np.empty((n, 4))
    w = np.empty((3, 3))
    k1 = np.empty(4)
    k2 = np.empty(4)
    k3 = np.empty(4)
    k4 = np.empty(4)
    qq = np.empty(4)
    R0 = np.empty((3, 3))
    R1 = np.empty((3, 3))
    for i in range(n):
        for a in range(3):  # ω_0 in B at the start, middle and end (Eq. 12)
            w[0, a], w[1, a], w[2, a] = (_base_rate(H_start[i], qd[i], a), _base_rate(Hm[i], qd[i], a),
                                         _base_rate(He[i], qd[i], a))
        qi = q[i]
        _attitude_rate(qi, w[0], k1)
        for c in range(4):
            qq[c] = qi[c] + 0.5 * dt * k1[c]
        _attitude_rate(qq, w[1], k2)
        for c in range(4):
            qq[c] = qi[c] + 0.5 * dt * k2[c]
        _attitude_rate(qq, w[1], k3)
        for c in range(4):
            qq[c] = qi[c] + dt * k3[c]
        _attitude_rate(qq, w[2], k4)
        nrm = 0.0
        for c in range(4):
            qq[c] = qi[c] + (dt / 6.0) * (k1[c] + 2.0 * k2[c] + 2.0 * k3[c] + k4[c])
            nrm += qq[c] * qq[c]
        nrm = math.sqrt(nrm)
        for c in range(4):
            q_new[i, c] = qq[c] / nrm
        _quat_to_rotation(qi, R0)
        _quat_to_rotation(q_new[i], R1)
        for a in range(3):  # the system CoM is fixed: r_0 from it
            r_new[i, a] = (r0[i, a] + _rotated(R0, com_start[i], a)) - _rotated(R1, com_end[i], a)
    return r_new, q_new, phi_end, end


# -- self-collision distances and gradients (Eq. 20) -------------------------------------------

@_kernel
def _clip01(x: float) -> float:
    return min(max(x, 0.0), 1.0)


@_kernel
def _segment(joints: np.ndarray, ka: int, kb: int) -> tuple[float, float, float]:
    """Distance between the axis segments of links ``ka`` and ``kb`` (0-based) and the closest
    points' parameters ``(d, s, t)`` (:func:`plant.collision.segment_distance`)."""
    eps = SEGMENT_EPS
    d10, d11, d12 = joints[ka + 1, 0] - joints[ka, 0], joints[ka + 1, 1] - joints[ka, 1], joints[ka + 1, 2] - joints[ka, 2]
    d20, d21, d22 = joints[kb + 1, 0] - joints[kb, 0], joints[kb + 1, 1] - joints[kb, 1], joints[kb + 1, 2] - joints[kb, 2]
    r0, r1, r2 = joints[ka, 0] - joints[kb, 0], joints[ka, 1] - joints[kb, 1], joints[ka, 2] - joints[kb, 2]
    a = d10 * d10 + d11 * d11 + d12 * d12
    e = d20 * d20 + d21 * d21 + d22 * d22
    f = d20 * r0 + d21 * r1 + d22 * r2
    c = d10 * r0 + d11 * r1 + d12 * r2
    b = d10 * d20 + d11 * d21 + d12 * d22
    a_safe = a if a > eps else 1.0
    e_safe = e if e > eps else 1.0
    denom = a * e - b * b
    parallel = denom <= eps * max(a * e, eps)
    s = 0.0 if parallel else _clip01((b * f - c * e) / denom)
    t = (b * s + f) / e_safe
    if t < 0.0:
        s = _clip01(-c / a_safe)
    elif t > 1.0:
        s = _clip01((b - c) / a_safe)
    t = _clip01(t)
    if not a > eps:
        s = 0.0
        if not e > eps:
            t = 0.0
    x0 = (joints[ka, 0] + s * d10) - (joints[kb, 0] + t * d20)
    x1 = (joints[ka, 1] + s * d11) - (joints[kb, 1] + t * d21)
    x2 = (joints[ka, 2] + s * d12) - (joints[kb, 2] + t * d22)
    return math.sqrt(x0 * x0 + x1 * x1 + x2 * x2), s, t


@_kernel
def _min_distance_row(joints: np.ndarray) -> tuple[float, int]:
    best = np.inf
    arg = 0
    for k in range(N_PAIRS):
        d, _, _ = _segment(joints, _PAIR_A[k], _PAIR_B[k])
        if d < best:
            best = d
            arg = k
    return best, arg


@_kernel
def pair_distances(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(d, s, t)`` ``(N, 9)`` of the pairs of Eq. (20) from joint positions ``(N, 9, 3)``."""
    if not _all_finite(joints):
        raise ValueError("joint_positions: expected finite values, got NaN or infinity")
    n = joints.shape[0]
    d = np.empty((n, N_PAIRS))
    s = np.empty((n, N_PAIRS))
    t = np.empty((n, N_PAIRS))
    for i in range(n):
        for k in range(N_PAIRS):
            d[i, k], s[i, k], t[i, k] = _segment(joints[i], _PAIR_A[k], _PAIR_B[k])
    return d, s, t


@_kernel
def _gradients_row(joints: np.ndarray, z: np.ndarray, d: np.ndarray, G: np.ndarray) -> None:
    """Pair distances and ``∂d/∂φ`` of one run (:func:`plant.collision.pair_distance_gradients`)."""
    for k in range(N_PAIRS):
        ka, kb = _PAIR_A[k], _PAIR_B[k]
        dk, s, t = _segment(joints, ka, kb)
        d[k] = dk
        xa0 = joints[ka, 0] + s * (joints[ka + 1, 0] - joints[ka, 0])
        xa1 = joints[ka, 1] + s * (joints[ka + 1, 1] - joints[ka, 1])
        xa2 = joints[ka, 2] + s * (joints[ka + 1, 2] - joints[ka, 2])
        xb0 = joints[kb, 0] + t * (joints[kb + 1, 0] - joints[kb, 0])
        xb1 = joints[kb, 1] + t * (joints[kb + 1, 1] - joints[kb, 1])
        xb2 = joints[kb, 2] + t * (joints[kb + 1, 2] - joints[kb, 2])
        dd = max(dk, 1e-12)
        n0, n1, n2 = (xa0 - xb0) / dd, (xa1 - xb1) / dd, (xa2 - xb2) / dd
        for j in range(N_JOINTS):
            jn = j + 2  # joint j+2 acts when a < joint <= b (1-based links)
            if jn > ka + 1 and jn <= kb + 1:
                c0, c1, c2 = _cross(z[j, 0], z[j, 1], z[j, 2], xb0 - joints[j + 1, 0], xb1 - joints[j + 1, 1],
                                    xb2 - joints[j + 1, 2])
                G[k, j] = -(n0 * c0 + n1 * c1 + n2 * c2)
            else:
                G[k, j] = 0.0


@_kernel
def pair_distance_gradients(joints: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(d (N, 9), ∂d/∂φ (N, 9, 7))`` from joint positions ``(N, 9, 3)`` and axes ``(N, 7, 3)``."""
    if not _all_finite(joints):
        raise ValueError("joint_positions: expected finite values, got NaN or infinity")
    if not _all_finite(z):
        raise ValueError("joint_axes: expected finite values, got NaN or infinity")
    n = joints.shape[0]
    d = np.empty((n, N_PAIRS))
    G = np.empty((n, N_PAIRS, N_JOINTS))
    for i in range(n):
        _gradients_row(joints[i], z[i], d[i], G[i])
    return d, G


# -- the task, U (Eq. 17), dls_rates and the observation ------------------------------------------

@_kernel
def _cholesky_solve(A: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    """``out = A^{-1} b`` for a symmetric positive definite ``k×k`` ``A`` (Cholesky): the DLS's 6×6 systems
    and the joint offset's innovation covariance."""
    k = A.shape[0]
    L = np.zeros((k, k))
    for i in range(k):
        for j in range(i + 1):
            acc = A[i, j]
            for m in range(j):
                acc -= L[i, m] * L[j, m]
            if i == j:
                L[i, i] = math.sqrt(acc)
            else:
                L[i, j] = acc / L[j, j]
    y = np.empty(k)
    for i in range(k):
        acc = b[i]
        for m in range(i):
            acc -= L[i, m] * y[m]
        y[i] = acc / L[i, i]
    for i in range(k - 1, -1, -1):
        acc = y[i]
        for m in range(i + 1, k):
            acc -= L[m, i] * out[m]
        out[i] = acc / L[i, i]


@_kernel
def _task_row(pe: np.ndarray, ne: np.ndarray, Jg: np.ndarray, tp: np.ndarray, td: np.ndarray, kp: float,
              kw: float, J: np.ndarray, x: np.ndarray) -> None:
    """The 5-D task of one run (:func:`plant.controllers.dls_rates_reference`): its Jacobian into ``J``
    (6×7, the angular rows orthogonal to ``n_e``) and its desired rate into ``x`` (6)."""
    tn = math.sqrt(td[0] * td[0] + td[1] * td[1] + td[2] * td[2])
    t0, t1, t2 = td[0] / tn, td[1] / tn, td[2] / tn
    n0, n1, n2 = ne[0], ne[1], ne[2]
    ew0, ew1, ew2 = _cross(n0, n1, n2, t0, t1, t2)
    nv = (n0, n1, n2)
    for j in range(N_JOINTS):
        J[0, j], J[1, j], J[2, j] = Jg[0, j], Jg[1, j], Jg[2, j]
        for a in range(3):  # (E - n n^T) @ J_ω: roll about n_e is free
            J[3 + a, j] = ((1.0 if a == 0 else 0.0) - nv[a] * n0) * Jg[3, j] \
                + ((1.0 if a == 1 else 0.0) - nv[a] * n1) * Jg[4, j] \
                + ((1.0 if a == 2 else 0.0) - nv[a] * n2) * Jg[5, j]
    x[0], x[1], x[2] = kp * (tp[0] - pe[0]), kp * (tp[1] - pe[1]), kp * (tp[2] - pe[2])
    x[3], x[4], x[5] = kw * ew0, kw * ew1, kw * ew2


@_kernel
def _dls_row(pe: np.ndarray, ne: np.ndarray, Jg: np.ndarray, tp: np.ndarray, td: np.ndarray, kp: float,
             kw: float, lam: float, qmax: float, out: np.ndarray) -> None:
    """:func:`plant.controllers.dls_rates_reference` of one run."""
    J = np.empty((6, N_JOINTS))
    x = np.empty(6)
    _task_row(pe, ne, Jg, tp, td, kp, kw, J, x)
    A = np.empty((6, 6))
    for a in range(6):
        for b in range(6):
            acc = 0.0
            for j in range(N_JOINTS):
                acc += J[a, j] * J[b, j]
            A[a, b] = acc + (lam * lam if a == b else 0.0)
    y = np.empty(6)
    _cholesky_solve(A, x, y)
    peak = 0.0
    for j in range(N_JOINTS):
        acc = 0.0
        for a in range(6):
            acc += J[a, j] * y[a]
        out[j] = acc
        peak = max(peak, abs(acc))
    scale = min(1.0, qmax / max(peak, 1e-12))
    for j in range(N_JOINTS):
        out[j] = out[j] * scale


@_kernel
def dls_rates(pe: np.ndarray, ne: np.ndarray, Jg: np.ndarray, tp: np.ndarray, td: np.ndarray, kp: float,
              kw: float, lam: float, qmax: float) -> np.ndarray:
    """:func:`plant.controllers.dls_rates` on ``(N, ·)`` arrays in I, ``(N, 7)``."""
    if not _all_finite(pe):
        raise ValueError("ee_position: expected finite values, got NaN or infinity")
    if not _all_finite(ne):
        raise ValueError("ee_direction: expected finite values, got NaN or infinity")
    if not _all_finite(tp):
        raise ValueError("target_position: expected finite values, got NaN or infinity")
    if not _all_finite(td):
        raise ValueError("target_direction: expected finite values, got NaN or infinity")
    if not _all_finite(Jg):
        raise ValueError("J_gen_E__I: expected finite values, got NaN or infinity")
    n = pe.shape[0]
    out = np.empty((n, N_JOINTS))
    for i in range(n):
        _dls_row(pe[i], ne[i], Jg[i], tp[i], td[i], kp, kw, lam, qmax, out[i])
    return out


@_kernel
def observation(r0: np.ndarray, q: np.ndarray, phi: np.ndarray, qd: np.ndarray, tp: np.ndarray, td: np.ndarray,
                v0_given: np.ndarray, has_v0: bool, w0_given: np.ndarray, has_w0: bool, pe: np.ndarray,
                ne: np.ndarray, HI: np.ndarray, JgI: np.ndarray, joints_B: np.ndarray, z_B: np.ndarray,
                features: np.ndarray) -> tuple:
    """:func:`plant.observation.build_observation` on ``(N, ·)`` arrays: ``(obs (N, 59), d_et, a_et,
    U, d_min, closest_pair, dls_rates)``; ``td`` is normalised here; ``joints_B`` / ``z_B`` the B-frame
    joint positions and axes, ``features`` (:data:`N_FEATURES`) the feature parameters."""
    if not _all_finite(r0):
        raise ValueError("base_position: expected finite values, got NaN or infinity")
    if not _all_finite(q):
        raise ValueError("base_quaternion_wxyz: expected finite values, got NaN or infinity")
    if not _all_finite(phi):
        raise ValueError("joint_angles: expected finite values, got NaN or infinity")
    if not _all_finite(qd):
        raise ValueError("last_action: expected finite values, got NaN or infinity")
    if not _all_finite(tp):
        raise ValueError("target_position: expected finite values, got NaN or infinity")
    if not _all_finite(td):
        raise ValueError("target_direction: expected finite values, got NaN or infinity")
    if not _all_finite(v0_given):
        raise ValueError("base_linear_velocity: expected finite values, got NaN or infinity")
    if not _all_finite(w0_given):
        raise ValueError("base_angular_velocity: expected finite values, got NaN or infinity")
    if not _all_finite(pe):
        raise ValueError("ee_position: expected finite values, got NaN or infinity")
    if not _all_finite(ne):
        raise ValueError("ee_direction: expected finite values, got NaN or infinity")
    if not (_all_finite(HI) and _all_finite(JgI) and _all_finite(joints_B) and _all_finite(z_B)):
        raise ValueError("kinematics: expected finite values, got NaN or infinity")
    n = r0.shape[0]
    obs, d_et, a_et, U, d_min, pair, dls = _observation_outputs(n)
    tdn = np.empty(3)
    for i in range(n):
        d_et[i], a_et[i], U[i], d_min[i], pair[i] = _observation_row(
            r0[i], q[i], phi[i], qd[i], tp[i], td[i], v0_given[i if has_v0 else 0], has_v0,
            w0_given[i if has_w0 else 0], has_w0, pe[i], ne[i], HI[i], JgI[i], joints_B[i], z_B[i], features, obs[i],
            dls[i], tdn)
    return obs, d_et, a_et, U, d_min, pair, dls


@_kernel
def _observation_outputs(n: int) -> tuple:
    """The arrays both observation kernels fill for ``n`` runs: ``(obs (n, 59), d_et, a_et, U, d_min,
    closest_pair, dls_rates (n, 7))``."""
    return (np.empty((n, 59)), np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n, dtype=np.int64),
            np.empty((n, N_JOINTS)))


@_kernel
def _observation_row(r0: np.ndarray, q: np.ndarray, phi: np.ndarray, qd: np.ndarray, tp: np.ndarray,
                     td: np.ndarray, v0: np.ndarray, has_v0: bool, w0: np.ndarray, has_w0: bool, pe: np.ndarray,
                     ne: np.ndarray, HI: np.ndarray, JgI: np.ndarray, joints_B: np.ndarray, z_B: np.ndarray,
                     f: np.ndarray, o: np.ndarray, dls: np.ndarray, tdn: np.ndarray
                     ) -> tuple[float, float, float, float, int]:
    """The observation of one run into ``o`` (59) and ``dls`` (7): ``(d_et, a_et, U, d_min, closest_pair)``."""
    tn = math.sqrt(td[0] * td[0] + td[1] * td[1] + td[2] * td[2])
    for a in range(3):
        tdn[a] = td[a] / tn
    for a in range(3):
        o[a] = r0[a]
    for a in range(4):
        o[3 + a] = q[a]
    for a in range(6):  # base twist (Eq. 12) and end-effector twist
        sh = 0.0
        sj = 0.0
        for j in range(N_JOINTS):
            sh += HI[a, j] * qd[j]
            sj += JgI[a, j] * qd[j]
        o[7 + a] = sh
        o[33 + a] = sj
    if has_v0:
        for a in range(3):
            o[7 + a] = v0[a]
    if has_w0:
        for a in range(3):
            o[10 + a] = w0[a]
    for j in range(N_JOINTS):
        o[13 + j] = phi[j]
        o[20 + j] = qd[j]
    dx0, dx1, dx2 = pe[0] - tp[0], pe[1] - tp[1], pe[2] - tp[2]
    de = math.sqrt(dx0 * dx0 + dx1 * dx1 + dx2 * dx2)
    c0, c1, c2 = _cross(ne[0], ne[1], ne[2], tdn[0], tdn[1], tdn[2])
    ae = math.atan2(math.sqrt(c0 * c0 + c1 * c1 + c2 * c2), ne[0] * tdn[0] + ne[1] * tdn[1] + ne[2] * tdn[2])
    u = -f[4] * de + f[5] / ((de + 1.0) * (ae + 1.0))  # Eq. (17)
    dm, arg = _min_distance_row(joints_B)
    for a in range(3):
        o[27 + a] = pe[a]
        o[30 + a] = ne[a]
        o[39 + a] = tp[a]
        o[42 + a] = tdn[a]
        o[45 + a] = tp[a] - pe[a]
    o[48], o[49], o[50], o[51] = de, ae, u, dm
    _dls_feature_row(pe, ne, JgI, tp, tdn, phi, joints_B, z_B, f, dls)
    for j in range(N_JOINTS):
        o[52 + j] = dls[j]
    return de, ae, u, dm, arg


@_kernel
def _observe_rows_from_B(r0: np.ndarray, q: np.ndarray, phi: np.ndarray, qd: np.ndarray, tp: np.ndarray,
                         td: np.ndarray, v0: np.ndarray, has_v0: np.ndarray, w0: np.ndarray, has_w0: np.ndarray,
                         RBL: np.ndarray, joints: np.ndarray, z: np.ndarray, H: np.ndarray, Jg: np.ndarray,
                         features: np.ndarray, obs: np.ndarray, d_et: np.ndarray, a_et: np.ndarray, U: np.ndarray,
                         d_min: np.ndarray, pair: np.ndarray, dls: np.ndarray) -> None:
    """The rows of :func:`observe_from_B` into its outputs (of :func:`_observation_outputs`); the measured base
    velocities ``v0`` / ``w0`` ``(1 or N, 3)`` replace the model's in the runs ``has_v0`` / ``has_w0`` ``(N,)``."""
    tdn = np.empty(3)
    R = np.empty((3, 3))
    pe = np.empty(3)
    ne = np.empty(3)
    HI = np.empty((6, N_JOINTS))
    JgI = np.empty((6, N_JOINTS))
    for i in range(r0.shape[0]):
        _quat_to_rotation(q[i], R)
        for a in range(3):  # what the observation needs in I (as in_inertial_frame)
            pe[a] = r0[i, a] + (R[a, 0] * joints[i, N_LINKS, 0] + R[a, 1] * joints[i, N_LINKS, 1]
                                + R[a, 2] * joints[i, N_LINKS, 2])
            ne[a] = R[a, 0] * RBL[i, 7, 0, 1] + R[a, 1] * RBL[i, 7, 1, 1] + R[a, 2] * RBL[i, 7, 2, 1]
            for blk in range(0, 6, 3):
                for j in range(N_JOINTS):
                    HI[blk + a, j] = R[a, 0] * H[i, blk, j] + R[a, 1] * H[i, blk + 1, j] + R[a, 2] * H[i, blk + 2, j]
                    JgI[blk + a, j] = (R[a, 0] * Jg[i, blk, j] + R[a, 1] * Jg[i, blk + 1, j]
                                       + R[a, 2] * Jg[i, blk + 2, j])
        d_et[i], a_et[i], U[i], d_min[i], pair[i] = _observation_row(
            r0[i], q[i], phi[i], qd[i], tp[i], td[i], v0[min(i, v0.shape[0] - 1)], has_v0[i],
            w0[min(i, w0.shape[0] - 1)], has_w0[i], pe, ne, HI, JgI, joints[i], z[i], features, obs[i], dls[i], tdn)


@_kernel
def observe_from_B(r0: np.ndarray, q: np.ndarray, phi: np.ndarray, qd: np.ndarray, tp: np.ndarray, td: np.ndarray,
                   v0_given: np.ndarray, has_v0: bool, w0_given: np.ndarray, has_w0: bool, RBL: np.ndarray,
                   joints: np.ndarray, z: np.ndarray, H: np.ndarray, Jg: np.ndarray, features: np.ndarray) -> tuple:
    """:func:`observation` from the B-frame kinematics (``R_B_L``, joints, joint axes, ``H_base__B``, ``J_gen_E__B``):
    only what the observation needs is moved into I (as :func:`in_inertial_frame` does)."""
    if not _all_finite(phi):
        raise ValueError("state: expected finite values, got NaN or infinity")
    _check_finite_inputs(r0, q, qd, tp, td, v0_given, w0_given)
    if not (_all_finite(RBL) and _all_finite(joints) and _all_finite(z) and _all_finite(H) and _all_finite(Jg)):
        raise ValueError("arm: expected finite kinematics, got NaN or infinity")
    n = r0.shape[0]
    obs, d_et, a_et, U, d_min, pair, dls = _observation_outputs(n)
    _observe_rows_from_B(r0, q, phi, qd, tp, td, v0_given, np.full(n, has_v0), w0_given, np.full(n, has_w0), RBL,
                         joints, z, H, Jg, features, obs, d_et, a_et, U, d_min, pair, dls)
    return obs, d_et, a_et, U, d_min, pair, dls


@_kernel
def step_and_observe(r0: np.ndarray, q: np.ndarray, phi: np.ndarray, qd: np.ndarray, dt: float, H_start: np.ndarray,
                     com_start: np.ndarray, pv: np.ndarray, tp: np.ndarray, td: np.ndarray,
                     features: np.ndarray) -> tuple:
    """:func:`integrate`, then :func:`observe_from_B` of the new state with ``qd`` as the last action
    (the env's step). Returns ``(r0, q, phi, arm tuple, obs, d_et, a_et, U, d_min, closest_pair, dls)``."""
    r_new, q_new, phi_end, end = integrate(r0, q, phi, qd, dt, H_start, com_start, pv)
    none = np.zeros((1, 3))
    obs, d_et, a_et, U, d_min, pair, dls = observe_from_B(r_new, q_new, phi_end, qd, tp, td, none, False, none, False,
                                                          end[0], end[1], end[3], end[5], end[7], features)
    return r_new, q_new, phi_end, end, obs, d_et, a_et, U, d_min, pair, dls


# -- the barrier's projection (Dykstra) and the safety filter ------------------------------------

@_kernel
def _dykstra_row(start: np.ndarray, lo: np.ndarray, hi: np.ndarray, G: np.ndarray, bound: np.ndarray,
                 active: np.ndarray, iterations: int, x: np.ndarray) -> None:
    """:func:`plant.barrier.dykstra_reference` of one row: writes the iterate into ``x``."""
    pairs = np.empty(N_PAIRS, dtype=np.int64)
    npairs = 0
    for k in range(N_PAIRS):
        if active[k]:
            pairs[npairs] = k
            npairs += 1
    gg = np.empty(N_PAIRS)
    for k in range(N_PAIRS):
        acc = 0.0
        for j in range(N_JOINTS):
            acc += G[k, j] * G[k, j]
        gg[k] = max(acc, 1e-12)
    inc = np.zeros((npairs + 1, N_JOINTS))
    y = np.empty(N_JOINTS)
    for j in range(N_JOINTS):
        x[j] = start[j]
    for _ in range(iterations):
        for slot in range(npairs):
            k = pairs[slot]
            s = 0.0
            for j in range(N_JOINTS):
                y[j] = x[j] + inc[slot, j]
                s += G[k, j] * y[j]
            s -= bound[k]
            st = s / gg[k] if s < 0 else 0.0
            for j in range(N_JOINTS):
                x[j] = y[j] - st * G[k, j]
                inc[slot, j] = y[j] - x[j]
        for j in range(N_JOINTS):  # the box
            yj = x[j] + inc[npairs, j]
            x[j] = min(max(yj, lo[j]), hi[j])
            inc[npairs, j] = yj - x[j]
        feasible = True
        for k in range(N_PAIRS):
            if active[k]:
                s = 0.0
                for j in range(N_JOINTS):
                    s += G[k, j] * x[j]
                if s - bound[k] < -CONVERGED_TOL:
                    feasible = False
                    break
        if feasible:
            break


@_kernel
def _violated(u: np.ndarray, G: np.ndarray, bound: np.ndarray, active: np.ndarray, tol: float) -> bool:
    for k in range(N_PAIRS):
        if active[k]:
            s = 0.0
            for j in range(N_JOINTS):
                s += G[k, j] * u[j]
            if s - bound[k] < -tol:
                return True
    return False


@_kernel
def project_onto(rates: np.ndarray, clipped: np.ndarray, G: np.ndarray, bound: np.ndarray, active: np.ndarray,
                 lo: np.ndarray, hi: np.ndarray, iterations: int, eligible: np.ndarray) -> tuple:
    """:meth:`plant.barrier.CollisionBarrier.project_onto` on ``(N, ·)`` arrays: ``(command, projected)``."""
    if not _all_finite(rates):
        raise ValueError("rates: expected finite values, got NaN or infinity")
    if not _all_finite(clipped):
        raise ValueError("clipped: expected finite values, got NaN or infinity")
    if not _all_finite(lo):
        raise ValueError("lo: expected finite values, got NaN or infinity")
    if not _all_finite(hi):
        raise ValueError("hi: expected finite values, got NaN or infinity")
    if not _all_finite(bound):
        raise ValueError("bound: expected finite values, got NaN or infinity")
    if not _all_finite(G):
        raise ValueError("gradients: expected finite values, got NaN or infinity")
    n = rates.shape[0]
    cmd = clipped.copy()
    projected = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        if eligible[i] and _violated(clipped[i], G[i], bound[i], active[i], FEASIBLE_TOL):
            projected[i] = True
            _dykstra_row(rates[i], lo[i], hi[i], G[i], bound[i], active[i], iterations, cmd[i])
    return cmd, projected


@_kernel
def _boxes_row(u: np.ndarray, phi: np.ndarray, rate_limit: float, speed: float, lower: np.ndarray,
               upper: np.ndarray, dt: float, rates: np.ndarray, finite_part: np.ndarray, lo: np.ndarray,
               hi: np.ndarray, u_box: np.ndarray) -> tuple[bool, bool, bool, bool]:
    """One run's proposal through the rate box, the caution box ``|φ̇| ≤ speed · rate_limit`` and the
    joint-range box: fills ``rates`` (the proposal, zero if any entry is not finite), ``finite_part``, the
    box ``lo``/``hi`` and ``u_box`` (the proposal clipped to all three); returns ``(non_finite,
    rate_limited, joint_limited, slowed)``."""
    bad = False
    for j in range(N_JOINTS):
        if not math.isfinite(u[j]):
            bad = True
    for j in range(N_JOINTS):
        v = u[j]
        finite_part[j] = v if math.isfinite(v) else 0.0
        rates[j] = 0.0 if bad else v
    cap = rate_limit * speed
    rl = False
    jl = False
    sl = False
    for j in range(N_JOINTS):
        lo_j = min((lower[j] - phi[j]) / dt, 0.0)
        hi_j = max((upper[j] - phi[j]) / dt, 0.0)
        lo[j] = max(-cap, lo_j)
        hi[j] = min(cap, hi_j)
        ur = min(max(rates[j], -rate_limit), rate_limit)
        us = min(max(ur, -cap), cap)
        ub = min(max(us, lo[j]), hi[j])
        rl = rl or ur != rates[j]
        sl = sl or us != ur
        jl = jl or ub != us
        u_box[j] = ub
    return bad, rl and not bad, jl and not bad, sl and not bad


@_kernel
def _barrier_row(joints: np.ndarray, z: np.ndarray, gain: float, d_target: float, d_margin: float, d_active: float,
                 var: np.ndarray, kappa: float, d: np.ndarray, G: np.ndarray, bound: np.ndarray, active: np.ndarray,
                 unc: np.ndarray) -> tuple[float, int, float]:
    """One run's barrier half-spaces into ``d``, ``G``, ``bound``, ``active`` and the uncertainty margins
    ``unc`` (``κ √(Σ_j G_kj² var_j)``, m); returns ``(d_min, closest pair, lower bound min_k (d_k - unc_k))``.
    A pair's barrier aims at ``d_target + max(0, unc_k - d_margin)`` and is active below
    ``d_active + max(0, unc_k - d_margin)``."""
    _gradients_row(joints, z, d, G)
    d_now = np.inf
    lower = np.inf
    arg = 0
    for k in range(N_PAIRS):
        acc = 0.0
        for j in range(N_JOINTS):
            acc += G[k, j] * G[k, j] * var[j]
        unc[k] = kappa * math.sqrt(acc)
        extra = max(0.0, unc[k] - d_margin)
        bound[k] = -gain * (d[k] - d_target - extra)
        active[k] = d[k] < d_active + extra
        lower = min(lower, d[k] - unc[k])
        if d[k] < d_now:
            d_now = d[k]
            arg = k
    return d_now, arg, lower


@_kernel
def _lower_distance_after(phi: np.ndarray, dt: float, u: np.ndarray, pv: np.ndarray, scratch: tuple,
                          unc: np.ndarray) -> float:
    """``min_k (d_k - unc_k)`` at ``phi + dt u`` (the exact forward kinematics; Eq. 20 less the
    uncertainty margins)."""
    R, joints, coms, z, com, p = scratch
    for j in range(N_JOINTS):
        p[j] = phi[j] + dt * u[j]
    _pose_row(p, pv, R, joints, coms, z, com)
    best = np.inf
    for k in range(N_PAIRS):
        dk, _, _ = _segment(joints, _PAIR_A[k], _PAIR_B[k])
        best = min(best, dk - unc[k])
    return best


@_kernel
def _verify_row(c: np.ndarray, phi: np.ndarray, d: np.ndarray, G: np.ndarray, unc: np.ndarray, d_now: float,
                dt: float, d_safe: float, chain_length: np.ndarray, pv: np.ndarray,
                scratch: tuple) -> tuple[bool, bool, float]:
    """The exact one-step check of command ``c`` where the displacement bound does not prove it, on the
    lower bounds ``d_k - unc_k`` (``d_now``: their minimum now): ``(checked exactly, safe, lower bound
    predicted)`` (first order where not checked exactly)."""
    d_next = np.inf
    for k in range(N_PAIRS):
        acc = 0.0
        for j in range(N_JOINTS):
            acc += G[k, j] * c[j]
        d_next = min(d_next, d[k] + dt * acc - unc[k])
    nonzero = False
    drop = 0.0
    for j in range(N_JOINTS):
        drop += (dt * abs(c[j])) * chain_length[j]
        nonzero = nonzero or c[j] != 0.0
    check = (d_now - drop < d_safe) if d_now >= d_safe else nonzero
    ok = True
    if check:
        d_next = _lower_distance_after(phi, dt, c, pv, scratch, unc)
        ok = (d_next >= d_safe) if d_now >= d_safe else (d_next >= d_now)
    return check, ok, d_next


@_kernel
def _back_off_row(c: np.ndarray, phi: np.ndarray, d_now: float, dt: float, d_safe: float, backoff: np.ndarray,
                  pv: np.ndarray, scratch: tuple, trial: np.ndarray, unc: np.ndarray) -> tuple[bool, float]:
    """Scale the failed command ``c`` back by ``backoff`` until one passes the exact check (on the lower
    bounds, as :func:`_verify_row`), else stop (``c`` = 0); returns ``(backed_off, lower bound predicted)``."""
    for b in range(backoff.shape[0]):
        for j in range(N_JOINTS):
            trial[j] = backoff[b] * c[j]
        d_trial = _lower_distance_after(phi, dt, trial, pv, scratch, unc)
        if (d_trial >= d_safe) if d_now >= d_safe else (d_trial >= d_now):
            for j in range(N_JOINTS):
                c[j] = trial[j]
            return True, d_trial
    for j in range(N_JOINTS):
        c[j] = 0.0
    return False, d_now  # zero rates leave every distance unchanged


SAFETY_FLAGS = ("non_finite", "rate_limited", "joint_limited", "collision_active", "backed_off", "stopped",
                "predicted_exact", "slowed")
"""The rows of :func:`safety_filter`'s flag block (fields of :class:`runtime.safety.SafetyReport`)."""
SAFETY_VALUES = ("d_min", "d_min_predicted", "change_norm", "d_min_lower", "speed")
"""The rows of :func:`safety_filter`'s value block."""


@_kernel
def safety_filter(u_in: np.ndarray, phi: np.ndarray, joints: np.ndarray, z: np.ndarray, rate_limit: float,
                  lower: np.ndarray, upper: np.ndarray, dt: float, gain: float, d_target: float, d_active: float,
                  d_safe: float, iterations: int, chain_length: np.ndarray, backoff: np.ndarray,
                  pv: np.ndarray, joint_var: np.ndarray, kappa: float, streak: np.ndarray, caution: np.ndarray) -> tuple:
    """:meth:`runtime.safety.SafetyFilter.filter_batch` on ``(N, ·)`` arrays (its docstring's steps):
    per run the caution factor (:func:`runtime.safety.caution_speed` of the joint-angle variances
    ``joint_var`` ``(N, 7)`` rad² and the gate's rejection ``streak`` ``(N, 7)``, with ``caution`` =
    ``(std_full, std_stop, distrust_rejections, distrust_speed)``), the boxes (rate, caution, joint range),
    the barrier's half-spaces with the uncertainty margins of ``joint_var`` (``κ = kappa``), the
    projection, the exact check on the distances' lower bounds, the back-off.

    ``u_in`` may hold non-finite values (those rows are stopped); everything else is checked.
    Returns ``(command (N, 7), flags (8, N), values (5, N), closest_pair (N,))``: the flags ``(non_finite,
    rate_limited, joint_limited, collision_active, backed_off, stopped, predicted_exact, slowed)`` and the values
    ``(d_min, d_min_predicted, change_norm, d_min_lower, speed)`` as rows of one block each (:data:`SAFETY_FLAGS`,
    :data:`SAFETY_VALUES`).
    """
    if not _all_finite(phi):
        raise ValueError("joint_angles: expected finite values, got NaN or infinity")
    if not (_all_finite(joints) and _all_finite(z)):
        raise ValueError("arm: expected finite joint positions and axes, got NaN or infinity")
    if not _all_finite(joint_var):
        raise ValueError("joint_var: expected finite values, got NaN or infinity")
    n = u_in.shape[0]
    cmd = np.empty((n, N_JOINTS))
    flags = np.zeros((8, n), dtype=np.bool_)  # one block each for the flags and the distances: few arrays to box
    values = np.empty((5, n))
    nf, rate_l, joint_l, coll, backed, stopped = flags[0], flags[1], flags[2], flags[3], flags[4], flags[5]
    exact, slowed = flags[6], flags[7]
    d_now_all, d_pred, change, d_low, speed = values[0], values[1], values[2], values[3], values[4]
    std_full, std_stop, distrust, distrust_speed = caution[0], caution[1], caution[2], caution[3]
    closest = np.empty(n, dtype=np.int64)
    rates, finite_part, lo, hi = np.empty(N_JOINTS), np.empty(N_JOINTS), np.empty(N_JOINTS), np.empty(N_JOINTS)
    u_box, trial = np.empty(N_JOINTS), np.empty(N_JOINTS)
    d, G, bound, unc = np.empty(N_PAIRS), np.empty((N_PAIRS, N_JOINTS)), np.empty(N_PAIRS), np.empty(N_PAIRS)
    active = np.empty(N_PAIRS, dtype=np.bool_)
    scratch = (np.empty((N_LINKS, 3, 3)), np.empty((N_LINKS + 1, 3)), np.empty((N_LINKS, 3)),
               np.empty((N_JOINTS, 3)), np.empty(3), np.empty(N_JOINTS))
    d_margin = d_target - d_safe
    for i in range(n):
        c = cmd[i]
        worst = 0.0
        distrusted = False
        for j in range(N_JOINTS):
            worst = max(worst, joint_var[i, j])
            distrusted = distrusted or streak[i, j] >= distrust
        sp = min(max((std_stop - math.sqrt(worst)) / (std_stop - std_full), 0.0), 1.0)
        speed[i] = min(sp, distrust_speed) if distrusted else sp
        bad, rate_l[i], joint_l[i], slowed[i] = _boxes_row(u_in[i], phi[i], rate_limit, speed[i], lower, upper, dt,
                                                           rates, finite_part, lo, hi, u_box)
        nf[i] = bad
        d_now, closest[i], d_lower = _barrier_row(joints[i], z[i], gain, d_target, d_margin, d_active, joint_var[i],
                                                  kappa, d, G, bound, active, unc)
        d_now_all[i] = d_now
        d_low[i] = d_lower
        # step 1: the projection
        for j in range(N_JOINTS):
            c[j] = u_box[j]
        projected = (not bad) and _violated(u_box, G, bound, active, FEASIBLE_TOL)
        if projected:
            _dykstra_row(rates, lo, hi, G, bound, active, iterations, c)
        # step 2: the exact one-step check; step 3: back off, else stop
        check, ok, d_next = _verify_row(c, phi[i], d, G, unc, d_lower, dt, d_safe, chain_length, pv, scratch)
        bo = False
        if not ok:
            bo, d_next = _back_off_row(c, phi[i], d_lower, dt, d_safe, backoff, pv, scratch, trial, unc)
            ok = bo
        zero = True
        differs = False
        sq = 0.0
        for j in range(N_JOINTS):
            zero = zero and c[j] == 0.0
            differs = differs or c[j] != u_box[j]
            sq += (c[j] - finite_part[j]) ** 2
        exact[i] = check or zero
        backed[i] = bo
        coll[i] = (projected or bo) and differs
        stopped[i] = (not ok) or bad
        d_pred[i] = d_next
        change[i] = math.sqrt(sq)
    return cmd, flags, values, closest


# -- the joint-range-aware DLS (plant.controllers.dls_limits_rates) --------------------------------

@_kernel
def _weighted_dls_row(J: np.ndarray, w: np.ndarray, lam: float, r: np.ndarray, out: np.ndarray) -> None:
    """``out = W J^T (J W J^T + λ² E)^{-1} r`` for ``W = diag(w)`` (6×6 Cholesky)."""
    A = np.empty((6, 6))
    for a in range(6):
        for b in range(6):
            acc = 0.0
            for j in range(N_JOINTS):
                acc += J[a, j] * w[j] * J[b, j]
            A[a, b] = acc + (lam * lam if a == b else 0.0)
    y = np.empty(6)
    _cholesky_solve(A, r, y)
    for j in range(N_JOINTS):
        acc = 0.0
        for a in range(6):
            acc += J[a, j] * y[a]
        out[j] = w[j] * acc


@_kernel
def _dls_limits_row(pe: np.ndarray, ne: np.ndarray, Jg: np.ndarray, tp: np.ndarray, td: np.ndarray, p: np.ndarray,
                    joints: np.ndarray, z: np.ndarray, kp: float, kw: float, lam: float, qmax: float,
                    lower: np.ndarray, upper: np.ndarray, margin: float, dt: float, zone: float, w_min: float,
                    k_limit: float, k_barrier: float, gain: float, d_target: float, d_active: float,
                    iterations: int, out: np.ndarray) -> None:
    """:func:`plant.controllers.dls_limits_rates_reference` of one run into ``out`` (7)."""
    J = np.empty((6, N_JOINTS))
    x = np.empty(6)
    r = np.empty(6)
    ones = np.ones(N_JOINTS)
    w = np.empty(N_JOINTS)
    g = np.empty(N_JOINTS)
    qd = np.empty(N_JOINTS)
    lo = np.empty(N_JOINTS)
    hi = np.empty(N_JOINTS)
    clipped = np.empty(N_JOINTS)
    d = np.empty(N_PAIRS)
    G = np.empty((N_PAIRS, N_JOINTS))
    bound = np.empty(N_PAIRS)
    active = np.empty(N_PAIRS, dtype=np.bool_)
    no_var = np.zeros(N_JOINTS)  # exact joint angles: no uncertainty margin
    unc = np.empty(N_PAIRS)
    _task_row(pe, ne, Jg, tp, td, kp, kw, J, x)
    _weighted_dls_row(J, ones, lam, x, qd)  # 1. the plain DLS direction sets the weights
    for j in range(N_JOINTS):
        room = (upper[j] - p[j]) if qd[j] >= 0 else (p[j] - lower[j])
        w[j] = min(max(room / zone, w_min), 1.0)
    _barrier_row(joints, z, gain, d_target, 0.0, d_active, no_var, 0.0, d, G, bound, active, unc)
    for j in range(N_JOINTS):  # 3. the null-space push: out of the limit zones, pairs apart
        g[j] = k_limit * (min(max(1.0 - (p[j] - lower[j]) / zone, 0.0), 1.0)
                          - min(max(1.0 - (upper[j] - p[j]) / zone, 0.0), 1.0))
    for k in range(N_PAIRS):
        if active[k]:
            push = min(max((d_active - d[k]) / (d_active - d_target), 0.0), 1.0)
            nrm = 0.0
            for j in range(N_JOINTS):
                nrm += G[k, j] * G[k, j]
            nrm = max(math.sqrt(nrm), 1e-9)
            for j in range(N_JOINTS):
                g[j] += k_barrier * push * G[k, j] / nrm
    for j in range(N_JOINTS):
        g[j] = w[j] * g[j]  # z = W g
    for a in range(6):
        acc = 0.0
        for j in range(N_JOINTS):
            acc += J[a, j] * g[j]
        r[a] = x[a] - acc
    _weighted_dls_row(J, w, lam, r, qd)  # 2.+3. q̇ = z + W J^T (J W J^T + λ²)^{-1} (ẋ - J z)
    peak = 0.0
    for j in range(N_JOINTS):
        qd[j] += g[j]
        peak = max(peak, abs(qd[j]))
    scale = min(1.0, qmax / max(peak, 1e-12))
    for j in range(N_JOINTS):  # 4. into the rate limit, then onto box ∩ range ∩ barrier
        qd[j] = qd[j] * scale
        lo[j] = max(-qmax, min(((lower[j] + margin) - p[j]) / dt, 0.0))
        hi[j] = min(qmax, max(((upper[j] - margin) - p[j]) / dt, 0.0))
        clipped[j] = min(max(qd[j], lo[j]), hi[j])
    if _violated(clipped, G, bound, active, FEASIBLE_TOL):
        _dykstra_row(qd, lo, hi, G, bound, active, iterations, out)
    else:
        for j in range(N_JOINTS):
            out[j] = clipped[j]


@_kernel
def dls_limits_rates(pe: np.ndarray, ne: np.ndarray, Jg: np.ndarray, tp: np.ndarray, td: np.ndarray,
                     phi: np.ndarray, joints: np.ndarray, z: np.ndarray, kp: float, kw: float, lam: float,
                     qmax: float, lower: np.ndarray, upper: np.ndarray, margin: float, dt: float, zone: float,
                     w_min: float, k_limit: float, k_barrier: float, gain: float, d_target: float, d_active: float,
                     iterations: int) -> np.ndarray:
    """:func:`plant.controllers.dls_limits_rates` on ``(N, ·)`` arrays (task in I, ``joints``/``z`` the
    B-frame pose, ``lower``/``upper`` the joint limits ``(7,)``), ``(N, 7)``."""
    if not (_all_finite(pe) and _all_finite(ne) and _all_finite(tp) and _all_finite(td)):
        raise ValueError("ee_position, ee_direction, target_position, target_direction: expected finite values, "
                         "got NaN or infinity")
    if not _all_finite(Jg):
        raise ValueError("J_gen_E__I: expected finite values, got NaN or infinity")
    if not _all_finite(phi):
        raise ValueError("joint_angles: expected finite values, got NaN or infinity")
    if not (_all_finite(joints) and _all_finite(z)):
        raise ValueError("joint_positions, joint_axes: expected finite values, got NaN or infinity")
    n = pe.shape[0]
    out = np.empty((n, N_JOINTS))
    for i in range(n):
        _dls_limits_row(pe[i], ne[i], Jg[i], tp[i], td[i], phi[i], joints[i], z[i], kp, kw, lam, qmax, lower, upper,
                        margin, dt, zone, w_min, k_limit, k_barrier, gain, d_target, d_active, iterations, out[i])
    return out


@_kernel
def _dls_feature_row(pe: np.ndarray, ne: np.ndarray, Jg: np.ndarray, tp: np.ndarray, tdn: np.ndarray,
                     phi: np.ndarray, joints: np.ndarray, z: np.ndarray, f: np.ndarray, out: np.ndarray) -> None:
    """The observation's ``dls_rates`` feature of one run into ``out`` (7), as ``features`` ``f``
    (:data:`N_FEATURES`) says: the plain DLS (:func:`dls_rates`) or the joint-range-aware one
    (:func:`dls_limits_rates`)."""
    if f[FEATURE_KIND] == 0.0:
        _dls_row(pe, ne, Jg, tp, tdn, f[0], f[1], f[2], f[3], out)
        return
    c = FEATURE_LIMITS
    _dls_limits_row(pe, ne, Jg, tp, tdn, phi, joints, z, f[0], f[1], f[2], f[3], f[FEATURE_LOWER:FEATURE_LOWER + N_JOINTS],
                    f[FEATURE_UPPER:FEATURE_UPPER + N_JOINTS], f[c], f[c + 1], f[c + 2], f[c + 3], f[c + 4], f[c + 5],
                    f[c + 6], f[c + 7], f[c + 8], int(f[c + 9]), out)


@_kernel
def candidate_rates(pe: np.ndarray, ne: np.ndarray, Jg: np.ndarray, tp: np.ndarray, td: np.ndarray, phi: np.ndarray,
                    joints: np.ndarray, z: np.ndarray, F: np.ndarray) -> np.ndarray:
    """The ``dls_rates`` feature of every run ``(N, ·)`` under each row of feature parameters ``F``
    ``(K, N_FEATURES)`` (:attr:`plant.observation.ObservationParams.candidate_kernel_params`):
    ``(N, 7 K)``, candidate after candidate (a choosing policy's ``candidate_rates`` block)."""
    if not (_all_finite(pe) and _all_finite(ne) and _all_finite(tp) and _all_finite(td)):
        raise ValueError("ee_position, ee_direction, target_position, target_direction: expected finite values, "
                         "got NaN or infinity")
    if not (_all_finite(Jg) and _all_finite(phi) and _all_finite(joints) and _all_finite(z)):
        raise ValueError("J_gen_E__I, joint_angles, joint_positions, joint_axes: expected finite values, "
                         "got NaN or infinity")
    n, k = pe.shape[0], F.shape[0]
    out = np.empty((n, k * N_JOINTS))
    for i in range(n):
        for j in range(k):
            _dls_feature_row(pe[i], ne[i], Jg[i], tp[i], td[i], phi[i], joints[i], z[i], F[j],
                             out[i, j * N_JOINTS:(j + 1) * N_JOINTS])
    return out


# -- the env's action clip -------------------------------------------------------------------------

@_kernel
def clip_action(a: np.ndarray, phi: np.ndarray, lower: np.ndarray, upper: np.ndarray, dt: float,
                limit: float) -> tuple:
    """:meth:`plant.batch.ManipulatorBatch.clip_action`: ``(applied, action_clipped, joint_limit_active)``."""
    if not _all_finite(a):
        raise ValueError("action: expected finite joint rates, got NaN or infinity")
    if not _all_finite(phi):
        raise ValueError("joint_angles: expected finite values, got NaN or infinity")
    n = a.shape[0]
    applied = np.empty((n, N_JOINTS))
    clipped_any = np.zeros(n, dtype=np.bool_)
    limited_any = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        for j in range(N_JOINTS):
            c = min(max(a[i, j], -limit), limit)
            lo = min((lower[j] - phi[i, j]) / dt, 0.0)
            hi = max((upper[j] - phi[i, j]) / dt, 0.0)
            x = min(max(c, lo), hi)
            applied[i, j] = x
            clipped_any[i] = clipped_any[i] or c != a[i, j]
            limited_any[i] = limited_any[i] or x != c
    return applied, clipped_any, limited_any


# -- the runtime's per-joint Kalman step -----------------------------------------------------------

@_kernel
def _matched_noise(m2: float, r2: float, explained: float, noise_var: float, adapt_gain: float, adapt_clip: float,
                   min_var: float) -> tuple[float, float]:
    """Covariance matching, one step: the running mean ``m2`` of the squared innovation ``r2`` (clipped at
    ``adapt_clip²`` times its predicted variance ``explained + noise_var``), and the sensor's variance it
    gives, ``m2 - explained``, at least ``min_var``. Returns ``(m2, noise_var)``; the joints' filter and the
    attitude's offset update share it."""
    m2 = (1.0 - adapt_gain) * m2 + adapt_gain * min(r2, adapt_clip * adapt_clip * (explained + noise_var))
    return m2, max(min_var, m2 - explained)


@_kernel
def kalman_joint_step(phi: np.ndarray, P: np.ndarray, rejections: np.ndarray, u: np.ndarray, z: np.ndarray,
                      present: np.ndarray, dt: float, process_var: float, measurement_var: np.ndarray,
                      innovation_m2: np.ndarray, gate_sigma: float, max_rejections: int, adapt_gain: float,
                      adapt_clip: float, min_measurement_var: float) -> tuple:
    """:func:`runtime.estimator._kalman_joint_step_reference` element-wise on ``(n, 7)`` arrays: ``(phi, P,
    rejections, accepted, rejected, reinitialised, measurement_var, innovation_m2)``. ``z`` is read (and
    must be finite) only where ``present``. ``measurement_var`` ``(n, 7)`` is each joint's ``σ_z²``;
    with ``adapt_gain`` > 0 it follows the innovations (covariance matching: the running mean
    ``innovation_m2`` of ``min(y², adapt_clip² S)`` less ``P⁻``, at least ``min_measurement_var``) and
    the estimate's variance is rescaled with it."""
    if not (_all_finite(phi) and _all_finite(P)):
        raise ValueError("joint estimate: expected finite values, got NaN or infinity")
    if not _all_finite(u):
        raise ValueError("commanded_rates: expected finite values, got NaN or infinity")
    n, m = phi.shape
    phi_new = np.empty((n, m))
    P_new = np.empty((n, m))
    R_new = np.empty((n, m))
    m2_new = np.empty((n, m))
    rej_new = np.empty((n, m), dtype=np.int64)
    acc = np.zeros((n, m), dtype=np.bool_)
    rej = np.zeros((n, m), dtype=np.bool_)
    reinit = np.zeros((n, m), dtype=np.bool_)
    for i in range(n):
        for j in range(m):
            phi_pred = phi[i, j] + dt * u[i, j]  # predict with the known command
            P_pred = P[i, j] + process_var
            R = measurement_var[i, j]
            here = present[i, j]
            if here and not math.isfinite(z[i, j]):
                raise ValueError("joint_angles: expected finite values where the mask marks a measurement present")
            zz = z[i, j] if here else phi_pred
            y = zz - phi_pred
            S = P_pred + R
            rejected = here and abs(y) > gate_sigma * math.sqrt(S)
            accepted = here and not rejected
            K = P_pred / S if accepted else 0.0
            r = rejections[i, j] + 1 if rejected else (0 if accepted else rejections[i, j])
            again = r >= max_rejections  # the prediction, not the sensor, is wrong: start again from z
            ph = zz if again else phi_pred + K * y
            pp = R if again else (1.0 - K) * P_pred
            m2 = innovation_m2[i, j]
            if here and adapt_gain > 0.0:  # covariance matching on the innovations
                m2, R1 = _matched_noise(m2, y * y, P_pred, R, adapt_gain, adapt_clip, min_measurement_var)
                pp = pp * (R1 / R)  # the measurement-dominated variance scales with the sensor's
                R = R1
            phi_new[i, j] = ph
            P_new[i, j] = pp
            R_new[i, j] = R
            m2_new[i, j] = m2
            rej_new[i, j] = 0 if again else r
            acc[i, j], rej[i, j], reinit[i, j] = accepted, rejected, again
    return phi_new, P_new, rej_new, acc, rej, reinit, R_new, m2_new


# -- the runtime's joint-angle offset: its extended-Kalman step -------------------------------------

@_kernel
def _offset_ekf_row(x: np.ndarray, Px: np.ndarray, y: np.ndarray, H: np.ndarray, joint_var: np.ndarray,
                    noise: np.ndarray, process_var: np.ndarray, gate_sigma: float, out_x: np.ndarray,
                    out_P: np.ndarray) -> bool:
    """One run of :func:`runtime.estimator._offset_update_reference`: the state ``x`` (``nx``) and its
    covariance into ``out_x``, ``out_P``; ``joint_var`` (the first ``len(joint_var)`` states' measurement
    error), ``process_var`` (``nx``). Returns whether the measurement passed the gate."""
    k, nx = H.shape
    P = Px.copy()
    for j in range(nx):
        P[j, j] += process_var[j]
    HP = np.empty((k, nx))
    for a in range(k):
        for j in range(nx):
            acc = 0.0
            for i in range(nx):
                acc += H[a, i] * P[i, j]
            HP[a, j] = acc
    S = np.empty((k, k))
    nv = joint_var.shape[0]
    for a in range(k):
        for b in range(k):
            acc = 0.0
            for j in range(nx):
                acc += HP[a, j] * H[b, j]
            for j in range(nv):
                acc += H[a, j] * joint_var[j] * H[b, j]
            S[a, b] = acc + (noise[a] if a == b else 0.0)
    sol = np.empty(k)
    _cholesky_solve(S, y, sol)
    m2 = 0.0
    for a in range(k):
        m2 += y[a] * sol[a]
    if not m2 <= gate_sigma * gate_sigma:
        out_x[:] = x
        out_P[:, :] = P
        return False
    X = np.empty((k, nx))  # S⁻¹ H P; the gain K = Xᵀ (S and P symmetric)
    col = np.empty(k)
    for j in range(nx):
        for a in range(k):
            col[a] = HP[a, j]
        _cholesky_solve(S, col, sol)
        for a in range(k):
            X[a, j] = sol[a]
    for j in range(nx):
        acc = 0.0
        for a in range(k):
            acc += X[a, j] * y[a]
        out_x[j] = x[j] + acc
    for i in range(nx):
        for j in range(nx):
            acc = 0.0
            for a in range(k):
                acc += X[a, i] * HP[a, j]
            out_P[i, j] = P[i, j] - acc
    for i in range(nx):
        for j in range(i + 1, nx):
            v = 0.5 * (out_P[i, j] + out_P[j, i])
            out_P[i, j] = v
            out_P[j, i] = v
    return True


@_kernel
def offset_ekf_step(x: np.ndarray, Px: np.ndarray, y: np.ndarray, H: np.ndarray, joint_var: np.ndarray,
                    noise: np.ndarray, process_var: np.ndarray, gate_sigma: float) -> tuple:
    """:func:`runtime.estimator._offset_update_reference` of ``m`` runs: the offset's state ``x`` ``(m, nx)``
    and its covariance ``(m, nx, nx)``, the innovation ``y`` ``(m, k)``, its Jacobian in the state ``H``
    ``(m, k, nx)``, the joint estimate's variance ``(m, 7)``, the measurement noise ``(m, k)`` and the
    state's random walk ``process_var`` ``(nx,)``. Returns ``(x, Px, accepted (m,))``."""
    if not (_all_finite(y) and _all_finite(H)):
        raise ValueError("offset measurement: expected finite values, got NaN or infinity")
    m = x.shape[0]
    new_x = np.empty_like(x)
    new_P = np.empty_like(Px)
    accepted = np.zeros(m, dtype=np.bool_)
    for i in range(m):
        accepted[i] = _offset_ekf_row(x[i], Px[i], y[i], H[i], joint_var[i], noise[i], process_var, gate_sigma,
                                      new_x[i], new_P[i])
    return new_x, new_P, accepted


ATTITUDE_PROBE_STEP = 1e-6
"""The forward-difference step of the base's predicted turn in the joint angles (rad) and in the base's
relative moments of inertia (the attitude's measurement Jacobian)."""


@_kernel
def _base_turn_rate(phi: np.ndarray, pv: np.ndarray, rates: np.ndarray, scratch: tuple, w: np.ndarray) -> None:
    """``w = H_ω(phi) rates`` (3) with the parameters ``pv``: the base's angular rate in B (Eq. 12)."""
    R, joints, coms, z, com, Hb, Jf, Jg = scratch
    _pose_row(phi, pv, R, joints, coms, z, com)
    _jacobians_row(pv, R, joints, coms, z, com, Hb, Jf, Jg)
    for a in range(3):
        acc = 0.0
        for j in range(N_JOINTS):
            acc += Hb[3 + a, j] * rates[j]
        w[a] = acc


@_kernel
def _attitude_innovation_row(x: np.ndarray, phi0: np.ndarray, phi1: np.ndarray, q0: np.ndarray, q1: np.ndarray,
                             rates: np.ndarray, dt: float, pv: np.ndarray, y: np.ndarray, Hy: np.ndarray) -> None:
    """One run of the innovation of :func:`runtime.estimator._attitude_offset_update_reference`. ``x``: the
    joint-angle offset (7) and the base's principal moments' relative error (3). The measured turn (the
    body-frame rotation vector of ``q0⁻¹ ⊗ q1``) less Simpson's ``dt (ω₀ + 4 ω½ + ω₁) / 6`` at the joints
    ``phi - offset`` and the base's moments ``I (1 + s)`` into ``y`` (3); its Jacobian in ``x`` into ``Hy``
    (3×10; forward differences at the step's middle)."""
    scratch = (np.empty((N_LINKS, 3, 3)), np.empty((N_LINKS + 1, 3)), np.empty((N_LINKS, 3)),
               np.empty((N_JOINTS, 3)), np.empty(3), np.empty((6, N_JOINTS)), np.empty((6, N_JOINTS)),
               np.empty((6, N_JOINTS)))
    p = np.empty_like(pv)
    _with_base_moments(pv, x[N_JOINTS:], p)  # the base's inertia at the estimate
    probe = np.empty(N_JOINTS)
    w0 = np.empty(3)
    w1 = np.empty(3)
    wm = np.empty(3)
    wd = np.empty(3)
    for j in range(N_JOINTS):
        probe[j] = phi0[j] - x[j]
    _base_turn_rate(probe, p, rates, scratch, w0)
    for j in range(N_JOINTS):
        probe[j] = phi1[j] - x[j]
    _base_turn_rate(probe, p, rates, scratch, w1)
    for j in range(N_JOINTS):
        probe[j] = 0.5 * (phi0[j] + phi1[j]) - x[j]
    _base_turn_rate(probe, p, rates, scratch, wm)
    for j in range(N_JOINTS):  # the estimate is φ - b: the turn's Jacobian in b is minus that in φ
        probe[j] += ATTITUDE_PROBE_STEP
        _base_turn_rate(probe, p, rates, scratch, wd)
        probe[j] -= ATTITUDE_PROBE_STEP
        for a in range(3):
            Hy[a, j] = -dt * (wd[a] - wm[a]) / ATTITUDE_PROBE_STEP
    for c in range(3):
        k = _P_BASE_I + 4 * c
        p[k] += pv[k] * ATTITUDE_PROBE_STEP
        _base_turn_rate(probe, p, rates, scratch, wd)
        p[k] -= pv[k] * ATTITUDE_PROBE_STEP
        for a in range(3):
            Hy[a, N_JOINTS + c] = dt * (wd[a] - wm[a]) / ATTITUDE_PROBE_STEP
    # q0⁻¹ ⊗ q1, then its rotation vector (angle in [0, π]; the limit 2 v at the identity)
    aw, ax, ay, az = q0[0], -q0[1], -q0[2], -q0[3]
    bw, bx, by, bz = q1[0], q1[1], q1[2], q1[3]
    rw = aw * bw - ax * bx - ay * by - az * bz
    rx = aw * bx + ax * bw + ay * bz - az * by
    ry = aw * by - ax * bz + ay * bw + az * bx
    rz = aw * bz + ax * by - ay * bx + az * bw
    if rw < 0.0:
        rw, rx, ry, rz = -rw, -rx, -ry, -rz
    s = math.sqrt(rx * rx + ry * ry + rz * rz)
    f = 2.0 * math.atan2(s, rw) / s if s > 1e-15 else 2.0
    y[0] = f * rx - dt * (w0[0] + 4.0 * wm[0] + w1[0]) / 6.0
    y[1] = f * ry - dt * (w0[1] + 4.0 * wm[1] + w1[1]) / 6.0
    y[2] = f * rz - dt * (w0[2] + 4.0 * wm[2] + w1[2]) / 6.0


@_kernel
def _innovation_spread(H: np.ndarray, Px: np.ndarray, joint_var: np.ndarray, process_var: np.ndarray) -> float:
    """The innovation's variance per row that the state's and the joints' uncertainty explain,
    ``tr(H (Px + diag(process_var)) Hᵀ + H_b diag(joint_var) H_bᵀ) / k``: what is left of ``E[yᵀy] / k`` is
    the sensor's."""
    k, nx = H.shape
    acc = 0.0
    for a in range(k):
        for i in range(nx):
            hp = 0.0
            for j in range(nx):
                hp += H[a, j] * Px[j, i]
            acc += (hp + H[a, i] * process_var[i]) * H[a, i]
        for j in range(joint_var.shape[0]):
            acc += H[a, j] * H[a, j] * joint_var[j]
    return acc / k


@_kernel
def attitude_offset_step(x: np.ndarray, Px: np.ndarray, phi0: np.ndarray, phi1: np.ndarray, q0: np.ndarray,
                         q1: np.ndarray, rates: np.ndarray, joint_var: np.ndarray, dt: float, pv: np.ndarray,
                         increment_var: np.ndarray, increment_m2: np.ndarray, turns: np.ndarray, adapt_gain: float,
                         adapt_clip: float, min_increment_var: float, process_var: np.ndarray,
                         gate_sigma: float) -> tuple:
    """:func:`runtime.estimator._attitude_offset_update_reference` of ``m`` runs: the base's measured turn
    over the step (``q0``, ``q1`` ``(m, 4)``, the measured attitudes) against the turn that the filtered
    joints ``phi0``, ``phi1`` ``(m, 7)`` less the offset, under the commanded ``rates``, give a base of
    moments ``I (1 + s)``, then :func:`offset_ekf_step`'s row with each run's noise ``increment_var`` ``(m,)``
    per axis. ``x`` ``(m, 10)``: the offset and ``s``; ``Px`` their covariance. With ``adapt_gain`` > 0 the
    noise follows the innovations (covariance matching, as the joints' does: ``increment_m2`` the running mean
    of ``min(|y|²/3, adapt_clip² S)``, the noise that less what the state and the joints explain, at least
    ``min_increment_var``), for the next step; and the first ``1 / adapt_gain`` measured turns of a run
    (``turns`` ``(m,)``, counted) only measure the noise (their plain mean) and leave ``x`` alone: a sensor
    noisier than modelled would otherwise be learnt from at once (their ``|y|²/3`` clipped as after). Returns ``(x, Px, rejected (m,): the gate
    refused the step, increment_var, increment_m2, turns)``."""
    if not (_all_finite(phi0) and _all_finite(phi1) and _all_finite(x) and _all_finite(q0)
            and _all_finite(q1) and _all_finite(rates)):
        raise ValueError("attitude offset: expected finite values, got NaN or infinity")
    m = x.shape[0]
    new_x = np.empty_like(x)
    new_P = np.empty_like(Px)
    rejected = np.zeros(m, dtype=np.bool_)
    new_var = increment_var.copy()
    new_m2 = increment_m2.copy()
    new_turns = turns + 1
    warmup = int(round(1.0 / adapt_gain)) if adapt_gain > 0.0 else 0
    y = np.empty(3)
    Hy = np.empty((3, x.shape[1]))
    noise = np.empty(3)
    for i in range(m):
        _attitude_innovation_row(x[i], phi0[i], phi1[i], q0[i], q1[i], rates[i], dt, pv, y, Hy)
        explained = _innovation_spread(Hy, Px[i], joint_var[i], process_var)
        r2 = (y[0] * y[0] + y[1] * y[1] + y[2] * y[2]) / 3.0
        if turns[i] < warmup:  # measure the sensor's noise first: the plain mean, clipped (a push is not noise)
            new_x[i] = x[i]
            new_P[i] = Px[i]
            new_m2[i], new_var[i] = _matched_noise(increment_m2[i], r2, explained, increment_var[i],
                                                   1.0 / (turns[i] + 1.0), adapt_clip, min_increment_var)
            continue
        noise[:] = increment_var[i]
        rejected[i] = not _offset_ekf_row(x[i], Px[i], y, Hy, joint_var[i], noise, process_var, gate_sigma,
                                          new_x[i], new_P[i])
        if adapt_gain > 0.0:
            new_m2[i], new_var[i] = _matched_noise(increment_m2[i], r2, explained, increment_var[i], adapt_gain,
                                                   adapt_clip, min_increment_var)
    return new_x, new_P, rejected, new_var, new_m2, new_turns


# -- the runtime's fused steps: a few kernel calls around the policy --------------------------------

@_kernel
def _check_finite_inputs(r0: np.ndarray, q: np.ndarray, qd: np.ndarray, tp: np.ndarray, td: np.ndarray,
                         v0: np.ndarray, w0: np.ndarray) -> None:
    """The state, command, target and measured base velocities of an observation: finite or ``ValueError``."""
    if not (_all_finite(r0) and _all_finite(q)):
        raise ValueError("state: expected finite values, got NaN or infinity")
    if not _all_finite(qd):
        raise ValueError("last_action: expected finite values, got NaN or infinity")
    if not (_all_finite(tp) and _all_finite(td)):
        raise ValueError("target: expected finite values, got NaN or infinity")
    if not (_all_finite(v0) and _all_finite(w0)):
        raise ValueError("base velocities: expected finite values, got NaN or infinity")


@_kernel
def kinematics_and_observe(r0: np.ndarray, q: np.ndarray, phi: np.ndarray, qd: np.ndarray, tp: np.ndarray,
                           td: np.ndarray, v0: np.ndarray, has_v0: np.ndarray, w0: np.ndarray, has_w0: np.ndarray,
                           pv: np.ndarray, features: np.ndarray) -> tuple:
    """:func:`arm_kinematics` of ``phi`` and :func:`observe_from_B` of the state in one call (the stateless
    control step before the policy). ``v0`` / ``w0`` ``(1 or N, 3)``: measured base velocities, used in the runs
    ``has_v0`` / ``has_w0`` ``(N,)``; ``features``: :data:`N_FEATURES` values
    (:meth:`plant.observation.ObservationParams.kernel_params`). Returns what the step
    uses, in few arrays: ``(joint_positions (N, 9, 3), joint_axes (N, 7, 3), obs (N, 59), task (2, N))``, the
    task rows ``(d_et, a_et)``."""
    _check_finite_inputs(r0, q, qd, tp, td, v0, w0)
    arm = arm_kinematics(phi, pv)
    n = phi.shape[0]
    obs, d_et, a_et, U, d_min, pair, dls = _observation_outputs(n)
    _observe_rows_from_B(r0, q, phi, qd, tp, td, v0, has_v0, w0, has_w0, arm[0], arm[1], arm[3], arm[5], arm[7],
                         features, obs, d_et, a_et, U, d_min, pair, dls)
    task = np.empty((2, n))  # one array to box instead of two
    task[0] = d_et
    task[1] = a_et
    return arm[1], arm[3], obs, task


ESTIMATOR_CONSTANTS = ("dt", "process_var", "gate_sigma", "max_rejections", "adapt_gain", "adapt_clip",
                       "min_measurement_var", "com_gain_min")
"""The entries of :func:`estimate_and_observe`'s ``constants`` vector, in order."""


@_kernel
def estimate_and_observe(phi: np.ndarray, P: np.ndarray, rejections: np.ndarray, quat0: np.ndarray,
                         com0: np.ndarray, count0: np.ndarray, H0: np.ndarray, R: np.ndarray, m2: np.ndarray,
                         offset: np.ndarray, base_moments: np.ndarray, use_offset: bool, u: np.ndarray, z: np.ndarray,
                         present: np.ndarray, q_meas: np.ndarray, has_q: bool, r0_meas: np.ndarray, has_r0: bool,
                         observe: bool, qd: np.ndarray, tp: np.ndarray, td: np.ndarray, v0: np.ndarray, has_v0: np.ndarray,
                         w0: np.ndarray, has_w0: np.ndarray, pv: np.ndarray, constants: np.ndarray,
                         features: np.ndarray) -> tuple:
    """One update of :class:`runtime.estimator.StateEstimator` for ``N`` runs and, where ``observe``, the
    observation of the estimate (the session's control step before the policy), in one call.

    The run state (``phi, P, rejections, quat0, com0, count0, H0, R, m2, offset, base_moments``, as ``_RunState``
    keeps it: ``base_moments`` ``(N, 3)`` its ``inertia``), the measurement (commanded rates ``u``; joint angles
    ``z`` read where ``present``; a measured attitude ``q_meas`` (unit, checked) where ``has_q``, a base position
    ``r0_meas`` where ``has_r0``) and ``constants`` (:data:`ESTIMATOR_CONSTANTS`). In order:
    :func:`kalman_joint_step`; the estimate ``phi - offset`` (``use_offset``; else ``phi``); the arm's kinematics
    there, with the base's moments ``I (1 + base_moments)`` where ``use_offset``
    (:func:`arm_kinematics_of_runs`; else the model's, :func:`arm_kinematics`); the attitude (the measured
    one, else :func:`quat_rotate_body` by ``ω̄_B dt``, ``ω_B = H_base__B[3:] u`` averaged over the step's start
    ``H0`` and end) and :func:`quat_to_rotation`; the conserved CoM refined by a measured base position (gain
    ``max(1/count, com_gain_min)``) and the base position from it (``r_0 = r_g - R_I_B c_g``); then
    :func:`observe_from_B` of the estimate with the last action ``qd``, the target and the measured base
    velocities (as :func:`kinematics_and_observe`). The NumPy reference is the estimator's
    ``_update_reference`` followed by :func:`plant.observation.build_observation_reference`.

    Returns ``(joints, rejections, flags, arm, quat, base, obs, scalars)``, in few arrays (numba boxes each
    returned array separately): ``joints`` ``(7, N, 7)`` the rows ``(phi, P, measurement_var, innovation_m2,
    estimate, joint_std, measurement_std)``, ``flags`` ``(4, N, 7)`` the rows ``(accepted, rejected,
    reinitialised, missing)``, ``base`` ``(2, N, 3)`` the rows ``(com, r0)``, ``scalars`` ``(3, N)`` the rows
    ``(com_count, d_et, a_et)``; ``obs`` has ``N`` rows where ``observe`` (else none, and ``d_et``, ``a_et``
    are NaN).
    """
    dt, process_var, gate, max_rej = constants[0], constants[1], constants[2], int(constants[3])
    adapt_gain, adapt_clip, min_var, com_gain_min = constants[4], constants[5], constants[6], constants[7]
    if not (_all_finite(quat0) and _all_finite(com0) and _all_finite(H0) and _all_finite(offset)
            and _all_finite(base_moments)):
        raise ValueError("estimator state: expected finite values, got NaN or infinity")
    if has_q and not _all_finite(q_meas):
        raise ValueError("base_quaternion_wxyz: expected finite values, got NaN or infinity")
    if has_r0 and not _all_finite(r0_meas):
        raise ValueError("base_position: expected finite values, got NaN or infinity")
    n = phi.shape[0]
    j_phi, j_P, j_rej, acc, rej, reinit, j_R, j_m2 = kalman_joint_step(
        phi, P, rejections, u, z, present, dt, process_var, R, m2, gate, max_rej, adapt_gain, adapt_clip, min_var)
    joints = np.empty((7, n, N_JOINTS))
    flags = np.empty((4, n, N_JOINTS), dtype=np.bool_)
    for i in range(n):
        for j in range(N_JOINTS):
            joints[0, i, j] = j_phi[i, j]
            joints[1, i, j] = j_P[i, j]
            joints[2, i, j] = j_R[i, j]
            joints[3, i, j] = j_m2[i, j]
            joints[4, i, j] = j_phi[i, j] - offset[i, j] if use_offset else j_phi[i, j]
            joints[5, i, j] = math.sqrt(j_P[i, j])
            joints[6, i, j] = math.sqrt(j_R[i, j])
            flags[0, i, j], flags[1, i, j], flags[2, i, j] = acc[i, j], rej[i, j], reinit[i, j]
            flags[3, i, j] = not present[i, j]
    est = joints[4]
    arm = arm_kinematics_of_runs(est, pv, base_moments) if use_offset else arm_kinematics(est, pv)
    H1, c_B = arm[5], arm[4]
    if has_q:
        quat = q_meas.copy()
    else:
        theta = np.empty((n, 3))
        for i in range(n):
            for a in range(3):  # ω_0 in B averaged over the step's start and end (Eq. 12), times dt
                theta[i, a] = 0.5 * (_base_rate(H0[i], u[i], a) + _base_rate(H1[i], u[i], a)) * dt
        quat = quat_rotate_body(quat0, theta)
    R_I_B = quat_to_rotation(quat)
    base = np.empty((2, n, 3))  # rows (com, r0): few arrays to box
    com, r0 = base[0], base[1]
    scalars = np.empty((3, n))  # rows (com_count, d_et, a_et)
    count = scalars[0]
    for i in range(n):
        count[i] = count0[i]
        for a in range(3):
            com[i, a] = com0[i, a]
    for i in range(n):
        if has_r0:  # refine the conserved CoM with the measured base position
            count[i] = count0[i] + 1.0
            gain = max(1.0 / count[i], com_gain_min)
            for a in range(3):
                com[i, a] = com0[i, a] + gain * (r0_meas[i, a] + _rotated(R_I_B[i], c_B[i], a) - com0[i, a])
        for a in range(3):  # r_0 = r_g - R_I_B c_g
            r0[i, a] = com[i, a] - _rotated(R_I_B[i], c_B[i], a)
    m = n if observe else 0
    obs, d_et, a_et, U, d_min, pair, dls = _observation_outputs(m)
    if observe:
        _check_finite_inputs(r0, quat, qd, tp, td, v0, w0)
        _observe_rows_from_B(r0, quat, est, qd, tp, td, v0, has_v0, w0, has_w0, arm[0], arm[1], arm[3], H1, arm[7],
                             features, obs, d_et, a_et, U, d_min, pair, dls)
        scalars[1] = d_et
        scalars[2] = a_et
    else:
        scalars[1] = np.nan  # no observation
        scalars[2] = np.nan
    return joints, j_rej, flags, arm, quat, base, obs, scalars


# -- compile and warm ---------------------------------------------------------------------------

def rows(x: object, batch: tuple[int, ...], tail: tuple[int, ...], dtype: type = np.float64) -> np.ndarray:
    """``x`` broadcast to ``batch + tail`` as writable C-contiguous rows ``(N, *tail)`` of ``dtype``: what
    every kernel takes (no copy where ``x`` already is that). One array type per argument means one
    compiled signature per kernel, the one :func:`warm_up` compiles: no request ever compiles."""
    shape = batch + tail
    if not (isinstance(x, np.ndarray) and x.dtype == dtype):
        x = np.asarray(x, dtype=dtype)
    if x.shape != shape:
        k = x.ndim
        if k and x.shape == shape[len(shape) - k:] and x.size == math.prod(shape):
            x = x.reshape(shape)  # only leading axes of length 1 are missing, e.g. (7,) for (1, 7)
        else:
            x = np.broadcast_to(x, shape)
    if not (x.flags.c_contiguous and x.flags.writeable):
        x = np.array(x, dtype=dtype, order="C")
    return x if len(batch) == 1 else x.reshape((-1,) + tail)


def cache_dir() -> str | None:
    """Where the compiled kernels are cached: ``NUMBA_CACHE_DIR`` if set, else ``None`` (numba's
    default: ``__pycache__`` next to this file, else its per-user folder)."""
    return os.environ.get("NUMBA_CACHE_DIR") or None


def warm_up() -> dict[str, Any]:
    """Compile (or load from the cache) and run every kernel once on a small batch.

    Returns ``{"seconds": …, "cache": "disk" | "memory", "cache_dir": …}``; logs the time and, where
    no cache folder was writable (numba compiled in memory), says so.
    """
    from plant.params import DEFAULT_PARAMS

    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pv = packed_params(DEFAULT_PARAMS)
        phi = np.zeros((1, N_JOINTS))
        phi[0, 3] = 2.5  # an elbow fold: the barrier, the projection and the exact check all run
        u = np.full((1, N_JOINTS), 0.1)
        arm_pose(phi, pv)
        R, joints, coms, z, com, H, Jf, Jg = arm_kinematics(phi, pv)
        arm_jacobians(R, joints, coms, z, com, pv)
        r0 = np.zeros((1, 3))
        q = np.array([[1.0, 0.0, 0.0, 0.0]])
        quat_to_rotation(q)
        quat_rotate_body(q, r0)
        RI, jI, zI, cI, pe, ne, gI, HI, JgI, JfI = in_inertial_frame(r0, q, R, joints, coms, z, com, H, Jf, Jg)
        integrate(r0, q, phi, u, 0.03, H, com, pv)
        pair_distances(joints)
        d, G = pair_distance_gradients(joints, z)
        tp = np.array([[0.5, 1.6, 1.0]])
        td = np.array([[0.0, 1.0, 0.0]])
        features = np.zeros(N_FEATURES)
        features[:FEATURE_KIND] = (1.0, 1.0, 0.05, 0.15, 10.0, 100.0)
        features[FEATURE_LIMITS:FEATURE_LOWER] = (0.02, 0.03, 0.6, 0.3, 0.1, 0.1, 1.0, 0.12, 0.3, 60.0)
        features[FEATURE_LOWER:FEATURE_UPPER], features[FEATURE_UPPER:] = -np.pi, np.pi
        for kind in (0.0, 1.0):  # the plain feature and the joint-range-aware one
            features[FEATURE_KIND] = kind
            observation(r0, q, phi, u, tp, td, r0, False, r0, False, pe, ne, HI, JgI, joints, z, features)
        dls_rates(pe, ne, JgI, tp, td, 1.0, 1.0, 0.05, 0.15)
        dls_limits_rates(pe, ne, JgI, tp, td, phi, joints, z, 1.0, 1.0, 0.05, 0.15, np.full(7, -np.pi),
                         np.full(7, np.pi), 0.02, 0.03, 0.6, 0.3, 0.1, 0.1, 1.0, 0.12, 0.3, 60)
        observe_from_B(r0, q, phi, u, tp, td, r0, True, r0, False, R, joints, z, H, Jg, features)
        clip_action(u, phi, np.full(7, -np.pi), np.full(7, np.pi), 0.03, 0.15)
        step_and_observe(r0, q, phi, u, 0.03, H, com, pv, tp, td, features)
        kalman_joint_step(phi, np.ones((1, 7)), np.zeros((1, 7), dtype=np.int64), u, phi,
                          np.ones((1, 7), dtype=np.bool_), 0.03, 1e-6, np.full((1, 7), 2.5e-3), np.full((1, 7), 5e-3),
                          4.0, 8, 0.02, 3.0, 1e-8)
        xo, Po, walk = np.zeros((1, 10)), np.eye(10)[None] * 1e-4, np.full(10, 1e-10)
        offset_ekf_step(xo, Po, np.zeros((1, 6)), np.zeros((1, 6, 10)), np.full((1, 7), 1e-6), np.full((1, 6), 1e-6),
                        walk, 6.0)
        for turns in (0, 99):  # measuring the noise, then learning
            attitude_offset_step(xo, Po, phi, phi, q, q, u, np.full((1, 7), 1e-6), 0.03, pv, np.full(1, 1e-10),
                                 np.full(1, 1e-10), np.full(1, turns, dtype=np.int64), 0.02, 3.0, 1e-10, walk, 6.0)
        no_run = np.zeros(1, dtype=np.bool_)
        kinematics_and_observe(r0, q, phi, u, tp, td, r0, no_run, r0, no_run, pv, features)
        P1 = np.full((1, 7), 1e-3)
        m2 = np.full((1, 7), 5e-3)
        constants = np.array([0.03, 1e-6, 4.0, 8.0, 0.02, 3.0, 1e-6, 0.01])
        for flag in (False, True):  # each boolean argument is one type: both values run
            estimate_and_observe(phi, P1, np.zeros((1, 7), dtype=np.int64), q, r0, np.ones(1), H, P1, m2,
                                 np.zeros((1, 7)), np.zeros((1, 3)), flag, u, phi, np.ones((1, 7), dtype=np.bool_),
                                 q, flag, r0, flag, flag, u, tp, td, r0, no_run, r0, no_run, pv, constants, features)
        lo, hi = np.full((1, 7), -0.15), np.full((1, 7), 0.15)
        project_onto(u, u, G, d, d < 0.3, lo, hi, 60, np.ones(1, dtype=np.bool_))
        lengths = np.cumsum(DEFAULT_PARAMS.lengths[::-1])[::-1][1:].copy()
        safety_filter(u, phi, joints, z, 0.15, np.full(7, -np.pi), np.full(7, np.pi), 0.03, 1.0, 0.12, 0.3, 0.1,
                      60, lengths, np.array([0.5, 0.25, 0.1]), pv, np.zeros((1, 7)), 3.0,
                      np.zeros((1, 7), dtype=np.int64), np.array([0.06, 0.2, 3.0, 0.1]))
    seconds = time.perf_counter() - t0
    failed = [str(w.message) for w in caught if "cache" in str(w.message).lower()]
    mode = "memory" if IN_MEMORY or failed else "disk"
    if mode == "memory":
        log.warning("compiled kernels: compiled in memory in %.2f s (no writable cache folder; "
                    "NUMBA_CACHE_DIR=%s)%s", seconds, cache_dir(), f": {failed[0]}" if failed else "")
    else:
        log.info("compiled kernels ready in %.2f s (cache: %s)", seconds, cache_dir() or "numba default")
    return {"seconds": round(seconds, 3), "cache": mode, "cache_dir": cache_dir()}
