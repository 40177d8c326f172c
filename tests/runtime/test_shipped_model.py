"""The shipped model, ``models/policy.onnx``: goal-conditioned on the reach domain, a residual on ``dls-limits``.

It declares the reach domain and the teacher's command as its ``dls_rates`` feature, its output
stays within its residual bound of that command (the graph's contract, checked on the env's own
observations), and the runtime takes any target of the domain from it and refuses the rest."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from plant.batch import EnvConfig, ManipulatorBatch
from plant.domain import DEFAULT_DOMAIN, sample_targets
from plant.dynamics import PlantState
from plant.params import PAPER_STARTS
from runtime import Controller, Policy, TargetOutsideDomain
from runtime.policy import ReachTarget
from tests.runtime.models import deviation_from_teacher

ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "models" / "policy.onnx"
CARD = ROOT / "models" / "policy.md"


@pytest.fixture(scope="module")
def policy() -> Policy:
    return Policy(MODEL)


def test_it_declares_the_reach_domain_and_the_teacher_s_feature(policy: Policy) -> None:
    assert isinstance(policy.target_domain, ReachTarget) and policy.target_domain.domain == DEFAULT_DOMAIN
    cfg = policy.training_config
    assert cfg["targets"] == "domain" and cfg["residual"] and cfg["dls_feature"] == "dls-limits"
    env = ManipulatorBatch(1, EnvConfig(target_sampling="domain", dls_feature="dls-limits"))
    assert policy.observation_params == env.observation_params  # the env it was trained on builds its observation
    sha = hashlib.sha256(MODEL.read_bytes()).hexdigest()
    assert sha in CARD.read_text(), "the card names the file it describes"


def test_its_command_stays_within_the_residual_bound_of_the_teacher_s(policy: Policy) -> None:
    cfg = policy.training_config
    bound = cfg["residual_scale"] * policy.action_limit
    deviation, _ = deviation_from_teacher(policy, EnvConfig(target_sampling="domain", dls_feature="dls-limits",
                                                            start_set="mixed"))
    assert deviation <= bound + 1e-6
    assert deviation > 0  # a learned correction, not the teacher itself


def test_the_controller_takes_any_target_of_the_domain_and_refuses_others(policy: Policy) -> None:
    ctl = Controller(policy)
    inside = sample_targets(8, np.random.default_rng(11), DEFAULT_DOMAIN)
    state = PlantState.at_rest(np.tile(PAPER_STARTS["table3-test1"], (8, 1)), (0.0, 0.0, 1.0))
    res = ctl.act(state, target_position=inside.position, target_direction=inside.direction)
    rates = np.asarray(res.joint_rates)
    assert rates.shape == (8, 7) and np.all(np.isfinite(rates)) and np.all(np.abs(rates) <= policy.action_limit + 1e-9)
    with pytest.raises(TargetOutsideDomain, match="outside the model's domain"):
        ctl.act(PlantState(state.base_position[:1], state.base_quaternion_wxyz[:1], state.joint_angles[:1]),
                target_position=[0.0, 4.5, 1.0], target_direction=[0.0, 1.0, 0.0])
