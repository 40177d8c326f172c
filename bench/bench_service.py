"""Requests/s and latency of ``POST /v1/act`` and of a session step on loopback at 1 and 32
connections, next to the framework's floor (a constant ``GET`` of a bare FastAPI app on the same uvicorn
settings, :data:`FLOOR_APP`) measured the same way, in rounds (medians; the machine's load average is
printed before and after).

Servers run as separate uvicorn processes (uvloop + httptools when installed, as ``ffsm serve``);
the load comes from one asyncio process with raw keep-alive HTTP/1.1 connections. Also: the time from
the process start to ``/readyz`` 200 and the latency of the first ``POST /v1/act`` after it (the
plant kernels warm in the lifespan), and how many sessions stepping at 33 Hz one worker serves with a
p99 step latency under 10 ms. Prints one JSON object.

``planning`` measures the ``dls-plan`` sessions: their creation (the planning), their steps, and a
policy session's steps while one plans beside it.

``protocols``, ``close-race`` and ``keep-alive-hint`` measure the HTTP protocol of ``ffsm serve``
(:mod:`service.server`): the unfinished-header attack, requests racing the close of an idle connection,
and whether a client that honours ``Keep-Alive: timeout`` closes first (docs/service.md, "Connections").
"""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Coroutine, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "models" / "policy.onnx"
STEP_BODY = json.dumps({"joint_angles": [0.31, -0.2, 0.1, 0.5, 0.4, -0.3, 0.0],
                        "base_quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}).encode()
SESSION_COUNTS = (16, 32, 64, 96, 128, 192, 256, 384, 512)
SESSION_LIMITS = {"FFSM_MAX_SESSIONS": "4096", "FFSM_MAX_SESSIONS_PER_CLIENT": "4096"}
"""Every bench session comes from one loopback address: the per-client bound would cap the sweep."""
NO_SHEDDING = {"FFSM_OVERLOAD_BUSY": "1"}
"""The throughput points load the server closed-loop to saturation, which it would rightly shed (the
sessions sweep keeps the default and counts the 503s)."""
BODY = json.dumps({"joint_angles": [0.3, -0.2, 0.1, 0.5, 0.4, -0.3, 0.0], "base_position": [0.0, 0.0, 1.0],
                   "base_quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}).encode()
FLOOR_APP = """
import sys, uvicorn
from fastapi import FastAPI
from service.server import server_config
from service.settings import ServiceSettings
app = FastAPI()
@app.get("/constant")
async def constant():
    return {"status": "ok"}
uvicorn.Server(server_config(app, ServiceSettings(port=int(sys.argv[1]), log_level="warning"))).run()
"""
"""The framework's floor: a constant ``GET`` of a bare FastAPI app on the same uvicorn settings as
``ffsm serve`` (:func:`service.server.server_config`: the same protocol with its limits, keep-alive, logging)."""


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system) the process ``pid`` has used (Linux ``/proc``; NaN elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def _exchange(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, request: bytes,
                    ok: tuple[bytes, ...] = (b"HTTP/1.1 200",)) -> tuple[bytes, bytes]:
    """One request on a keep-alive connection: its response head and body (``RuntimeError`` for a status not in ``ok``)."""
    writer.write(request)
    head = await reader.readuntil(b"\r\n\r\n")
    if not head.startswith(ok):
        raise RuntimeError(head[:100].decode(errors="replace"))
    i = head.lower().index(b"content-length:")
    return head, await reader.readexactly(int(head[i + 15:head.index(b"\r\n", i)]))


async def _connection(port: int, request: bytes, stop_at: float, lat: list[float]) -> None:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    clock = time.perf_counter
    try:
        while clock() < stop_at:
            t0 = clock()
            await _exchange(reader, writer, request)
            lat.append(clock() - t0)
    finally:
        writer.close()


async def _load(port: int, request: bytes, connections: int, seconds: float, pid: int = 0) -> dict[str, float]:
    """Closed-loop load; also the server's CPU time per request (``pid``: the server process), which
    the machine's other load inflates far less than the wall-clock figures."""
    lat: list[float] = []
    warm_stop = time.perf_counter() + 0.5
    await asyncio.gather(*[_connection(port, request, warm_stop, []) for _ in range(connections)])
    t0, cpu0 = time.perf_counter(), _cpu_s(pid)
    await asyncio.gather(*[_connection(port, request, t0 + seconds, lat) for _ in range(connections)])
    wall, cpu = time.perf_counter() - t0, _cpu_s(pid) - cpu0
    arr = np.array(lat) * 1e3
    return {"requests_per_s": round(len(arr) / wall, 1), "p50_ms": round(float(np.percentile(arr, 50)), 3),
            "p99_ms": round(float(np.percentile(arr, 99)), 3), "requests": len(arr),
            "server_cpu_us_per_request": round(cpu / len(arr) * 1e6, 1)}


async def _session_client(port: int, stop_at: float, period: float, lat: list[float], shed: list[int],
                          sid: str | None = None) -> None:
    """One session: create it (or take the session ``sid``), then step it every ``period`` s (absolute schedule)
    until ``stop_at``; a step shed with 503 is counted in ``shed`` and the client waits its ``Retry-After``."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)

    async def call(request: bytes) -> tuple[bytes, bytes]:
        return await _exchange(reader, writer, request, (b"HTTP/1.1 200", b"HTTP/1.1 201", b"HTTP/1.1 503"))

    clock = time.perf_counter
    try:
        if sid is None:
            sid = json.loads((await call(_request("POST", "/v1/sessions", BODY)))[1])["id"]
        step = _request("POST", f"/v1/sessions/{sid}/step", STEP_BODY)
        t_next = clock() + period * np.random.default_rng().uniform()  # spread the phases
        while t_next < stop_at:
            await asyncio.sleep(max(0.0, t_next - clock()))
            t0 = clock()
            head, _ = await call(step)
            if head.startswith(b"HTTP/1.1 503"):
                shed.append(1)
                i = head.lower().index(b"retry-after:")
                t_next = clock() + float(head[i + 12:head.index(b"\r\n", i)])
                continue
            lat.append(clock() - t0)
            t_next += period
        writer.write(_request("DELETE", f"/v1/sessions/{sid}"))  # free the slot for the next point
        await reader.readuntil(b"\r\n\r\n")  # 204: no body
    finally:
        writer.close()


async def _sessions(port: int, count: int, seconds: float, hz: float = 33.0, pid: int = 0,
                    sids: list[str] | None = None) -> dict[str, float]:
    """``count`` sessions stepping at ``hz`` for ``seconds`` (``sids``: sessions made beforehand, one per client)."""
    lat: list[float] = []
    shed: list[int] = []
    stop = time.perf_counter() + seconds
    cpu0 = _cpu_s(pid)
    await asyncio.gather(*[_session_client(port, stop, 1.0 / hz, lat, shed, None if sids is None else sids[i])
                           for i in range(count)])
    cpu = _cpu_s(pid) - cpu0  # creating and deleting the sessions included
    arr = np.array(lat) * 1e3
    return {"p50_ms": round(float(np.percentile(arr, 50)), 3), "p99_ms": round(float(np.percentile(arr, 99)), 3),
            "steps": len(arr), "steps_per_s": round(len(arr) / seconds, 1), "shed_503": len(shed),
            "steps_per_s_asked": round(count * hz, 1), "server_cpu_us_per_step": round(cpu / max(len(arr), 1) * 1e6, 1),
            "server_cpu_share": round(cpu / seconds, 3)}


def _cold_start(model: Path, env: dict[str, str]) -> dict[str, float]:
    """Process start → ``/readyz`` 200, then the first ``POST /v1/act`` on a fresh connection."""
    import http.client

    from tests._servers import free_port

    port = free_port()
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "service", "--model", str(model), "--port", str(port)], cwd=ROOT,
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        while True:
            try:
                c = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
                c.request("GET", "/readyz")
                if c.getresponse().status == 200:
                    break
            except OSError:
                pass
            if proc.poll() is not None or time.perf_counter() - t0 > 120:
                raise RuntimeError("the service did not become ready")
            time.sleep(0.02)
        ready = time.perf_counter() - t0
        c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        t1 = time.perf_counter()
        c.request("POST", "/v1/act", BODY, {"Content-Type": "application/json"})
        resp = c.getresponse()
        resp.read()
        first = time.perf_counter() - t1
        t2 = time.perf_counter()
        c.request("POST", "/v1/act", BODY, {"Content-Type": "application/json"})
        c.getresponse().read()
        second = time.perf_counter() - t2
        return {"start_to_ready_s": round(ready, 3), "first_act_ms": round(first * 1e3, 3),
                "second_act_ms": round(second * 1e3, 3), "status": resp.status}
    finally:
        proc.terminate()
        proc.wait(20)


@contextmanager
def _threaded_server(config: Any, protocol: type, port: int) -> Iterator[None]:
    """uvicorn under ``config`` with the HTTP ``protocol`` class in a thread of this process (so that the bench
    can count what its protocol sees), ready on ``port`` inside the block and stopped after it."""
    import threading

    import uvicorn

    from tests._servers import wait_ready

    config.http = protocol
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    wait_ready(f"http://127.0.0.1:{port}/healthz", 120, thread)
    try:
        yield
    finally:
        server.should_exit = True
        thread.join(15)


def _request(method: str, path: str, body: bytes = b"") -> bytes:
    head = f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n"
    if body:
        head += f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n"
    return head.encode() + b"\r\n" + body


def _sessions_sweep(model: Path, env: dict[str, str], seconds: float,
                    runner: Callable[[Coroutine[Any, Any, dict[str, float]]], dict[str, float]]) -> dict[str, Any]:
    """Sessions stepping at 33 Hz on one ``ffsm serve``: more and more of them until the worker sheds steps
    or serves under 90 % of the rate asked, with the server's CPU time per step; with session steps micro-batched (the default) and without (``FFSM_SESSION_MAX_BATCH=1``)."""
    from tests._servers import free_port, wait_ready

    out: dict[str, Any] = {}
    for label, extra in (("batched", {}), ("unbatched", {"FFSM_SESSION_MAX_BATCH": "1"})):
        port = free_port()
        proc = subprocess.Popen([sys.executable, "-m", "service", "--model", str(model), "--port", str(port)],
                                cwd=ROOT, env=env | SESSION_LIMITS | extra, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE)
        try:
            wait_ready(f"http://127.0.0.1:{port}/readyz", 60, proc)
            sess: dict[str, Any] = {}
            for count in SESSION_COUNTS:
                sess[f"n{count}"] = runner(_sessions(port, count, seconds, pid=proc.pid))
                point = sess[f"n{count}"]
                if point["shed_503"] or point["steps_per_s"] < 0.9 * point["steps_per_s_asked"]:
                    break  # past what the worker serves (on a loaded machine p99 may pass 10 ms long before)
            ok = [int(k[1:]) for k, v in sess.items() if v["p99_ms"] < 10.0 and not v["shed_503"]]
            out[label] = sess | {"max_sessions_p99_under_10ms": max(ok) if ok else 0}
        finally:
            proc.terminate()
            proc.wait(20)
    return out


def in_process(n: int = 2000, rounds: int = 5) -> dict[str, Any]:
    """CPU time (``time.thread_time``) per request of the ASGI app called in process, without sockets or
    HTTP parsing: the floor app, ``/healthz``, ``/v1/act`` and a session step (one at a time, and 32
    concurrent, i.e. batched), with and without a token, next to the controller calls alone. Medians
    over ``rounds``; the split of the per-request cost between the framework and the controller."""
    from fastapi import FastAPI
    from pydantic import SecretStr

    from plant.dynamics import PlantState
    from service.app import create_app
    from service.settings import ServiceSettings

    floor = FastAPI()

    @floor.get("/constant")
    async def constant() -> dict[str, str]:
        return {"status": "ok"}

    async def call(app: Any, method: str, path: str, body: bytes, token: str | None) -> None:
        headers = [(b"host", b"x"), (b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
        if token:
            headers.append((b"authorization", f"Bearer {token}".encode()))
        scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method, "scheme": "http",
                 "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "", "headers": headers,
                 "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 8000), "state": {}}
        messages = [{"type": "http.request", "body": body, "more_body": False}]

        async def receive() -> dict[str, Any]:
            return messages.pop() if messages else {"type": "http.disconnect"}

        async def send(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.start" and message["status"] not in (200, 201):
                raise RuntimeError(f"{path}: status {message['status']}")

        await app(scope, receive, send)

    async def per_request(calls: list[Any], concurrent: int) -> float:
        for _ in range(50):
            await asyncio.gather(*[c() for c in calls[:concurrent]])
        t0 = time.thread_time()
        for _ in range(n // concurrent):
            await asyncio.gather(*[c() for c in calls[:concurrent]])
        return (time.thread_time() - t0) / (n // concurrent * concurrent) * 1e6

    async def run(token: str | None) -> dict[str, list[float]]:
        app = create_app(ServiceSettings(model_path=SHIPPED, api_token=SecretStr(token) if token else None,
                                         max_sessions_per_client=4096, overload_busy=1.0))
        out: dict[str, list[float]] = {}
        async with app.router.lifespan_context(app):
            for _ in range(32):
                await call(app, "POST", "/v1/sessions", BODY, token)
            sids = list(app.state.ffsm.serving.sessions._items)
            cases: dict[str, tuple[list[Any], int]] = {"floor_constant_get": ([lambda: call(floor, "GET", "/constant", b"", None)], 1),
                     "healthz": ([lambda: call(app, "GET", "/healthz", b"", token)], 1),
                     "act": ([lambda: call(app, "POST", "/v1/act", BODY, token)] * 32, 1),
                     "act_32_concurrent": ([lambda: call(app, "POST", "/v1/act", BODY, token)] * 32, 32),
                     "session_step": ([lambda s=s: call(app, "POST", f"/v1/sessions/{s}/step", STEP_BODY, token)
                                       for s in sids], 1),
                     "session_step_32_sessions_concurrent": (
                         [lambda s=s: call(app, "POST", f"/v1/sessions/{s}/step", STEP_BODY, token) for s in sids], 32)}
            for _ in range(rounds):
                for name, (calls, conc) in cases.items():
                    out.setdefault(name, []).append(await per_request(calls, conc))
            ctl = app.state.ffsm.serving.controller
            state = PlantState(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0, 0.0]),
                               np.array([0.3, -0.2, 0.1, 0.5, 0.4, -0.3, 0.0]))
            session = ctl.session(state)
            for _ in range(rounds):
                t0 = time.thread_time()
                for _ in range(n):
                    ctl.act(state)
                out.setdefault("controller_act_alone", []).append((time.thread_time() - t0) / n * 1e6)
                t0 = time.thread_time()
                for _ in range(n):
                    session.step(joint_angles=state.joint_angles, base_quaternion_wxyz=state.base_quaternion_wxyz)
                out.setdefault("session_step_alone", []).append((time.thread_time() - t0) / n * 1e6)
        return out

    result: dict[str, Any] = {"unit": "CPU us per request, in process", "load_average_1min": round(os.getloadavg()[0], 2)}
    for label, token in (("no_token", None), ("token", "t" * 32)):
        result[label] = {k: round(float(np.median(v)), 1) for k, v in asyncio.run(run(token)).items()}
    return result


def _start(argv: list[str], env: dict[str, str]) -> tuple[subprocess.Popen[bytes], int]:
    from tests._servers import free_port, wait_ready

    port = free_port()
    argv = [*argv, str(port)] if argv[1] == "-c" else [*argv, "--port", str(port)]
    proc = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    wait_ready(f"http://127.0.0.1:{port}/", 60, proc)
    return proc, port


def _median_of(runs: list[dict[str, float]]) -> dict[str, float]:
    return {k: round(float(np.median([r[k] for r in runs])), 3) for k in runs[0]} | {"runs": len(runs)}


def main(seconds: float = 3.0, rounds: int = 3) -> dict:
    """Every server started at once; ``rounds`` rounds, each measuring every target in turn, so that the
    floor and ``/v1/act`` see the same machine load; medians over the rounds (ratios per round, then their median)."""
    sys.path.insert(0, str(ROOT))
    tmp = tempfile.TemporaryDirectory()
    if SHIPPED.exists():
        model, model_name = SHIPPED, "models/policy.onnx"
    else:
        from bench.bench_runtime import _mlp_2x200

        model, model_name = _mlp_2x200(Path(tmp.name) / "mlp.onnx"), "2x200 MLP (stand-in)"
    env = {k: v for k, v in os.environ.items() if not k.startswith("FFSM_")} | {"FFSM_LOG_LEVEL": "warning"}
    out: dict = {"model": model_name, "seconds_per_point": seconds, "rounds": rounds,
                 "load_average_1min_before": round(os.getloadavg()[0], 2), "cpus": os.cpu_count()}
    serve = [sys.executable, "-m", "service", "--model", str(model)]
    targets = {  # name: (server, request, connection counts)
        "floor_constant_get": ([sys.executable, "-c", FLOOR_APP], _request("GET", "/constant"), (1, 32)),
        "healthz": (serve, _request("GET", "/healthz"), (1, 32)),
        "act": (serve, _request("POST", "/v1/act", BODY), (1, 32)),
        "act_without_batching": (serve, _request("POST", "/v1/act", BODY), (32,)),
        "session_step": (serve, None, (1, 32)),
    }
    runner: Callable[[Coroutine[Any, Any, dict[str, float]]], dict[str, float]]
    try:
        import uvloop

        out["client_loop"] = "uvloop"
        runner = uvloop.run
    except ImportError:
        out["client_loop"] = "asyncio"
        runner = asyncio.run
    procs: dict[str, tuple[subprocess.Popen[bytes], int]] = {}
    runs: dict[str, dict[str, list[dict[str, float]]]] = {name: {} for name in targets}
    try:
        for name, (argv, _, _) in targets.items():
            extra = {"FFSM_ACT_MAX_BATCH": "1"} if name == "act_without_batching" else {}
            procs[name] = _start(argv, env | SESSION_LIMITS | NO_SHEDDING | extra)
        requests = {name: req for name, (_, req, _) in targets.items() if req is not None}
        requests["session_step"] = _session_step_request(procs["session_step"][1])
        for _ in range(rounds):
            for name, (_, _, conns) in targets.items():
                for c in conns:
                    runs[name].setdefault(f"c{c}", []).append(
                        runner(_load(procs[name][1], requests[name], c, seconds, procs[name][0].pid)))
    finally:
        for proc, _ in procs.values():
            proc.terminate()
            proc.wait(20)
    for name, by_conn in runs.items():
        out[name] = {c: _median_of(r) for c, r in by_conn.items()}
    for conn in ("c1", "c32"):
        for name in ("act", "session_step"):
            ratios = [a["requests_per_s"] / f["requests_per_s"]
                      for a, f in zip(runs[name][conn], runs["floor_constant_get"][conn], strict=True)]
            out[f"{name}_vs_floor_{conn}"] = round(float(np.median(ratios)), 3)
            out[f"{name}_vs_floor_{conn}_runs"] = [round(r, 3) for r in ratios]
    out["cold_start"] = _cold_start(model, env)
    out["sessions_33hz"] = _sessions_sweep(model, env, seconds, runner)
    out["load_average_1min_after"] = round(os.getloadavg()[0], 2)
    out["aim"] = "act >= 80% of the floor's requests/s"
    tmp.cleanup()
    print(json.dumps(out))
    return out


def _session_step_request(port: int) -> bytes:
    """The step request of one session created on the server at ``port`` (closed-loop load on one session)."""
    import http.client

    c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    c.request("POST", "/v1/sessions", BODY, {"Content-Type": "application/json"})
    sid = json.loads(c.getresponse().read())["id"]
    return _request("POST", f"/v1/sessions/{sid}/step", STEP_BODY)


PROTOCOL_SERVER = """
import sys, uvicorn
from service.app import create_app
from service.server import server_config
from service.settings import ServiceSettings
port, http = int(sys.argv[1]), sys.argv[2]
settings = ServiceSettings(port=port, log_level="warning")
stock = {} if http == "limited" else {"http": http, "h11_max_incomplete_event_size": settings.max_header_bytes}
uvicorn.Server(server_config(create_app(settings), settings, **stock)).run()
"""
PROTOCOLS = {"httptools": "uvicorn's httptools, no head limit or request deadline",
             "h11": "uvicorn's h11, h11_max_incomplete_event_size = FFSM_MAX_HEADER_BYTES (16 KiB)",
             "limited": "service.server's httptools with limits (ffsm serve)"}


ATTACKER = """
import socket, sys, time
port, seconds, mebibytes, repeat = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == "repeat"
chunk, stop_at, count = b"a" * (1 << 20), time.perf_counter() + seconds, 0
while time.perf_counter() < stop_at and (repeat or count == 0):
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        count += 1
        try:
            s.sendall(b"GET /healthz HTTP/1.1\\r\\nHost: x\\r\\nX-Big: ")
            for _ in range(mebibytes):
                if time.perf_counter() >= stop_at:
                    break
                s.sendall(chunk)
        except OSError:  # cut by the server
            pass
print(count)
"""
"""The unfinished-header attack as its own small process (no numpy, so that its start costs little):
for ``seconds``, connect and stream an unfinished header value of ``mebibytes`` MiB, 1 MiB at a time,
once or (``repeat``) again and again on new connections; prints how many connections it made."""


async def _probe(port: int, seconds: float, hz: float = 33.0) -> dict[str, float]:
    """A ``/v1/act`` client at ``hz`` on one keep-alive connection for ``seconds``: latency percentiles."""
    lat: list[float] = []
    await _session_free_probe(port, time.perf_counter() + seconds, 1.0 / hz, lat)
    arr = np.array(lat) * 1e3
    return {"p50_ms": round(float(np.percentile(arr, 50)), 3), "p99_ms": round(float(np.percentile(arr, 99)), 3),
            "max_ms": round(float(arr.max()), 3), "requests": len(arr)}


async def _session_free_probe(port: int, stop_at: float, period: float, lat: list[float]) -> None:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    request, clock = _request("POST", "/v1/act", BODY), time.perf_counter
    try:
        t_next = clock()
        while t_next < stop_at:
            await asyncio.sleep(max(0.0, t_next - clock()))
            t0 = clock()
            await _exchange(reader, writer, request)
            lat.append(clock() - t0)
            t_next += period
    finally:
        writer.close()


def header_cut(attack_mib: int = 64, tries: int = 5) -> dict[str, Any]:
    """How early the limited protocol refuses the unfinished-header attack, seen from the server (a subclass
    that counts what each connection reads, in process): bytes read from the socket and bytes given to the
    parser before the ``431`` is written, the time from the first byte to it, and how long the connection is
    held after it; and from the client: how many bytes it got into the connection before it was refused."""
    import socket

    from service.app import create_app
    from service.server import server_config
    from service.settings import ServiceSettings
    from tests._servers import free_port

    rows: list[dict[str, float]] = []
    settings = ServiceSettings(model_path=SHIPPED, port=free_port(), log_level="warning")
    config = server_config(create_app(settings), settings)

    class Counting(config.http):  # type: ignore[misc, name-defined]
        def connection_made(self, transport: Any) -> None:
            self.read, self.first, self.refused_at = 0, 0.0, 0.0
            self.refused: dict[str, float] | None = None
            super().connection_made(transport)

        def data_received(self, data: bytes) -> None:
            self.first = self.first or time.perf_counter()
            self.read += len(data)
            super().data_received(data)

        def _refuse(self, reply: bytes) -> None:
            self.refused = {"read_before_431_bytes": self.read, "parsed_before_431_bytes": self._head_bytes,
                            "first_byte_to_431_ms": (time.perf_counter() - self.first) * 1e3}
            self.refused_at = time.perf_counter()
            super()._refuse(reply)

        def connection_lost(self, exc: Exception | None) -> None:
            if self.refused is not None:
                rows.append(self.refused | {"held_after_431_ms": (time.perf_counter() - self.refused_at) * 1e3,
                                            "read_in_all_bytes": self.read})
            super().connection_lost(exc)

    sent_before_refused = []
    with _threaded_server(config, Counting, settings.port):
        for _ in range(tries):
            sent = 0
            with socket.create_connection(("127.0.0.1", settings.port), timeout=10) as sock:
                try:
                    sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: ")
                    for _ in range(attack_mib):
                        sock.sendall(b"a" * (1 << 20))
                        sent += 1 << 20
                except OSError:  # refused: the rest cannot be sent
                    pass
            sent_before_refused.append(sent)
            time.sleep(0.1)
    out: dict[str, Any] = {k: [round(r[k], 3) for r in rows] for k in rows[0]} if rows else {}
    return out | {"client_sent_before_refused_bytes": sent_before_refused}


def protocols(seconds: float = 3.0, attack_mib: int = 64, rounds: int = 2) -> dict[str, Any]:
    """The HTTP protocol choice, measured: for uvicorn's httptools and h11 and the limited httptools of
    ``ffsm serve``, ``POST /v1/act`` requests/s at 1 and 32 connections, and a 33 Hz ``/v1/act`` probe's
    latency alone and while another process streams an unfinished ``attack_mib`` MiB header (``once``, the
    issue's reproducer) or such headers one after another on new connections (``repeat``), and, as the
    control, while the attacker's process starts and sends no header (``control``). The three
    servers run side by side and are measured in turn, ``rounds`` times (each figure: one per round).
    Then :func:`header_cut`: how early the limited protocol refuses the attack."""
    sys.path.insert(0, str(ROOT))
    from tests._servers import free_port, wait_ready

    env = {k: v for k, v in os.environ.items() if not k.startswith("FFSM_")} | {"FFSM_MODEL_PATH": str(SHIPPED)}
    out: dict[str, Any] = {"seconds_per_point": seconds, "attack_mib": attack_mib, "variants": PROTOCOLS,
                           "load_average_1min_before": os.getloadavg()[0]}
    servers = {}
    logs = tempfile.TemporaryFile()
    try:
        for name in PROTOCOLS:
            port = free_port()
            # Output to a file, not a pipe: h11 logs a warning per refused head, which would fill a pipe no one reads.
            # No shedding: the probe measures how long it waits, which a 503 would hide (an unlimited server
            # stalled by the attack is behind its loop's schedule and would shed the probe).
            servers[name] = port, subprocess.Popen([sys.executable, "-c", PROTOCOL_SERVER, str(port), name], cwd=ROOT,
                                                   env=env | NO_SHEDDING, stdout=subprocess.DEVNULL, stderr=logs)
        for port, proc in servers.values():
            wait_ready(f"http://127.0.0.1:{port}/readyz", 120, proc)
        for _ in range(rounds):
            for name, (port, _) in servers.items():
                row = out.setdefault(name, {})
                for c in (1, 32):
                    row.setdefault(f"act_c{c}", []).append(
                        asyncio.run(_load(port, _request("POST", "/v1/act", BODY), c, seconds)))
                row.setdefault("probe_quiet", []).append(asyncio.run(_probe(port, seconds)))
                for mode in ("control", "once", "repeat"):  # control: the attacker's process, sending no header
                    mib = 0 if mode == "control" else attack_mib
                    attacker = subprocess.Popen([sys.executable, "-c", ATTACKER, str(port), str(seconds),
                                                 str(mib), mode], stdout=subprocess.PIPE, text=True)
                    probe = asyncio.run(_probe(port, seconds))
                    probe["attack_connections"] = int(attacker.communicate(timeout=300)[0].strip() or 0)
                    row.setdefault(f"probe_attacked_{mode}", []).append(probe)
    finally:
        for _, proc in servers.values():
            proc.terminate()
            proc.wait(20)
        logs.close()
    out["limited_header_cut"] = header_cut(attack_mib)
    out["load_average_1min_after"] = os.getloadavg()[0]
    print(json.dumps(out))
    return out


CLOSE_RACE_CLIENT = """
import socket, sys, time, random
port, tries, keep_alive, spread = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
get = b"GET /healthz HTTP/1.1\\r\\nHost: x\\r\\n\\r\\n"
tally, rng = {}, random.Random(0)
for _ in range(tries):
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(get)
        reply = b""
        while not reply.endswith(b'"ok"}'):
            reply += s.recv(65536)
        at = time.perf_counter() + keep_alive + rng.uniform(-spread, spread)
        while time.perf_counter() < at:  # busy wait: sleep is too coarse for this
            pass
        s.setblocking(False)
        try:
            closed_before = s.recv(1, socket.MSG_PEEK) == b""  # the server's FIN was already here
        except BlockingIOError:
            closed_before = False
        s.setblocking(True)
        try:
            s.sendall(get)
            answer = s.recv(65536)
        except OSError:
            answer = b""
        key = ("fin_seen_before_send" if closed_before else "sent_on_open_connection") + (
            "_answered" if answer.startswith(b"HTTP/1.1") else "_no_reply")
        tally[key] = tally.get(key, 0) + 1
print(tally)
"""
"""One client process: ``tries`` times, a new keep-alive connection, one ``GET /healthz``, then a second one
written ``keep_alive`` ± ``spread`` s after the first answer (as the server's idle timeout fires); counts the
outcomes by whether the server's close (FIN) had already arrived before the second request was written."""


LOAD_CLIENT = """
import asyncio, sys
sys.path.insert(0, sys.argv[3])
import bench_service
while True:  # a connection idle past the 0.1 s keep-alive (this process held off the CPU) is closed: go on
    try:
        asyncio.run(bench_service._load(int(sys.argv[1]), bench_service._request("POST", "/v1/act", bench_service.BODY),
                                        int(sys.argv[2]), 600.0))
    except (OSError, asyncio.IncompleteReadError):
        pass
"""
"""Closed-loop ``POST /v1/act`` load on ``argv[2]`` connections until killed (the busy server of close_race)."""


def close_race(tries: int = 300, rounds: int = 2) -> dict[str, Any]:
    """Requests racing the close of an idle keep-alive connection (keep-alive timeout 0.1 s): the client of
    :data:`CLOSE_RACE_CLIENT` against a server in this process whose protocol counts what its keep-alive
    timer finds: a request already waiting in the socket (uvicorn's own handler closes, and resets, the
    connection; ffsm's reads and serves it) or nothing (closed). Both on a quiet server and while another
    process loads it with ``POST /v1/act`` on 8 connections (a busy loop reads its sockets later)."""
    import ast

    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    from service.app import create_app
    from service.server import server_config, unread_bytes
    from service.settings import ServiceSettings
    from tests._servers import free_port

    out: dict[str, Any] = {"load_average_1min_before": os.getloadavg()[0], "tries": tries, "keep_alive_s": 0.1}
    for variant in ("uvicorn_close", "ffsm_close"):
        settings = ServiceSettings(model_path=SHIPPED, port=free_port(), log_level="warning", keep_alive_s=0.1,
                                   request_timeout_s=60, overload_busy=1)
        config = server_config(create_app(settings), settings)
        found: dict[str, int] = {}

        class Counting(config.http):  # type: ignore[misc, name-defined]
            counts, uvicorns = found, variant == "uvicorn_close"

            def timeout_keep_alive_handler(self) -> None:
                key = "timer_found_a_request_waiting" if unread_bytes(self.transport) else "timer_found_nothing"
                self.counts[key] = self.counts.get(key, 0) + 1
                if self.uvicorns:
                    HttpToolsProtocol.timeout_keep_alive_handler(self)
                else:
                    super().timeout_keep_alive_handler()

        with _threaded_server(config, Counting, settings.port):
            for _ in range(rounds):
                for load in (0, 8):
                    loader = subprocess.Popen([sys.executable, "-c", LOAD_CLIENT, str(settings.port), str(load),
                                               str(ROOT / "bench")], cwd=ROOT) if load else None
                    found.clear()
                    client = subprocess.run([sys.executable, "-c", CLOSE_RACE_CLIENT, str(settings.port), str(tries),
                                             "0.1", "0.003"], capture_output=True, text=True, check=True)
                    if loader is not None:
                        loader.kill()
                        loader.wait(10)
                    out.setdefault(variant, {}).setdefault(f"connections_loading_{load}", []).append(
                        dict(ast.literal_eval(client.stdout.strip())) | {"server": dict(found)})
    out["load_average_1min_after"] = os.getloadavg()[0]
    print(json.dumps(out))
    return out


NODE_CLIENT = """
const [url, gap, n] = [process.argv[1], Number(process.argv[2]), Number(process.argv[3])];
(async () => {
  const out = [];
  for (let i = 0; i < n; i++) {
    try { const r = await fetch(url); await r.text(); out.push(r.status); }
    catch (e) { out.push(String(e.cause ? e.cause.code : e.message)); }
    await new Promise(done => setTimeout(done, gap));
  }
  console.log(JSON.stringify(out));
})();
"""
"""Node's ``fetch`` (undici, which honours ``Keep-Alive: timeout``): ``n`` requests ``gap`` ms apart."""


def keep_alive_hint(requests: int = 6, keep_alive_s: float = 2.0) -> dict[str, Any]:
    """Whether a client that honours ``Keep-Alive: timeout`` closes first: Node's ``fetch`` (when ``node`` is
    installed) sends a request every ``keep_alive_s`` less 10 ms, against a server in this process with and
    without the hint; counts who closed each idle connection first."""
    import shutil

    from service.app import create_app
    from service.server import server_config
    from service.settings import ServiceSettings
    from tests._servers import free_port

    if shutil.which("node") is None:
        return {"skipped": "node is not installed"}
    out: dict[str, Any] = {}
    for hint in (True, False):
        settings = ServiceSettings(model_path=SHIPPED, port=free_port(), log_level="warning", keep_alive_s=keep_alive_s)
        config = server_config(create_app(settings), settings, **({} if hint else {"headers": []}))
        closed = {"by_the_client": 0, "by_the_server_keep_alive_timer": 0}

        class Counting(config.http):  # type: ignore[misc, name-defined]
            counts = closed

            def eof_received(self) -> bool | None:
                self.counts["by_the_client"] += 1
                return super().eof_received()

            def timeout_keep_alive_handler(self) -> None:
                self.counts["by_the_server_keep_alive_timer"] += 1
                super().timeout_keep_alive_handler()

        with _threaded_server(config, Counting, settings.port):
            closed.update(by_the_client=0, by_the_server_keep_alive_timer=0)  # not wait_ready's connection
            node = subprocess.run(["node", "-e", NODE_CLIENT, f"http://127.0.0.1:{settings.port}/healthz",
                                   str(int(keep_alive_s * 1000) - 10), str(requests)], capture_output=True, text=True,
                                  check=True, timeout=120)
        out["with_hint" if hint else "without_hint"] = {"answers": json.loads(node.stdout), "closed": dict(closed)}
    return out


PLAN_EXECUTORS = {"processes-1": {"FFSM_PLAN_PROCESSES": "true", "FFSM_PLAN_WORKERS": "1"},
                  "threads-1": {"FFSM_PLAN_PROCESSES": "false", "FFSM_PLAN_WORKERS": "1"},
                  "processes-2": {"FFSM_PLAN_PROCESSES": "true", "FFSM_PLAN_WORKERS": "2"},
                  "threads-2": {"FFSM_PLAN_PROCESSES": "false", "FFSM_PLAN_WORKERS": "2"}}
"""Where ``bench_service.py planning`` has the server plan: worker processes (the default) or threads, 1 or 2."""


def planning(sessions: int = 20, steps: int = 300, sweep_s: float = 3.0,
             sweep_counts: tuple[int, ...] = (8, 16, 32, 48, 64, 96), together: int = 8) -> dict[str, Any]:
    """``dls-plan`` sessions on a real server (the shipped model and path ranker, the default planner: 6 + 24
    plans per session), for each of :data:`PLAN_EXECUTORS` in one run: the latency of ``POST /v1/sessions``
    with ``"controller": "dls-plan"`` for ``sessions`` held-out (start, target) pairs of the reach domain (one
    at a time), the server's own planning time, and the wall time of ``together`` such creations asked for at
    once (plannings per second), and the step latency of a policy session stepped as fast as it answers while as
    many ``dls-plan`` sessions plan beside it as the server has workers; with one worker, also the latency of one
    step of a policy session and of a ``dls-plan`` session (``steps`` each, one at a time, medians); with one
    worker process, how many ``dls-plan`` sessions (planned first) one server steps at 33 Hz for ``sweep_s`` seconds, as the policy sessions' sweep of
    :func:`main` (each steps alone: its own planner state)."""
    out: dict[str, Any] = {"sessions": sessions, "together": together,
                           "load_average_1min_before": round(os.getloadavg()[0], 2)}
    for name, extra in PLAN_EXECUTORS.items():
        out[name] = _planning(sessions, steps, sweep_s, sweep_counts if name == "processes-1" else (), together,
                              extra, full=name.endswith("-1"))
    out["load_average_1min_after"] = round(os.getloadavg()[0], 2)
    return out


def _planning(sessions: int, steps: int, sweep_s: float, sweep_counts: tuple[int, ...], together: int,
              extra: dict[str, str], full: bool) -> dict[str, Any]:
    import threading

    import httpx

    sys.path.insert(0, str(ROOT))
    from plant.batch import EnvConfig
    from plant.domain import DEFAULT_DOMAIN
    from training.evaluate import held_out_pairs

    starts, targets = held_out_pairs(sessions, 50_023, DEFAULT_DOMAIN, EnvConfig())
    env = {k: v for k, v in os.environ.items() if not k.startswith("FFSM_")} | {"FFSM_LOG_LEVEL": "warning"}
    proc, port = _start([sys.executable, "-m", "service", "--model", str(SHIPPED)], env | SESSION_LIMITS | extra)
    base = {"base_position": [0.0, 0.0, 1.0], "base_quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}
    out: dict[str, Any] = {"settings": extra}

    def body(i: int, controller: str) -> dict[str, Any]:
        return base | {"joint_angles": starts[i].tolist(), "target_position": targets.position[i].tolist(),
                       "target_direction": targets.direction[i].tolist(), "controller": controller}

    def step_ms(c: httpx.Client, sid: str, q: list[float]) -> float:
        t0 = time.perf_counter()
        r = c.post(f"/v1/sessions/{sid}/step", json={"joint_angles": q})
        r.raise_for_status()
        return (time.perf_counter() - t0) * 1e3

    def create(i: int) -> float:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=120) as other:
            t0 = time.perf_counter()
            r = other.post("/v1/sessions", json=body(i % sessions, "dls-plan"))
            r.raise_for_status()
            other.delete(f"/v1/sessions/{r.json()['id']}")
            return time.perf_counter() - t0

    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=120) as c:
            created, planned, predicted = [], [], 0
            for i in range(sessions):
                t0 = time.perf_counter()
                r = c.post("/v1/sessions", json=body(i, "dls-plan"))
                r.raise_for_status()
                created.append(time.perf_counter() - t0)
                planned.append(r.json()["plan"]["planning_s"])
                predicted += r.json()["plan"]["predicted_success_s"] is not None
                c.delete(f"/v1/sessions/{r.json()['id']}")
            out["create_s"] = {"median": round(float(np.median(created)), 3), "p90": round(float(np.quantile(created, 0.9)), 3),
                               "max": round(max(created), 3)}
            out["planning_s_median"] = round(float(np.median(planned)), 3)
            out["predicted_success"] = f"{predicted}/{sessions}"
            t0 = time.perf_counter()
            with ThreadPoolExecutor(together) as pool:
                each = list(pool.map(create, range(together)))
            wall = time.perf_counter() - t0
            out["together"] = {"wall_s": round(wall, 3), "plannings_per_s": round(together / wall, 3),
                               "create_s_max": round(max(each), 3)}
            if full:
                for kind in ("policy", "dls-plan"):
                    sid = c.post("/v1/sessions", json=body(0, kind)).json()["id"]
                    lat = [step_ms(c, sid, starts[0].tolist()) for _ in range(steps)]
                    out[f"step_ms_{kind}"] = {"median": round(float(np.median(lat)), 3),
                                              "p99": round(float(np.quantile(lat, 0.99)), 3)}
            # a policy session stepped flat out while as many sessions plan as the server has workers
            sid = c.post("/v1/sessions", json=body(0, "policy")).json()["id"]
            beside_plans = int(extra["FFSM_PLAN_WORKERS"])
            result: list[float] = []
            planners = [threading.Thread(target=lambda i=i: result.append(create(1 + i))) for i in range(beside_plans)]
            for t in planners:
                t.start()
            beside = []
            while any(t.is_alive() for t in planners):
                beside.append(step_ms(c, sid, starts[0].tolist()))
            for t in planners:
                t.join()
            out["policy_steps_while_planning"] = {
                "plannings": beside_plans, "steps": len(beside), "median_ms": round(float(np.median(beside)), 3),
                "p99_ms": round(float(np.quantile(beside, 0.99)), 3), "max_ms": round(max(beside), 3),
                "planning_create_s": round(max(result), 3)}
            c.delete(f"/v1/sessions/{sid}")
            sweep: dict[str, Any] = {}
            for count in sweep_counts:  # dls-plan sessions planned first, then all stepping at 33 Hz
                sids = [c.post("/v1/sessions", json=body(i % sessions, "dls-plan")).json()["id"] for i in range(count)]
                point = asyncio.run(_sessions(port, count, sweep_s, pid=proc.pid, sids=sids))
                sweep[f"n{count}"] = point
                for sid in sids:
                    c.delete(f"/v1/sessions/{sid}")
                if point["shed_503"] or point["steps_per_s"] < 0.9 * point["steps_per_s_asked"]:
                    break
            if sweep:
                ok = [int(k[1:]) for k, v in sweep.items() if v["p99_ms"] < 10.0 and not v["shed_503"]]
                out["dls_plan_sessions_at_33hz"] = sweep | {"max_sessions_p99_under_10ms": max(ok) if ok else 0}
    finally:
        proc.terminate()
        proc.wait(20)
    return out


if __name__ == "__main__":
    if sys.argv[1:2] == ["protocols"]:  # python bench/bench_service.py protocols [seconds [attack MiB [rounds]]]
        protocols(*(f(v) for f, v in zip((float, int, int), sys.argv[2:], strict=False)))
    elif sys.argv[1:2] == ["close-race"]:  # python bench/bench_service.py close-race [tries [rounds]]
        sys.path.insert(0, str(ROOT))
        close_race(*(int(v) for v in sys.argv[2:4]))
    elif sys.argv[1:2] == ["keep-alive-hint"]:  # python bench/bench_service.py keep-alive-hint
        sys.path.insert(0, str(ROOT))
        print(json.dumps(keep_alive_hint()))
    elif sys.argv[1:2] == ["planning"]:  # python bench/bench_service.py planning [sessions [steps]]
        given = [int(v) for v in sys.argv[2:4]] + [20, 300][len(sys.argv[2:4]):]
        print(json.dumps(planning(given[0], given[1])))
    elif sys.argv[1:2] == ["in-process"]:  # python bench/bench_service.py in-process
        sys.path.insert(0, str(ROOT))
        print(json.dumps(in_process()))
    else:  # python bench/bench_service.py [seconds [rounds]]
        main(float(sys.argv[1]) if len(sys.argv) > 1 else 3.0, int(sys.argv[2]) if len(sys.argv) > 2 else 3)
