"""3-D views of one closed-loop run: ``ffsm view REPORT.json --run NAME`` and the pages of ``ffsm demo``.

The page (:func:`write_page`) is one self-contained HTML file (plotly's JavaScript embedded, no
URL fetched at view time): on the left the robot in I, the base as its 1 m box, links 1..8 as tubes
of their 0.05 m radius, the target point with its direction arrow, the end-effector's pointing arrow
and the tip's path; on the right d_et, a_et and d_min over time with the current time marked; a time
slider and play / pause buttons. Where the self-collision barrier is active (the closest pair of
Eq. (20) nearer than the runtime's ``d_active``, 0.3 m) the two links of that pair are drawn in red
with the segment between their closest points. Every control step is one frame (``stride`` keeps
every k-th).

**Replayed, not stored.** ``ffsm view`` replays the run from what the report already holds (scenario,
controller, plant, number of runs, seed, measurement error, dt, max_steps) with the same policy,
and refuses the result unless the replayed run's record equals the report's record field by field.
The report is not made to carry per-step data: the trace of a run is about 350 bytes of JSON per step
(measured: 175 kB for a 505-step Monte Carlo run), so the 1000-run Monte Carlo report would grow from
0.66 MB to about 175 MB for a view of one of its runs. A replay costs one campaign (measured here, the
whole command: 13 s for a paper run, 23 s for ``mc0`` and 38 s for ``mc999`` of the 1000-run Monte Carlo,
which traces every run up to the one asked for) and needs the policy the report was made with
(``--model``, else the usual order of :func:`runtime.resolve_model`). ``ffsm demo`` has the traces in
hand and draws them without a replay.

Link positions come from the plant's kinematics (:func:`plant.kinematics.arm_pose_B`), closest pairs
from :func:`plant.collision.pair_distances`; nothing here is a second forward kinematics.
"""

from __future__ import annotations

import html
import json
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from plant.collision import min_link_distance, pair_distances
from plant.kinematics import arm_pose_B, rotate_points
from plant.params import DEFAULT_PARAMS, LINK_PAIRS, N_JOINTS, N_LINKS, SAFE_DISTANCE
from plant.potential import DEFAULT_SUCCESS
from validation.harness import LoopConfig
from validation.report import REPORT_FORMAT

TUBE_SIDES = 12
"""Sides of the polygon that draws a link's tube."""
ROUND = 3
"""Decimals kept of the coordinates written into the page (1 mm)."""
REPLAYED_FIELDS = ("start_joint_angles", "success", "outcome", "self_collision", "time_to_converge_s",
                   "final_d_et_m", "final_a_et_deg", "min_link_distance_m", "base_position_change_m",
                   "base_attitude_change_deg", "safety_interventions", "steps")
"""Fields of a report's record that a replay must reproduce exactly."""


class ViewError(ValueError):
    """A report, a run name or a replay that cannot give a view; the message says what and why."""


def rpy_deg_to_rotation(rpy_deg: np.ndarray) -> np.ndarray:
    """``R_I_B`` ``(..., 3, 3)`` of roll, pitch, yaw in degrees (``R = Rz Ry Rx``), the inverse of
    :func:`validation.harness.quat_to_rpy_deg` (the traces store the base attitude that way)."""
    r, p, y = (np.deg2rad(np.asarray(rpy_deg, dtype=float)[..., i]) for i in range(3))
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.stack((
        np.stack((cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr), -1),
        np.stack((sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr), -1),
        np.stack((-sp, cp * sr, cp * cr), -1),
    ), -2)


