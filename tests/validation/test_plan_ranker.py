"""The path ranker of ``dls-plan``: its features, its labels, its file, and the planner that uses it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from plant.batch import EnvConfig, sample_pairs
from plant.domain import ReachDomain
from plant.dynamics import PlantState
from plant.kinematics import quat_to_rotation
from plant.ranker_format import FEATURE_LAYOUT, N_FEATURES, feature_slice, path_features
from runtime.path_ranker import PathRanker, RankerLoadError
from runtime.planner import DlsPlan, PlanConfig
from tests.validation.test_cli import ffsm
from validation.plan_ranker import gather_labels, label_proposals

torch = pytest.importorskip("torch")
from training.plan_ranker import (  # noqa: E402
    Ranker,
    RankerFitConfig,
    coverage,
    export_ranker,
    fit_ranker,
    kept_score,
    load_labels,
)

CFG = EnvConfig()


def _pairs(n: int, seed: int) -> tuple[PlantState, np.ndarray, np.ndarray]:
    starts, targets = sample_pairs(n, seed, ReachDomain())
    return PlantState.at_rest(starts, CFG.base_position), targets.position, targets.direction


def _ranker_file(tmp_path: Path, seed: int = 0) -> tuple[Path, Ranker]:
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(1000, N_FEATURES)).astype(np.float32)
    model = Ranker(N_FEATURES, 16, x.mean(0), x.std(0)).eval()
    summary = {"pairs": 0, "held_out_coverage": {}}
    return export_ranker(model, tmp_path / "ranker.onnx", summary), model


def test_the_features_follow_their_layout_and_the_base_frame() -> None:
    """Moving and turning the base with the target about it leaves every feature as it was: the target
    enters in the base frame; the layout's blocks hold what they name."""
    state, tp, td = _pairs(3, 11)
    planner = DlsPlan(PlanConfig(seeds=2, via_seeds=3, seed=4))
    via, seeds = planner.draw_paths(state, tp, td)
    f = path_features(state, tp, td, via, seeds)
    assert f.shape == (3, 5, N_FEATURES) and f.dtype == np.float32
    block = {name: f[..., feature_slice(name)] for name, _, _ in FEATURE_LAYOUT}
    assert sum(b.shape[-1] for b in block.values()) == N_FEATURES
    np.testing.assert_allclose(block["via_offset"], (via - state.joint_angles[:, None]).astype(np.float32))
    np.testing.assert_array_equal(block["detour"][..., 0], [[0, 0, 1, 1, 1]] * 3)
    np.testing.assert_allclose(block["end_seed_cos"], np.cos(seeds), atol=1e-6)

    half = 0.4
    q = np.tile([np.cos(half), 0.3 * np.sin(half), -0.5 * np.sin(half), np.sqrt(0.66) * np.sin(half)], (3, 1))
    R = quat_to_rotation(q)
    shift = np.array([1.5, -2.0, 0.7])
    moved = PlantState(state.base_position + shift, q, state.joint_angles)
    tp_moved = np.einsum("nij,nj->ni", R, tp - state.base_position) + state.base_position + shift
    td_moved = np.einsum("nij,nj->ni", R, td)
    np.testing.assert_allclose(path_features(moved, tp_moved, td_moved, via, seeds), f, atol=1e-5)


def test_the_ranker_file_computes_what_the_network_does_and_refuses_what_is_not_one(tmp_path: Path) -> None:
    path, model = _ranker_file(tmp_path)
    ranker = PathRanker(path)
    x = np.random.default_rng(1).normal(size=(4, 9, N_FEATURES)).astype(np.float32)
    with torch.no_grad():
        expected = model(torch.as_tensor(x.reshape(-1, N_FEATURES))).numpy().reshape(4, 9)
    np.testing.assert_allclose(ranker(x), expected, rtol=1e-5, atol=1e-5)
    assert json.loads(ranker.metadata["ffsm.ranker_features"]) == [list(f) for f in FEATURE_LAYOUT]

    with pytest.raises(RankerLoadError, match="expected 'path-ranker'"):
        PathRanker(Path(__file__).resolve().parents[2] / "models" / "policy.onnx")
    (tmp_path / "cut.onnx").write_bytes(path.read_bytes()[:200])
    with pytest.raises(RankerLoadError, match="not a loadable ONNX model"):
        PathRanker(tmp_path / "cut.onnx")
    with pytest.raises(RankerLoadError, match="missing.onnx.*not found"):
        PathRanker(tmp_path / "missing.onnx")
    assert ranker.objective == "reach"
    timed = PathRanker(export_ranker(model, tmp_path / "time.onnx", {"objective": "time"}))
    assert timed.objective == "time" and timed.metadata["ffsm.ranker_objective"] == "time"
    with pytest.raises(RankerLoadError, match="ranker_objective is 'soon', expected one of"):
        PathRanker(export_ranker(model, tmp_path / "soon.onnx", {"objective": "soon"}))


