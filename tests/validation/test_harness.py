"""The closed-loop harness: batching, judging, the baselines, the runtime behind them."""

from __future__ import annotations

import numpy as np
import pytest

from plant.batch import EnvConfig, sample_starts
from plant.controllers import DLSConfig, LimitsConfig, dls_rates
from plant.dynamics import PlantState, kinematics, step
from plant.kinematics import attitude_change
from plant.model_format import FORMAT_VERSION, OBSERVATION_LAYOUT
from plant.observation import DEFAULT_OBSERVATION_PARAMS, ObservationParams, build_observation, unpack_observation
from plant.params import (
    CONTROL_DT,
    JOINT_RATE_LIMIT,
    PAPER_STARTS,
    PAPER_TARGET_DIRECTION,
    PAPER_TARGET_POSITION,
    SAFE_DISTANCE,
)
from plant.potential import potential, task_errors
from runtime import Controller, Policy, PolicyLoadError, RuntimeConfig, resolve_model
from runtime.policy import BaselinePolicy
from validation.baselines import ApfConfig, ApfGreedy, candidate_moves
from validation.harness import LoopConfig, Outcome, run_closed_loop
from validation.noise import NoiseConfig
from validation.pipeline import (
    Measurement,
    RuntimeLoopController,
    StepOutput,
    make_controller,
    make_rate_policy,
)
from validation.plants import NumpyPlant
from validation.report import TABLE_HEADER, format_runs, summarize, table_rows
from validation.scenarios import Scenario

MC = np.array([PAPER_STARTS["sec4.4"]])
TEST1 = np.array([PAPER_STARTS["table3-test1"]])
TARGET = np.array(PAPER_TARGET_POSITION), np.array(PAPER_TARGET_DIRECTION)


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
    assert rec["min_link_distance_m"] > SAFE_DISTANCE
    assert rec["time_to_converge_s"] == pytest.approx(rec["steps"] * CONTROL_DT)
    assert 0 < rec["base_attitude_change_deg"] < 30 and 0 < rec["base_position_change_m"] < 0.2
    tr = res.traces[0]
    assert tr["time"].shape == (rec["steps"] + 1,) and tr["joint_angles"].shape == (rec["steps"] + 1, 7)
    assert tr["d_et"][-1] == pytest.approx(rec["final_d_et_m"])


def _fold(obs: np.ndarray) -> np.ndarray:
    """Drives joint 5 (the elbow) at 1 rad/s: folds the arm onto itself."""
    rates = np.zeros((np.atleast_2d(obs).shape[0], 7))
    rates[:, 3] = 1.0
    return rates


class Unfiltered:
    """A rate policy applied as it is: no estimator, no safety filter (to show what they prevent)."""

    name = "unfiltered"
    stack = "none"

    def __init__(self, rate_policy) -> None:
        self.rate_policy = rate_policy

    def reset(self, n, target_position, target_direction) -> None:
        pass

    def step(self, idx, measurement) -> StepOutput:
        rates = self.rate_policy(np.zeros((len(idx), 1)))
        return StepOutput(rates, np.zeros(len(idx), bool))

    def close(self) -> None:
        pass


def _fold_behind_the_runtime() -> RuntimeLoopController:
    return RuntimeLoopController(Controller(BaselinePolicy(_fold, "fold", action_limit=1.0),
                                            RuntimeConfig(control_dt=CONTROL_DT)), "fold")


@pytest.mark.parametrize("controller", ["gjm-dls", "fold"])
def test_batched_runs_equal_single_runs_through_the_runtime(controller: str) -> None:
    """Each run's records do not depend on the other runs of the batch, also where the runtime's
    safety filter acts (``fold``: every run meets the barrier, and runs end at different steps)."""
    make = _fold_behind_the_runtime if controller == "fold" else lambda: make_controller("gjm-dls")
    starts = sample_starts(4, np.random.default_rng(5), EnvConfig())
    cfg = LoopConfig(max_steps=200)
    together = run_closed_loop(make(), NumpyPlant(), starts, config=cfg)
    if controller == "fold":
        assert all(r["safety_interventions"] > 0 for r in together.records)
        assert len({r["steps"] for r in together.records}) > 1
    for i in range(len(starts)):
        alone = run_closed_loop(make(), NumpyPlant(), starts[i:i + 1], config=cfg)
        _close(_strip(together.records[i]), _strip(alone.records[0]))


