"""``ffsm validate`` and ``ffsm demo`` (heavy imports inside the handlers)."""

from __future__ import annotations

import argparse
import math
import os
import sys
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ffsm.args import (
    MODEL_HELP,
    CommandError,
    finite_float,
    http_url,
    naming,
    non_negative_float,
    non_negative_int,
    positive_float,
    positive_float_or_inf,
    positive_int,
    probability,
    readable_file,
    time_window,
    turn_deg,
    writable_file,
    writable_folder,
)

if TYPE_CHECKING:
    from validation.campaign import CampaignOptions
    from validation.dispersion import Dispersion
    from validation.noise import NoiseConfig

DEMO_OUT = Path("runs/demo")


def _stack(value: str) -> str:
    """``--stack``: ``runtime`` is the only in-process stack; ``auto`` (the old default) means it."""
    if value in ("runtime", "auto"):
        return "runtime"
    if value == "standalone":
        raise argparse.ArgumentTypeError("the standalone stack was removed: validation always drives the runtime's "
                                         "controller (leave --stack out, or pass --stack runtime)")
    raise argparse.ArgumentTypeError(f"expected 'runtime', got {value!r}")


def _noise(args: argparse.Namespace) -> NoiseConfig | None:
    from validation.noise import NoiseConfig

    given = {k: getattr(args, k) for k in ("uniform_deg", "gaussian_deg", "bias_deg", "dropout_prob", "outlier_prob",
                                           "outlier_deg") if getattr(args, k) is not None}
    if args.bias_joint is not None:
        if not given.get("bias_deg"):
            raise CommandError(f"--bias-joint: puts the bias of --bias-deg on one joint; give --bias-deg D (D != 0) "
                               f"with it, got --bias-joint {args.bias_joint} and --bias-deg {args.bias_deg}")
        given["bias_joint"] = args.bias_joint
    if not given:
        return None
    return NoiseConfig(**given)


def _camera(args: argparse.Namespace) -> Any:
    """``--camera`` and its noise: a :class:`validation.scenarios.CameraOptions`, or ``None``."""
    from validation.scenarios import CameraOptions

    options = {"position_std": None if args.camera_noise_mm is None else args.camera_noise_mm / 1000.0,
               "direction_std_deg": args.camera_noise_deg, "range": args.camera_range}
    given = {k: v for k, v in options.items() if v is not None}
    if not args.camera:
        if given:
            raise CommandError(f"--camera-noise-mm, --camera-noise-deg, --camera-range: need --camera, got "
                               f"{', '.join(given)} without it")
        return None
    return CameraOptions(**given)


def _attitude(args: argparse.Namespace) -> Any:
    """``--attitude-noise-arcsec`` and ``--attitude-outage``: a :class:`validation.scenarios.AttitudeOptions`,
    or ``None`` (an exact attitude every step)."""
    from validation.scenarios import AttitudeOptions

    outages = tuple(args.attitude_outage or ())
    if not args.attitude_noise_arcsec and not outages:
        return None
    return AttitudeOptions(noise_arcsec=args.attitude_noise_arcsec, outages=outages)


