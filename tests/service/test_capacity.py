"""Capacity limits: session slots bounded per client and in total (429 with Retry-After), and load
shedding (503 with Retry-After) on a real uvicorn server whose controller cannot keep up."""

from __future__ import annotations

import asyncio
import json
import time
from typing import Any

import httpx
import pytest

from runtime import Policy
from service.app import create_app
from service.batching import LoadGuard, Overloaded, SessionBatcher
from service.settings import ServiceSettings
from tests.service.conftest import LiveServer, make_client

STATE = {"joint_angles": [0.3, -0.2, 0.1, 0.5, 0.4, -0.3, 0.0], "base_position": [0.0, 0.0, 1.0],
         "base_quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}


def _retry_after(r: httpx.Response) -> int:
    return int(r.headers["retry-after"])


def test_one_client_cannot_take_every_slot_and_the_429_says_when_to_retry(model_path) -> None:
    app = create_app(ServiceSettings(model_path=model_path, max_sessions=5, max_sessions_per_client=3,
                                     session_idle_s=120))

    async def run() -> None:
        async with app.router.lifespan_context(app):
            def client(host: str) -> httpx.AsyncClient:
                return httpx.AsyncClient(transport=httpx.ASGITransport(app=app, client=(host, 1000)), base_url="http://t")

            async with client("10.0.0.1") as a, client("10.0.0.2") as b, client("10.0.0.3") as c:
                ids = [(await a.post("/v1/sessions", json=STATE)).json()["id"] for _ in range(3)]
                r = await a.post("/v1/sessions", json=STATE)
                assert r.status_code == 429 and r.json()["detail"][0]["type"] == "session_limit"
                assert "this client holds its maximum of 3 sessions" in r.json()["detail"][0]["msg"]
                assert 110 <= _retry_after(r) <= 120  # the client's oldest session expires in about idle_s
                assert (await b.post("/v1/sessions", json=STATE)).status_code == 201  # the others are served
                assert (await b.post("/v1/sessions", json=STATE)).status_code == 201
                r = await c.post("/v1/sessions", json=STATE)  # now the server is full
                assert r.status_code == 429 and "the server holds its maximum of 5" in r.json()["detail"][0]["msg"]
                assert 110 <= _retry_after(r) <= 120
                assert (await a.delete(f"/v1/sessions/{ids[0]}")).status_code == 204
                assert (await c.post("/v1/sessions", json=STATE)).status_code == 201  # the freed slot
                text = (await a.get("/metrics")).text
                assert "ffsm_sessions_refused_total 2" in text and "ffsm_active_sessions 5" in text

    asyncio.run(run())


def test_a_token_holder_is_bounded_per_token(model_path) -> None:
    with make_client(model_path, api_token="t" * 20, max_sessions_per_client=2) as c:
        auth = {"Authorization": "Bearer " + "t" * 20}
        assert [c.post("/v1/sessions", json=STATE, headers=auth).status_code for _ in range(3)] == [201, 201, 429]


def test_the_retry_after_follows_the_oldest_session(model_path) -> None:
    with make_client(model_path, max_sessions=1, session_idle_s=2) as c:
        assert c.post("/v1/sessions", json=STATE).status_code == 201
        time.sleep(1.1)
        r = c.post("/v1/sessions", json=STATE)
        assert r.status_code == 429 and _retry_after(r) == 1


class SlowPolicy:
    """A real policy whose every inference takes ``seconds`` longer: a controller that cannot keep up."""

    def __init__(self, policy: Policy, seconds: float) -> None:
        self._policy, self._seconds = policy, seconds

    def infer(self, obs: Any) -> Any:
        time.sleep(self._seconds)  # blocks the event loop as a saturated CPU would
        return self._policy.infer(obs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._policy, name)


async def _hammer(url: str, path: str, body: dict, connections: int, seconds: float) -> list[httpx.Response]:
    """``connections`` clients, each posting as fast as it is answered, for ``seconds``."""
    out: list[httpx.Response] = []
    limits = httpx.Limits(max_connections=connections, max_keepalive_connections=connections)
    async with httpx.AsyncClient(base_url=url, timeout=30, limits=limits) as c:
        stop = time.perf_counter() + seconds

        async def one() -> None:
            while time.perf_counter() < stop:
                out.append(await c.post(path, json=body))

        await asyncio.gather(*[one() for _ in range(connections)])
    return out


@pytest.mark.parametrize("kind", ["act", "session"])
def test_an_overloaded_server_sheds_with_503_and_retry_after_then_recovers(model_path, kind: str) -> None:
    settings = ServiceSettings(model_path=model_path, overload_busy=0.3, act_max_batch=1, session_max_batch=1)
    app = create_app(settings, policy=SlowPolicy(Policy(model_path), 0.02))
    with LiveServer(app) as srv, httpx.Client(base_url=srv.url, timeout=30) as c:
        if kind == "act":
            path, body = "/v1/act", STATE
        else:
            path, body = f"/v1/sessions/{c.post('/v1/sessions', json=STATE).json()['id']}/step", {}
        responses = asyncio.run(_hammer(srv.url, path, body, connections=16, seconds=2.0))
        codes = [r.status_code for r in responses]
        assert set(codes) == {200, 503}, sorted(set(codes))
        shed = [r for r in responses if r.status_code == 503]
        assert all(_retry_after(r) == 1 and r.json()["detail"][0]["type"] == "overloaded" for r in shed)
        assert "the event loop ran behind" in shed[0].json()["detail"][0]["msg"]
        assert f"ffsm_shed_total {len(shed)}" in c.get("/metrics").text
        for _ in range(50):  # once the load is gone, the server answers again
            time.sleep(0.05)
            if c.post(path, json=body).status_code == 200:
                break
        else:
            pytest.fail("the server kept shedding after the load stopped")


def test_a_full_queue_is_refused_at_once() -> None:
    batcher = SessionBatcher(guard=LoadGuard(), max_pending=2)

    async def run() -> None:
        batcher._pending.extend([None, None])  # type: ignore[list-item]  # two steps already waiting
        with pytest.raises(Overloaded, match="2 steps already wait for the controller"):
            await batcher.step(None, None)  # type: ignore[arg-type]
        batcher._pending.clear()

    asyncio.run(run())
    assert batcher.guard.shed == 1


def test_the_schema_declares_the_bodies_and_the_shedding(client) -> None:
    from service import schemas

    paths = client.get("/openapi.json").json()["paths"]
    for path, model in (("/v1/act", schemas.ActRequest), ("/v1/sessions", schemas.SessionCreate),
                        ("/v1/sessions/{session_id}/step", schemas.StepRequest)):
        op = paths[path]["post"]
        assert op["requestBody"]["required"] is True
        schema = op["requestBody"]["content"]["application/json"]["schema"]
        assert set(schema["properties"]) == set(model.model_fields) and schema["additionalProperties"] is False
        assert schema.get("required", []) == [n for n, f in model.model_fields.items() if f.is_required()]
        assert "$ref" not in json.dumps(schema)  # nested models written in place: nothing left to resolve
    camera = paths["/v1/sessions/{session_id}/step"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    assert camera["properties"]["target_in_ee"]["anyOf"][0]["required"] == ["position", "direction"]
    for path in ("/v1/act", "/v1/sessions/{session_id}/step"):
        assert "Retry-After" in paths[path]["post"]["responses"]["503"]["headers"]
    assert "Retry-After" in paths["/v1/sessions"]["post"]["responses"]["429"]["headers"]


def test_the_guard_sheds_a_loop_that_stays_behind_not_one_pause() -> None:
    guard = LoadGuard(max_busy=0.9, window_s=1.0)

    async def run() -> tuple[float, bool, float]:
        guard.check()  # arms the guard on this loop
        await asyncio.sleep(0.03)
        time.sleep(0.3)  # held off while no request is in flight: not counted
        await asyncio.sleep(0.03)
        assert guard.busy == 0.0
        guard.in_flight = 1  # from now on requests wait
        await asyncio.sleep(0.05)
        time.sleep(0.2)  # one pause: the loop is behind 20 % of the last second
        await asyncio.sleep(0.03)
        after_pause, refused_after_pause = guard.busy, False
        try:
            guard.check()
        except Overloaded:
            refused_after_pause = True
        for _ in range(6):  # behind turn after turn
            time.sleep(0.25)
            await asyncio.sleep(0)
            await asyncio.sleep(0.011)
        with pytest.raises(Overloaded, match=r"the event loop ran behind \d+% of the last 1 s, limit 90%"):
            guard.check()
        return after_pause, refused_after_pause, guard.busy

    after_pause, refused_after_pause, busy = asyncio.run(run())
    assert 0.1 < after_pause < 0.9 and not refused_after_pause
    assert busy > 0.9 and guard.shed == 1


def test_a_reservation_holds_room_against_both_bounds_until_it_is_filled_or_given_back(model_path) -> None:
    import numpy as np

    from plant.dynamics import PlantState
    from service.sessions import BaseVelocities, SessionEntry, SessionLimitReached, SessionStore

    store = SessionStore(max_sessions=3, idle_s=60, max_per_owner=2)
    with make_client(model_path) as c:
        served = c.app.state.ffsm.serving.controller

        def entry(owner: str) -> SessionEntry:
            state = PlantState(*(np.array(STATE[k], float) for k in ("base_position", "base_quaternion_wxyz",
                                                                       "joint_angles")))
            return SessionEntry(served.session(state), BaseVelocities(), owner=owner)

        a1, a2 = store.reserve("a"), store.reserve("a")
        with pytest.raises(SessionLimitReached, match="maximum of 2 sessions \\(2 of them being planned\\)"):
            store.reserve("a")
        b1 = store.reserve("b")
        with pytest.raises(SessionLimitReached, match="the server holds its maximum of 3"):
            store.create(entry("c"))  # three rooms held, none filled yet
        store.create(entry("a"), a1)
        with pytest.raises(ValueError, match="was used"):
            store.create(entry("a"), a1)
        with pytest.raises(ValueError, match="not this store's for this owner"):
            store.create(entry("b"), a2)
        a2.release()
        a2.release()  # once
        b1.release()
        assert len(store) == 1 and not store._reserved
        store.create(entry("c"))
        store.create(entry("a"))
        with pytest.raises(SessionLimitReached):
            store.reserve("d")
