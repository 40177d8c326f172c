"""Replay buffer with NumPy storage and typed batches, saved beside a checkpoint as ``replay-<hash>.npz``."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from training.atomic import atomic_write

REPLAY_GLOB = "replay-*.npz"
"""The names of saved replay buffers in a run folder (``replay-<first 16 hex digits of the content hash>.npz``)."""
_KEYS = ("obs", "next_obs", "action", "teacher_action", "reward", "done", "last", "pos", "size")


def _content_hash(arrays: dict[str, np.ndarray]) -> str:
    """sha256 of a saved buffer's arrays (names, dtypes, shapes and bytes, in :data:`_KEYS` order)."""
    h = hashlib.sha256()
    for k in _KEYS:
        a = np.ascontiguousarray(arrays[k])
        h.update(f"{k}:{a.dtype.str}:{a.shape};".encode())
        h.update(a.data)
    return h.hexdigest()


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
    discount: torch.Tensor | None = None
    """``γ^m`` of each n-step return (m ≤ n the steps summed into ``reward``; ``next_obs`` is the
    state after them); ``None`` for one-step transitions (the learner's ``gamma``)."""


def n_step_return(rewards: np.ndarray, ok: np.ndarray, gamma: float) -> np.ndarray:
    """``Σ_k γ^k r_k`` over the steps ``k`` that ``ok`` ``(n, B)`` marks (:meth:`ReplayBuffer.steps_after`)
    of rewards ``(n, B)``, ``(B,)`` float64."""
    return np.sum(np.where(ok, gamma ** np.arange(len(rewards))[:, None] * rewards, 0.0), axis=0)


