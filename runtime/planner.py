"""``dls-plan``: ``dls-limits`` after a joint path planned with the base's motion, on the plant model.

The classical planner that a run flies where the learned policy cannot reach (targets deep in the
reach domain, where the base's turn on the way takes a greedy controller's target out of reach). At a
run's start :class:`DlsPlan` plans straight joint paths whose ends reach the target from where the
path leaves the base (inverse kinematics through the plant model's simulation of each path, from
:attr:`PlanConfig.seeds` random seed configurations; :attr:`PlanConfig.via_seeds` more through a via
point near the start first), rolls each path followed by ``dls-limits``, and ``dls-limits`` alone, out
on the plant model for :data:`PLAN_HORIZON_STEPS` (:func:`roll_out`) and follows the best
(:attr:`PlanConfig.objective`: the soonest success, or the one that turns the base least; within
:attr:`PlanConfig.max_base_turn` where one is set). With a path ranker (:attr:`PlanConfig.ranker`,
:class:`runtime.path_ranker.PathRanker`) it plans only the proposals a network rates best.

It is a *rate policy* with the learned policy's contract (observations ``(k, OBS_DIM)`` of
:func:`plant.observation.build_observation` in, joint rates ``(k, 7)`` rad/s out), stateful per run
(:class:`PerRun`); :class:`runtime.policy.BaselinePolicy` dresses it as a :class:`runtime.PolicyLike`,
so the runtime's estimator and safety filter run around it as around the ONNX policy: in
:mod:`validation`'s closed loops and in the service's ``dls-plan`` sessions. :func:`roll_out` is also
what ``dls-lookahead`` (:mod:`validation.baselines`) looks ahead with.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from plant.batch import EnvConfig, ManipulatorBatch
from plant.controllers import DLSConfig, LimitsConfig, dls_limits_rates, dls_rates
from plant.dynamics import PlantState, kinematics
from plant.dynamics import step as plant_step
from plant.kinematics import TurnTracker
from plant.observation import ObservationParts, unpack_observation
from plant.params import CONTROL_DT, DEFAULT_PARAMS, N_JOINTS, RobotParams
from plant.ranker_format import path_features
from plant.starts import sample as sample_starts
from runtime.model_file import sha256_of
from runtime.path_ranker import PathRanker


@dataclass(frozen=True)
class Rollouts:
    """What :func:`roll_out` found of each candidate."""

    score: np.ndarray
    """The steps to the success criterion, ``inf`` if the candidate collides first, else ``horizon_steps +
    1 + 100 (d_et / distance + a_et / angle)`` at the horizon (the criterion's 5 cm and 1°): lower is
    better, and below ``horizon_steps + 1`` only for a success."""
    base_turn: np.ndarray
    """How far the base has turned from its attitude at the start of the roll-out (rad) where the
    candidate ends: at its success, its collision or the horizon."""
    peak_turn: np.ndarray
    """The farthest the base has turned from that attitude on the way there (rad, ``>= base_turn``)."""

    def reshape(self, *shape: int) -> Rollouts:
        return Rollouts(self.score.reshape(shape), self.base_turn.reshape(shape), self.peak_turn.reshape(shape))


def roll_out(state: PlantState, target_position: np.ndarray, target_direction: np.ndarray, copies: int,
             rates: Callable[[PlantState, np.ndarray, np.ndarray, int, np.ndarray], np.ndarray], env_config: EnvConfig,
             horizon_steps: int, params: RobotParams = DEFAULT_PARAMS, *, first_success: bool = False,
             max_turn: float | None = None) -> Rollouts:
    """Roll ``copies`` candidates out from each of ``n`` states: :class:`Rollouts` of ``(n * copies,)``.

    Row ``i * copies + c`` is state ``i``'s candidate ``c``, run on the plant model
    (:class:`plant.batch.ManipulatorBatch`, zero momentum) under ``rates(state, target_position,
    target_direction, h, rows)`` at step ``h`` for ``horizon_steps`` steps, where ``rows`` ``(k,)`` are
    the candidates the ``k`` rows of ``state`` are (those still going: a candidate that has ended is no
    longer stepped; what it found is the same as if it were).

    ``first_success``: a state's candidates stop at the first step at which one of them succeeds (with a
    peak turn of at most ``max_turn`` rad, where given); those still going are then scored as at the
    horizon, by where they stand (above ``horizon_steps``: not a success). The soonest success (within
    ``max_turn``) and its score are those of the full roll-out; the rest is cut short.
    """
    n = state.joint_angles.shape[0]
    sim = ManipulatorBatch(n * copies, env_config, params)
    rep = np.repeat(np.arange(n), copies)
    sim.load_state_dict({
        "base_position": state.base_position[rep], "base_quaternion_wxyz": state.base_quaternion_wxyz[rep],
        "joint_angles": state.joint_angles[rep], "last_action": np.zeros((n * copies, N_JOINTS)),
        "steps": np.zeros(n * copies, np.int64), "target_position": target_position[rep],
        "target_direction": target_direction[rep], "collided": np.zeros(n * copies, bool), "collision_episodes": 0,
        "rng": sim.rng.bit_generator.state})
    score = np.full(n * copies, np.inf)
    turn = TurnTracker(state.base_quaternion_wxyz[rep])  # updated while a candidate goes: to where it ends
    live = np.arange(n * copies)  # the candidate each row of the simulation is; all of them go on
    ok = env_config.success

    def at_horizon(rows: np.ndarray) -> np.ndarray:  # the score of rows of the simulation that have not succeeded
        der = sim.derived
        return horizon_steps + 1 + 100.0 * (der["d_et"][rows] / ok.distance + der["a_et"][rows] / ok.angle)

    for h in range(horizon_steps):
        _, _, _, _, info = sim.step(rates(sim.state, sim.target_position, sim.target_direction, h, live))
        turn.update(live, sim.state.base_quaternion_wxyz)
        reached = info["is_success"]
        score[live[reached]] = h + 1
        ends = reached | info["self_collision"]
        if first_success and reached.any():
            won = reached if max_turn is None else reached & (turn.peak_of(live) <= max_turn)
            cut = ~ends & np.isin(rep[live], rep[live[won]])
            score[live[cut]] = at_horizon(np.flatnonzero(cut))
            ends |= cut
        if ends.all():
            live = live[:0]
            break
        if ends.any():
            going = np.flatnonzero(~ends)
            sim.keep(going)
            live = live[going]
    score[live] = at_horizon(np.arange(live.size))
    return Rollouts(score, turn.net, turn.peak)


def rollout_scores(state: PlantState, target_position: np.ndarray, target_direction: np.ndarray, copies: int,
                   rates: Callable[[PlantState, np.ndarray, np.ndarray, int, np.ndarray], np.ndarray],
                   env_config: EnvConfig, horizon_steps: int, params: RobotParams = DEFAULT_PARAMS, *,
                   first_success: bool = False) -> np.ndarray:
    """The scores ``(n * copies,)`` of :func:`roll_out` (:attr:`Rollouts.score`)."""
    return roll_out(state, target_position, target_direction, copies, rates, env_config, horizon_steps,
                    params, first_success=first_success).score


class PerRun:
    """What a baseline that keeps a state per run needs to know which run each row is.

    :meth:`follow` names the runs of the next call's rows (the validation harness does, as finished
    runs drop out of its batch); without it the rows are the runs, and a call with another number
    of rows starts over (a new batch).
    """

    _runs: np.ndarray | None = None

    def follow(self, runs: np.ndarray) -> None:
        """The next call's rows are these runs (indices into the batch of the first call)."""
        self._runs = np.asarray(runs, dtype=np.int64).reshape(-1)

    def _held(self) -> int:
        """How many runs the state is held for."""
        raise NotImplementedError

    def _start(self, runs: int) -> None:
        """A new batch of ``runs`` runs."""
        raise NotImplementedError

    def _rows_runs(self, n: int) -> np.ndarray:
        """The runs ``(n,)`` of this call's ``n`` rows (starting a new batch where they call for one)."""
        runs, self._runs = self._runs, None
        if runs is None:
            runs = np.arange(n)
            if self._held() != n:
                self._start(n)
        elif runs.shape != (n,):
            raise ValueError(f"follow: {runs.size} runs named for {n} observation rows")
        elif self._held() == 0 or runs.max() >= self._held():
            self._start(int(runs.max()) + 1)
        return runs