def test_with_a_ranker_the_planner_keeps_the_proposals_it_ranks_best(tmp_path: Path) -> None:
    """From the same random pool as a planner without a ranker draws (``proposals`` times as many of
    each kind), the ranked planner keeps the best ``seeds`` straight and ``via_seeds`` detours."""
    path, _ = _ranker_file(tmp_path, seed=2)
    state, tp, td = _pairs(4, 12)
    ranked = DlsPlan(PlanConfig(seeds=2, via_seeds=3, seed=9, ranker=str(path), proposals=4))
    pool = DlsPlan(PlanConfig(seeds=8, via_seeds=12, seed=9))
    via, seeds = ranked.draw_paths(state, tp, td)
    all_via, all_seeds = pool.draw_paths(state, tp, td)
    logit = PathRanker(path)(path_features(state, tp, td, all_via, all_seeds))
    for i in range(4):
        for kind, (lo, hi), keep in (("straight", (0, 8), slice(0, 2)), ("detour", (8, 20), slice(2, 5))):
            best = np.sort(lo + np.argsort(-logit[i, lo:hi], kind="stable")[:keep.stop - keep.start])
            np.testing.assert_array_equal(via[i, keep], all_via[i, best], err_msg=kind)
            np.testing.assert_array_equal(seeds[i, keep], all_seeds[i, best], err_msg=kind)
    assert np.all(via[:, :2] == state.joint_angles[:, None])  # the straight ones stay straight
    # Ranking as many as it keeps changes nothing: the same plans, the same choice, command for command.
    one = DlsPlan(PlanConfig(seeds=2, via_seeds=3, seed=9, ranker=str(path), proposals=1))
    plain = DlsPlan(PlanConfig(seeds=2, via_seeds=3, seed=9))
    for a, b in zip(one.plan(state, tp, td), plain.plan(state, tp, td), strict=True):
        np.testing.assert_array_equal(a, b)


def test_labels_are_the_roll_outs_of_every_proposal_and_gathering_resumes(tmp_path: Path) -> None:
    planner = DlsPlan(PlanConfig(seeds=1, via_seeds=2, seed=3))
    state, tp, td = _pairs(2, 71000)
    labels = label_proposals(planner, state, tp, td)
    assert labels["features"].shape == (2, 3, N_FEATURES)
    np.testing.assert_array_equal(labels["success"], labels["score"] <= planner.config.horizon_steps)
    again = DlsPlan(PlanConfig(seeds=1, via_seeds=2, seed=3))
    via, seeds = again.draw_paths(state, tp, td)
    via, ends = again.plan_paths(state, tp, td, (via, seeds))
    np.testing.assert_array_equal(labels["score"], again.outcomes(state, tp, td, ends, via).score[:, 1:])

    small = {"chunk_pairs": 2, "seeds": 1, "via_seeds": 1}
    gather_labels(tmp_path / "a", 71000, 1, **small)
    gather_labels(tmp_path / "a", 71000, 2, **small)  # goes on from the chunk it holds
    gather_labels(tmp_path / "b", 71000, 2, **small)
    with np.load(tmp_path / "a" / "labels.npz") as a, np.load(tmp_path / "b" / "labels.npz") as b:
        assert int(a["chunks"]) == 2 and a["features"].shape == (4, 2, N_FEATURES)
        for k in ("features", "success", "score", "dls_limits_success"):
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    with pytest.raises(ValueError, match="holds labels of"):
        gather_labels(tmp_path / "a", 71000, 3, chunk_pairs=2, seeds=1, via_seeds=2)
    r = ffsm("ranker-data", "--out", str(tmp_path / "a"), "--seed", "71001", "--chunks", "3", "--chunk-pairs", "2",
             "--seeds", "1", "--via-seeds", "1", "--no-progress")
    assert r.returncode == 2 and "holds labels of" in r.stderr and "another folder" in r.stderr, r.stderr
    # another start set: its starts in the features, a file of its own (a random-start file refuses it)
    gather_labels(tmp_path / "c", 71000, 1, starts="near-collision", **small)
    with np.load(tmp_path / "c" / "labels.npz") as c:
        q0 = c["features"][:, 0, feature_slice("start_joint_angles")]
        from plant.batch import sample_starts

        expected = sample_starts(2, np.random.default_rng(71000), EnvConfig(start_set="near-collision"))
        np.testing.assert_allclose(q0, expected, atol=1e-6)  # float32 features
        assert np.abs(q0).max() > np.pi / 2  # near self-collision needs joints beyond ±π/2
    with pytest.raises(ValueError, match="holds labels of"):
        gather_labels(tmp_path / "a", 71000, 3, starts="near-collision", **small)


