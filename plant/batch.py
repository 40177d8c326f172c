"""N copies of the manipulator task stepped in one vectorised NumPy call.

This is the engine under both gymnasium envs (:mod:`plant.env`) and the training
collector: :class:`ManipulatorBatch` holds N states, steps them together and resets the
ones asked for. It has no gymnasium dependency.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from plant import kernels
from plant.barrier import CollisionBarrier
from plant.controllers import DLSConfig, LimitsConfig
from plant.domain import DEFAULT_DOMAIN, ReachDomain, TargetSample, arm_reach, sample_targets
from plant.dynamics import Kinematics, PlantState, kinematics
from plant.kinematics import ArmKinematicsB, arm_kinematics_B, check_array
from plant.observation import OBS_DIM, ObservationParams, build_observation, observation_slices
from plant.params import (
    CONTROL_DT,
    DEFAULT_PARAMS,
    JOINT_RATE_LIMIT,
    N_JOINTS,
    PAPER_BASE_POSITION,
    PAPER_TARGET_DIRECTION,
    PAPER_TARGET_POSITION,
    RobotParams,
)
from plant.potential import (
    DEFAULT_REWARD,
    DEFAULT_SUCCESS,
    RewardParams,
    SuccessCriterion,
    collision_penalty,
    shaping_reward,
)
from plant.starts import START_SETS, StartDistribution
from plant.starts import sample as sample_set

REWARDS = ("apf", "potential")
TARGET_SAMPLING = ("fixed", "domain")
DLS_FEATURES = ("dls", "dls-limits")
"""What the observation's ``dls_rates`` feature can be (:attr:`EnvConfig.dls_feature`)."""
_SLICES = observation_slices()
_EE_POSITION, _EE_DIRECTION = _SLICES["ee_position"], _SLICES["ee_direction"]


