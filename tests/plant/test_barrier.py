"""The self-collision barrier and its projection (plant/barrier.py)."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest

from plant.barrier import CollisionBarrier
from plant.kinematics import arm_pose_B

BARRIER = CollisionBarrier()


def _arm(q: np.ndarray):
    return arm_pose_B(q)


def _rows_of(arm, rows: np.ndarray):
    """The same kinematics, rows picked (no recomputation, so the inputs are bit-identical)."""
    return type(arm)(**{f.name: getattr(arm, f.name)[rows] for f in dataclasses.fields(arm)})


def _case(seed: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Configurations outside the barrier (``d_min ≥ d_safe + d_margin``, so zero rates are
    feasible and the intersection is not empty) with many pairs close, rates up to 5× the
    limit, and boxes ``lo ≤ 0 ≤ hi`` of random widths."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, (4 * n, 7))
    q[::2, 3] = rng.choice([-1, 1], 2 * n) * rng.uniform(2.3, 3.1, 2 * n)  # folded elbow: pairs close
    d_min = BARRIER.half_spaces(_arm(q)).distances.min(-1)
    q = q[d_min >= BARRIER.d_target][:n]
    u = rng.uniform(-1, 1, (len(q), 7)) * 0.15 * rng.uniform(0.1, 5.0, (len(q), 1))
    width = rng.uniform(0.05, 0.3, (len(q), 7))
    return q, u, -width * rng.uniform(0.2, 1.0, (len(q), 7)), width * rng.uniform(0.2, 1.0, (len(q), 7))


def test_projection_satisfies_the_box_and_every_active_half_space() -> None:
    q, u, lo, hi = _case(0, 1500)
    arm = _arm(q)
    hs = BARRIER.half_spaces(arm)
    assert hs.violated(np.clip(u, lo, hi)).sum() > 50  # the case projects many rows
    x = BARRIER.project(u, arm, lo, hi, iterations=500)
    assert np.all((x >= lo) & (x <= hi))  # the box step is Dykstra's last: exact
    slack = hs.slack(x)
    # several active pairs: Dykstra converges (linearly), so a tolerance of 1e-6 m/s
    assert np.all(slack[hs.active] >= -1e-6), slack[hs.active].min()


def test_one_active_pair_is_the_closed_form_projection() -> None:
    """One half-space ``g · x ≥ b`` and a box that does not bind: ``x = u + max(0, b - g·u) g / |g|²``."""
    rng = np.random.default_rng(3)
    q = rng.uniform(-np.pi, np.pi, (6000, 7))
    hs = BARRIER.half_spaces(_arm(q))
    one = (hs.active.sum(-1) == 1) & (hs.distances.min(-1) > BARRIER.d_target)
    q = q[one][:200]
    arm = _arm(q)
    hs = BARRIER.half_spaces(arm)
    k = hs.active.argmax(-1)
    g = hs.gradients[np.arange(len(q)), k]
    b = hs.bound[np.arange(len(q)), k]
    speed = rng.uniform(0.0, 1.5, (len(q), 1))  # toward the collision
    u = -speed * g / np.linalg.norm(g, axis=-1, keepdims=True) + rng.uniform(-0.05, 0.05, g.shape)
    lo, hi = np.full_like(u, -10.0), np.full_like(u, 10.0)
    violates = (g * u).sum(-1) < b
    assert violates.sum() > 50 and (~violates).sum() > 5
    x = BARRIER.project(u, arm, lo, hi)
    closed = u + (np.maximum(0.0, b - (g * u).sum(-1)) / (g * g).sum(-1))[:, None] * g
    np.testing.assert_allclose(x, closed, rtol=0, atol=1e-12)


def test_rows_already_feasible_come_back_unchanged() -> None:
    q, u, lo, hi = _case(4, 600)
    arm = _arm(q)
    hs = BARRIER.half_spaces(arm)
    feasible = ~hs.violated(u) & np.all((u >= lo) & (u <= hi), axis=-1)
    assert feasible.sum() > 20
    x = BARRIER.project(u, arm, lo, hi)
    np.testing.assert_array_equal(x[feasible], u[feasible])
    # Rows outside the box only, with the clip feasible: the projection is the clip.
    clip_feasible = ~hs.violated(np.clip(u, lo, hi)) & ~feasible
    assert clip_feasible.sum() > 20
    np.testing.assert_array_equal(x[clip_feasible], np.clip(u, lo, hi)[clip_feasible])


def test_rows_do_not_depend_on_the_other_rows_of_the_batch() -> None:
    q, u, lo, hi = _case(5, 300)
    arm = _arm(q)
    x = BARRIER.project(u, arm, lo, hi)
    perm = np.random.default_rng(6).permutation(len(q))
    np.testing.assert_array_equal(BARRIER.project(u[perm], _rows_of(arm, perm), lo[perm], hi[perm]), x[perm])
    for i in range(0, len(q), 29):
        np.testing.assert_array_equal(BARRIER.project(u[[i]], _rows_of(arm, np.array([i])), lo[[i]], hi[[i]]),
                                      x[[i]])


def test_scalar_box_and_defaults() -> None:
    q, u, _, _ = _case(7, 50)
    arm = _arm(q)
    np.testing.assert_array_equal(BARRIER.project(u, arm, -0.15, 0.15),
                                  BARRIER.project(u, arm, np.full_like(u, -0.15), np.full_like(u, 0.15)))
    assert BARRIER.d_target == pytest.approx(0.12) and BARRIER.rate_gain == 1.0
    assert CollisionBarrier(gamma=100.0, dt=0.03).rate_gain == pytest.approx(1 / 0.03)


def test_bad_parameters_are_refused_by_name() -> None:
    with pytest.raises(ValueError, match=r"d_active = 0\.1 \(must be > d_safe \+ d_margin\)"):
        CollisionBarrier(d_active=0.1)
    with pytest.raises(ValueError, match=r"gamma = -1\.0 \(must be > 0\); dt = 0\.0 \(must be > 0\)"):
        CollisionBarrier(gamma=-1.0, dt=0.0)
    with pytest.raises(ValueError, match=r"rates: expected shape \(N, 7\), got \(7,\)"):
        BARRIER.project(np.zeros(7), _arm(np.zeros((1, 7))), -0.15, 0.15)


def test_imports_numpy_only() -> None:
    """plant.barrier is used by the runtime, the teacher and the baselines: it must not pull in
    the runtime, torch, onnxruntime or gymnasium."""
    code = ("import sys, plant.barrier; bad = [m for m in ('runtime', 'torch', 'onnxruntime', 'gymnasium') "
            "if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=os.environ.copy())
    assert out.returncode == 0, out.stdout + out.stderr
