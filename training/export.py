"""Export a trained actor to one self-contained ONNX file with the ffsm metadata.

The graph takes the raw observation (Eq. 16 layout, physical units, float32, any batch
size) and returns the joint rates in rad/s: normalisation and action scaling are inside.
"""

from __future__ import annotations

import inspect
import json
import subprocess
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import onnx
import torch

from plant import model_format as mf
from plant.batch import EnvConfig
from plant.observation import OBS_DIM, ObservationParams
from plant.params import N_JOINTS
from training.atomic import atomic_write
from training.config import TrainConfig
from training.networks import Actor, Chooser, make_actor

OPSET = 18


class _Config(Protocol):
    """A run's settings as :func:`policy_metadata` records them (:class:`TrainConfig`, :class:`training.chooser.ChooserConfig`)."""

    def to_json(self) -> str: ...

    def env_config(self) -> EnvConfig: ...


class _Exported(torch.nn.Module):
    def __init__(self, actor: Actor | Chooser) -> None:
        super().__init__()
        self.actor = actor

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.actor(observation)


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                             cwd=Path(__file__).resolve().parent)
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def policy_metadata(env_cfg: EnvConfig, cfg: _Config | None = None, evaluation: dict[str, Any] | None = None,
                    version: str = "0.1.0", observation_params: ObservationParams | None = None) -> dict[str, str]:
    """The ``metadata_props`` of a policy trained on ``env_cfg`` (:mod:`plant.model_format`): its
    action limit and control step, the parameters of its input (``observation_params``; default:
    ``env_cfg``'s observation), its target, its training config and evaluation, the commit and a version."""
    params = env_cfg.observation_params if observation_params is None else observation_params
    return {
        mf.KEY_FORMAT_VERSION: mf.FORMAT_VERSION,
        mf.KEY_OBSERVATION_LAYOUT: mf.layout_json(params),
        mf.KEY_ACTION_LIMIT: repr(float(env_cfg.qdot_max)),  # the env's limit, not its float32 copy
        mf.KEY_DT: repr(float(env_cfg.dt)),
        mf.KEY_OBSERVATION_PARAMS: json.dumps(params.to_json()),
        mf.KEY_TARGET_DOMAIN: mf.target_domain_json(env_cfg.target_domain, env_cfg.target_position,
                                                    env_cfg.target_direction),
        mf.KEY_TRAINING_CONFIG: cfg.to_json() if cfg is not None else "{}",
        mf.KEY_EVALUATION: json.dumps(evaluation or {}),
        mf.KEY_GIT_COMMIT: git_commit(),
        mf.KEY_MODEL_VERSION: version,
    }


def export_actor(actor: Actor | Chooser, path: str | Path, cfg: _Config | None = None,
                 env_cfg: EnvConfig | None = None, evaluation: dict[str, Any] | None = None,
                 version: str = "0.1.0", overrides: dict[str, list[Any]] | None = None) -> Path:
    """Write ``actor`` to ``path`` (one file, opset ≥ 18, dynamic batch) with its metadata.

    ``env_cfg``: the env it was trained on (default: that of ``cfg``, its ``env_config()``, or the
    default env without ``cfg``); its rate limit must be the actor's output scale. A
    :class:`training.networks.Chooser` records its candidate settings, and its graph's input is the
    observation with their commands (:func:`plant.observation.with_candidates`). ``overrides``: the
    fields of ``cfg`` that the export changed from training, ``{field: [trained, exported]}``
    (:func:`with_fades`), written as ``ffsm.export_overrides``.
    """
    if env_cfg is None:
        env_cfg = cfg.env_config() if cfg is not None else EnvConfig()
    if float(actor.action_limit) != np.float32(env_cfg.qdot_max):
        raise ValueError(f"export: the actor's action limit {float(actor.action_limit)} rad/s differs from the "
                         f"env's qdot_max {env_cfg.qdot_max} rad/s")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = _Exported(actor.eval()).eval()
    params = actor.observation_params if isinstance(actor, Chooser) else None
    example = torch.zeros(2, OBS_DIM if params is None else params.input_dim)
    metadata = policy_metadata(env_cfg, cfg, evaluation, version, params)
    if overrides:
        metadata[mf.KEY_EXPORT_OVERRIDES] = json.dumps(overrides)
    proto = onnx_graph(model, example, mf.INPUT_NAME, mf.OUTPUT_NAME, metadata)
    # Atomic: a kill during the export never leaves a truncated model where a good one was.
    return atomic_write(path, lambda f: f.write(proto.SerializeToString()))


def onnx_graph(model: torch.nn.Module, example: torch.Tensor, input_name: str, output_name: str,
               metadata: dict[str, str]) -> onnx.ModelProto:
    """``model`` of one input (batch first, dynamic) and one output as a checked ONNX graph (opset
    :data:`OPSET`, weights inside) carrying ``metadata`` as its ``metadata_props``."""
    batch = torch.export.Dim("batch", min=1, max=1 << 20)
    onnx_program = torch.onnx.export(
        model, (example,), dynamo=True, input_names=[input_name], output_names=[output_name],
        dynamic_shapes={next(iter(inspect.signature(model.forward).parameters)): {0: batch}}, opset_version=OPSET,
        external_data=False, verbose=False,
    )
    if onnx_program is None:
        raise RuntimeError("export: torch.onnx.export returned no program")
    proto = onnx_program.model_proto
    # The exporter annotates nodes with source locations (absolute paths of this machine):
    # they say nothing about the model, so they do not ship.
    for node in proto.graph.node:
        del node.metadata_props[:]
    for value in list(proto.graph.value_info) + list(proto.graph.input) + list(proto.graph.output):
        del value.metadata_props[:]
    for init in proto.graph.initializer:
        del init.metadata_props[:]
    del proto.metadata_props[:]
    mf.set_metadata(proto, metadata)
    proto.producer_name = "ffsm"
    onnx.checker.check_model(proto, full_check=True)
    return proto


