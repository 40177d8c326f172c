"""The hot routes served in front of FastAPI (service.hot) answer exactly as FastAPI's own routes do.

Each case goes to two apps on the same model and settings, one with the hot routes
(``create_app()``, what ``ffsm serve`` runs) and one without (``create_app(hot_routes=False)``:
FastAPI's middleware stack, router and routes); status, body and the headers a client acts on must be
the same, for good requests, bad bodies, bad tokens, size limits and sessions.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.service.conftest import TOKEN, make_client

STATE = {"joint_angles": [0.3, -0.2, 0.1, 0.5, 0.4, -0.3, 0.0], "base_position": [0.0, 0.0, 1.0],
         "base_quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}
GOOD = json.dumps(STATE).encode()
JSON = {"content-type": "application/json"}
COMPARED_HEADERS = ("content-type", "content-length", "www-authenticate", "retry-after", "allow", "location")

BODIES: dict[str, bytes] = {
    "good": GOOD,
    "all_fields": json.dumps(STATE | {"joint_rates": [0.01] * 7, "base_linear_velocity": [0.0, 0.001, 0.0],
                                      "base_angular_velocity": [0.0, 0.0, 0.001], "target_position": [0.5, 1.6, 1.0],
                                      "target_direction": [0.0, 2.0, 0.0]}).encode(),
    "integers": json.dumps(STATE | {"joint_angles": [0, 0, 0, 1, 0, 0, 0]}).encode(),
    "empty": b"", "open_brace": b"{", "array": b"[]", "null": b"null", "number": b"1", "string": b'"state"',
    "trailing_comma": b'{"joint_angles": [0,0,0,0,0,0,0],}',
    "nan": GOOD.replace(b"0.3", b"NaN", 1), "infinity": GOOD.replace(b"0.3", b"Infinity", 1),
    "huge_number": GOOD.replace(b"0.3", b"1e400", 1), "string_angle": GOOD.replace(b"0.3", b'"0.3"', 1),
    "six_angles": json.dumps(STATE | {"joint_angles": [0.0] * 6}).encode(),
    "unknown_field": json.dumps(STATE | {"extra": 1}).encode(),
    "missing_field": json.dumps({k: v for k, v in STATE.items() if k != "base_position"}).encode(),
    "zero_quaternion": json.dumps(STATE | {"base_quaternion_wxyz": [0.0, 0.0, 0.0, 0.0]}).encode(),
    "zero_direction": json.dumps(STATE | {"target_direction": [0.0, 0.0, 0.0]}).encode(),
    "target_far_away": json.dumps(STATE | {"target_position": [50.0, 0.0, 0.0]}).encode(),
    "bom": b"\xef\xbb\xbf" + GOOD, "utf16": GOOD.decode().encode("utf-16"), "latin1": b'{"joint_angles": "\xe9"}',
    "nul": GOOD[:-1] + b"\x00}", "just_under_the_limit": GOOD[:-1] + b" " * (60 * 1024 - len(GOOD)) + b"}",
    "over_the_limit": GOOD[:-1] + b" " * (2 * 1024 * 1024) + b"}",
}
STEP_BODIES: dict[str, bytes] = {
    "measurement": json.dumps({"joint_angles": STATE["joint_angles"], "base_quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}).encode(),
    "lost": b"{}",
    "camera": json.dumps({"joint_angles": STATE["joint_angles"], "target_in_ee": {
        "position": [0.01, 0.2, -0.03], "direction": [0.0, 1.0, 0.01]}}).encode(),
    "bad_camera": json.dumps({"target_in_ee": {"position": [0.0, 0.0], "direction": [0.0, 1.0, 0.0]}}).encode(),
    "nan": b'{"joint_angles": [NaN, 0, 0, 0, 0, 0, 0]}', "unknown_field": b'{"angles": []}', "array": b"[]",
    "bom": b"\xef\xbb\xbf{}",
}
TOKENS = {"none": {}, "wrong": {"Authorization": "Bearer wrong"}, "lowercase_scheme": {"Authorization": f"bearer {TOKEN}"},
          "basic": {"Authorization": f"Basic {TOKEN}"}, "right": {"Authorization": f"Bearer {TOKEN}"}}


@pytest.fixture(scope="module", params=[None, TOKEN], ids=["no-token", "token"])
def apps(request: pytest.FixtureRequest, model_path: Path) -> Iterator[tuple[object, object]]:
    settings = {"max_body_bytes": 64 * 1024} | ({"api_token": request.param} if request.param else {})
    with make_client(model_path, **settings) as hot, make_client(model_path, hot_routes=False, **settings) as ref:
        assert hot.app.hot is not None and ref.app.hot is None
        yield hot, ref


def _answer(client, method: str, path: str, body: bytes | None = None, headers: dict | None = None,
            sid: str = "") -> tuple:
    r = client.request(method, path, content=body, headers=headers or {})
    text = r.content.replace(sid.encode(), b"<sid>") if sid else r.content
    return r.status_code, {h: r.headers.get(h) for h in COMPARED_HEADERS if h != "content-length" or not sid}, text


@pytest.mark.parametrize("token", TOKENS)
@pytest.mark.parametrize("case", BODIES)
def test_act_answers_as_fastapis_route(apps, case: str, token: str) -> None:
    hot, ref = apps
    headers = JSON | TOKENS[token]
    a, b = _answer(hot, "POST", "/v1/act", BODIES[case], headers), _answer(ref, "POST", "/v1/act", BODIES[case], headers)
    assert a == b, (case, token)
    if case == "good" and (token == "right" or hot.app.state.ffsm.settings.token is None):
        assert a[0] == 200 and json.loads(a[2])["joint_rates"]  # the comparison covered a real command


@pytest.mark.parametrize("content_type", [None, "text/plain", "application/vnd.ffsm+json", "APPLICATION/JSON; charset=utf-8"])
def test_act_content_types_answer_as_fastapis_route(apps, content_type: str | None) -> None:
    hot, ref = apps
    headers = TOKENS["right"] | ({"content-type": content_type} if content_type else {})
    assert _answer(hot, "POST", "/v1/act", GOOD, headers) == _answer(ref, "POST", "/v1/act", GOOD, headers)


@pytest.mark.parametrize(("method", "path"), [("GET", "/v1/act"), ("POST", "/v1/act/"), ("POST", "/v1/sessions//step"),
                                              ("POST", "/v1/sessions/a/b/step"), ("PUT", "/v1/sessions/x/step"),
                                              ("POST", "/v1/act?x=1")])
def test_near_misses_of_the_hot_paths_answer_as_fastapi(apps, method: str, path: str) -> None:
    hot, ref = apps
    headers = JSON | TOKENS["right"]
    assert _answer(hot, method, path, GOOD, headers) == _answer(ref, method, path, GOOD, headers)


def test_a_chunked_body_over_the_limit_is_413_on_both(apps) -> None:
    hot, ref = apps

    def chunks() -> Iterator[bytes]:
        yield GOOD[:-1]
        for _ in range(4):
            yield b" " * 32768
        yield b"}"

    a = hot.post("/v1/act", content=chunks(), headers=JSON | TOKENS["right"])
    b = ref.post("/v1/act", content=chunks(), headers=JSON | TOKENS["right"])
    assert (a.status_code, a.text) == (b.status_code, b.text) == (413, '{"detail":"Content Too Large"}')


def test_session_steps_answer_as_fastapis_route(apps) -> None:
    hot, ref = apps
    headers = JSON | TOKENS["right"]
    sids, served = [], []
    for client in apps:
        r = client.post("/v1/sessions", content=GOOD, headers=headers)
        assert r.status_code == 201
        sids.append(r.json()["id"])
    for case, body in [*STEP_BODIES.items(), *STEP_BODIES.items()]:  # twice: the sessions move on alike
        for token in TOKENS:
            h = JSON | TOKENS[token]
            a = _answer(hot, "POST", f"/v1/sessions/{sids[0]}/step", body, h, sids[0])
            b = _answer(ref, "POST", f"/v1/sessions/{sids[1]}/step", body, h, sids[1])
            assert a == b, (case, token)
            served += [a[2]] if a[0] == 200 else []
    steps = [int(m.group(1)) for m in (re.search(rb'"step":(\d+)', s) for s in served) if m]
    assert len(steps) == len(served) >= 6 and steps == sorted(steps)  # real steps, and the sessions moved on
    for sid in ("unknown", "%2e%2e", "x" * 300):
        assert _answer(hot, "POST", f"/v1/sessions/{sid}/step", b"{}", headers) == \
            _answer(ref, "POST", f"/v1/sessions/{sid}/step", b"{}", headers)


def test_hot_requests_are_counted_under_their_route(model_path: Path) -> None:
    with make_client(model_path) as client:
        for _ in range(3):
            assert client.post("/v1/act", json=STATE).status_code == 200
        assert client.post("/v1/act", content=b"{", headers=JSON).status_code == 422
        sid = client.post("/v1/sessions", json=STATE).json()["id"]
        assert client.post(f"/v1/sessions/{sid}/step", json={}).status_code == 200
        text = client.get("/metrics").text
    assert 'ffsm_requests_total{route="/v1/act",method="POST",status="200"} 3' in text
    assert 'ffsm_requests_total{route="/v1/act",method="POST",status="422"} 1' in text
    assert 'ffsm_requests_total{route="/v1/sessions/{session_id}/step",method="POST",status="200"} 1' in text
    assert "ffsm_commands_total 4" in text


def test_a_non_finite_proposal_is_answered_in_strict_json_with_finite_numbers() -> None:
    """A policy that proposes NaN: the stop goes out as strict JSON (no NaN, Infinity or null where the
    schema has a number), on the stateless route and on a session step."""
    from dataclasses import dataclass

    import numpy as np
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import ServiceSettings
    from tests.runtime.test_controller import DLSBaseline

    @dataclass
    class NaNPolicy(DLSBaseline):
        def infer(self, observation: np.ndarray) -> np.ndarray:
            return np.full((observation.shape[0], 7), np.nan)

    def strict(text: str) -> dict:
        def refuse(constant: str) -> None:
            raise AssertionError(f"{constant} in a response")
        return json.loads(text, parse_constant=refuse)

    def numbers(node: object) -> Iterator[float]:
        if isinstance(node, dict):
            for value in node.values():
                yield from numbers(value)
        elif isinstance(node, list):
            for value in node:
                yield from numbers(value)
        elif isinstance(node, float | int) and not isinstance(node, bool):
            yield float(node)

    with TestClient(create_app(ServiceSettings(), policy=NaNPolicy())) as c:
        act = strict(c.post("/v1/act", json=STATE).text)
        sid = c.post("/v1/sessions", json=STATE).json()["id"]
        step = strict(c.post(f"/v1/sessions/{sid}/step", json={"joint_angles": STATE["joint_angles"]}).text)
    for body in (act, step):
        assert body["safety"]["non_finite_proposal"] and body["safety"]["stopped"]
        assert body["joint_rates"] == [0.0] * 7
        assert all(np.isfinite(v) for v in numbers(body)), body
        assert None not in (body["d_et"], body["a_et"], body["safety"]["d_min"], body["safety"]["d_min_predicted"])


@pytest.mark.parametrize("hot_routes", [True, False])
def test_a_value_error_of_the_runtime_is_422_with_its_message(hot_routes: bool) -> None:
    """The runtime refuses input with a ValueError that names the argument: the client gets a 422 with that
    message on both paths, never a 500."""
    from dataclasses import dataclass

    import numpy as np
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import ServiceSettings
    from tests.runtime.test_controller import DLSBaseline

    @dataclass
    class Refusing(DLSBaseline):
        def infer(self, observation: np.ndarray) -> np.ndarray:
            raise ValueError("observation: expected something else,\n got this")

    with TestClient(create_app(ServiceSettings(), policy=None, hot_routes=hot_routes), raise_server_exceptions=False) as c:
        c.app.state.ffsm.serving.controller.policy = Refusing()
        r = c.post("/v1/act", json=STATE)
    assert r.status_code == 422, r.text
    assert r.json() == {"detail": [{"loc": ["body"], "msg": "observation: expected something else, got this",
                                    "type": "value_error"}]}
