"""Liveness, readiness and metrics."""

from __future__ import annotations

import time

import numpy as np
from fastapi import APIRouter
from fastapi.responses import JSONResponse, PlainTextResponse, Response

from plant.dynamics import PlantState
from plant.params import N_JOINTS
from runtime import Controller
from service import schemas
from service.deps import MetricsDep, StateDep
from service.responses import ERRORS

probes = APIRouter(tags=["ops"])
"""``/healthz`` and ``/readyz``: no token, so that orchestrators can probe."""
router = APIRouter(tags=["ops"])
"""``/metrics``: behind the token."""

NEUTRAL_STATE = PlantState(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0, 0.0]),
                           np.array([0.3, -0.3, 0.3, 0.9, 0.3, -0.3, 0.0]))


def self_test(controller: Controller) -> None:
    """One command for the default target at a neutral state must come back finite."""
    result = controller.act(NEUTRAL_STATE)
    if result.joint_rates.shape != (N_JOINTS,) or not np.all(np.isfinite(result.joint_rates)):
        raise RuntimeError("self-test: the controller returned no finite command")


@probes.get("/healthz", response_model=schemas.Status)
async def healthz() -> Response:
    return JSONResponse({"status": "ok"})


@probes.get("/readyz", response_model=schemas.Status,
            responses={503: {"model": schemas.Status, "description": "Model not loaded or self-test failed."}})
async def readyz(state: StateDep) -> Response:
    """Ready when the model is loaded and the last self-test passed. The self-test (one controller step)
    ran at start and is re-run at most once per ``FFSM_READY_CHECK_S``, so a flood of probes (no token
    needed) costs no controller step per call."""
    if state.serving is None:
        return JSONResponse({"status": "not ready", "reason": state.ready_reason or "model not loaded"}, 503)
    controller = state.serving.controller
    now = time.monotonic()
    if state.ready_reason != "shutting down" and now - state.ready_checked_at >= state.settings.ready_check_s:
        state.ready_checked_at = now
        try:
            self_test(controller)
            state.ready_reason = ""
        except Exception as exc:  # report, never raise
            state.ready_reason = f"self-test failed: {exc}"
    if state.ready_reason:
        return JSONResponse({"status": "not ready", "reason": state.ready_reason}, 503)
    return JSONResponse({"status": "ready", "model_id": str(controller.policy.model_id)})


@router.get("/metrics", response_class=PlainTextResponse, responses=ERRORS)
async def metrics_text(state: StateDep, metrics: MetricsDep) -> PlainTextResponse:
    if state.serving is not None:
        state.serving.sessions.purge()
        metrics.active_sessions = len(state.serving.sessions)
        if state.serving.planning is not None:
            metrics.plans_waiting = state.serving.planning.waiting
    return PlainTextResponse(metrics.render(), media_type="text/plain; version=0.0.4")
