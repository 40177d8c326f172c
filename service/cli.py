"""``ffsm serve``: run the HTTP service with uvicorn (heavy imports inside the handler)."""

from __future__ import annotations

import argparse
import os
import socket
import sys
from typing import Any

from ffsm.args import CommandError, Parser, naming, port, print_error

# The settings ``ffsm serve`` sets from a flag; every other one is only an FFSM_<NAME> variable.
_FLAGS = {"host": "--host", "port": "--port", "model_path": "--model", "allow_insecure_bind": "--allow-insecure-bind",
          "log_level": "--log-level"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default=None, help="bind address (default FFSM_HOST or 127.0.0.1)")
    parser.add_argument("--port", type=port, default=None, help="TCP port, 1..65535 (default FFSM_PORT or 8000)")
    parser.add_argument("--model", default=None, help="ONNX policy (default FFSM_MODEL_PATH, else ./models/policy.onnx "
                        "if present, else the shipped model)")
    parser.add_argument("--allow-insecure-bind", action="store_true", default=None,
                        help="allow a non-loopback address without FFSM_API_TOKEN")
    parser.add_argument("--log-level", default=None, help="uvicorn log level (default FFSM_LOG_LEVEL or info)")


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = sub.add_parser("serve", help="serve the policy over HTTP (FastAPI + uvicorn)",
                            description="Serve POST /v1/act, sessions, /healthz, /readyz, /v1/model, /metrics.")
    add_arguments(parser)
    parser.set_defaults(func=serve)


def serve(args: argparse.Namespace) -> int:
    """Check the settings and the model, then run uvicorn; returns a non-zero code on a bad start."""
    from pydantic import ValidationError

    from runtime import Policy, PolicyLoadError, resolve_model
    from service.settings import ServiceSettings, is_loopback

    overrides = {k: v for k, v in (("host", args.host), ("port", args.port), ("model_path", args.model),
                                   ("allow_insecure_bind", args.allow_insecure_bind),
                                   ("log_level", args.log_level)) if v is not None}
    try:
        settings = ServiceSettings(**overrides)
    except ValidationError as exc:
        return print_error("serve", _one_line(exc.errors(), overrides))
    if not settings.token and not is_loopback(settings.host) and not settings.allow_insecure_bind:
        print(f"ffsm serve: error: refusing to bind {settings.host} without FFSM_API_TOKEN; set a token, bind "
              "127.0.0.1, or pass --allow-insecure-bind (FFSM_ALLOW_INSECURE_BIND=1)", file=sys.stderr)
        return 2
    try:
        _check_bind(settings.host, settings.port)
    except CommandError as exc:
        return print_error("serve", str(exc))
    try:
        model = resolve_model(args.model)
        Policy(model.path, intra_op_threads=settings.intra_op_threads)
    except PolicyLoadError as exc:
        return print_error("serve", naming("--model", args.model, str(exc)))
    print(f"ffsm serve: {model.describe()}", file=sys.stderr, flush=True)

    import logging

    import uvicorn

    from service.app import create_app

    level = "DEBUG" if settings.log_level == "trace" else settings.log_level.upper()
    logging.basicConfig(level=level, format="%(levelname)s:     %(name)s: %(message)s")

    app = create_app(settings)
    config = uvicorn.Config(app, host=settings.host, port=settings.port, log_level=settings.log_level,
                            access_log=False, server_header=False, lifespan="on")
    server = uvicorn.Server(config)
    server.run()
    return 0 if server.started else 3


def _one_line(errors: Any, overrides: dict[str, Any]) -> str:
    """Pydantic's validation errors as one line, each naming the flag or variable that set it."""
    parts = []
    for err in errors:
        name = str(err["loc"][0]) if err["loc"] else "settings"
        where = _FLAGS[name] if name in overrides else f"FFSM_{name.upper()}"
        got = "" if name == "api_token" else f", got {err['input']!r}"  # never echo a secret
        parts.append(f"{where}: {err['msg'].lower()}{got}")
    return "; ".join(parts)


def _check_bind(host: str, port_number: int) -> None:
    """``CommandError`` naming ``--host``/``--port`` when nothing can listen on ``host:port``."""
    try:
        infos = socket.getaddrinfo(host, port_number, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise CommandError(f"--host: expected an address of this machine, cannot resolve {host!r} "
                           f"({exc.strerror})") from None
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn does
        try:
            s.bind(address)
        except OSError as exc:
            raise CommandError(f"--host/--port: expected a free port on an address of this machine, cannot listen "
                               f"on {host}:{port_number} ({exc.strerror})") from None


def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="python -m service", description="Serve the ffsm policy over HTTP.")
    add_arguments(parser)
    return serve(parser.parse_args(argv))


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    raise SystemExit(main())
