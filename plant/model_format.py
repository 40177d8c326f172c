"""The contract between a trained policy file and the runtime (no torch, no onnxruntime).

A policy is one self-contained ONNX file:

* input ``observation``: float32 ``(batch, OBS_DIM)``, the raw observation of
  :func:`plant.observation.build_observation` in physical units (normalisation is inside); for a
  choosing policy, whose ``ffsm.observation_params`` carry ``"candidates"``, ``(batch, OBS_DIM + 7 K)``:
  that observation followed by the commands of its K candidate settings
  (:func:`plant.observation.with_candidates`, which the runtime calls; the layout key says so);
* output ``joint_rates``: float32 ``(batch, 7)``, rad/s, already scaled to the limits;
* ``metadata_props`` with the keys below (string values; JSON where noted).

Format history: ``"2"`` adds ``ffsm.observation_params`` (the DLS gains, damping and rate limit
behind the ``dls_rates`` feature and ``K_d``, ``K_a`` behind ``potential``); ``"1"`` files lack it,
so the runtime cannot know which observation they were trained on and refuses them. Within format
``"2"``, ``ffsm.observation_params`` may carry ``"limits"`` (the ``dls_rates`` feature is then the
joint-range-aware DLS, :attr:`plant.observation.ObservationParams.limits`, with its settings and the
joint range); files without it load unchanged, and a runtime that predates it refuses such a file
naming the unknown field, rather than build another observation than the policy's. The same holds
for ``"candidates"`` (a choosing policy's settings, whose commands follow the observation in its input).

``ffsm.target_domain`` is one of the kinds ``single`` (what the shipped model has), ``box``,
``reach`` (:class:`plant.domain.ReachDomain`, the goal-conditioned policy's: written by
:func:`target_domain_json`) and ``any``. A new kind needs no new format version: format-2 files
of the older kinds load unchanged, and a runtime that predates a kind refuses a file with it,
naming the kinds it knows.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any, Protocol

from plant.domain import ReachDomain
from plant.observation import OBS_DIM, OBSERVATION_LAYOUT, ObservationParams
from plant.params import N_JOINTS

FORMAT_VERSION = "2"
INPUT_NAME = "observation"
OUTPUT_NAME = "joint_rates"
ACTION_DIM = N_JOINTS

KEY_FORMAT_VERSION = "ffsm.format_version"
KEY_OBSERVATION_LAYOUT = "ffsm.observation_layout"  # JSON: [[name, size, unit], ...]
KEY_ACTION_LIMIT = "ffsm.action_limit"  # float, rad/s, symmetric for every joint
KEY_DT = "ffsm.dt"  # float, s
KEY_TARGET_DOMAIN = "ffsm.target_domain"  # JSON, see below
KEY_OBSERVATION_PARAMS = "ffsm.observation_params"  # JSON: plant.observation.ObservationParams.to_json()
KEY_TRAINING_CONFIG = "ffsm.training_config"  # JSON
KEY_EVALUATION = "ffsm.evaluation"  # JSON
KEY_GIT_COMMIT = "ffsm.git_commit"
KEY_MODEL_VERSION = "ffsm.model_version"
# JSON, optional: the training config's fields that the export changed, {field: [trained, exported]}
# (``ffsm export --target-fade`` / ``--barrier-fade``); ``ffsm.training_config`` holds the exported values, so it
# rebuilds the graph.
KEY_EXPORT_OVERRIDES = "ffsm.export_overrides"

REQUIRED_KEYS = (KEY_FORMAT_VERSION, KEY_OBSERVATION_LAYOUT, KEY_ACTION_LIMIT, KEY_DT, KEY_TARGET_DOMAIN,
                 KEY_OBSERVATION_PARAMS)


class _ModelProto(Protocol):  # the part of onnx.ModelProto this module touches (no onnx import here)
    @property
    def metadata_props(self) -> Any: ...


def set_metadata(model: _ModelProto, meta: Mapping[str, str]) -> None:
    """Write ``meta`` into ``model.metadata_props`` (an ``onnx.ModelProto``), replacing entries with
    the same keys and keeping the others: the one writer of a policy file's metadata."""
    for key, value in meta.items():
        if not isinstance(value, str):
            raise TypeError(f"metadata {key!r}: values are strings (JSON where structured), got {type(value).__name__}")
    kept = [(e.key, e.value) for e in model.metadata_props if e.key not in meta]
    del model.metadata_props[:]
    for key, value in [*kept, *meta.items()]:
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value


def layout_json(params: ObservationParams | None = None) -> str:
    """The layout of a policy's input as stored in its metadata: the observation's
    (:data:`OBSERVATION_LAYOUT`), followed by the ``candidate_rates`` block where ``params`` has
    candidates (:attr:`plant.observation.ObservationParams.input_layout`)."""
    layout = OBSERVATION_LAYOUT if params is None else params.input_layout
    return json.dumps([list(row) for row in layout])


def single_target_domain(position: tuple[float, float, float], direction: tuple[float, float, float],
                         position_tolerance: float = 1e-3, angle_tolerance: float = 1e-3) -> dict[str, Any]:
    """Target domain of a policy trained for one target: ``{"kind": "single", ...}``.

    The other kind is ``{"kind": "box", "position_low": [...], "position_high": [...],
    "direction": [...], "max_angle": rad}``: target points in an axis-aligned box, pointing
    within ``max_angle`` of ``direction``.
    """
    return {"kind": "single", "position": list(position), "direction": list(direction),
            "position_tolerance": position_tolerance, "angle_tolerance": angle_tolerance}


def target_domain_json(domain: ReachDomain | None, position: tuple[float, float, float],
                       direction: tuple[float, float, float]) -> str:
    """``ffsm.target_domain`` of a policy trained on the targets of ``domain`` (``reach``), or on the
    one target ``position`` / ``direction`` where ``domain`` is ``None`` (``single``)."""
    return json.dumps(single_target_domain(position, direction) if domain is None else domain.to_json())


__all__ = [
    "OBS_DIM", "OBSERVATION_LAYOUT", "FORMAT_VERSION", "INPUT_NAME", "OUTPUT_NAME", "ACTION_DIM", "REQUIRED_KEYS",
    "KEY_FORMAT_VERSION", "KEY_OBSERVATION_LAYOUT", "KEY_ACTION_LIMIT", "KEY_DT", "KEY_TARGET_DOMAIN",
    "KEY_OBSERVATION_PARAMS", "KEY_TRAINING_CONFIG", "KEY_EVALUATION", "KEY_GIT_COMMIT", "KEY_MODEL_VERSION",
    "KEY_EXPORT_OVERRIDES", "layout_json", "single_target_domain", "target_domain_json", "set_metadata",
]
