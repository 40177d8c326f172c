"""A learned ranking of ``dls-plan``'s path proposals: which to plan and roll out.

``dls-plan`` (:class:`validation.baselines.DlsPlan`) draws its path proposals at random — a seed
configuration for the inverse kinematics of each path's end and, for a detour, a via point — and
pays for every one with the inverse kinematics through the plant model's simulation of the path (40
damped-least-squares iterations) and a roll-out of up to 90 s. Most of them fail: on the reach
domain's pairs about 4 in 10 proposals reach the target. A *path ranker* is a small network that
reads a proposal with its start and target (:func:`path_features`) and says how likely its plan is
to reach the target (a logit); with one, ``dls-plan`` draws many proposals, ranks them in one batched
inference, and plans and rolls out only the best (:attr:`validation.baselines.PlanConfig.ranker`).
The roll-out still decides which plan a run follows, so a ranker that ranks badly costs success, never
safety.

The file is one ONNX graph (normalisation inside): input ``features`` float32 ``(batch,
N_FEATURES)``, output ``logit`` float32 ``(batch,)``; metadata ``ffsm.kind = "path-ranker"`` and
``ffsm.ranker_features``, the layout of :data:`FEATURE_LAYOUT` it was fitted on (a file of another
layout is refused, naming both). Its labels come from :func:`label_proposals` (every proposal of
:meth:`DlsPlan.draw_paths` planned and rolled out in full); ``ffsm ranker-data`` gathers them and
``ffsm fit-ranker`` (``training/plan_ranker.py``) fits and exports the network.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from plant.dynamics import PlantState
from plant.kinematics import quat_to_rotation, rotate_vector
from plant.params import N_JOINTS

if TYPE_CHECKING:
    from validation.baselines import DlsPlan

KIND = "path-ranker"
KEY_KIND = "ffsm.kind"
KEY_FEATURES = "ffsm.ranker_features"
INPUT_NAME = "features"
OUTPUT_NAME = "logit"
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
    proposals: via points and end seeds ``(n, K, 7)`` (:meth:`DlsPlan.draw_paths`)."""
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


def label_proposals(planner: DlsPlan, state: PlantState, target_position: np.ndarray,
                    target_direction: np.ndarray) -> dict[str, np.ndarray]:
    """Draw ``planner``'s random proposals for each state, plan every one and roll it out in full
    (:meth:`DlsPlan.outcomes`, no cut): the labels a ranker is fitted to. Returns ``features`` ``(n, K,
    N_FEATURES)``, ``success`` ``(n, K)`` (the plan reaches the target within the planner's horizon),
    ``score`` ``(n, K)`` (:attr:`Rollouts.score`), ``peak_turn`` ``(n, K)`` rad, and
    ``dls_limits_success`` ``(n,)`` (``dls-limits`` from the start, the candidate every run has)."""
    via, seeds = planner.draw_paths(state, target_position, target_direction)
    via, ends = planner.plan_paths(state, target_position, target_direction, (via, seeds))
    found = planner.outcomes(state, target_position, target_direction, ends, via)
    horizon = planner.config.horizon_steps
    return {"features": path_features(state, target_position, target_direction, via, seeds),
            "success": found.score[:, 1:] <= horizon, "score": found.score[:, 1:],
            "peak_turn": found.peak_turn[:, 1:], "dls_limits_success": found.score[:, 0] <= horizon}


class RankerLoadError(ValueError):
    """A path-ranker file that cannot be used, with the reason."""


def shipped_ranker() -> Path:
    """The shipped path ranker (``models/path_ranker.onnx``, installed as ``ffsm.models``), or
    :class:`RankerLoadError` where it is not there."""
    from runtime.model_file import PACKAGE, packaged_file

    path = packaged_file(RANKER_NAME)
    if path is None:
        raise RankerLoadError(f"the shipped path ranker ({PACKAGE}/{RANKER_NAME}) is not installed, nor is it in "
                              "models/ beside the packages; pass its path")
    return path


