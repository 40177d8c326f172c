"""Deterministic evaluation of a policy on the env (batched: every start in one call)."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace

import numpy as np

from plant.batch import EnvConfig, ManipulatorBatch, full_joint_angles, sample_pairs, sample_starts
from plant.domain import ReachDomain, TargetSample, success_by_depth, success_by_domain_size
from plant.kinematics import TurnTracker
from plant.params import PAPER_STARTS

PolicyFn = Callable[[np.ndarray], np.ndarray]
"""float32 observations ``(N, OBS_DIM)`` (:data:`plant.observation.OBS_DIM`, the layout of
:func:`plant.observation.build_observation`) → joint rates ``(N, 7)`` rad/s."""


@dataclass(frozen=True)
class EvalResult:
    """The outcome of :func:`run_episodes`: one deterministic episode per start."""

    episodes: int
    """Number of episodes (= starts)."""
    success_rate: float
    """Fraction that reached the success criterion before colliding or timing out."""
    collision_rate: float
    """Fraction that ended in self-collision without success."""
    timeout_rate: float
    """Fraction that did neither within the step cap."""
    median_time_to_success_s: float | None
    """Median simulated time to success over the successful episodes, s (``None``: none succeeded)."""
    mean_final_d_et: float
    """Mean tip-to-target distance at the end of each episode, m."""
    median_base_attitude_change_deg: float
    """Median over the episodes of how far the base turned from its start attitude by the episode's end, deg."""
    max_peak_base_attitude_change_deg: float
    """The farthest any episode's base turned from its start attitude on the way, deg."""
    records: list[dict]
    """One dict per episode: start, success, self_collision, steps, time_s, final_d_et,
    final_a_et_deg, min_link_distance, base_attitude_change_deg (start to end),
    peak_base_attitude_change_deg (the farthest on the way)."""
    wall_s: float
    """Wall time of the whole batched rollout, s (machine-dependent)."""

    def summary(self) -> dict:
        """The rates and means, without the per-episode records and the wall time."""
        d = asdict(self)
        del d["records"], d["wall_s"]
        return d


def held_out_starts(n: int, seed: int, env_cfg: EnvConfig = EnvConfig()) -> np.ndarray:
    """``n`` random collision-free starts from a seed that training never uses."""
    return sample_starts(n, np.random.default_rng(seed), env_cfg)


def held_out_pairs(n: int, seed: int, domain: ReachDomain, env_cfg: EnvConfig = EnvConfig()) -> tuple[np.ndarray,
                                                                                                     TargetSample]:
    """``n`` (start, target) pairs from a seed that training never uses (:func:`plant.batch.sample_pairs`:
    the starts are :func:`held_out_starts` of the same seed, the targets lie in ``domain``)."""
    return sample_pairs(n, seed, domain, env_cfg)


