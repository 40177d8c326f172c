"""The service with a goal-conditioned model: any target of its reach domain is served by /v1/act
and the sessions API, a target outside is the usual 422 saying where the domain ends."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from plant.domain import DEFAULT_DOMAIN, sample_targets
from plant.params import PAPER_STARTS
from tests.runtime.test_reach_domain import FAR_POSITION, save_reach_model
from tests.service.conftest import make_client

INSIDE = sample_targets(4, np.random.default_rng(9), DEFAULT_DOMAIN)


SHIPPED = Path(__file__).resolve().parents[2] / "models" / "policy.onnx"


@pytest.fixture(scope="module", params=["small", "shipped"])
def reach_model(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small reach-domain model, and the shipped model (its feature is ``dls-limits``)."""
    if request.param == "shipped":
        return SHIPPED
    return save_reach_model(tmp_path_factory.mktemp("service-reach"))


def test_the_service_serves_targets_inside_and_answers_422_outside(reach_model: Path) -> None:
    state = {"joint_angles": list(PAPER_STARTS["table3-test1"]), "base_position": [0.0, 0.0, 1.0],
             "base_quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}
    with make_client(reach_model) as client:
        assert client.get("/v1/model").json()["target_domain"] == DEFAULT_DOMAIN.to_json()
        for p, d in zip(INSIDE.position, INSIDE.direction, strict=True):
            body = state | {"target_position": p.tolist(), "target_direction": d.tolist()}
            r = client.post("/v1/act", json=body)
            assert r.status_code == 200, r.text
            r = client.post("/v1/sessions", json=body)
            assert r.status_code == 201, r.text
            assert client.post(f"/v1/sessions/{r.json()['id']}/step", json={}).status_code == 200
        far = state | {"target_position": FAR_POSITION, "target_direction": [0.0, 1.0, 0.0]}
        for path in ("/v1/act", "/v1/sessions"):
            r = client.post(path, json=far)
            assert r.status_code == 422, r.text
            detail = r.json()["detail"][0]
            assert detail["loc"] == ["body", "target_position"] and detail["type"] == "target_outside_domain"
            assert "93.8% of the arm's 2.8 m reach" in detail["msg"]
