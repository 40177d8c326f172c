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

The served model must fit inside the operator's pins (:class:`runtime.config.OperatorPins` from the
``FFSM_*`` settings): :func:`load_model` and :func:`check_pins` raise :class:`StartupRefused` with one
line naming the mismatch, which ``ffsm serve`` prints and, under ``uvicorn --factory``, uvicorn logs in
place of a traceback (:class:`StartupLine`). :class:`service.deps.RequestGate` checks the token before
any route, body or redirect; paths are matched exactly (no trailing-slash redirect, whose ``Location``
would be built from the client's ``Host`` header).
"""

from __future__ import annotations

import asyncio
import logging
import math
import sys
import time
from collections.abc import AsyncIterator, Callable
from contextlib import AbstractAsyncContextManager, asynccontextmanager
from dataclasses import replace
from typing import Any

from fastapi import Depends, FastAPI, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from plant import kernels
from runtime import Controller, ModelFile, Policy, PolicyLike, PolicyLoadError, RuntimeConfig, TargetOutsideDomain
from runtime.path_ranker import RankerLoadError
from service.batching import ActBatcher, LoadGuard, SessionBatcher
from service.deps import BodyNotUTF8, RequestGate, ServiceState, Serving, require_token
from service.hot import HotRoutes
from service.metrics import Metrics, MetricsMiddleware
from service.planning import PlannerUnavailable, Planning
from service.responses import error
from service.routes import control, ops, sessions
from service.sessions import SessionLimitReached, SessionStore
from service.settings import ServiceSettings, get_settings

log = logging.getLogger("ffsm.service")

DESCRIPTION = ("Next safe joint velocities of a free-floating 7-DOF space manipulator "
               "(DDPG policy behind a state estimator and a self-collision safety filter).")


def create_app(settings: ServiceSettings | None = None, policy: PolicyLike | None = None,
               config: RuntimeConfig = RuntimeConfig(), hot_routes: bool = True) -> ServiceApp:
    """The app; ``policy`` (for tests and baselines) replaces loading ``settings.model_file()``;
    ``hot_routes=False`` serves ``/v1/act`` and session steps through FastAPI's stack and routes, the
    reference that :mod:`service.hot` is held to."""
    settings = settings or get_settings()
    if settings.attitude_offset:
        config = replace(config, attitude_offset=True)
        if settings.attitude_inertia_std is not None:
            config = replace(config, attitude_inertia_prior_std=settings.attitude_inertia_std)
        if settings.attitude_offset_limit_deg is not None:
            config = replace(config, attitude_offset_limit=math.radians(settings.attitude_offset_limit_deg))
    state = ServiceState(settings, Metrics())
    app = ServiceApp(title="ffsm", version="1", description=DESCRIPTION, max_body_size=settings.max_body_bytes,
                     lifespan=_lifespan(state, policy, config), redirect_slashes=False)
    app.state.ffsm = state
    gate = RequestGate(app, token=settings.token)  # the hot routes' check; the middleware below is the same
    if hot_routes:
        app.hot = HotRoutes(state, gate, HANDLERS, settings.max_body_bytes)
    app.add_middleware(RequestGate, token=settings.token)
    app.add_middleware(MetricsMiddleware, metrics=state.metrics)
    app.add_middleware(StartupLine)
    for exc_class, handler in HANDLERS.items():
        app.exception_handler(exc_class)(handler)
    # Without a token the schema declares no security (the server is loopback-only then).
    auth = [Depends(require_token)] if settings.token else []
    app.include_router(ops.probes)
    app.include_router(control.router, dependencies=auth)
    app.include_router(ops.router, dependencies=auth)
    app.include_router(sessions.router, dependencies=auth)
    return app


class ServiceApp(FastAPI):
    """FastAPI with the two hot routes (``POST /v1/act``, session steps) served in front of its stack
    (:class:`service.hot.HotRoutes`, when ``hot`` is set); every other request goes through FastAPI."""

    hot: HotRoutes | None = None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        hot = self.hot
        if hot is not None:
            route = hot.match(scope)
            if route is not None:
                scope["app"] = self
                await hot.serve(scope, receive, send, *route)
                return
        await super().__call__(scope, receive, send)


class StartupRefused(RuntimeError):
    """The service cannot start; the message is the one line that says why."""


class ModelFileRefused(StartupRefused):
    """The model file itself is missing, not a regular file or not a loadable policy."""


def load_model(settings: ServiceSettings) -> tuple[ModelFile, Policy]:
    """The served model file and its policy, checked against the pins; :class:`StartupRefused` otherwise."""
    try:
        model = settings.model_file()
        policy = Policy(model.path, intra_op_threads=settings.intra_op_threads)
    except PolicyLoadError as exc:
        raise ModelFileRefused(str(exc)) from None
    check_pins(settings, policy)
    return model, policy


def load_planning(settings: ServiceSettings) -> Planning | None:
    """The ``dls-plan`` sessions' planner (``None`` where ``FFSM_PLAN_SESSIONS`` is off), its path ranker
    loaded and checked; :class:`StartupRefused` naming ``FFSM_PLAN_RANKER`` where it cannot be."""
    if not settings.plan_sessions:
        return None
    try:
        return Planning(settings.plan_config(), settings.plan_workers, settings.plan_processes,
                        settings.plan_queue)
    except RankerLoadError as exc:
        raise StartupRefused(f"FFSM_PLAN_RANKER ({settings.plan_ranker!r}): {exc} (or FFSM_PLAN_RANKER=none for "
                             "random proposals, FFSM_PLAN_SESSIONS=false for no dls-plan sessions)") from None


PIN_FLAGS = {"joint_rate_limit": "--joint-rate-limit", "control_dt": "--control-dt",
             "target_domain": "--target-domain", "model_sha256": "--model-sha256"}
"""The ``ffsm serve`` flag of each pin (also ``FFSM_<NAME>``)."""


def check_pins(settings: ServiceSettings, policy: PolicyLike) -> None:
    """:class:`StartupRefused` naming each pin (``FFSM_<NAME>`` / its flag) that ``policy`` does not fit."""
    mismatches = settings.pins().mismatches(policy)
    if mismatches:
        named = []
        for clause in mismatches:
            pin, _, why = clause.partition(": ")
            named.append(f"FFSM_{pin.upper()} ({PIN_FLAGS[pin]}): {why}")
        raise StartupRefused(f"model {policy.model_id[:12]} does not fit the operator's pins: {'; '.join(named)}")


def _lifespan(state: ServiceState, policy: PolicyLike | None,
              config: RuntimeConfig) -> Callable[[FastAPI], AbstractAsyncContextManager[None]]:
    """Load the model (or take ``policy``), check it against the pins, self-test it and build
    :class:`Serving`; refuse to start otherwise (:class:`StartupRefused`)."""
    settings, metrics = state.settings, state.metrics

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        warm = kernels.warm_up()  # compile or load the plant's kernels before /readyz can say ready
        log.info("ffsm service: plant kernels ready in %.2f s (%s cache)", warm["seconds"], warm["cache"])
        try:
            if policy is None:
                model, pol = load_model(settings)
                chosen: PolicyLike = pol
            else:
                model, chosen = None, policy
                check_pins(settings, chosen)
            controller = Controller(chosen, settings.pins().runtime_config(chosen, config))
            ops.self_test(controller)
            planning = load_planning(settings)
        except (StartupRefused, ValueError, RuntimeError) as exc:
            raise StartupRefused(f"ffsm service: cannot start: {' '.join(str(exc).split())}") from None

        def expired(n: int) -> None:
            metrics.sessions_expired += n

        guard = LoadGuard(settings.overload_busy, retry_after_s=settings.overload_retry_after_s)
        state.serving = Serving(controller, ActBatcher(controller, settings.act_max_batch, guard),
                                SessionStore(settings.max_sessions, settings.session_idle_s, on_expire=expired,
                                             max_per_owner=settings.max_sessions_per_client),
                                SessionBatcher(settings.session_max_batch, guard), planning)
        metrics.model = {"id": str(chosen.model_id), "version": str(chosen.version)}
        state.ready_reason, state.ready_checked_at = "", time.monotonic()
        log.info("ffsm service: serving %s, version %s (rate box %g rad/s, dt %g s)",
                 model.describe() if model else f"model {chosen.model_id}", chosen.version,
                 controller.safety.rate_limit, controller.dt)
        switch = sys.getswitchinterval()
        if planning is not None:
            if planning.processes:
                try:
                    await asyncio.to_thread(planning.start)
                except (OSError, RuntimeError) as exc:
                    raise StartupRefused(f"ffsm service: cannot start: the planning worker processes did not start "
                                         f"({exc}); FFSM_PLAN_PROCESSES=false plans in threads") from None
            else:  # a planning thread holds the GIL for up to this long before the event loop gets it back
                sys.setswitchinterval(settings.plan_switch_interval_s)
            log.info("ffsm service: dls-plan sessions by %s, %d + %d plans per run, %d at once in %s",
                     planning.model_id[:21], planning.config.seeds, planning.config.via_seeds, planning.workers,
                     "processes" if planning.processes else "threads")
        try:
            yield
        finally:
            state.ready_reason = "shutting down"
            sys.setswitchinterval(switch)
            if planning is not None:
                await asyncio.to_thread(planning.close)

    return lifespan


class StartupLine:
    """Pure ASGI middleware: a lifespan that fails with :class:`StartupRefused` reports its one line to
    the server (uvicorn logs the message of ``lifespan.startup.failed``), not Starlette's traceback."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "lifespan":
            await self.app(scope, receive, send)
            return

        async def clean_send(message: Message) -> None:
            refused = sys.exc_info()[1]  # Starlette sends startup.failed from inside its except block
            if message["type"] == "lifespan.startup.failed" and isinstance(refused, StartupRefused):
                message = {**message, "message": str(refused)}
            await send(message)

        try:
            await self.app(scope, receive, clean_send)
        except StartupRefused:
            return  # reported through lifespan.startup.failed; the server stops


async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    """422 with each error's location, message and type; never the input (it may hold a NaN)."""
    items = [{"loc": [p if isinstance(p, int | str) else str(p) for p in e.get("loc", ())],
              "msg": str(e.get("msg", "invalid")), "type": str(e.get("type", "value_error"))}
             for e in exc.errors()]
    return JSONResponse({"detail": items}, status_code=422)


async def http_error(request: Request, exc: StarletteHTTPException) -> Response:
    if exc.status_code == 400:  # FastAPI's "error parsing the body": invalid input, 422
        if isinstance(exc.__cause__, BodyNotUTF8):
            return error(422, ["body"], f"invalid request body: {exc.__cause__}", "body_not_utf8")
        return error(422, ["body"], f"invalid request body: {exc.detail}", "body_invalid")
    return await http_exception_handler(request, exc)


async def target_outside_domain(request: Request, exc: TargetOutsideDomain) -> Response:
    return error(422, ["body", exc.field], str(exc), "target_outside_domain")


async def session_limit(request: Request, exc: SessionLimitReached) -> Response:
    return error(429, ["body"], str(exc), "session_limit")


async def invalid_input(request: Request, exc: ValueError) -> Response:
    """A ``ValueError`` of the runtime (its contract for input it refuses, naming the argument) is the
    client's input, never a 500: ``422`` with the runtime's message."""
    return error(422, ["body"], " ".join(str(exc).split()), "value_error")


async def planner_unavailable(request: Request, exc: PlannerUnavailable) -> Response:
    request.app.state.ffsm.metrics.plans_refused[exc.kind] += 1
    return error(503, ["server"], str(exc), exc.kind, {"Retry-After": str(exc.retry_after_s)})


async def unexpected(request: Request, exc: Exception) -> JSONResponse:
    log.exception("ffsm service: unexpected error on %s %s", request.method, request.url.path)
    return JSONResponse({"detail": "internal error"}, status_code=500)


HANDLERS: dict[type[Exception], Callable[..., Any]] = {
    RequestValidationError: validation_error, StarletteHTTPException: http_error,
    TargetOutsideDomain: target_outside_domain, SessionLimitReached: session_limit, PlannerUnavailable: planner_unavailable,
    ValueError: invalid_input,
    Exception: unexpected}
"""Error handlers by exception class (Starlette picks the most specific one)."""


def app_from_env() -> FastAPI:
    """Factory for ``uvicorn --factory service.app:app_from_env`` (settings from ``FFSM_*``)."""
    return create_app(get_settings())
