"""The session's compiled control step (the estimator update, the kinematics and the observation in one
kernel, the safety filter in another) against the unfused NumPy reference, step by step over many steps;
a single run against the same run in a batch; non-finite caller data refused by the fused kernels."""

from __future__ import annotations

import numpy as np
import pytest

from plant import kernels
from plant.dynamics import PlantState, base_velocity, kinematics_reference
from plant.observation import DEFAULT_OBSERVATION_PARAMS, build_observation_reference
from plant.params import DEFAULT_PARAMS, PAPER_STARTS
from runtime import Controller, Policy, RuntimeConfig, StateEstimator
from tests.plant.test_kernels import assert_rel

ESTIMATE_ARRAYS = ("joint_std", "measurement_std", "joint_offset")
ESTIMATE_FLAGS = ("accepted", "rejected", "missing", "reinitialised", "rejection_streak")
REPORT_FIELDS = ("non_finite", "rate_limited", "joint_limited", "collision_active", "backed_off", "stopped",
                 "d_min", "d_min_predicted", "predicted_exact", "closest_pair", "change_norm", "slowed",
                 "d_min_lower", "speed")


def _starts(n: int, rng: np.random.Generator) -> PlantState:
    q0 = np.array([PAPER_STARTS[k] for k in sorted(PAPER_STARTS)])[np.arange(n) % len(PAPER_STARTS)]
    q0 = q0 + rng.uniform(-0.2, 0.2, q0.shape)
    q0[0, 3] = 2.6  # one arm folded at the elbow: the barrier acts on it
    return PlantState(np.array([0.0, 0.0, 1.0]) + rng.uniform(-0.1, 0.1, (n, 3)), np.tile([1.0, 0, 0, 0], (n, 1)), q0)


def _measurement(k: int, truth: PlantState, rng: np.random.Generator) -> dict:
    """Step ``k``'s sensors: noisy joints with lost entries and outliers, the attitude on most steps, the
    base position on some, a measured base velocity for some runs on some steps."""
    n = truth.joint_angles.shape[0]
    z = truth.joint_angles + rng.uniform(-0.087, 0.087, (n, 7))
    z[rng.uniform(size=(n, 7)) < 0.05] += 0.8  # outliers: the gate rejects them
    mask = rng.uniform(size=(n, 7)) < 0.9
    z[~mask] = np.nan  # never read
    out: dict = {"joint_angles": z, "joint_mask": mask}
    if k % 4 != 3:
        out["base_quaternion_wxyz"] = truth.base_quaternion_wxyz
    if k % 3 == 0:
        out["base_position"] = truth.base_position + rng.uniform(-0.01, 0.01, (n, 3))
    if k % 5 == 1:
        out["base_linear_velocity"] = [rng.uniform(-0.01, 0.01, 3) if i % 2 else None for i in range(n)]
    return out


def _model_velocity(given: list | None, kin, last: np.ndarray) -> np.ndarray | None:
    if given is None:
        return None
    v_model, _ = base_velocity(kin, last)
    return np.array([v_model[i] if row is None else row for i, row in enumerate(given)])


