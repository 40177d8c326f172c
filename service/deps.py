"""What the route handlers share, reached through ``Annotated`` dependencies (no closures).

The app keeps one :class:`ServiceState` in ``app.state.ffsm``; :class:`Serving` is the part that
exists once the lifespan has loaded the model. A handler that needs it asks for
:data:`ControllerDep`, :data:`BatcherDep` or :data:`SessionsDep` and gets ``503`` while the
model is not loaded. Every dependency is ``async def``: none of them blocks, so FastAPI calls
them on the event loop instead of a worker thread.

:class:`RequestGate` is the pure ASGI middleware in front of every route: with a token set it answers
``401`` to every request but the probes (``/healthz``, ``/readyz``) that lacks it, before anything reads
the body, matches a route or builds a redirect (the docs ``/openapi.json``, ``/docs``, ``/redoc`` and
unknown paths included); and it refuses a body that is not UTF-8 (or starts with a byte-order mark)
as it is read (:class:`BodyNotUTF8`, answered ``422`` by the app). :func:`require_token` checks the
same token again on the protected routers, which is what declares it in the OpenAPI schema.
"""

from __future__ import annotations

import codecs
import hmac
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from runtime import Controller
from service.batching import ActBatcher, SessionBatcher
from service.metrics import Metrics
from service.planning import Planning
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
    planning: Planning | None = None
    """Makes the ``dls-plan`` sessions (``None``: ``FFSM_PLAN_SESSIONS`` is off)."""


@dataclass
class ServiceState:
    """The state of one app (``app.state.ffsm``)."""

    settings: ServiceSettings
    metrics: Metrics
    serving: Serving | None = None
    """``None`` until the model is loaded."""
    ready_reason: str = "starting"
    """Why the service is not ready (empty when it is)."""
    ready_checked_at: float = -float("inf")
    """``time.monotonic()`` of the last readiness self-test (``/readyz`` answers from it in between)."""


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
    if token is None or not token_matches(given, token.encode()):
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, UNAUTHORIZED_DETAIL, headers={"WWW-Authenticate": "Bearer"})


UNAUTHORIZED_DETAIL = "missing or wrong bearer token"
PUBLIC_PATHS = frozenset({"/healthz", "/readyz"})
"""The only paths served without the token (orchestrators' probes)."""


def token_matches(given: bytes, token: bytes) -> bool:
    """The one token comparison (constant time in the token's content)."""
    return hmac.compare_digest(given, token)


def bearer(headers: list[tuple[bytes, bytes]]) -> bytes:
    """The credentials of ``Authorization: Bearer <credentials>`` (scheme case-insensitive), else ``b""``."""
    for name, value in headers:
        if name == b"authorization":
            scheme, _, credentials = value.partition(b" ")
            return credentials if scheme.lower() == b"bearer" else b""
    return b""


class BodyNotUTF8(ValueError):
    """A request body that is not UTF-8, or starts with a byte-order mark (JSON is UTF-8 without one, RFC 8259)."""


class RequestGate:
    """Pure ASGI middleware: the token before anything else, and UTF-8 bodies only (module docstring)."""

    def __init__(self, app: ASGIApp, token: str | None) -> None:
        self.app = app
        self.token = token.encode() if token else None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        refused = self.refusal(scope)
        if refused is not None:
            await refused(scope, receive, send)
            return
        await self.app(scope, utf8_only(receive), send)

    def refusal(self, scope: Scope) -> JSONResponse | None:
        """The ``401`` for an HTTP request that lacks the token (``None``: it may pass); the one check,
        which :mod:`service.hot` applies to its routes too."""
        if self.token is None or scope["path"] in PUBLIC_PATHS or token_matches(bearer(scope["headers"]), self.token):
            return None
        return JSONResponse({"detail": UNAUTHORIZED_DETAIL}, status.HTTP_401_UNAUTHORIZED,
                            headers={"WWW-Authenticate": "Bearer"})


def utf8_only(receive: Receive) -> Receive:
    """``receive`` that raises :class:`BodyNotUTF8` on a body chunk that breaks UTF-8, opens with a BOM or
    holds a NUL (which JSON text never does, and by which ``json.loads`` would detect UTF-16 or UTF-32)."""
    decoder = codecs.getincrementaldecoder("utf-8")()
    opened = False

    async def checked() -> Message:
        nonlocal opened
        message = await receive()
        if message["type"] == "http.request":
            try:
                text = decoder.decode(message.get("body", b""), final=not message.get("more_body", False))
            except UnicodeDecodeError as exc:
                raise BodyNotUTF8(f"expected UTF-8 JSON, the body is not UTF-8 ({exc.reason})") from None
            if not opened and text:
                opened = True
                if text[0] == "\ufeff":
                    raise BodyNotUTF8("expected UTF-8 JSON without a byte-order mark, the body starts with one")
            if "\x00" in text:  # never in JSON text; Python's json would read such bytes as UTF-16 or UTF-32
                raise BodyNotUTF8("expected UTF-8 JSON, the body holds NUL bytes (UTF-16 or UTF-32?)")
        return message

    return checked
