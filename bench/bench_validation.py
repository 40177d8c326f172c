"""Closed-loop validation speed: Monte Carlo throughput and the FMU's overhead per step.

Prints one JSON object:

* ``montecarlo``: a Section 4.4 campaign (uniform ±5° joint-angle error) of ``--runs`` runs
  (default 200; ``--runs 1000`` for the paper's size) with the shipped policy when
  models/policy.onnx exists, else gjm-dls: wall time, runs/s, run-steps/s, controller µs per
  run-step;
* ``fmu``: one plant step through fmpy (setReal + doStep + getReal) vs the same NumPy plant
  step called directly, µs per step, and their difference (the FMU's overhead);
* ``paper``: the four paper starts with gjm-dls on the NumPy plant, wall time;
* ``step_latency_us_batch1``: median µs of one control step (estimator + controller + safety
  filter) for a single arm, per controller;
* ``dls_plan_planning_s``: seconds of one core that ``dls-plan`` takes to plan, per arm, for one
  arm and for 20 at a time (held-out pairs of the reach domain), split into the inverse kinematics
  of its paths and the rollouts that choose among them; median of 3; ``one_arm_by_plan_seeds``: the
  same total for one arm with 6 (the default: ``arms_1``'s), 12 and 24 plans per run (``--plan-seeds``);
  ``one_arm_by_via_seeds``: for one arm with the default's 6 and 12, 24 or 48 more through a via point
  (``--plan-via-seeds``); ``one_arm_ranked_by_via_seeds``, where models/path_ranker.onnx exists: the
  same with the path ranker keeping them from 8 times as many proposals (``--plan-ranker``). The rollouts are timed as the planner runs them: cut short at each arm's
  first success (``first_success``, what the default ``time`` objective needs).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SHIPPED = ROOT / "models" / "policy.onnx"
RANKER = ROOT / "models" / "path_ranker.onnx"


def bench_montecarlo(runs: int) -> dict:
    from validation.campaign import CampaignOptions, run_campaign

    controller = "policy" if SHIPPED.is_file() else "gjm-dls"
    (s,), _ = run_campaign(CampaignOptions(scenarios=("montecarlo",), controllers=(controller,), model=SHIPPED,
                                           runs=runs))
    steps = sum(r["steps"] for r in s["records"])
    return {"controller": controller, "runs": runs, "wall_s": round(s["wall_s"], 2),
            "runs_per_s": round(runs / s["wall_s"], 2), "run_steps_per_s": round(steps / s["wall_s"]),
            "controller_us_per_run_step": round(s["controller_us_per_step"], 1), "success_rate": s["success_rate"]}


def bench_fmu(steps: int = 300, rounds: int = 5) -> dict:
    """Interleaved rounds of the FMU through fmpy and of the same slave class called directly;
    the minimum per-step time of each (the machine is shared: the minimum is the least disturbed)."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    from plant.dynamics import PlantState, step
    from plant.fmu import build_fmu, input_names, state_output_names
    from plant.fmu_slave import SpaceManipulator
    from plant.params import CONTROL_DT, PAPER_STARTS

    rates = 0.1 * np.sin(np.arange(steps)[:, None] * 0.01 + np.arange(7))
    with tempfile.TemporaryDirectory() as tmp:
        path = build_fmu(Path(tmp))
        md = read_model_description(str(path))
        vr = {v.name: v.valueReference for v in md.modelVariables}
        vin, vout = [vr[k] for k in input_names()], [vr[k] for k in state_output_names()]
        fmu_t, direct_t, io_t = [], [], []
        for _ in range(rounds):
            fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(path)),
                            modelIdentifier=md.coSimulation.modelIdentifier, instanceName="bench")
            fmu.instantiate()
            fmu.setupExperiment(startTime=0.0)
            fmu.enterInitializationMode()
            fmu.exitInitializationMode()
            t0 = time.perf_counter()
            for k in range(steps):
                fmu.setReal(vin, [float(v) for v in rates[k]])
                fmu.doStep(currentCommunicationPoint=k * CONTROL_DT, communicationStepSize=CONTROL_DT)
                fmu.getReal(vout)
            fmu_t.append((time.perf_counter() - t0) / steps)
            t0 = time.perf_counter()
            for k in range(steps):
                fmu.setReal(vin, [float(v) for v in rates[k]])
                fmu.getReal(vout)
            io_t.append((time.perf_counter() - t0) / steps)
            fmu.terminate()
            fmu.freeInstance()
            slave = SpaceManipulator(instance_name="direct", resources=tmp)
            slave.exit_initialization_mode()
            t0 = time.perf_counter()
            for k in range(steps):
                slave.set_real(vin, [float(v) for v in rates[k]])
                slave.do_step(k * CONTROL_DT, CONTROL_DT)
                slave.get_real(vout)
            direct_t.append((time.perf_counter() - t0) / steps)
    s = PlantState(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0, 0, 0]), np.array(PAPER_STARTS["table3-test1"]))
    arm, np_t = None, []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for k in range(steps):
            s, arm = step(s, rates[k], CONTROL_DT, arm_start=arm)
        np_t.append((time.perf_counter() - t0) / steps)
    us = lambda v: round(1e6 * min(v), 1)  # noqa: E731
    return {"steps_per_round": steps, "rounds": rounds, "fmu_via_fmpy_us_per_step": us(fmu_t),
            "slave_direct_us_per_step": us(direct_t),
            "fmi_overhead_us_per_step": round(1e6 * (min(fmu_t) - min(direct_t)), 1),
            "fmpy_setReal_getReal_us": us(io_t), "numpy_plant_step_us": us(np_t),
            "fmu_vs_plant_step": round(min(fmu_t) / min(np_t), 2),
            "note": "the slave also computes its task outputs (kinematics, d_et, a_et, d_min) every step"}


