"""The reach domain: its geometry, the share of reachable targets it holds, target sampling."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from plant.batch import EnvConfig, ManipulatorBatch, sample_pairs, sample_starts
from plant.collision import min_link_distance
from plant.domain import (
    DEFAULT_BASE_ROTATION,
    DEFAULT_DOMAIN,
    DEPTH_EDGES,
    DOMAIN_SIZES,
    ReachDomain,
    arm_reach,
    depth_bin,
    domain_sizes,
    max_share_for_rotation,
    random_target_share,
    sample_targets,
    success_by_depth,
    success_by_domain_size,
    target_of_configuration,
)
from plant.kinematics import arm_pose_B
from plant.params import PAPER_TARGET_DIRECTION, PAPER_TARGET_POSITION

PAPER = np.array([PAPER_TARGET_POSITION]), np.array([PAPER_TARGET_DIRECTION], float)


def test_the_reach_is_the_stretched_arm_from_joint_2_to_joint_8() -> None:
    shoulder, reach, wrist = arm_reach()
    stretched = arm_pose_B(np.zeros(7)).joint_positions
    assert shoulder == pytest.approx(stretched[1]) and shoulder == pytest.approx([0.0, 0.8, 0.0])
    assert reach == pytest.approx(np.linalg.norm(stretched[7] - stretched[1])) and reach == pytest.approx(2.8)
    assert wrist == pytest.approx(np.linalg.norm(stretched[8] - stretched[7])) and wrist == pytest.approx(0.3)
    # no configuration puts the wrist point farther than the reach
    q = np.random.default_rng(0).uniform(-np.pi, np.pi, (5000, 7))
    jp = arm_pose_B(q).joint_positions
    assert np.linalg.norm(jp[:, 7] - jp[:, 1], axis=-1).max() <= reach + 1e-12


def test_the_domain_leaves_room_for_the_base_rotation_and_holds_the_paper_target() -> None:
    assert DEFAULT_DOMAIN.max_share == pytest.approx(1 - 2 * 0.8 * math.sin(DEFAULT_BASE_ROTATION / 2) / 2.8)
    assert DEFAULT_DOMAIN.max_share == pytest.approx(max_share_for_rotation(math.radians(12.5)))
    assert DEFAULT_DOMAIN.contains(*PAPER)[0]
    assert DEFAULT_DOMAIN.depth(*PAPER)[0] == pytest.approx(math.hypot(0.5, 0.5) / 2.8)  # 0.25 of the reach
    # a base turned by θ moves the shoulder by 2 |s| sin(θ/2): the domain's deepest wrist point is still in reach
    theta = DEFAULT_BASE_ROTATION
    c, s = math.cos(theta), math.sin(theta)
    turned = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.array([0.0, 0.8, 0.0]) + [0.0, 0.0, 1.0]
    direction = np.array([[1.0, 0.0, 0.0]])
    edge = np.array(DEFAULT_DOMAIN.shoulder) + DEFAULT_DOMAIN.max_distance * direction
    assert np.linalg.norm(edge - turned) <= 2.8 + 1e-9
    assert DEFAULT_DOMAIN.contains(edge + 0.3 * direction, direction)[0]


def test_random_reachable_targets_are_mostly_inside() -> None:
    """The share of targets of random collision-free configurations inside the domain (≥ 70 %: 79 % measured)."""
    everything = sample_targets(4000, np.random.default_rng(11))
    share = DEFAULT_DOMAIN.contains(everything.position, everything.direction).mean()
    assert 0.7 <= share <= 0.9, share


def test_the_share_of_random_targets_grows_with_the_domain_and_matches_the_domain_test() -> None:
    edges = domain_sizes(DEFAULT_DOMAIN)
    assert edges == (*DOMAIN_SIZES, DEFAULT_DOMAIN.max_share)  # every listed edge lies inside the declared domain
    assert domain_sizes(ReachDomain(max_share=0.8)) == (0.70, 0.75, 0.8)
    shares = random_target_share(edges, count=4000, seed=11)
    assert np.all(np.diff(shares) > 0) and 0 < shares[0] < 0.15
    everything = sample_targets(4000, np.random.default_rng(11))  # the same draws: the same share at the edge
    assert shares[-1] == DEFAULT_DOMAIN.contains(everything.position, everything.direction).mean()


def test_success_by_domain_size_counts_the_runs_at_most_as_deep_as_each_edge() -> None:
    depth = np.array([0.3, 0.72, 0.72, 0.8, 0.9, 0.93])
    success = np.array([True, True, False, True, True, False])
    collision = np.array([False, False, True, False, False, False])
    rows = success_by_domain_size(depth, success, collision, (0.2, 0.72, 0.85, 0.938))
    assert [r["episodes"] for r in rows] == [0, 3, 4, 6]
    assert rows[0]["success_rate"] is None and rows[0]["collision_rate"] is None
    assert rows[1]["success_rate"] == pytest.approx(2 / 3) and rows[1]["collision_rate"] == pytest.approx(1 / 3)
    assert rows[3]["success_rate"] == pytest.approx(4 / 6) and rows[3]["max_share"] == 0.938
    both = success_by_domain_size(depth, np.ones(6, bool), collision, (1.0,))[0]
    assert both["success_rate"] == pytest.approx(5 / 6)  # a run that collided never counts as a success


def test_sampled_targets_lie_in_the_domain_and_are_reached_by_their_collision_free_configuration() -> None:
    sample = sample_targets(300, np.random.default_rng(3), DEFAULT_DOMAIN)
    assert sample.position.shape == sample.direction.shape == (300, 3) and sample.joint_angles.shape == (300, 7)
    assert DEFAULT_DOMAIN.contains(sample.position, sample.direction).all()
    tip, pointing = target_of_configuration(sample.joint_angles)
    np.testing.assert_allclose(tip, sample.position, atol=1e-12)
    np.testing.assert_allclose(pointing, sample.direction, atol=1e-12)
    d_min, _ = min_link_distance(arm_pose_B(sample.joint_angles).joint_positions)
    assert d_min.min() > 0.2
    assert sample.depth.max() <= DEFAULT_DOMAIN.max_share and len(np.unique(sample.position[:, 0])) == 300
    shallow = sample_targets(50, np.random.default_rng(3), ReachDomain(max_share=0.8))
    assert shallow.depth.max() <= 0.8


def test_targets_outside_are_measured_beyond_the_reach_or_inside_the_base() -> None:
    d = np.array([[0.0, 1.0, 0.0]])
    far = np.array(DEFAULT_DOMAIN.shoulder) + (DEFAULT_DOMAIN.max_distance + 0.1 + 0.3) * d
    beyond, inside = DEFAULT_DOMAIN.excess(far, d)
    assert beyond[0] == pytest.approx(0.1) and inside[0] == 0.0 and not DEFAULT_DOMAIN.contains(far, d)[0]
    in_base = np.array([[0.0, 0.3, 1.0]])
    beyond, inside = DEFAULT_DOMAIN.excess(in_base, d)
    assert beyond[0] == 0.0 and inside[0] == pytest.approx(0.55)  # tip 0.25 m inside, wrist point (0, 0, 1) 0.55 m
    assert not DEFAULT_DOMAIN.contains(in_base, d)[0]
    assert "93.8% of the arm's 2.8 m reach" in DEFAULT_DOMAIN.describe_edge()


def test_json_round_trip_and_refusals() -> None:
    spec = DEFAULT_DOMAIN.to_json()
    assert ReachDomain.from_json(spec) == DEFAULT_DOMAIN
    with pytest.raises(ValueError, match="unknown \\['max_shares'\\]"):
        ReachDomain.from_json(spec | {"max_shares": 0.9})
    with pytest.raises(ValueError, match="missing \\['reach'\\]"):
        ReachDomain.from_json({k: v for k, v in spec.items() if k != "reach"})
    with pytest.raises(ValueError, match="'max_share' must be in \\(0, 1\\]"):
        ReachDomain.from_json(spec | {"max_share": 1.5})
    with pytest.raises(ValueError, match="'shoulder' must be 3 finite numbers"):
        ReachDomain.from_json(spec | {"shoulder": [0, 1]})


def test_depth_bins_and_success_by_depth() -> None:
    assert depth_bin(np.array([0.0, 0.6999, 0.70, 0.85, 0.9, 0.95, 1.0])).tolist() == [0, 0, 1, 2, 2, 3, 3]
    assert DEPTH_EDGES == (0.70, 0.85, 0.95)
    rows = success_by_depth(np.array([0.5, 0.6, 0.8, 0.9]), np.array([True, False, True, True]),
                            np.array([False, True, False, False]))
    assert [r["episodes"] for r in rows] == [2, 1, 1, 0]
    assert rows[0]["success_rate"] == 0.5 and rows[0]["collision_rate"] == 0.5 and rows[0]["timeout_rate"] == 0.0
    assert rows[3]["success_rate"] is None


def test_pairs_share_the_held_out_starts_of_their_seed() -> None:
    starts, targets = sample_pairs(20, 77, DEFAULT_DOMAIN)
    np.testing.assert_array_equal(starts, sample_starts(20, np.random.default_rng(77)))
    _, again = sample_pairs(20, 77, DEFAULT_DOMAIN)
    np.testing.assert_array_equal(again.position, targets.position)
    assert not np.allclose(sample_pairs(20, 78, DEFAULT_DOMAIN)[1].position, targets.position)
    far = EnvConfig(start_set="far")  # a start set of plant.starts pairs with the same targets
    far_starts, far_targets = sample_pairs(20, 77, DEFAULT_DOMAIN, far)
    np.testing.assert_array_equal(far_starts, sample_starts(20, np.random.default_rng(77), far))
    np.testing.assert_array_equal(far_targets.position, targets.position)


def test_the_env_draws_goal_conditioned_targets_from_the_domain() -> None:
    cfg = EnvConfig(target_sampling="domain", max_steps=5)
    assert cfg.target_domain == DEFAULT_DOMAIN
    batch = ManipulatorBatch(64, cfg, seed=5)
    batch.reset()
    tp, td = batch.target_position.copy(), batch.target_direction.copy()
    assert DEFAULT_DOMAIN.contains(tp, td).all() and len(np.unique(tp[:, 0])) == 64
    obs = batch.obs
    np.testing.assert_allclose(obs[:, 39:42], tp)
    np.testing.assert_allclose(obs[:, 42:45], td)
    batch.reset(np.array([3]))  # a reset row draws a new target, the others keep theirs
    assert not np.allclose(batch.target_position[3], tp[3])
    np.testing.assert_array_equal(np.delete(batch.target_position, 3, 0), np.delete(tp, 3, 0))
    batch.reset(np.array([4]), target_position=PAPER_TARGET_POSITION, target_direction=PAPER_TARGET_DIRECTION)
    np.testing.assert_allclose(batch.target_position[4], PAPER_TARGET_POSITION)  # a given target wins
    fixed = ManipulatorBatch(8, EnvConfig(), seed=5)
    fixed.reset()
    np.testing.assert_allclose(fixed.target_position, np.tile(PAPER_TARGET_POSITION, (8, 1)))
    assert EnvConfig().target_domain is None
    assert replace(cfg, target_max_share=0.8).target_domain == ReachDomain(max_share=0.8)
    with pytest.raises(ValueError, match="target_sampling: expected one of"):
        EnvConfig(target_sampling="random")
    with pytest.raises(ValueError, match="target_max_share: expected a share of the reach in \\(0, 1\\]"):
        EnvConfig(target_max_share=0.0)
