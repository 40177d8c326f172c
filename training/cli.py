"""``ffsm train``, ``ffsm export``, ``ffsm evaluate``, ``ffsm plots`` (heavy imports inside)."""

from __future__ import annotations

import argparse
import json
import math
import pickle
import types
import typing
from dataclasses import fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ffsm.args import (
    MODEL_HELP,
    CommandError,
    existing_folder,
    finite_float,
    naming,
    non_negative_float,
    non_negative_int,
    positive_float,
    positive_int,
    probability,
    readable_file,
    share,
    writable_file,
    writable_folder,
)

if TYPE_CHECKING:
    from training.networks import Actor, Chooser

# Spellings kept from before the flags were generated from TrainConfig.
_ALIASES = {"wall_time_s": ("--wall-time",)}

# The parser of each range of training.config.FIELD_RANGES (the one home of the fields' ranges).
_RANGE_PARSERS: dict[tuple[str, type], typing.Callable[[str], Any]] = {
    ("non_negative", int): non_negative_int, ("count", int): positive_int,
    ("non_negative", float): non_negative_float, ("positive", float): positive_float,
    ("probability", float): probability, ("finite", float): finite_float, ("share", float): share,
}


def _optional(parse_value: typing.Callable[[str], Any]) -> typing.Callable[[str], Any]:
    def parse(text: str) -> Any:
        return None if text.lower() == "none" else parse_value(text)

    parse.__name__ = f"{parse_value.__name__} or none"
    return parse


def add_config_flags(p: argparse.ArgumentParser) -> None:
    """One ``--<field>`` per :class:`~training.config.TrainConfig` field (``preset`` excepted: that
    is ``--preset``), typed from its annotation, with its docstring as help (CleanRL/tyro style).
    Every flag defaults to "not given", so that the preset's value stands unless it is given."""
    from training.config import TrainConfig, field_docs, field_range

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
            kw.update(type=_optional(_RANGE_PARSERS[field_range(f.name, inner), inner]), metavar=inner.__name__.upper())
        else:
            kw["type"] = _RANGE_PARSERS.get((field_range(f.name, kind), kind), kind)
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
        try:
            TrainConfig.check_names([key])
        except ValueError as exc:
            raise ValueError(f"--set {item}: {exc}") from None
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError as exc:
            raise ValueError(f"--set {item}: expected FIELD=JSON, the value is not JSON ({exc})") from None
    return overrides


def _run_path(text: str) -> str:
    """``--run`` of ``ffsm export``: a run folder, or its ``best_actor.pt``."""
    return existing_folder(text) if not Path(text).is_file() else readable_file(text)


