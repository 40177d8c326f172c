"""Requests that race the server's close of an idle keep-alive connection, against a real uvicorn server
(``service.server.server_config``, uvloop as ``ffsm serve`` runs it).

A request that reaches the server's socket before the server closes the connection must get an answer: a
close with unread bytes makes the kernel send a reset, and the client gets no reply at all. The race is
made deterministic by holding the server's event loop inside an I/O callback (as a busy poll phase
does) while the request arrives: when the loop goes on it runs its due timers (the keep-alive expiry,
the shutdown check) before it reads the socket again. How often it happens without the hold is measured
in ``bench/bench_service.py close-race``, not asserted here.
"""

from __future__ import annotations

import asyncio
import json
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.service.test_hostile import AUTH, STATE, Served, _read_all, _request


class LoopHold:
    """Holds a running server's event loop for ``seconds`` inside an I/O callback, on demand."""

    def __init__(self, srv: Served) -> None:
        self.loop: asyncio.AbstractEventLoop = srv.server.servers[0].get_loop()
        self._r, self._w = socket.socketpair()
        self.started = threading.Event()

    def arm(self, seconds: float) -> None:
        def hold() -> None:
            self.loop.remove_reader(self._r.fileno())
            self._r.recv(1)
            self.started.set()
            time.sleep(seconds)  # the loop is stuck here: nothing is read, no timer runs

        self.started.clear()
        self.loop.call_soon_threadsafe(self.loop.add_reader, self._r.fileno(), hold)

    def hold(self, seconds: float) -> None:
        """Hold the loop now; returns once the hold has started."""
        self.arm(seconds)
        time.sleep(0.02)  # the reader is registered
        self._w.send(b"x")
        assert self.started.wait(5), "the server loop did not run the hold"

    def close(self) -> None:
        self._r.close()
        self._w.close()


def _served_once(sock: socket.socket) -> bytes:
    """One ``GET /healthz`` and its whole response, the connection kept open."""
    sock.sendall(_request("GET", "/healthz"))
    sock.settimeout(5)
    reply = b""
    while b"\r\n\r\n" not in reply or not reply.endswith(b'"ok"}'):
        chunk = sock.recv(65536)
        assert chunk, reply
        reply += chunk
    return reply


def _outcome(sock: socket.socket) -> bytes:
    """What the server answers to one more request (empty: closed or reset without a reply)."""
    try:
        sock.sendall(_request("GET", "/healthz", headers={"Connection": "close"}))
    except OSError:
        return b""
    return _read_all(sock, 5)


def _race(srv: Served, before: Callable[[], None], tries: int) -> list[bytes]:
    hold = LoopHold(srv)
    replies = []
    try:
        for _ in range(tries):
            with socket.create_connection(("127.0.0.1", srv.port), timeout=5) as s:
                assert _served_once(s).startswith(b"HTTP/1.1 200 ")
                before()
                hold.hold(0.4)
                replies.append(_outcome(s))  # written while the loop is held, before the connection is closed
    finally:
        hold.close()
    return replies


def test_a_request_that_arrives_as_the_keep_alive_timeout_fires_is_answered(model_path: Path) -> None:
    keep_alive = 0.3
    with Served(model_path=model_path, keep_alive_s=keep_alive, request_timeout_s=30) as srv:
        # The hold starts 0.2 s into the idle time and lasts 0.4 s: the expiry falls due while the loop is held,
        # the request arrives before it.
        replies = _race(srv, lambda: time.sleep(keep_alive - 0.1), tries=3)
    assert all(r.startswith(b"HTTP/1.1 200 ") for r in replies), [r[:60] for r in replies]


def test_requests_that_arrive_on_idle_connections_as_shutdown_begins_get_503(model_path: Path) -> None:
    """One connection idle after a response, one opened and never used (its request has a body), and one
    whose head had partly arrived before shutdown began."""
    body = json.dumps(STATE).encode()
    with Served(model_path=model_path, keep_alive_s=30, request_timeout_s=30) as srv:
        hold = LoopHold(srv)
        used, fresh, partial = (socket.create_connection(("127.0.0.1", srv.port), timeout=5) for _ in range(3))
        try:
            assert _served_once(used).startswith(b"HTTP/1.1 200 ")
            head = _request("GET", "/healthz")
            partial.sendall(head[:20])
            time.sleep(0.1)  # read by the server: a head under way, nothing unread
            # should_exit is set, then the loop held: uvicorn's shutdown check falls due during the hold, and
            # the requests arrive before it closes the idle connections.
            srv.server.should_exit = True
            hold.hold(0.4)
            fresh.sendall(_request("POST", "/v1/act", body, AUTH))
            replies = [_outcome(used), _read_all(fresh, 5)]
            partial.sendall(head[20:])  # after shutdown has begun
            replies.append(_read_all(partial, 5))
            srv.thread.join(10)
            assert not srv.thread.is_alive(), "the server did not shut down"
        finally:
            for s in (used, fresh, partial):
                s.close()
            hold.close()
    for reply in replies:
        head = reply.split(b"\r\n\r\n", 1)[0].lower()
        assert head.startswith(b"http/1.1 503 "), reply[:200]
        assert b"connection: close" in head and b"retry-after: 1" in head, head


def test_responses_advertise_the_keep_alive_timeout(model_path: Path) -> None:
    with Served(model_path=model_path, keep_alive_s=5.5) as srv, \
            socket.create_connection(("127.0.0.1", srv.port), timeout=5) as s:
        assert b"\r\nkeep-alive: timeout=5\r\n" in _served_once(s).lower()
    with Served(model_path=model_path, keep_alive_s=0.5) as srv, \
            socket.create_connection(("127.0.0.1", srv.port), timeout=5) as s:
        assert b"keep-alive:" not in _served_once(s).lower()  # under a second: no whole-second hint to give


@pytest.mark.parametrize("status", ["431", "408"])
def test_a_refusal_reaches_a_client_that_keeps_sending(model_path: Path, status: str) -> None:
    """The server answers while unread bytes of the client keep arriving: the answer must not be reset away."""
    with Served(model_path=model_path, request_timeout_s=0.3) as srv:
        with socket.create_connection(("127.0.0.1", srv.port), timeout=5) as s:
            s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: ")
            if status == "408":
                time.sleep(0.5)  # past the deadline: the 408 is written and the connection closed
            try:
                for _ in range(64):
                    s.sendall(b"a" * 65536)
            except OSError:
                pass
            reply = _read_all(s, 5)
    assert reply.startswith(f"HTTP/1.1 {status} ".encode()), reply[:100]
