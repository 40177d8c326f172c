"""PNG plots of a campaign in the spirit of the paper's figures (matplotlib, Agg backend).

| file | paper | content |
|---|---|---|
| ``<scenario>_<controller>_distance_angle.png`` | Figs. 9, 13 | d_et and a_et vs time, every traced run |
| ``<scenario>_<controller>_min_link_distance.png`` | Fig. 10 | minimum link distance vs time, 0.1 m and 0.2 m lines |
| ``<scenario>_<controller>_<run>_base.png`` | Fig. 11 | base position and attitude (roll, pitch, yaw) vs time |
| ``<scenario>_<controller>_<run>_joints.png`` | Fig. 12 | joint angles 2..8 vs time |
| ``<scenario>_<controller>_dispersion.png`` | Fig. 14 | terminal d_et vs a_et of every run, with the target zone |

Figs. 11–12 are drawn for the first ``per_run_limit`` traced runs; the dispersion for
campaigns of more than one run.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from plant.params import SAFE_DISTANCE
from plant.potential import DEFAULT_REWARD, DEFAULT_SUCCESS, SuccessCriterion


def _plt() -> Any:  # matplotlib.pyplot
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt: Any, fig: Any, path: str | Path) -> Path:
    """Lay out ``fig``, write it to ``path`` as a PNG (its folders created) and close it."""
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "-" for c in text)


def _distance_angle(plt: Any, traces: list[dict[str, np.ndarray]], labels: list[str], title: str,
                    success: SuccessCriterion) -> Any:
    """Figs. 9, 13: d_et and a_et vs time, with the success thresholds."""
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    for tr, lab in zip(traces, labels, strict=False):
        ax1.plot(tr["time"], tr["d_et"], label=lab)
        ax2.plot(tr["time"], np.rad2deg(tr["a_et"]), label=lab)
    ax1.axhline(success.distance, color="k", ls="--", lw=0.8)
    ax2.axhline(np.rad2deg(success.angle), color="k", ls="--", lw=0.8)
    ax1.set_ylabel("d_et [m]")
    ax2.set_ylabel("a_et [deg]")
    ax2.set_xlabel("time [s]")
    ax1.set_title(f"Distance and angle to the target — {title}")
    ax1.legend(fontsize=7)
    return fig


def _min_link_distance(plt: Any, traces: list[dict[str, np.ndarray]], labels: list[str], title: str) -> Any:
    """Fig. 10: the minimum link distance vs time, with contact and the warning distance of Eq. (21)."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for tr, lab in zip(traces, labels, strict=False):
        ax.plot(tr["time"], tr["d_min"], label=lab)
    ax.axhline(SAFE_DISTANCE, color="r", ls="--", lw=1.0, label=f"minimum safety distance {SAFE_DISTANCE:g} m")
    ax.axhline(DEFAULT_REWARD.d_warning, color="orange", ls="--", lw=1.0,
               label=f"safety threshold {DEFAULT_REWARD.d_warning:g} m")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("minimum link distance [m]")
    ax.set_title(f"Minimum distance between links — {title}", fontsize=9)
    ax.legend(fontsize=7)
    return fig


def _base(plt: Any, tr: dict[str, np.ndarray], label: str, title: str) -> Any:
    """Fig. 11: base position and attitude (roll, pitch, yaw) of one run vs time."""
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    for k, axis in enumerate("xyz"):
        ax1.plot(tr["time"], tr["base_position"][:, k], label=f"r0_{axis}")
    for k, axis in enumerate(("roll", "pitch", "yaw")):
        ax2.plot(tr["time"], tr["base_rpy_deg"][:, k], label=axis)
    ax1.set_ylabel("base position [m]")
    ax2.set_ylabel("base attitude [deg]")
    ax2.set_xlabel("time [s]")
    ax1.set_title(f"Base position and attitude — {label}, {title}", fontsize=9)
    ax1.legend(fontsize=7)
    ax2.legend(fontsize=7)
    return fig


