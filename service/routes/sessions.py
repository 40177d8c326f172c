"""Stateful sessions: create, step, delete (the estimator is kept between steps)."""

from __future__ import annotations

import hashlib
from dataclasses import asdict
from typing import Any

import numpy as np
from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response

from runtime import Estimate
from service import schemas
from service.batching import Overloaded
from service.body import BodyReader, openapi_body, parse, parse_body
from service.deps import MetricsDep, ServiceState, SessionsDep, get_serving
from service.metrics import Metrics
from service.responses import ERRORS, NOT_FOUND, OVERLOADED, RETRY_AFTER, command, error, overloaded
from service.sessions import BaseVelocities, Reservation, SessionEntry, SessionLimitReached

router = APIRouter(tags=["sessions"])

LINKS = {"step": {"operationId": "step_session", "parameters": {"session_id": "$response.body#/id"}},
         "delete": {"operationId": "delete_session", "parameters": {"session_id": "$response.body#/id"}}}
"""OpenAPI links: a created session's id feeds step and delete (schemathesis follows them)."""
CREATED: dict[int | str, dict[str, Any]] = {
    429: {"model": schemas.ErrorBody, "headers": RETRY_AFTER,
          "description": "Session limit reached (of the server, or of this client)."},
    503: {"model": schemas.ErrorBody, "headers": RETRY_AFTER,
          "description": "Not serving yet (the model is not loaded), or a dls-plan session could not be planned "
                         "now: its planning worker process stopped, or too many creations wait for one (retry)."},
    201: {"description": "Session created.", "links": LINKS}}


def owner(request: Request, state: ServiceState) -> str:
    """Whose session slots a request uses: its client address, and with a token set, the token it
    presented (a digest; any other request has been refused 401 before this)."""
    token = "" if state.settings.token is None else \
        hashlib.sha256(request.headers.get("authorization", "").encode()).hexdigest()[:16]
    return f"{token}@{request.client.host if request.client else ''}"


@router.post("/v1/sessions", response_model=schemas.SessionCreated, status_code=201, operation_id="create_session",
             responses=ERRORS | CREATED, openapi_extra=openapi_body(schemas.SessionCreate))
async def create_session(request: Request) -> Response:
    state: ServiceState = request.app.state.ffsm
    serving = await get_serving(state)
    body = await parse(request, schemas.SessionCreate)
    sessions, metrics = serving.sessions, state.metrics
    who = owner(request, state)
    plan: dict[str, Any] | None = None
    room: Reservation | None = None
    if body.controller == "dls-plan":
        if serving.planning is None:
            return error(422, ["body", "controller"], "this service flies no dls-plan sessions (FFSM_PLAN_SESSIONS "
                         "is off); expected 'policy'", "controller_unavailable")
        try:
            room = sessions.reserve(who)  # before the planning's cost, and held while it plans
        except SessionLimitReached as exc:
            return _limit(metrics, exc)
        try:
            planned = await serving.planning.session(serving.controller, body.plant_state(), body.target_position,
                                                     body.target_direction, body.joint_rates,
                                                     body.base_linear_velocity, body.base_angular_velocity)
        except BaseException:  # refused, the planner unavailable, or the client gone
            room.release()
            raise
        session = planned.session
        plan = asdict(planned.plan) | {"planning_s": planned.planning_s}
        metrics.plans += 1
        metrics.planning_s += planned.planning_s
    else:
        session = serving.controller.session(body.plant_state(), body.target_position, body.target_direction,
                                             body.joint_rates)
    entry = SessionEntry(session, BaseVelocities(body.base_linear_velocity, body.base_angular_velocity), owner=who)
    try:
        sid = sessions.create(entry, room)
    except SessionLimitReached as exc:
        return _limit(metrics, exc)
    metrics.sessions_created += 1
    metrics.active_sessions = len(sessions)
    return JSONResponse({"id": sid, "idle_timeout_s": sessions.idle_s, "controller": body.controller,
                         "model_id": str(session.controller.policy.model_id), "plan": plan}, status_code=201)


@router.post("/v1/sessions/{session_id}/step", response_model=schemas.StepResponse, operation_id="step_session",
             responses=ERRORS | NOT_FOUND | OVERLOADED, openapi_extra=openapi_body(schemas.StepRequest))
async def step_session(session_id: str, request: Request) -> Response:
    # Batched with the concurrent steps of other sessions (service.batching.SessionBatcher). The app
    # serves this path through service.hot, which calls step_reply as this route does.
    return await step_reply(request.app.state.ffsm, session_id, request.body, request.headers.get("content-type"))


async def step_reply(state: ServiceState, session_id: str, read: BodyReader, content_type: str | None) -> Response:
    """The answer to ``POST /v1/sessions/{session_id}/step`` with the body ``read`` gives (as
    :func:`service.routes.control.act_reply`, and 404 for an unknown or expired session)."""
    serving = await get_serving(state)
    body = await parse_body(read, content_type, schemas.StepRequest)
    entry = serving.sessions.get(session_id)
    if entry is None:
        return _not_found()
    try:
        out = await serving.steps.step(entry, body)
    except Overloaded as exc:
        return overloaded(state.metrics, exc)
    estimate = out.result.estimate
    if estimate is None:
        raise RuntimeError("a session step returned no estimate")
    return command(state.metrics, out.result.row(out.row), {"session_id": session_id, "step": out.steps,
                                                            "estimate": _estimate_row(estimate, out.row)})


@router.delete("/v1/sessions/{session_id}", status_code=204, operation_id="delete_session",
               responses=ERRORS | NOT_FOUND)
async def delete_session(session_id: str, sessions: SessionsDep, metrics: MetricsDep) -> Response:
    if not sessions.delete(session_id):
        return _not_found()
    metrics.active_sessions = len(sessions)
    return Response(status_code=204)


def _limit(metrics: Metrics, exc: SessionLimitReached) -> Response:
    metrics.sessions_refused += 1
    return error(429, ["body"], str(exc), "session_limit", {"Retry-After": str(exc.retry_after_s)})


def _not_found() -> Response:
    return error(404, ["path", "session_id"], "unknown or expired session", "not_found")


def _estimate_row(est: Estimate, i: int = 0) -> dict[str, Any]:
    """Run ``i`` of the estimate as JSON (a session of the API holds one run; a batched step, one per session)."""
    def row(x: np.ndarray) -> list[Any]:
        return list((x[i] if x.ndim == 2 else x).tolist())

    return {"joint_angles": row(est.state.joint_angles), "joint_std": row(est.joint_std),
            "base_position": row(est.state.base_position),
            "base_quaternion_wxyz": row(est.state.base_quaternion_wxyz),
            "rejected_joints": np.flatnonzero(row(est.rejected)).tolist(),
            "missing_joints": np.flatnonzero(row(est.missing)).tolist(),
            "joint_offset": None if est.joint_offset is None else row(est.joint_offset),
            "base_inertia_error": None if est.base_inertia_error is None else row(est.base_inertia_error),
            "attitude_refused": est.attitude_refused is not None and bool(np.atleast_1d(est.attitude_refused)[i])}
