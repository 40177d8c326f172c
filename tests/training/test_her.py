"""Hindsight relabelling: a relabelled transition is the one the env would have given toward the new target.

The env's dynamics do not depend on the target, so replaying the same applied rates from the same
start with the relabelled target as the episode's own must reproduce the relabelled observations,
rewards and teacher actions exactly (to float32 storage)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from plant.batch import EnvConfig, ManipulatorBatch
from plant.observation import observation_slices
from training.config import preset
from training.her import Hindsight, relabel
from training.replay import ReplayBuffer
from training.train import Trainer

torch.set_num_threads(1)
S = observation_slices()
ENV = EnvConfig(target_sampling="domain", dls_feature="dls-limits", max_steps=12)


def _episodes(num_envs: int = 2, steps: int = 30, seed: int = 4):
    """The env and a buffer of its ``steps`` batched steps (episodes of 12 steps)."""
    env = ManipulatorBatch(num_envs, ENV, seed=seed)
    env.reset()
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(num_envs * 40, env.obs.shape[1], 7)
    for _ in range(steps):
        obs, teacher = env.obs.copy(), env.derived["dls_rates"].copy()
        a = teacher + rng.normal(0, 0.03, teacher.shape)
        nxt, r, term, trunc, info = env.step(a)
        buf.add(obs, info["applied_action"], r, nxt.copy(), term.astype(np.float32), teacher, term | trunc)
        env.reset(np.flatnonzero(term | trunc))
    return env, buf


def _replay(env: ManipulatorBatch, buf: ReplayBuffer, i: int, steps: int, tp: np.ndarray, td: np.ndarray):
    """Observation and teacher at transition ``i``, the rewards of it and the ``steps - 1`` after it in
    its episode, and the observation after them, replayed from its state with the target ``tp``/``td``."""
    n = env.num_envs
    twin = ManipulatorBatch(1, replace(ENV, max_steps=10**6), seed=0)
    phi = buf.obs[i, S["joint_angles"]].astype(float)
    twin.reset(joint_angles=phi, target_position=tp, target_direction=td)
    # The stored state is the float32 observation's: start the twin from it exactly.
    twin.state = replace(twin.state, base_position=buf.obs[i:i + 1, S["base_position"]].astype(float),
                         base_quaternion_wxyz=buf.obs[i:i + 1, S["base_quaternion_wxyz"]].astype(float))
    twin.last_action = buf.obs[i:i + 1, S["last_action"]].astype(float)
    twin._observe()
    obs0, teacher0 = twin.obs.copy(), twin.derived["dls_rates"].copy()
    rewards = []
    for k in range(steps):
        last, r, *_ = twin.step(buf.action[i + k * n][None].astype(float))
        rewards.append(float(r[0]))
    return obs0[0], teacher0[0], np.array(rewards), last[0].copy()


def test_relabel_toward_the_same_target_is_the_stored_observation() -> None:
    _, buf = _episodes()
    obs = buf.obs[: buf.size].astype(float)
    again, dls = relabel(obs, obs[:, S["target_position"]], obs[:, S["target_direction"]],
                         ManipulatorBatch(1, ENV).observation_params)
    np.testing.assert_allclose(again, obs, atol=2e-5)
    np.testing.assert_allclose(dls, buf.teacher_action[: buf.size], atol=2e-5)


@pytest.mark.parametrize("n_step", [1, 3])
def test_a_relabelled_transition_is_the_env_s_toward_the_new_target(n_step: int) -> None:
    env, buf = _episodes()
    her = Hindsight(1.0, 1, env.observation_params, env.config.reward_params, env.config.shaping_gamma)
    idx = np.array([0, 3, 9, 14])  # env 0 and 1, early and late in their first episode
    b = her.batch(buf, idx, np.random.default_rng(0), n_step, 0.99, env.num_envs)
    for row, i in enumerate(idx):
        goal = buf.next_obs[i]  # horizon 1: the pose this very transition reached
        tp, td = goal[S["ee_position"]].astype(float), goal[S["ee_direction"]].astype(float)
        np.testing.assert_allclose(b.obs[row, S["target_position"]].numpy(), tp, atol=1e-6)
        np.testing.assert_array_equal(b.action[row].numpy(), buf.action[i])  # what was applied stays
        m = 1 if n_step == 1 else int(round(np.log(b.discount[row].item()) / np.log(0.99)))
        obs0, teacher0, rewards, after = _replay(env, buf, int(i), m, tp, td)
        np.testing.assert_allclose(b.obs[row].numpy(), obs0, atol=3e-5)
        np.testing.assert_allclose(b.next_obs[row].numpy(), after, atol=3e-5)
        np.testing.assert_allclose(b.teacher_action[row].numpy(), teacher0, atol=3e-5)
        np.testing.assert_allclose(b.reward[row].item(), np.sum(0.99 ** np.arange(m) * rewards), atol=1e-4)
        assert b.done[row].item() == 0.0
    assert m == 3 or n_step == 1


def test_goals_come_from_later_in_the_same_episode() -> None:
    env, buf = _episodes()
    her = Hindsight(0.5, 20, env.observation_params)
    n = env.num_envs
    idx = np.arange(buf.size)
    b = her.batch(buf, idx, np.random.default_rng(1), 1, 0.99, n)
    k = int(round(0.5 * idx.size))
    for row in range(k):
        i = idx[row]
        tp = b.obs[row, S["target_position"]].numpy()
        later = [i + s * n for s in range(20) if i + s * n < buf.size]
        # the goal is the pose after one of the transitions from i to the episode's end (at most 20 on)
        cut = next((j for j in later if buf.last[j]), later[-1])
        reach = [j for j in later if j <= cut]
        dist = [np.abs(buf.next_obs[j, S["ee_position"]] - tp).max() for j in reach]
        assert min(dist) < 1e-6, (row, min(dist))
    # the rest of the batch is the stored transitions
    np.testing.assert_array_equal(b.obs[k:].numpy(), buf.obs[idx[k:]])
    np.testing.assert_array_equal(b.reward[k:].numpy(), buf.reward[idx[k:]])


def test_the_trainer_relabels_only_goal_conditioned_runs_with_a_feature_teacher(tmp_path) -> None:
    base = dict(num_envs=4, hidden=32, buffer_size=4000, batch_size=16, learning_starts=100, total_steps=300,
                pretrain_actor_updates=5, pretrain_critic_updates=5, eval_every_steps=10**9, eval_episodes=2,
                eval_max_steps=10, checkpoint_every_steps=10**9, max_episode_steps=30, n_step=3)
    with pytest.raises(ValueError, match="her_fraction: hindsight relabelling needs targets='domain'"):
        preset("residual-limits", her_fraction=0.5, **base)
    cfg = preset("residual-limits", targets="domain", her_fraction=0.5, **base)
    tr = Trainer(cfg, tmp_path / "run")
    assert tr.hindsight is not None and tr.hindsight.teacher_is_feature
    while tr.env_steps < 200:
        tr.iteration()
    b = tr._sample()
    assert torch.isfinite(b.obs).all() and torch.isfinite(b.reward).all() and b.done[:8].eq(0).all()
    assert Trainer(preset("residual-limits", targets="domain", **base), tmp_path / "plain").hindsight is None
    with pytest.raises(ValueError, match="her_fraction: hindsight relabelling needs the teacher 'dls-limits' to be"):
        Trainer(preset("residual-limits", targets="domain", her_fraction=0.5, teacher_pointing_gain=0.3, **base),
                tmp_path / "other")
