"""Replay buffer with NumPy storage and typed batches."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch


class Batch(NamedTuple):
    """A minibatch of transitions (tensors with the batch axis first)."""

    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: torch.Tensor
    done: torch.Tensor
    """1 where the episode terminated (no bootstrap); truncation is not termination."""
    teacher_action: torch.Tensor
    """The demonstrator's action at ``obs`` (NaN-free; zeros when there is no teacher)."""


class ReplayBuffer:
    """Ring buffer of ``capacity`` transitions (float32)."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int) -> None:
        self.capacity = int(capacity)
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.action = np.zeros((capacity, act_dim), np.float32)
        self.teacher_action = np.zeros((capacity, act_dim), np.float32)
        self.reward = np.zeros(capacity, np.float32)
        self.done = np.zeros(capacity, np.float32)
        self.pos = 0
        self.size = 0

    def add(self, obs: np.ndarray, action: np.ndarray, reward: np.ndarray, next_obs: np.ndarray,
            done: np.ndarray, teacher_action: np.ndarray) -> None:
        """Add a batch of transitions (leading axis = number of transitions)."""
        n = len(obs)
        idx = (self.pos + np.arange(n)) % self.capacity
        self.obs[idx] = obs
        self.action[idx] = action
        self.reward[idx] = reward
        self.next_obs[idx] = next_obs
        self.done[idx] = done
        self.teacher_action[idx] = teacher_action
        self.pos = int((self.pos + n) % self.capacity)
        self.size = int(min(self.size + n, self.capacity))

    def sample(self, batch_size: int, rng: np.random.Generator) -> Batch:
        idx = rng.integers(0, self.size, size=batch_size)
        t = torch.from_numpy
        return Batch(t(self.obs[idx]), t(self.action[idx]), t(self.reward[idx]), t(self.next_obs[idx]),
                     t(self.done[idx]), t(self.teacher_action[idx]))

    def state_dict(self) -> dict[str, np.ndarray | int]:
        n = self.size
        return {"obs": self.obs[:n], "next_obs": self.next_obs[:n], "action": self.action[:n],
                "teacher_action": self.teacher_action[:n], "reward": self.reward[:n], "done": self.done[:n],
                "pos": self.pos, "size": self.size}

    def load_state_dict(self, d: dict) -> None:
        n = int(d["size"])
        for k in ("obs", "next_obs", "action", "teacher_action", "reward", "done"):
            getattr(self, k)[:n] = d[k]
        self.pos, self.size = int(d["pos"]), n
