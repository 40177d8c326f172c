"""``ffsm serve``: run the HTTP service with uvicorn (heavy imports inside the handler)."""

from __future__ import annotations

import argparse
import os
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default=None, help="bind address (default FFSM_HOST or 127.0.0.1)")
    parser.add_argument("--port", type=int, default=None, help="TCP port (default FFSM_PORT or 8000)")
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
        print(f"ffsm serve: error: bad settings: {exc}", file=sys.stderr)
        return 2
    if not settings.token and not is_loopback(settings.host) and not settings.allow_insecure_bind:
        print(f"ffsm serve: error: refusing to bind {settings.host} without FFSM_API_TOKEN; set a token, bind "
              "127.0.0.1, or pass --allow-insecure-bind (FFSM_ALLOW_INSECURE_BIND=1)", file=sys.stderr)
        return 2
    try:
        model = resolve_model(args.model)
        Policy(model.path, intra_op_threads=settings.intra_op_threads)
    except PolicyLoadError as exc:
        print(f"ffsm serve: error: {exc}", file=sys.stderr)
        return 2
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m service", description="Serve the ffsm policy over HTTP.")
    add_arguments(parser)
    return serve(parser.parse_args(argv))


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    raise SystemExit(main())
