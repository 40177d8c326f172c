"""The one observation builder (Eq. 16): the env and the runtime both call it.

Layout (physical units, float; a batch axis first where given). Eq. (16) lists
``r_0, θ_0, v_0, ω_0, φ, a, p_e, v_e, ω_e, p_t, d_et, a_et, U``; ffsm writes the base
attitude as a quaternion (no Euler singularity), the target as point and pointing
vector, and adds three features a learner needs and the state already determines:
the end-effector pointing vector, the vector from the tip to the target, ``d_min``
(Eq. 20), so that the policy can see how close the links are to each other, and
``dls_rates``: the joint rates that resolved-motion-rate control with the generalized
Jacobian would command for the current task error (:func:`plant.controllers.dls_rates`),
a model-based feature that tells the policy which joint motion reduces the error.
"""

from __future__ import annotations

import numpy as np

from plant.collision import min_link_distance
from plant.controllers import DLSConfig, dls_rates
from plant.dynamics import Kinematics, PlantState, base_velocity, ee_velocity
from plant.potential import DEFAULT_REWARD, RewardParams, potential, task_errors

OBSERVATION_LAYOUT: tuple[tuple[str, int, str], ...] = (
    ("base_position", 3, "m"),
    ("base_quaternion_wxyz", 4, "1"),
    ("base_linear_velocity", 3, "m/s"),
    ("base_angular_velocity", 3, "rad/s"),
    ("joint_angles", 7, "rad"),
    ("last_action", 7, "rad/s"),
    ("ee_position", 3, "m"),
    ("ee_direction", 3, "1"),
    ("ee_linear_velocity", 3, "m/s"),
    ("ee_angular_velocity", 3, "rad/s"),
    ("target_position", 3, "m"),
    ("target_direction", 3, "1"),
    ("target_minus_ee", 3, "m"),
    ("d_et", 1, "m"),
    ("a_et", 1, "rad"),
    ("potential", 1, "1"),
    ("d_min", 1, "m"),
    ("dls_rates", 7, "rad/s"),
)
"""(name, size, unit) of each block of the observation vector, in order."""

OBS_DIM = sum(size for _, size, _ in OBSERVATION_LAYOUT)


def observation_slices() -> dict[str, slice]:
    """Where each named block sits in the observation vector."""
    out, i = {}, 0
    for name, size, _ in OBSERVATION_LAYOUT:
        out[name] = slice(i, i + size)
        i += size
    return out


def build_observation(
    state: PlantState,
    kin: Kinematics,
    last_action: np.ndarray,
    target_position: np.ndarray,
    target_direction: np.ndarray,
    reward: RewardParams = DEFAULT_REWARD,
    dls: DLSConfig = DLSConfig(),
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Observation ``(..., OBS_DIM)`` of ``state`` (with its kinematics ``kin``) and a target.

    ``last_action`` ``(..., 7)`` is the joint-rate command being applied (rad/s): the base
    and end-effector velocities are those it produces (Eq. 12). Returns the observation and
    the derived quantities ``d_et``, ``a_et``, ``potential``, ``d_min``, ``closest_pair``.
    """
    qd = np.asarray(last_action, dtype=float)
    batch = state.joint_angles.shape[:-1]
    tp = np.broadcast_to(np.asarray(target_position, float), batch + (3,))
    td = np.asarray(target_direction, float)
    td = np.broadcast_to(td / np.linalg.norm(td, axis=-1, keepdims=True), batch + (3,))
    v0, w0 = base_velocity(kin, qd)
    ve, we = ee_velocity(kin, qd)
    d_et, a_et = task_errors(kin.ee_position, kin.ee_direction, tp, td)
    U = potential(d_et, a_et, reward)
    d_min, pair = min_link_distance(kin.arm.joint_positions)
    rates_dls = dls_rates(kin, tp, td, dls)
    parts = (
        state.base_position, state.base_quaternion_wxyz, v0, w0, state.joint_angles, qd,
        kin.ee_position, kin.ee_direction, ve, we, tp, td, tp - kin.ee_position,
        d_et[..., None], a_et[..., None], U[..., None], d_min[..., None], rates_dls,
    )
    obs = np.concatenate([np.broadcast_to(p, batch + p.shape[-1:]) for p in parts], axis=-1)
    return obs, {"d_et": d_et, "a_et": a_et, "potential": U, "d_min": d_min, "closest_pair": pair,
                 "dls_rates": rates_dls}
