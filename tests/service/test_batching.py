"""Concurrent stateless requests are stacked into batched controller calls; each still gets its own answer."""

from __future__ import annotations

import asyncio

import httpx
import numpy as np

from plant.dynamics import PlantState
from plant.params import PAPER_TARGET_POSITION
from runtime import Controller, Policy
from service.app import create_app
from service.settings import ServiceSettings


def _bodies(n: int, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        q = [0.3, -0.2, 0.1, 0.5, 0.4, -0.3, 0.0] + rng.uniform(-0.3, 0.3, 7)
        body = {"joint_angles": q.tolist(), "base_position": [0.0, 0.0, 1.0],
                "base_quaternion_wxyz": [1.0, 0.0, 0.0, 0.0], "joint_rates": rng.uniform(-0.1, 0.1, 7).tolist()}
        if i % 8 == 3:
            body["target_position"] = [PAPER_TARGET_POSITION[0] + 0.5, *PAPER_TARGET_POSITION[1:]]
        if i % 8 == 5:
            body["base_angular_velocity"] = [0.0, 0.0, 1e-3]
        out.append(body)
    return out


def test_concurrent_requests_are_batched_and_each_is_answered_alone(model_path) -> None:
    app = create_app(ServiceSettings(model_path=model_path))
    bodies = _bodies(48)

    async def run() -> list[httpx.Response]:
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://test") as client:
                return await asyncio.gather(*[client.post("/v1/act", json=b) for b in bodies])

    responses = asyncio.run(run())
    batcher = app.state.ffsm.serving.batcher
    assert batcher.batches < batcher.batched_requests  # some requests shared a controller call
    ctl = Controller(Policy(model_path))
    for body, r in zip(bodies, responses, strict=True):
        if "target_position" in body:
            item = r.json()["detail"][0]
            assert r.status_code == 422 and item["type"] == "target_outside_domain"
            assert item["loc"] == ["body", "target_position"] and not item["msg"].count("run ")  # its own error
            continue
        assert r.status_code == 200, r.text
        single = ctl.act(PlantState(np.array(body["base_position"]), np.array(body["base_quaternion_wxyz"]),
                                    np.array(body["joint_angles"])), body["joint_rates"],
                         base_angular_velocity=body.get("base_angular_velocity")).row()
        np.testing.assert_allclose(r.json()["joint_rates"], single["joint_rates"], rtol=0, atol=1e-6)
        assert r.json()["safety"]["active"] == single["safety"]["active"]


def test_batching_can_be_switched_off(model_path) -> None:
    app = create_app(ServiceSettings(model_path=model_path, act_max_batch=1))
    bodies = [b for b in _bodies(8) if "target_position" not in b]

    async def run() -> list[httpx.Response]:
        async with app.router.lifespan_context(app):
            async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://t") as client:
                return await asyncio.gather(*[client.post("/v1/act", json=b) for b in bodies])

    assert all(r.status_code == 200 for r in asyncio.run(run()))
    assert app.state.ffsm.serving.batcher.batches == len(bodies)


def test_concurrent_session_steps_are_batched_and_equal_steps_alone(model_path) -> None:
    """Many sessions stepped concurrently share controller calls; each answer (command, estimate, step
    number) equals the same session stepped alone; two steps of one session in one turn keep their order."""
    app = create_app(ServiceSettings(model_path=model_path))
    starts = [b for b in _bodies(24, seed=1) if "target_position" not in b]
    rng = np.random.default_rng(2)
    measurements = [[{"joint_angles": (np.array(b["joint_angles"]) + rng.uniform(-0.05, 0.05, 7)).tolist()}
                     if (i + k) % 3 else {} for i, b in enumerate(starts)] for k in range(3)]

    async def run() -> tuple[list[str], list[list[httpx.Response]], list[httpx.Response]]:
        async with app.router.lifespan_context(app):
            async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://t") as client:
                ids = [(await client.post("/v1/sessions", json=b)).json()["id"] for b in starts]
                rounds = []
                for ms in measurements:
                    rounds.append(await asyncio.gather(*[client.post(f"/v1/sessions/{sid}/step", json=m)
                                                         for sid, m in zip(ids, ms, strict=True)]))
                twice = await asyncio.gather(*[client.post(f"/v1/sessions/{ids[0]}/step", json={}) for _ in range(2)])
                return ids, rounds, twice

    ids, rounds, twice = asyncio.run(run())
    steps = app.state.ffsm.serving.steps
    assert steps.batches < steps.batched_steps  # sessions shared a controller call
    ctl = Controller(Policy(model_path))
    for i, body in enumerate(starts):
        alone = ctl.session(PlantState(np.array(body["base_position"]), np.array(body["base_quaternion_wxyz"]),
                                       np.array(body["joint_angles"])), initial_rates=body["joint_rates"])
        for k, responses in enumerate(rounds):
            r = responses[i]
            assert r.status_code == 200, r.text
            out = r.json()
            assert out["session_id"] == ids[i] and out["step"] == k + 1
            single = alone.step(joint_angles=measurements[k][i].get("joint_angles"),
                                base_angular_velocity=body.get("base_angular_velocity") if k == 0 else None)
            np.testing.assert_allclose(out["joint_rates"], single.joint_rates, rtol=0, atol=1e-6)
            assert single.estimate is not None
            np.testing.assert_allclose(out["estimate"]["joint_angles"], single.estimate.state.joint_angles, atol=1e-12)
    assert sorted(r.json()["step"] for r in twice) == [4, 5]


def test_session_batching_can_be_switched_off(model_path) -> None:
    app = create_app(ServiceSettings(model_path=model_path, session_max_batch=1))

    async def run() -> list[httpx.Response]:
        async with app.router.lifespan_context(app):
            async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://t") as client:
                ids = [(await client.post("/v1/sessions", json=b)).json()["id"] for b in _bodies(6)
                       if "target_position" not in b]
                return await asyncio.gather(*[client.post(f"/v1/sessions/{sid}/step", json={}) for sid in ids])

    responses = asyncio.run(run())
    assert all(r.status_code == 200 for r in responses)
    assert app.state.ffsm.serving.steps.batches == len(responses)


def test_a_lone_request_and_the_same_request_in_a_batch_get_the_same_answer(model_path) -> None:
    """A request alone takes the controller's single-run path, in a batch the batched one: every field equal."""
    app = create_app(ServiceSettings(model_path=model_path))
    bodies = [b for b in _bodies(24, seed=5) if "target_position" not in b]

    async def run() -> tuple[list[dict], list[dict]]:
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://test") as client:
                alone = [(await client.post("/v1/act", json=b)).json() for b in bodies]
                together = await asyncio.gather(*[client.post("/v1/act", json=b) for b in bodies])
                return alone, [r.json() for r in together]

    alone, together = asyncio.run(run())
    batcher = app.state.ffsm.serving.batcher
    assert batcher.batches < batcher.batched_requests
    for a, b in zip(alone, together, strict=True):
        np.testing.assert_allclose(a["joint_rates"], b["joint_rates"], rtol=1e-12, atol=1e-15)
        for key in ("d_et", "a_et"):
            assert abs(a[key] - b[key]) <= 1e-12 * max(1.0, abs(b[key])), key
        assert {k: v for k, v in a["safety"].items() if not isinstance(v, float)} == \
            {k: v for k, v in b["safety"].items() if not isinstance(v, float)}
        for key, v in b["safety"].items():
            if isinstance(v, float):
                assert abs(a["safety"][key] - v) <= 1e-12 * max(1.0, abs(v)), key
