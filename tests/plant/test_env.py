"""The gymnasium env: spec tables vs spaces, rewards vs info terms, batching, determinism."""

import re

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import plant.env  # noqa: F401 - registers the env id
from plant.batch import EnvConfig, ManipulatorBatch
from plant.controllers import dls_rates
from plant.env import ENV_ID, SpaceManipulatorEnv, SpaceManipulatorVectorEnv
from plant.observation import OBS_DIM, OBSERVATION_LAYOUT
from plant.params import PAPER_STARTS
from plant.potential import collision_penalty, potential

PAPER_START_TEST_1 = PAPER_STARTS["table3-test1"][:6]  # as the paper lists it: joints 2..7


def test_check_env():
    env = gym.make(ENV_ID)
    check_env(env.unwrapped, skip_render_check=True)
    assert env.unwrapped.dt == 0.03
    assert env.unwrapped.qdot_max == 0.15
    np.testing.assert_allclose(env.unwrapped.joint_upper, np.pi)


def test_docstring_tables_match_spaces():
    doc = SpaceManipulatorEnv.__doc__
    rows = re.findall(r"\|\s*([\d-]+)\s*\|\s*(\w+)\s*\|\s*(\d+)\s*\|\s*([\w/]+)\s*\|", doc)
    assert [(name, int(size), unit) for _, name, size, unit in rows] == list(OBSERVATION_LAYOUT)
    start = 0
    for idx, _, size, _ in rows:
        lo, _, hi = idx.partition("-")
        assert int(lo) == start and int(hi or lo) == start + int(size) - 1
        start += int(size)
    env = SpaceManipulatorEnv()
    assert f"({OBS_DIM},)" in doc and env.observation_space.shape == (OBS_DIM,)
    assert "(7,)" in doc and env.action_space.shape == (7,)
    assert env.observation_space.dtype == np.float32 and env.action_space.dtype == np.float32


def test_reward_is_sum_of_info_terms_and_apf_sum_telescopes():
    env = SpaceManipulatorEnv(max_steps=300, terminate_on_collision=False)
    obs, info = env.reset(seed=1)
    U0 = info["potential"]
    rng = np.random.default_rng(0)
    total_apf = 0.0
    for _ in range(300):
        obs, r, term, trunc, info = env.step(rng.uniform(-0.15, 0.15, 7).astype(np.float32))
        assert r == pytest.approx(info["reward_apf"] + info["reward_collision"], abs=1e-12)
        assert info["reward_collision"] == pytest.approx(float(collision_penalty(info["d_min"])))
        total_apf += info["reward_apf"]
        if term or trunc:
            break
    assert total_apf == pytest.approx(info["potential"] - U0, abs=1e-9)  # Eq. (19)
    assert info["potential"] == pytest.approx(float(potential(info["d_et"], info["a_et"])))


def test_potential_reward_variant():
    env = SpaceManipulatorEnv(reward="potential")
    env.reset(seed=0)
    _, r, _, _, info = env.step(np.zeros(7, np.float32))
    assert info["reward_apf"] == pytest.approx(info["potential"])


def test_action_is_clipped_and_reported():
    env = SpaceManipulatorEnv()
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.full(7, 1.0, np.float32))
    assert info["action_clipped"]
    np.testing.assert_allclose(info["applied_action"], 0.15)
    _, _, _, _, info = env.step(np.zeros(7, np.float32))
    assert not info["action_clipped"]


def test_joint_range_is_kept():
    env = SpaceManipulatorEnv(terminate_on_collision=False, max_steps=100)
    q = np.zeros(7)
    q[6] = np.pi - 0.001  # joint 8 near its limit (it cannot collide)
    env.reset(options={"joint_angles": q})
    _, _, _, _, info = env.step(np.array([0, 0, 0, 0, 0, 0, 0.15], np.float32))
    assert info["joint_limit_active"]
    assert info["joint_angles"][6] <= np.pi + 1e-12


def test_determinism_under_seed():
    def run(seed):
        env = SpaceManipulatorEnv()
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for _ in range(20):
            out.append(env.step(np.full(7, 0.05, np.float32))[0])
        return np.array(out)

    np.testing.assert_array_equal(run(5), run(5))
    assert not np.array_equal(run(5), run(6))


