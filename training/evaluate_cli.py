"""``ffsm evaluate``: an ONNX policy, loaded and checked by :class:`runtime.Policy`, run on the
env through :meth:`runtime.Policy.infer` alone (no estimator, no safety filter), or a classical
controller of ``ffsm validate`` run raw the same way (``--controller``), on the held-out starts
of one start set (``--starts``, :mod:`plant.starts`).

``--targets random``: held-out (start, target) pairs of the reach domain (:mod:`plant.domain`),
the policy side by side with the raw classical controllers on the same pairs, success split by
the target's depth. A model whose target domain does not hold the targets refuses them."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ffsm.tables import text_table
from plant.batch import EnvConfig
from plant.controllers import CLASSICAL_CONTROLLERS
from plant.domain import DEFAULT_DOMAIN, DEPTH_LABELS, domain_sizes, random_target_share
from plant.potential import DEFAULT_REWARD
from runtime import Policy, resolve_model
from runtime.policy import ReachTarget
from training.evaluate import (
    PolicyFn,
    by_depth,
    by_domain_size,
    held_out_pairs,
    held_out_starts,
    paper_configurations,
    run_episodes,
)

if TYPE_CHECKING:
    from runtime.planner import PlanConfig

TARGETS = ("paper", "random")
"""``--targets``: the paper's target on held-out starts, or random targets of the reach domain."""


def env_of(policy: Policy) -> EnvConfig:
    """The env to evaluate ``policy`` on: the default task at the model's control step, rate limit
    and observation parameters (``ValueError`` if the env cannot build that observation; a choosing
    policy's candidate block is built from the observation, by :meth:`runtime.Policy.infer`)."""
    op = replace(policy.observation_params, candidates=())
    reward = replace(DEFAULT_REWARD, K_d=op.K_d, K_a=op.K_a)
    env_cfg = EnvConfig(dt=policy.dt, qdot_max=policy.action_limit, reward_params=reward,
                        dls_feature="dls" if op.limits is None else "dls-limits")
    if env_cfg.observation_params != op:
        raise ValueError(f"{policy.path}: the env cannot build the observation of {op.to_json()} "
                         f"(it builds {env_cfg.observation_params.to_json()})")
    return env_cfg


def _share_cell(row: dict) -> str:
    """``"<success> of <episodes>"`` of a row of :func:`training.evaluate.by_depth` or ``by_domain_size``
    (``-`` without runs)."""
    return f"{row['success_rate']:.1%} of {row['episodes']}" if row["episodes"] else "-"



