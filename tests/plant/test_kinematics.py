"""Invariants of the free-floating model: Jacobians vs finite differences, momentum, CoM."""

from dataclasses import replace

import numpy as np
import pytest

from plant.collision import min_link_distance
from plant.dynamics import PlantState, base_velocity, batched_state, kinematics, step
from plant.kinematics import (
    TurnTracker,
    angle_between,
    arm_jacobians_B,
    arm_kinematics_B,
    arm_pose_B,
    attitude_change,
    base_position_from_com,
    check_array,
    momentum,
    quat_exp,
    quat_log,
    quat_multiply,
    quat_rotate_body,
    quat_to_rotation,
    rotation_angle_of_quat,
    system_com,
)
from plant.params import (
    DEFAULT_PARAMS,
    PAPER_STARTS,
    PAPER_TARGET_DIRECTION,
    PAPER_TARGET_POSITION,
    RobotParams,
)
from plant.potential import task_errors


def _state(q, n=None):
    q = np.asarray(q, float)
    b = q.shape[:-1]
    return PlantState(np.broadcast_to([0.0, 0.0, 1.0], b + (3,)).copy(),
                      np.broadcast_to([1.0, 0.0, 0.0, 0.0], b + (4,)).copy(), q)


def test_table1_parameters():
    p = DEFAULT_PARAMS
    assert p.base_mass == 3000 and p.total_mass == 3070
    assert p.link_lengths == (0.3, 0.2, 0.2, 1.0, 1.0, 0.2, 0.2, 0.3)
    # Inertias from Table 1 are those of 0.05 m cylinders: I_axial = m r^2 / 2.
    np.testing.assert_allclose(np.array(p.link_inertia_axial), 0.5 * p.masses * 0.05**2)
    # Reference configuration: stretched along +y from the +y face.
    arm = arm_kinematics_B(np.zeros(7))
    np.testing.assert_allclose(arm.ee_position, [0, 0.5 + sum(p.link_lengths), 0], atol=1e-12)
    np.testing.assert_allclose(arm.ee_direction, [0, 1, 0], atol=1e-12)


def test_generalized_jacobian_matches_finite_differences_of_integrated_motion():
    rng = np.random.default_rng(3)
    q = rng.uniform(-1.5, 1.5, (6, 7))
    qd = rng.uniform(-0.15, 0.15, (6, 7))
    st = _state(q)
    kin = kinematics(st)
    v_e = np.einsum("nij,nj->ni", kin.J_gen_E__I, qd)
    v0, w0 = base_velocity(kin, qd)
    errs = []
    for h in (1e-2, 1e-3):
        sp, _ = step(st, qd, h)
        sm, _ = step(st, -qd, h)
        kp, km = kinematics(sp), kinematics(sm)
        fd_pe = (kp.ee_position - km.ee_position) / (2 * h)
        fd_r0 = (sp.base_position - sm.base_position) / (2 * h)
        # Pointing-vector rate is ω_e × n_e.
        fd_n = (kp.ee_direction - km.ee_direction) / (2 * h)
        n_rate = np.cross(v_e[:, 3:], kin.ee_direction)
        errs.append(max(np.abs(fd_pe - v_e[:, :3]).max(), np.abs(fd_r0 - v0).max(), np.abs(fd_n - n_rate).max()))
    assert errs[0] < 1e-5
    # Central differences: error shrinks as O(h^2) (factor 100 for h / 10).
    assert errs[1] < errs[0] / 50


def test_momentum_of_eq8_is_zero_under_the_generalized_jacobian():
    rng = np.random.default_rng(4)
    q = rng.uniform(-np.pi, np.pi, (20, 7))
    qd = rng.uniform(-0.15, 0.15, (20, 7))
    st = _state(q)
    kin = kinematics(st)
    v0, w0 = base_velocity(kin, qd)
    P, H = momentum(q, st.base_position, st.base_quaternion_wxyz, v0, w0, qd)
    # Scale: the momenta of the arm's links alone.
    P_arm, H_arm = momentum(q, st.base_position, st.base_quaternion_wxyz, 0 * v0, 0 * w0, qd)
    assert np.all(np.linalg.norm(P, axis=-1) <= 1e-9 * np.linalg.norm(P_arm, axis=-1))
    assert np.all(np.linalg.norm(H, axis=-1) <= 1e-9 * np.linalg.norm(H_arm, axis=-1))
    # A wrong base twist is detected: the zero-base-motion guess has non-zero momentum.
    assert np.all(np.linalg.norm(P_arm, axis=-1) > 1e-3)


