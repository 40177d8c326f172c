"""Classical baselines that run in the same closed loop as the learned policy.

Both are *rate policies* with the learned policy's contract: from observations ``(k, OBS_DIM)``
(:func:`plant.observation.build_observation`, physical units) they return joint rates
``(k, 7)`` in rad/s; the estimator and the safety filter around them are the same as
around the learned policy (see :mod:`validation.pipeline`). What they know of the state and
the target they read from the observation (:func:`plant.observation.unpack_observation`).

* :class:`GjmDls` (``gjm-dls``): resolved-motion-rate control with the generalized
  Jacobian (Umetani & Yoshida, paper Ref. [37]) on the 5-D task (tip position and
  pointing, roll free), damped least squares, rates scaled into the limit —
  :func:`plant.controllers.dls_rates` on the state and target the observation carries (computed
  here, not read from the observation's ``dls_rates`` block, which a model may define as another
  command: :attr:`plant.observation.ObservationParams.limits`).
* :class:`DlsLimits` (``dls-limits``): the DLS that respects the joint range and the
  self-collision barrier (:func:`plant.controllers.dls_limits_rates`: joint weights and
  null-space motion away from the limits and close link pairs, then the projection onto the
  rate box ∩ joint range ∩ barrier) — the training teacher ``dls-limits``.
* :class:`DlsBarrier` (``dls-barrier``): ``gjm-dls`` projected onto the rate box and the
  barrier (:meth:`plant.barrier.CollisionBarrier.project`) — the earlier training teacher.
* :class:`DlsLookahead` (``dls-lookahead``): ``dls-limits`` whose gains are chosen by looking
  ahead on the plant model: every ``replan_steps`` calls it rolls ``dls-limits`` out from the
  current state with each of :func:`plant.controllers.candidate_settings` for ``horizon_steps`` steps
  and drives the arm with the one that succeeds soonest (else ends closest) until the next
  replan. It keeps a choice per row between calls (stateful, like ``dls-plan``).
  ``dls-lookahead-long`` is the same with a horizon of :data:`plant.controllers.LONG_LOOKAHEAD_STEPS` (45 s instead of
  18 s): about 2.5 times its cost, and it scores by steps to success starts that the shorter
  horizon can only score by their closeness at 18 s.
* ``dls-plan``, ``dls-limits`` after a joint path planned with the base's motion, lives in the runtime
  (:class:`runtime.planner.DlsPlan`), which flies it in the service's sessions as well; the campaigns
  run it from there (:func:`validation.pipeline.make_rate_policy`).
* :class:`ApfGreedy` (``apf-greedy``): the APF planner of the paper's Figure 3: at every
  step every neighbouring joint-angle set (each joint -δ, 0, +δ with δ = q̇_max dt: 3^7 =
  2187 candidates) is scored by the potential U of Eq. (17) and the arm moves to the best
  one; candidates whose links would come closer than ``SAFE_DISTANCE + BARRIER_MARGIN``
  (0.12 m, the aim of the runtime's barrier) are excluded. It stops
  moving in a local maximum of U (no neighbour is better), which the harness reports as
  ``stuck``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from plant.barrier import CollisionBarrier
from plant.batch import EnvConfig
from plant.collision import min_link_distance, pair_distance_gradients
from plant.controllers import (
    LOOKAHEAD_HORIZONS,
    LOOKAHEAD_STEPS,
    DLSConfig,
    LimitsConfig,
    candidate_settings,
    dls_limits_rates,
    dls_rates,
)
from plant.dynamics import Kinematics, PlantState, kinematics
from plant.kinematics import (
    arm_pose_B,
    base_position_from_com,
    cross,
    quat_exp,
    quat_to_rotation,
    rotate_vector,
)
from plant.observation import unpack_observation
from plant.params import (
    BARRIER_MARGIN,
    CONTROL_DT,
    DEFAULT_PARAMS,
    JOINT_RATE_LIMIT,
    N_JOINTS,
    SAFE_DISTANCE,
    RobotParams,
)
from plant.potential import DEFAULT_REWARD, RewardParams, potential, task_errors
from runtime.planner import PerRun, rollout_scores, still_going


class GjmDls:
    """Generalized-Jacobian damped-least-squares rate control (``gjm-dls``,
    :func:`plant.controllers.dls_rates`) on the state and target that the observation carries."""

    name = "gjm-dls"

    def __init__(self, dls: DLSConfig = DLSConfig(), params: RobotParams = DEFAULT_PARAMS) -> None:
        self.dls = dls
        self.params = params

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        parts = unpack_observation(obs)
        return dls_rates(kinematics(parts.state, self.params), parts.target_position, parts.target_direction, self.dls)


class DlsLimits:
    """The joint-range-aware DLS (``dls-limits``, :func:`plant.controllers.dls_limits_rates`) on the
    state and target that the observation carries."""

    name = "dls-limits"

    def __init__(self, config: LimitsConfig = LimitsConfig(), params: RobotParams = DEFAULT_PARAMS) -> None:
        self.config = config
        self.params = params

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        parts = unpack_observation(obs)
        kin = kinematics(parts.state, self.params)
        return dls_limits_rates(kin, parts.state.joint_angles, parts.target_position, parts.target_direction,
                                self.config, self.params)


class DlsBarrier:
    """``gjm-dls`` projected onto the rate box ``|φ̇| ≤ qdot_max`` and the self-collision barrier
    (``dls-barrier``, the earlier training teacher)."""

    name = "dls-barrier"

    def __init__(self, qdot_max: float = JOINT_RATE_LIMIT, barrier: CollisionBarrier = CollisionBarrier(),
                 params: RobotParams = DEFAULT_PARAMS) -> None:
        self.qdot_max = float(qdot_max)
        self.barrier = barrier
        self.params = params
        self._dls = GjmDls(DLSConfig(qdot_max=self.qdot_max), params)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        parts = unpack_observation(obs)
        arm = arm_pose_B(parts.state.joint_angles, self.params)
        return self.barrier.project(self._dls(obs), arm, -self.qdot_max, self.qdot_max)


class DlsLookahead(PerRun):
    """``dls-limits`` with its gains chosen by looking ahead on the plant (``dls-lookahead``).

    Every ``replan_steps`` calls, for each row not already within the success criterion nor in
    contact, ``dls-limits`` is rolled out on the plant model (:class:`plant.batch.ManipulatorBatch`,
    zero momentum, the state and target the observation carries) with each candidate setting held
    fixed for ``horizon_steps`` steps; the lowest score is the row's setting until the next replan (ties: the earlier
    candidate, so the base setting wins when nothing is better; :func:`runtime.planner.rollout_scores`). With one
    candidate it is ``dls-limits``, command for command.

    Which run a row is: :class:`runtime.planner.PerRun` (a new batch: every row replanned).
    """

    def __init__(self, candidates: tuple[LimitsConfig, ...] = candidate_settings(), replan_steps: int = 66,
                 horizon_steps: int = LOOKAHEAD_STEPS, dt: float = CONTROL_DT, params: RobotParams = DEFAULT_PARAMS
                 ) -> None:
        if not candidates:
            raise ValueError("candidates: expected at least one LimitsConfig")
        if replan_steps < 1 or horizon_steps < 1:
            raise ValueError(f"replan_steps, horizon_steps: expected >= 1, got {replan_steps}, {horizon_steps}")
        self.candidates = tuple(candidates)
        self.replan_steps = int(replan_steps)
        self.horizon_steps = int(horizon_steps)
        self.name = next((name for name, steps in LOOKAHEAD_HORIZONS.items() if steps == self.horizon_steps),
                         f"dls-lookahead-{self.horizon_steps}")
        """``dls-lookahead`` or ``dls-lookahead-long`` (:data:`plant.controllers.LOOKAHEAD_HORIZONS`) by its
        horizon; another horizon is named by its steps."""
        self.params = params
        qdot_max = max(c.dls.qdot_max for c in self.candidates)
        self.env_config = EnvConfig(dt=float(dt), qdot_max=qdot_max, max_steps=self.horizon_steps + 1)
        self.choice = np.zeros(0, dtype=np.int64)
        """The candidate each run follows, ``(runs,)``."""
        self._since = 0

    def _rates(self, state: PlantState, target_position: np.ndarray, target_direction: np.ndarray,
               choice: np.ndarray) -> np.ndarray:
        out = np.zeros((state.joint_angles.shape[0], N_JOINTS))
        for k in np.unique(choice):
            rows = np.flatnonzero(choice == k)
            sub = state.take(rows)
            out[rows] = dls_limits_rates(kinematics(sub, self.params), sub.joint_angles, target_position[rows],
                                         target_direction[rows], self.candidates[k], self.params)
        return out

    def scores(self, state: PlantState, target_position: np.ndarray, target_direction: np.ndarray,
               first_success: bool = False) -> np.ndarray:
        """Every candidate's score ``(n, K)`` from these states (lower is better; see the class).
        ``first_success``: only the soonest success is scored as such, the rest cut short there
        (:func:`roll_out`): what the controller's choice needs, not what a label of every score does."""
        n, K = state.joint_angles.shape[0], len(self.candidates)
        cand = np.tile(np.arange(K), n)  # row-major: row i's candidates are rows i*K .. i*K+K-1
        return rollout_scores(state, target_position, target_direction, K,
                              lambda s, tp, td, h, rows: self._rates(s, tp, td, cand[rows]), self.env_config,
                              self.horizon_steps, self.params, first_success=first_success).reshape(n, K)

    def _held(self) -> int:
        return self.choice.size

    def _start(self, runs: int) -> None:
        """A new batch of ``runs`` runs: every row is replanned at this call."""
        self.choice = np.zeros(runs, dtype=np.int64)
        self._since = self.replan_steps

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        parts = unpack_observation(obs)
        runs = self._rows_runs(parts.state.joint_angles.shape[0])
        if self._since >= self.replan_steps:
            rows = np.flatnonzero(still_going(parts.blocks, self.env_config))
            if rows.size and len(self.candidates) > 1:
                self.choice[runs[rows]] = np.argmin(self.scores(parts.state.take(rows),
                                                                parts.target_position[rows],
                                                                parts.target_direction[rows], first_success=True),
                                                    axis=1)
            self._since = 0
        self._since += 1
        return self._rates(parts.state, parts.target_position, parts.target_direction, self.choice[runs])


