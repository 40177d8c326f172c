"""The training loop: collect on the batched env, update the learner, evaluate, checkpoint.

A run folder holds ``config.json``, ``episodes.jsonl`` (one line per finished training
episode), ``eval.jsonl`` (the periodic held-out evaluations), ``checkpoint.pt`` +
``replay-<hash>.npz`` (the latest state, to resume exactly; the checkpoint names its replay
file) and ``best_actor.pt`` (the actor with the best held-out success so far, which is what
gets exported). Each ``eval.jsonl`` line also carries the means of the learner's
:class:`~training.learner.UpdateStats` over the updates since the previous line
(``critic_loss``, ``q_mean``, ``actor_loss``, ``bc_loss``).

Every file but the two appended ``.jsonl`` files is written atomically
(:func:`training.atomic.atomic_write`), and a checkpoint is written in an order that keeps the
folder consistent at every instant, so that a run killed at any moment resumes exactly: the
metrics are synced and their lengths recorded, the replay buffer goes to a new file, then
``checkpoint.pt`` naming that file (with its size and content hash, the metrics' lengths and
the best actor) replaces the old one, and only then is the old replay file deleted. On resume
the metrics lines a killed run wrote after its checkpoint are cut off (the resumed run writes
them again), ``best_actor.pt`` is rewritten from the checkpoint (one newer than a checkpoint
that has none yet is replaced by the resumed run's first evaluation), and temporary and replay
files that no checkpoint names are deleted.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, fields, replace
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch

from plant.observation import OBS_DIM
from plant.params import N_JOINTS
from training.atomic import atomic_write, atomic_write_text, remove_temporaries
from training.collector import Collector, Teacher
from training.config import TrainConfig
from training.evaluate import held_out_pairs, held_out_starts, run_episodes
from training.her import Hindsight
from training.learner import Learner, UpdateStats
from training.networks import observation_fade
from training.replay import REPLAY_GLOB, Batch, ReplayBuffer

_STAT_NAMES = tuple(f.name for f in fields(UpdateStats))
CHECKPOINT = "checkpoint.pt"
BEST_ACTOR = "best_actor.pt"
METRICS_FILES = ("episodes.jsonl", "eval.jsonl")
"""The appended metrics files, cut back to their checkpointed length on resume."""
CHECKPOINT_FORMAT = 3
"""Version of ``checkpoint.pt``: 2 names its replay file and records the metrics' lengths and the best actor;
3: its replay buffer marks where episodes ended (for n-step returns)."""


class CheckpointError(ValueError):
    """A run folder cannot be resumed: the message names the file and what is wrong with it."""


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0]}" if text else type(exc).__name__


class UpdateMeans:
    """Running means of the learner's :class:`UpdateStats` since the last :meth:`pop`
    (a ``None`` field, an update without an actor step, is left out of that field's mean)."""

    def __init__(self) -> None:
        self.sums: dict[str, float] = {}
        self.counts: dict[str, int] = {}
        self.reset()

    def reset(self) -> None:
        self.sums = dict.fromkeys(_STAT_NAMES, 0.0)
        self.counts = dict.fromkeys(_STAT_NAMES, 0)

    def add(self, stats: UpdateStats) -> None:
        for name in _STAT_NAMES:
            value = getattr(stats, name)
            if value is not None:
                self.sums[name] += value
                self.counts[name] += 1

    def pop(self) -> dict[str, float | None]:
        """The means (``None`` for a field with no value yet), and start again."""
        means = {k: (self.sums[k] / self.counts[k] if self.counts[k] else None) for k in _STAT_NAMES}
        self.reset()
        return means

    def state_dict(self) -> dict[str, dict]:
        return {"sums": dict(self.sums), "counts": dict(self.counts)}

    def load_state_dict(self, d: dict[str, dict]) -> None:
        self.sums.update(d["sums"])
        self.counts.update(d["counts"])


class Trainer:
    """One training run: the batched collector, the learner, the replay buffer, the schedule.

    :param cfg: the run's settings (saved as ``config.json`` and in every checkpoint).
    :param out_dir: the run folder (created if missing); see the module docstring for its files.

    :meth:`iteration` is one batched env step plus the updates it pays for; :meth:`run` loops
    it until :meth:`stop_reason`, evaluating and checkpointing on the way; :meth:`save` /
    :meth:`load` checkpoint everything, random generators included, so that a resumed run
    continues exactly. Counters: ``env_steps`` (summed over the envs), ``episodes``
    (finished training episodes), ``wall_used`` (s, all sessions), ``best_success`` /
    ``best_collision`` (of the best held-out evaluation so far), ``pretrained`` (the warm-up
    and behaviour-cloning pretraining are done), ``update_credit`` (fractional updates owed).
    """

    def __init__(self, cfg: TrainConfig, out_dir: str | Path) -> None:
        self.cfg = cfg
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        torch.set_num_threads(cfg.torch_threads)
        torch.manual_seed(cfg.seed)
        self.env_cfg = cfg.env_config()
        # The first episodes' targets already follow the curriculum (if any).
        self.collector = Collector(cfg.num_envs, replace(self.env_cfg, target_max_share=cfg.target_share(0)),
                                   seed=cfg.seed, teacher=Teacher.from_config(cfg, self.env_cfg))
        self.hindsight: Hindsight | None = None
        if cfg.her_fraction > 0:
            teacher, op = self.collector.teacher, self.collector.env.observation_params
            if teacher.kind != "none" and not teacher.is_feature(op):
                raise ValueError(f"her_fraction: hindsight relabelling needs the teacher {teacher.kind!r} to be the "
                                 "observation's dls_rates feature (the same gains, damping and barrier)")
            self.hindsight = Hindsight(cfg.her_fraction, cfg.her_horizon, op, self.env_cfg.reward_params,
                                       self.env_cfg.shaping_gamma, teacher.kind != "none",
                                       self.collector.env.params)
        self.learner = Learner(cfg, OBS_DIM, N_JOINTS, self.env_cfg.qdot_max)
        self.buffer = ReplayBuffer(cfg.buffer_size, OBS_DIM, N_JOINTS)
        self.rng = np.random.default_rng(cfg.seed + 1)
        self.torch_gen = torch.Generator().manual_seed(cfg.seed + 2)
        self.env_steps = 0
        self.episodes = 0
        self.update_credit = 0.0
        self.pretrained = False
        self.wall_used = 0.0
        self.best_success = -1.0
        self.best_collision = 1.0
        self.recent: list[dict] = []
        self.update_means = UpdateMeans()
        self.last_eval_step = 0
        self.last_ckpt_step = 0
        self.best_actor: dict[str, Any] | None = None
        """The contents of ``best_actor.pt`` (also stored in each checkpoint), once there is one."""
        self.ep_file: IO[str] | None = None
        """``episodes.jsonl`` while :meth:`run` appends to it."""
        self.eval_env_cfg = cfg.eval_env_config()
        """The env of the held-out evaluation (the paper's success criterion, no hold)."""
        self.eval_starts = held_out_starts(cfg.eval_episodes, cfg.eval_seed, self.eval_env_cfg)
        self.eval_targets = None  # goal-conditioned: held-out (start, target) pairs from the same seed
        if self.eval_env_cfg.target_domain is not None:
            self.eval_starts, self.eval_targets = held_out_pairs(cfg.eval_episodes, cfg.eval_seed,
                                                                 self.eval_env_cfg.target_domain, self.eval_env_cfg)

    # -- schedule ------------------------------------------------------------------------
    def bc_weight(self) -> float:
        c = self.cfg
        if c.teacher == "none":
            return 0.0
        f = min(1.0, self.env_steps / max(1, c.bc_decay_steps))
        return c.bc_weight_start + f * (c.bc_weight_end - c.bc_weight_start)

    def _act(self, obs: np.ndarray, teacher: np.ndarray) -> np.ndarray:
        c = self.cfg
        lim = self.env_cfg.qdot_max
        n = obs.shape[0]
        if self.buffer.size < c.learning_starts and not self.pretrained:
            base = teacher if (c.warmup_policy == "teacher" and c.teacher != "none") else self.rng.uniform(-lim, lim, (n, N_JOINTS))
        else:
            with torch.no_grad():
                base = self.learner.actor(torch.as_tensor(obs, dtype=torch.float32)).numpy().astype(float)
        noise = self.rng.normal(0.0, c.exploration_noise * lim, size=(n, N_JOINTS))
        # A residual actor explores its correction: the noise fades with it inside the success zone.
        noise = noise * observation_fade(self.learner.actor.residual, obs)
        return np.clip(base + noise, -lim, lim)

    def _sample(self) -> Batch:
        """A minibatch of the run's ``batch_size``, with its ``n_step`` returns."""
        c = self.cfg
        if self.hindsight is not None:
            return self.hindsight.sample(self.buffer, c.batch_size, self.rng, c.n_step, c.gamma, c.num_envs)
        return self.buffer.sample(c.batch_size, self.rng, c.n_step, c.gamma, c.num_envs)

    # -- phases --------------------------------------------------------------------------
    def _pretrain(self) -> None:
        """Fit the observation normaliser, clone the teacher into the actor, fit the critic."""
        c = self.cfg
        obs = torch.from_numpy(self.buffer.obs[: self.buffer.size])
        self.learner.actor.normalizer.fit(obs)
        self.learner.sync_normalizer()
        for _ in range(c.pretrain_actor_updates):
            self.learner.actor_update(self._sample(), bc_weight=1.0, rl=False)
        self.learner.actor_target.load_state_dict(self.learner.actor.state_dict())
        for _ in range(c.pretrain_critic_updates):
            self.learner.critic_update(self._sample(), self.torch_gen)
            self.learner.soft_update(actor=False)
        self.pretrained = True

    def evaluate(self) -> dict:
        actor = self.learner.actor

        def policy(o: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                return actor(torch.from_numpy(o)).numpy()

        res = run_episodes(policy, self.eval_starts, self.eval_env_cfg, self.cfg.eval_max_steps,
                           targets=self.eval_targets)
        rec = {"env_steps": self.env_steps, "episodes": self.episodes, "wall_s": round(self.wall_used, 1),
               "updates": self.learner.num_updates, **res.summary(), **self.update_means.pop()}
        with open(self.out / "eval.jsonl", "a") as f:
            f.write(json.dumps(rec) + "\n")
        better = (res.success_rate > self.best_success) or (
            res.success_rate == self.best_success and res.collision_rate < self.best_collision)
        if better:
            self.best_success, self.best_collision = res.success_rate, res.collision_rate
            weights = {k: v.detach().clone() for k, v in actor.state_dict().items()}
            self.best_actor = {"actor": weights, "eval": rec, "config": asdict(self.cfg)}
            self._write_best_actor()
        return rec

    def _write_best_actor(self) -> None:
        best = self.best_actor
        atomic_write(self.out / BEST_ACTOR, lambda f: torch.save(best, f))

    # -- loop ----------------------------------------------------------------------------
    def stop_reason(self) -> str | None:
        c = self.cfg
        if self.env_steps >= c.total_steps:
            return "total_steps"
        if self.episodes >= c.max_episodes:
            return "max_episodes"
        if self.wall_used >= c.wall_time_s:
            return "wall_time"
        return None

    def iteration(self) -> list[dict]:
        """One batched env step and the updates it pays for."""
        c = self.cfg
        col = self.collector
        share = c.target_share(self.env_steps)
        if share != col.env.config.target_max_share:  # the curriculum: episodes reset from now on draw to this depth
            col.env.config = replace(col.env.config, target_max_share=share)
        action = self._act(col.obs, col.teacher_act)
        trans, finished = col.step(action)
        self.buffer.add(**trans)
        self.env_steps += c.num_envs
        self.episodes += len(finished)
        if self.buffer.size >= c.learning_starts and not self.pretrained:
            self._pretrain()
        if self.pretrained:
            self.update_credit += c.updates_per_step * c.num_envs
            beta = self.bc_weight()
            q_filter = c.bc_q_filter and self.env_steps >= c.bc_q_filter_after_steps
            while self.update_credit >= 1.0:
                self.update_means.add(self.learner.update(self._sample(), beta, self.torch_gen, q_filter))
                self.update_credit -= 1.0
        return finished

    def _log_episodes(self, finished: list[dict], ep_file: IO[str]) -> None:
        for rec in finished:
            rec.update(episode=self.episodes, env_steps=self.env_steps, wall_s=round(self.wall_used, 1))
            ep_file.write(json.dumps(rec) + "\n")
            self.recent = (self.recent + [rec])[-100:]

    def _progress_postfix(self, steps_per_s: float) -> dict[str, Any]:
        """The progress bar's summary: the last 100 training episodes and the best evaluation."""
        succ = np.mean([r["success"] for r in self.recent]) if self.recent else 0.0
        coll = np.mean([r["self_collision"] for r in self.recent]) if self.recent else 0.0
        return {"episodes": self.episodes, "success100": f"{succ:.0%}", "collide100": f"{coll:.0%}",
                "steps_s": f"{steps_per_s:.0f}", "best_eval": f"{max(self.best_success, 0):.0%}"}

    def _periodic(self, bar: Any) -> None:
        """The evaluation and the checkpoint that are due after this iteration."""
        c = self.cfg
        if self.pretrained and self.env_steps - self.last_eval_step >= c.eval_every_steps:
            self.last_eval_step = self.env_steps
            rec = self.evaluate()
            bar.write(f"eval @ {self.env_steps} steps ({self.wall_used / 60:.1f} min): "
                      f"success {rec['success_rate']:.0%}, collision {rec['collision_rate']:.0%}")
        if self.env_steps - self.last_ckpt_step >= c.checkpoint_every_steps:
            self.last_ckpt_step = self.env_steps
            self.save()

    def run(self, progress: bool = True) -> str:
        """Iterate until :meth:`stop_reason`; then a last evaluation and checkpoint. Returns the reason."""
        from tqdm import tqdm

        c = self.cfg
        atomic_write_text(self.out / "config.json", c.to_json())
        total = c.total_steps if math.isfinite(c.total_steps) else None
        bar = tqdm(total=total, initial=self.env_steps, unit="step", disable=not progress, mininterval=2.0)
        t_start = time.perf_counter()
        wall0 = self.wall_used
        rate_t, rate_s = t_start, self.env_steps
        ep_file = self.ep_file = open(self.out / "episodes.jsonl", "a")
        try:
            while (reason := self.stop_reason()) is None:
                finished = self.iteration()
                now = time.perf_counter()
                self.wall_used = wall0 + (now - t_start)
                self._log_episodes(finished, ep_file)
                bar.update(c.num_envs)
                if now - rate_t > 5.0:
                    bar.set_postfix(**self._progress_postfix((self.env_steps - rate_s) / (now - rate_t)))
                    rate_t, rate_s = now, self.env_steps
                    ep_file.flush()
                self._periodic(bar)
        finally:
            ep_file.close()
            self.ep_file = None
            bar.close()
        self.evaluate()
        self.save()
        return reason

    # -- checkpoints ---------------------------------------------------------------------
    def _metrics_lengths(self) -> dict[str, int]:
        """Sync the metrics files and return their lengths in bytes (0 for one not written yet)."""
        if self.ep_file is not None:
            self.ep_file.flush()
        lengths = {}
        for name in METRICS_FILES:
            p = self.out / name
            if p.exists():
                with open(p, "rb") as f:
                    os.fsync(f.fileno())
            lengths[name] = p.stat().st_size if p.exists() else 0
        return lengths

    def _remove_replays_but(self, keep: str) -> None:
        for p in self.out.glob(REPLAY_GLOB):
            if p.name != keep:
                p.unlink(missing_ok=True)

    def save(self) -> None:
        """Checkpoint everything (see the module docstring for the order that keeps the folder consistent)."""
        metrics = self._metrics_lengths()
        replay = self.buffer.save(self.out)
        state = {
            "format": CHECKPOINT_FORMAT, "replay": replay, "metrics": metrics, "best_actor": self.best_actor,
            "config": asdict(self.cfg), "learner": self.learner.state_dict(), "collector": self.collector.state_dict(),
            "rng": self.rng.bit_generator.state, "torch_gen": self.torch_gen.get_state(),
            "torch_rng": torch.get_rng_state(),
            "counters": {"env_steps": self.env_steps, "episodes": self.episodes, "update_credit": self.update_credit,
                         "pretrained": self.pretrained, "wall_used": self.wall_used, "best_success": self.best_success,
                         "best_collision": self.best_collision, "last_eval_step": self.last_eval_step,
                         "last_ckpt_step": self.last_ckpt_step},
            "recent": self.recent, "update_means": self.update_means.state_dict(),
        }
        atomic_write(self.out / CHECKPOINT, lambda f: torch.save(state, f))
        self._remove_replays_but(replay["file"])

    def load(self) -> None:
        """Resume from the run folder's checkpoint, or raise :class:`CheckpointError` (one line naming the
        file and what is wrong: missing, unreadable, another config, a replay or metrics file that does
        not belong to it) before anything in the folder is changed."""
        path = self.out / CHECKPOINT
        if not path.is_file():
            raise CheckpointError(f"{path}: missing, nothing to resume")
        try:
            state = torch.load(path, weights_only=False)
        except Exception as exc:  # truncated or foreign files raise any of several types
            raise CheckpointError(f"{path}: unreadable, truncated or not a checkpoint ({_first_line(exc)})") from exc
        if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
            found = state.get("format", "none") if isinstance(state, dict) else type(state).__name__
            raise CheckpointError(f"{path}: checkpoint format {found}, expected {CHECKPOINT_FORMAT} (one that names "
                                  "its replay file and marks episode ends); start a new run folder")
        saved = TrainConfig.from_dict(state["config"])
        if replace(saved, wall_time_s=self.cfg.wall_time_s, total_steps=self.cfg.total_steps) != replace(
                self.cfg, wall_time_s=self.cfg.wall_time_s, total_steps=self.cfg.total_steps):
            raise CheckpointError(f"{path}: the checkpoint was made with another config; resume with the same "
                                  "preset and options (only wall_time_s and total_steps may change)")
        for name, length in state["metrics"].items():
            p = self.out / name
            have = p.stat().st_size if p.exists() else 0
            if have < length:
                found = f"{have} bytes, shorter than" if p.exists() else "missing, but"
                raise CheckpointError(f"{p}: {found} the {length} bytes {path} recorded of it")
        try:
            self.buffer.load(self.out, state["replay"])
        except ValueError as exc:
            raise CheckpointError(f"{exc} (the replay buffer named by {path})") from exc
        self.learner.load_state_dict(state["learner"])
        self.collector.load_state_dict(state["collector"])
        self.rng.bit_generator.state = state["rng"]
        self.torch_gen.set_state(state["torch_gen"])
        torch.set_rng_state(state["torch_rng"])
        for k, v in state["counters"].items():
            setattr(self, k, v)
        self.recent = state["recent"]
        self.update_means.load_state_dict(state["update_means"])
        self.best_actor = state["best_actor"]
        # The folder as it was at the checkpoint: what a killed run wrote after it goes.
        remove_temporaries(self.out)
        self._remove_replays_but(state["replay"]["file"])
        for name, length in state["metrics"].items():
            if (self.out / name).exists():
                os.truncate(self.out / name, length)
        if self.best_actor is not None:
            self._write_best_actor()


def train(cfg: TrainConfig, out_dir: str | Path, resume: bool = False, progress: bool = True) -> Trainer:
    out = Path(out_dir)
    if not resume:
        held = [name for name in ("checkpoint.pt", *METRICS_FILES) if (out / name).exists()]
        if held:
            raise CheckpointError(f"{out}: already holds a run ({', '.join(held)}); continue it with --resume "
                                  f"or train into another --out folder")
    trainer = Trainer(cfg, out_dir)
    if resume:
        trainer.load()
    trainer.run(progress=progress)
    return trainer