@dataclass(frozen=True)
class RunHistory:
    """The time history of one run, step by step (``T`` steps including the start)."""

    label: str
    scenario: str
    controller: str
    outcome: str
    dt: float
    """Control step, s."""
    time: np.ndarray
    """``(T,)`` s."""
    joint_angles: np.ndarray
    """Joints 2..8, ``(T, 7)`` rad."""
    base_position: np.ndarray
    """Base CoM in I, ``(T, 3)`` m."""
    R_I_B: np.ndarray
    """Base attitude, ``(T, 3, 3)``."""
    d_et: np.ndarray
    """``(T,)`` m."""
    a_et: np.ndarray
    """``(T,)`` rad."""
    d_min: np.ndarray
    """``(T,)`` m."""
    target_position: np.ndarray
    """``(3,)`` m, in I."""
    target_direction: np.ndarray
    """``(3,)`` unit, in I."""

    @classmethod
    def from_trace(cls, trace: dict[str, np.ndarray], summary: dict[str, Any], record: dict[str, Any],
                   loop: LoopConfig = LoopConfig()) -> RunHistory:
        """The history of a traced run (:attr:`validation.harness.LoopResult.traces`) with its report entry."""
        tp, td = loop.targets(1)
        return cls(label=str(record["label"]), scenario=str(summary["scenario"]),
                   controller=str(summary["controller"]), outcome=str(record["outcome"]),
                   dt=float(summary.get("dt", loop.dt)), time=np.asarray(trace["time"], float),
                   joint_angles=np.asarray(trace["joint_angles"], float),
                   base_position=np.asarray(trace["base_position"], float),
                   R_I_B=rpy_deg_to_rotation(trace["base_rpy_deg"]), d_et=np.asarray(trace["d_et"], float),
                   a_et=np.asarray(trace["a_et"], float), d_min=np.asarray(trace["d_min"], float),
                   target_position=np.asarray(record.get("target_position", tp[0]), float),
                   target_direction=np.asarray(record.get("target_direction", td[0]), float))

    @property
    def steps(self) -> int:
        return int(self.time.shape[0])


# --- the report and the replay -------------------------------------------------------------------------------------

def load_report(path: str | Path) -> dict[str, Any]:
    """The JSON report of ``ffsm validate --json`` / ``ffsm demo``; :class:`ViewError` when it is not one."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise ViewError(f"cannot read the report {str(path)!r}: {exc}") from None
    except json.JSONDecodeError as exc:
        raise ViewError(f"{str(path)!r} is not JSON ({exc}); expected a report of ffsm validate --json") from None
    if not isinstance(doc, dict) or doc.get("format") != REPORT_FORMAT or not isinstance(doc.get("scenarios"), list):
        raise ViewError(f"{str(path)!r} is not a validation report (expected format {REPORT_FORMAT!r}, "
                        f"as ffsm validate --json writes)")
    return doc


def find_run(report: dict[str, Any], name: str, controller: str | None = None) -> tuple[dict[str, Any], int]:
    """The scenario entry and the index of the run labelled ``name`` (of ``controller`` if given)."""
    hits = [(s, i) for s in report["scenarios"] if controller in (None, s.get("controller"))
            for i, r in enumerate(s.get("records", [])) if r.get("label") == name]
    if not hits:
        labels = [r.get("label") for s in report["scenarios"] if controller in (None, s.get("controller"))
                  for r in s.get("records", [])]
        shown = ", ".join(map(str, labels[:8])) + (f", … ({len(labels)} runs)" if len(labels) > 8 else "")
        who = "" if controller is None else f" of controller {controller!r}"
        raise ViewError(f"--run: no run {name!r}{who} in the report; its runs are {shown or 'none'}")
    if len(hits) > 1:
        ctrls = ", ".join(str(s.get("controller")) for s, _ in hits)
        raise ViewError(f"--run: {name!r} is a run of several controllers ({ctrls}); pick one with --controller")
    return hits[0]


def replay(summary: dict[str, Any], index: int, model: Path | None = None) -> RunHistory:
    """Run the campaign of ``summary`` again (same scenario, controller, plant, runs, seed, noise, dt,
    max_steps, start set, dispersion, runtime settings) tracing run ``index``; :class:`ViewError` unless its record equals the report's."""
    from validation.campaign import CampaignOptions, options_for_replay, run_campaign
    from validation.noise import NoiseConfig

    try:
        noise = NoiseConfig(**summary["noise"])
        loop = replace(LoopConfig(), dt=float(summary["dt"]), max_steps=int(summary["max_steps"]),
                       trace_runs=index + 1)
        opts = CampaignOptions(scenarios=(summary["scenario"],), controllers=(summary["controller"],), model=model,
                               plant=summary["plant"], runs=int(summary["runs"]), seed=int(summary["seed"]),
                               noise=noise, loop=loop, **options_for_replay(summary))
    except (KeyError, TypeError, ValueError) as exc:
        raise ViewError(f"the report's entry {summary.get('scenario')!r}/{summary.get('controller')!r} lacks what a "
                        f"replay needs ({type(exc).__name__}: {exc})") from None
    summaries, traces = run_campaign(opts)
    want, got = summary["records"][index], summaries[0]["records"][index]
    differ = [k for k in REPLAYED_FIELDS if want.get(k) != got.get(k)]
    if differ:
        k = differ[0]
        raise ViewError(f"the replay of {want.get('label')!r} does not reproduce the report ({k}: report "
                        f"{want.get(k)!r}, replay {got.get(k)!r}); was the report made with another policy "
                        f"(--model) or another version of ffsm?")
    return RunHistory.from_trace(traces[0][index], summaries[0], got, loop)


