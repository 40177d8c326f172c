"""A policy that chooses among ``dls-limits``' settings, fitted by DAgger to ``dls-lookahead``'s scores.

``dls-lookahead`` (:class:`validation.baselines.DlsLookahead`) rolls ``dls-limits`` out on the plant
model with each of nine settings (:func:`plant.controllers.candidate_settings`) and follows the one
that succeeds soonest. Its command is therefore a function of the state that jumps wherever two
settings tie, and a residual actor regressed onto it averages across the jumps (``ffsm dagger``,
measured in ``models/policy.md``). The :class:`training.networks.Chooser` fitted here does not
regress: its input carries the nine settings' commands (:func:`plant.observation.with_candidates`)
and it outputs a convex combination of them, which keeps to the joint range and the barrier as each
command does. Its weights are fitted to the look-ahead's *scores* at each labelled state (every
candidate's steps to success from there), by cross-entropy onto ``softmax(-(score - best) / tau)``:
near-ties share the weight, and a candidate that collides within the horizon gets none.

Each iteration (DAgger, Ross et al. 2011):

1. rolls the current policy out from ``episodes`` new training starts (iteration 0: ``dls-limits``,
   the observation's own feature), half toward the paper's target and half toward targets of the
   reach domain, and keeps one state in ``label_every`` of each episode;
2. scores every candidate from each kept state (a fresh look-ahead per state, ``workers`` processes);
3. fits a new chooser to all the scores so far (``fit_steps`` Adam steps, cosine-decayed).

The run folder holds ``best_actor.pt`` (the last iteration's chooser), ``chooser-iterN.pt`` (each
iteration's), ``chooser-data.npz`` (the labelled observations and scores) and ``chooser.json`` (the
log); ``--resume`` goes on after the last finished iteration, and ``ffsm export --run`` writes its
ONNX file, whose input is the observation followed by the candidates' commands.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from plant.batch import EnvConfig
from plant.controllers import LOOKAHEAD_STEPS, candidate_settings
from plant.observation import OBS_DIM, ObservationParams, observation_slices, unpack_observation, with_candidates
from training.atomic import atomic_write, atomic_write_text
from training.config import check_fields
from training.dagger import ROUND_RANGES, DaggerRounds, collect, in_processes, minimize
from training.evaluate import PolicyFn
from training.export import read_checkpoint
from training.networks import Chooser

DATA_FILE = "chooser-data.npz"
STATE_FILE = "chooser.json"

_RANGES = {**ROUND_RANGES, "tau": "positive", "hidden": "count", "horizon": "count"}
"""The range of each :class:`ChooserConfig` number (:func:`training.config.check_fields`)."""


@dataclass(frozen=True)
class ChooserConfig(DaggerRounds):
    """Settings of a chooser run (``ffsm choose``)."""

    iterations: int = 2
    """Iterations after iteration 0 (which rolls ``dls-limits`` out)."""
    label_every: int = 40
    """One visited state in this many is scored (a random phase per episode)."""
    fit_steps: int = 6000
    """Gradient steps of each fit (on the whole data set so far)."""
    tau: float = 30.0
    """Temperature of the fitted weights, in steps of a candidate's score."""
    hidden: int = 256
    """Width of the chooser's two hidden layers."""
    horizon: int = LOOKAHEAD_STEPS
    """Steps each candidate is rolled out for its score (``dls-lookahead``'s ``horizon_steps``). A
    start that no setting brings to success within it is scored by its closeness at the horizon only."""
    fade: bool = True
    """Inside the success zone (:attr:`plant.batch.EnvConfig.success`) the weights hand over to the first
    setting, ``dls-limits`` itself (:class:`training.networks.Chooser`'s ``fade``), so the chooser converges
    where ``dls-limits`` does. Runs saved before this setting existed load with ``False``, as they ran."""

    def __post_init__(self) -> None:
        check_fields(self, _RANGES)

    def env_config(self) -> EnvConfig:
        """The task the chooser is trained and exported for: mixed starts, targets of the reach domain,
        the ``dls-limits`` feature."""
        return EnvConfig(start_set="mixed", target_sampling="domain", dls_feature="dls-limits")

    def observation_params(self) -> ObservationParams:
        """The chooser's input: the env's observation and :func:`plant.controllers.candidate_settings`
        of its ``dls-limits`` feature."""
        params = self.env_config().observation_params
        assert params.limits is not None
        return dataclasses.replace(params, candidates=candidate_settings(params.limits))

    def to_json(self) -> str:
        return json.dumps({"chooser": asdict(self)}, indent=2)


def _score_chunk(obs: np.ndarray, horizon: int) -> np.ndarray:
    from validation.baselines import DlsLookahead

    parts = unpack_observation(obs)
    return DlsLookahead(horizon_steps=horizon).scores(parts.state, parts.target_position, parts.target_direction)


def score(obs: np.ndarray, workers: int = 1, horizon: int = ChooserConfig.horizon) -> np.ndarray:
    """``dls-lookahead``'s score of every candidate ``(N, K)`` from each observation (steps to success
    within ``horizon`` steps; ``inf`` where it collides first; see :class:`validation.baselines.DlsLookahead`),
    in ``workers`` processes."""
    return in_processes(functools.partial(_score_chunk, horizon=horizon), obs, workers)


