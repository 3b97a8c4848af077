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
import os
from pathlib import Path
from typing import Annotated, Literal, Self

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from service.runtime.threads import DEFAULT_BLAS_THREADS, DEFAULT_OPENCV_THREADS, OpenCvThreads
from service.transport.config import DEFAULT_ENDPOINT, Endpoints, ZenohMode, ZenohOptions

MIN_API_KEY_LENGTH = 16
MIN_KEY_GUESSES_LOG10 = 12.0
"""A key must need at least 10^12 guesses by zxcvbn's estimate (about 40 bits): long
repetitions, keyboard walks, dictionary words with digits are refused."""
INSECURE_API_KEYS = frozenset(
    {"changeme", "change-me", "changethis", "secret", "password", "apikey", "api-key", "admin"}
)
LOOPBACK_HOSTS = frozenset({"127.0.0.1", "::1", "localhost"})


def key_weakness(key: str) -> str | None:
    """Why ``key`` is too weak for an API key, or None when it is strong enough."""
    import zxcvbn  # imported here: only the service's start needs it

    if len(key) < MIN_API_KEY_LENGTH:
        return f"shorter than {MIN_API_KEY_LENGTH} characters"
    if key.lower() in INSECURE_API_KEYS:
        return "a well-known word"
    guesses = float(zxcvbn.zxcvbn(key[:100])["guesses_log10"])
    if guesses < MIN_KEY_GUESSES_LOG10:
        return f"guessable (about 10^{guesses:.0f} guesses; at least 10^12 needed)"
    return None


SettingEndpoints = Annotated[Endpoints, NoDecode]


class InsecureSettingsError(ValueError):
    """The settings would run the service without a usable API key outside dev mode."""


