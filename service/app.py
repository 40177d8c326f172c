"""The FastAPI app: the next safe joint velocities over HTTP.

Handlers that only compute are ``async def`` and run on the event loop (no thread-pool hop);
the model is loaded in the lifespan and a failure stops start-up. Validation errors are
422 with the field named and the input never echoed (so a NaN in the body cannot make the
error response itself fail); anything unexpected is a 500 without a traceback.
"""

from __future__ import annotations

import hmac
import json
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from fastapi import Depends, FastAPI, HTTPException, Request, status
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.exceptions import HTTPException as StarletteHTTPException

from plant.dynamics import PlantState
from runtime import Controller, ControlResult, Policy, PolicyLike, PolicyLoadError, RuntimeConfig, TargetOutsideDomain
from service import schemas
from service.batching import ActBatcher
from service.metrics import Metrics, MetricsMiddleware
from service.sessions import SessionLimitReached, SessionStore
from service.settings import ServiceSettings, get_settings

log = logging.getLogger("ffsm.service")

ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"model": schemas.ErrorBody, "description": "Missing or wrong bearer token."},
    413: {"model": schemas.ErrorBody, "description": "Body larger than the limit."},
    422: {"model": schemas.ErrorBody, "description": "Invalid input; the message names the field."},
}


_BEARER = HTTPBearer(auto_error=False, description="Required when FFSM_API_TOKEN is set.")


@dataclass
class ServiceState:
    settings: ServiceSettings
    metrics: Metrics
    controller: Controller | None = None
    sessions: SessionStore | None = None
    batcher: ActBatcher | None = None
    ready_reason: str = "starting"


def _error(status_code: int, loc: list[str | int], msg: str, kind: str) -> JSONResponse:
    return JSONResponse({"detail": [{"loc": loc, "msg": msg, "type": kind}]}, status_code=status_code)


def _dumps(body: dict[str, Any]) -> Response:
    return Response(json.dumps(body, separators=(",", ":")), media_type="application/json")


