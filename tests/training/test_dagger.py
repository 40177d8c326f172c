"""DAgger onto dls-lookahead: the labels are the controller's own command, the rescaled actor
starts as the run it comes from, the fit learns the labels, the run resumes and exports like any run."""

import json
import re
import subprocess
import sys
from dataclasses import asdict, replace

import numpy as np
import onnxruntime as ort
import pytest
import torch

from plant.batch import EnvConfig, ManipulatorBatch
from plant.domain import sample_targets
from plant.observation import OBS_DIM, observation_slices
from plant.params import PAPER_STARTS
from training.config import RESIDUAL_LIMITS
from training.dagger import DaggerConfig, draw_tasks, fit, label, rescaled_actor, rollout, run_dagger
from training.export import export_actor, load_actor
from training.networks import make_actor
from validation.baselines import DlsLookahead

torch.set_num_threads(1)
S = observation_slices()
CFG = replace(RESIDUAL_LIMITS, residual_scale=0.2, targets="domain", starts="mixed")


def _obs(n: int, seed: int = 3) -> np.ndarray:
    env = ManipulatorBatch(n, replace(CFG.env_config(), target_sampling="fixed"), seed=seed)
    return env.reset()


def _run(tmp_path, trained: bool = True, weight: float = 0.05):
    """A residual run folder whose actor has a non-zero correction (weights of std ``weight``)."""
    actor = make_actor(CFG, OBS_DIM, 7, CFG.env_config().qdot_max)
    if trained:
        g = torch.Generator().manual_seed(0)
        with torch.no_grad():
            for p in actor.net.parameters():
                p.copy_(torch.randn(p.shape, generator=g) * weight)
    run = tmp_path / "init"
    run.mkdir()
    torch.save({"config": asdict(CFG), "actor": actor.state_dict()}, run / "best_actor.pt")
    return run, actor


def test_labels_are_dls_lookahead_replanned_at_each_state_in_any_number_of_processes():
    obs = _obs(6)
    want = DlsLookahead(replan_steps=1)(obs)
    np.testing.assert_allclose(label(obs, workers=1), want, atol=1e-6)
    np.testing.assert_allclose(label(obs, workers=2), want, atol=1e-6)
    lim = CFG.env_config().qdot_max
    assert np.all(np.abs(want) <= lim + 1e-9)


def test_rescaled_actor_starts_as_the_run_it_comes_from(tmp_path):
    _, actor = _run(tmp_path, weight=0.02)  # small corrections: tanh is near its linear part
    new, cfg = rescaled_actor(actor, CFG, 1.0)
    assert cfg.residual_scale == 1.0 and new.residual is not None and new.residual.scale == 1.0
    obs = torch.as_tensor(_obs(32), dtype=torch.float32)
    with torch.no_grad():
        a, b = actor(obs).numpy(), new(obs).numpy()
        corr = np.abs(a - obs[:, S["dls_rates"]].numpy()).max()
    assert corr > 1e-4  # the correction is not trivially zero
    assert np.abs(a - b).max() < 0.05 * corr  # tanh(x)·0.2 against tanh(0.2 x): equal to first order
    with pytest.raises(ValueError, match="not a residual actor"):
        rescaled_actor(make_actor(replace(CFG, residual=False), OBS_DIM, 7, 0.15), CFG, 1.0)


def test_fit_learns_labels_beyond_the_old_bound(tmp_path):
    """A correction of half the limit (more than the 0.2 bound of the run it starts from) is learned."""
    _, actor = _run(tmp_path, trained=False)
    new, _ = rescaled_actor(actor, CFG, 1.0)
    obs = _obs(256, seed=5).astype(np.float32)
    new.normalizer.fit(torch.as_tensor(obs))
    lim = 0.15
    want = np.clip(obs[:, S["dls_rates"]] + 0.5 * lim * np.sign(obs[:, S["joint_angles"]]), -lim, lim)
    mse = fit(new, obs, want, DaggerConfig(fit_steps=2000, batch_size=64, lr=3e-3), np.random.default_rng(0))
    with torch.no_grad():
        got = new(torch.as_tensor(obs)).numpy()
    assert mse < 0.02
    assert np.abs(got - want).mean() / lim < 0.1


