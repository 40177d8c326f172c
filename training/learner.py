"""The DDPG learner, with TD3's three changes as switches and a behaviour-cloning term.

Paper names: ``actor`` μ(s|θ^μ), ``actor_target`` μ'(s|θ^μ'), ``critics[i]`` Q_i(s,a|θ^Q),
``critic_targets[i]`` Q'_i(s,a|θ^Q'); the label is
``next_q_value = r + γ (1 - done) min_i Q'_i(s', ã')`` with ``ã' = μ'(s')`` (DDPG) or the
smoothed target action (TD3). TD3 switches: ``twin_critics`` (two critics in the ensemble
instead of one), ``target_policy_noise``, ``policy_delay``.
The actor loss is ``-Q_1(s, μ(s)) / mean|Q_1|  +  β ‖μ(s) - a_teacher(s)‖² / qdot_max²``
(TD3+BC's normalisation); β = 0 is plain DDPG / TD3. With ``bc_q_filter`` the second term counts
only the states where ``min_i Q_i(s, a_teacher) > min_i Q_i(s, μ(s))`` (Nair et al. 2018). With n-step
batches the label is ``R + γ^m (1 - done) min_i Q'_i(s_{t+m}, ã')`` (``Batch.discount`` = γ^m).
With ``actor_awr_weight`` the actor loss gains an advantage-weighted regression onto the replayed
actions, ``α Σ_j w_j ‖μ(s_j) - a_j‖² / (qdot_max² Σ_j w_j)`` with ``w_j = min(exp(A_j / (T σ_A)), w_max)``
and ``A_j = min_i Q_i(s_j, a_j) - min_i Q_i(s_j, μ(s_j))`` (AWAC, Nair et al. 2020; CRR, Wang et al.
2020): the actor moves toward the actions it was seen to take that the critics rate above its own,
and never off the data, where the ``-Q`` term's gradient can lead it.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from training.config import TrainConfig
from training.networks import Critic, make_actor
from training.replay import Batch

_AWR_LOG_FLOOR = -50.0
"""The smallest log-weight of the advantage-weighted regression (a weight of about 2e-22)."""


@dataclass(frozen=True)
class UpdateStats:
    """What one :meth:`Learner.update` measured on its minibatch (the trainer logs their means)."""

    critic_loss: float
    """Σ over the critics of the mean squared TD error."""
    q_mean: float
    """Mean of Q_1(s, a) over the minibatch (replayed actions, before the update)."""
    actor_loss: float | None = None
    """The actor loss ``-λ Q_1(s, μ(s)) + β·bc``; ``None`` on steps without an actor update."""
    bc_loss: float | None = None
    """The behaviour-cloning term ``mean ‖μ(s) - a_teacher‖² / qdot_max²`` (before β; with the Q-filter
    the filtered states count zero); ``None`` likewise."""
    bc_fraction: float | None = None
    """With ``bc_q_filter``: the fraction of the minibatch where the critic preferred the teacher's
    action (the states imitated); ``None`` without the filter or without an actor step."""
    awr_improving: float | None = None
    """With ``actor_awr_weight``: the fraction of the minibatch whose replayed action the critics rate
    above the actor's (``A_j > 0``); ``None`` without the term or without an actor step."""