def add_plan_arguments(p: argparse.ArgumentParser) -> None:
    """``--plan-seeds``, ``--plan-via-seeds``, ``--plan-via-spread``, ``--plan-ranker``, ``--plan-proposals``,
    ``--plan-objective``, ``--plan-max-base-turn`` and ``--plan-rng-seed``: the settings of ``dls-plan``
    (``ffsm validate``, ``ffsm evaluate``)."""
    from runtime.planner import PLAN_OBJECTIVES, PlanConfig

    p.add_argument("--plan-seeds", type=non_negative_int, default=PlanConfig.seeds,
                   help="plans dls-plan makes per run, each from its own random seed configuration (>= 0; 0: "
                        "dls-limits; its planning time grows with them; default %(default)s)")
    p.add_argument("--plan-via-seeds", type=non_negative_int, default=PlanConfig.via_seeds,
                   help="plans dls-plan makes per run besides those whose path goes through a random via point "
                        "near the start first (a detour turns the base otherwise: targets near the edge of the "
                        "reach that a straight path's turn takes out of it; >= 0; default %(default)s)")
    p.add_argument("--plan-via-spread", type=positive_float, default=PlanConfig.via_spread, metavar="RAD",
                   help="how far a via point moves each joint from the start, at most (rad, > 0; default %(default)s)")
    p.add_argument("--plan-objective", default=PlanConfig.objective, choices=PLAN_OBJECTIVES,
                   help="which plan dls-plan follows among those that reach the target on the plant model: time, "
                        "the soonest; base-turn, the one that has turned the base least there (default %(default)s)")
    p.add_argument("--plan-ranker", nargs="?", const="shipped", default=None, metavar="ONNX",
                   help="a path ranker (ffsm fit-ranker; without a value the shipped models/path_ranker.onnx): "
                        "dls-plan draws "
                        "--plan-proposals times as many random path proposals and plans and rolls out only those the "
                        "ranker rates best: likeliest to reach the target, or for a ranker fitted with --objective time the "
                        "soonest (default: none, every proposal random)")
    p.add_argument("--plan-proposals", type=positive_int, default=PlanConfig.proposals,
                   help="with --plan-ranker: proposals ranked per kept one (>= 1; default %(default)s)")
    p.add_argument("--plan-max-base-turn", type=turn_deg, default=None, metavar="DEG",
                   help="dls-plan chooses by its objective among the plans that reach the target with the base "
                        "never turned more than DEG degrees from its start attitude on the way; where none does, the "
                        "one of those reaching it that turns it least (default: no bound)")
    p.add_argument("--plan-rng-seed", type=non_negative_int, default=PlanConfig.seed, metavar="S",
                   help="seed of dls-plan's random path proposals: each run draws its own from S, its start and its "
                        "target, so another S measures how much a campaign's figures owe to the draws (>= 0; "
                        "default %(default)s)")


def plan_config(args: argparse.Namespace) -> Any:
    """The :class:`validation.baselines.PlanConfig` of :func:`add_plan_arguments`' options."""
    from runtime.planner import PlanConfig

    bound = None if args.plan_max_base_turn is None else math.radians(args.plan_max_base_turn)
    ranker = args.plan_ranker
    if ranker is not None:
        from runtime.path_ranker import PathRanker, RankerLoadError, shipped_ranker

        try:
            ranker = str(shipped_ranker()) if ranker == "shipped" else ranker
            PathRanker(ranker)
        except RankerLoadError as e:
            raise CommandError(f"--plan-ranker: {e}") from None
    config = PlanConfig(seeds=args.plan_seeds, via_seeds=args.plan_via_seeds, via_spread=args.plan_via_spread,
                        objective=args.plan_objective, max_base_turn=bound, ranker=ranker,
                        proposals=args.plan_proposals, seed=args.plan_rng_seed)
    if getattr(args, "url", None) is not None and config != PlanConfig():
        raise CommandError("--plan-*: set the in-process dls-plan; over --url the service's own planner flies "
                           "(its FFSM_PLAN_* settings, GET /v1/model's planner)")
    return config