# --- geometry (the plant's kinematics) ----------------------------------------------------------------------------

@dataclass(frozen=True)
class Geometry:
    """What the page draws, per step, in I."""

    joints: np.ndarray
    """Joints 1..8 and the tip, ``(T, 9, 3)``."""
    link_rotations: np.ndarray
    """``R_I_Lk`` of links 1..8, ``(T, 8, 3, 3)``."""
    base_corners: np.ndarray
    """``(T, 8, 3)``."""
    closest_pair: np.ndarray
    """Index into ``LINK_PAIRS`` of the closest pair, ``(T,)``."""
    closest_points: np.ndarray
    """The closest points of that pair, ``(T, 2, 3)``."""
    d_min: np.ndarray
    """``(T,)`` m."""


BOX_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
BOX_TRIANGLES = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                          [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])


def geometry(h: RunHistory) -> Geometry:
    """Link and base geometry of every step from the plant's forward kinematics."""
    pose = arm_pose_B(h.joint_angles)
    joints = h.base_position[:, None, :] + rotate_points(h.R_I_B, pose.joint_positions)
    R_I_L = h.R_I_B[:, None, :, :] @ pose.link_rotations
    corners = h.base_position[:, None, :] + rotate_points(h.R_I_B, 0.5 * DEFAULT_PARAMS.base_size * BOX_CORNERS)
    d_min, idx = min_link_distance(pose.joint_positions)
    _, s, t = pair_distances(pose.joint_positions)
    rows = np.arange(h.steps)
    a = np.array([p - 1 for p, _ in LINK_PAIRS])[idx]
    b = np.array([q - 1 for _, q in LINK_PAIRS])[idx]
    s_k, t_k = s[rows, idx][:, None], t[rows, idx][:, None]
    pa = joints[rows, a] + s_k * (joints[rows, a + 1] - joints[rows, a])
    pb = joints[rows, b] + t_k * (joints[rows, b + 1] - joints[rows, b])
    return Geometry(joints, R_I_L, corners, idx, np.stack((pa, pb), axis=1), d_min)


def tube_triangles(sides: int = TUBE_SIDES, tubes: int = 1) -> np.ndarray:
    """Triangles ``(M, 3)`` of ``tubes`` capped tubes with the vertex layout of :func:`tube_vertices`."""
    n, tri = sides, []
    for i in range(n):
        j = (i + 1) % n
        tri += [(i, j, n + i), (j, n + j, n + i), (2 * n, j, i), (2 * n + 1, n + i, n + j)]
    one = np.array(tri)
    return np.concatenate([one + k * (2 * n + 2) for k in range(tubes)])


def tube_vertices(start: np.ndarray, end: np.ndarray, R_I_L: np.ndarray, radius: float,
                  sides: int = TUBE_SIDES) -> np.ndarray:
    """Vertices ``(..., 2 sides + 2, 3)`` of tubes from ``start`` to ``end`` ``(..., 3)`` around the
    link axis (the y column of ``R_I_L`` ``(..., 3, 3)``): the start ring, the end ring, the two centres."""
    theta = 2 * np.pi * np.arange(sides) / sides
    ring = radius * (np.cos(theta)[:, None] * R_I_L[..., None, :, 0] + np.sin(theta)[:, None] * R_I_L[..., None, :, 2])
    return np.concatenate((start[..., None, :] + ring, end[..., None, :] + ring, start[..., None, :],
                           end[..., None, :]), axis=-2)


