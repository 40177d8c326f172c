"""Does a controller converge onto the target, and what does that buy under a joint-angle bias?

Usage: ``python -m bench.convergence [--model FILE] [--controllers policy gjm-dls ...] [--episodes N]
[--seed S] [--plan-ranker [ONNX]] [--plan-* ...] [--json FILE]``. Three figures per controller, on ``--episodes`` held-out random starts
(uniform in ±π/2, collision-free; seed 30011 by default, which neither training nor any test uses):

* **settle** (raw controller on the env, no estimator, no safety filter; the ONNX policy through
  :meth:`runtime.Policy.infer`): each episode that meets the paper's criterion runs on 60 s, and
  the median and 90th percentile of a_et and d_et at the end say whether it converges onto the
  target or stops at the threshold (``training.evaluate.settle``);
* **bias** (behind the runtime: estimator + safety filter, the validation harness's loop): the
  success rate with a constant +1° error on the measured angle of joint 2, and on joint 5 (the
  plant and the judge use the true angles; the controller converges onto what it measures),
  beside the success rate on the same starts without the bias;
* **the biased joint's tilt**: an error δ on joint j turns the true pointing by about
  δ · sin(angle between joint j's axis and the target direction), so where that axis ends
  perpendicular to the target direction a +1° bias leaves the true error at the 1° criterion itself,
  and whether a run succeeds turns on thousandths of a degree. Per bias: the median angle of the
  axis from perpendicular where each run ended (``tilt``, :func:`axis_tilt_deg`), and the success rate
  of the runs that ended within ``TILT_SPLIT_DEG`` of perpendicular and of the others.

Slow (minutes per controller), so it is a script and not a test.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ffsm.args import CommandError
from plant.batch import EnvConfig
from plant.dynamics import PlantState
from plant.kinematics import arm_pose_B, quat_to_rotation, rotate_vector
from plant.params import JOINT_NUMBERS
from runtime import Policy, RuntimeConfig, resolve_model
from runtime.planner import PlanConfig
from training.evaluate import held_out_starts, settle
from training.evaluate_cli import env_of
from validation.cli import add_plan_arguments, plan_config
from validation.harness import LoopConfig, run_closed_loop
from validation.noise import NoiseConfig
from validation.pipeline import CONTROLLERS, make_controller
from validation.plants import NumpyPlant


def joint_bias(joint: int | None = None, deg: float = 0.0) -> NoiseConfig:
    """Measurements exact but for ``deg`` on joint ``joint`` (the paper's numbering, 2..8; ``None``: none)."""
    return NoiseConfig() if joint is None else NoiseConfig(bias_deg=deg, bias_joint=joint)


TILT_SPLIT_DEG = 2.0
"""Runs whose biased joint's axis ends within this of perpendicular to the target direction, deg."""


def axis_tilt_deg(state: PlantState, joint: int, target_direction: np.ndarray) -> np.ndarray:
    """Angle ``(n,)`` in degrees of joint ``joint``'s axis (the paper's numbering) from perpendicular to the unit
    ``target_direction`` ``(3,)`` or ``(n, 3)``, in the states ``state`` ``(n, ·)``: 0 where a rotation about
    that joint turns the pointing by its full angle."""
    axis_B = arm_pose_B(state.joint_angles).joint_axes[:, JOINT_NUMBERS.index(joint)]
    axis_I = rotate_vector(quat_to_rotation(state.base_quaternion_wxyz), axis_B)
    cos = np.abs(np.sum(axis_I * np.asarray(target_direction, float), axis=-1))
    return np.rad2deg(np.arcsin(np.clip(cos, 0.0, 1.0)))


def rate_policy(name: str, model: str | None, plan: PlanConfig = PlanConfig()) -> tuple[object, EnvConfig]:
    """The raw controller ``name`` as an observation → rates function, and its env."""
    if name == "policy":
        pol = Policy(resolve_model(model).path)
        return pol.infer, env_of(pol)
    from validation.pipeline import make_rate_policy

    env_cfg = EnvConfig()
    return make_rate_policy(name, env_cfg.qdot_max, env_cfg.dt, "linear", plan), env_cfg


def measure(name: str, model: str | None, episodes: int, seed: int, bias_deg: float = 1.0,
            plan: PlanConfig = PlanConfig()) -> dict:
    fn, env_cfg = rate_policy(name, model, plan)
    starts = held_out_starts(episodes, seed, env_cfg)
    out: dict = {"controller": name, "episodes": episodes, "seed": seed,
                 "settle_60s_raw": settle(fn, starts, env_cfg).summary()}  # type: ignore[arg-type]
    loop = LoopConfig(trace_runs=0)
    for joint in (None, 2, 5):
        ctrl = make_controller(name, model, RuntimeConfig(), "linear", loop.dt, plan)
        res = run_closed_loop(ctrl, NumpyPlant(loop.dt), starts, joint_bias(joint, bias_deg), seed, loop)
        ok = np.array([r["success"] for r in res.records])
        key = "no_bias_runtime_success" if joint is None else f"bias_{bias_deg:+g}deg_joint{joint}_runtime_success"
        out[key] = float(np.mean(ok))
        if joint is not None:
            assert res.final_state is not None
            tilt = axis_tilt_deg(res.final_state, joint, loop.targets(1)[1][0])
            near = tilt < TILT_SPLIT_DEG
            out[f"bias_{bias_deg:+g}deg_joint{joint}_tilt"] = {
                "median_deg": float(np.median(tilt)), "runs_within_split": int(near.sum()),
                "success_within_split": float(ok[near].mean()) if near.any() else None,
                "success_beyond_split": float(ok[~near].mean()) if (~near).any() else None,
                "split_deg": TILT_SPLIT_DEG}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.convergence", description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None, help="ONNX policy (default: the runtime's resolution order)")
    ap.add_argument("--controllers", nargs="+", default=["policy"], choices=CONTROLLERS)
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=30_011)
    ap.add_argument("--bias-deg", type=float, default=1.0)
    ap.add_argument("--json", help="write the results here")
    add_plan_arguments(ap)  # dls-plan's settings, as ffsm validate and ffsm evaluate take them
    args = ap.parse_args()
    try:
        plan = plan_config(args)
    except CommandError as e:
        ap.error(str(e))
    results = []
    for name in args.controllers:
        r = measure(name, args.model, args.episodes, args.seed, args.bias_deg, plan)
        if name == "dls-plan":
            r["plan"] = asdict(plan)
        print(json.dumps(r), flush=True)
        results.append(r)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
