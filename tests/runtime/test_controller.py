"""The controller: observation → policy → safety filter, stateless and with the estimator."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

from plant.batch import sample_starts
from plant.collision import min_link_distance
from plant.controllers import DLSConfig, dls_rates
from plant.dynamics import PlantState, kinematics, step
from plant.kinematics import arm_kinematics_B
from plant.observation import (
    DEFAULT_OBSERVATION_PARAMS,
    OBS_DIM,
    ObservationParams,
    build_observation,
    observation_slices,
)
from plant.params import PAPER_TARGET_DIRECTION, PAPER_TARGET_POSITION
from runtime import Controller, Policy, PolicyLike, RuntimeConfig, TargetDomain, TargetOutsideDomain
from runtime.policy import AnyTarget
from tests.runtime.models import default_metadata, mlp_model, save, sqrt_model

TP, TD = np.array(PAPER_TARGET_POSITION), np.array(PAPER_TARGET_DIRECTION)


def _raw(policy: Policy, state: PlantState, last: np.ndarray) -> np.ndarray:
    obs, _ = build_observation(state, kinematics(state), last, TP, TD)
    return policy.infer(obs)


def test_stateless_command_equals_raw_policy_output(policy: Policy, start_state: PlantState) -> None:
    ctl = Controller(policy)
    last = np.full(7, 0.01)
    res = ctl.act(start_state, last_action=last)
    assert not res.safety.intervened
    np.testing.assert_array_equal(res.joint_rates, _raw(policy, start_state, last))
    np.testing.assert_array_equal(res.joint_rates, res.proposed)
    assert res.joint_rates.shape == (7,) and res.observation.shape == (OBS_DIM,)
    assert res.model_id == policy.model_id


def test_session_without_noise_equals_raw_policy_along_a_rollout(policy: Policy, start_state: PlantState) -> None:
    ctl = Controller(policy)
    session = ctl.session(start_state)
    true, last = start_state, np.zeros(7)
    for _ in range(60):
        res = session.step(joint_angles=true.joint_angles, base_quaternion_wxyz=true.base_quaternion_wxyz,
                           base_position=true.base_position)
        assert not res.safety.intervened
        np.testing.assert_allclose(res.joint_rates, _raw(policy, true, last), rtol=0, atol=1e-6)
        np.testing.assert_allclose(res.state.joint_angles, true.joint_angles, atol=1e-12)
        last = res.joint_rates
        true, _ = step(true, last, ctl.dt)


def test_batched_equals_single(policy: Policy) -> None:
    rng = np.random.default_rng(3)
    n = 12
    q = sample_starts(n, rng)
    state = PlantState(np.tile([0.0, 0.0, 1.0], (n, 1)), np.tile([1.0, 0, 0, 0], (n, 1)), q)
    last = rng.uniform(-0.1, 0.1, (n, 7))
    ctl = Controller(policy)
    batch = ctl.act(state, last_action=last)
    assert batch.joint_rates.shape == (n, 7) and batch.safety.d_min.shape == (n,)
    for i in range(n):
        one = ctl.act(PlantState(state.base_position[i], state.base_quaternion_wxyz[i], q[i]), last_action=last[i])
        np.testing.assert_allclose(one.joint_rates, batch.joint_rates[i], rtol=0, atol=1e-7)
        a, b = one.row(), batch.row(i)
        assert a["safety"]["active"] == b["safety"]["active"] and a["done"] == b["done"]
        assert a["d_et"] == pytest.approx(b["d_et"], abs=1e-12)
        assert a["safety"]["d_min"] == pytest.approx(b["safety"]["d_min"], abs=1e-12)


def test_target_outside_the_domain_is_refused(policy: Policy, start_state: PlantState) -> None:
    ctl = Controller(policy)
    with pytest.raises(TargetOutsideDomain, match="target_position is 0.3 m from the one target position"):
        ctl.act(start_state, target_position=TP + [0.3, 0, 0])
    with pytest.raises(TargetOutsideDomain, match="target_direction"):
        ctl.session(start_state, target_direction=[1.0, 0, 0])
    ctl.act(start_state, target_position=TP + [0.0005, 0, 0])  # within the tolerance
    Controller(policy, RuntimeConfig(check_target_domain=False)).act(start_state, target_position=TP + [0.3, 0, 0])
    with pytest.raises(ValueError, match="target_direction: expected a non-zero vector"):
        ctl.act(start_state, target_direction=[0, 0, 0])


def test_measured_base_velocities_replace_the_model_ones(policy: Policy, start_state: PlantState) -> None:
    ctl = Controller(policy)
    res = ctl.act(start_state, base_linear_velocity=[1e-3, 0, 0], base_angular_velocity=[0, 2e-3, 0])
    sl = observation_slices()
    np.testing.assert_array_equal(res.observation[sl["base_linear_velocity"]], [1e-3, 0, 0])
    np.testing.assert_array_equal(res.observation[sl["base_angular_velocity"]], [0, 2e-3, 0])


def test_observation_is_what_act_hands_the_policy(policy: Policy, start_state: PlantState) -> None:
    ctl = Controller(policy)
    args = dict(last_action=np.full(7, 0.01), base_linear_velocity=[1e-3, 0, 0], base_angular_velocity=[0, 2e-3, 0])
    obs = ctl.observation(start_state, **args)
    assert obs.shape == (1, OBS_DIM)
    np.testing.assert_array_equal(obs[0], ctl.act(start_state, **args).observation)
    with pytest.raises(TargetOutsideDomain):
        ctl.observation(start_state, target_position=TP + [0.3, 0, 0])


def test_per_run_optional_inputs_equal_single_calls(policy: Policy) -> None:
    """Runs of one batch may each give or omit the command, the base velocities and the target:
    each row then equals the stateless call for that run alone."""
    rng = np.random.default_rng(5)
    n = 6
    q = sample_starts(n, rng)
    state = PlantState(np.tile([0.0, 0.0, 1.0], (n, 1)), np.tile([1.0, 0, 0, 0], (n, 1)), q)
    last = [None if i % 3 == 0 else rng.uniform(-0.1, 0.1, 7) for i in range(n)]
    lin = [None if i % 2 else [1e-3 * i, 0.0, 0.0] for i in range(n)]
    ang = [[0.0, 0.0, 1e-3] if i == 4 else None for i in range(n)]
    tp = [None if i != 1 else TP + [0.0005, 0, 0] for i in range(n)]
    ctl = Controller(policy)
    batch = ctl.act(state, last, tp, None, lin, ang)
    for i in range(n):
        one = ctl.act(PlantState(state.base_position[i], state.base_quaternion_wxyz[i], q[i]), last[i], tp[i], None,
                      lin[i], ang[i])
        np.testing.assert_allclose(batch.observation[i], one.observation, rtol=0, atol=1e-12)
        np.testing.assert_allclose(batch.joint_rates[i], one.joint_rates, rtol=0, atol=1e-7)


def test_resolve_targets_says_which_runs_are_outside(policy: Policy) -> None:
    ctl = Controller(policy)
    tp, td, inside, violations = ctl.resolve_targets([None, TP + [0.3, 0, 0], None], [None, None, [2.0, 0, 0]], 3)
    assert inside.tolist() == [True, False, False]
    assert [(v.row, v.field) for v in violations] == [(1, "target_position"), (2, "target_direction")]
    np.testing.assert_array_equal(tp[[0, 2]], [TP, TP])
    np.testing.assert_allclose(td, [TD, TD, [1.0, 0, 0]])  # unit directions
    off = Controller(policy, RuntimeConfig(check_target_domain=False))
    assert off.resolve_targets(TP + [0.3, 0, 0], None, 2)[2:] == (pytest.approx([True, True]), [])
    with pytest.raises(ValueError, match=r"target_position: expected 3 rows \(each \(3,\) or None\), got 2"):
        ctl.resolve_targets([None, TP], None, 3)


@pytest.mark.parametrize(("quaternion", "norm"), [([0.0, 0.0, 0.0, 0.0], "0"), ([0.9, 0.0, 0.0, 0.0], "0.9"),
                                                  ([1.0, 0.0, 0.0, 0.05], "1.00125")])
def test_a_bad_quaternion_is_refused_at_the_boundary(policy: Policy, start_state: PlantState, quaternion: list,
                                                     norm: str) -> None:
    """Not normalised into NaN and blamed on the policy: refused, naming the field and the tolerance."""
    ctl = Controller(policy)
    bad = PlantState(start_state.base_position, np.array(quaternion), start_state.joint_angles)
    message = rf"base_quaternion_wxyz: expected a unit quaternion .* norm 1 ± 0.001, got norm {norm}"
    with pytest.raises(ValueError, match=message):
        ctl.act(bad)
    with pytest.raises(ValueError, match=message):
        ctl.session(bad)
    batch = PlantState(np.tile(start_state.base_position, (2, 1)), np.array([[1.0, 0, 0, 0], quaternion]),
                       np.tile(start_state.joint_angles, (2, 1)))
    with pytest.raises(ValueError, match=message):
        ctl.act(batch)
    session = ctl.session(start_state)
    with pytest.raises(ValueError, match=r"base_quaternion_wxyz: .*norm 1 ± (0\.001|1e-3)"):
        session.step(joint_angles=start_state.joint_angles, base_quaternion_wxyz=quaternion)
    assert session.steps == 0
    ctl.act(PlantState(start_state.base_position, np.array([1.0, 0, 0, 4e-4]), start_state.joint_angles))  # inside


def test_the_observation_is_built_with_the_models_observation_params(tmp_path, start_state: PlantState) -> None:
    """A model trained at a 0.05 rad/s rate limit sees a dls_rates feature that peaks at 0.05 rad/s
    (not the default 0.15), exactly as the env built it."""
    slow = ObservationParams(DLSConfig(qdot_max=0.05), K_d=5.0, K_a=50.0)
    policies = {name: Policy(save(mlp_model(metadata=default_metadata(params)), tmp_path / f"{name}.onnx"))
                for name, params in (("slow", slow), ("default", DEFAULT_OBSERVATION_PARAMS))}
    n = 16
    q = sample_starts(n, np.random.default_rng(6))
    state = PlantState(np.tile([0.0, 0.0, 1.0], (n, 1)), np.tile([1.0, 0, 0, 0], (n, 1)), q)
    sl = observation_slices()
    peaks = {}
    for name, pol in policies.items():
        res = Controller(pol).act(state)
        peaks[name] = np.abs(res.observation[:, sl["dls_rates"]]).max(axis=-1)
        env_obs, _ = build_observation(state, kinematics(state), np.zeros((n, 7)), TP, TD, pol.observation_params)
        np.testing.assert_array_equal(res.observation, env_obs)
    np.testing.assert_allclose(peaks["slow"], 0.05, rtol=1e-12)  # far from the target: saturated at the limit
    np.testing.assert_allclose(peaks["default"], 0.15, rtol=1e-12)
    assert not np.allclose(Controller(policies["slow"]).act(state).observation[:, sl["potential"]],
                           Controller(policies["default"]).act(state).observation[:, sl["potential"]])


def test_a_model_on_the_joint_range_aware_feature_sees_it_in_the_stateless_and_the_session_step(tmp_path) -> None:
    """A model whose ``dls_rates`` feature is the ``dls-limits`` command (``ObservationParams.limits``):
    the stateless step and the session's fused step (estimate, then observation) build exactly the env's
    observation, near the joint limits too, and the feature is the controller's command."""
    from plant.controllers import LimitsConfig, dls_limits_rates

    params = ObservationParams(DLSConfig(), limits=LimitsConfig())
    pol = Policy(save(mlp_model(metadata=default_metadata(params)), tmp_path / "limits.onnx"))
    assert pol.observation_params == params
    n = 12
    q = sample_starts(n, np.random.default_rng(8))
    q[:4, 2] = np.pi - 0.05  # joint 4 at its limit
    state = PlantState(np.tile([0.0, 0.0, 1.0], (n, 1)), np.tile([1.0, 0, 0, 0], (n, 1)), q)
    sl = observation_slices()
    ctl = Controller(pol)
    res = ctl.act(state)
    kin = kinematics(state)
    env_obs, der = build_observation(state, kin, np.zeros((n, 7)), TP, TD, params)
    np.testing.assert_array_equal(res.observation, env_obs)
    np.testing.assert_allclose(res.observation[:, sl["dls_rates"]],
                               dls_limits_rates(kin, q, np.tile(TP, (n, 1)), np.tile(TD, (n, 1)), params.limits),
                               atol=1e-12, rtol=0)
    session = ctl.session(state)
    out = session.step(joint_angles=q)
    assert out.estimate is not None
    est = out.estimate.state
    want, _ = build_observation(est, kinematics(est), np.zeros((n, 7)), TP, TD, params)
    np.testing.assert_allclose(out.observation, want, atol=1e-12, rtol=0)


