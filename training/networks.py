"""Actor and critic networks. Observation normalisation and action scaling are buffers
inside the actor, so the exported ONNX graph takes raw observations and returns rad/s."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from plant.observation import OBS_DIM, ObservationParams, observation_slices
from plant.params import N_JOINTS

if TYPE_CHECKING:
    from training.config import TrainConfig

_SLICES = observation_slices()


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


def target_fade(d_et: Any, a_et: Any, distance: float, angle: float) -> Any:
    """``min(1, d_et / distance + a_et / angle)²``, tensors or arrays of any shape: 1 outside the zone
    ``d_et / distance + a_et / angle < 1`` around the target, falling quadratically to 0 at it (the
    one fade of the learned terms near the target: the residual's correction, the chooser's choice)."""
    x = d_et / distance + a_et / angle
    x = torch.clamp(x, max=1.0) if isinstance(x, torch.Tensor) else np.minimum(x, 1.0)
    return x * x


@dataclass(frozen=True)
class ResidualSpec:
    """How a residual actor adds its correction to the observation's ``dls_rates`` feature."""

    scale: float = 1.0
    """Bound of the correction, as a fraction of the action limit."""
    fade_distance: float = 0.0
    """With ``fade_angle``: the correction is multiplied by ``min(1, d_et / fade_distance +
    a_et / fade_angle)²`` (0 and 0: no fade), m."""
    fade_angle: float = 0.0
    """The angle scale of the fade, rad."""
    barrier_distance: float = 0.0
    """With ``barrier_width`` > 0: the d_min at which the correction is zero, m."""
    barrier_width: float = 0.0
    """> 0: the correction is multiplied by ``clip((d_min - barrier_distance) / barrier_width, 0, 1)``
    too (0: no such fade), m."""

    def fade(self, d_et: Any, a_et: Any) -> Any:
        """:func:`target_fade` at ``fade_distance`` and ``fade_angle`` (1 without a fade), for tensors or
        arrays of any shape."""
        if self.fade_distance <= 0:
            return d_et * 0 + 1
        return target_fade(d_et, a_et, self.fade_distance, self.fade_angle)

    def barrier(self, d_min: Any) -> Any:
        """``clip((d_min - barrier_distance) / barrier_width, 0, 1)`` (1 without that fade), for
        tensors or arrays of any shape."""
        if self.barrier_width <= 0:
            return d_min * 0 + 1
        x = (d_min - self.barrier_distance) / self.barrier_width
        return torch.clamp(x, 0.0, 1.0) if isinstance(x, torch.Tensor) else np.clip(x, 0.0, 1.0)


def observation_fade(spec: ResidualSpec | None, obs: np.ndarray) -> np.ndarray:
    """The residual fades of raw observations ``(N, OBS_DIM)`` (at the target and at the barrier),
    ``(N, 1)`` (ones without a fade)."""
    if spec is None:
        return np.ones((obs.shape[0], 1))
    return np.asarray(spec.fade(obs[:, _SLICES["d_et"]].astype(float), obs[:, _SLICES["a_et"]].astype(float))
                      * spec.barrier(obs[:, _SLICES["d_min"]].astype(float)))


class Actor(nn.Module):
    """μ(s): raw observation → joint rates in ``[-action_limit, action_limit]`` rad/s.

    Plain: ``tanh(net(norm(obs))) · action_limit``. Residual (``residual`` given):
    ``clip(dls_rates + g · scale · action_limit · tanh(net(norm(obs))), ±action_limit)`` where
    ``dls_rates`` is the observation's classical DLS command (read from the raw observation, so the
    exported graph still takes the raw observation alone), ``g`` the fades of :class:`ResidualSpec`
    (at the target and at the barrier; 1 without them), and the last layer starts at zero, so the
    untrained actor *is* the DLS command.
    """

    action_limit: torch.Tensor

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, action_limit: float, obs_clip: float,
                 residual: ResidualSpec | None = None) -> None:
        super().__init__()
        self.normalizer = ObsNormalizer(obs_dim, obs_clip)
        self.net = mlp(obs_dim, hidden, act_dim)
        self.register_buffer("action_limit", torch.tensor(float(action_limit)))
        self.residual = residual
        if residual is not None:
            last = self.net[-1]
            assert isinstance(last, nn.Linear)
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        out = torch.tanh(self.net(self.normalizer(obs)))
        spec = self.residual
        if spec is None:
            return out * self.action_limit
        correction = out * (spec.scale * self.action_limit)
        if spec.fade_distance > 0:
            correction = correction * spec.fade(obs[..., _SLICES["d_et"]], obs[..., _SLICES["a_et"]])
        if spec.barrier_width > 0:
            correction = correction * spec.barrier(obs[..., _SLICES["d_min"]])
        base = obs[..., _SLICES["dls_rates"]]
        return torch.clamp(base + correction, -self.action_limit, self.action_limit)


