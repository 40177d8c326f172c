"""Deterministic evaluation of a policy on the env (batched: every start in one call)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace

import numpy as np

from plant.batch import EnvConfig, ManipulatorBatch, full_joint_angles, sample_starts
from plant.params import PAPER_START_FIG13, PAPER_START_MONTECARLO, PAPER_START_TEST_1, PAPER_START_TEST_2

PolicyFn = Callable[[np.ndarray], np.ndarray]
"""float32 observations ``(N, OBS_DIM)`` (:data:`plant.observation.OBS_DIM`, the layout of
:func:`plant.observation.build_observation`) → joint rates ``(N, 7)`` rad/s."""

PAPER_STARTS = {
    "table3_test1": PAPER_START_TEST_1,
    "table3_test2": PAPER_START_TEST_2,
    "section4.4_montecarlo": PAPER_START_MONTECARLO,
    "fig13": PAPER_START_FIG13,
}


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
    records: list[dict]
    """One dict per episode: start, success, self_collision, steps, time_s, final_d_et,
    final_a_et_deg, min_link_distance."""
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


def run_episodes(policy: PolicyFn, starts: np.ndarray, env_cfg: EnvConfig = EnvConfig(),
                 max_steps: int = 8000, progress: bool = False) -> EvalResult:
    """Run one deterministic episode from each start (all together) until each ends.

    An episode ends at success, at self-collision (``d_min ≤ 0.1 m``) or after ``max_steps``.
    """
    cfg = replace(env_cfg, max_steps=max_steps, terminate_on_collision=True)
    starts = full_joint_angles(starts)
    n = len(starts)
    env = ManipulatorBatch(n, cfg)
    obs = env.reset(joint_angles=starts)
    done = np.zeros(n, bool)
    success = np.zeros(n, bool)
    collision = np.zeros(n, bool)
    steps = np.zeros(n, np.int64)
    final_d = np.zeros(n)
    final_a = np.zeros(n)
    min_d = np.full(n, np.inf)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=max_steps, desc="evaluate", unit="step", leave=False)
    t0 = time.perf_counter()
    for _ in range(max_steps):
        act = np.asarray(policy(obs.astype(np.float32)), dtype=float)
        act = np.where(done[:, None], 0.0, act)
        obs, _, term, trunc, info = env.step(act)
        live = ~done
        min_d[live] = np.minimum(min_d[live], info["d_min"][live])
        steps[live] += 1
        final_d[live] = info["d_et"][live]
        final_a[live] = info["a_et"][live]
        success |= live & info["is_success"]
        collision |= live & info["self_collision"] & ~info["is_success"]
        done |= term | trunc
        if bar is not None:
            bar.update(1)
            bar.set_postfix(done=f"{done.mean():.0%}", success=f"{success.mean():.0%}")
        if done.all():
            break
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - t0
    dt = cfg.dt
    records = [
        {"start": starts[i].tolist(), "success": bool(success[i]), "self_collision": bool(collision[i]),
         "steps": int(steps[i]), "time_s": float(steps[i] * dt), "final_d_et": float(final_d[i]),
         "final_a_et_deg": float(np.rad2deg(final_a[i])), "min_link_distance": float(min_d[i])}
        for i in range(n)
    ]
    t_succ = steps[success] * dt
    return EvalResult(
        episodes=n,
        success_rate=float(success.mean()),
        collision_rate=float(collision.mean()),
        timeout_rate=float((~success & ~collision).mean()),
        median_time_to_success_s=float(np.median(t_succ)) if success.any() else None,
        mean_final_d_et=float(final_d.mean()),
        records=records,
        wall_s=wall,
    )


def paper_configurations(policy: PolicyFn, env_cfg: EnvConfig = EnvConfig()) -> dict[str, dict]:
    """The paper's start configurations (Table 3, Section 4.4, Fig. 13), 8000-step cap."""
    names = list(PAPER_STARTS)
    res = run_episodes(policy, np.array([PAPER_STARTS[k] for k in names]), env_cfg, 8000)
    return {k: r for k, r in zip(names, res.records, strict=True)}
