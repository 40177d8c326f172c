"""One call that runs scenarios × controllers on a plant and returns the report entries.

This is what ``ffsm validate`` and ``ffsm demo`` call; tests call it too.
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from plant.dynamics import PlantState
from runtime import RuntimeConfig
from runtime.model_file import sha256_of
from runtime.path_ranker import RankerLoadError, shipped_ranker
from runtime.planner import PlanConfig
from validation.dispersion import Dispersion
from validation.harness import LoopConfig, LoopResult, run_closed_loop
from validation.noise import NoiseConfig
from validation.pipeline import LoopController, make_controller
from validation.plants import PLANTS, BatchPlant, FmuPlant, NumpyPlant, PerRunParamsPlant
from validation.report import summarize
from validation.scenarios import AttitudeOptions, CameraOptions, Scenario, make_scenario


@dataclass(frozen=True)
class CampaignOptions:
    """Everything ``ffsm validate`` can set (defaults: the paper's)."""

    scenarios: tuple[str, ...] = ("paper",)
    """Scenario names, in order."""
    controllers: tuple[str, ...] = ("policy",)
    """``policy`` (the ONNX model), ``gjm-dls``, ``apf-greedy``."""
    model: Path | None = None
    """The ONNX policy file; ``None``: :func:`runtime.resolve_model`'s order (``FFSM_MODEL_PATH``,
    ``./models/policy.onnx``, the shipped model)."""
    plant: str = "numpy"
    """``numpy`` or ``fmu``."""
    fmu: Path | None = None
    """FMU file for ``plant="fmu"``; ``None``: build one into a temporary folder."""
    url: str | None = None
    """Base URL of a running service: drive its sessions API instead of the in-process controller."""
    token: str | None = field(default=None, repr=False)
    """Bearer token of that service (its ``FFSM_API_TOKEN``); never printed or written to a report."""
    http_sessions: int = 128
    """Over HTTP, the most sessions the campaign holds on the service at once: a scenario of more runs flies
    them in consecutive shards of at most this many (:func:`run_in_shards`; each shard's sessions deleted
    before the next), below the service's per-client bound (``FFSM_MAX_SESSIONS_PER_CLIENT``, 256 by default)."""
    http_concurrency: int = 4
    """Over HTTP, the requests in flight at once (the runs' session creations, then their steps; a service
    batches concurrent policy steps and plans ``dls-plan`` sessions ``FFSM_PLAN_WORKERS`` at a time, a ``503``
    is sent again after its ``Retry-After``); 1: one after the other."""
    runs: int | None = None
    """Runs per scenario (``None``: the scenario's default)."""
    seed: int = 0
    """Seed of the random starts and of the measurement errors."""
    noise: NoiseConfig | None = None
    """Measurement error for every scenario (``None``: each scenario's default)."""
    min_success_rate: float | None = None
    """Criterion for every scenario (``None``: each scenario's default)."""
    camera: CameraOptions | None = None
    """A hand camera added to every scenario's measurement errors (``None``: none)."""
    attitude: AttitudeOptions | None = None
    """The attitude sensor's white noise and outages added to every scenario's measurement errors
    (``None``: exact, every step)."""
    loop: LoopConfig = LoopConfig()
    """Step length, step limit, success criterion."""
    runtime: RuntimeConfig = RuntimeConfig()
    """The in-process controller's settings (safety filter, estimator); its ``control_dt`` is
    ``loop.dt``. Not used over HTTP (the service has its own)."""
    apf_prediction: str = "linear"
    """How ``apf-greedy`` scores its candidates (see :class:`validation.baselines.ApfConfig`)."""
    plan: PlanConfig = PlanConfig()
    """The settings of ``dls-plan`` (its plans per run, what it chooses among them)."""
    starts: str = "random"
    """The start set of the ``random`` and ``random-targets`` scenarios (:data:`plant.starts.START_SETS`)."""
    dispersion: Dispersion | None = None
    """Per-run dispersions of the ``montecarlo`` scenario (:mod:`validation.dispersion`)."""


def replay_settings(opts: CampaignOptions) -> dict[str, Any]:
    """What a report entry records, beyond its scenario, noise and seed, so that ``ffsm view`` can
    run the campaign again exactly: the start set, ``apf-greedy``'s prediction, ``dls-plan``'s settings (and
    the sha256 of its path ranker, where it has one) and the runtime's."""
    return {"starts": opts.starts, "apf_prediction": opts.apf_prediction, **opts.plan.to_record(),
            "runtime": asdict(opts.runtime)}


def ranker_for_replay(path: str | None, sha256: str | None) -> str | None:
    """The path-ranker file a replay loads: the recorded ``path`` where it still holds the file of the
    recorded ``sha256``; else the shipped ranker where that is the recorded file (a report written on another
    machine, or of a service's ``dls-plan`` sessions, whose path is the server's); else ``path`` (its load
    then says what is wrong with it)."""
    if path is None or sha256 is None:
        return path
    if Path(path).is_file() and sha256_of(Path(path)) == sha256:
        return path
    try:
        shipped = shipped_ranker()
    except RankerLoadError:
        return path
    return str(shipped) if sha256_of(shipped) == sha256 else path


def options_for_replay(summary: dict[str, Any]) -> dict[str, Any]:
    """The :class:`CampaignOptions` fields that :func:`replay_settings` and the report's dispersion
    recorded in ``summary`` (reports written before they were recorded: the defaults)."""
    out: dict[str, Any] = {}
    if "starts" in summary:
        out["starts"] = str(summary["starts"])
    if "apf_prediction" in summary:
        out["apf_prediction"] = str(summary["apf_prediction"])
    if "plan" in summary:
        plan = dict(summary["plan"])
        plan["ranker"] = ranker_for_replay(plan.get("ranker"), summary.get("plan_ranker_sha256"))
        out["plan"] = PlanConfig(**plan)
    if "runtime" in summary:
        rt = dict(summary["runtime"])
        if "backoff_scales" in rt:
            rt["backoff_scales"] = tuple(rt["backoff_scales"])
        out["runtime"] = RuntimeConfig(**rt)
    if summary.get("dispersion") is not None:
        out["dispersion"] = Dispersion(**summary["dispersion"])
    return out


def _make_plant(loop: LoopConfig, fmu_path: Path | None, targets: tuple[np.ndarray, np.ndarray] | None = None) \
        -> BatchPlant:
    """The FMU plant of ``fmu_path`` (its target parameters: ``targets``, one per run, else ``loop``'s),
    or the NumPy plant where there is none."""
    if fmu_path is None:
        return NumpyPlant(loop.dt)
    if targets is not None:
        return FmuPlant(fmu_path, loop.dt, targets[0], targets[1])
    return FmuPlant(fmu_path, loop.dt, loop.target_position, loop.target_direction)


def scenario_targets(sc: Scenario) -> tuple[np.ndarray, np.ndarray] | None:
    """Each run's target point and unit direction ``(n, 3)`` (``random-targets``, a dispersed Monte
    Carlo); ``None``: the loop's target for every run."""
    if sc.targets is not None:
        return sc.targets.position, sc.targets.direction
    if sc.dispersed is not None:
        return sc.dispersed.target_position, sc.dispersed.target_direction
    return None


def scenario_plant(sc: Scenario, loop: LoopConfig, fmu_path: Path | None) -> BatchPlant:
    """The plant of ``sc``'s runs: :func:`_make_plant`'s, or one robot per run where the scenario's base is dispersed."""
    if sc.dispersed is None or not sc.dispersed.varies_params:
        return _make_plant(loop, fmu_path, scenario_targets(sc))
    if fmu_path is not None:
        raise ValueError("dispersion mass: the FMU plant has the nominal base; use --plant numpy")
    return PerRunParamsPlant(sc.dispersed.params(), loop.dt)


def run_scenario(opts: CampaignOptions, sc: Scenario, ctrl: LoopController, fmu_path: Path | None,
                 shard_of: tuple[int, int] | None = None) -> LoopResult:
    """One scenario with one controller (``shard_of``: these are runs of a larger campaign, see
    :func:`validation.harness.run_closed_loop`)."""
    loop = replace(opts.loop, trace_runs=min(opts.loop.trace_runs, sc.runs))
    return run_closed_loop(ctrl, scenario_plant(sc, opts.loop, fmu_path), sc.starts, sc.noise, opts.seed, loop,
                           scenario_targets(sc), shard_of)


def shard_bounds(total: int, shard_runs: int) -> list[tuple[int, int]]:
    """``(first, runs)`` of the shards of ``total`` runs, at most ``shard_runs`` each, as even as possible."""
    if total < 1 or shard_runs < 1:
        raise ValueError(f"shards: expected total >= 1 and shard_runs >= 1, got {total} and {shard_runs}")
    k = math.ceil(total / shard_runs)
    edges = [round(i * total / k) for i in range(k + 1)]
    return [(a, b - a) for a, b in zip(edges, edges[1:], strict=False)]


def scenario_rows(sc: Scenario, first: int, runs: int) -> Scenario:
    """Runs ``first .. first + runs - 1`` of ``sc`` (its starts, labels and per-run draws)."""
    s = slice(first, first + runs)
    return replace(sc, starts=sc.starts[s], labels=sc.labels[s],
                   dispersed=None if sc.dispersed is None else sc.dispersed.rows(first, runs),
                   targets=None if sc.targets is None else sc.targets.rows(first, runs))


def shard_options(opts: CampaignOptions, first: int) -> CampaignOptions:
    """``opts`` for the shard whose first run is run ``first``: it traces those of the campaign's traced runs it has."""
    return replace(opts, loop=replace(opts.loop, trace_runs=max(0, opts.loop.trace_runs - first)))


def merge_shards(parts: list[LoopResult], firsts: list[int], wall_s: float) -> LoopResult:
    """One :class:`LoopResult` of a scenario's shards (``firsts``: each one's first run), as its unsharded run's
    (its final states those of the shards in order, where every shard has them)."""
    records = []
    for part, first in zip(parts, firsts, strict=True):
        records += [{**r, "run": first + r["run"]} for r in part.records]
    finals = [p.final_state for p in parts]
    final = None if any(f is None for f in finals) else PlantState.concatenate(finals)  # type: ignore[arg-type]
    return LoopResult(records, [t for p in parts for t in p.traces], wall_s, sum(p.controller_s for p in parts),
                      sum(p.run_steps for p in parts), max(p.loop_steps for p in parts), final_state=final)


def run_in_shards(opts: CampaignOptions, sc: Scenario, ctrl: LoopController, fmu_path: Path | None,
                  bounds: list[tuple[int, int]]) -> LoopResult:
    """:func:`run_scenario` in consecutive shards (``bounds``: :func:`shard_bounds`), one after the other, each
    seeing the whole scenario's measurement errors (``shard_of``): the campaign over HTTP, whose sessions a
    service bounds per client. A hand camera's errors are drawn for the runs still going in the shard, so with
    one they are other draws than an unsharded run's."""
    t0 = time.perf_counter()
    parts = [run_scenario(shard_options(opts, first), scenario_rows(sc, first, runs), ctrl, fmu_path, (first, sc.runs))
             for first, runs in bounds]
    return merge_shards(parts, [first for first, _ in bounds], time.perf_counter() - t0)


def run_campaign(opts: CampaignOptions) -> tuple[list[dict[str, Any]], list[list[dict[str, np.ndarray]]]]:
    """Run every scenario with every controller; returns the summaries and the traces of each."""
    if opts.plant not in PLANTS:
        raise ValueError(f"plant: expected one of {PLANTS}, got {opts.plant!r}")
    summaries, traces = [], []
    tmp: tempfile.TemporaryDirectory[str] | None = None
    fmu_path = opts.fmu if opts.plant == "fmu" else None
    if opts.plant == "fmu" and fmu_path is None:
        from plant.fmu import build_fmu

        tmp = tempfile.TemporaryDirectory(prefix="ffsm_fmu_")
        fmu_path = build_fmu(Path(tmp.name))
    try:
        for name in opts.scenarios:
            sc = make_scenario(name, opts.runs, opts.seed, opts.noise, opts.min_success_rate, opts.camera,
                               opts.dispersion if name == "montecarlo" else None, start_set=opts.starts,
                               attitude=opts.attitude)
            for ctrl_name in opts.controllers:
                if opts.url is not None:
                    from validation.http_client import HttpController

                    ctrl: LoopController = HttpController(opts.url, ctrl_name, token=opts.token,
                                                          concurrency=opts.http_concurrency)
                else:
                    ctrl = make_controller(ctrl_name, opts.model, opts.runtime, opts.apf_prediction, opts.loop.dt,
                                           opts.plan)
                loop = replace(opts.loop, trace_runs=min(opts.loop.trace_runs, sc.runs))
                shards = shard_bounds(sc.runs, opts.http_sessions) if opts.url is not None else []
                try:
                    res = run_in_shards(opts, sc, ctrl, fmu_path, shards) if len(shards) > 1 else \
                        run_scenario(opts, sc, ctrl, fmu_path)
                finally:
                    if opts.url is not None:  # a campaign that failed leaves no session on the service
                        ctrl.close()
                settings = replay_settings(opts)
                if len(shards) > 1:
                    settings["http_shard_runs"] = [runs for _, runs in shards]
                if opts.url is not None:  # the service's estimator (and planner) flew it, as it is set: so does a replay
                    info = ctrl.model_info()  # type: ignore[attr-defined]
                    learns = bool(info.get("attitude_offset"))
                    settings["runtime"] = settings["runtime"] | {"attitude_offset": learns} | (
                        {"attitude_inertia_prior_std": info["attitude_inertia_prior_std"]}
                        if learns and info.get("attitude_inertia_prior_std") is not None else {}) | (
                        {"attitude_offset_limit": math.radians(info["attitude_offset_limit_deg"])}
                        if learns and info.get("attitude_offset_limit_deg") is not None else {})
                    if ctrl_name == "dls-plan":
                        settings = {k: v for k, v in settings.items() if k != "plan_ranker_sha256"}
                        settings |= info.get("planner") or {}
                summaries.append(summarize(sc, res, ctrl_name, ctrl.stack, opts.plant, opts.seed, loop) | settings)
                traces.append(res.traces)
    finally:
        if tmp is not None:
            tmp.cleanup()
    return summaries, traces
