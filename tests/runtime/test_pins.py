"""The operator's pins (``runtime.config.OperatorPins``): a model file must fit the plant's limits."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from plant import model_format as mf
from plant.dynamics import PlantState
from plant.params import JOINT_RATE_LIMIT, PAPER_TARGET_DIRECTION, PAPER_TARGET_POSITION
from runtime import Controller, Policy, TargetDomain
from runtime.config import OperatorPins, RuntimeConfig, domain_outside
from tests.runtime.models import constant_model, default_metadata, mlp_model, save

STATE = PlantState(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0, 0.0]),
                   np.array([0.3, -0.3, 0.3, 0.9, 0.3, -0.3, 0.0]))
PAPER = json.dumps(mf.single_target_domain(PAPER_TARGET_POSITION, PAPER_TARGET_DIRECTION))


def _policy(tmp_path: Path, name: str, model=None, **metadata: str) -> Policy:
    return Policy(save(model or mlp_model(metadata=default_metadata(**metadata)), tmp_path / f"{name}.onnx"))


def test_a_model_scaled_past_the_plant_limit_is_a_mismatch_and_the_box_stays_the_plants(tmp_path: Path) -> None:
    """The issue's ×10 model: it declares 1.5 rad/s and proposes 1.4975."""
    scaled = _policy(tmp_path, "scaled", constant_model([1.4975] * 7, default_metadata(**{mf.KEY_ACTION_LIMIT: "1.5"})))
    pins = OperatorPins()
    (clause,) = pins.mismatches(scaled)
    assert clause.startswith("joint_rate_limit: ") and "1.5 rad/s exceeds" in clause and "0.15 rad/s" in clause
    assert np.max(np.abs(Controller(scaled).act(STATE).joint_rates)) > 1.0  # the model file alone: 10× the plant
    pinned = Controller(scaled, pins.runtime_config(scaled))
    assert pinned.safety.rate_limit == JOINT_RATE_LIMIT
    assert np.max(np.abs(pinned.act(STATE).joint_rates)) <= JOINT_RATE_LIMIT + 1e-12


def test_the_rate_box_is_the_smallest_limit(tmp_path: Path) -> None:
    slow = _policy(tmp_path, "slow", **{mf.KEY_ACTION_LIMIT: "0.1"})
    pins = OperatorPins()
    assert pins.mismatches(slow) == []
    assert pins.runtime_config(slow).rate_limit == 0.1
    assert pins.runtime_config(slow, RuntimeConfig(rate_limit=0.05)).rate_limit == 0.05
    assert OperatorPins(joint_rate_limit=0.08).runtime_config(slow).rate_limit == 0.08


def test_another_control_period_is_a_mismatch_and_the_controller_refuses_it(tmp_path: Path) -> None:
    coarse = _policy(tmp_path, "coarse", **{mf.KEY_DT: "0.05"})
    pins = OperatorPins()
    assert pins.mismatches(coarse) == ["control_dt: the model's dt is 0.05 s, the plant runs at 0.03 s"]
    with pytest.raises(ValueError, match=r"its dt is 0.05 s, the system runs at control_dt = 0.03 s"):
        Controller(coarse, pins.runtime_config(coarse))


def test_a_model_of_another_sha256_is_a_mismatch(tmp_path: Path) -> None:
    good = _policy(tmp_path, "good")
    model = mlp_model(metadata=default_metadata())
    weights = model.graph.initializer[2]  # W2: one weight byte changed
    raw = bytearray(weights.raw_data)
    raw[0] ^= 0x01
    weights.raw_data = bytes(raw)
    corrupt = _policy(tmp_path, "corrupt", model)
    pins = OperatorPins(model_sha256=good.model_id.upper())
    assert pins.mismatches(good) == []
    (clause,) = pins.mismatches(corrupt)
    assert clause == f"model_sha256: the model's sha256 is {corrupt.model_id}, the operator expects {good.model_id}"


def test_a_model_for_any_target_does_not_fit_a_pinned_domain(tmp_path: Path) -> None:
    anywhere = _policy(tmp_path, "any", **{mf.KEY_TARGET_DOMAIN: '{"kind": "any"}'})
    (clause,) = OperatorPins(target_domain=PAPER).mismatches(anywhere)
    assert clause.startswith("target_domain: ") and "it allows any target position" in clause
    assert OperatorPins(target_domain=PAPER).mismatches(_policy(tmp_path, "paper")) == []
    assert OperatorPins().mismatches(anywhere) == []  # unset: the model's own domain is the limit


def _box(low: list[float], high: list[float], direction: list[float], max_angle: float) -> TargetDomain:
    return TargetDomain.from_json({"kind": "box", "position_low": low, "position_high": high,
                                   "direction": direction, "max_angle": max_angle})


def test_domain_containment() -> None:
    paper = TargetDomain.from_json(PAPER)
    around = _box([0.4, 1.5, 0.9], [0.6, 1.7, 1.1], [0, 1, 0], 0.1)
    assert domain_outside(paper, around) == ""
    assert domain_outside(paper, TargetDomain.from_json({"kind": "any"})) == ""
    assert domain_outside(paper, paper) == ""
    assert "outside the allowed box" in domain_outside(_box([0.4, 1.5, 0.9], [0.7, 1.7, 1.1], [0, 1, 0], 0.1), around)
    assert "target directions reach" in domain_outside(_box([0.4, 1.5, 0.9], [0.6, 1.7, 1.1], [0, 1, 0], 0.2), around)
    assert "target directions reach" in domain_outside(_box([0.4, 1.5, 0.9], [0.6, 1.7, 1.1], [1, 1, 0], 0.0), around)
    assert "m from the allowed position" in domain_outside(around, paper)  # a box never fits one point
    assert domain_outside(TargetDomain.from_json({"kind": "any"}), paper).startswith("it allows any target position")
    wide = TargetDomain.from_json({"kind": "single", "position": [0.5, 1.6, 1.0], "direction": [0, 1, 0],
                                   "position_tolerance": 0.2, "angle_tolerance": math.pi})
    assert domain_outside(around, wide) == ""  # the box's farthest corner is 0.173 m from the point


def test_bad_pins_are_refused_with_their_name() -> None:
    with pytest.raises(ValueError, match=r"model_sha256 = 'abc' \(must be 64 hex digits\)"):
        OperatorPins(model_sha256="abc")
    with pytest.raises(ValueError, match=r"joint_rate_limit = -1.0 \(must be finite and > 0\)"):
        OperatorPins(joint_rate_limit=-1.0)
    with pytest.raises(ValueError, match=r"target domain: kind must be one of"):
        OperatorPins(target_domain='{"kind": "everywhere"}')