# --- the page -------------------------------------------------------------------------------------------------------

def _xyz(points: np.ndarray) -> dict[str, list[float]]:
    p = np.round(np.asarray(points, dtype=float).reshape(-1, 3), ROUND)
    return {"x": p[:, 0].tolist(), "y": p[:, 1].tolist(), "z": p[:, 2].tolist()}


def _ijk(tri: np.ndarray) -> dict[str, list[int]]:
    return {"i": tri[:, 0].tolist(), "j": tri[:, 1].tolist(), "k": tri[:, 2].tolist()}


def figure(h: RunHistory, stride: int = 1, d_active: float | None = None) -> dict[str, Any]:
    """The plotly figure (a plain dict: data, layout, frames) of the run; one frame per ``stride`` steps
    (the last step always one)."""
    if stride < 1:
        raise ValueError(f"stride: expected an integer >= 1, got {stride}")
    if d_active is None:
        from runtime import RuntimeConfig

        d_active = RuntimeConfig().d_active
    g = geometry(h)
    r = DEFAULT_PARAMS.link_radius
    steps = list(range(0, h.steps, stride))
    if steps[-1] != h.steps - 1:
        steps.append(h.steps - 1)
    tubes = tube_vertices(g.joints[:, :N_LINKS], g.joints[:, 1:], g.link_rotations, r)  # (T, 8, V, 3)
    glow = tube_vertices(g.joints[:, :N_LINKS], g.joints[:, 1:], g.link_rotations, 1.35 * r)
    pair_a = np.array([p - 1 for p, _ in LINK_PAIRS])
    pair_b = np.array([q - 1 for _, q in LINK_PAIRS])
    tip, ee_dir = g.joints[:, N_LINKS], g.link_rotations[:, N_LINKS - 1, :, 1]
    arrow = 0.4
    a_et_deg = np.rad2deg(h.a_et)
    d_hi = float(max(np.max(h.d_et), 0.1)) * 1.05
    a_hi = float(max(np.max(a_et_deg), 1.0)) * 1.05
    m_hi = float(max(np.max(h.d_min), d_active)) * 1.05
    active = g.d_min < d_active

    def moving(k: int) -> list[dict[str, Any]]:
        """The data of the moving traces at step ``k`` (in the order of ``MOVING``)."""
        pa, pb = int(pair_a[g.closest_pair[k]]), int(pair_b[g.closest_pair[k]])
        on = bool(active[k])
        t = round(float(h.time[k]), 4)
        return [
            _xyz(g.base_corners[k]),
            _xyz(tubes[k]),
            {**_xyz(glow[k, [pa, pb]]), "visible": True} if on else {"visible": False},
            {**_xyz(g.closest_points[k]), "visible": True,
             "text": ["", f"d = {g.d_min[k]:.3f} m (links {pa + 1}–{pb + 1})"]} if on else {"visible": False},
            _xyz(np.stack((tip[k], tip[k] + arrow * ee_dir[k]))),
            {"x": [t, t], "y": [0.0, d_hi]},
            {"x": [t, t], "y": [0.0, a_hi]},
            {"x": [t, t], "y": [0.0, m_hi]},
        ]

    tp, td = h.target_position, h.target_direction / np.linalg.norm(h.target_direction)
    mesh = {"type": "mesh3d", "flatshading": True, "hoverinfo": "skip", "scene": "scene",
            "lighting": {"ambient": 0.55, "diffuse": 0.7, "specular": 0.2}}
    line2d = {"type": "scatter", "mode": "lines", "hoverinfo": "x+y"}
    now = {"type": "scatter", "mode": "lines", "line": {"color": "#d62728", "width": 2}, "hoverinfo": "skip",
           "showlegend": False}
    first = moving(steps[0])
    data: list[dict[str, Any]] = [
        # moving traces, indices 0..7
        {**mesh, **first[0], **_ijk(BOX_TRIANGLES), "color": "#d9b44a", "name": "base (1 m box)", "showlegend": True},
        {**mesh, **first[1], **_ijk(tube_triangles(tubes=N_LINKS)), "color": "#9aa5b8", "name": "links 1–8 (r 0.05 m)",
         "showlegend": True},
        {**mesh, **first[2], **_ijk(tube_triangles(tubes=2)), "color": "#d62728", "opacity": 0.55,
         "name": f"closest pair (barrier active, d < {d_active:g} m)", "showlegend": True},
        {"type": "scatter3d", "mode": "lines+markers+text", **first[3], "scene": "scene", "showlegend": False,
         "line": {"color": "#d62728", "width": 6}, "marker": {"size": 3, "color": "#d62728"},
         "textfont": {"color": "#d62728"}, "hoverinfo": "skip", "name": "closest points"},
        {"type": "scatter3d", "mode": "lines", **first[4], "scene": "scene", "line": {"color": "#1f77b4", "width": 7},
         "name": "pointing vector", "hoverinfo": "skip"},
        {**now, **first[5], "xaxis": "x", "yaxis": "y"},
        {**now, **first[6], "xaxis": "x2", "yaxis": "y2"},
        {**now, **first[7], "xaxis": "x3", "yaxis": "y3"},
        # static traces
        {"type": "scatter3d", "mode": "lines", **_xyz(tip), "scene": "scene", "name": "tip path",
         "line": {"color": "#ff7f0e", "width": 3}, "hoverinfo": "skip"},
        {"type": "scatter3d", "mode": "markers", **_xyz(tp), "scene": "scene", "name": "target point",
         "marker": {"size": 6, "color": "#2ca02c"}},
        {"type": "scatter3d", "mode": "lines", **_xyz(np.stack((tp, tp + arrow * td))), "scene": "scene",
         "name": "target direction", "line": {"color": "#2ca02c", "width": 7}, "hoverinfo": "skip"},
        {"type": "cone", **{k: [v] for k, v in zip("xyz", np.round(tp + arrow * td, ROUND).tolist(), strict=True)},
         **{k: [v] for k, v in zip("uvw", np.round(0.12 * td, ROUND).tolist(), strict=True)}, "scene": "scene",
         "anchor": "tail", "sizemode": "absolute", "sizeref": 0.12, "showscale": False,
         "colorscale": [[0, "#2ca02c"], [1, "#2ca02c"]], "showlegend": False, "hoverinfo": "skip"},
        {**line2d, "x": np.round(h.time, 4).tolist(), "y": np.round(h.d_et, 5).tolist(), "name": "d_et [m]",
         "line": {"color": "#1f77b4"}, "xaxis": "x", "yaxis": "y"},
        {**line2d, "x": np.round(h.time, 4).tolist(), "y": np.round(a_et_deg, 4).tolist(), "name": "a_et [deg]",
         "line": {"color": "#9467bd"}, "xaxis": "x2", "yaxis": "y2"},
        {**line2d, "x": np.round(h.time, 4).tolist(), "y": np.round(h.d_min, 5).tolist(), "name": "d_min [m]",
         "line": {"color": "#8c564b"}, "xaxis": "x3", "yaxis": "y3"},
    ]
    n_moving = 8
    frames = [{"name": str(k), "data": moving(k), "traces": list(range(n_moving))} for k in steps]

    lo = np.minimum(g.joints.reshape(-1, 3).min(0), g.base_corners.reshape(-1, 3).min(0))
    hi = np.maximum(g.joints.reshape(-1, 3).max(0), g.base_corners.reshape(-1, 3).max(0))
    lo, hi = np.minimum(lo, tp) - 0.2, np.maximum(hi, tp + arrow * td) + 0.2
    span = hi - lo
    scene = {"domain": {"x": [0.0, 0.6], "y": [0.0, 1.0]}, "aspectmode": "manual",
             "aspectratio": dict(zip("xyz", (span / span.max()).tolist(), strict=True)),
             "camera": {"eye": {"x": 1.5, "y": -1.2, "z": 0.9}}}
    for i, ax in enumerate("xyz"):
        scene[f"{ax}axis"] = {"range": [float(lo[i]), float(hi[i])], "title": {"text": f"{ax} [m] (I)"}}
    frame_ms = 1000.0 * h.dt * stride
    play = {"frame": {"duration": frame_ms, "redraw": True}, "fromcurrent": True, "transition": {"duration": 0},
            "mode": "immediate"}
    jump = {"frame": {"duration": 0, "redraw": True}, "transition": {"duration": 0}, "mode": "immediate"}

    def axis(i: int, title: str, yrange: float) -> dict[str, Any]:
        dom = [(2 - i) / 3 + 0.06, (3 - i) / 3 - 0.02]
        return {f"xaxis{'' if i == 0 else i + 1}": {"domain": [0.68, 1.0], "anchor": f"y{'' if i == 0 else i + 1}",
                                                    "range": [0.0, float(h.time[-1]) * 1.02 + 1e-9],
                                                    "title": {"text": "t [s]" if i == 2 else ""}},
                f"yaxis{'' if i == 0 else i + 1}": {"domain": dom, "anchor": f"x{'' if i == 0 else i + 1}",
                                                    "range": [0.0, yrange], "title": {"text": title}}}

    suc = DEFAULT_SUCCESS
    hline: dict[str, Any] = {"type": "line", "xref": "paper", "x0": 0.68, "x1": 1.0, "line": {"dash": "dot", "width": 1}}
    layout: dict[str, Any] = {
        "title": {"text": html.escape(f"{h.scenario} / {h.controller}: {h.label} — {h.outcome} after "
                                      f"{h.time[-1]:.2f} s ({h.steps - 1} steps of {h.dt:g} s)")},
        "scene": scene, "height": 760, "margin": {"l": 10, "r": 20, "t": 60, "b": 10},
        "legend": {"x": 0.0, "y": 1.0, "bgcolor": "rgba(255,255,255,0.6)"},
        **axis(0, "d_et [m]", d_hi), **axis(1, "a_et [deg]", a_hi), **axis(2, "d_min [m]", m_hi),
        "shapes": [
            {**hline, "yref": "y", "y0": suc.distance, "y1": suc.distance, "line": {**hline["line"], "color": "green"}},
            {**hline, "yref": "y2", "y0": math.degrees(suc.angle), "y1": math.degrees(suc.angle),
             "line": {**hline["line"], "color": "green"}},
            {**hline, "yref": "y3", "y0": SAFE_DISTANCE, "y1": SAFE_DISTANCE, "line": {**hline["line"], "color": "red"}},
            {**hline, "yref": "y3", "y0": d_active, "y1": d_active, "line": {**hline["line"], "color": "orange"}},
        ],
        "updatemenus": [{"type": "buttons", "direction": "left", "x": 0.0, "y": 0.0, "xanchor": "left",
                         "yanchor": "top", "pad": {"t": 40, "r": 10}, "showactive": False, "buttons": [
                             {"label": "▶ play", "method": "animate", "args": [None, play]},
                             {"label": "❚❚ pause", "method": "animate", "args": [[None], jump]}]}],
        "sliders": [{"active": 0, "x": 0.12, "len": 0.86, "y": 0.0, "yanchor": "top", "pad": {"t": 30},
                     "currentvalue": {"prefix": "t = ", "suffix": " s", "font": {"color": "#222"}},
                     "font": {"color": "rgba(0,0,0,0)"}, "ticklen": 0, "minorticklen": 0,
                     "tickcolor": "rgba(0,0,0,0)", "transition": {"duration": 0},
                     "steps": [{"label": f"{h.time[k]:.2f}", "method": "animate", "args": [[str(k)], jump]}
                               for k in steps]}],
    }
    return {"data": data, "layout": layout, "frames": frames}