def read_checkpoint(checkpoint: str | Path) -> dict[str, Any]:
    """The dictionary of a ``best_actor.pt`` file, or of the one in the run folder ``checkpoint``."""
    p = Path(checkpoint)
    if p.is_dir():
        p = p / "best_actor.pt"
    d = torch.load(p, weights_only=False)
    if not isinstance(d, dict):
        raise ValueError(f"{str(p)!r}: expected a checkpoint dictionary, got {type(d).__name__}")
    return d


def with_fades(d: dict[str, Any], target: tuple[float, float] | None = None,
               barrier: float | None = None) -> tuple[dict[str, Any], dict[str, list[Any]]]:
    """A residual actor's checkpoint ``d`` whose correction fades differently from its training: at
    the target over ``target`` = (distance m, angle rad) (``residual_fade_distance`` /
    ``residual_fade_angle``), at the ``dls-limits`` barrier over ``barrier`` m
    (``residual_barrier_fade``); ``None`` keeps the trained one. The weights are the same: a fade is
    a fixed factor of the graph (:class:`training.networks.ResidualSpec`). Returns the checkpoint
    and the fields changed, ``{field: [trained, exported]}``. A wider fade at the target hands the last
    approach to the DLS command sooner; one at the barrier makes the output the command itself there."""
    if "chooser" in d:
        raise ValueError("fade: a chooser's run has no residual correction to fade")
    cfg = TrainConfig.from_dict(d["config"])
    if not cfg.residual:
        raise ValueError("fade: the run's actor is not residual (its config has residual = false), so it has no "
                         "correction to fade")
    new: dict[str, Any] = {}
    if target is not None:
        new |= {"residual_fade_distance": float(target[0]), "residual_fade_angle": float(target[1])}
    if barrier is not None:
        new["residual_barrier_fade"] = float(barrier)
    faded = replace(cfg, **new)  # TrainConfig's own range checks judge the new values
    return {**d, "config": asdict(faded)}, {k: [getattr(cfg, k), v] for k, v in new.items()}


def _actor_from(d: dict[str, Any]) -> tuple[Actor, TrainConfig]:
    cfg = TrainConfig.from_dict(d["config"])
    actor = make_actor(cfg, OBS_DIM, N_JOINTS, cfg.env_config().qdot_max)
    actor.load_state_dict(d["actor"])
    return actor.eval(), cfg


def load_actor(checkpoint: str | Path) -> tuple[Actor, TrainConfig]:
    """The actor of a ``best_actor.pt`` file (or a run folder) and its training config."""
    return _actor_from(read_checkpoint(checkpoint))


def load_run(checkpoint: str | Path) -> tuple[Actor | Chooser, _Config]:
    """What a ``best_actor.pt`` file (or a run folder) holds, read once: a DDPG or DAgger run's actor
    and its :class:`TrainConfig`, or a :mod:`training.chooser` run's chooser and its settings."""
    d = read_checkpoint(checkpoint)
    if "chooser" in d:
        from training.chooser import chooser_from

        return chooser_from(d)
    return _actor_from(d)


def without_records(evaluation: Any) -> Any:
    """An evaluation JSON without its per-episode ``records`` lists, at any depth (``ffsm evaluate
    --targets random`` keeps one per controller): the summaries that the model's metadata holds."""
    if isinstance(evaluation, dict):
        return {k: without_records(v) for k, v in evaluation.items() if k != "records"}
    if isinstance(evaluation, list):
        return [without_records(v) for v in evaluation]
    return evaluation


def export_run(run: str | Path, out: str | Path, evaluation_json: str | None = None,
               target_fade: tuple[float, float] | None = None, barrier_fade: float | None = None) -> Path:
    """Export the run ``run`` (a folder or its ``best_actor.pt``: a DDPG or DAgger run's actor, or a
    :mod:`training.chooser` run's chooser) to ``out``, with the evaluation JSON ``evaluation_json``;
    ``target_fade`` (m, rad) and ``barrier_fade`` (m): a residual actor's fades in place of its
    training ones (:func:`with_fades`)."""
    overrides = None
    if target_fade is None and barrier_fade is None:
        actor, cfg = load_run(run)
    else:
        d, overrides = with_fades(read_checkpoint(run), target_fade, barrier_fade)
        actor, cfg = _actor_from(d)
    evaluation = without_records(json.loads(Path(evaluation_json).read_text())) if evaluation_json else None
    if isinstance(evaluation, dict) and isinstance(evaluation.get("model"), str):
        evaluation["model"] = Path(evaluation["model"]).name  # the file evaluated, not where it lay on that machine
    return export_actor(actor, out, cfg, evaluation=evaluation, overrides=overrides)

