"""HTTP mode (``--url``): the sessions API of a real uvicorn server equals the in-process controller."""

from __future__ import annotations

import math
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


def test_through_an_attitude_outage_the_service_predicts_the_attitude_as_the_runtime_does(server: str,
                                                                                          toy_policy: Path) -> None:
    """With the star tracker out from 0.6 s to 1.8 s (``--attitude-outage 0.6:1.2``), the steps' bodies leave the
    attitude out and the service predicts it from its model as the in-process runtime does: run for run the same
    records; on a base whose moments are off the model's, the runs end where they would not without the outage
    (the prediction is the model's, the measurement the truth)."""
    from validation.campaign import CampaignOptions, run_campaign
    from validation.dispersion import Dispersion
    from validation.harness import LoopConfig
    from validation.scenarios import AttitudeOptions

    common = dict(scenarios=("montecarlo",), controllers=("policy",), model=toy_policy, runs=2,
                  loop=LoopConfig(max_steps=80), seed=4, dispersion=Dispersion(mass_pct=30.0),
                  attitude=AttitudeOptions(outages=((0.6, 1.2),)))
    (local,), _ = run_campaign(CampaignOptions(**common))
    (remote,), _ = run_campaign(CampaignOptions(**common, url=server))
    (measured,), _ = run_campaign(CampaignOptions(**{**common, "attitude": None}))
    assert local["noise"]["attitude_outages"] == ((0.6, 1.2),) == remote["noise"]["attitude_outages"]
    _same_records(local, remote, 80)
    for a, b in zip(local["records"], measured["records"], strict=True):
        assert a["final_a_et_deg"] != pytest.approx(b["final_a_et_deg"], rel=1e-6)


@pytest.mark.parametrize(("inertia_std", "limit_deg"), [(None, None), (0.0, 0.5)])
def test_a_service_learning_the_offset_from_the_attitude_flies_as_the_runtime_does(
        toy_policy: Path, inertia_std: float | None, limit_deg: float | None) -> None:
    """A service run with ``attitude_offset`` (``FFSM_ATTITUDE_OFFSET``), a +1° bias on joint 2: run for run the
    campaign over HTTP records what the in-process runtime with ``--attitude-offset`` records (the offset learnt
    by each run's end included), and its report says the service's estimator learnt the offset (so a replay
    in-process flies the same runtime), with the moments' prior and the offset's limit it was set with
    (``FFSM_ATTITUDE_INERTIA_STD``, ``FFSM_ATTITUDE_OFFSET_LIMIT_DEG``; unset: the runtime's defaults); a limit
    below the 1° bias refuses the runs the update, over HTTP as in-process."""
    import httpx
    import numpy as np

    from runtime import RuntimeConfig
    from service.app import create_app
    from service.settings import ServiceSettings
    from tests.service.conftest import LiveServer
    from validation.campaign import CampaignOptions, run_campaign
    from validation.harness import LoopConfig
    from validation.noise import NoiseConfig

    common = dict(scenarios=("paper",), controllers=("policy",), model=toy_policy, runs=2,
                  loop=LoopConfig(max_steps=80), noise=NoiseConfig(bias_deg=1.0, bias_joint=2), seed=4)
    prior = RuntimeConfig().attitude_inertia_prior_std if inertia_std is None else inertia_std
    limit = RuntimeConfig().attitude_offset_limit if limit_deg is None else math.radians(limit_deg)
    runtime = RuntimeConfig(attitude_offset=True, attitude_inertia_prior_std=prior, attitude_offset_limit=limit)
    (local,), _ = run_campaign(CampaignOptions(**common, runtime=runtime))
    (plain,), _ = run_campaign(CampaignOptions(**common))
    app = create_app(ServiceSettings(model_path=toy_policy, attitude_offset=True, plan_sessions=False,
                                     **({} if inertia_std is None else {"attitude_inertia_std": inertia_std}),
                                     **({} if limit_deg is None else {"attitude_offset_limit_deg": limit_deg})))
    with LiveServer(app) as srv:
        (remote,), _ = run_campaign(CampaignOptions(**common, url=srv.url))
        info = httpx.get(f"{srv.url}/v1/model").json()
    assert info["attitude_offset"] is True and info["attitude_inertia_prior_std"] == prior
    assert info["attitude_offset_limit_deg"] == pytest.approx(math.degrees(limit))
    _same_records(local, remote, 80)
    assert remote["runtime"]["attitude_offset"] is True and local["runtime"]["attitude_offset"] is True
    assert remote["runtime"]["attitude_inertia_prior_std"] == prior == local["runtime"]["attitude_inertia_prior_std"]
    assert remote["runtime"]["attitude_offset_limit"] == pytest.approx(limit) == local["runtime"]["attitude_offset_limit"]
    assert remote["attitude_refused_runs"] == local["attitude_refused_runs"] == (2 if limit_deg else 0)
    assert "final_joint_offset_deg" not in plain["records"][0]
    learnt = remote["records"][0]["final_joint_offset_deg"]  # what the service learnt, as the runtime did
    if limit_deg:  # refused: back at zero
        assert learnt == [0.0] * 7 and remote["records"][0]["final_base_inertia_error"] == [0.0] * 3
        return
    assert (np.abs(remote["records"][0]["final_base_inertia_error"]).max() > 0) == (prior > 0)
    assert len(learnt) == 7 and learnt[0] > 0.1
    assert plain["records"][0]["final_a_et_deg"] != local["records"][0]["final_a_et_deg"]


