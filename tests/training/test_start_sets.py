"""``ffsm train --starts SET``: the training episodes and the held-out evaluation during training start
from one of the hard start sets of :mod:`plant.starts`."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
import torch

from plant import starts
from training.cli import config_overrides, register
from training.config import TrainConfig, preset
from training.train import Trainer

torch.set_num_threads(1)


def _parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="ffsm")
    register(parser.add_subparsers(dest="command"))
    return parser.parse_args(["train", "--out", "run", *argv])


def test_the_flag_sets_the_start_set_of_training_and_of_its_evaluation() -> None:
    cfg = preset("residual", **config_overrides(_parse("--starts", "near-collision")))
    assert cfg.starts == "near-collision"
    assert cfg.env_config().start_set == "near-collision" and cfg.eval_env_config().start_set == "near-collision"
    assert preset("residual").env_config().start_set == "random"  # the default is unchanged
    with pytest.raises(SystemExit):
        _parse("--starts", "anywhere")
    with pytest.raises(ValueError, match="starts"):
        TrainConfig(starts="anywhere")


def test_a_near_collision_run_starts_and_evaluates_near_collision(tmp_path) -> None:
    tiny = dict(num_envs=4, hidden=32, buffer_size=5000, batch_size=16, learning_starts=200, total_steps=200,
                pretrain_actor_updates=0, pretrain_critic_updates=0, eval_episodes=6, eval_max_steps=20,
                checkpoint_every_steps=10**9, max_episode_steps=50)
    trainer = Trainer(preset("fast", starts="near-collision", **tiny), tmp_path / "run")
    near = starts.START_DISTRIBUTIONS["near-collision"]
    for q in (trainer.collector.env.state.joint_angles, trainer.eval_starts):
        assert np.asarray(q).shape[1] == 7 and near.keep(np.asarray(q)).all()
        assert (np.abs(np.asarray(q)) > np.pi / 2).any(axis=1).all()  # which no start of the default ±π/2 set has
