"""Several sessions stepped in one batched call end exactly as if each had been stepped alone."""

from __future__ import annotations

import numpy as np
import pytest

from plant.dynamics import PlantState
from runtime import Controller, Policy
from runtime.controller import step_sessions


def _starts(n: int, rng: np.random.Generator) -> list[PlantState]:
    q0 = np.array([0.3, -0.2, 0.1, 0.5, 0.4, -0.3, 0.0])
    return [PlantState(np.array([0.0, 0.0, 1.0]) + rng.uniform(-0.1, 0.1, 3), np.array([1.0, 0.0, 0.0, 0.0]),
                       q0 + rng.uniform(-0.3, 0.3, 7)) for _ in range(n)]


def _measurement(rng: np.random.Generator, start: PlantState, k: int, i: int) -> dict:
    """A measurement of session ``i`` at step ``k``: some lost, some with an outlier, some with base velocities."""
    z = start.joint_angles + rng.uniform(-0.087, 0.087, 7)
    if (i + k) % 5 == 2:
        z[3] += 1.0  # an outlier the gate rejects
    return {"joint_angles": None if (i + k) % 4 == 1 else z,
            "base_linear_velocity": [0.0, 1e-3 * i, 0.0] if i % 3 == 0 else None,
            "base_angular_velocity": [0.0, 0.0, 1e-3] if i % 3 == 1 else None}


def test_batched_steps_equal_single_steps(policy: Policy) -> None:
    ctl = Controller(policy)
    rng = np.random.default_rng(3)
    starts = _starts(6, rng)
    rates = [rng.uniform(-0.05, 0.05, 7) for _ in starts]
    alone = [ctl.session(s, initial_rates=r) for s, r in zip(starts, rates, strict=True)]
    together = [ctl.session(s, initial_rates=r) for s, r in zip(starts, rates, strict=True)]
    quat = np.array([1.0, 0.0, 0.0, 0.0])
    for k in range(6):
        ms = [_measurement(rng, s, k, i) for i, s in enumerate(starts)]
        singles = [s.step(joint_angles=m["joint_angles"], base_quaternion_wxyz=quat,
                          base_linear_velocity=m["base_linear_velocity"],
                          base_angular_velocity=m["base_angular_velocity"]) for s, m in zip(alone, ms, strict=True)]
        have = np.array([m["joint_angles"] is not None for m in ms])
        z = np.array([m["joint_angles"] if m["joint_angles"] is not None else np.zeros(7) for m in ms])
        batched = step_sessions(together, z, have, np.tile(quat, (len(ms), 1)), None,
                                [m["base_linear_velocity"] for m in ms], [m["base_angular_velocity"] for m in ms])
        assert batched.joint_rates.shape == (len(ms), 7) and batched.estimate is not None
        for i, single in enumerate(singles):
            assert single.estimate is not None
            np.testing.assert_allclose(batched.joint_rates[i], single.joint_rates, rtol=0, atol=1e-12)
            np.testing.assert_allclose(batched.estimate.state.joint_angles[i], np.atleast_2d(single.estimate.state.joint_angles)[0],
                                       rtol=0, atol=1e-12)
            np.testing.assert_array_equal(batched.estimate.rejected[i], np.atleast_2d(single.estimate.rejected)[0])
            assert batched.safety.row(i) == single.safety.row()
    for a, b in zip(alone, together, strict=True):  # each session's own state is the same afterwards
        assert a.steps == b.steps == 6 and a.run_steps.tolist() == b.run_steps.tolist() == [6]
        np.testing.assert_allclose(a.last_command, b.last_command, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.estimator.state.base_position, b.estimator.state.base_position, rtol=0, atol=1e-12)
    # and a session stepped alone after batched steps goes on from its own state
    z = starts[2].joint_angles
    np.testing.assert_allclose(together[2].step(joint_angles=z).joint_rates, alone[2].step(joint_angles=z).joint_rates,
                               rtol=0, atol=1e-12)


def test_a_single_session_batch_is_batched_and_one_session_cannot_come_twice(policy: Policy) -> None:
    ctl = Controller(policy)
    start = _starts(1, np.random.default_rng(0))[0]
    s = ctl.session(start)
    out = step_sessions([s], start.joint_angles[None])
    assert out.joint_rates.shape == (1, 7) and s.single and s.steps == 1
    with pytest.raises(ValueError, match="distinct sessions of one controller"):
        step_sessions([s, s])
    with pytest.raises(ValueError, match="distinct sessions of one controller"):
        step_sessions([s, Controller(policy).session(start)])
    with pytest.raises(ValueError, match="at least one session"):
        step_sessions([])