def test_coverage_is_what_keeping_the_ranked_proposals_would_reach() -> None:
    rng = np.random.default_rng(0)
    success = rng.random((200, 10)) < 0.2
    detour = np.tile(np.arange(10) >= 4, (200, 1))
    lim = rng.random(200) < 0.3
    perfect = coverage(success.astype(float), success, detour, lim, 1, 1)
    assert perfect == pytest.approx(float((success.any(1) | lim).mean()))
    worst = coverage(-success.astype(float), success, detour, lim, 1, 1)
    assert worst == pytest.approx(float((lim | (success & ~detour).all(1) | (success & detour).all(1)).mean()))
    assert coverage(rng.random((200, 10)), success, detour, lim, 4, 6) == perfect  # keeping all of them


def test_the_fit_learns_a_ranking_that_beats_random_proposals_on_held_out_pairs() -> None:
    """Labels where success depends on one feature: the fitted ranker keeps the successful proposals."""
    rng = np.random.default_rng(3)
    n, K = 800, 12
    x = rng.normal(size=(n, K, N_FEATURES)).astype(np.float32)
    x[..., -1] = (np.arange(K) >= 4).astype(np.float32)
    success = x[..., 5] > 1.2  # about 1 proposal in 9
    lim = np.zeros(n, bool)
    model, summary = fit_ranker({"features": x, "success": success, "dls_limits_success": lim},
                                RankerFitConfig(epochs=20, keep_straight=1, keep_detours=1))
    cov = summary["held_out_coverage"]
    assert cov["ranker"] >= cov["all"] - 0.08 and cov["ranker"] > cov["random"] + 0.3, cov


def test_kept_score_is_the_best_roll_out_among_the_kept_proposals() -> None:
    score = np.array([[30.0, 10.0, 50.0, 20.0, 40.0]])
    detour = np.array([[False, False, True, True, True]])
    rating = np.array([[2.0, 1.0, 0.0, -1.0, 3.0]])  # keeps straight 0, detour 4 (then 2)
    assert kept_score(rating, score, detour, 1, 1)[0] == 30.0
    assert kept_score(rating, score, detour, 2, 1)[0] == 10.0
    assert kept_score(rating, score, detour, 1, 2)[0] == 30.0
    assert kept_score(rating, score, detour, 0, 3)[0] == 20.0
    assert kept_score(-score, score, detour, 1, 1)[0] == 10.0


def test_the_time_objective_learns_which_proposals_reach_soonest() -> None:
    """Labels where the roll-out's steps depend on one feature: the time ranker keeps the fast proposals,
    far sooner than random ones and near the best of all; the reach ranker of the same labels cannot tell
    a fast success from a slow one."""
    rng = np.random.default_rng(5)
    n, K = 600, 12
    x = rng.normal(size=(n, K, N_FEATURES)).astype(np.float32)
    x[..., -1] = (np.arange(K) >= 4).astype(np.float32)
    score = np.exp(6.0 + 1.0 * x[..., 7])  # every proposal reaches; some far sooner
    labels = {"features": x, "success": np.ones((n, K), bool), "dls_limits_success": np.zeros(n, bool), "score": score}
    cfg = {"epochs": 15, "keep_straight": 1, "keep_detours": 1}
    _, timed = fit_ranker(labels, RankerFitConfig(objective="time", **cfg))
    _, reach = fit_ranker(labels, RankerFitConfig(**cfg))
    steps = timed["held_out_median_steps"]
    assert timed["objective"] == "time"
    assert steps["ranker"] < 0.6 * steps["random"] and steps["ranker"] < 1.25 * steps["all"], steps
    assert reach["held_out_median_steps"]["ranker"] > 0.9 * steps["random"], reach["held_out_median_steps"]
    geo = timed["held_out_geomean_steps"]
    assert geo["ranker"] < 0.6 * geo["random"] and geo["all"] <= geo["ranker"], geo
    assert not timed["keeps_every_straight"]  # 4 straight proposals per pair, 1 kept
    with pytest.raises(ValueError, match="time objective needs the labels' roll-out scores"):
        fit_ranker({k: v for k, v in labels.items() if k != "score"}, RankerFitConfig(objective="time"))
    with pytest.raises(ValueError, match="objective = 'soon'"):
        RankerFitConfig(objective="soon")