def still_going(blocks: dict[str, np.ndarray], env_config: EnvConfig) -> np.ndarray:
    """Rows ``(n,)`` neither within the success criterion nor in contact, as the observation carries them."""
    return ~(env_config.success.met(blocks["d_et"][:, 0], blocks["a_et"][:, 0])
             | (blocks["d_min"][:, 0] <= env_config.reward_params.d_collision))




PLAN_OBJECTIVES = ("time", "base-turn")
"""What ``dls-plan`` chooses among the candidates that succeed (:attr:`PlanConfig.objective`)."""

PLAN_HORIZON_STEPS = 3000
"""Steps ``dls-plan`` rolls each plan out for (90 s at the paper's 30 ms: a path of up to 2π rad at
0.15 rad/s takes 42 s, and ``dls-limits`` finishes most reachable targets within 45 s of its end)."""


@dataclass(frozen=True)
class PlanSummary:
    """One run's plan (:meth:`DlsPlan.summary`)."""

    path_s: float
    """How long the planned joint path takes at the rate limit, s (0: ``dls-limits`` from the start)."""
    detour: bool
    """The path goes through a via point first."""
    predicted_success_s: float | None
    """When the roll-out of the followed candidate on the plant model met the success criterion, s from
    the start (``None``: no candidate did within the horizon; the run follows the one that ended closest)."""
    planned: bool
    """Candidates were rolled out (``False``: the run started at the target or in contact, or the planner
    has no plans to make, and follows ``dls-limits``)."""