def test_long_rollout_conserves_com_and_momentum():
    rng = np.random.default_rng(5)
    st = _state(np.array(PAPER_STARTS["table3-test1"]))
    com0 = kinematics(st).com
    dt = 0.03
    max_rel = 0.0
    for k in range(8000):  # 240 s of random rates
        if k % 100 == 0:
            qd = rng.uniform(-0.15, 0.15, 7)
        st, _ = step(st, qd, dt)
        if k % 400 == 0:
            kin = kinematics(st)
            v0, w0 = base_velocity(kin, qd)
            P, H = momentum(st.joint_angles, st.base_position, st.base_quaternion_wxyz, v0, w0, qd)
            Pa, Ha = momentum(st.joint_angles, st.base_position, st.base_quaternion_wxyz, 0 * v0, 0 * w0, qd)
            max_rel = max(max_rel, np.linalg.norm(P) / np.linalg.norm(Pa), np.linalg.norm(H) / np.linalg.norm(Ha))
    assert np.linalg.norm(kinematics(st).com - com0) <= 1e-9
    assert max_rel <= 1e-9
    assert abs(np.linalg.norm(st.base_quaternion_wxyz) - 1) < 1e-12


def test_attitude_integration_error_against_a_fine_reference():
    rng = np.random.default_rng(6)
    q = rng.uniform(-1.2, 1.2, 7)
    qd = rng.uniform(-0.15, 0.15, 7)
    coarse = fine = _state(q)
    for _ in range(100):  # 3 s
        coarse, _ = step(coarse, qd, 0.03)
        for _ in range(8):
            fine, _ = step(fine, qd, 0.03 / 8)
    dq = np.abs(coarse.base_quaternion_wxyz - fine.base_quaternion_wxyz).max()
    assert dq < 1e-10
    assert rotation_angle_of_quat(coarse.base_quaternion_wxyz) > 1e-4  # the base did turn


def test_fixed_base_limit():
    heavy = replace(DEFAULT_PARAMS, base_mass=1e12, base_inertia_diag=(1e12, 1e12, 1e12))
    q = np.random.default_rng(7).uniform(-1.5, 1.5, (5, 7))
    arm = arm_kinematics_B(q, heavy)
    np.testing.assert_allclose(arm.J_gen_E__B, arm.J_E__B, atol=1e-8)
    np.testing.assert_allclose(arm.H_base__B, 0.0, atol=1e-9)
    light = arm_kinematics_B(q)
    assert np.abs(light.J_gen_E__B - light.J_E__B).max() > 1e-4  # the 3000 kg base does move


def test_batch_dimensions_match_single_calls():
    q = np.random.default_rng(8).uniform(-2, 2, (2, 3, 7))
    batched = arm_kinematics_B(q)
    for i in range(2):
        for j in range(3):
            single = arm_kinematics_B(q[i, j])
            np.testing.assert_allclose(batched.J_gen_E__B[i, j], single.J_gen_E__B, atol=1e-14)
            np.testing.assert_allclose(batched.joint_positions[i, j], single.joint_positions, atol=1e-14)


@pytest.mark.parametrize("name", PAPER_STARTS)
def test_paper_starts_are_collision_free(name):
    arm = arm_kinematics_B(np.array(PAPER_STARTS[name]))
    d, _ = min_link_distance(arm.joint_positions)
    assert 0.3 < d < 0.45  # the modelling check of the geometry: 0.36-0.39 m


def test_fig13_start_is_closer_than_first_test_start():
    d = []
    for name in ("table3-test1", "fig13"):
        kin = kinematics(_state(np.array(PAPER_STARTS[name])))
        d.append(task_errors(kin.ee_position, kin.ee_direction, np.array(PAPER_TARGET_POSITION),
                             np.array(PAPER_TARGET_DIRECTION))[0])
    np.testing.assert_allclose(d, [2.86, 2.27], atol=0.01)


def test_end_effector_roll_does_not_change_position_or_pointing():
    q = np.random.default_rng(9).uniform(-1, 1, 7)
    a = arm_kinematics_B(q)
    q2 = q.copy()
    q2[6] += 1.0
    b = arm_kinematics_B(q2)
    np.testing.assert_allclose(a.ee_position, b.ee_position, atol=1e-12)
    np.testing.assert_allclose(a.ee_direction, b.ee_direction, atol=1e-12)


