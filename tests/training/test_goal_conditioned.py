"""Goal-conditioned training: ``--targets domain`` draws each episode's target from the reach domain,
evaluates on held-out (start, target) pairs and exports a model whose target domain is that domain."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import torch

from plant.domain import DEFAULT_DOMAIN, ReachDomain
from runtime import Policy
from runtime.policy import ReachTarget, SingleTarget
from training.cli import config_overrides, register
from training.config import preset
from training.export import export_actor, export_run
from training.train import Trainer, train

torch.set_num_threads(1)


def _tiny(**kw):
    base = dict(num_envs=4, hidden=32, buffer_size=5000, batch_size=16, learning_starts=200, total_steps=600,
                pretrain_actor_updates=10, pretrain_critic_updates=10, eval_every_steps=400, eval_episodes=3,
                eval_max_steps=20, checkpoint_every_steps=10**9, max_episode_steps=50, updates_per_step=0.5)
    return preset("fast", **(base | kw))


def _parse(*argv: str):
    parser = argparse.ArgumentParser(prog="ffsm")
    register(parser.add_subparsers(dest="command"))
    return parser.parse_args(["train", "--out", "run", *argv])


def test_the_flags_switch_the_env_to_the_domain() -> None:
    args = _parse("--targets", "domain", "--target-max-share", "0.9")
    cfg = preset(args.preset, **config_overrides(args))
    env = cfg.env_config()
    assert cfg.targets == "domain" and env.target_sampling == "domain"
    assert env.target_domain == ReachDomain(max_share=0.9)
    assert preset("fast").env_config().target_domain is None  # the default stays the paper's target
    for bad in ("0", "1.5", "nan"):
        with pytest.raises(SystemExit):
            _parse("--target-max-share", bad)
    with pytest.raises(SystemExit):
        _parse("--targets", "anywhere")


def test_goal_conditioned_smoke_run_and_export(tmp_path) -> None:
    tr = train(_tiny(targets="domain"), tmp_path / "run", progress=False)
    assert tr.eval_targets is not None and DEFAULT_DOMAIN.contains(tr.eval_targets.position,
                                                                   tr.eval_targets.direction).all()
    batch = Trainer(_tiny(targets="domain"), tmp_path / "fresh").collector.env
    assert DEFAULT_DOMAIN.contains(batch.target_position, batch.target_direction).all()
    assert len(np.unique(batch.target_position[:, 0])) == batch.num_envs
    assert json.loads((tmp_path / "run" / "config.json").read_text())["targets"] == "domain"
    model = export_actor(tr.learner.actor, tmp_path / "goal.onnx", tr.cfg)
    policy = Policy(model)
    assert isinstance(policy.target_domain, ReachTarget) and policy.target_domain.domain == DEFAULT_DOMAIN
    single = export_actor(tr.learner.actor, tmp_path / "single.onnx", _tiny())
    assert isinstance(Policy(single).target_domain, SingleTarget)


def test_the_curriculum_grows_the_deepest_share_linearly() -> None:
    cfg = _tiny(targets="domain", target_max_share=0.9, target_share_start=0.7, target_curriculum_steps=1000)
    assert [cfg.target_share(s) for s in (0, 500, 1000, 5000)] == pytest.approx([0.7, 0.8, 0.9, 0.9])
    assert _tiny(targets="domain").target_share(0) == DEFAULT_DOMAIN.max_share  # no curriculum: the whole domain
    assert cfg.env_config().target_domain == ReachDomain(max_share=0.9)  # the declared domain is the whole one
    for bad in (dict(targets="paper", target_share_start=0.7),
                dict(targets="domain", target_max_share=0.8, target_share_start=0.85)):
        with pytest.raises(ValueError, match="target_share_start: a curriculum needs targets='domain'"):
            _tiny(**bad)
    with pytest.raises(ValueError, match="target_share_start: expected a finite number in \\(0, 1\\]"):
        _tiny(targets="domain", target_share_start=0.0)
    args = _parse("--targets", "domain", "--target-share-start", "0.7", "--target-curriculum-steps", "500000")
    assert preset(args.preset, **config_overrides(args)).target_share(250_000) == pytest.approx(
        0.7 + 0.5 * (DEFAULT_DOMAIN.max_share - 0.7))


def test_the_curriculum_draws_training_targets_inside_the_grown_share(tmp_path) -> None:
    cfg = _tiny(targets="domain", target_share_start=0.6, target_curriculum_steps=400, max_episode_steps=5,
                total_steps=10**6, learning_starts=10**6)
    tr = Trainer(cfg, tmp_path / "run")
    env = tr.collector.env
    deepest = []
    for _ in range(60):  # 240 env steps: the episodes of 5 steps reset 12 times each on the way
        tr.iteration()
        assert env.config.target_max_share == pytest.approx(cfg.target_share(tr.env_steps - cfg.num_envs))
        deepest.append(DEFAULT_DOMAIN.depth(env.target_position, env.target_direction).max())
    grown = [cfg.target_share(tr.env_steps - cfg.num_envs * (60 - i)) for i in range(60)]
    assert all(d <= g + 1e-9 for d, g in zip(deepest, grown, strict=True))
    assert max(deepest) > 0.6  # the share grew, and targets were drawn deeper than at the start
    assert DEFAULT_DOMAIN.depth(tr.eval_targets.position, tr.eval_targets.direction).max() > cfg.target_share(0)


def test_the_exported_evaluation_keeps_every_summary_and_no_records(tmp_path) -> None:
    tr = Trainer(_tiny(targets="domain"), tmp_path / "run")
    tr.evaluate()
    evaluation = {"model": str(tmp_path / "run" / "policy.onnx"), "seed": 30011, "records": [{"success": True}],
                  "controllers": {"policy": {"success_rate": 0.76, "records": [{"success": True}] * 3,
                                             "by_depth": [{"runs": 35, "success_rate": 1.0}]}}}
    (tmp_path / "eval.json").write_text(json.dumps(evaluation))
    model = export_run(tmp_path / "run", tmp_path / "goal.onnx", str(tmp_path / "eval.json"))
    assert Policy(model).evaluation == {"model": "policy.onnx", "seed": 30011, "controllers": {"policy": {
        "success_rate": 0.76, "by_depth": [{"runs": 35, "success_rate": 1.0}]}}}
