"""Hostile clients against a real uvicorn server on loopback, started as ``ffsm serve`` starts it
(:func:`service.server.server_config`): endless headers, slow and silent connections, too many
connections, SIGTERM with a request half sent, a flood of ``/readyz``, and what a client without the
token gets (docs, malformed bodies, trailing slashes). Latencies are measured in
``bench/bench_service.py`` (``protocols``), not asserted here."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests._servers import free_port, wait_ready
from tests.service.conftest import TOKEN

STATE = {"joint_angles": [0.3, -0.2, 0.1, 0.5, 0.4, -0.3, 0.0], "base_position": [0.0, 0.0, 1.0],
         "base_quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}
AUTH = {"Authorization": f"Bearer {TOKEN}"}
ROOT = Path(__file__).resolve().parents[2]
MIB = 1 << 20


class Served:
    """``create_app(settings, policy)`` behind :func:`service.server.server_config`, in a thread."""

    def __init__(self, policy: Any = None, **settings: Any) -> None:
        import uvicorn

        from service.app import create_app
        from service.server import server_config
        from service.settings import ServiceSettings

        self.settings = ServiceSettings(**({"graceful_shutdown_s": 1.0} | settings))
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        app = create_app(self.settings, policy)
        self.server = uvicorn.Server(server_config(app, self.settings, port=self.port, log_level="warning"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> Served:
        self.thread.start()
        wait_ready(f"{self.url}/healthz", 180, self.thread, interval=0.02)  # a cold kernel cache compiles first
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(15)


@pytest.fixture(scope="module")
def guarded(model_path: Path) -> Iterator[Served]:
    """Token set, default limits (16 KiB heads), short deadlines so that the slow clients end quickly."""
    with Served(model_path=model_path, api_token=TOKEN, request_timeout_s=1.0, keep_alive_s=0.5) as srv:
        yield srv


def _read_all(sock: socket.socket, limit_s: float = 10.0) -> bytes:
    """Everything the server sends until it closes (``socket.timeout`` if it has not after ``limit_s``)."""
    sock.settimeout(limit_s)
    data = b""
    while True:
        try:
            chunk = sock.recv(65536)
        except ConnectionResetError:
            return data
        if not chunk:
            return data
        data += chunk


def _request(method: str, path: str, body: bytes = b"", headers: dict[str, str] | None = None) -> bytes:
    head = f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n"
    for name, value in (headers or {}).items():
        head += f"{name}: {value}\r\n"
    if body:
        head += f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n"
    return head.encode() + b"\r\n" + body


# -- 1. endless headers ----------------------------------------------------------------------------------------

def _send_while_reading(port: int, head: bytes, chunk: bytes, times: int, pause_s: float = 0.0,
                        stop_when_answered: bool = False, join_s: float = 15.0) -> tuple[int, bytes]:
    """Send ``head``, then ``chunk`` up to ``times`` times (``pause_s`` apart), while a thread reads what the
    server answers; stop early once the server refuses more bytes (or, with ``stop_when_answered``, once it
    has answered and closed). Returns the bytes of ``chunk`` sent and the server's answer."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    reply: list[bytes] = []
    reader = threading.Thread(target=lambda: reply.append(_read_all(sock)), daemon=True)
    reader.start()
    sent = 0
    try:
        sock.sendall(head)
        for _ in range(times):
            if stop_when_answered and not reader.is_alive():
                break
            sock.sendall(chunk)
            sent += len(chunk)
            if pause_s:
                time.sleep(pause_s)
    except OSError:  # the server closed the connection: the rest is refused
        pass
    reader.join(join_s)
    sock.close()
    return sent, reply[0] if reply else b""