@pytest.mark.parametrize("bad, msg", [
    (np.ones(6), "shape"), (np.array([np.nan] * 7), "finite"), ("abc", "numbers"), (np.ones((2, 8)), "shape"),
])
def test_bad_input_names_the_argument(bad, msg):
    with pytest.raises(ValueError, match=f"joint_angles.*{msg}"):
        check_array("joint_angles", bad, (7,))


@pytest.mark.parametrize("q, norm", [([1, 1, 0, 0], "1.41421"), ([0, 0, 0, 0], "0"), ([1.002, 0, 0, 0], "1.002")])
def test_plant_state_rejects_non_unit_quaternion(q, norm):
    with pytest.raises(ValueError, match=rf"base_quaternion_wxyz: expected a unit quaternion .* 1 ± 0\.001, got norm {norm}"):
        PlantState.checked([0, 0, 1], q, np.zeros(7))


def test_quaternion_within_tolerance_is_normalised():
    st = PlantState.checked([0, 0, 1], [1.0005, 0, 0, 0], np.zeros(7))
    np.testing.assert_allclose(st.base_quaternion_wxyz, [1, 0, 0, 0], atol=0)
    st, single = batched_state(PlantState(np.array([0, 0, 1.0]), np.array([0.0, 0, 0, 1]), np.zeros((3, 7))))
    assert not single and st.base_position.shape == (3, 3) and st.base_quaternion_wxyz.shape == (3, 4)
    with pytest.raises(ValueError, match="base_quaternion_wxyz"):
        batched_state(PlantState(np.zeros(3), np.zeros(4), np.zeros(7)))


def test_plant_states_concatenate_as_take_splits_them():
    rng = np.random.default_rng(5)
    st = PlantState(rng.normal(size=(5, 3)), rng.normal(size=(5, 4)), rng.normal(size=(5, 7)))
    back = PlantState.concatenate([st.take(np.arange(2)), st.take(np.arange(2, 5))])
    for name in ("base_position", "base_quaternion_wxyz", "joint_angles"):
        np.testing.assert_array_equal(getattr(back, name), getattr(st, name))


def test_quat_exp_matches_a_rotation_about_an_axis():
    theta = np.array([[0.0, 0.0, 0.0], [0.3, -0.2, 0.5], [1e-14, 0.0, 0.0]])
    q = quat_exp(theta)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-15)
    np.testing.assert_allclose(rotation_angle_of_quat(q), np.linalg.norm(theta, axis=-1), atol=1e-15)
    R = quat_to_rotation(q[1])
    np.testing.assert_allclose(R @ theta[1], theta[1], atol=1e-15)  # the axis is fixed
    # q ⊗ exp(θ) composes: two half turns make the whole one.
    half = quat_rotate_body(quat_rotate_body(np.array([1.0, 0, 0, 0]), theta[1] / 2), theta[1] / 2)
    np.testing.assert_allclose(half, q[1], atol=1e-15)


