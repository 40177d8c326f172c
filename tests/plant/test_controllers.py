"""The joint-range-aware DLS (plant/controllers.py ``dls_limits_rates``) and the combined
projection it shares with the runtime's safety filter (plant/barrier.py ``SafeRates``)."""

from __future__ import annotations

import numpy as np
import pytest

from plant.barrier import CollisionBarrier, SafeRates
from plant.batch import EnvConfig, ManipulatorBatch
from plant.controllers import DLSConfig, LimitsConfig, dls_limits_rates
from plant.kinematics import arm_pose_B
from plant.params import DEFAULT_PARAMS, JOINT_RATE_LIMIT, PAPER_STARTS

LOWER, UPPER = DEFAULT_PARAMS.joint_limits
CFG = LimitsConfig()


def _hard_env(n: int, seed: int) -> ManipulatorBatch:
    """States over the whole joint range, many near a limit and many with link pairs close."""
    rng = np.random.default_rng(seed)
    env = ManipulatorBatch(n, EnvConfig(start_low=-np.pi, start_high=np.pi, start_min_distance=0.1), seed=seed)
    q = env.sample_starts(4 * n)
    edge = rng.random(q.shape) < 0.3
    q = np.where(edge, np.sign(q) * rng.uniform(np.pi - 0.1, np.pi, q.shape), q)  # some joints at their limit
    d_min = CFG.barrier.half_spaces(arm_pose_B(q)).distances.min(-1)
    env.reset(joint_angles=q[d_min > CFG.barrier.d_target][:n])  # outside the barrier: zero rates are feasible
    return env


def _act(env: ManipulatorBatch, config: LimitsConfig = CFG) -> np.ndarray:
    return dls_limits_rates(env.kin, env.state.joint_angles, env.target_position, env.target_direction, config)


def test_command_stays_in_the_rate_box_the_joint_range_and_the_barrier_in_closed_loop() -> None:
    env = _hard_env(300, 1)
    barrier = CFG.barrier
    lo_range, hi_range = LOWER + CFG.joint_margin, UPPER - CFG.joint_margin
    projected = 0
    for _ in range(150):
        phi = env.state.joint_angles.copy()
        u = _act(env)
        assert np.abs(u).max() <= JOINT_RATE_LIMIT + 1e-12
        nxt = phi + env.config.dt * u
        inside = (phi >= lo_range) & (phi <= hi_range)
        # a joint inside the range stays inside; one outside the margin only moves back
        assert np.all(~inside | ((nxt >= lo_range - 1e-12) & (nxt <= hi_range + 1e-12)))
        assert np.all(inside | (np.sign(u) * np.sign(phi) <= 0))
        hs = barrier.half_spaces(env.kin.arm)
        assert not hs.violated(u, tol=1e-9).any()  # the barrier invariant: every active half-space holds
        projected += int(hs.violated(np.clip(env.derived["dls_rates"], -0.15, 0.15)).sum())
        env.step(u)
        assert np.all(env.state.joint_angles >= LOWER) and np.all(env.state.joint_angles <= UPPER)
    assert projected > 100  # the case exercises the barrier, not only free states


def test_no_self_collision_from_starts_near_collision() -> None:
    env = _hard_env(200, 2)
    d_start = env.derived["d_min"].copy()
    hit = np.zeros(200, bool)
    for _ in range(300):
        env.step(_act(env))
        hit |= env.derived["d_min"] <= env.config.reward_params.d_collision
    assert (d_start < 0.2).sum() > 20 and not hit.any()


def test_converges_on_the_paper_starts() -> None:
    starts = np.array(list(PAPER_STARTS.values()))
    env = ManipulatorBatch(len(starts), EnvConfig())
    env.reset(joint_angles=starts)
    done = np.zeros(len(starts), bool)
    for _ in range(4000):
        _, _, term, _, info = env.step(np.where(done[:, None], 0.0, _act(env)))
        assert not info["self_collision"].any()
        done |= info["is_success"]
        if done.all():
            break
    assert done.all(), done


def test_joint_weights_and_null_space_keep_joints_off_their_limits() -> None:
    """A joint at its limit moves toward it more slowly with the weights than without (the other
    joints carry the task), and the null-space push moves it away."""
    env = _hard_env(300, 3)
    sign = np.sign(env.state.joint_angles)
    at_edge = np.abs(env.state.joint_angles) > np.pi - 0.1
    unweighted = _act(env, LimitsConfig(min_weight=1.0, limit_gain=0.0))
    toward = (unweighted * sign > 0) & at_edge
    assert toward.sum() > 50
    weighted = (_act(env, LimitsConfig(limit_gain=0.0)) * sign)[toward]
    full = (_act(env) * sign)[toward]
    assert weighted.mean() < 0.8 * (unweighted * sign)[toward].mean()
    assert full.mean() < weighted.mean()


