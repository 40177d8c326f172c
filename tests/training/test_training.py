"""Smoke training, exact resume, ONNX export with parity, and the shipped model's metadata."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from plant import model_format as mf
from plant.observation import OBS_DIM, OBSERVATION_LAYOUT
from training.config import PAPER, preset
from training.export import export_actor
from training.networks import Actor
from training.train import Trainer, train

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "models" / "policy.onnx"


def _tiny(**kw):
    base = dict(num_envs=4, hidden=32, buffer_size=5000, batch_size=16, learning_starts=200, total_steps=600,
                pretrain_actor_updates=10, pretrain_critic_updates=10, eval_every_steps=400, eval_episodes=3,
                eval_max_steps=20, checkpoint_every_steps=10**9, max_episode_steps=50, updates_per_step=0.5)
    base.update(kw)
    return preset("fast", **base)


@pytest.mark.parametrize("reward", ["apf", "potential"])
def test_smoke_training_both_rewards(tmp_path, reward):
    tr = train(_tiny(reward=reward), tmp_path / reward, progress=False)
    assert tr.env_steps >= 600 and tr.learner.num_updates > 100
    assert (tmp_path / reward / "config.json").exists()
    rows = [json.loads(line) for line in (tmp_path / reward / "episodes.jsonl").read_text().splitlines()]
    assert rows and {"return", "success", "self_collision", "final_d_et", "final_a_et_deg", "steps"} <= set(rows[0])
    evals = (tmp_path / reward / "eval.jsonl").read_text().splitlines()
    assert len(evals) >= 1 and "success_rate" in json.loads(evals[0])
    # The learner's statistics since the previous evaluation travel with each evaluation.
    last = json.loads(evals[-1])
    for key in ("critic_loss", "q_mean", "actor_loss", "bc_loss"):
        assert np.isfinite(last[key]), key
    assert last["critic_loss"] >= 0 and last["bc_loss"] >= 0
    assert (tmp_path / reward / "best_actor.pt").exists()


def test_plots_of_a_run(tmp_path):
    from training.plots import plot_runs

    train(_tiny(), tmp_path / "run", progress=False)
    paths = plot_runs([str(tmp_path / "run")], str(tmp_path / "plots"))
    assert sorted(p.name for p in paths) == ["episode_reward.png", "held_out_eval.png", "self_collision.png",
                                             "success_rate.png"]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in paths)


def test_smoke_training_paper_preset_cli(tmp_path):
    """The paper preset (plain DDPG, random warm-up) runs through the CLI."""
    out = tmp_path / "paper"
    cmd = [sys.executable, "-m", "ffsm", "train", "--preset", "paper", "--out", str(out), "--no-progress",
           "--total-steps", "300", "--set", "learning_starts=100", "--set", "hidden=16", "--set", "eval_episodes=2",
           "--set", "eval_max_steps=10", "--set", "max_episode_steps=40"]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert json.loads(res.stdout.strip().splitlines()[-1])["env_steps"] >= 300


def test_paper_preset_is_the_papers_settings():
    assert PAPER.hidden == 200 and PAPER.actor_lr == PAPER.critic_lr == 1e-3
    assert PAPER.buffer_size == 80_000 and PAPER.batch_size == 32 and PAPER.learning_starts == 80_000
    assert PAPER.max_episode_steps == 8000 and PAPER.max_episodes == 5000
    assert not PAPER.twin_critics and PAPER.policy_delay == 1 and PAPER.target_policy_noise == 0
    assert PAPER.teacher == "none" and PAPER.bc_weight_start == PAPER.bc_weight_end == 0


def _params(tr):
    ln = tr.learner
    nets = (ln.actor, ln.actor_target, ln.critics, ln.critic_targets)
    return torch.cat([p.detach().flatten() for net in nets for p in net.parameters()])


def test_resume_gives_the_same_next_update(tmp_path):
    cfg = _tiny(total_steps=10**6, eval_every_steps=10**9)
    a = Trainer(cfg, tmp_path / "run")
    while a.env_steps < 400:
        a.iteration()
    a.save()
    b = Trainer(cfg, tmp_path / "run")
    b.load()
    assert torch.equal(_params(a), _params(b))
    for _ in range(3):
        a.iteration()
        b.iteration()
    assert a.learner.num_updates == b.learner.num_updates
    assert torch.equal(_params(a), _params(b))
    assert a.update_means.pop() == b.update_means.pop()
    np.testing.assert_array_equal(a.collector.obs, b.collector.obs)


def test_resume_refuses_another_config(tmp_path):
    cfg = _tiny()
    a = Trainer(cfg, tmp_path / "run")
    a.iteration()
    a.save()
    b = Trainer(_tiny(gamma=0.9), tmp_path / "run")
    with pytest.raises(ValueError, match="another config"):
        b.load()


def _random_actor():
    torch.manual_seed(0)
    actor = Actor(OBS_DIM, 7, 64, 0.15, 10.0)
    with torch.no_grad():
        actor.normalizer.mean.normal_()
        actor.normalizer.std.uniform_(0.5, 2.0)
    return actor


@pytest.mark.parametrize("batch", [1, 64])
def test_export_parity(tmp_path, batch):
    actor = _random_actor()
    path = export_actor(actor, tmp_path / "p.onnx", preset("fast"))
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(batch)
    obs = rng.normal(size=(1024, OBS_DIM)).astype(np.float32)
    obs[::4] *= 100.0  # out of distribution: far outside the normaliser's range
    for i in range(0, 1024, batch):
        x = obs[i:i + batch]
        got = sess.run(None, {mf.INPUT_NAME: x})[0]
        want = actor(torch.from_numpy(x)).detach().numpy()
        np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)


def test_export_is_one_file_with_metadata(tmp_path):
    path = export_actor(_random_actor(), tmp_path / "p.onnx", preset("fast"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.onnx"]
    model = onnx.load(str(path))
    onnx.checker.check_model(model, full_check=True)
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 18
    meta = {p.key: p.value for p in model.metadata_props}
    for key in mf.REQUIRED_KEYS + (mf.KEY_TRAINING_CONFIG, mf.KEY_GIT_COMMIT, mf.KEY_EVALUATION, mf.KEY_MODEL_VERSION):
        assert key in meta
    assert json.loads(meta[mf.KEY_TRAINING_CONFIG])["preset"] == "fast"
    # No source locations of the exporting machine travel with the model.
    assert all(len(node.metadata_props) == 0 for node in model.graph.node)
    assert b"training/networks.py" not in path.read_bytes()
    dim = model.graph.input[0].type.tensor_type.shape.dim
    assert dim[0].dim_param and dim[1].dim_value == OBS_DIM


def test_shipped_model_matches_the_env_layout():
    meta = {p.key: p.value for p in onnx.load(str(SHIPPED)).metadata_props}
    assert json.loads(meta[mf.KEY_OBSERVATION_LAYOUT]) == [list(r) for r in OBSERVATION_LAYOUT]
    assert float(meta[mf.KEY_ACTION_LIMIT]) == 0.15 and float(meta[mf.KEY_DT]) == 0.03
    assert meta[mf.KEY_FORMAT_VERSION] == mf.FORMAT_VERSION
    cfg = json.loads(meta[mf.KEY_TRAINING_CONFIG])
    assert cfg["preset"] == "residual-limits" and cfg["reward"] == "apf" and cfg["targets"] == "domain"
