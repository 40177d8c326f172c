"""The FastAPI app: the next safe joint velocities over HTTP.

:func:`create_app` is the factory: it builds the :class:`service.deps.ServiceState`, registers
the error handlers and includes the routers of :mod:`service.routes` (``ops``, ``control``,
``sessions``); the handlers reach the shared state through the dependencies of
:mod:`service.deps`. Handlers that only compute are ``async def`` and run on the event loop (no
thread-pool hop); the lifespan compiles (or loads from the cache) the plant's kernels
(:func:`plant.kernels.warm_up`) and loads the model, so ``/readyz`` is never ready on a cold
kernel, and a failure stops start-up. Validation
errors are 422 with the field named and the input never echoed (so a NaN in the body cannot make
the error response itself fail); anything unexpected is a 500 without a traceback.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator, Callable
from contextlib import AbstractAsyncContextManager, asynccontextmanager
from typing import Any

from fastapi import Depends, FastAPI, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from plant import kernels
from runtime import Controller, Policy, PolicyLike, PolicyLoadError, RuntimeConfig, TargetOutsideDomain
from service.batching import ActBatcher, LoadGuard, SessionBatcher
from service.deps import ServiceState, Serving, require_token
from service.metrics import Metrics, MetricsMiddleware
from service.responses import error
from service.routes import control, ops, sessions
from service.sessions import SessionLimitReached, SessionStore
from service.settings import ServiceSettings, get_settings

log = logging.getLogger("ffsm.service")

DESCRIPTION = ("Next safe joint velocities of a free-floating 7-DOF space manipulator "
               "(DDPG policy behind a state estimator and a self-collision safety filter).")


def create_app(settings: ServiceSettings | None = None, policy: PolicyLike | None = None,
               config: RuntimeConfig = RuntimeConfig()) -> FastAPI:
    """The app; ``policy`` (for tests and baselines) replaces loading ``settings.model_file()``."""
    settings = settings or get_settings()
    state = ServiceState(settings, Metrics())
    app = FastAPI(title="ffsm", version="1", description=DESCRIPTION, max_body_size=settings.max_body_bytes,
                  lifespan=_lifespan(state, policy, config))
    app.state.ffsm = state
    app.add_middleware(MetricsMiddleware, metrics=state.metrics)
    for exc_class, handler in HANDLERS.items():
        app.exception_handler(exc_class)(handler)
    # Without a token the schema declares no security (the server is loopback-only then).
    auth = [Depends(require_token)] if settings.token else []
    app.include_router(ops.probes)
    app.include_router(control.router, dependencies=auth)
    app.include_router(ops.router, dependencies=auth)
    app.include_router(sessions.router, dependencies=auth)
    return app


def _lifespan(state: ServiceState, policy: PolicyLike | None,
              config: RuntimeConfig) -> Callable[[FastAPI], AbstractAsyncContextManager[None]]:
    """Load the model (or take ``policy``), self-test it and build :class:`Serving`; refuse to start otherwise."""
    settings, metrics = state.settings, state.metrics

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        warm = kernels.warm_up()  # compile or load the plant's kernels before /readyz can say ready
        log.info("ffsm service: plant kernels ready in %.2f s (%s cache)", warm["seconds"], warm["cache"])
        try:
            if policy is None:
                model = settings.model_file()
                pol: PolicyLike = Policy(model.path, intra_op_threads=settings.intra_op_threads)
            else:
                model, pol = None, policy
            controller = Controller(pol, config)
            ops.self_test(controller)
        except (PolicyLoadError, ValueError, RuntimeError) as exc:
            log.error("ffsm service: cannot start: %s", exc)
            raise RuntimeError(f"ffsm service: cannot start: {exc}") from None

        def expired(n: int) -> None:
            metrics.sessions_expired += n

        guard = LoadGuard(settings.overload_busy, retry_after_s=settings.overload_retry_after_s)
        state.serving = Serving(controller, ActBatcher(controller, settings.act_max_batch, guard),
                                SessionStore(settings.max_sessions, settings.session_idle_s, on_expire=expired,
                                             max_per_owner=settings.max_sessions_per_client),
                                SessionBatcher(settings.session_max_batch, guard))
        metrics.model = {"id": str(pol.model_id), "version": str(pol.version)}
        state.ready_reason = ""
        log.info("ffsm service: serving %s, version %s", model.describe() if model else f"model {pol.model_id}",
                 pol.version)
        yield
        state.ready_reason = "shutting down"

    return lifespan


async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    """422 with each error's location, message and type; never the input (it may hold a NaN)."""
    items = [{"loc": [p if isinstance(p, int | str) else str(p) for p in e.get("loc", ())],
              "msg": str(e.get("msg", "invalid")), "type": str(e.get("type", "value_error"))}
             for e in exc.errors()]
    return JSONResponse({"detail": items}, status_code=422)


async def http_error(request: Request, exc: StarletteHTTPException) -> Response:
    if exc.status_code == 400:  # FastAPI's "error parsing the body" (e.g. not UTF-8): invalid input, 422
        return error(422, ["body"], f"invalid request body: {exc.detail}", "body_invalid")
    return await http_exception_handler(request, exc)


async def target_outside_domain(request: Request, exc: TargetOutsideDomain) -> Response:
    return error(422, ["body", exc.field], str(exc), "target_outside_domain")


async def session_limit(request: Request, exc: SessionLimitReached) -> Response:
    return error(429, ["body"], str(exc), "session_limit")


async def unexpected(request: Request, exc: Exception) -> JSONResponse:
    log.exception("ffsm service: unexpected error on %s %s", request.method, request.url.path)
    return JSONResponse({"detail": "internal error"}, status_code=500)


HANDLERS: dict[type[Exception], Callable[..., Any]] = {
    RequestValidationError: validation_error, StarletteHTTPException: http_error,
    TargetOutsideDomain: target_outside_domain, SessionLimitReached: session_limit, Exception: unexpected}
"""Error handlers by exception class (Starlette picks the most specific one)."""


def app_from_env() -> FastAPI:
    """Factory for ``uvicorn --factory service.app:app_from_env`` (settings from ``FFSM_*``)."""
    return create_app(get_settings())
