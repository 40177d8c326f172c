"""The bodies the service sends besides the schemas' own: errors, and the one command emitter."""

from __future__ import annotations

from typing import Any

import orjson
from fastapi.responses import JSONResponse, Response

from service import schemas
from service.batching import Overloaded
from service.metrics import Metrics

ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"model": schemas.ErrorBody, "description": "Missing or wrong bearer token."},
    413: {"model": schemas.ErrorBody, "description": "Body larger than the limit."},
    422: {"model": schemas.ErrorBody, "description": "Invalid input; the message names the field."},
}
"""Error responses every protected operation declares."""

NOT_FOUND: dict[int | str, dict[str, Any]] = {404: {"model": schemas.ErrorBody, "description": "Unknown or expired session."}}

RETRY_AFTER = {"Retry-After": {"description": "Seconds after which a retry may succeed.", "schema": {"type": "integer"}}}
OVERLOADED: dict[int | str, dict[str, Any]] = {503: {
    "model": schemas.ErrorBody, "headers": RETRY_AFTER,
    "description": "Overloaded (the server is behind, the request is shed) or the model is not loaded."}}
"""What a batched operation (a command, a session step) declares besides :data:`ERRORS`."""


def error(status_code: int, loc: list[str | int], msg: str, kind: str,
          headers: dict[str, str] | None = None) -> JSONResponse:
    """``{"detail": [{"loc", "msg", "type"}]}``, the shape of FastAPI's validation errors."""
    return JSONResponse({"detail": [{"loc": loc, "msg": msg, "type": kind}]}, status_code=status_code, headers=headers)


def overloaded(metrics: Metrics, exc: Overloaded) -> JSONResponse:
    """503 with ``Retry-After`` for a shed request, counted in the metrics."""
    metrics.shed += 1
    return error(503, ["server"], str(exc), "overloaded", {"Retry-After": str(exc.retry_after_s)})


def command(metrics: Metrics, row: dict[str, Any], extra: dict[str, Any] | None = None) -> Response:
    """A command (:meth:`runtime.ControlResult.row`, plus ``extra``) as the response, counted in the
    metrics: the one path by which ``/v1/act`` and session steps answer. Encoded by orjson (≈ 2 µs for a
    session step's answer, where :func:`json.dumps` took ≈ 28 µs): the same numbers, each the shortest text
    that reads back to the same float (``1e-7`` where :mod:`json` wrote ``1e-07``); every value is finite
    (the runtime reports a non-finite proposal as a stop, with finite fields)."""
    metrics.observe_safety(row["safety"]["active"])
    body = row | extra if extra else row
    return Response(orjson.dumps(body), media_type="application/json")
