"""``dls-plan``: ``dls-limits`` after a joint path planned with the base's motion."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from plant.batch import EnvConfig, ManipulatorBatch
from plant.controllers import LimitsConfig
from plant.domain import DEFAULT_DOMAIN
from plant.dynamics import PlantState, kinematics, step
from plant.kinematics import attitude_change
from plant.potential import task_errors
from runtime.planner import DlsPlan, PlanConfig, Rollouts, roll_out, rollout_scores
from tests.plant.test_env import contact_at_its_own_tip_pose
from tests.validation.test_cli import ffsm
from training.evaluate import held_out_pairs, run_episodes
from validation.baselines import DlsLimits
from validation.campaign import CampaignOptions, options_for_replay, replay_settings
from validation.pipeline import make_controller, make_rate_policy

CFG = EnvConfig()


def _start_state(q: np.ndarray) -> PlantState:
    return PlantState.at_rest(q, CFG.base_position)


def test_without_seeds_it_is_dls_limits_command_for_command() -> None:
    env = ManipulatorBatch(6, CFG, seed=3)
    obs = env.reset()
    plan, plain = DlsPlan(PlanConfig(seeds=0)), DlsLimits()
    for _ in range(30):
        a = plan(obs)
        np.testing.assert_array_equal(a, plain(obs))
        obs, *_ = env.step(a)


def test_the_planned_path_ends_where_the_plant_ends_it() -> None:
    """The planner's coarse simulation of a path against the plant stepped at the control rate under
    the controller's commands along it: under zero momentum the base's motion depends on the path,
    not on its speed or its steps."""
    rng = np.random.default_rng(5)
    q0 = rng.uniform(-1.2, 1.2, (4, 7))
    q1 = q0 + rng.uniform(-1.0, 1.0, (4, 7))
    plan = DlsPlan()
    end = plan.path_end(_start_state(q0), q1)
    state, arm = _start_state(q0), None
    steps = plan._steps_of(q0, q1)
    tp, td = np.zeros((4, 3)), np.tile([0.0, 1.0, 0.0], (4, 1))  # not used along the path
    for t in range(int(steps.max())):
        rates = np.where((t < steps)[:, None], plan._rates(state, tp, td, q0, q1, steps, np.full(4, t)), 0.0)
        assert np.abs(rates).max() <= plan.limits.dls.qdot_max + 1e-12
        state, arm = step(state, rates, CFG.dt, arm_start=arm)
    np.testing.assert_allclose(state.joint_angles, q1, atol=1e-9)
    np.testing.assert_allclose(end.joint_angles, q1, atol=1e-12)
    turned = np.abs(state.base_quaternion_wxyz - [1.0, 0.0, 0.0, 0.0]).max()
    assert turned > 1e-3, "these paths turn the base"
    np.testing.assert_allclose(end.base_quaternion_wxyz, state.base_quaternion_wxyz, atol=1e-6)
    np.testing.assert_allclose(end.base_position, state.base_position, atol=1e-6)


def test_the_path_ends_reach_the_target_from_the_moved_base() -> None:
    starts, targets = held_out_pairs(3, 41, DEFAULT_DOMAIN, CFG)
    plan = DlsPlan(PlanConfig(seeds=3))
    state = _start_state(starts)
    ends = plan.plan_ends(state, targets.position, targets.direction)
    assert ends.shape == (3, 3, 7)
    lower, upper = plan.params.joint_limits
    assert np.all(ends >= lower + plan.limits.joint_margin) and np.all(ends <= upper - plan.limits.joint_margin)
    rep = np.repeat(np.arange(3), 3)
    kin = kinematics(plan.path_end(state.take(rep), ends.reshape(9, 7)))
    d_et, a_et = task_errors(kin.ee_position, kin.ee_direction, targets.position[rep], targets.direction[rep])
    # the IK converges for most seeds (a path's end that the arm cannot hold a pose at is left to the rollout)
    assert np.median(d_et) < 0.01 and np.median(np.rad2deg(a_et)) < 0.5
    # and the base's motion matters: the same joint angles with the base left at its start miss by more
    still = kinematics(_start_state(ends.reshape(9, 7)))
    d_still, _ = task_errors(still.ee_position, still.ee_direction, targets.position[rep], targets.direction[rep])
    assert np.median(d_still) > 5 * np.median(d_et)


def test_a_via_path_passes_its_via_point_and_ends_where_the_plant_ends_it() -> None:
    """A path through a via point, commanded at the control rate, passes the via point and ends at its end
    in the state the planner's simulation of both segments gives; the detour turns the base otherwise
    than the straight path to the same end."""
    rng = np.random.default_rng(6)
    q0 = rng.uniform(-1.2, 1.2, (4, 7))
    via, q1 = q0 + rng.uniform(-1.0, 1.0, (4, 7)), q0 + rng.uniform(-1.0, 1.0, (4, 7))
    plan = DlsPlan()
    start = _start_state(q0)
    planned = plan.path_end(plan.path_end(start, via), q1)
    straight = plan.path_end(start, q1)
    via_steps = plan._steps_of(q0, via)
    path_steps = via_steps + plan._steps_of(via, q1)
    tp, td = np.zeros((4, 3)), np.tile([0.0, 1.0, 0.0], (4, 1))  # not used along the path
    state, arm = start, None
    for t in range(int(path_steps.max())):
        calls = np.full(4, t)
        rates = np.where((t < path_steps)[:, None],
                         plan._rates(state, tp, td, *plan._segment(q0, via, q1, via_steps, path_steps, calls)), 0.0)
        assert np.abs(rates).max() <= plan.limits.dls.qdot_max + 1e-12
        state, arm = step(state, rates, CFG.dt, arm_start=arm)
        at_via = t + 1 == via_steps
        np.testing.assert_allclose(state.joint_angles[at_via], via[at_via], atol=1e-9)
    np.testing.assert_allclose(state.joint_angles, q1, atol=1e-9)
    np.testing.assert_allclose(planned.base_quaternion_wxyz, state.base_quaternion_wxyz, atol=1e-6)
    np.testing.assert_allclose(planned.base_position, state.base_position, atol=1e-6)
    detour = attitude_change(straight.base_quaternion_wxyz, planned.base_quaternion_wxyz)
    assert detour.min() > 1e-3, "the same joint angles, another base attitude"


def test_via_plans_start_straight_to_a_via_point_near_the_start_and_reach_the_target_from_there() -> None:
    starts, targets = held_out_pairs(3, 41, DEFAULT_DOMAIN, CFG)
    plan = DlsPlan(PlanConfig(seeds=2, via_seeds=3, via_spread=0.5))
    state = _start_state(starts)
    vias, ends = plan.plan_paths(state, targets.position, targets.direction)
    assert vias.shape == ends.shape == (3, 5, 7)
    np.testing.assert_array_equal(vias[:, :2], np.repeat(starts[:, None], 2, axis=1))  # the straight ones
    lower, upper = plan.params.joint_limits
    margin = plan.limits.joint_margin
    moved = np.abs(vias[:, 2:] - starts[:, None])
    assert moved.max() <= 0.5 + 1e-12 and np.all(moved.max(axis=-1) > 0.1)
    assert np.all(vias >= lower + margin - 1e-12) and np.all(vias <= upper - margin + 1e-12)
    rep = np.repeat(np.arange(3), 3)
    kin = kinematics(plan.path_end(plan.path_end(state.take(rep), vias[:, 2:].reshape(9, 7)), ends[:, 2:].reshape(9, 7)))
    d_et, a_et = task_errors(kin.ee_position, kin.ee_direction, targets.position[rep], targets.direction[rep])
    assert np.median(d_et) < 0.01 and np.median(np.rad2deg(a_et)) < 0.5
    # the via paths are rolled out as candidates beside the straight ones, which they leave as they were
    found = plan.outcomes(state, targets.position, targets.direction, ends, vias)
    assert found.score.shape == (3, 6)
    straight = plan.outcomes(state, targets.position, targets.direction, ends)
    np.testing.assert_array_equal(found.score[:, :3], straight.score[:, :3])
    assert not np.array_equal(found.score[:, 3:], straight.score[:, 3:])


def test_a_run_follows_its_chosen_via_path_as_its_rollout_did() -> None:
    """With via plans only, the run on the plant is the chosen candidate's rollout: it succeeds at the step
    the rollout scored, where that is a success."""
    starts, targets = held_out_pairs(4, 47, DEFAULT_DOMAIN, CFG)
    plan = DlsPlan(PlanConfig(seeds=0, via_seeds=2, horizon_steps=2500))
    res = run_episodes(lambda o: plan(np.asarray(o, float)), starts, CFG, 2500, targets=targets)
    steps = np.array([r["steps"] if r["success"] else np.inf for r in res.records])
    finite = np.isfinite(plan.score) & (plan.score <= 2500)
    assert (finite & (plan.via_steps > 0)).any(), "some run succeeds on a via path"
    np.testing.assert_allclose(steps[finite], plan.score[finite], atol=1)
    assert np.all(np.isinf(steps[~finite]))


def test_a_plan_adopted_from_another_planner_flies_as_the_planners_own() -> None:
    """What the service's worker processes hand back (``run_plan``) and its sessions' planners fly
    (``adopt``): command for command the run of the planner that planned it, through its via point, its
    path's end and dls-limits after; ``run_plan`` of a run not planned is refused."""
    starts, targets = held_out_pairs(3, 47, DEFAULT_DOMAIN, CFG)
    cfg = PlanConfig(seeds=1, via_seeds=2, horizon_steps=2500)
    for i in range(3):
        env = ManipulatorBatch(1, CFG, seed=i)
        obs = env.reset(joint_angles=starts[i:i + 1], target_position=targets.position[i:i + 1],
                        target_direction=targets.direction[i:i + 1])
        planner, flier = DlsPlan(cfg), DlsPlan(cfg)
        with pytest.raises(ValueError, match="run 0 has no plan"):
            planner.run_plan(0)
        (summary,) = planner.prepare(obs)
        assert flier.adopt(planner.run_plan(0)) == summary and summary.planned
        for _ in range(int(planner.path_steps[0]) + 20):
            a = planner(obs)
            np.testing.assert_array_equal(flier(obs), a)
            obs, *_ = env.step(a)