ERROR_HOOK = ("<script>window.ffsmErrors=[];(function(){function keep(m){window.ffsmErrors.push(String(m));"
              "document.documentElement.setAttribute('data-ffsm-errors',JSON.stringify(window.ffsmErrors));}"
              "window.addEventListener('error',function(e){keep(e.message||(e.target&&(e.target.src||e.target.href))"
              "||'error');},true);window.addEventListener('unhandledrejection',function(e){keep('unhandled: '+"
              "(e.reason&&e.reason.message||e.reason));});})();</script>")
"""Put first in the page's head: every script error, failed resource and rejected promise is kept in
``window.ffsmErrors`` and the ``data-ffsm-errors`` attribute of ``<html>`` (what the browser test reads)."""
READY_SCRIPT = ("var gd=document.getElementById('{plot_id}');"
                "document.body.setAttribute('data-ffsm-frames',String(gd._transitionData._frames.length));"
                "document.body.setAttribute('data-ffsm-rendered','1');")
"""Run after plotly has drawn the figure and added its frames: marks the page as rendered."""


def page_html(h: RunHistory, stride: int = 1) -> str:
    """The self-contained HTML page of the run (see the module docstring)."""
    import plotly.io as pio

    fig = figure(h, stride)
    text = pio.to_html(fig, include_plotlyjs=True, full_html=True, auto_play=False, validate=False,
                       post_script=READY_SCRIPT, div_id="ffsm-view",
                       config={"displaylogo": False, "responsive": True})
    head = text.index("<head>") + len("<head>")
    title = html.escape(f"ffsm view: {h.scenario} / {h.controller} / {h.label}")
    return text[:head] + ERROR_HOOK + f"<title>{title}</title>" + text[head:]


