"""``ffsm models``: which policies ship, what each is for, and what its file records.

For each model (by default every shipped policy, :data:`runtime.model_file.SHIPPED_MODELS`; else the names or
files given, resolved as ``--model`` resolves them), the file and its sha256, the targets it accepts (its
``ffsm.target_domain``), how it acts (a residual on the ``dls-limits`` command, or the rates themselves) and the
evaluation its export recorded (``ffsm.evaluation``), with the model every other command would pick from this
folder. The model is loaded as the runtime loads it, so a file that the runtime would refuse is refused here
with the same message. ``--json``: the same, with every model's full metadata (``GET /v1/model``'s), for
machines.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ffsm.args import CommandError, naming
from ffsm.tables import text_table

if TYPE_CHECKING:
    from runtime.policy import Policy

_HEAD = ("model", "file", "sha256", "targets", "acts as", "recorded evaluation (raw, no safety filter)")


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = sub.add_parser("models", help="the shipped policies (or given files): targets, evaluation, sha256",
                            description="The shipped policies (or the names and files given): the file and its "
                                        "sha256, the targets each accepts, how it acts and the evaluation its file "
                                        "records; the model the other commands use from this folder; the path "
                                        "ranker of dls-plan --plan-ranker.")
    parser.add_argument("models", nargs="*", metavar="MODEL",
                        help="a shipped policy's name (any-target, paper-target) or an ONNX policy file (default: "
                             "every shipped policy)")
    parser.add_argument("--json", action="store_true", help="print JSON (with each model's full metadata)")
    parser.set_defaults(func=models)


def _percent(rate: float) -> str:
    return f"{100 * rate:.1f} %"


def evaluation_headline(evaluation: Any) -> str:
    """The recorded evaluation of a model file's ``ffsm.evaluation`` in one phrase: the policy's success and
    self-collision rates, on how many starts (and targets) of which seed; ``"none recorded"`` without one.

    Reads both shapes ``ffsm evaluate --json`` writes: one controller's figures at the top level
    (``--targets paper``), or per controller under ``controllers`` (``--targets random``: the policy's row)."""
    if not isinstance(evaluation, dict):
        return "none recorded"
    row = evaluation.get("controllers", {}).get("policy") if "controllers" in evaluation else evaluation
    if not isinstance(row, dict) or not isinstance(row.get("success_rate"), int | float):
        return "none recorded"
    collisions = row.get("collision_rate")
    figures = f"{_percent(row['success_rate'])} success" + (
        f", {_percent(collisions)} self-collision" if isinstance(collisions, int | float) else "")
    starts = evaluation.get("starts", "random")
    what = f"{starts} starts" + (", targets of its domain" if evaluation.get("targets") == "random" else "")
    episodes = row.get("episodes", evaluation.get("episodes"))
    seed = evaluation.get("seed")
    return (f"{figures} of {episodes if episodes is not None else '?'} ({what}"
            + (f", seed {seed}" if seed is not None else "") + ")")


def acts_as(policy: Policy) -> str:
    """How the graph makes its rates: a chooser's convex combination of its settings' commands, a residual
    actor's correction of the observation's ``dls_rates`` command (``dls-limits`` where that respects the joint
    range and the barrier, else the plain ``dls``) with the correction's bound from the recorded training
    config, or the rates themselves, up to the action limit."""
    params, config, limit = policy.observation_params, policy.training_config, policy.action_limit
    if params.candidates:
        return f"a choice among {len(params.candidates)} dls-limits settings"
    if isinstance(config, dict) and config.get("residual"):
        base = "dls-limits" if params.limits is not None else "dls"
        scale = config.get("residual_scale")
        return f"{base} + correction" + (f" ≤ {scale * limit:.3g} rad/s" if isinstance(scale, int | float) else "")
    return f"rates ≤ {limit:g} rad/s"


def describe_models(values: list[str]) -> dict[str, Any]:
    """The JSON of ``ffsm models`` for ``values`` (empty: every shipped policy): ``default``, the model file that
    a command without ``--model`` uses from this folder (:func:`runtime.resolve_model`; ``{"error": ...}`` where
    every command would stop on it), ``card``, the path of the
    shipped models' card (``None`` if it is not installed), and ``models``, each
    with its ``name`` (as given), ``model_file``, ``summary`` (the table's cells) and ``metadata``."""
    try:
        import onnxruntime  # noqa: F401
    except ModuleNotFoundError:
        raise CommandError("reading a model needs onnxruntime: install the validate or the serve extra (pip install "
                           "'ffsm[validate]')") from None
    from runtime import Policy, PolicyLoadError, resolve_model
    from runtime.model_file import CARD_NAME, SHIPPED_MODELS, packaged_file

    rows = []
    for value in values or list(SHIPPED_MODELS):
        try:
            model_file = resolve_model(value, origin="MODEL")
            policy = Policy(model_file.path)
        except PolicyLoadError as exc:
            raise CommandError(naming("MODEL", value, str(exc))) from None
        meta = policy.describe()
        summary = {"file": model_file.path.name, "sha256": model_file.sha256_prefix,
                   "targets": policy.target_domain.summary(),
                   "acts_as": acts_as(policy),
                   "evaluation": evaluation_headline(policy.evaluation),
                   "git_commit": policy.git_commit}
        rows.append({"name": value, "model_file": model_file.to_json(), "summary": summary, "metadata": meta})
    try:
        default = resolve_model().to_json()
    except PolicyLoadError as exc:  # e.g. ./models/policy.onnx is a folder: every command would refuse it too
        default = {"error": str(exc)}
    card = packaged_file(CARD_NAME)
    return {"default": default, "card": None if card is None else str(card), "models": rows,
            "path_ranker": _shipped_ranker()}


def _shipped_ranker() -> dict[str, Any] | None:
    """The shipped path ranker of ``dls-plan --plan-ranker`` (``None`` if it is not installed): its file, sha256,
    objective, commit and the fit record of its metadata (``ffsm.fit``, :data:`plant.ranker_format.KEY_FIT`),
    with the held-out coverage in words."""
    from plant.model_format import KEY_GIT_COMMIT
    from plant.ranker_format import KEY_FIT, RANKER_NAME
    from runtime.model_file import packaged_file, sha256_of
    from runtime.path_ranker import PathRanker

    path = packaged_file(RANKER_NAME)
    if path is None:
        return None
    ranker = PathRanker(path)
    try:
        fit = json.loads(ranker.metadata.get(KEY_FIT, "null"))
    except json.JSONDecodeError:
        fit = None
    coverage = fit.get("held_out_coverage") if isinstance(fit, dict) else None
    summary = f"objective {ranker.objective}"
    if isinstance(coverage, dict) and {"ranker", "random"} <= set(coverage):
        summary += (f"; on {fit.get('held_out_pairs', '?')} held-out pairs, dls-limits or one of its "
                    f"{fit.get('keep_straight')} + {fit.get('keep_detours')} best-rated proposals reaches the target in "
                    f"{_percent(coverage['ranker'])}, or one of as many random proposals in "
                    f"{_percent(coverage['random'])}")
    return {"path": str(path), "sha256": sha256_of(path), "objective": ranker.objective,
            "git_commit": ranker.metadata.get(KEY_GIT_COMMIT), "fit": fit, "summary": summary}


def models(args: argparse.Namespace) -> int:
    """Print the table (or ``--json``) of the models."""
    report = describe_models(list(args.models))
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    rows = [(m["name"], s["file"], s["sha256"], s["targets"], s["acts_as"], s["evaluation"])
            for m in report["models"] for s in [m["summary"]]]
    print(text_table(_HEAD, rows))
    from runtime import ModelFile

    default = report["default"]
    if "error" in default:
        print(f"\nwithout --model, commands here stop: {default['error']}")
    else:  # the line each command prints first
        used = ModelFile(Path(default["path"]), default["rule"], default["origin"], default["sha256"])
        print(f"\nwithout --model, commands here use: {used.describe()}")
    ranker = report["path_ranker"]
    if ranker is not None:
        print(f"the path ranker of dls-plan --plan-ranker: {ranker['path']} (sha256 {ranker['sha256'][:12]}; "
              f"{ranker['summary']})")
    if report["card"] is not None:
        print(f"their card: {report['card']}")
    return 0