def test_zero_controller_is_stuck() -> None:
    res = run_closed_loop(make_controller("zero"), NumpyPlant(), TEST1, config=LoopConfig(stuck_steps=5))
    rec = res.records[0]
    assert not rec["success"] and rec["outcome"] == "stuck" and rec["steps"] == 5


def test_a_stop_on_changing_measurements_is_not_stuck() -> None:
    """Zero commands on noisy measurements are no fixed point (what the controller sees changes every
    step, as while the safety filter's caution stop waits for the estimate): the run goes on."""
    cfg = LoopConfig(stuck_steps=5, max_steps=40)
    res = run_closed_loop(make_controller("zero"), NumpyPlant(), TEST1, NoiseConfig(uniform_deg=5.0), config=cfg)
    rec = res.records[0]
    assert rec["outcome"] == "timeout" and rec["steps"] == 40


class _ThereAndBack(Unfiltered):
    """Joint 3 at +0.1 rad/s for 40 steps, then back at -0.1 rad/s (no estimator, no filter)."""

    def __init__(self) -> None:
        self.calls = 0

    def step(self, idx, measurement) -> StepOutput:
        rates = np.zeros((len(idx), 7))
        rates[:, 1] = 0.1 if self.calls < 40 else -0.1
        self.calls += 1
        return StepOutput(rates, np.zeros(len(idx), bool))


def test_the_peak_base_turn_is_the_farthest_the_base_turned_on_the_way() -> None:
    """A joint moved out and back turns the base out and back (under zero momentum the base's attitude
    is a function of the joint path): the record's end-to-end change is about zero, its peak the turn
    of the plant stepped on its own to the far end of the path."""
    config = LoopConfig(max_steps=80)
    res = run_closed_loop(_ThereAndBack(), NumpyPlant(), TEST1, config=config)
    rec = res.records[0]
    state = PlantState.at_rest(TEST1, EnvConfig().base_position)  # the base's attitude does not depend on where it is
    out = np.zeros((1, 7))
    out[:, 1] = 0.1
    for _ in range(40):
        state = step(state, out, CONTROL_DT)[0]
    far = np.rad2deg(attitude_change(np.array([1.0, 0.0, 0.0, 0.0]), state.base_quaternion_wxyz[0]))
    assert far > 0.5
    assert rec["peak_base_attitude_change_deg"] == pytest.approx(far, rel=1e-9)
    assert rec["base_attitude_change_deg"] < 0.02 * far
    # The terminal's table and per-run line show both, the end's first.
    scenario = Scenario("paper", TEST1, ("there-and-back",), NoiseConfig(), 0.0, "one joint out and back")
    summary = summarize(scenario, res, "there-and-back", "raw", "numpy", 0, config)
    row = dict(zip(TABLE_HEADER, table_rows([summary])[0], strict=True))
    assert row["base turn max [deg] end / way"] == (f"{rec['base_attitude_change_deg']:.2f} / "
                                                    f"{rec['peak_base_attitude_change_deg']:.2f}")
    assert f"(on the way {rec['peak_base_attitude_change_deg']:.2f} deg)" in format_runs(summary)


def test_timeout_and_collision_are_failures() -> None:
    res = run_closed_loop(make_controller("gjm-dls"), NumpyPlant(), TEST1, config=LoopConfig(max_steps=30))
    assert res.records[0]["outcome"] == "timeout" and not res.records[0]["success"]

    res = run_closed_loop(Unfiltered(_fold), NumpyPlant(), TEST1, config=LoopConfig(max_steps=2000))
    rec = res.records[0]
    assert rec["outcome"] == "collision" and rec["self_collision"] and not rec["success"]
    assert rec["min_link_distance_m"] <= SAFE_DISTANCE


