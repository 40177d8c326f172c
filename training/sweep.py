"""``ffsm sweep``: training runs over seeds and hyperparameters as Ray Tune trials.

A sweep folder ``OUT`` holds:

* ``sweep.json`` — the plan: preset, fixed overrides, seeds, the grid (``--set FIELD=V1,V2``);
  a later ``ffsm sweep --out OUT`` must give the same plan (it resumes) or is refused;
* one ordinary run folder per trial, ``OUT/<trial>`` (``seed1``, ``seed2-hidden=64``, ...), written by
  :func:`training.train.train` as ``ffsm train`` writes it, so ``ffsm export --run OUT/<trial>`` and
  ``ffsm plots`` read it; plus ``trial.json`` when the trial has finished (its held-out success and
  collision rate of the best evaluation — the actor that ``ffsm export`` ships — and its wall time);
* ``summary.json`` and ``summary.md`` — per configuration, the mean, spread (sample standard deviation)
  and range over the seeds of held-out success, held-out collisions and wall time: the table a model
  card quotes.

Each trial is one Ray Tune trial of one CPU (``torch_threads`` of the config) on a local Ray or the
cluster at ``--ray ADDRESS``. Resuming: trials with ``trial.json`` are done and are not run again; a
trial folder with a checkpoint continues from it exactly (``ffsm train --resume``); a trial folder
without one (killed before its first checkpoint) starts again. A trial whose worker dies is
retried by Tune (``max_failures``), from its checkpoint.
"""

from __future__ import annotations

import itertools
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from training.atomic import atomic_write_text
from training.config import TrainConfig, preset

PLAN = "sweep.json"
TRIAL_RESULT = "trial.json"
SUMMARY_JSON = "summary.json"
SUMMARY_MD = "summary.md"
MAX_FAILURES = 2
"""Times Tune restarts a trial whose worker died (it resumes from the trial's checkpoint)."""
_RUN_FILES = ("config.json", "episodes.jsonl", "eval.jsonl", "best_actor.pt")
"""What a trial killed before its first checkpoint may have left (removed before it starts again)."""


class SweepFailed(RuntimeError):
    """Trials failed past their retries; the message names each and its error."""


@dataclass(frozen=True)
class Trial:
    """One training run of a sweep."""

    name: str
    """Its folder under the sweep folder."""
    overrides: dict[str, Any]
    """The grid's values and the seed (on top of the sweep's fixed overrides)."""
    config: TrainConfig


def trial_name(seed: int, point: dict[str, Any]) -> str:
    """``seed1`` or ``seed1-hidden=64-actor_lr=0.001`` (a folder name)."""
    parts = [f"seed{seed}"] + [f"{k}={json.dumps(v) if isinstance(v, str) else v}".replace('"', "")
                               for k, v in point.items()]
    return "-".join(p.replace("/", "_").replace(" ", "") for p in parts)


def make_trials(preset_name: str, fixed: dict[str, Any], seeds: list[int], grid: dict[str, list[Any]]) -> list[Trial]:
    """Every seed × every point of ``grid`` (the product of its value lists), on ``preset_name`` with ``fixed``."""
    if not seeds:
        raise ValueError("--seeds: expected at least one seed")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds: expected distinct seeds, got {seeds}")
    if "seed" in grid or "seed" in fixed:
        raise ValueError("--set seed / --seed: the seeds of a sweep are --seeds")
    TrainConfig.check_names([*fixed, *grid])
    trials = []
    keys = list(grid)
    for values in itertools.product(*(grid[k] for k in keys)):
        point = dict(zip(keys, values, strict=True))
        for seed in seeds:
            trials.append(Trial(trial_name(seed, point), {**point, "seed": seed},
                                preset(preset_name, **fixed, **point, seed=seed)))
    return trials


def _plan(preset_name: str, fixed: dict[str, Any], seeds: list[int], grid: dict[str, list[Any]]) -> dict[str, Any]:
    return {"format": "ffsm.sweep/1", "preset": preset_name, "fixed": fixed, "seeds": list(seeds), "grid": grid}


def _check_plan(out: Path, plan: dict[str, Any]) -> None:
    """Write the plan of a new sweep folder; a folder with another plan is refused (one line)."""
    path = out / PLAN
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: not the plan of a sweep ({exc}); sweep into another --out folder") from None
        if old != json.loads(json.dumps(plan)):
            raise ValueError(f"{path}: the folder holds another sweep ({json.dumps(old)}); resume it with the same "
                             "--preset, --seeds, --set and flags, or sweep into another --out folder")
        return
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(plan, indent=1))


def trial_result(folder: Path, cfg: TrainConfig) -> dict[str, Any] | None:
    """The finished trial's ``trial.json`` (``None`` while it has none, or one of another config)."""
    path = folder / TRIAL_RESULT
    if not path.is_file():
        return None
    try:
        result = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError):
        return None
    return result if result.get("config") == json.loads(cfg.to_json()) else None


def run_trial(name: str, overrides: dict[str, Any], cfg: TrainConfig, folder: Path) -> dict[str, Any]:
    """Train (or resume) one trial into ``folder`` and write its ``trial.json``; returns that record."""
    from training.train import CHECKPOINT, train

    resume = (folder / CHECKPOINT).is_file()
    resumed_from = 0
    if resume:
        import torch

        resumed_from = int(torch.load(folder / CHECKPOINT, weights_only=False)["counters"]["env_steps"])
    else:
        for f in _RUN_FILES:  # a trial killed before its first checkpoint starts again
            (folder / f).unlink(missing_ok=True)
    trainer = train(cfg, folder, resume=resume, progress=False)
    result = {"trial": name, "overrides": overrides, "held_out_success": trainer.best_success,
              "held_out_collision": trainer.best_collision, "wall_s": round(trainer.wall_used, 2),
              "env_steps": trainer.env_steps, "episodes": trainer.episodes, "resumed_from_env_steps": resumed_from,
              "config": json.loads(cfg.to_json())}
    atomic_write_text(folder / TRIAL_RESULT, json.dumps(result, indent=1))
    return result


