"""DAgger onto ``dls-lookahead``: fit a residual actor to the looking-ahead controller's command at
the states the actor itself visits (Ross, Gordon and Bagnell 2011).

``dls-lookahead`` (:class:`validation.baselines.DlsLookahead`) chooses ``dls-limits``' gains by
rolling each candidate out on the plant model; its choice is a function of the state, but it costs
≈ 45 ms of one core per state, far too much for a control step and for the DDPG collector's
per-step teacher. DAgger moves that cost offline:

1. each iteration rolls the current actor out from new training starts (iteration 0: the run's
   actor it starts from), labels one state in every ``label_every`` with the controller's command
   at that state (a fresh look-ahead there, in ``workers`` processes), and adds them to the data set;
2. then the actor is refitted to the whole data set by regression (the mean squared error of the
   rates, as fractions of the rate limit).

Many episodes with few labels each, not few episodes labelled densely: the controller's choice
among its gains is a function of the whole state, and an actor fitted to the every-step commands of
160 of the controller's own episodes (170,000 states) matched them to 2.6 % of the limit there and
missed by 20–100 % of it from new starts.

The actor is the residual actor of :mod:`training.networks` on the observation's ``dls-limits``
feature, so the exported graph is unchanged in kind (raw observation in, rad/s out), with the
correction bound raised to ``residual_scale`` of the limit (the candidates' commands differ from the
feature's by up to the whole limit). It starts from a run's ``best_actor.pt``; the run folder this
writes holds ``best_actor.pt`` (the actor of the last iteration, with the run's config), so
``ffsm export --run`` and ``ffsm evaluate`` take it like any run.

Measured (``models/policy.md``, the DAgger section): five iterations from the shipped model stay
below the ``dls-limits`` it corrects, so no DAgger actor ships.
"""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from plant.batch import EnvConfig, sample_starts
from plant.domain import TargetSample, sample_targets
from plant.observation import OBS_DIM
from plant.params import N_JOINTS
from training.atomic import atomic_write, atomic_write_text
from training.config import TrainConfig, check_fields
from training.evaluate import EvalResult, PolicyFn, run_episodes
from training.export import load_actor
from training.networks import Actor, make_actor

DATA_FILE = "dagger-data.npz"
STATE_FILE = "dagger.json"


ROUND_RANGES = {**dict.fromkeys(("episodes", "max_steps", "label_every", "fit_steps", "batch_size", "workers"), "count"),
                **dict.fromkeys(("iterations", "seed"), "non_negative"), "lr": "positive", "paper_share": "probability"}
"""The range of each :class:`DaggerRounds` number (:func:`training.config.check_fields`)."""
_RANGES = {**ROUND_RANGES, "residual_scale": "positive", "barrier_fade": "non_negative"}
"""The range of each :class:`DaggerConfig` number (:func:`training.config.check_fields`)."""


@dataclass(frozen=True)
class DaggerRounds:
    """What every DAgger run here shares (``ffsm dagger``, ``ffsm choose``): its iterations, the
    episodes each rolls out, the states it labels, and the fit's steps."""

    iterations: int = 4
    """Iterations after iteration 0."""
    episodes: int = 1024
    """Episodes per iteration, stepped together."""
    max_steps: int = 2000
    """Steps per episode (60 s at the paper's 30 ms)."""
    label_every: int = 50
    """One visited state in this many is labelled (a random phase per episode)."""
    paper_share: float = 0.5
    """Share of episodes whose target is the paper's; the rest draw theirs from the domain."""
    fit_steps: int = 5000
    """Gradient steps of each fit (on the whole data set so far)."""
    batch_size: int = 512
    lr: float = 1e-3
    workers: int = 2
    """Processes that label states."""
    seed: int = 1
    """Seed of the starts and targets (iteration i draws from ``(seed, i)``) and of the fit."""


@dataclass(frozen=True)
class DaggerConfig(DaggerRounds):
    """Settings of a DAgger run of a residual actor (``ffsm dagger``)."""

    residual_scale: float = 1.0
    """Bound of the correction, as a fraction of the rate limit."""
    barrier_fade: float = 0.0
    """> 0: the correction also fades to zero at the feature's barrier over this band of d_min, m
    (:attr:`training.config.TrainConfig.residual_barrier_fade`)."""

    def __post_init__(self) -> None:
        check_fields(self, _RANGES)


def _label_chunk(obs: np.ndarray) -> np.ndarray:
    from validation.baselines import DlsLookahead

    return np.asarray(DlsLookahead(replan_steps=1)(obs), dtype=np.float32)  # a fresh one: every row replanned


