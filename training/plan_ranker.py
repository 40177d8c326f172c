"""Fit a path ranker for ``dls-plan`` to labelled proposals and export it (``ffsm fit-ranker``).

The labels are :func:`validation.plan_ranker.label_proposals`' (``ffsm ranker-data`` writes them,
one ``.npz`` per run folder, chunk by chunk): for each (start, target) pair every proposal's
features, whether its plan reached the target and its roll-out's score (the steps it took; more than
the horizon where it did not reach). The network is a 2×256 ReLU MLP with the features'
normalisation inside, fitted with Adam to the ranker's objective (:data:`plant.ranker_format.OBJECTIVES`):
``reach`` by binary cross-entropy on reaching, ``time`` by least squares on minus the log of the score
(a roll-out that ends in self-collision counting as the worst score of the labels), so it rates the
proposals that reach soonest best. A fifth of the pairs (whole pairs, never split) are
held out, and the epoch kept is the one whose ranking does best on them, keeping the ranker's top ``k``
of each kind, ``k`` the planner's default counts: for ``reach`` the share of held-out pairs where a kept
proposal reaches the target, for ``time`` the mean log of the best kept proposal's score. The export is
one ONNX file of :mod:`plant.ranker_format`'s format.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from plant.model_format import KEY_GIT_COMMIT
from training.atomic import atomic_write
from training.export import git_commit, onnx_graph


@dataclass(frozen=True)
class RankerFitConfig:
    """Settings of :func:`fit_ranker`."""

    epochs: int = 30
    batch_size: int = 512
    learning_rate: float = 1e-3
    weight_decay: float = 1e-5
    hidden: int = 256
    held_out_share: float = 0.2
    seed: int = 0
    keep_straight: int = 6
    """Straight proposals kept per pair by the held-out measure (``dls-plan``'s default ``seeds``)."""
    keep_detours: int = 12
    """Detours kept per pair by the held-out measure."""
    objective: str = "reach"
    """What the rating is fitted to (:data:`plant.ranker_format.OBJECTIVES`; see the module)."""

    def __post_init__(self) -> None:
        from plant.ranker_format import OBJECTIVES

        if self.objective not in OBJECTIVES:
            raise ValueError(f"RankerFitConfig: objective = {self.objective!r} (must be one of {list(OBJECTIVES)})")
        if self.epochs < 1 or self.batch_size < 1 or self.hidden < 1:
            raise ValueError("RankerFitConfig: epochs, batch_size and hidden must be >= 1")
        if not 0 < self.held_out_share < 1:
            raise ValueError(f"RankerFitConfig: held_out_share = {self.held_out_share} (must be in (0, 1))")


class Ranker(torch.nn.Module):
    """Features ``(batch, F)`` → rating ``(batch,)`` (the file's ``logit``), normalisation inside."""

    def __init__(self, n_features: int, hidden: int, mean: np.ndarray, std: np.ndarray) -> None:
        super().__init__()
        self.mean: torch.Tensor
        self.std: torch.Tensor
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32))
        self.net = torch.nn.Sequential(torch.nn.Linear(n_features, hidden), torch.nn.ReLU(),
                                       torch.nn.Linear(hidden, hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, 1))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net((features - self.mean) / self.std).squeeze(-1)