def _joints(plt: Any, tr: dict[str, np.ndarray], label: str, title: str) -> Any:
    """Fig. 12: joint angles 2..8 of one run vs time."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for j in range(tr["joint_angles"].shape[1]):
        ax.plot(tr["time"], np.rad2deg(tr["joint_angles"][:, j]), label=f"joint {j + 2}")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("joint angle [deg]")
    ax.set_title(f"Joint angles — {label}, {title}", fontsize=9)
    ax.legend(fontsize=7, ncol=4)
    return fig


def _dispersion(plt: Any, records: list[dict[str, Any]], title: str, success: SuccessCriterion) -> Any:
    """Fig. 14: terminal d_et vs a_et of every run, with the target zone."""
    d = np.array([r["final_d_et_m"] for r in records])
    a = np.array([r["final_a_et_deg"] for r in records])
    ok = np.array([r["success"] for r in records])
    d_max, a_max = success.distance, float(np.rad2deg(success.angle))
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.add_patch(plt.Rectangle((0, 0), d_max, a_max, color="tab:blue", alpha=0.15, label="target zone"))
    ax.plot([d_max, d_max, 0.0], [0.0, a_max, a_max], color="tab:blue", lw=1.2)
    ax.scatter(d[ok], a[ok], s=6, color="tab:green", label=f"success ({ok.sum()})")
    if np.any(~ok):
        ax.scatter(d[~ok], a[~ok], s=10, color="tab:red", marker="x", label=f"failure ({(~ok).sum()})")
    ax.set_xlabel("terminal d_et [m]")
    ax.set_ylabel("terminal a_et [deg]")
    if np.all(ok):
        ax.set_xlim(0, 1.2 * d_max)
        ax.set_ylim(0, 1.2 * a_max)
    ax.set_title(f"Terminal distance–angle dispersion — {title}", fontsize=9)
    ax.legend(fontsize=7)
    return fig


def write_plots(summary: dict[str, Any], traces: list[dict[str, np.ndarray]], out_dir: str | Path,
                per_run_limit: int = 4, success: SuccessCriterion = DEFAULT_SUCCESS) -> list[Path]:
    """Write the plots of one scenario summary (see the module docstring); returns the paths."""
    plt = _plt()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"{_slug(summary['scenario'])}_{_slug(summary['controller'])}"
    labels = [r["label"] for r in summary["records"]]
    title = f"{summary['scenario']} — {summary['controller']} ({summary['plant']} plant)"
    figures: list[tuple[Any, str]] = []
    if traces:
        figures.append((_distance_angle(plt, traces, labels, title, success), "distance_angle"))
        figures.append((_min_link_distance(plt, traces, labels, title), "min_link_distance"))
        for tr, lab in list(zip(traces, labels, strict=False))[:per_run_limit]:
            figures.append((_base(plt, tr, lab, title), f"{_slug(lab)}_base"))
            figures.append((_joints(plt, tr, lab, title), f"{_slug(lab)}_joints"))
    if len(summary["records"]) > 1:
        figures.append((_dispersion(plt, summary["records"], title, success), "dispersion"))
    paths = []
    for fig, name in figures:
        paths.append(out / f"{stem}_{name}.png")
        fig.tight_layout()
        fig.savefig(paths[-1], dpi=90)
        plt.close(fig)
    return paths


def plot_target_domain(path: str | Path, samples: int = 3000, seed: int = 0) -> Path:
    """The reach domain (:data:`plant.domain.DEFAULT_DOMAIN`) as a PNG: the wrist points of targets
    from ``samples`` random collision-free configurations seen from +z and from +x, inside and
    outside the domain, with the reach, the domain's edge, the base and the paper's target; and
    the histogram of their depth with the domain's edge and the depth bins."""
    from matplotlib.patches import Circle, Rectangle

    from plant.domain import DEFAULT_DOMAIN, DEPTH_EDGES, sample_targets
    from plant.params import PAPER_TARGET_DIRECTION, PAPER_TARGET_POSITION

    plt = _plt()
    dom = DEFAULT_DOMAIN
    drawn = sample_targets(samples, np.random.default_rng(seed))
    inside = dom.contains(drawn.position, drawn.direction)
    w = dom.wrist_point(drawn.position, drawn.direction)
    paper_w = dom.wrist_point(np.array([PAPER_TARGET_POSITION]), np.array([PAPER_TARGET_DIRECTION], float))[0]
    s, c, h = np.array(dom.shoulder), np.array(dom.base_center), dom.base_half_size
    fig, axes = plt.subplots(1, 3, figsize=(16, 5.2))
    for ax, (i, j, k), view in ((axes[0], (0, 1, 2), "top view, |z - 1| < 0.4 m"),
                                (axes[1], (1, 2, 0), "side view, |x| < 0.4 m")):
        near = np.abs(w[:, k] - s[k]) < 0.4  # a slab through the shoulder: the circles are the domain's section
        ax.scatter(w[near & ~inside, i], w[near & ~inside, j], s=5, c="tab:red", alpha=0.6,
                   label="outside (beyond the edge)")
        ax.scatter(w[near & inside, i], w[near & inside, j], s=5, c="tab:blue", alpha=0.5, label="inside")
        ax.add_patch(Circle((s[i], s[j]), dom.reach, fill=False, ls="--", color="0.4", label="reach (2.8 m)"))
        ax.add_patch(Circle((s[i], s[j]), dom.max_distance, fill=False, lw=2, color="k",
                            label=f"domain edge ({dom.max_share:.1%} of the reach)"))
        ax.add_patch(Rectangle((c[i] - h, c[j] - h), 2 * h, 2 * h, color="0.6", alpha=0.6, label="base"))
        ax.plot(s[i], s[j], "k^", ms=8, label="shoulder (joint 2)")
        ax.plot(paper_w[i], paper_w[j], "*", color="gold", mec="k", ms=16, label="paper's target (wrist point)")
        ax.set_xlim(s[i] - 3.0, s[i] + 3.0)
        ax.set_ylim(s[j] - 3.0, s[j] + 3.0)
        ax.set_aspect("equal")
        ax.set_xlabel(f"{'xyz'[i]} in I [m]")
        ax.set_ylabel(f"{'xyz'[j]} in I [m]")
        ax.set_title(f"wrist points of random reachable targets,\n{view}", fontsize=10)
    axes[0].legend(loc="lower left", fontsize=7)
    ax = axes[2]
    ax.hist(drawn.depth, bins=60, color="tab:blue", alpha=0.7)
    ax.axvline(dom.max_share, color="k", lw=2, label=f"domain edge {dom.max_share:.3f}: {inside.mean():.1%} inside")
    for e in DEPTH_EDGES:
        ax.axvline(e, color="0.5", ls=":")
    ax.axvline(dom.depth(np.array([PAPER_TARGET_POSITION]), np.array([PAPER_TARGET_DIRECTION], float))[0],
               color="gold", lw=3, label="paper's target (0.25)")
    ax.set_xlabel("depth: wrist point's share of the reach")
    ax.set_ylabel("targets")
    ax.set_title(f"depth of {samples} targets of random collision-free\nconfigurations (bins at 0.70, 0.85, 0.95)",
                 fontsize=10)
    ax.legend(fontsize=8)
    return _save(plt, fig, path)


