"""The DDPG learner, with TD3's three changes as switches and a behaviour-cloning term.

Paper names: ``actor`` μ(s|θ^μ), ``actor_target`` μ'(s|θ^μ'), ``qf1`` Q(s,a|θ^Q),
``qf1_target`` Q'(s,a|θ^Q'); the label is ``next_q_value = r + γ (1 - done) Q'(s', μ'(s'))``.
TD3 switches: ``twin_critics`` (``qf2``), ``target_policy_noise``, ``policy_delay``.
The actor loss is ``-Q(s, μ(s)) / mean|Q|  +  β ‖μ(s) - a_teacher(s)‖² / qdot_max²``
(TD3+BC's normalisation); β = 0 is plain DDPG / TD3.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from training.config import TrainConfig
from training.networks import Actor, Critic
from training.replay import Batch


@dataclass
class UpdateStats:
    critic_loss: float
    actor_loss: float | None
    q_mean: float
    bc_loss: float | None


class Learner:
    def __init__(self, cfg: TrainConfig, obs_dim: int, act_dim: int, action_limit: float) -> None:
        self.cfg = cfg
        self.action_limit = float(action_limit)
        self.actor = Actor(obs_dim, act_dim, cfg.hidden, action_limit, cfg.obs_clip)
        self.actor_target = copy.deepcopy(self.actor)
        self.qf1 = Critic(obs_dim, act_dim, cfg.hidden, cfg.critic_layer_norm)
        self.qf1_target = copy.deepcopy(self.qf1)
        critic_params = list(self.qf1.parameters())
        if cfg.twin_critics:
            self.qf2 = Critic(obs_dim, act_dim, cfg.hidden, cfg.critic_layer_norm)
            self.qf2_target = copy.deepcopy(self.qf2)
            critic_params += list(self.qf2.parameters())
        self.actor_opt = torch.optim.Adam(self.actor.net.parameters(), lr=cfg.actor_lr)
        self.critic_opt = torch.optim.Adam(critic_params, lr=cfg.critic_lr)
        self.num_updates = 0

    # -- helpers -----------------------------------------------------------------------
    def _norm(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor.normalizer(obs)

    def _q(self, obs_n: torch.Tensor, act: torch.Tensor, target: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        a = act / self.action_limit
        q1 = (self.qf1_target if target else self.qf1)(obs_n, a)
        q2 = None
        if self.cfg.twin_critics:
            q2 = (self.qf2_target if target else self.qf2)(obs_n, a)
        return q1, q2

    def sync_normalizer(self) -> None:
        """Copy the actor's (frozen) normaliser into its target."""
        self.actor_target.normalizer.load_state_dict(self.actor.normalizer.state_dict())

    # -- updates -----------------------------------------------------------------------
    def critic_update(self, b: Batch, generator: torch.Generator | None = None) -> tuple[float, float]:
        cfg = self.cfg
        with torch.no_grad():
            next_n = self._norm(b.next_obs)
            next_a = self.actor_target(b.next_obs)
            if cfg.target_policy_noise > 0:
                noise = torch.randn(next_a.shape, generator=generator) * cfg.target_policy_noise
                noise = noise.clamp(-cfg.target_noise_clip, cfg.target_noise_clip) * self.action_limit
                next_a = (next_a + noise).clamp(-self.action_limit, self.action_limit)
            q1_t, q2_t = self._q(next_n, next_a, target=True)
            q_t = torch.minimum(q1_t, q2_t) if q2_t is not None else q1_t
            next_q_value = b.reward + cfg.gamma * (1.0 - b.done) * q_t
        obs_n = self._norm(b.obs)
        q1, q2 = self._q(obs_n, b.action)
        loss = F.mse_loss(q1, next_q_value)
        if q2 is not None:
            loss = loss + F.mse_loss(q2, next_q_value)
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_opt.step()
        return float(loss.detach()), float(q1.detach().mean())

    def actor_update(self, b: Batch, bc_weight: float, rl: bool = True) -> tuple[float, float]:
        pi = self.actor(b.obs)
        bc = ((pi - b.teacher_action) / self.action_limit).pow(2).sum(-1).mean()
        loss = bc_weight * bc
        if rl and self.cfg.actor_q_weight > 0:
            q1, _ = self._q(self._norm(b.obs), pi)
            lam = 1.0 / q1.abs().mean().detach().clamp_min(1e-6)
            loss = loss - self.cfg.actor_q_weight * lam * q1.mean()
        self.actor_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.actor_opt.step()
        return float(loss.detach()), float(bc.detach())

    @torch.no_grad()
    def soft_update(self, actor: bool = True) -> None:
        """Polyak-average the targets toward the online networks (critics only with ``actor=False``)."""
        tau = self.cfg.tau
        pairs = [(self.actor, self.actor_target)] if actor else []
        pairs.append((self.qf1, self.qf1_target))
        if self.cfg.twin_critics:
            pairs.append((self.qf2, self.qf2_target))
        for net, tgt in pairs:
            for p, pt in zip(net.parameters(), tgt.parameters(), strict=True):
                pt.mul_(1.0 - tau).add_(p, alpha=tau)

    def update(self, b: Batch, bc_weight: float, generator: torch.Generator | None = None) -> UpdateStats:
        """One learner step: a critic update; every ``policy_delay`` steps an actor and target update."""
        closs, qm = self.critic_update(b, generator)
        self.num_updates += 1
        aloss = bcl = None
        if self.num_updates % self.cfg.policy_delay == 0:
            aloss, bcl = self.actor_update(b, bc_weight)
            self.soft_update()
        return UpdateStats(closs, aloss, qm, bcl)

    # -- persistence ---------------------------------------------------------------------
    def state_dict(self) -> dict:
        d = {"actor": self.actor.state_dict(), "actor_target": self.actor_target.state_dict(),
             "qf1": self.qf1.state_dict(), "qf1_target": self.qf1_target.state_dict(),
             "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
             "num_updates": self.num_updates}
        if self.cfg.twin_critics:
            d["qf2"] = self.qf2.state_dict()
            d["qf2_target"] = self.qf2_target.state_dict()
        return d

    def load_state_dict(self, d: dict) -> None:
        self.actor.load_state_dict(d["actor"])
        self.actor_target.load_state_dict(d["actor_target"])
        self.qf1.load_state_dict(d["qf1"])
        self.qf1_target.load_state_dict(d["qf1_target"])
        if self.cfg.twin_critics:
            self.qf2.load_state_dict(d["qf2"])
            self.qf2_target.load_state_dict(d["qf2_target"])
        self.actor_opt.load_state_dict(d["actor_opt"])
        self.critic_opt.load_state_dict(d["critic_opt"])
        self.num_updates = int(d["num_updates"])