def test_non_finite_policy_output_stops_the_arm(tmp_path, start_state: PlantState) -> None:
    policy = Policy(save(sqrt_model(), tmp_path / "sqrt.onnx"))  # NaN for a negative base x
    ctl = Controller(policy)
    assert np.all(ctl.act(start_state).joint_rates == 0.0)  # x = 0: sqrt(0) = 0, finite
    broken = PlantState(np.array([-0.5, 0.0, 1.0]), start_state.base_quaternion_wxyz, start_state.joint_angles)
    res = ctl.act(broken)
    assert np.isnan(res.proposed).all()
    np.testing.assert_array_equal(res.joint_rates, np.zeros(7))
    assert res.row()["safety"]["active"] == ["non_finite", "stop"]


def test_controller_refuses_a_policy_for_another_control_period(policy: Policy) -> None:
    Controller(policy, RuntimeConfig(control_dt=0.03))
    with pytest.raises(ValueError, match=r"its dt is 0.03 s, the system runs at control_dt = 0.05 s"):
        Controller(policy, RuntimeConfig(control_dt=0.05))


def test_controller_refuses_an_object_without_the_protocol() -> None:
    with pytest.raises(TypeError, match=r"lacks \['action_limit', 'dt'"):
        Controller(type("P", (), {"infer": lambda self, o: o})())