def test_session_steps_equal_the_unfused_numpy_reference(policy: Policy) -> None:
    """60 steps of 5 runs: every estimate, observation, command and safety report of the compiled session
    equals the NumPy reference (the estimator's ``_update_reference``, ``build_observation_reference`` and
    ``filter_batch_reference`` on the same proposal) to 1e-12, and every flag exactly."""
    rng = np.random.default_rng(3)
    n = 5
    start = _starts(n, rng)
    ctl = Controller(policy, RuntimeConfig())
    session = ctl.session(start)
    ref = StateEstimator(start, ctl.dt, ctl.config, ctl.params)
    tp, td = session.target_position, session.target_direction
    last = np.zeros((n, 7))
    truth = start
    seen = {"rejected": False, "missing": False, "collision_active": False}
    for k in range(60):
        meas = _measurement(k, truth, rng)
        res = session.step(**meas)
        want = ref._update_reference(last, meas["joint_angles"], meas["joint_mask"], meas.get("base_quaternion_wxyz"),
                                     meas.get("base_position"))
        got = res.estimate
        assert got is not None
        for name in ("base_position", "base_quaternion_wxyz", "joint_angles"):
            assert_rel(getattr(got.state, name), getattr(want.state, name), f"step {k}: state.{name}")
        for name in ("link_rotations", "joint_positions", "link_coms", "joint_axes", "com", "H_base__B", "J_E__B",
                     "J_gen_E__B"):
            assert_rel(getattr(got.arm, name), getattr(want.arm, name), f"step {k}: arm.{name}")
        for name in ESTIMATE_ARRAYS:
            assert_rel(getattr(got, name), getattr(want, name), f"step {k}: {name}")
        for name in ESTIMATE_FLAGS:
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=f"step {k}: {name}")
        kin = kinematics_reference(want.state, arm=want.arm)
        obs, der = build_observation_reference(
            want.state, kin, last, tp, td, policy.observation_params,
            base_linear_velocity=_model_velocity(meas.get("base_linear_velocity"), kin, last))
        assert_rel(res.observation, obs, f"step {k}: observation")
        assert_rel(res.d_et, der["d_et"], f"step {k}: d_et")
        assert_rel(res.a_et, der["a_et"], f"step {k}: a_et")
        cmd, report = ctl.safety.filter_batch_reference(res.proposed, want.state.joint_angles, want.arm,
                                                        want.joint_std ** 2, want.rejection_streak)
        assert_rel(res.joint_rates, cmd, f"step {k}: joint_rates")
        for name in REPORT_FIELDS:
            a, b = getattr(res.safety, name), getattr(report, name)
            if a.dtype == bool or a.dtype.kind == "i":
                np.testing.assert_array_equal(a, b, err_msg=f"step {k}: safety.{name}")
            else:
                assert_rel(a, b, f"step {k}: safety.{name}")
        seen["rejected"] |= bool(got.rejected.any())
        seen["missing"] |= bool(got.missing.any())
        seen["collision_active"] |= bool(res.safety.collision_active.any())
        last = res.joint_rates
        truth = PlantState(truth.base_position, truth.base_quaternion_wxyz, truth.joint_angles + ctl.dt * last)
    assert all(seen.values()), f"the steps did not exercise every branch: {seen}"


def test_a_single_run_equals_the_same_run_in_a_batch(policy: Policy) -> None:
    """One run stepped alone (results without the batch axis) and inside a batch of three: the same numbers."""
    rng = np.random.default_rng(8)
    start = _starts(3, rng)
    ctl = Controller(policy, RuntimeConfig())
    batch = ctl.session(start)
    alone = ctl.session(PlantState(start.base_position[1], start.base_quaternion_wxyz[1], start.joint_angles[1]))
    for k in range(20):
        meas = _measurement(k, start, rng)
        meas.pop("base_linear_velocity", None)
        rb = batch.step(**meas)
        r1 = alone.step(**{key: v[1] for key, v in meas.items()})
        assert r1.joint_rates.shape == (7,) and r1.safety.d_min.shape == ()
        np.testing.assert_array_equal(r1.joint_rates, rb.joint_rates[1])
        np.testing.assert_array_equal(r1.observation, rb.observation[1])
        assert r1.estimate is not None and rb.estimate is not None
        np.testing.assert_array_equal(r1.estimate.state.joint_angles, rb.estimate.state.joint_angles[1])
        np.testing.assert_array_equal(r1.estimate.arm.H_base__B[0], rb.estimate.arm.H_base__B[1])
        assert r1.safety.row() == rb.safety.row(1)
        assert r1.row() == rb.row(1)
        for name in REPORT_FIELDS:
            assert type(getattr(r1.safety, name)) is type(getattr(rb.safety, name)[1]), name
    single = ctl.act(PlantState(start.base_position[1], start.base_quaternion_wxyz[1], start.joint_angles[1]))
    batched = ctl.act(start)
    np.testing.assert_array_equal(single.joint_rates, batched.joint_rates[1])
    assert single.row() == batched.row(1)