def test_tasks_split_the_starts_between_the_paper_target_and_the_domain_by_share():
    env_cfg = CFG.env_config()
    rng = np.random.default_rng(0)
    paper, domain, targets = draw_tasks(40, rng, env_cfg, 1.0)
    assert paper.shape == (40, 7) and domain.shape == (0, 7) and targets is None
    paper, domain, targets = draw_tasks(40, rng, env_cfg, 0.0)
    assert len(paper) == 0 and len(domain) == 40 and len(targets.position) == 40
    assert env_cfg.target_domain.contains(targets.position, targets.direction).all()
    paper, domain, targets = draw_tasks(400, rng, env_cfg, 0.5)
    assert 150 < len(paper) < 250 and len(paper) + len(domain) == 400 == len(paper) + len(targets.position)
    paper, domain, targets = draw_tasks(10, rng, replace(env_cfg, target_sampling="fixed"), 0.0)
    assert len(paper) == 10 and targets is None  # no domain: the paper's target


def test_rollout_keeps_one_state_in_every_while_an_episode_runs():
    env_cfg = CFG.env_config()
    q = np.zeros((3, 7))

    def hold(o):
        return np.zeros((len(o), 7))

    obs, res = rollout(hold, q, None, env_cfg, 40, 5, np.random.default_rng(0))
    assert obs.shape == (3 * 8, OBS_DIM)
    assert res.episodes == 3 and res.success_rate == 0.0 and res.collision_rate == 0.0
    np.testing.assert_allclose(obs[:, S["joint_angles"]], 0.0)  # holding: every kept state is the start
    start = np.asarray(PAPER_STARTS["table3-test1"], float)[None]
    obs, res = rollout(lambda o: o[:, S["dls_rates"]], start, None, EnvConfig(dls_feature="dls-limits"), 3000, 1,
                       np.random.default_rng(0))
    assert res.success_rate == 1.0 and len(obs) == res.records[0]["steps"]  # recording stops at the success
    t = sample_targets(2, np.random.default_rng(1), CFG.env_config().target_domain)
    obs, res = rollout(hold, np.zeros((2, 7)), t, env_cfg, 10, 1, np.random.default_rng(0))
    np.testing.assert_allclose(obs[:2, S["target_position"]], t.position, atol=1e-9)  # step 0 of each
    assert [r["target_position"] for r in res.records] == t.position.tolist()


def test_dagger_run_resumes_and_exports_an_onnx_graph_equal_to_its_actor(tmp_path):
    run, _ = _run(tmp_path)
    cfg = DaggerConfig(iterations=1, episodes=3, max_steps=40, label_every=10, fit_steps=20, workers=1)
    out = tmp_path / "dagger"
    log = run_dagger(run / "best_actor.pt", out, replace(cfg, iterations=0), progress=False)
    assert [e["iteration"] for e in log["iterations"]] == [0]
    assert log["iterations"][0]["labels"] == 3 * 4  # no episode ends in 40 steps: 4 labels each
    log = run_dagger(run / "best_actor.pt", out, cfg, resume=True, progress=False)
    assert [e["iteration"] for e in log["iterations"]] == [0, 1]
    assert log["iterations"][1]["data"] == 12 + log["iterations"][1]["labels"]
    assert json.loads((out / "dagger.json").read_text()) == log
    data = np.load(out / "dagger-data.npz")
    assert data["obs"].shape == (log["iterations"][1]["data"], OBS_DIM)
    actor, tcfg = load_actor(out)
    assert tcfg.residual_scale == 1.0 and (out / "actor-iter0.pt").exists()
    onnx = export_actor(actor, tmp_path / "p.onnx", tcfg)
    obs = _obs(16).astype(np.float32)
    sess = ort.InferenceSession(str(onnx), providers=["CPUExecutionProvider"])
    got = sess.run(None, {sess.get_inputs()[0].name: obs})[0]
    with torch.no_grad():
        np.testing.assert_allclose(got, actor(torch.as_tensor(obs)).numpy(), atol=1e-5)