def soft_targets(scores: np.ndarray, tau: float) -> np.ndarray:
    """The weights a chooser is fitted to: ``softmax(-(score - best) / tau)`` per row, 0 where a score is ``inf``
    (rows where every score is ``inf`` have no target and are left out before)."""
    s = np.asarray(scores, dtype=float)
    z = np.where(np.isfinite(s), -(s - np.min(s, axis=1, keepdims=True)) / tau, -np.inf)
    p = np.exp(z - np.max(z, axis=1, keepdims=True))
    return p / p.sum(axis=1, keepdims=True)


def fit(chooser: Chooser, obs: np.ndarray, scores: np.ndarray, config: ChooserConfig, rng: np.random.Generator
        ) -> float:
    """Fit ``chooser`` to the scores at ``obs`` ``(N, OBS_DIM)``: its normaliser to ``obs``, then
    cross-entropy onto :func:`soft_targets` (:func:`training.dagger.minimize`). Returns the mean loss of the
    last tenth of the steps."""
    keep = np.isfinite(scores).any(axis=1)
    x = torch.as_tensor(with_candidates(obs[keep], chooser.observation_params), dtype=torch.float32)
    target = torch.as_tensor(soft_targets(scores[keep], config.tau), dtype=torch.float32)
    chooser.normalizer.fit(x[:, :OBS_DIM])
    chooser.train()
    loss = minimize(chooser.net, lambda b: -(target[b] * torch.log_softmax(chooser.logits(x[b]), dim=-1)).sum(
        dim=-1).mean(), len(x), config, rng)
    chooser.eval()
    return loss


def chooser_policy(chooser: Chooser) -> PolicyFn:
    """``chooser`` as a policy on raw observations ``(N, OBS_DIM)`` (it builds its input from them)."""
    def policy(obs: np.ndarray) -> np.ndarray:
        x = with_candidates(obs, chooser.observation_params)
        with torch.no_grad():
            return chooser(torch.as_tensor(x, dtype=torch.float32)).numpy()

    return policy


_FEATURE = observation_slices()["dls_rates"]


def _feature_policy(obs: np.ndarray) -> np.ndarray:
    """``dls-limits`` itself: the observation's feature."""
    return np.asarray(obs)[:, _FEATURE]


def _save_to(obj: dict[str, Any], f: Any) -> None:
    torch.save(obj, f)


def make_chooser(config: ChooserConfig) -> Chooser:
    env = config.env_config()
    fade = (env.success.distance, env.success.angle) if config.fade else None
    return Chooser(config.observation_params(), config.hidden, env.qdot_max, fade=fade)


def chooser_from(checkpoint: dict[str, Any]) -> tuple[Chooser, ChooserConfig]:
    """The chooser and the run's settings that a chooser run's checkpoint dictionary holds."""
    config = ChooserConfig(**{"fade": False, **checkpoint["chooser"]})  # saved before the fade: none
    chooser = make_chooser(config)
    chooser.load_state_dict(checkpoint["actor"])
    return chooser.eval(), config


def load_chooser(checkpoint: str | Path) -> tuple[Chooser, ChooserConfig]:
    """The chooser of a chooser run's ``best_actor.pt`` (or its folder) and the run's settings."""
    return chooser_from(read_checkpoint(checkpoint))


def run_chooser(out: str | Path, config: ChooserConfig, resume: bool = False, progress: bool = True
                ) -> dict[str, Any]:
    """Run the chooser's DAgger into the folder ``out``; returns the per-iteration log (also ``out/chooser.json``)."""
    from tqdm import tqdm

    torch.set_num_threads(1)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    env_cfg = config.env_config()
    chooser: Chooser | None = None  # iteration 0 rolls dls-limits out; each iteration fits a new one
    log: dict[str, Any] = {"config": asdict(config), "iterations": []}
    obs_all = np.zeros((0, OBS_DIM), np.float32)
    scores_all = np.zeros((0, len(config.observation_params().candidates)))
    first = 0
    if resume and (out / STATE_FILE).exists():
        log = json.loads((out / STATE_FILE).read_text())
        data = np.load(out / DATA_FILE)
        obs_all, scores_all = data["obs"], data["scores"]
        chooser, _ = load_chooser(out)
        first = len(log["iterations"])
    for it in tqdm(range(first, config.iterations + 1), desc="choose", unit="iter", disable=not progress,
                   initial=first, total=config.iterations + 1):
        t0 = time.perf_counter()
        rng = np.random.default_rng((config.seed, it))
        policy = _feature_policy if chooser is None else chooser_policy(chooser)
        obs, parts = collect(policy, config, env_cfg, rng)
        scores = score(obs, config.workers, config.horizon)
        t_collect = time.perf_counter() - t0
        obs_all = np.concatenate([obs_all, obs.astype(np.float32)])
        scores_all = np.concatenate([scores_all, scores])
        torch.manual_seed(config.seed * 1000 + it)
        chooser = make_chooser(config)  # each iteration's fit starts afresh on all the data so far
        loss = fit(chooser, obs_all, scores_all, config, rng)
        entry = {"iteration": it, "rollout": [r.summary() for r in parts], "labels": int(len(obs)),
                 "data": int(len(obs_all)), "fit_loss": loss, "collect_s": t_collect,
                 "wall_s": time.perf_counter() - t0}
        log["iterations"].append(entry)
        np.savez(out / DATA_FILE, obs=obs_all, scores=scores_all)
        saved = {"chooser": asdict(config), "actor": chooser.state_dict(), "log": log}
        for name in ("best_actor.pt", f"chooser-iter{it}.pt"):
            atomic_write(out / name, functools.partial(_save_to, saved))
        atomic_write_text(out / STATE_FILE, json.dumps(log, indent=2))
        print(json.dumps({k: v for k, v in entry.items() if k != "rollout"}), flush=True)
    return log