def load_labels(paths: list[str | Path]) -> dict[str, np.ndarray]:
    """The labels of ``ffsm ranker-data`` files, pairs concatenated; each needs ``features`` ``(n, K,
    F)``, ``success`` ``(n, K)``, ``detour`` flags within the features and ``dls_limits_success`` ``(n,)``;
    ``score`` ``(n, K)`` is kept where every file holds it (``ranker-data`` writes it)."""
    from plant.ranker_format import N_FEATURES

    parts = []
    for p in paths:
        try:
            d = np.load(p, allow_pickle=False)
        except (OSError, EOFError, ValueError, zipfile.BadZipFile) as exc:
            raise ValueError(f"{str(p)!r}: not an .npz file of ffsm ranker-data ({exc})") from None
        if not isinstance(d, np.lib.npyio.NpzFile):
            raise ValueError(f"{str(p)!r}: holds one array, not the labels of ffsm ranker-data (an .npz file)")
        with d:
            missing = {"features", "success", "dls_limits_success"} - set(d.files)
            if missing:
                raise ValueError(f"{str(p)!r}: not ranker labels (missing {sorted(missing)})")
            if d["features"].ndim != 3 or d["features"].shape[-1] != N_FEATURES:
                raise ValueError(f"{str(p)!r}: features of shape {d['features'].shape}, expected (n, K, {N_FEATURES})")
            parts.append({k: d[k] for k in ("features", "success", "dls_limits_success", "score") if k in d.files})
    if not parts:
        raise ValueError("load_labels: no files")
    if len({"score" in p for p in parts}) != 1:
        raise ValueError("load_labels: some files hold roll-out scores and some do not")
    if len({p["features"].shape[1] for p in parts}) != 1:
        raise ValueError("load_labels: files with different numbers of proposals per pair")
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def coverage(logit: np.ndarray, success: np.ndarray, detour: np.ndarray, limits_success: np.ndarray,
             keep_straight: int, keep_detours: int) -> float:
    """Share of pairs ``(n,)`` where ``dls-limits`` or one of the top ``keep_straight`` straight and
    ``keep_detours`` detour proposals by ``logit`` ``(n, K)`` reaches the target (``success``, ``detour``
    ``(n, K)``): the planner's success were it to keep those."""
    hit = limits_success.copy()
    for kind, k in ((~detour, keep_straight), (detour, keep_detours)):
        score = np.where(kind, logit, -np.inf)
        top = np.argsort(-score, axis=1, kind="stable")[:, :k]
        hit |= np.take_along_axis(success & kind, top, axis=1).any(axis=1)
    return float(hit.mean())


def kept_score(rating: np.ndarray, score: np.ndarray, detour: np.ndarray, keep_straight: int,
               keep_detours: int) -> np.ndarray:
    """The best (lowest) roll-out score ``(n,)`` among the top ``keep_straight`` straight and ``keep_detours``
    detour proposals by ``rating`` ``(n, K)`` (``score``, ``detour`` ``(n, K)``): the score of the plan the
    planner would follow among those, ``dls-limits`` aside."""
    best = np.full(score.shape[0], np.inf)
    for kind, k in ((~detour, keep_straight), (detour, keep_detours)):
        if k == 0:
            continue
        top = np.argsort(-np.where(kind, rating, -np.inf), axis=1, kind="stable")[:, :k]
        best = np.minimum(best, np.take_along_axis(np.where(kind, score, np.inf), top, axis=1).min(axis=1))
    return best


