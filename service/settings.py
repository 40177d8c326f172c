"""Settings of the HTTP service (environment variables with the prefix ``FFSM_``)."""

from __future__ import annotations

import ipaddress
from functools import lru_cache
from pathlib import Path

from pydantic import Field, SecretStr, ValidationInfo, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from plant.params import CONTROL_DT, JOINT_RATE_LIMIT
from runtime.config import OperatorPins, is_sha256
from runtime.model_file import ModelFile, resolve_model
from runtime.path_ranker import shipped_ranker
from runtime.planner import PlanConfig


class ServiceSettings(BaseSettings):
    """Every field can be set by ``FFSM_<NAME>`` (e.g. ``FFSM_MODEL_PATH``, ``FFSM_API_TOKEN``)."""

    model_config = SettingsConfigDict(env_prefix="FFSM_", frozen=True, extra="ignore")

    model_path: str | Path | None = None
    """The ONNX policy served, a file or the name of a shipped policy (``any-target``, ``paper-target``); unset:
    ``./models/policy.onnx`` if that file exists in the working folder, else the shipped model
    (:func:`runtime.resolve_model`, the order of every ``ffsm`` command)."""
    api_token: SecretStr | None = None
    """If set, every path except ``/healthz`` and ``/readyz`` (the docs and the schema included) needs
    ``Authorization: Bearer <token>``, checked before the body is read (:class:`service.deps.RequestGate`)."""
    host: str = "127.0.0.1"
    """Bind address of ``ffsm serve``."""
    port: int = Field(default=8000, ge=0, le=65535)
    """TCP port of ``ffsm serve``."""
    allow_insecure_bind: bool = False
    """Allow binding a non-loopback address without an API token (refused otherwise)."""
    max_body_bytes: int = Field(default=64 * 1024, ge=1024)
    """Largest request body accepted; larger is 413."""
    max_sessions: int = Field(default=1024, ge=1)
    """Most stateful sessions held at once; creating one more is 429."""
    session_idle_s: float = Field(default=300.0, gt=0)
    """A session unused for this long expires (then 404)."""
    log_level: str = Field(default="info", pattern="^(critical|error|warning|info|debug|trace)$")
    """Uvicorn log level."""
    act_max_batch: int = Field(default=64, ge=1, le=4096)
    """Concurrent ``/v1/act`` requests stacked into one batched controller call (1: no batching)."""
    intra_op_threads: int = Field(default=1, ge=1, le=64)
    """onnxruntime threads per inference (1 is fastest for batch 1)."""
    session_max_batch: int = Field(default=64, ge=1, le=4096)
    """Concurrent session steps stacked into one batched controller call (1: no batching)."""
    max_sessions_per_client: int = Field(default=256, ge=1)
    """Most sessions one client (one bearer token from one address) holds at once; one more is 429."""
    forwarded_allow_ips: str = ""
    """The proxies trusted to name the client: comma-separated addresses or networks (``*``: any peer)
    whose ``X-Forwarded-For`` header gives the client's address (the per-client session bound, the logs);
    empty (the default): none, the peer's own address is the client's, and the header is ignored."""
    attitude_offset: bool = False
    """The runtime learns the joint-angle offset (encoder bias) from the base attitude the clients send
    (:attr:`runtime.RuntimeConfig.attitude_offset`)."""
    attitude_inertia_std: float | None = Field(default=None, ge=0, lt=1)
    """With ``attitude_offset``: the prior standard deviation of the base's principal moments' relative error,
    learnt with the offset (:attr:`runtime.RuntimeConfig.attitude_inertia_prior_std`, whose default applies where
    unset; 0: the model's moments are exact). Set without ``attitude_offset``, the service refuses to start."""
    attitude_offset_limit_deg: float | None = Field(default=None, gt=0, allow_inf_nan=False)
    """With ``attitude_offset``: the largest offset the attitude may teach a session, deg, past which the session
    is refused the update (:attr:`runtime.RuntimeConfig.attitude_offset_limit`, whose 2° applies where unset; a
    finite angle: a service always refuses a run away). Set without ``attitude_offset``, the service refuses to
    start."""
    overload_busy: float = Field(default=0.9, gt=0, le=1)
    """Shed load (503 + ``Retry-After``) while the event loop ran behind its schedule more than this share
    of the last second (:class:`service.batching.LoadGuard`; 1: never, the share stays below 1)."""
    overload_retry_after_s: int = Field(default=1, ge=1, le=3600)
    """``Retry-After`` of a shed request, s."""

    # -- dls-plan sessions (service.planning) ---------------------------------------------------
    plan_sessions: bool = True
    """Serve sessions created with ``"controller": "dls-plan"`` (the ranked path planner); off: such a
    creation is refused (422) and the service flies its policy only."""
    plan_seeds: int = Field(default=6, ge=0, le=96)
    """``dls-plan``'s straight plans per run (:attr:`runtime.planner.PlanConfig.seeds`)."""
    plan_via_seeds: int = Field(default=24, ge=0, le=96)
    """``dls-plan``'s plans through a via point per run (:attr:`runtime.planner.PlanConfig.via_seeds`; 24,
    as the README's figures for the reach domain)."""
    plan_proposals: int = Field(default=8, ge=1, le=32)
    """With a path ranker: how many times as many proposals it rates per run
    (:attr:`runtime.planner.PlanConfig.proposals`)."""
    plan_ranker: str = "shipped"
    """The path ranker: ``shipped`` (``models/path_ranker.onnx``, installed with ffsm), ``none`` (random
    proposals), or the path of a path-ranker file; a file that is not one is refused at start."""
    plan_workers: int = Field(default=1, ge=1, le=64)
    """Plannings run at once, each in a worker process (``plan_processes``) or thread (more wait their turn)."""
    plan_queue: int = Field(default=16, ge=0, le=4096)
    """Creations of ``dls-plan`` sessions that may wait for a planning worker while all of them plan; one more
    is refused, 503 with ``Retry-After`` (the wait reckoned from the recent plannings' time)."""
    plan_processes: bool = True
    """Plan in ``plan_workers`` worker processes, spawned at start-up (``/readyz`` waits for them; each loads
    its own copy of the ranker): the planning then runs on other cores and never holds the event loop's
    interpreter lock. Off: in worker threads of the server's process (nothing spawned; the planning shares
    the interpreter lock with the event loop, ``plan_switch_interval_s``)."""
    plan_switch_interval_s: float = Field(default=0.0005, gt=0, le=0.1)
    """The interpreter's thread switch interval while dls-plan sessions are planned in threads
    (``plan_processes`` off; ``sys.setswitchinterval``): how long a planning thread may hold the GIL before
    the event loop gets it back. Measured with a planning
    beside a policy session stepped as fast as it answers (``bench/bench_service.py planning``): at Python's
    default 5 ms its steps took p99 32 ms, at 0.5 ms p99 7.4 ms, and the planning 1.2 against 1.5 s."""

    # -- connections (service.server) ---------------------------------------------------------
    max_header_bytes: int = Field(default=16 * 1024, ge=1024, le=1024 * 1024)
    """Largest request head (request line and headers) accepted; more is ``431`` and the connection closed."""
    request_timeout_s: float = Field(default=10.0, gt=0, le=3600)
    """A request's head and body must arrive within this many seconds of the connection opening or the
    previous response, else ``408`` and the connection is closed (partial and silent connections)."""
    keep_alive_s: float = Field(default=5.0, gt=0, le=3600)
    """An idle keep-alive connection is closed after this many seconds without a byte."""
    max_connections: int = Field(default=1000, ge=1)
    """Most open connections; one more is answered ``503`` with ``Retry-After`` and closed at once."""
    graceful_shutdown_s: float = Field(default=5.0, ge=0, le=3600)
    """On SIGTERM, requests still in flight after this many seconds are cancelled and the server exits."""
    ready_check_s: float = Field(default=30.0, gt=0)
    """``/readyz`` re-runs the controller self-test at most once per this many seconds (cached between)."""

    # -- operator pins (runtime.config.OperatorPins) ------------------------------------------------------
    joint_rate_limit: float = Field(default=JOINT_RATE_LIMIT, gt=0, le=10)
    """The plant's joint-rate limit, rad/s: a model declaring a larger ``action_limit`` is refused at start."""
    control_dt: float = Field(default=CONTROL_DT, gt=0, le=10)
    """The plant's control period, s: a model declaring another ``dt`` is refused at start."""
    target_domain: str | None = None
    """Targets the operator allows (JSON of a target domain, e.g. ``{"kind": "box", ...}``); a model whose
    declared domain is not inside it is refused at start. Unset: the model's own domain is the limit."""
    model_sha256: str | None = None
    """The sha256 the served model file must have; another file is refused at start."""

    @field_validator("attitude_inertia_std", "attitude_offset_limit_deg")
    @classmethod
    def _inertia_needs_the_offset(cls, value: float | None, info: ValidationInfo) -> float | None:
        if value is not None and not info.data.get("attitude_offset"):
            raise ValueError("it sets how the offset is learnt from the attitude: set FFSM_ATTITUDE_OFFSET=1 too, "
                             "or leave this unset")
        return value

    @field_validator("model_path", "target_domain", "model_sha256", mode="before")
    @classmethod
    def _empty_is_unset(cls, value: object) -> object:
        return None if value == "" else value

    @field_validator("target_domain")
    @classmethod
    def _target_domain_parses(cls, value: str | None) -> str | None:
        if value is not None:
            try:
                OperatorPins(target_domain=value)
            except ValueError as exc:  # json.JSONDecodeError is one
                raise ValueError(f"expected the JSON of a target domain: {exc}") from None
        return value

    @field_validator("forwarded_allow_ips")
    @classmethod
    def _forwarded_allow_ips_parse(cls, value: str) -> str:
        items = [item.strip() for item in value.split(",") if item.strip()]
        bad = []
        for item in items:
            try:
                if item != "*":
                    ipaddress.ip_network(item, strict=False)
            except ValueError:
                bad.append(item)
        if bad:
            raise ValueError(f"expected comma-separated addresses or networks (e.g. '10.0.0.5,192.168.0.0/24') "
                             f"or '*'; not one: {', '.join(bad)}")
        return ",".join(items)

    @field_validator("model_sha256")
    @classmethod
    def _sha256_is_hex(cls, value: str | None) -> str | None:
        if value is not None and not is_sha256(value):
            raise ValueError("expected 64 hex digits")
        return value

    @field_validator("plan_ranker")
    @classmethod
    def _plan_ranker_named(cls, value: str) -> str:
        if not value.strip():
            raise ValueError("expected 'shipped', 'none' or the path of a path-ranker file")
        return value

    def plan_config(self) -> PlanConfig:
        """``dls-plan``'s settings for the sessions that ask for it (``RankerLoadError`` where the shipped
        ranker is not installed)."""
        ranker: str | None = self.plan_ranker
        if ranker == "none":
            ranker = None
        elif ranker == "shipped":
            ranker = str(shipped_ranker())
        return PlanConfig(seeds=self.plan_seeds, via_seeds=self.plan_via_seeds, ranker=ranker,
                          proposals=self.plan_proposals)

    def pins(self) -> OperatorPins:
        """The operator's pins a served model must fit inside."""
        return OperatorPins(self.joint_rate_limit, self.control_dt, self.target_domain, self.model_sha256)

    def model_file(self) -> ModelFile:
        """The served model file by :func:`runtime.resolve_model` (``PolicyLoadError`` naming the path if missing)."""
        return resolve_model(self.model_path, origin="FFSM_MODEL_PATH or --model")

    @property
    def token(self) -> str | None:
        return None if self.api_token is None or not self.api_token.get_secret_value() else \
            self.api_token.get_secret_value()


def is_loopback(host: str) -> bool:
    """``True`` for ``localhost`` and loopback IP addresses."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


@lru_cache(maxsize=1)
def get_settings() -> ServiceSettings:
    """The settings from the environment, read once (``get_settings.cache_clear()`` re-reads)."""
    return ServiceSettings()
