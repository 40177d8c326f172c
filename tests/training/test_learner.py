"""The learner's update math on tiny hand-computed cases: the TD target (twin critics,
target-policy smoothing with its two clips), the policy delay, and the actor loss with the
BC term's normalisation."""

import copy

import pytest
import torch
from torch import nn

from training.config import preset
from training.learner import Learner, UpdateStats
from training.replay import Batch

torch.set_num_threads(1)

OBS, ACT, LIM = 3, 2, 0.5


class LinearQ(nn.Module):
    """Q(s_n, a_scaled) = s_n·u + a_scaled·w + c: a critic whose values can be written down."""

    def __init__(self, u: list[float], w: list[float], c: float) -> None:
        super().__init__()
        self.u = nn.Parameter(torch.tensor(u))
        self.w = nn.Parameter(torch.tensor(w))
        self.c = nn.Parameter(torch.tensor(c))

    def forward(self, obs_n: torch.Tensor, act_scaled: torch.Tensor) -> torch.Tensor:
        return obs_n @ self.u + act_scaled @ self.w + self.c


def _learner(**kw) -> Learner:
    torch.manual_seed(0)
    cfg = preset("fast", hidden=8, **kw)
    return Learner(cfg, OBS, ACT, LIM)


def _set_constant_actor(actor, bias: list[float]) -> None:
    """μ(s) = tanh(bias) · LIM for every s (the last layer's weights zeroed)."""
    with torch.no_grad():
        actor.net[-1].weight.zero_()
        actor.net[-1].bias.copy_(torch.tensor(bias))


def _batch(n: int = 4) -> Batch:
    g = torch.Generator().manual_seed(3)
    return Batch(obs=torch.randn(n, OBS, generator=g), action=torch.rand(n, ACT, generator=g) - 0.5,
                 reward=torch.tensor([1.0, -2.0, 0.5, 0.0])[:n], next_obs=torch.randn(n, OBS, generator=g),
                 done=torch.tensor([0.0, 1.0, 0.0, 0.0])[:n], teacher_action=torch.full((n, ACT), 0.1))


def test_td_target_twin_critics_and_target_smoothing():
    """y = r + γ (1 - done) min(Q'_1, Q'_2)(s', clip(μ'(s') + clip(σε, ±c)·L, ±L))."""
    ln = _learner(twin_critics=True, target_policy_noise=0.6, target_noise_clip=0.5, gamma=0.9)
    mu = torch.tensor([0.8, 0.6]) * LIM  # near the limit, so that positive noise is clipped there
    _set_constant_actor(ln.actor_target, torch.atanh(mu / LIM).tolist())
    # Q'_1 = -a_1/L, Q'_2 = -a_2/L - 0.1 (the larger action gives the smaller value).
    ln.critic_targets = nn.ModuleList([LinearQ([0.0, 0.0, 0.0], [-1.0, 0.0], 0.0),
                                       LinearQ([0.0, 0.0, 0.0], [0.0, -1.0], -0.1)])
    b = _batch()
    y = ln.td_target(b, torch.Generator().manual_seed(6))

    def label(noise_clip: bool = True, action_clip: bool = True, reduce=torch.minimum) -> torch.Tensor:
        eps = torch.randn((4, ACT), generator=torch.Generator().manual_seed(6))
        noise = 0.6 * eps
        if noise_clip:
            noise = noise.clamp(-0.5, 0.5)
        a_next = mu + noise * LIM
        if action_clip:
            a_next = a_next.clamp(-LIM, LIM)
        q1 = -a_next[:, 0] / LIM
        q2 = -a_next[:, 1] / LIM - 0.1
        return b.reward + 0.9 * (1.0 - b.done) * reduce(q1, q2)

    want = label()
    torch.testing.assert_close(y, want, rtol=0, atol=1e-6)
    # The case exercises each clip and the min (else it could pass with one of them missing).
    for variant in (label(noise_clip=False), label(action_clip=False), label(reduce=torch.maximum)):
        assert (variant - want).abs().max() > 1e-3
    # Without smoothing the target action is μ'(s') itself.
    ln_plain = copy.deepcopy(ln)
    ln_plain.cfg = preset("fast", hidden=8, target_policy_noise=0.0, gamma=0.9)
    q_min = min(-0.8, -0.6 - 0.1)
    torch.testing.assert_close(ln_plain.td_target(b), b.reward + 0.9 * (1.0 - b.done) * q_min, rtol=0, atol=1e-6)


