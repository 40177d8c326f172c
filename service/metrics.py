"""Prometheus text metrics, kept in-process (one event loop: no locks needed)."""

from __future__ import annotations

import time
from collections import defaultdict
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from runtime.safety import CONSTRAINT_NAMES

BUCKETS = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)


def _labels(**kv: str) -> str:
    inner = ",".join(f'{k}="{str(v).replace(chr(92), chr(92) * 2).replace(chr(34), chr(92) + chr(34))}"'
                     for k, v in kv.items())
    return "{" + inner + "}"


class Metrics:
    """Request counts by route and status, a latency histogram per route, safety-filter
    interventions by constraint, sessions."""

    def __init__(self) -> None:
        self.requests: defaultdict[tuple[str, str, int], int] = defaultdict(int)
        self.latency_counts: defaultdict[str, list[int]] = defaultdict(lambda: [0] * (len(BUCKETS) + 1))
        self.latency_sum: defaultdict[str, float] = defaultdict(float)
        self.interventions: defaultdict[str, int] = defaultdict(int)
        self.commands = 0
        self.sessions_created = 0
        self.sessions_expired = 0
        self.active_sessions = 0
        self.sessions_refused = 0
        self.shed = 0
        self.plans = 0
        self.planning_s = 0.0
        self.plans_refused: defaultdict[str, int] = defaultdict(int)
        """dls-plan creations refused with 503, by reason (``planner_busy``, ``planner_unavailable``)."""
        self.plans_waiting = 0
        self.model: dict[str, str] = {}

    def observe_request(self, route: str, method: str, status: int, seconds: float) -> None:
        self.requests[(route, method, status)] += 1
        counts = self.latency_counts[route]
        for i, b in enumerate(BUCKETS):
            if seconds <= b:
                counts[i] += 1
                break
        else:
            counts[-1] += 1
        self.latency_sum[route] += seconds

    def observe_safety(self, active: list[str]) -> None:
        self.commands += 1
        for name in active:
            self.interventions[name] += 1

    def render(self) -> str:
        out = ["# HELP ffsm_requests_total HTTP requests by route, method and status.",
               "# TYPE ffsm_requests_total counter"]
        for (route, method, status), n in sorted(self.requests.items()):
            out.append(f"ffsm_requests_total{_labels(route=route, method=method, status=str(status))} {n}")
        out += ["# HELP ffsm_request_duration_seconds Request latency inside the server.",
                "# TYPE ffsm_request_duration_seconds histogram"]
        for route, counts in sorted(self.latency_counts.items()):
            acc = 0
            for b, c in zip(BUCKETS, counts, strict=False):
                acc += c
                out.append(f"ffsm_request_duration_seconds_bucket{_labels(route=route, le=repr(b))} {acc}")
            acc += counts[-1]
            out.append(f"ffsm_request_duration_seconds_bucket{_labels(route=route, le='+Inf')} {acc}")
            out.append(f"ffsm_request_duration_seconds_sum{_labels(route=route)} {self.latency_sum[route]!r}")
            out.append(f"ffsm_request_duration_seconds_count{_labels(route=route)} {acc}")
        out += ["# HELP ffsm_commands_total Joint-rate commands returned.", "# TYPE ffsm_commands_total counter",
                f"ffsm_commands_total {self.commands}",
                "# HELP ffsm_safety_interventions_total Commands changed by the safety filter, by constraint.",
                "# TYPE ffsm_safety_interventions_total counter"]
        for name in sorted(CONSTRAINT_NAMES):  # every constraint the filter reports, "caution" included
            out.append(f"ffsm_safety_interventions_total{_labels(constraint=name)} {self.interventions[name]}")
        out += ["# HELP ffsm_active_sessions Stateful sessions held now.", "# TYPE ffsm_active_sessions gauge",
                f"ffsm_active_sessions {self.active_sessions}",
                "# HELP ffsm_sessions_created_total Sessions created.", "# TYPE ffsm_sessions_created_total counter",
                f"ffsm_sessions_created_total {self.sessions_created}",
                "# HELP ffsm_sessions_expired_total Sessions expired after the idle time.",
                "# TYPE ffsm_sessions_expired_total counter", f"ffsm_sessions_expired_total {self.sessions_expired}",
                "# HELP ffsm_sessions_refused_total Session creations refused (429, a limit reached).",
                "# TYPE ffsm_sessions_refused_total counter", f"ffsm_sessions_refused_total {self.sessions_refused}",
                "# HELP ffsm_shed_total Commands and session steps refused while overloaded (503).",
                "# TYPE ffsm_shed_total counter", f"ffsm_shed_total {self.shed}",
                "# HELP ffsm_plans_total dls-plan sessions planned.", "# TYPE ffsm_plans_total counter",
                f"ffsm_plans_total {self.plans}",
                "# HELP ffsm_planning_seconds_total Wall time spent planning dls-plan sessions.",
                "# TYPE ffsm_planning_seconds_total counter", f"ffsm_planning_seconds_total {self.planning_s!r}",
                "# HELP ffsm_plans_waiting dls-plan creations waiting now for a planning worker.",
                "# TYPE ffsm_plans_waiting gauge", f"ffsm_plans_waiting {self.plans_waiting}",
                "# HELP ffsm_plans_refused_total dls-plan creations refused (503), by reason.",
                "# TYPE ffsm_plans_refused_total counter"]
        for reason in ("planner_busy", "planner_unavailable"):
            out.append(f"ffsm_plans_refused_total{_labels(reason=reason)} {self.plans_refused[reason]}")
        if self.model:
            out += ["# HELP ffsm_model_info The policy served.", "# TYPE ffsm_model_info gauge",
                    f"ffsm_model_info{_labels(**self.model)} 1"]
        return "\n".join(out) + "\n"


class MetricsMiddleware:
    """Pure ASGI middleware (no per-request task or thread): times every HTTP request and
    counts it by its route template and status."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = [500]

        async def send_wrapper(message: Message) -> None:
            if message["type"] == "http.response.start":
                status[0] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route: Any = scope.get("route")
            path = getattr(route, "path", None) or "unmatched"
            self.metrics.observe_request(path, scope.get("method", ""), status[0], time.perf_counter() - start)