def _tune_trial(config: dict[str, Any]) -> None:
    """The Ray Tune function trainable: one :func:`run_trial`, its record reported as the trial's result."""
    from ray import tune

    t = config["trial"]
    result = run_trial(t["name"], t["overrides"], TrainConfig.from_dict(t["config"]), Path(t["folder"]))
    tune.report({k: v for k, v in result.items() if k in ("held_out_success", "held_out_collision", "wall_s",
                                                           "env_steps", "resumed_from_env_steps")})


def run_sweep(out: str | Path, preset_name: str, seeds: list[int], grid: dict[str, list[Any]] | None = None,
              fixed: dict[str, Any] | None = None, address: str | None = None, max_concurrent: int | None = None,
              num_cpus: int | None = None, verbose: int = 0) -> list[dict[str, Any]]:
    """Run (or resume) the sweep in ``out``; returns the summary rows (see the module docstring).

    ``address``: a Ray cluster (default: a local Ray, ``num_cpus`` CPUs, default all); a Ray already
    running in this process is used as it is. ``max_concurrent``: trials at once (default: as many
    as there are CPUs)."""
    out = Path(out).resolve()
    grid, fixed = dict(grid or {}), dict(fixed or {})
    trials = make_trials(preset_name, fixed, seeds, grid)
    _check_plan(out, _plan(preset_name, fixed, seeds, grid))
    todo = [t for t in trials if trial_result(out / t.name, t.config) is None]
    print(f"ffsm sweep: {len(trials)} trials in {out}, {len(trials) - len(todo)} finished, {len(todo)} to run",
          flush=True)
    if todo:
        import ray
        from ray import tune

        from ffsm.ray_connect import connect_ray

        started = connect_ray(address, num_cpus)
        try:
            space = [{"name": t.name, "overrides": t.overrides, "config": asdict(t.config),
                      "folder": str(out / t.name)} for t in todo]
            cpus = max(1, max(t.config.torch_threads for t in todo))
            tuner = tune.Tuner(
                tune.with_resources(_tune_trial, {"cpu": cpus}),
                param_space={"trial": tune.grid_search(space)},
                tune_config=tune.TuneConfig(max_concurrent_trials=max_concurrent),
                run_config=tune.RunConfig(name=f"fit-{time.strftime('%Y%m%d-%H%M%S')}",
                                          storage_path=str(out / ".tune"), verbose=verbose,
                                          failure_config=tune.FailureConfig(max_failures=MAX_FAILURES)),
            )
            results = tuner.fit()
            failed = [r for r in (results[i] for i in range(len(results))) if r.error is not None]
            if failed:
                names = ", ".join(f"{(r.config or {}).get('trial', {}).get('name')} ({type(r.error).__name__}: "
                                  f"{str(r.error).strip().splitlines()[-1][:200]})" for r in failed)
                raise SweepFailed(f"{len(failed)} trial(s) failed: {names}; rerun the same command to "
                                   "resume them")
        finally:
            if started:
                ray.shutdown()
    rows = summarize_sweep([json.loads((out / t.name / TRIAL_RESULT).read_text()) for t in trials], list(grid))
    atomic_write_text(out / SUMMARY_JSON, json.dumps({"format": "ffsm.sweep-summary/1", "rows": rows}, indent=1))
    atomic_write_text(out / SUMMARY_MD, format_summary(rows) + "\n")
    return rows


def _stats(values: list[float]) -> dict[str, float]:
    n = len(values)
    mean = sum(values) / n
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else 0.0
    return {"mean": mean, "std": std, "min": min(values), "max": max(values)}


def summarize_sweep(results: list[dict[str, Any]], grid_keys: list[str]) -> list[dict[str, Any]]:
    """One row per configuration (the grid's values): its trials and the statistics over their seeds."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in results:
        key = json.dumps({k: r["overrides"][k] for k in grid_keys})
        groups.setdefault(key, []).append(r)
    rows = []
    for key, rs in groups.items():
        rows.append({"config": json.loads(key), "seeds": [r["overrides"]["seed"] for r in rs],
                     "trials": [r["trial"] for r in rs],
                     "held_out_success": _stats([r["held_out_success"] for r in rs]),
                     "held_out_collision": _stats([r["held_out_collision"] for r in rs]),
                     "wall_s": _stats([r["wall_s"] for r in rs])})
    return rows


def format_summary(rows: list[dict[str, Any]]) -> str:
    """The Markdown table of :func:`summarize_sweep`'s rows (mean ± sample std, range in brackets)."""
    def pct(s: dict[str, float]) -> str:
        return f"{100 * s['mean']:.1f} % ± {100 * s['std']:.1f} [{100 * s['min']:.0f}–{100 * s['max']:.0f}]"

    out = ["| config | seeds | held-out success | held-out collisions | wall time [s] |", "|---|---|---|---|---|"]
    for r in rows:
        cfg = ", ".join(f"`{k}={v}`" for k, v in r["config"].items()) or "preset"
        w = r["wall_s"]
        out.append(f"| {cfg} | {', '.join(map(str, r['seeds']))} | {pct(r['held_out_success'])} | "
                   f"{pct(r['held_out_collision'])} | {w['mean']:.0f} ± {w['std']:.0f} [{w['min']:.0f}–{w['max']:.0f}] |")
    return "\n".join(out)