def _runtime(args: argparse.Namespace) -> Any:
    """The in-process runtime's settings of ``--uncertainty-kappa``, ``--noise-adapt-steps``, ``--no-caution``,
    ``--attitude-offset``, ``--attitude-inertia-std``, ``--attitude-offset-limit``."""
    from runtime import RuntimeConfig

    changes: dict[str, Any] = {}
    if args.uncertainty_kappa is not None:
        changes["uncertainty_kappa"] = args.uncertainty_kappa
    if args.noise_adapt_steps is not None:
        changes["noise_adapt_steps"] = args.noise_adapt_steps
    if args.attitude_offset:
        changes["attitude_offset"] = True
    if args.attitude_inertia_std is not None:
        if not args.attitude_offset:
            raise CommandError("--attitude-inertia-std: the base's moments are learnt with the offset from the "
                               "attitude; add --attitude-offset")
        if not args.attitude_inertia_std < 1:
            raise CommandError(f"--attitude-inertia-std: expected a relative error in [0, 1), got "
                               f"{args.attitude_inertia_std}")
        changes["attitude_inertia_prior_std"] = args.attitude_inertia_std
    if args.attitude_offset_limit is not None:
        if not args.attitude_offset:
            raise CommandError("--attitude-offset-limit: limits the offset learnt from the attitude; add "
                               "--attitude-offset")
        changes["attitude_offset_limit"] = math.radians(args.attitude_offset_limit)
    if args.no_caution:  # neither slow nor stop on an uncertain estimate, no uncertainty margin
        changes |= {"uncertainty_kappa": 0.0, "caution_std_full": 1e9, "caution_std_stop": 2e9,
                    "distrust_rejections": 2**31}
    if changes and args.url is not None:
        raise CommandError("--uncertainty-kappa, --noise-adapt-steps, --no-caution, --attitude-offset, "
                           "--attitude-inertia-std, --attitude-offset-limit: set the in-process runtime; "
                           "over --url the service's own settings apply")
    return RuntimeConfig(**changes)


def _print_results(summaries: list[dict[str, Any]], traces: list[list[dict[str, Any]]], plots: Path | None,
                   json_path: Path | None,
                   show_runs: bool = True, markdown: Path | None = None) -> None:
    from validation.plots import write_plots
    from validation.report import format_comparison, format_depth_table, format_runs, format_table, write_json

    print(format_table(summaries))
    for s in summaries:
        if s.get("attitude_refused_runs"):
            print(f"{s['scenario']} / {s['controller']}: the attitude's offset refused in {s['attitude_refused_runs']} of "
                  f"{s['runs']} runs (it passed the runtime's limit: the model of the base does not describe these "
                  "runs; they flew on their joint measurements)")
    if depth := format_depth_table(summaries):
        print(f"\nsuccess by the target's depth (the wrist point's share of the arm's reach):\n{depth}")
    if show_runs:
        for s in summaries:
            if s["runs"] <= 10:
                print(f"\n{s['scenario']} / {s['controller']} ({s['plant']} plant, {s['stack']} stack):")
                print(format_runs(s))
    if json_path is not None:
        print(f"\nJSON report: {write_json(json_path, summaries)}")
    if markdown is not None:
        markdown.parent.mkdir(parents=True, exist_ok=True)
        depth_md = format_depth_table(summaries, markdown=True)
        markdown.write_text(format_comparison(summaries) + "\n" + (f"\n{depth_md}\n" if depth_md else ""))
        print(f"Markdown table: {markdown}")
    if plots is not None:
        n = 0
        for s, tr in zip(summaries, traces, strict=True):
            n += len(write_plots(s, tr, plots))
        print(f"plots: {n} PNG files in {plots}")


