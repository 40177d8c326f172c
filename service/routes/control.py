"""The command (``POST /v1/act``) and the model's metadata (``GET /v1/model``)."""

from __future__ import annotations

import math
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import Response

from service import schemas
from service.batching import Overloaded
from service.body import BodyReader, openapi_body, parse_body
from service.deps import ServiceState, ServingDep, get_serving
from service.responses import ERRORS, OVERLOADED, command, overloaded

router = APIRouter()


@router.get("/v1/model", response_model=schemas.ModelInfo, responses=ERRORS, tags=["model"])
async def model_info(serving: ServingDep) -> dict[str, Any]:
    planning = serving.planning
    config = serving.controller.config
    return serving.controller.policy.describe() | {
        "planner": None if planning is None else planning.record, "attitude_offset": config.attitude_offset,
        "attitude_inertia_prior_std": config.attitude_inertia_prior_std if config.attitude_offset else None,
        "attitude_offset_limit_deg": math.degrees(config.attitude_offset_limit) if config.attitude_offset else None}


@router.post("/v1/act", response_model=schemas.ActResponse, responses=ERRORS | OVERLOADED, tags=["control"],
             operation_id="act", openapi_extra=openapi_body(schemas.ActRequest))
async def act(request: Request) -> Response:
    # Stateless: a whole measured state in, the safe command out (batched with concurrent requests).
    # The body is parsed once, from the raw bytes, and no dependency runs (service.body); the app
    # serves this path through service.hot, which calls act_reply as this route does.
    return await act_reply(request.app.state.ffsm, request.body, request.headers.get("content-type"))


async def act_reply(state: ServiceState, read: BodyReader, content_type: str | None) -> Response:
    """The answer to ``POST /v1/act`` with the body ``read`` gives (503 before the model is loaded, the
    command, or 503 shed); invalid input raises for the app's error handlers."""
    serving = await get_serving(state)
    body = await parse_body(read, content_type, schemas.ActRequest)
    try:
        row = await serving.batcher.act(body)
    except Overloaded as exc:
        return overloaded(state.metrics, exc)
    return command(state.metrics, row)
