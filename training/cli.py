"""``ffsm train``, ``ffsm export``, ``ffsm evaluate``, ``ffsm plots`` (heavy imports inside)."""

from __future__ import annotations

import argparse
import json
import sys


def _train(args: argparse.Namespace) -> int:
    from training.config import preset
    from training.train import train

    overrides = {"reward": args.reward}
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.wall_time is not None:
        overrides["wall_time_s"] = args.wall_time
    if args.total_steps is not None:
        overrides["total_steps"] = args.total_steps
    for item in args.set or []:
        key, _, value = item.partition("=")
        overrides[key] = json.loads(value)
    cfg = preset(args.preset, **overrides)
    trainer = train(cfg, args.out, resume=args.resume, progress=not args.no_progress)
    print(json.dumps({"out": str(args.out), "env_steps": trainer.env_steps, "episodes": trainer.episodes,
                      "updates": trainer.learner.num_updates, "wall_s": round(trainer.wall_used, 1),
                      "best_eval_success": trainer.best_success}))
    return 0


def _export(args: argparse.Namespace) -> int:
    from training.export import export_run

    path = export_run(args.run, args.out, evaluation_json=args.evaluation)
    print(f"wrote {path}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from training.evaluate_cli import evaluate_model

    return evaluate_model(args.model, args.episodes, args.seed, args.json, args.max_steps)


def _plots(args: argparse.Namespace) -> int:
    from training.plots import plot_runs

    for p in plot_runs(args.runs, args.out):
        print(p)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train a policy (DDPG/TD3 + APF reward)")
    p.add_argument("--preset", default="fast", help="paper | fast")
    p.add_argument("--reward", default="apf", choices=["apf", "potential"])
    p.add_argument("--out", required=True, help="run folder (config, metrics, checkpoints)")
    p.add_argument("--seed", type=int)
    p.add_argument("--resume", action="store_true", help="continue from the run folder's checkpoint")
    p.add_argument("--wall-time", type=float, help="wall-time budget of the run in s (all sessions together)")
    p.add_argument("--total-steps", type=int, help="env-step budget")
    p.add_argument("--set", action="append", metavar="FIELD=JSON", help="override a TrainConfig field")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_train)

    p = sub.add_parser("export", help="export a run's best actor to one ONNX file")
    p.add_argument("--run", required=True)
    p.add_argument("--out", default="models/policy.onnx")
    p.add_argument("--evaluation", help="JSON file of an evaluation to store in the metadata")
    p.set_defaults(func=_export)

    p = sub.add_parser("evaluate", help="evaluate an ONNX policy on random held-out starts (no safety filter)")
    p.add_argument("--model", default="models/policy.onnx")
    p.add_argument("--episodes", type=int, default=500)
    p.add_argument("--seed", type=int, default=20_011)
    p.add_argument("--max-steps", type=int, default=8000)
    p.add_argument("--json", help="write the results here")
    p.set_defaults(func=_evaluate)

    p = sub.add_parser("plots", help="learning curves of run folders (Figs. 6-8)")
    p.add_argument("runs", nargs="+")
    p.add_argument("--out", required=True, help="folder for the PNG files")
    p.set_defaults(func=_plots)


if __name__ == "__main__":
    sys.exit(0)