def test_the_summary_says_when_every_straight_proposal_is_kept() -> None:
    """Keeping all of a pair's straight proposals makes their ranking moot: the summary says so, and its
    geometric mean still separates the ranker from random proposals through the detours, where the
    median does not."""
    rng = np.random.default_rng(9)
    n, K = 400, 12
    x = rng.normal(size=(n, K, N_FEATURES)).astype(np.float32)
    x[..., -1] = (np.arange(K) >= 2).astype(np.float32)  # 2 straight, 10 detours
    score = np.where(np.arange(K) < 2, 500.0, 600.0 + np.exp(5.0 + 1.5 * x[..., 7]))
    score[: n // 4, :2] = 5000.0  # a quarter of the pairs need a detour
    labels = {"features": x, "success": score < 1000, "dls_limits_success": np.zeros(n, bool), "score": score}
    _, summary = fit_ranker(labels, RankerFitConfig(objective="time", epochs=15, keep_straight=2, keep_detours=1))
    assert summary["keeps_every_straight"]
    geo, med = summary["held_out_geomean_steps"], summary["held_out_median_steps"]
    assert geo["random"] - geo["ranker"] > 0.5 * (geo["random"] - geo["all"]) > 0, geo
    assert med["ranker"] == med["random"] == 500.0, med


def test_labels_of_mixed_files_are_refused(tmp_path: Path) -> None:
    x = np.zeros((2, 3, N_FEATURES), np.float32)
    common = {"features": x, "success": np.zeros((2, 3), bool), "dls_limits_success": np.zeros(2, bool)}
    np.savez(tmp_path / "a.npz", **common, score=np.ones((2, 3)))
    np.savez(tmp_path / "b.npz", **common)
    assert load_labels([tmp_path / "a.npz"])["score"].shape == (2, 3)
    assert "score" not in load_labels([tmp_path / "b.npz"])
    with pytest.raises(ValueError, match="some files hold roll-out scores and some do not"):
        load_labels([tmp_path / "a.npz", tmp_path / "b.npz"])


def test_the_commands_refuse_what_is_not_theirs(tmp_path: Path) -> None:
    (tmp_path / "not.npz").write_bytes(b"")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    for bad, msg in (("not.npz", "--data"), ("other.npz", "not ranker labels")):
        r = ffsm("fit-ranker", "--data", str(tmp_path / bad), "--out", str(tmp_path / "r.onnx"), "--no-progress")
        assert r.returncode == 2 and msg in r.stderr, r.stderr
    model = Path(__file__).resolve().parents[2] / "models" / "policy.onnx"
    r = ffsm("evaluate", "--targets", "random", "--episodes", "2", "--controller", "dls-plan",
             "--plan-ranker", str(model))
    assert r.returncode == 2 and "--plan-ranker" in r.stderr and "path-ranker" in r.stderr, r.stderr


def test_a_report_names_the_ranker_that_chose_its_plans(tmp_path: Path) -> None:
    """The campaign's summary records the ranker's sha256 beside the planner's settings, and the
    settings alone rebuild the planner (``ffsm view``'s replay)."""
    import hashlib

    from validation.campaign import CampaignOptions, options_for_replay, run_campaign

    path, _ = _ranker_file(tmp_path, seed=4)
    plan = PlanConfig(seeds=1, via_seeds=1, ranker=str(path), proposals=2)
    (s,), _ = run_campaign(CampaignOptions(scenarios=("paper",), controllers=("dls-plan",), plan=plan))
    assert s["plan_ranker_sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert options_for_replay(s)["plan"] == plan
    # moved elsewhere (another machine, a service's path): the shipped ranker where it is that file, else the path
    from runtime.path_ranker import shipped_ranker

    shipped = shipped_ranker()
    moved = s | {"plan": s["plan"] | {"ranker": "/elsewhere/path_ranker.onnx"},
                 "plan_ranker_sha256": hashlib.sha256(shipped.read_bytes()).hexdigest()}
    assert options_for_replay(moved)["plan"].ranker == str(shipped)
    assert options_for_replay(moved | {"plan_ranker_sha256": "0" * 64})["plan"].ranker == "/elsewhere/path_ranker.onnx"
    assert options_for_replay(s | {"plan": s["plan"] | {"ranker": str(shipped)}})["plan"].ranker == str(shipped)


def test_the_shipped_ranker_rates_the_proposals_that_reach_the_target_above_those_that_do_not() -> None:
    """On pairs of a seed its labels never used, every proposal planned and rolled out in full: a
    proposal that reaches the target outranks one that does not far more often than by chance (0.5);
    the file was fitted to the features :func:`path_features` builds now (it measured 0.87 here)."""
    from runtime.path_ranker import shipped_ranker

    state, tp, td = _pairs(12, 90001)
    labels = label_proposals(DlsPlan(PlanConfig(seeds=2, via_seeds=10, seed=5)), state, tp, td)
    logit = PathRanker(shipped_ranker())(labels["features"])
    reach = labels["success"]
    assert 0.2 < reach.mean() < 0.8  # both kinds are there to compare
    auc = float((logit[reach][:, None] > logit[~reach][None, :]).mean())
    assert auc > 0.75, auc