def test_reset_options_six_or_seven_angles_and_bad_input():
    env = SpaceManipulatorEnv()
    _, info = env.reset(options={"joint_angles": PAPER_START_TEST_1})
    np.testing.assert_allclose(info["joint_angles"], PAPER_STARTS["table3-test1"])
    np.testing.assert_allclose(info["base_position"], [0, 0, 1])
    with pytest.raises(ValueError, match="joint_angles"):
        env.reset(options={"joint_angles": [0.1] * 5})
    with pytest.raises(ValueError, match="target_direction"):
        env.reset(options={"target_direction": [0, 0, 0]})
    with pytest.raises(ValueError, match="unknown"):
        env.reset(options={"joint_angels": [0.0] * 7})
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(np.array([np.nan] * 7))


def test_random_starts_respect_distance_and_range():
    b = ManipulatorBatch(300, seed=0)
    b.reset()
    assert np.all(b.derived["d_min"] > 0.2)
    assert np.all(np.abs(b.state.joint_angles) <= np.pi / 2)


def test_vector_env_equals_single_envs():
    n = 4
    starts = ManipulatorBatch(n, seed=3).sample_starts(n)
    vec = SpaceManipulatorVectorEnv(n, EnvConfig(max_steps=50))
    vobs, _ = vec.reset(options={"joint_angles": starts})
    singles = [SpaceManipulatorEnv(max_steps=50) for _ in range(n)]
    sobs = np.array([e.reset(options={"joint_angles": starts[i]})[0] for i, e in enumerate(singles)])
    np.testing.assert_allclose(vobs, sobs, atol=1e-6)
    rng = np.random.default_rng(1)
    for _ in range(40):
        a = rng.uniform(-0.15, 0.15, (n, 7))
        vo, vr, vt, vtr, vi = vec.step(a)
        for i, e in enumerate(singles):
            o, r, t, tr, info = e.step(a[i])
            if not (t or tr):
                np.testing.assert_allclose(vo[i], o, rtol=1e-6, atol=1e-6)
            assert vr[i] == pytest.approx(r, abs=1e-9)
            assert vt[i] == t and vtr[i] == tr
            np.testing.assert_allclose(vi["joint_angles"][i], info["joint_angles"], atol=1e-12)


def test_vector_env_autoreset_same_step():
    vec = SpaceManipulatorVectorEnv(3, EnvConfig(max_steps=5), seed=0)
    vec.reset()
    for _ in range(5):
        obs, r, term, trunc, info = vec.step(np.zeros((3, 7)))
    assert trunc.all() and info["_final_obs"].all()
    assert vec.batch.steps.tolist() == [0, 0, 0]


def test_collision_counter_and_termination():
    # Folding the elbow (joint 5) at full rate brings the forearm links onto the upper arm.
    b = ManipulatorBatch(8, EnvConfig(max_steps=4000), seed=2)
    b.reset()
    collided = np.zeros(8, bool)
    for _ in range(4000):
        a = 0.15 * np.array([0, 0, 0, 1, 0, 0, 0])
        _, _, term, trunc, info = b.step(np.broadcast_to(a, (8, 7)))
        collided |= info["self_collision"]
        if np.any(term | trunc):
            idx = np.flatnonzero(term | trunc)
            b.reset(idx)
        if collided.any():
            break
    assert collided.any()
    assert b.collision_episodes >= 1


def test_target_reachable_with_dls_from_the_paper_start():
    env = SpaceManipulatorEnv()
    env.reset(options={"joint_angles": PAPER_START_TEST_1})
    b = env.batch
    for _ in range(3000):
        a = dls_rates(b.kin, b.target_position, b.target_direction)[0]
        _, _, term, trunc, info = env.step(a.astype(np.float32))
        if term or trunc:
            break
    assert info["is_success"] and not info["self_collision"]
    assert 10.0 < info["steps"] * env.dt < 40.0  # paper: about 23 s


def _dls_episode(config: EnvConfig, steps: int = 4000) -> list[dict]:
    """The DLS command (the observation's ``dls_rates``) from the paper's first test start; the
    ``info`` of every step up to the first termination."""
    b = ManipulatorBatch(1, config)
    b.reset(joint_angles=PAPER_STARTS["table3-test1"])
    infos = []
    for _ in range(steps):
        _, _, term, trunc, info = b.step(b.derived["dls_rates"].copy())
        infos.append({**{k: v[0] for k, v in info.items()}, "terminated": term[0], "truncated": trunc[0]})
        if term[0] or trunc[0]:
            break
    return infos


