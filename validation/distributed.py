"""``ffsm validate --ray``: a campaign's runs split into shards, each shard one Ray task.

Each scenario × controller of the campaign is cut into shards of consecutive runs; each shard is
one Ray Core task that runs its runs batched, exactly as :func:`validation.campaign.run_campaign`
runs a whole scenario (:func:`validation.campaign.run_scenario`), and sees the campaign's
measurement errors for its rows (:func:`validation.noise.draw_joint_error_rows`), so that a run's
record is the one the in-process campaign gives it, bit for bit. The driver merges the shards'
records in run order into the same report entries (:func:`validation.report.summarize`) and the
same tables; each entry gains ``distributed`` (shards, runs per shard, the worker processes, the
time of the shards and of their set-up).

A shard whose worker dies (a killed process, a lost node) is run again by Ray, up to
``max_retries`` times; past that the campaign fails naming the shard (:class:`ShardLost`): a
shard is never dropped. An error of the shard's own (a target outside the policy's domain)
fails the campaign with that error.

The policy file travels to the workers through Ray's object store (its bytes, written once per
worker machine under the temporary folder, named by hash), so a cluster's nodes need ffsm and its
``[ray]`` extra installed, not the model file. This module is the only one that imports ``ray``,
and only when a campaign runs.
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ffsm.ray_connect import connect_ray
from validation.campaign import (
    CampaignOptions,
    merge_shards,
    replay_settings,
    run_scenario,
    scenario_rows,
    shard_bounds,
    shard_options,
)
from validation.harness import LoopResult
from validation.pipeline import make_controller
from validation.plants import PLANTS
from validation.report import summarize
from validation.scenarios import Scenario, make_scenario

DEFAULT_SHARD_RUNS = 1000
"""Most runs in one shard (fewer where the campaign has fewer runs than workers × this)."""
MAX_RETRIES = 3
"""Times Ray runs a shard again after its worker died."""


class ShardLost(RuntimeError):
    """A shard's worker died more often than the retries allow; the message names the shard."""


@dataclass(frozen=True)
class Shard:
    """Runs ``first .. first + runs - 1`` of the ``pair``-th scenario × controller of a campaign."""

    pair: int
    first: int
    runs: int


def _model_file(data: bytes) -> Path:
    """The policy's bytes as a file of this machine (written once, named by its hash)."""
    folder = Path(tempfile.gettempdir()) / "ffsm-ray-models"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{hashlib.sha256(data).hexdigest()[:24]}.onnx"
    if not path.is_file() or path.stat().st_size != len(data):
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, path)
    return path


def run_shard(opts: CampaignOptions, model: bytes | None, sc: Scenario, controller: str, first: int,
              total: int) -> dict[str, Any]:
    """One shard, in a worker: runs ``first ..`` of a scenario of ``total`` runs (``sc`` holds only them)."""
    t0, cpu0 = time.perf_counter(), time.process_time()
    model_path = None if model is None else _model_file(model)
    shard_opts = replace(shard_options(opts, first), model=model_path)
    ctrl = make_controller(controller, model_path, opts.runtime, opts.apf_prediction, opts.loop.dt, opts.plan)
    setup = time.perf_counter() - t0
    res = run_scenario(shard_opts, sc, ctrl, None, (first, total))
    return {"records": res.records, "traces": res.traces, "wall_s": res.wall_s, "controller_s": res.controller_s,
            "run_steps": res.run_steps, "loop_steps": res.loop_steps, "setup_s": setup, "final_state": res.final_state,
            "task_s": time.perf_counter() - t0, "cpu_s": time.process_time() - cpu0, "pid": os.getpid()}


