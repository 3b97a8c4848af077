"""The dashboard's routes: the page, its static files, MJPEG streams and plot history.

``GET /``                          the operator page (static HTML, no build step)
``GET /dashboard/static/{file}``   its JS/CSS and the vendored uPlot
``GET /dashboard/config.json``     methods and filter-parameter bounds, from the engine config
``GET /dashboard/auth``            200 when ``X-API-Key`` is right, else 401 (the page's check)
``GET /feeds/{id}/stream.mjpg``    MJPEG of the raw or stabilized frames
``GET /feeds/{id}/history``        the last ~2 min of per-frame stats, as columns

Everything the page changes goes through the service's own REST routes with the operator's
API key; the routes here only read.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Annotated, Any, Protocol, cast

import anyio.to_thread
from fastapi import APIRouter, HTTPException, Path, Query, Request, Response, status
from fastapi.responses import FileResponse, StreamingResponse

from service import __version__
from service.api.auth import KEY_COOKIE, Role, authorize, presented_key
from service.api.dashboard.frames import FrameCache
from service.api.dashboard.history import to_columns
from service.api.dashboard.mjpeg import MEDIA_TYPE, mjpeg_stream
from service.api.dashboard.static_files import static_response
from service.api.deps import API_KEY_HEADER, ContextDep, RequireViewer
from service.api.errors import responses
from service.api.protocols import FeedService
from service.engine.config import BorderMode, FilterConfig, Method
from service.feeds.models import FEED_ID_PATTERN, Which

FeedId = Annotated[
    str, Path(min_length=1, max_length=63, pattern=FEED_ID_PATTERN, description="feed id")
]
STATE_KEY = "dashboard_frames"


class DashboardFeeds(FeedService, Protocol):
    """The feed manager as the dashboard uses it: the REST surface plus frames and history."""

    def frame_version(self, feed_id: str) -> int: ...

    def history(self, feed_id: str, since: float | None = None) -> list[dict[str, Any]]: ...


def _feeds(ctx: ContextDep) -> DashboardFeeds:
    manager = ctx.manager
    if not (hasattr(manager, "frame_version") and hasattr(manager, "history")):
        raise HTTPException(
            status.HTTP_501_NOT_IMPLEMENTED,
            "this feed manager offers no frame versions or history: streams and plots are off",
        )
    return cast(DashboardFeeds, manager)


def _frame_cache(request: Request, feeds: DashboardFeeds) -> FrameCache:
    """The app's shared frame cache (created on first use, one per app and manager)."""
    cache = getattr(request.app.state, STATE_KEY, None)
    if not isinstance(cache, FrameCache) or cache.source is not feeds:
        cache = FrameCache(feeds)
        setattr(request.app.state, STATE_KEY, cache)
    return cache


def _config() -> dict[str, Any]:
    """What the page's controls offer, taken from the engine's own config models."""
    schema = FilterConfig.model_json_schema()["properties"]
    return {
        "version": __version__,
        "api_key_header": API_KEY_HEADER,
        "methods": [m.value for m in Method],
        "default_method": Method.COMBI_PER.value,
        "borders": [b.value for b in BorderMode],
        "filter": {
            name: {
                "default": spec.get("default"),
                "description": spec.get("description", ""),
                "minimum": spec.get("minimum", spec.get("exclusiveMinimum")),
                "maximum": spec.get("maximum", spec.get("exclusiveMaximum")),
            }
            for name, spec in schema.items()
        },
    }


def create_router() -> APIRouter:
    """A new router carrying every dashboard route (the app factory includes it)."""
    router = APIRouter(tags=["dashboard"])

    @router.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return static_response("index.html")

    @router.get("/dashboard/static/{name:path}", include_in_schema=False)
    def static(name: str) -> FileResponse:
        return static_response(name)

    @router.get("/dashboard/config.json", summary="Dashboard control options")
    def config() -> dict[str, Any]:
        return _config()

    @router.get(
        "/dashboard/auth",
        responses=responses(401, 429),
        summary="Check an API key (200 with its role when right, 401 otherwise); sets the "
        "HttpOnly cookie the page's MJPEG streams use",
    )
    def auth(request: Request, response: Response, ctx: ContextDep) -> dict[str, Any]:
        # always checks the key, even where reads are open: the page wants to know
        role = authorize(request, replace(ctx.keys, reads_open=False), ctx.throttle, Role.VIEWER)
        key = presented_key(request)
        if key:  # for <img src=stream.mjpg>, which cannot send a header; GET only
            response.set_cookie(KEY_COOKIE, key, httponly=True, samesite="strict", path="/feeds")
        return {"ok": True, "role": role.name.lower()}

    @router.get(
        "/feeds/{feed_id}/stream.mjpg",
        response_class=StreamingResponse,
        dependencies=[RequireViewer],
        responses={
            200: {"content": {"multipart/x-mixed-replace": {}}},
            **responses(401, 404, 422, 429, 501),
        },
        summary="Live MJPEG of a feed's raw or stabilized frames",
    )
    async def stream(
        feed_id: FeedId,
        request: Request,
        ctx: ContextDep,
        which: Annotated[Which, Query()] = "stabilized",
        fps: Annotated[float, Query(gt=0.0, le=60.0, description="max frames/s sent")] = 15.0,
    ) -> StreamingResponse:
        feeds = _feeds(ctx)
        await anyio.to_thread.run_sync(feeds.get, feed_id)  # 404 before the stream starts
        body = mjpeg_stream(_frame_cache(request, feeds), feed_id, which, fps)
        return StreamingResponse(
            body,
            media_type=MEDIA_TYPE,
            headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"},
        )

    @router.get(
        "/feeds/{feed_id}/history",
        dependencies=[RequireViewer],
        responses=responses(401, 404, 422, 429, 501),
        summary="Last ~2 min of per-frame stats, as columns",
    )
    def history(
        feed_id: FeedId,
        ctx: ContextDep,
        since: Annotated[
            float | None, Query(description="only records with time > since (seconds)")
        ] = None,
    ) -> dict[str, Any]:
        records = _feeds(ctx).history(feed_id, since)
        return {"id": feed_id, **to_columns(records, since)}

    return router
