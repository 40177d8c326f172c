"""Settings of the HTTP service (environment variables with the prefix ``FFSM_``)."""

from __future__ import annotations

import ipaddress
from functools import lru_cache
from pathlib import Path

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from runtime.model_file import ModelFile, resolve_model


class ServiceSettings(BaseSettings):
    """Every field can be set by ``FFSM_<NAME>`` (e.g. ``FFSM_MODEL_PATH``, ``FFSM_API_TOKEN``)."""

    model_config = SettingsConfigDict(env_prefix="FFSM_", frozen=True, extra="ignore")

    model_path: Path | None = None
    """The ONNX policy served; unset: ``./models/policy.onnx`` if that file exists in the working folder, else the
    shipped model (:func:`runtime.resolve_model`, the order of every ``ffsm`` command)."""
    api_token: SecretStr | None = None
    """If set, every route except ``/healthz`` and ``/readyz`` needs ``Authorization: Bearer <token>``."""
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
    overload_busy: float = Field(default=0.9, gt=0, le=1)
    """Shed load (503 + ``Retry-After``) while the event loop ran behind its schedule more than this share
    of the last second (:class:`service.batching.LoadGuard`; 1: never, the share stays below 1)."""
    overload_retry_after_s: int = Field(default=1, ge=1, le=3600)
    """``Retry-After`` of a shed request, s."""

    @field_validator("model_path", mode="before")
    @classmethod
    def _empty_model_path_is_unset(cls, value: object) -> object:
        return None if value == "" else value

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