def _validate(args: argparse.Namespace) -> int:
    from validation.campaign import CampaignOptions
    from validation.harness import LoopConfig
    from validation.scenarios import ALL_SCENARIOS

    if args.fmu is not None:
        _check_fmu(args.fmu, args.plant)
    scenarios = tuple(args.scenario or ["paper"])
    if "all" in scenarios:
        scenarios = ALL_SCENARIOS
    model = _model(args, "validate")
    opts = CampaignOptions(
        scenarios=scenarios, controllers=tuple(args.controller or ["policy"]), model=model,
        plant=args.plant, fmu=None if args.fmu is None else Path(args.fmu), url=args.url,
        token=args.token if args.token is not None else os.environ.get("FFSM_API_TOKEN") or None,
        runs=args.runs, seed=args.seed, noise=_noise(args), min_success_rate=args.min_success_rate,
        camera=_camera(args), runtime=_runtime(args), attitude=_attitude(args),
        loop=LoopConfig(max_steps=args.max_steps), apf_prediction=args.apf_prediction,
        plan=plan_config(args),
        dispersion=_dispersion(args, scenarios, model), starts=args.starts,
        **{name: getattr(args, name) for name in ("http_sessions", "http_concurrency") if getattr(args, name) is not None},
    )
    for name in ("http_sessions", "http_concurrency"):
        if getattr(args, name) is not None and args.url is None:
            flag = "--" + name.replace("_", "-")
            raise CommandError(f"{flag}: applies to campaigns over --url only, got {flag} {getattr(args, name)} "
                               "without --url")
    if args.starts != "random" and "random" not in scenarios and "random-targets" not in scenarios:
        raise CommandError(f"--starts: applies to --scenario random and random-targets only, got --starts "
                           f"{args.starts} without them")
    summaries, traces = _run(opts, args.model, getattr(args, "ray", None), getattr(args, "shard_runs", None))
    _print_results(summaries, traces, None if args.plots is None else Path(args.plots),
                   None if args.json is None else Path(args.json),
                   markdown=None if args.markdown is None else Path(args.markdown))
    failed = [f"{s['scenario']}/{s['controller']}" for s in summaries if not s["passed"]]
    if failed:
        print(f"\nFAILED: {', '.join(failed)} (criterion not met)", file=sys.stderr)
        return 1
    return 0


def _check_fmu(path: str, plant: str) -> None:
    """``--fmu``: only with ``--plant fmu``, and an FMU of this plant (a zip with its model description)."""
    import xml.etree.ElementTree as ET
    import zipfile

    from plant.fmu import MODEL_NAME

    if plant != "fmu":
        raise CommandError(f"--fmu: is used with --plant fmu only, got --plant {plant}")
    expected = f"--fmu: expected an FMU of ffsm fmu build (model {MODEL_NAME}), {path!r}"
    try:
        with zipfile.ZipFile(path) as z:
            root = ET.fromstring(z.read("modelDescription.xml"))
    except zipfile.BadZipFile:
        raise CommandError(f"{expected} is not a zip archive") from None
    except KeyError:
        raise CommandError(f"{expected} has no modelDescription.xml") from None
    except ET.ParseError as exc:
        raise CommandError(f"{expected} has a corrupt modelDescription.xml ({exc})") from None
    if root.get("modelName") != MODEL_NAME:
        raise CommandError(f"{expected} is the model {root.get('modelName')!r}")


def _check_service(url: str) -> None:
    """``--url``: a service must answer ``GET /readyz`` with 200 before the campaign starts."""
    import httpx

    ready = url.rstrip("/") + "/readyz"
    try:
        r = httpx.get(ready, timeout=10.0)
    except httpx.TransportError as exc:
        raise CommandError(f"--url: expected a running ffsm service (ffsm serve), nothing answers at {url} "
                           f"({type(exc).__name__}: {exc})") from None
    if r.status_code != 200:
        raise CommandError(f"--url: expected a ready ffsm service, GET {ready} answered HTTP {r.status_code}: "
                           f"{r.text[:200]}")


def _dispersion(args: argparse.Namespace, scenarios: tuple[str, ...], model: Path | None) -> Dispersion | None:
    """``--dispersion``: montecarlo only; ``target=domain`` is the policy's target domain."""
    from validation.dispersion import parse_dispersion

    if not getattr(args, "dispersion", None):
        return None
    if "montecarlo" not in scenarios:
        raise CommandError(f"--dispersion: applies to --scenario montecarlo, got --scenario {' '.join(scenarios)}")
    d = parse_dispersion(args.dispersion)
    if d.target_domain is not None:
        if model is None:
            raise CommandError("--dispersion target=domain: draws inside the policy's target domain, which needs "
                               "--controller policy in process; give target=M,DEG for the baselines or --url")
        from runtime import Policy, PolicyLoadError

        try:
            d = replace(d, target_domain=Policy(model).target_domain.to_json())
        except PolicyLoadError as exc:
            raise CommandError(naming("--model", args.model, str(exc))) from None
    return d


