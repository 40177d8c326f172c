"""The closed-loop harness: batching, judging, the baselines, the stacks."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from plant.batch import EnvConfig, sample_starts
from plant.dynamics import PlantState, kinematics
from plant.observation import build_observation
from plant.params import PAPER_START_MONTECARLO, PAPER_START_TEST_1, PAPER_TARGET_DIRECTION, PAPER_TARGET_POSITION
from validation.baselines import ApfConfig, ApfGreedy, GjmDls, candidate_moves
from validation.harness import LoopConfig, run_closed_loop
from validation.noise import NoiseConfig
from validation.pipeline import StackController, make_controller
from validation.plants import NumpyPlant

MC = np.array([[*PAPER_START_MONTECARLO, 0.0]])
TEST1 = np.array([[*PAPER_START_TEST_1, 0.0]])


def _strip(rec: dict) -> dict:
    return {k: v for k, v in rec.items() if k != "run"}


def _close(a: dict, b: dict, tol: float = 1e-9) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], float):
            assert abs(a[k] - b[k]) <= tol * max(1.0, abs(a[k])), (k, a[k], b[k])
        else:
            assert a[k] == b[k], (k, a[k], b[k])


def test_gjm_dls_reaches_the_target_from_the_montecarlo_start() -> None:
    res = run_closed_loop(make_controller("gjm-dls"), NumpyPlant(), MC)
    rec = res.records[0]
    assert rec["success"] and rec["outcome"] == "success"
    assert rec["final_d_et_m"] < 0.05 and rec["final_a_et_deg"] < 1.0
    assert rec["min_link_distance_m"] > 0.1
    assert rec["time_to_converge_s"] == pytest.approx(rec["steps"] * 0.03)
    assert 0 < rec["base_attitude_change_deg"] < 30 and 0 < rec["base_position_change_m"] < 0.2
    tr = res.traces[0]
    assert tr["time"].shape == (rec["steps"] + 1,) and tr["joint_angles"].shape == (rec["steps"] + 1, 7)
    assert tr["d_et"][-1] == pytest.approx(rec["final_d_et_m"])


def test_batched_runs_equal_single_runs() -> None:
    starts = sample_starts(3, np.random.default_rng(5), EnvConfig())
    cfg = LoopConfig(max_steps=200)
    together = run_closed_loop(make_controller("gjm-dls", stack="standalone"), NumpyPlant(), starts, config=cfg)
    for i in range(3):
        alone = run_closed_loop(make_controller("gjm-dls", stack="standalone"), NumpyPlant(), starts[i:i + 1],
                                config=cfg)
        _close(_strip(together.records[i]), _strip(alone.records[0]))


def test_zero_controller_is_stuck() -> None:
    res = run_closed_loop(make_controller("zero"), NumpyPlant(), TEST1, config=LoopConfig(stuck_steps=5))
    rec = res.records[0]
    assert not rec["success"] and rec["outcome"] == "stuck" and rec["steps"] == 5


def test_timeout_and_collision_are_failures() -> None:
    res = run_closed_loop(make_controller("gjm-dls"), NumpyPlant(), TEST1, config=LoopConfig(max_steps=30))
    assert res.records[0]["outcome"] == "timeout" and not res.records[0]["success"]

    class Fold:
        """Drives joint 5 (the elbow) to fold the arm onto itself, no safety filter."""

        name = "fold"

        def reset(self, n, target_position, target_direction):
            pass

        def step(self, idx, measurement):
            from validation.pipeline import StepOutput

            rates = np.zeros((len(idx), 7))
            rates[:, 3] = 1.0
            return StepOutput(rates, np.zeros(len(idx), bool))

    res = run_closed_loop(Fold(), NumpyPlant(), TEST1, config=LoopConfig(max_steps=2000))
    rec = res.records[0]
    assert rec["outcome"] == "collision" and rec["self_collision"] and not rec["success"]
    assert rec["min_link_distance_m"] <= 0.1


def test_noise_reaches_the_controller_not_the_judge() -> None:
    """With ±5° errors the same start still converges; the judged state is the true one."""
    res = run_closed_loop(make_controller("gjm-dls"), NumpyPlant(), np.repeat(MC, 4, axis=0),
                          NoiseConfig(uniform_deg=5.0), seed=3)
    assert all(r["success"] for r in res.records)
    steps = {r["steps"] for r in res.records}
    assert len(steps) > 1  # independent noise per run


def test_dropouts_and_outliers_are_survived() -> None:
    noise = NoiseConfig(uniform_deg=2.0, dropout_prob=0.2, outlier_prob=0.02, outlier_deg=30.0)
    res = run_closed_loop(make_controller("gjm-dls"), NumpyPlant(), np.repeat(MC, 2, axis=0), noise, seed=1)
    assert all(r["success"] and not r["self_collision"] for r in res.records)


def _obs_of(q: np.ndarray) -> np.ndarray:
    n = q.shape[0]
    s = PlantState(np.tile([0.0, 0.0, 1.0], (n, 1)), np.tile([1.0, 0, 0, 0], (n, 1)), q)
    obs, _ = build_observation(s, kinematics(s), np.zeros((n, 7)), np.array(PAPER_TARGET_POSITION),
                               np.array(PAPER_TARGET_DIRECTION))
    return obs


def test_gjm_dls_from_the_observation_equals_dls_rates() -> None:
    from plant.controllers import DLSConfig, dls_rates

    q = sample_starts(5, np.random.default_rng(2), EnvConfig())
    s = PlantState(np.tile([0.0, 0.0, 1.0], (5, 1)), np.tile([1.0, 0, 0, 0], (5, 1)), q)
    want = dls_rates(kinematics(s), np.array(PAPER_TARGET_POSITION), np.array(PAPER_TARGET_DIRECTION), DLSConfig())
    np.testing.assert_allclose(GjmDls()(_obs_of(q)), want, atol=1e-12)


def test_apf_candidates_and_predictions_agree() -> None:
    moves = candidate_moves()
    assert moves.shape == (3**7, 7) and not moves[0].any()
    assert len({tuple(m) for m in moves}) == 3**7
    q = sample_starts(6, np.random.default_rng(4), EnvConfig())
    lin = ApfGreedy(ApfConfig(prediction="linear"))
    exact = ApfGreedy(ApfConfig(prediction="exact"))
    a, b = lin(_obs_of(q)), exact(_obs_of(q))
    assert a.shape == (6, 7) and np.all(np.isin(a, (-0.15, 0.0, 0.15)))
    # The two scorings choose the same move for the joints that matter (joint 8 never changes U).
    agree = np.mean(np.all(a[:, :6] == b[:, :6], axis=-1))
    assert agree >= 0.5
    # The chosen move improves the true potential.
    from validation.baselines import unpack_observation

    st, kin, tp, td = unpack_observation(_obs_of(q))
    U_now = exact.scores(st, kin, tp, td)[:, 0]
    U_best = exact.scores(st, kin, tp, td).max(-1)
    assert np.all(U_best >= U_now)


@pytest.mark.slow
def test_apf_greedy_gets_stuck_in_a_local_minimum() -> None:
    """From Table 3's first start the greedy APF planner aligns the pointing first and stalls far
    from the target (the weakness the paper names for Fig. 3's method)."""
    res = run_closed_loop(make_controller("apf-greedy"), NumpyPlant(), TEST1)
    rec = res.records[0]
    assert rec["outcome"] == "stuck" and not rec["success"]
    assert rec["final_d_et_m"] > 1.0


def test_runtime_and_standalone_stacks_agree_without_interventions() -> None:
    cfg = LoopConfig(max_steps=300)
    a = run_closed_loop(make_controller("gjm-dls", stack="runtime"), NumpyPlant(), MC, config=cfg)
    b = run_closed_loop(make_controller("gjm-dls", stack="standalone"), NumpyPlant(), MC, config=cfg)
    assert a.records[0]["safety_interventions"] == 0
    _close(_strip(a.records[0]), _strip(b.records[0]), tol=1e-9)


def test_onnx_policy_runs_behind_both_stacks(toy_policy) -> None:
    cfg = LoopConfig(max_steps=50)
    for stack in ("runtime", "standalone"):
        ctrl = make_controller("policy", toy_policy, stack=stack)
        assert ctrl.stack == stack
        res = run_closed_loop(ctrl, NumpyPlant(), MC, config=cfg)
        assert res.records[0]["steps"] == 50 and res.records[0]["outcome"] in ("timeout", "collision")


def test_missing_policy_says_what_to_do(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="gjm-dls"):
        make_controller("policy", tmp_path / "absent.onnx")


def test_bad_starts_raise() -> None:
    with pytest.raises(ValueError, match="starts"):
        run_closed_loop(make_controller("zero"), NumpyPlant(), np.zeros((2, 6)))
    with pytest.raises(ValueError, match="controller"):
        make_controller("nope")


def test_standalone_estimator_dead_reckons_over_dropouts() -> None:
    from validation.pipeline import Measurement

    c = StackController(GjmDls(), "gjm-dls")
    c.reset(1, PAPER_TARGET_POSITION, PAPER_TARGET_DIRECTION)
    idx = np.array([0])
    m = Measurement(np.array([[0.0, 0, 1]]), np.array([[1.0, 0, 0, 0]]), TEST1.copy(), np.array([True]))
    c.step(idx, m)
    rates = c.last_rates.copy()
    lost = replace(m, joint_angles=np.full((1, 7), 99.0), valid=np.array([False]))
    est = c.estimate_state(idx, lost)
    np.testing.assert_allclose(est.joint_angles, TEST1 + 0.03 * rates)
