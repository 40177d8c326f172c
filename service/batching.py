"""Micro-batching of concurrent ``/v1/act`` requests and session steps, and load shedding.

Requests that reach the handler in the same event-loop turn are stacked into one batched
controller call (``N`` runs through numpy together cost far less than ``N`` single calls: the
runtime's per-call overhead is the numpy dispatch, not the arithmetic). Each request still gets
exactly its own result; a request with a target outside the model's domain gets its own 422
(the controller's :meth:`runtime.Controller.resolve_targets` says which rows are outside).
No thread, no timer: the flush is scheduled with ``loop.call_soon`` so a lone request waits for
nothing. :class:`SessionBatcher` does the same for session steps (:func:`runtime.controller.step_sessions`:
the sessions' estimator states stacked, one batched step, split back).

Overload: :class:`LoadGuard` measures how late the event loop runs a callback it scheduled, summed
over the last second (the share of the time a request arriving waited for the loop). While that
share exceeds ``max_busy``, or a batcher already holds ``max_pending`` requests, the request is refused with :class:`Overloaded` (the routes answer
503 with ``Retry-After``) instead of every client falling behind together.
"""

from __future__ import annotations

import asyncio
from collections import defaultdict, deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from plant.dynamics import PlantState
from runtime import Controller, ControlResult, TargetOutsideDomain
from runtime.controller import step_sessions
from service.schemas import ActRequest, StepRequest, TargetInEE
from service.sessions import BaseVelocities, SessionEntry

Pending = tuple[ActRequest, "asyncio.Future[dict[str, Any]]"]


class Overloaded(RuntimeError):
    """The server is behind: this request is refused (503) and may be retried after ``retry_after_s``."""

    def __init__(self, reason: str, retry_after_s: int = 1) -> None:
        super().__init__(f"server overloaded ({reason}); retry after {retry_after_s} s")
        self.retry_after_s = retry_after_s


class LoadGuard:
    """How busy the event loop is, as the measure of overload (no thread: a callback re-armed with ``call_at``).

    Every ``interval_s`` the guard notes how late its callback ran, if requests were in flight then;
    ``busy`` is the lateness summed over the last ``window_s`` seconds, as a fraction of the window:
    the share of the time the loop had more to do than it could (a request arriving then waited). One pause (a collection, a slow
    first call) stays well below 1; a loop that stays behind, turn after turn, approaches 1.
    :meth:`check` refuses while ``busy > max_busy``; ``shed`` counts the refusals (of the guard and
    of the batchers that use it)."""

    def __init__(self, max_busy: float = 0.9, window_s: float = 1.0, interval_s: float = 0.01,
                 retry_after_s: int = 1) -> None:
        self.max_busy = max_busy
        self.window_s = window_s
        self.interval_s = interval_s
        self.retry_after_s = retry_after_s
        self.shed = 0
        self.in_flight = 0
        """Commands and steps admitted and not yet answered (the batchers count them)."""
        self._late: deque[tuple[float, float]] = deque()
        self._late_sum = 0.0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._due = 0.0

    @property
    def busy(self) -> float:
        """Share of the last ``window_s`` the loop ran behind its schedule (at most 1, after a pause
        longer than the window)."""
        return min(1.0, self._late_sum / self.window_s)

    def _tick(self) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        now = loop.time()
        late = max(0.0, now - self._due)
        if late > 0.0 and self.in_flight:  # behind while requests wait (an idle process held off the CPU is not)
            self._late.append((now, late))
            self._late_sum += late
        while self._late and self._late[0][0] < now - self.window_s:
            self._late_sum -= self._late.popleft()[1]
        self._due = now + self.interval_s
        loop.call_at(self._due, self._tick)

    def _arm(self) -> None:
        loop = asyncio.get_running_loop()
        if self._loop is not loop:  # first use on this loop (a test may run several loops in turn)
            self._loop = loop
            self._late.clear()
            self._late_sum = 0.0
            self._due = loop.time() + self.interval_s
            loop.call_at(self._due, self._tick)

    def refuse(self, reason: str) -> Overloaded:
        """Count a refusal and return its exception."""
        self.shed += 1
        return Overloaded(reason, self.retry_after_s)

    def check(self) -> None:
        """:class:`Overloaded` while the loop was behind more than ``max_busy`` of the last window."""
        self._arm()
        if self.busy > self.max_busy:
            raise self.refuse(f"the event loop ran behind {self.busy:.0%} of the last {self.window_s:g} s, "
                              f"limit {self.max_busy:.0%}")