def fit_ranker(labels: dict[str, np.ndarray], cfg: RankerFitConfig = RankerFitConfig(),
               progress: bool = False) -> tuple[Ranker, dict[str, Any]]:
    """Fit a :class:`Ranker` to ``labels`` (:func:`load_labels`) by ``cfg.objective``; returns it (the best
    epoch by the held-out measure of the module) and a summary: the held-out coverage of the ranker, of as
    many random proposals of each kind, and of all of them, and where the labels hold scores, the median
    steps of the best kept proposal's roll-out and their geometric mean (``held_out_median_steps``,
    ``held_out_geomean_steps``; pairs none reaches count at their score, above the horizon), and whether
    ``cfg.keep_straight`` keeps every straight proposal of each pair (``keeps_every_straight``: then the
    ranking of straight proposals changes nothing, and neither figure can tell rankers apart on them)."""
    from plant.ranker_format import N_FEATURES, feature_slice

    if cfg.objective == "time" and "score" not in labels:
        raise ValueError("fit_ranker: the time objective needs the labels' roll-out scores (ffsm ranker-data's score)")
    torch.manual_seed(cfg.seed)
    x, y, lim = labels["features"], labels["success"].astype(bool), labels["dls_limits_success"].astype(bool)
    detour = x[..., feature_slice("detour")][..., 0] > 0.5
    n = x.shape[0]
    perm = np.random.default_rng(cfg.seed).permutation(n)
    n_held = max(1, int(round(cfg.held_out_share * n)))
    held, train = perm[:n_held], perm[n_held:]
    flat = x[train].reshape(-1, N_FEATURES)
    mean, std = flat.mean(axis=0), flat.std(axis=0) + 1e-6
    model = Ranker(N_FEATURES, cfg.hidden, mean, std)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate, weight_decay=cfg.weight_decay)
    if "score" in labels:  # a roll-out that ends in self-collision (score inf) counts as the worst that ended
        raw = labels["score"]
        score = np.minimum(raw, raw[np.isfinite(raw)].max(initial=1.0))
    target = y[train] if cfg.objective == "reach" else -np.log(score[train])
    xt, yt = torch.as_tensor(flat), torch.as_tensor(target.reshape(-1).astype(np.float32))
    xh = torch.as_tensor(x[held])
    gen = torch.Generator().manual_seed(cfg.seed)

    def held_rating() -> np.ndarray:
        with torch.no_grad():
            return model(xh).numpy()

    def held_coverage(rating: np.ndarray) -> float:
        return coverage(rating, y[held], detour[held], lim[held], cfg.keep_straight, cfg.keep_detours)

    def held_steps(rating: np.ndarray) -> np.ndarray:
        return kept_score(rating, score[held], detour[held], cfg.keep_straight, cfg.keep_detours)

    def held_measure() -> float:  # higher is better
        rating = held_rating()
        return held_coverage(rating) if cfg.objective == "reach" else -float(np.mean(np.log(held_steps(rating))))

    best, best_state, history = -np.inf, None, []
    epochs = range(cfg.epochs)
    if progress:
        from tqdm import tqdm
        epochs = tqdm(epochs, desc="fit-ranker", unit="epoch")
    for _ in epochs:
        model.train()
        order = torch.randperm(xt.shape[0], generator=gen)
        total = 0.0
        for i in range(0, order.numel(), cfg.batch_size):
            b = order[i:i + cfg.batch_size]
            out = model(xt[b])
            loss = (torch.nn.functional.binary_cross_entropy_with_logits(out, yt[b]) if cfg.objective == "reach"
                    else torch.nn.functional.mse_loss(out, yt[b]))
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * b.numel()
        model.eval()
        c = held_measure()
        history.append({"loss": total / order.numel(),
                        ("held_out_coverage" if cfg.objective == "reach" else "held_out_minus_mean_log_score"): c})
        if c > best:
            best, best_state = c, {k: v.clone() for k, v in model.state_dict().items()}
    assert best_state is not None
    model.load_state_dict(best_state)
    rating = held_rating()
    # Random proposals of each kind, as many as the ranker keeps: the first of each kind in the labels
    # (drawn at random, in no order).
    first = np.zeros(detour[held].shape)
    for kind in (~detour[held], detour[held]):
        first = np.where(kind, -np.cumsum(kind.astype(float), axis=1), first)
    summary = {
        "pairs": int(n), "proposals_per_pair": int(x.shape[1]), "held_out_pairs": int(n_held),
        "proposal_success": float(y.mean()), "keep_straight": cfg.keep_straight, "keep_detours": cfg.keep_detours,
        "objective": cfg.objective,
        "held_out_coverage": {"ranker": held_coverage(rating), "random": held_coverage(first),
                              "all": float((y[held].any(axis=1) | lim[held]).mean()),
                              "dls_limits": float(lim[held].mean())},
        "history": history, "config": asdict(cfg)}
    if "score" in labels:
        kept = {"ranker": held_steps(rating), "random": held_steps(first), "all": score[held].min(axis=1)}
        summary["held_out_median_steps"] = {k: float(np.median(v)) for k, v in kept.items()}
        # The time objective's own measure: every pair's kept score counts, where the median sits on the
        # pairs whose kept proposals all reach alike.
        summary["held_out_geomean_steps"] = {k: float(np.exp(np.mean(np.log(v)))) for k, v in kept.items()}
    straight = int((~detour).sum(axis=1).min())  # straight proposals of the pair with the fewest
    summary["keeps_every_straight"] = cfg.keep_straight >= straight
    return model, summary


def export_ranker(model: Ranker, path: str | Path, summary: dict[str, Any]) -> Path:
    """Write ``model`` as a path-ranker file (:mod:`plant.ranker_format`) with ``summary`` in its metadata."""
    from plant import ranker_format as pr

    example = torch.zeros(2, pr.N_FEATURES)
    meta = {pr.KEY_KIND: pr.KIND, pr.KEY_FEATURES: json.dumps([list(f) for f in pr.FEATURE_LAYOUT]),
            pr.KEY_OBJECTIVE: summary.get("objective", "reach"),
            pr.KEY_FIT: json.dumps({k: v for k, v in summary.items() if k != "history"}),
            KEY_GIT_COMMIT: git_commit()}
    proto = onnx_graph(model.eval(), example, pr.INPUT_NAME, pr.OUTPUT_NAME, meta)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(path, lambda f: f.write(proto.SerializeToString()))