def test_the_final_state_is_each_runs_state_where_it_ended() -> None:
    """Runs that end at different steps: the result's final state is each one's last traced state."""
    starts = sample_starts(4, np.random.default_rng(11), EnvConfig())
    res = run_closed_loop(make_controller("dls-limits"), NumpyPlant(), starts, config=LoopConfig(max_steps=700,
                                                                                                 trace_runs=4))
    assert res.final_state is not None and len({r["steps"] for r in res.records}) > 1, res.records
    for i, tr in enumerate(res.traces):
        np.testing.assert_array_equal(res.final_state.joint_angles[i], tr["joint_angles"][-1])
        np.testing.assert_array_equal(res.final_state.base_position[i], tr["base_position"][-1])


def test_shards_merge_their_final_states_in_order() -> None:
    """The same runs in two shards: the merged result's final states are the unsharded run's; a shard without
    them (an older worker) leaves the merged result without them."""
    from dataclasses import replace

    from validation.campaign import merge_shards

    starts = sample_starts(5, np.random.default_rng(12), EnvConfig())
    whole = run_closed_loop(make_controller("dls-limits"), NumpyPlant(), starts, config=LoopConfig(max_steps=300))
    parts = [run_closed_loop(make_controller("dls-limits"), NumpyPlant(), starts[s], config=LoopConfig(max_steps=300))
             for s in (slice(0, 2), slice(2, 5))]
    merged = merge_shards(parts, [0, 2], 1.0)
    assert merged.final_state is not None and whole.final_state is not None
    for name in ("base_position", "base_quaternion_wxyz", "joint_angles"):
        np.testing.assert_array_equal(getattr(merged.final_state, name), getattr(whole.final_state, name))
    assert [r["run"] for r in merged.records] == list(range(5))
    assert merge_shards([parts[0], replace(parts[1], final_state=None)], [0, 2], 1.0).final_state is None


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


def _obs_of(q: np.ndarray, params: ObservationParams = DEFAULT_OBSERVATION_PARAMS) -> np.ndarray:
    n = q.shape[0]
    s = PlantState(np.tile([0.0, 0.0, 1.0], (n, 1)), np.tile([1.0, 0, 0, 0], (n, 1)), q)
    obs, _ = build_observation(s, kinematics(s), np.zeros((n, 7)), *TARGET, params)
    return obs


def _true_potential(state: PlantState) -> np.ndarray:
    kin = kinematics(state)
    return potential(*task_errors(kin.ee_position, kin.ee_direction, *TARGET))


def test_gjm_dls_commands_dls_rates_at_the_baselines_rate_limit() -> None:
    """gjm-dls commands the DLS of the state and target behind the observation at its rate limit
    (make_rate_policy's), whatever the observation's dls_rates block holds: with the joint-range-aware
    feature (a model's ObservationParams.limits) it still commands the plain DLS."""
    q = sample_starts(5, np.random.default_rng(2), EnvConfig())
    q[:2, 2] = np.pi - 0.05  # joint 4 at its limit: the two features differ there
    limits_obs = _obs_of(q, ObservationParams(limits=LimitsConfig()))
    plain = make_rate_policy("gjm-dls")(limits_obs)
    np.testing.assert_allclose(plain, dls_rates(kinematics(unpack_observation(limits_obs).state), *TARGET), atol=1e-12)
    assert np.abs(plain - unpack_observation(limits_obs).blocks["dls_rates"]).max() > 1e-3
    for limit in (0.15, 0.05):
        baseline = BaselinePolicy(make_rate_policy("gjm-dls", limit), "gjm-dls", action_limit=limit)
        assert baseline.observation_params == ObservationParams(dls=DLSConfig(qdot_max=limit))
        obs = _obs_of(q, baseline.observation_params)
        st = unpack_observation(obs).state
        want = dls_rates(kinematics(st), *TARGET, DLSConfig(qdot_max=limit))
        got = baseline.infer(obs)
        np.testing.assert_allclose(got, want, atol=1e-12)
        assert np.all(np.abs(got) <= limit + 1e-12) and np.any(np.abs(got) > 0.99 * limit)
    described = baseline.describe()
    assert described["id"] == "gjm-dls" and described["action_limit"] == 0.05 and described["dt"] == CONTROL_DT
    assert described["format_version"] == FORMAT_VERSION
    assert [tuple(r) for r in described["observation_layout"]] == list(OBSERVATION_LAYOUT)
    assert ObservationParams.from_json(described["observation_params"]) == baseline.observation_params