def write_page(h: RunHistory, path: str | Path, stride: int = 1) -> Path:
    """Write the page of the run to ``path``; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(page_html(h, stride), encoding="utf-8")
    return path


def write_pages(summary: dict[str, Any], traces: list[dict[str, np.ndarray]], folder: str | Path,
                stride: int = 1) -> Path:
    """One page per traced run of ``summary`` into ``folder`` and an ``index.html`` linking them; returns
    the index's path."""
    folder = Path(folder)
    rows = []
    for trace, record in zip(traces, summary["records"], strict=False):
        h = RunHistory.from_trace(trace, summary, record)
        name = "".join(c if c.isalnum() or c in "-_." else "-" for c in h.label) + ".html"
        write_page(h, folder / name, stride)
        t = "-" if record["time_to_converge_s"] is None else f"{record['time_to_converge_s']:.2f} s"
        rows.append(f"<li><a href=\"{html.escape(name)}\">{html.escape(h.label)}</a>: {html.escape(h.outcome)}, "
                    f"t = {t}, min link distance {record['min_link_distance_m']:.3f} m</li>")
    title = html.escape(f"ffsm view: {summary['scenario']} / {summary['controller']}")
    index = folder / "index.html"
    index.write_text(f"<!DOCTYPE html><html><head><meta charset=\"utf-8\"><title>{title}</title></head><body>"
                     f"<h1>{title}</h1><p>One self-contained 3-D page per run:</p><ul>{''.join(rows)}</ul>"
                     f"</body></html>\n", encoding="utf-8")
    return index