def create_app(settings: ServiceSettings | None = None, policy: PolicyLike | None = None,
               config: RuntimeConfig = RuntimeConfig()) -> FastAPI:
    """The app; ``policy`` (for tests and baselines) replaces loading ``settings.model_path``."""
    settings = settings or get_settings()
    metrics = Metrics()
    svc = ServiceState(settings, metrics)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        try:
            pol = policy if policy is not None else Policy(settings.model_path,
                                                           intra_op_threads=settings.intra_op_threads)
            svc.controller = Controller(pol, config)
            _self_test(svc.controller)
        except (PolicyLoadError, ValueError, RuntimeError) as exc:
            log.error("ffsm service: cannot start: %s", exc)
            raise RuntimeError(f"ffsm service: cannot start: {exc}") from None

        def expired(n: int) -> None:
            metrics.sessions_expired += n

        svc.batcher = ActBatcher(svc.controller, settings.act_max_batch)
        svc.sessions = SessionStore(settings.max_sessions, settings.session_idle_s, on_expire=expired)
        metrics.model = {"id": str(pol.model_id), "version": str(pol.version)}
        svc.ready_reason = ""
        log.info("ffsm service: serving model %s (%s)", pol.model_id, pol.version)
        yield
        svc.ready_reason = "shutting down"

    app = FastAPI(title="ffsm", version="1", lifespan=lifespan, max_body_size=settings.max_body_bytes,
                  description="Next safe joint velocities of a free-floating 7-DOF space manipulator "
                              "(DDPG policy behind a state estimator and a self-collision safety filter).")
    app.state.ffsm = svc
    app.add_middleware(MetricsMiddleware, metrics=metrics)
    token = settings.token.encode() if settings.token else None

    async def require_token(
        credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_BEARER)],
    ) -> None:
        given = credentials.credentials.encode() if credentials is not None else b""
        if token is None or not hmac.compare_digest(given, token):  # constant time
            raise HTTPException(status.HTTP_401_UNAUTHORIZED, "missing or wrong bearer token",
                                headers={"WWW-Authenticate": "Bearer"})

    # Without a token the schema declares no security (the server is loopback-only then).
    auth = [Depends(require_token)] if token is not None else []

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        items = [{"loc": [p if isinstance(p, int | str) else str(p) for p in e.get("loc", ())],
                  "msg": str(e.get("msg", "invalid")), "type": str(e.get("type", "value_error"))}
                 for e in exc.errors()]
        return JSONResponse({"detail": items}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> Response:
        if exc.status_code == 400:  # FastAPI's "error parsing the body" (e.g. not UTF-8): invalid input, 422
            return _error(422, ["body"], f"invalid request body: {exc.detail}", "body_invalid")
        return await http_exception_handler(request, exc)

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("ffsm service: unexpected error on %s %s", request.method, request.url.path)
        return JSONResponse({"detail": "internal error"}, status_code=500)

    def controller() -> Controller:
        if svc.controller is None:
            raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "model not loaded")
        return svc.controller

    def respond(result: ControlResult, extra: dict[str, Any] | None = None) -> Response:
        row = result.row()
        metrics.observe_safety(row["safety"]["active"])
        if extra:
            row.update(extra)
        return _dumps(row)

    # -- liveness and readiness (no token) ------------------------------------------------------
    @app.get("/healthz", response_model=schemas.Status, tags=["ops"])
    async def healthz() -> Response:
        return JSONResponse({"status": "ok"})

    @app.get("/readyz", response_model=schemas.Status, tags=["ops"],
             responses={503: {"model": schemas.Status, "description": "Model not loaded or self-test failed."}})
    async def readyz() -> Response:
        if svc.controller is None or svc.ready_reason:
            return JSONResponse({"status": "not ready", "reason": svc.ready_reason or "model not loaded"}, 503)
        try:
            _self_test(svc.controller)
        except Exception as exc:  # report, never raise
            return JSONResponse({"status": "not ready", "reason": f"self-test failed: {exc}"}, 503)
        return JSONResponse({"status": "ready", "model_id": str(svc.controller.policy.model_id)})

    # -- model and metrics ------------------------------------------------------------------------
    @app.get("/v1/model", response_model=schemas.ModelInfo, dependencies=auth, responses=ERRORS, tags=["model"])
    async def model_info() -> Any:
        pol = controller().policy
        if isinstance(pol, Policy):
            return pol.describe()
        return {"id": pol.model_id, "version": pol.version, "format_version": "n/a", "observation_layout": [],
                "action_limit": pol.action_limit, "dt": pol.dt, "target_domain": pol.target_domain.to_json()}

    @app.get("/metrics", response_class=PlainTextResponse, dependencies=auth, responses=ERRORS, tags=["ops"])
    async def metrics_text() -> PlainTextResponse:
        if svc.sessions is not None:
            svc.sessions.purge()
            metrics.active_sessions = len(svc.sessions)
        return PlainTextResponse(metrics.render(), media_type="text/plain; version=0.0.4")

    # -- the command --------------------------------------------------------------------------------
    @app.post("/v1/act", response_model=schemas.ActResponse, dependencies=auth, responses=ERRORS, tags=["control"],
              operation_id="act")
    async def act(body: schemas.ActRequest) -> Response:
        controller()
        assert svc.batcher is not None
        try:
            row = await svc.batcher.act(body)
        except TargetOutsideDomain as exc:
            return _target_error(exc)
        metrics.observe_safety(row["safety"]["active"])
        return _dumps(row)

    links = {"step": {"operationId": "step_session", "parameters": {"session_id": "$response.body#/id"}},
             "delete": {"operationId": "delete_session", "parameters": {"session_id": "$response.body#/id"}}}

    @app.post("/v1/sessions", response_model=schemas.SessionCreated, status_code=201, dependencies=auth,
              responses=ERRORS | {429: {"model": schemas.ErrorBody, "description": "Session limit reached."},
                                  201: {"description": "Session created.", "links": links}},
              tags=["sessions"], operation_id="create_session")
    async def create_session(body: schemas.SessionCreate) -> Response:
        ctl = controller()
        assert svc.sessions is not None
        state = PlantState(np.asarray(body.base_position), np.asarray(body.base_quaternion_wxyz),
                           np.asarray(body.joint_angles))
        try:
            session = ctl.session(state, body.target_position, body.target_direction, body.joint_rates)
        except TargetOutsideDomain as exc:
            return _target_error(exc)
        try:
            sid = svc.sessions.create(session, base_linear_velocity=body.base_linear_velocity,
                                      base_angular_velocity=body.base_angular_velocity)
        except SessionLimitReached as exc:
            return _error(429, ["body"], str(exc), "session_limit")
        metrics.sessions_created += 1
        metrics.active_sessions = len(svc.sessions)
        return JSONResponse({"id": sid, "idle_timeout_s": settings.session_idle_s}, status_code=201)

    @app.post("/v1/sessions/{session_id}/step", response_model=schemas.StepResponse, dependencies=auth,
              responses=ERRORS | {404: {"model": schemas.ErrorBody, "description": "Unknown or expired session."}},
              tags=["sessions"], operation_id="step_session")
    async def step_session(session_id: str, body: schemas.StepRequest) -> Response:
        controller()
        assert svc.sessions is not None
        entry = svc.sessions.get(session_id)
        if entry is None:
            return _error(404, ["path", "session_id"], "unknown or expired session", "not_found")
        vel = entry.extra
        if entry.session.steps == 0:  # the initial state's velocities, if any, serve the first step
            lin = body.base_linear_velocity if body.base_linear_velocity is not None else vel.get("base_linear_velocity")
            ang = body.base_angular_velocity if body.base_angular_velocity is not None else \
                vel.get("base_angular_velocity")
        else:
            lin, ang = body.base_linear_velocity, body.base_angular_velocity
        result = entry.session.step(body.joint_angles, None, body.base_quaternion_wxyz, body.base_position, lin, ang)
        est = result.estimate
        assert est is not None
        return respond(result, {
            "session_id": session_id, "step": int(entry.session.steps),
            "estimate": {
                "joint_angles": first(est.state.joint_angles), "joint_std": first(est.joint_std),
                "base_position": first(est.state.base_position),
                "base_quaternion_wxyz": first(est.state.base_quaternion_wxyz),
                "rejected_joints": np.flatnonzero(first(est.rejected)).tolist(),
                "missing_joints": np.flatnonzero(first(est.missing)).tolist(),
            },
        })

    @app.delete("/v1/sessions/{session_id}", status_code=204, dependencies=auth,
                responses=ERRORS | {404: {"model": schemas.ErrorBody, "description": "Unknown or expired session."}},
                tags=["sessions"], operation_id="delete_session")
    async def delete_session(session_id: str) -> Response:
        controller()
        assert svc.sessions is not None
        if not svc.sessions.delete(session_id):
            return _error(404, ["path", "session_id"], "unknown or expired session", "not_found")
        metrics.active_sessions = len(svc.sessions)
        return Response(status_code=204)

    return app


def first(x: np.ndarray) -> list[Any]:
    """Run 0 of a (possibly squeezed single-run) array as a list."""
    return np.atleast_2d(x)[0].tolist()  # type: ignore[no-any-return]


def _target_error(exc: TargetOutsideDomain) -> JSONResponse:
    msg = str(exc)
    field = "target_direction" if "target_position" not in msg else "target_position"
    return _error(422, ["body", field], msg, "target_outside_domain")


def _self_test(controller: Controller) -> None:
    """One command for the default target at a neutral state must come back finite."""
    state = PlantState(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0, 0.0]),
                       np.array([0.3, -0.3, 0.3, 0.9, 0.3, -0.3, 0.0]))
    result = controller.act(state)
    if result.joint_rates.shape != (7,) or not np.all(np.isfinite(result.joint_rates)):
        raise RuntimeError("self-test: the controller returned no finite command")


def app_from_env() -> FastAPI:
    """Factory for ``uvicorn --factory service.app:app_from_env`` (settings from ``FFSM_*``)."""
    return create_app(get_settings())