def plot_domain_tradeoff(path: str | Path, sizes: list[dict[str, float]], tradeoff: dict[str, list[dict[str, Any]]],
                         episodes: int, seed: int) -> Path:
    """The trade-off against the reach domain's size as a PNG (``ffsm evaluate --targets random --plot``):
    for each controller, the success on the held-out pairs at most as deep as each edge of ``sizes``
    (``{"max_share", "random_target_share"}``, ascending) against the share of random reachable
    targets such a domain holds, each point labelled with its edge; the success a goal-conditioned
    policy must reach (:data:`plant.domain.RANDOM_TARGETS_SUCCESS`) as a line."""
    from plant.domain import RANDOM_TARGETS_SUCCESS

    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.5, 5))
    x = np.array([s["random_target_share"] for s in sizes]) * 100
    for name, rows in tradeoff.items():
        y = np.array([np.nan if r["success_rate"] is None else r["success_rate"] for r in rows]) * 100
        ax.plot(x, y, "o-", label=name)
    top = ax.secondary_xaxis("top")
    top.set_xticks(x, [f"{s['max_share']:.3g}" for s in sizes], fontsize=8)
    top.set_xlabel("the domain's edge: the wrist point's share of the reach", fontsize=9)
    ax.axhline(RANDOM_TARGETS_SUCCESS * 100, color="k", ls="--", lw=1,
               label=f"a goal-conditioned policy's figure ({RANDOM_TARGETS_SUCCESS:.0%})")
    ax.set_xlabel("targets of random collision-free configurations inside the domain [%]")
    ax.set_ylabel("success on the held-out pairs inside [%]")
    ax.set_title(f"success against the domain's size: {episodes} held-out (start, target) pairs, seed {seed}",
                 fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    return _save(plt, fig, path)