def test_apf_candidates_and_predictions_agree() -> None:
    moves = candidate_moves()
    assert moves.shape == (3**7, 7) and not moves[0].any()
    assert len({tuple(m) for m in moves}) == 3**7
    q = sample_starts(6, np.random.default_rng(4), EnvConfig())
    obs = _obs_of(q)
    lin = ApfGreedy(ApfConfig(prediction="linear"))
    exact = ApfGreedy(ApfConfig(prediction="exact"))
    parts = unpack_observation(obs)
    kin = kinematics(parts.state)
    U_lin = lin.scores(parts.state, kin, parts.target_position, parts.target_direction)
    U_exact = exact.scores(parts.state, kin, parts.target_position, parts.target_direction)
    # Both exclude the same candidates and predict U to O(δ²).
    np.testing.assert_array_equal(np.isfinite(U_lin), np.isfinite(U_exact))
    feasible = np.isfinite(U_exact)
    assert np.abs(U_lin - U_exact)[feasible].max() < 5e-3
    # The move the linear scorer picks is (to O(δ²)) the best move of the exact scorer.
    rows = np.arange(len(q))
    assert np.all(U_exact[rows, U_lin.argmax(-1)] >= U_exact.max(-1) - 1e-3)


@pytest.mark.parametrize("prediction", ["linear", "exact"])
def test_apf_greedy_move_raises_the_true_potential(prediction: str) -> None:
    """One step of the move each planner chose, on the plant, raises the true U of Eq. (17) by
    (nearly) what the planner predicted."""
    q = sample_starts(6, np.random.default_rng(4), EnvConfig())
    n = len(q)
    s = PlantState(np.tile([0.0, 0.0, 1.0], (n, 1)), np.tile([1.0, 0, 0, 0], (n, 1)), q)
    planner = ApfGreedy(ApfConfig(prediction=prediction))
    rates = planner(_obs_of(q))
    assert rates.shape == (n, 7) and np.all(np.isin(rates, (-JOINT_RATE_LIMIT, 0.0, JOINT_RATE_LIMIT))) and np.all(rates.any(-1))
    parts = unpack_observation(_obs_of(q))
    U = planner.scores(parts.state, kinematics(parts.state), parts.target_position, parts.target_direction)
    predicted_gain = U.max(-1) - U[:, 0]  # candidate 0 is no move: the current U
    after, _ = step(s, rates, CONTROL_DT)
    true_gain = _true_potential(after) - _true_potential(s)
    assert np.all(predicted_gain > 0)
    assert np.all(true_gain >= 0.9 * predicted_gain), (true_gain, predicted_gain)


@pytest.mark.slow
def test_apf_greedy_gets_stuck_in_a_local_minimum() -> None:
    """From Table 3's first start the greedy APF planner aligns the pointing first and stalls far
    from the target (the weakness the paper names for Fig. 3's method)."""
    res = run_closed_loop(make_controller("apf-greedy"), NumpyPlant(), TEST1)
    rec = res.records[0]
    assert rec["outcome"] == "stuck" and not rec["success"]
    assert rec["final_d_et_m"] > 1.0