def in_processes(fn: Callable[[np.ndarray], np.ndarray], obs: np.ndarray, workers: int) -> np.ndarray:
    """``fn`` (a module-level function of observations ``(n, OBS_DIM)``, row by row, or a ``functools.partial``
    of one) on ``obs``, in ``workers`` processes (chunks of rows, results in order); in this process for one
    worker."""
    obs = np.asarray(obs, dtype=np.float64)
    if workers <= 1 or len(obs) < 2 * workers:
        return fn(obs)
    with ProcessPoolExecutor(workers) as pool:
        return np.concatenate(list(pool.map(fn, np.array_split(obs, workers * 4))))


def label(obs: np.ndarray, workers: int = 1) -> np.ndarray:
    """``dls-lookahead``'s command ``(N, 7)`` at each observation (each its own fresh look-ahead),
    computed in ``workers`` processes."""
    return in_processes(_label_chunk, obs, workers)


def draw_tasks(count: int, rng: np.random.Generator, env_cfg: EnvConfig, paper_share: float
               ) -> tuple[np.ndarray, np.ndarray, TargetSample | None]:
    """``count`` starts of ``env_cfg``'s start set, a share ``paper_share`` of them (drawn at random)
    toward the paper's target, the rest toward targets of ``env_cfg``'s domain. Returns
    ``(paper_starts, domain_starts, domain_targets)`` (no domain: every start is the paper's)."""
    starts = sample_starts(count, rng, env_cfg)
    domain = env_cfg.target_domain
    drawn = (rng.random(count) >= paper_share) if domain is not None else np.zeros(count, bool)
    targets = sample_targets(int(drawn.sum()), rng, domain) if drawn.any() else None
    return starts[~drawn], starts[drawn], targets


def rollout(policy: PolicyFn, starts: np.ndarray, targets: TargetSample | None, env_cfg: EnvConfig,
            max_steps: int, every: int, rng: np.random.Generator) -> tuple[np.ndarray, EvalResult]:
    """:func:`training.evaluate.run_episodes` of ``policy`` from ``starts`` (toward ``targets``;
    ``None``: ``env_cfg``'s fixed target), keeping the observations of one step in ``every`` of
    each episode while it runs (a random phase per episode). Returns them and the episodes' result."""
    phase = rng.integers(0, every, len(starts))
    kept: list[np.ndarray] = [np.zeros((0, OBS_DIM))]

    def keep(step: int, obs: np.ndarray, done: np.ndarray) -> None:
        kept.append(obs[~done & (step % every == phase)].copy())

    result = run_episodes(policy, starts, env_cfg, max_steps, targets=targets, observe=keep)
    return np.concatenate(kept), result


def collect(policy: PolicyFn, config: DaggerRounds, env_cfg: EnvConfig, rng: np.random.Generator
            ) -> tuple[np.ndarray, list[EvalResult]]:
    """One iteration's episodes: ``policy`` from ``config.episodes`` new starts of :func:`draw_tasks`,
    the paper-target ones and the domain-target ones as two batches of :func:`rollout`. Returns the kept
    observations (one state in ``config.label_every``) and each batch's result."""
    paper, domain, targets = draw_tasks(config.episodes, rng, env_cfg, config.paper_share)
    parts = [rollout(policy, q, t, env_cfg, config.max_steps, config.label_every, rng)
             for q, t in ((paper, None), (domain, targets)) if len(q)]
    return np.concatenate([o for o, _ in parts]), [r for _, r in parts]