def _stream_header(port: int, mebibytes: int) -> tuple[int, bytes]:
    """The issue's reproducer: an unfinished header value streamed 1 MiB at a time. Returns the bytes
    sent before the server cut the connection and what it answered (read concurrently)."""
    return _send_while_reading(port, b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: ", b"a" * MIB, mebibytes)


def test_a_64_mib_unfinished_header_is_cut_early_with_431_while_a_33_hz_client_is_served(guarded: Served) -> None:
    answers: list[int] = []
    stop = threading.Event()

    def probe() -> None:  # a 33 Hz /v1/act client on one keep-alive connection
        with httpx.Client(base_url=guarded.url, headers=AUTH, timeout=5) as c:
            while not stop.is_set():
                answers.append(c.post("/v1/act", json=STATE).status_code)
                time.sleep(1 / 33)

    client = threading.Thread(target=probe, daemon=True)
    client.start()
    try:
        while len(answers) < 3 and client.is_alive():
            time.sleep(0.01)
        sent, reply = _stream_header(guarded.port, 64)
        served = len(answers)
        time.sleep(0.2)
        assert len(answers) > served, "the 33 Hz client stopped being served"
    finally:
        stop.set()
        client.join(10)
    assert reply.startswith(b"HTTP/1.1 431 "), reply[:100]
    assert sent < 64 * MIB, "the server read the whole 64 MiB header"
    assert answers and set(answers) == {200}, answers


def test_many_unfinished_headers_at_once_are_all_cut(guarded: Served) -> None:
    results: list[tuple[int, bytes]] = []
    attackers = [threading.Thread(target=lambda: results.append(_stream_header(guarded.port, 8))) for _ in range(20)]
    for t in attackers:
        t.start()
    for t in attackers:
        t.join(30)
    assert len(results) == 20
    assert all(reply.startswith(b"HTTP/1.1 431 ") for _, reply in results), [r[:40] for _, r in results]
    assert httpx.post(f"{guarded.url}/v1/act", json=STATE, headers=AUTH, timeout=5).status_code == 200


def test_heads_under_the_limit_and_bodies_in_one_read_are_served(guarded: Served) -> None:
    body = json.dumps(STATE).encode()
    padded = body[:-1] + b" " * (60 * 1024 - len(body)) + b"}"  # 60 KiB body arriving with its head
    two = _request("POST", "/v1/act", body, AUTH) * 2  # pipelined: two requests in one write
    with socket.create_connection(("127.0.0.1", guarded.port), timeout=10) as s:
        s.sendall(_request("POST", "/v1/act", padded, AUTH | {"Connection": "close"}))
        assert _read_all(s).startswith(b"HTTP/1.1 200 ")
    with socket.create_connection(("127.0.0.1", guarded.port), timeout=10) as s:
        s.sendall(two + _request("GET", "/healthz", headers={"X-Pad": "p" * 12000, "Connection": "close"}))
        replies = _read_all(s)
    assert replies.count(b"HTTP/1.1 200 ") == 3, replies[:300]
    with socket.create_connection(("127.0.0.1", guarded.port), timeout=10) as s:
        s.sendall(_request("GET", "/healthz", headers={"X-Pad": "p" * 17000}))
        assert _read_all(s).startswith(b"HTTP/1.1 431 ")


# -- 2. slow, partial and idle connections ---------------------------------------------------------------------

@pytest.mark.parametrize("opening", [b"", b"GET /healthz HTTP/1.1\r\nHost: x\r\n",
                                     b"POST /v1/act HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer " + TOKEN.encode()
                                     + b"\r\nContent-Type: application/json\r\nContent-Length: 400\r\n\r\n{\"joint"],
                         ids=["silent", "partial head", "partial body"])
def test_silent_and_partial_connections_get_408_and_are_closed(guarded: Served, opening: bytes) -> None:
    with socket.create_connection(("127.0.0.1", guarded.port), timeout=10) as s:
        s.sendall(opening)
        reply = _read_all(s)  # returns once the server closes (within 10 s, the request timeout is 1 s)
    assert reply.startswith(b"HTTP/1.1 408 "), reply[:100]


def test_a_trickled_head_does_not_extend_the_deadline(guarded: Served) -> None:
    """Slowloris: one header byte every 50 ms would keep uvicorn's keep-alive timer from ever firing."""
    sent, reply = _send_while_reading(guarded.port, b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: ", b"a", 100,
                                      pause_s=0.05, stop_when_answered=True, join_s=10)  # 5 s, five deadlines
    assert reply.startswith(b"HTTP/1.1 408 "), reply
    assert sent < 100, "the trickle went on to its end"


def test_an_idle_keep_alive_connection_is_closed_and_a_steady_client_is_not(guarded: Served) -> None:
    with socket.create_connection(("127.0.0.1", guarded.port), timeout=10) as s:
        s.sendall(_request("GET", "/healthz"))
        reply = _read_all(s)  # the answer, then the close after keep_alive_s
    assert reply.startswith(b"HTTP/1.1 200 ") and reply.count(b"HTTP/1.1") == 1
    # 80 requests 25 ms apart on one connection (2 s, twice the request timeout): the deadline is per request.
    with httpx.Client(base_url=guarded.url, headers=AUTH, timeout=5) as c:
        statuses = []
        for _ in range(80):
            statuses.append(c.post("/v1/act", json=STATE).status_code)
            time.sleep(0.025)
        assert set(statuses) == {200} and c.get("/healthz").status_code == 200


def test_connections_beyond_the_limit_get_503_and_are_closed(model_path: Path) -> None:
    with Served(model_path=model_path, max_connections=4) as srv:
        held = [socket.create_connection(("127.0.0.1", srv.port), timeout=10) for _ in range(4)]
        try:
            time.sleep(0.2)  # the server has accepted them
            with socket.create_connection(("127.0.0.1", srv.port), timeout=10) as extra:
                reply = _read_all(extra)
            assert reply.startswith(b"HTTP/1.1 503 ") and b"retry-after: 1" in reply.lower(), reply[:200]
        finally:
            for s in held:
                s.close()
        time.sleep(0.2)
        assert httpx.get(f"{srv.url}/healthz", timeout=5).status_code == 200


# -- 3. SIGTERM with a request half sent ----------------------------------------------------------------------

def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("FFSM_")}
    return env | extra


