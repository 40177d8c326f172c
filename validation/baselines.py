"""Classical baselines that run in the same closed loop as the learned policy.

Both are *rate policies* with the learned policy's contract: from observations ``(k, OBS_DIM)``
(:func:`plant.observation.build_observation`, physical units) they return joint rates
``(k, 7)`` in rad/s; the estimator and the safety filter around them are the same as
around the learned policy (see :mod:`validation.pipeline`).

* :class:`GjmDls` (``gjm-dls``): resolved-motion-rate control with the generalized
  Jacobian (Umetani & Yoshida, paper Ref. [37]) on the 5-D task (tip position and
  pointing, roll free), damped least squares, rates scaled into the limit —
  :func:`plant.controllers.dls_rates`.
* :class:`ApfGreedy` (``apf-greedy``): the APF planner of the paper's Figure 3: at every
  step every neighbouring joint-angle set (each joint -δ, 0, +δ with δ = q̇_max dt: 3^7 =
  2187 candidates) is scored by the potential U of Eq. (17) and the arm moves to the best
  one; candidates whose links would come closer than ``d_safe`` are excluded. It stops
  moving in a local maximum of U (no neighbour is better), which the harness reports as
  ``stuck``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from plant.collision import min_link_distance, pair_distance_gradients
from plant.controllers import DLSConfig, dls_rates
from plant.dynamics import Kinematics, PlantState, kinematics
from plant.kinematics import arm_kinematics_B, check_array, quat_to_rotation
from plant.observation import OBS_DIM, observation_slices
from plant.params import DEFAULT_PARAMS, N_JOINTS, RobotParams
from plant.potential import DEFAULT_REWARD, RewardParams, potential, task_errors

_SL = observation_slices()


def unpack_observation(obs: np.ndarray, params: RobotParams = DEFAULT_PARAMS
                       ) -> tuple[PlantState, Kinematics, np.ndarray, np.ndarray]:
    """The state, its kinematics and the target ``(position, direction)`` behind observations
    ``(k, OBS_DIM)`` of :func:`plant.observation.build_observation`.

    This is what lets a baseline sit behind the same estimator and safety filter as the
    learned policy: both see the same observation and nothing else.
    """
    x = check_array("obs", obs, (OBS_DIM,)).reshape(-1, OBS_DIM)
    q = x[:, _SL["base_quaternion_wxyz"]]
    state = PlantState(x[:, _SL["base_position"]], q / np.linalg.norm(q, axis=-1, keepdims=True),
                       x[:, _SL["joint_angles"]])
    return state, kinematics(state, params), x[:, _SL["target_position"]], x[:, _SL["target_direction"]]


class GjmDls:
    """Generalized-Jacobian damped-least-squares rate control (``gjm-dls``)."""

    name = "gjm-dls"

    def __init__(self, qdot_max: float = 0.15, config: DLSConfig | None = None) -> None:
        self.config = DLSConfig(qdot_max=qdot_max) if config is None else config

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        state, kin, tp, td = unpack_observation(obs)
        return dls_rates(kin, tp, td, self.config)


def candidate_moves() -> np.ndarray:
    """The 3^7 = 2187 moves ``(2187, 7)`` with entries in {0, -1, +1}; row 0 is no move.

    Within each joint the order is 0, -1, +1, so that among equally good candidates
    ``argmax`` picks the one that moves fewer joints (joint 8, the roll, never changes U).
    """
    return np.array(list(itertools.product((0.0, -1.0, 1.0), repeat=N_JOINTS)))


@dataclass(frozen=True)
class ApfConfig:
    """Settings of the greedy APF planner."""

    qdot_max: float = 0.15
    """Joint rate of a move, rad/s: each joint moves by δ = qdot_max * dt per step."""
    dt: float = 0.03
    """Step length, s."""
    d_safe: float = 0.12
    """Candidates whose predicted minimum link distance is at or below this are excluded, m."""
    prediction: str = "linear"
    """How candidates are scored: ``"linear"`` — the end-effector pose and the link distances
    of each candidate predicted to first order with the generalized Jacobian and the
    distance gradients of the current state (error O(δ²), δ = 4.5 mrad); ``"exact"`` — the
    plant's forward kinematics of all 2187 candidate configurations in one batched call, the
    base moved by its first-order motion (the base is 3000 kg: its motion per step is tiny).
    ``linear`` is about 50 times faster, so large campaigns use it."""

    def __post_init__(self) -> None:
        if self.prediction not in ("linear", "exact"):
            raise ValueError(f"prediction: expected 'linear' or 'exact', got {self.prediction!r}")


class ApfGreedy:
    """The APF planner of Figure 3 as a rate policy (``apf-greedy``)."""

    name = "apf-greedy"

    def __init__(self, config: ApfConfig = ApfConfig(), params: RobotParams = DEFAULT_PARAMS,
                 reward: RewardParams = DEFAULT_REWARD) -> None:
        self.config = config
        self.params = params
        self.reward = reward
        self.moves = candidate_moves()
        self.delta = config.qdot_max * config.dt

    def scores(self, state: PlantState, kin: Kinematics, target_position: np.ndarray, target_direction: np.ndarray) -> np.ndarray:
        """Potential U of every candidate ``(k, 2187)``; excluded candidates score ``-inf``."""
        dphi = self.delta * self.moves  # (C, 7)
        td = target_direction / np.linalg.norm(target_direction, axis=-1, keepdims=True)
        if self.config.prediction == "linear":
            return self._scores_linear(kin, target_position, td, dphi)
        q = state.joint_angles[:, None, :] + dphi[None, :, :]  # (k, C, 7)
        arm = arm_kinematics_B(q, self.params, jacobians=False)
        d_pred, _ = min_link_distance(arm.joint_positions)
        # Base motion to first order: attitude δθ = H_ω δφ (in B), CoM fixed.
        w_B = np.einsum("kij,cj->kci", kin.arm.H_base__B[:, 3:, :], dphi)
        R_step = _small_rotation(w_B)  # (k, C, 3, 3)
        R_new = kin.R_I_B[:, None] @ R_step
        com_I = kin.com[:, None, :]
        r0 = com_I - np.einsum("kcab,kcb->kca", R_new, arm.com)
        p_e = r0 + np.einsum("kcab,kcb->kca", R_new, arm.ee_position)
        n_e = np.einsum("kcab,kcb->kca", R_new, arm.ee_direction)
        d_et, a_et = task_errors(p_e, n_e, target_position[:, None, :], td[:, None, :])
        U = potential(d_et, a_et, self.reward)
        return np.where(d_pred > self.config.d_safe, U, -np.inf)

    def _scores_linear(self, kin: Kinematics, tp: np.ndarray, td: np.ndarray, dphi: np.ndarray) -> np.ndarray:
        """First-order scoring, component-major ``(k, 3, C)`` arrays and two plain GEMMs."""
        k, C = tp.shape[0], dphi.shape[0]
        dx = (kin.J_gen_E__I.reshape(k * 6, 7) @ dphi.T).reshape(k, 6, C)  # [δp; δθ] per candidate
        p = kin.ee_position[:, :, None] + dx[:, :3]
        n0 = kin.ee_direction[:, :, None]
        w = dx[:, 3:]
        n = n0 + np.stack((w[:, 1] * n0[:, 2] - w[:, 2] * n0[:, 1], w[:, 2] * n0[:, 0] - w[:, 0] * n0[:, 2],
                           w[:, 0] * n0[:, 1] - w[:, 1] * n0[:, 0]), axis=1)  # δθ × n
        e = p - tp[:, :, None]
        d_et = np.sqrt((e * e).sum(axis=1))
        t = td[:, :, None]
        dot = (n * t).sum(axis=1)
        cr = np.stack((n[:, 1] * t[:, 2] - n[:, 2] * t[:, 1], n[:, 2] * t[:, 0] - n[:, 0] * t[:, 2],
                       n[:, 0] * t[:, 1] - n[:, 1] * t[:, 0]), axis=1)
        a_et = np.arctan2(np.sqrt((cr * cr).sum(axis=1)), dot)  # scale-free: |n| cancels
        d, g = pair_distance_gradients(kin.arm.joint_positions, kin.arm.joint_axes)
        d_pred = (d.reshape(k * 9, 1) + g.reshape(k * 9, 7) @ dphi.T).reshape(k, 9, C).min(axis=1)
        U = potential(d_et, a_et, self.reward)
        return np.where(d_pred > self.config.d_safe, U, -np.inf)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        state, kin, tp, td = unpack_observation(obs, self.params)
        U = self.scores(state, kin, tp, td)
        best = np.argmax(U, axis=-1)
        # Nothing feasible at all (only possible inside d_safe): stay.
        best = np.where(np.isfinite(U[np.arange(U.shape[0]), best]), best, 0)
        return self.moves[best] * self.config.qdot_max


def _small_rotation(theta: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of rotation vectors ``theta`` ``(..., 3)`` (Rodrigues)."""
    angle = np.linalg.norm(theta, axis=-1)
    safe = np.where(angle > 1e-15, angle, 1.0)
    axis = theta / safe[..., None]
    # quaternion wxyz of the rotation, then the plant's conversion
    q = np.concatenate((np.cos(angle / 2)[..., None], axis * np.sin(angle / 2)[..., None]), axis=-1)
    q = np.where((angle > 1e-15)[..., None], q, np.array([1.0, 0.0, 0.0, 0.0]))
    return quat_to_rotation(q)
