"""Labels for a path ranker: every proposal of ``dls-plan`` planned and rolled out in full.

A path ranker (:mod:`plant.ranker_format`: what it reads; :class:`runtime.path_ranker.PathRanker`: its
loader) rates ``dls-plan``'s random path proposals (:class:`runtime.planner.DlsPlan`) so that the planner
plans and rolls out only the best. Most proposals fail: on the reach domain's pairs about 4 in 10 reach
the target. Its labels come from :func:`label_proposals` (every proposal of :meth:`DlsPlan.draw_paths`
planned and rolled out in full, at the cost of 40 damped-least-squares iterations through the plant
model's simulation of the path and a roll-out of up to 90 s each); ``ffsm ranker-data`` gathers them
(:func:`gather_labels`) and ``ffsm fit-ranker`` (``training/plan_ranker.py``) fits and exports the network.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from plant.dynamics import PlantState
from plant.ranker_format import path_features

if TYPE_CHECKING:
    from runtime.planner import DlsPlan


def label_proposals(planner: DlsPlan, state: PlantState, target_position: np.ndarray,
                    target_direction: np.ndarray, rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
    """Draw ``planner``'s random proposals for each state (each from its run's stream, or all from
    ``rng``: :meth:`DlsPlan.draw_paths`), plan every one and roll it out in full
    (:meth:`DlsPlan.outcomes`, no cut): the labels a ranker is fitted to. Returns ``features`` ``(n, K,
    N_FEATURES)``, ``success`` ``(n, K)`` (the plan reaches the target within the planner's horizon),
    ``score`` ``(n, K)`` (:attr:`Rollouts.score`), ``peak_turn`` ``(n, K)`` rad, and
    ``dls_limits_success`` ``(n,)`` (``dls-limits`` from the start, the candidate every run has)."""
    via, seeds = planner.draw_paths(state, target_position, target_direction, rng)
    via, ends = planner.plan_paths(state, target_position, target_direction, (via, seeds))
    found = planner.outcomes(state, target_position, target_direction, ends, via)
    horizon = planner.config.horizon_steps
    return {"features": path_features(state, target_position, target_direction, via, seeds),
            "success": found.score[:, 1:] <= horizon, "score": found.score[:, 1:],
            "peak_turn": found.peak_turn[:, 1:], "dls_limits_success": found.score[:, 0] <= horizon}


def gather_labels(out: str | Path, seed: int, chunks: int, chunk_pairs: int = 20, seeds: int = 6,
                  via_seeds: int = 48, progress: bool = False, starts: str = "random") -> Path:
    """Labels of ``chunks × chunk_pairs`` (start, target) pairs of the reach domain into
    ``out/labels.npz`` (``ffsm ranker-data``): chunk ``c`` is :func:`plant.batch.sample_pairs`
    ``(chunk_pairs, seed + c)`` (starts of the set ``starts`` of :mod:`plant.starts`, targets of
    :class:`plant.domain.ReachDomain`) labelled by
    :func:`label_proposals` with ``dls-plan``'s ``seeds`` straight and ``via_seeds`` detour proposals
    drawn in turn from one random stream of seed ``seed + c`` (the chunk's, not each run's: so the proposals
    behind the labels of ``models/path_ranker.onnx`` are drawn again as they were; their roll-outs' scores
    can differ in the last digits since each path is simulated in its own steps). The file is rewritten after every chunk (atomically)
    and a rerun goes on from the chunks it holds, so a stopped run resumes; a rerun with other settings than
    the file's is refused. Choose ``seed`` so that ``seed .. seed + chunks - 1`` avoid the seeds of the sets a
    planner is measured on."""
    from plant.batch import EnvConfig, sample_pairs
    from plant.domain import ReachDomain
    from runtime.planner import DlsPlan, PlanConfig

    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "labels.npz"
    settings: dict[str, Any] = {"seed": seed, "chunk_pairs": chunk_pairs, "seeds": seeds, "via_seeds": via_seeds}
    if starts != "random":  # files of random starts record no start set (they were written before there was one)
        settings["starts"] = starts
    config = EnvConfig(start_set=starts)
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
        start, targets = sample_pairs(chunk_pairs, seed + c, ReachDomain(), config)
        state = PlantState.at_rest(start, config.base_position)
        planner = DlsPlan(PlanConfig(seeds=seeds, via_seeds=via_seeds, seed=seed + c))
        labels = label_proposals(planner, state, targets.position, targets.direction, np.random.default_rng(seed + c))
        for k, v in labels.items():
            held.setdefault(k, []).append(v)
        arrays: dict[str, Any] = {k: np.concatenate(v) for k, v in held.items()}
        tmp = folder / "labels.tmp.npz"
        arrays.update(settings=np.array(json.dumps(settings)), chunks=np.array(c + 1))
        np.savez(tmp, **arrays)
        tmp.replace(path)
    return path
