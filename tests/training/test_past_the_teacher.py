"""The levers that let the student pass its teacher and converge: the residual actor (in the ONNX
graph too), the Q-filtered demonstration term, n-step returns, the range checks of the config,
and the settle measurement."""

import copy
import math
from dataclasses import replace

import numpy as np
import onnxruntime as ort
import pytest
import torch
from torch import nn

from plant import model_format as mf
from plant.batch import EnvConfig, ManipulatorBatch
from plant.observation import OBS_DIM, observation_slices
from plant.params import PAPER_STARTS
from training.config import RESIDUAL, TrainConfig, preset
from training.evaluate import settle
from training.export import export_actor
from training.learner import Learner
from training.networks import Actor, ResidualSpec, make_actor
from training.replay import Batch, ReplayBuffer
from training.train import Trainer

torch.set_num_threads(1)
S = observation_slices()
LIM = 0.15


def _env_obs(n: int = 32, seed: int = 4) -> tuple[np.ndarray, np.ndarray]:
    env = ManipulatorBatch(n, EnvConfig(), seed=seed)
    obs = env.reset().astype(np.float32)
    return obs, env.derived["dls_rates"]


def _trained_looking(actor: Actor, seed: int = 0) -> Actor:
    """Random weights everywhere (the last layer too) and a non-trivial normaliser."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in actor.net.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.3)
        actor.normalizer.mean.normal_(generator=g)
        actor.normalizer.std.uniform_(0.5, 2.0, generator=g)
    return actor


def test_residual_actor_starts_at_the_dls_command():
    actor = make_actor(RESIDUAL, OBS_DIM, 7, LIM)
    obs, dls = _env_obs()
    out = actor(torch.from_numpy(obs)).detach().numpy()
    np.testing.assert_allclose(out, dls, atol=1e-7, rtol=0)
    assert make_actor(preset("fast"), OBS_DIM, 7, LIM).residual is None


def test_residual_limits_actor_starts_as_its_teacher_and_the_collector_reuses_the_feature():
    """``residual-limits``: the observation's ``dls_rates`` is the ``dls-limits`` command, so the untrained
    actor commands exactly what the teacher commands (near the joint limits and close link pairs too),
    and the teacher the collector labels with is that feature, equal to the controller called afresh."""
    from plant.controllers import dls_limits_rates
    from training.collector import Teacher
    from training.config import RESIDUAL_LIMITS

    cfg = RESIDUAL_LIMITS
    env_cfg = replace(cfg.env_config(), start_set="mixed")
    env = ManipulatorBatch(64, env_cfg, seed=7)
    obs = env.reset().astype(np.float32)
    teacher = Teacher.from_config(cfg, env_cfg)
    labels = teacher.act(env)
    fresh = dls_limits_rates(env.kin, env.state.joint_angles, env.target_position, env.target_direction,
                             teacher.limits, env.params)
    np.testing.assert_allclose(labels, fresh, atol=1e-12, rtol=0)
    actor = make_actor(cfg, OBS_DIM, 7, LIM)
    np.testing.assert_allclose(actor(torch.from_numpy(obs)).detach().numpy(), labels, atol=1e-7, rtol=0)
    plain = ManipulatorBatch(64, replace(env_cfg, dls_feature="dls"), seed=7)
    plain.reset()
    assert np.abs(plain.derived["dls_rates"] - labels).max() > 1e-2  # the two features really differ there


def test_residual_correction_is_bounded_and_fades_quadratically_at_the_target():
    spec = ResidualSpec(scale=0.5, fade_distance=0.05, fade_angle=math.radians(1.0))
    actor = Actor(OBS_DIM, 7, 16, LIM, 10.0, spec)
    bias = torch.tensor([0.3, -0.6, 1.0, 0.0, -2.0, 0.1, 0.5])
    with torch.no_grad():
        actor.net[-1].bias.copy_(bias)  # the correction is 0.5 · L · tanh(bias), times the fade
    obs, _ = _env_obs(4)
    obs[:, S["dls_rates"]] = 0.01
    full = 0.01 + 0.5 * LIM * torch.tanh(bias).numpy()
    cases = {(1.0, 0.5): 1.0, (0.0, 0.0): 0.0, (0.01, 0.0): 0.2**2, (0.01, math.radians(0.3)): 0.5**2}
    for (d_et, a_et), fade in cases.items():
        o = obs.copy()
        o[:, S["d_et"]], o[:, S["a_et"]] = d_et, a_et
        out = actor(torch.from_numpy(o)).detach().numpy()
        want = np.clip(0.01 + fade * (full - 0.01), -LIM, LIM)
        np.testing.assert_allclose(out, np.broadcast_to(want, out.shape), rtol=1e-5, atol=1e-7)
    o = obs.copy()
    o[:, S["dls_rates"]] = LIM  # the command at the limit: the sum is clipped to it
    assert float(actor(torch.from_numpy(o)).detach().max()) == np.float32(LIM)


@pytest.mark.parametrize("fade", [False, True])
def test_residual_actor_exports_to_one_onnx_graph_equal_to_torch(tmp_path, fade):
    cfg = replace(RESIDUAL, residual_fade_distance=0.05 if fade else 0.0,
                  residual_fade_angle=0.0175 if fade else 0.0)
    actor = _trained_looking(make_actor(cfg, OBS_DIM, 7, LIM))
    path = export_actor(actor, tmp_path / "p.onnx", cfg)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == [mf.INPUT_NAME]
    obs, _ = _env_obs(256)
    rng = np.random.default_rng(1)
    obs[::3] += rng.normal(size=obs[::3].shape).astype(np.float32) * 5.0  # off the training distribution
    obs[::7, S["d_et"]] = 0.0
    obs[::7, S["a_et"]] = 0.0  # at the target: the fade's zero
    got = sess.run(None, {mf.INPUT_NAME: obs})[0]
    want = actor(torch.from_numpy(obs)).detach().numpy()
    # 1e-5 rad/s, the export's contract (README): float32 GEMMs of onnxruntime and torch round differently by
    # CPU (2.8e-6 measured on an AMD EPYC for these off-distribution inputs, whose pre-activations are large)
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)
    assert np.abs(want - obs[:, S["dls_rates"]]).max() > 1e-3  # the correction is really there


def test_export_fades_widen_the_residual_fades_and_record_both(tmp_path, capsys):
    """``ffsm export --target-fade 0.05 2``: the graph is the trained weights with the correction fading
    over 2° instead of 1° (equal to that torch actor, and to the trained one wherever both fades are 1),
    the metadata's training config rebuilds it, ``ffsm.export_overrides`` records both fades;
    ``--barrier-fade`` makes the output the DLS command at the barrier; a non-residual run is refused
    with a message naming the flag."""
    import json
    from dataclasses import asdict

    from ffsm.cli import main

    cfg = replace(RESIDUAL, residual_fade_distance=0.05, residual_fade_angle=math.radians(1.0))
    actor = _trained_looking(make_actor(cfg, OBS_DIM, 7, LIM))
    run = tmp_path / "run"
    run.mkdir()
    torch.save({"actor": actor.state_dict(), "eval": {}, "config": asdict(cfg)}, run / "best_actor.pt")
    out = tmp_path / "wide.onnx"
    assert main(["export", "--run", str(run), "--out", str(out), "--target-fade", "0.05", "2"]) == 0
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    meta = sess.get_modelmeta().custom_metadata_map
    assert json.loads(meta[mf.KEY_EXPORT_OVERRIDES]) == {
        "residual_fade_distance": [0.05, 0.05], "residual_fade_angle": [math.radians(1.0), math.radians(2.0)]}
    wide_cfg = TrainConfig.from_dict(json.loads(meta[mf.KEY_TRAINING_CONFIG]))
    assert wide_cfg == replace(cfg, residual_fade_angle=math.radians(2.0))
    wide = make_actor(wide_cfg, OBS_DIM, 7, LIM)
    wide.load_state_dict(actor.state_dict())
    obs, _ = _env_obs(64)
    obs[:32, S["d_et"]], obs[:32, S["a_et"]] = 0.01, math.radians(1.2)  # inside the 2° fade, outside the 1° one
    got = sess.run(None, {mf.INPUT_NAME: obs})[0]
    np.testing.assert_allclose(got, wide(torch.from_numpy(obs)).detach().numpy(), atol=1e-5, rtol=0)
    trained = actor(torch.from_numpy(obs)).detach().numpy()
    far = (obs[32:, S["d_et"]][:, 0] > 0.05) | (obs[32:, S["a_et"]][:, 0] > math.radians(2.0))
    assert far.any()
    np.testing.assert_allclose(got[32:][far], trained[32:][far], atol=1e-5, rtol=0)  # both fades are 1 there
    # Near the target the correction is (0.2 + 0.6)² = 0.64 of the trained one's.
    dls = obs[:32, S["dls_rates"]]
    inside = (np.abs(trained[:32]) < LIM - 1e-4) & (np.abs(got[:32]) < LIM - 1e-4)  # left alone by the output clip
    assert inside.sum() > 32
    np.testing.assert_allclose((got[:32] - dls)[inside], 0.64 * (trained[:32] - dls)[inside], atol=2e-5, rtol=0)
    # --barrier-fade 0.02: at d_min = d_safe + d_margin the output is the feature, 0.01 m above it half the correction.
    bar = tmp_path / "bar.onnx"
    assert main(["export", "--run", str(run), "--out", str(bar), "--barrier-fade", "0.02"]) == 0
    bsess = ort.InferenceSession(str(bar), providers=["CPUExecutionProvider"])
    assert json.loads(bsess.get_modelmeta().custom_metadata_map[mf.KEY_EXPORT_OVERRIDES]) == {
        "residual_barrier_fade": [0.0, 0.02]}
    o = obs.copy()
    o[:, S["d_et"]], o[:, S["a_et"]] = 1.0, 1.0                     # the target fade is 1
    o[:32, S["d_min"]] = cfg.teacher_d_safe + cfg.teacher_d_margin
    o[32:, S["d_min"]] = cfg.teacher_d_safe + cfg.teacher_d_margin + 0.01
    got = bsess.run(None, {mf.INPUT_NAME: o})[0]
    np.testing.assert_allclose(got[:32], o[:32, S["dls_rates"]], atol=1e-6, rtol=0)
    trained = actor(torch.from_numpy(o)).detach().numpy()
    inside = (np.abs(trained[32:]) < LIM - 1e-4) & (np.abs(got[32:]) < LIM - 1e-4)
    assert inside.sum() > 32
    dls = o[32:, S["dls_rates"]]
    np.testing.assert_allclose((got[32:] - dls)[inside], 0.5 * (trained[32:] - dls)[inside], atol=2e-5, rtol=0)
    # Without the flags: no overrides key. A run without a residual is refused, naming the flag.
    assert main(["export", "--run", str(run), "--out", str(tmp_path / "same.onnx")]) == 0
    plain = ort.InferenceSession(str(tmp_path / "same.onnx"), providers=["CPUExecutionProvider"])
    assert mf.KEY_EXPORT_OVERRIDES not in plain.get_modelmeta().custom_metadata_map
    fast = preset("fast", hidden=8)
    torch.save({"actor": make_actor(fast, OBS_DIM, 7, LIM).state_dict(), "eval": {}, "config": asdict(fast)},
               tmp_path / "fast.pt")
    capsys.readouterr()
    assert main(["export", "--run", str(tmp_path / "fast.pt"), "--out", str(tmp_path / "f.onnx"),
                 "--target-fade", "0.05", "2"]) == 2
    err = capsys.readouterr().err
    assert "--target-fade" in err and "not residual" in err and not (tmp_path / "f.onnx").exists()
    assert main(["export", "--run", str(tmp_path / "fast.pt"), "--out", str(tmp_path / "f.onnx"),
                 "--barrier-fade", "0.02"]) == 2
    assert "--barrier-fade" in capsys.readouterr().err


class LinearQ(nn.Module):
    """Q(s_n, a_scaled) = a_scaled · w: the critic prefers actions along ``w``."""

    def __init__(self, w: list[float]) -> None:
        super().__init__()
        self.w = nn.Parameter(torch.tensor(w))

    def forward(self, obs_n: torch.Tensor, act_scaled: torch.Tensor) -> torch.Tensor:
        return act_scaled @ self.w


def test_q_filter_imitates_only_where_the_critic_prefers_the_teacher():
    torch.manual_seed(0)
    cfg = preset("fast", hidden=8, actor_lr=0.0, bc_q_filter=True)
    ln = Learner(cfg, 3, 2, 0.5)
    with torch.no_grad():
        ln.actor.net[-1].weight.zero_()
        ln.actor.net[-1].bias.zero_()  # μ(s) = 0
    ln.critics = nn.ModuleList([LinearQ([1.0, 1.0])])
    teacher = torch.tensor([[0.2, 0.1], [-0.2, 0.0], [0.1, -0.3], [0.0, 0.05]])
    b = Batch(obs=torch.zeros(4, 3), action=torch.zeros(4, 2), reward=torch.zeros(4), next_obs=torch.zeros(4, 3),
              done=torch.zeros(4), teacher_action=teacher)
    _, bc, fraction, _ = ln.actor_update(b, bc_weight=1.0)
    preferred = teacher.sum(-1) > 0  # Q(s, a_T) > Q(s, μ(s)) = 0: rows 0 and 3
    want = ((teacher / 0.5) ** 2).sum(-1) * preferred
    assert fraction == pytest.approx(0.5)
    assert bc == pytest.approx(float(want.mean()), rel=1e-6)
    # Without the filter (and in pretraining, rl=False) every row counts.
    _, bc_all, none, no_awr = ln.actor_update(b, bc_weight=1.0, rl=False)
    assert none is None and no_awr is None and bc_all == pytest.approx(float(((teacher / 0.5) ** 2).sum(-1).mean()), rel=1e-6)


def _buffer_two_envs() -> ReplayBuffer:
    """Two envs, 5 steps each, added in env order; env 0's episode ends after its step 1."""
    buf = ReplayBuffer(10, 1, 1)
    for t in range(5):
        buf.add(obs=np.array([[10.0 * t], [10.0 * t + 1]]), action=np.zeros((2, 1)),
                reward=np.array([t + 1.0, 100.0 * (t + 1)]), next_obs=np.array([[10.0 * t + 5], [10.0 * t + 6]]),
                done=np.array([float(t == 1), 0.0]), teacher_action=np.zeros((2, 1)),
                last=np.array([t == 1, False]))
    return buf