def checkpoint_file(flag: str, run: str) -> tuple[Path, Actor | Chooser]:
    """The ``best_actor.pt`` of the run folder (or file) ``run`` that ``flag`` names and the actor (or a
    chooser run's chooser) it loads as; :class:`CommandError` naming ``flag`` otherwise."""
    checkpoint = Path(run) / "best_actor.pt" if Path(run).is_dir() else Path(run)
    if not checkpoint.is_file():
        raise CommandError(f"{flag}: expected a run folder with best_actor.pt (or that file), {run!r} has none "
                           "(a run writes it at its first held-out evaluation)")
    try:
        from training.export import load_run

        actor, _ = load_run(checkpoint)
    except (pickle.UnpicklingError, EOFError, RuntimeError, KeyError, TypeError, ValueError) as exc:
        raise CommandError(f"{flag}: {str(checkpoint)!r} is not a readable actor checkpoint "
                           f"({type(exc).__name__}: {exc})") from None
    return checkpoint, actor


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

    if args.evaluation is not None:
        try:
            evaluation = json.loads(Path(args.evaluation).read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise CommandError(f"--evaluation: expected a JSON file (ffsm evaluate --json), {args.evaluation!r} is "
                               f"not one ({exc})") from None
        if not isinstance(evaluation, dict):
            raise CommandError(f"--evaluation: expected a JSON object (ffsm evaluate --json), {args.evaluation!r} "
                               f"holds a {type(evaluation).__name__}")
    checkpoint_file("--run", args.run)
    fade = None
    if args.target_fade is not None:
        distance, angle_deg = args.target_fade
        fade = (distance, math.radians(angle_deg))
    try:
        path = export_run(args.run, args.out, evaluation_json=args.evaluation, target_fade=fade,
                          barrier_fade=args.barrier_fade)
    except ValueError as exc:
        flags = [f for f, v in (("--target-fade", fade), ("--barrier-fade", args.barrier_fade)) if v is not None]
        if not flags:
            raise
        raise CommandError(f"{', '.join(flags)}: {exc}") from None
    print(f"wrote {path}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from runtime import PolicyLoadError, TargetOutsideDomain
    from training.evaluate_cli import RANDOM_TARGET_CONTROLLERS, evaluate_model, evaluate_random_targets
    from validation.cli import plan_config

    if args.plot and args.targets != "random":
        raise CommandError("--plot: draws the trade-off against the reach domain's size; give it with --targets random")
    try:
        if args.targets == "random":
            return evaluate_random_targets(args.model, args.episodes, args.seed, args.json, args.max_steps,
                                           tuple(dict.fromkeys(args.controller or RANDOM_TARGET_CONTROLLERS)),
                                           starts=args.starts, plot_path=args.plot, plan=plan_config(args))
        if args.controller and len(args.controller) > 1:
            raise CommandError("--controller: give one with --targets paper (several run side by side with "
                               "--targets random)")
        return evaluate_model(args.model, args.episodes, args.seed, args.json, args.max_steps, starts=args.starts,
                              controller=(args.controller or ["policy"])[0], plan=plan_config(args))
    except PolicyLoadError as exc:
        raise CommandError(naming("--model", args.model, str(exc))) from None
    except TargetOutsideDomain as exc:
        raise CommandError(f"--targets random: the model refuses the targets of the reach domain; evaluate the "
                           f"classical controllers alone with --controller dls-barrier --controller gjm-dls ({exc})") \
            from None


def _plots(args: argparse.Namespace) -> int:
    from training.plots import plot_runs

    for run in args.runs:
        config = Path(run) / "config.json"
        try:
            json.loads(config.read_text())["reward"]
        except FileNotFoundError:
            raise CommandError(f"runs: expected run folders of ffsm train, {run!r} has no config.json") from None
        except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as exc:
            raise CommandError(f"runs: {str(config)!r} is not the config.json of a run ({type(exc).__name__}: "
                               f"{exc})") from None
    for p in plot_runs(args.runs, args.out):
        print(p)
    return 0


def parse_grid(items: list[str] | None) -> dict[str, list[Any]]:
    """``ffsm sweep --set FIELD=V1,V2``: each value parsed and checked as ``ffsm train --FIELD V`` would
    (``true``/``false`` for a switch); ``ValueError`` names the item and what was expected."""
    from training.config import TrainConfig

    probe = argparse.ArgumentParser(add_help=False)
    add_config_flags(probe)
    actions = {a.dest: a for a in probe._actions}
    grid: dict[str, list[Any]] = {}
    for item in items or []:
        key, sep, text = item.partition("=")
        if not sep or not text:
            raise ValueError(f"--set {item!r}: expected FIELD=V1,V2,...")
        try:
            TrainConfig.check_names([key])
        except ValueError as exc:
            raise ValueError(f"--set {item}: {exc}") from None
        if key in ("seed", "preset") or key in grid:
            raise ValueError(f"--set {item}: {key} is set by --seeds / --preset or given twice")
        action = actions[key]
        values: list[Any] = []
        for v in text.split(","):
            try:
                if isinstance(action, argparse.BooleanOptionalAction):
                    if v.lower() not in ("true", "false"):
                        raise argparse.ArgumentTypeError(f"expected true or false, got {v!r}")
                    values.append(v.lower() == "true")
                    continue
                value = action.type(v) if callable(action.type) else v
            except argparse.ArgumentTypeError as exc:
                raise ValueError(f"--set {item}: {exc}") from None
            if action.choices is not None and value not in action.choices:
                raise ValueError(f"--set {item}: expected one of {list(action.choices)}, got {v!r}")
            values.append(value)
        grid[key] = values
    return grid


def _dagger(args: argparse.Namespace) -> int:
    from training.dagger import DaggerConfig, run_dagger

    try:
        config = DaggerConfig(iterations=args.iterations, episodes=args.episodes, max_steps=args.max_steps,
                              label_every=args.label_every, paper_share=args.paper_share,
                              residual_scale=args.residual_scale, barrier_fade=args.barrier_fade,
                              fit_steps=args.fit_steps, workers=args.workers, seed=args.seed)
    except ValueError as e:
        raise CommandError(str(e)) from e
    from training.networks import Chooser

    init, actor = checkpoint_file("--init", args.init)
    if isinstance(actor, Chooser) or actor.residual is None:
        held = "a chooser (ffsm choose)" if isinstance(actor, Chooser) else "a plain one"
        raise CommandError(f"--init: expected a run of a residual actor (--residual, e.g. --preset residual-limits), "
                           f"{str(init)!r} holds {held}")
    log = run_dagger(init, args.out, config, resume=args.resume, progress=not args.no_progress)
    print(json.dumps(log["iterations"][-1]))
    return 0


def _ranker_data(args: argparse.Namespace) -> int:
    from validation.plan_ranker import gather_labels

    try:
        path = gather_labels(args.out, args.seed, args.chunks, args.chunk_pairs, args.seeds, args.via_seeds,
                             progress=not args.no_progress, starts=args.starts)
    except ValueError as e:
        raise CommandError(str(e)) from None
    print(f"wrote {path}")
    return 0


def _fit_ranker(args: argparse.Namespace) -> int:
    from training.plan_ranker import RankerFitConfig, export_ranker, fit_ranker, load_labels

    try:
        labels = load_labels(args.data)
        config = RankerFitConfig(**({} if args.epochs is None else {"epochs": args.epochs}), seed=args.seed,
                                 objective=args.objective)
    except (OSError, ValueError) as e:
        raise CommandError(f"--data: {e}") from None
    model, summary = fit_ranker(labels, config, progress=not args.no_progress)
    path = export_ranker(model, args.out, summary)
    cov = summary["held_out_coverage"]
    print(f"held-out pairs {summary['held_out_pairs']}: a proposal kept by the ranker reaches the target in "
          f"{cov['ranker']:.1%}, as many random ones {cov['random']:.1%}, all {cov['all']:.1%}, dls-limits "
          f"{cov['dls_limits']:.1%}")
    steps = summary.get("held_out_median_steps")
    if steps is not None:
        geo = summary["held_out_geomean_steps"]
        print(f"steps of the best kept proposal's roll-out, median / geometric mean: ranker {steps['ranker']:.0f} / "
              f"{geo['ranker']:.0f}, as many random ones {steps['random']:.0f} / {geo['random']:.0f}, all "
              f"{steps['all']:.0f} / {geo['all']:.0f}")
    if summary["keeps_every_straight"]:
        print(f"note: every straight proposal of each pair is kept (keep_straight {summary['keep_straight']}), so "
              "the ranking of straight proposals changes nothing on these labels")
    print(f"wrote {path}")
    return 0


_CHOOSE_FLAGS = ("iterations", "episodes", "max_steps", "label_every", "paper_share", "tau", "fit_steps", "horizon",
                 "workers", "seed")
"""The ``ffsm choose`` flags that set :class:`training.chooser.ChooserConfig` fields of the same names."""


def _choose(args: argparse.Namespace) -> int:
    from training.chooser import ChooserConfig, run_chooser

    given = {k: getattr(args, k) for k in _CHOOSE_FLAGS if getattr(args, k) is not None}
    if args.no_fade:
        given["fade"] = False
    try:
        config = ChooserConfig(**given)
    except ValueError as e:
        raise CommandError(str(e)) from e
    log = run_chooser(args.out, config, resume=args.resume, progress=not args.no_progress)
    print(json.dumps({k: v for k, v in log["iterations"][-1].items() if k != "rollout"}))
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from training.sweep import SweepFailed, format_summary, run_sweep

    fixed = config_overrides(argparse.Namespace(**{**vars(args), "set": None}))  # the --<field> flags
    try:
        rows = run_sweep(args.out, args.preset, args.seeds, parse_grid(args.set), fixed, args.ray or None,
                         args.max_concurrent)
    except SweepFailed as exc:
        raise CommandError(str(exc)) from None
    print(format_summary(rows))
    print(f"summary: {Path(args.out) / 'summary.md'} (and summary.json); trials: ffsm export --run "
          f"{Path(args.out)}/<trial>")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from plant.controllers import CLASSICAL_CONTROLLERS
    from plant.ranker_format import OBJECTIVES as RANKER_OBJECTIVES
    from plant.starts import START_SETS
    from training.config import PRESETS
    from training.evaluate_cli import TARGETS
    from validation.cli import add_plan_arguments

    p = sub.add_parser("train", help="train a policy (DDPG/TD3 + APF reward)")
    p.add_argument("--preset", default="fast", choices=sorted(PRESETS), help="starting values (default %(default)s)")
    p.add_argument("--out", type=writable_folder, required=True, help="run folder (config, metrics, checkpoints)")
    p.add_argument("--resume", action="store_true", help="continue from the run folder's checkpoint")
    p.add_argument("--set", action="append", metavar="FIELD=JSON",
                   help="override a TrainConfig field with a JSON value (after the --<field> flags)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config_flags(p)
    p.set_defaults(func=_train)

    p = sub.add_parser("sweep", help="training runs over seeds and a grid as Ray Tune trials (pip install ffsm[ray])",
                       description="Every seed x every combination of the --set values, each an ordinary run folder "
                                   "OUT/<trial>; rerunning the same command resumes the unfinished trials.")
    p.add_argument("--preset", default="fast", choices=sorted(PRESETS), help="starting values (default %(default)s)")
    p.add_argument("--out", type=writable_folder, required=True, help="sweep folder (plan, trial run folders, summary)")
    p.add_argument("--seeds", type=non_negative_int, nargs="+", required=True, help="seeds of every configuration")
    p.add_argument("--set", action="append", metavar="FIELD=V1,V2",
                   help="a TrainConfig field and its values to sweep (repeatable: the grid is their product)")
    p.add_argument("--ray", nargs="?", const="", metavar="ADDRESS",
                   help="the Ray cluster to run on (default: a Ray started on this machine)")
    p.add_argument("--max-concurrent", type=positive_int, help="trials at once (default: one per CPU)")
    add_config_flags(p)
    p.set_defaults(func=_sweep)

    p = sub.add_parser("dagger", help="fit a residual actor to dls-lookahead at its own states (DAgger)",
                       description="Each iteration rolls the actor out (iteration 0: the run's) from new training "
                                   "starts, labels its states with dls-lookahead's command there and refits the "
                                   "actor to all the data. OUT/best_actor.pt is the last iteration's actor.")
    p.add_argument("--init", type=_run_path, required=True, help="run folder of a residual ffsm train run (its "
                   "best_actor.pt) or that file")
    p.add_argument("--out", type=writable_folder, required=True, help="run folder (data set, actors, log)")
    p.add_argument("--resume", action="store_true", help="continue from the run folder's last iteration")
    p.add_argument("--iterations", type=non_negative_int, default=4, help="iterations after iteration 0 (default "
                   "%(default)s)")
    p.add_argument("--episodes", type=positive_int, default=1024, help="episodes per iteration (default %(default)s)")
    p.add_argument("--max-steps", type=positive_int, default=2000, help="steps per episode (default %(default)s)")
    p.add_argument("--label-every", type=positive_int, default=50, help="label one state in this many (default "
                   "%(default)s)")
    p.add_argument("--paper-share", type=probability, default=0.5, help="share of episodes with the paper's target, the "
                   "rest from the run's domain (default %(default)s)")
    p.add_argument("--residual-scale", type=positive_float, default=1.0, help="bound of the correction, as a fraction "
                   "of the rate limit (default %(default)s)")
    p.add_argument("--barrier-fade", type=non_negative_float, default=0.0, help="fade the correction to zero at the "
                   "feature's barrier over this band of d_min, m (default %(default)s: none)")
    p.add_argument("--fit-steps", type=positive_int, default=5000, help="gradient steps of each fit (default "
                   "%(default)s)")
    p.add_argument("--workers", type=positive_int, default=2, help="labelling processes (default %(default)s)")
    p.add_argument("--seed", type=non_negative_int, default=1, help="seed of the starts, targets and fit (default "
                   "%(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_dagger)

    p = sub.add_parser("choose", help="fit a policy that chooses among dls-limits' settings to dls-lookahead (DAgger)",
                       description="Each iteration rolls the policy out (iteration 0: dls-limits) from new training "
                                   "starts, scores every candidate setting from its states by looking ahead on the "
                                   "plant model, and fits the chooser's weights to all the scores so far. "
                                   "OUT/best_actor.pt is the last iteration's chooser; ffsm export --run OUT writes it. "
                                   "Defaults: training.chooser.ChooserConfig.")
    p.add_argument("--out", type=writable_folder, required=True, help="run folder (data set, choosers, log)")
    p.add_argument("--resume", action="store_true", help="continue from the run folder's last iteration")
    p.add_argument("--iterations", type=non_negative_int, help="iterations after iteration 0 (default 2)")
    p.add_argument("--episodes", type=positive_int, help="episodes per iteration (default 1024)")
    p.add_argument("--max-steps", type=positive_int, help="steps per episode (default 2000)")
    p.add_argument("--label-every", type=positive_int, help="score one state in this many (default 40)")
    p.add_argument("--paper-share", type=probability, help="share of episodes with the paper's target, the rest from "
                   "the reach domain (default 0.5)")
    p.add_argument("--tau", type=positive_float, help="temperature of the fitted weights, steps (default 30)")
    p.add_argument("--fit-steps", type=positive_int, help="gradient steps of each fit (default 6000)")
    p.add_argument("--horizon", type=positive_int, help="steps each setting is rolled out for its score (default 600)")
    p.add_argument("--workers", type=positive_int, help="scoring processes (default 2)")
    p.add_argument("--seed", type=non_negative_int, help="seed of the starts, targets and fit (default 1)")
    p.add_argument("--no-fade", action="store_true", help="choose up to the target too (default: inside the success "
                   "zone the choice hands over to dls-limits itself, so the chooser converges where it does)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_choose)

    p = sub.add_parser("ranker-data", help="label dls-plan's random path proposals by rolling every one out (for "
                       "ffsm fit-ranker)", description="Chunk c holds CHUNK_PAIRS (start, target) pairs of the reach "
                       "domain of seed SEED + c; every proposal is planned and rolled out in full on the plant model. "
                       "OUT/labels.npz is rewritten after each chunk; rerunning the command goes on from it.")
    p.add_argument("--out", type=writable_folder, required=True, help="folder of labels.npz")
    p.add_argument("--seed", type=non_negative_int, required=True, help="seed of the first chunk (keep SEED .. SEED + "
                   "CHUNKS - 1 clear of the seeds planners are measured on)")
    p.add_argument("--chunks", type=positive_int, required=True, help="chunks to label in all")
    p.add_argument("--chunk-pairs", type=positive_int, default=20, help="pairs per chunk (default %(default)s)")
    p.add_argument("--seeds", type=non_negative_int, default=6, help="straight proposals per pair (default %(default)s)")
    p.add_argument("--via-seeds", type=non_negative_int, default=48, help="detour proposals per pair (default "
                   "%(default)s)")
    p.add_argument("--starts", choices=START_SETS, default="random", help="the start set of the pairs (plant.starts; "
                   "default %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_ranker_data)

    p = sub.add_parser("fit-ranker", help="fit dls-plan's path ranker to ffsm ranker-data labels and export it")
    p.add_argument("--data", type=readable_file, nargs="+", required=True, help="labels.npz files of ffsm ranker-data")
    p.add_argument("--out", type=writable_file, required=True, help="ONNX file of the ranker")
    p.add_argument("--epochs", type=positive_int, help="epochs (default 30: RankerFitConfig)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="seed of the held-out split and the fit "
                   "(default %(default)s)")
    p.add_argument("--objective", choices=RANKER_OBJECTIVES, default="reach",
                   help="reach: rate proposals by how likely their plans reach the target; time: by how soon, "
                        "the roll-outs' steps (default %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_fit_ranker)

    p = sub.add_parser("export", help="export a run's best actor to one ONNX file")
    p.add_argument("--run", type=_run_path, required=True, help="run folder (its best_actor.pt) or a best_actor.pt")
    p.add_argument("--out", type=writable_file, default="models/policy.onnx", help="ONNX file (default %(default)s)")
    p.add_argument("--evaluation", type=readable_file,
                   help="JSON file of an evaluation (ffsm evaluate --json) to store in the metadata")
    p.add_argument("--target-fade", type=positive_float, nargs=2, metavar=("DISTANCE_M", "ANGLE_DEG"),
                   help="a residual actor only: its correction fades at the target as min(1, d_et / DISTANCE_M + "
                        "a_et / ANGLE_DEG)^2 instead of its training fade, so the DLS command rules the last approach "
                        "from further out (the weights are unchanged; the metadata records both fades)")
    p.add_argument("--barrier-fade", type=positive_float, metavar="WIDTH_M",
                   help="a residual actor only: its correction also fades to 0 over WIDTH_M m of d_min down to the "
                        "dls-limits barrier (d_safe + d_margin), so there the output is the DLS command itself "
                        "(the weights are unchanged; the metadata records both settings)")
    p.set_defaults(func=_export)

    p = sub.add_parser("evaluate", help="evaluate an ONNX policy on random held-out starts (no safety filter)")
    p.add_argument("--model", default=None, help=MODEL_HELP)
    p.add_argument("--episodes", type=positive_int, default=500, help="random starts (>= 1; default %(default)s)")
    p.add_argument("--seed", type=non_negative_int, default=20_011, help="seed of the starts (default %(default)s)")
    p.add_argument("--max-steps", type=positive_int, default=8000,
                   help="steps before an episode times out (>= 1; default %(default)s)")
    p.add_argument("--targets", default="paper", choices=TARGETS,
                   help="paper: the paper's target from the held-out starts; random: held-out (start, target) pairs of the "
                        "reach domain, side by side with the raw classical controllers, split by the target's depth "
                        "(default %(default)s)")
    p.add_argument("--json", type=writable_file, help="write the results here")
    p.add_argument("--plot", type=writable_file, help="with --targets random: draw the trade-off against the domain's "
                   "size (success if the domain ended at a smaller depth, and the share of random reachable targets "
                   "it would hold) to this PNG")
    p.add_argument("--starts", default="random", choices=START_SETS,
                   help="start set of the held-out starts (plant.starts; default %(default)s)")
    p.add_argument("--controller", action="append", choices=("policy", *CLASSICAL_CONTROLLERS),
                   help="the ONNX policy, or a classical controller run raw (default policy); with --targets random "
                        "repeatable, side by side on the same pairs (default: policy and the classical ones that do "
                        "not roll out on the plant model: all but dls-lookahead, dls-lookahead-long, dls-plan)")
    add_plan_arguments(p)
    p.set_defaults(func=_evaluate)

    p = sub.add_parser("plots", help="learning curves of run folders (Figs. 6-8)")
    p.add_argument("runs", nargs="+", type=existing_folder, help="run folders of ffsm train")
    p.add_argument("--out", type=writable_folder, required=True, help="folder for the PNG files")
    p.set_defaults(func=_plots)

