"""``ffsm train``, ``ffsm export``, ``ffsm evaluate``, ``ffsm plots`` (heavy imports inside)."""

from __future__ import annotations

import argparse
import json
import types
import typing
from dataclasses import fields
from typing import Any

# Spellings kept from before the flags were generated from TrainConfig.
_ALIASES = {"wall_time_s": ("--wall-time",)}


def _optional(kind: type) -> typing.Callable[[str], Any]:
    def parse(text: str) -> Any:
        return None if text.lower() == "none" else kind(text)

    parse.__name__ = f"{kind.__name__} or none"
    return parse


def add_config_flags(p: argparse.ArgumentParser) -> None:
    """One ``--<field>`` per :class:`~training.config.TrainConfig` field (``preset`` excepted: that
    is ``--preset``), typed from its annotation, with its docstring as help (CleanRL/tyro style).
    Every flag defaults to "not given", so that the preset's value stands unless it is given."""
    from training.config import TrainConfig, field_docs

    docs = field_docs(TrainConfig)
    hints = typing.get_type_hints(TrainConfig)
    group = p.add_argument_group("training config (defaults: the preset's values)")
    for f in fields(TrainConfig):
        if f.name == "preset":
            continue
        kind = hints[f.name]
        kw: dict[str, Any] = {"dest": f.name, "default": argparse.SUPPRESS,
                              "help": docs[f.name].replace("%", "%%")}
        if kind is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif isinstance(kind, types.UnionType) and type(None) in typing.get_args(kind):
            (inner,) = (a for a in typing.get_args(kind) if a is not type(None))
            kw.update(type=_optional(inner), metavar=inner.__name__.upper())
        else:
            kw["type"] = kind
            if "choices" in f.metadata:
                kw["choices"] = f.metadata["choices"]
            else:
                kw["metavar"] = kind.__name__.upper()
        group.add_argument(f"--{f.name.replace('_', '-')}", *_ALIASES.get(f.name, ()), **kw)


def config_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The TrainConfig fields given on the command line: the ``--<field>`` flags, then ``--set``."""
    from training.config import TrainConfig

    given = vars(args)
    overrides = {f.name: given[f.name] for f in fields(TrainConfig) if f.name != "preset" and f.name in given}
    for item in args.set or []:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--set: expected FIELD=JSON, got {item!r}")
        overrides[key] = json.loads(value)
    return overrides


def _train(args: argparse.Namespace) -> int:
    from training.config import preset
    from training.train import train

    cfg = preset(args.preset, **config_overrides(args))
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
    from training.config import PRESETS

    p = sub.add_parser("train", help="train a policy (DDPG/TD3 + APF reward)")
    p.add_argument("--preset", default="fast", choices=sorted(PRESETS), help="starting values (default %(default)s)")
    p.add_argument("--out", required=True, help="run folder (config, metrics, checkpoints)")
    p.add_argument("--resume", action="store_true", help="continue from the run folder's checkpoint")
    p.add_argument("--set", action="append", metavar="FIELD=JSON",
                   help="override a TrainConfig field with a JSON value (after the --<field> flags)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config_flags(p)
    p.set_defaults(func=_train)

    p = sub.add_parser("export", help="export a run's best actor to one ONNX file")
    p.add_argument("--run", required=True)
    p.add_argument("--out", default="models/policy.onnx")
    p.add_argument("--evaluation", help="JSON file of an evaluation to store in the metadata")
    p.set_defaults(func=_export)

    p = sub.add_parser("evaluate", help="evaluate an ONNX policy on random held-out starts (no safety filter)")
    p.add_argument("--model", default=None, help="ONNX policy (default FFSM_MODEL_PATH, else ./models/policy.onnx if "
                   "present, else the shipped model)")
    p.add_argument("--episodes", type=int, default=500)
    p.add_argument("--seed", type=int, default=20_011)
    p.add_argument("--max-steps", type=int, default=8000)
    p.add_argument("--json", help="write the results here")
    p.set_defaults(func=_evaluate)

    p = sub.add_parser("plots", help="learning curves of run folders (Figs. 6-8)")
    p.add_argument("runs", nargs="+")
    p.add_argument("--out", required=True, help="folder for the PNG files")
    p.set_defaults(func=_plots)

