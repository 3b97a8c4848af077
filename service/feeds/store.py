"""Persistence of feed definitions, and the declarative feeds file.

State file (``JsonFileStore``): ``{"version": 1, "feeds": [FeedSpec, ...]}``, rewritten
atomically on every change (write a temporary file in the same directory, fsync it,
``os.replace`` it over the old one, fsync the directory), so a crash leaves either the
old or the new definitions, never a torn file.

Feeds file (``load_feeds_file``): YAML or JSON, either a list of feed specs or
``{"feeds": [...]}``. It pre-defines feeds; when it and the state file define the same
id, the feeds file wins at start (see ``FeedManager.start``).
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import yaml
from pydantic import ValidationError

from service.feeds.models import FeedSpec
from service.files import write_atomic

log = logging.getLogger(__name__)

STATE_VERSION = 1


class FeedStoreError(RuntimeError):
    """The state or feeds file is unreadable or invalid."""


class FeedStore(Protocol):
    """Where feed definitions persist."""

    def load(self) -> list[FeedSpec]: ...

    def save(self, specs: Sequence[FeedSpec]) -> None: ...


class MemoryStore:
    """Keeps definitions in memory only (``STILLPOINT_STATE_FILE=`` empty; tests)."""

    def __init__(self, specs: Sequence[FeedSpec] = ()) -> None:
        self._specs = list(specs)

    def load(self) -> list[FeedSpec]:
        return list(self._specs)

    def save(self, specs: Sequence[FeedSpec]) -> None:
        self._specs = list(specs)


def one_line(exc: ValidationError) -> str:
    """A pydantic error as one line: ``loc: msg; loc: msg`` (at most 3)."""
    parts = []
    for err in exc.errors(include_url=False)[:3]:
        loc = ".".join(str(p) for p in err["loc"]) or "value"
        parts.append(f"{loc}: {err['msg']}")
    more = exc.error_count() - len(parts)
    return "; ".join(parts) + (f" (+{more} more)" if more > 0 else "")


def _items(data: Any, source: str) -> list[Any]:
    items = data.get("feeds", []) if isinstance(data, dict) else data
    if not isinstance(items, list):
        raise FeedStoreError(f"{source}: expected a list of feeds or {{'feeds': [...]}}")
    return items


def _parse_specs(data: Any, source: str) -> list[FeedSpec]:
    """Every feed of a feeds file, or FeedStoreError at the first invalid one (the file is
    the deployment's source of truth: it must be right)."""
    specs: list[FeedSpec] = []
    seen: set[str] = set()
    for i, item in enumerate(_items(data, source)):
        try:
            spec = FeedSpec.model_validate(item)
        except ValidationError as exc:
            raise FeedStoreError(f"{source}: feed #{i} is invalid: {one_line(exc)}") from None
        if spec.id in seen:
            raise FeedStoreError(f"{source}: feed id {spec.id!r} defined twice")
        seen.add(spec.id)
        specs.append(spec)
    return specs


def _item_id(item: Any) -> str | None:
    return item.get("id") if isinstance(item, dict) and isinstance(item.get("id"), str) else None


class JsonFileStore:
    """Feed definitions in one JSON file, replaced atomically on each save.

    One invalid feed never keeps the others down: :meth:`load` returns the valid ones,
    reports each invalid entry in :attr:`invalid` (one line each, logged) and keeps it
    verbatim, so :meth:`save` writes it back (until a valid feed of the same id replaces
    it): an operator can fix the file, nothing is lost.
    """

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self.invalid: list[str] = []
        self._kept: list[Any] = []

    def load(self) -> list[FeedSpec]:
        """The saved definitions; [] when the file does not exist. Raises FeedStoreError
        (one line) when the file as a whole is unreadable."""
        try:
            raw = self.path.read_bytes()
        except FileNotFoundError:
            return []
        except OSError as exc:
            raise FeedStoreError(f"cannot read state file {self.path}: {exc}") from None
        try:
            data = json.loads(raw.decode("utf-8"))
        except UnicodeDecodeError as exc:
            raise FeedStoreError(
                f"state file {self.path} is not UTF-8 text (byte {exc.start}): "
                "not a Stillpoint state file; move it away to start without feeds"
            ) from None
        except (json.JSONDecodeError, RecursionError) as exc:
            raise FeedStoreError(f"state file {self.path} is not JSON: {exc}") from None
        if isinstance(data, dict) and data.get("version", STATE_VERSION) != STATE_VERSION:
            raise FeedStoreError(f"state file {self.path}: unsupported version {data['version']}")
        specs: list[FeedSpec] = []
        self.invalid, self._kept = [], []
        for i, item in enumerate(_items(data, str(self.path))):
            try:
                spec = FeedSpec.model_validate(item)
            except ValidationError as exc:
                name = _item_id(item)
                what = f"feed {name!r}" if name else f"feed #{i}"
                message = f"state file {self.path}: {what} is invalid, not started: {one_line(exc)}"
                log.error("%s", message)
                self.invalid.append(message)
                self._kept.append(item)
                continue
            if any(s.id == spec.id for s in specs):
                raise FeedStoreError(f"state file {self.path}: feed id {spec.id!r} defined twice")
            specs.append(spec)
        return specs

    def save(self, specs: Sequence[FeedSpec]) -> None:
        """Write ``specs`` atomically (tmp + fsync + os.replace + directory fsync), with
        the invalid entries :meth:`load` kept (those whose id no spec reuses)."""
        ids = {s.id for s in specs}
        kept = [item for item in self._kept if _item_id(item) not in ids]
        feeds = [s.model_dump(mode="json") for s in specs] + kept
        doc = {"version": STATE_VERSION, "feeds": feeds}
        payload = json.dumps(doc, indent=2, sort_keys=True).encode()
        with self._lock:
            write_atomic(self.path, payload)


def load_feeds_file(path: Path | str) -> list[FeedSpec]:
    """Feeds pre-defined in a YAML (.yaml/.yml) or JSON file. Raises FeedStoreError."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise FeedStoreError(f"cannot read feeds file {path}: {exc}") from exc
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except (yaml.YAMLError, json.JSONDecodeError) as exc:
        raise FeedStoreError(f"feeds file {path} does not parse: {exc}") from exc
    return _parse_specs([] if data is None else data, str(path))