def test_td_target_single_critic_is_ddpg():
    ln = _learner(twin_critics=False, target_policy_noise=0.0, gamma=0.5)
    assert len(ln.critics) == len(ln.critic_targets) == 1
    _set_constant_actor(ln.actor_target, [0.0, 0.0])
    ln.critic_targets = nn.ModuleList([LinearQ([1.0, 0.0, 0.0], [0.0, 0.0], 2.0)])
    b = _batch()
    want = b.reward + 0.5 * (1.0 - b.done) * (ln.actor.normalizer(b.next_obs)[:, 0] + 2.0)
    torch.testing.assert_close(ln.td_target(b), want, rtol=0, atol=1e-6)


def test_critic_loss_is_the_sum_over_the_ensemble():
    ln = _learner(twin_critics=True, target_policy_noise=0.0, critic_lr=0.0)
    b = _batch()
    y = ln.td_target(b)
    with torch.no_grad():
        qs = [q(ln.actor.normalizer(b.obs), b.action / LIM) for q in ln.critics]
        want = sum(((q - y) ** 2).mean() for q in qs)
    loss, q_mean = ln.critic_update(b)
    assert loss == pytest.approx(float(want), rel=1e-6)
    assert q_mean == pytest.approx(float(qs[0].mean()), rel=1e-6)


def _flat(module: nn.Module) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in module.parameters()]).clone()


def test_policy_delay_moves_actor_and_targets_every_delay_updates():
    ln = _learner(twin_critics=True, policy_delay=3, tau=0.5)
    b = _batch()
    nets = {"actor": ln.actor, "actor_target": ln.actor_target, "critics": ln.critics,
            "critic_targets": ln.critic_targets}
    moved: dict[str, list[bool]] = {k: [] for k in nets}
    stats: list[UpdateStats] = []
    for _ in range(6):
        before = {k: _flat(m) for k, m in nets.items()}
        stats.append(ln.update(b, bc_weight=1.0))
        for k, m in nets.items():
            moved[k].append(not torch.equal(before[k], _flat(m)))
    assert moved["critics"] == [True] * 6
    for k in ("actor", "actor_target", "critic_targets"):
        assert moved[k] == [False, False, True, False, False, True], k
    assert [s.actor_loss is not None for s in stats] == [False, False, True, False, False, True]
    assert [s.bc_loss is not None for s in stats] == [False, False, True, False, False, True]
    assert ln.num_updates == 6


def test_soft_update_is_polyak_averaging():
    ln = _learner(twin_critics=True, tau=0.25)
    with torch.no_grad():
        for p in list(ln.actor.parameters()) + list(ln.critics.parameters()):
            p.fill_(1.0)
        for p in list(ln.actor_target.parameters()) + list(ln.critic_targets.parameters()):
            p.fill_(-1.0)
    ln.soft_update(actor=False)
    assert torch.all(_flat(ln.critic_targets) == -0.5) and torch.all(_flat(ln.actor_target) == -1.0)
    ln.soft_update()
    assert torch.all(_flat(ln.critic_targets) == -0.125) and torch.all(_flat(ln.actor_target) == -0.5)


def test_actor_loss_normalises_q_and_the_bc_term():
    """loss = -w Q/mean|Q| + β mean‖π(s) - a_teacher‖²/L², with no gradient through mean|Q|."""
    ln = _learner(actor_q_weight=0.7, actor_lr=0.0)
    tb = torch.tensor([0.3, -0.6])
    _set_constant_actor(ln.actor, tb.tolist())
    ln.critics = nn.ModuleList([LinearQ([0.5, -1.0, 0.0], [2.0, -3.0], -0.4)])
    b = _batch()
    beta = 1.7
    loss, bc, _, _ = ln.actor_update(b, bc_weight=beta)

    pi = torch.tanh(tb) * LIM                                      # the same for every row
    bc_want = (((pi - b.teacher_action) / LIM) ** 2).sum(-1).mean()
    obs_n = ln.actor.normalizer(b.obs)
    q = obs_n @ torch.tensor([0.5, -1.0, 0.0]) + (pi / LIM) @ torch.tensor([2.0, -3.0]) - 0.4
    lam = 1.0 / q.abs().mean()
    assert bc == pytest.approx(float(bc_want), rel=1e-6)
    assert loss == pytest.approx(float(beta * bc_want - 0.7 * lam * q.mean()), rel=1e-6)
    # The gradient treats λ as a constant: d loss / d π = -0.7 λ w / L + 2β (π - a_t) / L².
    dloss_dpi = -0.7 * lam * torch.tensor([2.0, -3.0]) / LIM + 2 * beta * (pi - 0.1) / LIM**2
    want_grad = dloss_dpi * LIM * (1 - torch.tanh(tb) ** 2)        # chain rule through tanh · L
    torch.testing.assert_close(ln.actor.net[-1].bias.grad, want_grad, rtol=1e-5, atol=1e-7)


