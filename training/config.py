"""Training configuration: one documented field per hyperparameter, and the presets."""

from __future__ import annotations

import ast
import inspect
import json
import math
import textwrap
import types
import typing
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from plant.barrier import CollisionBarrier
from plant.batch import REWARDS, EnvConfig
from plant.controllers import DLSConfig
from plant.domain import DEFAULT_DOMAIN
from plant.params import BARRIER_MARGIN, JOINT_RATE_LIMIT, SAFE_DISTANCE
from plant.starts import START_SETS

TEACHERS = ("dls-barrier", "dls-limits", "dls", "none")
"""Demonstrators of the behaviour-cloning term (:class:`training.collector.Teacher`)."""
WARMUP_POLICIES = ("teacher", "random")
"""Actions before ``learning_starts``."""


FIELD_RANGES: dict[str, str] = {
    **dict.fromkeys(("seed", "eval_seed", "learning_starts", "bc_decay_steps", "pretrain_actor_updates",
                     "pretrain_critic_updates", "success_hold_steps", "bc_q_filter_after_steps",
                     "residual_barrier_fade"), "non_negative"),
    **dict.fromkeys(("qdot_max", "wall_time_s", "updates_per_step", "obs_clip",
                     "teacher_barrier_gamma", "teacher_d_safe", "teacher_d_active", "residual_scale",
                     "awr_temperature", "awr_max_weight"), "positive"),
    **dict.fromkeys(("gamma", "tau", "her_fraction"), "probability"),
    "shaping_gamma": "finite",
    "target_max_share": "share",
    "target_share_start": "share",
}
"""The accepted values of a :class:`TrainConfig` number, by field: ``"non_negative"`` (>= 0),
``"positive"`` (> 0), ``"probability"`` (in [0, 1]), ``"share"`` (in (0, 1]), ``"finite"`` (any
finite number). A field not
named here: an ``int`` is a count >= 1, a ``float`` a number >= 0 (gains, weights, noise
fractions, margins, learning rates: 0 freezes a network). Every number is finite, except ``wall_time_s`` (inf: no limit). The
``ffsm train`` flags parse with the same ranges."""
_RANGE_TEXT = {"non_negative": ">= 0", "positive": "> 0", "probability": "in [0, 1]", "share": "in (0, 1]",
               "finite": "finite", "count": ">= 1"}
_INFINITE_OK = frozenset({"wall_time_s"})


def field_range(name: str, kind: type) -> str:
    """The range name of field ``name`` of type ``kind`` (see :data:`FIELD_RANGES`)."""
    return FIELD_RANGES.get(name, "count" if kind is int else "non_negative")


def check_field(name: str, kind: Any, value: Any, rng: str | None = None) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``value`` is of the field's type and range (``rng``,
    a key of :data:`_RANGE_TEXT`; by default the :class:`TrainConfig` field's, :func:`field_range`)."""
    if isinstance(kind, types.UnionType):  # ``float | None``
        if value is None:
            return
        (kind,) = (a for a in typing.get_args(kind) if a is not type(None))
    if kind is bool or kind is str:
        if not isinstance(value, kind):
            raise ValueError(f"{name}: expected a {kind.__name__}, got {value!r}")
        return
    if kind not in (int, float):
        return
    what = "an integer" if kind is int else ("a number" if name in _INFINITE_OK else "a finite number")
    ok_type = isinstance(value, int) if kind is int else isinstance(value, (int, float))
    if isinstance(value, bool) or not ok_type:
        raise ValueError(f"{name}: expected {what}, got {value!r}")
    rng = rng or field_range(name, kind)
    finite = math.isfinite(value) or (name in _INFINITE_OK and value == math.inf)
    ok = finite and {"non_negative": value >= 0, "positive": value > 0, "probability": 0 <= value <= 1,
                     "share": 0 < value <= 1, "finite": True, "count": value >= 1}[rng]
    if not ok:
        raise ValueError(f"{name}: expected {what} {_RANGE_TEXT[rng]}, got {value!r}")


def check_fields(config: Any, ranges: dict[str, str]) -> None:
    """:func:`check_field` on every field of the dataclass ``config``, with the range ``ranges`` names for each
    number (flags and names have no range; the one range check of the DAgger and chooser run settings)."""
    hints = typing.get_type_hints(type(config))
    for f in fields(config):
        kind = hints[f.name]
        check_field(f.name, kind, getattr(config, f.name), None if kind in (bool, str) else ranges[f.name])


