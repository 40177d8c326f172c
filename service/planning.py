"""``dls-plan`` sessions: the ranked path planner flown through the sessions API.

A session created with ``"controller": "dls-plan"`` is flown by :class:`runtime.planner.DlsPlan` instead
of the served policy, behind the same estimator and safety filter (its own :class:`runtime.Controller`
around a :class:`runtime.policy.BaselinePolicy`, the served policy's target domain and rate limit): the
planner that reaches the reach domain's deep targets that the policy does not (the model card's "A
learned ranking of the planner's proposals"). It plans when the session is created, from the initial
state: the planning (about half a second of CPU per run with 24 via plans) runs in a worker thread, at
most ``FFSM_PLAN_WORKERS`` at once, so the event loop goes on serving the other sessions meanwhile; its
steps then only follow the plan (the path, then ``dls-limits``), at about a policy step's cost.

The planner's settings are the operator's (``FFSM_PLAN_*``, :class:`service.settings.ServiceSettings`),
the same for every session; each session's random proposals come from the stream of
:attr:`runtime.planner.PlanConfig.seed`, so one start and target give one plan.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass

import numpy as np

from plant.controllers import LimitsConfig
from plant.dynamics import PlantState
from runtime import Controller, ControlSession
from runtime.path_ranker import PathRanker
from runtime.planner import DlsPlan, PlanConfig, PlanSummary
from runtime.policy import BaselinePolicy

CONTROLLERS = ("policy", "dls-plan")
"""What a session may be flown by (``SessionCreate.controller``)."""


@dataclass(frozen=True)
class PlannedSession:
    """A ``dls-plan`` session, planned."""

    session: ControlSession
    plan: PlanSummary
    planning_s: float
    """Wall time the planning took, s."""


class Planning:
    """Makes ``dls-plan`` sessions with the operator's :class:`PlanConfig` (one :class:`PathRanker` shared by
    all of them)."""

    def __init__(self, config: PlanConfig, workers: int = 1) -> None:
        self.config = config
        self.ranker = None if config.ranker is None else PathRanker(config.ranker)
        self.record = config.to_record()
        """The settings as reports record them (the ranker's sha256 included)."""
        sha = self.record.get("plan_ranker_sha256")
        self.model_id = "dls-plan" if sha is None else f"dls-plan:{sha}"
        """What the sessions' results name their controller by: ``dls-plan`` and the path ranker's sha256."""
        self._slots = asyncio.Semaphore(workers)

    def controller(self, served: Controller) -> Controller:
        """A new controller for one session: a fresh planner (its own per-run state) behind an estimator and a
        safety filter set as ``served``'s, taking the targets ``served``'s policy takes."""
        pol = served.policy
        planner = DlsPlan(self.config, LimitsConfig.at(float(pol.action_limit), float(pol.dt)), float(pol.dt),
                          served.params, ranker=self.ranker)
        model = BaselinePolicy(planner, "dls-plan", float(pol.action_limit), float(pol.dt), pol.target_domain,
                               self.model_id)
        return Controller(model, served.config, served.params, served.success)

    async def session(self, served: Controller, initial_state: PlantState, target_position: object,
                      target_direction: object, initial_rates: object, base_linear_velocity: object,
                      base_angular_velocity: object) -> PlannedSession:
        """A planned session from ``initial_state`` (one run) toward the target; the arguments' errors
        (``ValueError``, :class:`runtime.TargetOutsideDomain`) are raised before any planning."""
        ctl = self.controller(served)
        session = ctl.session(initial_state, target_position, target_direction, initial_rates)
        obs = ctl.observation(initial_state, initial_rates, session.target_position, session.target_direction,
                              base_linear_velocity, base_angular_velocity)
        planner: DlsPlan = ctl.policy.rate_policy  # type: ignore[attr-defined]
        await self._slots.acquire()
        start = time.perf_counter()
        task = asyncio.ensure_future(asyncio.to_thread(planner.prepare, np.asarray(obs)))
        task.add_done_callback(lambda _: self._slots.release())  # held until the thread is done, whoever waits
        plan = (await asyncio.shield(task))[0]  # a client gone meanwhile: the planning ends, then frees its slot
        return PlannedSession(session, plan, time.perf_counter() - start)