def test_a_runs_plan_is_the_same_alone_as_in_any_batch() -> None:
    """Each run draws its proposals from its own stream, seeded by the planner's seed, its start and its
    target, and simulates each path in its own steps: planned alone, in a batch in any order, or by a planner
    that has planned other runs before, it gets the same plan to the bit (with the shipped path ranker rating
    them, so its batched inference too); a start
    that differs below the stream's rounding draws the same proposals; another seed draws others."""
    from runtime.planner import run_stream

    starts, targets = held_out_pairs(8, 48, DEFAULT_DOMAIN, CFG)
    ranker = str(Path(__file__).resolve().parents[2] / "models" / "path_ranker.onnx")
    cfg = PlanConfig(seeds=2, via_seeds=2, horizon_steps=600, ranker=ranker, proposals=2)
    state, tp, td = _start_state(starts), targets.position, targets.direction
    used = DlsPlan(cfg)
    used.plan(state.take([2, 0]), tp[[2, 0]], td[[2, 0]])
    order = [1, 2, 0, 7, 3, 6, 5, 4]  # rows whose paths take other numbers of simulation steps than their batch's
    batch = used.plan(state.take(order), tp[order], td[order])
    for row, i in enumerate(order):
        alone = DlsPlan(cfg).plan(state.take([i]), tp[[i]], td[[i]])
        for a, b, name in zip(alone, batch, ("via", "goal", "score"), strict=True):
            np.testing.assert_array_equal(a[0], b[row], err_msg=f"run {i}: {name}")
    plan = DlsPlan(cfg)
    via, seeds = plan.draw_paths(state, tp, td)
    nudged = PlantState(state.base_position, state.base_quaternion_wxyz, state.joint_angles + 1e-13)
    nudged_via, nudged_seeds = plan.draw_paths(nudged, tp, td)
    np.testing.assert_array_equal(nudged_seeds, seeds)
    np.testing.assert_allclose(nudged_via, via, rtol=0, atol=1e-12)  # via points: the (nudged) start moved
    other = DlsPlan(PlanConfig(seeds=2, via_seeds=2, seed=1)).draw_paths(state, tp, td)
    assert not np.allclose(other[1], DlsPlan(PlanConfig(seeds=2, via_seeds=2)).draw_paths(state, tp, td)[1])
    a, b = (run_stream(0, state.take([0]), tp[0], td[0]).uniform(size=4) for _ in range(2))
    np.testing.assert_array_equal(a, b)


