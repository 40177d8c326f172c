"""Segment distances against brute force; distance gradients against finite differences."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from plant.collision import pair_distance_gradients, pair_distances, segment_distance
from plant.kinematics import arm_kinematics_B


def _brute(p1, q1, p2, q2, n=401):
    s = np.linspace(0, 1, n)
    a = p1[None] + s[:, None] * (q1 - p1)[None]
    b = p2[None] + s[:, None] * (q2 - p2)[None]
    return np.min(np.linalg.norm(a[:, None] - b[None], axis=-1))


def test_random_segments_against_brute_force():
    rng = np.random.default_rng(0)
    P = rng.normal(size=(200, 4, 3))
    d, _, _ = segment_distance(P[:, 0], P[:, 1], P[:, 2], P[:, 3])
    for i in range(200):
        b = _brute(*P[i])
        assert d[i] <= b + 1e-12
        assert d[i] >= b - 5e-3 * np.linalg.norm(P[i, 1] - P[i, 0]) - 5e-3 * np.linalg.norm(P[i, 3] - P[i, 2])


def test_parallel_and_crossing_segments():
    p1, q1 = np.array([0.0, 0, 0]), np.array([1.0, 0, 0])
    # Parallel, overlapping: distance is the offset.
    d, _, _ = segment_distance(p1, q1, np.array([0.5, 0.3, 0]), np.array([2.0, 0.3, 0]))
    np.testing.assert_allclose(d, 0.3)
    # Parallel, disjoint along the axis.
    d, _, _ = segment_distance(p1, q1, np.array([2.0, 0.0, 0]), np.array([3.0, 0.0, 0]))
    np.testing.assert_allclose(d, 1.0)
    # Anti-parallel, collinear, overlapping: zero.
    d, _, _ = segment_distance(p1, q1, np.array([0.8, 0, 0]), np.array([-1.0, 0, 0]))
    np.testing.assert_allclose(d, 0.0, atol=1e-15)
    # Crossing at a point.
    d, _, _ = segment_distance(np.array([-1.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0, -1.0, 0]), np.array([0, 1.0, 0]))
    np.testing.assert_allclose(d, 0.0, atol=1e-15)
    # Skew, above each other.
    d, _, _ = segment_distance(np.array([-1.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0, -1.0, 0.25]), np.array([0, 1.0, 0.25]))
    np.testing.assert_allclose(d, 0.25)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-2, 2, allow_nan=False), min_size=12, max_size=12), st.booleans())
def test_property_segment_distance(vals, parallel):
    p1, q1, p2, q2 = (np.array(vals[i:i + 3]) for i in range(0, 12, 3))
    if parallel:
        q2 = p2 + 0.7 * (q1 - p1)
    if np.linalg.norm(q1 - p1) < 1e-3 or np.linalg.norm(q2 - p2) < 1e-3:
        return
    d, s, t = segment_distance(p1, q1, p2, q2)
    assert 0 <= s <= 1 and 0 <= t <= 1
    b = _brute(p1, q1, p2, q2, 201)
    assert d <= b + 1e-9
    assert d >= b - 0.02 * (np.linalg.norm(q1 - p1) + np.linalg.norm(q2 - p2))


def test_distance_gradient_against_finite_differences():
    rng = np.random.default_rng(1)
    q = rng.uniform(-1.5, 1.5, (10, 7))
    arm = arm_kinematics_B(q)
    _, g = pair_distance_gradients(arm.joint_positions, arm.joint_axes)
    h = 1e-6
    for j in range(7):
        dq = np.zeros(7)
        dq[j] = h
        dp, _, _ = pair_distances(arm_kinematics_B(q + dq).joint_positions)
        dm, _, _ = pair_distances(arm_kinematics_B(q - dq).joint_positions)
        np.testing.assert_allclose((dp - dm) / (2 * h), g[..., j], atol=1e-6)
