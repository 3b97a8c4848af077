"""Request body limits per path: the API's small default, larger limits for upload routes.

Wraps :class:`service.api.limits.BodyLimitMiddleware` once per limit and picks the one of
the request's exact path (``POST /jobs/upload`` takes clips of up to
``STILLPOINT_JOBS_UPLOAD_MAX_BYTES``; every other route keeps the default), so an upload
is refused with the same JSON 413 before anything is read when its ``Content-Length`` is
too large, and stopped as soon as a chunked body passes the limit.
"""

from __future__ import annotations

from collections.abc import Mapping

from starlette.types import ASGIApp, Receive, Scope, Send

from service.api.limits import BodyLimitMiddleware


class PathBodyLimits:
    """``default`` bytes for every request body, ``overrides[path]`` for those paths."""

    def __init__(self, app: ASGIApp, default: int, overrides: Mapping[str, int]) -> None:
        self._default = BodyLimitMiddleware(app, default)
        self._paths = {path: BodyLimitMiddleware(app, n) for path, n in overrides.items()}

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        limiter = self._paths.get(scope.get("path", "")) if scope["type"] == "http" else None
        await (limiter or self._default)(scope, receive, send)