def test_quat_log_inverts_quat_exp():
    rng = np.random.default_rng(4)
    axis = rng.standard_normal((200, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    theta = axis * rng.uniform(0.0, np.pi - 1e-6, (200, 1))
    theta[:3] = [[0.0, 0.0, 0.0], [1e-13, 0.0, 0.0], [0.0, -3e-9, 2e-9]]
    q = quat_exp(theta)
    np.testing.assert_allclose(quat_log(q), theta, atol=1e-12)
    np.testing.assert_allclose(quat_log(-q), theta, atol=1e-12)  # q and -q are one rotation
    np.testing.assert_array_equal(quat_log(np.array([1.0, 0.0, 0.0, 0.0])), np.zeros(3))


def test_angle_between_is_scale_free_and_accurate_near_zero_and_pi():
    a = np.array([1.0, 0.0, 0.0])
    for angle in (0.0, 1e-9, 0.3, np.pi - 1e-9, np.pi):
        b = 7.0 * np.array([np.cos(angle), np.sin(angle), 0.0])
        np.testing.assert_allclose(angle_between(2.0 * a, b), angle, atol=1e-15)


def test_pose_and_jacobians_split_equals_the_whole():
    q = np.random.default_rng(4).uniform(-2, 2, (5, 7))
    pose, whole = arm_pose_B(q), arm_kinematics_B(q)
    assert not hasattr(pose, "H_base__B")
    for name in ("link_rotations", "joint_positions", "link_coms", "joint_axes", "com"):
        np.testing.assert_array_equal(getattr(pose, name), getattr(whole, name))
    np.testing.assert_array_equal(arm_jacobians_B(pose).J_gen_E__B, whole.J_gen_E__B)


def test_base_position_from_com_inverts_the_system_com():
    rng = np.random.default_rng(5)
    q = rng.uniform(-1, 1, 7)
    st = PlantState(np.array([0.3, -0.1, 1.2]), quat_exp(np.array([0.1, 0.4, -0.2])), q)
    com = system_com(st.joint_angles, st.base_position, st.base_quaternion_wxyz)
    r0 = base_position_from_com(com, quat_to_rotation(st.base_quaternion_wxyz), arm_pose_B(q).com)
    np.testing.assert_allclose(r0, st.base_position, atol=1e-15)


def test_params_validation():
    with pytest.raises(ValueError, match="link_masses and link_lengths must have 8 values"):
        RobotParams(link_masses=(1.0,) * 7)


def test_a_state_at_rest_is_the_base_at_its_position_unturned_and_the_arm_at_its_angles() -> None:
    q = np.random.default_rng(2).uniform(-1, 1, (3, 7))
    state = PlantState.at_rest(q, (0.0, 0.0, 1.0))
    np.testing.assert_array_equal(state.base_position, np.tile([0.0, 0.0, 1.0], (3, 1)))
    np.testing.assert_array_equal(state.base_quaternion_wxyz, np.tile([1.0, 0.0, 0.0, 0.0], (3, 1)))
    np.testing.assert_array_equal(state.joint_angles, q)
    q[0, 0] = 9.0
    assert state.joint_angles[0, 0] != 9.0  # a copy: the caller's array may change afterwards


def test_attitude_change_is_the_angle_turned_whatever_the_frame_and_the_sign():
    rng = np.random.default_rng(4)
    q = quat_exp(rng.normal(size=(50, 3)))
    v = rng.normal(size=(50, 3))
    angle = rng.uniform(0.0, np.pi - 1e-3, 50)
    r = quat_exp(v / np.linalg.norm(v, axis=-1, keepdims=True) * angle[:, None])
    np.testing.assert_allclose(attitude_change(q, quat_multiply(r, q)), angle, atol=1e-9)  # turned in I
    np.testing.assert_allclose(attitude_change(q, quat_multiply(q, r)), angle, atol=1e-9)  # turned in the body
    np.testing.assert_allclose(attitude_change(-q, quat_multiply(r, q)), angle, atol=1e-9)  # q and -q: one attitude
    np.testing.assert_allclose(attitude_change(q, q), 0.0, atol=1e-12)


def test_peak_turn_is_the_farthest_any_step_turned_each_body_from_its_start():
    """Bodies turned out and back about their own axes (some steps given as ``-q``, the same attitude;
    body 1 not stepped every time, body 3 never): the peak is each body's largest angle from its start,
    the net its latest, fed by index or by mask alike."""
    rng = np.random.default_rng(7)
    start = quat_exp(rng.normal(size=(4, 3)))
    axis = rng.normal(size=(4, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    amplitude = np.array([0.3, 1.2, 2.5, 1.0])
    peak, masked, largest = TurnTracker(start), TurnTracker(start), np.zeros(4)
    for k in range(1, 31):
        rows = np.array([0, 2]) if k % 4 else np.array([0, 1, 2])
        angle = amplitude[rows] * np.sin(np.pi * k / 30)
        q = quat_multiply(quat_exp(axis[rows] * angle[:, None]), start[rows])
        peak.update(rows, -q if k % 2 else q)
        everyone = quat_exp(rng.normal(size=(4, 3)))  # the bodies not going: ignored
        everyone[rows] = q
        masked.update_where(np.isin(np.arange(4), rows), everyone)
        largest[rows] = np.maximum(largest[rows], angle)
        for tracker in (peak, masked):
            np.testing.assert_allclose(tracker.peak, largest, atol=1e-9)
            np.testing.assert_allclose(tracker.net[rows], angle, atol=1e-9)
    assert largest[3] == 0.0 and 0 < largest[1] < amplitude[1]  # body 1 missed its peak step
