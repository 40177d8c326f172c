"""``ffsm serve``: run the HTTP service with uvicorn (heavy imports inside the handler)."""

from __future__ import annotations

import argparse
import os
import socket
import sys
from typing import Any

from ffsm.args import MODEL_HELP, CommandError, Parser, naming, port, positive_float, print_error

# The settings ``ffsm serve`` sets from a flag; every other one is only an FFSM_<NAME> variable.
_FLAGS = {"host": "--host", "port": "--port", "model_path": "--model", "allow_insecure_bind": "--allow-insecure-bind",
          "log_level": "--log-level", "forwarded_allow_ips": "--forwarded-allow-ips",
          "joint_rate_limit": "--joint-rate-limit", "control_dt": "--control-dt", "target_domain": "--target-domain",
          "model_sha256": "--model-sha256"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default=None, help="bind address (default FFSM_HOST or 127.0.0.1)")
    parser.add_argument("--port", type=port, default=None, help="TCP port, 1..65535 (default FFSM_PORT or 8000)")
    parser.add_argument("--model", default=None, help=MODEL_HELP)
    parser.add_argument("--allow-insecure-bind", action="store_true", default=None,
                        help="allow a non-loopback address without FFSM_API_TOKEN")
    parser.add_argument("--log-level", default=None, help="uvicorn log level (default FFSM_LOG_LEVEL or info)")
    parser.add_argument("--forwarded-allow-ips", default=None, metavar="IPS",
                        help="proxies whose X-Forwarded-For names the client (the per-client session bound): "
                             "comma-separated addresses or networks, or '*' (default FFSM_FORWARDED_ALLOW_IPS or "
                             "none: the peer's address is the client's)")
    pins = parser.add_argument_group("operator pins", "the plant's limits; a model that does not fit them is refused")
    pins.add_argument("--joint-rate-limit", type=positive_float, default=None, metavar="RAD_S",
                      help="the plant's joint-rate limit, rad/s (default FFSM_JOINT_RATE_LIMIT or 0.15); the safety "
                           "filter's rate box is the smaller of it and the model's action_limit")
    pins.add_argument("--control-dt", type=positive_float, default=None, metavar="S",
                      help="the plant's control period, s (default FFSM_CONTROL_DT or 0.03)")
    pins.add_argument("--target-domain", default=None, metavar="JSON",
                      help='targets allowed, a target domain as JSON, e.g. \'{"kind": "single", "position": [0.5, 1.6, '
                           '1], "direction": [0, 1, 0]}\' (default FFSM_TARGET_DOMAIN or the model\'s own)')
    pins.add_argument("--model-sha256", default=None, metavar="HEX",
                      help="the sha256 the model file must have (default FFSM_MODEL_SHA256 or any)")


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = sub.add_parser("serve", help="serve the policy over HTTP (FastAPI + uvicorn)",
                            description="Serve POST /v1/act, sessions, /healthz, /readyz, /v1/model, /metrics.")
    add_arguments(parser)
    parser.set_defaults(func=serve)


def serve(args: argparse.Namespace) -> int:
    """Check the settings and the model, then run uvicorn; returns a non-zero code on a bad start."""
    from pydantic import ValidationError

    from service.settings import ServiceSettings, is_loopback

    given = {"host": args.host, "port": args.port, "model_path": args.model,
             "allow_insecure_bind": args.allow_insecure_bind, "log_level": args.log_level,
             "forwarded_allow_ips": args.forwarded_allow_ips, "joint_rate_limit": args.joint_rate_limit,
             "control_dt": args.control_dt, "target_domain": args.target_domain, "model_sha256": args.model_sha256}
    overrides = {k: v for k, v in given.items() if v is not None}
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

    from service.app import ModelFileRefused, StartupRefused, create_app, load_model, load_planning

    try:
        model, _ = load_model(settings)  # the lifespan loads it again; this is the one-line refusal, exit 2
        load_planning(settings)
    except ModelFileRefused as exc:
        return print_error("serve", naming("--model", args.model, str(exc)))
    except StartupRefused as exc:  # the model does not fit the pins: the line names them
        return print_error("serve", str(exc))
    print(f"ffsm serve: {model.describe()}", file=sys.stderr, flush=True)

    import logging

    import uvicorn

    from service.server import server_config

    level = "DEBUG" if settings.log_level == "trace" else settings.log_level.upper()
    logging.basicConfig(level=level, format="%(levelname)s:     %(name)s: %(message)s")

    server = uvicorn.Server(server_config(create_app(settings), settings))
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