def test_success_hold_terminates_only_after_the_target_zone_held():
    paper = _dls_episode(EnvConfig())
    assert paper[-1]["terminated"] and paper[-1]["is_success"] and paper[-1]["converged"]
    assert not any(i["is_success"] for i in paper[:-1])  # the paper: the first success ends it
    held = _dls_episode(EnvConfig(success_hold_steps=50))
    first = next(k for k, i in enumerate(held) if i["is_success"])
    assert first == len(paper) - 1  # the same trajectory up to the first success
    assert held[-1]["terminated"] and held[-1]["converged"] and len(held) == first + 51
    assert [i["success_steps"] for i in held[first:]] == list(range(1, 52))
    assert not any(i["converged"] or i["terminated"] for i in held[:-1])
    # The DLS command converges: after the hold it is far inside the zone.
    assert held[-1]["a_et"] < paper[-1]["a_et"] and held[-1]["d_et"] < paper[-1]["d_et"]


def test_success_hold_count_restarts_when_the_zone_is_left():
    b = ManipulatorBatch(1, EnvConfig(success_hold_steps=5))
    b.reset(joint_angles=PAPER_STARTS["table3-test1"])
    b.success_steps[:] = 3
    _, _, term, _, info = b.step(np.zeros((1, 7)))  # the start is far from the target
    assert info["success_steps"][0] == 0 and not info["converged"][0] and not term[0]


@pytest.mark.parametrize("bad", [-1, 1.5, True])
def test_success_hold_steps_is_checked(bad):
    with pytest.raises(ValueError, match="success_hold_steps: expected an integer >= 0"):
        EnvConfig(success_hold_steps=bad)


def contact_at_its_own_tip_pose() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A configuration in contact (``d_min ≤ 0.1 m``, the elbow folded onto the upper arm) and the
    tip's position and pointing there from the base's start pose: a target that the arm meets in
    contact."""
    b = ManipulatorBatch(1, EnvConfig(max_steps=4000, terminate_on_collision=False))
    b.reset(joint_angles=PAPER_STARTS["table3-test1"])
    for _ in range(4000):
        _, _, _, _, info = b.step(0.15 * np.array([[0, 0, 0, 1, 0, 0, 0]]))
        if info["self_collision"][0]:
            break
    assert info["self_collision"][0]
    q = b.state.joint_angles.copy()
    b.reset(joint_angles=q)
    info = b.info()
    return q, info["ee_position"], info["ee_direction"]


def test_a_step_in_contact_is_never_a_success():
    q, tip, pointing = contact_at_its_own_tip_pose()
    b = ManipulatorBatch(1, EnvConfig())
    b.reset(joint_angles=q, target_position=tip, target_direction=pointing)
    assert b.derived["d_et"][0] < 1e-9 and b.derived["d_min"][0] <= 0.1  # at the target, in contact
    _, _, term, _, info = b.step(np.zeros((1, 7)))
    assert info["self_collision"][0] and term[0]
    assert not info["is_success"][0] and not info["converged"][0] and info["success_steps"][0] == 0


def test_a_kept_subset_goes_on_exactly_as_in_the_whole_batch():
    """``ManipulatorBatch.keep``: the rows kept step on bit for bit as they would have in the whole batch
    (state, observation, derived quantities, hold counters), and a bad index is refused by name."""
    whole, part = ManipulatorBatch(6, EnvConfig(), seed=4), ManipulatorBatch(6, EnvConfig(), seed=4)
    whole.reset(), part.reset()
    rates = np.random.default_rng(4).uniform(-0.15, 0.15, (30, 6, 7))
    kept = np.array([4, 1, 2])
    for t in range(30):
        if t == 10:
            part.keep(kept)
        _, r_whole, term_whole, _, info_whole = whole.step(rates[t])
        _, r_part, term_part, _, info_part = part.step(rates[t] if t < 10 else rates[t][kept])
        rows = slice(None) if t < 10 else kept
        for a, b in ((whole.state.joint_angles, part.state.joint_angles), (whole.state.base_position,
                     part.state.base_position), (whole.state.base_quaternion_wxyz, part.state.base_quaternion_wxyz),
                     (whole.obs, part.obs), (r_whole, r_part), (term_whole, term_part),
                     (info_whole["d_min"], info_part["d_min"]), (whole.success_steps, part.success_steps)):
            np.testing.assert_array_equal(a[rows], b)
    assert part.num_envs == 3 and part.kin.ee_position.shape == (3, 3)
    with pytest.raises(ValueError, match="rows: expected indices into the batch of 3 envs"):
        part.keep(np.array([3]))
