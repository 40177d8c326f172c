"""Requests/s and latency of ``POST /v1/act`` on loopback at 1 and 32 connections, next to the
framework's floor (a constant ``GET`` of a bare FastAPI app) measured the same way.

Servers run as separate uvicorn processes (uvloop + httptools when installed, as ``ffsm serve``);
the load comes from one asyncio process with raw keep-alive HTTP/1.1 connections. Prints one JSON object.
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


def _request(method: str, path: str, body: bytes = b"") -> bytes:
    head = f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n"
    if body:
        head += f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n"
    return head.encode() + b"\r\n" + body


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
    for c in ("c1", "c32"):
        out[f"act_vs_floor_{c}"] = round(out["act"][c]["requests_per_s"] / out["floor_constant_get"][c]["requests_per_s"], 3)
    out["aim"] = "act >= 80% of the floor's requests/s"
    tmp.cleanup()
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main(float(sys.argv[1]) if len(sys.argv) > 1 else 3.0)
