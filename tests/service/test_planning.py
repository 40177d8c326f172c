"""``dls-plan`` sessions: the ranked path planner flown through the sessions API.

The service's planning session commands what the runtime's planner behind the same estimator and
safety filter commands in process, step for step; bad input is refused before any planning; the
planning runs off the event loop, so other sessions are served while it plans.
"""

from __future__ import annotations

import asyncio
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from plant.controllers import LimitsConfig
from plant.dynamics import PlantState
from plant.dynamics import step as plant_step
from runtime import Controller
from runtime.planner import DlsPlan, PlanConfig
from runtime.policy import BaselinePolicy
from tests.runtime.models import mlp_model, save
from tests.service.conftest import TOKEN, LiveServer, make_client

START = {"joint_angles": [0.635, -0.474, -0.423, -0.19, 0.727, -0.072, 0.0], "base_position": [0.0, 0.0, 1.0],
         "base_quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}
SMALL = {"plan_seeds": 2, "plan_via_seeds": 2, "plan_ranker": "none"}
"""A planner small enough for tests (two straight and two detour plans per run, random proposals)."""


def _state(body: dict) -> PlantState:
    return PlantState(np.array(body["base_position"], float), np.array(body["base_quaternion_wxyz"], float),
                      np.array(body["joint_angles"], float))


def _advance(state: PlantState, rates: list[float]) -> PlantState:
    s, _ = plant_step(PlantState(state.base_position[None], state.base_quaternion_wxyz[None],
                                 state.joint_angles[None]), np.array(rates, float)[None], 0.03)
    return PlantState(s.base_position[0], s.base_quaternion_wxyz[0], s.joint_angles[0])


def _measured(state: PlantState) -> dict:
    return {"joint_angles": state.joint_angles.tolist(), "base_position": state.base_position.tolist(),
            "base_quaternion_wxyz": state.base_quaternion_wxyz.tolist()}


@pytest.mark.parametrize(("ranker", "processes"), [("none", False), ("shipped", False), ("shipped", True)])
def test_a_dls_plan_session_commands_what_the_runtime_planner_does(model_path: Path, ranker: str,
                                                                   processes: bool) -> None:
    """Step for step on the plant, the service's commands equal the in-process planner's behind a controller
    set as the service's, and the plan it reports is that planner's, planned in a thread or a worker process."""
    settings = SMALL | {"plan_ranker": ranker, "plan_processes": processes}
    with make_client(model_path, **settings) as c:
        created = c.post("/v1/sessions", json=START | {"controller": "dls-plan"})
        assert created.status_code == 201, created.text
        out = created.json()
        served = c.app.state.ffsm.serving
        config = served.planning.config
        assert out["controller"] == "dls-plan" and (config.ranker is None) == (ranker == "none")
        assert out["model_id"] == served.planning.model_id
        if ranker == "shipped":
            assert out["model_id"].startswith("dls-plan:") and len(out["model_id"]) == len("dls-plan:") + 64
        planner = DlsPlan(config, LimitsConfig.at(0.15, 0.03))
        pol = served.controller.policy
        local = Controller(BaselinePolicy(planner, "dls-plan", 0.15, 0.03, pol.target_domain),
                           served.controller.config).session(_state(START))
        state = _state(START)
        for k in range(120):
            step = c.post(f"/v1/sessions/{out['id']}/step", json=_measured(state))
            assert step.status_code == 200, step.text
            mine = local.step(joint_angles=state.joint_angles, base_position=state.base_position,
                              base_quaternion_wxyz=state.base_quaternion_wxyz)
            np.testing.assert_array_equal(step.json()["joint_rates"], mine.joint_rates)
            assert step.json()["model_id"] == out["model_id"]
            if k == 0:
                plan = planner.summary(0)
                assert plan.planned and out["plan"]["planned"]
                assert out["plan"]["path_s"] == pytest.approx(plan.path_s)
                assert out["plan"]["detour"] == plan.detour
                assert out["plan"]["predicted_success_s"] == pytest.approx(plan.predicted_success_s)
                assert out["plan"]["planning_s"] > 0
            state = _advance(state, step.json()["joint_rates"])
        assert np.abs(state.joint_angles - np.array(START["joint_angles"])).max() > 0.2  # it went somewhere
        metrics = c.get("/metrics").text
        assert "ffsm_plans_total 1" in metrics
        info = c.get("/v1/model").json()["planner"]
        assert info["plan"] == {**info["plan"], "seeds": 2, "via_seeds": 2}
        assert ("plan_ranker_sha256" in info) == (ranker == "shipped")


def test_policy_sessions_are_unchanged_and_say_so(model_path: Path) -> None:
    with make_client(model_path, **SMALL) as c:
        out = c.post("/v1/sessions", json=START).json()
        assert out["controller"] == "policy" and out["plan"] is None
        assert out["model_id"] == c.get("/v1/model").json()["id"]
        assert "ffsm_plans_total 0" in c.get("/metrics").text


def test_refusals_come_before_any_planning(model_path: Path) -> None:
    with make_client(model_path, **SMALL, max_sessions=1) as c:
        bad = c.post("/v1/sessions", json=START | {"controller": "dls-lookahead"})
        assert bad.status_code == 422 and "controller" in bad.text and "dls-plan" in bad.text
        far = c.post("/v1/sessions", json=START | {"controller": "dls-plan", "target_position": [3.0, 3.0, 3.0],
                                                   "target_direction": [0.0, 1.0, 0.0]})
        assert far.status_code == 422 and far.json()["detail"][0]["type"] == "target_outside_domain", far.text
        assert c.post("/v1/sessions", json=START).status_code == 201  # the store is full now
        full = c.post("/v1/sessions", json=START | {"controller": "dls-plan"})
        assert full.status_code == 429 and "Retry-After" in full.headers
        metrics = c.get("/metrics").text
        assert "ffsm_plans_total 0" in metrics and "ffsm_sessions_refused_total 1" in metrics


def test_a_service_without_planning_refuses_dls_plan_by_name(model_path: Path) -> None:
    with make_client(model_path, plan_sessions=False) as c:
        r = c.post("/v1/sessions", json=START | {"controller": "dls-plan"})
        assert r.status_code == 422 and "FFSM_PLAN_SESSIONS" in r.text
        assert r.json()["detail"][0]["loc"] == ["body", "controller"]
        assert c.get("/v1/model").json()["planner"] is None
        assert c.post("/v1/sessions", json=START).status_code == 201


def test_a_bad_ranker_refuses_to_start_naming_the_setting(model_path: Path) -> None:
    from service.app import StartupRefused, load_planning
    from service.settings import ServiceSettings

    with pytest.raises(StartupRefused, match="FFSM_PLAN_RANKER.*path-ranker"):
        load_planning(ServiceSettings(model_path=model_path, plan_ranker=str(model_path)))  # a policy file
    with pytest.raises(StartupRefused, match="FFSM_PLAN_RANKER.*missing.onnx"):
        load_planning(ServiceSettings(model_path=model_path, plan_ranker="/nonexistent/missing.onnx"))
    assert load_planning(ServiceSettings(model_path=model_path, plan_sessions=False)) is None


def test_the_planning_runs_off_the_event_loop(tmp_path: Path) -> None:
    """While a dls-plan session plans (a full-size planner: about a second here, in the worker process that
    the service's defaults spawn), a policy session's steps are answered; the plan arrives after them."""
    import httpx

    from service.app import create_app
    from service.settings import ServiceSettings

    model = save(mlp_model(seed=0), tmp_path / "policy.onnx")
    app = create_app(ServiceSettings(model_path=model, api_token=TOKEN, plan_via_seeds=48, plan_processes=True))
    headers = {"Authorization": f"Bearer {TOKEN}"}
    with LiveServer(app) as srv, httpx.Client(base_url=srv.url, headers=headers, timeout=60) as c:
        sid = c.post("/v1/sessions", json=START).json()["id"]
        done: dict[str, float] = {}

        def plan() -> None:
            with httpx.Client(base_url=srv.url, headers=headers, timeout=60) as other:
                r = other.post("/v1/sessions", json=START | {"controller": "dls-plan"})
                assert r.status_code == 201
                done["planned"] = time.perf_counter()
                done["planning_s"] = r.json()["plan"]["planning_s"]

        worker = threading.Thread(target=plan)
        worker.start()
        time.sleep(0.1)
        answered = []
        while worker.is_alive() and len(answered) < 5:
            r = c.post(f"/v1/sessions/{sid}/step", json={"joint_angles": START["joint_angles"]})
            assert r.status_code == 200
            answered.append(time.perf_counter())
        worker.join()
        assert done["planning_s"] > 0.3
        assert len(answered) == 5 and answered[-1] < done["planned"], (answered, done)


def test_steps_of_different_controllers_batch_apart(model_path: Path) -> None:
    """The batcher never stacks a dls-plan session with a policy session (nor two planners): concurrent steps
    of both kinds go into separate batched calls and each gets its own answer."""
    from service.batching import SessionBatcher
    from service.schemas import StepRequest
    from service.sessions import BaseVelocities, SessionEntry

    with make_client(model_path, **SMALL) as c:
        served = c.app.state.ffsm.serving
        planning = served.planning

        async def go() -> list:
            planned = [await planning.session(served.controller, _state(START), None, None, None, None, None)
                       for _ in range(2)]
            entries = [SessionEntry(served.controller.session(_state(START)), BaseVelocities())] + \
                      [SessionEntry(p.session, BaseVelocities()) for p in planned]
            batcher = SessionBatcher()
            body = StepRequest(joint_angles=START["joint_angles"])
            outs = await asyncio.gather(*(batcher.step(e, body) for e in entries))
            return [batcher.batches, outs, planned]

        batches, outs, planned = asyncio.run(go())
        assert batches == 3
        for out, p in zip(outs[1:], planned, strict=True):
            assert out.result.model_id == planning.model_id
            again = PlanConfig(**c.get("/v1/model").json()["planner"]["plan"])
            assert again == planning.config and p.plan.planned
        assert outs[0].result.model_id == served.controller.policy.model_id


def test_the_switch_interval_is_set_while_planning_is_served_and_restored(model_path: Path) -> None:
    import sys

    before = sys.getswitchinterval()
    with make_client(model_path, **SMALL, plan_switch_interval_s=0.0007, plan_processes=False):
        assert sys.getswitchinterval() == pytest.approx(0.0007)
    assert sys.getswitchinterval() == pytest.approx(before)
    for other in ({"plan_sessions": False}, {"plan_processes": True}):  # no planning threads to yield to
        with make_client(model_path, **SMALL | other, plan_switch_interval_s=0.0007):
            assert sys.getswitchinterval() == pytest.approx(before)


def test_the_service_plans_in_worker_processes_by_default(model_path: Path) -> None:
    from service.settings import ServiceSettings

    assert ServiceSettings.model_fields["plan_processes"].default is True
    with make_client(model_path, **SMALL, plan_processes=True, plan_workers=2) as c:
        planning = c.app.state.ffsm.serving.planning
        pids = {p.pid for p in planning._pool._processes.values()}  # spawned and started before the first request
        assert len(pids) == 2 and all(p.is_alive() for p in planning._pool._processes.values())
        assert c.post("/v1/sessions", json=START | {"controller": "dls-plan"}).status_code == 201
        workers = list(planning._pool._processes.values())
    assert all(not p.is_alive() for p in workers)  # stopped with the service


def test_a_worker_process_that_dies_while_planning_is_a_503_and_the_next_session_plans(model_path: Path) -> None:
    """A planning worker killed mid-planning (out of memory, an operator's kill): that creation is a 503 with
    ``Retry-After`` naming the planning worker, nothing is stored, and the workers are started again."""
    import os
    import signal

    with make_client(model_path, plan_via_seeds=48, plan_ranker="none", plan_processes=True) as c:
        planning = c.app.state.ffsm.serving.planning
        (pid,) = list(planning._pool._processes)
        killer = threading.Timer(0.3, os.kill, (pid, signal.SIGKILL))
        killer.start()
        r = c.post("/v1/sessions", json=START | {"controller": "dls-plan"})
        killer.join()
        assert r.status_code == 503 and r.headers["Retry-After"] == "1", r.text
        assert r.json()["detail"][0]["type"] == "planner_unavailable" and "planning worker" in r.text
        metrics = c.get("/metrics").text
        assert "ffsm_plans_total 0" in metrics and "ffsm_active_sessions 0" in metrics
        assert 'ffsm_plans_refused_total{reason="planner_unavailable"} 1' in metrics
        again = c.post("/v1/sessions", json=START | {"controller": "dls-plan"})
        assert again.status_code == 201 and again.json()["plan"]["planned"], again.text
        assert pid not in planning._pool._processes


@pytest.mark.parametrize("workers", [1, 2])
def test_plannings_run_at_most_plan_workers_at_once_even_when_a_client_leaves(
        model_path: Path, workers: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """Three sessions asked for at once, the first one's client gone while it plans: never more than
    ``FFSM_PLAN_WORKERS`` plannings run at the same time (the abandoned one keeps its slot until it ends)."""
    from service.planning import Planning

    active, peak = [0], [0]
    lock = threading.Lock()
    original = DlsPlan.prepare

    def slow_prepare(self: DlsPlan, obs: np.ndarray) -> list:
        with lock:
            active[0] += 1
            peak[0] = max(peak[0], active[0])
        time.sleep(0.2)
        try:
            return original(self, obs)
        finally:
            with lock:
                active[0] -= 1

    monkeypatch.setattr(DlsPlan, "prepare", slow_prepare)
    with make_client(model_path, **SMALL) as c:
        served = c.app.state.ffsm.serving.controller

        async def go() -> list:
            planning = Planning(PlanConfig(seeds=1, via_seeds=1), workers)
            tasks = [asyncio.ensure_future(planning.session(served, _state(START), None, None, None, None, None))
                     for _ in range(3)]
            await asyncio.sleep(0.05)
            tasks[0].cancel()
            done = await asyncio.gather(*tasks, return_exceptions=True)
            assert isinstance(done[0], asyncio.CancelledError) and all(d.plan.planned for d in done[1:])
            while active[0]:  # the abandoned planning ends on its own
                await asyncio.sleep(0.01)
            return done

        done = asyncio.run(go())
        assert sum(not isinstance(d, BaseException) for d in done) == 2
    assert peak[0] == workers


def _children(pid: int) -> dict[int, str]:
    """The processes whose parent is ``pid`` and their command lines (Linux ``/proc``)."""
    out = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if int(fields[1]) == pid:
                out[int(stat.parent.name)] = (stat.parent / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, IndexError, ValueError):
            continue
    return out


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from /proc")
def test_the_planning_workers_end_with_a_server_killed_outright(model_path: Path) -> None:
    """``kill -9`` of ``python -m service`` (the image's command): its planning worker processes end too."""
    import os
    import signal
    import subprocess
    import sys

    from tests._servers import free_port, wait_ready

    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("FFSM_")} | {
        "FFSM_PLAN_RANKER": "none", "FFSM_PLAN_WORKERS": "2", "FFSM_LOG_LEVEL": "warning"}
    server = subprocess.Popen([sys.executable, "-m", "service", "--model", str(model_path), "--port", str(port)],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        assert wait_ready(f"http://127.0.0.1:{port}/readyz", timeout=120, process=server) == 200
        workers = [p for p, cmd in _children(server.pid).items() if "multiprocessing.spawn" in cmd]
        assert len(workers) == 2, _children(server.pid)
    finally:
        server.send_signal(signal.SIGKILL)
        server.communicate(timeout=30)

    def running(pid: int) -> bool:  # a zombie waiting for its new parent to reap it has ended
        try:
            return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
        except OSError:
            return False

    deadline = time.monotonic() + 20
    while any(running(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    alive = [p for p in workers if running(p)]
    for p in alive:
        os.kill(p, signal.SIGKILL)
    assert not alive, "planning workers outlived their server"


def _slow_planning(monkeypatch: pytest.MonkeyPatch, seconds: float) -> list[int]:
    """Threads' plannings take at least ``seconds``; the list counts those begun."""
    import service.planning as planning_module

    begun: list[int] = []
    original = planning_module.plan_run

    def slow(*args: object):
        begun.append(1)
        time.sleep(seconds)
        return original(*args)

    monkeypatch.setattr(planning_module, "plan_run", slow)
    return begun


def _create_together(srv: LiveServer, n: int) -> list:
    import httpx

    headers = {"Authorization": f"Bearer {TOKEN}"}

    def create(_: int):
        with httpx.Client(base_url=srv.url, headers=headers, timeout=60) as c:
            return c.post("/v1/sessions", json=START | {"controller": "dls-plan"})

    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(n) as pool:
        return list(pool.map(create, range(n)))


def test_sessions_being_planned_count_against_the_bounds(model_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """One client asking for four dls-plan sessions at once with room for two: two are planned and made, two
    are refused 429 before they plan (the two being planned hold their room), none is planned in vain."""
    from service.app import create_app
    from service.settings import ServiceSettings

    begun = _slow_planning(monkeypatch, 0.4)
    app = create_app(ServiceSettings(model_path=model_path, api_token=TOKEN, **SMALL, plan_workers=4,
                                     max_sessions_per_client=2))
    with LiveServer(app) as srv:
        answers = _create_together(srv, 4)
        codes = sorted(r.status_code for r in answers)
        assert codes == [201, 201, 429, 429], [r.text for r in answers]
        refused = [r for r in answers if r.status_code == 429]
        assert all("being planned" in r.text or "maximum of 2" in r.text for r in refused)
        assert len(begun) == 2
        store = app.state.ffsm.serving.sessions
        assert len(store) == 2 and not store._reserved


def test_creations_beyond_the_planning_queue_are_503_with_retry_after(model_path: Path,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """One worker, a queue of one: of three creations at once one plans, one waits and is then planned, one is
    refused at once (503 ``planner_busy`` with ``Retry-After``), holding no room; the next creation plans."""
    from service.app import create_app
    from service.settings import ServiceSettings

    begun = _slow_planning(monkeypatch, 1.0)  # the three arrive well within the first planning
    app = create_app(ServiceSettings(model_path=model_path, api_token=TOKEN, **SMALL, plan_workers=1, plan_queue=1))
    with LiveServer(app) as srv:
        answers = _create_together(srv, 3)
        codes = sorted(r.status_code for r in answers)
        assert codes == [201, 201, 503], [r.text for r in answers]
        (busy,) = [r for r in answers if r.status_code == 503]
        assert busy.json()["detail"][0]["type"] == "planner_busy" and "FFSM_PLAN_QUEUE" in busy.text
        assert int(busy.headers["Retry-After"]) >= 1
        assert len(begun) == 2 and not app.state.ffsm.serving.sessions._reserved
        assert _create_together(srv, 1)[0].status_code == 201
        import httpx

        metrics = httpx.get(f"{srv.url}/metrics", headers={"Authorization": f"Bearer {TOKEN}"}).text
        assert 'ffsm_plans_refused_total{reason="planner_busy"} 1' in metrics and "ffsm_plans_waiting 0" in metrics
