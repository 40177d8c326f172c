"""Stateful sessions: create, step, delete (the estimator is kept between steps)."""

from __future__ import annotations

from typing import Any

import numpy as np
from fastapi import APIRouter
from fastapi.responses import JSONResponse, Response

from runtime import Estimate
from service import schemas
from service.deps import ControllerDep, MetricsDep, SessionsDep
from service.responses import ERRORS, NOT_FOUND, command, error
from service.sessions import BaseVelocities, SessionEntry

router = APIRouter(tags=["sessions"])

LINKS = {"step": {"operationId": "step_session", "parameters": {"session_id": "$response.body#/id"}},
         "delete": {"operationId": "delete_session", "parameters": {"session_id": "$response.body#/id"}}}
"""OpenAPI links: a created session's id feeds step and delete (schemathesis follows them)."""
CREATED: dict[int | str, dict[str, Any]] = {
    429: {"model": schemas.ErrorBody, "description": "Session limit reached."},
    201: {"description": "Session created.", "links": LINKS}}

@router.post("/v1/sessions", response_model=schemas.SessionCreated, status_code=201, operation_id="create_session",
             responses=ERRORS | CREATED)
async def create_session(body: schemas.SessionCreate, controller: ControllerDep, sessions: SessionsDep,
                         metrics: MetricsDep) -> Response:
    session = controller.session(body.plant_state(), body.target_position, body.target_direction, body.joint_rates)
    sid = sessions.create(SessionEntry(session, BaseVelocities(body.base_linear_velocity, body.base_angular_velocity)))
    metrics.sessions_created += 1
    metrics.active_sessions = len(sessions)
    return JSONResponse({"id": sid, "idle_timeout_s": sessions.idle_s}, status_code=201)


@router.post("/v1/sessions/{session_id}/step", response_model=schemas.StepResponse, operation_id="step_session",
             responses=ERRORS | NOT_FOUND)
async def step_session(session_id: str, body: schemas.StepRequest, sessions: SessionsDep,
                       metrics: MetricsDep) -> Response:
    entry = sessions.get(session_id)
    if entry is None:
        return _not_found()
    velocities = entry.step_velocities(BaseVelocities(body.base_linear_velocity, body.base_angular_velocity))
    cam = body.target_in_ee
    result = entry.session.step(joint_angles=body.joint_angles, base_quaternion_wxyz=body.base_quaternion_wxyz,
                                base_position=body.base_position, base_linear_velocity=velocities.linear,
                                base_angular_velocity=velocities.angular,
                                target_position_E=None if cam is None else cam.position,
                                target_direction_E=None if cam is None else cam.direction,
                                camera_std=None if cam is None else _camera_std(entry, cam))
    if result.estimate is None:
        raise RuntimeError("a session step returned no estimate")
    return command(metrics, result.row(), {"session_id": session_id, "step": int(entry.session.steps),
                                           "estimate": _estimate_row(result.estimate)})


@router.delete("/v1/sessions/{session_id}", status_code=204, operation_id="delete_session",
               responses=ERRORS | NOT_FOUND)
async def delete_session(session_id: str, sessions: SessionsDep, metrics: MetricsDep) -> Response:
    if not sessions.delete(session_id):
        return _not_found()
    metrics.active_sessions = len(sessions)
    return Response(status_code=204)


def _not_found() -> Response:
    return error(404, ["path", "session_id"], "unknown or expired session", "not_found")


def _camera_std(entry: SessionEntry, cam: schemas.TargetInEE) -> list[float]:
    """The camera's noise ``[m, rad]``: the request's where given, else the runtime's."""
    cfg = entry.session.controller.config
    return [cfg.camera_position_std if cam.position_std is None else cam.position_std,
            cfg.camera_direction_std if cam.direction_std is None else cam.direction_std]


def _estimate_row(est: Estimate) -> dict[str, Any]:
    """Run 0 of the estimate as JSON (a session of the API holds one run)."""
    def first(x: np.ndarray) -> list[Any]:
        return list(np.atleast_2d(x)[0].tolist())

    return {"joint_angles": first(est.state.joint_angles), "joint_std": first(est.joint_std),
            "base_position": first(est.state.base_position),
            "base_quaternion_wxyz": first(est.state.base_quaternion_wxyz),
            "rejected_joints": np.flatnonzero(first(est.rejected)).tolist(),
            "missing_joints": np.flatnonzero(first(est.missing)).tolist(),
            "joint_offset": None if est.joint_offset is None else first(est.joint_offset)}