def run_campaign_ray(opts: CampaignOptions, address: str | None = None, shard_runs: int | None = None,
                     progress: bool = True, max_retries: int = MAX_RETRIES, num_cpus: int | None = None,
                     ) -> tuple[list[dict[str, Any]], list[list[dict[str, np.ndarray]]]]:
    """:func:`validation.campaign.run_campaign` on Ray (see the module docstring); same return value.

    ``shard_runs``: most runs per shard (default: :data:`DEFAULT_SHARD_RUNS`, fewer so that every CPU
    of the cluster gets a shard); ``num_cpus``: CPUs of a local Ray (default all of this machine)."""
    import ray
    from tqdm import tqdm

    from runtime import resolve_model

    if opts.url is not None or opts.plant != "numpy":
        raise ValueError(f"--ray: runs campaigns on the NumPy plant in process (plants {PLANTS}); "
                         "leave out --url and --plant fmu")
    if opts.camera is not None or (opts.noise is not None and opts.noise.camera):
        raise ValueError("--ray: the hand camera's errors are drawn for the runs still going in the whole "
                         "campaign, so a shard cannot reproduce them; leave out --camera or --ray")
    model = resolve_model(opts.model).path.read_bytes() if "policy" in opts.controllers else None
    started = connect_ray(address, num_cpus)
    try:
        cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
        model_ref = ray.put(model)
        opts_ref = ray.put(opts)
        task = ray.remote(run_shard).options(num_cpus=1, max_retries=max_retries, retry_exceptions=False)
        pairs: list[tuple[Scenario, str]] = []
        shards: dict[Any, Shard] = {}
        for name in opts.scenarios:
            sc = make_scenario(name, opts.runs, opts.seed, opts.noise, opts.min_success_rate, opts.camera,
                               opts.dispersion if name == "montecarlo" else None, start_set=opts.starts,
                               attitude=opts.attitude)
            for ctrl_name in opts.controllers:
                pairs.append((sc, ctrl_name))
                size = shard_runs or min(DEFAULT_SHARD_RUNS, max(1, math.ceil(sc.runs / cpus)))
                for first, runs in shard_bounds(sc.runs, size):
                    ref = task.remote(opts_ref, model_ref, scenario_rows(sc, first, runs), ctrl_name, first, sc.runs)
                    shards[ref] = Shard(len(pairs) - 1, first, runs)
        t0 = time.perf_counter()
        done: dict[Shard, dict[str, Any]] = {}
        pair_wall = [0.0] * len(pairs)
        pending = list(shards)
        with tqdm(total=len(shards), unit="shard", disable=not progress, desc="ray shards") as bar:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                shard = shards[ready[0]]
                done[shard] = _get(ready[0], shard, pairs, max_retries)
                pair_wall[shard.pair] = time.perf_counter() - t0
                bar.update(1)
        summaries, traces = [], []
        for p, (sc, ctrl_name) in enumerate(pairs):
            mine = sorted((s for s in done if s.pair == p), key=lambda s: s.first)
            parts = [done[s] for s in mine]
            res = merge_shards([LoopResult(part["records"], part["traces"], part["wall_s"], part["controller_s"],
                                           part["run_steps"], part["loop_steps"], final_state=part.get("final_state"))
                                for part in parts],
                               [s.first for s in mine], pair_wall[p])
            loop = replace(opts.loop, trace_runs=min(opts.loop.trace_runs, sc.runs))
            summary = summarize(sc, res, ctrl_name, "runtime", opts.plant, opts.seed, loop) | replay_settings(opts)
            summary["distributed"] = {
                "engine": f"ray {ray.__version__}", "address": address or "local", "cluster_cpus": cpus,
                "shards": len(mine), "shard_runs": [s.runs for s in mine],
                "workers": len({part["pid"] for part in parts}),
                "shard_task_s": [round(part["task_s"], 3) for part in parts],
                "shard_loop_s": [round(part["wall_s"], 3) for part in parts],
                "shard_cpu_s": [round(part["cpu_s"], 3) for part in parts],
                "shard_setup_s": [round(part["setup_s"], 3) for part in parts]}
            summaries.append(summary)
            traces.append(res.traces)
        return summaries, traces
    finally:
        if started:
            ray.shutdown()


def _get(ref: Any, shard: Shard, pairs: list[tuple[Scenario, str]], max_retries: int) -> dict[str, Any]:
    """The shard's result; a shard whose worker died past its retries is :class:`ShardLost`, never dropped."""
    import ray

    try:
        return ray.get(ref)
    except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError, ray.exceptions.ObjectLostError,
            ray.exceptions.TaskUnschedulableError) as exc:
        sc, ctrl = pairs[shard.pair]
        raise ShardLost(f"shard of runs {shard.first}..{shard.first + shard.runs - 1} of {sc.name}/{ctrl} lost: its "
                        f"worker died in each of {max_retries + 1} attempts ({type(exc).__name__}); the campaign has "
                        "no result for these runs") from None