def test_n_step_returns_sum_along_each_env_and_stop_at_episode_ends():
    buf = _buffer_two_envs()

    class Fixed:
        def integers(self, low, high, size):
            return np.array([0, 2, 4, 1, 7, 9])

    g = 0.5
    b = buf.sample(6, Fixed(), n_step=3, gamma=g, stride=2)  # type: ignore[arg-type]
    # env 0 from t=0: r0 + g r1, ends (terminated) at t=1; from t=1: r1 alone; from t=2: r2 + g r3 + g² r4.
    # env 1 from t=0: three steps; from t=3: two (t=4 is the newest); from t=4: one.
    want_r = [1 + g * 2, 2, 3 + g * 4 + g * g * 5, 100 + g * 200 + g * g * 300, 400 + g * 500, 500]
    want_m = [2, 1, 3, 3, 2, 1]
    np.testing.assert_allclose(b.reward.numpy(), want_r, rtol=1e-6)
    np.testing.assert_allclose(b.discount.numpy(), [g ** m for m in want_m], rtol=1e-6)
    np.testing.assert_array_equal(b.done.numpy(), [1, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(b.next_obs.numpy()[:, 0], [15, 15, 45, 26, 46, 46])
    np.testing.assert_array_equal(b.obs.numpy()[:, 0], [0, 10, 20, 1, 31, 41])
    one = buf.sample(6, Fixed(), n_step=1)  # type: ignore[arg-type]
    assert one.discount is None
    np.testing.assert_array_equal(one.reward.numpy(), [1, 2, 3, 100, 400, 500])


def test_n_step_td_target_bootstraps_with_the_batch_discount():
    torch.manual_seed(0)
    ln = Learner(preset("fast", hidden=8, target_policy_noise=0.0), 3, 2, 0.5)
    ln.critic_targets = nn.ModuleList([LinearQ([1.0, 0.0]), LinearQ([2.0, 0.0])])
    with torch.no_grad():
        ln.actor_target.net[-1].weight.zero_()
        ln.actor_target.net[-1].bias.fill_(0.5)
    q = math.tanh(0.5)  # μ'(s') scaled to ±1; the smaller target critic gives tanh(0.5)
    b = Batch(obs=torch.zeros(2, 3), action=torch.zeros(2, 2), reward=torch.tensor([1.0, 2.0]),
              next_obs=torch.zeros(2, 3), done=torch.tensor([0.0, 1.0]), teacher_action=torch.zeros(2, 2),
              discount=torch.tensor([0.25, 0.5]))
    np.testing.assert_allclose(ln.td_target(b).numpy(), [1 + 0.25 * q, 2.0], rtol=1e-6)


@pytest.mark.parametrize(("override", "message"), [
    ({"gamma": float("nan")}, r"gamma: expected a finite number in \[0, 1\], got nan"),
    ({"tau": 1.5}, r"tau: expected a finite number in \[0, 1\], got 1.5"),
    ({"hidden": 0}, r"hidden: expected an integer >= 1, got 0"),
    ({"hidden": 16.0}, r"hidden: expected an integer, got 16.0"),
    ({"residual": 1}, r"residual: expected a bool, got 1"),
    ({"exploration_noise": float("inf")}, r"exploration_noise: expected a finite number >= 0, got inf"),
    ({"wall_time_s": -1.0}, r"wall_time_s: expected a number > 0, got -1.0"),
    ({"shaping_gamma": float("nan")}, r"shaping_gamma: expected a finite number finite, got nan"),
    ({"n_step": 3, "buffer_size": 1001}, r"buffer_size: n_step > 1 needs a multiple of num_envs \(16\)"),
    ({"residual": True, "residual_fade_distance": 0.05}, r"expected both > 0 \(a fade\) or both 0"),
])
def test_config_refuses_values_outside_their_range(override, message):
    with pytest.raises(ValueError, match=message):
        preset("fast", **override)


def test_set_of_nan_is_refused_on_the_command_line():
    import argparse

    from training.cli import config_overrides, register

    sub = argparse.ArgumentParser().add_subparsers()
    register(sub)
    args = sub.choices["train"].parse_args(["--out", "run", "--set", "gamma=NaN"])
    with pytest.raises(ValueError, match="gamma: expected a finite number"):
        preset("fast", **config_overrides(args))
    args = sub.choices["train"].parse_args(["--out", "run", "--preset", "residual", "--n-step", "5", "--no-residual",
                                            "--bc-q-filter", "--bc-q-filter-after-steps", "0"])
    cfg = preset("residual", **config_overrides(args))
    assert cfg.n_step == 5 and not cfg.residual and cfg.bc_q_filter and cfg.bc_q_filter_after_steps == 0
    assert TrainConfig.from_dict({"preset": "fast"}) == preset("fast")  # older configs: the new fields' defaults


def _tiny_residual(**kw) -> TrainConfig:
    base = dict(num_envs=4, hidden=32, buffer_size=4000, batch_size=16, learning_starts=200, total_steps=10**6,
                pretrain_actor_updates=10, pretrain_critic_updates=10, eval_every_steps=10**9, eval_episodes=2,
                eval_max_steps=20, checkpoint_every_steps=10**9, max_episode_steps=60, updates_per_step=0.5,
                success_hold_steps=5, bc_q_filter=True, bc_q_filter_after_steps=0)
    base.update(kw)
    return preset("residual", **base)


def test_residual_preset_trains_and_resumes_exactly(tmp_path):
    cfg = _tiny_residual()
    a = Trainer(cfg, tmp_path / "run")
    while a.env_steps < 400:
        a.iteration()
    assert a.pretrained and a.learner.num_updates > 50
    stats = a.update_means.pop()
    assert 0.0 <= stats["bc_fraction"] <= 1.0 and math.isfinite(stats["critic_loss"])
    a.save()
    b = Trainer(cfg, tmp_path / "run")
    b.load()
    for _ in range(3):
        a.iteration()
        b.iteration()
    pa = torch.cat([p.detach().flatten() for p in a.learner.actor.parameters()])
    pb = torch.cat([p.detach().flatten() for p in b.learner.actor.parameters()])
    assert torch.equal(pa, pb)
    np.testing.assert_array_equal(a.buffer.last[: a.buffer.size], b.buffer.last[: b.buffer.size])
    # Training episodes hold the target zone; the held-out evaluation keeps the paper's criterion.
    assert a.env_cfg.success_hold_steps == 5 and a.eval_env_cfg.success_hold_steps == 0
    assert 0.0 <= a.evaluate()["success_rate"] <= 1.0


def test_q_filter_waits_for_its_start_step(tmp_path):
    tr = Trainer(_tiny_residual(bc_q_filter_after_steps=500), tmp_path / "run")
    while tr.env_steps < 400:
        tr.iteration()
    before = tr.update_means.pop()
    while tr.env_steps < 600:
        tr.iteration()
    after = tr.update_means.pop()
    assert before["bc_fraction"] is None and before["bc_loss"] is not None
    assert after["bc_fraction"] is not None and 0.0 <= after["bc_fraction"] <= 1.0


def test_advantage_weighted_regression_trains_in_the_trainer_and_parses_from_the_command_line(tmp_path):
    import argparse

    from training.cli import config_overrides, register

    sub = argparse.ArgumentParser().add_subparsers()
    register(sub)
    args = sub.choices["train"].parse_args(["--out", "run", "--preset", "residual-limits", "--actor-q-weight", "0",
                                            "--actor-awr-weight", "1", "--awr-temperature", "0.5"])
    cfg = preset("residual-limits", **config_overrides(args))
    assert (cfg.actor_q_weight, cfg.actor_awr_weight, cfg.awr_temperature, cfg.awr_max_weight) == (0.0, 1.0, 0.5, 20.0)
    for name in ("awr_temperature", "awr_max_weight"):
        with pytest.raises(ValueError, match=f"{name}: expected a finite number > 0"):
            preset("fast", **{name: 0.0})
    tr = Trainer(_tiny_residual(bc_q_filter=False, actor_q_weight=0.0, actor_awr_weight=1.0), tmp_path / "run")
    while tr.env_steps < 400:
        tr.iteration()
    stats = tr.update_means.pop()
    assert stats["bc_fraction"] is None and stats["awr_improving"] is not None and 0.0 <= stats["awr_improving"] <= 1.0
    plain = Trainer(_tiny_residual(bc_q_filter=False), tmp_path / "plain")
    while plain.env_steps < 400:
        plain.iteration()
    assert plain.update_means.pop()["awr_improving"] is None


def test_settle_tells_a_converging_controller_from_one_that_stops_at_the_threshold():
    starts = np.array([PAPER_STARTS["table3-test1"], PAPER_STARTS["fig13"]])

    def dls(o: np.ndarray) -> np.ndarray:
        return o[:, S["dls_rates"]]

    def stop_at_threshold(o: np.ndarray) -> np.ndarray:
        inside = (o[:, S["d_et"]] < 0.05) & (o[:, S["a_et"]] < math.radians(1.0))  # (N, 1)
        return np.where(inside, 0.0, o[:, S["dls_rates"]])

    conv = settle(dls, starts, after_s=20.0)
    assert conv.succeeded == 2 and conv.still_successful == 1.0 and conv.collided_after_success == 0
    assert conv.median_a_et_deg < 1e-3 and conv.median_d_et_mm < 0.1
    stop = settle(stop_at_threshold, starts, after_s=20.0)
    assert stop.succeeded == 2 and stop.median_a_et_deg > 0.5  # it stays where it crossed 1°
    never = settle(lambda o: np.zeros((len(o), 7)), starts[:1], max_steps=50, after_s=1.0)
    assert never.succeeded == 0 and never.median_a_et_deg is None


def test_the_fast_actor_is_unchanged_by_the_residual_option():
    """A non-residual actor keeps its state-dict layout and its forward (the shipped model's kind)."""
    torch.manual_seed(3)
    a = Actor(OBS_DIM, 7, 16, LIM, 10.0)
    b = copy.deepcopy(a)
    assert a.residual is None and sorted(a.state_dict()) == sorted(b.state_dict())
    assert "residual" not in "".join(a.state_dict())
    obs, _ = _env_obs(8)
    x = torch.from_numpy(obs)
    torch.testing.assert_close(a(x), torch.tanh(a.net(a.normalizer(x))) * LIM)
