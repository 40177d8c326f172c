"""Micro-batching of concurrent stateless ``/v1/act`` requests.

Requests that reach the handler in the same event-loop turn are stacked into one batched
controller call (``N`` runs through numpy together cost far less than ``N`` single calls: the
runtime's per-call overhead is the numpy dispatch, not the arithmetic). Each request still gets
exactly its own result; a request with a target outside the model's domain gets its own 422
(the controller's :meth:`runtime.Controller.resolve_targets` says which rows are outside).
No thread, no timer: the flush is scheduled with ``loop.call_soon`` so a lone request waits for
nothing.
"""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np

from plant.dynamics import PlantState
from runtime import Controller, TargetOutsideDomain
from service.schemas import ActRequest

Pending = tuple[ActRequest, "asyncio.Future[dict[str, Any]]"]


class ActBatcher:
    """Stacks the ``/v1/act`` requests of one event-loop turn into batched :meth:`Controller.act`
    calls of at most ``max_batch`` rows; counts ``batches`` and ``batched_requests``."""

    def __init__(self, controller: Controller, max_batch: int = 64) -> None:
        self.controller = controller
        self.max_batch = max_batch
        self._pending: list[Pending] = []
        self._scheduled = False
        self.batches = 0
        self.batched_requests = 0

    async def act(self, body: ActRequest) -> dict[str, Any]:
        """The command for one request as :meth:`runtime.ControlResult.row` gives it."""
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[dict[str, Any]] = loop.create_future()
        self._pending.append((body, fut))
        if not self._scheduled:
            self._scheduled = True
            loop.call_soon(self._flush)
        return await fut

    def _flush(self) -> None:
        self._scheduled = False
        pending, self._pending = self._pending, []
        for start in range(0, len(pending), self.max_batch):
            items = pending[start:start + self.max_batch]
            try:
                self._run(items)
            except Exception as exc:  # an unexpected failure fails the requests of this batch, not the loop
                for _, fut in items:
                    _fail(fut, exc)

    def _run(self, items: list[Pending]) -> None:
        ctl = self.controller
        bodies = [body for body, _ in items]
        tp, td, inside, violations = ctl.resolve_targets([b.target_position for b in bodies],
                                                         [b.target_direction for b in bodies], len(bodies))
        for violation in violations:  # each refused request gets its own error, as if it came alone
            _fail(items[violation.row][1], TargetOutsideDomain([violation]))
        rows = np.flatnonzero(inside)
        if rows.size == 0:
            return
        sel = [bodies[i] for i in rows]
        state = PlantState(np.array([b.base_position for b in sel], float),
                           np.array([b.base_quaternion_wxyz for b in sel], float),
                           np.array([b.joint_angles for b in sel], float))
        result = ctl.act(state, [b.joint_rates for b in sel], tp[rows], td[rows],
                         base_linear_velocity=[b.base_linear_velocity for b in sel],
                         base_angular_velocity=[b.base_angular_velocity for b in sel])
        self.batches += 1
        self.batched_requests += rows.size
        for k, i in enumerate(rows):
            fut = items[i][1]
            if not fut.done():  # the client went away
                fut.set_result(result.row(k))


def _fail(fut: asyncio.Future[dict[str, Any]], exc: BaseException) -> None:
    if not fut.done():  # the client went away
        fut.set_exception(exc)