def _run(opts: CampaignOptions, model_flag: str | None, ray_address: str | None = None,
         shard_runs: int | None = None) -> tuple[list[dict[str, Any]], list[list[dict[str, Any]]]]:
    """:func:`validation.campaign.run_campaign`; with ``--url`` the service is checked first, and
    the service failing or answering an error mid-run is one line (:class:`CommandError`). With
    ``ray_address`` (``""``: a local Ray) the campaign runs as Ray shards (:mod:`validation.distributed`)."""
    from runtime import PolicyLoadError, TargetOutsideDomain
    from validation.campaign import run_campaign

    if ray_address is not None:
        from validation.distributed import ShardLost, run_campaign_ray

        try:
            return run_campaign_ray(opts, ray_address or None, shard_runs)
        except PolicyLoadError as exc:
            raise CommandError(naming("--model", model_flag, str(exc))) from None
        except ShardLost as exc:
            raise CommandError(f"--ray: {exc}") from None
    if opts.url is None:
        try:
            return run_campaign(opts)
        except PolicyLoadError as exc:
            raise CommandError(naming("--model", model_flag, str(exc))) from None
        except TargetOutsideDomain as exc:
            raise CommandError(f"--scenario {'/'.join(opts.scenarios)}: the policy refuses its targets ({exc})") \
                from None
    import httpx

    from validation.http_client import ServiceError

    _check_service(opts.url)
    try:
        return run_campaign(opts)
    except httpx.TransportError as exc:
        raise CommandError(f"--url: the service at {opts.url} stopped answering ({type(exc).__name__}: {exc})") \
            from None
    except ServiceError as exc:
        raise CommandError(f"--url: {exc}") from None


def _demo(args: argparse.Namespace) -> int:
    from validation.campaign import CampaignOptions

    out = Path(args.out)
    model = _model(args, "demo")
    print(f"  closed-loop validation of the policy on the NumPy plant: the paper's starts (noise-free) and a "
          f"{args.runs}-run Monte Carlo (±5° joint-angle error)\n")
    s1, t1 = _run(CampaignOptions(scenarios=("paper",), controllers=("policy",), model=model), args.model)
    s2, t2 = _run(CampaignOptions(scenarios=("montecarlo",), controllers=("policy",), model=model,
                                  runs=args.runs), args.model)
    summaries, traces = s1 + s2, t1 + t2
    _print_results(summaries, traces, out / "plots", out / "validation.json")
    print(f"\nplots are in {(out / 'plots').resolve()}")
    print(f"3-D view of the paper's runs: {_view_pages(s1[0], t1[0], out / 'view').resolve()}")
    return 0 if all(s["passed"] for s in summaries) else 1


def _view_pages(summary: dict[str, Any], traces: list[dict[str, Any]], folder: Path) -> Path:
    """The 3-D pages of the traced runs of ``summary`` (:func:`validation.view.write_pages`); their index."""
    from validation.view import write_pages

    _need_plotly()
    return write_pages(summary, traces, folder)


def _need_plotly() -> None:
    try:
        import plotly  # noqa: F401
    except ModuleNotFoundError:
        raise CommandError("the 3-D view needs plotly: install the validate extra (pip install 'ffsm[validate]')") \
            from None


