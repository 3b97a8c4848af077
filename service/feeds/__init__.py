"""Feeds: the FeedManager, its per-feed workers, persistence and statistics."""

from service.feeds.manager import FeedManager
from service.feeds.models import (
    FeedExistsError,
    FeedNotFoundError,
    FeedPatch,
    FeedSpec,
    FeedStats,
    OutputConfig,
)
from service.feeds.store import (
    FeedStore,
    FeedStoreError,
    JsonFileStore,
    MemoryStore,
    load_feeds_file,
)
from service.feeds.worker import Engine, EngineFactory, FeedWorker, default_engine_factory

__all__ = [
    "Engine",
    "EngineFactory",
    "FeedExistsError",
    "FeedManager",
    "FeedNotFoundError",
    "FeedPatch",
    "FeedSpec",
    "FeedStats",
    "FeedStore",
    "FeedStoreError",
    "FeedWorker",
    "JsonFileStore",
    "MemoryStore",
    "OutputConfig",
    "default_engine_factory",
    "load_feeds_file",
]