def _outcomes(records: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(target_depth, success, self_collision)`` ``(N,)`` of records that carry ``target_depth``."""
    return (np.array([r["target_depth"] for r in records], float), np.array([r["success"] for r in records]),
            np.array([r["self_collision"] for r in records]))


def by_depth(records: list[dict]) -> list[dict]:
    """:func:`plant.domain.success_by_depth` of records that carry ``target_depth``."""
    return success_by_depth(*_outcomes(records))


def by_domain_size(records: list[dict], max_shares: Sequence[float]) -> list[dict]:
    """:func:`plant.domain.success_by_domain_size` of records that carry ``target_depth``."""
    return success_by_domain_size(*_outcomes(records), max_shares)


@dataclass
class _Rollout:
    """The per-episode outcome of a batched rollout so far, ``(N,)`` arrays (episode i ends at its
    first success, self-collision or truncation; later steps leave its entries alone)."""

    starts: np.ndarray
    done: np.ndarray
    success: np.ndarray
    collision: np.ndarray
    steps: np.ndarray
    final_d: np.ndarray
    final_a: np.ndarray
    min_d: np.ndarray
    turn: TurnTracker
    """How far each base has turned from its start attitude (to the episode's end)."""

    @classmethod
    def begin(cls, starts: np.ndarray, attitude: np.ndarray) -> _Rollout:
        n = len(starts)
        return cls(starts, np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, np.int64),
                   np.zeros(n), np.zeros(n), np.full(n, np.inf), TurnTracker(attitude))

    def record_step(self, info: dict[str, np.ndarray], terminated: np.ndarray, truncated: np.ndarray,
                    attitude: np.ndarray) -> None:
        """One step: ``info`` and the flags of the env's step, ``attitude`` ``(N, 4)`` the bases' after it."""
        live = ~self.done
        self.turn.update_where(live, attitude)
        self.min_d[live] = np.minimum(self.min_d[live], info["d_min"][live])
        self.steps[live] += 1
        self.final_d[live] = info["d_et"][live]
        self.final_a[live] = info["a_et"][live]
        self.success |= live & info["is_success"]
        self.collision |= live & info["self_collision"]  # never with is_success (a step in contact is no success)
        self.done |= terminated | truncated

    def result(self, dt: float, wall_s: float, targets: TargetSample | None = None) -> EvalResult:
        turned, peak = np.rad2deg(self.turn.net), np.rad2deg(self.turn.peak)
        records = [
            {"start": self.starts[i].tolist(), "success": bool(self.success[i]),
             "self_collision": bool(self.collision[i]), "steps": int(self.steps[i]),
             "time_s": float(self.steps[i] * dt), "final_d_et": float(self.final_d[i]),
             "final_a_et_deg": float(np.rad2deg(self.final_a[i])), "min_link_distance": float(self.min_d[i]),
             "base_attitude_change_deg": float(turned[i]), "peak_base_attitude_change_deg": float(peak[i])}
            | ({} if targets is None else {"target_position": targets.position[i].tolist(),
                                           "target_direction": targets.direction[i].tolist(),
                                           "target_depth": float(targets.depth[i])})
            for i in range(len(self.starts))
        ]
        t_succ = self.steps[self.success] * dt
        return EvalResult(
            episodes=len(self.starts),
            success_rate=float(self.success.mean()),
            collision_rate=float(self.collision.mean()),
            timeout_rate=float((~self.success & ~self.collision).mean()),
            median_time_to_success_s=float(np.median(t_succ)) if self.success.any() else None,
            mean_final_d_et=float(self.final_d.mean()),
            median_base_attitude_change_deg=float(np.median(turned)),
            max_peak_base_attitude_change_deg=float(peak.max()),
            records=records,
            wall_s=wall_s,
        )


def run_episodes(policy: PolicyFn, starts: np.ndarray, env_cfg: EnvConfig = EnvConfig(),
                 max_steps: int = 8000, progress: bool = False, targets: TargetSample | None = None,
                 observe: Callable[[int, np.ndarray, np.ndarray], None] | None = None) -> EvalResult:
    """Run one deterministic episode from each start (all together) until each ends.

    An episode ends at success (``env_cfg.success``, the :class:`plant.potential.SuccessCriterion`
    the env reports as ``info["is_success"]``), at self-collision (``d_min ≤ d_collision``) or
    after ``max_steps``. ``targets``: one target per start (its records then carry the target and
    its depth); ``None``: ``env_cfg``'s fixed target. ``observe(step, obs, done)``, if given, sees
    each step's observations ``(N, OBS_DIM)`` before the policy acts on them, with the episodes
    already ended ``(N,)``.
    """
    cfg = replace(env_cfg, max_steps=max_steps, terminate_on_collision=True, target_sampling="fixed")
    starts = full_joint_angles(starts)
    if starts.ndim != 2 or len(starts) == 0:
        raise ValueError(f"starts: expected one or more start configurations (N >= 1, 7), got shape {starts.shape}")
    if targets is not None and len(targets.position) != len(starts):
        raise ValueError(f"targets: expected one per start ({len(starts)}), got {len(targets.position)}")
    env = ManipulatorBatch(len(starts), cfg)
    obs = env.reset(joint_angles=starts, target_position=None if targets is None else targets.position,
                    target_direction=None if targets is None else targets.direction)
    run = _Rollout.begin(starts, env.state.base_quaternion_wxyz)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=max_steps, desc="evaluate", unit="step", leave=False)
    t0 = time.perf_counter()
    for step in range(max_steps):
        if observe is not None:
            observe(step, obs, run.done)
        act = np.asarray(policy(obs.astype(np.float32)), dtype=float)
        obs, _, term, trunc, info = env.step(np.where(run.done[:, None], 0.0, act))
        run.record_step(info, term, trunc, env.state.base_quaternion_wxyz)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(done=f"{run.done.mean():.0%}", success=f"{run.success.mean():.0%}")
        if run.done.all():
            break
    if bar is not None:
        bar.close()
    return run.result(cfg.dt, time.perf_counter() - t0, targets)


