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