class PathRanker:
    """A path-ranker ONNX file (see the module) in an onnxruntime session, one thread."""

    def __init__(self, path: str | Path) -> None:
        from runtime.policy import open_onnx

        self.path = Path(path)
        where = f"path ranker {str(self.path)!r}"
        _, self._session = open_onnx(self.path, where, RankerLoadError)
        meta = dict(self._session.get_modelmeta().custom_metadata_map)
        self.metadata = meta
        if meta.get(KEY_KIND) != KIND:
            raise RankerLoadError(f"{where}: metadata {KEY_KIND} is {meta.get(KEY_KIND)!r}, expected {KIND!r} "
                                  "(a policy file is not a path ranker)")
        layout = [list(f) for f in FEATURE_LAYOUT]
        try:
            found = json.loads(meta.get(KEY_FEATURES, "null"))
        except json.JSONDecodeError:
            found = None
        if found != layout:
            raise RankerLoadError(f"{where}: feature layout {found!r} is not this planner's {layout!r}")
        names = ([i.name for i in self._session.get_inputs()], [o.name for o in self._session.get_outputs()])
        if names != ([INPUT_NAME], [OUTPUT_NAME]):
            raise RankerLoadError(f"{where}: inputs / outputs {names}, expected [{INPUT_NAME!r}] / [{OUTPUT_NAME!r}]")

    def __call__(self, features: np.ndarray) -> np.ndarray:
        """Logits ``(...)`` of features ``(..., N_FEATURES)``: higher, likelier to reach the target."""
        flat = np.ascontiguousarray(features.reshape(-1, N_FEATURES), dtype=np.float32)
        out = self._session.run([OUTPUT_NAME], {INPUT_NAME: flat})[0]
        return np.asarray(out, dtype=float).reshape(features.shape[:-1])


def gather_labels(out: str | Path, seed: int, chunks: int, chunk_pairs: int = 20, seeds: int = 6,
                  via_seeds: int = 48, progress: bool = False) -> Path:
    """Labels of ``chunks × chunk_pairs`` (start, target) pairs of the reach domain into
    ``out/labels.npz`` (``ffsm ranker-data``): chunk ``c`` is :func:`plant.batch.sample_pairs`
    ``(chunk_pairs, seed + c)`` (random starts, targets of :class:`plant.domain.ReachDomain`) labelled by
    :func:`label_proposals` with ``dls-plan``'s ``seeds`` straight and ``via_seeds`` detour proposals
    drawn from its random stream of seed ``seed + c``. The file is rewritten after every chunk (atomically)
    and a rerun goes on from the chunks it holds, so a stopped run resumes; a rerun with other settings than
    the file's is refused. Choose ``seed`` so that ``seed .. seed + chunks - 1`` avoid the seeds of the sets a
    planner is measured on."""
    from plant.batch import EnvConfig, sample_pairs
    from plant.domain import ReachDomain
    from validation.baselines import DlsPlan, PlanConfig

    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "labels.npz"
    settings = {"seed": seed, "chunk_pairs": chunk_pairs, "seeds": seeds, "via_seeds": via_seeds}
    held: dict[str, list[np.ndarray]] = {}
    done = 0
    if path.exists():
        with np.load(path) as d:
            found = json.loads(str(d["settings"]))
            if found != settings:
                raise ValueError(f"{str(path)!r}: holds labels of {found}, not of {settings}: choose another folder")
            done = int(d["chunks"])
            held = {k: [d[k]] for k in d.files if k not in ("settings", "chunks")}
    chunk_range = range(done, chunks)
    if progress:
        from tqdm import tqdm
        chunk_range = tqdm(chunk_range, desc="ranker-data", unit="chunk", initial=done, total=chunks)
    for c in chunk_range:
        starts, targets = sample_pairs(chunk_pairs, seed + c, ReachDomain())
        state = PlantState.at_rest(starts, EnvConfig().base_position)
        planner = DlsPlan(PlanConfig(seeds=seeds, via_seeds=via_seeds, seed=seed + c))
        labels = label_proposals(planner, state, targets.position, targets.direction)
        for k, v in labels.items():
            held.setdefault(k, []).append(v)
        arrays: dict[str, Any] = {k: np.concatenate(v) for k, v in held.items()}
        tmp = folder / "labels.tmp.npz"
        arrays.update(settings=np.array(json.dumps(settings)), chunks=np.array(c + 1))
        np.savez(tmp, **arrays)
        tmp.replace(path)
    return path
