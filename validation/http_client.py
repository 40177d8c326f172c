"""The closed loop over HTTP: drive a running ffsm service through its sessions API.

With ``token`` (``ffsm validate --token``, else ``FFSM_API_TOKEN``) every request carries
``Authorization: Bearer <token>``. One session per run (``POST /v1/sessions`` with the first measurement and the target), then
one ``POST /v1/sessions/{id}/step`` per run and step with the measurement (the joint angles
left out where the measurement dropped out); the command is the response's
``joint_rates``, and the safety filter intervened where the response's safety row says
``intervened_beyond_rate_clip`` (:attr:`runtime.SafetyReport.intervened_beyond_rate_clip`, as in
process). The service flies its own policy (``--controller policy``: the model is whatever the service
loaded; its id is recorded in :attr:`model_id`) or, with ``--controller dls-plan``, its ``dls-plan``
sessions (created with ``"controller": "dls-plan"``; the planner's settings are the service's own,
:meth:`HttpController.model_info`). The requests of a step go :attr:`HttpController.concurrency` at a time; a
request answered ``503`` (shed, or no planning worker free) is sent again after its ``Retry-After``,
:attr:`HttpController.retries` times at most.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from plant.params import N_JOINTS
from validation.pipeline import Measurement, StepOutput, check_first_measurement


class ServiceError(RuntimeError):
    """The service answered a request with an HTTP error status (the message has the status and body)."""


class HttpController:
    """A :class:`validation.pipeline.LoopController` backed by the service at ``url``."""

    stack: str = "http"

    def __init__(self, url: str, name: str = "policy", token: str | None = None, timeout_s: float = 30.0,
                 concurrency: int = 4, retries: int = 5) -> None:
        import httpx

        if name not in ("policy", "dls-plan"):
            raise ValueError(f"controller: over HTTP the service flies its own policy or its dls-plan sessions; use "
                             f"--controller policy or dls-plan, got {name!r}")
        if concurrency < 1:
            raise ValueError(f"concurrency: expected >= 1 requests at once, got {concurrency}")
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._connect = lambda: httpx.Client(base_url=url.rstrip("/"), headers=headers, timeout=timeout_s)
        self.client = self._connect()
        self.name = name
        self.model_id: str | None = None
        self.sessions: list[str | None] = []
        self.concurrency = concurrency
        """Requests in flight at once: the runs' session creations, then their steps, each thread with its own
        client (httpx does not promise to share one). Each session is the service's own state, so the order
        of the requests does not enter what they answer; the service batches concurrent policy steps and plans
        ``dls-plan`` sessions ``FFSM_PLAN_WORKERS`` at a time."""
        self.retries = retries
        """How often a request the service answers ``503`` is sent again, after its ``Retry-After``."""
        self._local = threading.local()
        self._pool: ThreadPoolExecutor | None = None
        self._clients: list[Any] = []
        self._info: dict[str, Any] | None = None

    def _open(self) -> None:
        """A request thread's start: its own client."""
        self._local.client = self._connect()
        self._clients.append(self._local.client)

    def _map(self, fn: Callable[[Any], Any], items: list[Any]) -> list[Any]:
        """``fn`` of each item, :attr:`concurrency` at once, in the items' order."""
        if self.concurrency == 1 or len(items) < 2:
            return [fn(x) for x in items]
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.concurrency, "ffsm-http", initializer=self._open)
        return list(self._pool.map(fn, items))

    def _post(self, path: str, body: dict[str, Any]) -> dict[str, Any]:
        client = getattr(self._local, "client", self.client)
        for attempt in range(self.retries + 1):
            r = client.post(path, json=body)
            if r.status_code != 503 or attempt == self.retries:
                break
            time.sleep(min(float(r.headers.get("retry-after", "1")), 30.0))  # shed, or no planning worker free
        if r.status_code >= 400:
            hint = " (pass the service's token: --token, or FFSM_API_TOKEN)" if r.status_code == 401 else ""
            raise ServiceError(f"service {client.base_url}{path}: HTTP {r.status_code}: {r.text[:500]}{hint}")
        out: dict[str, Any] = r.json()
        return out

    def _create(self, i: int, j: int, measurement: Measurement) -> None:
        """Run ``i``'s session, from row ``j`` of ``measurement`` (its first)."""
        quat = check_first_measurement(measurement, len(self.sessions))
        self.sessions[i] = self._post("/v1/sessions", {
            "base_position": measurement.base_position[j].tolist(),
            "base_quaternion_wxyz": quat[j].tolist(),
            "joint_angles": measurement.joint_angles[j].tolist(),
            "target_position": self.target_position[i].tolist(), "target_direction": self.target_direction[i].tolist(),
            **({"controller": self.name} if self.name != "policy" else {})})["id"]

    @staticmethod
    def _step_body(j: int, m: Measurement) -> dict[str, Any]:
        """Row ``j`` of ``m`` as a session step's body (the joint angles left out where they dropped out)."""
        body: dict[str, Any] = {"base_position": m.base_position[j].tolist()}
        if m.base_quaternion_wxyz is not None:  # else an outage: the service predicts it
            body["base_quaternion_wxyz"] = m.base_quaternion_wxyz[j].tolist()
        if m.valid[j]:
            body["joint_angles"] = m.joint_angles[j].tolist()
        if m.target_position_E is not None and m.target_direction_E is not None and m.camera_seen is not None \
                and m.camera_seen[j]:
            body["target_in_ee"] = {"position": m.target_position_E[j].tolist(),
                                    "direction": m.target_direction_E[j].tolist()} | (
                {} if m.camera_std is None else {"position_std": float(m.camera_std[0]),
                                                 "direction_std": float(m.camera_std[1])})
        return body

    def reset(self, n: int, target_position: np.ndarray, target_direction: np.ndarray) -> None:
        self.close()
        self.target_position = np.broadcast_to(np.asarray(target_position, float), (n, 3))
        self.target_direction = np.broadcast_to(np.asarray(target_direction, float), (n, 3))
        self.sessions = [None] * n

    def step(self, idx: np.ndarray, measurement: Measurement) -> StepOutput:
        rows = [(int(i), j) for j, i in enumerate(idx)]
        self._map(lambda r: self._create(r[0], r[1], measurement), [r for r in rows if self.sessions[r[0]] is None])
        outs = self._map(lambda r: self._post(f"/v1/sessions/{self.sessions[r[0]]}/step",
                                              self._step_body(r[1], measurement)), rows)
        rates = np.array([out["joint_rates"] for out in outs], float).reshape(len(idx), N_JOINTS)
        intervened = np.array([bool(out["safety"]["intervened_beyond_rate_clip"]) for out in outs], bool)
        for out in outs:
            self.model_id = out.get("model_id", self.model_id)
        step = StepOutput(rates, intervened)
        if self.model_info().get("attitude_offset") or measurement.camera_seen is not None:  # what it learnt
            step.joint_offset = np.array([out["estimate"]["joint_offset"] for out in outs], float)
            step.base_inertia_error = np.array([out["estimate"]["base_inertia_error"] for out in outs], float)
            step.attitude_refused = np.array([bool(out["estimate"].get("attitude_refused")) for out in outs], bool)
        return step

    def model_info(self) -> dict[str, Any]:
        """The service's ``GET /v1/model``: its model, its ``dls-plan`` settings (``planner``; ``None`` where it flies
        none) and whether its sessions learn the offset from the base attitude (``attitude_offset``)."""
        if self._info is None:  # read once: a service's model and settings do not change while it runs
            r = self.client.get("/v1/model")
            if r.status_code >= 400:
                raise ServiceError(f"service {self.client.base_url}/v1/model: HTTP {r.status_code}: {r.text[:500]}")
            self._info = r.json()
        return self._info


    def close(self) -> None:
        """Stop the request threads (after the requests they have begun) and their clients; delete the sessions
        of the last campaign, those made by requests still in flight when a step failed included."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        for client in self._clients:
            client.close()
        self._clients = []
        for sid in self.sessions:
            if sid is not None:
                self.client.delete(f"/v1/sessions/{sid}")
        self.sessions = []
