"""Micro-batching of concurrent stateless ``/v1/act`` requests.

Requests that reach the handler in the same event-loop turn are stacked into one batched
controller call (``N`` runs through numpy together cost far less than ``N`` single calls: the
runtime's per-call overhead is the numpy dispatch, not the arithmetic). Each request still gets
exactly its own result; a request with a target outside the model's domain gets its own 422.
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


class ActBatcher:
    def __init__(self, controller: Controller, max_batch: int = 64) -> None:
        self.controller = controller
        self.max_batch = max_batch
        self._pending: list[tuple[ActRequest, asyncio.Future[dict[str, Any]]]] = []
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
        groups: dict[tuple[bool, bool], list[tuple[ActRequest, asyncio.Future[dict[str, Any]]]]] = {}
        for item in pending:
            body = item[0]
            groups.setdefault((body.base_linear_velocity is None, body.base_angular_velocity is None), []).append(item)
        for items in groups.values():
            for start in range(0, len(items), self.max_batch):
                self._run(items[start:start + self.max_batch])

    def _run(self, items: list[tuple[ActRequest, asyncio.Future[dict[str, Any]]]]) -> None:
        ctl = self.controller
        bodies = [b for b, _ in items]
        default_p, default_d = ctl.policy.target_domain.default_target
        try:
            tp = np.array([b.target_position if b.target_position is not None else default_p for b in bodies], float)
            td = np.array([b.target_direction if b.target_direction is not None else default_d for b in bodies], float)
            td /= np.linalg.norm(td, axis=-1, keepdims=True)
            inside = ctl.policy.target_domain.contains(tp, td) if ctl.config.check_target_domain else \
                np.ones(len(bodies), bool)
            for i in np.flatnonzero(~inside):
                try:
                    ctl.policy.target_domain.check(tp[i], td[i])
                    raise TargetOutsideDomain("target outside the model's target domain")
                except TargetOutsideDomain as exc:
                    _set(items[i][1], exc=exc)
            rows = np.flatnonzero(inside)
            if rows.size == 0:
                return
            sel = [bodies[i] for i in rows]
            state = PlantState(np.array([b.base_position for b in sel], float),
                               np.array([b.base_quaternion_wxyz for b in sel], float),
                               np.array([b.joint_angles for b in sel], float))
            rates = np.array([b.joint_rates if b.joint_rates is not None else [0.0] * 7 for b in sel], float)
            lin = None if sel[0].base_linear_velocity is None else np.array([b.base_linear_velocity for b in sel])
            ang = None if sel[0].base_angular_velocity is None else np.array([b.base_angular_velocity for b in sel])
            result = ctl.act(state, rates, tp[rows], td[rows], lin, ang)
            self.batches += 1
            self.batched_requests += rows.size
            for k, i in enumerate(rows):
                _set(items[i][1], result=result.row(k))
        except Exception as exc:  # an unexpected failure fails the requests of this batch, not the loop
            for _, fut in items:
                _set(fut, exc=exc)


def _set(fut: asyncio.Future[dict[str, Any]], result: dict[str, Any] | None = None,
         exc: BaseException | None = None) -> None:
    if fut.done():  # the client went away
        return
    if exc is not None:
        fut.set_exception(exc)
    else:
        fut.set_result(result or {})
