"""Gymnasium envs of the free-floating space manipulator (``ffsm/SpaceManipulator-v1``).

Importing this module registers the env id::

    import gymnasium as gym
    import plant.env  # registers ffsm/SpaceManipulator-v1
    env = gym.make("ffsm/SpaceManipulator-v1")
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from plant.batch import EnvConfig, ManipulatorBatch
from plant.observation import OBS_DIM
from plant.params import DEFAULT_PARAMS, N_JOINTS, RobotParams

ENV_ID = "ffsm/SpaceManipulator-v1"


def _spaces(config: EnvConfig) -> tuple[spaces.Box, spaces.Box]:
    lim = np.full(N_JOINTS, config.qdot_max, dtype=np.float32)
    action = spaces.Box(-lim, lim, dtype=np.float32)
    obs = spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float32)
    return action, obs


class SpaceManipulatorEnv(gym.Env[np.ndarray, np.ndarray]):
    """Reach a target point and pointing direction with a 7-DOF arm on a free-floating base.

    A 3000 kg cubic base carries the arm of Table 1; every joint motion also moves the
    base (zero momentum, Eq. 12). The end-effector must come within 0.05 m of the target
    point and point within 1° of the target direction (Section 4.2) without its links
    touching each other (Eq. 20).

    ## Action space

    ``Box(-qdot_max, qdot_max, (7,), float32)``: the rates of joints 2..8 (Eq. 15).

    | index | action | unit |
    |---|---|---|
    | 0-6 | joint rates of joints 2..8 | rad/s |

    The action is clipped to the box (``info["action_clipped"]``) and, where a joint would
    leave its range within the step, to what keeps it inside (``info["joint_limit_active"]``).

    ## Observation space

    ``Box(-inf, inf, (59,), float32)``, physical units (Eq. 16 plus four features, see
    :mod:`plant.observation`):

    | index | name | size | unit |
    |---|---|---|---|
    | 0-2 | base_position | 3 | m |
    | 3-6 | base_quaternion_wxyz | 4 | 1 |
    | 7-9 | base_linear_velocity | 3 | m/s |
    | 10-12 | base_angular_velocity | 3 | rad/s |
    | 13-19 | joint_angles | 7 | rad |
    | 20-26 | last_action | 7 | rad/s |
    | 27-29 | ee_position | 3 | m |
    | 30-32 | ee_direction | 3 | 1 |
    | 33-35 | ee_linear_velocity | 3 | m/s |
    | 36-38 | ee_angular_velocity | 3 | rad/s |
    | 39-41 | target_position | 3 | m |
    | 42-44 | target_direction | 3 | 1 |
    | 45-47 | target_minus_ee | 3 | m |
    | 48 | d_et | 1 | m |
    | 49 | a_et | 1 | rad |
    | 50 | potential | 1 | 1 |
    | 51 | d_min | 1 | m |
    | 52-58 | dls_rates | 7 | rad/s |

    ## Rewards

    ``r_c = r + r_d`` (Eq. 22) with ``U = -K_d d_et + K_a / ((d_et + 1)(a_et + 1))`` (Eq. 17,
    K_d = 10, K_a = 100, a_et in rad) and

    | term | ``info`` key | formula |
    |---|---|---|
    | r (``reward="apf"``) | ``reward_apf`` | ``γ_s U_{t+1} - U_t`` (Eq. 18 for γ_s = 1) |
    | r (``reward="potential"``) | ``reward_apf`` | ``U_{t+1}`` (the comparison reward of Ref. [36]) |
    | r_d | ``reward_collision`` | Eq. (21): -0.1 at d_min ≤ 0.1 m; -1/(2000 d_min² + 20) up to 0.2 m; 0 above |

    ## Starting state

    Base at rest at (0, 0, 1) m with identity attitude (Table 3); joint angles from
    ``EnvConfig.start_set`` (:mod:`plant.starts`): by default ``"random"``, uniform in
    ``[start_low, start_high]`` (default ±π/2) per joint, rejected while ``d_min ≤ 0.2 m`` (no
    start in ±π/2 comes that close; wider ranges do); ``"near-collision"`` (``0.20 < d_min <
    0.26 m``, joints in ±π), ``"beyond"`` (some joint beyond ±π/2, within ±π), ``"far"`` (tip
    ≥ 3 m from the target) or ``"mixed"`` (each start from one of the four).
    ``reset(options=...)`` accepts ``joint_angles`` (6 values for joints 2..7 as the paper
    lists them, joint 8 = 0, or all 7), ``target_position`` and ``target_direction``.

    ## Episode end

    * terminated, success: ``d_et < 0.05 m`` and ``a_et < 1°`` out of contact (``info["is_success"]``,
      the criterion at this step; a step with ``d_min ≤ 0.1 m`` is a self-collision even at the
      target); with ``success_hold_steps = k > 0`` only once it has held k more
      consecutive steps (``info["success_steps"]`` counts them, ``info["converged"]`` marks the
      step that ends the episode; with k = 0, the default, ``converged`` equals ``is_success``);
    * terminated, self-collision: ``d_min ≤ 0.1 m`` when ``terminate_on_collision``
      (``info["self_collision"]``; ``env.unwrapped.collision_episodes`` counts them);
    * truncated: after ``max_steps`` steps (default 8000, 240 s at dt = 0.03 s).

    ## Arguments

    | argument | default | meaning |
    |---|---|---|
    | ``config`` | ``EnvConfig()`` | every setting of the task (:class:`plant.batch.EnvConfig`) |
    | ``params`` | ``DEFAULT_PARAMS`` | the robot (:class:`plant.params.RobotParams`) |
    | ``**overrides`` | | fields of ``EnvConfig`` to change, e.g. ``max_steps=1500`` |

    Attributes: ``dt`` (s), ``qdot_max`` (rad/s), ``joint_lower`` / ``joint_upper`` (rad),
    ``start_low`` / ``start_high`` (rad).

    ## Version History

    * v1, later: ``EnvConfig.dls_feature`` (default ``"dls"``, so the default env is unchanged):
      ``"dls-limits"`` makes the ``dls_rates`` block the joint-range-aware DLS command (the teacher
      ``dls-limits``), same size and place; an exported policy records it in its observation params.
    * v1, later: ``EnvConfig.success_hold_steps`` (default 0, the paper's criterion, so the
      default env is unchanged): success after holding the target zone; ``info`` gained
      ``converged`` and ``success_steps``.
    * v1: the observation gained ``dls_rates`` (59 values instead of 52); its ``dls_rates`` and
      ``potential`` features follow ``EnvConfig.observation_params`` (DLS at the env's
      ``qdot_max``), which an exported policy records; success is one ``EnvConfig.success``.
    * v0: initial version, a 52-value observation (no longer registered).
    """

    metadata = {"render_modes": []}

    def __init__(self, config: EnvConfig | None = None, params: RobotParams = DEFAULT_PARAMS, **overrides: Any) -> None:
        config = EnvConfig() if config is None else config
        if overrides:
            from dataclasses import replace

            config = replace(config, **overrides)
        self.config = config
        self.batch = ManipulatorBatch(1, config, params)
        self.action_space, self.observation_space = _spaces(config)
        self.dt = config.dt
        self.qdot_max = config.qdot_max
        self.joint_lower, self.joint_upper = params.joint_limits
        self.start_low, self.start_high = config.start_low, config.start_high

    @property
    def collision_episodes(self) -> int:
        """Episodes so far that contained a self-collision."""
        return self.batch.collision_episodes

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.batch.rng = self.np_random
        options = options or {}
        unknown = set(options) - {"joint_angles", "target_position", "target_direction"}
        if unknown:
            raise ValueError(f"options: unknown keys {sorted(unknown)}; expected joint_angles, target_position, target_direction")
        obs = self.batch.reset(None, options.get("joint_angles"), options.get("target_position"), options.get("target_direction"))
        return obs[0].astype(np.float32), _unbatch(self.batch.info())

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = np.asarray(action, dtype=float).reshape(1, -1)
        obs, reward, term, trunc, info = self.batch.step(a)
        return obs[0].astype(np.float32), float(reward[0]), bool(term[0]), bool(trunc[0]), _unbatch(info)


def _unbatch(info: dict[str, np.ndarray]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in info.items():
        x = v[0]
        out[k] = x.item() if x.ndim == 0 else x.copy()
    return out


class SpaceManipulatorVectorEnv(VectorEnv):
    """``num_envs`` copies of :class:`SpaceManipulatorEnv` stepped in one NumPy call.

    Autoreset mode ``SAME_STEP``: a finished episode is reset inside ``step``; the returned
    observation is the new episode's first one, the finished one's last observation is in
    ``info["final_obs"]`` (rows where ``info["_final_obs"]`` is true). Other ``info`` entries
    are arrays with the batch axis first and describe the state *before* any reset.
    Its transitions equal those of ``num_envs`` single envs given the same starts and actions.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int, config: EnvConfig | None = None, params: RobotParams = DEFAULT_PARAMS,
                 seed: int | None = None) -> None:
        self.config = EnvConfig() if config is None else config
        self.num_envs = int(num_envs)
        self.batch = ManipulatorBatch(self.num_envs, self.config, params, seed)
        self.single_action_space, self.single_observation_space = _spaces(self.config)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.dt = self.config.dt

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:  # one stream for the batch; a list of seeds is its entropy, every entry counts
            self.batch.rng = np.random.default_rng(seed)
        options = options or {}
        obs = self.batch.reset(None, options.get("joint_angles"), options.get("target_position"), options.get("target_direction"))
        return obs.astype(np.float32), self.batch.info()

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        obs, reward, term, trunc, info = self.batch.step(np.asarray(actions, dtype=float))
        done = term | trunc
        info = dict(info)
        if np.any(done):
            info["final_obs"] = obs.astype(np.float32).copy()
            info["_final_obs"] = done.copy()
            obs = self.batch.reset(np.flatnonzero(done))
        return obs.astype(np.float32), reward, term, trunc, info


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="plant.env:SpaceManipulatorEnv")