@dataclass(frozen=True)
class TrainConfig:
    """Every setting of a training run (saved beside each checkpoint and in the ONNX file)."""

    preset: str = "fast"
    """Name of the preset these values came from."""
    seed: int = 1
    """Seed of every random generator of the run (env starts, noise, network init)."""
    reward: str = field(default="apf", metadata={"choices": REWARDS})
    """``"apf"``: r = U_{t+1} - U_t (Eq. 18); ``"potential"``: r = U_{t+1} (Ref. [36])."""
    shaping_gamma: float | None = None
    """γ_s of r = γ_s U_{t+1} - U_t; ``None`` uses 1 (Eq. 18), a number such as ``gamma``
    gives potential-based shaping (Ng et al. 1999)."""
    num_envs: int = 16
    """Episodes stepped together by the batched env."""
    qdot_max: float = JOINT_RATE_LIMIT
    """Joint-rate limit of the env, rad/s: the bound of every action, the actor's output scale,
    the unit of the noises and the rate limit of the observation's ``dls_rates`` feature (the
    exported model records it as its action limit and in its observation params)."""
    targets: str = field(default="paper", metadata={"choices": ("paper", "domain")})
    """``"paper"``: every episode has the paper's target; ``"domain"``: goal-conditioned, each
    episode draws its target from the reach domain (:mod:`plant.domain`), the export declares
    that domain and the held-out evaluation draws targets too."""
    target_max_share: float = DEFAULT_DOMAIN.max_share
    """With ``targets="domain"``: the domain's deepest wrist-point share of the arm's reach."""
    target_share_start: float | None = None
    """With ``targets="domain"``: a curriculum from the inner domain outward. Training targets are
    drawn at most this deep at the start, and the deepest share grows linearly to
    ``target_max_share`` over ``target_curriculum_steps`` env steps (the held-out evaluation and the
    export use the whole domain throughout); ``None``: the whole domain from the start."""
    target_curriculum_steps: int = 1_000_000
    """With ``target_share_start``: env steps over which the training targets' deepest share grows
    to ``target_max_share``."""
    starts: str = field(default="random", metadata={"choices": tuple(START_SETS)})
    """Start set of the training episodes and of the held-out evaluation during training
    (:data:`plant.starts.START_SETS`: ``random`` uniform in ±π/2, ``near-collision``, ``beyond``,
    ``far``, or ``mixed``, a quarter of each)."""
    max_episode_steps: int = 2000
    """Training episodes are truncated after this many steps (evaluation uses 8000)."""
    max_episodes: int = 100_000
    """Stop after this many finished training episodes."""
    total_steps: int = 3_000_000
    """Stop after this many env steps (summed over the batched envs)."""
    wall_time_s: float = 7200.0
    """Stop after this much wall time (all sessions of a resumed run together), s."""
    hidden: int = 256
    """Units per hidden layer (two hidden layers in actor and critic)."""
    critic_layer_norm: bool = True
    """LayerNorm after each hidden layer of the critic."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 3e-4
    """Adam learning rate of the critic."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """Soft target update rate."""
    buffer_size: int = 500_000
    """Replay buffer capacity, transitions."""
    batch_size: int = 256
    """Minibatch size of each update."""
    learning_starts: int = 20_000
    """Env steps collected before the first update (the paper: when the buffer is full)."""
    updates_per_step: float = 1.0 / 16.0
    """Gradient updates per env transition (update-to-data ratio)."""
    exploration_noise: float = 0.2
    """Std of the Gaussian action noise, as a fraction of the rate limit (with a residual actor's
    fade, times that fade: the noise explores the correction)."""
    warmup_policy: str = field(default="teacher", metadata={"choices": WARMUP_POLICIES})
    """Actions before ``learning_starts``: ``"teacher"`` (noisy teacher) or ``"random"``."""
    twin_critics: bool = True
    """TD3: two critics, the smaller target value is used."""
    target_policy_noise: float = 0.2
    """TD3: std of the target-policy smoothing noise (fraction of the limit); 0 = off."""
    target_noise_clip: float = 0.5
    """TD3: clip of the target-policy smoothing noise (fraction of the limit)."""
    policy_delay: int = 2
    """TD3: actor and target updates every this many critic updates; 1 = DDPG."""
    teacher: str = field(default="dls-barrier", metadata={"choices": TEACHERS})
    """Demonstrator for the behaviour-cloning term: ``"dls-barrier"``, ``"dls-limits"`` (the DLS that
    respects the joint range and the barrier, :func:`plant.controllers.dls_limits_rates`), ``"dls"``
    or ``"none"``."""
    teacher_position_gain: float = DLSConfig.position_gain
    """Teacher: DLS tip velocity per metre of position error, 1/s (the observation's
    ``dls_rates`` is reused where the teacher's DLS equals the observation's)."""
    teacher_pointing_gain: float = DLSConfig.pointing_gain
    """Teacher: DLS angular rate per radian of pointing error, 1/s."""
    teacher_damping: float = DLSConfig.damping
    """Teacher: DLS damping λ."""
    teacher_barrier_gamma: float = CollisionBarrier.gamma
    """Teacher ``"dls-barrier"`` / ``"dls-limits"``: γ of the self-collision barrier ``ḋ ≥ -γ (d - d_safe - d_margin)``, 1/s."""
    teacher_d_safe: float = SAFE_DISTANCE
    """Teacher ``"dls-barrier"`` / ``"dls-limits"``: contact distance of two links, m."""
    teacher_d_margin: float = BARRIER_MARGIN
    """Teacher ``"dls-barrier"`` / ``"dls-limits"``: the barrier aims at ``d_safe + d_margin``, m."""
    teacher_d_active: float = CollisionBarrier.d_active
    """Teacher ``"dls-barrier"`` / ``"dls-limits"``: link pairs farther apart than this are not constrained, m."""
    bc_weight_start: float = 2.5
    """β of the actor loss -Q/|Q| + β ‖π(s) - a_teacher(s)‖² / qdot_max² at the start."""
    bc_weight_end: float = 1.0
    """β at the end of ``bc_decay_steps`` (kept from then on; never zero by default)."""
    bc_decay_steps: int = 2_000_000
    """Env steps over which β goes linearly from start to end."""
    actor_q_weight: float = 1.0
    """Weight of the critic's -Q/|Q| term in the actor loss; 0 leaves behaviour cloning on the
    replay states alone (DAgger-like: the student's states, the teacher's labels)."""
    actor_awr_weight: float = 0.0
    """Weight α of the advantage-weighted regression onto the replayed actions in the actor loss
    (AWAC, Nair et al. 2020; CRR, Wang et al. 2020; :mod:`training.learner`): the actor moves toward
    the actions it took (exploration noise included) that the critics rate above its own, weighted by
    ``exp(A / (awr_temperature σ_A))``, and never off the data's support, where the ``-Q`` term's
    gradient can lead it; 0: off (set ``actor_q_weight`` 0 for the regression alone)."""
    awr_temperature: float = 1.0
    """With ``actor_awr_weight``: the temperature T of the weights, in units of the minibatch's standard
    deviation of the advantage (smaller: only the best replayed actions count)."""
    awr_max_weight: float = 20.0
    """With ``actor_awr_weight``: the largest weight of one replayed action (before the weights are
    normalised over the minibatch)."""
    bc_q_filter: bool = False
    """Q-filtered demonstrations (Nair et al. 2018): the behaviour-cloning term counts only the
    replayed states where the critics rate the teacher's action above the actor's,
    ``min_i Q_i(s, a_teacher) > min_i Q_i(s, μ(s))`` (the ensemble's minimum: the actor climbs
    ``Q_1``, which therefore flatters it), so that the student may leave a worse teacher behind."""
    bc_q_filter_after_steps: int = 0
    """With ``bc_q_filter``: the filter applies from this many env steps on; before, every replayed
    state is imitated (the student first reaches its teacher, then may pass it)."""
    n_step: int = 1
    """Length of the critic's returns: ``Σ_{k<n} γ^k r_{t+k} + γ^n Q'(s_{t+n})``, cut at the end of
    an episode (1: the one-step target of DDPG/TD3)."""
    dls_feature: str = field(default="dls", metadata={"choices": ("dls", "dls-limits")})
    """The observation's ``dls_rates`` feature (:attr:`plant.batch.EnvConfig.dls_feature`): the plain
    DLS command, or the joint-range-aware ``dls-limits`` command; a residual actor corrects it."""
    residual: bool = False
    """Residual actor (Silver et al. 2018; Johannink et al. 2019): the output is the observation's
    ``dls_rates`` (the classical DLS command, computed by the observation builder) plus a learned
    correction that is zero at initialisation, clipped to ±qdot_max; inside the exported graph."""
    residual_scale: float = 1.0
    """Residual actor: the correction's bound, as a fraction of qdot_max."""
    residual_fade_distance: float = 0.0
    """Residual actor: with this and ``residual_fade_angle`` > 0 the correction is multiplied by
    ``min(1, d_et / residual_fade_distance + a_et / residual_fade_angle)²``, so it vanishes
    quadratically at the target and the DLS command's convergence rules the last approach, m
    (0: no fade)."""
    residual_fade_angle: float = 0.0
    """Residual actor: the angle scale of that fade, rad (0: no fade)."""
    residual_barrier_fade: float = 0.0
    """Residual actor: > 0 multiplies the correction by ``clip((d_min - d_barrier) / this, 0, 1)``
    too, where ``d_barrier = teacher_d_safe + teacher_d_margin`` is the distance the ``dls-limits``
    feature's barrier holds, so at the barrier the output is the feature itself and no correction
    can push two links into each other, m (0: no such fade)."""
    her_fraction: float = 0.0
    """With ``targets="domain"``: hindsight relabelling (HER, :mod:`training.her`), the share of each
    minibatch replayed toward the pose the tip reached up to ``her_horizon`` steps later in the same
    episode (0: none)."""
    her_horizon: int = 100
    """With ``her_fraction``: the relabelled target is the tip's pose 1..this many steps on."""
    success_hold_steps: int = 0
    """Training episodes end in success only after the success criterion has held this many
    consecutive steps (the reward goes on meanwhile, so the policy learns to converge and stay,
    not to cross the threshold); 0: the first step that meets it ends the episode (the paper)."""
    pretrain_actor_updates: int = 3000
    """Behaviour-cloning updates of the actor on the warm-up data before RL."""
    pretrain_critic_updates: int = 3000
    """TD updates of the critic on the warm-up data before the actor uses it."""
    obs_clip: float = 10.0
    """Normalised observations are clipped to ±this (inside the exported graph too)."""
    eval_every_steps: int = 100_000
    """Deterministic held-out evaluation every this many env steps."""
    eval_episodes: int = 100
    """Held-out starts per evaluation."""
    eval_max_steps: int = 4000
    """Step cap of the periodic evaluation episodes."""
    eval_seed: int = 10_007
    """Seed of the held-out starts (never used for training starts)."""
    checkpoint_every_steps: int = 100_000
    """Checkpoint (with replay buffer) every this many env steps."""
    torch_threads: int = 1
    """torch intra-op threads (one is fastest for these small networks)."""

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for f in fields(self):
            value = getattr(self, f.name)
            choices = f.metadata.get("choices")
            if choices is not None and value not in choices:
                raise ValueError(f"{f.name}: expected one of {list(choices)}, got {value!r}")
            check_field(f.name, hints[f.name], value)
        if self.n_step > 1 and self.buffer_size % self.num_envs:
            raise ValueError(f"buffer_size: n_step > 1 needs a multiple of num_envs ({self.num_envs}), "
                             f"got {self.buffer_size}")
        if self.target_share_start is not None and (
                self.targets != "domain" or self.target_share_start > self.target_max_share):
            raise ValueError(f"target_share_start: a curriculum needs targets='domain' and a start share at most "
                             f"target_max_share ({self.target_max_share:.4g}), got targets={self.targets!r}, "
                             f"target_share_start={self.target_share_start}")
        if self.her_fraction > 0 and (self.targets != "domain" or self.reward != "apf"
                                      or self.teacher not in ("dls-limits", "dls", "none")):
            raise ValueError(f"her_fraction: hindsight relabelling needs targets='domain', reward='apf' and the teacher "
                             f"'dls-limits', 'dls' or 'none', got targets={self.targets!r}, reward={self.reward!r}, "
                             f"teacher={self.teacher!r}")
        if self.residual and (self.residual_fade_distance > 0) != (self.residual_fade_angle > 0):
            raise ValueError("residual_fade_distance, residual_fade_angle: expected both > 0 (a fade) or both 0 "
                             f"(none), got {self.residual_fade_distance} and {self.residual_fade_angle}")

    def env_config(self) -> EnvConfig:
        """The training env: these settings, the env's defaults for everything else."""
        gs = 1.0 if self.shaping_gamma is None else float(self.shaping_gamma)
        return EnvConfig(max_steps=self.max_episode_steps, reward=self.reward, shaping_gamma=gs, qdot_max=self.qdot_max,
                         target_sampling="fixed" if self.targets == "paper" else "domain",
                         target_max_share=self.target_max_share, success_hold_steps=self.success_hold_steps,
                         start_set=self.starts, dls_feature=self.dls_feature)

    def target_share(self, env_steps: int) -> float:
        """The deepest share of the training targets after ``env_steps`` env steps (the curriculum of
        ``target_share_start``; ``target_max_share`` without one)."""
        if self.target_share_start is None:
            return self.target_max_share
        f = min(1.0, env_steps / self.target_curriculum_steps)
        return self.target_share_start + f * (self.target_max_share - self.target_share_start)

    def eval_env_config(self) -> EnvConfig:
        """The env of the periodic held-out evaluation: the training env, but an episode ends at
        the first success (the paper's criterion, as ``ffsm evaluate`` measures it)."""
        return replace(self.env_config(), success_hold_steps=0)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2, sort_keys=True)

    @classmethod
    def check_names(cls, names: Iterable[str]) -> None:
        """Raise ``ValueError`` naming every one of ``names`` that is not a field."""
        unknown = set(names) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"training config: unknown fields {sorted(unknown)}")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        cls.check_names(data)
        return cls(**data)


