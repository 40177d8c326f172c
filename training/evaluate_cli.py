"""``ffsm evaluate``: an ONNX policy, loaded and checked by :class:`runtime.Policy`, run on the
env through :meth:`runtime.Policy.infer` alone (no estimator, no safety filter).

``--targets random``: held-out (start, target) pairs of the reach domain (:mod:`plant.domain`),
the policy side by side with the raw classical controllers on the same pairs (``teacher``: the
training teacher, DLS through the self-collision barrier; ``gjm-dls``: plain DLS), success split
by the target's depth. A model whose target domain does not hold the targets refuses them."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from plant.batch import EnvConfig
from plant.domain import DEFAULT_DOMAIN, DEPTH_LABELS
from plant.potential import DEFAULT_REWARD
from runtime import Policy, resolve_model
from runtime.policy import ReachTarget
from training.evaluate import by_depth, held_out_pairs, held_out_starts, paper_configurations, run_episodes

TARGETS = ("paper", "random")
"""``--targets``: the paper's target on random starts, or random targets of the reach domain."""
RANDOM_TARGET_CONTROLLERS = ("policy", "teacher", "gjm-dls")
"""``--controller`` with ``--targets random``: the model, and the raw classical controllers."""


def env_of(policy: Policy) -> EnvConfig:
    """The env to evaluate ``policy`` on: the default task at the model's control step, rate limit
    and observation parameters (``ValueError`` if the env cannot build that observation)."""
    op = policy.observation_params
    reward = replace(DEFAULT_REWARD, K_d=op.K_d, K_a=op.K_a)
    env_cfg = EnvConfig(dt=policy.dt, qdot_max=policy.action_limit, reward_params=reward)
    if env_cfg.observation_params != op:
        raise ValueError(f"{policy.path}: the env cannot build the observation of {op.to_json()} "
                         f"(it builds {env_cfg.observation_params.to_json()})")
    return env_cfg


def _print_table(head: tuple[str, ...], rows: Sequence[tuple[str, ...]]) -> None:
    widths = [max(len(x) for x in col) for col in zip(head, *rows, strict=True)]
    for row in (head, tuple("-" * w for w in widths), *rows):
        print("  ".join(x.ljust(w) for x, w in zip(row, widths, strict=True)))


def evaluate_model(model: str | None, episodes: int, seed: int, json_path: str | None, max_steps: int = 8000,
                   paper_max_steps: int = 8000) -> int:
    """Run ``model`` (``None``: by :func:`runtime.resolve_model`, which the first line names) on ``episodes``
    held-out random starts (``max_steps`` each) and on the paper's starts (``paper_max_steps``); print a table
    and, with ``json_path``, write the summary and every episode's record there."""
    model_file = resolve_model(model)
    print(f"ffsm evaluate: {model_file.describe()}", flush=True)
    policy = Policy(model_file.path)
    env_cfg = env_of(policy)
    starts = held_out_starts(episodes, seed, env_cfg)
    res = run_episodes(policy.infer, starts, env_cfg, max_steps, progress=True)
    paper = paper_configurations(policy.infer, env_cfg, paper_max_steps)
    rows = [("random starts", f"{res.episodes}", f"{res.success_rate:.1%}", f"{res.collision_rate:.1%}",
             f"{res.median_time_to_success_s or float('nan'):.1f}")]
    for name, rec in paper.items():
        rows.append((name, "1", "yes" if rec["success"] else "no", "yes" if rec["self_collision"] else "no",
                     f"{rec['time_s']:.1f}"))
    _print_table(("scenario", "episodes", "success", "self-collision", "time to converge (median) s"), rows)
    if json_path:
        out = {"model": str(model_file.path), "model_sha256": model_file.sha256, "seed": seed,
               "max_steps": max_steps, **res.summary(), "wall_s": res.wall_s, "paper_configurations": paper,
               "records": res.records}
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(out, indent=1))
        print(f"wrote {json_path}")
    return 0


def evaluate_random_targets(model: str | None, episodes: int, seed: int, json_path: str | None,
                            max_steps: int = 8000, controllers: Sequence[str] = RANDOM_TARGET_CONTROLLERS) -> int:
    """Run ``controllers`` (raw: no estimator, no safety filter) on ``episodes`` held-out (start, target)
    pairs of seed ``seed`` (:func:`training.evaluate.held_out_pairs`) in the model's reach domain (the
    declared :data:`plant.domain.DEFAULT_DOMAIN` without ``policy``); print success per target depth
    and, with ``json_path``, write every controller's summary, depth table and records there.

    Raises :class:`runtime.TargetOutsideDomain` when the model's domain does not hold the targets.
    """
    from training.collector import Teacher
    from training.config import TrainConfig

    unknown = sorted(set(controllers) - set(RANDOM_TARGET_CONTROLLERS))
    if unknown or not controllers:
        raise ValueError(f"controllers: expected some of {list(RANDOM_TARGET_CONTROLLERS)}, got {list(controllers)}")
    policy, model_file, domain, env_cfg = None, None, DEFAULT_DOMAIN, EnvConfig()
    if "policy" in controllers:
        model_file = resolve_model(model)
        print(f"ffsm evaluate: {model_file.describe()}", flush=True)
        policy = Policy(model_file.path)
        env_cfg = env_of(policy)
        if isinstance(policy.target_domain, ReachTarget):
            domain = policy.target_domain.domain
    starts, targets = held_out_pairs(episodes, seed, domain, env_cfg)
    if policy is not None:
        policy.target_domain.check(targets.position, targets.direction)  # a single-target model refuses
    print(f"{episodes} held-out (start, target) pairs, seed {seed}: {domain.describe_edge()}", flush=True)
    results = {}
    for name in controllers:
        if name == "policy":
            assert policy is not None
            res = run_episodes(policy.infer, starts, env_cfg, max_steps, progress=True, targets=targets)
        else:
            teacher = Teacher.from_config(TrainConfig(teacher="dls-barrier" if name == "teacher" else "dls"), env_cfg)
            res = run_episodes(None, starts, env_cfg, max_steps, progress=True, targets=targets,
                               env_policy=teacher.act)
        results[name] = res
    head = ("controller (raw)", "pairs", "success", "self-collision", "timeout",
            *(f"depth {label}" for label in DEPTH_LABELS))
    rows = []
    for name, res in results.items():
        cells = [f"{b['success_rate']:.1%} of {b['episodes']}" if b["episodes"] else "-" for b in by_depth(res.records)]
        rows.append((name, str(res.episodes), f"{res.success_rate:.1%}", f"{res.collision_rate:.1%}",
                     f"{res.timeout_rate:.1%}", *cells))
    _print_table(head, rows)
    if json_path:
        out = {"model": None if model_file is None else str(model_file.path),
               "model_sha256": None if model_file is None else model_file.sha256, "seed": seed, "targets": "random",
               "target_domain": domain.to_json(), "max_steps": max_steps,
               "controllers": {name: {**res.summary(), "by_depth": by_depth(res.records), "wall_s": res.wall_s,
                                      "records": res.records} for name, res in results.items()}}
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(out, indent=1))
        print(f"wrote {json_path}")
    return 0