def test_the_runtimes_filter_never_lets_a_campaign_collide() -> None:
    """The command that folds the arm onto itself (it collides unfiltered, see above) behind the
    runtime's safety filter, with measurement errors: the links never touch, because the filter intervenes."""
    ctrl = _fold_behind_the_runtime()
    starts = np.concatenate((TEST1, sample_starts(3, np.random.default_rng(8), EnvConfig())))
    res = run_closed_loop(ctrl, NumpyPlant(), starts, NoiseConfig(uniform_deg=1.0), seed=2,
                          config=LoopConfig(max_steps=600))
    for rec in res.records:
        assert not rec["self_collision"] and rec["outcome"] != Outcome.COLLISION.value
        assert rec["min_link_distance_m"] > SAFE_DISTANCE and rec["safety_interventions"] > 0


def test_onnx_policy_runs_behind_the_runtime(toy_policy) -> None:
    ctrl = make_controller("policy", toy_policy)
    assert ctrl.stack == "runtime" and isinstance(ctrl.controller.policy, Policy)
    assert ctrl.controller.config.control_dt == CONTROL_DT
    res = run_closed_loop(ctrl, NumpyPlant(), MC, config=LoopConfig(max_steps=50))
    assert res.records[0]["steps"] == 50 and res.records[0]["outcome"] in ("timeout", "collision")


def test_campaign_settings_reach_the_runtime() -> None:
    cfg = RuntimeConfig(rate_limit=0.05, d_margin=0.03)
    ctrl = make_controller("gjm-dls", config=cfg, dt=0.02)
    assert ctrl.controller.config == RuntimeConfig(rate_limit=0.05, d_margin=0.03, control_dt=0.02)
    assert ctrl.controller.policy.action_limit == 0.05 and ctrl.controller.policy.dt == 0.02
    res = run_closed_loop(ctrl, NumpyPlant(0.02), MC, config=LoopConfig(dt=0.02, max_steps=20))
    assert res.records[0]["steps"] == 20
    with pytest.raises(ValueError, match="control_dt is 0.03 s, the loop runs at dt = 0.02 s"):
        make_controller("gjm-dls", config=RuntimeConfig(control_dt=0.03), dt=0.02)


def test_a_slower_baseline_proposes_within_its_own_limit_through_the_runtime() -> None:
    """The campaign's rate limit reaches the baseline's observation: gjm-dls proposes at most
    0.05 rad/s (its dls_rates feature is built at 0.05), so the rate box never has to clip it."""
    ctrl = make_controller("gjm-dls", config=RuntimeConfig(rate_limit=0.05))
    ctrl.reset(1, np.asarray(TARGET[0], float)[None], np.asarray(TARGET[1], float)[None])
    q = MC[0]
    m = Measurement(np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0, 0.0]]), q[None], np.array([True]))
    ctrl.step(np.arange(1), m)
    res = ctrl.session.step(joint_angles=q[None], base_quaternion_wxyz=m.base_quaternion_wxyz,
                            base_position=m.base_position)
    assert 0.049 < np.abs(res.proposed).max() <= 0.05 + 1e-12
    assert not res.safety.rate_limited.any()


def test_a_dropped_measurement_never_reaches_the_command() -> None:
    """Where ``valid`` is False, whatever the joint angles say, the command is the same (the
    runtime's estimator predicts)."""
    out = []
    for garbage in (99.0, -99.0):
        ctrl = make_controller("gjm-dls")
        ctrl.reset(1, *TARGET)
        idx = np.array([0])
        m = Measurement(np.array([[0.0, 0, 1]]), np.array([[1.0, 0, 0, 0]]), TEST1.copy(), np.array([True]))
        ctrl.step(idx, m)
        lost = Measurement(m.base_position, m.base_quaternion_wxyz, np.full((1, 7), garbage), np.array([False]))
        out.append(ctrl.step(idx, lost).rates)
        ctrl.close()
        assert ctrl.session is None
    np.testing.assert_array_equal(out[0], out[1])
    assert np.all(np.isfinite(out[0])) and np.any(out[0] != 0)