@pytest.mark.parametrize(("field", "value", "expected"), [
    ("iterations", -1, "an integer >= 0"), ("episodes", 0, "an integer >= 1"), ("label_every", 2.5, "an integer"),
    ("paper_share", 1.5, "in [0, 1]"), ("residual_scale", 0.0, "> 0"), ("barrier_fade", -0.01, ">= 0"),
    ("lr", float("nan"), "a finite number"), ("seed", -1, "an integer >= 0"), ("workers", True, "an integer")])
def test_config_names_the_field_and_its_range(field, value, expected):
    with pytest.raises(ValueError, match=rf"^{field}: expected .*{re.escape(expected)}"):
        DaggerConfig(**{field: value})


def test_cli_names_what_is_wrong(tmp_path):
    def ffsm(*a):
        return subprocess.run([sys.executable, "-m", "ffsm", "dagger", *a], capture_output=True, text=True)

    r = ffsm("--init", str(tmp_path), "--out", str(tmp_path / "o"))
    assert r.returncode != 0 and "--init" in r.stderr and "best_actor.pt" in r.stderr
    r = ffsm("--init", str(tmp_path), "--out", str(tmp_path / "o"), "--paper-share", "2")
    assert r.returncode != 0 and "--paper-share" in r.stderr
    plain = tmp_path / "plain"
    plain.mkdir()
    cfg = replace(CFG, residual=False)
    torch.save({"config": asdict(cfg), "actor": make_actor(cfg, OBS_DIM, 7, 0.15).state_dict()}, plain / "best_actor.pt")
    r = ffsm("--init", str(plain), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "--init" in r.stderr and "residual" in r.stderr and "Traceback" not in r.stderr


def test_barrier_fade_gives_the_feature_itself_at_the_barrier_in_torch_and_onnx(tmp_path):
    """With ``residual_barrier_fade`` the correction is zero where d_min is at the feature's barrier
    (0.12 m) or closer, full beyond the band, linear between; the exported graph does the same."""
    _, actor = _run(tmp_path, weight=0.3)
    new, cfg = rescaled_actor(actor, CFG, 1.0, barrier_fade=0.05)
    assert cfg.residual_barrier_fade == 0.05 and new.residual.barrier_distance == pytest.approx(0.12)
    obs = _obs(64, seed=6).astype(np.float32)
    d = np.linspace(0.08, 0.25, 64, dtype=np.float32)
    obs[:, S["d_min"]] = d[:, None]
    with torch.no_grad():
        out = new(torch.as_tensor(obs)).numpy()
        free, _ = rescaled_actor(actor, CFG, 1.0)
        unfaded = free(torch.as_tensor(obs)).numpy()
    base = obs[:, S["dls_rates"]]
    at = d <= 0.12
    np.testing.assert_array_equal(out[at], np.clip(base[at], -0.15, 0.15))
    beyond = d >= 0.17 + 1e-6
    np.testing.assert_allclose(out[beyond], unfaded[beyond], atol=1e-7)
    mid = ~at & ~beyond
    g = (d[mid] - 0.12) / 0.05
    inside = np.all(np.abs(unfaded[mid]) < 0.15 - 1e-4, axis=1)  # rows the clip does not touch
    np.testing.assert_allclose(out[mid][inside], (base[mid] + g[:, None] * (unfaded[mid] - base[mid]))[inside],
                               atol=1e-6)
    assert np.abs(unfaded[mid] - base[mid]).max() > 1e-3
    onnx = export_actor(new, tmp_path / "b.onnx", cfg)
    sess = ort.InferenceSession(str(onnx), providers=["CPUExecutionProvider"])
    np.testing.assert_allclose(sess.run(None, {sess.get_inputs()[0].name: obs})[0], out, atol=1e-6)
    with pytest.raises(ValueError, match="residual_barrier_fade"):
        replace(CFG, residual_barrier_fade=-0.1)