def evaluate_model(model: str | None, episodes: int, seed: int, json_path: str | None, max_steps: int = 8000,
                   paper_max_steps: int = 8000, starts: str = "random", controller: str = "policy",
                   plan: PlanConfig | None = None) -> int:
    """Run ``model`` (``None``: by :func:`runtime.resolve_model`, which the first line names), or the
    classical ``controller`` (one of :data:`plant.controllers.CLASSICAL_CONTROLLERS`, built by
    :func:`validation.pipeline.make_rate_policy`), on ``episodes`` held-out starts of the set
    ``starts`` (:data:`plant.starts.START_SETS`; ``max_steps`` each) and on the paper's starts
    (``paper_max_steps``); print a table and, with ``json_path``, write the summary and every
    episode's record there. ``plan``: the settings of ``dls-plan`` (``None``: its defaults,
    :class:`validation.baselines.PlanConfig`)."""
    act: PolicyFn
    source: dict[str, object]  # what the JSON says ran
    if controller == "policy":
        model_file = resolve_model(model)
        print(f"ffsm evaluate: {model_file.describe()}", flush=True)
        policy = Policy(model_file.path)
        env_cfg, act, source = env_of(policy), policy.infer, {"model": str(model_file.path),
                                                               "model_sha256": model_file.sha256}
    elif controller in CLASSICAL_CONTROLLERS:
        env_cfg = EnvConfig()
        act = _classical(controller, env_cfg, plan)
        print(f"ffsm evaluate: the classical controller {controller}{_plan_note(controller, plan)} (raw: no "
              f"estimator, no safety filter)", flush=True)
        source = {"controller": controller, **_plan_record(controller, plan)}
    else:
        raise ValueError(f"controller: expected 'policy' or one of {list(CLASSICAL_CONTROLLERS)}, got {controller!r}")
    env_cfg = replace(env_cfg, start_set=starts)
    start_q = held_out_starts(episodes, seed, env_cfg)
    res = run_episodes(act, start_q, env_cfg, max_steps, progress=True)
    paper = paper_configurations(act, env_cfg, paper_max_steps)
    rows = [(f"{starts} starts", f"{res.episodes}", f"{res.success_rate:.1%}", f"{res.collision_rate:.1%}",
             f"{res.median_time_to_success_s or float('nan'):.1f}",
             f"{res.median_base_attitude_change_deg:.1f} / {res.max_peak_base_attitude_change_deg:.1f}")]
    for name, rec in paper.items():
        rows.append((name, "1", "yes" if rec["success"] else "no", "yes" if rec["self_collision"] else "no",
                     f"{rec['time_s']:.1f}",
                     f"{rec['base_attitude_change_deg']:.1f} / {rec['peak_base_attitude_change_deg']:.1f}"))
    print(text_table(("scenario", "episodes", "success", "self-collision", "time to converge (median) s",
                      "base turn deg (end, median / on the way, max)"), rows))
    if json_path:
        out = {**source, "starts": starts, "seed": seed, "max_steps": max_steps, **res.summary(), "wall_s": res.wall_s, "paper_configurations": paper,
               "records": res.records}
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(out, indent=1))
        print(f"wrote {json_path}")
    return 0


RANDOM_TARGET_CONTROLLERS = ("policy", "gjm-dls", "dls-limits", "dls-barrier")
"""``--controller`` with ``--targets random`` when none is given: the model and the classical controllers
but those that roll candidates out on the plant model (``dls-lookahead``, ``dls-lookahead-long``,
``dls-plan``: 4–100 times slower; name one to run it)."""


def _plan(plan: PlanConfig | None) -> PlanConfig:
    from runtime.planner import PlanConfig

    return PlanConfig() if plan is None else plan


def _plan_record(name: str, plan: PlanConfig | None) -> dict[str, Any]:
    """:meth:`PlanConfig.to_record` for ``dls-plan`` (what its figures depend on), ``{}`` for the others."""
    return _plan(plan).to_record() if name == "dls-plan" else {}


def _plan_note(name: str, plan: PlanConfig | None) -> str:
    if name != "dls-plan":
        return ""
    settings = _plan(plan)
    bound = "" if settings.max_base_turn is None else f", base turn <= {math.degrees(settings.max_base_turn):g} deg"
    via = "" if not settings.via_seeds else f" and {settings.via_seeds} through a via point"
    ranked = "" if settings.ranker is None else (f", kept by the ranker {settings.ranker} from {settings.proposals} "
                                                 "times as many proposals")
    return f" ({settings.seeds} plans per run{via}{ranked}, plan objective {settings.objective}{bound})"


def _classical(name: str, env_cfg: EnvConfig, plan: PlanConfig | None = None) -> PolicyFn:
    from validation.pipeline import make_rate_policy

    rates = make_rate_policy(name, env_cfg.qdot_max, env_cfg.dt, plan=_plan(plan))
    return lambda obs: rates(np.asarray(obs, dtype=float))


