"""A real uvicorn server on a free loopback port, and ``ffsm serve`` as a process."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from tests._servers import free_port, wait_ready
from tests.service.conftest import TOKEN

STATE = {"joint_angles": [0.3, -0.2, 0.1, 0.5, 0.4, -0.3, 0.0], "base_position": [0.0, 0.0, 1.0],
         "base_quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}
AUTH = {"Authorization": f"Bearer {TOKEN}"}
ROOT = Path(__file__).resolve().parents[2]


def test_live_server_act_and_session_over_http(live_server) -> None:
    with httpx.Client(base_url=live_server.url, timeout=10) as c:
        assert c.get("/healthz").status_code == 200
        assert c.get("/readyz").json()["status"] == "ready"
        assert c.post("/v1/act", json=STATE).status_code == 401
        for _ in range(20):  # keep-alive connection, repeated calls
            r = c.post("/v1/act", json=STATE, headers=AUTH)
            assert r.status_code == 200 and len(r.json()["joint_rates"]) == 7
        sid = c.post("/v1/sessions", json=STATE, headers=AUTH).json()["id"]
        assert c.post(f"/v1/sessions/{sid}/step", json={}, headers=AUTH).json()["step"] == 1
        r = c.post("/v1/act", content=json.dumps(STATE).replace("0.4", "NaN"),
                   headers=AUTH | {"content-type": "application/json"})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "joint_angles", 4]


def _raw_request(port: int, head: str, body: bytes = b"") -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(head.encode() + body)
        data = b""
        while b"\r\n\r\n" not in data:
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
        return data


@pytest.mark.parametrize("megabytes", [5, 50])
def test_live_server_refuses_large_bodies_before_reading_them(live_server, megabytes: int) -> None:
    size = megabytes * 1024 * 1024
    head = (f"POST /v1/act HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {TOKEN}\r\n"
            f"Content-Type: application/json\r\nContent-Length: {size}\r\n\r\n")
    reply = _raw_request(live_server.port, head, b"{" + b" " * 1000)
    assert reply.startswith(b"HTTP/1.1 413"), reply[:200]


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("FFSM_")}
    env.update(extra)
    return env


def test_serve_refuses_a_missing_model(tmp_path) -> None:
    out = subprocess.run([sys.executable, "-m", "ffsm", "serve", "--model", str(tmp_path / "none.onnx"),
                          "--port", str(free_port())], capture_output=True, text=True, timeout=60, env=_env(),
                         cwd=ROOT)
    assert out.returncode == 2
    assert "none.onnx" in out.stderr and "not found" in out.stderr and "Traceback" not in out.stderr


def test_serve_refuses_a_corrupt_model(tmp_path) -> None:
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x08\x07garbage" * 100)
    out = subprocess.run([sys.executable, "-m", "service", "--model", str(bad), "--port", str(free_port())],
                         capture_output=True, text=True, timeout=60, env=_env(), cwd=ROOT)
    assert out.returncode == 2 and "bad.onnx" in out.stderr and "not a loadable ONNX model" in out.stderr


def test_uvicorn_factory_with_a_bad_model_stops_in_the_lifespan(tmp_path) -> None:
    """Started by uvicorn directly (no pre-check), the lifespan refuses the model: non-zero exit."""
    out = subprocess.run([sys.executable, "-m", "uvicorn", "--factory", "service.app:app_from_env",
                          "--port", str(free_port())], capture_output=True, text=True, timeout=60, cwd=ROOT,
                         env=_env(FFSM_MODEL_PATH=str(tmp_path / "missing.onnx")))
    assert out.returncode != 0
    assert "cannot start" in out.stderr and "missing.onnx" in out.stderr and "not found" in out.stderr


def test_serve_refuses_public_bind_without_token(model_path) -> None:
    out = subprocess.run([sys.executable, "-m", "ffsm", "serve", "--host", "0.0.0.0", "--model", str(model_path),
                          "--port", str(free_port())], capture_output=True, text=True, timeout=60, env=_env(),
                         cwd=ROOT)
    assert out.returncode == 2 and "refusing to bind 0.0.0.0 without FFSM_API_TOKEN" in out.stderr


def test_serve_runs_uvicorn_on_loopback_by_default(model_path) -> None:
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "ffsm", "serve", "--port", str(port), "--model", str(model_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=_env(), cwd=ROOT)
    try:
        assert wait_ready(f"http://127.0.0.1:{port}/readyz", 60, proc) == 200
        act = httpx.post(f"http://127.0.0.1:{port}/v1/act", json=STATE, timeout=5)
        assert act.status_code == 200  # no token configured: loopback only, no auth
        ip = socket.gethostbyname(socket.gethostname())
        if not ip.startswith("127."):  # a non-loopback address exists: the server must not answer on it
            with pytest.raises(httpx.ConnectError, match=r"[Cc]onnection refused|Errno"):
                httpx.get(f"http://{ip}:{port}/healthz", timeout=2)
    finally:
        proc.terminate()
        proc.wait(20)


@pytest.mark.slow
def test_serve_warms_the_plant_kernels_before_it_reports_ready(model_path, tmp_path) -> None:
    """With an empty kernel cache, `ffsm serve` compiles the kernels in its lifespan: /readyz is
    not ready (no answer) until they are, the cache is written, and the log says so first."""
    cache = tmp_path / "numba-cache"
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "ffsm", "serve", "--port", str(port), "--model", str(model_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=_env(NUMBA_CACHE_DIR=str(cache)),
                            cwd=ROOT, text=True)
    try:
        assert wait_ready(f"http://127.0.0.1:{port}/readyz", 180, proc) == 200
        assert any(cache.rglob("*.nbi")), "the kernels were not compiled into the cache before ready"
        assert httpx.post(f"http://127.0.0.1:{port}/v1/act", json=STATE, timeout=5).status_code == 200
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=20)
    warm = out.find("plant kernels ready")
    assert warm >= 0 and "(disk cache)" in out, out[-3000:]
    assert warm < out.find("serving model"), out[-3000:]
