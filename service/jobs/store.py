"""Persistence of the job list: ``{"version": 1, "jobs": [Job, ...]}`` in one JSON file,
replaced atomically on every save (temporary file in the same folder, fsync, os.replace,
directory fsync, as :mod:`service.feeds.store`): a crash leaves the old or the new list.
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Protocol

from pydantic import ValidationError

from service.files import write_atomic
from service.jobs.models import Job

log = logging.getLogger(__name__)

STORE_VERSION = 1


class JobStoreError(RuntimeError):
    """The jobs file is unreadable or invalid."""


class JobStore(Protocol):
    def load(self) -> list[Job]: ...

    def save(self, jobs: Sequence[Job]) -> None: ...


class MemoryJobStore:
    """Jobs in memory only (tests)."""

    def __init__(self, jobs: Sequence[Job] = ()) -> None:
        self.jobs = list(jobs)

    def load(self) -> list[Job]:
        return list(self.jobs)

    def save(self, jobs: Sequence[Job]) -> None:
        self.jobs = list(jobs)


class JsonJobStore:
    """The job list in one JSON file."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._lock = threading.Lock()

    def load(self) -> list[Job]:
        """The saved jobs ([] when the file does not exist). Raises JobStoreError."""
        try:
            text = self.path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return []
        except OSError as exc:
            raise JobStoreError(f"cannot read jobs file {self.path}: {exc}") from exc
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise JobStoreError(f"jobs file {self.path} is not JSON: {exc}") from exc
        if not isinstance(data, dict) or data.get("version") != STORE_VERSION:
            raise JobStoreError(f"jobs file {self.path}: expected version {STORE_VERSION}")
        jobs: list[Job] = []
        for i, item in enumerate(data.get("jobs", [])):
            try:
                jobs.append(Job.model_validate(item))
            except ValidationError as exc:
                raise JobStoreError(f"jobs file {self.path}: job #{i} is invalid: {exc}") from exc
        return jobs

    def save(self, jobs: Sequence[Job]) -> None:
        """Write ``jobs`` atomically."""
        doc = {"version": STORE_VERSION, "jobs": [j.model_dump(mode="json") for j in jobs]}
        payload = json.dumps(doc, indent=1).encode()
        with self._lock:
            write_atomic(self.path, payload)