def test_awr_term_weights_the_replayed_actions_by_their_advantage():
    """awr = Σ w ‖π(s) - a‖²/L² / Σ w, w = min(exp(A / (T σ_A)), w_max), A = min_i Q_i(s, a) - min_i Q_i(s, π(s))."""
    ln = _learner(actor_q_weight=0.0, actor_awr_weight=0.8, awr_temperature=0.5, awr_max_weight=50.0,
                  twin_critics=True, actor_lr=0.0)
    tb = torch.tensor([-1.0, -1.0])
    _set_constant_actor(ln.actor, tb.tolist())
    q1, q2 = LinearQ([0.0, 0.0, 0.0], [1.0, 0.0], 0.0), LinearQ([0.0, 0.0, 0.0], [0.0, 2.0], 0.0)
    ln.critics = nn.ModuleList([q1, q2])
    b = _batch()
    beta = 0.3
    loss, bc, fraction, improving = ln.actor_update(b, bc_weight=beta)

    pi = torch.tanh(tb) * LIM

    def qmin(a):
        return torch.minimum(a[..., 0] / LIM, 2.0 * a[..., 1] / LIM)

    adv = qmin(b.action) - qmin(pi)
    w = torch.exp(adv / (0.5 * adv.std(unbiased=False))).clamp(max=50.0)
    assert (w == 50.0).any() and (w < 50.0).any()         # the case exercises the cap and the exponential
    err = (((pi - b.action) / LIM) ** 2).sum(-1)
    awr_want = (w * err).sum() / w.sum()
    bc_want = (((pi - b.teacher_action) / LIM) ** 2).sum(-1).mean()
    assert fraction is None and improving == pytest.approx(float((adv > 0).float().mean()))
    assert 0 < improving < 1
    assert loss == pytest.approx(float(beta * bc_want + 0.8 * awr_want), rel=1e-6)
    # No gradient flows through the weights: d awr / d π = 2 Σ w (π - a) / (L² Σ w).
    dloss_dpi = 2 * beta * (pi - 0.1) / LIM**2 + 0.8 * 2 * (w[:, None] * (pi - b.action)).sum(0) / (LIM**2 * w.sum())
    torch.testing.assert_close(ln.actor.net[-1].bias.grad, dloss_dpi * LIM * (1 - torch.tanh(tb) ** 2),
                               rtol=1e-5, atol=1e-7)
    # A batch whose advantages are all equal (σ_A = 0, here every replayed action is the actor's) is a plain
    # mean, not 0/0.
    same = b._replace(action=pi.expand(4, ACT).clone())
    awr_same, _ = ln.awr_term(same, ln.actor.normalizer(same.obs), ln.actor(same.obs))
    assert float(awr_same.detach()) == pytest.approx(0.0, abs=1e-12)
    shifted = same._replace(action=same.action - 0.05)    # every advantage the same and negative
    awr_shifted, share = ln.awr_term(shifted, ln.actor.normalizer(shifted.obs), ln.actor(shifted.obs))
    assert share == 0.0 and float(awr_shifted.detach()) == pytest.approx(ACT * (0.05 / LIM) ** 2, rel=1e-5)
    # Off by default, and never in pretraining (rl=False).
    assert _learner().actor_update(b, bc_weight=1.0)[3] is None
    assert ln.actor_update(b, bc_weight=beta, rl=False)[3] is None