def paper_configurations(policy: PolicyFn, env_cfg: EnvConfig = EnvConfig(),
                         max_steps: int = 8000) -> dict[str, dict]:
    """The paper's start configurations (:data:`plant.params.PAPER_STARTS`: Table 3, Section 4.4,
    Fig. 13), one episode each with an 8000-step cap; the records by start name."""
    res = run_episodes(policy, np.array(list(PAPER_STARTS.values())), env_cfg, max_steps)
    return dict(zip(PAPER_STARTS, res.records, strict=True))


@dataclass(frozen=True)
class SettleResult:
    """The outcome of :func:`settle`: how close each episode stays after it first succeeded."""

    episodes: int
    """Number of episodes (= starts)."""
    succeeded: int
    """Episodes that met the success criterion before colliding or the step cap."""
    after_s: float
    """How long each successful episode ran on past its first success, s."""
    median_a_et_deg: float | None
    """Median over the successful episodes of a_et at the end, deg (``None``: none succeeded)."""
    p90_a_et_deg: float | None
    """90th percentile of the same, deg."""
    median_d_et_mm: float | None
    """Median over the successful episodes of d_et at the end, mm."""
    p90_d_et_mm: float | None
    """90th percentile of the same, mm."""
    still_successful: float | None
    """Fraction of the successful episodes that meet the criterion at the end."""
    collided_after_success: int
    """Successful episodes that self-collided while running on."""

    def summary(self) -> dict:
        return asdict(self)


def settle(policy: PolicyFn, starts: np.ndarray, env_cfg: EnvConfig = EnvConfig(), max_steps: int = 8000,
           after_s: float = 60.0) -> SettleResult:
    """Run one deterministic episode from each start; an episode that meets the success criterion
    runs on for ``after_s`` more, and its final ``a_et`` and ``d_et`` say whether the policy
    converges onto the target or stops at the threshold. A self-collision ends an episode."""
    cfg = replace(env_cfg, max_steps=10**9, terminate_on_collision=True, success_hold_steps=0)
    starts = full_joint_angles(starts)
    if starts.ndim != 2 or len(starts) == 0:
        raise ValueError(f"starts: expected one or more start configurations (N >= 1, 7), got shape {starts.shape}")
    extra = int(round(after_s / cfg.dt))
    n = len(starts)
    env = ManipulatorBatch(n, cfg)
    obs = env.reset(joint_angles=starts)
    first = np.full(n, -1, np.int64)
    done = np.zeros(n, bool)
    collided = np.zeros(n, bool)
    final_d, final_a, final_met = np.zeros(n), np.zeros(n), np.zeros(n, bool)
    for step in range(max_steps + extra):
        act = np.asarray(policy(obs.astype(np.float32)), dtype=float)
        obs, _, _, _, info = env.step(np.where(done[:, None], 0.0, act))
        live = ~done
        first = np.where(live & (first < 0) & info["is_success"], step, first)
        collided |= live & info["self_collision"]
        final_d = np.where(live, info["d_et"], final_d)
        final_a = np.where(live, info["a_et"], final_a)
        final_met = np.where(live, info["is_success"], final_met)
        ended = collided | ((first >= 0) & (step >= first + extra)) | ((first < 0) & (step + 1 >= max_steps))
        done |= live & ended
        if done.all():
            break
    ok = first >= 0
    a_deg, d_mm = np.rad2deg(final_a[ok]), 1000.0 * final_d[ok]

    def stat(x: np.ndarray, q: float) -> float | None:
        return float(np.percentile(x, q)) if x.size else None

    return SettleResult(n, int(ok.sum()), after_s, stat(a_deg, 50), stat(a_deg, 90), stat(d_mm, 50), stat(d_mm, 90),
                        float(final_met[ok].mean()) if ok.any() else None, int((collided & ok).sum()))