def minimize(net: torch.nn.Module, loss_of: Callable[[torch.Tensor], torch.Tensor], n: int, config: DaggerRounds,
             rng: np.random.Generator) -> float:
    """``config.fit_steps`` Adam steps on ``net``'s parameters, each on the loss ``loss_of(rows)`` of a
    random batch of ``config.batch_size`` of ``n`` rows, the learning rate cosine-decayed to zero (the
    one fit loop of the DAgger runs); returns the mean loss of the last tenth of the steps."""
    opt = torch.optim.Adam(net.parameters(), lr=config.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, config.fit_steps)
    bs, tail = min(config.batch_size, n), max(1, config.fit_steps // 10)
    loss_sum = 0.0
    for step in range(config.fit_steps):
        loss = loss_of(torch.as_tensor(rng.integers(0, n, bs)))
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step >= config.fit_steps - tail:
            loss_sum += loss.item()
    return loss_sum / tail


def fit(actor: Actor, obs: np.ndarray, act: np.ndarray, config: DaggerConfig, rng: np.random.Generator
        ) -> float:
    """Regress ``actor`` onto ``act`` at ``obs`` (:func:`minimize`); returns the mean squared error of
    the last tenth of the steps, in fractions of the rate limit squared."""
    o = torch.as_tensor(obs, dtype=torch.float32)
    a = torch.as_tensor(act, dtype=torch.float32)
    lim = float(actor.action_limit)
    actor.train()
    mse = minimize(actor.net, lambda b: (((actor(o[b]) - a[b]) / lim) ** 2).mean(), len(o), config, rng)
    actor.eval()
    return mse


def rescaled_actor(actor: Actor, cfg: TrainConfig, scale: float, barrier_fade: float = 0.0
                   ) -> tuple[Actor, TrainConfig]:
    """A residual actor of bound ``scale`` (and barrier fade ``barrier_fade``) that starts as
    ``actor``'s correction (its last layer scaled by the ratio of the bounds, exact to first order)."""
    if actor.residual is None:
        raise ValueError("the starting run's actor is not a residual actor (TrainConfig.residual)")
    new_cfg = replace(cfg, residual_scale=float(scale), residual_barrier_fade=float(barrier_fade))
    new = make_actor(new_cfg, OBS_DIM, N_JOINTS, float(actor.action_limit))
    new.load_state_dict(actor.state_dict())
    last = new.net[-1]
    assert isinstance(last, torch.nn.Linear)
    with torch.no_grad():
        ratio = actor.residual.scale / float(scale)
        last.weight.mul_(ratio)
        last.bias.mul_(ratio)
    return new.eval(), new_cfg


def _save_to(obj: dict[str, Any], f: Any) -> None:
    torch.save(obj, f)


def run_dagger(init: str | Path, out: str | Path, config: DaggerConfig, resume: bool = False,
               progress: bool = True) -> dict[str, Any]:
    """Run DAgger from the run ``init`` (its ``best_actor.pt``) into the folder ``out``; returns
    the per-iteration log (also ``out/dagger.json``)."""
    from tqdm import tqdm

    torch.set_num_threads(1)
    torch.manual_seed(config.seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    base_actor, base_cfg = load_actor(init)
    actor, cfg = rescaled_actor(base_actor, base_cfg, config.residual_scale, config.barrier_fade)
    env_cfg = cfg.env_config()
    log: dict[str, Any] = {"init": str(init), "config": asdict(config), "iterations": []}
    obs_all = np.zeros((0, OBS_DIM), np.float32)
    act_all = np.zeros((0, N_JOINTS), np.float32)
    first = 0
    if resume and (out / STATE_FILE).exists():
        log = json.loads((out / STATE_FILE).read_text())
        data = np.load(out / DATA_FILE)
        obs_all, act_all = data["obs"], data["act"]
        actor, _ = load_actor(out / "best_actor.pt")
        first = len(log["iterations"])

    def policy(o: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return actor(torch.as_tensor(o, dtype=torch.float32)).numpy()

    for it in tqdm(range(first, config.iterations + 1), desc="dagger", unit="iter", disable=not progress,
                   initial=first, total=config.iterations + 1):
        t0 = time.perf_counter()
        rng = np.random.default_rng((config.seed, it))
        obs, parts = collect(policy, config, env_cfg, rng)
        act = label(obs, config.workers)
        n = sum(r.episodes for r in parts)
        outcome = {"episodes": n, "success": sum(r.success_rate * r.episodes for r in parts) / n,
                   "collision": sum(r.collision_rate * r.episodes for r in parts) / n}
        t_collect = time.perf_counter() - t0
        obs_all = np.concatenate([obs_all, obs.astype(np.float32)])
        act_all = np.concatenate([act_all, act.astype(np.float32)])
        mse = fit(actor, obs_all, act_all, config, rng)
        entry = {"iteration": it, "rollout": outcome, "labels": int(len(obs)), "data": int(len(obs_all)),
                 "fit_mse": mse, "fit_steps": config.fit_steps, "collect_s": t_collect,
                 "wall_s": time.perf_counter() - t0}
        log["iterations"].append(entry)
        np.savez(out / DATA_FILE, obs=obs_all, act=act_all)
        saved = {"config": asdict(cfg), "actor": actor.state_dict(), "dagger": log}
        for name in ("best_actor.pt", f"actor-iter{it}.pt"):  # the last, and each iteration's to compare
            atomic_write(out / name, functools.partial(_save_to, saved))
        atomic_write_text(out / "config.json", cfg.to_json())
        atomic_write_text(out / STATE_FILE, json.dumps(log, indent=2))
        print(json.dumps(entry), flush=True)
    return log