def _column(values: list[Any]) -> list[Any] | None:
    """``values`` as a per-run argument of the controller (``None`` when no run has one)."""
    return None if all(v is None for v in values) else values


class _TurnBatcher:
    """What both batchers share: the queue of one event-loop turn, flushed by :meth:`_flush` once the
    turn ends, bounded by ``max_pending`` and watched by the load guard."""

    def __init__(self, max_batch: int, guard: LoadGuard | None, max_pending: int) -> None:
        self.max_batch = max_batch
        self.guard = guard or LoadGuard()
        self.max_pending = max_pending
        self._pending: list[Any] = []
        self._scheduled = False
        self.batches = 0

    async def _submit(self, item: tuple[Any, ...], what: str) -> Any:
        """Queue ``item`` (its future appended) and wait for its answer (:class:`Overloaded` when the
        server is behind or ``max_pending`` ``what`` already wait)."""
        self.guard.check()
        if len(self._pending) >= self.max_pending:
            raise self.guard.refuse(f"{self.max_pending} {what} already wait for the controller")
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[Any] = loop.create_future()
        self._pending.append((*item, fut))
        if not self._scheduled:
            self._scheduled = True
            loop.call_soon(self._flush)
        self.guard.in_flight += 1
        try:
            return await fut
        finally:
            self.guard.in_flight -= 1

    def _flush(self) -> None:
        raise NotImplementedError


class ActBatcher(_TurnBatcher):
    """Stacks the ``/v1/act`` requests of one event-loop turn into batched :meth:`Controller.act`
    calls of at most ``max_batch`` rows; counts ``batches`` and ``batched_requests``."""

    def __init__(self, controller: Controller, max_batch: int = 64, guard: LoadGuard | None = None,
                 max_pending: int = 1024) -> None:
        super().__init__(max_batch, guard, max_pending)
        self.controller = controller
        self.batched_requests = 0

    async def act(self, body: ActRequest) -> dict[str, Any]:
        """The command for one request as :meth:`runtime.ControlResult.row` gives it
        (:class:`Overloaded` when the server is behind)."""
        result: dict[str, Any] = await self._submit((body,), "requests")
        return result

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
        if not bodies:
            return
        tp_in, td_in = _column([b.target_position for b in bodies]), _column([b.target_direction for b in bodies])
        if tp_in is None and td_in is None:  # every request for the default target: resolved once per controller
            rows, tp, td = np.arange(len(bodies)), None, None
        else:
            tp_all, td_all, inside, violations = ctl.resolve_targets(tp_in, td_in, len(bodies))
            for violation in violations:  # each refused request gets its own error, as if it came alone
                _fail(items[violation.row][1], TargetOutsideDomain([violation]))
            rows = np.flatnonzero(inside)
            tp, td = tp_all[rows], td_all[rows]
        if rows.size == 0:
            return
        sel = [bodies[i] for i in rows]
        if len(sel) == 1:  # a lone request: the controller's single-run path (no batch axis), the same numbers
            b = sel[0]
            result = ctl.act(PlantState(np.array(b.base_position, float), np.array(b.base_quaternion_wxyz, float),
                                        np.array(b.joint_angles, float)), b.joint_rates,
                             None if tp is None else tp[0], None if td is None else td[0],
                             base_linear_velocity=b.base_linear_velocity, base_angular_velocity=b.base_angular_velocity)
        else:
            state = PlantState(np.array([b.base_position for b in sel], float),
                               np.array([b.base_quaternion_wxyz for b in sel], float),
                               np.array([b.joint_angles for b in sel], float))
            result = ctl.act(state, _column([b.joint_rates for b in sel]), tp, td,
                             base_linear_velocity=_column([b.base_linear_velocity for b in sel]),
                             base_angular_velocity=_column([b.base_angular_velocity for b in sel]))
        self.batches += 1
        self.batched_requests += rows.size
        for k, i in enumerate(rows):
            fut = items[i][1]
            if not fut.done():  # the client went away
                fut.set_result(result.row(k))