def test_http_dls_plan_equals_in_process(server: str, toy_policy: Path) -> None:
    """Runs flown by the service's dls-plan sessions, each planned alone, are the in-process planner's runs,
    planned as one batch, with the same noise (each run draws its proposals from its own stream); the report
    records the service's planner settings."""
    from runtime.planner import PlanConfig
    from validation.campaign import CampaignOptions, run_campaign
    from validation.harness import LoopConfig
    from validation.noise import NoiseConfig

    common = dict(scenarios=("random",), controllers=("dls-plan",), model=toy_policy, runs=3,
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


def test_requests_sent_together_fly_as_those_sent_one_by_one(server: str, toy_policy: Path) -> None:
    """Each dls-plan session's plan depends only on its start and target, and each step on its session, so
    creating and stepping the runs' sessions four requests at a time (the default) gives the records of one
    request after the other."""
    from validation.campaign import CampaignOptions, run_campaign
    from validation.harness import LoopConfig

    common = dict(scenarios=("random",), controllers=("dls-plan",), model=toy_policy, runs=3,
                  loop=LoopConfig(max_steps=50), seed=3, url=server)
    (together,), _ = run_campaign(CampaignOptions(**common))
    (one_by_one,), _ = run_campaign(CampaignOptions(**common, http_concurrency=1))
    _same_records(one_by_one, together, 50)


def test_a_creation_refused_for_want_of_a_planning_worker_is_sent_again(toy_policy: Path) -> None:
    """Against a service with one planning worker and no queue, three of four sessions asked for at once are
    refused 503 ``planner_busy``; the campaign sends each again after its ``Retry-After`` and flies all four."""
    import httpx

    from service.app import create_app
    from service.settings import ServiceSettings
    from tests.service.conftest import LiveServer
    from validation.campaign import CampaignOptions, run_campaign
    from validation.harness import LoopConfig

    app = create_app(ServiceSettings(model_path=toy_policy, plan_seeds=2, plan_via_seeds=2, plan_ranker="none",
                                     plan_workers=1, plan_queue=0, plan_processes=False))
    with LiveServer(app) as srv:
        common = dict(scenarios=("random",), controllers=("dls-plan",), model=toy_policy, runs=4,
                      loop=LoopConfig(max_steps=30), seed=3, url=srv.url)
        (summary,), _ = run_campaign(CampaignOptions(**common))
        metrics = httpx.get(f"{srv.url}/metrics").text
    assert summary["runs"] == 4 and all(r["steps"] == 30 for r in summary["records"])
    refused = next(line for line in metrics.splitlines() if line.startswith('ffsm_plans_refused_total{reason="planner_busy"}'))
    assert int(refused.split()[-1]) >= 1 and "ffsm_plans_total 4" in metrics
