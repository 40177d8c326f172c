"""Learning curves of run folders as PNG files, after the paper's Figs. 6–8."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np


def _episodes(run: Path) -> list[dict]:
    with open(run / "episodes.jsonl") as f:
        return [json.loads(line) for line in f if line.strip()]


def _per_100(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = len(values) // 100
    if n == 0:
        return np.array([len(values)]), np.array([values.mean() if len(values) else np.nan])
    return (np.arange(1, n + 1) * 100), values[: n * 100].reshape(n, 100).mean(1)


Runs = dict[str, tuple[list[dict], Path]]
"""Label → (the run's episode records, its folder)."""


def _save(fig: Any, path: Path, paths: list[Path]) -> None:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    paths.append(path)


def _rate_plots(data: Runs, out_dir: Path, paths: list[Path]) -> None:
    """success_rate.png (Fig. 6) and self_collision.png (Fig. 8): rates per 100 episodes."""
    import matplotlib.pyplot as plt

    specs = [("success_rate.png", "success", "success rate per 100 episodes", "Fig. 6"),
             ("self_collision.png", "self_collision", "self-collision rate per 100 episodes", "Fig. 8")]
    for fname, key, ylabel, fig_name in specs:
        fig, ax = plt.subplots(figsize=(7, 4))
        for label, (eps, _) in data.items():
            x, y = _per_100(np.array([float(e[key]) for e in eps]))
            ax.plot(x, y, marker=".", label=label)
        ax.set_xlabel("episode")
        ax.set_ylabel(ylabel)
        ax.set_ylim(-0.02, 1.02)
        ax.set_title(f"{ylabel} (cf. paper {fig_name})")
        ax.grid(alpha=0.3)
        ax.legend()
        _save(fig, out_dir / fname, paths)


def _reward_plot(data: Runs, out_dir: Path, paths: list[Path]) -> None:
    """episode_reward.png (Fig. 7): every episode's return and a moving mean, one panel per run."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(data), 1, figsize=(7, 3.2 * len(data)), squeeze=False)
    for ax, (label, (eps, _)) in zip(axes[:, 0], data.items(), strict=True):
        ret = np.array([e["return"] for e in eps])
        ax.plot(np.arange(1, len(ret) + 1), ret, lw=0.5, alpha=0.5, label="episode reward")
        if len(ret) >= 10:
            k = max(10, len(ret) // 50)
            sm = np.convolve(ret, np.ones(k) / k, mode="valid")
            ax.plot(np.arange(k, len(ret) + 1), sm, lw=2, label=f"moving mean ({k})")
        ax.set_title(f"{label}: episode reward (cf. paper Fig. 7)")
        ax.set_xlabel("episode")
        ax.grid(alpha=0.3)
        ax.legend()
    _save(fig, out_dir / "episode_reward.png", paths)


def _eval_plot(evals: dict[str, list[dict]], out_dir: Path, paths: list[Path]) -> None:
    """held_out_eval.png: held-out success and self-collision against wall time."""
    import matplotlib.pyplot as plt

    many = len(evals) > 3  # one colour per run; the legend goes beside the axes
    fig, ax = plt.subplots(figsize=(10 if many else 7, 4))
    colours = plt.get_cmap("tab20" if len(evals) > 10 else "tab10")
    for k, (label, rows) in enumerate(evals.items()):
        t = [r["wall_s"] / 60 for r in rows]
        c = colours(k % colours.N)
        ax.plot(t, [r["success_rate"] for r in rows], marker="o", ms=3, color=c, label=f"{label} success")
        ax.plot(t, [r["collision_rate"] for r in rows], marker="x", ms=3, ls="--", color=c,
                label=f"{label} self-collision")
    ax.set_xlabel("wall time (min)")
    ax.set_ylabel("rate on held-out starts")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("deterministic held-out evaluation (solid: success, dashed: self-collision)")
    ax.grid(alpha=0.3)
    if many:
        ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    else:
        ax.legend(fontsize=8)
    _save(fig, out_dir / "held_out_eval.png", paths)


def plot_runs(runs: list[str], out: str) -> list[Path]:
    """Write success_rate.png (Fig. 6), episode_reward.png (Fig. 7), self_collision.png (Fig. 8)
    and, where the runs have them, held_out_eval.png; returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    data: Runs = {}
    for r in runs:
        p = Path(r)
        cfg = json.loads((p / "config.json").read_text())
        data[f"{p.name} ({cfg['reward']})"] = (_episodes(p), p)
    paths: list[Path] = []
    _rate_plots(data, out_dir, paths)
    _reward_plot(data, out_dir, paths)
    evals = {label: [json.loads(line) for line in (p / "eval.jsonl").read_text().splitlines() if line.strip()]
             for label, (_, p) in data.items() if (p / "eval.jsonl").exists()}
    if evals:
        _eval_plot(evals, out_dir, paths)
    return paths
