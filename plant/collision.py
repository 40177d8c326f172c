"""Self-collision distances between the links' axis segments (Eq. 20, Table 2).

Each link is its axis segment from its joint to the next joint (link 8: to the tip).
Two links are in contact when their axes are closer than two cylinder radii (0.1 m).
Distances depend on the joint angles only: a rigid motion of the whole arm (which is
what the floating base adds) does not change them.

Production path: :func:`pair_distances`, :func:`min_link_distance` and
:func:`pair_distance_gradients` run the compiled kernels of :mod:`plant.kernels`;
:func:`segment_distance`, :func:`pair_distances_reference` and
:func:`pair_distance_gradients_reference` are the NumPy reference the tests hold them to.
"""

from __future__ import annotations

import numpy as np

from plant import kernels
from plant.kinematics import cross
from plant.params import LINK_PAIRS, N_JOINTS

_PAIR_A = np.array([a - 1 for a, _ in LINK_PAIRS])
_PAIR_B = np.array([b - 1 for _, b in LINK_PAIRS])
PAIR_NAMES = tuple(f"d{a}{b}" for a, b in LINK_PAIRS)
"""Names of the distances of Eq. (20), in the order of :data:`plant.params.LINK_PAIRS`."""


def segment_distance(
    p1: np.ndarray, q1: np.ndarray, p2: np.ndarray, q2: np.ndarray, eps: float = 1e-12
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact minimum distance between segments [p1, q1] and [p2, q2], batched over ``(...)``.

    Closed form (clamped closest points; parallel segments handled). Returns
    ``(distance, s, t)`` with the closest points ``p1 + s (q1 - p1)`` and ``p2 + t (q2 - p2)``.
    """
    d1 = q1 - p1
    d2 = q2 - p2
    r = p1 - p2
    a = (d1 * d1).sum(-1)
    e = (d2 * d2).sum(-1)
    f = (d2 * r).sum(-1)
    c = (d1 * r).sum(-1)
    b = (d1 * d2).sum(-1)
    a_safe = np.where(a > eps, a, 1.0)
    e_safe = np.where(e > eps, e, 1.0)
    denom = a * e - b * b
    parallel = denom <= eps * np.maximum(a * e, eps)
    s = np.where(parallel, 0.0, np.clip((b * f - c * e) / np.where(parallel, 1.0, denom), 0.0, 1.0))
    t = (b * s + f) / e_safe
    s = np.where(t < 0.0, np.clip(-c / a_safe, 0.0, 1.0), np.where(t > 1.0, np.clip((b - c) / a_safe, 0.0, 1.0), s))
    t = np.clip(t, 0.0, 1.0)
    # Degenerate (point) segments.
    s = np.where(a > eps, s, 0.0)
    t = np.where(e > eps, t, np.where(a > eps, t, 0.0))
    diff = (p1 + s[..., None] * d1) - (p2 + t[..., None] * d2)
    return np.sqrt((diff * diff).sum(-1)), s, t


def _rows(name: str, x: np.ndarray, tail: tuple[int, int]) -> tuple[np.ndarray, tuple[int, ...]]:
    x = np.asarray(x, dtype=float)
    if x.ndim < 2 or x.shape[-2:] != tail:
        raise ValueError(f"{name}: expected shape (..., {tail[0]}, {tail[1]}), got {x.shape}")
    return kernels.rows(x, x.shape[:-2], tail), x.shape[:-2]


def pair_distances(joint_positions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distances of the link pairs of Eq. (20) from ``joint_positions`` ``(..., 9, 3)`` (compiled).

    Returns ``(d, s, t)``, each ``(..., 9)``, pairs in the order of ``LINK_PAIRS``.
    """
    j, batch = _rows("joint_positions", joint_positions, (9, 3))
    d, s, t = kernels.pair_distances(j)
    shape = batch + (len(_PAIR_A),)
    return d.reshape(shape), s.reshape(shape), t.reshape(shape)


def pair_distances_reference(joint_positions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """NumPy reference of :func:`pair_distances`."""
    starts = joint_positions[..., :-1, :]
    ends = joint_positions[..., 1:, :]
    return segment_distance(
        starts[..., _PAIR_A, :], ends[..., _PAIR_A, :], starts[..., _PAIR_B, :], ends[..., _PAIR_B, :]
    )


def min_link_distance(joint_positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``d_min`` of Eq. (20) and the index of the closest pair (into ``LINK_PAIRS``)."""
    d, _, _ = pair_distances(joint_positions)
    idx = np.argmin(d, axis=-1)
    return np.take_along_axis(d, idx[..., None], axis=-1)[..., 0], idx


def pair_distance_gradients(
    joint_positions: np.ndarray, joint_axes: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pair distances ``(..., 9)`` and their gradients ``(..., 9, 7)`` with respect to the 7 joint
    angles (compiled; :func:`pair_distance_gradients_reference` has the equations)."""
    j, batch = _rows("joint_positions", joint_positions, (9, 3))
    z = kernels.rows(joint_axes, batch, (N_JOINTS, 3))
    d, G = kernels.pair_distance_gradients(j, z)
    return d.reshape(batch + (len(_PAIR_A),)), G.reshape(batch + (len(_PAIR_A), N_JOINTS))


def pair_distance_gradients_reference(
    joint_positions: np.ndarray, joint_axes: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """NumPy reference of :func:`pair_distance_gradients`: distances and their joint-angle gradients.

    ``joint_positions`` ``(..., 9, 3)``, ``joint_axes`` ``(..., 7, 3)`` in one frame.
    Returns ``(d, grad)`` of shapes ``(..., 9)`` and ``(..., 9, 7)``: ``ḋ = grad @ φ̇``.
    For a pair (a, b) with a < b only joints a+1..b move one link relative to the other;
    joint j turns link b's closest point x_b about its axis: ``∂d/∂φ_j = -n · (z_j × (x_b - p_j))``
    with ``n = (x_a - x_b) / d``.
    """
    starts = joint_positions[..., :-1, :]
    ends = joint_positions[..., 1:, :]
    pa, qa = starts[..., _PAIR_A, :], ends[..., _PAIR_A, :]
    pb, qb = starts[..., _PAIR_B, :], ends[..., _PAIR_B, :]
    d, s, t = segment_distance(pa, qa, pb, qb)
    xa = pa + s[..., None] * (qa - pa)
    xb = pb + t[..., None] * (qb - pb)
    n = (xa - xb) / np.maximum(d, 1e-12)[..., None]  # (..., 9, 3)
    p_j = joint_positions[..., 1:8, :]  # joints 2..8
    lever = xb[..., :, None, :] - p_j[..., None, :, :]  # (..., 9, 7, 3)
    g = -(n[..., :, None, :] * cross(joint_axes[..., None, :, :], lever)).sum(-1)
    # Joint j (2..8, column j-2) acts when a < j <= b.
    jn = np.arange(2, 2 + N_JOINTS)
    mask = (jn[None, :] > (_PAIR_A + 1)[:, None]) & (jn[None, :] <= (_PAIR_B + 1)[:, None])
    return d, g * mask