class Settings(BaseSettings):
    """Every knob of ``stillpoint serve``; environment ``STILLPOINT_<FIELD>``."""

    model_config = SettingsConfigDict(
        env_prefix="STILLPOINT_", extra="ignore", frozen=True, validate_default=True
    )

    # zenoh
    zenoh_mode: ZenohMode = Field("peer", description="peer (embedded), client, router")
    zenoh_listen: SettingEndpoints = Field(
        (DEFAULT_ENDPOINT,),
        description="endpoints the service listens on (a client: none unless set)",
    )
    zenoh_connect: SettingEndpoints = Field(
        (), description="endpoints to connect to (routers/peers)"
    )
    zenoh_config_file: Path | None = Field(None, description="zenoh JSON5 config, applied first")
    zenoh_multicast_scouting: bool = Field(False, description="multicast discovery")
    zenoh_shared_memory: bool | None = Field(None, description="same-host shared memory")
    zenoh_connect_timeout_ms: int | None = Field(
        None, ge=-1, description="-1 retries until the router is up"
    )
    zenoh_user: str | None = Field(None, description="zenoh user/password authentication: user")
    zenoh_password_file: Path | None = Field(
        None, description="file with the zenoh password (a docker secret)"
    )
    # feeds
    state_file: Path | None = Field(
        Path("stillpoint-state.json"), description="persisted feed definitions (None: memory)"
    )
    feeds_file: Path | None = Field(None, description="declarative feeds, YAML or JSON")
    # API
    api_host: str = Field("127.0.0.1", description="REST bind address")
    api_port: int = Field(8000, ge=1, le=65535, description="REST port")
    api_key: SecretStr | None = Field(None, description="operator key: every call")
    viewer_key: SecretStr | None = Field(
        None, description="viewer key: reads only (feeds, stats, snapshots, streams, metrics)"
    )
    reads_open: bool | None = Field(
        None,
        description="reads without a key; default (null): only when the API is bound to "
        "loopback. True on another address is refused.",
    )
    auth_max_failures: int = Field(
        10, ge=1, le=10_000, description="failed key attempts per client within the window"
    )
    auth_window_s: float = Field(
        60.0, gt=0.0, le=86_400.0, description="window of the failed-attempt throttle, s"
    )
    dev_mode: bool = Field(False, description="development/demo: allow a missing API key")
    api_read_cache_ms: int = Field(
        250,
        ge=0,
        le=10_000,
        description="stats, health and snapshots are recomputed when older than this (ms); up to "
        "4x older ones are served while one refresh runs",
    )
    # capacity
    max_feeds: int = Field(32, ge=1, le=1024, description="feeds this service runs at most")
    frames_in_flight: int = Field(
        0, ge=0, le=256, description="frames processed at once (0: one per CPU)"
    )
    feed_nice: int = Field(
        10, ge=0, le=19, description="OS priority increment of the feed threads (API: 0)"
    )
    blas_threads: int = Field(
        DEFAULT_BLAS_THREADS,
        ge=0,
        le=256,
        description="threads of each BLAS library (0: the library's default)",
    )
    opencv_threads: OpenCvThreads = Field(
        DEFAULT_OPENCV_THREADS,
        description="threads of OpenCV's own pool in a process that runs feeds: auto, one, "
        "with each full-resolution render drawn in one band per core on threads of the "
        "engine's own; 0: OpenCV's default (one per core), each render in one call; N: N",
    )
    # cluster (issue 13; docs/DEPLOY.md "Cluster")
    workers: int = Field(
        default_factory=lambda: os.cpu_count() or 1,
        ge=0,
        le=256,
        description="feed worker processes (default: one per core). N > 0: this process is "
        "the control plane and the feeds run in `stillpoint worker`s; 0: the feeds run as "
        "threads of this process",
    )
    local_workers: bool = Field(
        True, description="with workers > 0: start and supervise them on this machine"
    )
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

    @field_validator(
        "state_file", "feeds_file", "zenoh_config_file", "zenoh_password_file", mode="before"
    )
    @classmethod
    def _empty_is_none(cls, value: object) -> object:
        return None if isinstance(value, str) and not value.strip() else value

    @field_validator("log_level", mode="before")
    @classmethod
    def _upper(cls, value: object) -> object:
        return value.upper() if isinstance(value, str) else value

    @model_validator(mode="after")
    def _refuse_insecure_key(self) -> Self:
        if self.reads_open and not self.api_on_loopback and not self.dev_mode:
            raise InsecureSettingsError(
                f"STILLPOINT_READS_OPEN=true needs the API on loopback, not {self.api_host!r}: "
                "video and stats of surveillance feeds would be open to the network"
            )
        operator = self.api_key.get_secret_value() if self.api_key is not None else ""
        viewer = self.viewer_key.get_secret_value() if self.viewer_key is not None else ""
        if viewer and viewer == operator:
            raise InsecureSettingsError("STILLPOINT_VIEWER_KEY must differ from the operator key")
        if self.dev_mode:
            return self
        if not operator.strip():
            raise InsecureSettingsError(
                "STILLPOINT_API_KEY is required (or set STILLPOINT_DEV_MODE=1 for development)"
            )
        for name, key in (("STILLPOINT_API_KEY", operator), ("STILLPOINT_VIEWER_KEY", viewer)):
            weakness = key_weakness(key) if key else None
            if weakness is not None:
                raise InsecureSettingsError(
                    f"{name} is too weak: {weakness}; generate one with `stillpoint keygen`"
                )
        return self

    @property
    def api_on_loopback(self) -> bool:
        return self.api_host in LOOPBACK_HOSTS or self.api_host.startswith("127.")

    @property
    def reads_need_key(self) -> bool:
        """Reads need the viewer or operator key (always, unless bound to loopback)."""
        if self.reads_open is None:
            return not self.api_on_loopback
        return not self.reads_open

    @property
    def api_key_value(self) -> str | None:
        """The API key in clear, or None (only possible in dev mode)."""
        if self.api_key is None or not self.api_key.get_secret_value():
            return None
        return self.api_key.get_secret_value()

    @property
    def viewer_key_value(self) -> str | None:
        if self.viewer_key is None or not self.viewer_key.get_secret_value():
            return None
        return self.viewer_key.get_secret_value()

    def zenoh_options(self) -> ZenohOptions:
        """The transport options these settings describe.

        A client listens only where it is told to: the default listener (127.0.0.1:7447,
        the embedded peer's) would take the port of a router on the same host, and a
        worker started as its client failed with "Address already in use".
        """
        listen = self.zenoh_listen
        if self.zenoh_mode == "client" and "zenoh_listen" not in self.model_fields_set:
            listen = ()
        return ZenohOptions(
            mode=self.zenoh_mode,
            listen=listen,
            connect=self.zenoh_connect,
            multicast_scouting=self.zenoh_multicast_scouting,
            config_file=self.zenoh_config_file,
            shared_memory=self.zenoh_shared_memory,
            connect_timeout_ms=self.zenoh_connect_timeout_ms,
            user=self.zenoh_user or None,
            password_file=self.zenoh_password_file,
        )
