"""``dls-plan`` sessions: the ranked path planner flown through the sessions API.

A session created with ``"controller": "dls-plan"`` is flown by :class:`runtime.planner.DlsPlan` instead
of the served policy, behind the same estimator and safety filter (its own :class:`runtime.Controller`
around a :class:`runtime.policy.BaselinePolicy`, the served policy's target domain and rate limit): the
planner that reaches the reach domain's deep targets that the policy does not (the model card's "A
learned ranking of the planner's proposals"). It plans when the session is created, from the initial
state: the planning (about half a second of CPU per run with 24 via plans) runs in one of
``FFSM_PLAN_WORKERS`` worker processes (spawned at start-up, ``FFSM_PLAN_PROCESSES``; or worker threads of
the server's process), so the event loop goes on serving the other sessions meanwhile, and with processes
on another core, never holding the event loop's interpreter lock; its steps then only follow the plan (the
path, then ``dls-limits``), at about a policy step's cost, in the server's process.

The planner's settings are the operator's (``FFSM_PLAN_*``, :class:`service.settings.ServiceSettings`),
the same for every session; each session's random proposals come from its run's own stream
(:func:`runtime.planner.run_stream`: the seed, the start and the target), so one start and target give one
plan, the one the in-process planner makes of them in a campaign's batch.
"""

from __future__ import annotations

import asyncio
import logging
import math
import multiprocessing
import multiprocessing.connection
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import Executor, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass

import numpy as np

from plant.controllers import LimitsConfig
from plant.dynamics import PlantState
from plant.params import RobotParams
from runtime import Controller, ControlSession
from runtime.path_ranker import PathRanker
from runtime.planner import DlsPlan, PlanConfig, PlanSummary, RunPlan
from runtime.policy import BaselinePolicy

log = logging.getLogger("ffsm.service")

CONTROLLERS = ("policy", "dls-plan")
"""What a session may be flown by (``SessionCreate.controller``)."""


@dataclass(frozen=True)
class PlannedSession:
    """A ``dls-plan`` session, planned."""

    session: ControlSession
    plan: PlanSummary
    planning_s: float
    """Wall time the planning took, s."""


class PlannerUnavailable(RuntimeError):
    """A planning that could not be made for a reason not the client's: 503 with ``Retry-After``. ``kind``:
    ``planner_unavailable`` (a worker process died while planning) or ``planner_busy`` (too many creations
    already wait for a worker, :attr:`Planning.queue`)."""

    def __init__(self, message: str, kind: str = "planner_unavailable", retry_after_s: int = 1) -> None:
        super().__init__(message)
        self.kind = kind
        self.retry_after_s = retry_after_s


def plan_run(config: PlanConfig, limits: LimitsConfig, dt: float, params: RobotParams, ranker: PathRanker | None,
             obs: np.ndarray) -> RunPlan:
    """One run's plan from its first observation ``(1, OBS_DIM)``, made by a fresh :class:`DlsPlan` (its random
    proposals from the run's own stream, so one start and target give one plan, wherever it is made),
    ranked by ``ranker``: what a session's own planner then flies (:meth:`DlsPlan.adopt`)."""
    planner = DlsPlan(config, limits, dt, params, ranker=ranker)
    planner.prepare(obs)
    return planner.run_plan(0)


_worker_ranker: PathRanker | None = None
"""The path ranker of this worker process (:func:`_start_worker`)."""


def _start_worker(ranker: str | None) -> None:
    """A planning worker process's start: the plant's kernels from their cache, the ranker loaded once, and a
    watch that ends the process with the server's (a server killed outright leaves no worker behind)."""
    global _worker_ranker
    from plant import kernels

    parent = multiprocessing.parent_process()
    if parent is not None:
        threading.Thread(target=_exit_with, args=(parent.sentinel,), name="ffsm-plan-parent", daemon=True).start()
    kernels.warm_up()
    _worker_ranker = None if ranker is None else PathRanker(ranker)


def _exit_with(parent_sentinel: int) -> None:
    multiprocessing.connection.wait([parent_sentinel])
    os._exit(1)


def _plan_in_worker(config: PlanConfig, limits: LimitsConfig, dt: float, params: RobotParams,
                    obs: np.ndarray) -> RunPlan:
    return plan_run(config, limits, dt, params, _worker_ranker, obs)


def _ready() -> bool:
    return True


