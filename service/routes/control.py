"""The command (``POST /v1/act``) and the model's metadata (``GET /v1/model``)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.responses import Response

from service import schemas
from service.deps import BatcherDep, ControllerDep, MetricsDep
from service.responses import ERRORS, command

router = APIRouter()


@router.get("/v1/model", response_model=schemas.ModelInfo, responses=ERRORS, tags=["model"])
async def model_info(controller: ControllerDep) -> dict[str, Any]:
    return controller.policy.describe()


@router.post("/v1/act", response_model=schemas.ActResponse, responses=ERRORS, tags=["control"], operation_id="act")
async def act(body: schemas.ActRequest, batcher: BatcherDep, metrics: MetricsDep) -> Response:
    # Stateless: a whole measured state in, the safe command out (batched with concurrent requests).
    return command(metrics, await batcher.act(body))
