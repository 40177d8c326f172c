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
:meth:`HttpController.planner`). The sessions of runs that start together are asked for
:attr:`HttpController.creations` at a time; a request answered ``503`` (shed, or no planning worker free) is
sent again after its ``Retry-After``, :attr:`HttpController.retries` times at most.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from plant.params import N_JOINTS
from validation.pipeline import Measurement, StepOutput


class ServiceError(RuntimeError):
    """The service answered a request with an HTTP error status (the message has the status and body)."""


class HttpController:
    """A :class:`validation.pipeline.LoopController` backed by the service at ``url``."""

    stack: str = "http"

    def __init__(self, url: str, name: str = "policy", token: str | None = None, timeout_s: float = 30.0,
                 creations: int = 4, retries: int = 5) -> None:
        import httpx

        if name not in ("policy", "dls-plan"):
            raise ValueError(f"controller: over HTTP the service flies its own policy or its dls-plan sessions; use "
                             f"--controller policy or dls-plan, got {name!r}")
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._connect = lambda: httpx.Client(base_url=url.rstrip("/"), headers=headers, timeout=timeout_s)
        self.client = self._connect()
        self.name = name
        self.model_id: str | None = None
        self.sessions: list[str | None] = []
        self.creations = creations
        """Sessions asked for at once where several runs start together (a service plans its ``dls-plan``
        sessions ``FFSM_PLAN_WORKERS`` at a time; each session's plan depends only on its start and target)."""
        self.retries = retries
        """How often a request the service answers ``503`` is sent again, after its ``Retry-After``."""
        self._local = threading.local()  # the creating threads' own clients (httpx does not promise to share one)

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
        self.sessions[i] = self._post("/v1/sessions", {
            "base_position": measurement.base_position[j].tolist(),
            "base_quaternion_wxyz": measurement.base_quaternion_wxyz[j].tolist(),
            "joint_angles": measurement.joint_angles[j].tolist(),
            "target_position": self.target_position[i].tolist(), "target_direction": self.target_direction[i].tolist(),
            **({"controller": self.name} if self.name != "policy" else {})})["id"]

    def _create_together(self, rows: list[tuple[int, int]], measurement: Measurement) -> None:
        """The sessions of runs ``(i, j)`` that start now, ``creations`` at a time, each thread with its own client."""
        clients = []

        def create(row: tuple[int, int]) -> None:
            if not hasattr(self._local, "client"):
                self._local.client = self._connect()
                clients.append(self._local.client)
            self._create(*row, measurement)

        try:
            with ThreadPoolExecutor(min(self.creations, len(rows)), thread_name_prefix="ffsm-http-create") as pool:
                list(pool.map(create, rows))
        finally:
            for client in clients:
                client.close()

    def reset(self, n: int, target_position: np.ndarray, target_direction: np.ndarray) -> None:
        self.close()
        self.target_position = np.broadcast_to(np.asarray(target_position, float), (n, 3))
        self.target_direction = np.broadcast_to(np.asarray(target_direction, float), (n, 3))
        self.sessions = [None] * n

    def step(self, idx: np.ndarray, measurement: Measurement) -> StepOutput:
        rates = np.zeros((len(idx), N_JOINTS))
        intervened = np.zeros(len(idx), dtype=bool)
        starting = [(int(i), j) for j, i in enumerate(idx) if self.sessions[i] is None]
        if len(starting) > 1 and self.creations > 1:
            self._create_together(starting, measurement)
        for i, j in starting:
            if self.sessions[i] is None:
                self._create(i, j, measurement)
        for j, i in enumerate(idx):
            body = {"base_position": measurement.base_position[j].tolist(),
                    "base_quaternion_wxyz": measurement.base_quaternion_wxyz[j].tolist()}
            if measurement.valid[j]:
                body["joint_angles"] = measurement.joint_angles[j].tolist()
            m = measurement
            if m.target_position_E is not None and m.target_direction_E is not None and m.camera_seen is not None \
                    and m.camera_seen[j]:
                body["target_in_ee"] = {"position": m.target_position_E[j].tolist(),
                                        "direction": m.target_direction_E[j].tolist()} | (
                    {} if m.camera_std is None else {"position_std": float(m.camera_std[0]),
                                                     "direction_std": float(m.camera_std[1])})
            out = self._post(f"/v1/sessions/{self.sessions[i]}/step", body)
            rates[j] = out["joint_rates"]
            intervened[j] = bool(out["safety"]["intervened_beyond_rate_clip"])
            self.model_id = out.get("model_id", self.model_id)
        return StepOutput(rates, intervened)

    def planner(self) -> dict[str, Any] | None:
        """The service's ``dls-plan`` settings (``GET /v1/model``'s ``planner``; ``None`` where it flies none)."""
        r = self.client.get("/v1/model")
        if r.status_code >= 400:
            raise ServiceError(f"service {self.client.base_url}/v1/model: HTTP {r.status_code}: {r.text[:500]}")
        planner: dict[str, Any] | None = r.json().get("planner")
        return planner

    def close(self) -> None:
        """Delete the sessions of the last campaign."""
        for sid in self.sessions:
            if sid is not None:
                self.client.delete(f"/v1/sessions/{sid}")
        self.sessions = []