def candidate_moves() -> np.ndarray:
    """The 3^7 = 2187 moves ``(2187, 7)`` with entries in {0, -1, +1}; row 0 is no move.

    Within each joint the order is 0, -1, +1, so that among equally good candidates
    ``argmax`` picks the one that moves fewer joints (joint 8, the roll, never changes U).
    """
    return np.array(list(itertools.product((0.0, -1.0, 1.0), repeat=N_JOINTS)))


@dataclass(frozen=True)
class ApfConfig:
    """Settings of the greedy APF planner."""

    qdot_max: float = JOINT_RATE_LIMIT
    """Joint rate of a move, rad/s: each joint moves by δ = qdot_max * dt per step."""
    dt: float = CONTROL_DT
    """Step length, s."""
    d_exclude: float = SAFE_DISTANCE + BARRIER_MARGIN
    """Candidates whose predicted minimum link distance is at or below this are excluded, m
    (the distance the runtime's barrier aims at: contact plus its margin)."""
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
            d_et, a_et, d_pred = self._predict_linear(kin, target_position, td, dphi)
        else:
            d_et, a_et, d_pred = self._predict_exact(state, kin, target_position, td, dphi)
        U = potential(d_et, a_et, self.reward)
        return np.where(d_pred > self.config.d_exclude, U, -np.inf)

    def _predict_exact(self, state: PlantState, kin: Kinematics, tp: np.ndarray, td: np.ndarray, dphi: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``d_et``, ``a_et``, ``d_min`` ``(k, C)`` of every candidate from the forward kinematics."""
        arm = arm_pose_B(state.joint_angles[:, None, :] + dphi[None, :, :], self.params)  # (k, C, ...)
        d_pred, _ = min_link_distance(arm.joint_positions)
        # Base motion to first order: attitude δθ = H_ω δφ (in B), system CoM fixed.
        w_B = np.einsum("kij,cj->kci", kin.arm.H_base__B[:, 3:, :], dphi)
        R_I_B = kin.R_I_B[:, None] @ quat_to_rotation(quat_exp(w_B))  # (k, C, 3, 3)
        r_0 = base_position_from_com(kin.com[:, None, :], R_I_B, arm.com)
        p_E = r_0 + rotate_vector(R_I_B, arm.ee_position)
        d_et, a_et = task_errors(p_E, rotate_vector(R_I_B, arm.ee_direction), tp[:, None, :], td[:, None, :])
        return d_et, a_et, d_pred

    def _predict_linear(self, kin: Kinematics, tp: np.ndarray, td: np.ndarray, dphi: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``d_et``, ``a_et``, ``d_min`` ``(k, C)`` of every candidate to first order (plain GEMMs)."""
        k, C = tp.shape[0], dphi.shape[0]
        dx = (kin.J_gen_E__I.reshape(k * 6, N_JOINTS) @ dphi.T).reshape(k, 6, C)  # [δp; δθ] per candidate
        dx = np.moveaxis(dx, 1, -1)  # (k, C, 6)
        n_E = kin.ee_direction[:, None, :]
        p_E = kin.ee_position[:, None, :] + dx[..., :3]
        d_et, a_et = task_errors(p_E, n_E + cross(dx[..., 3:], n_E), tp[:, None, :], td[:, None, :])  # δθ × n
        d, g = pair_distance_gradients(kin.arm.joint_positions, kin.arm.joint_axes)
        n_pairs = d.shape[-1]
        d_pred = (d.reshape(k * n_pairs, 1) + g.reshape(k * n_pairs, N_JOINTS) @ dphi.T).reshape(k, n_pairs, C)
        return d_et, a_et, d_pred.min(axis=1)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        parts = unpack_observation(obs)
        U = self.scores(parts.state, kinematics(parts.state, self.params), parts.target_position,
                        parts.target_direction)
        best = np.argmax(U, axis=-1)
        # Nothing feasible at all (only possible inside d_exclude): stay.
        best = np.where(np.isfinite(U[np.arange(U.shape[0]), best]), best, 0)
        return self.moves[best] * self.config.qdot_max
