"""Requests/s and latency of ``POST /v1/act`` on loopback at 1 and 32 connections, next to the
framework's floor (a constant ``GET`` of a bare FastAPI app) measured the same way.

Servers run as separate uvicorn processes (uvloop + httptools when installed, as ``ffsm serve``);
the load comes from one asyncio process with raw keep-alive HTTP/1.1 connections. Also: the time from
the process start to ``/readyz`` 200 and the latency of the first ``POST /v1/act`` after it (the
plant kernels warm in the lifespan), and how many sessions stepping at 33 Hz one worker serves with a
p99 step latency under 10 ms. Prints one JSON object.
"""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "models" / "policy.onnx"
STEP_BODY = json.dumps({"joint_angles": [0.31, -0.2, 0.1, 0.5, 0.4, -0.3, 0.0],
                        "base_quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}).encode()
SESSION_COUNTS = (16, 32, 64, 128, 256)
BODY = json.dumps({"joint_angles": [0.3, -0.2, 0.1, 0.5, 0.4, -0.3, 0.0], "base_position": [0.0, 0.0, 1.0],
                   "base_quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}).encode()
FLOOR_APP = """
import sys, uvicorn
from fastapi import FastAPI
app = FastAPI()
@app.get("/constant")
async def constant():
    return {"status": "ok"}
uvicorn.run(app, host="127.0.0.1", port=int(sys.argv[1]), log_level="warning", access_log=False)
"""


async def _connection(port: int, request: bytes, stop_at: float, lat: list[float]) -> None:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    clock = time.perf_counter
    try:
        while clock() < stop_at:
            t0 = clock()
            writer.write(request)
            head = await reader.readuntil(b"\r\n\r\n")
            if not head.startswith(b"HTTP/1.1 200"):
                raise RuntimeError(head[:100].decode(errors="replace"))
            i = head.lower().index(b"content-length:")
            n = int(head[i + 15:head.index(b"\r\n", i)])
            await reader.readexactly(n)
            lat.append(clock() - t0)
    finally:
        writer.close()


async def _load(port: int, request: bytes, connections: int, seconds: float) -> dict[str, float]:
    lat: list[float] = []
    warm_stop = time.perf_counter() + 0.5
    await asyncio.gather(*[_connection(port, request, warm_stop, []) for _ in range(connections)])
    t0 = time.perf_counter()
    await asyncio.gather(*[_connection(port, request, t0 + seconds, lat) for _ in range(connections)])
    wall = time.perf_counter() - t0
    arr = np.array(lat) * 1e3
    return {"requests_per_s": round(len(arr) / wall, 1), "p50_ms": round(float(np.percentile(arr, 50)), 3),
            "p99_ms": round(float(np.percentile(arr, 99)), 3), "requests": len(arr)}


async def _session_client(port: int, stop_at: float, period: float, lat: list[float]) -> None:
    """One session: create it, then step it every ``period`` s (absolute schedule) until ``stop_at``."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)

    async def call(request: bytes) -> bytes:
        writer.write(request)
        head = await reader.readuntil(b"\r\n\r\n")
        if not head.startswith((b"HTTP/1.1 200", b"HTTP/1.1 201")):
            raise RuntimeError(head[:100].decode(errors="replace"))
        i = head.lower().index(b"content-length:")
        return await reader.readexactly(int(head[i + 15:head.index(b"\r\n", i)]))

    clock = time.perf_counter
    try:
        sid = json.loads(await call(_request("POST", "/v1/sessions", BODY)))["id"]
        step = _request("POST", f"/v1/sessions/{sid}/step", STEP_BODY)
        t_next = clock() + period * np.random.default_rng().uniform()  # spread the phases
        while t_next < stop_at:
            await asyncio.sleep(max(0.0, t_next - clock()))
            t0 = clock()
            await call(step)
            lat.append(clock() - t0)
            t_next += period
    finally:
        writer.close()


async def _sessions(port: int, count: int, seconds: float, hz: float = 33.0) -> dict[str, float]:
    lat: list[float] = []
    stop = time.perf_counter() + seconds
    await asyncio.gather(*[_session_client(port, stop, 1.0 / hz, lat) for _ in range(count)])
    arr = np.array(lat) * 1e3
    return {"p50_ms": round(float(np.percentile(arr, 50)), 3), "p99_ms": round(float(np.percentile(arr, 99)), 3),
            "steps": len(arr), "steps_per_s": round(len(arr) / seconds, 1)}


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


def _request(method: str, path: str, body: bytes = b"") -> bytes:
    head = f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n"
    if body:
        head += f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n"
    return head.encode() + b"\r\n" + body


def _sessions_sweep(model: Path, env: dict[str, str], seconds: float,
                    runner: Callable[[Coroutine[Any, Any, dict[str, float]]], dict[str, float]]) -> dict[str, Any]:
    """Sessions stepping at 33 Hz on one ``ffsm serve``: more and more of them until p99 reaches 10 ms."""
    from tests._servers import free_port, wait_ready

    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "service", "--model", str(model), "--port", str(port)], cwd=ROOT,
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        wait_ready(f"http://127.0.0.1:{port}/readyz", 60, proc)
        sess: dict[str, Any] = {}
        for count in SESSION_COUNTS:
            sess[f"n{count}"] = runner(_sessions(port, count, seconds))
            if sess[f"n{count}"]["p99_ms"] >= 10.0:
                break
        ok = [int(k[1:]) for k, v in sess.items() if v["p99_ms"] < 10.0]
        return sess | {"max_sessions_p99_under_10ms": max(ok) if ok else 0}
    finally:
        proc.terminate()
        proc.wait(20)


def main(seconds: float = 3.0) -> dict:
    sys.path.insert(0, str(ROOT))
    from tests._servers import free_port, wait_ready  # the one readiness helper of tests and benches

    tmp = tempfile.TemporaryDirectory()
    if SHIPPED.exists():
        model, model_name = SHIPPED, "models/policy.onnx"
    else:
        from bench.bench_runtime import _mlp_2x200

        model, model_name = _mlp_2x200(Path(tmp.name) / "mlp.onnx"), "2x200 MLP (stand-in)"
    env = {k: v for k, v in os.environ.items() if not k.startswith("FFSM_")} | {"FFSM_LOG_LEVEL": "warning"}
    out: dict = {"model": model_name, "seconds_per_point": seconds}
    targets = {
        "floor_constant_get": ([sys.executable, "-c", FLOOR_APP], _request("GET", "/constant")),
        "healthz": ([sys.executable, "-m", "service", "--model", str(model)], _request("GET", "/healthz")),
        "act": ([sys.executable, "-m", "service", "--model", str(model)], _request("POST", "/v1/act", BODY)),
        "act_without_batching": ([sys.executable, "-m", "service", "--model", str(model)],
                                 _request("POST", "/v1/act", BODY)),
    }
    runner: Callable[[Coroutine[Any, Any, dict[str, float]]], dict[str, float]]
    try:
        import uvloop

        out["client_loop"] = "uvloop"
        runner = uvloop.run
    except ImportError:
        out["client_loop"] = "asyncio"
        runner = asyncio.run
    for name, (argv, request) in targets.items():
        port = free_port()
        argv = [*argv, str(port)] if name == "floor_constant_get" else [*argv, "--port", str(port)]
        run_env = env | ({"FFSM_ACT_MAX_BATCH": "1"} if name == "act_without_batching" else {})
        proc = subprocess.Popen(argv, cwd=ROOT, env=run_env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            wait_ready(f"http://127.0.0.1:{port}/", 60, proc)
            conns = (32,) if name == "act_without_batching" else (1, 32)
            out[name] = {f"c{c}": runner(_load(port, request, c, seconds)) for c in conns}
        finally:
            proc.terminate()
            proc.wait(20)
    out["cold_start"] = _cold_start(model, env)
    out["sessions_33hz"] = _sessions_sweep(model, env, seconds, runner)
    for c in ("c1", "c32"):
        out[f"act_vs_floor_{c}"] = round(out["act"][c]["requests_per_s"] / out["floor_constant_get"][c]["requests_per_s"], 3)
    out["aim"] = "act >= 80% of the floor's requests/s"
    tmp.cleanup()
    print(json.dumps(out))
    return out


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
            writer.write(request)
            head = await reader.readuntil(b"\r\n\r\n")
            if not head.startswith(b"HTTP/1.1 200"):
                raise RuntimeError(head[:100].decode(errors="replace"))
            i = head.lower().index(b"content-length:")
            await reader.readexactly(int(head[i + 15:head.index(b"\r\n", i)]))
            lat.append(clock() - t0)
            t_next += period
    finally:
        writer.close()


def protocols(seconds: float = 3.0, attack_mib: int = 64, rounds: int = 2) -> dict[str, Any]:
    """The HTTP protocol choice, measured: for uvicorn's httptools and h11 and the limited httptools of
    ``ffsm serve``, ``POST /v1/act`` requests/s at 1 and 32 connections, and a 33 Hz ``/v1/act`` probe's
    latency alone and while another process streams an unfinished ``attack_mib`` MiB header (``once``, the
    issue's reproducer) or such headers one after another on new connections (``repeat``), and, as the
    control, while the attacker's process starts and sends no header (``control``). The three
    servers run side by side and are measured in turn, ``rounds`` times (each figure: one per round)."""
    sys.path.insert(0, str(ROOT))
    from tests._servers import free_port, wait_ready

    env = {k: v for k, v in os.environ.items() if not k.startswith("FFSM_")} | {"FFSM_MODEL_PATH": str(SHIPPED)}
    out: dict[str, Any] = {"seconds_per_point": seconds, "attack_mib": attack_mib, "variants": PROTOCOLS}
    servers = {}
    logs = tempfile.TemporaryFile()
    try:
        for name in PROTOCOLS:
            port = free_port()
            # Output to a file, not a pipe: h11 logs a warning per refused head, which would fill a pipe no one reads.
            servers[name] = port, subprocess.Popen([sys.executable, "-c", PROTOCOL_SERVER, str(port), name], cwd=ROOT,
                                                   env=env, stdout=subprocess.DEVNULL, stderr=logs)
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
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    if sys.argv[1:2] == ["protocols"]:  # python bench/bench_service.py protocols [seconds [attack MiB [rounds]]]
        protocols(*(f(v) for f, v in zip((float, int, int), sys.argv[2:], strict=False)))
    else:
        main(float(sys.argv[1]) if len(sys.argv) > 1 else 3.0)
