"""The model shipped beside the goal-conditioned one, ``models/policy_paper_target.onnx``: the paper's
target only, a residual on ``dls-limits`` trained with the advantage-weighted regression, exported
with wider fades of its correction (at the target and at the barrier) than it trained with.

It declares the one target and the teacher's command as its ``dls_rates`` feature, its metadata
records both fades and the training config that rebuilds its graph, its output stays within its
residual bound of the teacher's command and is that command at the barrier, the runtime refuses any
other target, and it flies the paper's four scenarios behind the runtime."""

from __future__ import annotations

import hashlib
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from plant.batch import EnvConfig, ManipulatorBatch
from plant.dynamics import PlantState
from plant.model_format import KEY_EXPORT_OVERRIDES
from plant.observation import observation_slices
from plant.params import PAPER_STARTS, PAPER_TARGET_DIRECTION, PAPER_TARGET_POSITION
from runtime import Controller, Policy, TargetOutsideDomain
from runtime.policy import SingleTarget
from tests.runtime.models import deviation_from_teacher

ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "models" / "policy_paper_target.onnx"
CARD = ROOT / "models" / "policy.md"
S = observation_slices()


@pytest.fixture(scope="module")
def policy() -> Policy:
    return Policy(MODEL)


def test_it_declares_the_paper_s_target_and_the_teacher_s_feature(policy: Policy) -> None:
    domain = policy.target_domain
    assert isinstance(domain, SingleTarget)
    assert domain.position == PAPER_TARGET_POSITION and domain.direction == PAPER_TARGET_DIRECTION
    cfg = policy.training_config
    assert cfg["targets"] == "paper" and cfg["residual"] and cfg["dls_feature"] == "dls-limits"
    assert cfg["actor_q_weight"] == 0 and cfg["actor_awr_weight"] > 0  # the regression in place of -Q
    env = ManipulatorBatch(1, EnvConfig(dls_feature="dls-limits"))
    assert policy.observation_params == env.observation_params
    sha = hashlib.sha256(MODEL.read_bytes()).hexdigest()
    assert sha in CARD.read_text(), "the card names the file it describes"


def test_its_metadata_records_the_fades_it_was_exported_with(policy: Policy) -> None:
    overrides = json.loads(policy.metadata[KEY_EXPORT_OVERRIDES])
    assert overrides == {"residual_fade_distance": [0.05, 0.05],
                         "residual_fade_angle": [pytest.approx(math.radians(1.0)), pytest.approx(math.radians(2.0))],
                         "residual_barrier_fade": [0.0, 0.02]}
    cfg = policy.training_config  # the exported values: the config rebuilds the graph
    assert cfg["residual_fade_angle"] == pytest.approx(math.radians(2.0)) and cfg["residual_barrier_fade"] == 0.02


def test_its_command_is_within_the_residual_bound_and_the_teacher_s_at_the_barrier(policy: Policy) -> None:
    cfg = policy.training_config
    bound = cfg["residual_scale"] * policy.action_limit
    deviation, obs = deviation_from_teacher(policy, EnvConfig(dls_feature="dls-limits", start_set="mixed"))
    assert 0 < deviation <= bound + 1e-6  # a learned correction, within its bound
    at_barrier = obs.copy()
    at_barrier[:, S["d_min"]] = cfg["teacher_d_safe"] + cfg["teacher_d_margin"]
    teacher = np.clip(at_barrier[:, S["dls_rates"]], -policy.action_limit, policy.action_limit)
    np.testing.assert_allclose(policy.infer(at_barrier), teacher, atol=1e-6, rtol=0)


def test_the_controller_refuses_another_target(policy: Policy) -> None:
    ctl = Controller(policy)
    state = PlantState.at_rest(np.asarray(PAPER_STARTS["table3-test1"])[None, :], (0.0, 0.0, 1.0))
    rates = np.asarray(ctl.act(state).joint_rates)
    assert rates.shape == (1, 7) and np.all(np.abs(rates) <= policy.action_limit + 1e-9)
    with pytest.raises(TargetOutsideDomain, match=r"0\.1414 m from the one target position \[0\.5, 1\.6, 1\.0\]"):
        ctl.act(state, target_position=[0.6, 1.5, 1.0], target_direction=[0.0, 1.0, 0.0])


def test_it_flies_the_paper_s_four_scenarios_behind_the_runtime(tmp_path: Path) -> None:
    out = tmp_path / "paper.json"
    r = subprocess.run([sys.executable, "-m", "ffsm", "validate", "--scenario", "paper", "--controller", "policy",
                        "--model", str(MODEL), "--json", str(out)], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    report = json.loads(out.read_text())
    assert report["passed"] is True
    (paper,) = report["scenarios"]  # Table 3's two starts, Fig. 13's and Section 4.4's
    assert paper["scenario"] == "paper" and paper["runs"] == paper["successes"] == 4 and paper["collisions"] == 0
