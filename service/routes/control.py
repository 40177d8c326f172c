"""The command (``POST /v1/act``) and the model's metadata (``GET /v1/model``)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import Response

from service import schemas
from service.batching import Overloaded
from service.body import openapi_body, parse
from service.deps import ControllerDep, ServiceState, get_serving
from service.responses import ERRORS, OVERLOADED, command, overloaded

router = APIRouter()


@router.get("/v1/model", response_model=schemas.ModelInfo, responses=ERRORS, tags=["model"])
async def model_info(controller: ControllerDep) -> dict[str, Any]:
    return controller.policy.describe()


@router.post("/v1/act", response_model=schemas.ActResponse, responses=ERRORS | OVERLOADED, tags=["control"],
             operation_id="act", openapi_extra=openapi_body(schemas.ActRequest))
async def act(request: Request) -> Response:
    # Stateless: a whole measured state in, the safe command out (batched with concurrent requests).
    # The body is parsed here, once, from the raw bytes, and no dependency runs (service.body).
    state: ServiceState = request.app.state.ffsm
    serving = await get_serving(state)
    body = await parse(request, schemas.ActRequest)
    try:
        row = await serving.batcher.act(body)
    except Overloaded as exc:
        return overloaded(state.metrics, exc)
    return command(state.metrics, row)