class Learner:
    """Actor, critic ensemble, their targets and optimisers; one method per update rule.

    :param cfg: the run's hyperparameters; the learner reads ``hidden``, ``obs_clip``,
        ``critic_layer_norm``, ``actor_lr``, ``critic_lr``, ``twin_critics``, ``gamma``, ``tau``,
        ``target_policy_noise``, ``target_noise_clip``, ``policy_delay`` and ``actor_q_weight``.
    :param obs_dim: observation size (``plant.observation.OBS_DIM``).
    :param act_dim: action size (``plant.params.N_JOINTS``).
    :param action_limit: the joint-rate limit ``qdot_max`` in rad/s: the actor's output scale,
        the unit of the exploration and smoothing noise, and the critics' action scale.

    Attributes: ``actor`` and ``actor_target`` (:class:`~training.networks.Actor`, the online
    actor's normaliser is the one both critics see); ``critics`` and ``critic_targets``
    (``nn.ModuleList`` of one critic, or two with ``twin_critics``; index 0 is the one the actor
    climbs); ``actor_opt`` (Adam on the actor's MLP, not its frozen normaliser) and
    ``critic_opt`` (Adam on every critic); ``num_updates`` (calls of :meth:`update` so far,
    which sets the policy-delay phase).
    """

    def __init__(self, cfg: TrainConfig, obs_dim: int, act_dim: int, action_limit: float) -> None:
        self.cfg = cfg
        self.action_limit = float(action_limit)
        self.actor = make_actor(cfg, obs_dim, act_dim, action_limit)
        self.actor_target = copy.deepcopy(self.actor)
        n_critics = 2 if cfg.twin_critics else 1
        self.critics = nn.ModuleList(Critic(obs_dim, act_dim, cfg.hidden, cfg.critic_layer_norm)
                                     for _ in range(n_critics))
        self.critic_targets = copy.deepcopy(self.critics)
        self.actor_opt = torch.optim.Adam(self.actor.net.parameters(), lr=cfg.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critics.parameters(), lr=cfg.critic_lr)
        self.num_updates = 0

    # -- helpers -----------------------------------------------------------------------
    def _norm(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor.normalizer(obs)

    def _q_values(self, critics: nn.ModuleList, obs_n: torch.Tensor, act: torch.Tensor) -> list[torch.Tensor]:
        """Q_i(s, a) of every critic of ``critics``, each ``(B,)``; ``act`` in rad/s."""
        a = act / self.action_limit
        return [q(obs_n, a) for q in critics]

    def sync_normalizer(self) -> None:
        """Copy the actor's (frozen) normaliser into its target."""
        self.actor_target.normalizer.load_state_dict(self.actor.normalizer.state_dict())

    def target_action(self, next_obs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """μ'(s'), with TD3's smoothing: ``clip(μ'(s') + clip(σε, ±c)·qdot_max, ±qdot_max)``, ε ~ N(0, 1)."""
        cfg = self.cfg
        next_a = self.actor_target(next_obs)
        if cfg.target_policy_noise > 0:
            noise = torch.randn(next_a.shape, generator=generator) * cfg.target_policy_noise
            noise = noise.clamp(-cfg.target_noise_clip, cfg.target_noise_clip) * self.action_limit
            next_a = (next_a + noise).clamp(-self.action_limit, self.action_limit)
        return next_a

    @torch.no_grad()
    def td_target(self, b: Batch, generator: torch.Generator | None = None) -> torch.Tensor:
        """The critics' label ``r + γ (1 - done) min_i Q'_i(s', ã')``, ``(B,)``."""
        next_a = self.target_action(b.next_obs, generator)
        q_next = self._q_values(self.critic_targets, self._norm(b.next_obs), next_a)
        q_t = torch.stack(q_next).min(0).values
        discount = self.cfg.gamma if b.discount is None else b.discount
        return b.reward + discount * (1.0 - b.done) * q_t

    # -- updates -----------------------------------------------------------------------
    def critic_update(self, b: Batch, generator: torch.Generator | None = None) -> tuple[float, float]:
        """One Adam step of every critic toward :meth:`td_target`; returns (loss, mean Q_1(s, a))."""
        next_q_value = self.td_target(b, generator)
        qs = self._q_values(self.critics, self._norm(b.obs), b.action)
        loss = sum((F.mse_loss(q, next_q_value) for q in qs[1:]), F.mse_loss(qs[0], next_q_value))
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_opt.step()
        return float(loss.detach()), float(qs[0].detach().mean())

    def _min_q(self, obs_n: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """``min_i Q_i(s, a)`` over the critics, ``(B,)`` (the ensemble's minimum: ``Q_1`` alone is what
        the actor climbs, so it flatters μ)."""
        return torch.stack(self._q_values(self.critics, obs_n, act)).min(0).values

    def awr_term(self, b: Batch, obs_n: torch.Tensor, pi: torch.Tensor,
                 q_pi: torch.Tensor | None = None) -> tuple[torch.Tensor, float]:
        """The advantage-weighted regression of μ(s) = ``pi`` onto the replayed actions (module
        docstring; ``obs_n`` the batch's normalised observations), and the fraction of the batch with
        ``A_j > 0``. ``q_pi`` is ``min_i Q_i(s, μ(s))`` where the caller has it already (the Q-filter
        computes the same), else it is computed here. σ_A is the batch's standard deviation of ``A``;
        weights and advantages carry no gradient. Each weight is at least ``exp(_AWR_LOG_FLOOR)``, so a
        batch whose advantages are all equal (σ_A = 0) regresses onto the plain mean instead of
        dividing zero by zero."""
        with torch.no_grad():
            if q_pi is None:
                q_pi = self._min_q(obs_n, pi.detach())
            adv = self._min_q(obs_n, b.action) - q_pi
            scale = self.cfg.awr_temperature * adv.std(unbiased=False).clamp_min(1e-8)
            w = torch.exp((adv / scale).clamp(_AWR_LOG_FLOOR, math.log(self.cfg.awr_max_weight)))
        err = ((pi - b.action) / self.action_limit).pow(2).sum(-1)
        return (w * err).sum() / w.sum(), float((adv > 0).to(err.dtype).mean())

    def actor_update(self, b: Batch, bc_weight: float, rl: bool = True,
                     q_filter: bool | None = None) -> tuple[float, float, float | None, float | None]:
        """One Adam step of the actor on ``-λ Q_1(s, μ(s)) + β·bc + α·awr`` (``rl=False``: on ``β·bc`` alone).

        λ = 1 / mean|Q_1(s, μ(s))| is a constant of the step (no gradient flows through it);
        bc = mean over the batch of ``‖μ(s) - a_teacher‖² / qdot_max²``, with ``bc_q_filter`` (and
        ``rl``) times the mask ``min_i Q_i(s, a_teacher) > min_i Q_i(s, μ(s))`` (``q_filter``, default
        ``bc_q_filter``, switches it for this step); α = ``actor_awr_weight`` and awr :meth:`awr_term`.
        Returns (loss, bc, the mask's mean or ``None``, the share of ``A_j > 0`` or ``None``).
        """
        pi = self.actor(b.obs)
        obs_n = self._norm(b.obs)  # the normaliser is frozen: one evaluation serves every critic call
        err = ((pi - b.teacher_action) / self.action_limit).pow(2).sum(-1)
        fraction = q_pi = None
        if rl and (self.cfg.bc_q_filter if q_filter is None else q_filter):
            with torch.no_grad():
                q_pi = self._min_q(obs_n, pi.detach())  # the regression below reuses it
                mask = (self._min_q(obs_n, b.teacher_action) > q_pi).to(err.dtype)
            err = err * mask
            fraction = float(mask.mean())
        bc = err.mean()
        loss = bc_weight * bc
        if rl and self.cfg.actor_q_weight > 0:
            q1 = self.critics[0](obs_n, pi / self.action_limit)
            lam = 1.0 / q1.abs().mean().detach().clamp_min(1e-6)
            loss = loss - self.cfg.actor_q_weight * lam * q1.mean()
        improving = None
        if rl and self.cfg.actor_awr_weight > 0:
            awr, improving = self.awr_term(b, obs_n, pi, q_pi)
            loss = loss + self.cfg.actor_awr_weight * awr
        self.actor_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.actor_opt.step()
        return float(loss.detach()), float(bc.detach()), fraction, improving

    @torch.no_grad()
    def soft_update(self, actor: bool = True) -> None:
        """Polyak-average the targets toward the online networks (critics only with ``actor=False``)."""
        tau = self.cfg.tau
        pairs: list[tuple[nn.Module, nn.Module]] = [(self.actor, self.actor_target)] if actor else []
        pairs += zip(self.critics, self.critic_targets, strict=True)
        for net, tgt in pairs:
            for p, pt in zip(net.parameters(), tgt.parameters(), strict=True):
                pt.mul_(1.0 - tau).add_(p, alpha=tau)

    def update(self, b: Batch, bc_weight: float, generator: torch.Generator | None = None,
               q_filter: bool | None = None) -> UpdateStats:
        """One learner step: a critic update; every ``policy_delay`` steps an actor and target update."""
        critic_loss, q_mean = self.critic_update(b, generator)
        self.num_updates += 1
        if self.num_updates % self.cfg.policy_delay != 0:
            return UpdateStats(critic_loss, q_mean)
        actor_loss, bc_loss, bc_fraction, awr_improving = self.actor_update(b, bc_weight, q_filter=q_filter)
        self.soft_update()
        return UpdateStats(critic_loss, q_mean, actor_loss, bc_loss, bc_fraction, awr_improving)

    # -- persistence ---------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Networks, optimisers and ``num_updates``; critic i is saved as ``qf{i}`` / ``qf{i}_target``."""
        d: dict[str, Any] = {"actor": self.actor.state_dict(), "actor_target": self.actor_target.state_dict(),
                             "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
                             "num_updates": self.num_updates}
        for i, (q, q_target) in enumerate(zip(self.critics, self.critic_targets, strict=True), start=1):
            d[f"qf{i}"] = q.state_dict()
            d[f"qf{i}_target"] = q_target.state_dict()
        return d

    def load_state_dict(self, d: dict[str, Any]) -> None:
        self.actor.load_state_dict(d["actor"])
        self.actor_target.load_state_dict(d["actor_target"])
        for i, (q, q_target) in enumerate(zip(self.critics, self.critic_targets, strict=True), start=1):
            q.load_state_dict(d[f"qf{i}"])
            q_target.load_state_dict(d[f"qf{i}_target"])
        self.actor_opt.load_state_dict(d["actor_opt"])
        self.critic_opt.load_state_dict(d["critic_opt"])
        self.num_updates = int(d["num_updates"])
