"""The compiled hot path (plant.kernels, the production path) against the NumPy reference of
every equation: 1e-12 relative on random states, batches and edge cases; non-finite input is
refused, never turned into a number; a missing or read-only cache folder compiles in memory."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from plant import kernels
from plant.barrier import CollisionBarrier
from plant.collision import (
    min_link_distance,
    pair_distance_gradients,
    pair_distance_gradients_reference,
    pair_distances,
    pair_distances_reference,
)
from plant.controllers import DLSConfig, dls_rates, dls_rates_reference
from plant.dynamics import PlantState, kinematics, kinematics_reference, step, step_reference
from plant.kinematics import (
    arm_jacobians_B,
    arm_kinematics_B,
    arm_kinematics_B_reference,
    arm_pose_B,
    arm_pose_B_reference,
    quat_exp,
    quat_rotate_body,
    quat_rotate_body_reference,
    quat_to_rotation,
    quat_to_rotation_reference,
)
from plant.observation import ObservationParams, build_observation, build_observation_reference, observe
from plant.params import PAPER_STARTS, RobotParams
from runtime.config import RuntimeConfig
from runtime.safety import SafetyFilter

ROOT = Path(__file__).resolve().parents[2]
RTOL = 1e-12
ARM_FIELDS = ("link_rotations", "joint_positions", "link_coms", "joint_axes", "com", "H_base__B", "J_E__B",
              "J_gen_E__B")
KIN_FIELDS = ("R_I_B", "joint_positions", "joint_axes", "link_coms", "ee_position", "ee_direction", "com",
              "H_base__I", "J_gen_E__I", "J_E__I")


def assert_rel(got: np.ndarray, want: np.ndarray, what: str, rtol: float = RTOL) -> None:
    """``|got - want| <= rtol * max|want|`` (relative to the array's magnitude), shapes equal."""
    got, want = np.asarray(got, float), np.asarray(want, float)
    assert got.shape == want.shape, f"{what}: shape {got.shape} != {want.shape}"
    scale = max(float(np.abs(want).max(initial=0.0)), 1e-300)
    err = float(np.abs(got - want).max(initial=0.0))
    assert err <= rtol * scale, f"{what}: max error {err:.3g} > {rtol:g} * {scale:.3g}"


def _configs(rng: np.random.Generator, n: int) -> np.ndarray:
    """Random joint angles: the full range, folded arms (links close to each other) and the
    straight arm (parallel and collinear link axes: the segment distance's degenerate branch)."""
    q = rng.uniform(-np.pi, np.pi, (n, 7))
    q[: n // 4, 3] = rng.choice([-1, 1], n // 4) * rng.uniform(2.4, 3.1, n // 4)  # elbow folded
    q[n // 4: n // 4 + 3] = 0.0
    q[n // 4 + 3] = PAPER_STARTS["table3-test1"]
    return q


def _states(rng: np.random.Generator, n: int) -> PlantState:
    q = rng.standard_normal((n, 4))
    return PlantState(rng.uniform(-2, 2, (n, 3)), q / np.linalg.norm(q, axis=-1, keepdims=True), _configs(rng, n))


@pytest.mark.parametrize("shape", [(), (1,), (64,), (3, 5)])
def test_arm_kinematics_equals_the_reference(shape: tuple[int, ...]) -> None:
    rng = np.random.default_rng(1)
    q = _configs(rng, max(int(np.prod(shape)), 8))[: int(np.prod(shape))].reshape(shape + (7,))
    got, want = arm_kinematics_B(q), arm_kinematics_B_reference(q)
    pose, pose_ref = arm_pose_B(q), arm_pose_B_reference(q)
    for name in ARM_FIELDS:
        assert_rel(getattr(got, name), getattr(want, name), name)
    for name in ARM_FIELDS[:5]:
        assert_rel(getattr(pose, name), getattr(pose_ref, name), f"pose.{name}")
    np.testing.assert_array_equal(arm_jacobians_B(pose).H_base__B, got.H_base__B)


def test_other_robot_params_reach_the_kernel() -> None:
    params = RobotParams(link_masses=(3.0, 7.0, 5.0, 25.0, 15.0, 5.0, 4.0, 6.0),
                         link_lengths=(0.4, 0.2, 0.3, 0.9, 1.1, 0.2, 0.2, 0.25), mount_point_B=(0.1, 0.5, -0.2))
    q = _configs(np.random.default_rng(2), 16)
    got, want = arm_kinematics_B(q, params), arm_kinematics_B_reference(q, params)
    for name in ARM_FIELDS:
        assert_rel(getattr(got, name), getattr(want, name), name)
    assert np.abs(got.com - arm_kinematics_B(q).com).max() > 1e-3  # not the default robot's cached constants


def test_kinematics_in_I_and_the_step_equal_the_reference() -> None:
    rng = np.random.default_rng(3)
    st = _states(rng, 48)
    qd = rng.uniform(-0.15, 0.15, (48, 7))
    got, want = kinematics(st), kinematics_reference(st)
    for name in KIN_FIELDS:
        assert_rel(getattr(got, name), getattr(want, name), name)
    for dt in (0.03, 0.5):
        (s1, a1), (s2, a2) = step(st, qd, dt), step_reference(st, qd, dt)
        for name in ("base_position", "base_quaternion_wxyz", "joint_angles"):
            assert_rel(getattr(s1, name), getattr(s2, name), f"step.{name}")
        for name in ARM_FIELDS:
            assert_rel(getattr(a1, name), getattr(a2, name), f"step.arm.{name}")
    # one run, unbatched, with and without the start kinematics
    one = PlantState(st.base_position[0], st.base_quaternion_wxyz[0], st.joint_angles[0])
    s1, _ = step(one, qd[0], 0.03, arm_start=arm_kinematics_B(one.joint_angles))
    s2, _ = step_reference(one, qd[0], 0.03)
    assert s1.base_position.shape == (3,)
    assert_rel(s1.base_quaternion_wxyz, s2.base_quaternion_wxyz, "single step")
    assert_rel(step(one, qd[0], 0.03)[0].base_position, s2.base_position, "single step, no arm_start")


def test_distances_and_gradients_equal_the_reference_including_parallel_links() -> None:
    rng = np.random.default_rng(4)
    arm = arm_pose_B(_configs(rng, 200))
    for got, want, name in zip(pair_distances(arm.joint_positions), pair_distances_reference(arm.joint_positions),
                               "dst", strict=True):
        assert_rel(got, want, name)
    d, G = pair_distance_gradients(arm.joint_positions, arm.joint_axes)
    d_ref, G_ref = pair_distance_gradients_reference(arm.joint_positions, arm.joint_axes)
    assert_rel(d, d_ref, "d")
    assert_rel(G, G_ref, "gradients")
    d_min, idx = min_link_distance(arm.joint_positions)
    np.testing.assert_array_equal(idx, np.argmin(d_ref, axis=-1))
    # degenerate: a zero-length link (every joint at the same point)
    point = np.zeros((1, 9, 3))
    np.testing.assert_array_equal(pair_distances(point)[0], pair_distances_reference(point)[0])


def test_dls_rates_and_the_observation_equal_the_reference() -> None:
    rng = np.random.default_rng(5)
    st = _states(rng, 64)
    kin, kin_ref = kinematics(st), kinematics_reference(st)
    tp, td = rng.uniform(-1, 2, (64, 3)), rng.standard_normal((64, 3))
    qd = rng.uniform(-0.15, 0.15, (64, 7))
    for cfg in (DLSConfig(), DLSConfig(position_gain=3.0, pointing_gain=0.5, damping=0.1, qdot_max=1.0)):
        # a damped 6x6 solve (condition up to 1/λ² = 400) against NumPy's LAPACK: the rounding of either
        # depends on the machine's BLAS build (1.5e-12 measured on one), so 1e-10 here, far below any error
        assert_rel(dls_rates(kin_ref, tp, td, cfg), dls_rates_reference(kin_ref, tp, td, cfg), "dls_rates", 1e-10)
    params = ObservationParams(DLSConfig(damping=0.2), K_d=3.0, K_a=50.0)
    v0, w0 = rng.standard_normal((64, 3)), rng.standard_normal((64, 3))
    for kw in ({}, {"base_linear_velocity": v0}, {"base_angular_velocity": w0[0]},
               {"base_linear_velocity": v0, "base_angular_velocity": w0}):
        obs, der = build_observation(st, kin, qd, tp, td, params, **kw)
        obs_ref, der_ref = build_observation_reference(st, kin_ref, qd, tp, td, params, **kw)
        assert_rel(obs, obs_ref, f"observation {sorted(kw)}")
        for name in der_ref:
            assert_rel(der[name], der_ref[name], name)
        obs_B, der_B = observe(st, arm_kinematics_B(st.joint_angles), qd, tp, td, params, **kw)
        assert_rel(obs_B, obs_ref, f"observe from B {sorted(kw)}")
        np.testing.assert_array_equal(der_B["closest_pair"], der_ref["closest_pair"])
    # one run, unbatched; a single target broadcast over a batch
    one = PlantState(st.base_position[0], st.base_quaternion_wxyz[0], st.joint_angles[0])
    obs, _ = build_observation(one, kinematics(one), qd[0], tp[0], td[0])
    assert obs.shape == (59,)
    assert_rel(obs, build_observation_reference(one, kinematics_reference(one), qd[0], tp[0], td[0])[0], "single")
    assert_rel(build_observation(st, kin, qd, tp[0], td[0])[0],
               build_observation_reference(st, kin_ref, qd, tp[0], td[0])[0], "broadcast target")


def test_the_joint_range_aware_feature_equals_the_reference_and_the_controller() -> None:
    """``ObservationParams.limits``: the ``dls_rates`` feature is ``dls_limits_rates``, in the observation
    kernels in I and from B (the env's fused step: the next test), held to the NumPy reference on starts near the joint
    limits and near self-collision, where the weights, the null-space push and Dykstra all act."""
    from plant.controllers import LimitsConfig, dls_limits_rates, dls_limits_rates_reference

    rng = np.random.default_rng(21)
    near_limits = rng.uniform(-np.pi, np.pi, (24, 7))
    near_limits[:, ::2] = np.sign(near_limits[:, ::2]) * rng.uniform(2.7, 3.12, (24, 4))
    phi = np.concatenate((near_limits, _close_states(rng, 24, 0.1, 0.2), rng.uniform(-1.5, 1.5, (16, 7))))
    n = phi.shape[0]
    q = rng.standard_normal((n, 4))
    st = PlantState(rng.standard_normal((n, 3)), q / np.linalg.norm(q, axis=-1, keepdims=True), phi)
    kin, kin_ref = kinematics(st), kinematics_reference(st)
    tp, td = rng.uniform(-1, 2, (n, 3)), rng.standard_normal((n, 3))
    qd = rng.uniform(-0.15, 0.15, (n, 7))
    dls = DLSConfig(damping=0.08)
    params = ObservationParams(dls, K_d=3.0, K_a=50.0, limits=LimitsConfig(dls=dls))
    obs, der = build_observation(st, kin, qd, tp, td, params)
    obs_ref, der_ref = build_observation_reference(st, kin_ref, qd, tp, td, params)
    assert_rel(obs, obs_ref, "observation with the limits feature")
    tdn = td / np.linalg.norm(td, axis=-1, keepdims=True)
    want = dls_limits_rates(kin, phi, tp, tdn, params.limits)
    assert_rel(der["dls_rates"], want, "the feature is the controller's command")
    assert_rel(want, dls_limits_rates_reference(kin_ref, phi, tp, tdn, params.limits), "controller")
    assert not np.allclose(want, build_observation(st, kin, qd, tp, td, ObservationParams(dls))[1]["dls_rates"])
    obs_B, _ = observe(st, arm_kinematics_B(phi), qd, tp, td, params)
    assert_rel(obs_B, obs_ref, "observe from B with the limits feature")


def _close_states(rng: np.random.Generator, n: int, lo: float = 0.08, hi: float = 0.3) -> np.ndarray:
    """``n`` random configurations whose closest link pair is ``lo``-``hi`` m apart."""
    q = rng.uniform(-np.pi, np.pi, (100 * n, 7))
    d, _ = min_link_distance(arm_pose_B(q).joint_positions)
    return q[(d > lo) & (d < hi)][:n]


def test_projection_equals_the_reference() -> None:
    rng = np.random.default_rng(6)
    q = _close_states(rng, 200)
    arm = arm_pose_B(q)
    barrier = CollisionBarrier()
    hs = barrier.half_spaces(arm)
    assert hs.active.any(axis=-1).all()
    u = rng.uniform(-0.3, 0.3, (200, 7))
    lo, hi = np.full_like(u, -0.15), np.full_like(u, 0.15)
    clipped = np.clip(u, lo, hi)
    eligible = rng.uniform(size=200) < 0.9
    got, projected = barrier.project_onto(u, clipped, hs, lo, hi, 60, eligible)
    want, projected_ref = barrier.project_onto_reference(u, clipped, hs, lo, hi, 60, eligible)
    np.testing.assert_array_equal(projected, projected_ref)
    assert projected.sum() > 20
    assert_rel(got, want, "projection")


@pytest.mark.parametrize("tight", [False, True])
def test_safety_filter_equals_the_reference(tight: bool) -> None:
    rng = np.random.default_rng(7)
    params = RobotParams(joint_lower=(-2.5, -2.0, -2.8, -2.2, -2.6, -2.0, -3.0),
                         joint_upper=(2.5, 2.0, 2.8, 2.2, 2.6, 2.0, 3.0)) if tight else RobotParams()
    n = 300
    q = np.concatenate((_close_states(rng, n // 2, 0.1, 0.15), rng.uniform(-2.4, 2.4, (n - n // 2, 7))))
    u = rng.uniform(-0.4, 0.4, (n, 7))
    d, G = pair_distance_gradients(arm_pose_B(q, params).joint_positions, arm_pose_B(q, params).joint_axes)
    toward = -G[np.arange(n), d.argmin(-1)]  # straight at the closest pair
    u[: n // 2] = 0.3 * np.sign(toward[: n // 2])
    u[::17, 2] = np.nan
    u[5::23, 0] = np.inf
    u[7::31] = 0.0
    config = RuntimeConfig(joint_margin=0.05 if tight else 0.0, backoff_scales=(0.5, 0.25, 0.1))
    filt = SafetyFilter(0.15, 0.03, config, params)
    arm = arm_pose_B(q, params)
    cmd, rep = filt.filter_batch(u, q, arm)
    cmd_ref, rep_ref = filt.filter_batch_reference(u, q, arm)
    assert_rel(cmd, cmd_ref, "command")
    for name in ("non_finite", "rate_limited", "joint_limited", "collision_active", "backed_off", "stopped",
                 "predicted_exact", "closest_pair"):
        np.testing.assert_array_equal(getattr(rep, name), getattr(rep_ref, name), err_msg=name)
    for name in ("d_min", "d_min_predicted", "change_norm"):
        assert_rel(getattr(rep, name), getattr(rep_ref, name), name)
    # the cases this test is about did occur
    assert rep.non_finite.any() and rep.collision_active.any() and rep.predicted_exact.any()
    assert rep.joint_limited.any() == tight
    assert not np.isnan(cmd).any() and np.all(cmd[rep.non_finite] == 0.0)


def test_back_off_and_stop_equal_the_reference() -> None:
    """A filter whose barrier aims far below the contact distance lets the projection propose
    commands the exact check refuses: the back-off and the stop run."""
    rng = np.random.default_rng(8)
    q = _close_states(rng, 200, 0.1, 0.15)
    filt = SafetyFilter(0.15, 0.03, RuntimeConfig(d_margin=0.0, barrier_gamma=1e6, backoff_scales=(0.9,)))
    arm = arm_pose_B(q)
    d, G = pair_distance_gradients(arm.joint_positions, arm.joint_axes)
    toward = -G[np.arange(len(q)), d.argmin(-1)]
    u = 0.15 * np.sign(toward)
    cmd, rep = filt.filter_batch(u, q, arm)
    cmd_ref, rep_ref = filt.filter_batch_reference(u, q, arm)
    assert_rel(cmd, cmd_ref, "command")
    for name in ("backed_off", "stopped", "collision_active", "predicted_exact"):
        np.testing.assert_array_equal(getattr(rep, name), getattr(rep_ref, name), err_msg=name)
    assert_rel(rep.d_min_predicted, rep_ref.d_min_predicted, "d_min_predicted")
    assert rep.backed_off.any() or rep.stopped.any()


# -- non-finite input and bad shapes ---------------------------------------------------------------

def test_a_nan_never_becomes_a_number() -> None:
    q = np.zeros((2, 7))
    q[1, 4] = np.nan
    with pytest.raises(ValueError, match="joint_angles: expected finite values"):
        arm_pose_B(q)
    with pytest.raises(ValueError, match="joint_angles: expected finite values"):
        arm_kinematics_B(q)
    joints = arm_pose_B(np.zeros((1, 7))).joint_positions.copy()
    joints[0, 4, 1] = np.nan  # the reference would return NaN distances; a clamp would hide it
    with pytest.raises(ValueError, match="joint_positions: expected finite values"):
        pair_distances(joints)
    with pytest.raises(ValueError, match="joint_positions: expected finite values"):
        min_link_distance(joints)
    st = PlantState(np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(7))
    with pytest.raises(ValueError, match="joint_rates: expected finite values"):
        step(st, np.array([0, 0, np.inf, 0, 0, 0, 0]), 0.03)
    with pytest.raises(ValueError, match="base_quaternion_wxyz: expected finite values"):
        kinematics(PlantState(np.zeros(3), np.array([np.nan, 0, 0, 0]), np.zeros(7)))
    kin = kinematics(st)
    with pytest.raises(ValueError, match="last_action: expected finite values"):
        build_observation(st, kin, np.full(7, np.nan), np.zeros(3), np.array([0, 1.0, 0]))
    with pytest.raises(ValueError, match="target_position: expected finite values"):
        dls_rates(kin, np.array([np.nan, 0, 0]), np.array([0, 1.0, 0]))
    u = np.full((1, 7), np.nan)
    with pytest.raises(ValueError, match="rates: expected finite values"):
        CollisionBarrier().project(u, arm_pose_B(np.zeros((1, 7))), -0.15, 0.15)
    filt = SafetyFilter(0.15, 0.03)
    with pytest.raises(ValueError, match="joint_angles: expected finite values"):
        filt.filter_batch(np.zeros((1, 7)), np.full((1, 7), np.nan), arm_pose_B(np.zeros((1, 7))))


def test_bad_shapes_name_the_argument() -> None:
    with pytest.raises(ValueError, match=r"joint_angles: expected shape \(\.\.\., 7\), got \(6,\)"):
        arm_pose_B(np.zeros(6))
    with pytest.raises(ValueError, match=r"joint_positions: expected shape \(\.\.\., 9, 3\), got \(8, 3\)"):
        pair_distances(np.zeros((8, 3)))


# -- the compilation cache -------------------------------------------------------------------------

def test_no_writable_cache_folder_compiles_in_memory_and_says_so(tmp_path: Path) -> None:
    """A copy of the plant package whose every cache folder is impossible (a path under a file):
    the kernels compile in memory, run, and the log says so."""
    pkg = tmp_path / "src" / "plant"
    pkg.mkdir(parents=True)
    for name in ("__init__.py", "params.py", "kernels.py"):
        shutil.copy(ROOT / "plant" / name, pkg / name)
    (pkg / "__pycache__").write_text("not a folder")  # the in-tree cache cannot be created
    blocker = tmp_path / "blocker"
    blocker.write_text("a file, so nothing can be created below it")
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env |= {"PYTHONPATH": str(tmp_path / "src"), "NUMBA_CACHE_DIR": str(blocker / "cache"),
            "HOME": str(blocker / "home"), "XDG_CACHE_HOME": str(blocker / "xdg"), "PYTHONDONTWRITEBYTECODE": "1"}
    code = ("import logging; logging.basicConfig(level=logging.INFO)\n"
            "from plant import kernels\n"
            "r = kernels.warm_up(); print('RESULT', r['cache'], len(kernels.IN_MEMORY))\n")
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600,
                         cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "RESULT memory" in res.stdout
    assert "no writable cache folder" in res.stderr
    assert not (blocker.parent / "cache").exists()


def test_warm_up_reports_the_disk_cache() -> None:
    r = kernels.warm_up()
    assert r["cache"] in ("disk", "memory") and r["seconds"] >= 0
    assert r["cache"] == ("memory" if kernels.IN_MEMORY else "disk")


def test_quaternion_helpers_unchanged_by_the_kernels() -> None:
    """The I-frame rotation the kernel builds is the reference quaternion's."""
    q = quat_exp(np.array([[0.3, -0.2, 0.9]]))
    st = PlantState(np.zeros((1, 3)), q, np.zeros((1, 7)))
    assert_rel(kinematics(st).R_I_B, kinematics_reference(st).R_I_B, "R_I_B")
    qs = np.random.default_rng(9).standard_normal((4, 5, 4))
    qs /= np.linalg.norm(qs, axis=-1, keepdims=True)
    assert_rel(quat_to_rotation(qs), quat_to_rotation_reference(qs), "quat_to_rotation")
    assert quat_to_rotation(qs[0, 0]).shape == (3, 3)
    theta = np.random.default_rng(12).normal(0, 0.5, (4, 5, 3))
    theta[0, 0] = 0.0  # the exact limit at θ = 0
    theta[0, 1] = 1e-13
    assert_rel(quat_rotate_body(qs, theta), quat_rotate_body_reference(qs, theta), "quat_rotate_body")
    assert_rel(quat_rotate_body(qs[0, 0], theta), quat_rotate_body_reference(qs[0, 0], theta), "broadcast")


@pytest.mark.parametrize("feature", ["dls", "dls-limits"])
def test_the_env_step_equals_the_reference_step_and_observation(feature: str) -> None:
    """The batch's fused step-and-observe against step_reference + kinematics_reference +
    build_observation_reference, over a few steps of random rates (with either ``dls_rates`` feature)."""
    from plant.batch import EnvConfig, ManipulatorBatch

    rng = np.random.default_rng(10)
    config = EnvConfig(terminate_on_collision=False, dls_feature=feature)
    batch = ManipulatorBatch(16, config, seed=3)
    batch.reset()
    st, arm = batch.state, arm_kinematics_B_reference(batch.state.joint_angles)
    for _ in range(5):
        applied, _, _ = batch.clip_action(rng.uniform(-0.2, 0.2, (16, 7)))
        obs, *_ = batch.step(applied)
        st, arm = step_reference(st, applied, config.dt, arm_start=arm)
        want, der = build_observation_reference(st, kinematics_reference(st, arm=arm), applied,
                                                batch.target_position, batch.target_direction,
                                                config.observation_params)
        assert_rel(obs, want, "observation")
        assert_rel(batch.derived["dls_rates"], der["dls_rates"], "dls_rates")
        for name in KIN_FIELDS:
            assert_rel(getattr(batch.kin, name), getattr(kinematics_reference(st, arm=arm), name), name)


def test_one_compiled_signature_per_kernel_on_every_path() -> None:
    """The env, the stateless and the session step, the filter with its barrier active, the
    barrier's projection and the public functions with readonly or broadcast inputs all reach the
    kernels with the signatures warm_up compiled: no call after the warm-up ever compiles."""
    from numba.core.registry import CPUDispatcher

    from plant.batch import EnvConfig, ManipulatorBatch
    from runtime.controller import Controller, step_sessions
    from runtime.policy import Policy

    kernels.warm_up()

    def signatures() -> dict[str, int]:
        return {name: len(f.signatures) for name, f in vars(kernels).items() if isinstance(f, CPUDispatcher)}

    after_warm_up = signatures()
    rng = np.random.default_rng(13)
    batch = ManipulatorBatch(4, EnvConfig(), seed=1)
    batch.reset()
    for _ in range(3):
        batch.step(rng.uniform(-0.2, 0.2, (4, 7)))
    _ = batch.kin
    ctl = Controller(Policy(ROOT / "models" / "policy.onnx"))
    st = PlantState(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0, 0.0]), np.array(PAPER_STARTS["fig13"]))
    ctl.act(st)
    session = ctl.session(st)
    for _ in range(3):
        session.step(joint_angles=st.joint_angles + 0.01, base_position=st.base_position)
    ctl.act(st, base_linear_velocity=[0.0, 0.01, 0.0])
    runs = PlantState(np.zeros((3, 3)), np.tile([1.0, 0.0, 0.0, 0.0], (3, 1)), np.tile(st.joint_angles, (3, 1)))
    ctl.act(runs, base_angular_velocity=[None, [0.0, 0.0, 0.01], None])
    many = ctl.session(runs)
    for k in range(3):
        many.step(joint_angles=runs.joint_angles[:2], joint_mask=[True, False], rows=[0, 2],
                  base_quaternion_wxyz=None if k else runs.base_quaternion_wxyz[:2])
    many.step(joint_angles=runs.joint_angles, target_position_E=[0.1, 0.2, 0.3], target_direction_E=[0.0, 1.0, 0.0])
    step_sessions([ctl.session(st), many], joint_angles=np.tile(st.joint_angles, (4, 1)))
    many.estimator.update(np.zeros((3, 7)), runs.joint_angles)
    q = _close_states(rng, 8, 0.1, 0.15)
    ro = np.broadcast_to(q, q.shape)  # readonly
    arm = arm_pose_B(ro)
    SafetyFilter(0.15, 0.03)(np.full((8, 7), 0.15), ro, arm)
    barrier = CollisionBarrier()
    barrier.project(np.full((8, 7), 0.15), arm, -0.15, 0.15)
    hs = barrier.half_spaces(arm)
    barrier.project_onto(np.zeros((8, 7)), np.zeros((8, 7)), hs, np.broadcast_to(-0.15, (8, 7)),
                         np.broadcast_to(0.15, (8, 7)))
    arm_jacobians_B(arm_pose_B(q.reshape(2, 4, 7)))
    grown = {k: (after_warm_up[k], v) for k, v in signatures().items() if v != after_warm_up[k]}
    assert not grown, f"kernels compiled again after the warm-up (before, after): {grown}"