def _view(args: argparse.Namespace) -> int:
    from runtime import PolicyLoadError
    from validation.view import ViewError, find_run, load_report, replay, replay_in_mujoco, write_page

    try:
        report = load_report(args.report)
        summary, index = find_run(report, args.run, args.controller)
    except ViewError as exc:
        raise CommandError(str(exc)) from None
    if args.mujoco:
        _need_viewer()
    else:
        _need_plotly()
    model = _model(argparse.Namespace(model=args.model, controller=[summary["controller"]]), "view")
    print(f"replaying {summary['scenario']} / {summary['controller']} run {args.run!r} "
          f"({summary['runs']} runs, seed {summary['seed']}) ...", flush=True)
    try:
        history = replay(summary, index, model)
    except PolicyLoadError as exc:
        raise CommandError(naming("--model", args.model, str(exc))) from None
    except ViewError as exc:
        raise CommandError(str(exc)) from None
    if args.mujoco:
        try:
            replay_in_mujoco(history, args.speed)
        except RuntimeError as exc:  # the viewer could not open a window
            raise CommandError(f"--mujoco: MuJoCo's viewer failed to start ({exc})") from None
        return 0
    print(f"wrote {write_page(history, args.out, args.stride)} ({history.steps} steps)")
    return 0


def _need_viewer() -> None:
    """``--mujoco``: the mujoco package and a display for its viewer."""
    import os

    try:
        import mujoco  # noqa: F401
    except ModuleNotFoundError:
        raise CommandError("--mujoco: needs MuJoCo: install the mujoco extra (pip install 'ffsm[mujoco]')") from None
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise CommandError("--mujoco: MuJoCo's viewer needs a display and none is set (DISPLAY, WAYLAND_DISPLAY); "
                           "leave --mujoco out to write the HTML page instead")


def _model(args: argparse.Namespace, command: str) -> Path | None:
    """The policy file by :func:`runtime.resolve_model` (``--model``, ``FFSM_MODEL_PATH``, ``./models/policy.onnx``,
    the shipped model), announced on the first line; not resolved when no in-process policy runs."""
    from runtime import resolve_model

    if getattr(args, "url", None) is not None or "policy" not in (getattr(args, "controller", None) or ["policy"]):
        return None  # unused: baselines only, or the service's own model over HTTP
    model = resolve_model(args.model)
    print(f"ffsm {command}: {model.describe()}", flush=True)
    return model.path


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default=None, help=MODEL_HELP)


