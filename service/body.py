"""The request bodies of the hot routes (``/v1/act``, sessions), parsed once from the raw bytes.

FastAPI's own body parameter decodes the JSON with :func:`json.loads`, then validates the Python
objects, and resolves the handler's dependencies on every request; on the hot routes that was most
of the ≈ 0.8 ms a request cost in-process. These routes take the :class:`starlette.requests.Request`
instead and call :func:`parse`: one :meth:`pydantic.BaseModel.model_validate_json` on the raw bytes
(the same strict schema, the same error types and locations, ``body`` first), and
:func:`openapi_body` declares the body in the OpenAPI schema as FastAPI would. The differences from
FastAPI's parsing, both deliberate: malformed JSON names what is wrong ("Invalid JSON: trailing comma
at line 1 column 34") where FastAPI said "JSON decode error"; a body that is not UTF-8 is refused as
it is read (:class:`service.deps.BodyNotUTF8`, the same ``body_not_utf8`` answer as elsewhere).
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import Any, TypeVar

from fastapi import Request
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ValidationError

from service.deps import BodyNotUTF8

M = TypeVar("M", bound=BaseModel)

NOT_AN_OBJECT = {"type": "model_attributes_type", "loc": ("body",),
                 "msg": "Input should be a valid dictionary or object to extract fields from"}
"""What FastAPI answers for a body that is not a JSON object (or not declared JSON): kept as it was."""


def _is_json(content_type: str | None) -> bool:
    if not content_type:
        return False
    media = content_type.split(";", 1)[0].strip().lower()
    return media == "application/json" or (media.startswith("application/") and media.endswith("+json"))


BodyReader = Callable[[], Awaitable[bytes]]
"""Reads the whole request body (:meth:`starlette.requests.Request.body`, or :mod:`service.hot`'s reader)."""


async def parse(request: Request, model: type[M]) -> M:
    """The body as ``model``; :class:`fastapi.exceptions.RequestValidationError` (the app's 422) otherwise."""
    return await parse_body(request.body, request.headers.get("content-type"), model)


async def parse_body(read: BodyReader, content_type: str | None, model: type[M]) -> M:
    """The body that ``read`` returns, declared as ``content_type``, as ``model``: :func:`parse` for a
    caller that holds no :class:`~starlette.requests.Request` (the hot routes of :mod:`service.hot`)."""
    try:
        raw = await read()
    except BodyNotUTF8 as exc:  # the gate's check as the body is read: the answer FastAPI's own parsing gives it
        raise RequestValidationError([{"type": "body_not_utf8", "loc": ("body",),
                                       "msg": f"invalid request body: {exc}"}]) from None
    if not _is_json(content_type):
        raise RequestValidationError([NOT_AN_OBJECT])
    try:
        return model.model_validate_json(raw)
    except ValidationError as exc:
        raise RequestValidationError([_in_body(e) for e in exc.errors(include_url=False, include_input=False)]
                                     ) from None


def _in_body(item: Any) -> dict[str, Any]:
    loc = tuple(item.get("loc", ()))
    if not loc and item.get("type") == "model_type":  # "[]", "null", "1": the same answer as FastAPI's
        return NOT_AN_OBJECT
    return {"type": item.get("type", "value_error"), "loc": ("body", *loc), "msg": item.get("msg", "invalid")}


def openapi_body(model: type[BaseModel]) -> dict[str, Any]:
    """``openapi_extra`` of a route that parses ``model`` itself: the required JSON body, as FastAPI declares
    it, with the models it nests written in place (they are no components of the document)."""
    schema = model.model_json_schema()
    defs = schema.pop("$defs", {})

    def inline(node: Any) -> Any:
        if isinstance(node, dict):
            ref = node.get("$ref", "")
            if ref.startswith("#/$defs/"):
                return inline(defs[ref.removeprefix("#/$defs/")]) | {k: inline(v) for k, v in node.items() if k != "$ref"}
            return {k: inline(v) for k, v in node.items()}
        return [inline(v) for v in node] if isinstance(node, list) else node

    return {"requestBody": {"required": True, "content": {"application/json": {"schema": inline(schema)}}}}