def test_non_finite_caller_data_is_refused_before_the_session_moves(policy: Policy) -> None:
    ctl = Controller(policy, RuntimeConfig())
    q = np.array(PAPER_STARTS["fig13"])
    session = ctl.session(PlantState(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0, 0, 0]), q))
    session.step(joint_angles=q)
    before, steps, last = session.estimator._run, session.steps, session.last_command
    bad = q.copy()
    bad[2] = np.nan
    with pytest.raises(ValueError, match="joint_angles: expected finite values where the mask"):
        session.step(joint_angles=bad)
    with pytest.raises(ValueError, match="base_position: expected finite values"):
        session.step(joint_angles=q, base_position=[0.0, np.inf, 1.0])
    with pytest.raises(ValueError, match="base_linear_velocity: expected finite values"):
        session.step(joint_angles=q, base_linear_velocity=[0.0, np.nan, 0.0])
    assert session.estimator._run is before and session.steps == steps and session.last_command is last
    mask = np.ones(7, bool)
    mask[2] = False
    session.step(joint_angles=bad, joint_mask=mask)  # NaN where the mask says absent is never read


def _kernel_args(n: int = 1) -> dict:
    phi = np.tile(np.array(PAPER_STARTS["fig13"]), (n, 1))
    arm = kernels.arm_kinematics(phi, kernels.packed_params(DEFAULT_PARAMS))
    none = np.zeros(n, dtype=np.bool_)
    return dict(phi=phi, P=np.full((n, 7), 1e-3), rejections=np.zeros((n, 7), dtype=np.int64),
                quat0=np.tile([1.0, 0, 0, 0], (n, 1)), com0=np.zeros((n, 3)), count0=np.ones(n), H0=arm[5],
                R=np.full((n, 7), 2.5e-3), m2=np.full((n, 7), 5e-3), offset=np.zeros((n, 7)),
                base_moments=np.zeros((n, 3)), use_offset=False,
                u=np.zeros((n, 7)), z=phi.copy(), present=np.ones((n, 7), dtype=np.bool_),
                q_meas=np.tile([1.0, 0, 0, 0], (n, 1)), has_q=True, r0_meas=np.zeros((n, 3)), has_r0=True,
                observe=True, qd=np.zeros((n, 7)), tp=np.tile([0.5, 1.6, 1.0], (n, 1)),
                td=np.tile([0.0, 1.0, 0.0], (n, 1)), v0=np.zeros((n, 3)), has_v0=none, w0=np.zeros((n, 3)),
                has_w0=none, pv=kernels.packed_params(DEFAULT_PARAMS),
                constants=np.array([0.03, 1e-6, 4.0, 8.0, 0.02, 3.0, 1e-6, 0.01]),
                features=DEFAULT_OBSERVATION_PARAMS.kernel_params)


@pytest.mark.parametrize(("field", "message"), [
    ("z", "joint_angles: expected finite values where the mask"), ("u", "commanded_rates: expected finite"),
    ("q_meas", "base_quaternion_wxyz: expected finite"), ("r0_meas", "base_position: expected finite"),
    ("v0", "base velocities: expected finite"), ("tp", "target: expected finite"), ("qd", "last_action: expected"),
    ("phi", "joint estimate: expected finite"), ("com0", "estimator state: expected finite"),
    ("base_moments", "estimator state: expected finite")])
def test_the_fused_kernels_refuse_non_finite_input(field: str, message: str) -> None:
    """A NaN in any array argument of the fused kernels raises ``ValueError`` naming it (the kernels check
    before they compute), never a number."""
    args = _kernel_args()
    args[field] = args[field].copy()
    args[field].reshape(-1)[0] = np.nan
    if field == "v0":
        args["has_v0"] = np.ones(1, dtype=np.bool_)
    with pytest.raises(ValueError, match=message):
        kernels.estimate_and_observe(*args.values())
    if field in ("v0", "tp", "qd"):
        a = args
        with pytest.raises(ValueError, match=message):
            kernels.kinematics_and_observe(a["com0"], a["quat0"], a["phi"], a["qd"], a["tp"], a["td"], a["v0"],
                                           a["has_v0"], a["w0"], a["has_w0"], a["pv"], a["features"])
    ok = _kernel_args()
    out = kernels.estimate_and_observe(*ok.values())
    assert np.isfinite(out[6]).all() and out[6].shape == (1, 59) and np.isfinite(out[7]).all()