class ReplayBuffer:
    """Ring buffer of ``capacity`` transitions (float32).

    ``last`` marks the transitions after which an episode ended (terminated or truncated); with
    it, :meth:`sample` forms n-step returns from transitions added ``stride`` apart (the batched
    collector adds one transition per env per step, in env order, so the next step of the same
    episode lies ``num_envs`` further on; ``capacity`` must then be a multiple of ``stride``).
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int) -> None:
        self.capacity = int(capacity)
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.action = np.zeros((capacity, act_dim), np.float32)
        self.teacher_action = np.zeros((capacity, act_dim), np.float32)
        self.reward = np.zeros(capacity, np.float32)
        self.done = np.zeros(capacity, np.float32)
        self.last = np.zeros(capacity, bool)
        self.pos = 0
        self.size = 0

    def add(self, obs: np.ndarray, action: np.ndarray, reward: np.ndarray, next_obs: np.ndarray,
            done: np.ndarray, teacher_action: np.ndarray, last: np.ndarray | None = None) -> None:
        """Add a batch of transitions (leading axis = number of transitions); ``last`` (bool, default
        all false): an episode ended with this transition."""
        n = len(obs)
        idx = (self.pos + np.arange(n)) % self.capacity
        self.obs[idx] = obs
        self.action[idx] = action
        self.reward[idx] = reward
        self.next_obs[idx] = next_obs
        self.done[idx] = done
        self.teacher_action[idx] = teacher_action
        self.last[idx] = False if last is None else last
        self.pos = int((self.pos + n) % self.capacity)
        self.size = int(min(self.size + n, self.capacity))

    def sample(self, batch_size: int, rng: np.random.Generator, n_step: int = 1, gamma: float = 0.99,
               stride: int = 1) -> Batch:
        """``batch_size`` uniform random transitions (:meth:`batch` of uniform indices)."""
        return self.batch(rng.integers(0, self.size, size=batch_size), n_step, gamma, stride)

    def steps_after(self, idx: np.ndarray, count: int, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """``(j, ok)``, both ``(count, B)``: ``j[k]`` is where the transition ``k`` steps after ``idx``
        ``(B,)`` of the same episode lies (``j[0] = idx``; the batched collector writes the next step
        of an episode ``stride`` further on), ``ok[k]`` whether it is one: the episode had not ended
        before it and the buffer already holds it."""
        if count > 1 and self.capacity % stride:
            raise ValueError(f"steps_after: walking episodes needs a capacity ({self.capacity}) that is a multiple of "
                             f"the stride ({stride})")
        j = np.empty((count, idx.size), np.int64)
        ok = np.zeros((count, idx.size), bool)
        j[0], ok[0] = idx, True
        age = (self.pos - 1 - idx) % self.capacity  # transitions written after idx
        alive = ~self.last[idx]
        for k in range(1, count):
            j[k] = (idx + k * stride) % self.capacity
            alive &= age >= k * stride
            ok[k] = alive
            alive &= ~self.last[j[k]]
        return j, ok

    def batch(self, idx: np.ndarray, n_step: int = 1, gamma: float = 0.99, stride: int = 1) -> Batch:
        """The transitions at ``idx``; with ``n_step`` > 1 each is the n-step return
        ``Σ_{k<m} γ^k r_{t+k}`` with ``next_obs``/``done`` of step ``t+m-1`` and ``discount = γ^m``,
        ``m ≤ n_step`` cut where the episode ended or the buffer holds no later step yet
        (:meth:`steps_after`)."""
        t = torch.from_numpy
        if n_step == 1:
            return Batch(t(self.obs[idx]), t(self.action[idx]), t(self.reward[idx]), t(self.next_obs[idx]),
                         t(self.done[idx]), t(self.teacher_action[idx]))
        j, ok = self.steps_after(idx, n_step, stride)
        ret = n_step_return(self.reward[j], ok, gamma)
        m = ok.sum(axis=0)
        end = j[m - 1, np.arange(idx.size)]
        return Batch(t(self.obs[idx]), t(self.action[idx]), t(ret.astype(np.float32)), t(self.next_obs[end]),
                     t(self.done[end]), t(self.teacher_action[idx]), t((gamma ** m).astype(np.float32)))

    def state_dict(self) -> dict[str, np.ndarray | int]:
        n = self.size
        return {"obs": self.obs[:n], "next_obs": self.next_obs[:n], "action": self.action[:n],
                "teacher_action": self.teacher_action[:n], "reward": self.reward[:n], "done": self.done[:n],
                "last": self.last[:n], "pos": self.pos, "size": self.size}

    def load_state_dict(self, d: dict) -> None:
        n = int(d["size"])
        for k in ("obs", "next_obs", "action", "teacher_action", "reward", "done", "last"):
            getattr(self, k)[:n] = d[k]
        self.pos, self.size = int(d["pos"]), n

    def save(self, folder: str | Path) -> dict[str, Any]:
        """Write the buffer atomically to ``folder/replay-<hash>.npz`` (a new name for new contents,
        so the file an older checkpoint names is never overwritten) and return its record for the
        checkpoint: ``{"file": name, "sha256": content hash, "bytes": file size}``."""
        arrays = {k: np.asarray(v) for k, v in self.state_dict().items()}
        digest = _content_hash(arrays)
        path = Path(folder) / f"replay-{digest[:16]}.npz"
        atomic_write(path, lambda f: np.savez(f, **arrays))  # type: ignore[arg-type]  # numpy's stub binds ** to allow_pickle
        return {"file": path.name, "sha256": digest, "bytes": path.stat().st_size}

    def load(self, folder: str | Path, record: dict[str, Any]) -> None:
        """Load the file of a :meth:`save` record from ``folder``, after checking that it is that
        file: present, of the recorded size, readable, with the recorded content hash. Raises
        ``ValueError`` naming the file and what is wrong (the buffer is unchanged then)."""
        path = Path(folder) / record["file"]
        if not path.is_file():
            raise ValueError(f"{path}: missing")
        size = path.stat().st_size
        if size != record["bytes"]:
            raise ValueError(f"{path}: {size} bytes, expected {record['bytes']} (truncated or replaced)")
        try:
            with np.load(path) as z:
                arrays = {k: z[k] for k in _KEYS}
        except Exception as exc:  # a damaged zip raises any of several types
            raise ValueError(f"{path}: unreadable ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from exc
        if _content_hash(arrays) != record["sha256"]:
            raise ValueError(f"{path}: contents differ from the recorded sha256 {record['sha256'][:16]}…")
        if int(arrays["size"]) > self.capacity:
            raise ValueError(f"{path}: {int(arrays['size'])} transitions, more than the capacity {self.capacity}")
        self.load_state_dict(arrays)