def field_docs(cls: type) -> dict[str, str]:
    """The docstring written under each field of the dataclass ``cls`` (house style), by name."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0]
    if not isinstance(body, ast.ClassDef):
        raise TypeError(f"field_docs: {cls!r} is not a class")
    docs = {}
    for stmt, nxt in zip(body.body, body.body[1:], strict=False):
        if (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name) and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str)):
            docs[stmt.target.id] = inspect.cleandoc(nxt.value.value)
    return docs


PAPER = TrainConfig(
    preset="paper",
    reward="apf",
    num_envs=1,
    max_episode_steps=8000,
    max_episodes=5000,
    total_steps=32_000_000,
    wall_time_s=float("inf"),
    hidden=200,
    critic_layer_norm=False,
    actor_lr=1e-3,
    critic_lr=1e-3,
    buffer_size=80_000,
    batch_size=32,
    learning_starts=80_000,
    updates_per_step=1.0,
    exploration_noise=0.1,
    warmup_policy="random",
    twin_critics=False,
    target_policy_noise=0.0,
    policy_delay=1,
    teacher="none",
    bc_weight_start=0.0,
    bc_weight_end=0.0,
    pretrain_actor_updates=0,
    pretrain_critic_updates=0,
)
"""Section 4.1 exactly: 2×200 networks, lr 1e-3, buffer 80,000, minibatch 32, 8000 steps
per episode, 5000 episodes, learning starts when the buffer is full; plain DDPG."""

FAST = TrainConfig()
"""Tuned for this 2-core CPU (see models/policy.md for what differs from the paper and why)."""

RESIDUAL = replace(
    FAST,
    preset="residual",
    teacher="dls-limits",
    residual=True,
    residual_fade_distance=0.05,
    residual_fade_angle=math.radians(1.0),
    n_step=3,
    success_hold_steps=100,
    eval_every_steps=50_000,
)
"""``fast`` with the joint-range-aware teacher ``dls-limits`` and the levers that make the student
converge: a residual actor on the observation's DLS command (the correction fades quadratically
inside the success zone, so the target stays the DLS's fixed point), 3-step returns, a held-out
evaluation every 50,000 steps, and training episodes that succeed only after holding the target
zone 100 steps (3 s). The Q-filter (``bc_q_filter``) is off: measured with this recipe, filtering
from the start fell to 29 % held-out success / 35 % collisions at 50,000 steps where unfiltered
cloning was at 76 % / 20 %, and switching it on at 300,000 steps took a 91 % / 4 % actor to
61–69 % / 17–22 % within 200,000 steps (models/policy.md). One command per seed:
``ffsm train --preset residual --seed N --out runs/residual-sN``."""

RESIDUAL_LIMITS = replace(RESIDUAL, preset="residual-limits", dls_feature="dls-limits")
"""``residual`` with the correction on the teacher's own command: the observation's ``dls_rates``
feature is the joint-range-aware DLS (``dls-limits``, the teacher), so the untrained actor *is* the
teacher (joint range, barrier and all) and learning starts from its success rate, not from the plain
DLS's. ``ffsm train --preset residual-limits --seed N --out runs/residual-limits-sN``."""

PRESETS = {"paper": PAPER, "fast": FAST, "residual": RESIDUAL, "residual-limits": RESIDUAL_LIMITS}


def preset(name: str, **overrides: Any) -> TrainConfig:
    """The preset ``name`` with ``overrides`` (field names of :class:`TrainConfig`) applied."""
    if name not in PRESETS:
        raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {name!r}")
    TrainConfig.check_names(overrides)
    return replace(PRESETS[name], **overrides)
