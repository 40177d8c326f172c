"""The two hot routes, ``POST /v1/act`` and ``POST /v1/sessions/{session_id}/step``, served in front of
FastAPI's middleware stack and router.

An operator calls one of these every control step. Around a controller call of ≈ 100 µs, FastAPI's
stack (the server-error, telemetry and body-limit middleware, ours, the exception middleware, the
router's match over every route, the endpoint machinery) cost ≈ 200 µs of CPU more per request
(``python bench/bench_service.py in-process``). :class:`HotRoutes` does for these two routes what the
stack does, in the same order and with the same answers, and calls the same reply functions as their
FastAPI routes (:func:`service.routes.control.act_reply`, :func:`service.routes.sessions.step_reply`):

1. the body limit first, as FastAPI's body-limit middleware is outermost: a ``Content-Length`` over
   ``FFSM_MAX_BODY_BYTES`` is ``413 Content Too Large`` (plain text) whatever else the request holds;
2. the token (:meth:`service.deps.RequestGate.refusal`, the one check: ``401``);
3. the reply function, reading the body through the limit (``413`` in JSON once the bytes read pass it) and the
   UTF-8 check (:func:`service.deps.utf8_only`: ``422``); an exception goes to the app's handler for its
   class, the most specific one as Starlette's exception middleware picks it (``422``, ``429``, and
   ``500`` without a traceback for anything unexpected);
4. the request counted in :class:`service.metrics.Metrics` under the route's template.

The FastAPI routes of the same paths stay: they declare the operations in the OpenAPI schema, and they
are the reference that the tests hold this path to (the same status, headers and body for the same
requests, good and bad); ``create_app(hot_routes=False)`` serves through them. Deliberate difference: a
client that disconnects before its body has arrived gets no answer and no log line (FastAPI's path logs
it as an unexpected error and sends a 500 nobody reads).
"""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable
from typing import Any

from starlette.exceptions import HTTPException
from starlette.requests import ClientDisconnect, Request
from starlette.responses import PlainTextResponse, Response
from starlette.types import Message, Receive, Scope, Send

from service.deps import RequestGate, ServiceState, utf8_only
from service.routes.control import act_reply
from service.routes.sessions import step_reply

ACT_ROUTE = "/v1/act"
STEP_ROUTE = "/v1/sessions/{session_id}/step"
"""The routes' templates (the metrics label them so, as FastAPI's routes are labelled)."""
_SESSIONS, _STEP = "/v1/sessions/", "/step"

Handler = Callable[[Request, Any], Awaitable[Response]]


TOO_LARGE = "Content Too Large"


def _too_large() -> Response:
    """FastAPI's answer to a ``Content-Length`` over the limit (plain text; a body that grows past the limit
    as it is read raises ``HTTPException(413)``, which the app's handler answers in JSON)."""
    return PlainTextResponse(TOO_LARGE, status_code=413)


class HotRoutes:
    """Serves the hot routes of one app (module docstring); :meth:`match` says which requests are theirs."""

    def __init__(self, state: ServiceState, gate: RequestGate, handlers: dict[type[Exception], Handler],
                 max_body_bytes: int) -> None:
        self.state = state
        self.gate = gate
        self.handlers = handlers
        self.max_body_bytes = max_body_bytes

    @staticmethod
    def match(scope: Scope) -> tuple[str, str] | None:
        """``(route template, session id or "")`` of a hot request; ``None`` for any other request."""
        if scope["type"] != "http" or scope["method"] != "POST":
            return None
        path: str = scope["path"]
        if path == ACT_ROUTE:
            return ACT_ROUTE, ""
        if path.startswith(_SESSIONS) and path.endswith(_STEP):
            session_id = path[len(_SESSIONS):-len(_STEP)]
            if session_id and "/" not in session_id:  # FastAPI's {session_id}: one non-empty segment
                return STEP_ROUTE, session_id
        return None

    async def serve(self, scope: Scope, receive: Receive, send: Send, route: str, session_id: str) -> None:
        """Answer the hot request ``scope`` (as :meth:`match` found it)."""
        start = time.perf_counter()
        content_type, content_length = _content_headers(scope["headers"])
        try:
            if content_length is not None and content_length > self.max_body_bytes:
                response = _too_large()
            else:
                refused = self.gate.refusal(scope)
                response = refused if refused is not None else \
                    await self._reply(scope, receive, route, session_id, content_type)
        except ClientDisconnect:
            return  # the client went away before its body arrived: nobody to answer
        await response(scope, receive, send)
        label = route if response.status_code != 401 else "unmatched"  # as FastAPI's path counts a refusal
        self.state.metrics.observe_request(label, "POST", response.status_code, time.perf_counter() - start)

    async def _reply(self, scope: Scope, receive: Receive, route: str, session_id: str,
                     content_type: str | None) -> Response:
        read = self._reader(utf8_only(self._limited(receive)))
        try:
            if route == ACT_ROUTE:
                return await act_reply(self.state, read, content_type)
            return await step_reply(self.state, session_id, read, content_type)
        except ClientDisconnect:
            raise
        except Exception as exc:
            return await self._handler(exc)(Request(scope), exc)

    def _handler(self, exc: Exception) -> Handler:
        """The app's handler for ``exc``: the one registered for the nearest class in its MRO."""
        for cls in type(exc).__mro__:
            handler = self.handlers.get(cls)
            if handler is not None:
                return handler
        raise exc  # no handler, not even for Exception: as FastAPI, let the server see it

    def _limited(self, receive: Receive) -> Receive:
        """``receive`` that raises ``HTTPException(413)`` once the body's bytes pass the limit."""
        total = 0

        async def limited() -> Message:
            nonlocal total
            message = await receive()
            if message["type"] == "http.request":
                total += len(message.get("body", b""))
                if total > self.max_body_bytes:
                    raise HTTPException(413, TOO_LARGE)
            return message

        return limited

    @staticmethod
    def _reader(receive: Receive) -> Callable[[], Awaitable[bytes]]:
        """The whole body from ``receive`` (:class:`ClientDisconnect` if the client leaves first)."""

        async def read() -> bytes:
            chunks = []
            while True:
                message = await receive()
                if message["type"] == "http.disconnect":
                    raise ClientDisconnect()
                chunks.append(message.get("body", b""))
                if not message.get("more_body", False):
                    return chunks[0] if len(chunks) == 1 else b"".join(chunks)

        return read


def _content_headers(headers: list[tuple[bytes, bytes]]) -> tuple[str | None, int | None]:
    """The first ``Content-Type`` (decoded as Starlette does, latin-1) and ``Content-Length`` (``None`` if
    absent or not an integer, as FastAPI's body limit reads it)."""
    content_type: str | None = None
    content_length: int | None = None
    seen_type = seen_length = False
    for name, value in headers:
        if name == b"content-type" and not seen_type:
            content_type, seen_type = value.decode("latin-1"), True
        elif name == b"content-length" and not seen_length:
            seen_length = True
            try:
                content_length = int(value)
            except ValueError:
                content_length = None
    return content_type, content_length
