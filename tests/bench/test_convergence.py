"""bench.convergence's geometry: how far a joint's error turns the pointing."""

from __future__ import annotations

import numpy as np
import pytest

from bench.convergence import axis_tilt_deg
from plant.batch import EnvConfig, sample_starts
from plant.dynamics import PlantState, kinematics
from plant.kinematics import quat_exp
from plant.params import JOINT_NUMBERS


@pytest.mark.parametrize("joint", JOINT_NUMBERS)
def test_an_error_on_a_joint_turns_the_pointing_by_its_angle_times_the_cosine_of_the_tilt(joint: int) -> None:
    """Turning joint ``joint`` by δ (base held) turns the tip's pointing by δ · cos(tilt), the tilt being
    :func:`axis_tilt_deg` of that joint's axis from perpendicular to the pointing: the reason a +1° bias
    on a joint whose axis ends perpendicular to the target direction leaves the true error at 1°."""
    rng = np.random.default_rng(joint)
    n = 64
    q = sample_starts(n, rng, EnvConfig())
    att = quat_exp(rng.normal(scale=0.5, size=(n, 3)))
    state = PlantState(np.zeros((n, 3)), att, q)
    d0 = kinematics(state).ee_direction
    delta = 1e-4
    moved = q.copy()
    moved[:, JOINT_NUMBERS.index(joint)] += delta
    d1 = kinematics(PlantState(np.zeros((n, 3)), att, moved)).ee_direction
    turned = np.arcsin(np.linalg.norm(np.cross(d0, d1), axis=-1))
    tilt = axis_tilt_deg(state, joint, d0)
    np.testing.assert_allclose(turned, delta * np.cos(np.deg2rad(tilt)), rtol=1e-3, atol=1e-10)
    assert np.all((tilt >= 0) & (tilt <= 90))
    if joint == 7:  # the wrist's pitch: always perpendicular to the pointing, an error turns it in full
        np.testing.assert_allclose(tilt, 0.0, atol=1e-6)
    elif joint == 8:  # the roll about the pointing itself: an error does not turn it
        np.testing.assert_allclose(tilt, 90.0, atol=1e-6)
    else:
        assert np.ptp(tilt) > 30.0  # the configurations give a spread of tilts
