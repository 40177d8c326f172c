"""HTTP mode (``--url``): the sessions API of a real uvicorn server equals the in-process controller."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests._servers import free_port, wait_ready

pytest.importorskip("uvicorn", reason="the serve extra is not installed")
pytest.importorskip("httpx", reason="httpx is not installed")

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def server(toy_policy: Path):
    port = free_port()
    env = {**os.environ, "FFSM_MODEL_PATH": str(toy_policy), "FFSM_LOG_LEVEL": "warning", "FFSM_PLAN_SEEDS": "2",
           "FFSM_PLAN_VIA_SEEDS": "2", "FFSM_PLAN_RANKER": "none", "FFSM_MAX_SESSIONS_PER_CLIENT": "3"}
    env.pop("FFSM_API_TOKEN", None)
    proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "--factory", "service.app:app_from_env", "--host",
                             "127.0.0.1", "--port", str(port), "--log-level", "warning"], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        assert wait_ready(f"{url}/readyz", 60, proc) == 200
        yield url
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def _same_records(local: dict, remote: dict, steps: int) -> None:
    """Run for run, the in-process and the HTTP campaign recorded the same (floats to 1e-9), each ``steps`` steps."""
    for a, b in zip(local["records"], remote["records"], strict=True):
        assert a["steps"] == b["steps"] == steps
        for key, va in a.items():
            if isinstance(va, float):
                assert va == pytest.approx(b[key], rel=1e-9, abs=1e-9), key
            else:
                assert va == b[key], key


def test_http_mode_equals_in_process(server: str, toy_policy: Path) -> None:
    from validation.campaign import CampaignOptions, run_campaign
    from validation.harness import LoopConfig
    from validation.noise import NoiseConfig

    common = dict(scenarios=("paper",), controllers=("policy",), model=toy_policy, runs=2,
                  loop=LoopConfig(max_steps=80), noise=NoiseConfig(uniform_deg=5.0, dropout_prob=0.1), seed=4)
    (local,), _ = run_campaign(CampaignOptions(**common))
    (remote,), _ = run_campaign(CampaignOptions(**common, url=server))
    assert local["stack"] == "runtime" and remote["stack"] == "http"
    assert local["runs"] == remote["runs"] == 2
    _same_records(local, remote, 80)


def test_http_dls_plan_equals_in_process(server: str, toy_policy: Path) -> None:
    """A run flown by the service's dls-plan sessions is the in-process planner's run, with the same
    noise (one run: each session draws its proposals from the planner's stream as a batch's first run
    does); the report records the service's planner settings."""
    from runtime.planner import PlanConfig
    from validation.campaign import CampaignOptions, run_campaign
    from validation.harness import LoopConfig
    from validation.noise import NoiseConfig

    common = dict(scenarios=("random",), controllers=("dls-plan",), model=toy_policy, runs=1,
                  loop=LoopConfig(max_steps=120), noise=NoiseConfig(uniform_deg=1.0, dropout_prob=0.1), seed=6)
    (local,), _ = run_campaign(CampaignOptions(**common, plan=PlanConfig(seeds=2, via_seeds=2)))
    (remote,), _ = run_campaign(CampaignOptions(**common, url=server))
    assert remote["stack"] == "http" and remote["plan"] == local["plan"]
    assert "plan_ranker_sha256" not in remote
    _same_records(local, remote, 120)


def test_a_campaign_of_more_runs_than_the_service_holds_flies_in_shards(server: str, toy_policy: Path) -> None:
    """Five runs against a service that holds three sessions per client: in shards of at most two (the campaign's
    ``http_sessions``) the records are the in-process campaign's, run for run with the same noise; all at once
    the service refuses the fourth session."""
    import httpx

    from validation.campaign import CampaignOptions, run_campaign
    from validation.harness import LoopConfig
    from validation.http_client import ServiceError
    from validation.noise import NoiseConfig

    common = dict(scenarios=("random",), controllers=("policy",), model=toy_policy, runs=5,
                  loop=LoopConfig(max_steps=40), noise=NoiseConfig(uniform_deg=2.0, dropout_prob=0.1), seed=8)
    (local,), _ = run_campaign(CampaignOptions(**common))
    (remote,), _ = run_campaign(CampaignOptions(**common, url=server, http_sessions=2))
    assert remote["http_shard_runs"] == [2, 1, 2] and "http_shard_runs" not in local
    assert [r["run"] for r in remote["records"]] == list(range(5))
    _same_records(local, remote, 40)
    with pytest.raises(ServiceError, match="429.*maximum of 3 sessions"):
        run_campaign(CampaignOptions(**common, url=server, http_sessions=5))
    metrics = httpx.get(f"{server}/metrics").text
    assert "ffsm_active_sessions 0" in metrics  # the failed campaign deleted the three it had made


def test_http_mode_refuses_a_baseline(server: str) -> None:
    from validation.http_client import HttpController

    with pytest.raises(ValueError, match="--controller policy or dls-plan"):
        HttpController(server, "gjm-dls")