@dataclass(frozen=True)
class EnvConfig:
    """Settings of the manipulator task (defaults: the paper's, Sections 4.1–4.2)."""

    dt: float = CONTROL_DT
    """Control step, s (Section 4.1)."""
    max_steps: int = 8000
    """Truncation after this many steps (Section 4.1: 8000 steps = 240 s)."""
    qdot_max: float = JOINT_RATE_LIMIT
    """Joint-rate limit, rad/s, for each of joints 2..8 (the paper gives none)."""
    start_set: str = "random"
    """Where random starts come from (:data:`plant.starts.START_SETS`): ``"random"`` is uniform
    in ``[start_low, start_high]`` with ``d_min > start_min_distance``; ``"near-collision"``,
    ``"beyond"``, ``"far"`` and ``"mixed"`` are the sets of :mod:`plant.starts` (the three fields
    below then do not apply)."""
    start_low: float = -np.pi / 2
    """``start_set="random"``: lower bound of the uniform random start angle of every joint, rad."""
    start_high: float = np.pi / 2
    """``start_set="random"``: upper bound of the uniform random start angle of every joint, rad."""
    start_min_distance: float = 0.2
    """``start_set="random"``: starts with ``d_min`` at or below this are rejected, m (keeps
    starts out of the collision penalty of Eq. 21; no start in ±π/2 comes this close, so it
    rejects only where ``start_low``/``start_high`` reach beyond ±π/2)."""
    terminate_on_collision: bool = True
    """End the episode when ``d_min <= reward.d_collision`` (self-collision)."""
    reward: str = "apf"
    """``"apf"``: r = U_{t+1} - U_t (Eq. 18); ``"potential"``: r = U_{t+1} (Ref. [36])."""
    shaping_gamma: float = 1.0
    """With ``reward="apf"``: r = γ_s U_{t+1} - U_t; 1 is the paper's Eq. (18), a learner's
    discount makes it the potential-based shaping of Ng et al. (1999)."""
    success: SuccessCriterion = DEFAULT_SUCCESS
    """When an episode has reached its target (Section 4.2)."""
    success_hold_steps: int = 0
    """0: an episode terminates at the first step that meets ``success`` (Section 4.2). k > 0: it
    terminates, as a success, only once ``success`` has held k more consecutive steps after the
    first (the reward goes on meanwhile, and leaving the target zone starts the count again), so
    that a learner is paid for converging and staying, not for crossing the threshold."""
    target_position: tuple[float, float, float] = PAPER_TARGET_POSITION
    """Default target point in I, m."""
    target_direction: tuple[float, float, float] = PAPER_TARGET_DIRECTION
    """Default target pointing vector in I."""
    base_position: tuple[float, float, float] = PAPER_BASE_POSITION
    """Base CoM at the start (Table 3), m; the base starts at rest with identity attitude."""
    reward_params: RewardParams = field(default_factory=lambda: DEFAULT_REWARD)
    """Coefficients of Eqs. (17) and (21)."""
    target_sampling: str = "fixed"
    """``"fixed"``: every episode's target is ``target_position`` / ``target_direction``;
    ``"domain"``: each reset without a given target draws one from :attr:`target_domain`
    (:func:`plant.domain.sample_targets`: from a random collision-free configuration, so reachable)."""
    target_max_share: float = DEFAULT_DOMAIN.max_share
    """With ``target_sampling="domain"``: the deepest wrist-point share of the reach drawn
    (:attr:`plant.domain.ReachDomain.max_share`; the declared domain's by default)."""
    dls_feature: str = "dls"
    """What the observation's ``dls_rates`` feature is: ``"dls"``, the plain DLS command
    (:func:`plant.controllers.dls_rates`); ``"dls-limits"``, the DLS that respects the joint range
    and the barrier (:func:`plant.controllers.dls_limits_rates` at its defaults, this ``dt``), the
    teacher ``dls-limits`` itself, which a residual policy then corrects."""

    def __post_init__(self) -> None:
        if self.reward not in REWARDS:
            raise ValueError(f"reward: expected one of {REWARDS}, got {self.reward!r}")
        if self.dls_feature not in DLS_FEATURES:
            raise ValueError(f"dls_feature: expected one of {list(DLS_FEATURES)}, got {self.dls_feature!r}")
        if self.target_sampling not in TARGET_SAMPLING:
            raise ValueError(f"target_sampling: expected one of {TARGET_SAMPLING}, got {self.target_sampling!r}")
        if not 0.0 < self.target_max_share <= 1.0:
            raise ValueError(f"target_max_share: expected a share of the reach in (0, 1], got {self.target_max_share}")
        if not (self.dt > 0 and self.qdot_max > 0 and self.max_steps > 0):
            raise ValueError("dt, qdot_max and max_steps must be positive")
        if isinstance(self.success_hold_steps, bool) or not isinstance(self.success_hold_steps, (int, np.integer)) \
                or self.success_hold_steps < 0:
            raise ValueError(f"success_hold_steps: expected an integer >= 0, got {self.success_hold_steps!r}")
        if self.start_set not in START_SETS:
            raise ValueError(f"start_set: expected one of {list(START_SETS)}, got {self.start_set!r}")
        if self.start_set == "random":
            self.start_distribution  # noqa: B018 (checks start_low, start_high, start_min_distance)

    @property
    def start_distribution(self) -> StartDistribution:
        """``start_set="random"``'s distribution, from ``start_low``, ``start_high`` and ``start_min_distance``."""
        return StartDistribution(self.start_low, self.start_high, d_min_low=self.start_min_distance)

    @property
    def observation_params(self) -> ObservationParams:
        """The parameters of this task's observation: DLS at the env's ``qdot_max`` (joint-range-aware
        where ``dls_feature="dls-limits"``), ``K_d`` and ``K_a`` of its reward (an exported policy records them)."""
        dls = DLSConfig(qdot_max=self.qdot_max)
        limits = LimitsConfig(dls=dls, barrier=CollisionBarrier(dt=self.dt)) if self.dls_feature == "dls-limits" else None
        return ObservationParams(dls, self.reward_params.K_d, self.reward_params.K_a, limits)

    @property
    def target_domain(self) -> ReachDomain | None:
        """The domain targets are drawn from (``None`` with ``target_sampling="fixed"``)."""
        if self.target_sampling == "fixed":
            return None
        shoulder = tuple(float(v) for v in np.add(self.base_position, arm_reach()[0]))
        return ReachDomain(max_share=self.target_max_share, shoulder=shoulder,  # type: ignore[arg-type]
                           base_center=self.base_position)


def full_joint_angles(value: object, name: str = "joint_angles") -> np.ndarray:
    """Accept 6 angles (joints 2..7, as the paper lists them; joint 8 = 0) or 7; ``(..., 7)``."""
    arr = np.asarray(value, dtype=float) if not isinstance(value, np.ndarray) else value.astype(float)
    if arr.ndim >= 1 and arr.shape[-1] == 6:
        arr = np.concatenate((arr, np.zeros(arr.shape[:-1] + (1,))), axis=-1)
    return check_array(name, arr, (N_JOINTS,))


