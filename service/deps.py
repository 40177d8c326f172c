"""What the route handlers share, reached through ``Annotated`` dependencies (no closures).

The app keeps one :class:`ServiceState` in ``app.state.ffsm``; :class:`Serving` is the part that
exists once the lifespan has loaded the model. A handler that needs it asks for
:data:`ControllerDep`, :data:`BatcherDep` or :data:`SessionsDep` and gets ``503`` while the
model is not loaded. Every dependency is ``async def``: none of them blocks, so FastAPI calls
them on the event loop instead of a worker thread.
"""

from __future__ import annotations

import hmac
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from runtime import Controller
from service.batching import ActBatcher, SessionBatcher
from service.metrics import Metrics
from service.sessions import SessionStore
from service.settings import ServiceSettings


@dataclass(frozen=True)
class Serving:
    """What the lifespan builds around the loaded model."""

    controller: Controller
    batcher: ActBatcher
    sessions: SessionStore
    steps: SessionBatcher
    """Batches the concurrent steps of sessions (sharing the batcher's load guard)."""


@dataclass
class ServiceState:
    """The state of one app (``app.state.ffsm``)."""

    settings: ServiceSettings
    metrics: Metrics
    serving: Serving | None = None
    """``None`` until the model is loaded."""
    ready_reason: str = "starting"
    """Why the service is not ready (empty when it is)."""


async def get_state(request: Request) -> ServiceState:
    state: ServiceState = request.app.state.ffsm
    return state


StateDep = Annotated[ServiceState, Depends(get_state)]


async def get_metrics(state: StateDep) -> Metrics:
    return state.metrics


MetricsDep = Annotated[Metrics, Depends(get_metrics)]


async def get_serving(state: StateDep) -> Serving:
    """The loaded model's controller, batcher and sessions; ``503`` before the model is loaded."""
    if state.serving is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "model not loaded")
    return state.serving


ServingDep = Annotated[Serving, Depends(get_serving)]


async def get_controller(serving: ServingDep) -> Controller:
    return serving.controller


async def get_batcher(serving: ServingDep) -> ActBatcher:
    return serving.batcher


async def get_sessions(serving: ServingDep) -> SessionStore:
    return serving.sessions


ControllerDep = Annotated[Controller, Depends(get_controller)]
BatcherDep = Annotated[ActBatcher, Depends(get_batcher)]
SessionsDep = Annotated[SessionStore, Depends(get_sessions)]

BEARER = HTTPBearer(auto_error=False, description="Required when FFSM_API_TOKEN is set.")


async def require_token(state: StateDep,
                        credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(BEARER)]) -> None:
    """``401`` unless ``Authorization: Bearer <FFSM_API_TOKEN>`` (compared in constant time).

    The app adds it to the protected routers only when a token is set, so that without one the
    schema declares no security (the server is loopback-only then)."""
    token = state.settings.token
    given = credentials.credentials.encode() if credentials is not None else b""
    if token is None or not hmac.compare_digest(given, token.encode()):
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "missing or wrong bearer token",
                            headers={"WWW-Authenticate": "Bearer"})
