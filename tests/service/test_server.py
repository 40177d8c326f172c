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

from runtime.model_file import sha256_of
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
    assert "Traceback" not in out.stderr, out.stderr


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


# -- operator pins and model files: one line, at once, under ffsm serve and under uvicorn --factory ----------------

def _pinned_models(folder: Path) -> dict[str, tuple[Path, list[str], str]]:
    """name: (model file, extra ``ffsm serve`` flags, what the one line must name)."""
    from plant import model_format as mf
    from tests.runtime.models import constant_model, default_metadata, mlp_model, save

    paper = '{"kind": "single", "position": [0.5, 1.6, 1.0], "direction": [0, 1, 0]}'
    good = save(mlp_model(seed=3), folder / "good.onnx")
    return {
        "x10 rates": (save(constant_model([1.4975] * 7, default_metadata(**{mf.KEY_ACTION_LIMIT: "1.5"})),
                           folder / "x10.onnx"), [], "FFSM_JOINT_RATE_LIMIT (--joint-rate-limit): the model's "
                                                    "action_limit 1.5 rad/s exceeds the plant's joint-rate limit 0.15"),
        "stricter plant": (good, ["--joint-rate-limit", "0.1"], "action_limit 0.15 rad/s exceeds the plant's "
                                                               "joint-rate limit 0.1 rad/s"),
        "dt": (save(mlp_model(metadata=default_metadata(**{mf.KEY_DT: "0.05"})), folder / "dt.onnx"), [],
               "FFSM_CONTROL_DT (--control-dt): the model's dt is 0.05 s, the plant runs at 0.03 s"),
        "any target": (save(mlp_model(metadata=default_metadata(**{mf.KEY_TARGET_DOMAIN: '{"kind": "any"}'})),
                            folder / "any.onnx"), ["--target-domain", paper],
                       "FFSM_TARGET_DOMAIN (--target-domain): the model's target domain {\"kind\": \"any\"} is not "
                       "inside the allowed"),
        "sha256": (good, ["--model-sha256", "0" * 64], "FFSM_MODEL_SHA256 (--model-sha256): the model's sha256 is "),
    }


@pytest.mark.parametrize("case", ["x10 rates", "stricter plant", "dt", "any target", "sha256"])
def test_serve_refuses_a_model_outside_the_pins_in_one_line(tmp_path, case: str) -> None:
    model, flags, names = _pinned_models(tmp_path)[case]
    out = subprocess.run([sys.executable, "-m", "ffsm", "serve", "--model", str(model), "--port", str(free_port()),
                          *flags], capture_output=True, text=True, timeout=60, env=_env(), cwd=ROOT)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ffsm serve: error: ") and names in lines[0], out.stderr


def test_uvicorn_factory_refuses_a_model_outside_the_pins_in_one_clean_line(tmp_path) -> None:
    model, _, names = _pinned_models(tmp_path)["x10 rates"]
    out = subprocess.run([sys.executable, "-m", "uvicorn", "--factory", "service.app:app_from_env",
                          "--port", str(free_port())], capture_output=True, text=True, timeout=60, cwd=ROOT,
                         env=_env(FFSM_MODEL_PATH=str(model)))
    assert out.returncode == 3, out.stderr
    assert "Traceback" not in out.stderr and names in out.stderr, out.stderr
    assert sum("cannot start" in line for line in out.stderr.splitlines()) == 1, out.stderr


def test_serve_accepts_a_model_inside_the_pins_and_pins_its_rate_box(tmp_path) -> None:
    """A model slower than the plant is served; its own limit (the smaller) is the filter's rate box."""
    from plant import model_format as mf
    from tests.runtime.models import constant_model, default_metadata, save

    slow = save(constant_model([0.09] * 7, default_metadata(**{mf.KEY_ACTION_LIMIT: "0.1"})), tmp_path / "slow.onnx")
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "ffsm", "serve", "--port", str(port), "--model", str(slow),
                             "--model-sha256", sha256_of(slow), "--target-domain",
                             '{"kind": "box", "position_low": [0, 1, 0.5], "position_high": [1, 2, 1.5], '
                             '"direction": [0, 1, 0], "max_angle": 0.5}'],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=_env(), cwd=ROOT, text=True)
    try:
        assert wait_ready(f"http://127.0.0.1:{port}/readyz", 60, proc) == 200
        rates = httpx.post(f"http://127.0.0.1:{port}/v1/act", json=STATE, timeout=5).json()["joint_rates"]
        assert max(abs(r) for r in rates) <= 0.1 + 1e-12
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=20)
    assert "rate box 0.1 rad/s, dt 0.03 s" in out, out[-2000:]


@pytest.mark.parametrize("kind", ["named pipe", "directory"])
def test_serve_refuses_a_model_path_that_is_not_a_regular_file_at_once(tmp_path, kind: str) -> None:
    path = tmp_path / "policy.onnx"
    if kind == "named pipe":
        os.mkfifo(path)  # opened for reading, it would block until a writer comes: for ever
    else:
        path.mkdir()
    for argv, env in ((["-m", "ffsm", "serve", "--model", str(path)], _env()),
                      (["-m", "uvicorn", "--factory", "service.app:app_from_env"], _env(FFSM_MODEL_PATH=str(path)))):
        out = subprocess.run([sys.executable, *argv, "--port", str(free_port())], capture_output=True, text=True,
                             timeout=60, env=env, cwd=ROOT)
        assert out.returncode in (2, 3) and f"not a file (a {kind}; expected a regular file)" in out.stderr, out.stderr
        assert "Traceback" not in out.stderr, out.stderr


def test_validate_drives_a_token_protected_service_with_its_token(live_server, monkeypatch, capsys) -> None:
    from ffsm.cli import main

    for key in [k for k in os.environ if k.startswith("FFSM_")]:
        monkeypatch.delenv(key)
    argv = ["validate", "--url", live_server.url, "--scenario", "paper", "--runs", "1", "--max-steps", "5"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "HTTP 401" in err and "--token" in err, err
    assert main([*argv, "--token", TOKEN]) in (0, 1)  # 5 steps do not reach the target: the criterion fails
    assert "401" not in capsys.readouterr().err
    monkeypatch.setenv("FFSM_API_TOKEN", TOKEN)
    assert main(argv) in (0, 1)
    assert "401" not in capsys.readouterr().err