@dataclass
class DLSBaseline:
    """A classical baseline behind the same estimator and filter: damped least squares on the
    generalized Jacobian, reading the state back from the observation (PolicyLike protocol)."""

    action_limit: float = 0.15
    dt: float = 0.03
    target_domain: TargetDomain = field(default_factory=AnyTarget)
    model_id: str = "dls-baseline"
    version: str = "1"
    observation_params: ObservationParams = DEFAULT_OBSERVATION_PARAMS

    def describe(self) -> dict:
        return {"id": self.model_id, "version": self.version, "format_version": "n/a", "observation_layout": [],
                "action_limit": self.action_limit, "dt": self.dt, "target_domain": self.target_domain.to_json()}

    def infer(self, observation: np.ndarray) -> np.ndarray:
        sl = observation_slices()
        state = PlantState(observation[:, sl["base_position"]], observation[:, sl["base_quaternion_wxyz"]],
                           observation[:, sl["joint_angles"]])
        kin = kinematics(state)
        return dls_rates(kin, observation[:, sl["target_position"]], observation[:, sl["target_direction"]],
                         DLSConfig(qdot_max=self.action_limit))


def test_batched_closed_loop_with_a_baseline_under_measurement_noise() -> None:
    """The validation use: N noisy Monte Carlo runs in one batched loop through the session;
    the true plant stays collision-free and the tips approach the target."""
    baseline = DLSBaseline()
    assert isinstance(baseline, PolicyLike)
    n, rng = 24, np.random.default_rng(11)
    q0 = sample_starts(n, rng)
    true = PlantState(np.tile([0.0, 0.0, 1.0], (n, 1)), np.tile([1.0, 0, 0, 0], (n, 1)), q0)
    session = Controller(baseline).session(true)
    noise = np.deg2rad(5.0)
    d0 = None
    arm = None
    for _ in range(250):
        res = session.step(joint_angles=true.joint_angles + rng.uniform(-noise, noise, (n, 7)),
                           base_quaternion_wxyz=true.base_quaternion_wxyz)
        if d0 is None:
            d0 = res.d_et
        assert np.all(np.abs(res.joint_rates) <= 0.15)
        true, arm = step(true, res.joint_rates, 0.03, arm_start=arm)
        d_true, _ = min_link_distance(arm.joint_positions)
        assert np.all(d_true >= 0.1), d_true.min()
    kin = kinematics(true, arm=arm_kinematics_B(true.joint_angles))
    d_end = np.linalg.norm(kin.ee_position - TP, axis=-1)
    assert np.median(d_end) < 0.8 * np.median(d0)