def evaluate_random_targets(model: str | None, episodes: int, seed: int, json_path: str | None,
                            max_steps: int = 8000, controllers: Sequence[str] = RANDOM_TARGET_CONTROLLERS,
                            starts: str = "random", plot_path: str | None = None, plan: PlanConfig | None = None) -> int:
    """Run ``controllers`` (raw: no estimator, no safety filter) on ``episodes`` held-out (start, target)
    pairs of seed ``seed`` (:func:`training.evaluate.held_out_pairs`: starts of the set ``starts``) in
    the model's reach domain (the declared :data:`plant.domain.DEFAULT_DOMAIN` without ``policy``);
    print success per target depth and the trade-off against the domain's size (the success a domain
    ending at each depth of :func:`plant.domain.domain_sizes` would get, beside the share of random
    reachable targets it holds); with ``json_path``, write every controller's summary, depth table,
    trade-off and records there; with ``plot_path``, draw the trade-off
    (:func:`validation.plots.plot_domain_tradeoff`). ``plan``: :func:`evaluate_model`'s.

    Raises :class:`runtime.TargetOutsideDomain` when the model's domain does not hold the targets.
    """
    known = ("policy", *CLASSICAL_CONTROLLERS)
    unknown = sorted(set(controllers) - set(known))
    if unknown or not controllers:
        raise ValueError(f"controllers: expected some of {list(known)}, got {list(controllers)}")
    policy, model_file, domain, env_cfg = None, None, DEFAULT_DOMAIN, EnvConfig()
    if "policy" in controllers:
        model_file = resolve_model(model)
        print(f"ffsm evaluate: {model_file.describe()}", flush=True)
        policy = Policy(model_file.path)
        env_cfg = env_of(policy)
        if isinstance(policy.target_domain, ReachTarget):
            domain = policy.target_domain.domain
    env_cfg = replace(env_cfg, start_set=starts)
    start_q, targets = held_out_pairs(episodes, seed, domain, env_cfg)
    if policy is not None:
        policy.target_domain.check(targets.position, targets.direction)  # a single-target model refuses
    print(f"{episodes} held-out (start, target) pairs, seed {seed}, {starts} starts: {domain.describe_edge()}",
          flush=True)
    results = {}
    for name in controllers:
        act = policy.infer if name == "policy" and policy is not None else _classical(name, env_cfg, plan)
        results[name] = run_episodes(act, start_q, env_cfg, max_steps, progress=True, targets=targets)
    head = ("controller (raw)", "pairs", "success", "self-collision", "timeout",
            *(f"depth {label}" for label in DEPTH_LABELS))
    rows = []
    for name, res in results.items():
        cells = [_share_cell(b) for b in by_depth(res.records)]
        rows.append((name, str(res.episodes), f"{res.success_rate:.1%}", f"{res.collision_rate:.1%}",
                     f"{res.timeout_rate:.1%}", *cells))
    print(text_table(head, rows))
    edges = domain_sizes(domain)
    shares = random_target_share(edges, domain)
    sizes = [{"max_share": m, "random_target_share": float(sh)} for m, sh in zip(edges, shares, strict=True)]
    tradeoff = {name: by_domain_size(res.records, edges) for name, res in results.items()}
    print("\nthe trade-off against the domain's size (these pairs, those at most as deep as the edge):")
    print(text_table(("domain ends at depth", "random targets inside", *results),
                     [(f"{m:.3f}", f"{sh:.1%}", *(_share_cell(t[i]) for t in tradeoff.values()))
                      for i, (m, sh) in enumerate(zip(edges, shares, strict=True))]))
    if plot_path:
        from validation.plots import plot_domain_tradeoff

        print(f"wrote {plot_domain_tradeoff(plot_path, sizes, tradeoff, episodes, seed)}")
    if json_path:
        out = {"model": None if model_file is None else str(model_file.path),
               "model_sha256": None if model_file is None else model_file.sha256, "seed": seed, "starts": starts,
               "targets": "random", "target_domain": domain.to_json(), "max_steps": max_steps,
               "domain_sizes": sizes,
               "controllers": {name: {**_plan_record(name, plan), **res.summary(), "by_depth": by_depth(res.records),
                                      "by_domain_size": tradeoff[name], "wall_s": res.wall_s,
                                      "records": res.records} for name, res in results.items()}}
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(out, indent=1))
        print(f"wrote {json_path}")
    return 0