class TimedController:
    """A :class:`validation.pipeline.LoopController` that records how long each step of another takes."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.name, self.stack = inner.name, inner.stack
        self.times: list[float] = []

    def reset(self, n: int, target_position: np.ndarray, target_direction: np.ndarray) -> None:
        self.inner.reset(n, target_position, target_direction)

    def step(self, idx: np.ndarray, measurement: Any) -> Any:
        t0 = time.perf_counter()
        out = self.inner.step(idx, measurement)
        self.times.append(time.perf_counter() - t0)
        return out

    def close(self) -> None:
        self.inner.close()


def bench_latency(steps: int = 150) -> dict:
    """Median µs of one closed-loop control step for a single arm (batch 1), per controller:
    estimator + policy + safety filter (the runtime's stack), from the Section 4.4 start."""
    from plant.params import PAPER_STARTS
    from validation.harness import LoopConfig, run_closed_loop
    from validation.pipeline import make_controller
    from validation.plants import NumpyPlant

    names = ["gjm-dls", "apf-greedy"] + (["policy"] if SHIPPED.is_file() else [])
    out = {}
    for name in names:
        ctrl = TimedController(make_controller(name, SHIPPED))
        run_closed_loop(ctrl, NumpyPlant(), np.array([PAPER_STARTS["sec4.4"]]), config=LoopConfig(max_steps=steps))
        out[name] = round(1e6 * float(np.median(ctrl.times)), 1)
    return out


def _planning_times(n: int, seeds: int, repeats: int, via_seeds: int = 0, ranker: Path | None = None) -> dict:
    """Median seconds per arm of ``dls-plan`` planning ``n`` arms at once with ``seeds`` straight plans and
    ``via_seeds`` through a via point each (kept by ``ranker`` from 8 times as many proposals, where given:
    the ranking is in the inverse kinematics' time)."""
    from plant.batch import EnvConfig
    from plant.domain import DEFAULT_DOMAIN
    from plant.dynamics import PlantState
    from runtime.planner import DlsPlan, PlanConfig
    from training.evaluate import held_out_pairs

    cfg = EnvConfig()
    starts, targets = held_out_pairs(n, 50_023, DEFAULT_DOMAIN, cfg)
    state = PlantState.at_rest(starts, cfg.base_position)
    ik, roll = [], []
    for _ in range(repeats):
        plan = DlsPlan(PlanConfig(seeds=seeds, via_seeds=via_seeds, ranker=None if ranker is None else str(ranker)))
        t0 = time.perf_counter()
        vias, ends = plan.plan_paths(state, targets.position, targets.direction)
        t1 = time.perf_counter()
        plan.outcomes(state, targets.position, targets.direction, ends, vias, first_success=True)
        ik.append(t1 - t0)
        roll.append(time.perf_counter() - t1)
    return {"ik_s_per_arm": round(float(np.median(ik)) / n, 3),
            "rollouts_s_per_arm": round(float(np.median(roll)) / n, 3),
            "total_s_per_arm": round(float(np.median(np.add(ik, roll))) / n, 3)}


def bench_planning(batches: tuple[int, ...] = (1, 20), repeats: int = 3, plan_seeds: tuple[int, ...] = (6, 12, 24),
                   via_seeds: tuple[int, ...] = (12, 24, 48)) -> dict:
    """``dls-plan``'s planning time per arm (see the module docstring)."""
    from runtime.planner import PlanConfig

    out: dict[str, Any] = {f"arms_{n}": _planning_times(n, PlanConfig.seeds, repeats) for n in batches}
    out["one_arm_by_plan_seeds"] = {  # the default's one-arm time is arms_1's, not timed again
        str(k): (out["arms_1"] if k == PlanConfig.seeds and "arms_1" in out else _planning_times(1, k, repeats))
        ["total_s_per_arm"] for k in plan_seeds}
    out["one_arm_by_via_seeds"] = {str(v): _planning_times(1, PlanConfig.seeds, repeats, v)["total_s_per_arm"]
                                   for v in via_seeds}
    if RANKER.exists():
        out["one_arm_ranked_by_via_seeds"] = {
            str(v): _planning_times(1, PlanConfig.seeds, repeats, v, RANKER)["total_s_per_arm"] for v in via_seeds}
    return out


def bench_paper() -> dict:
    from validation.campaign import CampaignOptions, run_campaign

    (s,), _ = run_campaign(CampaignOptions(scenarios=("paper",), controllers=("gjm-dls",)))
    return {"controller": "gjm-dls", "runs": 4, "wall_s": round(s["wall_s"], 2),
            "controller_us_per_run_step": round(s["controller_us_per_step"], 1)}


def bench_ray(runs: int, cpus: int = 2, shard_runs: int | None = None) -> dict:
    """A Section 4.4 Monte Carlo of ``runs`` runs in process, then on a local Ray of ``cpus`` CPUs
    (``ffsm validate --ray``), the records compared; the Ray start and the workers' first shard (imports,
    compiled-kernel cache) timed apart from the campaign, which runs on warm workers.

    ``per_shard_overhead_s`` is everything the cluster spent that was not a shard's closed loop,
    per shard: ``(cpus × wall − Σ loop) / shards`` (submission, transfer, the shard's controller set-up,
    merging, and the idle tail while the last shards finish). ``model_wall_s`` extrapolates
    ``T(W) = (Σ loop + shards × overhead) / W`` to W workers from these numbers. On a shared machine the
    wall times measure the share of the cores a process got; the CPU seconds (``time.process_time`` of
    the in-process campaign, of each shard's task, of the driver) do not: ``per_shard_cpu_overhead_s`` is
    ``(Σ shard CPU + driver CPU − in-process CPU) / shards`` and ``model_dedicated_cores_wall_s`` is
    ``driver CPU + Σ shard CPU / W``, the campaign on W otherwise idle cores."""
    import os

    import ray

    from validation.campaign import CampaignOptions, run_campaign
    from validation.distributed import run_campaign_ray

    controller = "policy" if SHIPPED.is_file() else "gjm-dls"
    opts = CampaignOptions(scenarios=("montecarlo",), controllers=(controller,), model=SHIPPED, runs=runs)
    load = [round(os.getloadavg()[0], 2)]
    t0, c0 = time.perf_counter(), time.process_time()
    (inproc,), _ = run_campaign(opts)
    wall_in, cpu_in = time.perf_counter() - t0, time.process_time() - c0
    load.append(round(os.getloadavg()[0], 2))
    t0 = time.perf_counter()
    ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False)
    init_s = time.perf_counter() - t0
    try:
        t0 = time.perf_counter()
        run_campaign_ray(CampaignOptions(scenarios=("montecarlo",), controllers=(controller,), model=SHIPPED,
                                         runs=cpus), shard_runs=1, progress=False)
        warm_s = time.perf_counter() - t0
        t0, c0 = time.perf_counter(), time.process_time()
        (dist,), _ = run_campaign_ray(opts, shard_runs=shard_runs, progress=False)
        wall_ray, cpu_driver = time.perf_counter() - t0, time.process_time() - c0
    finally:
        ray.shutdown()
    load.append(round(os.getloadavg()[0], 2))
    d = dist["distributed"]
    loop, task, setup, cpu = (np.asarray(d[k]) for k in ("shard_loop_s", "shard_task_s", "shard_setup_s",
                                                         "shard_cpu_s"))
    shards = d["shards"]
    overhead = (cpus * wall_ray - loop.sum()) / shards
    model = {w: round((loop.sum() + shards * overhead) / w, 1) for w in (1, 2, 4, 8, 16, 64)}
    cpu_overhead = (cpu.sum() + cpu_driver - cpu_in) / shards  # CPU seconds: what the load does not distort
    cpu_model = {w: round(cpu_driver + cpu.sum() / w, 1) for w in (1, 2, 4, 8, 16, 64)}
    return {"controller": controller, "runs": runs, "cpus": cpus, "shards": shards, "shard_runs": max(d["shard_runs"]),
            "records_identical": dist["records"] == inproc["records"], "success_rate": dist["success_rate"],
            "in_process_wall_s": round(wall_in, 1), "ray_wall_s": round(wall_ray, 1),
            "speedup": round(wall_in / wall_ray, 2), "ray_init_s": round(init_s, 1),
            "first_shards_cold_s": round(warm_s, 1), "shard_loop_sum_s": round(float(loop.sum()), 1),
            "in_process_s_per_run": round(wall_in / runs, 4), "shard_s_per_run": round(float(loop.sum()) / runs, 4),
            "shard_setup_mean_s": round(float(setup.mean()), 3),
            "shard_in_task_overhead_mean_s": round(float((task - loop).mean()), 3),
            "per_shard_overhead_s": round(float(overhead), 2), "model_wall_s": model,
            "in_process_cpu_s": round(cpu_in, 1), "shards_cpu_s": round(float(cpu.sum()), 1),
            "driver_cpu_s": round(cpu_driver, 1), "per_shard_cpu_overhead_s": round(float(cpu_overhead), 3),
            "model_dedicated_cores_wall_s": cpu_model, "load_avg_1min": load}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=200, help="Monte Carlo runs (paper: 1000)")
    ap.add_argument("--ray-runs", type=int, default=0,
                    help="also a Monte Carlo of this many runs in process vs on a local Ray (needs ffsm[ray])")
    ap.add_argument("--ray-cpus", type=int, default=2, help="CPUs of that local Ray (default %(default)s)")
    ap.add_argument("--ray-shard-runs", type=int, default=None, help="most runs per shard (default: ffsm's)")
    ap.add_argument("--only-ray", action="store_true", help="only the Ray comparison")
    args = ap.parse_args()
    out = {} if args.only_ray else {"montecarlo": bench_montecarlo(args.runs), "fmu": bench_fmu(),
                                    "paper": bench_paper(), "step_latency_us_batch1": bench_latency(),
                                    "dls_plan_planning_s": bench_planning()}
    if args.ray_runs or args.only_ray:
        out["ray"] = bench_ray(args.ray_runs or 2000, args.ray_cpus, args.ray_shard_runs)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

