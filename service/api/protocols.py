"""What the API needs from the feed manager: a structural type, so tests and the
real :class:`service.feeds.FeedManager` plug in the same way."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from service.feeds.governor import Capacity
from service.feeds.models import FeedPatch, FeedSpec, FeedStats, Which


class FeedService(Protocol):
    """The feed manager's public surface as the REST layer uses it.

    Every method may raise ``FeedNotFoundError`` / ``FeedExistsError`` /
    ``pydantic.ValidationError``; the API maps them to 404 / 409 / 422.
    """

    def list(self) -> list[FeedSpec]: ...

    def get(self, feed_id: str) -> FeedSpec: ...

    def create(self, spec: FeedSpec) -> FeedSpec: ...

    def update(self, feed_id: str, patch: FeedPatch) -> FeedSpec: ...

    def delete(self, feed_id: str) -> None: ...

    def reset_reference(self, feed_id: str) -> None: ...

    def stats(self, feed_id: str) -> FeedStats: ...

    def snapshot_jpeg(self, feed_id: str, which: Which = "stabilized") -> bytes | None: ...


@runtime_checkable
class WorkerHealthSource(Protocol):
    """Optional: a manager that can tell whether each feed's worker threads still run."""

    def workers_alive(self) -> dict[str, bool]: ...


@runtime_checkable
class ProblemSource(Protocol):
    """Optional: a manager that knows what keeps it from running every feed (feeds it could
    not start, workers still starting); each problem degrades ``/health``."""

    def problems(self) -> list[str]: ...


@runtime_checkable
class RevisionSource(Protocol):
    """Optional: a manager whose feed definitions may change outside this API (another
    control plane): ``revision`` changes whenever the feed's definition does."""

    def revision(self, feed_id: str) -> object: ...


@runtime_checkable
class CapacitySource(Protocol):
    """Optional: a manager that measures its frame capacity."""

    def capacity(self) -> Capacity: ...