class Planning:
    """Makes ``dls-plan`` sessions with the operator's :class:`PlanConfig` (one :class:`PathRanker` shared by
    all of them): ``workers`` plannings at once, in as many worker processes (``processes``: spawned by
    :meth:`start`, each with its own copy of the ranker) or worker threads."""

    def __init__(self, config: PlanConfig, workers: int = 1, processes: bool = False, queue: int = 16) -> None:
        self.config = config
        self.ranker = None if config.ranker is None else PathRanker(config.ranker)
        self.record = config.to_record()
        """The settings as reports record them (the ranker's sha256 included)."""
        sha = self.record.get("plan_ranker_sha256")
        self.model_id = "dls-plan" if sha is None else f"dls-plan:{sha}"
        """What the sessions' results name their controller by: ``dls-plan`` and the path ranker's sha256."""
        self.workers = workers
        self.processes = processes
        self.queue = queue
        """How many creations may wait for a worker while all of them plan; one more is refused
        (:class:`PlannerUnavailable`, ``planner_busy``)."""
        self._slots = asyncio.Semaphore(workers)
        self._waiting = 0
        self._typical_s = 1.0
        """A running mean of the plannings' wall time, s (what ``Retry-After`` of a refusal is reckoned with)."""
        self._pool: ProcessPoolExecutor | None = None

    @property
    def waiting(self) -> int:
        """Creations waiting now for a worker."""
        return self._waiting

    def _new_pool(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(self.workers, multiprocessing.get_context("spawn"), initializer=_start_worker,
                                   initargs=(self.config.ranker,))

    def start(self) -> None:
        """Spawn the worker processes (with ``processes``) and wait until each has started (imports, kernels,
        ranker: about 1.5 s each, side by side)."""
        if self.processes and self._pool is None:
            self._pool = self._new_pool()
            for started in wait([self._pool.submit(_ready) for _ in range(self.workers)]).done:
                started.result()  # a worker that could not start: BrokenProcessPool
            log.info("ffsm service: %d planning worker processes ready", self.workers)

    def close(self) -> None:
        """Stop the worker processes (after the plannings they have begun)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def controller(self, served: Controller) -> Controller:
        """A new controller for one session: a fresh planner (its own per-run state) behind an estimator and a
        safety filter set as ``served``'s, taking the targets ``served``'s policy takes."""
        pol = served.policy
        planner = DlsPlan(self.config, LimitsConfig.at(float(pol.action_limit), float(pol.dt)), float(pol.dt),
                          served.params, ranker=self.ranker)
        model = BaselinePolicy(planner, "dls-plan", float(pol.action_limit), float(pol.dt), pol.target_domain,
                               self.model_id)
        return Controller(model, served.config, served.params, served.success)

    def _job(self, planner: DlsPlan, obs: np.ndarray) -> tuple[Executor | None, Callable[..., RunPlan], tuple]:
        """Where the planning runs (``None``: a thread) and what it calls."""
        args = (self.config, planner.limits, planner.dt, planner.params)
        if not self.processes:
            return None, plan_run, (*args, self.ranker, obs)
        if self._pool is None:
            raise PlannerUnavailable("the planning workers are not running (the service is starting or stopping)")
        return self._pool, _plan_in_worker, (*args, obs)

    async def session(self, served: Controller, initial_state: PlantState, target_position: object,
                      target_direction: object, initial_rates: object, base_linear_velocity: object,
                      base_angular_velocity: object) -> PlannedSession:
        """A planned session from ``initial_state`` (one run) toward the target; the arguments' errors
        (``ValueError``, :class:`runtime.TargetOutsideDomain`) are raised before any planning;
        :class:`PlannerUnavailable` where :attr:`queue` creations already wait for a worker (``planner_busy``) or
        a worker process died while planning this one (``planner_unavailable``; the workers are started again)."""
        ctl = self.controller(served)
        session = ctl.session(initial_state, target_position, target_direction, initial_rates)
        obs = ctl.observation(initial_state, initial_rates, session.target_position, session.target_direction,
                              base_linear_velocity, base_angular_velocity)
        planner: DlsPlan = ctl.policy.rate_policy  # type: ignore[attr-defined]
        if self._slots.locked() and self._waiting >= self.queue:
            retry_s = math.ceil((self._waiting / self.workers + 1) * self._typical_s)
            raise PlannerUnavailable(f"{self._waiting} dls-plan sessions already wait for the {self.workers} planning "
                                     f"worker(s) (FFSM_PLAN_QUEUE = {self.queue}); retry in about {retry_s} s",
                                     "planner_busy", retry_s)
        self._waiting += 1
        try:
            await self._slots.acquire()
        finally:
            self._waiting -= 1
        start = time.perf_counter()
        pool = self._pool
        try:
            try:
                where, call, args = self._job(planner, np.asarray(obs))
                task = asyncio.get_running_loop().run_in_executor(where, call, *args)
            except BaseException:
                self._slots.release()
                raise
            task.add_done_callback(lambda _: self._slots.release())  # held until the planning ends, whoever waits
            run = await asyncio.shield(task)  # a client gone meanwhile: the planning ends, then frees its slot
        except BrokenProcessPool:
            self._restart(pool)
            raise PlannerUnavailable("a planning worker process stopped while planning this session; the workers "
                                     "are started again, retry") from None
        took = time.perf_counter() - start
        self._typical_s += 0.2 * (took - self._typical_s)
        return PlannedSession(session, planner.adopt(run), took)

    def _restart(self, broken: ProcessPoolExecutor | None) -> None:
        if broken is not None and self._pool is broken:
            log.error("ffsm service: a planning worker process stopped; starting the workers again")
            broken.shutdown(wait=False, cancel_futures=True)
            self._pool = self._new_pool()
