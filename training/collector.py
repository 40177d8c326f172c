"""Collects transitions from the batched env, with the demonstrator's action at each state."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from plant.barrier import CollisionBarrier
from plant.batch import EnvConfig, ManipulatorBatch
from plant.controllers import DLSConfig, LimitsConfig, dls_limits_rates, dls_rates
from plant.observation import ObservationParams
from plant.params import N_JOINTS
from training.config import TEACHERS, TrainConfig


@dataclass(frozen=True)
class Teacher:
    """The demonstrator of the behaviour-cloning term, read from :class:`TrainConfig`.

    ``"dls"``: damped-least-squares rates toward the target (:func:`plant.controllers.dls_rates`);
    ``"dls-barrier"``: those rates projected onto the rate box and the self-collision barrier
    (:meth:`plant.barrier.CollisionBarrier.project`, the runtime safety filter's barrier);
    ``"dls-limits"``: the DLS that respects the joint range and the barrier
    (:func:`plant.controllers.dls_limits_rates`, with this DLS and this barrier);
    ``"none"``: zeros.
    """

    kind: str
    """One of :data:`training.config.TEACHERS`."""
    dls: DLSConfig
    """Gains, damping and rate limit of the teacher's DLS."""
    barrier: CollisionBarrier
    """The barrier of ``"dls-barrier"`` and ``"dls-limits"``."""

    @property
    def limits(self) -> LimitsConfig:
        """The settings of ``"dls-limits"``: its DLS and barrier, the rest at their defaults."""
        return LimitsConfig(dls=self.dls, barrier=self.barrier)

    def __post_init__(self) -> None:
        if self.kind not in TEACHERS:
            raise ValueError(f"teacher: expected one of {list(TEACHERS)}, got {self.kind!r}")

    @classmethod
    def from_config(cls, cfg: TrainConfig, env_cfg: EnvConfig) -> Teacher:
        dls = DLSConfig(position_gain=cfg.teacher_position_gain, pointing_gain=cfg.teacher_pointing_gain,
                        damping=cfg.teacher_damping, qdot_max=env_cfg.qdot_max)
        barrier = CollisionBarrier(gamma=cfg.teacher_barrier_gamma, d_safe=cfg.teacher_d_safe,
                                   d_margin=cfg.teacher_d_margin, d_active=cfg.teacher_d_active, dt=env_cfg.dt)
        return cls(cfg.teacher, dls, barrier)

    def is_feature(self, params: ObservationParams) -> bool:
        """Whether an observation built with ``params`` holds this teacher's command as its ``dls_rates``
        (``"dls-limits"`` on its own settings, or ``"dls"`` on the plain feature's)."""
        if self.kind == "dls-limits":
            return params.limits == self.limits
        return self.kind == "dls" and params.limits is None and params.dls == self.dls

    def act(self, env: ManipulatorBatch) -> np.ndarray:
        """The demonstrator's rates at the env's current states, ``(N, 7)`` rad/s."""
        if self.kind == "none":
            return np.zeros((env.num_envs, N_JOINTS))
        if self.is_feature(env.observation_params):
            return env.derived["dls_rates"]  # the observation's feature is this very command
        if self.kind == "dls-limits":
            return dls_limits_rates(env.kin, env.state.joint_angles, env.target_position, env.target_direction,
                                    self.limits, env.params)
        if self.dls == env.observation_params.dls and env.observation_params.limits is None:
            qd = env.derived["dls_rates"]  # the plain feature is this DLS command, before the barrier
        else:
            qd = dls_rates(env.kin, env.target_position, env.target_direction, self.dls)
        if self.kind == "dls-barrier":
            qmax = env.config.qdot_max
            qd = self.barrier.project(qd, env.kin.arm, -qmax, qmax)
        return qd


class Collector:
    """Steps ``num_envs`` episodes together and resets the finished ones.

    ``obs`` and ``teacher_act`` are the observations of the current states and the teacher's
    action at them, ``(N, OBS_DIM)`` and ``(N, 7)``.
    """

    def __init__(self, num_envs: int, env_cfg: EnvConfig, seed: int, teacher: Teacher) -> None:
        self.env = ManipulatorBatch(num_envs, env_cfg, seed=seed)
        self.teacher = teacher
        self.obs = self.env.reset().copy()
        self.teacher_act = teacher.act(self.env)
        self.ep_return = np.zeros(num_envs)
        self.ep_collided = np.zeros(num_envs, bool)

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], list[dict]]:
        """Apply ``action`` ``(N, 7)``; returns the transitions and the finished episodes."""
        obs = self.obs
        t_act = self.teacher_act
        next_obs, reward, term, trunc, info = self.env.step(action)
        next_obs = next_obs.copy()
        self.ep_return += reward
        self.ep_collided |= info["self_collision"]
        done = term | trunc
        trans = {"obs": obs, "action": info["applied_action"], "reward": reward, "next_obs": next_obs,
                 "done": term.astype(np.float32), "teacher_action": t_act, "last": done}
        finished = [self._episode_record(info, int(i)) for i in np.flatnonzero(done)]
        if done.any():
            idx = np.flatnonzero(done)
            self.env.reset(idx)
            self.ep_return[idx] = 0.0
            self.ep_collided[idx] = False
        self.obs = self.env.obs.copy()
        self.teacher_act = self.teacher.act(self.env)
        return trans, finished

    def _episode_record(self, info: dict[str, np.ndarray], i: int) -> dict[str, Any]:
        return {"return": float(self.ep_return[i]), "success": bool(info["is_success"][i]),
                "self_collision": bool(self.ep_collided[i]), "final_d_et": float(info["d_et"][i]),
                "final_a_et_deg": float(np.rad2deg(info["a_et"][i])), "steps": int(info["steps"][i])}

    # -- persistence (exact resume) -------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """The env's :meth:`~plant.batch.ManipulatorBatch.state_dict` plus the running episode sums
        ``ep_return`` and ``ep_collided`` (one flat dict, the layout of earlier checkpoints)."""
        return {**self.env.state_dict(), "ep_return": self.ep_return, "ep_collided": self.ep_collided}

    def load_state_dict(self, d: dict[str, Any]) -> None:
        self.env.load_state_dict(d)
        self.obs = self.env.obs.copy()
        self.teacher_act = self.teacher.act(self.env)
        self.ep_return = np.array(d["ep_return"])
        self.ep_collided = np.array(d["ep_collided"])
