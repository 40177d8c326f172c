"""Summaries of closed-loop campaigns: the per-scenario figures, the terminal table, the JSON report.

JSON report (``--json FILE``)::

    {"format": "ffsm.validation/1", "passed": bool,
     "scenarios": [{"scenario", "controller", "stack", "plant", "runs", "successes",
                    "success_rate", "passed", "criterion", ..., "records": [{...per run...}],
                    "starts", "apf_prediction", "plan", "runtime"}]}

``starts``, ``apf_prediction``, ``plan`` (``dls-plan``'s settings) and ``runtime`` (the :class:`runtime.RuntimeConfig` of the
in-process stack) are the campaign settings ``ffsm view`` needs to replay a run (``validation.campaign.replay_settings``).

A record has ``run``, ``label``, ``start_joint_angles`` (rad), ``success``, ``outcome``
(``success`` / ``collision`` / ``stuck`` / ``timeout``), ``self_collision``,
``time_to_converge_s`` (null unless success), ``final_d_et_m``, ``final_a_et_deg``,
``min_link_distance_m``, ``base_position_change_m``, ``base_attitude_change_deg`` (start to end),
``peak_base_attitude_change_deg`` (the farthest the base turned from its start attitude on the way),
``safety_interventions`` (steps where the safety filter changed the command) and ``steps``. Where the
runtime learns the joint-angle offset (``--camera``, ``--attitude-offset``, a service with
``FFSM_ATTITUDE_OFFSET``) a record also has ``final_joint_offset_deg`` (7) and ``final_base_inertia_error`` (3),
what it had learnt at the run's end, and ``attitude_refused`` (the runtime refused the run the attitude's offset,
:attr:`runtime.RuntimeConfig.attitude_offset_limit`; the scenario counts them in ``attitude_refused_runs``); on a
dispersed base (``--dispersion mass=PCT``) the scenario then has
``learnt_base_inertia`` (:func:`learnt_inertia`: the model's error of the moments and what the runtime left of it).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ffsm.tables import markdown_table, text_table
from plant.domain import DEPTH_LABELS, success_by_depth
from plant.params import DEFAULT_PARAMS
from validation.harness import LoopConfig, LoopResult
from validation.scenarios import Scenario

REPORT_FORMAT = "ffsm.validation/1"
SCENARIO_FIELDS = ("scenario", "controller", "stack", "plant", "runs", "successes", "success_rate", "passed",
                   "criterion", "collisions", "stuck", "timeouts", "mean_time_to_converge_s",
                   "median_time_to_converge_s", "max_time_to_converge_s", "mean_base_attitude_change_deg",
                   "max_base_attitude_change_deg", "max_peak_base_attitude_change_deg", "mean_base_position_change_m", "min_link_distance_m",
                   "runs_with_interventions", "controller_us_per_step", "wall_s", "runs_per_s", "noise", "seed",
                   "dt", "max_steps", "records")
"""Keys of every scenario entry of the JSON report."""
RECORD_FIELDS = ("run", "label", "start_joint_angles", "success", "outcome", "self_collision", "time_to_converge_s",
                 "final_d_et_m", "final_a_et_deg", "min_link_distance_m", "base_position_change_m",
                 "base_attitude_change_deg", "peak_base_attitude_change_deg", "safety_interventions", "steps")
"""Keys of every per-run record."""


def _stat(values: list[float], fn: Any) -> float | None:
    return float(fn(values)) if values else None


def learnt_inertia(learnt: np.ndarray, true_diag: np.ndarray, model_diag: Any = DEFAULT_PARAMS.base_inertia_diag
                   ) -> dict[str, Any]:
    """How well the runtime learnt each run's base moments of inertia (``learnt`` ``(n, 3)``, the relative error
    of the model's ``model_diag`` it learnt; ``true_diag`` ``(n, 3)`` kg m², the dispersed plant's): the model's
    own error and what is left of it, each as the median and 90th percentile of ``|error|`` over every run and
    axis, a share (0.1 = 10 %)."""
    true_error = np.asarray(true_diag, float) / np.asarray(model_diag, float) - 1.0
    left = np.abs((1.0 + np.asarray(learnt, float)) / (1.0 + true_error) - 1.0)

    def stats(x: np.ndarray) -> dict[str, float]:
        return {"median": float(np.median(x)), "p90": float(np.percentile(x, 90))}

    return {"model_error": stats(np.abs(true_error)), "error_left": stats(left)}


def summarize(scenario: Scenario, result: LoopResult, controller: str, stack: str, plant: str, seed: int,
              config: LoopConfig) -> dict[str, Any]:
    """The scenario entry of the report (see the module docstring)."""
    recs = []
    for rec, label in zip(result.records, scenario.labels, strict=True):
        recs.append({"run": rec["run"], "label": label, **{k: v for k, v in rec.items() if k != "run"}})
    tg = scenario.targets
    if tg is not None:  # random-targets: each record names its target and the target's depth
        for i, r in enumerate(recs):
            r.update(target_position=tg.position[i].tolist(), target_direction=tg.direction[i].tolist(),
                     target_depth=float(tg.depth[i]))
    if scenario.dispersed is not None:  # a dispersed Monte Carlo: each run's draws in its record
        for i, r in enumerate(recs):
            r.update(scenario.dispersed.record(i))
    learnt = None
    if scenario.dispersed is not None and scenario.dispersed.varies_params and recs \
            and "final_base_inertia_error" in recs[0]:
        learnt = learnt_inertia(np.array([r["final_base_inertia_error"] for r in recs]),
                                scenario.dispersed.base_inertia_diag)
    n = len(recs)
    ok = [r for r in recs if r["success"]]
    times = [r["time_to_converge_s"] for r in ok]
    att = [r["base_attitude_change_deg"] for r in recs]
    rate = len(ok) / n
    passed = rate >= scenario.min_success_rate
    return {
        "scenario": scenario.name,
        "description": scenario.description,
        "controller": controller,
        "stack": stack,
        "plant": plant,
        "runs": n,
        "successes": len(ok),
        "success_rate": rate,
        "passed": bool(passed),
        "criterion": f"success rate >= {scenario.min_success_rate:g} (success: d_et < {config.success.distance:g} m "
                     f"and a_et < {np.rad2deg(config.success.angle):g} deg, links never <= {config.d_collision:g} m)",
        "min_success_rate": scenario.min_success_rate,
        "collisions": sum(r["self_collision"] for r in recs),
        "stuck": sum(r["outcome"] == "stuck" for r in recs),
        "timeouts": sum(r["outcome"] == "timeout" for r in recs),
        "mean_time_to_converge_s": _stat(times, np.mean),
        "median_time_to_converge_s": _stat(times, np.median),
        "max_time_to_converge_s": _stat(times, np.max),
        "mean_base_attitude_change_deg": _stat(att, np.mean),
        "max_base_attitude_change_deg": _stat(att, np.max),
        "max_peak_base_attitude_change_deg": _stat([r["peak_base_attitude_change_deg"] for r in recs], np.max),
        "mean_base_position_change_m": _stat([r["base_position_change_m"] for r in recs], np.mean),
        "min_link_distance_m": _stat([r["min_link_distance_m"] for r in recs], np.min),
        "runs_with_interventions": sum(r["safety_interventions"] > 0 for r in recs),
        "controller_us_per_step": result.controller_us_per_step,
        "wall_s": result.wall_s,
        "runs_per_s": n / result.wall_s if result.wall_s > 0 else None,
        "noise": scenario.noise.to_dict(),
        "noise_text": scenario.noise.describe(),
        **({} if scenario.dispersed is None else {"dispersion": scenario.dispersed.config.to_dict()}),
        **({} if learnt is None else {"learnt_base_inertia": learnt}),
        **({"attitude_refused_runs": sum(r["attitude_refused"] for r in recs)} if recs and "attitude_refused" in recs[0]
           else {}),
        "seed": seed,
        "dt": config.dt,
        "max_steps": config.max_steps,
        "records": recs,
        "by_depth": None if tg is None else success_by_depth(tg.depth, np.array([r["success"] for r in recs]),
                                                             np.array([r["self_collision"] for r in recs])),
    }


def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


TABLE_HEADER = ("scenario", "controller", "plant", "runs", "success", "coll.", "stuck", "t_conv mean [s]",
                "base turn max [deg] end / way", "min link [m]", "µs/step", "wall [s]", "pass")


def table_rows(summaries: list[dict[str, Any]]) -> list[tuple[str, ...]]:
    rows: list[tuple[str, ...]] = []
    for s in summaries:
        rows.append((
            s["scenario"], s["controller"], s["plant"], str(s["runs"]),
            f"{s['successes']} ({100 * s['success_rate']:.1f} %)", str(s["collisions"]), str(s["stuck"]),
            _fmt(s["mean_time_to_converge_s"], ".1f"),
            f'{_fmt(s["max_base_attitude_change_deg"], ".2f")} / {_fmt(s["max_peak_base_attitude_change_deg"], ".2f")}',
            _fmt(s["min_link_distance_m"], ".3f"), _fmt(s["controller_us_per_step"], ".0f"),
            _fmt(s["wall_s"], ".1f"), "yes" if s["passed"] else "NO",
        ))
    return rows


def format_table(summaries: list[dict[str, Any]]) -> str:
    """A plain-text table of the scenario summaries."""
    return text_table(TABLE_HEADER, table_rows(summaries), right_from=3)


COMPARISON_HEADER = ("scenario", "controller", "runs", "success rate", "collisions", "stuck / timeout",
                     "mean t_conv [s]", "base attitude change mean / max [deg]", "min link distance [m]",
                     "controller µs per run-step")


def format_comparison(summaries: list[dict[str, Any]]) -> str:
    """The side-by-side Markdown table of policy vs baselines (the README's)."""
    rows = []
    for s in summaries:
        att = f"{_fmt(s['mean_base_attitude_change_deg'], '.2f')} / {_fmt(s['max_base_attitude_change_deg'], '.2f')}"
        rows.append((
            s["scenario"] + ("" if s["noise_text"] == "none" else f" ({s['noise_text']})"), f"`{s['controller']}`",
            str(s["runs"]), f"{100 * s['success_rate']:.1f} %", str(s["collisions"]), f"{s['stuck']} / {s['timeouts']}",
            _fmt(s["mean_time_to_converge_s"], ".1f"), att, _fmt(s["min_link_distance_m"], ".3f"),
            _fmt(s["controller_us_per_step"], ".0f")))
    return markdown_table(COMPARISON_HEADER, rows)


def format_depth_table(summaries: list[dict[str, Any]], markdown: bool = False) -> str:
    """Success rate (collisions) per target depth, one row per summary that has ``by_depth``
    (``random-targets``); ``""`` if none has."""
    rows = [s for s in summaries if s.get("by_depth")]
    if not rows:
        return ""
    head = ("scenario", "controller", "runs", *(f"depth {label}" for label in DEPTH_LABELS))
    body = []
    for s in rows:
        cells = [f"{100 * b['success_rate']:.1f} % of {b['episodes']} ({100 * b['collision_rate']:.1f} % coll.)"
                 if b["episodes"] else "-" for b in s["by_depth"]]
        body.append((s["scenario"], s["controller"], str(s["runs"]), *cells))
    return markdown_table(head, body) if markdown else text_table(head, body)


def format_runs(summary: dict[str, Any], limit: int = 10) -> str:
    """Per-run lines of a small scenario (the paper's four starts)."""
    lines = []
    for r in summary["records"][:limit]:
        t = "-" if r["time_to_converge_s"] is None else f"{r['time_to_converge_s']:.2f} s"
        lines.append(f"  {r['label']:<14} {r['outcome']:<9} t={t:<9} d_et={r['final_d_et_m']:.4f} m "
                     f"a_et={r['final_a_et_deg']:.3f} deg  min link {r['min_link_distance_m']:.3f} m  "
                     f"base {r['base_position_change_m']:.4f} m / {r['base_attitude_change_deg']:.2f} deg "
                     f"(on the way {r['peak_base_attitude_change_deg']:.2f} deg)  "
                     f"filter {r['safety_interventions']}")
    return "\n".join(lines)


def write_json(path: str | Path, summaries: list[dict[str, Any]], extra: dict[str, Any] | None = None) -> Path:
    """Write the JSON report; returns its path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"format": REPORT_FORMAT, "passed": all(s["passed"] for s in summaries), "scenarios": summaries,
           **(extra or {})}
    path.write_text(json.dumps(doc, indent=1))
    return path