@dataclass(frozen=True)
class RunPlan:
    """One run's chosen path as :class:`DlsPlan` follows it (:meth:`DlsPlan.run_plan`, :meth:`DlsPlan.adopt`)."""

    origin: np.ndarray
    """The run's start configuration ``(7,)``, rad."""
    via: np.ndarray
    """Its via point ``(7,)`` (``origin``: a straight path)."""
    goal: np.ndarray
    """The end of its path ``(7,)`` (``origin``: ``dls-limits`` from the start)."""
    score: float
    """The chosen candidate's :attr:`Rollouts.score` (``nan``: none rolled out)."""


def run_stream(seed: int, start: PlantState, target_position: np.ndarray,
               target_direction: np.ndarray) -> np.random.Generator:
    """The random stream one run's path proposals are drawn from: seeded by ``seed`` and the run's start
    ``start`` (one state: base position and attitude, joint angles) and target ``(3,)``, ``(3,)``, each
    rounded to 1e-9 of its unit, so that a run draws the same proposals wherever it is planned."""
    key = np.concatenate([np.ravel(x) for x in (start.base_position, start.base_quaternion_wxyz,
                                                 start.joint_angles, target_position, target_direction)])
    digest = hashlib.blake2b((np.round(np.asarray(key, float), 9) + 0.0).tobytes(), digest_size=16).digest()
    return np.random.default_rng([int(seed), *np.frombuffer(digest, dtype=np.uint32).tolist()])


@dataclass(frozen=True)
class PlanConfig:
    """Settings of ``dls-plan`` (:class:`DlsPlan`)."""

    seeds: int = 6
    """Plans per run besides ``dls-limits`` itself: each one's inverse kinematics starts from a random
    collision-free configuration (the start set ``random`` of :mod:`plant.starts`)."""
    iterations: int = 40
    """Damped-least-squares iterations of each plan's end configuration."""
    ik_step: float = 0.3
    """Largest change of a joint in one iteration, rad."""
    substep: float = 0.05
    """Largest change of a joint in one step of a path's simulation while planning, rad."""
    horizon_steps: int = PLAN_HORIZON_STEPS
    """Control steps each candidate is rolled out for, path included."""
    via_seeds: int = 0
    """Plans per run, besides those, whose path goes straight to a via point first and from there
    straight to an end found as theirs are (the base's motion along both segments included). Under
    zero momentum the base's turn depends on the path, so a detour turns it otherwise than the straight
    path does and can keep in reach a target that the straight path's turn takes out of it."""
    via_spread: float = 3.0
    """A via point moves each joint from the start by a uniform draw within ± this, rad (then kept
    inside the joint range, as the ends are). Set on 500 pairs of a design seed (50021) with 12 via
    plans: 0.5 / 1 / 2 / 3 / 5 rad gave 79.8 / 83.4 / 89.6 / 90.8 / 87.2 % behind the runtime (no via
    plans: 76.6 %)."""
    seed: int = 0
    """Seed of the random streams the seed configurations and via points are drawn from: each run draws
    its own from a stream seeded by this and the run's start state and target (:func:`run_stream`), so a
    run's plan is the same however it is planned, alone or in a batch of any runs, in a campaign, in a
    service session or in a planning worker."""
    objective: str = "time"
    """Which candidate a run follows: ``time``, the one that succeeds soonest; ``base-turn``, among those
    that succeed the one whose base has turned least at its success. Where none
    succeeds, both follow the one that ends closest to the target (:attr:`Rollouts.score`)."""
    max_base_turn: float | None = None
    """A bound on how far a followed plan may turn the base on its way to the target (rad, the farthest
    from its start attitude, :attr:`Rollouts.peak_turn`; ``None``: no bound). The objective chooses among
    the candidates that succeed within it; where none does but some succeed, the run follows the success
    whose base turns least on the way (the bound is then exceeded, by as little as the candidates
    allow); where none succeeds, the closest, as without a bound."""

    ranker: str | None = None
    """A path-ranker file (:class:`runtime.path_ranker.PathRanker`; ``None``: none): with one, each run draws
    :attr:`proposals` times as many random proposals of each kind, and the ranker keeps the ``seeds``
    straight ones and the ``via_seeds`` detours it rates best (by its objective,
    :attr:`runtime.path_ranker.PathRanker.objective`: likeliest to reach the target, or soonest); only those are
    planned and rolled out. The roll-outs choose among them as without it."""
    proposals: int = 8
    """With a ranker: how many times ``seeds + via_seeds`` proposals it ranks per run."""

    def to_record(self) -> dict[str, Any]:
        """What a report records of these settings: ``{"plan": the fields}``, and with a path ranker
        ``"plan_ranker_sha256"``, which ranker chose the plans whatever its path becomes."""
        out: dict[str, Any] = {"plan": asdict(self)}
        if self.ranker is not None:
            out["plan_ranker_sha256"] = sha256_of(Path(self.ranker))
        return out

    def __post_init__(self) -> None:
        rules = {"seeds": (self.seeds >= 0, ">= 0"), "via_seeds": (self.via_seeds >= 0, ">= 0"),
                 "seed": (self.seed >= 0, ">= 0"),
                 "proposals": (self.proposals >= 1, ">= 1"),
                 "via_spread": (self.via_spread > 0, "> 0"), "iterations": (self.iterations >= 1, ">= 1"),
                 "ik_step": (self.ik_step > 0, "> 0"), "substep": (self.substep > 0, "> 0"),
                 "horizon_steps": (self.horizon_steps >= 1, ">= 1"),
                 "objective": (self.objective in PLAN_OBJECTIVES, f"one of {PLAN_OBJECTIVES}"),
                 "max_base_turn": (self.max_base_turn is None or 0 < self.max_base_turn <= np.pi,
                                   "None or in (0, pi] rad")}
        bad = [f"{name} = {getattr(self, name)!r} (must be {rule})" for name, (ok, rule) in rules.items() if not ok]
        if bad:
            raise ValueError(f"PlanConfig: {'; '.join(bad)}")


