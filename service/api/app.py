"""The application factory."""

from __future__ import annotations

import importlib
import logging
from typing import Any

from fastapi import APIRouter, FastAPI

from service import __version__
from service.api.auth import FailureThrottle, KeyRing
from service.api.deps import ApiContext
from service.api.errors import install_error_handlers
from service.api.methods import AllowedMethodsMiddleware
from service.api.metrics import build_registry
from service.api.protocols import FeedService
from service.api.readcache import ReadCache
from service.api.routes import feeds, health, jobs, metrics
from service.api.uploads import PathBodyLimits
from service.jobs import JobManager
from service.settings import Settings
from service.transport import Transport

log = logging.getLogger(__name__)

MAX_BODY_BYTES = 64 * 1024  # a feed spec or patch is a few hundred bytes
DASHBOARD_MODULE = "service.api.dashboard"

DESCRIPTION = """
Control plane of the Stillpoint stabilization service. Frames travel over zenoh; this API
creates, reconfigures and inspects feeds. Calls that change state (POST, PATCH, DELETE)
need the operator key in the `X-API-Key` header; reads need the viewer (or operator) key
unless the API is bound to loopback. Errors are JSON `{"detail": "<message>"}`.
"""


def _dashboard_router() -> APIRouter | None:
    """The dashboard's router when its package is installed, else None."""
    try:
        module = importlib.import_module(DASHBOARD_MODULE)
    except ModuleNotFoundError as exc:
        if exc.name is not None and DASHBOARD_MODULE.startswith(exc.name):
            return None
        raise  # the dashboard exists but one of its own imports is missing: a real bug
    router = getattr(module, "router", None)
    return router if isinstance(router, APIRouter) else None


def _index_router() -> APIRouter:
    """``GET /`` when there is no dashboard: where to look."""
    router = APIRouter(include_in_schema=False)

    @router.get("/")
    def index() -> dict[str, str]:
        return {
            "service": "stillpoint",
            "version": __version__,
            "docs": "/docs",
            "feeds": "/feeds",
            "health": "/health",
            "metrics": "/metrics",
        }

    return router


def create_app(
    settings: Settings,
    manager: FeedService,
    *,
    transport: Transport | None = None,
    job_manager: JobManager | None = None,
) -> FastAPI:
    """Build the REST application around a running feed manager.

    settings: the service Settings (the API key is read from it).
    manager: the FeedManager (or anything with the :class:`FeedService` surface); the app
        never starts or closes it: its owner does.
    transport: the manager's zenoh transport, whose session ``/health`` reports.
    job_manager: the batch-job manager (``/jobs``; None: those routes answer 503); like
        the feed manager, started and closed by its owner.
    """
    app = FastAPI(
        title="Stillpoint",
        version=__version__,
        description=DESCRIPTION,
    )
    operator, viewer = settings.api_key_value, settings.viewer_key_value
    ctx = ApiContext(
        manager=manager,
        settings=settings,
        keys=KeyRing(
            operator=operator.encode("utf-8") if operator else None,
            viewer=viewer.encode("utf-8") if viewer else None,
            reads_open=not settings.reads_need_key,
        ),
        throttle=FailureThrottle(settings.auth_max_failures, settings.auth_window_s),
        transport=transport,
        reads=ReadCache(settings.api_read_cache_ms / 1e3),
    )
    if operator is None:
        log.warning("no API key configured: every mutating REST call will be refused (401)")
    app.state.ctx = ctx
    app.state.metrics_registry = build_registry(manager)
    install_error_handlers(app)
    # jobs: the upload route takes clips up to the configured limit, the rest stays small
    app.state.jobs = job_manager
    upload_limit = {jobs.UPLOAD_PATH: settings.jobs_upload_max_bytes}
    app.add_middleware(PathBodyLimits, default=MAX_BODY_BYTES, overrides=upload_limit)
    app.add_middleware(AllowedMethodsMiddleware)
    app.include_router(health.router)
    app.include_router(feeds.router)
    app.include_router(metrics.router)
    app.include_router(jobs.router)
    dashboard = _dashboard_router()
    app.include_router(dashboard if dashboard is not None else _index_router())
    if ctx.keys.reads_open:
        _open_reads_schema(app)
    return app


def _open_reads_schema(app: FastAPI) -> None:
    """Where reads need no key (API on loopback), the schema says so: GET operations do
    not declare the key (``/dashboard/auth`` still does: it checks one)."""
    original = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = original()
            for path, operations in schema.get("paths", {}).items():
                get = operations.get("get")
                if get is not None and path != "/dashboard/auth":
                    get.pop("security", None)
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