class ManipulatorBatch:
    """N independent episodes of the task, stepped together.

    Every array attribute has the batch axis first. ``step`` does not reset finished
    episodes: the caller resets them (``reset(indices)``).
    """

    def __init__(self, num_envs: int, config: EnvConfig = EnvConfig(), params: RobotParams = DEFAULT_PARAMS,
                 seed: int | None = None) -> None:
        self.num_envs = int(num_envs)
        self.config = config
        self.params = params
        self.rng = np.random.default_rng(seed)
        n = self.num_envs
        self.joint_lower, self.joint_upper = params.joint_limits
        self._joint_lower = np.ascontiguousarray(self.joint_lower, dtype=float)
        self._joint_upper = np.ascontiguousarray(self.joint_upper, dtype=float)
        self.state = PlantState(np.zeros((n, 3)), np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)), np.zeros((n, N_JOINTS)))
        self.last_action = np.zeros((n, N_JOINTS))
        self.target_position = np.tile(np.asarray(config.target_position, float), (n, 1))
        td = np.asarray(config.target_direction, float)
        self.target_direction = np.tile(td / np.linalg.norm(td), (n, 1))
        self.steps = np.zeros(n, dtype=np.int64)
        self.success_steps = np.zeros(n, dtype=np.int64)
        """Consecutive steps so far that met the success criterion, per episode."""
        self.collision_episodes = 0
        """Number of finished episodes that ended in (or contained) a self-collision."""
        self._collided = np.zeros(n, dtype=bool)
        self._arm = arm_kinematics_B(self.state.joint_angles, params)
        self._kin: Kinematics | None = None
        self._observation_params = config.observation_params.for_robot(params)
        self.obs = np.zeros((n, OBS_DIM))
        self.derived: dict[str, np.ndarray] = {}

    # -- starts -----------------------------------------------------------------------
    def sample_starts(self, count: int, rng: np.random.Generator | None = None) -> np.ndarray:
        """``count`` random collision-free start configurations ``(count, 7)`` (rejection)."""
        rng = self.rng if rng is None else rng
        return sample_starts(count, rng, self.config, self.params)

    def reset(
        self,
        indices: np.ndarray | None = None,
        joint_angles: np.ndarray | None = None,
        target_position: np.ndarray | None = None,
        target_direction: np.ndarray | None = None,
    ) -> np.ndarray:
        """Start new episodes for ``indices`` (all by default); returns the full observation batch."""
        idx = np.arange(self.num_envs) if indices is None else np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size == 0:
            return self.obs
        k = idx.size
        if joint_angles is None:
            q0 = self.sample_starts(k)
        else:
            q0 = np.broadcast_to(full_joint_angles(joint_angles), (k, N_JOINTS))
        domain = self.config.target_domain
        if domain is not None and target_position is None and target_direction is None:
            drawn = sample_targets(k, self.rng, domain, params=self.params)
            target_position, target_direction = drawn.position, drawn.direction
        if target_position is not None:
            self.target_position[idx] = check_array("target_position", target_position, (3,))
        if target_direction is not None:
            td = check_array("target_direction", target_direction, (3,))
            n = np.linalg.norm(td, axis=-1, keepdims=True)
            if np.any(n < 1e-9):
                raise ValueError("target_direction: expected a non-zero vector")
            self.target_direction[idx] = td / n
        r0 = self.state.base_position.copy()
        quat = self.state.base_quaternion_wxyz.copy()
        phi = self.state.joint_angles.copy()
        r0[idx] = self.config.base_position
        quat[idx] = (1.0, 0.0, 0.0, 0.0)
        phi[idx] = q0
        self.state = PlantState(r0, quat, phi)
        self.last_action[idx] = 0.0
        self.steps[idx] = 0
        self.success_steps[idx] = 0
        self._collided[idx] = False
        self._arm = arm_kinematics_B(self.state.joint_angles, self.params)
        self._observe()
        return self.obs

    # -- stepping ---------------------------------------------------------------------
    def clip_action(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Clip to the action space, then to what keeps each joint inside its range.

        Returns ``(rates_applied, action_clipped, joint_limit_active)``.
        """
        a = np.asarray(action, dtype=float)
        if a.shape != (self.num_envs, N_JOINTS):
            raise ValueError(f"action: expected shape ({self.num_envs}, {N_JOINTS}), got {a.shape}")
        n = self.num_envs
        return kernels.clip_action(kernels.rows(a, (n,), (N_JOINTS,)), kernels.rows(self.state.joint_angles, (n,),
                                   (N_JOINTS,)), self._joint_lower, self._joint_upper, float(self.config.dt),
                                   float(self.config.qdot_max))

    def step(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """Step every episode by one control step; returns ``(obs, reward, terminated, truncated, info)``."""
        cfg = self.config
        applied, action_clipped, limit_active = self.clip_action(action)
        U_prev = self.derived["potential"]
        self._step_and_observe(applied)
        self.steps += 1
        der = self.derived
        U = der["potential"]
        if cfg.reward == "apf":
            r_main = shaping_reward(U_prev, U, cfg.shaping_gamma)  # Eq. (18)
        else:
            r_main = U.copy()  # Ref. [36]: the potential itself
        r_col = collision_penalty(der["d_min"], cfg.reward_params)  # Eq. (21)
        reward = r_main + r_col  # Eq. (22)
        collision = der["d_min"] <= cfg.reward_params.d_collision
        # A step in contact is a collision, never a success, even at the target (the validation
        # harness's order of outcomes, validation.harness.Outcome): every raw evaluation, the settle
        # figure and the planners' roll-outs read this one flag.
        success = cfg.success.met(der["d_et"], der["a_et"]) & ~collision
        self.success_steps = np.where(success, self.success_steps + 1, 0)
        converged = self.success_steps > cfg.success_hold_steps
        self._collided |= collision
        terminated = converged | (collision & cfg.terminate_on_collision)
        truncated = (self.steps >= cfg.max_steps) & ~terminated
        self.collision_episodes += int(np.count_nonzero(self._collided & (terminated | truncated)))
        info = self.info()
        info.update(
            reward_apf=r_main, reward_collision=r_col, is_success=success, converged=converged,
            success_steps=self.success_steps.copy(), self_collision=collision,
            action_clipped=action_clipped, joint_limit_active=limit_active, applied_action=applied,
        )
        return self.obs, reward, terminated, truncated, info

    @property
    def observation_params(self) -> ObservationParams:
        """What this env builds its observation with: its config's, at its robot's joint range."""
        return self._observation_params

    @property
    def kin(self) -> Kinematics:
        """Kinematics (in I) of the current states (computed on first access after a step)."""
        if self._kin is None:
            self._kin = kinematics(self.state, self.params, self._arm)
        return self._kin

    def info(self) -> dict[str, np.ndarray]:
        """Per-episode quantities of the current state (batch axis first)."""
        der = self.derived
        return {
            "ee_position": self.obs[:, _EE_POSITION].copy(),
            "ee_direction": self.obs[:, _EE_DIRECTION].copy(),
            "base_position": self.state.base_position,
            "base_quaternion_wxyz": self.state.base_quaternion_wxyz,
            "joint_angles": self.state.joint_angles,
            "d_et": der["d_et"],
            "a_et": der["a_et"],
            "d_min": der["d_min"],
            "closest_pair": der["closest_pair"],
            "potential": der["potential"],
            "steps": self.steps.copy(),
        }

    def _step_and_observe(self, applied: np.ndarray) -> None:
        """:func:`plant.dynamics.step` then :meth:`_observe`, in one compiled call
        (:func:`plant.kernels.step_and_observe`: the same kernels, fused)."""
        n, rows, st, op = self.num_envs, kernels.rows, self.state, self._observation_params
        r0, q, phi, end, obs, d_et, a_et, U, d_min, pair, dls = kernels.step_and_observe(
            rows(st.base_position, (n,), (3,)), rows(st.base_quaternion_wxyz, (n,), (4,)),
            rows(st.joint_angles, (n,), (N_JOINTS,)), rows(applied, (n,), (N_JOINTS,)), float(self.config.dt),
            rows(self._arm.H_base__B, (n,), (6, N_JOINTS)), rows(self._arm.com, (n,), (3,)),
            kernels.packed_params(self.params), rows(self.target_position, (n,), (3,)),
            rows(self.target_direction, (n,), (3,)), op.kernel_params)
        self.state, self._arm, self._kin = PlantState(r0, q, phi), ArmKinematicsB(*end), None
        self.last_action = applied
        self.obs = obs
        self.derived = {"d_et": d_et, "a_et": a_et, "potential": U, "d_min": d_min, "closest_pair": pair,
                        "dls_rates": dls}

    def _observe(self) -> None:
        self._kin = kinematics(self.state, self.params, self._arm)
        self.obs, self.derived = build_observation(
            self.state, self._kin, self.last_action, self.target_position, self.target_direction,
            self._observation_params,
        )

    def keep(self, rows: np.ndarray) -> None:
        """Go on with the episodes ``rows`` alone (indices ``(k,)``, in the order given): each goes on
        exactly as it would have in the whole batch (nothing is recomputed, the random stream and
        ``collision_episodes`` are kept); the others are dropped."""
        rows = np.asarray(rows, dtype=np.int64)
        if rows.ndim != 1 or (rows.size and (rows.min() < 0 or rows.max() >= self.num_envs)):
            raise ValueError(f"rows: expected indices into the batch of {self.num_envs} envs, got {rows!r}")
        self.num_envs = int(rows.size)
        self.state = self.state.take(rows)
        self._arm = self._arm.take(rows)
        self._kin = None
        for name in ("last_action", "target_position", "target_direction", "steps", "success_steps", "_collided",
                     "obs"):
            setattr(self, name, getattr(self, name)[rows])
        self.derived = {k: v[rows] for k, v in self.derived.items()}

    # -- persistence (exact resume) -------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything that defines the episodes in progress and the random stream, as arrays and
        plain values (``load_state_dict`` of a batch of the same size continues exactly)."""
        return {"base_position": self.state.base_position, "base_quaternion_wxyz": self.state.base_quaternion_wxyz,
                "joint_angles": self.state.joint_angles, "last_action": self.last_action, "steps": self.steps,
                "success_steps": self.success_steps,
                "target_position": self.target_position, "target_direction": self.target_direction,
                "collided": self._collided, "collision_episodes": self.collision_episodes,
                "rng": self.rng.bit_generator.state}

    def load_state_dict(self, d: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`'s episodes and random stream (the observation is rebuilt)."""
        n = self.num_envs
        if np.shape(d["joint_angles"]) != (n, N_JOINTS):
            raise ValueError(f"state_dict: joint_angles of shape {np.shape(d['joint_angles'])} for a batch of "
                             f"{n} envs, expected ({n}, {N_JOINTS})")
        self.rng.bit_generator.state = d["rng"]
        self.target_position = np.array(d["target_position"], dtype=float)
        self.target_direction = np.array(d["target_direction"], dtype=float)
        self.state = PlantState(np.array(d["base_position"], dtype=float), np.array(d["base_quaternion_wxyz"], dtype=float),
                                np.array(d["joint_angles"], dtype=float))
        self.last_action = np.array(d["last_action"], dtype=float)
        self.steps = np.array(d["steps"], dtype=np.int64)
        self.success_steps = np.array(d.get("success_steps", np.zeros(n)), dtype=np.int64)  # absent before the hold
        self._collided = np.array(d["collided"], dtype=bool)
        self.collision_episodes = int(d["collision_episodes"])
        self._arm = arm_kinematics_B(self.state.joint_angles, self.params)
        self._observe()


def sample_starts(count: int, rng: np.random.Generator, config: EnvConfig = EnvConfig(),
                  params: RobotParams = DEFAULT_PARAMS) -> np.ndarray:
    """``count`` random starts ``(count, 7)`` of ``config.start_set`` (:mod:`plant.starts`;
    ``"random"``: uniform in ``[start_low, start_high]^7`` with ``d_min`` above
    ``config.start_min_distance``), by vectorised rejection."""
    if config.start_set == "random":
        return config.start_distribution.sample(count, rng, params, config.base_position, config.target_position)
    return sample_set(config.start_set, count, rng, params, config.base_position, config.target_position)


def sample_pairs(count: int, seed: int, domain: ReachDomain, config: EnvConfig = EnvConfig(),
                 params: RobotParams = DEFAULT_PARAMS) -> tuple[np.ndarray, TargetSample]:
    """``count`` (start, target) pairs of ``seed``: the starts are :func:`sample_starts` of
    ``default_rng(seed)`` (``config``'s start set: the held-out starts of that seed), the targets
    :func:`plant.domain.sample_targets` in ``domain`` of ``default_rng((seed, 1))``, a stream of
    their own, from the ``random`` starts' collision-free configurations."""
    starts = sample_starts(count, np.random.default_rng(seed), config, params)
    return starts, sample_targets(count, np.random.default_rng((seed, 1)), domain, params=params)