def register(sub: argparse._SubParsersAction) -> None:
    from plant.params import JOINT_NUMBERS
    from plant.starts import START_SETS
    from validation.pipeline import CONTROLLERS
    from validation.plants import PLANTS
    from validation.scenarios import SCENARIOS

    p = sub.add_parser("validate", help="closed-loop validation of a policy or a baseline against the plant",
                       description="Drive a controller against the plant in closed loop on the paper's scenarios; "
                                   "exit status 1 when a scenario's criterion fails.")
    p.add_argument("--scenario", action="append", choices=[*SCENARIOS, "all"],
                   help="scenario (repeatable; default paper; all: paper, montecarlo and random)")
    p.add_argument("--controller", action="append", choices=CONTROLLERS,
                   help="controller (repeatable; default policy)")
    _add_common(p)
    p.add_argument("--plant", default="numpy", choices=PLANTS, help="plant (default %(default)s)")
    p.add_argument("--fmu", type=readable_file, help="FMU file for --plant fmu (default: build one into a temporary folder)")
    p.add_argument("--url", type=http_url, help="base URL of a running ffsm service: drive its sessions API over HTTP")
    p.add_argument("--token", default=None,
                   help="bearer token of the --url service (default: the FFSM_API_TOKEN environment variable, "
                        "which keeps it out of the process list)")
    p.add_argument("--http-sessions", type=positive_int, default=None,
                   help="with --url: the most sessions the campaign holds on the service at once, >= 1; more runs "
                        "fly in consecutive shards of at most this many (default 128, below the service's "
                        "per-client bound FFSM_MAX_SESSIONS_PER_CLIENT, 256 by default)")
    p.add_argument("--http-concurrency", type=positive_int, default=None,
                   help="with --url: requests in flight at once (the runs' session creations, then their steps), "
                        ">= 1 (default 4; a 503 is sent again after its Retry-After)")
    p.add_argument("--stack", default="runtime", type=_stack, metavar="runtime",
                   help="in-process controller stack: runtime (the runtime's estimator, policy and safety filter) "
                        "is the only one; kept so that scripts passing it keep working")
    p.add_argument("--runs", type=positive_int,
                   help="runs per scenario, >= 1 (default: paper 4, its most; montecarlo 1000, random 200, "
                        "random-targets 500)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="seed of random starts and measurement errors")
    p.add_argument("--max-steps", type=positive_int, default=8000,
                   help="steps before a run times out (>= 1; default %(default)s)")
    p.add_argument("--noise-deg", dest="uniform_deg", type=non_negative_float,
                   help="uniform joint-angle error ±deg every step, >= 0 (montecarlo default 5)")
    p.add_argument("--gaussian-deg", dest="gaussian_deg", type=non_negative_float,
                   help="Gaussian joint-angle error σ, deg (>= 0)")
    p.add_argument("--bias-deg", dest="bias_deg", type=finite_float, help="constant joint-angle bias, deg")
    p.add_argument("--bias-joint", dest="bias_joint", type=int, choices=JOINT_NUMBERS, metavar="J",
                   help="the bias of --bias-deg on joint J alone, the paper's numbering 2..8 (2: the shoulder; "
                        "default: every joint)")
    p.add_argument("--dropout", dest="dropout_prob", type=probability,
                   help="probability a measurement is missing, in [0, 1]")
    p.add_argument("--outlier-prob", dest="outlier_prob", type=probability,
                   help="probability of an outlier per joint, in [0, 1]")
    p.add_argument("--outlier-deg", dest="outlier_deg", type=non_negative_float,
                   help="outlier size, deg (>= 0; default 30)")
    p.add_argument("--attitude-noise-arcsec", type=non_negative_float, default=0.0, metavar="A",
                   help="white noise of each measured base attitude, arcsec per body axis (a star tracker's), on top "
                        "of the scenario's joint-angle errors (default 0: exact)")
    p.add_argument("--attitude-outage", action="append", type=time_window, metavar="START:DURATION",
                   help="no base attitude is measured from START for DURATION seconds (both > 0; a star tracker "
                        "blinded by the Sun): the runtime predicts it from its model of the base; repeatable")
    p.add_argument("--camera", action="store_true",
                   help="a hand camera measures the target relative to the end-effector every step (on top of the "
                        "joint-angle errors); the runtime corrects its joint-angle offset with it")
    p.add_argument("--camera-noise-mm", type=non_negative_float, help="camera position noise, mm per axis (>= 0; default 5)")
    p.add_argument("--camera-noise-deg", type=non_negative_float,
                   help="camera direction noise, deg per axis (>= 0; default 0.2)")
    p.add_argument("--camera-range", type=positive_float,
                   help="the camera sees the target within this distance of the tip, m (> 0; default always)")
    p.add_argument("--attitude-offset", action="store_true",
                   help="the runtime learns the joint-angle offset (encoder bias) from the base's measured attitude "
                        "too (momentum conservation; no camera needed), and the base's principal moments of inertia "
                        "with it")
    p.add_argument("--attitude-inertia-std", type=non_negative_float, metavar="S",
                   help="with --attitude-offset: the prior standard deviation of the base's principal moments' "
                        "relative error learnt with the offset (default 0.2; 0: the model's moments taken as exact)")
    p.add_argument("--attitude-offset-limit", type=positive_float_or_inf, metavar="DEG",
                   help="with --attitude-offset: a run whose offset learnt from the attitude passes DEG on any joint "
                        "learns no more from it, its offset set back to zero (> 0, or inf: never; default 2)")
    p.add_argument("--uncertainty-kappa", type=non_negative_float,
                   help="κ of the safety filter's uncertainty margin (>= 0; 0: off; default 3)")
    p.add_argument("--noise-adapt-steps", type=non_negative_int,
                   help="the estimator's measurement noise follows the innovations over about this many steps "
                        "(>= 0; 0: fixed; default 50)")
    p.add_argument("--no-caution", action="store_true",
                   help="the safety filter neither widens its margins nor slows or stops on an uncertain estimate")
    p.add_argument("--min-success-rate", type=probability,
                   help="criterion for every scenario, in [0, 1] (default: paper and montecarlo 1.0, random 0.9, "
                        "random-targets 0.97)")
    p.add_argument("--apf-prediction", default="linear", choices=["linear", "exact"],
                   help="how apf-greedy scores its 3^7 candidates (default %(default)s)")
    add_plan_arguments(p)
    p.add_argument("--starts", default="random", choices=START_SETS,
                   help="start set of --scenario random and random-targets (plant.starts: near-collision, beyond ±π/2, far from the "
                        "target, mixed; default %(default)s)")
    p.add_argument("--json", type=writable_file, help="write the JSON report here")
    p.add_argument("--plots", type=writable_folder, help="write PNG plots into this folder")
    p.add_argument("--markdown", type=writable_file, help="write the side-by-side Markdown table (the README's) here")
    p.add_argument("--ray", nargs="?", const="", metavar="ADDRESS",
                   help="run the runs as shards of Ray tasks (pip install ffsm[ray]): on the cluster at ADDRESS, "
                        "or on a Ray started on this machine when ADDRESS is left out; the same records")
    p.add_argument("--shard-runs", type=positive_int,
                   help="with --ray: most runs per shard (>= 1; default 1000, fewer to give every CPU a shard)")
    p.add_argument("--dispersion", action="append", metavar="SPEC",
                   help="montecarlo: disperse per run, repeatable: start=DEG (every joint ±DEG around the start), "
                        "target=M,DEG (point within M m, direction within DEG) or target=domain (inside the "
                        "policy's target domain), mass=PCT (base mass and inertia ±PCT %%), drawn from --seed")
    p.set_defaults(func=_validate)

    d = sub.add_parser("demo", help="the paper scenario and a Monte Carlo with the shipped policy")
    _add_common(d)
    d.add_argument("--runs", type=positive_int, default=100, help="Monte Carlo runs (>= 1; default %(default)s)")
    d.add_argument("--out", type=writable_folder, default=str(DEMO_OUT), help="folder for the JSON report and plots (default %(default)s)")
    d.set_defaults(func=_demo)

    v = sub.add_parser("view", help="a run of a validation report in 3-D: one self-contained HTML page, or MuJoCo's "
                                    "viewer (--mujoco)",
                       description="Replay one run of a report of ffsm validate --json (from its scenario, seed and "
                                   "settings, checked against the report's record) and draw it: the robot in 3-D "
                                   "with a time slider and d_et, a_et, d_min over time.")
    v.add_argument("report", type=readable_file, help="the JSON report (ffsm validate --json, ffsm demo)")
    v.add_argument("--run", required=True, help="the run's label in the report (table3-test1, mc17, rand3, ...)")
    v.add_argument("--controller", help="the controller whose run it is, where the report has several")
    _add_common(v)
    v.add_argument("--out", type=writable_file, default="run.html", help="the HTML page (default %(default)s)")
    v.add_argument("--stride", type=positive_int, default=1,
                   help="one frame every this many steps (>= 1; default %(default)s: every step)")
    v.add_argument("--mujoco", action="store_true", help="replay in MuJoCo's viewer instead (needs a display and "
                   "the mujoco extra)")
    v.add_argument("--speed", type=positive_float, default=1.0,
                   help="--mujoco: playback speed, times real time (> 0; default %(default)s)")
    v.set_defaults(func=_view)