class DlsPlan(PerRun):
    """``dls-limits`` after a joint path planned with the base's motion (``dls-plan``).

    At a run's first call (its start) it plans: for each of ``config.seeds`` random collision-free
    seed configurations, the end ``q₁`` of a straight joint path from the start ``q₀`` is found by
    iterating ``q₁ ← q₁ + DLS(e)``, ``e`` the task error (tip position and pointing) at the end of the
    path as the plant model ends it (:func:`plant.dynamics.step` along the path: under zero momentum the
    base's motion depends on the path, not on its speed), so the plan accounts for how far the path
    turns and moves the base. Each plan — move along the straight path at the rate limit, then
    ``dls-limits`` — and ``dls-limits`` from the start are rolled out on the plant model for
    ``config.horizon_steps`` steps (:func:`roll_out`); the run follows the best by ``config.objective``
    among those that succeed within ``config.max_base_turn`` (:meth:`choose`; ties: ``dls-limits`` itself); with
    the ``time`` objective a run's roll-outs stop at its first such success, which no later one can
    beat (``first_success`` of :func:`roll_out`). Along the path the command tracks it in joint space (the rate that brings
    the measured angles to the path's next point, clipped to the limit), so on the noise-free plant it
    is the path the rollout ran. A run that meets the success criterion on its path leaves it for
    ``dls-limits`` there (the rollout ended at success: the rest of the path is unchecked), which
    converges onto the target. With ``seeds = 0`` (and no via points) it is ``dls-limits``, command for
    command. ``config.via_seeds`` plans more go through a via point near the start first (a path of
    two straight segments, :attr:`PlanConfig.via_seeds`), rolled out and chosen among with the rest.
    With a path ranker (:attr:`PlanConfig.ranker`, :class:`runtime.path_ranker.PathRanker`) the seeds and via
    points planned are those a network rates best among :attr:`PlanConfig.proposals` times as many
    random ones; the roll-outs still choose.

    It plans once, from the start: what ``dls-lookahead`` chooses every 2 s among gains, this chooses
    once among paths. Which run a row is: :class:`PerRun`.
    """

    name = "dls-plan"

    def __init__(self, config: PlanConfig = PlanConfig(), limits: LimitsConfig = LimitsConfig(),
                 dt: float = CONTROL_DT, params: RobotParams = DEFAULT_PARAMS, ranker: PathRanker | None = None) -> None:
        self.config = config
        self.limits = limits
        self.params = params
        self.dt = float(dt)
        self.env_config = EnvConfig(dt=self.dt, qdot_max=limits.dls.qdot_max, max_steps=config.horizon_steps + 1)
        self.ranker = ranker if ranker is not None or config.ranker is None else PathRanker(config.ranker)
        """The path ranker (``ranker``, one several planners may share, else :attr:`PlanConfig.ranker`'s file)."""
        self._start(0)

    def _held(self) -> int:
        return self.planned.size

    def _start(self, runs: int) -> None:
        self.origin = np.zeros((runs, N_JOINTS))
        """Each run's start configuration ``(runs, 7)``, rad."""
        self.via = np.zeros((runs, N_JOINTS))
        """Each run's via point ``(runs, 7)`` (used only where ``via_steps > 0``)."""
        self.goal = np.zeros((runs, N_JOINTS))
        """The end of each run's path ``(runs, 7)`` (its start where it follows ``dls-limits`` at once)."""
        self.via_steps = np.zeros(runs, dtype=np.int64)
        """Control steps of each run's path to its via point (0: a straight path)."""
        self.path_steps = np.zeros(runs, dtype=np.int64)
        """Control steps of each run's whole path (0: none)."""
        self.calls = np.zeros(runs, dtype=np.int64)
        """Calls each run has had since its plan."""
        self.planned = np.zeros(runs, dtype=bool)
        self.score = np.full(runs, np.nan)
        """The chosen candidate's score (:func:`rollout_scores`; ``nan`` where none was rolled out)."""

    def path_end(self, start: PlantState, goal: np.ndarray) -> PlantState:
        """The state at the end of the straight joint path from ``start`` to ``goal`` ``(n, 7)``, each row
        simulated in its own number of equal steps, the fewest of at most ``config.substep`` rad (so a row's
        end does not depend on the other rows of the batch)."""
        dq = goal - start.joint_angles
        steps = np.maximum(1, np.ceil(np.abs(dq).max(axis=-1, initial=0.0) / self.config.substep)).astype(np.int64)
        rates = dq / steps[:, None]
        end = [f.copy() for f in (start.base_position, start.base_quaternion_wxyz, start.joint_angles)]
        moving = np.arange(dq.shape[0])
        state, arm = start, None
        for done_steps in range(int(steps.max(initial=0))):
            keep = steps[moving] > done_steps
            if not keep.all():  # rows at the end of their path leave the simulation
                self._store(end, moving[~keep], state.take(np.flatnonzero(~keep)))
                rows, moving = np.flatnonzero(keep), moving[keep]
                state, arm = state.take(rows), None if arm is None else arm.take(rows)
            state, arm = plant_step(state, rates[moving], 1.0, self.params, arm)
        self._store(end, moving, state)
        return PlantState(*end)

    @staticmethod
    def _store(fields: list[np.ndarray], rows: np.ndarray, state: PlantState) -> None:
        """Write ``state`` ``(k, ·)`` into rows ``rows`` of the state's ``fields`` (base position, attitude, joints)."""
        for f, g in zip(fields, (state.base_position, state.base_quaternion_wxyz, state.joint_angles), strict=True):
            f[rows] = g

    def draw_paths(self, state: PlantState, target_position: np.ndarray, target_direction: np.ndarray,
                   rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Path proposals for each state, as :meth:`plan_paths` takes them: via points and the seed
        configurations of the ends' inverse kinematics, both ``(n, K, 7)`` with ``K = config.seeds +
        config.via_seeds``; the first ``config.seeds`` are straight (via point = start), the rest detours.
        Without a ranker (:attr:`PlanConfig.ranker`) they are random (:meth:`_draw`); with one,
        :attr:`PlanConfig.proposals` times as many of each kind are drawn and the ranker keeps the best
        ``config.seeds`` straight ones and ``config.via_seeds`` detours of each state, in the order they
        were drawn (so with ``proposals = 1`` it keeps what the planner without it draws). Each state's
        are drawn from its own stream (:func:`run_stream`), or, given ``rng``, all from that one in turn
        (how ``ffsm ranker-data`` draws a chunk's: :func:`validation.plan_ranker.label_proposals`)."""
        cfg = self.config
        if self.ranker is None:
            return self._draw(state, target_position, target_direction, cfg.seeds, cfg.via_seeds, rng)
        m = cfg.proposals
        via, seeds = self._draw(state, target_position, target_direction, m * cfg.seeds, m * cfg.via_seeds, rng)
        logit = self.ranker(path_features(state, target_position, target_direction, via, seeds))
        straight = np.argsort(-logit[:, :m * cfg.seeds], axis=1, kind="stable")[:, :cfg.seeds]
        detours = m * cfg.seeds + np.argsort(-logit[:, m * cfg.seeds:], axis=1, kind="stable")[:, :cfg.via_seeds]
        keep = np.sort(np.concatenate((straight, detours), axis=1), axis=1)  # in the order they were drawn
        return (np.take_along_axis(via, keep[..., None], axis=1), np.take_along_axis(seeds, keep[..., None], axis=1))

    def _draw(self, state: PlantState, target_position: np.ndarray, target_direction: np.ndarray, straight: int,
              detours: int, rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Random proposals ``(n, straight + detours, 7)`` of each state (:meth:`draw_paths`' layout): the
        seeds random collision-free configurations (the start set ``random`` of :mod:`plant.starts`), the
        via points the start moved by :attr:`PlanConfig.via_spread` at most (kept inside the joint range);
        each state's from its own :func:`run_stream`, or all from ``rng`` where given."""
        n, K = state.joint_angles.shape[0], straight + detours
        if rng is None:
            via, seeds = np.zeros((n, K, N_JOINTS)), np.zeros((n, K, N_JOINTS))
            for i in range(n):
                one, tp, td = state.take(np.array([i])), target_position[i], target_direction[i]
                v, e = self._draw(one, tp[None], td[None], straight, detours, run_stream(self.config.seed, one, tp, td))
                via[i], seeds[i] = v[0], e[0]
            return via, seeds
        lower, upper = self.params.joint_limits
        margin = self.limits.joint_margin
        seeds = sample_starts("random", n * K, rng, self.params).reshape(n, K, N_JOINTS)
        via = np.repeat(state.joint_angles[:, None, :], K, axis=1)
        if detours:
            spread = self.config.via_spread
            via[:, straight:] = np.clip(via[:, straight:] + rng.uniform(-spread, spread, (n, detours, N_JOINTS)),
                                        lower + margin, upper - margin)
        return via, seeds

    def plan_paths(self, state: PlantState, target_position: np.ndarray, target_direction: np.ndarray,
                   proposals: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Each state's planned paths: via points and ends, both ``(n, K, 7)``, from ``proposals`` (via
        points and seed configurations ``(n, K, 7)``; ``None``: :meth:`draw_paths`). A path whose via
        point is its start is straight; each end is found from its seed by ``config.iterations``
        damped-least-squares steps on the task error at the end of the path, as the plant model ends it."""
        via, seeds = self.draw_paths(state, target_position, target_direction) if proposals is None else proposals
        n, K = via.shape[0], via.shape[1]
        lower, upper = self.params.joint_limits
        margin = self.limits.joint_margin
        rep = np.repeat(np.arange(n), K)
        start, tp, td = state.take(rep), target_position[rep], target_direction[rep]
        goal = seeds.reshape(n * K, N_JOINTS)
        detour = np.flatnonzero(np.any(via.reshape(n * K, N_JOINTS) != start.joint_angles, axis=1))
        if detour.size:
            at_via = self.path_end(start.take(detour), via.reshape(n * K, N_JOINTS)[detour])
            fields = [f.copy() for f in (start.base_position, start.base_quaternion_wxyz, start.joint_angles)]
            self._store(fields, detour, at_via)
            start = PlantState(*fields)  # the via paths' second segment starts where their first ends
        step_limit = DLSConfig(qdot_max=self.config.ik_step)
        for _ in range(self.config.iterations):
            end = self.path_end(start, goal)
            goal = np.clip(goal + dls_rates(kinematics(end, self.params), tp, td, step_limit),
                           lower + margin, upper - margin)
        return via, goal.reshape(n, K, N_JOINTS)

    def plan_ends(self, state: PlantState, target_position: np.ndarray, target_direction: np.ndarray) -> np.ndarray:
        """Each state's path ends ``(n, K, 7)`` of :meth:`plan_paths`."""
        return self.plan_paths(state, target_position, target_direction)[1]

    def _steps_of(self, origin: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Control steps of the straight path ``origin → goal`` at the rate limit."""
        step = self.limits.dls.qdot_max * self.dt
        return np.ceil(np.abs(goal - origin).max(axis=-1) / step - 1e-9).astype(np.int64)

    @staticmethod
    def _segment(origin: np.ndarray, via: np.ndarray, goal: np.ndarray, via_steps: np.ndarray,
                 path_steps: np.ndarray, calls: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The straight segment each row is on at ``calls`` of its path ``origin → via → goal``: its
        start, its end, its steps and the calls made on it (where the path is over, no steps: ``dls-limits``)."""
        first = calls < via_steps
        second_start = np.where((via_steps > 0)[:, None], via, origin)
        start = np.where(first[:, None], origin, second_start)
        end = np.where(first[:, None], via, goal)
        steps = np.where(first, via_steps, path_steps - via_steps)
        done = calls >= path_steps
        return start, end, np.where(done, 0, steps), np.where(done, 0, np.where(first, calls, calls - via_steps))

    def _rates(self, state: PlantState, target_position: np.ndarray, target_direction: np.ndarray,
               origin: np.ndarray, goal: np.ndarray, path_steps: np.ndarray, calls: np.ndarray) -> np.ndarray:
        q = state.joint_angles
        out = np.zeros_like(q)
        on = np.flatnonzero(calls < path_steps)
        if on.size:  # along the path: the rate to its next point
            frac = (calls[on] + 1) / path_steps[on]
            ref = origin[on] + (goal[on] - origin[on]) * frac[:, None]
            qdot_max = self.limits.dls.qdot_max
            out[on] = np.clip((ref - q[on]) / self.dt, -qdot_max, qdot_max)
        off = np.flatnonzero(calls >= path_steps)
        if off.size:
            sub = state.take(off)
            out[off] = dls_limits_rates(kinematics(sub, self.params), sub.joint_angles, target_position[off],
                                        target_direction[off], self.limits, self.params)
        return out

    @staticmethod
    def _candidates(state: PlantState, ends: np.ndarray) -> np.ndarray:
        """The path ends ``(n, 1 + K, 7)`` of the candidates: each state itself (``dls-limits`` at once), then ``ends``."""
        return np.concatenate((state.joint_angles[:, None, :], ends), axis=1)

    def outcomes(self, state: PlantState, target_position: np.ndarray, target_direction: np.ndarray,
                 ends: np.ndarray, vias: np.ndarray | None = None, first_success: bool = False) -> Rollouts:
        """:class:`Rollouts` ``(n, 1 + K)`` of ``dls-limits`` from these states and of the paths to ``ends``
        ``(n, K, 7)`` through ``vias`` ``(n, K, 7)`` (``None``: straight paths) (:func:`roll_out`;
        ``first_success``: cut short at each state's soonest success within ``config.max_base_turn``, all
        that :meth:`choose` needs with the ``time`` objective)."""
        n, K = ends.shape[0], ends.shape[1]
        origin = np.repeat(state.joint_angles, K + 1, axis=0)
        goal = self._candidates(state, ends).reshape(n * (K + 1), N_JOINTS)
        via = origin if vias is None else self._candidates(state, vias).reshape(n * (K + 1), N_JOINTS)
        via_steps = self._steps_of(origin, via)
        path_steps = via_steps + self._steps_of(via, goal)
        return roll_out(
            state, target_position, target_direction, K + 1,
            lambda s, tp, td, h, rows: self._rates(s, tp, td, *self._segment(
                origin[rows], via[rows], goal[rows], via_steps[rows], path_steps[rows], np.full(rows.size, h))),
            self.env_config, self.config.horizon_steps, self.params, first_success=first_success,
            max_turn=self.config.max_base_turn).reshape(n, K + 1)

    def choose(self, found: Rollouts) -> np.ndarray:
        """The candidate ``(n,)`` each run follows, by ``config.objective`` within ``config.max_base_turn``, of
        :class:`Rollouts` ``(n, 1 + K)`` (ties: the first, ``dls-limits`` itself)."""
        cfg = self.config
        succeeds = found.score <= cfg.horizon_steps
        within = succeeds if cfg.max_base_turn is None else succeeds & (found.peak_turn <= cfg.max_base_turn)
        key = found.score if cfg.objective == "time" else found.base_turn
        best = np.argmin(np.where(within, key, np.inf), axis=1)
        least = np.argmin(np.where(succeeds, found.peak_turn, np.inf), axis=1)  # only where none is within
        closest = np.argmin(found.score, axis=1)
        return np.where(within.any(axis=1), best, np.where(succeeds.any(axis=1), least, closest))

    def plan(self, state: PlantState, target_position: np.ndarray, target_direction: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The chosen path of each state — its via point and its end ``(n, 7)`` (both its start:
        ``dls-limits`` at once) — and the chosen candidate's score ``(n,)`` (:attr:`Rollouts.score`;
        ``nan`` without plans)."""
        n = state.joint_angles.shape[0]
        if self.config.seeds + self.config.via_seeds == 0 or n == 0:
            return state.joint_angles.copy(), state.joint_angles.copy(), np.full(n, np.nan)
        vias, ends = self.plan_paths(state, target_position, target_direction)
        found = self.outcomes(state, target_position, target_direction, ends, vias,
                              first_success=self.config.objective == "time")
        choice = (np.arange(n), self.choose(found))
        return self._candidates(state, vias)[choice], self._candidates(state, ends)[choice], found.score[choice]

    def _plan_new(self, parts: ObservationParts, runs: np.ndarray, going: np.ndarray) -> None:
        """Plan the runs ``runs`` of the rows of ``parts`` (:func:`plant.observation.unpack_observation`)
        that have no plan yet; a run at the target or in contact (not ``going``) follows ``dls-limits``."""
        new = np.flatnonzero(~self.planned[runs])
        if new.size:
            start = parts.state.joint_angles[new]
            via, goal, score = start.copy(), start.copy(), np.full(new.size, np.nan)
            on = np.flatnonzero(going[new])
            if on.size:
                rows = new[on]
                via[on], goal[on], score[on] = self.plan(parts.state.take(rows), parts.target_position[rows],
                                                         parts.target_direction[rows])
            self._follow(runs[new], start, via, goal, score)

    def _follow(self, runs: np.ndarray, origin: np.ndarray, via: np.ndarray, goal: np.ndarray,
                score: np.ndarray) -> None:
        """From their next call on, runs ``runs`` follow the paths ``origin → via → goal`` ``(k, 7)`` (chosen
        with ``score`` ``(k,)``, :attr:`Rollouts.score`; ``nan``: none rolled out)."""
        self.origin[runs], self.via[runs], self.goal[runs], self.score[runs] = origin, via, goal, score
        self.calls[runs] = 0
        self.via_steps[runs] = self._steps_of(origin, via)
        self.path_steps[runs] = self.via_steps[runs] + self._steps_of(via, goal)
        self.planned[runs] = True

    def run_plan(self, run: int) -> RunPlan:
        """Run ``run``'s plan as :meth:`adopt` takes it (a planning made elsewhere, in a worker process,
        handed to the planner that flies the run)."""
        if not (0 <= run < self.planned.size and self.planned[run]):
            raise ValueError(f"run_plan: run {run} has no plan yet")
        return RunPlan(self.origin[run].copy(), self.via[run].copy(), self.goal[run].copy(), float(self.score[run]))

    def adopt(self, plan: RunPlan) -> PlanSummary:
        """Fly ``plan`` (:meth:`run_plan` of a planner with these settings) as this planner's one run, as if it
        had planned it at its first call; the plan's summary."""
        self._start(1)
        self._follow(np.zeros(1, np.int64), plan.origin[None], plan.via[None], plan.goal[None], np.array([plan.score]))
        return self.summary(0)

    def prepare(self, obs: np.ndarray) -> list[PlanSummary]:
        """Plan now, from observations ``(n, OBS_DIM)``, the runs of these rows that have no plan yet, as
        their first call would plan them, without counting a call (the service plans a ``dls-plan``
        session when it creates it, off its event loop, so that its steps only follow the plan); the
        summary of each row's plan."""
        parts = unpack_observation(obs)
        runs = self._rows_runs(parts.state.joint_angles.shape[0])
        self._plan_new(parts, runs, still_going(parts.blocks, self.env_config))
        return [self.summary(int(r)) for r in runs]

    def summary(self, run: int) -> PlanSummary:
        """What run ``run``'s plan is and what its roll-out on the plant model predicted."""
        score = float(self.score[run])
        success = np.isfinite(score) and score <= self.config.horizon_steps
        return PlanSummary(path_s=float(self.path_steps[run]) * self.dt, detour=bool(self.via_steps[run] > 0),
                           predicted_success_s=score * self.dt if success else None,
                           planned=bool(np.isfinite(score)))

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        parts = unpack_observation(obs)
        runs = self._rows_runs(parts.state.joint_angles.shape[0])
        going = still_going(parts.blocks, self.env_config)
        self._plan_new(parts, runs, going)
        # At the target the path is left for dls-limits, which converges there and holds the barrier; the
        # path was rolled out only as far as the target (the rollouts end at success).
        arrived = runs[~going]
        self.path_steps[arrived] = np.minimum(self.path_steps[arrived], self.calls[arrived])
        out = self._rates(parts.state, parts.target_position, parts.target_direction,
                          *self._segment(self.origin[runs], self.via[runs], self.goal[runs], self.via_steps[runs],
                                         self.path_steps[runs], self.calls[runs]))
        self.calls[runs] += 1
        return out