def test_sigterm_ends_within_the_grace_period_with_a_body_half_sent(model_path: Path) -> None:
    port = free_port()
    # A long request timeout, so that only the grace period can end the half-sent request.
    proc = subprocess.Popen([sys.executable, "-m", "service", "--model", str(model_path), "--port", str(port)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=_env(FFSM_GRACEFUL_SHUTDOWN_S="1", FFSM_REQUEST_TIMEOUT_S="600"))
    try:
        assert wait_ready(f"http://127.0.0.1:{port}/readyz", 60, proc) == 200
        with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
            s.sendall(b"POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                      b"Content-Length: 400\r\n\r\n{\"joint_angles\"")
            time.sleep(0.3)  # the handler is waiting for the rest of the body
            proc.send_signal(signal.SIGTERM)
            out, _ = proc.communicate(timeout=30)  # without a grace period it waits for the body for ever
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode in (0, -signal.SIGTERM), out[-2000:]  # uvicorn re-raises the signal it caught
    assert "timeout graceful shutdown exceeded" in out and "Application shutdown complete" in out, out[-2000:]


# -- 4. /readyz costs no controller step -------------------------------------------------------------------------

class CountingPolicy:
    """A real :class:`runtime.Policy` that counts its inferences (one per controller step)."""

    def __init__(self, path: Path) -> None:
        from runtime import Policy

        self.policy = Policy(path)
        self.calls = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self.policy, name)

    def infer(self, observation: Any) -> Any:
        self.calls += 1
        return self.policy.infer(observation)


def test_a_readyz_flood_runs_no_controller_step(model_path: Path) -> None:
    policy = CountingPolicy(model_path)
    with Served(policy=policy, ready_check_s=3600) as srv, httpx.Client(base_url=srv.url, timeout=5) as c:
        before = policy.calls
        assert before >= 1  # the self-test at start
        for _ in range(300):
            assert c.get("/readyz").json()["status"] == "ready"
        assert policy.calls == before
        assert c.post("/v1/act", json=STATE).status_code == 200
        assert policy.calls == before + 1  # the counter sees controller steps


def test_readyz_reruns_its_self_test_after_the_interval(model_path: Path) -> None:
    policy = CountingPolicy(model_path)
    with Served(policy=policy, ready_check_s=0.05) as srv, httpx.Client(base_url=srv.url, timeout=5) as c:
        before = policy.calls
        for _ in range(3):
            time.sleep(0.1)
            assert c.get("/readyz").status_code == 200
        assert policy.calls == before + 3


# -- 6. who may read what --------------------------------------------------------------------------------------

@pytest.mark.parametrize("path", ["/openapi.json", "/docs", "/redoc", "/docs/oauth2-redirect", "/nowhere"])
def test_docs_and_unknown_paths_need_the_token(guarded: Served, path: str) -> None:
    r = httpx.get(f"{guarded.url}{path}", timeout=5)  # a connection each: test_bodies_not_in_utf8_are_422 says why
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer", (path, r.status_code)
    assert r.json() == {"detail": "missing or wrong bearer token"}
    assert httpx.get(f"{guarded.url}{path}", headers=AUTH, timeout=5).status_code == (404 if path == "/nowhere" else 200)


def test_docs_are_public_on_a_server_without_a_token(model_path: Path) -> None:
    with Served(model_path=model_path) as srv:
        assert httpx.get(f"{srv.url}/openapi.json", timeout=5).json()["info"]["title"] == "ffsm"
        assert httpx.get(f"{srv.url}/docs", timeout=5).status_code == 200


@pytest.mark.parametrize("body", [b"{not json", b'{"joint_angles": [NaN', b"\xff\xfe{\x00}\x00", b""],
                         ids=["malformed", "truncated", "utf-16", "empty"])
def test_a_body_without_the_token_is_401_before_it_is_parsed(guarded: Served, body: bytes) -> None:
    r = httpx.post(f"{guarded.url}/v1/act", content=body, headers={"content-type": "application/json"}, timeout=5)
    assert r.status_code == 401, r.text
    r = httpx.post(f"{guarded.url}/v1/act", content=body, headers=AUTH | {"content-type": "application/json"},
                   timeout=5)
    assert r.status_code == 422, r.text


@pytest.mark.parametrize("encoded", [b"\xef\xbb\xbf" + json.dumps(STATE).encode(),
                                     json.dumps(STATE).encode("utf-16"), json.dumps(STATE).encode("utf-16-le"),
                                     json.dumps(STATE).encode("utf-32")],
                         ids=["utf-8 bom", "utf-16 bom", "utf-16-le", "utf-32"])
def test_bodies_not_in_utf8_are_422(guarded: Served, encoded: bytes) -> None:
    # Each request on a connection of its own: this fixture closes a connection idle for 0.5 s, and a
    # client stalled that long between two requests (a loaded CI machine) would see its second one
    # dropped, the keep-alive race that is the steady-client test's subject, not this one's.
    headers = AUTH | {"content-type": "application/json"}
    r = httpx.post(f"{guarded.url}/v1/act", content=encoded, headers=headers, timeout=5)
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"] == ["body"], r.text
    same = httpx.post(f"{guarded.url}/v1/act", content=json.dumps(STATE).encode(), headers=headers, timeout=5)
    assert same.status_code == 200  # the same, in UTF-8


def test_bodies_with_a_byte_order_mark_name_it(guarded: Served) -> None:
    r = httpx.post(f"{guarded.url}/v1/act", content=b"\xef\xbb\xbf" + json.dumps(STATE).encode(),
                   headers=AUTH | {"content-type": "application/json"}, timeout=5)
    item = r.json()["detail"][0]
    assert item["type"] == "body_not_utf8" and "byte-order mark" in item["msg"], item


def test_a_trailing_slash_gets_no_redirect_built_from_the_host_header(guarded: Served) -> None:
    with socket.create_connection(("127.0.0.1", guarded.port), timeout=10) as s:
        s.sendall(_request("POST", "/v1/act/", json.dumps(STATE).encode(),
                           AUTH | {"Host": "evil.example", "Connection": "close"}).replace(
                               b"Host: 127.0.0.1\r\n", b"", 1))
        reply = _read_all(s)
    head = reply.split(b"\r\n\r\n", 1)[0].lower()
    assert head.startswith(b"http/1.1 404 ") and b"location" not in head and b"evil.example" not in reply, reply


def test_x_forwarded_for_names_the_client_only_from_a_trusted_proxy(model_path: Path) -> None:
    """By default a loopback client cannot pose as many through ``X-Forwarded-For`` (uvicorn's own default
    trusts loopback peers); with ``FFSM_FORWARDED_ALLOW_IPS`` naming the proxy, the header is the client."""
    def sessions(srv: Served, forwarded: list[str]) -> list[int]:
        with httpx.Client(base_url=srv.url, headers=AUTH, timeout=30) as c:
            return [c.post("/v1/sessions", json=STATE, headers={"X-Forwarded-For": ip}).status_code for ip in forwarded]

    with Served(model_path=model_path, api_token=TOKEN, max_sessions_per_client=1) as srv:
        assert sessions(srv, ["10.0.0.1", "10.0.0.2"]) == [201, 429]  # one peer, one client: the header is ignored
    with Served(model_path=model_path, api_token=TOKEN, max_sessions_per_client=1,
                forwarded_allow_ips="127.0.0.1") as srv:
        assert sessions(srv, ["10.0.0.1", "10.0.0.2", "10.0.0.1"]) == [201, 201, 429]  # the proxy names each client