def make_actor(cfg: TrainConfig, obs_dim: int, act_dim: int, action_limit: float) -> Actor:
    """The actor of a run of ``cfg`` (plain, or residual with ``cfg.residual``)."""
    residual = (ResidualSpec(cfg.residual_scale, cfg.residual_fade_distance, cfg.residual_fade_angle,
                             cfg.teacher_d_safe + cfg.teacher_d_margin, cfg.residual_barrier_fade)
                if cfg.residual else None)
    return Actor(obs_dim, act_dim, cfg.hidden, action_limit, cfg.obs_clip, residual)


class Critic(nn.Module):
    """Q(s, a) on the actor's normalised observation and the action scaled to ±1."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, layer_norm: bool) -> None:
        super().__init__()
        self.net = mlp(obs_dim + act_dim, hidden, 1, layer_norm)

    def forward(self, obs_n: torch.Tensor, act_scaled: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat((obs_n, act_scaled), dim=-1)).squeeze(-1)


class Chooser(nn.Module):
    """A policy that chooses among the commands of K settings of ``dls-limits``
    (:attr:`plant.observation.ObservationParams.candidates`) rather than correcting one.

    Its input is the raw observation followed by the candidates' commands ``u_1 .. u_K``
    (:func:`plant.observation.with_candidates`, ``(N, OBS_DIM + 7 K)``); an MLP on the normalised
    observation and the commands' differences from the first, ``(u_k - u_1) / limit``, gives K
    logits, and the output is the convex combination ``Σ w_k u_k`` of ``w = softmax(logits)``. With
    ``fade`` ``(distance, angle)``, the weights hand over to the first setting near the target,
    ``w = g softmax(logits) + (1 - g) e_1`` with ``g`` :func:`target_fade` of the observation's d_et and
    a_et, so that inside that zone the chooser is the first setting's command and converges onto its
    fixed point (as the residual actor converges onto its DLS's). Each command keeps
    to the rate box, the joint range and the self-collision barrier, which are linear constraints
    in the rates, so their convex combination keeps to them too; the final clip to the rate limit
    only guards float32 rounding. Fitted by :mod:`training.chooser` to ``dls-lookahead``'s scores.
    """

    action_limit: torch.Tensor

    def __init__(self, observation_params: ObservationParams, hidden: int, action_limit: float,
                 obs_clip: float = 10.0, fade: tuple[float, float] | None = None) -> None:
        super().__init__()
        if not observation_params.candidates:
            raise ValueError("Chooser: observation_params has no candidates to choose among")
        if fade is not None and not (fade[0] > 0 and fade[1] > 0):
            raise ValueError(f"Chooser: fade (distance, angle) must both be > 0, got {fade!r}")
        self.observation_params = observation_params
        self.fade = fade
        self.k = len(observation_params.candidates)
        self.normalizer = ObsNormalizer(OBS_DIM, obs_clip)
        self.net = mlp(OBS_DIM + N_JOINTS * self.k, hidden, self.k)
        self.register_buffer("action_limit", torch.tensor(float(action_limit)))

    def candidates(self, x: torch.Tensor) -> torch.Tensor:
        """The candidates' commands ``(N, K, 7)`` of inputs ``(N, OBS_DIM + 7 K)``."""
        return x[..., OBS_DIM:].reshape(-1, self.k, N_JOINTS)

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """The K logits ``(N, K)`` of inputs ``(N, OBS_DIM + 7 K)``."""
        u = self.candidates(x)
        spread = ((u - u[:, :1]) / self.action_limit).reshape(-1, N_JOINTS * self.k)
        return self.net(torch.cat([self.normalizer(x[..., :OBS_DIM]), spread], dim=-1))

    def weights(self, x: torch.Tensor) -> torch.Tensor:
        """The weights ``(N, K)`` of the candidates' commands (see the class)."""
        w = torch.softmax(self.logits(x), dim=-1)
        if self.fade is None:
            return w
        g = target_fade(x[..., _SLICES["d_et"]], x[..., _SLICES["a_et"]], *self.fade)
        return torch.cat([g * w[:, :1] + (1.0 - g), g * w[:, 1:]], dim=-1)  # g w + (1 - g) e_1

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = self.weights(x)
        out = (w.unsqueeze(-1) * self.candidates(x)).sum(dim=1)
        return torch.clamp(out, -self.action_limit, self.action_limit)
