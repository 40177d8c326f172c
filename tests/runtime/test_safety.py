"""The safety filter never returns an unsafe command (property test over >10,000 states)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from plant.barrier import CollisionBarrier
from plant.collision import pair_distances
from plant.kinematics import arm_pose_B
from plant.params import BARRIER_MARGIN, SAFE_DISTANCE, RobotParams
from runtime import RuntimeConfig, SafetyFilter

LIMIT, DT = 0.15, 0.03
TIGHT = RobotParams(joint_lower=(-2.5, -2.0, -2.8, -2.2, -2.6, -2.0, -3.0), joint_upper=(2.5, 2.0, 2.8, 2.2, 2.6, 2.0, 3.0))


def _d_min(q: np.ndarray, params: RobotParams) -> np.ndarray:
    return pair_distances(arm_pose_B(q, params).joint_positions)[0].min(-1)


def _states(rng: np.random.Generator, n: int, params: RobotParams) -> np.ndarray:
    """A mix: uniform over the joint ranges (many near or in collision), uniform just around the
    limits, and configurations pushed toward each other (elbow folded)."""
    lo, hi = params.joint_limits
    q = rng.uniform(lo - 0.05, hi + 0.05, (n, 7))
    third = n // 3
    q[:third] = rng.uniform(-np.pi, np.pi, (third, 7))
    q[third:2 * third, 3] = rng.choice([-1, 1], third) * rng.uniform(2.3, 3.1, third)  # folded elbow
    return np.clip(q, -np.pi - 0.05, np.pi + 0.05)


def _commands(rng: np.random.Generator, n: int, scale: float, nan_fraction: float) -> np.ndarray:
    u = rng.uniform(-1, 1, (n, 7)) * LIMIT * scale
    big = rng.random(n) < 0.1
    u[big] *= 1e4
    bad = rng.random((n, 7)) < nan_fraction / 7
    u[bad] = rng.choice([np.nan, np.inf, -np.inf], int(bad.sum()))
    return u


def test_property_filtered_command_is_safe() -> None:
    seen = {"states": 0, "unsafe_now": 0, "collision_active": 0, "stopped": 0, "joint_limited": 0}

    @settings(max_examples=48, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
    @given(seed=st.integers(0, 2**32 - 1), scale=st.floats(0.1, 5.0), nan_fraction=st.sampled_from([0.0, 0.05]),
           tight=st.booleans(), n=st.integers(200, 260))
    def check(seed: int, scale: float, nan_fraction: float, tight: bool, n: int) -> None:
        rng = np.random.default_rng(seed)
        params = TIGHT if tight else RobotParams()
        filt = SafetyFilter(LIMIT, DT, RuntimeConfig(), params)
        q = _states(rng, n, params)
        u = _commands(rng, n, scale, nan_fraction)
        cmd, rep = filt(u, q)
        assert cmd.shape == (n, 7) and np.all(np.isfinite(cmd))
        # 1. rate limits
        assert np.all(np.abs(cmd) <= LIMIT + 1e-12)
        # 2. position limits: inside stays inside; outside only moves back
        lo, hi = params.joint_limits
        nxt = q + DT * cmd
        inside = (q >= lo) & (q <= hi)
        assert np.all((nxt >= lo - 1e-12)[inside] & (nxt <= hi + 1e-12)[inside])
        assert np.all(np.where(q < lo, cmd >= 0, True) & np.where(q > hi, cmd <= 0, True))
        # 3. self-collision, checked independently with the exact kinematics
        d_now, d_next = _d_min(q, params), _d_min(nxt, params)
        safe_now = d_now >= 0.1
        assert np.all(d_next[safe_now] >= 0.1)
        unsafe = ~safe_now
        assert np.all((d_next[unsafe] >= d_now[unsafe]) | np.all(cmd[unsafe] == 0, axis=-1))
        # 4. non-finite proposals stop the arm, reported
        nf = ~np.all(np.isfinite(u), axis=-1)
        assert np.all(cmd[nf] == 0) and np.all(rep.non_finite == nf) and np.all(rep.stopped[nf])
        # the report is honest
        np.testing.assert_allclose(rep.d_min, d_now, rtol=0, atol=1e-12)
        ex = rep.predicted_exact
        np.testing.assert_allclose(rep.d_min_predicted[ex], d_next[ex], rtol=0, atol=1e-12)
        # First order where not exact: its error is second order in the displacement bound
        # Σ_j ℓ_j |Δφ_j| (at most 0.054 m per step here); measured ≤ 0.28 of its square.
        drop = DT * np.abs(cmd) @ filt.chain_length
        assert np.all(np.abs(rep.d_min_predicted - d_next)[~ex] <= 0.5 * drop[~ex] ** 2)
        assert np.all(ex | (d_now >= 0.1))  # inside the unsafe set the check is always exact
        np.testing.assert_allclose(rep.change_norm, np.linalg.norm(cmd - np.where(np.isfinite(u), u, 0), axis=-1))
        zero = np.all(cmd == 0, axis=-1)
        assert np.all(zero[rep.stopped])  # a stop sends zero rates
        assert np.all(rep.stopped[zero & np.any(u != 0, axis=-1)])  # only a stop zeroes a non-zero proposal
        # "intervened" (beyond the rate clip) exactly where the command is not the plain rate clip
        np.testing.assert_array_equal(rep.intervened_beyond_rate_clip,
                                      np.any(cmd != np.clip(u, -LIMIT, LIMIT), axis=-1))
        seen["states"] += n
        seen["unsafe_now"] += int(unsafe.sum())
        seen["collision_active"] += int(rep.collision_active.sum())
        seen["stopped"] += int((rep.stopped & ~nf).sum())
        seen["joint_limited"] += int(rep.joint_limited.sum())

    check()
    assert seen["states"] >= 10_000, seen
    # The distribution exercises every branch, not only the easy one.
    assert seen["unsafe_now"] > 500 and seen["collision_active"] > 500 and seen["joint_limited"] > 100, seen


def test_no_constraint_passes_the_proposal_unchanged() -> None:
    q = np.array([[0.3, -0.2, 0.1, 0.5, 0.4, -0.3, 0.0]])
    u = np.array([[0.05, -0.1, 0.02, 0.0, 0.1, -0.03, 0.14]])
    cmd, rep = SafetyFilter(LIMIT, DT)(u, q)
    np.testing.assert_array_equal(cmd, u)
    assert not rep.intervened[0] and rep.change_norm[0] == 0.0 and rep.row(0)["active"] == []
    assert rep.row(0)["intervened_beyond_rate_clip"] is False


def test_rate_limit_reported() -> None:
    q = np.array([0.3, -0.2, 0.1, 0.5, 0.4, -0.3, 0.0])
    cmd, rep = SafetyFilter(LIMIT, DT)(np.full(7, 1.0), q)
    np.testing.assert_array_equal(cmd, np.full(7, LIMIT))
    assert rep.row(0)["active"] == ["rate_limit"]
    assert rep.row(0)["intervened"] is True and rep.row(0)["intervened_beyond_rate_clip"] is False
    assert rep.row(0)["change_norm"] == pytest.approx(np.sqrt(7) * 0.85)


def test_joint_limit_within_the_step() -> None:
    filt = SafetyFilter(LIMIT, DT, params=TIGHT)
    q = np.array([2.499, 0, 0, 0.5, 0, 0, 0])
    cmd, rep = filt(np.array([0.1, 0, 0, 0, 0, 0, 0]), q)
    assert q[0] + DT * cmd[0] == pytest.approx(2.5) and "joint_limit" in rep.row()["active"]
    assert rep.row()["intervened_beyond_rate_clip"] is True


def test_barrier_slows_the_approach_to_a_collision() -> None:
    """Drive the elbow toward folding: the filter lets the distance approach d_safe + margin but
    never cross d_safe, and the commanded motion continues in the directions that are safe."""
    filt = SafetyFilter(LIMIT, DT)
    q = np.array([[0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0]])
    d_trace = []
    for _ in range(400):
        u = np.array([[0.0, 0.0, 0.0, LIMIT, 0.0, 0.02, 0.0]])
        cmd, rep = filt(u, q)
        q = q + DT * cmd
        d_trace.append(rep.d_min_predicted[0])
    d_trace = np.array(d_trace)
    assert d_trace.min() >= 0.1
    assert d_trace[-1] < 0.13  # it got close: the filter does not stop the arm early
    assert rep.collision_active[0]


def test_command_is_the_barrier_projection_where_no_back_off_happens() -> None:
    """The filter's projection is plant.barrier's: the same command wherever the exact check
    passed it (no back-off, no stop), the box being the rate limit ∩ the joint range."""
    rng = np.random.default_rng(11)
    params = TIGHT
    q = _states(rng, 3000, params)
    u = _commands(rng, 3000, 3.0, 0.0)
    cmd, rep = SafetyFilter(LIMIT, DT, RuntimeConfig(), params)(u, q)
    lower, upper = params.joint_limits
    lo = np.maximum(-LIMIT, np.minimum((lower - q) / DT, 0.0))
    hi = np.minimum(LIMIT, np.maximum((upper - q) / DT, 0.0))
    expected = CollisionBarrier(dt=DT).project(u, arm_pose_B(q, params), lo, hi)
    plain = ~rep.backed_off & ~rep.stopped
    assert plain.sum() > 2000 and rep.collision_active[plain].sum() > 200 and rep.joint_limited[plain].sum() > 50
    np.testing.assert_array_equal(cmd[plain], expected[plain])


def test_single_equals_batched() -> None:
    rng = np.random.default_rng(5)
    q = rng.uniform(-np.pi, np.pi, (50, 7))
    u = rng.uniform(-0.3, 0.3, (50, 7))
    filt = SafetyFilter(LIMIT, DT)
    batch, _ = filt(u, q)
    for i in range(0, 50, 7):
        np.testing.assert_allclose(filt(u[i], q[i])[0], batch[i], rtol=0, atol=1e-12)


def test_config_cannot_widen_the_policy_limit() -> None:
    with pytest.raises(ValueError, match="exceeds the policy's action limit"):
        SafetyFilter(LIMIT, DT, RuntimeConfig(rate_limit=0.2))
    filt = SafetyFilter(LIMIT, DT, RuntimeConfig(rate_limit=0.1))
    cmd, _ = filt(np.full(7, 0.15), np.zeros(7) + 0.3)
    assert np.all(cmd <= 0.1)


def test_config_defaults_read_the_plant_constants() -> None:
    cfg, barrier = RuntimeConfig(), CollisionBarrier()
    assert (cfg.d_safe, cfg.d_margin) == (SAFE_DISTANCE, BARRIER_MARGIN)
    assert (cfg.barrier_gamma, cfg.d_active) == (barrier.gamma, barrier.d_active)
    filt = SafetyFilter(LIMIT, DT)
    assert filt.barrier == CollisionBarrier(dt=DT)


def test_config_names_each_bad_field_with_its_value_and_rule() -> None:
    with pytest.raises(ValueError, match=r"^RuntimeConfig: d_active = 0\.1 \(must be > d_safe \+ d_margin\); "
                                         r"gate_sigma = 0\.0 \(must be > 0\)$"):
        RuntimeConfig(d_active=0.1, gate_sigma=0.0)
    with pytest.raises(ValueError, match=r"backoff_scales = \(0\.5, 1\.0\) \(must be each in \(0, 1\)\)"):
        RuntimeConfig(backoff_scales=(0.5, 1.0))
    with pytest.raises(ValueError, match=r"com_gain_min = 2\.0 \(must be in \(0, 1\]\)"):
        RuntimeConfig(com_gain_min=2.0)

