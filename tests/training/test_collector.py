"""The teacher of the behaviour-cloning term and the collector's exact resume."""

from dataclasses import replace

import numpy as np
import pytest

from plant.barrier import CollisionBarrier
from plant.batch import EnvConfig, ManipulatorBatch
from plant.controllers import dls_rates
from plant.params import BARRIER_MARGIN, JOINT_RATE_LIMIT, SAFE_DISTANCE
from training.collector import Collector, Teacher
from training.config import preset


def _near_collision_env(n: int = 400) -> ManipulatorBatch:
    """Random states in the whole joint range, many of them with link pairs near the barrier."""
    cfg = EnvConfig(start_low=-np.pi, start_high=np.pi, start_min_distance=0.1)
    env = ManipulatorBatch(n, cfg, seed=4)
    env.reset()
    return env


def test_teacher_settings_come_from_the_config_with_the_plant_defaults():
    t = Teacher.from_config(preset("fast"), EnvConfig())
    assert t.kind == "dls-barrier"
    assert t.barrier == CollisionBarrier(gamma=1.0, d_safe=SAFE_DISTANCE, d_margin=BARRIER_MARGIN,
                                         dt=EnvConfig().dt)
    assert t.dls == EnvConfig().observation_params.dls and t.dls.qdot_max == JOINT_RATE_LIMIT
    t2 = Teacher.from_config(preset("fast", teacher_d_safe=0.11, teacher_barrier_gamma=2.0, teacher_damping=0.1,
                                    qdot_max=0.05), preset("fast", qdot_max=0.05).env_config())
    assert (t2.barrier.d_safe, t2.barrier.gamma, t2.dls.damping, t2.dls.qdot_max) == (0.11, 2.0, 0.1, 0.05)


def test_dls_barrier_teacher_is_the_barrier_projection_of_the_dls_command():
    env = _near_collision_env()
    t = Teacher.from_config(preset("fast"), env.config)
    got = t.act(env)
    want = t.barrier.project(env.derived["dls_rates"], env.kin.arm, -JOINT_RATE_LIMIT, JOINT_RATE_LIMIT)
    np.testing.assert_array_equal(got, want)
    changed = np.abs(got - env.derived["dls_rates"]).max(-1) > 1e-9
    assert changed.sum() >= 10  # the case exercises the barrier, not only free states
    assert np.abs(got).max() <= JOINT_RATE_LIMIT + 1e-12
    assert not t.barrier.half_spaces(env.kin.arm).violated(got, tol=1e-9).any()


def test_dls_teacher_reuses_the_observation_feature_or_solves_its_own():
    env = _near_collision_env(50)
    cfg = preset("fast", teacher="dls")
    np.testing.assert_array_equal(Teacher.from_config(cfg, env.config).act(env), env.derived["dls_rates"])
    other = Teacher.from_config(replace(cfg, teacher_position_gain=3.0), env.config)
    want = dls_rates(env.kin, env.target_position, env.target_direction, other.dls)
    np.testing.assert_array_equal(other.act(env), want)
    assert np.abs(want - env.derived["dls_rates"]).max() > 1e-3
    none = Teacher.from_config(replace(cfg, teacher="none"), env.config)
    np.testing.assert_array_equal(none.act(env), np.zeros((50, 7)))


def test_teacher_refuses_an_unknown_kind():
    t = Teacher.from_config(preset("fast"), EnvConfig())
    with pytest.raises(ValueError, match=r"teacher: expected one of \['dls-barrier', 'dls-limits', 'dls', 'none'\], got 'oracle'"):
        replace(t, kind="oracle")


def test_collector_resumes_exactly_from_its_state_dict():
    cfg = preset("fast", max_episode_steps=7)
    env_cfg = cfg.env_config()
    a = Collector(3, env_cfg, seed=2, teacher=Teacher.from_config(cfg, env_cfg))
    rng = np.random.default_rng(0)
    for _ in range(10):
        a.step(rng.uniform(-0.15, 0.15, (3, 7)))
    b = Collector(3, env_cfg, seed=99, teacher=Teacher.from_config(cfg, env_cfg))
    b.load_state_dict(a.state_dict())
    np.testing.assert_array_equal(a.obs, b.obs)
    np.testing.assert_array_equal(a.teacher_act, b.teacher_act)
    for _ in range(10):  # crosses episode ends: the reset draws come from the restored generator
        act = rng.uniform(-0.15, 0.15, (3, 7))
        (ta, fa), (tb, fb) = a.step(act), b.step(act)
        assert fa == fb
        for k in ta:
            np.testing.assert_array_equal(ta[k], tb[k])


def test_dls_limits_teacher_is_the_joint_range_aware_dls_with_the_configured_barrier():
    from plant.controllers import LimitsConfig, dls_limits_rates

    env = _near_collision_env(100)
    cfg = preset("fast", teacher="dls-limits", teacher_barrier_gamma=2.0)
    t = Teacher.from_config(cfg, env.config)
    got = t.act(env)
    want = dls_limits_rates(env.kin, env.state.joint_angles, env.target_position, env.target_direction,
                            LimitsConfig(dls=t.dls, barrier=t.barrier))
    np.testing.assert_array_equal(got, want)
    assert t.barrier.gamma == 2.0 and t.limits.barrier == t.barrier
    assert np.abs(got).max() <= JOINT_RATE_LIMIT + 1e-12
    assert np.abs(got - t.barrier.project(env.derived["dls_rates"], env.kin.arm, -JOINT_RATE_LIMIT,
                                          JOINT_RATE_LIMIT)).max() > 1e-3