def test_it_follows_the_candidate_that_succeeds_soonest() -> None:
    """The chosen plan's rollout score against the run it then makes on the plant."""
    starts, targets = held_out_pairs(6, 43, DEFAULT_DOMAIN, CFG)
    plan = DlsPlan(PlanConfig(seeds=2, horizon_steps=2500))
    res = run_episodes(lambda o: plan(np.asarray(o, float)), starts, CFG, 2500, targets=targets)
    steps = np.array([r["steps"] if r["success"] else np.inf for r in res.records])
    assert not any(r["self_collision"] for r in res.records)
    finite = np.isfinite(plan.score) & (plan.score <= 2500)
    assert finite.any()
    np.testing.assert_allclose(steps[finite], plan.score[finite], atol=1)  # the run is the rollout
    assert np.all(np.isinf(steps[~finite]))
    # and against dls-limits alone on the same pairs: never later where both succeed, never fails where it succeeds
    alone = np.array([r["steps"] if r["success"] else np.inf
                      for r in run_episodes(DlsLimits(), starts, CFG, 2500, targets=targets).records])
    assert np.all(steps <= alone + 1)
    assert plan.path_steps.max() > 0, "some run takes a path"


def test_runs_at_the_target_are_not_planned(monkeypatch: pytest.MonkeyPatch) -> None:
    plan = DlsPlan(PlanConfig(seeds=1, horizon_steps=2))
    seen: list[int] = []
    original = plan.plan
    monkeypatch.setattr(plan, "plan", lambda s, tp, td: (seen.append(len(tp)), original(s, tp, td))[1])
    env = ManipulatorBatch(3, CFG)
    obs = env.reset()
    at_target = obs.copy()
    env2 = ManipulatorBatch(1, CFG)
    q = env.state.joint_angles[0]
    kin = kinematics(_start_state(q[None]))
    at = env2.reset(joint_angles=q[None], target_position=kin.ee_position, target_direction=kin.ee_direction)
    at_target[0] = at[0]
    plan(at_target)
    assert seen == [2]
    assert plan.path_steps[0] == 0 and plan.planned.all()


