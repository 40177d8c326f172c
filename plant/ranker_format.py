"""The path ranker's file format: what its network reads and what its file says of itself.

A *path ranker* rates a proposal of ``dls-plan`` (:class:`runtime.planner.DlsPlan`) — the seed
configuration of a path end's inverse kinematics and, for a detour, a via point — with its start and
target: a rating, higher where the proposal is the better one to plan. What the rating is, is the
ranker's *objective* (:data:`OBJECTIVES`): ``reach``, the log-odds that the proposal's plan reaches the
target; ``time``, minus the log of its roll-out's predicted score
(:attr:`runtime.planner.Rollouts.score`: the steps it takes to reach the target, more than the horizon
where it does not), so the proposals kept are those predicted to reach soonest. Its file is one ONNX
graph (normalisation inside): input ``features`` float32 ``(batch, N_FEATURES)``, output ``logit``
float32 ``(batch,)`` (the rating, whatever the objective); metadata ``ffsm.kind = "path-ranker"``,
``ffsm.ranker_features``, the layout of :data:`FEATURE_LAYOUT` it was fitted on, and
``ffsm.ranker_objective`` (files without it are ``reach`` rankers: the first ones were written before
there was another objective). Like :mod:`plant.model_format` for the policy, this module is the one home
of that contract: the fit and export (``training/plan_ranker.py``) write it, the runtime's loader
(:class:`runtime.path_ranker.PathRanker`) checks it, and :func:`path_features` builds the features both
read.
"""

from __future__ import annotations

import numpy as np

from plant.dynamics import PlantState
from plant.kinematics import quat_to_rotation, rotate_vector
from plant.params import N_JOINTS

KIND = "path-ranker"
KEY_KIND = "ffsm.kind"
KEY_FEATURES = "ffsm.ranker_features"
INPUT_NAME = "features"
OUTPUT_NAME = "logit"
KEY_OBJECTIVE = "ffsm.ranker_objective"
KEY_FIT = "ffsm.fit"
"""JSON: the fit's summary (pairs, held-out coverage against random proposals, its settings; ``ffsm fit-ranker``)."""
OBJECTIVES = ("reach", "time")
"""What a ranker's rating is (see the module); ``reach`` where a file does not say."""
RANKER_NAME = "path_ranker.onnx"
"""The shipped ranker's file name in ``models/`` (package data ``ffsm.models``)."""

FEATURE_LAYOUT: tuple[tuple[str, int, str], ...] = (
    ("start_joint_angles", N_JOINTS, "rad"),
    ("start_joint_angles_sin", N_JOINTS, "1"),
    ("start_joint_angles_cos", N_JOINTS, "1"),
    ("target_position__B", 3, "m"),
    ("target_direction__B", 3, "1"),
    ("via_offset", N_JOINTS, "rad"),
    ("end_seed", N_JOINTS, "rad"),
    ("end_seed_sin", N_JOINTS, "1"),
    ("end_seed_cos", N_JOINTS, "1"),
    ("detour", 1, "1"),
)
"""One proposal's features, in order: the start's joint angles (and their sines and cosines); the
target's tip point relative to the base and its pointing, both in the base frame B at the start; the
via point's offset from the start (zero for a straight path); the seed configuration of the end's
inverse kinematics (and its sines and cosines); 1 for a detour, else 0."""
N_FEATURES = sum(size for _, size, _ in FEATURE_LAYOUT)


def feature_slice(name: str) -> slice:
    """Where the block ``name`` of :data:`FEATURE_LAYOUT` lies in a feature vector."""
    start = 0
    for block, size, _ in FEATURE_LAYOUT:
        if block == name:
            return slice(start, start + size)
        start += size
    raise KeyError(f"no feature block {name!r}; blocks: {[b for b, _, _ in FEATURE_LAYOUT]}")


def path_features(state: PlantState, target_position: np.ndarray, target_direction: np.ndarray,
                  via: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """The features ``(n, K, N_FEATURES)`` float32 of :data:`FEATURE_LAYOUT` of each state's ``K``
    proposals: via points and end seeds ``(n, K, 7)`` (:meth:`runtime.planner.DlsPlan.draw_paths`)."""
    n, K = via.shape[0], via.shape[1]
    q0 = np.broadcast_to(state.joint_angles[:, None, :], (n, K, N_JOINTS))
    R_B_I = quat_to_rotation(state.base_quaternion_wxyz).swapaxes(-1, -2)
    tp_B = rotate_vector(R_B_I, target_position - state.base_position)
    td_B = rotate_vector(R_B_I, target_direction)
    offset = via - q0
    detour = np.any(offset != 0.0, axis=-1, keepdims=True)
    parts = (q0, np.sin(q0), np.cos(q0), np.broadcast_to(tp_B[:, None], (n, K, 3)),
             np.broadcast_to(td_B[:, None], (n, K, 3)), offset, seeds, np.sin(seeds), np.cos(seeds), detour)
    return np.concatenate(parts, axis=-1).astype(np.float32)
