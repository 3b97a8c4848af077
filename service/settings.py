"""Service settings, read from the environment (prefix ``STILLPOINT_``) at the service root.

Construct once in the entry point (``Settings()``) and pass it down; nothing reads the
environment at import time. Lists accept JSON (``'["tcp/a:7447","tcp/b:7447"]'``) or a
comma-separated string (``tcp/a:7447,tcp/b:7447``).

Outside dev mode (``STILLPOINT_DEV_MODE=1``, which ``stillpoint demo`` sets), an empty,
short or well-known API key is refused: the service will not run with mutating calls
unprotected by accident.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Literal, Self

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from service.transport.config import DEFAULT_ENDPOINT, ZenohMode, ZenohOptions

MIN_API_KEY_LENGTH = 16
INSECURE_API_KEYS = frozenset(
    {"changeme", "change-me", "changethis", "secret", "password", "apikey", "api-key", "admin"}
)

Endpoints = Annotated[tuple[str, ...], NoDecode]


class InsecureSettingsError(ValueError):
    """The settings would run the service without a usable API key outside dev mode."""


class Settings(BaseSettings):
    """Every knob of ``stillpoint serve``; environment ``STILLPOINT_<FIELD>``."""

    model_config = SettingsConfigDict(
        env_prefix="STILLPOINT_", extra="ignore", frozen=True, validate_default=True
    )

    # zenoh
    zenoh_mode: ZenohMode = Field("peer", description="peer (embedded), client, router")
    zenoh_listen: Endpoints = Field(
        (DEFAULT_ENDPOINT,), description="endpoints the service listens on"
    )
    zenoh_connect: Endpoints = Field((), description="endpoints to connect to (routers/peers)")
    zenoh_config_file: Path | None = Field(None, description="zenoh JSON5 config, applied first")
    zenoh_multicast_scouting: bool = Field(False, description="multicast discovery")
    zenoh_shared_memory: bool | None = Field(None, description="same-host shared memory")
    zenoh_connect_timeout_ms: int | None = Field(
        None, ge=-1, description="-1 retries until the router is up"
    )
    # feeds
    state_file: Path | None = Field(
        Path("stillpoint-state.json"), description="persisted feed definitions (None: memory)"
    )
    feeds_file: Path | None = Field(None, description="declarative feeds, YAML or JSON")
    # API
    api_host: str = Field("127.0.0.1", description="REST bind address")
    api_port: int = Field(8000, ge=1, le=65535, description="REST port")
    api_key: SecretStr | None = Field(None, description="X-API-Key for mutating calls")
    dev_mode: bool = Field(False, description="development/demo: allow a missing API key")
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"] = "INFO"

    # -- offline batch jobs (service/jobs; docs/API.md "Jobs") ------------------------------
    recordings_dir: Path | None = Field(
        None,
        description="folder of recorded clips a job may name (paths are confined to it); "
        "unset: jobs can only be uploads",
    )
    results_dir: Path = Field(
        Path("stillpoint-results"),
        description="job outputs, uploads and the persisted job list (jobs.json)",
    )
    jobs_workers: int = Field(
        1, ge=1, le=8, description="batch jobs running at once (each uses about one core)"
    )
    jobs_isolation: Literal["process", "thread"] = Field(
        "process",
        description="process: each job in a child process at the lowest CPU priority (nice "
        "19, SCHED_IDLE; no GIL shared with the live feeds); thread: in a worker thread of "
        "the service at that priority",
    )
    jobs_upload_max_bytes: int = Field(
        2 * 1024**3, ge=1024, description="largest clip accepted by POST /jobs/upload, bytes"
    )
    jobs_max_attempts: int = Field(
        2,
        ge=1,
        le=10,
        description="a job interrupted by a restart is run again from scratch until it has "
        "been started this many times, then marked failed",
    )

    @field_validator("recordings_dir", mode="before")
    @classmethod
    def _no_recordings(cls, value: object) -> object:
        return None if isinstance(value, str) and not value.strip() else value

    # -- end of the jobs block -------------------------------------------------------------

    @field_validator("zenoh_listen", "zenoh_connect", mode="before")
    @classmethod
    def _split_endpoints(cls, value: object) -> object:
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("["):
                return tuple(json.loads(text))
            return tuple(part.strip() for part in text.split(",") if part.strip())
        return value

    @field_validator("state_file", "feeds_file", "zenoh_config_file", mode="before")
    @classmethod
    def _empty_is_none(cls, value: object) -> object:
        return None if isinstance(value, str) and not value.strip() else value

    @field_validator("log_level", mode="before")
    @classmethod
    def _upper(cls, value: object) -> object:
        return value.upper() if isinstance(value, str) else value

    @model_validator(mode="after")
    def _refuse_insecure_key(self) -> Self:
        if self.dev_mode:
            return self
        key = self.api_key.get_secret_value() if self.api_key is not None else ""
        if not key.strip():
            raise InsecureSettingsError(
                "STILLPOINT_API_KEY is required (or set STILLPOINT_DEV_MODE=1 for development)"
            )
        if len(key) < MIN_API_KEY_LENGTH or key.lower() in INSECURE_API_KEYS:
            raise InsecureSettingsError(
                f"STILLPOINT_API_KEY is insecure: use at least {MIN_API_KEY_LENGTH} random "
                "characters (e.g. `python -c 'import secrets; print(secrets.token_urlsafe(24))'`)"
            )
        return self

    @property
    def api_key_value(self) -> str | None:
        """The API key in clear, or None (only possible in dev mode)."""
        if self.api_key is None or not self.api_key.get_secret_value():
            return None
        return self.api_key.get_secret_value()

    def zenoh_options(self) -> ZenohOptions:
        """The transport options these settings describe."""
        return ZenohOptions(
            mode=self.zenoh_mode,
            listen=self.zenoh_listen,
            connect=self.zenoh_connect,
            multicast_scouting=self.zenoh_multicast_scouting,
            config_file=self.zenoh_config_file,
            shared_memory=self.zenoh_shared_memory,
            connect_timeout_ms=self.zenoh_connect_timeout_ms,
        )
