"""A policy trained at a non-default joint-rate limit carries that limit, and the observation
parameters built with it, through its ONNX file into the runtime's observation."""

import json

import numpy as np
import pytest
import torch

from plant import model_format as mf
from plant.dynamics import PlantState
from plant.observation import observation_slices
from plant.params import PAPER_BASE_POSITION, PAPER_STARTS
from runtime import Controller, Policy
from training.config import preset
from training.export import export_run
from training.train import train

torch.set_num_threads(1)

QDOT_MAX = 0.05


def _tiny(**kw):
    base = dict(num_envs=4, hidden=32, buffer_size=5000, batch_size=16, learning_starts=200, total_steps=400,
                pretrain_actor_updates=10, pretrain_critic_updates=10, eval_every_steps=10**9, eval_episodes=2,
                eval_max_steps=10, checkpoint_every_steps=10**9, max_episode_steps=50, updates_per_step=0.5)
    base.update(kw)
    return preset("fast", **base)


@pytest.fixture(scope="module")
def slow_policy(tmp_path_factory):
    """A tiny policy trained for a few hundred steps at 0.05 rad/s, exported; (trainer, Policy)."""
    root = tmp_path_factory.mktemp("qdot")
    tr = train(_tiny(qdot_max=QDOT_MAX), root / "run", progress=False)
    return tr, Policy(export_run(root / "run", root / "policy.onnx"))


def test_training_runs_at_the_configured_rate_limit(slow_policy):
    tr, _ = slow_policy
    assert tr.env_cfg.qdot_max == tr.collector.env.config.qdot_max == QDOT_MAX
    n = tr.buffer.size
    assert n >= 400
    assert np.abs(tr.buffer.action[:n]).max() <= QDOT_MAX * (1 + 1e-6)
    assert np.abs(tr.buffer.teacher_action[:n]).max() <= QDOT_MAX * (1 + 1e-6)
    # The env's dls_rates feature is built at the env's limit, and the teacher saturates it.
    dls = tr.buffer.obs[:n, observation_slices()["dls_rates"]]
    assert np.abs(dls).max() == pytest.approx(QDOT_MAX, rel=1e-6)
    assert float(tr.learner.actor.action_limit) == pytest.approx(QDOT_MAX)


def test_the_model_file_records_the_rate_limit(slow_policy):
    tr, pol = slow_policy
    assert pol.action_limit == QDOT_MAX
    params = json.loads(pol.metadata[mf.KEY_OBSERVATION_PARAMS])
    assert params["dls"]["qdot_max"] == QDOT_MAX
    assert pol.observation_params == tr.env_cfg.observation_params
    assert pol.observation_params.dls.qdot_max == QDOT_MAX
    assert json.loads(pol.metadata[mf.KEY_TRAINING_CONFIG])["qdot_max"] == QDOT_MAX
    assert pol.metadata[mf.KEY_FORMAT_VERSION] == mf.FORMAT_VERSION == "2"


def test_the_runtime_observation_uses_the_models_rate_limit(slow_policy):
    """For a far-away target the DLS command saturates: its peak is the model's limit (not 0.15)."""
    _, pol = slow_policy
    starts = np.array(list(PAPER_STARTS.values()))
    state = PlantState.at_rest(starts, PAPER_BASE_POSITION)
    res = Controller(pol).act(state)
    assert np.all(res.d_et > 1.0)  # far from the target: the unscaled DLS rates exceed 0.15 rad/s
    dls = res.observation[:, observation_slices()["dls_rates"]]
    np.testing.assert_allclose(np.abs(dls).max(-1), QDOT_MAX, rtol=1e-9)
    assert np.abs(res.proposed).max() <= QDOT_MAX * (1 + 1e-6)
