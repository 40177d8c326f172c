"""Collects transitions from the batched env, with the demonstrator's action at each state."""

from __future__ import annotations

import numpy as np

from plant.batch import EnvConfig, ManipulatorBatch
from plant.controllers import barrier_project
from plant.dynamics import PlantState


def teacher_action(env: ManipulatorBatch, kind: str) -> np.ndarray:
    """The demonstrator's rates at the env's current states, ``(N, 7)``."""
    if kind == "none":
        return np.zeros((env.num_envs, 7))
    qd = env.derived["dls_rates"]  # the observation builder's DLS command at the env's rate limit
    if kind == "dls-barrier":
        qd, _, _ = barrier_project(qd, env.kin, gamma=1.0, d_safe=0.12, dt=env.config.dt)
        qd = np.clip(qd, -env.config.qdot_max, env.config.qdot_max)
    elif kind != "dls":
        raise ValueError(f"teacher: expected dls-barrier, dls or none, got {kind!r}")
    return qd


class Collector:
    """Steps ``num_envs`` episodes together and resets the finished ones."""

    def __init__(self, num_envs: int, env_cfg: EnvConfig, seed: int, teacher: str) -> None:
        self.env = ManipulatorBatch(num_envs, env_cfg, seed=seed)
        self.teacher = teacher
        self.obs = self.env.reset().copy()
        self.teacher_act = teacher_action(self.env, teacher)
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
        trans = {"obs": obs, "action": info["applied_action"], "reward": reward, "next_obs": next_obs,
                 "done": term.astype(np.float32), "teacher_action": t_act}
        finished = []
        done = term | trunc
        for i in np.flatnonzero(done):
            finished.append({"return": float(self.ep_return[i]), "success": bool(info["is_success"][i]),
                             "self_collision": bool(self.ep_collided[i]), "final_d_et": float(info["d_et"][i]),
                             "final_a_et_deg": float(np.rad2deg(info["a_et"][i])), "steps": int(info["steps"][i])})
        if done.any():
            idx = np.flatnonzero(done)
            self.env.reset(idx)
            self.ep_return[idx] = 0.0
            self.ep_collided[idx] = False
        self.obs = self.env.obs.copy()
        self.teacher_act = teacher_action(self.env, self.teacher)
        return trans, finished

    # -- persistence (exact resume) -------------------------------------------------------
    def state_dict(self) -> dict:
        e = self.env
        return {"base_position": e.state.base_position, "base_quaternion_wxyz": e.state.base_quaternion_wxyz,
                "joint_angles": e.state.joint_angles, "last_action": e.last_action, "steps": e.steps,
                "target_position": e.target_position, "target_direction": e.target_direction,
                "collided": e._collided, "collision_episodes": e.collision_episodes,
                "rng": e.rng.bit_generator.state, "ep_return": self.ep_return, "ep_collided": self.ep_collided}

    def load_state_dict(self, d: dict) -> None:
        e = self.env
        e.rng.bit_generator.state = d["rng"]
        e.target_position[:] = d["target_position"]
        e.target_direction[:] = d["target_direction"]
        e.state = PlantState(np.array(d["base_position"]), np.array(d["base_quaternion_wxyz"]), np.array(d["joint_angles"]))
        e.last_action = np.array(d["last_action"])
        e.steps = np.array(d["steps"])
        e._collided = np.array(d["collided"])
        e.collision_episodes = int(d["collision_episodes"])
        from plant.kinematics import arm_kinematics_B

        e._arm = arm_kinematics_B(e.state.joint_angles, e.params)
        e._observe()
        self.obs = e.obs.copy()
        self.teacher_act = teacher_action(e, self.teacher)
        self.ep_return = np.array(d["ep_return"])
        self.ep_collided = np.array(d["ep_collided"])
