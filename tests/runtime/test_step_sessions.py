"""Several sessions stepped in one batched call end exactly as if each had been stepped alone."""

from __future__ import annotations

import numpy as np
import pytest

from plant.dynamics import PlantState
from plant.kinematics import arm_pose_B, quat_to_rotation
from plant.params import PAPER_TARGET_DIRECTION, PAPER_TARGET_POSITION
from runtime import Controller, Policy
from runtime.controller import step_sessions


def _starts(n: int, rng: np.random.Generator) -> list[PlantState]:
    q0 = np.array([0.3, -0.2, 0.1, 0.5, 0.4, -0.3, 0.0])
    return [PlantState(np.array([0.0, 0.0, 1.0]) + rng.uniform(-0.1, 0.1, 3), np.array([1.0, 0.0, 0.0, 0.0]),
                       q0 + rng.uniform(-0.3, 0.3, 7)) for _ in range(n)]


BIAS = 0.03
"""rad on every joint encoder: what only the hand camera can reveal."""


def _target_in_E(state: PlantState) -> tuple[np.ndarray, np.ndarray]:
    """The paper's target as a hand camera on the true arm sees it: point and direction in E."""
    arm = arm_pose_B(state.joint_angles[None])
    R = quat_to_rotation(state.base_quaternion_wxyz)
    p_E = state.base_position + R @ arm.ee_position[0]
    R_I_E = R @ arm.link_rotations[0, 7]
    return R_I_E.T @ (np.array(PAPER_TARGET_POSITION) - p_E), R_I_E.T @ np.array(PAPER_TARGET_DIRECTION, float)


def _measurement(rng: np.random.Generator, start: PlantState, k: int, i: int) -> dict:
    """A measurement of session ``i`` at step ``k`` (biased encoders): some lost, some with an outlier,
    some with base velocities, some with a hand camera's view of the target."""
    z = start.joint_angles + BIAS + rng.uniform(-0.087, 0.087, 7)
    if (i + k) % 5 == 2:
        z[3] += 1.0  # an outlier the gate rejects
    camera = i % 2 == 0 and k % 3 != 1  # some sessions, not every step
    p_E, d_E = _target_in_E(start)
    return {"joint_angles": None if (i + k) % 4 == 1 else z,
            "base_linear_velocity": [0.0, 1e-3 * i, 0.0] if i % 3 == 0 else None,
            "base_angular_velocity": [0.0, 0.0, 1e-3] if i % 3 == 1 else None,
            "target_position_E": (p_E + rng.normal(0, 0.005, 3)).tolist() if camera else None,
            "target_direction_E": (d_E + rng.normal(0, 0.0035, 3)).tolist() if camera else None,
            "camera_std": [0.005, 0.0035] if camera and i == 2 else None}


def test_batched_steps_equal_single_steps(policy: Policy) -> None:
    ctl = Controller(policy)
    rng = np.random.default_rng(3)
    starts = _starts(6, rng)
    rates = [rng.uniform(-0.05, 0.05, 7) for _ in starts]
    alone = [ctl.session(s, initial_rates=r) for s, r in zip(starts, rates, strict=True)]
    together = [ctl.session(s, initial_rates=r) for s, r in zip(starts, rates, strict=True)]
    quat = np.array([1.0, 0.0, 0.0, 0.0])
    offsets = 0
    for k in range(6):
        ms = [_measurement(rng, s, k, i) for i, s in enumerate(starts)]
        singles = [s.step(joint_angles=m["joint_angles"], base_quaternion_wxyz=quat,
                          base_linear_velocity=m["base_linear_velocity"],
                          base_angular_velocity=m["base_angular_velocity"], target_position_E=m["target_position_E"],
                          target_direction_E=m["target_direction_E"], camera_std=m["camera_std"])
                   for s, m in zip(alone, ms, strict=True)]
        have = np.array([m["joint_angles"] is not None for m in ms])
        z = np.array([m["joint_angles"] if m["joint_angles"] is not None else np.zeros(7) for m in ms])
        column = {key: [m[key] for m in ms] for key in ms[0]}
        batched = step_sessions(together, z, have, np.tile(quat, (len(ms), 1)), None,
                                column["base_linear_velocity"], column["base_angular_velocity"],
                                column["target_position_E"], column["target_direction_E"], column["camera_std"])
        assert batched.joint_rates.shape == (len(ms), 7) and batched.estimate is not None
        for i, single in enumerate(singles):
            assert single.estimate is not None
            np.testing.assert_allclose(batched.joint_rates[i], single.joint_rates, rtol=0, atol=1e-12)
            np.testing.assert_allclose(batched.estimate.state.joint_angles[i], np.atleast_2d(single.estimate.state.joint_angles)[0],
                                       rtol=0, atol=1e-12)
            np.testing.assert_array_equal(batched.estimate.rejected[i], np.atleast_2d(single.estimate.rejected)[0])
            if single.estimate.joint_offset is not None:  # the camera's correction, once one has spoken
                assert batched.estimate.joint_offset is not None
                offsets += bool(np.abs(single.estimate.joint_offset).max() > 1e-3)
                np.testing.assert_allclose(batched.estimate.joint_offset[i],
                                           np.atleast_2d(single.estimate.joint_offset)[0], rtol=0, atol=1e-12)
            assert batched.safety.row(i) == single.safety.row()
    assert offsets  # the cameras moved some offsets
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
