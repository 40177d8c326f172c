from __future__ import annotations

import numpy as np
import pytest

from plant.dynamics import PlantState
from plant.params import PAPER_BASE_POSITION, PAPER_STARTS
from runtime import Policy
from tests.runtime.models import mlp_model, save


@pytest.fixture(scope="session")
def policy_path(tmp_path_factory: pytest.TempPathFactory):
    return save(mlp_model(seed=0), tmp_path_factory.mktemp("models") / "policy.onnx")


@pytest.fixture(scope="session")
def policy(policy_path) -> Policy:
    return Policy(policy_path)


@pytest.fixture()
def start_state() -> PlantState:
    q = np.array(PAPER_STARTS["table3-test1"])
    return PlantState(np.array(PAPER_BASE_POSITION, float), np.array([1.0, 0.0, 0.0, 0.0]), q)
