"""Actor and critic networks. Observation normalisation and action scaling are buffers
inside the actor, so the exported ONNX graph takes raw observations and returns rad/s."""

from __future__ import annotations

import torch
from torch import nn


class ObsNormalizer(nn.Module):
    """``clip((obs - mean) / std, ±clip)`` with frozen statistics (set from warm-up data)."""

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self, dim: int, clip: float) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))
        self.clip = float(clip)

    @torch.no_grad()
    def fit(self, obs: torch.Tensor, std_floor: float = 1e-2) -> None:
        self.mean.copy_(obs.mean(0))
        self.std.copy_(obs.std(0).clamp_min(std_floor))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.clamp((obs - self.mean) / self.std, -self.clip, self.clip)


def mlp(inp: int, hidden: int, out: int, layer_norm: bool = False) -> nn.Sequential:
    layers: list[nn.Module] = []
    d = inp
    for _ in range(2):
        layers.append(nn.Linear(d, hidden))
        if layer_norm:
            layers.append(nn.LayerNorm(hidden))
        layers.append(nn.ReLU())
        d = hidden
    layers.append(nn.Linear(d, out))
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """μ(s): raw observation → joint rates in ``[-action_limit, action_limit]`` rad/s."""

    action_limit: torch.Tensor

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, action_limit: float, obs_clip: float) -> None:
        super().__init__()
        self.normalizer = ObsNormalizer(obs_dim, obs_clip)
        self.net = mlp(obs_dim, hidden, act_dim)
        self.register_buffer("action_limit", torch.tensor(float(action_limit)))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(self.normalizer(obs))) * self.action_limit


class Critic(nn.Module):
    """Q(s, a) on the actor's normalised observation and the action scaled to ±1."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, layer_norm: bool) -> None:
        super().__init__()
        self.net = mlp(obs_dim + act_dim, hidden, 1, layer_norm)

    def forward(self, obs_n: torch.Tensor, act_scaled: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat((obs_n, act_scaled), dim=-1)).squeeze(-1)
