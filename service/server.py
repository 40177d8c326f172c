"""The uvicorn server of ``ffsm serve``: its HTTP protocol with limits, and the one place its config is built.

uvicorn's httptools protocol (the fastest it has) sets no limit on a request's head and no deadline on a
request that never finishes: one client streaming an endless header value stalls every other client (the
parser appends each fragment, so the cost grows with the square of the size), and partial or silent
connections are held for ever. :func:`limited_protocol` returns a subclass of it that adds, per connection:

* a **head limit**: a request head (request line and headers) longer than ``max_header_bytes`` is answered
  ``431`` and the connection closed; the parser is never fed more of an unfinished head than the limit;
* a **request deadline**: a request's head and body must have arrived ``request_timeout_s`` after the
  connection opened or the previous response was sent, else ``408`` and the connection is closed
  (slowloris: partial heads, partial bodies, silent connections; uvicorn's own keep-alive timer is reset by
  any byte, so it does not bound a trickle);
* a **connection limit**: above ``max_connections`` open connections a new one is answered ``503`` with
  ``Retry-After`` and closed at once, so that the process keeps file descriptors to answer with;
* **closing an idle connection without losing a request** (the keep-alive timeout, graceful shutdown): not
  while a request's bytes wait unread in the socket (a busy loop runs its due timers before it reads
  again, and a close with unread bytes resets the connection): at the keep-alive timeout that request is
  served, once shutdown has begun it is answered ``503`` with ``Retry-After`` and not run; else the FIN is
  sent at once (uvloop would send it later, and a request arriving meanwhile would get nothing).
  Bytes that arrive after the close are never parsed, so a request that gets no reply was never run.

uvicorn's h11 protocol has a head limit (``h11_max_incomplete_event_size``, answered ``400``) but no request
deadline either, and costs throughput (``bench/bench_service.py``'s ``protocols``; docs/service.md).
:func:`server_config` builds the :class:`uvicorn.Config` from :class:`service.settings.ServiceSettings`
(these limits, the keep-alive timeout and the graceful-shutdown period); ``ffsm serve``, the tests'
servers and the benches all start uvicorn through it.
"""

from __future__ import annotations

import asyncio
import math
import socket
import struct
import sys
from dataclasses import dataclass
from typing import Any

if sys.platform != "win32":  # how many bytes wait unread in a socket (POSIX); elsewhere unread_bytes is 0
    import fcntl
    import termios

import uvicorn
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from service.settings import ServiceSettings


@dataclass(frozen=True)
class ConnectionLimits:
    """What one connection may hold (the fields of :class:`service.settings.ServiceSettings` of the same names)."""

    max_header_bytes: int
    request_timeout_s: float
    max_connections: int

    @classmethod
    def of(cls, settings: ServiceSettings) -> ConnectionLimits:
        return cls(settings.max_header_bytes, settings.request_timeout_s, settings.max_connections)


def _reply(status: str, extra: bytes = b"") -> bytes:
    """A complete response that closes the connection: status line, a short text body."""
    body = status.encode("ascii")
    return (b"HTTP/1.1 " + body + b"\r\ncontent-type: text/plain; charset=utf-8\r\ncontent-length: "
            + str(len(body)).encode("ascii") + b"\r\nconnection: close\r\n" + extra + b"\r\n" + body)


TOO_LARGE = _reply("431 Request Header Fields Too Large")
TIMED_OUT = _reply("408 Request Timeout")
BUSY = _reply("503 Service Unavailable", b"retry-after: 1\r\n")


async def _shutting_down(scope: Any, receive: Any, send: Any) -> None:
    """The ASGI app of a request that arrives on an idle connection once shutdown has begun: ``503`` with
    ``Retry-After``, the connection closed; the request is not run, so any request (a session step too) may
    be sent again."""
    body = b"503 Service Unavailable"
    await send({"type": "http.response.start", "status": 503, "headers": [
        (b"content-type", b"text/plain; charset=utf-8"), (b"content-length", str(len(body)).encode("ascii")),
        (b"connection", b"close"), (b"retry-after", b"1")]})
    await send({"type": "http.response.body", "body": body})


def unread_bytes(transport: asyncio.BaseTransport) -> int:
    """Bytes that have reached the connection's socket and not been read yet (``FIONREAD``; 0 without one)."""
    sock = transport.get_extra_info("socket")
    if sock is None or sys.platform == "win32":
        return 0
    try:
        return int(struct.unpack("i", fcntl.ioctl(sock.fileno(), termios.FIONREAD, b"\0\0\0\0"))[0])
    except (OSError, ValueError):  # closed meanwhile
        return 0


def close_idle(transport: asyncio.Transport) -> None:
    """Close an idle connection, its FIN sent now: uvloop closes the socket some time after
    ``transport.close()`` (reads still arrive), and a request that arrives in between is neither answered nor
    visibly refused."""
    sock = transport.get_extra_info("socket")
    if sock is not None:
        try:  # uvloop's transport socket refuses shutdown(); a duplicate of its descriptor does not
            with socket.fromfd(sock.fileno(), sock.family, sock.type) as dup:
                dup.shutdown(socket.SHUT_WR)
        except (OSError, ValueError):  # closed meanwhile
            pass
    transport.close()


class LimitedHttpToolsProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol with the limits of :attr:`limits` (module docstring); made by
    :func:`limited_protocol`, which sets them."""

    limits: ConnectionLimits

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._head_bytes = 0
        self._in_head = True
        self._completed = False
        self._deadline: asyncio.TimerHandle | None = None
        self._shutting_down = False

    # -- connection ------------------------------------------------------------------------------
    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        if len(self.connections) > self.limits.max_connections:
            transport.write(BUSY)
            transport.close()
            return
        self._arm_deadline()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm_deadline()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        # While a head is incomplete the parser is fed at most the room left under the limit, so it never
        # holds more: a head that needs more is refused. A read that completes a request may start the next
        # head uncounted, so a pipelined head can reach twice the limit, never more.
        limit = self.limits.max_header_bytes
        while data and not self.transport.is_closing():
            if self._in_head:
                room = limit - self._head_bytes
                if room <= 0:
                    self._refuse(TOO_LARGE)
                    return
                chunk, data = data[:room], data[room:]
            else:
                chunk, data = data, b""
            self._completed = False
            super().data_received(chunk)
            if self._in_head and not self._completed:
                self._head_bytes += len(chunk)

    # -- parser callbacks ------------------------------------------------------------------------
    def on_message_begin(self) -> None:
        super().on_message_begin()
        self._in_head = True

    def on_headers_complete(self) -> None:
        self._in_head = False
        if self._shutting_down and (self.cycle is None or self.cycle.response_complete):
            self.app = _shutting_down  # a new request once shutdown has begun: answered, not run
        super().on_headers_complete()

    def on_message_complete(self) -> None:
        super().on_message_complete()
        self._disarm_deadline()  # the whole request is here; the handler's time is not the client's
        self._in_head, self._head_bytes, self._completed = True, 0, True

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing() and self.cycle.response_complete:  # no pipelined request started
            self._arm_deadline()

    # -- closing an idle connection -----------------------------------------------------------------
    def timeout_keep_alive_handler(self) -> None:
        """The keep-alive timeout: close the idle connection, unless a request has reached its socket
        meanwhile (a busy loop runs its due timers before it reads the sockets again): closing with unread
        bytes would reset the connection and the request would get no reply; it is read and served instead."""
        if not self.transport.is_closing() and not unread_bytes(self.transport):
            close_idle(self.transport)

    def shutdown(self) -> None:
        """Graceful shutdown (uvicorn calls it on every connection): a request under way is answered with
        ``connection: close``; an idle connection is closed, unless bytes of a new request have arrived
        (unread, or a head partly read): that request is answered ``503`` with ``Retry-After``, not run."""
        self._shutting_down = True
        if self.cycle is not None and not self.cycle.response_complete:
            self.cycle.keep_alive = False
        elif not self.transport.is_closing() and not self._head_bytes and not unread_bytes(self.transport):
            close_idle(self.transport)

    # -- limits ----------------------------------------------------------------------------------
    def _arm_deadline(self) -> None:
        self._disarm_deadline()
        self._deadline = self.loop.call_later(self.limits.request_timeout_s, self._request_timed_out)

    def _disarm_deadline(self) -> None:
        if self._deadline is not None:
            self._deadline.cancel()
            self._deadline = None

    def _request_timed_out(self) -> None:
        self._deadline = None
        if not self.transport.is_closing():
            self._refuse(TIMED_OUT)

    def _refuse(self, reply: bytes) -> None:
        """Answer ``reply`` unless a response is under way, and close the connection."""
        if self.cycle is None or self.cycle.response_complete or not self.cycle.response_started:
            self.transport.write(reply)
        if self.cycle is not None:
            self.cycle.keep_alive = False
        self.transport.close()


def limited_protocol(limits: ConnectionLimits) -> type[LimitedHttpToolsProtocol]:
    """A :class:`LimitedHttpToolsProtocol` class with ``limits`` (uvicorn builds one per connection)."""
    return type("LimitedHttpToolsProtocol", (LimitedHttpToolsProtocol,), {"limits": limits})


def server_config(app: Any, settings: ServiceSettings, **overrides: Any) -> uvicorn.Config:
    """The :class:`uvicorn.Config` of ``app`` under ``settings``: host, port, the limited protocol, the
    proxies whose ``X-Forwarded-For`` is trusted (``forwarded_allow_ips``; none by default), the keep-alive
    timeout (advertised on every response as ``Keep-Alive: timeout=<whole seconds>``, so that a client
    that honours the hint closes an idle connection before the server does), the graceful-shutdown
    period; ``overrides`` (e.g. ``log_level``) win."""
    idle_s = math.floor(settings.keep_alive_s)  # the hint is whole seconds: never promise more than is kept
    options: dict[str, Any] = {
        "host": settings.host, "port": settings.port, "log_level": settings.log_level, "access_log": False,
        "server_header": False, "lifespan": "on", "http": limited_protocol(ConnectionLimits.of(settings)),
        "timeout_keep_alive": settings.keep_alive_s, "timeout_graceful_shutdown": settings.graceful_shutdown_s,
        "headers": [("keep-alive", f"timeout={idle_s}")] if idle_s >= 1 else [],
        # X-Forwarded-For names the client only when it comes from a proxy the operator trusts (uvicorn's own
        # default would trust any loopback peer, which lets a local client pose as many).
        "proxy_headers": bool(settings.forwarded_allow_ips),
        "forwarded_allow_ips": settings.forwarded_allow_ips or [],
    }
    return uvicorn.Config(app, **(options | overrides))
