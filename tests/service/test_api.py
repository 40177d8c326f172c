"""The HTTP API: commands, sessions, metadata, metrics, and what bad input gets."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest

from plant.dynamics import PlantState, kinematics
from plant.observation import build_observation
from plant.params import PAPER_TARGET_DIRECTION, PAPER_TARGET_POSITION
from runtime import Policy, PolicyLoadError
from tests.service.conftest import TOKEN, make_client

STATE = {"joint_angles": [0.3, -0.2, 0.1, 0.5, 0.4, -0.3, 0.0], "base_position": [0.0, 0.0, 1.0],
         "base_quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}


def _raw(body: bytes | str, client, path: str = "/v1/act"):
    return client.post(path, content=body, headers={"content-type": "application/json"})


def test_act_returns_the_raw_policy_command_when_nothing_intervenes(client, model_path) -> None:
    r = client.post("/v1/act", json=STATE | {"joint_rates": [0.01] * 7})
    assert r.status_code == 200, r.text
    out = r.json()
    state = PlantState(np.array(STATE["base_position"]), np.array(STATE["base_quaternion_wxyz"]),
                       np.array(STATE["joint_angles"]))
    obs, der = build_observation(state, kinematics(state), np.full(7, 0.01), PAPER_TARGET_POSITION,
                                 PAPER_TARGET_DIRECTION)
    policy = Policy(model_path)
    np.testing.assert_allclose(out["joint_rates"], policy.infer(obs), rtol=0, atol=1e-12)
    assert out["safety"]["active"] == [] and out["safety"]["d_min"] > 0.1
    assert out["d_et"] == pytest.approx(float(der["d_et"]))
    assert out["model_id"] == policy.model_id and out["model_version"] == "test-0.1"
    assert out["done"] is False


def test_act_accepts_integers_and_optional_fields(client) -> None:
    body = {"joint_angles": [0, 0, 0, 1, 0, 0, 0], "base_position": [0, 0, 1], "base_quaternion_wxyz": [1, 0, 0, 0],
            "base_linear_velocity": [0, 0, 0], "base_angular_velocity": [0, 0, 0],
            "target_position": list(PAPER_TARGET_POSITION), "target_direction": [0, 3, 0]}
    assert client.post("/v1/act", json=body).status_code == 200


# -- bad input: always 422 naming the field, never 500, never an echo -------------------------------------

@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e400", "-1e400"])
def test_non_finite_numbers_are_422(client, literal: str) -> None:
    body = json.dumps(STATE).replace("0.4", literal, 1)
    r = _raw(body, client)
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert detail[0]["loc"] == ["body", "joint_angles", 4] and detail[0]["type"] == "finite_number"
    assert "Traceback" not in r.text and literal not in r.text


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "1e400"])
def test_non_finite_in_optional_and_session_fields_are_422(client, literal: str) -> None:
    body = json.dumps(STATE | {"target_direction": [0.0, 1.0, 0.0]}).replace("[0.0, 1.0, 0.0]", f"[0, {literal}, 0]")
    assert _raw(body, client).json()["detail"][0]["loc"] == ["body", "target_direction", 1]
    sid = client.post("/v1/sessions", json=STATE).json()["id"]
    r = _raw(f'{{"joint_angles": [0, 0, 0, {literal}, 0, 0, 0]}}', client, f"/v1/sessions/{sid}/step")
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "joint_angles", 3]


@pytest.mark.parametrize(("change", "loc", "kind"), [
    ({"joint_angles": [0.0] * 6}, ["body", "joint_angles"], "too_short"),
    ({"joint_angles": [0.0] * 8}, ["body", "joint_angles"], "too_long"),
    ({"base_position": [0.0, 0.0]}, ["body", "base_position"], "too_short"),
    ({"base_quaternion_wxyz": [1.0, 0.0, 0.0]}, ["body", "base_quaternion_wxyz"], "too_short"),
    ({"joint_rates": [0.0] * 9}, ["body", "joint_rates"], "too_long"),
    ({"joint_angles": ["0.1"] + [0.0] * 6}, ["body", "joint_angles", 0], "float_type"),
    ({"joint_angles": [True] + [0.0] * 6}, ["body", "joint_angles", 0], "float_type"),
    ({"joint_angles": [None] + [0.0] * 6}, ["body", "joint_angles", 0], "float_type"),
    ({"joint_angles": "0.1"}, ["body", "joint_angles"], "list_type"),
    ({"joint_angles": {"a": 1}}, ["body", "joint_angles"], "list_type"),
    ({"base_position": [0.0, 0.0, 2e4]}, ["body", "base_position", 2], "less_than_equal"),
    ({"joint_angles": [7.0] + [0.0] * 6}, ["body", "joint_angles", 0], "less_than_equal"),
    ({"base_quaternion_wxyz": [0.9, 0.0, 0.0, 0.0]}, ["body", "base_quaternion_wxyz"], "value_error"),
    ({"target_direction": [0.0, 0.0, 0.0]}, ["body", "target_direction"], "value_error"),
    ({"target_position": [1.0, 1.0, 1.0]}, ["body", "target_position"], "target_outside_domain"),
    ({"target_direction": [1.0, 0.0, 0.0]}, ["body", "target_direction"], "target_outside_domain"),
    ({"unknown": 1}, ["body", "unknown"], "extra_forbidden"),
])
def test_bad_fields_are_422_naming_the_field(client, change: dict, loc: list, kind: str) -> None:
    r = client.post("/v1/act", json=STATE | change)
    assert r.status_code == 422, r.text
    item = r.json()["detail"][0]
    assert item["loc"] == loc and item["type"] == kind, item
    # the same for a session's initial state
    r = client.post("/v1/sessions", json=STATE | change)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == loc


@pytest.mark.parametrize("missing", ["joint_angles", "base_position", "base_quaternion_wxyz"])
def test_missing_fields_are_422(client, missing: str) -> None:
    body = {k: v for k, v in STATE.items() if k != missing}
    r = client.post("/v1/act", json=body)
    assert r.status_code == 422 and r.json()["detail"] == [{"loc": ["body", missing], "msg": "Field required",
                                                           "type": "missing"}]


@pytest.mark.parametrize("body", ["", "{", "[]", '"state"', "null", "1", "{\"joint_angles\": [0,0,0,0,0,0,0],}"])
def test_malformed_json_is_422(client, body: str) -> None:
    r = _raw(body, client)
    assert r.status_code == 422, (body, r.status_code, r.text)
    assert r.json()["detail"][0]["loc"][0] == "body"


@pytest.mark.parametrize("body", [b"\xff\xfe\x00", b'{"joint_angles": "\xe9"}'])
def test_undecodable_bodies_are_422(client, body: bytes) -> None:
    for path in ("/v1/act", "/v1/sessions", "/v1/sessions/x/step"):
        r = client.post(path, content=body, headers={"content-type": "application/json"})
        assert r.status_code == 422, (path, r.status_code, r.text)
        assert r.json()["detail"][0]["loc"] == ["body"]


@pytest.mark.parametrize("megabytes", [5, 50])
def test_large_bodies_are_413(client, megabytes: int) -> None:
    pad = " " * (megabytes * 1024 * 1024)
    r = _raw(json.dumps(STATE)[:-1] + pad + "}", client)
    assert r.status_code == 413, r.status_code
    assert "Traceback" not in r.text


def test_large_body_without_content_length_is_413(client) -> None:
    def chunks():
        yield json.dumps(STATE)[:-1].encode()
        for _ in range(100):
            yield b" " * 65536
        yield b"}"

    r = client.post("/v1/act", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413


def test_body_just_under_the_limit_is_served(client) -> None:
    body = json.dumps(STATE)
    body = body[:-1] + " " * (60 * 1024 - len(body)) + "}"
    assert _raw(body, client).status_code == 200


# -- tokens ---------------------------------------------------------------------------------------

@pytest.mark.parametrize(("method", "path"), [("post", "/v1/act"), ("get", "/v1/model"), ("get", "/metrics"),
                                              ("post", "/v1/sessions"), ("post", "/v1/sessions/x/step"),
                                              ("delete", "/v1/sessions/x")])
def test_token_required_on_every_route_but_health(token_client, method: str, path: str) -> None:
    kwargs = {"json": STATE} if method == "post" else {}
    for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": f"Basic {TOKEN}"},
                    {"Authorization": TOKEN}, {"Authorization": f"Bearer {TOKEN}x"}, {"Authorization": "Bearer "}):
        r = getattr(token_client, method)(path, headers=headers, **kwargs)
        assert r.status_code == 401, (path, headers, r.status_code)
        assert r.headers.get("www-authenticate") == "Bearer"
    r = getattr(token_client, method)(path, headers={"Authorization": f"Bearer {TOKEN}"}, **kwargs)
    assert r.status_code in (200, 201, 404), r.text


def test_health_and_readiness_need_no_token(token_client) -> None:
    assert token_client.get("/healthz").json() == {"status": "ok"}
    r = token_client.get("/readyz")
    assert r.status_code == 200 and r.json()["status"] == "ready"


def test_auth_is_checked_before_the_body(token_client) -> None:
    r = _raw('{"joint_angles": [NaN]}', token_client)
    assert r.status_code in (401, 422)  # never 500
    r = token_client.post("/v1/act", json=STATE | {"x": 1})
    assert r.status_code in (401, 422)


# -- sessions ---------------------------------------------------------------------------------------

def test_session_lifecycle_with_lost_measurements(client) -> None:
    r = client.post("/v1/sessions", json=STATE)
    assert r.status_code == 201
    sid = r.json()["id"]
    first = client.post(f"/v1/sessions/{sid}/step", json={})
    assert first.status_code == 200, first.text
    assert first.json()["step"] == 1 and first.json()["session_id"] == sid
    assert first.json()["estimate"]["missing_joints"] == list(range(7))
    stateless = client.post("/v1/act", json=STATE).json()
    assert first.json()["joint_rates"] == pytest.approx(stateless["joint_rates"], abs=1e-9)
    second = client.post(f"/v1/sessions/{sid}/step", json={"joint_angles": STATE["joint_angles"]}).json()
    assert second["step"] == 2 and second["estimate"]["missing_joints"] == []
    outlier = client.post(f"/v1/sessions/{sid}/step",
                          json={"joint_angles": [0.3, -0.2, 0.1, 1.5, 0.4, -0.3, 0.0]}).json()
    assert outlier["estimate"]["rejected_joints"] == [3]
    assert client.delete(f"/v1/sessions/{sid}").status_code == 204
    assert client.post(f"/v1/sessions/{sid}/step", json={}).status_code == 404
    assert client.delete(f"/v1/sessions/{sid}").status_code == 404


def test_the_initial_states_base_velocities_serve_the_first_step(client) -> None:
    moving = STATE | {"base_angular_velocity": [0.0, 0.0, 0.05], "base_linear_velocity": [0.01, 0.0, 0.0]}
    sid = client.post("/v1/sessions", json=moving).json()["id"]
    first = client.post(f"/v1/sessions/{sid}/step", json={"base_linear_velocity": [0.0, 0.02, 0.0]}).json()
    expected = client.post("/v1/act", json=moving | {"base_linear_velocity": [0.0, 0.02, 0.0]}).json()
    assert first["joint_rates"] == pytest.approx(expected["joint_rates"], abs=1e-9)  # measured one wins
    assert first["joint_rates"] != pytest.approx(client.post("/v1/act", json=STATE).json()["joint_rates"], abs=1e-9)


@pytest.mark.parametrize("sid", ["nope", "0" * 22, "%20", "a" * 300])
def test_unknown_session_ids_are_404(client, sid: str) -> None:
    r = client.post(f"/v1/sessions/{sid}/step", json={})
    assert r.status_code == 404 and r.json()["detail"][0]["type"] == "not_found"
    assert client.delete(f"/v1/sessions/{sid}").status_code == 404


def test_session_bound_holds(model_path) -> None:
    with make_client(model_path, max_sessions=20) as c:
        ids = []
        for _ in range(20):
            r = c.post("/v1/sessions", json=STATE)
            assert r.status_code == 201
            ids.append(r.json()["id"])
        assert len(set(ids)) == 20
        for _ in range(30):
            r = c.post("/v1/sessions", json=STATE)
            assert r.status_code == 429 and r.json()["detail"][0]["type"] == "session_limit"
        assert "ffsm_active_sessions 20" in c.get("/metrics").text
        assert c.delete(f"/v1/sessions/{ids[0]}").status_code == 204
        assert c.post("/v1/sessions", json=STATE).status_code == 201
        assert all(c.post(f"/v1/sessions/{sid}/step", json={}).status_code == 200 for sid in ids[1:])


def test_sessions_expire_after_the_idle_time(model_path) -> None:
    with make_client(model_path, session_idle_s=0.3, max_sessions=2) as c:
        a = c.post("/v1/sessions", json=STATE).json()["id"]
        b = c.post("/v1/sessions", json=STATE).json()["id"]
        assert c.post("/v1/sessions", json=STATE).status_code == 429
        for _ in range(4):
            time.sleep(0.1)
            assert c.post(f"/v1/sessions/{b}/step", json={}).status_code == 200  # b is kept alive
        assert c.post(f"/v1/sessions/{a}/step", json={}).status_code == 404
        assert c.post("/v1/sessions", json=STATE).status_code == 201  # a's slot was freed
        assert "ffsm_sessions_expired_total 1" in c.get("/metrics").text


# -- metadata and metrics ---------------------------------------------------------------------------

def test_model_metadata(client, model_path) -> None:
    info = client.get("/v1/model").json()
    policy = Policy(model_path)
    assert info["id"] == policy.model_id and info["version"] == "test-0.1"
    assert info["action_limit"] == 0.15 and info["dt"] == 0.03
    assert info["target_domain"]["kind"] == "single"
    assert [row[0] for row in info["observation_layout"]][:2] == ["base_position", "base_quaternion_wxyz"]
    assert info["training_config"] == {"algorithm": "test", "hidden": [16]}
    assert info["observation_params"] == policy.observation_params.to_json()  # which dls_rates feature it reads


def test_metrics_count_requests_statuses_and_interventions(client) -> None:
    client.post("/v1/act", json=STATE)
    client.post("/v1/act", json=STATE | {"joint_angles": [0.0] * 3})
    client.post("/v1/act", json=STATE | {"joint_rates": [0.0] * 7, "joint_angles": [0.0, 0, 0, 3.09, 0, 0, 0]})
    text = client.get("/metrics").text
    assert 'ffsm_requests_total{route="/v1/act",method="POST",status="200"} 2' in text
    assert 'ffsm_requests_total{route="/v1/act",method="POST",status="422"} 1' in text
    assert 'ffsm_request_duration_seconds_count{route="/v1/act"} 3' in text
    assert "ffsm_commands_total 2" in text
    assert 'ffsm_safety_interventions_total{constraint="self_collision"} 1' in text
    assert 'ffsm_model_info{id="' in text
    for line in text.splitlines():  # every sample line is "name{labels} number"
        if line and not line.startswith("#"):
            assert math.isfinite(float(line.rsplit(" ", 1)[1])), line


def test_unsafe_state_is_reported_and_never_worsened(client) -> None:
    folded = STATE | {"joint_angles": [0.0, 0.0, 0.0, 3.09, 0.0, 0.0, 0.0]}
    out = client.post("/v1/act", json=folded).json()
    s = out["safety"]
    assert s["d_min"] < 0.1
    assert s["d_min_predicted"] >= s["d_min"]
    assert s["predicted_exact"] is True
    assert "self_collision" in s["active"] or "stop" in s["active"] or s["d_min_predicted"] > s["d_min"]
    # The one definition of "the filter intervened": anything beyond the plain rate clip.
    beyond = set(s["active"]) - {"rate_limit"}
    assert s["intervened_beyond_rate_clip"] is bool(beyond) and s["intervened"] is bool(s["active"])
    assert "intervened_beyond_rate_clip" in client.get("/openapi.json").json()["components"]["schemas"]["SafetyOut"][
        "properties"]


def test_default_model_path_is_the_shipped_model(monkeypatch, tmp_path) -> None:
    from runtime.model_file import packaged_model
    from service.settings import ServiceSettings

    monkeypatch.delenv("FFSM_MODEL_PATH", raising=False)
    monkeypatch.chdir(tmp_path)  # no ./models/policy.onnx here: the shipped model, from any folder
    assert ServiceSettings().model_path is None
    model = ServiceSettings().model_file()
    assert (model.path, model.rule) == (packaged_model(), "packaged")
    monkeypatch.setenv("FFSM_MODEL_PATH", "")  # empty counts as unset
    assert ServiceSettings().model_file().rule == "packaged"
    monkeypatch.setenv("FFSM_MODEL_PATH", str(tmp_path / "absent.onnx"))
    with pytest.raises(PolicyLoadError, match=r"absent\.onnx' \(from FFSM_MODEL_PATH or --model\): not found"):
        ServiceSettings().model_file()


def test_a_shipped_policy_is_served_by_its_name(monkeypatch, tmp_path) -> None:
    from runtime.model_file import packaged_model
    from service.settings import ServiceSettings

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("FFSM_MODEL_PATH", "paper-target")
    model = ServiceSettings().model_file()
    assert model.path == packaged_model("policy_paper_target.onnx")
    assert model.origin == "FFSM_MODEL_PATH or --model paper-target, package ffsm.models"
    monkeypatch.setenv("FFSM_MODEL_PATH", "./paper-target")  # spelt as a path: a file of that name, kept as given
    with pytest.raises(PolicyLoadError, match=r"'\./paper-target' \(from FFSM_MODEL_PATH or --model\): not found"):
        ServiceSettings().model_file()
    monkeypatch.delenv("FFSM_MODEL_PATH")
    with make_client("paper-target") as c:  # type: ignore[arg-type]
        info = c.get("/v1/model").json()
        assert info["target_domain"]["kind"] == "single" and c.get("/readyz").json()["status"] == "ready"
        assert c.post("/v1/act", json=STATE).status_code == 200


def test_shipped_model_serves() -> None:
    from pathlib import Path

    shipped = Path(__file__).resolve().parents[2] / "models" / "policy.onnx"
    with make_client(shipped) as c:
        assert c.get("/readyz").json()["status"] == "ready"
        r = c.post("/v1/act", json=STATE)
        assert r.status_code == 200, r.text  # the paper's target is the one the shipped model was trained for
        assert len(r.json()["joint_rates"]) == 7


@pytest.mark.parametrize("quaternion", [[0.0, 0.0, 0.0, 0.0], [0.9, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.05]])
def test_a_zero_or_non_unit_quaternion_is_422_naming_the_field_and_the_tolerance(client, quaternion: list) -> None:
    sid = client.post("/v1/sessions", json=STATE).json()["id"]
    for path, body in (("/v1/act", STATE | {"base_quaternion_wxyz": quaternion}),
                       ("/v1/sessions", STATE | {"base_quaternion_wxyz": quaternion}),
                       (f"/v1/sessions/{sid}/step", {"base_quaternion_wxyz": quaternion})):
        r = client.post(path, json=body)
        assert r.status_code == 422, (path, r.text)
        item = r.json()["detail"][0]
        assert item["loc"] == ["body", "base_quaternion_wxyz"] and item["type"] == "value_error", item
        assert "base_quaternion_wxyz" in item["msg"] and "norm 1 ± 0.001" in item["msg"], item
    assert client.post(f"/v1/sessions/{sid}/step", json={}).json()["step"] == 1  # the refused step did not count


def test_a_baseline_policy_is_served_through_the_same_protocol() -> None:
    """Any ``PolicyLike`` (here the DLS baseline of the runtime tests) serves /v1/model and /v1/act."""
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import ServiceSettings
    from tests.runtime.test_controller import DLSBaseline

    with TestClient(create_app(ServiceSettings(), policy=DLSBaseline())) as c:
        info = c.get("/v1/model").json()
        assert info["id"] == "dls-baseline" and info["target_domain"] == {"kind": "any"}
        r = c.post("/v1/act", json=STATE | {"target_position": [1.0, 1.0, 1.0]})  # any target
        assert r.status_code == 200 and r.json()["model_id"] == "dls-baseline"