def _camera_std(entry: SessionEntry, cam: TargetInEE) -> list[float]:
    """The camera's noise ``[m, rad]``: the request's where given, else the runtime's."""
    cfg = entry.session.controller.config
    return [cfg.camera_position_std if cam.position_std is None else cam.position_std,
            cfg.camera_direction_std if cam.direction_std is None else cam.direction_std]


def _fail(fut: asyncio.Future[Any], exc: BaseException) -> None:
    if not fut.done():  # the client went away
        fut.set_exception(exc)


@dataclass(frozen=True)
class StepOutcome:
    """One session step's share of a batched step: row ``row`` of ``result``, the session's ``steps`` after it."""

    result: ControlResult
    row: int
    steps: int


StepPending = tuple[SessionEntry, StepRequest, "asyncio.Future[StepOutcome]"]


class SessionBatcher(_TurnBatcher):
    """Stacks the session steps of one event-loop turn into :func:`runtime.controller.step_sessions`
    calls of at most ``max_batch`` sessions; counts ``batches`` and ``batched_steps``.

    Steps of one session keep their order: a session stepped twice in one turn goes into two
    successive batches. Steps are grouped by their sessions' controller (the served policy's, or a
    ``dls-plan`` session's own) and by which measurements they carry (the estimator takes an
    attitude or a base position for all runs of a call or for none); a batch that fails as a whole
    is retried step by step, so each step gets its own answer."""

    def __init__(self, max_batch: int = 64, guard: LoadGuard | None = None, max_pending: int = 1024) -> None:
        super().__init__(max_batch, guard, max_pending)
        self.batched_steps = 0

    async def step(self, entry: SessionEntry, body: StepRequest) -> StepOutcome:
        """The step of ``entry`` for the measurement ``body`` (:class:`Overloaded` when the server is behind)."""
        outcome: StepOutcome = await self._submit((entry, body), "steps")
        return outcome

    def _flush(self) -> None:
        self._scheduled = False
        pending, self._pending = self._pending, []
        waves: list[defaultdict[tuple[int, bool, bool], list[StepPending]]] = []
        seen: defaultdict[int, int] = defaultdict(int)
        for item in pending:
            entry, body = item[0], item[1]
            wave = seen[id(entry.session)]
            seen[id(entry.session)] += 1
            if wave == len(waves):
                waves.append(defaultdict(list))
            waves[wave][(id(entry.session.controller), body.base_quaternion_wxyz is None,
                         body.base_position is None)].append(item)
        for groups in waves:
            for group in groups.values():
                for start in range(0, len(group), self.max_batch):
                    self._run_or_split(group[start:start + self.max_batch])

    def _run_or_split(self, items: list[StepPending]) -> None:
        try:
            self._run(items)
        except Exception as exc:
            if len(items) == 1:
                _fail(items[0][2], exc)
                return
            for item in items:  # the failure is one step's: find it, answer the others
                self._run_or_split([item])

    def _run(self, items: list[StepPending]) -> None:
        bodies = [body for _, body, _ in items]
        angles = [b.joint_angles for b in bodies]
        have = [a is not None for a in angles]
        joint_angles = None if not any(have) else np.array([a if a is not None else [0.0] * 7 for a in angles], float)
        velocities = [entry.step_velocities(BaseVelocities(b.base_linear_velocity, b.base_angular_velocity))
                      for entry, b, _ in items]
        first = bodies[0]
        sessions = [entry.session for entry, _, _ in items]
        cams = [b.target_in_ee for b in bodies]  # a hand camera's view, per step where there is one
        result = step_sessions(
            sessions, joint_angles, None if all(have) else np.array(have),
            None if first.base_quaternion_wxyz is None else np.array([b.base_quaternion_wxyz for b in bodies], float),
            None if first.base_position is None else np.array([b.base_position for b in bodies], float),
            _column([v.linear for v in velocities]), _column([v.angular for v in velocities]),
            _column([None if c is None else c.position for c in cams]),
            _column([None if c is None else c.direction for c in cams]),
            _column([None if c is None else _camera_std(entry, c) for (entry, _, _), c in zip(items, cams, strict=True)]))
        self.batches += 1
        self.batched_steps += len(items)
        for k, (session, (_, _, fut)) in enumerate(zip(sessions, items, strict=True)):
            if not fut.done():  # the client went away
                fut.set_result(StepOutcome(result, k, int(session.steps)))
