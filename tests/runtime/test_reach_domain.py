"""A goal-conditioned model's ``reach`` target domain: parsed from the file, any target inside it
accepted by the runtime, the rest refused with where the domain ends."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from plant import model_format as mf
from plant.batch import EnvConfig
from plant.domain import DEFAULT_DOMAIN, ReachDomain, sample_targets
from plant.dynamics import PlantState
from plant.params import PAPER_STARTS, PAPER_TARGET_DIRECTION, PAPER_TARGET_POSITION
from runtime import Controller, Policy, TargetDomain, TargetOutsideDomain
from runtime.policy import ReachTarget
from tests.runtime.models import default_metadata, mlp_model, save

INSIDE = sample_targets(16, np.random.default_rng(4), DEFAULT_DOMAIN)
FAR_POSITION = [0.0, 4.5, 1.0]  # the wrist point 3.4 m from the shoulder: 0.7742 m beyond the 2.626 m of the domain
EDGE = "lies within 2.626 m \\(93.8% of the arm's 2.8 m reach\\) of the shoulder"


def save_reach_model(folder: Path) -> Path:
    """A small ONNX policy whose target domain is :data:`plant.domain.DEFAULT_DOMAIN`."""
    meta = default_metadata(**{mf.KEY_TARGET_DOMAIN: mf.target_domain_json(DEFAULT_DOMAIN, PAPER_TARGET_POSITION,
                                                                            PAPER_TARGET_DIRECTION)})
    return save(mlp_model(seed=1, metadata=meta), folder / "policy.onnx")


@pytest.fixture(scope="module")
def reach_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_reach_model(tmp_path_factory.mktemp("reach"))


def _state(n: int = 1) -> PlantState:
    q = np.tile(PAPER_STARTS["table3-test1"], (n, 1))
    return PlantState.at_rest(q, (0.0, 0.0, 1.0))


def test_the_reach_kind_parses_round_trips_and_holds_the_paper_target() -> None:
    dom = TargetDomain.from_json(json.dumps(DEFAULT_DOMAIN.to_json()))
    assert isinstance(dom, ReachTarget) and dom.kind == "reach" and dom.domain == DEFAULT_DOMAIN
    assert TargetDomain.from_json(dom.to_json()) == dom
    assert dom.contains(PAPER_TARGET_POSITION, PAPER_TARGET_DIRECTION)[0]
    np.testing.assert_allclose(dom.default_target[0], PAPER_TARGET_POSITION)
    assert dom.contains(INSIDE.position, INSIDE.direction).all()
    with pytest.raises(ValueError, match="kind 'reach' expects the keys"):
        TargetDomain.from_json({"kind": "reach"})
    with pytest.raises(ValueError, match="kind must be one of \\['any', 'box', 'reach', 'single'\\]"):
        TargetDomain.from_json({"kind": "shell"})


def test_the_exporter_writes_the_domain_it_trained_on() -> None:
    assert json.loads(mf.target_domain_json(None, PAPER_TARGET_POSITION, PAPER_TARGET_DIRECTION))["kind"] == "single"
    cfg = EnvConfig(target_sampling="domain", target_max_share=0.8)
    written = json.loads(mf.target_domain_json(cfg.target_domain, cfg.target_position, cfg.target_direction))
    assert ReachDomain.from_json(written) == ReachDomain(max_share=0.8)


def test_the_controller_accepts_any_target_inside_and_refuses_one_outside(reach_model: Path) -> None:
    policy = Policy(reach_model)
    assert isinstance(policy.target_domain, ReachTarget) and policy.describe()["target_domain"]["kind"] == "reach"
    ctl = Controller(policy)
    res = ctl.act(_state(16), target_position=INSIDE.position, target_direction=INSIDE.direction)
    assert np.asarray(res.joint_rates).shape == (16, 7) and np.all(np.isfinite(res.joint_rates))
    session = ctl.session(_state(16), INSIDE.position, INSIDE.direction)
    assert np.asarray(session.step(joint_angles=_state(16).joint_angles).joint_rates).shape == (16, 7)
    with pytest.raises(TargetOutsideDomain, match=f"target_position \\(with its target_direction\\) is 0.7742 m "
                                                  f"outside the model's domain: .*{EDGE}"):
        ctl.act(_state(), target_position=FAR_POSITION, target_direction=[0.0, 1.0, 0.0])
    with pytest.raises(TargetOutsideDomain, match="run 1: target_position .*outside the base cube"):
        ctl.session(_state(2), [PAPER_TARGET_POSITION, [0.0, 0.3, 1.0]], [PAPER_TARGET_DIRECTION] * 2)
    # the same point is inside with another direction: the wrist point is what counts
    ctl.act(_state(), target_position=[0.0, 3.2, 1.0], target_direction=[0.0, 1.0, 0.0])
