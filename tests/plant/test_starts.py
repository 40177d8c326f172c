"""The start distributions (plant/starts.py) yield what they claim, and the env draws from them."""

from __future__ import annotations

import numpy as np
import pytest

from plant.batch import EnvConfig, ManipulatorBatch, sample_starts
from plant.collision import min_link_distance
from plant.kinematics import arm_pose_B
from plant.params import PAPER_BASE_POSITION, PAPER_TARGET_POSITION
from plant.starts import START_DISTRIBUTIONS, START_SETS, StartDistribution, sample

N = 400


def _d_min(q: np.ndarray) -> np.ndarray:
    return min_link_distance(arm_pose_B(q).joint_positions)[0]


def _d_et(q: np.ndarray) -> np.ndarray:
    tip = np.asarray(PAPER_BASE_POSITION) + arm_pose_B(q).ee_position
    return np.linalg.norm(tip - np.asarray(PAPER_TARGET_POSITION), axis=-1)


def test_random_is_uniform_in_half_pi_and_never_near_collision() -> None:
    q = sample("random", N, np.random.default_rng(0))
    assert q.shape == (N, 7) and np.abs(q).max() <= np.pi / 2
    assert np.abs(q).max() > 1.5 and _d_min(q).min() > 0.28  # no start in ±π/2 comes closer than 0.283 m


def test_near_collision_has_d_min_between_020_and_026_and_needs_joints_beyond_half_pi() -> None:
    q = sample("near-collision", N, np.random.default_rng(1))
    d = _d_min(q)
    assert d.min() > 0.20 and d.max() < 0.26
    assert d.min() < 0.205 and d.max() > 0.255  # the whole band, not a corner of it
    assert np.all((np.abs(q) > np.pi / 2).any(axis=-1)) and np.abs(q).max() <= np.pi


def test_beyond_has_a_joint_beyond_half_pi_within_pi_and_no_contact() -> None:
    q = sample("beyond", N, np.random.default_rng(2))
    assert np.all((np.abs(q[:, :6]) > np.pi / 2).any(axis=-1)) and np.abs(q).max() <= np.pi
    assert _d_min(q).min() > 0.2 and _d_min(q).min() < 0.25  # the wider range reaches close pairs


def test_far_keeps_the_tip_3_m_or_more_from_the_target() -> None:
    q = sample("far", N, np.random.default_rng(3))
    d_et, d_et_random = _d_et(q), _d_et(sample("random", N, np.random.default_rng(3)))
    assert d_et.min() >= 3.0 and np.abs(q).max() <= np.pi / 2 and _d_min(q).min() > 0.2
    assert np.mean(d_et_random >= 3.0) < 0.2  # the far set is the far tail of the random one


def test_mixed_draws_from_every_set() -> None:
    q = sample("mixed", N, np.random.default_rng(4))
    d = _d_min(q)
    near = (d > 0.2) & (d < 0.26)
    far = _d_et(q) >= 3.0
    assert q.shape == (N, 7) and d.min() > 0.2
    assert 0.15 < near.mean() and 0.2 < far.mean() and (np.abs(q) > np.pi / 2).any(axis=-1).mean() > 0.4


def test_the_env_draws_its_starts_from_its_start_set() -> None:
    for name in START_SETS:
        env = ManipulatorBatch(60, EnvConfig(start_set=name), seed=5)
        env.reset()
        d = env.derived["d_min"]
        assert d.min() > 0.2
        if name == "near-collision":
            assert d.max() < 0.26
        if name == "far":
            assert env.derived["d_et"].min() >= 3.0 - 1e-9


def test_default_random_starts_are_the_env_fields_distribution() -> None:
    """``start_set="random"`` reads ``start_low``/``start_high``/``start_min_distance``; the default
    equals the ``random`` set draw for draw."""
    np.testing.assert_array_equal(sample_starts(50, np.random.default_rng(7)),
                                  sample("random", 50, np.random.default_rng(7)))
    wide = sample_starts(200, np.random.default_rng(7), EnvConfig(start_low=-np.pi, start_high=np.pi,
                                                                    start_min_distance=0.25))
    assert np.abs(wide).max() > 3.0 and _d_min(wide).min() > 0.25  # the threshold rejects in the wider range


def test_bad_start_settings_are_refused() -> None:
    with pytest.raises(ValueError, match=r"start_set: expected one of \['random', 'near-collision', 'beyond', 'far', "
                                         r"'mixed'\], got 'hard'"):
        EnvConfig(start_set="hard")
    with pytest.raises(ValueError, match=r"low = -4.0 \(must be in \[-π, high\)\)"):
        EnvConfig(start_low=-4.0)
    with pytest.raises(ValueError, match=r"d_min_high = 0.1 \(must be > d_min_low\)"):
        StartDistribution(d_min_high=0.1)
    with pytest.raises(ValueError, match="start set: expected one of"):
        sample("hard", 3, np.random.default_rng(0))
    with pytest.raises(ValueError, match="count: expected >= 0 starts, got -1"):
        sample("far", -1, np.random.default_rng(0))
    with pytest.raises(ValueError, match="draws gave only 0 of 3 starts"):
        StartDistribution(d_min_low=5.0, d_min_high=6.0).sample(3, np.random.default_rng(0), max_draws=100)
    assert set(START_DISTRIBUTIONS) | {"mixed"} == set(START_SETS)
