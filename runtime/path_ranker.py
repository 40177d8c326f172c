"""The path ranker in an onnxruntime session: :class:`PathRanker` (its file format:
:mod:`plant.ranker_format`).

With a ranker, ``dls-plan`` (:class:`runtime.planner.DlsPlan`) draws many random path proposals, rates
them in one batched inference, and plans and rolls out only the best
(:attr:`runtime.planner.PlanConfig.ranker`). The roll-out still decides which plan a run follows, so a
ranker that ranks badly costs success, never safety.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from plant.ranker_format import (
    FEATURE_LAYOUT,
    INPUT_NAME,
    KEY_FEATURES,
    KEY_KIND,
    KEY_OBJECTIVE,
    KIND,
    N_FEATURES,
    OBJECTIVES,
    OUTPUT_NAME,
    RANKER_NAME,
)
from runtime.model_file import PACKAGE, packaged_file
from runtime.policy import open_onnx


class RankerLoadError(ValueError):
    """A path-ranker file that cannot be used, with the reason."""


def shipped_ranker() -> Path:
    """The shipped path ranker (``models/path_ranker.onnx``, installed as ``ffsm.models``), or
    :class:`RankerLoadError` where it is not there."""
    path = packaged_file(RANKER_NAME)
    if path is None:
        raise RankerLoadError(f"the shipped path ranker ({PACKAGE}/{RANKER_NAME}) is not installed, nor is it in "
                              "models/ beside the packages; pass its path")
    return path


class PathRanker:
    """A path-ranker ONNX file (see the module) in an onnxruntime session, one thread."""

    def __init__(self, path: str | Path) -> None:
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
        self.objective = meta.get(KEY_OBJECTIVE, "reach")
        """What its rating is (:data:`plant.ranker_format.OBJECTIVES`): the log-odds of reaching the target, or
        minus the log of the roll-out's predicted score."""
        if self.objective not in OBJECTIVES:
            raise RankerLoadError(f"{where}: metadata {KEY_OBJECTIVE} is {self.objective!r}, expected one of "
                                  f"{list(OBJECTIVES)}")
        names = ([i.name for i in self._session.get_inputs()], [o.name for o in self._session.get_outputs()])
        if names != ([INPUT_NAME], [OUTPUT_NAME]):
            raise RankerLoadError(f"{where}: inputs / outputs {names}, expected [{INPUT_NAME!r}] / [{OUTPUT_NAME!r}]")

    def __call__(self, features: np.ndarray) -> np.ndarray:
        """Ratings ``(...)`` of features ``(..., N_FEATURES)``: higher, the better to plan (by :attr:`objective`:
        likelier to reach the target, or sooner)."""
        flat = np.ascontiguousarray(features.reshape(-1, N_FEATURES), dtype=np.float32)
        out = self._session.run([OUTPUT_NAME], {INPUT_NAME: flat})[0]
        return np.asarray(out, dtype=float).reshape(features.shape[:-1])