# --- MuJoCo -------------------------------------------------------------------------------------------------------

def mujoco_states(h: RunHistory) -> np.ndarray:
    """``qpos`` ``(T, 14)`` of the run for :mod:`plant.mjcf`'s model: the free joint ``[r_0; q_IB wxyz]``
    then joints 2..8."""
    import mujoco

    quats = np.empty((h.steps, 4))
    for k in range(h.steps):
        mujoco.mju_mat2Quat(quats[k], np.ascontiguousarray(h.R_I_B[k]).ravel())
    return np.concatenate((h.base_position, quats, h.joint_angles), axis=1)


def replay_in_mujoco(h: RunHistory, speed: float = 1.0) -> None:
    """Show the run in MuJoCo's interactive viewer (needs a display), in real time times ``speed``;
    returns when the viewer window is closed."""
    import time

    import mujoco
    import mujoco.viewer

    from plant.mjcf import mjcf_string

    m = mujoco.MjModel.from_xml_string(mjcf_string(target_position=tuple(h.target_position),
                                                   target_direction=tuple(h.target_direction)))
    d = mujoco.MjData(m)
    qpos = mujoco_states(h)
    if qpos.shape[1] != m.nq or m.nq != 7 + N_JOINTS:
        raise ViewError(f"the MJCF model has nq = {m.nq}, expected {7 + N_JOINTS}")
    with mujoco.viewer.launch_passive(m, d) as viewer:
        k = 0
        while viewer.is_running():
            t0 = time.perf_counter()
            d.qpos[:] = qpos[min(k, h.steps - 1)]
            mujoco.mj_forward(m, d)
            viewer.sync()
            k += 1
            time.sleep(max(0.0, h.dt / speed - (time.perf_counter() - t0)))
