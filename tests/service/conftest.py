from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests._servers import free_port, wait_ready
from tests.runtime.models import mlp_model, save


def pytest_configure(config: pytest.Config) -> None:
    # starlette's TestClient still works with httpx; it only announces a future switch.
    config.addinivalue_line("filterwarnings", "ignore:Using `httpx` with `starlette.testclient`")

TOKEN = "s3cret-token-for-tests"


@pytest.fixture(autouse=True)
def _plan_in_threads(monkeypatch: pytest.MonkeyPatch) -> None:
    """The apps of these tests plan ``dls-plan`` sessions in threads unless a test asks for worker processes
    (``plan_processes=True``, the service's default, which ``tests/service/test_planning.py`` and the HTTP
    campaigns against ``ffsm serve`` fly): spawning them for each of the suite's few hundred apps would cost
    about 1.5 s of CPU apiece."""
    monkeypatch.setenv("FFSM_PLAN_PROCESSES", "false")


@pytest.fixture(scope="session")
def model_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save(mlp_model(seed=0), tmp_path_factory.mktemp("service-models") / "policy.onnx")


def make_client(model_path: Path, hot_routes: bool = True, **settings):
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import ServiceSettings

    app = create_app(ServiceSettings(model_path=model_path, **settings), hot_routes=hot_routes)
    return TestClient(app, raise_server_exceptions=False)


@pytest.fixture()
def client(model_path: Path):
    with make_client(model_path) as c:
        yield c


@pytest.fixture()
def token_client(model_path: Path):
    with make_client(model_path, api_token=TOKEN) as c:
        yield c


class LiveServer:
    """A real uvicorn server in a background thread on a free loopback port."""

    def __init__(self, app) -> None:
        import uvicorn

        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning",
                                                    lifespan="on", access_log=False))
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> LiveServer:
        self.thread.start()
        # the lifespan warms the kernels first: from a cold cache on a loaded 2-core machine that takes minutes
        wait_ready(f"{self.url}/healthz", 180, self.thread, interval=0.02)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(10)


@pytest.fixture()
def live_server(model_path: Path) -> Iterator[LiveServer]:
    from service.app import create_app
    from service.settings import ServiceSettings

    with LiveServer(create_app(ServiceSettings(model_path=model_path, api_token=TOKEN))) as srv:
        yield srv