def test_outcome_precedence() -> None:
    t, f = np.array([True]), np.array([False])
    assert Outcome.of_step(t, t, t)[0] is Outcome.COLLISION
    assert Outcome.of_step(f, t, t)[0] is Outcome.STUCK
    assert Outcome.of_step(f, f, t)[0] is Outcome.SUCCESS
    assert Outcome.of_step(f, f, f)[0] is None


def test_missing_policy_names_the_file(tmp_path) -> None:
    with pytest.raises(PolicyLoadError, match=r"model file '.*absent\.onnx' \(from --model\): not found"):
        make_controller("policy", tmp_path / "absent.onnx")


def test_the_default_policy_is_the_one_every_command_resolves(monkeypatch, tmp_path) -> None:
    monkeypatch.delenv("FFSM_MODEL_PATH", raising=False)
    monkeypatch.chdir(tmp_path)  # no ./models/policy.onnx here: the shipped model
    ctrl = make_controller("policy")
    assert ctrl.controller.policy.model_id == resolve_model(None).sha256


def test_bad_starts_raise() -> None:
    with pytest.raises(ValueError, match="starts"):
        run_closed_loop(make_controller("zero"), NumpyPlant(), np.zeros((2, 6)))
    with pytest.raises(ValueError, match="controller"):
        make_controller("nope")


@pytest.mark.parametrize("name", ["dls-limits", "dls-barrier", "dls-lookahead"])
def test_the_classical_teachers_reach_the_target_behind_the_runtime(name: str) -> None:
    """``dls-limits`` (the joint-range-aware DLS) and ``dls-barrier`` (the earlier teacher) run as
    ``--controller`` behind the same runtime as the policy, from the observation alone."""
    res = run_closed_loop(make_controller(name), NumpyPlant(), np.concatenate((MC, TEST1)))
    assert [r["outcome"] for r in res.records] == ["success", "success"]
    assert all(r["min_link_distance_m"] > SAFE_DISTANCE for r in res.records)


def test_dls_limits_baseline_is_the_plant_controller_on_the_observed_state() -> None:
    from plant.controllers import LimitsConfig, dls_limits_rates
    from validation.baselines import DlsLimits

    starts = sample_starts(20, np.random.default_rng(9), EnvConfig(start_low=-np.pi, start_high=np.pi))
    state = PlantState(np.tile([0.0, 0.0, 1.0], (20, 1)), np.tile([1.0, 0, 0, 0], (20, 1)), starts)
    kin = kinematics(state)
    tp, td = np.tile(TARGET[0], (20, 1)), np.tile(TARGET[1], (20, 1))
    obs, _ = build_observation(state, kin, np.zeros((20, 7)), tp, td)
    want = dls_limits_rates(kin, starts, tp, td, LimitsConfig())
    np.testing.assert_allclose(DlsLimits()(obs), want, atol=1e-9)


def test_a_first_step_without_every_run_or_its_attitude_is_refused() -> None:
    """Every loop controller starts its runs from the first measurement: one that misses a run or the base
    attitude is refused with the reason (``validation.pipeline.check_first_measurement``), never started from."""
    from validation.pipeline import Measurement, check_first_measurement

    def first(n: int, quat: bool) -> Measurement:
        return Measurement(np.zeros((n, 3)), np.tile([1.0, 0, 0, 0], (n, 1)) if quat else None, np.zeros((n, 7)),
                           np.ones(n, bool))

    np.testing.assert_array_equal(check_first_measurement(first(3, True), 3), np.tile([1.0, 0, 0, 0], (3, 1)))
    for m in (first(3, False), first(2, True)):
        with pytest.raises(ValueError, match="the first step must measure every run, its base attitude included"):
            check_first_measurement(m, 3)
