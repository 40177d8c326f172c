"""Hindsight relabelling (HER; Andrychowicz et al. 2017) of goal-conditioned transitions.

A share of each minibatch is replayed toward another target than the episode's: the pose the
tip reached a few steps later in the same episode (the "future" strategy). The observation
holds the whole state beside the target (:data:`plant.observation.OBSERVATION_LAYOUT`), so a
relabelled transition is rebuilt from it by the one observation builder
(:func:`plant.observation.observe`): the target blocks, the task errors, the potential and the
``dls_rates`` feature toward the new target, every other block as it was. Its rewards are those
of the env toward that target (Eq. 22: ``γ_s U_{t+1} - U_t`` plus the goal-free collision
penalty, per step of an n-step return), its teacher action is the teacher's command toward it,
and it never terminates: the env's success ends an episode only after a hold that a relabelled
target was not watched for, and at the target the shaping reward is zero, so bootstrapping
there is what holding would have earned.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from plant.kinematics import arm_kinematics_B
from plant.observation import ObservationParams, observation_slices, observe, unpack_observation
from plant.params import DEFAULT_PARAMS, RobotParams
from plant.potential import DEFAULT_REWARD, RewardParams, collision_penalty, potential, shaping_reward, task_errors
from training.replay import Batch, ReplayBuffer, n_step_return

_S = observation_slices()


def relabel(obs: np.ndarray, target_position: np.ndarray, target_direction: np.ndarray, params: ObservationParams,
            robot: RobotParams = DEFAULT_PARAMS) -> tuple[np.ndarray, np.ndarray]:
    """Observations ``(B, OBS_DIM)`` rebuilt toward other targets ``(B, 3)`` (unit directions):
    ``(obs (B, OBS_DIM), dls_rates (B, 7))``, the state, command and measured base velocities kept."""
    parts = unpack_observation(np.asarray(obs, float))
    b = parts.blocks
    out, derived = observe(parts.state, arm_kinematics_B(parts.state.joint_angles, robot), parts.last_action,
                           target_position, target_direction, params,
                           base_linear_velocity=b["base_linear_velocity"], base_angular_velocity=b["base_angular_velocity"])
    return out, derived["dls_rates"]


def potential_toward(obs: np.ndarray, target_position: np.ndarray, target_direction: np.ndarray,
                     reward: RewardParams = DEFAULT_REWARD) -> np.ndarray:
    """Eq. (17)'s ``U`` of the tips in ``obs`` ``(..., OBS_DIM)`` toward targets ``(..., 3)``."""
    d_et, a_et = task_errors(obs[..., _S["ee_position"]], obs[..., _S["ee_direction"]], target_position,
                             target_direction)
    return potential(d_et, a_et, reward)


@dataclass(frozen=True)
class Hindsight:
    """Relabels ``fraction`` of each minibatch toward the tip's pose ``1..horizon`` steps later.

    ``params`` is the observation's (the env's :attr:`~plant.batch.ManipulatorBatch.observation_params`),
    ``reward`` and ``shaping_gamma`` the env's reward; the teacher of a relabelled state is the
    observation's ``dls_rates`` toward its new target (the teacher ``dls-limits`` on its own feature)
    or zero (no teacher)."""

    fraction: float
    horizon: int
    params: ObservationParams
    reward: RewardParams = DEFAULT_REWARD
    shaping_gamma: float = 1.0
    teacher_is_feature: bool = True
    robot: RobotParams = DEFAULT_PARAMS

    def sample(self, buffer: ReplayBuffer, batch_size: int, rng: np.random.Generator, n_step: int, gamma: float,
               stride: int) -> Batch:
        """A minibatch as :meth:`ReplayBuffer.sample` draws it, its first ``round(fraction × batch_size)``
        transitions relabelled (:meth:`batch`)."""
        return self.batch(buffer, rng.integers(0, buffer.size, size=batch_size), rng, n_step, gamma, stride)

    def batch(self, buffer: ReplayBuffer, idx: np.ndarray, rng: np.random.Generator, n_step: int, gamma: float,
              stride: int) -> Batch:
        """:meth:`ReplayBuffer.batch` of ``idx``, its first ``round(fraction × len(idx))`` transitions
        relabelled toward a goal drawn with ``rng``."""
        k = int(round(self.fraction * idx.size))
        if k == 0:
            return buffer.batch(idx, n_step, gamma, stride)
        rows = idx[:k]
        # The goal: the pose after a transition 0..horizon-1 steps on, cut at the episode's end.
        jf, okf = buffer.steps_after(rows, self.horizon, stride)
        pick = np.minimum(rng.integers(0, self.horizon, size=k), okf.sum(axis=0) - 1)
        goal = buffer.next_obs[jf[pick, np.arange(k)]].astype(float)
        tp, td = goal[:, _S["ee_position"]], goal[:, _S["ee_direction"]]
        td = td / np.linalg.norm(td, axis=-1, keepdims=True)
        # The return toward it, step by step over the steps of the n-step return.
        j, ok = buffer.steps_after(rows, n_step, stride)
        m = ok.sum(axis=0)
        before = buffer.obs[j].astype(float)
        after = buffer.next_obs[j].astype(float)
        r = (shaping_reward(potential_toward(before, tp, td, self.reward), potential_toward(after, tp, td, self.reward),
                            self.shaping_gamma)
             + collision_penalty(after[..., _S["d_min"]][..., 0], self.reward))
        ret = n_step_return(r, ok, gamma)
        obs, teacher = relabel(buffer.obs[rows], tp, td, self.params, self.robot)
        next_obs, _ = relabel(buffer.next_obs[j[m - 1, np.arange(k)]], tp, td, self.params, self.robot)
        if not self.teacher_is_feature:
            teacher = np.zeros_like(teacher)
        kept = buffer.batch(idx[k:], n_step, gamma, stride)

        def cat(relabelled: np.ndarray, rest: torch.Tensor) -> torch.Tensor:
            return torch.cat((torch.from_numpy(np.asarray(relabelled, np.float32)), rest))

        discount = None if kept.discount is None else cat(gamma ** m, kept.discount)
        return Batch(cat(obs, kept.obs), cat(buffer.action[rows], kept.action), cat(ret, kept.reward),
                     cat(next_obs, kept.next_obs), cat(np.zeros(k), kept.done), cat(teacher, kept.teacher_action),
                     discount)
