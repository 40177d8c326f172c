"""The uncertainty-aware safety filter, the adaptive measurement model, the hand-camera correction and the
joint offset learnt from the base's attitude."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from plant.collision import pair_distance_gradients, pair_distances
from plant.dynamics import PlantState
from plant.kinematics import arm_kinematics_B, arm_pose_B, quat_rotate_body, quat_to_rotation, rotate_vector
from plant.params import (
    DEFAULT_PARAMS,
    PAPER_BASE_POSITION,
    PAPER_STARTS,
    PAPER_TARGET_DIRECTION,
    PAPER_TARGET_POSITION,
    RobotParams,
)
from runtime import Controller, RuntimeConfig, SafetyFilter, StateEstimator
from runtime.estimator import CameraMeasurement, _JointFilter, _kalman_joint_step, _kalman_joint_step_reference
from runtime.safety import caution_speed

LIMIT, DT = 0.15, 0.03


def _close_states(rng: np.random.Generator, n: int) -> np.ndarray:
    """Configurations with the elbow folded: some link pair within 0.1–0.3 m."""
    q = rng.uniform(-1.5, 1.5, (n, 7))
    q[:, 3] = rng.choice([-1, 1], n) * rng.uniform(2.3, 2.9, n)
    return q


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b))))


# -- the safety filter with the estimate's covariance and the caution box ------------------------

def test_filter_with_covariance_and_speed_equals_the_reference() -> None:
    rng = np.random.default_rng(3)
    n = 300
    q = _close_states(rng, n)
    arm = arm_pose_B(q)
    d, G = pair_distance_gradients(arm.joint_positions, arm.joint_axes)
    u = 0.3 * np.sign(-G[np.arange(n), d.argmin(-1)])  # straight at the closest pair
    u[::9] = rng.uniform(-0.4, 0.4, (len(u[::9]), 7))
    u[::37, 1] = np.nan
    var = rng.uniform(0, np.deg2rad(4.0), (n, 7)) ** 2
    var[::5] = 0.0
    var[1::4, 2] = rng.uniform(0.0, 0.25, len(var[1::4])) ** 2  # some joints uncertain enough to slow or stop
    streak = rng.integers(0, 4, (n, 7)) * (rng.random((n, 7)) < 0.05)
    filt = SafetyFilter(LIMIT, DT, RuntimeConfig(uncertainty_kappa=3.0))
    cmd, rep = filt.filter_batch(u, q, arm, var, streak)
    ref, rep_ref = filt.filter_batch_reference(u, q, arm, var, streak)
    assert _rel(cmd, ref) <= 1e-12
    for name in ("non_finite", "rate_limited", "joint_limited", "collision_active", "backed_off", "stopped",
                 "predicted_exact", "closest_pair", "slowed"):
        np.testing.assert_array_equal(getattr(rep, name), getattr(rep_ref, name), err_msg=name)
    for name in ("d_min", "d_min_predicted", "d_min_lower", "change_norm", "speed"):
        assert _rel(getattr(rep, name), getattr(rep_ref, name)) <= 1e-12, name
    assert rep.slowed.any() and rep.collision_active.any() and (rep.d_min_lower < rep.d_min).any()
    speed = caution_speed(np.sqrt(var), streak, filt.config)
    assert (speed == 0).any() and ((speed > 0) & (speed < 1)).any() and (speed == 0.1).any()
    assert np.all(np.abs(cmd) <= LIMIT * speed[:, None] + 1e-15)
    assert np.all(rep.intervened_beyond_rate_clip[rep.slowed])


def test_an_exact_state_at_full_speed_is_filtered_as_before() -> None:
    rng = np.random.default_rng(4)
    q = _close_states(rng, 200)
    arm = arm_pose_B(q)
    u = rng.uniform(-0.3, 0.3, (200, 7))
    filt = SafetyFilter(LIMIT, DT)
    cmd, rep = filt.filter_batch(u, q, arm)
    cmd0, rep0 = filt.filter_batch(u, q, arm, np.zeros((200, 7)), np.zeros((200, 7), dtype=np.int64))
    np.testing.assert_array_equal(cmd, cmd0)
    np.testing.assert_array_equal(rep.d_min_lower, rep.d_min)
    assert not rep.slowed.any()


def test_the_lower_bound_never_crosses_the_contact_distance() -> None:
    """With an uncertain estimate the exact check holds ``min_k (d_k - u_k)`` above ``d_safe`` (or lets
    it only rise), and the barrier keeps the arm farther away than with an exact state."""
    rng = np.random.default_rng(5)
    q = _close_states(rng, 400)
    arm = arm_pose_B(q)
    d, G = pair_distance_gradients(arm.joint_positions, arm.joint_axes)
    u = 0.15 * np.sign(-G[np.arange(400), d.argmin(-1)])
    var = np.full((400, 7), np.deg2rad(4.0) ** 2)
    filt = SafetyFilter(LIMIT, DT, RuntimeConfig(uncertainty_kappa=3.0))
    cmd, rep = filt.filter_batch(u, q, arm, var)
    unc = filt.uncertainty_margins(G, var)
    d_after = pair_distances(arm_pose_B(q + DT * cmd).joint_positions)[0]
    lower_now, lower_after = (d - unc).min(-1), (d_after - unc).min(-1)
    safe_now = lower_now >= 0.1
    assert safe_now.sum() > 50 and (~safe_now).sum() > 30
    assert np.all(lower_after[safe_now] >= 0.1 - 1e-12)
    assert np.all(lower_after[~safe_now] >= lower_now[~safe_now] - 1e-12)
    exact, _ = filt.filter_batch(u, q, arm)
    d_exact = pair_distances(arm_pose_B(q + DT * exact).joint_positions)[0].min(-1)
    assert (d_after.min(-1) > d_exact + 1e-9).sum() > 50  # the margin widened where it mattered


def test_caution_speed() -> None:
    cfg = RuntimeConfig(caution_std_full=0.05, caution_std_stop=0.25, distrust_rejections=3, distrust_speed=0.0)
    std = np.full((5, 7), 0.01)
    std[1, 2], std[2, 4], std[3, 0] = 0.05, 0.15, 0.3
    streak = np.zeros((5, 7), dtype=np.int64)
    streak[4, 6] = 3
    np.testing.assert_allclose(caution_speed(std, streak, cfg), [1.0, 1.0, 0.5, 0.0, 0.0], rtol=1e-12)
    slow = RuntimeConfig(caution_std_full=0.05, caution_std_stop=0.25, distrust_rejections=3, distrust_speed=0.1)
    np.testing.assert_allclose(caution_speed(std, streak, slow), [1.0, 1.0, 0.5, 0.0, 0.1], rtol=1e-12)
    with pytest.raises(ValueError, match=r"caution_std_stop = 0.01 \(must be > caution_std_full\)"):
        RuntimeConfig(caution_std_stop=0.01)


# -- the adaptive measurement model ---------------------------------------------------------------

def test_adaptive_kalman_step_equals_the_reference() -> None:
    rng = np.random.default_rng(11)
    cfg = _JointFilter(0.03, 1e-6, 0.05 ** 2, 4.0, 3, adapt_gain=0.02, adapt_clip=3.0, min_measurement_var=1e-6)
    n = 400
    phi, P = rng.uniform(-2, 2, (n, 7)), rng.uniform(1e-6, 1e-2, (n, 7))
    R, m2 = rng.uniform(1e-6, 0.1, (n, 7)), rng.uniform(1e-6, 0.1, (n, 7))
    rejections = rng.integers(0, 3, (n, 7))
    u = rng.uniform(-0.15, 0.15, (n, 7))
    z = phi + rng.normal(0, 0.3, (n, 7))
    present = rng.uniform(size=(n, 7)) < 0.8
    z[~present] = np.nan
    got = _kalman_joint_step(phi, P, rejections, u, z, present, cfg, R, m2)
    want = _kalman_joint_step_reference(phi, P, rejections, u, z, present, cfg, R, m2)
    for name in ("phi", "P", "measurement_var", "innovation_m2"):
        np.testing.assert_allclose(getattr(got, name), getattr(want, name), rtol=1e-12, atol=0, err_msg=name)
    for name in ("rejections", "accepted", "rejected", "reinitialised"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    assert (got.measurement_var != R).any() and np.all(got.measurement_var[~present] == R[~present])


@pytest.mark.parametrize("sigma_deg", [5.0, 20.0])
def test_the_measurement_noise_follows_the_innovations(sigma_deg: float) -> None:
    """A still arm measured with Gaussian noise σ that the configuration does not know (it says
    uniform ±5°): the adapted σ_z ends within 15 % of σ, and at 20° the estimate is 2× better than
    with the fixed model, whose gate rejects most measurements."""
    rng = np.random.default_rng(2)
    n, sigma = 40, np.deg2rad(sigma_deg)
    q = np.tile(PAPER_STARTS["sec4.4"], (n, 1))
    st = PlantState(np.tile(PAPER_BASE_POSITION, (n, 1)), np.tile([1.0, 0, 0, 0], (n, 1)), q)
    errors = {}
    for steps in (50, 0):
        est = StateEstimator(st, DT, RuntimeConfig(noise_adapt_steps=steps))
        err = []
        for k in range(600):
            e = est.update(None, q + rng.normal(0, sigma, (n, 7)))
            if k >= 300:
                err.append(e.state.joint_angles - q)
        errors[steps] = float(np.sqrt(np.mean(np.square(err))))
        if steps:
            np.testing.assert_allclose(np.median(e.measurement_std), sigma, rtol=0.15)
    if sigma_deg == 20.0:
        assert errors[50] < 0.5 * errors[0]


# -- the hand camera --------------------------------------------------------------------------------

def _tip(state: PlantState) -> tuple[np.ndarray, np.ndarray]:
    arm = arm_pose_B(state.joint_angles)
    R = quat_to_rotation(state.base_quaternion_wxyz)
    return state.base_position + rotate_vector(R, arm.ee_position), R @ arm.link_rotations[:, 7]


def test_the_camera_reveals_a_joint_bias() -> None:
    """Every encoder +3°: the estimated tip is 4–12 cm off. A hand camera's view of the target (5 mm,
    0.2°) brings the estimate's view of the target (the target in the estimated end-effector frame:
    what the controller steers by) to the true one within 1 cm and 0.5°; the absolute tip is not
    observable from 2 m (a roll about the target direction moves it)."""
    rng = np.random.default_rng(0)
    n = 20
    q = np.tile(PAPER_STARTS["sec4.4"], (n, 1)) + rng.uniform(-0.3, 0.3, (n, 7))
    truth = PlantState(np.tile(PAPER_BASE_POSITION, (n, 1)), np.tile([1.0, 0, 0, 0], (n, 1)), q)
    bias = np.deg2rad(3.0)
    est = StateEstimator(PlantState(truth.base_position, truth.base_quaternion_wxyz, q + bias), DT)
    tp = np.tile(PAPER_TARGET_POSITION, (n, 1))
    td = np.tile(PAPER_TARGET_DIRECTION, (n, 1)).astype(float)
    p_true, R_true = _tip(truth)
    rel_true = np.einsum("nji,nj->ni", R_true, tp - p_true)
    dir_true = np.einsum("nji,nj->ni", R_true, td)
    p0, _ = _tip(est.state)
    assert np.linalg.norm(p0 - p_true, axis=-1).min() > 0.04
    for _ in range(200):
        cam = CameraMeasurement(rel_true + rng.normal(0, 0.005, (n, 3)), dir_true + rng.normal(0, 0.0035, (n, 3)),
                                np.ones(n, bool), tp, td, np.full(n, 0.005), np.full(n, 0.0035))
        e = est.update(None, q + bias, base_quaternion_wxyz=truth.base_quaternion_wxyz, camera=cam)
    assert e.camera_accepted is not None and e.camera_accepted.all()
    p_est, R_est = _tip(e.state)
    rel_est = np.einsum("nji,nj->ni", R_est, tp - p_est)
    dir_est = np.einsum("nji,nj->ni", R_est, td)
    rel0 = np.einsum("nji,nj->ni", _tip(PlantState(truth.base_position, truth.base_quaternion_wxyz, q + bias))[1],
                     tp - p0)
    assert np.linalg.norm(rel0 - rel_true, axis=-1).min() > 0.04
    assert np.linalg.norm(rel_est - rel_true, axis=-1).max() < 0.01
    angle = np.arccos(np.clip(np.einsum("ni,ni->n", dir_est, dir_true), -1, 1))
    assert np.rad2deg(angle).max() < 0.5
    # a measurement far off (a wrong target) is gated out
    far = CameraMeasurement(rel_true + 1.0, dir_true, np.ones(n, bool), tp, td, np.full(n, 0.005), np.full(n, 0.0035))
    e2 = est.update(None, q + bias, base_quaternion_wxyz=truth.base_quaternion_wxyz, camera=far)
    assert e2.camera_rejected is not None and e2.camera_rejected.all()
    np.testing.assert_array_equal(e2.joint_offset, e.joint_offset)


def test_an_offset_the_camera_taught_is_not_refused_by_the_attitudes_limit() -> None:
    """Every encoder +3°, the camera's view every step and the offset learnt from the attitude too: the camera's
    offsets pass the attitude's 2° limit and stay, no run refused (the limit judges what the attitude alone
    taught)."""
    rng = np.random.default_rng(0)
    n = 20
    q = np.tile(PAPER_STARTS["sec4.4"], (n, 1)) + rng.uniform(-0.3, 0.3, (n, 7))
    truth = PlantState(np.tile(PAPER_BASE_POSITION, (n, 1)), np.tile([1.0, 0, 0, 0], (n, 1)), q)
    bias = np.deg2rad(3.0)
    est = StateEstimator(PlantState(truth.base_position, truth.base_quaternion_wxyz, q + bias), DT,
                         RuntimeConfig(attitude_offset=True))
    tp, td = np.tile(PAPER_TARGET_POSITION, (n, 1)), np.tile(PAPER_TARGET_DIRECTION, (n, 1)).astype(float)
    p_true, R_true = _tip(truth)
    rel_true, dir_true = np.einsum("nji,nj->ni", R_true, tp - p_true), np.einsum("nji,nj->ni", R_true, td)
    for _ in range(200):
        cam = CameraMeasurement(rel_true + rng.normal(0, 0.005, (n, 3)), dir_true + rng.normal(0, 0.0035, (n, 3)),
                                np.ones(n, bool), tp, td, np.full(n, 0.005), np.full(n, 0.0035))
        e = est.update(None, q + bias, base_quaternion_wxyz=truth.base_quaternion_wxyz, camera=cam)
    assert e.attitude_refused is not None and not e.attitude_refused.any()
    assert np.rad2deg(np.abs(e.joint_offset).max()) > 2.0


def test_camera_rows_jacobian_by_finite_differences() -> None:
    """The camera's measurement model moves as its Jacobian says (the fixed-base tip Jacobian in B)."""
    rng = np.random.default_rng(1)
    q = rng.uniform(-1, 1, (1, 7))
    arm = arm_kinematics_B(q)
    dq = 1e-6 * rng.standard_normal(7)
    arm2 = arm_kinematics_B(q + dq)
    twist = arm.J_E__B[0] @ dq
    np.testing.assert_allclose(arm2.ee_position[0] - arm.ee_position[0], twist[:3], atol=1e-10)
    dn = arm2.link_rotations[0, 7][:, 1] - arm.link_rotations[0, 7][:, 1]
    np.testing.assert_allclose(dn, np.cross(twist[3:], arm.link_rotations[0, 7][:, 1]), atol=1e-10)