def test_bad_input_is_refused() -> None:
    env = _hard_env(4, 4)
    with pytest.raises(ValueError, match=r"joint_angles: expected shape \(4, 7\)"):
        dls_limits_rates(env.kin, env.state.joint_angles[:2], env.target_position, env.target_direction)
    with pytest.raises(ValueError, match="joint_angles"):
        dls_limits_rates(env.kin, np.zeros((4, 6)), env.target_position, env.target_direction)
    with pytest.raises(ValueError, match=r"limit_zone = 0.0 \(must be > 0\); min_weight = 2.0 \(must be in"):
        LimitsConfig(limit_zone=0.0, min_weight=2.0)
    with pytest.raises(ValueError, match="joint_margin = -0.1"):
        LimitsConfig(joint_margin=-0.1)
    with pytest.raises(ValueError, match="expected joint limits lower < upper"):
        SafeRates.of(0.15, CollisionBarrier(), UPPER, LOWER)
    with pytest.raises(ValueError, match="rate_limit must be > 0"):
        SafeRates.of(0.0, CollisionBarrier(), LOWER, UPPER)


def test_safe_rates_projection_is_the_box_clip_where_that_is_feasible_else_in_the_set() -> None:
    env = _hard_env(400, 5)
    phi, arm = env.state.joint_angles, env.kin.arm
    safe = SafeRates.of(0.15, CollisionBarrier(), LOWER + 0.02, UPPER - 0.02)
    u = np.random.default_rng(0).uniform(-0.4, 0.4, (400, 7))
    cmd, projected = safe.project(u, phi, arm, iterations=500)
    lo, hi = safe.bounds(phi)
    assert np.all((cmd >= lo - 1e-12) & (cmd <= hi + 1e-12))
    np.testing.assert_array_equal(cmd[~projected], np.clip(u, lo, hi)[~projected])
    assert projected.sum() > 20
    assert not safe.barrier.half_spaces(arm).violated(cmd, tol=1e-6).any()
    with pytest.raises(ValueError, match=r"rates: expected shape \(N, 7\)"):
        safe.project(u[:, :6], phi, arm)


def test_a_slower_rate_limit_is_respected() -> None:
    env = _hard_env(50, 6)
    u = _act(env, LimitsConfig(dls=DLSConfig(qdot_max=0.05)))
    assert np.abs(u).max() <= 0.05 + 1e-12


def test_the_kernel_equals_the_reference() -> None:
    """1e-12 relative, on states near the limits and the barrier, for the default and other settings."""
    from plant.controllers import dls_limits_rates_reference

    env = _hard_env(300, 7)
    rng = np.random.default_rng(7)
    tp, td = rng.uniform(-1, 2, (300, 3)), rng.standard_normal((300, 3))
    args = (env.kin, env.state.joint_angles, tp, td)
    for cfg in (CFG, LimitsConfig(dls=DLSConfig(position_gain=3.0, damping=0.1, qdot_max=0.4), joint_margin=0.0,
                                  limit_zone=1.0, min_weight=0.05, limit_gain=0.3, barrier_gain=0.0,
                                  barrier=CollisionBarrier(gamma=3.0, d_active=0.35))):
        got, want = dls_limits_rates(*args, cfg), dls_limits_rates_reference(*args, cfg)
        assert np.abs(got - want).max() <= 1e-12 * np.abs(want).max(), np.abs(got - want).max()
    one = ManipulatorBatch(1, EnvConfig())
    one.reset(joint_angles=np.array(PAPER_STARTS["fig13"]))
    a1 = (one.kin, one.state.joint_angles, one.target_position, one.target_direction)
    np.testing.assert_allclose(dls_limits_rates(*a1), dls_limits_rates_reference(*a1), rtol=0, atol=1e-14)


def test_non_finite_input_is_refused_by_the_kernel() -> None:
    env = _hard_env(3, 8)
    phi = env.state.joint_angles.copy()
    phi[1, 2] = np.nan
    with pytest.raises(ValueError, match="joint_angles: expected finite values"):
        dls_limits_rates(env.kin, phi, env.target_position, env.target_direction)
    with pytest.raises(ValueError, match="target_position, target_direction: expected finite values"):
        dls_limits_rates(env.kin, env.state.joint_angles, np.full((3, 3), np.inf), env.target_direction)
