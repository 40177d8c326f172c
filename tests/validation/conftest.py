from __future__ import annotations

from pathlib import Path

import pytest

SHIPPED_POLICY = Path(__file__).resolve().parents[2] / "models" / "policy.onnx"


@pytest.fixture(scope="session")
def shipped_policy() -> Path:
    """models/policy.onnx, part of the repository."""
    return SHIPPED_POLICY


@pytest.fixture(scope="session")
def toy_policy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small random ONNX policy that satisfies the model contract (it does not reach the target)."""
    from tests.runtime.models import mlp_model, save

    return save(mlp_model(seed=1), tmp_path_factory.mktemp("validation_models") / "toy.onnx")
