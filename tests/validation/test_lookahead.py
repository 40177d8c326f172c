"""``dls-lookahead``: ``dls-limits`` with its gains chosen by rollouts on the plant model."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from plant.batch import EnvConfig, ManipulatorBatch
from plant.controllers import (
    CLASSICAL_CONTROLLERS,
    LONG_LOOKAHEAD_STEPS,
    LOOKAHEAD_STEPS,
    LimitsConfig,
    candidate_settings,
)
from plant.dynamics import PlantState
from plant.observation import observation_slices, unpack_observation
from plant.starts import START_SETS
from tests.validation.test_cli import ffsm
from training.evaluate import held_out_starts, run_episodes
from validation.baselines import DlsLimits, DlsLookahead
from validation.pipeline import CONTROLLERS, make_rate_policy

CFG = EnvConfig()
_S = observation_slices()


def _state_of(obs: np.ndarray) -> PlantState:
    return unpack_observation(obs).state


def test_the_candidates_are_the_base_setting_and_eight_variations_of_it() -> None:
    base = LimitsConfig()
    cands = candidate_settings(base)
    assert len(cands) == 9 and cands[0] == base and len(set(cands)) == 9
    assert {c.dls.pointing_gain for c in cands} == {0.3, 0.5, 1.0, 2.0, 3.0}
    assert all(c.dls.qdot_max == base.dls.qdot_max and c.barrier == base.barrier for c in cands)


def test_with_one_candidate_it_is_dls_limits_command_for_command() -> None:
    env = ManipulatorBatch(6, CFG, seed=3)
    obs = env.reset()
    one, plain = DlsLookahead((LimitsConfig(),), replan_steps=5), DlsLimits()
    for _ in range(30):
        a = one(obs)
        np.testing.assert_array_equal(a, plain(obs))
        obs, *_ = env.step(a)


def test_it_chooses_the_candidate_that_succeeds_soonest() -> None:
    """The choice at the start, against each candidate run on its own from the same starts."""
    horizon = 1200
    starts = held_out_starts(4, 11, CFG)
    look = DlsLookahead(candidate_settings(), replan_steps=10_000, horizon_steps=horizon)
    env = ManipulatorBatch(len(starts), CFG)
    look(env.reset(joint_angles=starts))
    steps = np.array([[r["steps"] if r["success"] else np.inf for r in
                       run_episodes(DlsLimits(c), starts, CFG, horizon).records] for c in look.candidates]).T
    assert np.isfinite(steps.min(axis=1)).all(), "every start has a candidate that succeeds within the horizon"
    chosen = steps[np.arange(len(starts)), look.choice]
    np.testing.assert_array_equal(chosen, steps.min(axis=1))
    assert np.all(look.choice == np.argmin(steps, axis=1))  # ties go to the earlier candidate


def test_it_replans_every_replan_steps_calls_and_when_the_batch_changes(monkeypatch: pytest.MonkeyPatch) -> None:
    look = DlsLookahead(candidate_settings(), replan_steps=4, horizon_steps=3)
    rows_rolled_out: list[int] = []
    scores = look.scores

    def counting(state, tp, td, first_success=False):  # type: ignore[no-untyped-def]
        rows_rolled_out.append(state.joint_angles.shape[0])
        return scores(state, tp, td, first_success)

    monkeypatch.setattr(look, "scores", counting)
    env = ManipulatorBatch(5, CFG, seed=1)
    obs = env.reset()
    for _ in range(9):
        obs, *_ = env.step(look(obs))
    assert rows_rolled_out == [5, 5, 5]  # calls 1, 5 and 9
    look(obs[:3])  # another number of rows, none named: a new batch, every row replanned
    assert rows_rolled_out == [5, 5, 5, 3]


def test_named_runs_keep_their_choice_when_others_drop_out(monkeypatch: pytest.MonkeyPatch) -> None:
    look = DlsLookahead(candidate_settings(), replan_steps=4, horizon_steps=2)
    rolled: list[int] = []
    monkeypatch.setattr(look, "scores", lambda st, tp, td, first_success=False: (rolled.append(len(tp)),
                                                            np.tile(np.arange(9.0)[::-1], (len(tp), 1)))[1])
    env = ManipulatorBatch(5, CFG, seed=2)
    obs = env.reset()
    look.follow(np.arange(5))
    look(obs)
    assert rolled == [5] and np.all(look.choice == 8)  # the last candidate scored lowest
    look.choice[:] = [8, 7, 6, 5, 4]
    keep = np.array([1, 3])
    look.follow(keep)
    a = look(obs[keep])  # runs 0, 2 and 4 are done: no replan, runs 1 and 3 keep 7 and 5
    assert rolled == [5]
    np.testing.assert_array_equal(a, look._rates(_state_of(obs[keep]), obs[keep][:, _S["target_position"]],
                                                 obs[keep][:, _S["target_direction"]], np.array([7, 5])))
    look.follow(np.array([0, 1]))
    with pytest.raises(ValueError, match="follow: 2 runs named for 3 observation rows"):
        look(obs[:3])


def test_runs_at_the_target_are_not_rolled_out(monkeypatch: pytest.MonkeyPatch) -> None:
    look = DlsLookahead(candidate_settings(), horizon_steps=2)
    seen: list[int] = []
    monkeypatch.setattr(look, "scores", lambda s, tp, td, first_success=False: (seen.append(len(tp)), np.zeros((len(tp), 9)))[1])
    env = ManipulatorBatch(3, CFG)
    obs = env.reset()
    at_target = obs.copy()
    sl = _S
    at_target[0, sl["ee_position"]] = at_target[0, sl["target_position"]]
    at_target[0, sl["ee_direction"]] = at_target[0, sl["target_direction"]]
    at_target[0, sl["target_minus_ee"]] = 0.0  # the blocks an observation at its target carries
    at_target[0, sl["d_et"]] = at_target[0, sl["a_et"]] = 0.0
    look(at_target)
    assert seen == [2]


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"candidates": ()}, "at least one LimitsConfig"),
    ({"replan_steps": 0}, "expected >= 1"),
    ({"horizon_steps": 0}, "expected >= 1"),
])
def test_bad_settings_are_refused(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        DlsLookahead(**kwargs)


def test_the_long_look_ahead_is_the_same_controller_with_a_longer_horizon() -> None:
    short, long = make_rate_policy("dls-lookahead"), make_rate_policy("dls-lookahead-long")
    assert isinstance(short, DlsLookahead) and isinstance(long, DlsLookahead)
    assert (short.horizon_steps, long.horizon_steps) == (LOOKAHEAD_STEPS, LONG_LOOKAHEAD_STEPS) == (600, 1500)
    assert short.candidates == long.candidates and short.replan_steps == long.replan_steps
    assert long.env_config.max_steps > LONG_LOOKAHEAD_STEPS  # its rollouts are not cut short by the plant
    assert (short.name, long.name) == ("dls-lookahead", "dls-lookahead-long")  # what reports call them
    assert DlsLookahead(horizon_steps=900).name == "dls-lookahead-900"


def test_evaluate_and_validate_take_the_one_list_of_classical_controllers() -> None:
    # ffsm evaluate --controller and ffsm validate --controller name the same classical controllers, and
    # each name builds the controller of that name
    assert [c for c in CONTROLLERS if c in CLASSICAL_CONTROLLERS] == list(CLASSICAL_CONTROLLERS)
    for name in CLASSICAL_CONTROLLERS:
        assert make_rate_policy(name).name == name


def test_ffsm_validate_and_evaluate_run_it(tmp_path: Path) -> None:
    assert "near-collision" in START_SETS
    out = tmp_path / "rt.json"
    res = ffsm("validate", "--scenario", "random", "--controller", "dls-lookahead", "--controller", "dls-limits",
               "--runs", "2", "--max-steps", "40", "--min-success-rate", "0", "--json", str(out))
    assert res.returncode == 0, res.stderr
    ctrls = [s["controller"] for s in json.loads(out.read_text())["scenarios"]]
    assert ctrls == ["dls-lookahead", "dls-limits"]
    res = ffsm("evaluate", "--controller", "dls-lookahead", "--episodes", "2", "--max-steps", "20")
    assert res.returncode == 0 and "the classical controller dls-lookahead" in res.stdout, res.stderr