def test_session_camera_inputs_are_checked(policy, start_state) -> None:
    session = Controller(policy).session(start_state)
    with pytest.raises(ValueError, match="target_position_E, target_direction_E: expected both or neither"):
        session.step(joint_angles=start_state.joint_angles, target_position_E=[0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="target_direction_E: expected a non-zero vector"):
        session.step(joint_angles=start_state.joint_angles, target_position_E=[0.1, 0.2, 0.3],
                     target_direction_E=[0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="camera_std: expected positive standard deviations"):
        session.step(joint_angles=start_state.joint_angles, target_position_E=[0.1, 0.2, 0.3],
                     target_direction_E=[0.0, 1.0, 0.0], camera_std=[0.0, 0.01])
    assert session.steps == 0  # checked before the estimator moved
    out = session.step(joint_angles=start_state.joint_angles, target_position_E=[0.1, 0.2, 0.3],
                       target_direction_E=[0.0, 1.0, 0.0])
    assert out.estimate is not None and out.estimate.joint_offset is not None


def test_a_camera_noise_that_squares_to_zero_is_floored_not_a_singular_solve(policy, start_state) -> None:
    """A camera noise of 1e-200 (positive, as the sessions API takes it) squares to 0: the offset update
    takes CAMERA_STD_FLOOR instead, and the step answers with finite numbers (it raised LinAlgError)."""
    from runtime.estimator import CAMERA_STD_FLOOR

    session = Controller(policy).session(start_state)
    for std in ([1e-200, 1e-200], [0.005, 1e-200], [CAMERA_STD_FLOOR, CAMERA_STD_FLOOR]):
        out = session.step(joint_angles=start_state.joint_angles, target_position_E=[0.1, 0.2, 0.3],
                           target_direction_E=[0.0, 1.0, 0.0], camera_std=std)
        assert out.estimate is not None and np.isfinite(out.estimate.joint_offset).all()
        assert np.isfinite(out.joint_rates).all()
        assert bool(out.estimate.camera_accepted) or bool(out.estimate.camera_rejected)


# -- the offset from the base's attitude ----------------------------------------------------------

def _fly(n: int, steps: int, bias: np.ndarray, noise_deg: float, config: RuntimeConfig, seed: int = 0,
         push_at: int | None = None, plant_params: RobotParams = DEFAULT_PARAMS,
         attitude_std: float = 0.0, outage_from: int | None = None) -> tuple[StateEstimator, list, PlantState]:
    """``n`` arms moved by smooth joint rates (up to 0.15 rad/s) on the plant (of ``plant_params``; the
    estimator keeps the model's), their encoders off by ``bias`` (rad, per joint) plus a uniform error of
    ±``noise_deg``, the base attitude measured with a white error of ``attitude_std`` rad per body axis (0:
    exactly), and not at all from step ``outage_from`` on; the estimates of every step and the last true
    state."""
    from plant.dynamics import step as plant_step

    rng = np.random.default_rng(seed)
    truth = PlantState(np.zeros((n, 3)), np.tile([1.0, 0, 0, 0], (n, 1)), rng.uniform(-1, 1, (n, 7)))
    a = np.deg2rad(noise_deg)

    def measured(s: PlantState) -> np.ndarray:
        return s.joint_angles + bias + (rng.uniform(-a, a, (n, 7)) if a else 0.0)

    est = StateEstimator(PlantState(truth.base_position, truth.base_quaternion_wxyz, measured(truth)), DT, config)
    freq, phase = rng.uniform(0.05, 0.3, (n, 7)), rng.uniform(0, 2 * np.pi, (n, 7))
    out = []
    for k in range(steps):
        u = LIMIT * np.sin(freq * k * DT + phase)
        truth, _ = plant_step(truth, u, DT, plant_params)
        if k == push_at:  # something turned the base that the joints did not: a push, a thruster
            truth = PlantState(truth.base_position, quat_rotate_body(truth.base_quaternion_wxyz,
                                                                     np.tile([0.0, 0.0, 0.01], (n, 1))),
                               truth.joint_angles)
        q = truth.base_quaternion_wxyz
        if attitude_std:
            q = quat_rotate_body(q, rng.standard_normal((n, 3)) * attitude_std)
        if outage_from is not None and k >= outage_from:
            q = None
        out.append(est.update(u, measured(truth), base_quaternion_wxyz=q, base_position=truth.base_position))
    return est, out, truth


@pytest.mark.parametrize("joint", [2, 5])
def test_the_base_attitude_reveals_a_shoulder_or_elbow_bias(joint: int) -> None:
    """+1° on joint 2 (the shoulder) or joint 5 (the elbow), no other error: the base turns as the true
    joints turn it, so within 1000 steps (30 s) of motion, the base's moments of inertia learnt with it,
    the learnt offset is that joint's 1° to 0.05°, joints 2–6's within 0.05° of 0, the wrist's (7, 8),
    which hardly turn the base, within 0.1°, and the estimate of joints 2–6 is the true angle to 0.05°."""
    bias = np.zeros(7)
    bias[joint - 2] = np.deg2rad(1.0)
    _, out, truth = _fly(6, 1000, bias, 0.0, RuntimeConfig(attitude_offset=True))
    offset = np.rad2deg(out[-1].joint_offset)
    np.testing.assert_allclose(offset[:, joint - 2], 1.0, atol=0.05)
    others = offset - np.rad2deg(bias)
    assert np.abs(others[:, :5]).max() < 0.05
    assert np.abs(others[:, 5:]).max() < 0.1
    assert np.abs(out[-1].base_inertia_error).max() < 0.01  # the model's base is the plant's
    error = np.rad2deg(out[-1].state.joint_angles - truth.joint_angles)
    assert np.abs(error[:, :5]).max() < 0.05
    # without the attitude the offset stays unknown: the estimate keeps the whole degree
    _, plain, truth = _fly(6, 700, bias, 0.0, RuntimeConfig())
    np.testing.assert_allclose(np.rad2deg(plain[-1].state.joint_angles - truth.joint_angles)[:, joint - 2], 1.0,
                               atol=1e-6)


def _base_off_the_model(scale: tuple[float, float, float]) -> RobotParams:
    return replace(DEFAULT_PARAMS, base_inertia_diag=tuple(np.multiply(DEFAULT_PARAMS.base_inertia_diag, scale)))


def test_a_base_heavier_or_lighter_than_the_model_is_learnt_not_taken_for_a_bias() -> None:
    """The plant's base moments of inertia +15 %, -10 %, +5 % off the model's (a mass-properties error), no
    encoder bias: its turn differs from the model's prediction by about a tenth. Learnt with the base's moments,
    the moments come out within 1 % of the truth and the offsets stay within 0.05°. Learnt as an offset alone
    (``attitude_inertia_prior_std=0``) that difference drives the offsets degrees away (with no limit, more than
    10°); the limit (``attitude_offset_limit``, 2°) refuses every run within 1 s of learning, its offset set back
    to zero and its estimate the filtered measurement again."""
    plant = _base_off_the_model((1.15, 0.9, 1.05))
    _, out, truth = _fly(6, 1000, np.zeros(7), 0.0, RuntimeConfig(attitude_offset=True), plant_params=plant)
    np.testing.assert_allclose(out[-1].base_inertia_error, np.tile([0.15, -0.1, 0.05], (6, 1)), atol=0.01)
    assert np.abs(np.rad2deg(out[-1].joint_offset)).max() < 0.05
    assert np.abs(np.rad2deg(out[-1].state.joint_angles - truth.joint_angles)).max() < 0.05
    assert not out[-1].attitude_refused.any()
    fixed_moments = RuntimeConfig(attitude_offset=True, attitude_inertia_prior_std=0.0)
    _, astray, _ = _fly(6, 1000, np.zeros(7), 0.0, replace(fixed_moments, attitude_offset_limit=np.inf),
                        plant_params=plant)
    assert np.abs(np.rad2deg(astray[-1].joint_offset)).max() > 10.0 and not astray[-1].attitude_refused.any()
    _, fixed, truth = _fly(6, 1000, np.zeros(7), 0.0, fixed_moments, plant_params=plant)
    first = [next(k for k, e in enumerate(fixed) if e.attitude_refused[i]) for i in range(6)]
    assert max(first) < 50 + 33  # the 50 turns that measure the noise, then less than a second
    assert max(np.abs(np.rad2deg(e.joint_offset)).max() for e in fixed) <= 2.0 + 0.1  # refused as it passes 2°
    assert all(e.attitude_refused[i] for e in fixed[max(first):] for i in range(6))  # for the rest of the run
    assert not fixed[-1].joint_offset.any() and not fixed[-1].base_inertia_error.any()
    np.testing.assert_allclose(fixed[-1].state.joint_angles, truth.joint_angles, atol=1e-9)


def test_through_a_star_tracker_outage_the_attitude_is_predicted_with_the_learnt_moments() -> None:
    """The base +15 %, -10 %, +5 % off the model's, its attitude measured for 30 s, then not for 30 s (an
    outage, through 7-22° of base turn): the estimator predicts the attitude with the moments it learnt, to
    0.01° of the truth at the outage's end and the base position to 0.01 mm; with the model's moments (no
    attitude offset learnt) the same prediction ends 0.5-2.5° off."""
    from plant.kinematics import quat_log, quat_multiply

    def attitude_error_deg(e, truth: PlantState) -> np.ndarray:
        dq = quat_multiply(e.state.base_quaternion_wxyz * np.array([1.0, -1, -1, -1]), truth.base_quaternion_wxyz)
        return np.rad2deg(np.linalg.norm(quat_log(dq), axis=1))

    plant = _base_off_the_model((1.15, 0.9, 1.05))
    _, out, truth = _fly(6, 2000, np.zeros(7), 0.0, RuntimeConfig(attitude_offset=True), plant_params=plant,
                         outage_from=1000)
    np.testing.assert_allclose(out[999].base_inertia_error, np.tile([0.15, -0.1, 0.05], (6, 1)), atol=0.01)
    assert attitude_error_deg(out[-1], truth).max() < 0.01
    assert np.abs(out[-1].state.base_position - truth.base_position).max() < 1e-5
    _, nominal, truth = _fly(6, 2000, np.zeros(7), 0.0, RuntimeConfig(), plant_params=plant, outage_from=1000)
    err = attitude_error_deg(nominal[-1], truth)
    assert err.min() > 0.5 and err.max() < 2.5


def test_a_bias_on_a_base_off_the_model_is_learnt_with_it() -> None:
    """+1° on joint 2 on a base whose moments are +15 %, -10 %, +5 % off the model's: both are learnt, the
    offset to 0.05° and the moments to 1 %, within 1000 steps."""
    bias = np.zeros(7)
    bias[0] = np.deg2rad(1.0)
    _, out, _ = _fly(6, 1000, bias, 0.0, RuntimeConfig(attitude_offset=True),
                     plant_params=_base_off_the_model((1.15, 0.9, 1.05)))
    np.testing.assert_allclose(np.rad2deg(out[-1].joint_offset[:, :5]), np.tile([1.0, 0, 0, 0, 0], (6, 1)), atol=0.05)
    np.testing.assert_allclose(out[-1].base_inertia_error, np.tile([0.15, -0.1, 0.05], (6, 1)), atol=0.01)


@pytest.mark.parametrize("arcsec", [5.0, 20.0])
def test_a_star_tracker_noisier_than_modelled_is_measured_before_it_is_learnt_from(arcsec: float) -> None:
    """The attitude measured with 5″ or 20″ of white noise per axis, 2 to 10 times the modelled 1e-5 rad of a
    step's turn, no bias: the first 50 turns measure the noise (the model's √2 σ of a turn, to 20 %), and
    after 1000 steps the offsets stay within 0.1° rms of zero. Learnt from at once at the modelled noise
    (what the update did before it measured the noise) they went astray: the test pins that too (with no limit
    on the offset, which would refuse the runs that go farthest)."""
    from validation.noise import ARCSEC

    est, out, _ = _fly(8, 1000, np.zeros(7), 0.0, RuntimeConfig(attitude_offset=True), attitude_std=arcsec * ARCSEC)
    np.testing.assert_allclose(np.sqrt(est._run.turn_var), np.sqrt(2.0) * arcsec * ARCSEC, rtol=0.2)
    assert np.sqrt(np.mean(np.rad2deg(out[-1].joint_offset) ** 2)) < 0.1
    assert not out[-1].attitude_refused.any()
    _, blind, _ = _fly(8, 1000, np.zeros(7), 0.0, RuntimeConfig(attitude_offset=True, noise_adapt_steps=0,
                                                               attitude_offset_limit=np.inf),
                       attitude_std=arcsec * ARCSEC)
    assert np.sqrt(np.mean(np.rad2deg(blind[-1].joint_offset) ** 2)) > 0.2


def test_a_bias_is_learnt_through_a_noisy_star_tracker() -> None:
    """+1° on joint 2 with the attitude measured to 5″ per axis: learnt to 0.1° within 1000 steps."""
    from validation.noise import ARCSEC

    bias = np.zeros(7)
    bias[0] = np.deg2rad(1.0)
    _, out, _ = _fly(6, 1000, bias, 0.0, RuntimeConfig(attitude_offset=True), attitude_std=5.0 * ARCSEC)
    np.testing.assert_allclose(np.rad2deg(out[-1].joint_offset[:, 0]), 1.0, atol=0.1)


def test_the_attitude_prediction_is_the_plants_own() -> None:
    """No bias, no noise: the base's measured turn is the predicted one step by step (Simpson's rule on the
    plant's own momentum map), so the offset stays zero to 1e-4°, every step accepted."""
    _, out, _ = _fly(6, 300, np.zeros(7), 0.0, RuntimeConfig(attitude_offset=True))
    assert max(np.abs(np.rad2deg(e.joint_offset)).max() for e in out) < 1e-4
    assert not any(e.attitude_rejected.any() for e in out)


def test_under_joint_noise_the_attitude_offset_costs_little() -> None:
    """Uniform ±5° on every joint (the paper's Section 4.4), no bias: the filtered joints' error is
    correlated over many steps and the update counts it so; after 1000 steps the learnt offsets stay
    within 0.25° (rms) of zero and the estimate is at most 0.1° (rms) worse than without them."""
    n = 48
    _, att, truth = _fly(n, 1000, np.zeros(7), 5.0, RuntimeConfig(attitude_offset=True), seed=1)
    _, plain, truth_plain = _fly(n, 1000, np.zeros(7), 5.0, RuntimeConfig(), seed=1)
    np.testing.assert_array_equal(truth.joint_angles, truth_plain.joint_angles)
    assert np.sqrt(np.mean(np.rad2deg(att[-1].joint_offset) ** 2, axis=0)).max() < 0.25

    def rms(e, t: PlantState) -> float:
        return float(np.sqrt(np.mean(np.rad2deg(e.state.joint_angles - t.joint_angles) ** 2)))

    assert rms(att[-1], truth) < rms(plain[-1], truth_plain) + 0.1


def test_a_turn_the_joints_did_not_make_is_not_learnt_from() -> None:
    """A 0.01 rad turn of the base that no joint motion made (a push) is gated out: that step's offset
    update is skipped, and the offset stays where it was; one in the first 50 steps, which only measure the
    turn's noise, does not inflate that noise (clipped)."""
    _, out, _ = _fly(4, 100, np.zeros(7), 0.0, RuntimeConfig(attitude_offset=True), push_at=80)
    assert out[80].attitude_rejected.all() and not out[79].attitude_rejected.any()
    np.testing.assert_array_equal(out[80].joint_offset, out[79].joint_offset)
    assert not out[81].attitude_rejected.any()  # the next step is measured from the pushed attitude
    est, early, _ = _fly(4, 60, np.zeros(7), 0.0, RuntimeConfig(attitude_offset=True), push_at=20)
    assert not any(e.attitude_rejected.any() for e in early[:50])  # measuring, not learning
    assert (np.sqrt(est._run.turn_var) < 3e-5).all()


def test_only_a_step_between_two_measured_attitudes_is_learnt_from() -> None:
    """The first 50 measured turns only measure the turn's noise; then a step without the base attitude leaves
    the offset as it was, and so does the next one, whose start attitude is the model's prediction rather than
    a measurement; from then on it learns again."""
    from plant.dynamics import step as plant_step

    bias = np.zeros(7)
    bias[0] = np.deg2rad(1.0)
    rng = np.random.default_rng(2)
    truth = PlantState(np.zeros((3, 3)), np.tile([1.0, 0, 0, 0], (3, 1)), rng.uniform(-1, 1, (3, 7)))
    est = StateEstimator(PlantState(truth.base_position, truth.base_quaternion_wxyz, truth.joint_angles + bias), DT,
                         RuntimeConfig(attitude_offset=True))
    u = np.full((3, 7), 0.1)
    offsets = []
    for k in range(90):
        truth, _ = plant_step(truth, u, DT)
        quat = None if k == 80 else truth.base_quaternion_wxyz
        offsets.append(est.update(u, truth.joint_angles + bias, base_quaternion_wxyz=quat).joint_offset)
    np.testing.assert_array_equal(offsets[49], 0.0)  # the first 50 turns measure the turn's noise
    assert np.abs(offsets[79] - offsets[78]).max() > 0  # learning
    np.testing.assert_array_equal(offsets[80], offsets[79])  # no attitude
    np.testing.assert_array_equal(offsets[81], offsets[80])  # from a predicted attitude
    assert np.abs(offsets[82] - offsets[81]).max() > 0  # learning again


@pytest.mark.parametrize("field", ["attitude_offset_prior_std", "attitude_increment_std", "attitude_gate_sigma",
                                   "attitude_offset_limit"])
def test_attitude_offset_settings_are_checked(field: str) -> None:
    with pytest.raises(ValueError, match=f"{field} = 0.0 \\(must be > 0\\)"):
        RuntimeConfig(**{field: 0.0})


def test_the_compiled_attitude_offset_update_equals_the_reference_over_many_steps() -> None:
    """The estimator with the attitude's offset (production: one compiled attitude step) against its NumPy
    reference (``_update_reference``), fed the same measurements for 400 steps: +1° on joint 2, ±2° noise,
    a base off the model's by +10 % in one moment, every 7th step without a quaternion (that step and the
    next learn nothing), a push at step 201 (gated out). The offsets, the base's moments and the estimate
    stay equal to 1e-7 relative (the forward differences' rounding, 1e-9 a step), every gate flag equal."""
    from plant.dynamics import step as plant_step

    rng = np.random.default_rng(4)
    n = 4
    plant = _base_off_the_model((1.1, 1.0, 1.0))
    truth = PlantState(np.zeros((n, 3)), np.tile([1.0, 0, 0, 0], (n, 1)), rng.uniform(-1, 1, (n, 7)))
    bias = np.zeros(7)
    bias[0] = np.deg2rad(1.0)
    config = RuntimeConfig(attitude_offset=True)
    start = PlantState(truth.base_position, truth.base_quaternion_wxyz, truth.joint_angles + bias)
    est, ref = StateEstimator(start, DT, config), StateEstimator(start, DT, config)
    freq, phase = rng.uniform(0.05, 0.3, (n, 7)), rng.uniform(0, 2 * np.pi, (n, 7))
    rejected = 0
    for k in range(400):
        u = LIMIT * np.sin(freq * k * DT + phase)
        truth, _ = plant_step(truth, u, DT, plant)
        if k == 201:
            truth = PlantState(truth.base_position, quat_rotate_body(truth.base_quaternion_wxyz,
                                                                     np.tile([0.0, 0.0, 0.01], (n, 1))),
                               truth.joint_angles)
        z = truth.joint_angles + bias + rng.uniform(-1, 1, (n, 7)) * np.deg2rad(2.0)
        q = None if k % 7 == 3 else truth.base_quaternion_wxyz
        got = est.update(u, z, base_quaternion_wxyz=q, base_position=truth.base_position)
        want = ref._update_reference(u, z, base_quaternion_wxyz=q, base_position=truth.base_position)
        np.testing.assert_array_equal(got.attitude_rejected, want.attitude_rejected, err_msg=f"step {k}")
        rejected += int(got.attitude_rejected.sum())
        for name, a, b in (("offset", got.joint_offset, want.joint_offset),
                           ("inertia", got.base_inertia_error, want.base_inertia_error),
                           ("joints", got.state.joint_angles, want.state.joint_angles)):
            assert np.abs(a - b).max() <= 1e-7 * max(np.abs(b).max(), 1e-3), f"step {k}: {name}"
    assert rejected >= n  # the push, in every run
    assert np.abs(np.rad2deg(got.joint_offset[:, 0]) - 1.0).max() < 0.3