def test_a_run_at_the_target_leaves_its_path_for_dls_limits() -> None:
    """Past the target the path was never rolled out: the run converges with dls-limits instead."""
    q = ManipulatorBatch(1, CFG, seed=4).sample_starts(1)
    kin = kinematics(_start_state(q))
    at = ManipulatorBatch(1, CFG).reset(joint_angles=q, target_position=kin.ee_position,
                                        target_direction=kin.ee_direction)
    plan = DlsPlan(PlanConfig(seeds=1))
    plan._start(1)
    plan.planned[:], plan.origin[:], plan.goal[:] = True, q - 0.1, q + 0.5
    plan.path_steps[:], plan.calls[:] = 200, 22  # on its way along a path through the target
    a = plan(at)
    assert plan.path_steps[0] == 22
    np.testing.assert_array_equal(a, DlsLimits()(at))


def test_named_runs_keep_their_path_when_others_drop_out() -> None:
    plan = DlsPlan(PlanConfig(seeds=1, horizon_steps=5))
    env = ManipulatorBatch(4, CFG, seed=2)
    obs = env.reset()
    plan.follow(np.arange(4))
    plan(obs)
    goal = plan.goal.copy()
    keep = np.array([1, 3])
    plan.follow(keep)
    plan(obs[keep])
    np.testing.assert_array_equal(plan.goal, goal)  # no replan
    np.testing.assert_array_equal(plan.calls, [1, 2, 1, 2])
    plan.follow(np.array([0, 1]))
    with pytest.raises(ValueError, match="follow: 2 runs named for 3 observation rows"):
        plan(obs[:3])


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"seeds": -1}, "seeds = -1"), ({"via_seeds": -2}, "via_seeds = -2 \\(must be >= 0\\)"),
    ({"via_spread": 0.0}, "via_spread = 0.0 \\(must be > 0\\)"), ({"iterations": 0}, "iterations = 0"), ({"ik_step": 0.0}, "ik_step"),
    ({"substep": -0.1}, "substep"), ({"horizon_steps": 0}, "horizon_steps"),
    ({"objective": "stillest"}, "objective = 'stillest' \\(must be one of \\('time', 'base-turn'\\)\\)"),
    ({"max_base_turn": 0.0}, "max_base_turn = 0.0 \\(must be None or in \\(0, pi\\] rad\\)"),
    ({"max_base_turn": 4.0}, "max_base_turn = 4.0"), ({"seed": -1}, "seed = -1 \\(must be >= 0\\)"),
])
def test_bad_settings_are_refused(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        PlanConfig(**kwargs)


def test_ffsm_validate_and_evaluate_run_it(tmp_path: Path) -> None:
    assert make_rate_policy("dls-plan").limits == LimitsConfig()
    out = tmp_path / "rt.json"
    res = ffsm("validate", "--scenario", "random-targets", "--controller", "dls-plan", "--runs", "2", "--max-steps",
               "40", "--min-success-rate", "0", "--json", str(out))
    assert res.returncode == 0, res.stderr
    assert [s["controller"] for s in json.loads(out.read_text())["scenarios"]] == ["dls-plan"]
    res = ffsm("evaluate", "--controller", "dls-plan", "--episodes", "2", "--max-steps", "20")
    assert res.returncode == 0 and "the classical controller dls-plan" in res.stdout, res.stderr
    # not among --targets random's defaults (it rolls out on the plant model), but run when named
    res = ffsm("evaluate", "--targets", "random", "--controller", "dls-plan", "--controller", "dls-limits",
               "--episodes", "2", "--max-steps", "20", "--json", str(tmp_path / "raw.json"))
    assert res.returncode == 0, res.stderr
    assert list(json.loads((tmp_path / "raw.json").read_text())["controllers"]) == ["dls-plan", "dls-limits"]


def test_the_plan_settings_reach_the_planner_its_records_and_a_replay(tmp_path: Path) -> None:
    """``--plan-seeds K``, ``--plan-via-seeds``, ``--plan-via-spread``, ``--plan-objective``, ``--plan-max-base-turn``
    and ``--plan-rng-seed`` set the :class:`PlanConfig` of the planner that runs (raw
    and behind the runtime), the evaluation and the validation report record it, ``ffsm view`` replays
    with it; with 0 plans the raw records are ``dls-limits``' to the step."""
    settings = PlanConfig(seeds=3, via_seeds=2, via_spread=0.7, objective="base-turn", max_base_turn=0.2)
    assert make_rate_policy("dls-plan", plan=settings).config == settings
    assert make_rate_policy("dls-plan").config == PlanConfig()
    assert make_controller("dls-plan", plan=settings).controller.policy.rate_policy.config == settings
    assert options_for_replay(replay_settings(CampaignOptions(plan=settings)))["plan"] == settings
    runs = {}
    for name, extra in (("dls-plan", ["--plan-seeds", "0"]), ("dls-limits", [])):
        out = tmp_path / f"{name}.json"
        res = ffsm("evaluate", "--controller", name, *extra, "--starts", "near-collision", "--episodes", "3",
                   "--max-steps", "60", "--json", str(out))
        assert res.returncode == 0, res.stderr
        runs[name] = json.loads(out.read_text()) | {"stdout": res.stdout}
    assert runs["dls-plan"]["plan"]["seeds"] == 0 and "plan" not in runs["dls-limits"]
    assert "dls-plan (0 plans per run, plan objective time)" in runs["dls-plan"]["stdout"]
    assert runs["dls-plan"]["records"] == runs["dls-limits"]["records"]
    out = tmp_path / "rt.json"
    res = ffsm("validate", "--scenario", "random", "--controller", "dls-plan", "--plan-seeds", "1",
               "--plan-via-seeds", "1", "--plan-via-spread", "0.5", "--plan-objective", "base-turn",
               "--plan-max-base-turn", "4", "--plan-rng-seed", "7", "--runs", "1", "--max-steps", "30",
               "--min-success-rate", "0", "--json", str(out))
    assert res.returncode == 0, res.stderr
    recorded = json.loads(out.read_text())["scenarios"][0]["plan"]
    assert PlanConfig(**recorded) == PlanConfig(seeds=1, via_seeds=1, via_spread=0.5, objective="base-turn",
                                                max_base_turn=math.radians(4), seed=7)
    res = ffsm("evaluate", "--controller", "dls-plan", "--plan-seeds", "1", "--plan-max-base-turn", "4",
               "--plan-via-seeds", "2", "--episodes", "1", "--max-steps", "20", "--json", str(out))
    assert res.returncode == 0, res.stderr
    assert "(1 plans per run and 2 through a via point, plan objective time, base turn <= 4 deg)" in res.stdout
    assert json.loads(out.read_text())["plan"]["max_base_turn"] == pytest.approx(math.radians(4))
    assert json.loads(out.read_text())["plan"]["via_seeds"] == 2


def test_a_rollouts_base_turn_is_the_plants_where_the_candidate_ends() -> None:
    """``Rollouts.base_turn`` and ``peak_turn`` against the plant stepped on its own: at the horizon for a candidate that
    never gets there, at its success step for one that does (the target: where the same rates take the
    tip in 40 steps, which for the arm that does not move is where it starts: a success at once, no turn)."""
    rng = np.random.default_rng(11)
    q0 = rng.uniform(-1.0, 1.0, (3, 7))
    rates = np.tile(rng.uniform(-0.15, 0.15, (1, 7)), (3, 1))
    rates[2] = 0.0
    start = _start_state(q0)
    states = [start]
    for _ in range(60):
        states.append(step(states[-1], rates, CFG.dt)[0])
    kin = kinematics(states[40])
    tip, pointing = kin.ee_position.copy(), kin.ee_direction.copy()
    far = np.tile([5.0, 5.0, 5.0], (3, 1))  # out of reach: ends at the horizon
    for target, horizon in ((far, 60), (tip, 200)):
        found = roll_out(start, target, pointing, 1, lambda s, tp, td, h, rows: rates[rows], CFG, horizon)
        assert np.all(np.isfinite(found.score)), "no candidate collides here"
        end = np.minimum(found.score, horizon).astype(int)
        expected = np.array([attitude_change(start.base_quaternion_wxyz[i], states[end[i]].base_quaternion_wxyz[i])
                             for i in range(3)])
        np.testing.assert_allclose(found.base_turn, expected, atol=1e-9)
        assert found.base_turn[2] == 0.0 and found.base_turn[:2].min() > 1e-4
        farthest = np.array([max(attitude_change(start.base_quaternion_wxyz[i], states[k].base_quaternion_wxyz[i])
                                 for k in range(1, end[i] + 1)) for i in range(3)])
        np.testing.assert_allclose(found.peak_turn, farthest, atol=1e-9)
    assert np.all(found.score[:2] <= 40), "the moving arms met the target on the way"
    assert found.score[2] == 1, "the still arm starts at its target"


def test_the_base_turn_objective_follows_the_stillest_success() -> None:
    """Among the same candidates, ``base-turn`` follows the success that has turned the base least (where
    one succeeds; else the candidate ``time`` follows), and the runs it makes succeed where ``time``'s do."""
    starts, targets = held_out_pairs(6, 43, DEFAULT_DOMAIN, CFG)
    soonest, stillest = (DlsPlan(PlanConfig(seeds=3, horizon_steps=2500, objective=o)) for o in ("time", "base-turn"))
    state = PlantState.at_rest(starts, CFG.base_position)
    ends = soonest.plan_ends(state, targets.position, targets.direction)
    found = soonest.outcomes(state, targets.position, targets.direction, ends)
    by_time, by_turn = soonest.choose(found), stillest.choose(found)
    rows = np.arange(len(starts))
    succeeds = found.score <= 2500
    some = succeeds.any(axis=1)
    assert some.sum() >= 4 and (found.base_turn[succeeds].max() > 0)
    least = np.where(succeeds, found.base_turn, np.inf).min(axis=1)
    np.testing.assert_array_equal(found.base_turn[rows, by_turn][some], least[some])
    assert np.all(succeeds[rows, by_turn][some])
    assert np.all(found.base_turn[rows, by_turn][some] <= found.base_turn[rows, by_time][some])
    np.testing.assert_array_equal(by_turn[~some], by_time[~some])
    bound = float(np.median(found.peak_turn[succeeds]))
    bounded = DlsPlan(PlanConfig(seeds=3, horizon_steps=2500, max_base_turn=bound)).choose(found)
    within = succeeds & (found.peak_turn <= bound)
    ok = within.any(axis=1)
    assert ok.any() and (some & ~ok).any(), "the bound keeps some runs' successes and none of others'"
    np.testing.assert_array_equal(found.score[rows, bounded][ok], np.where(within, found.score, np.inf).min(axis=1)[ok])
    least = np.where(succeeds, found.peak_turn, np.inf).min(axis=1)
    np.testing.assert_array_equal(found.peak_turn[rows, bounded][some & ~ok], least[some & ~ok])
    np.testing.assert_array_equal(bounded[~some], by_time[~some])
    runs = {name: run_episodes(lambda o, p=p: p(np.asarray(o, float)), starts, CFG, 2500, targets=targets)
            for name, p in (("time", DlsPlan(PlanConfig(seeds=3, horizon_steps=2500))),
                            ("base-turn", DlsPlan(PlanConfig(seeds=3, horizon_steps=2500, objective="base-turn"))))}
    assert [r["success"] for r in runs["time"].records] == [r["success"] for r in runs["base-turn"].records]
    assert [r["success"] for r in runs["time"].records] == list(some)


def test_a_base_turn_bound_chooses_within_it_then_the_least_turn_then_the_closest() -> None:
    """The choice among the same candidates with and without a bound, one rule per row: the objective
    among the successes that stay within the bound on the way; where none is within, the success that
    turns the base least on the way; where none succeeds, the closest; ties to the first (``dls-limits``
    itself). The last row turns as far at its end on every candidate but not on the way."""
    h = 3000
    turn = np.array([[0.1, 0.3, 0.05], [0.3, 0.25, 0.4], [0.0, 0.1, 0.2], [0.1, 0.1, 0.1], [0.1, 0.1, 0.1]])
    peak = turn.copy()
    peak[4] = 0.1, 0.3, 0.15  # the last row: the same turns at the end, not on the way
    found = Rollouts(score=np.array([[100.0, 50.0, 80.0], [100.0, 50.0, 80.0], [np.inf, h + 6.0, h + 3.0],
                                     [100.0, 100.0, 100.0], [100.0, 50.0, 80.0]]), base_turn=turn, peak_turn=peak)
    expected = {("time", None): [1, 1, 2, 0, 1], ("base-turn", None): [2, 1, 2, 0, 0],
                ("time", 0.2): [2, 1, 2, 0, 2], ("base-turn", 0.2): [2, 1, 2, 0, 0],
                ("time", 0.35): [1, 1, 2, 0, 1], ("base-turn", 0.35): [2, 1, 2, 0, 0],
                ("time", 0.27): [2, 1, 2, 0, 2]}
    for (objective, bound), rows in expected.items():
        plan = DlsPlan(PlanConfig(objective=objective, max_base_turn=bound, horizon_steps=h))
        np.testing.assert_array_equal(plan.choose(found), rows, err_msg=f"{objective}, bound {bound}")


def test_reaching_the_target_in_contact_is_scored_a_collision_and_counted_one():
    """A candidate that meets the success criterion in contact is no success: the roll-outs score it
    ``inf`` (so neither planner follows it) and the raw evaluation counts a collision."""
    q, tip, pointing = contact_at_its_own_tip_pose()
    start = PlantState.at_rest(q, np.array([EnvConfig().base_position]))
    score = rollout_scores(start, tip, pointing, 1, lambda s, tp, td, h, rows: np.zeros((1, 7)), EnvConfig(), 10)
    assert np.isinf(score[0])
    at_tip = EnvConfig(target_position=tuple(tip[0]), target_direction=tuple(pointing[0]))
    result = run_episodes(lambda obs: np.zeros((len(obs), 7)), q, at_tip, 10)
    assert result.records[0]["self_collision"] and not result.records[0]["success"]


def _via_candidates(n: int, seed: int, horizon: int = 1200, **config: object) -> tuple[DlsPlan, PlantState, object,
                                                                                      np.ndarray, np.ndarray]:
    starts, targets = held_out_pairs(n, seed, DEFAULT_DOMAIN, CFG)
    plan = DlsPlan(PlanConfig(seeds=3, via_seeds=3, horizon_steps=horizon, **config))
    state = _start_state(starts)
    vias, ends = plan.plan_paths(state, targets.position, targets.direction)
    return plan, state, targets, vias, ends


def test_a_candidate_rolled_out_among_others_finds_what_it_finds_alone() -> None:
    """The roll-outs drop each candidate from the simulation when it ends (success, contact); the ones
    that go on, and what each found, are those of the candidate rolled out on its own."""
    plan, state, targets, vias, ends = _via_candidates(3, 43)
    together = plan.outcomes(state, targets.position, targets.direction, ends, vias)
    steps = together.score[np.isfinite(together.score)]
    assert np.unique(np.minimum(steps, plan.config.horizon_steps + 1)).size > 3, "candidates end at many steps"
    assert (together.score > plan.config.horizon_steps).any(), "and some never end"
    for i in range(3):
        for k in range(ends.shape[1]):
            alone = plan.outcomes(state.take([i]), targets.position[[i]], targets.direction[[i]], ends[[i]][:, [k]],
                                  vias[[i]][:, [k]])
            for field in ("score", "base_turn", "peak_turn"):
                assert getattr(alone, field)[0, 1] == getattr(together, field)[i, k + 1], (i, k, field)


@pytest.mark.parametrize("bound_deg", [None, 8.0])
def test_roll_outs_cut_short_at_the_first_success_choose_what_the_full_ones_choose(bound_deg: float | None) -> None:
    """With the ``time`` objective ``dls-plan`` stops a run's candidates at its first success (within the
    base-turn bound): the candidate it follows and its score are those of the full roll-outs, the
    candidates cut short score as no success, and a run where nothing succeeds is rolled out in full."""
    bound = None if bound_deg is None else math.radians(bound_deg)
    plan, state, targets, vias, ends = _via_candidates(8, 48, max_base_turn=bound)
    full = plan.outcomes(state, targets.position, targets.direction, ends, vias)
    cut = plan.outcomes(state, targets.position, targets.direction, ends, vias, first_success=True)
    rows = np.arange(8)
    np.testing.assert_array_equal(plan.choose(cut), plan.choose(full))
    np.testing.assert_array_equal(cut.score[rows, plan.choose(cut)], full.score[rows, plan.choose(full)])
    horizon = plan.config.horizon_steps
    won = (full.score <= horizon) & (True if bound is None else full.peak_turn <= bound)
    soonest = np.where(won, full.score, np.inf).min(axis=1)
    assert np.isfinite(soonest).sum() >= 2 and (~np.isfinite(soonest)).sum() >= 2, "runs of both kinds"
    later = (full.score > soonest[:, None]) & np.isfinite(full.score)
    assert later.any(), "some candidates succeed or time out later than the soonest success"
    assert np.all(cut.score[later] > horizon), "cut short: not a success"
    untouched = ~np.isfinite(soonest)[:, None] | (full.score <= soonest[:, None])
    np.testing.assert_array_equal(cut.score[untouched], full.score[untouched])
    collides = np.isfinite(soonest)[:, None] & ~np.isfinite(full.score)  # before the soonest success, or cut short
    assert np.all(~np.isfinite(cut.score[collides]) | (cut.score[collides] > horizon))