def test_session_steps_only_the_rows_asked_for(policy: Policy) -> None:
    """Finished runs drop out of a batched session: stepping rows [1, 3] of 6 gives exactly what
    a session of those two runs alone gives, and leaves the other runs untouched."""
    rng = np.random.default_rng(4)
    n = 6
    q0 = sample_starts(n, rng)
    start = PlantState(np.tile([0.0, 0.0, 1.0], (n, 1)), np.tile([1.0, 0, 0, 0], (n, 1)), q0)
    ctl = Controller(policy)
    full = ctl.session(start)
    sub = ctl.session(PlantState(start.base_position[[1, 3]], start.base_quaternion_wxyz[[1, 3]], q0[[1, 3]]))
    noise = [rng.uniform(-0.08, 0.08, (n, 7)) for _ in range(12)]
    for k in range(6):
        full.step(joint_angles=q0 + noise[k])
        sub.step(joint_angles=(q0 + noise[k])[[1, 3]])
    frozen = full.estimator.state.joint_angles[[0, 2, 4, 5]].copy()
    frozen_cmd = full.last_command[[0, 2, 4, 5]].copy()
    for k in range(6, 12):
        a = full.step(joint_angles=(q0 + noise[k])[[1, 3]], rows=[1, 3])
        b = sub.step(joint_angles=(q0 + noise[k])[[1, 3]])
        assert a.joint_rates.shape == (2, 7)
        np.testing.assert_allclose(a.joint_rates, b.joint_rates, rtol=0, atol=1e-7)
        np.testing.assert_allclose(a.state.joint_angles, b.state.joint_angles, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(full.estimator.state.joint_angles[[0, 2, 4, 5]], frozen)
    np.testing.assert_array_equal(full.last_command[[0, 2, 4, 5]], frozen_cmd)
    assert full.run_steps.tolist() == [6, 12, 6, 12, 6, 6]
    mask = np.zeros(n, bool)
    mask[[0, 5]] = True
    assert full.step(rows=mask).joint_rates.shape == (2, 7)
    with pytest.raises(ValueError, match="distinct indices"):
        full.step(rows=[1, 1])
    with pytest.raises(ValueError, match=r"joint_angles: expected shape \(2, 7\)"):
        full.step(joint_angles=q0, rows=[0, 1])