def test_q_filter_and_awr_together_share_the_actors_value():
    """With both the Q-filter and the regression on, the loss is the two hand-computed terms, and
    ``min_i Q_i(s, μ(s))`` is evaluated once: each critic sees μ(s), the teacher's and the replayed
    actions, three calls per step."""
    ln = _learner(actor_q_weight=0.0, actor_awr_weight=0.6, awr_temperature=1.0, awr_max_weight=20.0,
                  bc_q_filter=True, twin_critics=True, actor_lr=0.0)
    tb = torch.tensor([0.2, -0.4])
    _set_constant_actor(ln.actor, tb.tolist())
    calls = []

    class Counted(LinearQ):
        def forward(self, obs_n, act_scaled):
            calls.append(1)
            return super().forward(obs_n, act_scaled)

    ln.critics = nn.ModuleList([Counted([0.1, 0.0, 0.0], [1.0, 0.0], 0.0), Counted([0.0, 0.0, 0.0], [0.0, -1.0], 0.0)])
    b = _batch()._replace(teacher_action=torch.tensor([[0.1, -0.3], [0.3, -0.3], [-0.2, 0.1], [0.0, 0.0]]),
                          action=torch.tensor([[0.3, -0.4], [0.0, 0.2], [0.2, -0.3], [-0.3, 0.0]]))
    beta = 0.9
    loss, bc, fraction, improving = ln.actor_update(b, bc_weight=beta)
    assert len(calls) == 3 * 2

    pi = (torch.tanh(tb) * LIM).expand(4, ACT)
    obs_n = ln.actor.normalizer(b.obs)

    def qmin(a):
        return torch.minimum(0.1 * obs_n[:, 0] + a[..., 0] / LIM, -a[..., 1] / LIM)

    mask = (qmin(b.teacher_action) > qmin(pi)).float()
    bc_want = ((((pi - b.teacher_action) / LIM) ** 2).sum(-1) * mask).mean()
    adv = qmin(b.action) - qmin(pi)
    assert 0 < float(mask.mean()) < 1 and 0 < float((adv > 0).float().mean()) < 1   # both terms select
    w = torch.exp(adv / adv.std(unbiased=False)).clamp(max=20.0)
    awr_want = (w * (((pi - b.action) / LIM) ** 2).sum(-1)).sum() / w.sum()
    assert fraction == pytest.approx(float(mask.mean())) and improving == pytest.approx(float((adv > 0).float().mean()))
    assert bc == pytest.approx(float(bc_want), rel=1e-6)
    assert loss == pytest.approx(float(beta * bc_want + 0.6 * awr_want), rel=1e-6)


def test_awr_alone_pulls_the_actor_toward_the_better_replayed_actions():
    """With the critic's −Q term off, the regression moves μ toward the replayed action the critic
    prefers, never past the data: 400 steps from μ = 0 with replayed actions ±0.2 and Q = a_1."""
    ln = _learner(actor_q_weight=0.0, actor_awr_weight=1.0, awr_temperature=0.2, actor_lr=0.05)
    _set_constant_actor(ln.actor, [0.0, 0.0])
    ln.critics = nn.ModuleList([LinearQ([0.0, 0.0, 0.0], [1.0, 0.0], 0.0)])
    n = 64
    sign = torch.where(torch.arange(n) % 2 == 0, 1.0, -1.0)
    b = Batch(obs=torch.zeros(n, OBS), action=torch.stack([0.2 * sign, torch.zeros(n)], -1), reward=torch.zeros(n),
              next_obs=torch.zeros(n, OBS), done=torch.zeros(n), teacher_action=torch.zeros(n, ACT))
    for _ in range(400):
        ln.actor_update(b, bc_weight=0.0)
    mu = ln.actor(torch.zeros(1, OBS))[0].detach()
    assert 0.1 < float(mu[0]) <= 0.2 + 1e-3 and abs(float(mu[1])) < 1e-3


def test_actor_loss_without_rl_is_behaviour_cloning_alone():
    ln = _learner(actor_lr=0.0)
    _set_constant_actor(ln.actor, [0.0, 0.0])
    b = _batch()
    loss, bc, _, _ = ln.actor_update(b, bc_weight=2.0, rl=False)
    assert bc == pytest.approx(2 * (0.1 / LIM) ** 2, rel=1e-6)
    assert loss == pytest.approx(2.0 * bc, rel=1e-6)


def test_state_dict_round_trip_keeps_the_checkpoint_layout():
    a = _learner(twin_critics=True)
    a.update(_batch(), 1.0)
    sd = a.state_dict()
    assert {"qf1", "qf1_target", "qf2", "qf2_target", "actor", "actor_target"} <= set(sd)
    torch.manual_seed(5)
    b = Learner(a.cfg, OBS, ACT, LIM)
    b.load_state_dict(sd)
    for name in ("actor", "actor_target", "critics", "critic_targets"):
        assert torch.equal(_flat(getattr(a, name)), _flat(getattr(b, name)))
    assert b.num_updates == 1
    assert set(_learner(twin_critics=False).state_dict()) & {"qf2", "qf2_target"} == set()
